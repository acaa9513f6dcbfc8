"""Scripted experts for the atomic interactions (``envs/tasks/interactions.py``).

Like the Box expert they read only the observation (object token 0 = cube, token 1 = box; wrist state)
plus the instruction parameters of the task config (direction, region), so one expert drives every
embodiment. Pushes use the fingers as a paddle held across the push direction, at the height of the
pushed object's centre; picks reuse the Box expert's pick and place halves.
"""

from __future__ import annotations

import numpy as np

from dgacrl import keys
from dgacrl.envs.tasks.interactions import DIRECTIONS, REGIONS, LiftConfig, MoveConfig, PushBoxConfig, PushConfig
from dgacrl.experts.box import pick_phases, place_phases
from dgacrl.experts.waypoints import Phase, WaypointExpert, grasp_yaw, token_pose


class StartMemo(dict):
    """Per-episode memory of poses seen when a phase starts (cleared by the expert's ``reset``)."""

    def start(self, obs: dict, token: int) -> np.ndarray:
        """Position [3] of object token ``token`` when first asked for in this episode."""
        if token not in self:
            self[token] = token_pose(obs, token)[0]
        return self[token]

    def wrist(self, obs: dict, key: str) -> np.ndarray:
        """Measured wrist position [3] when ``key`` was first asked for in this episode."""
        if key not in self:
            self[key] = np.asarray(obs[keys.WRIST][:3], dtype=np.float64)
        return self[key]


def push_phases(direction: str, token: int, memo: StartMemo, extent: float, distance: float, height: float,
                closure: float, hover: float = 0.1, standoff: float = 0.04, paddle: float = 0.012,
                lead: float = 0.08, speed: float = 0.012) -> list[Phase]:
    """Push token ``token`` by ``distance`` (m) along ``direction``: above a point ``extent + standoff``
    behind its start → descend to ``height`` (m, world) → push at ``speed`` (m per step), aiming
    ``lead`` beyond the end (a compliant hand lags behind its command), until the object moved
    ``distance`` → back off and up."""
    d = np.array([*DIRECTIONS[direction], 0.0])
    yaw = grasp_yaw(float(np.arctan2(d[1], d[0])), symmetry=np.pi)  # fingers open across d

    def behind(obs, z):
        p = memo.start(obs, token) - d * (extent + standoff)
        return np.array([p[0], p[1], z])

    def above(obs):
        return behind(obs, height + hover), yaw, closure

    def down(obs):
        return behind(obs, height), yaw, closure

    def push(obs):
        p0 = memo.start(obs, token)
        if (token_pose(obs, token)[0] - p0) @ d >= distance:  # pushed far enough: stop where the hand is
            return np.asarray(obs[keys.WRIST][:3], dtype=np.float64), yaw, closure
        p = p0 + d * (distance + lead - extent - paddle)
        return np.array([p[0], p[1], height]), yaw, closure

    def retreat(obs):
        return memo.wrist(obs, "retreat") - d * 0.03 + np.array([0.0, 0.0, hover]), yaw, closure

    return [
        Phase("approach", above, tol=0.015, timeout=40, max_step=0.035, group="contact"),
        Phase("descend", down, tol=0.008, timeout=20, max_step=0.02, group="contact"),
        Phase("push", push, tol=0.01, timeout=40, max_step=speed, group="contact"),
        Phase("retreat", retreat, tol=0.02, timeout=1000, max_step=0.03, noisy=False),
    ]


class _MemoExpert(WaypointExpert):
    """A waypoint expert whose phases remember start poses (``self.memo``) for one episode."""

    def __init__(self, phases: list[Phase], memo: StartMemo, noise: float, seed: int | None):
        self.memo = memo
        super().__init__(phases, noise=noise, seed=seed)

    def reset(self, seed: int | None = None) -> None:
        self.memo.clear()
        super().reset(seed)


class PushExpert(_MemoExpert):
    """Push the cube along ``cfg.direction`` with the closed fingers."""

    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: PushConfig = PushConfig()):
        memo = StartMemo()
        # the grasp point a little above the cube's centre: a Panda's fingertips reach 2.3 cm below it
        phases = push_phases(cfg.direction, 0, memo, extent=cfg.object_half, distance=cfg.distance,
                             height=cfg.object_half + 0.006, closure=1.0)
        super().__init__(phases, memo, noise, seed)


class PushBoxExpert(_MemoExpert):
    """Push the box along ``cfg.direction`` with the open fingers spread across it (two contacts)."""

    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: PushBoxConfig = PushBoxConfig()):
        memo = StartMemo()
        # the box's yaw (≤ cfg.box_yaw) makes a corner stick out up to half·(cos + sin) from its centre
        extent = (cfg.box_inner_half + cfg.box_wall) * (np.cos(cfg.box_yaw) + np.sin(cfg.box_yaw))
        phases = push_phases(cfg.direction, 1, memo, extent=extent, distance=cfg.distance,
                             height=cfg.box_height / 2, closure=0.0, hover=0.12)
        super().__init__(phases, memo, noise, seed)


def lift_phases(cfg: LiftConfig = LiftConfig(), hover: float = 0.1, margin: float = 0.05) -> list[Phase]:
    """Pick the cube, lift it ``margin`` (m) above the required height and hold it there (until the
    task's success ends the episode)."""
    phases = pick_phases(hover, cfg.object_half + cfg.height + margin)
    return phases + [Phase("hold", phases[-1].waypoint, tol=0.02, hold=1000, timeout=1000, noisy=False)]


def move_phases(cfg: MoveConfig = MoveConfig(), hover: float = 0.1, carry_height: float = 0.15) -> list[Phase]:
    """Pick the cube, carry it over the region centre, lower it to ~1 cm above the table, release."""
    target = np.array([*REGIONS[cfg.region], 0.0])
    return pick_phases(hover, carry_height) + place_phases(lambda obs: target, cfg.object_half + 0.01,
                                                           carry_height)


class LiftExpert(WaypointExpert):
    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: LiftConfig = LiftConfig()):
        super().__init__(lift_phases(cfg), noise=noise, seed=seed)


class MoveExpert(WaypointExpert):
    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: MoveConfig = MoveConfig()):
        super().__init__(move_phases(cfg), noise=noise, seed=seed)
