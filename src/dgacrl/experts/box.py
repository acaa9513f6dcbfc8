"""Scripted expert for Box: reach above the object → descend → close → lift → carry over the box →
lower → open → retreat. Reads object token 0 (the object) and token 1 (the box) of the observation."""

from __future__ import annotations

import numpy as np

from dgacrl.envs.tasks.box import BoxConfig
from dgacrl.experts.waypoints import Phase, WaypointExpert, grasp_yaw, token_pose


def box_phases(cfg: BoxConfig = BoxConfig(), hover: float = 0.1, carry_height: float = 0.2) -> list[Phase]:
    """The waypoint phases of the Box expert (heights in metres above the table)."""
    release_z = cfg.box_wall + cfg.object_half + 0.025  # object centre ~2.5 cm above the box floor

    def obj(obs):
        return token_pose(obs, 0)

    def box(obs):
        return token_pose(obs, 1)

    def above_object(obs):
        p, yaw = obj(obs)
        return np.array([p[0], p[1], p[2] + hover]), grasp_yaw(yaw), 0.0

    def at_object(obs):
        p, yaw = obj(obs)
        return np.array([p[0], p[1], p[2]]), grasp_yaw(yaw), 0.0

    def close(obs):
        pos, yaw, _ = at_object(obs)
        return pos, None, 1.0

    def lift(obs):
        p, _ = obj(obs)
        return np.array([p[0], p[1], carry_height]), None, 1.0

    def over_box(obs):
        b, _ = box(obs)
        return np.array([b[0], b[1], carry_height]), None, 1.0

    def into_box(obs):
        b, _ = box(obs)
        return np.array([b[0], b[1], b[2] + release_z]), None, 1.0

    def release(obs):
        pos, _, _ = into_box(obs)
        return pos, None, 0.0

    def retreat(obs):
        b, _ = box(obs)
        return np.array([b[0], b[1], carry_height + 0.05]), None, 0.0

    return [
        Phase("approach", above_object, tol=0.015, timeout=40, max_step=0.035, group="grasp"),
        Phase("descend", at_object, tol=0.006, timeout=20, max_step=0.02, group="grasp"),
        Phase("close", close, tol=1.0, hold=5, timeout=8, group="grasp"),
        Phase("lift", lift, tol=0.02, timeout=20, max_step=0.03, noisy=False),
        Phase("transport", over_box, tol=0.02, timeout=40, max_step=0.025, group="place"),
        Phase("lower", into_box, tol=0.01, timeout=20, max_step=0.025, group="place"),
        Phase("release", release, tol=1.0, hold=4, timeout=6, group="place"),
        Phase("retreat", retreat, tol=0.02, timeout=1000, max_step=0.03, noisy=False),
    ]


class BoxExpert(WaypointExpert):
    """Teleoperation surrogate for Box, for any embodiment."""

    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: BoxConfig = BoxConfig()):
        super().__init__(box_phases(cfg), noise=noise, seed=seed)
