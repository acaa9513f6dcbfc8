"""Sweep (Franka task): specs, seeded randomization (dustpan left/right with the brush on the other side,
2–4 objects of random shape between them), the ordering rules latched in ``after_step`` (brush put down
too early, an object leaving the dustpan again), success only with every object in and the brush put
down afterwards, and the scripted expert on the hand and the Franka."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from torchrl.envs.utils import check_env_specs

from dgacrl import keys
from dgacrl.envs import make_env, make_torchrl_env
from dgacrl.envs.embodiments.base import top_down_rotation
from dgacrl.envs.observation import TOKEN_DIM
from dgacrl.envs.props import CATEGORIES
from dgacrl.envs.tasks.base import set_free_pose
from dgacrl.envs.tasks.sweep import BRUSH, OBJECTS, PARKED_Z, SHAPES, SweepConfig, from_pan, to_pan
from dgacrl.eval.rollout import evaluate
from dgacrl.experts import make_expert

REACH_X, REACH_Y = (0.3, 0.65), (-0.4, 0.4)  # the Franka's low-reach workspace (task contract)


@pytest.fixture(scope="module")
def env():
    e = make_env("sweep", "hand")
    yield e
    e.close()


def test_specs_pass_check_env_specs_and_ids_are_registered():
    env = make_torchrl_env("sweep", "hand", seed=0)
    check_env_specs(env)
    td = env.rollout(3)
    assert td[keys.NEXT, keys.TOKENS].shape == (3, 9, TOKEN_DIM)
    assert td[keys.NEXT, keys.TOKEN_MASK][0].sum() == 7  # the effector, brush, dustpan, 4 object slots
    env.close()
    assert "dgacrl/FrankaSweep-v0" in gym.registry and "dgacrl/HandSweep-v0" in gym.registry


def test_seeded_reset_is_reproducible(env):
    other = make_env("sweep", "hand")
    a, _ = env.reset(seed=7)
    b, _ = other.reset(seed=7)
    np.testing.assert_array_equal(a[keys.TOKENS], b[keys.TOKENS])
    np.testing.assert_array_equal(a[keys.POINTS], b[keys.POINTS])
    c, _ = other.reset(seed=8)
    assert not np.allclose(a[keys.TOKENS], c[keys.TOKENS])
    other.close()


def test_randomization_covers_sides_counts_shapes_and_stays_in_reach(env):
    task, cfg = env.task, env.task.cfg
    sides, counts, shapes, colours = set(), set(), set(), set()
    for seed in range(30):
        obs, info = env.reset(seed=seed)
        assert not info[keys.SUCCESS] and info[keys.SUBGOAL] == 0
        z = obs[keys.TOKENS]
        brush, pan = z[0, :3], z[1, :3]
        side = 1.0 if task.side == "left" else -1.0
        sides.add(task.side)
        # dustpan on its side, brush on the other, the objects between them along the sweep axis
        assert np.sign(pan[1]) == side and np.sign(brush[1]) == -side
        n = task.n_active
        counts.add(n)
        uv = to_pan(z[2:2 + n, :2], pan, task.layout["pan_yaw"])
        v_brush = to_pan(brush[:2], pan, task.layout["pan_yaw"])[1]
        assert np.all(uv[:, 1] > v_brush) and np.all(uv[:, 1] < cfg.entry_v - cfg.ramp_length)
        assert not task.objects_inside(env.data).any()
        for i in range(n):  # the token's category is the enabled shape
            cat = CATEGORIES[int(np.argmax(z[2 + i, 12:12 + len(CATEGORIES)]))]
            assert cat == task.object_shapes[i] and cat in SHAPES
            shapes.add(cat)
            g = task._shape_geoms[i][SHAPES.index(cat)]
            colours.add(tuple(np.round(env.model.geom_rgba[g][:3], 2)))
        mask = obs[keys.TOKEN_MASK]
        assert mask[:2 + n].all() and not mask[2 + n:6].any()  # objects not in this episode: masked out
        assert np.all(z[2 + n:6] == 0.0)
        assert np.all(env.data.xpos[task._obj_ids[n:], 2] < PARKED_Z)  # ... and parked under the table
        pts = np.vstack([z[:2 + n, :2]])
        assert np.all((pts[:, 0] >= REACH_X[0]) & (pts[:, 0] <= REACH_X[1]))
        assert np.all((pts[:, 1] >= REACH_Y[0]) & (pts[:, 1] <= REACH_Y[1]))
    assert sides == {"left", "right"} and counts == {2, 3, 4} and shapes == set(SHAPES)
    assert len(colours) > 20


def test_fixed_side_and_bad_configs():
    env = make_env("sweep", "hand", task_kwargs={"side": "right", "n_objects": (3, 3)})
    for seed in range(3):
        env.reset(seed=seed)
        assert env.task.side == "right" and env.task.n_active == 3
    env.close()
    with pytest.raises(ValueError, match=r"Unknown side='up'"):
        SweepConfig(side="up")
    with pytest.raises(ValueError, match=r"n_objects=\(3, 2\)"):
        SweepConfig(n_objects=(3, 2))
    with pytest.raises(ValueError, match="must fit between the dustpan's side walls"):
        SweepConfig(head_half=(0.09, 0.012, 0.012))
    with pytest.raises(ValueError, match="object_mass must be positive"):
        SweepConfig(object_mass=0.0)
    env = make_env("sweep", "hand", task_kwargs={"reach": ((0.3, 0.4), (-0.1, 0.1))})
    with pytest.raises(RuntimeError, match="SweepTask: no layout inside reach"):
        env.reset(seed=0)
    env.close()


@pytest.mark.parametrize("embodiment", ["hand", "franka"])
def test_expert_solves_sweep(embodiment):
    env = make_env("sweep", embodiment)
    expert = make_expert(env, noise=0.0, seed=0)
    stats = evaluate(env, expert.act, episodes=2, seed=3, reset=expert.reset)
    assert stats.successes == 2 and stats.invalid == 0, stats.as_dict()
    assert max(stats.steps) < env.task.max_steps
    env.close()


def _run_until(env, expert, obs, done_when, limit=220):
    """Step the expert until ``done_when(info)``; returns the last observation and info."""
    for _ in range(limit):
        obs, _, term, trunc, info = env.step(expert.act(obs))
        if done_when(info) or term or trunc:
            return obs, info
    raise AssertionError("condition never met")


def _hand_away(env, steps=8, closure=0.0):
    """Move the hand high above the table and open it, run the physics and the task's latches; returns
    the task status."""
    m, d, t = env.model, env.data, env.task
    for _ in range(steps):
        env.embodiment.command(m, d, np.array([0.45, 0.0, 0.45]), top_down_rotation(), closure)
        mujoco.mj_step(m, d, env.n_substeps)
        t.after_step(m, d, env.embodiment)
    return t.evaluate(m, d, env.embodiment)


def _objects_into_pan(env):
    t = env.task
    pan, yaw = env.data.xpos[t._pan_id], t.layout["pan_yaw"]
    for i in range(t.n_active):
        xy = from_pan([-0.04 + 0.027 * i, 0.01], pan, yaw)
        set_free_pose(env.model, env.data, OBJECTS[i], [*xy, t.cfg.pan_floor + t.cfg.object_half + 1e-3], 0.0)
    mujoco.mj_forward(env.model, env.data)


def _brush_on_table(env):
    t = env.task
    set_free_pose(env.model, env.data, BRUSH, [*t.layout["brush_pos"], 1e-3], t.layout["pan_yaw"])
    mujoco.mj_forward(env.model, env.data)


def test_subgoals_advance_in_order_and_success_needs_the_brush_put_down(env):
    expert = make_expert(env, noise=0.0, seed=0)
    obs, info = env.reset(seed=5)
    expert.reset()
    seen, done, holding_when_all_in = [int(info[keys.SUBGOAL])], False, None
    while not done:
        obs, r, term, trunc, info = env.step(expert.act(obs))
        if int(info[keys.SUBGOAL]) != seen[-1]:
            seen.append(int(info[keys.SUBGOAL]))
            if seen[-1] == 2:  # every object is in, the brush is still in the hand: no success yet
                holding_when_all_in = env.task.brush_held(env.model, env.data, env.embodiment)
        done = term or trunc
    assert info[keys.SUCCESS] and r == 1.0 and env.task.failure is None
    assert seen == [0, 1, 2, 3] and holding_when_all_in


def test_all_objects_in_without_ever_picking_the_brush_is_no_success(env):
    env.reset(seed=2)
    _objects_into_pan(env)
    status = _hand_away(env)
    assert env.task.objects_inside(env.data).all()
    assert not status.success and status.subgoal == 0
    assert env.task.failure == "the objects got into the dustpan before the brush was picked up"


def test_putting_the_brush_down_early_latches_a_failure(env):
    expert = make_expert(env, noise=0.0, seed=0)
    obs, _ = env.reset(seed=6)
    expert.reset()
    _run_until(env, expert, obs, lambda info: info[keys.SUBGOAL] == 1 and expert.phase_name.startswith("lower"))
    assert env.task.failure is None
    _brush_on_table(env)  # the brush put back on the table, objects still out
    status = _hand_away(env)
    assert env.task.failure == "the brush was put down before all objects were in the dustpan"
    _objects_into_pan(env)  # now everything is in and the brush rests on the table: still no success
    status = _hand_away(env)
    assert env.task.objects_inside(env.data).all() and env.task.brush_placed(env.model, env.data, env.embodiment)
    assert not status.success


def test_an_object_leaving_the_dustpan_after_all_were_in_latches_a_failure(env):
    expert = make_expert(env, noise=0.0, seed=0)
    obs, _ = env.reset(seed=6)
    expert.reset()
    _run_until(env, expert, obs, lambda info: info[keys.SUBGOAL] == 2)
    t = env.task
    assert t.failure is None and t.brush_held(env.model, env.data, env.embodiment)
    pan, yaw = env.data.xpos[t._pan_id], t.layout["pan_yaw"]
    xy = from_pan([0.0, t.cfg.entry_v - 0.06], pan, yaw)  # swept back out in front of the ramp
    set_free_pose(env.model, env.data, OBJECTS[0], [*xy, t.cfg.object_half + 1e-3], 0.0)
    mujoco.mj_forward(env.model, env.data)
    t.after_step(env.model, env.data, env.embodiment)
    assert t.failure == "an object left the dustpan after all had been swept in"
    _objects_into_pan(env)
    _brush_on_table(env)
    status = _hand_away(env)
    assert t.objects_inside(env.data).all() and t.brush_placed(env.model, env.data, env.embodiment)
    assert not status.success and status.subgoal == 2


def _move_held_brush(env, obs, offset, steps=8):
    """Carry the held brush by ``offset`` [3] (world, m) in ``steps`` equal moves, the grasp kept closed."""
    wrist = np.asarray(obs[keys.WRIST], dtype=np.float64)
    start = wrist[:3].copy()
    for k in range(1, steps + 1):
        action = wrist.copy()
        action[:3] = start + np.asarray(offset) * k / steps
        action[9] = 1.0
        obs, *_ = env.step(action.astype(np.float32))
    return obs


@pytest.mark.parametrize("lifted", [False, True])
def test_sweeping_on_inside_the_dustpan_latches_a_failure(env, lifted):
    """After every object is in, pushing the low brush on through the pan (6 cm along the sweep axis) is
    the paper's "continue sweeping" failure; carrying it lifted above the lip the same way is not."""
    expert = make_expert(env, noise=0.0, seed=0)
    obs, _ = env.reset(seed=6)
    expert.reset()
    obs, _ = _run_until(env, expert, obs, lambda info: info[keys.SUBGOAL] == 2)
    t = env.task
    assert t.failure is None and t.brush_held(env.model, env.data, env.embodiment)
    assert t.sweep_on < t.cfg.sweep_on_travel
    e_v = from_pan([0.0, 1.0], np.zeros(2), t.layout["pan_yaw"])  # the sweep direction (world xy)
    if lifted:
        obs = _move_held_brush(env, obs, [0.0, 0.0, 0.06], steps=4)
        assert t.brush_uvz(env.data)[2] > t.cfg.pan_lip
    obs = _move_held_brush(env, obs, [*(0.06 * e_v), 0.0])
    assert t.brush_held(env.model, env.data, env.embodiment)
    if lifted:
        assert t.failure is None
    else:
        assert t.failure == "the brush kept sweeping after all objects were in the dustpan"
        assert t.sweep_on > t.cfg.sweep_on_travel
        _objects_into_pan(env)  # everything in and the brush put down afterwards: still no success
        _brush_on_table(env)
        status = _hand_away(env)
        assert not status.success and status.subgoal == 2
