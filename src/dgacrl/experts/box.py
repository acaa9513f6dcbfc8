"""Scripted expert for Box: reach above the object → descend → close → lift → carry over the box →
lower → open → retreat. Reads object token 0 (the object) and token 1 (the box) of the observation.

The pick half (``pick_phases``) and the place half (``place_phases``) are shared with the atomic
interactions' experts (``experts/interactions.py``)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dgacrl.envs.tasks.box import BoxConfig
from dgacrl.experts.waypoints import Phase, WaypointExpert, grasp_yaw, token_pose

#: place target: observation -> xyz [3] of the spot to place the object on (e.g. the box's floor origin)
TargetFn = Callable[[dict], np.ndarray]


def pick_phases(hover: float = 0.1, carry_height: float = 0.2) -> list[Phase]:
    """Approach above the object (token 0) → descend → close → lift to ``carry_height`` (m)."""

    def above_object(obs):
        p, yaw = token_pose(obs, 0)
        return np.array([p[0], p[1], p[2] + hover]), grasp_yaw(yaw), 0.0

    def at_object(obs):
        p, yaw = token_pose(obs, 0)
        return np.array([p[0], p[1], p[2]]), grasp_yaw(yaw), 0.0

    def close(obs):
        pos, yaw, _ = at_object(obs)
        return pos, None, 1.0

    def lift(obs):
        p, _ = token_pose(obs, 0)
        return np.array([p[0], p[1], carry_height]), None, 1.0

    return [
        Phase("approach", above_object, tol=0.015, timeout=40, max_step=0.035, group="grasp"),
        Phase("descend", at_object, tol=0.006, timeout=20, max_step=0.02, group="grasp"),
        Phase("close", close, tol=1.0, hold=5, timeout=8, group="grasp"),
        Phase("lift", lift, tol=0.02, timeout=20, max_step=0.03, noisy=False),
    ]


def place_phases(target: TargetFn, release_z: float, carry_height: float = 0.2) -> list[Phase]:
    """Carry the held object over ``target(obs)`` at ``carry_height`` → lower until the grasp point is
    ``release_z`` (m) above the target → open → retreat upwards."""

    def over(obs):
        t = target(obs)
        return np.array([t[0], t[1], carry_height]), None, 1.0

    def lower(obs):
        t = target(obs)
        return np.array([t[0], t[1], t[2] + release_z]), None, 1.0

    def release(obs):
        pos, _, _ = lower(obs)
        return pos, None, 0.0

    def retreat(obs):
        t = target(obs)
        return np.array([t[0], t[1], carry_height + 0.05]), None, 0.0

    return [
        Phase("transport", over, tol=0.02, timeout=40, max_step=0.025, group="place"),
        Phase("lower", lower, tol=0.01, timeout=20, max_step=0.025, group="place"),
        Phase("release", release, tol=1.0, hold=4, timeout=6, group="place"),
        Phase("retreat", retreat, tol=0.02, timeout=1000, max_step=0.03, noisy=False),
    ]


def box_phases(cfg: BoxConfig = BoxConfig(), hover: float = 0.1, carry_height: float = 0.2) -> list[Phase]:
    """The waypoint phases of the Box expert (heights in metres above the table)."""

    release_z = cfg.box_wall + cfg.object_half + 0.025  # object centre ~2.5 cm above the box floor

    def box(obs):  # the box body's origin is at the bottom of its floor
        return token_pose(obs, 1)[0]

    return pick_phases(hover, carry_height) + place_phases(box, release_z, carry_height)


class BoxExpert(WaypointExpert):
    """Teleoperation surrogate for Box, for any embodiment."""

    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: BoxConfig = BoxConfig()):
        super().__init__(box_phases(cfg), noise=noise, seed=seed)
