"""Scripted experts for the atomic interactions of the suite scenes (``envs/tasks/suite_interactions.py``).

Each runs the matching part of its full task's expert (the same phase builders, so the human corpus shows
the same motions in the atomic and the full episodes) and then holds still until the task's success ends
the episode: the drawer push of Socks, a sock pick of Socks, the button press and the lid push of Kitchen,
the door opening of Microwave. Opening the shut drawer has no counterpart in Socks (its drawer starts
open): the fingers pinch the drawer's pull tab and pull.
"""

from __future__ import annotations

import numpy as np

from dgacrl import keys
from dgacrl.envs.tasks.kitchen import KitchenConfig
from dgacrl.envs.tasks.microwave import MicrowaveConfig
from dgacrl.envs.tasks.socks import SocksConfig
from dgacrl.envs.tasks.suite_interactions import OpenDrawerConfig, PickSockConfig
from dgacrl.experts.interactions import StartMemo, _MemoExpert
from dgacrl.experts.kitchen import close_lid_phases, press_button_phases
from dgacrl.experts.microwave import open_door_phases
from dgacrl.experts.socks import (
    DRAWER_TOKEN,
    SOCK_TOKENS,
    close_drawer_phases,
    opening,
    pick_sock_phases,
)
from dgacrl.experts.waypoints import Phase, WaypointExpert, token_pose


def hold_phase(phases: list[Phase]) -> Phase:
    """Stay at the last phase's waypoint until the episode ends (the task's success ends it)."""
    return Phase("hold", phases[-1].waypoint, tol=0.02, hold=1000, timeout=1000, noisy=False)


def open_drawer_phases(cfg: OpenDrawerConfig, memo: StartMemo, hover: float = 0.1, pinch_back: float = 0.02,
                       pinch_up: float = 0.012, margin: float = 0.03, speed: float = 0.012) -> list[Phase]:
    """Open hand above the drawer's pull tab → down beside it (fingers opening across the tab, along y),
    the grasp point ``pinch_back`` (m) behind the tab's front end and ``pinch_up`` above its bottom →
    pinch → pull towards the robot at ``speed`` (m per step) until the drawer is ``margin`` (m) past the
    success opening → let go and rise."""
    goal = cfg.open_fraction * cfg.drawer_travel + margin
    tx, _, tz = cfg.tab_center

    def tab(obs, z: float | None = None) -> np.ndarray:
        p, _ = token_pose(obs, DRAWER_TOKEN)  # the drawer's origin: the tray floor's underside
        pinch_z = p[2] + tz - cfg.tab_height / 2 + pinch_up
        return np.array([p[0] + tx - cfg.tab_length / 2 + pinch_back, p[1], pinch_z if z is None else z])

    def above(obs):
        return tab(obs, tab(obs)[2] + hover), 0.0, 0.0

    def down(obs):
        return tab(obs), 0.0, 0.0

    def pinch(obs):
        return tab(obs), 0.0, 1.0

    def pull(obs):
        if opening(obs, cfg) >= goal:  # far enough: stay where the hand is
            return np.asarray(obs[keys.WRIST][:3], dtype=np.float64), 0.0, 1.0
        start = memo.start(obs, DRAWER_TOKEN)
        grip = tab(obs)
        return np.array([start[0] + tx - cfg.tab_length / 2 + pinch_back - goal - 0.02, grip[1], grip[2]]), 0.0, 1.0

    def release(obs):
        return memo.wrist(obs, "release"), 0.0, 0.0

    def up(obs):
        return memo.wrist(obs, "release") + np.array([0.0, 0.0, 0.08]), 0.0, 0.0

    return [
        Phase("approach", above, tol=0.015, timeout=40, max_step=0.035, group="tab", yaw_tol=0.15),
        Phase("descend", down, tol=0.006, timeout=20, max_step=0.02, group="tab"),
        Phase("pinch", pinch, tol=1.0, hold=5, timeout=8, group="tab"),
        Phase("pull", pull, tol=0.01, timeout=40, max_step=speed, group="tab"),
        Phase("release", release, tol=1.0, hold=3, timeout=5, noisy=False),
        Phase("up", up, tol=0.02, timeout=1000, max_step=0.03, noisy=False),
    ]


class OpenDrawerExpert(_MemoExpert):
    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: OpenDrawerConfig = OpenDrawerConfig()):
        memo = StartMemo()
        super().__init__(open_drawer_phases(cfg, memo), memo, noise, seed)


class CloseDrawerExpert(WaypointExpert):
    """Socks' final push (``close_drawer_phases``)."""

    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: SocksConfig = SocksConfig()):
        super().__init__(close_drawer_phases(cfg), noise=noise, seed=seed)


class PickSockExpert(WaypointExpert):
    """Socks' first pick (sock 1, on the table or in the basket), then hold it up."""

    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: PickSockConfig = PickSockConfig()):
        phases = pick_sock_phases(SOCK_TOKENS[0], "1", cfg)
        super().__init__(phases + [hold_phase(phases)], noise=noise, seed=seed)


class PressButtonExpert(WaypointExpert):
    """Kitchen's button press (``press_button_phases``)."""

    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: KitchenConfig = KitchenConfig()):
        super().__init__(press_button_phases(cfg), noise=noise, seed=seed)


class CloseLidExpert(_MemoExpert):
    """Kitchen's lid push (``close_lid_phases``)."""

    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: KitchenConfig = KitchenConfig()):
        memo = StartMemo()
        super().__init__(close_lid_phases(cfg, memo), memo, noise, seed)


class OpenDoorExpert(_MemoExpert):
    """Microwave's door opening (``open_door_phases``: tab pull, then a push from the inner side)."""

    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: MicrowaveConfig = MicrowaveConfig()):
        memo = StartMemo()
        phases = open_door_phases(cfg, memo)
        super().__init__(phases + [hold_phase(phases)], memo, noise, seed)


#: task name -> expert class ``(noise, seed, cfg)``
SUITE_INTERACTION_EXPERTS = {"open_drawer": OpenDrawerExpert, "close_drawer": CloseDrawerExpert,
                             "pick_sock": PickSockExpert, "press_button": PressButtonExpert,
                             "close_lid": CloseLidExpert, "open_door": OpenDoorExpert}
