"""Scripted expert for Microwave: pinch the door's pull tab and swing the door open along its arc →
push it the rest of the way from its inner side → turn to a horizontal grasp (approach +x, fingers
opening along y) → slide in and grasp the drink → lift it a little, pull it out backwards → carry it
over the plate → lower, release, back away.

Reads only the observation: token 0 the microwave shell, 1 the door (articulation = angle /
``cfg.door_range``), 2 the pull tab, 3 the drink (its half-extent gives its size), 4 the plate; and the
wrist state. ``cfg`` supplies the fixed geometry (door width, thicknesses), not the episode's layout.
"""

from __future__ import annotations

import numpy as np

from dgacrl import keys
from dgacrl.envs.tasks.microwave import MicrowaveConfig
from dgacrl.experts.interactions import StartMemo, _MemoExpert
from dgacrl.experts.waypoints import Phase, token_pose

SHELL, DOOR, HANDLE, DRINK, PLATE = range(5)


def horizontal_rotation(yaw: float = 0.0) -> np.ndarray:
    """Grasp-frame rotation [3, 3] of a horizontal grasp: +z (approach) along world (cos yaw, sin yaw, 0),
    +x up, +y (finger opening) horizontal. (With +x up the Stretch's wrist roll housing sits above the
    table down to a grasp height of ~5 cm; with +x down it hits the table below ~10 cm.)"""
    c, s = np.cos(yaw), np.sin(yaw)
    z_axis = np.array([c, s, 0.0])
    x_axis = np.array([0.0, 0.0, 1.0])
    return np.stack([x_axis, np.cross(z_axis, x_axis), z_axis], axis=1)


class DoorGeometry:
    """The door's hinge and points on its panel, from the door and shell tokens of an observation."""

    def __init__(self, cfg: MicrowaveConfig):
        self.cfg = cfg

    def angle(self, obs: dict) -> float:
        """Hinge angle (rad) from the door token's articulation."""
        return float(obs[keys.TOKENS][DOOR][-1]) * self.cfg.door_range

    def hinge(self, obs: dict) -> np.ndarray:
        """Hinge axis position [2] (xy): the door centre minus half a door width along the panel."""
        p, yaw = token_pose(obs, DOOR)
        return p[:2] - self.cfg.door_width / 2 * np.array([-np.sin(yaw), np.cos(yaw)])

    def point(self, obs: dict, angle: float, along: float, normal: float) -> np.ndarray:
        """xy [2] of the point ``along`` m from the hinge along the panel and ``normal`` m off its
        mid-plane towards its inner face, with the door at hinge angle ``angle``."""
        yaw = token_pose(obs, SHELL)[1] + angle
        tangent, inner = np.array([-np.sin(yaw), np.cos(yaw)]), np.array([np.cos(yaw), np.sin(yaw)])
        return self.hinge(obs) + along * tangent + normal * inner

    def pinch_yaw(self, obs: dict, angle: float) -> float:
        """Top-down yaw with the fingers opening across the panel (along its normal)."""
        return token_pose(obs, SHELL)[1] + angle - np.pi / 2


def open_door_phases(cfg: MicrowaveConfig, memo: StartMemo, pull_to: float = 0.87, push_to: float = 1.75,
                     lead: float = 0.3, push_along: float = 0.14, hover: float = 0.07) -> list[Phase]:
    """(a) Pinch the pull tab and swing the door to ``pull_to`` (rad) → let go, rise → push it from its
    inner side towards ``push_to`` → back off; the wrist is commanded ``lead`` (rad) ahead of the door."""
    door = DoorGeometry(cfg)
    top = cfg.height
    tab_along = cfg.door_width + cfg.tab_width - 0.025  # the pinch point on the tab
    pinch_z = top - 0.035
    push_z = top - 0.045
    push_normal = cfg.door_thickness / 2 + 0.02

    # --- (a) open the door -------------------------------------------------------------------------
    def above_tab(obs):
        a = door.angle(obs)
        return np.array([*door.point(obs, a, tab_along, 0.0), top + hover]), door.pinch_yaw(obs, a), 0.0

    def at_tab(obs):
        a = door.angle(obs)
        return np.array([*door.point(obs, a, tab_along, 0.0), pinch_z]), door.pinch_yaw(obs, a), 0.0

    def pinch(obs):
        pos, yaw, _ = at_tab(obs)
        return pos, yaw, 1.0

    def pull(obs):
        a = min(door.angle(obs) + lead, pull_to)
        return np.array([*door.point(obs, a, tab_along, 0.0), pinch_z]), door.pinch_yaw(obs, a), 1.0

    def let_go(obs):
        return memo.wrist(obs, "let_go"), None, 0.0

    def rise(obs):
        return memo.wrist(obs, "let_go") + np.array([0.0, 0.0, hover + 0.035]), None, 0.0

    def above_inside(obs):
        a = door.angle(obs)
        xy = door.point(obs, a, push_along, push_normal + 0.03)
        return np.array([*xy, top + hover]), door.pinch_yaw(obs, a), 1.0

    def down_inside(obs):
        a = door.angle(obs)
        return np.array([*door.point(obs, a, push_along, push_normal + 0.01), push_z]), door.pinch_yaw(obs, a), 1.0

    def push(obs):
        a = min(door.angle(obs) + lead, push_to)
        return np.array([*door.point(obs, a, push_along, push_normal), push_z]), door.pinch_yaw(obs, a), 1.0

    def back_off(obs):
        a = door.angle(obs)
        return np.array([*door.point(obs, a, push_along, push_normal + 0.05), top + 0.02]), None, 1.0

    return [
        Phase("approach_tab", above_tab, tol=0.015, timeout=40, max_step=0.035, group="tab"),
        Phase("descend_tab", at_tab, tol=0.006, timeout=20, max_step=0.02, group="tab"),
        Phase("pinch", pinch, tol=1.0, hold=5, timeout=8, group="tab"),
        Phase("pull_door", pull, tol=0.015, timeout=50, max_step=0.02, group="tab"),
        Phase("let_go", let_go, tol=1.0, hold=3, timeout=5, noisy=False),
        Phase("rise", rise, tol=0.015, timeout=20, max_step=0.03, noisy=False),
        Phase("above_inside", above_inside, tol=0.015, timeout=30, max_step=0.03, group="push"),
        Phase("descend_inside", down_inside, tol=0.01, timeout=20, max_step=0.02, group="push"),
        Phase("push_door", push, tol=0.015, timeout=50, max_step=0.02, group="push"),
        Phase("back_off", back_off, tol=0.02, timeout=20, max_step=0.03, noisy=False),
    ]


def microwave_phases(cfg: MicrowaveConfig, memo: StartMemo, pull_to: float = 0.87, push_to: float = 1.75,
                     lead: float = 0.3, push_along: float = 0.14, hover: float = 0.07,
                     above_centre: float = 0.015, deep: float = 0.015) -> list[Phase]:
    """Waypoint phases; ``pull_to`` / ``push_to`` are the hinge angles (rad) the tab pull and the inner
    push aim for, ``lead`` (rad) how far ahead of the door's angle the wrist is commanded."""

    # --- (b)-(c) reach, grasp and take out the drink -----------------------------------------------
    def grasp_height(obs) -> float:
        """Grasp height (m) above the drink's bottom: above its centre of mass, so that a two-finger
        grip that lets it pivot hangs it upright, and >= 5 cm (a horizontal Stretch gripper lower than
        that hits the table with its wrist)."""
        hz = float(obs[keys.TOKENS][DRINK][11])
        return min(max(0.05, hz + above_centre), 2 * hz - 0.012)

    def drink_grasp(obs, back: float = 0.0, up: float = 0.0) -> np.ndarray:
        p, _ = token_pose(obs, DRINK)
        hz = float(obs[keys.TOKENS][DRINK][11])
        yaw = token_pose(obs, SHELL)[1]
        return np.array([p[0] - back * np.cos(yaw), p[1] - back * np.sin(yaw), p[2] - hz + grasp_height(obs) + up])

    def rot(obs):
        return horizontal_rotation(token_pose(obs, SHELL)[1])

    def pregrasp(obs):
        return drink_grasp(obs, back=0.13), rot(obs), 0.0

    def insert(obs):
        return drink_grasp(obs, back=-deep), rot(obs), 0.0

    def close(obs):
        return drink_grasp(obs, back=-deep), rot(obs), 1.0

    def lift(obs):
        return memo.wrist(obs, "lift") + np.array([0.0, 0.0, 0.02]), rot(obs), 1.0

    def extract(obs):
        start = memo.wrist(obs, "lift")
        front = token_pose(obs, SHELL)[0][0] - cfg.depth / 2
        return np.array([front - 0.1, start[1], start[2] + 0.02]), rot(obs), 1.0

    # --- (d) place on the plate --------------------------------------------------------------------
    def plate_spot(obs, up: float) -> np.ndarray:
        """Wrist target that puts the held drink's bottom ``up`` m above the plate, wherever the drink
        sits in the hand (it may slip a little)."""
        q, _ = token_pose(obs, PLATE)
        p, _ = token_pose(obs, DRINK)
        wrist = np.asarray(obs[keys.WRIST][:3], dtype=np.float64)
        hz = float(obs[keys.TOKENS][DRINK][11])
        in_hand = np.clip(wrist - p, -0.04, 0.04)  # the grasp point relative to the drink's centre
        bottom_to_wrist = hz + in_hand[2]
        return np.array([q[0] + in_hand[0], q[1] + in_hand[1],
                         q[2] + cfg.plate_thickness / 2 + bottom_to_wrist + up])

    def carry(obs):
        return plate_spot(obs, 0.03), rot(obs), 1.0

    def lower(obs):
        return plate_spot(obs, 0.006), rot(obs), 1.0

    def release(obs):
        return memo.wrist(obs, "release"), rot(obs), 0.0

    def centre(obs):  # the open fingers straddle the drink evenly before sliding back off it
        p, _ = token_pose(obs, DRINK)
        start = memo.wrist(obs, "release")
        return np.array([start[0], p[1], start[2]]), rot(obs), 0.0

    def withdraw(obs):
        p, _ = token_pose(obs, DRINK)
        yaw = token_pose(obs, SHELL)[1]
        start = memo.wrist(obs, "release")
        return np.array([p[0] - 0.12 * np.cos(yaw), p[1] - 0.12 * np.sin(yaw), start[2]]), rot(obs), 0.0

    def up(obs):
        return memo.wrist(obs, "up") + np.array([0.0, 0.0, 0.1]), rot(obs), 0.0

    return open_door_phases(cfg, memo, pull_to, push_to, lead, push_along, hover) + [
        Phase("pregrasp", pregrasp, tol=0.012, timeout=40, max_step=0.03, group="drink", yaw_tol=0.1),
        Phase("insert", insert, tol=0.008, timeout=30, max_step=0.015, group="drink"),
        Phase("close", close, tol=1.0, hold=5, timeout=8, group="drink"),
        Phase("lift", lift, tol=0.008, timeout=10, max_step=0.01, noisy=False),
        Phase("extract", extract, tol=0.015, timeout=30, max_step=0.02, noisy=False),
        Phase("carry", carry, tol=0.015, timeout=70, max_step=0.008, group="place"),
        Phase("lower", lower, tol=0.008, timeout=20, max_step=0.015, group="place"),
        Phase("release", release, tol=1.0, hold=4, timeout=6, group="place"),
        Phase("centre", centre, tol=0.004, timeout=4, max_step=0.01, noisy=False),
        Phase("withdraw", withdraw, tol=0.015, timeout=20, max_step=0.02, noisy=False),
        Phase("up", up, tol=0.02, timeout=1000, max_step=0.03, noisy=False),
    ]


class MicrowaveExpert(_MemoExpert):
    """Teleoperation surrogate for Microwave, for any embodiment (Stretch, hand)."""

    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: MicrowaveConfig = MicrowaveConfig()):
        memo = StartMemo()
        super().__init__(microwave_phases(cfg, memo), memo, noise, seed)
