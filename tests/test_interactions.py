"""Atomic interactions (push, lift, move, push_box): instructions, feasible layouts, success criteria
from sim state, and scripted experts that solve them at zero noise (hand; a Franka spot check)."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from dgacrl import keys
from dgacrl.envs import make_env
from dgacrl.envs.tasks.base import set_free_pose
from dgacrl.envs.tasks.box import OBJECT
from dgacrl.envs.tasks.interactions import DIRECTIONS, REGIONS
from dgacrl.eval.rollout import evaluate
from dgacrl.experts import make_expert

CASES = ([("push", {"direction": d}) for d in DIRECTIONS] + [("lift", {})]
         + [("move", {"region": r}) for r in REGIONS] + [("push_box", {"direction": d}) for d in DIRECTIONS])


def _id(case):
    task, kw = case
    return f"{task}-{next(iter(kw.values()))}" if kw else task


@pytest.mark.parametrize("case", CASES, ids=[_id(c) for c in CASES])
def test_expert_solves_interaction_on_hand_and_success_is_false_at_reset(case):
    task, kw = case
    env = make_env(task, "hand", task_kwargs=kw)
    for seed in (11, 12, 13):
        _, info = env.reset(seed=seed)
        assert not info[keys.SUCCESS] and info[keys.SUBGOAL] == 0
    expert = make_expert(env, noise=0.0, seed=0)
    stats = evaluate(env, expert.act, episodes=3, seed=11, reset=expert.reset)
    assert stats.successes == 3 and stats.invalid == 0, stats.as_dict()
    assert max(stats.steps) < env.task.max_steps
    env.close()


def test_instructions_are_templated_and_ids_registered():
    expected = {("push", "left"): "push the cube to the left", ("push", "forward"): "push the cube forward",
                ("push_box", "back"): "push the box back", ("move", "center"): "move the cube to the middle",
                ("move", "forward"): "move the cube to the front"}
    for (task, value), text in expected.items():
        kw = {"region" if task == "move" else "direction": value}
        assert make_env(task, "hand", task_kwargs=kw).instruction == text
    assert make_env("lift", "hand").instruction == "lift the cube"
    for emb in ("Hand", "Franka"):
        for name in ("Push", "Lift", "Move", "PushBox"):
            assert f"dgacrl/{emb}{name}-v0" in gym.registry
    env = gym.make("dgacrl/HandPushBox-v0", task_kwargs={"direction": "right"})
    assert env.unwrapped.instruction == "push the box to the right"
    env.close()


def test_unknown_parameters_say_what_to_choose():
    with pytest.raises(ValueError, match=r"Unknown direction='up'; choose one of \['back', 'forward', 'left', 'right'\]"):
        make_env("push", "hand", task_kwargs={"direction": "up"})
    with pytest.raises(ValueError, match=r"Unknown region='sky'"):
        make_env("move", "hand", task_kwargs={"region": "sky"})


def _place_cube(env, xy, z=None):
    task = env.task
    set_free_pose(env.model, env.data, OBJECT, [xy[0], xy[1], task.cfg.object_half if z is None else z], 0.0)
    mujoco.mj_forward(env.model, env.data)
    return task.evaluate(env.model, env.data, env.embodiment)


def test_push_success_needs_the_instructed_direction_and_no_lift():
    env = make_env("push", "hand", task_kwargs={"direction": "left"})
    env.reset(seed=3)
    start = env.task.object_start
    assert not _place_cube(env, start + [0.0, -0.08]).success  # pushed right: wrong way
    assert not _place_cube(env, start + [0.08, 0.02]).success  # forward: across > along
    assert not _place_cube(env, start + [0.0, 0.04]).success  # too short (< 6 cm)
    status = _place_cube(env, start + [0.0, 0.08])
    assert status.success and status.subgoal == 2
    env.reset(seed=3)
    _place_cube(env, env.task.object_start, z=0.1)  # lifted once: the push no longer counts
    assert not _place_cube(env, env.task.object_start + [0.0, 0.08]).success


def test_lift_success_needs_the_hold_time():
    env = make_env("lift", "hand")
    expert = make_expert(env, noise=0.0, seed=0)
    obs, _ = env.reset(seed=5)
    expert.reset()
    task, high_since, done, steps = env.task, None, False, 0
    while not done:
        obs, reward, term, trunc, info = env.step(expert.act(obs))
        steps += 1
        done = term or trunc
        bottom = env.data.xpos[task._obj_id][2] - task.cfg.object_half
        if high_since is None and bottom >= task.cfg.height and task.held(env.model, env.data, env.embodiment):
            high_since = steps
            assert not info[keys.SUCCESS] and info[keys.SUBGOAL] == 2
    assert info[keys.SUCCESS] and reward == 1.0
    assert steps - high_since == round(task.cfg.hold_time / env.control_dt)  # 5 steps held


def test_layouts_leave_the_interaction_room():
    move = make_env("move", "hand", task_kwargs={"region": "center"})
    push_box = make_env("push_box", "hand", task_kwargs={"direction": "forward"})
    for seed in range(10):
        move.reset(seed=seed)
        t = move.task
        assert np.linalg.norm(t.object_start - t.target) >= t.cfg.min_travel
        assert np.linalg.norm(t.box_start - t.target) >= t.box_radius + t.cfg.object_half + t.cfg.tolerance
        push_box.reset(seed=seed)
        b = push_box.task
        assert b.box_start[0] + b.cfg.distance <= b.cfg.reach[0][1]  # the pushed box stays in reach
        assert b.box_start[0] - b.box_radius >= b.cfg.reach[0][0]  # so does the hand behind it


@pytest.mark.parametrize("task,kw", [("push", {"direction": "right"}), ("lift", {})])
def test_franka_runs_the_interactions(task, kw):
    env = make_env(task, "franka", task_kwargs=kw)
    expert = make_expert(env, noise=0.0, seed=0)
    stats = evaluate(env, expert.act, episodes=2, seed=0, reset=expert.reset)
    assert stats.successes == 2 and stats.invalid == 0, stats.as_dict()
    env.close()


def test_infeasible_layout_constraints_fail_loudly():
    env = make_env("move", "hand", task_kwargs={"min_travel": 5.0})
    with pytest.raises(RuntimeError, match="MoveTask: no acceptable layout in 10000 samples"):
        env.reset(seed=0)
