"""Scripted expert for Socks: for each sock (token 1, then token 2) reach above it (fingers pre-closed over
the basket) → descend → close →
lift → carry over its slot in the open drawer (yaw 0: the sock's long side along the tray) → lower
until the fingertips clear the front panel → open (the sock drops in) → retreat; then close the hand,
go down in front of the drawer's front panel and push it shut along +x → back off.

Reads only the observation: token 0 = drawer (position of its tray origin, articulation = opening over
the travel), tokens 1, 2 = socks; sizes come from the task config, like the Box expert's wall height.
"""

from __future__ import annotations

import numpy as np

from dgacrl import keys
from dgacrl.envs.tasks.socks import SocksConfig
from dgacrl.experts.waypoints import Phase, WaypointExpert, grasp_yaw, token_pose

DRAWER_TOKEN, SOCK_TOKENS = 0, (1, 2)
ARTICULATION = -1  # last entry of an object token


def opening(obs: dict, cfg: SocksConfig) -> float:
    """The drawer's opening (m) from its token's articulation."""
    return float(obs[keys.TOKENS][DRAWER_TOKEN][ARTICULATION]) * cfg.drawer_travel


def pick_sock_phases(token: int, tag: str, cfg: SocksConfig, hover: float = 0.1, carry_height: float = 0.15,
                     grasp_dz: float = 0.003, basket_closure: float = 0.25, raised: float = 0.004) -> list[Phase]:
    """Above sock ``token`` → down to ``grasp_dz`` (m) above its centre → close → lift. A sock lying
    ``raised`` (m) or more above a table sock's height (on the basket's floor) is approached with the
    fingers pre-closed to ``basket_closure``, so that the open fingertips (the Stretch's reach 9 cm from
    the grasp axis) stay clear of the basket's walls."""

    def preshape(p) -> float:
        return basket_closure if p[2] > cfg.sock_half[2] + raised else 0.0

    def above(obs):
        p, yaw = token_pose(obs, token)
        return np.array([p[0], p[1], p[2] + hover]), grasp_yaw(yaw, np.pi), preshape(p)

    def at(obs):
        p, yaw = token_pose(obs, token)
        return np.array([p[0], p[1], p[2] + grasp_dz]), grasp_yaw(yaw, np.pi), preshape(p)

    def close(obs):
        return at(obs)[0], None, 1.0

    def lift(obs):
        p, _ = token_pose(obs, token)
        return np.array([p[0], p[1], carry_height]), None, 1.0

    group = f"grasp_{tag}"
    return [
        Phase(f"approach_{tag}", above, tol=0.015, timeout=40, max_step=0.035, group=group, yaw_tol=0.15),
        Phase(f"descend_{tag}", at, tol=0.006, timeout=20, max_step=0.02, group=group),
        Phase(f"close_{tag}", close, tol=1.0, hold=5, timeout=8, group=group),
        Phase(f"lift_{tag}", lift, tol=0.02, timeout=20, max_step=0.03, noisy=False),
    ]


def place_sock_phases(token: int, slot_y: float, tag: str, cfg: SocksConfig, carry_height: float = 0.15,
                      clearance: float = 0.025) -> list[Phase]:
    """Carry the held sock ``token`` so that it hangs over the drawer slot at local ``slot_y`` (m) →
    lower until the grasp point is ``clearance`` (m) above the front panel's top → open → retreat up.
    The wrist target is corrected by where the sock sits in the hand (its token minus the wrist, xy),
    as a teleoperator watching the sock would."""
    release_z = cfg.drawer_lift + cfg.drawer_face_height + clearance

    def slot(obs):
        p, _ = token_pose(obs, DRAWER_TOKEN)
        in_hand = token_pose(obs, token)[0][:2] - np.asarray(obs[keys.WRIST][:2], dtype=np.float64)
        if np.linalg.norm(in_hand) > 0.05:  # not in the hand (dropped): aim the wrist at the slot
            in_hand = np.zeros(2)
        return np.array([p[0], p[1] + slot_y]) - in_hand

    def over(obs):
        return np.array([*slot(obs), carry_height]), 0.0, 1.0

    def lower(obs):
        return np.array([*slot(obs), release_z]), 0.0, 1.0

    def release(obs):
        return lower(obs)[0], 0.0, 0.0

    def retreat(obs):
        p, _ = token_pose(obs, DRAWER_TOKEN)
        return np.array([p[0], p[1] + slot_y, carry_height + 0.03]), 0.0, 0.0

    group = f"place_{tag}"
    return [
        Phase(f"transport_{tag}", over, tol=0.02, timeout=40, max_step=0.025, group=group, yaw_tol=0.2),
        Phase(f"lower_{tag}", lower, tol=0.012, timeout=20, max_step=0.025, group=group),
        Phase(f"release_{tag}", release, tol=1.0, hold=4, timeout=6, group=group),
        Phase(f"retreat_{tag}", retreat, tol=0.03, timeout=15, max_step=0.035, noisy=False),
    ]


def close_drawer_phases(cfg: SocksConfig, standoff: float = 0.06, push_z: float = 0.032,
                        lead: float = 0.04, speed: float = 0.015) -> list[Phase]:
    """Closed hand above a point ``standoff`` (m) in front of the drawer's front panel → down to
    ``push_z`` → push along +x, aiming ``lead`` past the shut position, until the drawer is closed →
    back off and up."""

    def face_x(obs):
        return token_pose(obs, DRAWER_TOKEN)[0][0] + cfg.face_offset

    def front(obs, z):
        p, _ = token_pose(obs, DRAWER_TOKEN)
        return np.array([face_x(obs) - standoff, p[1], z])

    def above(obs):
        return front(obs, 0.12), 0.0, 1.0

    def down(obs):
        return front(obs, push_z), 0.0, 1.0

    def push(obs):
        wrist = np.asarray(obs[keys.WRIST][:3], dtype=np.float64)
        if opening(obs, cfg) <= cfg.closed_tol / 2:  # shut: stay
            return wrist, 0.0, 1.0
        shut_face = face_x(obs) + opening(obs, cfg)
        return np.array([shut_face + lead, front(obs, push_z)[1], push_z]), 0.0, 1.0

    def back_off(obs):
        return np.array([face_x(obs) - standoff, 0.0, 0.15]), 0.0, 1.0

    return [
        Phase("close_approach", above, tol=0.02, timeout=40, max_step=0.035, group="close", yaw_tol=0.2),
        Phase("close_descend", down, tol=0.008, timeout=20, max_step=0.025, group="close"),
        Phase("push", push, tol=0.01, timeout=40, max_step=speed, group="close"),
        Phase("back_off", back_off, tol=0.02, timeout=1000, max_step=0.03, noisy=False),
    ]


def socks_phases(cfg: SocksConfig = SocksConfig()) -> list[Phase]:
    """Both picks and places (sock 1 into the slot at −y, sock 2 at +y), then the push."""
    slot = cfg.drawer_inner_half[1] - cfg.sock_half[1] - 0.02
    return (pick_sock_phases(SOCK_TOKENS[0], "1", cfg) + place_sock_phases(SOCK_TOKENS[0], -slot, "1", cfg)
            + pick_sock_phases(SOCK_TOKENS[1], "2", cfg) + place_sock_phases(SOCK_TOKENS[1], slot, "2", cfg)
            + close_drawer_phases(cfg))


class SocksExpert(WaypointExpert):
    """Teleoperation surrogate for Socks, for any embodiment."""

    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: SocksConfig = SocksConfig()):
        super().__init__(socks_phases(cfg), noise=noise, seed=seed)
