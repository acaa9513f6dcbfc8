"""Bad input fails loudly; out-of-workspace targets are clipped; instability ends the episode."""

import numpy as np
import pytest

from dgacrl import keys
from tests.helpers import pose_action


def test_nan_action_names_the_entries(hand_env):
    obs, _ = hand_env.reset(seed=0)
    a = pose_action([0.5, 0.0, 0.2])
    a[2], a[9] = np.nan, np.inf
    with pytest.raises(ValueError, match=r"non-finite entries at 2 \(hand0.z=nan\), 9 \(hand0.closure=inf\)"):
        hand_env.step(a)


def test_wrong_shape_and_degenerate_rotation(hand_env):
    hand_env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(20,\)"):
        hand_env.step(np.zeros(10))
    a = pose_action([0.5, 0.0, 0.2])
    a[3:9] = [1, 0, 0, 2, 0, 0]  # parallel 6D columns
    with pytest.raises(ValueError, match="degenerate"):
        hand_env.step(a)


def test_out_of_workspace_target_is_clipped_and_flagged(franka_env):
    env = franka_env
    obs, _ = env.reset(seed=0)
    _, _, _, _, info = env.step(pose_action([0.5, 0.0, 0.2]))
    assert not info[keys.CLIPPED]
    for _ in range(10):
        obs, _, _, _, info = env.step(pose_action([3.0, 0.0, -1.0]))
    assert info[keys.CLIPPED]
    hi, lo = env.embodiment.workspace.high, env.embodiment.workspace.low
    assert obs[keys.WRIST][0] <= hi[0] + 0.02 and obs[keys.WRIST][2] >= lo[2] - 0.02


def test_instability_ends_the_episode_flagged_invalid(hand_env):
    obs, _ = hand_env.reset(seed=0)
    hand_env.data.qvel[:] = 1e30  # blow the simulation up
    obs, reward, terminated, truncated, info = hand_env.step(obs[keys.WRIST])
    assert info[keys.INVALID] and terminated and not truncated and reward == 0.0
    assert all(np.isfinite(v).all() for v in obs.values())
    with pytest.raises(RuntimeError):
        hand_env.step(obs[keys.WRIST])
    obs, info = hand_env.reset(seed=0)
    assert not info[keys.INVALID]
