"""Scripted expert for Kitchen: press the cooker's button from above with the closed fingers → rise
while the lid springs open → top-down pick of the vegetable from the pan or the sink → carry it over the
cooker → release it above the rim → go behind the standing lid and push it forward along its arc until
it falls shut → back away.

Reads only the observation: tokens 0 cooker, 1 lid (articulation = angle / ``cfg.lid_range``), 2 button
(articulation = pressed fraction), 3 stove, 4 pan, 5 sink, 6 vegetable (its half-extent gives its size
and its orientation the grasp yaw); and the wrist state. ``cfg`` supplies fixed sizes only.
"""

from __future__ import annotations

import numpy as np

from dgacrl import keys
from dgacrl.envs.tasks.kitchen import KitchenConfig
from dgacrl.experts.interactions import StartMemo, _MemoExpert
from dgacrl.experts.waypoints import Phase, grasp_yaw, token_pose
from dgacrl.geometry import matrix_from_rot6d_np

COOKER, LID, BUTTON, STOVE, PAN, SINK, VEGETABLE = range(7)


class LidGeometry:
    """Hinge and points on the lid's top face from the cooker and lid tokens."""

    def __init__(self, cfg: KitchenConfig):
        self.cfg = cfg

    def angle(self, obs: dict) -> float:
        return float(obs[keys.TOKENS][LID][-1]) * self.cfg.lid_range

    def hinge(self, obs: dict) -> np.ndarray:
        """Hinge axis point [3]: the lid's back edge at mid-thickness (lid frame x = +half width)."""
        tok = np.asarray(obs[keys.TOKENS][LID], dtype=np.float64)
        return tok[0:3] + matrix_from_rot6d_np(tok[3:9]) @ np.array([self.cfg.cooker_half, 0.0, 0.0])

    def point(self, obs: dict, angle: float, along: float, out: float) -> np.ndarray:
        """World point [3] ``along`` m in front of the hinge on the lid's mid-plane and ``out`` m off it
        (outwards, away from the pot), with the lid at hinge angle ``angle``."""
        yaw = token_pose(obs, COOKER)[1]
        c, s = np.cos(angle), np.sin(angle)
        local = np.array([-along * c + out * s, 0.0, along * s + out * c])  # R_y(angle) @ (-along, 0, out)
        cy, sy = np.cos(yaw), np.sin(yaw)
        return self.hinge(obs) + np.array([cy * local[0], sy * local[0], local[2]])


def press_button_phases(cfg: KitchenConfig, hover: float = 0.1) -> list[Phase]:
    """(a) Closed fingers above the button → press it down until it is home → rise (slowly, until the
    released lid stands open)."""
    lid = LidGeometry(cfg)

    def button_top(obs) -> np.ndarray:
        p, _ = token_pose(obs, BUTTON)
        return p + np.array([0.0, 0.0, cfg.button_half / 2])

    def above_button(obs):
        return button_top(obs) + np.array([0.0, 0.0, 0.06]), token_pose(obs, COOKER)[1], 1.0

    def press(obs):
        if float(obs[keys.TOKENS][BUTTON][-1]) >= 0.9:  # pressed home: stop where the hand is
            return np.asarray(obs[keys.WRIST][:3], dtype=np.float64), None, 1.0
        # aim well below the button: where the fingertips end below the grasp point differs by hand
        return button_top(obs) - np.array([0.0, 0.0, cfg.button_travel + 0.03]), None, 1.0

    def rise(obs):
        top = button_top(obs) + np.array([0.0, 0.0, hover + 0.05])
        if lid.angle(obs) < cfg.open_angle:  # wait (slowly rising) until the lid stands open
            top[2] += 0.05
        return top, None, 1.0

    return [
        Phase("above_button", above_button, tol=0.012, timeout=40, max_step=0.035, group="button"),
        Phase("press", press, tol=0.006, timeout=25, max_step=0.012, group="button"),
        Phase("rise", rise, tol=0.015, timeout=20, max_step=0.03, noisy=False),
    ]


def close_lid_phases(cfg: KitchenConfig, memo: StartMemo, push_along: float = 0.13,
                     lead: float = 0.3) -> list[Phase]:
    """(f) Closed fingers behind the standing lid, ``push_along`` (m from the hinge) → push it forward
    along its arc, commanded ``lead`` (rad) ahead of its angle, until it falls shut → back away."""
    lid = LidGeometry(cfg)
    push_out = cfg.lid_thickness / 2 + 0.022

    # --- (f) close the lid -------------------------------------------------------------------------
    def top_edge_z(obs) -> float:
        return float(lid.point(obs, lid.angle(obs), 2 * cfg.cooker_half, push_out)[2])

    def behind_lid(obs):
        p = lid.point(obs, lid.angle(obs), push_along, push_out + 0.03)
        return np.array([p[0], p[1], top_edge_z(obs) + 0.06]), token_pose(obs, COOKER)[1], 1.0

    def down_behind(obs):
        p = lid.point(obs, lid.angle(obs), push_along, push_out + 0.01)
        return p, token_pose(obs, COOKER)[1], 1.0

    def push(obs):
        a = max(lid.angle(obs) - lead, 0.0)
        return lid.point(obs, a, push_along, push_out), token_pose(obs, COOKER)[1], 1.0

    def leave(obs):
        p = memo.wrist(obs, "leave")
        return np.array([p[0] - 0.05, p[1], p[2] + 0.1]), None, 1.0

    return [
        Phase("behind_lid", behind_lid, tol=0.015, timeout=40, max_step=0.03, group="lid"),
        Phase("down_behind", down_behind, tol=0.01, timeout=20, max_step=0.02, group="lid"),
        Phase("push_lid", push, tol=0.015, timeout=60, max_step=0.02, group="lid"),
        Phase("leave", leave, tol=0.02, timeout=1000, max_step=0.03, noisy=False),
    ]


def kitchen_phases(cfg: KitchenConfig, memo: StartMemo, hover: float = 0.1, carry_height: float = 0.21,
                   push_along: float = 0.13, lead: float = 0.3, pre_close: float = 0.2,
                   below_centre: float = 0.01, floor_clearance: float = 0.012,
                   drop_front: float = 0.03) -> list[Phase]:
    """Waypoint phases. ``push_along`` (m from the hinge) is where the fingers push the lid, ``lead``
    (rad) how far ahead of the lid's angle they are commanded, ``pre_close`` the closure with which
    the fingers approach the vegetable (narrow enough to stay clear of the pan's and sink's walls)."""

    # --- (b)-(c) reach and grasp the vegetable -----------------------------------------------------
    def veg_yaw(obs) -> float:
        """Fingers across the vegetable: a capsule's axis is its body x (grasp x along it); a box is
        grasped across any face pair, a sphere at any yaw."""
        _, yaw = token_pose(obs, VEGETABLE)
        half = obs[keys.TOKENS][VEGETABLE][9:12]
        if abs(half[0] - half[1]) < 1e-6 and abs(half[1] - half[2]) < 1e-6:  # sphere
            return 0.0
        return grasp_yaw(yaw, symmetry=np.pi if half[0] > half[1] + 1e-6 else np.pi / 2)

    def veg(obs) -> np.ndarray:
        return token_pose(obs, VEGETABLE)[0]

    def above_veg(obs):
        return veg(obs) + np.array([0.0, 0.0, hover]), veg_yaw(obs), pre_close

    def grasp_point(obs) -> np.ndarray:
        """A little below the centre (fingertips under the equator of a round vegetable cradle it
        instead of squeezing it out), but not into the floor."""
        p = veg(obs)
        hz = float(obs[keys.TOKENS][VEGETABLE][11])
        return np.array([p[0], p[1], max(p[2] - below_centre, p[2] - hz + floor_clearance)])

    def at_veg(obs):
        return grasp_point(obs), veg_yaw(obs), pre_close

    def close(obs):
        return grasp_point(obs), None, 1.0

    def lift(obs):
        p = memo.wrist(obs, "lift")
        return np.array([p[0], p[1], carry_height]), None, 1.0

    # --- (d)-(e) transport and place ---------------------------------------------------------------
    def cooker_spot(obs, z: float) -> np.ndarray:
        """Over the pot, ``drop_front`` m in front of its centre (away from the standing lid)."""
        p, yaw = token_pose(obs, COOKER)
        return np.array([p[0] - drop_front * np.cos(yaw), p[1] - drop_front * np.sin(yaw), z])

    def toward_front(obs):  # first come forward, so the hand passes in front of the standing lid
        p = memo.wrist(obs, "toward_front")
        spot = cooker_spot(obs, carry_height)
        return np.array([min(p[0], spot[0]), p[1], carry_height]), None, 1.0

    def carry(obs):
        return cooker_spot(obs, carry_height), None, 1.0

    def lower(obs):
        hz = float(obs[keys.TOKENS][VEGETABLE][11])
        return cooker_spot(obs, cfg.cooker_height + hz + 0.025), None, 1.0

    def release(obs):
        return memo.wrist(obs, "release"), None, 0.0

    def up(obs):
        p = memo.wrist(obs, "release")
        return np.array([p[0], p[1], carry_height + 0.05]), None, 0.0

    return press_button_phases(cfg, hover) + [
        Phase("above_vegetable", above_veg, tol=0.015, timeout=40, max_step=0.035, group="grasp", yaw_tol=0.15),
        Phase("descend", at_veg, tol=0.006, timeout=20, max_step=0.02, group="grasp"),
        Phase("close", close, tol=1.0, hold=5, timeout=8, group="grasp"),
        Phase("lift", lift, tol=0.02, timeout=20, max_step=0.02, noisy=False),
        Phase("toward_front", toward_front, tol=0.02, timeout=15, max_step=0.015, noisy=False),
        Phase("carry", carry, tol=0.02, timeout=50, max_step=0.015, group="place"),
        Phase("lower", lower, tol=0.01, timeout=20, max_step=0.02, group="place"),
        Phase("release", release, tol=1.0, hold=4, timeout=6, noisy=False),
        Phase("up", up, tol=0.02, timeout=15, max_step=0.03, noisy=False),
    ] + close_lid_phases(cfg, memo, push_along, lead)


class KitchenExpert(_MemoExpert):
    """Teleoperation surrogate for Kitchen, for any embodiment (Stretch, hand)."""

    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: KitchenConfig = KitchenConfig()):
        memo = StartMemo()
        super().__init__(kitchen_phases(cfg, memo), memo, noise, seed)
