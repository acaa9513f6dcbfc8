"""The floating hand's mocap target moves within a control step (first-order hold), not by a jump."""

import mujoco
import numpy as np
import pytest

from dgacrl.envs import make_env
from dgacrl.envs.embodiments.base import top_down_rotation
from dgacrl.envs.embodiments.hand import _slerp
from tests.helpers import pose_action


@pytest.fixture()
def env():
    e = make_env("box", "hand", seed=0)
    yield e
    e.close()


def _substeps(env, monkeypatch, move):
    """Run ``move()``; per physics step: the mocap target [n, 7], the palm's speed [n] (m/s) and the
    size of its linear acceleration [n] (m/s²)."""
    m, d, hand = env.model, env.data, env.embodiment
    record, step = [], mujoco.mj_step
    palm_dof = hand._root_dadr

    def recording_step(model, data, nstep=1):
        for _ in range(nstep):
            step(model, data)
            record.append((*data.mocap_pos[hand._mocap_id], *data.mocap_quat[hand._mocap_id],
                           *data.qvel[palm_dof:palm_dof + 3]))

    v0 = d.qvel[palm_dof:palm_dof + 3].copy()
    monkeypatch.setattr(mujoco, "mj_step", recording_step)
    move()
    monkeypatch.undo()
    out = np.array(record)
    v = out[:, 7:]
    acc = np.linalg.norm(np.diff(np.vstack([v0, v]), axis=0), axis=1) / m.opt.timestep
    return out[:, :7], np.linalg.norm(v, axis=1), acc


def test_mocap_target_moves_linearly_within_the_control_step(env, monkeypatch):
    start = env.data.mocap_pos[env.embodiment._mocap_id].copy()
    goal = start + np.array([0.04, -0.02, -0.03])
    targets, speed, acc = _substeps(env, monkeypatch, lambda: env.step(pose_action(goal, yaw=0.2)))
    n = env.n_substeps
    assert len(targets) == n
    alpha = np.arange(1, n + 1) / n
    np.testing.assert_allclose(targets[:, :3], start + alpha[:, None] * (goal - start), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(targets[:, 3:], axis=1), 1.0, atol=1e-12)
    angles = 2 * np.arccos(np.clip(np.abs(targets[:, 3:] @ targets[0, 3:]), 0, 1))
    assert np.all(np.diff(angles) > 0) and angles[-1] == pytest.approx(0.2 * (n - 1) / n, abs=1e-6)
    # the palm is pulled along at about the target's speed (0.054 m per 0.1 s), never flung
    mean_speed = np.linalg.norm(goal - start) / env.control_dt
    assert speed.max() < 1.5 * mean_speed
    assert speed[-1] > 0.7 * mean_speed  # still moving at the end: the next step carries on smoothly
    assert acc.max() < 15.0  # m/s²: from rest to 0.54 m/s within the weld's ~10 ms


def test_a_jumping_target_would_jolt_the_palm(env, monkeypatch):
    """The same command followed by a plain ``mj_step`` (a jump, the old behaviour): the palm overshoots
    to nearly twice the speed with an impulsive acceleration (measured: 0.98 m/s, 107 m/s² vs. 0.54 m/s,
    7 m/s² interpolated)."""
    m, d, hand = env.model, env.data, env.embodiment
    goal = d.mocap_pos[hand._mocap_id] + np.array([0.04, -0.02, -0.03])

    def jump():
        hand.command(m, d, goal, top_down_rotation(0.2), 0.0)
        mujoco.mj_step(m, d, env.n_substeps)

    _, speed, acc = _substeps(env, monkeypatch, jump)
    assert speed.max() > 1.5 * np.linalg.norm([0.04, 0.02, 0.03]) / env.control_dt
    assert acc.max() > 50.0


def test_a_held_target_steps_plainly_and_reset_restarts_from_home(env):
    hand = env.embodiment
    obs, _ = env.reset(seed=1)
    home, rot = hand.home_pose
    np.testing.assert_array_equal(hand._previous_target[0], home)
    env.step(pose_action(home))
    np.testing.assert_allclose(env.data.mocap_pos[hand._mocap_id], home, atol=1e-7)  # float32 action
    assert np.linalg.norm(obs["wrist_state"][:3] - home) < 2e-3


def test_slerp_ends_on_both_quaternions_along_the_short_arc():
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    q1 = -np.array([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])  # the same rotation as +q1
    q = _slerp(q0, q1, np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(q[0], q0, atol=1e-12)
    np.testing.assert_allclose(q[1], [np.cos(0.15), 0, 0, np.sin(0.15)], atol=1e-12)
    np.testing.assert_allclose(np.abs(q[2] @ q1), 1.0, atol=1e-12)
    np.testing.assert_allclose(_slerp(q0, q0, np.array([0.5]))[0], q0)
