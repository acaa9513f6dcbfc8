"""Shared helpers for tests (module-level so spawned TorchRL workers can import them)."""

from __future__ import annotations

import numpy as np

from dgacrl.envs.embodiments.base import top_down_rotation
from dgacrl.geometry import pack_action_np, pack_hand_np


def pose_action(pos, yaw: float = 0.0, closure: float = 0.0) -> np.ndarray:
    """A 20-D action commanding a top-down grasp frame at ``pos``."""
    return pack_action_np([pack_hand_np(np.asarray(pos, float), top_down_rotation(yaw), closure)]).astype(
        np.float32)


def make_hand_box():
    from dgacrl.envs import make_torchrl_env

    return make_torchrl_env("box", "hand")
