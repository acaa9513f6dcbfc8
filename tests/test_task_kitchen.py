"""Kitchen (Stretch task): specs, seeded randomization of the paper's variants (burner, pan or sink,
vegetable), the button that releases the cooker's lid, success only with the vegetable in the cooker and
the lid fully closed, and the scripted expert on the hand and the Stretch."""

import mujoco
import numpy as np
import pytest
from torchrl.envs.utils import check_env_specs

from dgacrl import keys
from dgacrl.envs import make_env, make_torchrl_env
from dgacrl.envs.embodiments.stretch import Stretch
from dgacrl.envs.manip_env import ManipulationEnv
from dgacrl.envs.observation import TOKEN_DIM
from dgacrl.envs.tasks.base import TaskStatus, set_free_pose
from dgacrl.envs.tasks.kitchen import VEGETABLE, KitchenConfig, KitchenTask
from dgacrl.eval.rollout import evaluate
from dgacrl.experts import make_expert
from dgacrl.experts.kitchen import KitchenExpert
from tests.helpers import expert_episode, pose_action

# the Stretch's guaranteed reach (docs/stretch.md), which every prop and waypoint must respect
REACH_LOW, REACH_HIGH = np.array([0.12, -0.3]), np.array([0.5, 0.3])
HOVER = [0.25, -0.3, 0.35]  # a wrist pose that touches nothing


@pytest.fixture(scope="module")
def env():
    e = make_env("kitchen", "hand")
    yield e
    e.close()


def test_specs_pass_check_env_specs():
    env = make_torchrl_env("kitchen", "hand", seed=0)
    check_env_specs(env)
    td = env.rollout(3)
    assert td[keys.NEXT, keys.TOKENS].shape == (3, 9, TOKEN_DIM)
    assert td[keys.NEXT, keys.TOKEN_MASK][0].sum() == 8  # the effector, cooker, lid, button, stove, pan, sink, vegetable
    env.close()


def test_seeded_reset_is_reproducible(env):
    other = make_env("kitchen", "hand")
    a, _ = env.reset(seed=7)
    b, _ = other.reset(seed=7)
    np.testing.assert_array_equal(a[keys.TOKENS], b[keys.TOKENS])
    np.testing.assert_array_equal(a[keys.POINTS], b[keys.POINTS])
    c, _ = env.reset(seed=8)
    assert not np.allclose(a[keys.TOKENS][6, :3], c[keys.TOKENS][6, :3])  # the vegetable moved
    other.close()


def test_randomization_covers_the_paper_variants(env):
    task, cfg = env.task, env.task.cfg
    variants = set()
    for seed in range(30):
        obs, info = env.reset(seed=seed)
        assert not info[keys.SUCCESS] and info[keys.SUBGOAL] == 0
        z = obs[keys.TOKENS]
        variants.add((task.burner, task.spot, task.vegetable))
        assert z[1, -1] == pytest.approx(0.0, abs=1e-3) and not task.lid_released  # cooker closed
        assert z[0, 1] > 0.1  # the cooker stands on the left
        pan_side = z[4, 1] - z[3, 1]  # pan on the left (+y) or right burner of the stove
        assert np.sign(pan_side) == (1 if task.burner == "left" else -1)
        assert abs(abs(pan_side) - cfg.burner_offset) < 0.005
        container = z[4] if task.spot == "pan" else z[5]  # the vegetable rests inside pan or sink
        assert np.all(np.abs(z[6, :2] - container[:2]) < cfg.pan_inner_half - 0.02)
        assert np.linalg.norm(env.data.qvel[task._veg_dadr:task._veg_dadr + 3]) < 0.05
        for i in (2, 4, 5, 6):  # button, pan, sink and vegetable lie in the Stretch's reach
            assert np.all(z[i, :2] >= REACH_LOW) and np.all(z[i, :2] <= REACH_HIGH)
    assert {v[0] for v in variants} == {"left", "right"}
    assert {v[1] for v in variants} == {"pan", "sink"}
    assert {v[2] for v in variants} == {"tomato", "carrot", "tofu"}


def test_button_releases_the_lid_which_then_stays_open(env):
    env.reset(seed=0)
    task, m, d = env.task, env.model, env.data
    d.qpos[task._button_qadr] = -0.003  # not pressed far enough
    task.after_step(m, d, env.embodiment)
    for _ in range(5):
        env.step(pose_action(HOVER))
    assert not task.lid_released and task.lid_angle(d) < 0.01
    d.qpos[task._button_qadr] = -0.007  # pressed past press_depth
    task.after_step(m, d, env.embodiment)
    angles = []
    for _ in range(25):
        obs, *_ = env.step(pose_action(HOVER))
        angles.append(task.lid_angle(d))
    assert task.lid_released and m.jnt_stiffness[task._lid_jid] == 0.0  # the opening spring is off
    assert min(angles[10:]) > task.cfg.open_angle  # it opened and stays open
    assert max(angles[10:]) - min(angles[10:]) < 0.05
    assert obs[keys.TOKENS][1, -1] == pytest.approx(angles[-1] / task.cfg.lid_range, abs=0.01)
    assert task.button_depth(d) < 0.001  # the button springs back


def _state(env, vegetable_in_cooker: bool, lid: float, button: bool = True):
    """Write the simulator state: lid at ``lid`` rad, released by the button (``button``) or not; the
    vegetable in the cooker or sink."""
    task, m, d = env.task, env.model, env.data
    task.lid_released = task.button_opened = button
    d.qpos[task._lid_qadr] = lid
    mujoco.mj_forward(m, d)
    hz = task.props[6].half_extent[2]
    xy = d.xpos[task._ids["kitchen/cooker"]][:2] if vegetable_in_cooker else d.xpos[task._ids["kitchen/sink"]][:2]
    set_free_pose(m, d, VEGETABLE, [*xy, task.cfg.cooker_wall + hz + 1e-3], 0.0)
    mujoco.mj_forward(m, d)
    return task.evaluate(m, d, env.embodiment)


def test_success_needs_the_vegetable_in_the_fully_closed_cooker(env):
    env.reset(seed=1)
    assert _state(env, True, 1.5) == TaskStatus(False, 5)  # inside, lid open: close it
    assert _state(env, True, 0.1) == TaskStatus(False, 5)  # nearly closed is not fully closed
    assert _state(env, False, 0.0) == TaskStatus(False, 1)  # lid closed, vegetable still in the sink
    env.task.lid_released = False
    assert env.task.evaluate(env.model, env.data, env.embodiment) == TaskStatus(False, 0)
    status = _state(env, True, 0.0)
    assert status.success and status.subgoal == 6


def test_success_needs_the_button_press(env):
    """The vegetable in the shut cooker without the button ever pressed (the lid pried open against its
    latch, or the vegetable put in some other way) is no success: subgoal (a) is still open."""
    env.reset(seed=1)
    assert _state(env, True, 0.0, button=False) == TaskStatus(False, 0)
    assert not env.task.button_opened


def _press(env):
    task, m, d = env.task, env.model, env.data
    d.qpos[task._button_qadr] = -0.007  # past press_depth
    task.after_step(m, d, env.embodiment)


def test_lid_shut_again_relatches_and_the_button_reopens_it(env):
    env.reset(seed=2)
    task, m, d, cfg = env.task, env.model, env.data, env.task.cfg
    _press(env)
    for _ in range(25):
        env.step(pose_action(HOVER))
    assert task._lid_mode == "free" and task.lid_angle(d) > cfg.open_angle
    d.qpos[task._lid_qadr] = 0.0  # pushed shut (before the vegetable is in)
    d.qvel[task._lid_dadr] = 0.0
    env.step(pose_action(HOVER))
    assert not task.lid_released and task.button_opened and task._lid_mode == "latched"
    assert m.jnt_stiffness[task._lid_jid] == pytest.approx(2.0)
    assert task.evaluate(m, d, env.embodiment) == TaskStatus(False, 0)  # press the button again
    for _ in range(5):
        env.step(pose_action(HOVER))
    assert task.lid_angle(d) < cfg.closed_angle  # the latch holds it
    _press(env)
    for _ in range(25):
        env.step(pose_action(HOVER))
    assert task.lid_released and task.lid_angle(d) > cfg.open_angle


def test_snapshot_restores_the_lid_spring(env):
    """The spring lives in the shared model: ``restore`` re-applies it from the task's state, so a
    snapshot taken while latched stays latched after a rollout that released the lid."""
    env.reset(seed=4)
    task, m, d = env.task, env.model, env.data
    snap = env.snapshot()
    _press(env)
    for _ in range(3):
        env.step(pose_action(HOVER))
    assert m.jnt_stiffness[task._lid_jid] == pytest.approx(task.cfg.lid_spring)
    env.restore(snap)
    assert env.task._lid_mode == "latched" and m.jnt_stiffness[env.task._lid_jid] == pytest.approx(2.0)
    for _ in range(10):
        env.step(pose_action(HOVER))
    assert env.task.lid_angle(env.data) < 0.01 and not env.task.lid_released


def test_expert_solves_on_the_hand_with_subgoals_in_order(env):
    expert = make_expert(env, noise=0.0, seed=0)
    assert isinstance(expert, KitchenExpert)
    ep = expert_episode(env, expert, seed=3)
    assert ep["info"][keys.SUCCESS] and ep["reward"] == 1.0
    assert ep["subgoals"] == [0, 1, 2, 3, 4, 5, 6]
    targets = ep["actions"][:, :3]  # every wrist target lies in the Stretch's guaranteed reach
    assert np.all(targets[:, :2] >= REACH_LOW) and np.all(targets[:, :2] <= REACH_HIGH)
    assert np.all(targets[:, 2] <= 0.4)
    stats = evaluate(env, expert.act, episodes=3, seed=10, reset=expert.reset)
    assert stats.successes == 3 and stats.invalid == 0, stats.as_dict()


def test_expert_solves_on_stretch():
    env = ManipulationEnv(KitchenTask(), Stretch())
    expert = KitchenExpert(noise=0.0, seed=0, cfg=env.task.cfg)
    stats = evaluate(env, expert.act, episodes=2, seed=0, reset=expert.reset)
    assert stats.successes == 2 and stats.invalid == 0, stats.as_dict()
    assert max(stats.steps) < env.task.max_steps
    env.close()


def test_bad_configs_say_what_to_fix():
    with pytest.raises(ValueError, match=r"vegetables=\('potato',\) must be a non-empty subset"):
        KitchenConfig(vegetables=("potato",))
    with pytest.raises(ValueError, match=r"press_depth=0.01 must lie in \(0, button_travel=0.008\)"):
        KitchenConfig(press_depth=0.01)
    with pytest.raises(ValueError, match="would keep the lid open: raise cooker_height above"):
        KitchenConfig(cooker_height=0.05)
    with pytest.raises(ValueError, match="Need 0 < closed_angle < open_angle <= hold_angle < lid_range"):
        KitchenConfig(hold_angle=2.0)


def test_infeasible_layout_fails_loudly():
    env = make_env("kitchen", "hand", task_kwargs={"sink_xy": (0.33, 0.15)})  # the sink on the cooker
    with pytest.raises(RuntimeError, match="KitchenTask: no acceptable layout in 10000 samples"):
        env.reset(seed=0)
    env.close()
