"""Scripted expert for Table: reach above the sponge → descend → close → lift (turning the sponge's long
side along x) → over the stain → press the sponge onto the table and wipe back and forth in strokes
along y, row after row over the stain, until the stain token's articulation (cleared fraction) reaches
the task's threshold → lift → carry the sponge back to where it was picked → lower → release → retreat.

Reads only the observation: token 0 = sponge, token 1 = stain (centre, half extent, cleared fraction);
sizes come from the task config. Where the sponge sits in the hand is measured from the tokens (sponge
minus wrist), as a teleoperator watching the sponge would correct for it.
"""

from __future__ import annotations

import numpy as np

from dgacrl import keys
from dgacrl.envs.tasks.table import TableConfig
from dgacrl.experts.interactions import StartMemo
from dgacrl.experts.waypoints import NoiseModel, Phase, WaypointExpert, grasp_yaw, token_pose

SPONGE_TOKEN, STAIN_TOKEN = 0, 1
ARTICULATION = -1  # last entry of an object token


def _wrist(obs: dict) -> np.ndarray:
    return np.asarray(obs[keys.WRIST][:3], dtype=np.float64)


def in_hand(obs: dict) -> np.ndarray:
    """xyz offset [3] of the sponge from the grasp point (zero if it is not near the hand)."""
    d = token_pose(obs, SPONGE_TOKEN)[0] - _wrist(obs)
    return d if np.linalg.norm(d) < 0.06 else np.zeros(3)


class WipePattern:
    """Waypoint fn of the wipe phase: strokes along y across the stain (the sponge pressed onto the
    table), one row per x, back and forth, lifting the sponge ``hop`` (m) to move to the next row (a
    grasped sponge pivots about the grasp axis if dragged along x); each pass shifts the rows by
    ``shift`` (m) so a second pass covers what a first one missed. The pattern is planned from the stain
    token's half extent and anchored at its position; it carries its own persistent offset (the
    teleoperator's misjudgement, set by ``reset``), so that the phase can end exactly where the wrist is
    once the stain token's articulation reaches ``done_fraction`` (or after ``passes`` passes)."""

    def __init__(self, cfg: TableConfig, memo: StartMemo, press: float = 0.0, hop: float = 0.012,
                 tol: float = 0.012, passes: int = 3, shift: float = 0.012, overlap: float = 0.6):
        self.cfg, self.memo = cfg, memo
        self.press, self.hop, self.tol, self.passes, self.shift = press, hop, tol, passes, shift
        self.overlap = overlap
        self.reset(np.zeros(3))

    def reset(self, offset: np.ndarray) -> None:
        self.offset = np.asarray(offset, dtype=np.float64)
        self.index = 0
        self._points: list[tuple[np.ndarray, bool]] | None = None

    def plan(self, stain_half: np.ndarray) -> list[tuple[np.ndarray, bool]]:
        """Sponge-centre waypoints (xy relative to the stain centre, lifted?) of all passes, in order,
        for a stain of half extent ``stain_half`` (x, y)."""
        hx = self.cfg.sponge_half[0]
        sx, sy = float(stain_half[0]), float(stain_half[1])
        # rows (sponge-centre x relative to the stain centre) so that consecutive footprints overlap
        span = max(0.0, 2 * sx - 2 * hx * self.overlap)
        n_rows = 1 + int(np.ceil(span / (2 * hx * self.overlap))) if span > 0 else 1
        rows0 = np.linspace(-span / 2, span / 2, n_rows)
        stroke = sy  # sponge centre sweeps y in [-sy, sy]: every patch centre passes under it
        out: list[tuple[np.ndarray, bool]] = []
        for k in range(self.passes):
            rows = rows0 + (self.shift if k % 2 else 0.0) * (1 if k % 4 < 2 else -1)
            for r, x in enumerate(rows if k % 2 == 0 else rows[::-1]):
                ys = (-stroke, stroke) if (r + k) % 2 == 0 else (stroke, -stroke)
                if out:  # hop over to the row's start
                    out += [(out[-1][0], True), (np.array([x, ys[0]]), True)]
                out += [(np.array([x, ys[0]]), False), (np.array([x, ys[1]]), False)]
        return out

    def points(self, obs: dict) -> list[tuple[np.ndarray, bool]]:
        """This episode's waypoints, planned from the stain token on first use."""
        if self._points is None:
            self._points = self.plan(np.asarray(obs[keys.TOKENS][STAIN_TOKEN][9:11], dtype=np.float64))
        return self._points

    def first(self, obs: dict) -> np.ndarray:
        return self.points(obs)[0][0]

    def height(self, lifted: bool = False) -> float:
        """Wrist z that puts the sponge's bottom ``press`` (m) below the table top (or ``hop`` above)."""
        base = float(self.memo.get("bottom_offset", self.cfg.sponge_half[2])) + self.offset[2]
        return base + (self.hop if lifted else -self.press)

    def _target(self, obs: dict) -> np.ndarray:
        stain, _ = token_pose(obs, STAIN_TOKEN)
        xy, lifted = self.points(obs)[self.index]
        return np.array([*(stain[:2] + xy + self.offset[:2] - in_hand(obs)[:2]), self.height(lifted)])

    def __call__(self, obs: dict):
        wrist = _wrist(obs)
        cleared = float(obs[keys.TOKENS][STAIN_TOKEN][ARTICULATION])
        pts = self.points(obs)
        if cleared >= self.done_fraction or self.index >= len(pts):
            return wrist, 0.0, 1.0  # done: stay (ends the phase)
        target = self._target(obs)
        lifted = pts[self.index][1]
        dist = np.linalg.norm(wrist - target) if lifted else np.linalg.norm(wrist[:2] - target[:2])
        if dist < self.tol:
            self.index += 1
            if self.index >= len(pts):
                return wrist, 0.0, 1.0
            target = self._target(obs)
        return target, 0.0, 1.0

    @property
    def done_fraction(self) -> float:
        return min(1.0, self.cfg.success_fraction + 0.05)


def table_phases(cfg: TableConfig, memo: StartMemo, wipe: WipePattern, hover: float = 0.1,
                 carry_height: float = 0.08, grasp_depth: float = 0.018) -> list[Phase]:
    """The waypoint phases of the Table expert (heights in metres above the table)."""
    hz = cfg.sponge_half[2]

    def start(obs):  # where the sponge was first seen: it goes back there
        return memo.start(obs, SPONGE_TOKEN)

    def above(obs):
        start(obs)
        p, yaw = token_pose(obs, SPONGE_TOKEN)
        return np.array([p[0], p[1], p[2] + hover]), grasp_yaw(yaw, np.pi), 0.0

    def at(obs):
        p, yaw = token_pose(obs, SPONGE_TOKEN)
        return np.array([p[0], p[1], p[2] + hz - grasp_depth]), grasp_yaw(yaw, np.pi), 0.0

    def close(obs):
        return at(obs)[0], None, 1.0

    def lift(obs):
        p, _ = token_pose(obs, SPONGE_TOKEN)
        return np.array([p[0], p[1], carry_height]), 0.0, 1.0

    def over_stain(obs):
        # remember how far the grasp point sits above the sponge's bottom (the sponge hangs still now)
        memo["bottom_offset"] = float(-in_hand(obs)[2] + hz) if np.any(in_hand(obs)) else hz
        stain, _ = token_pose(obs, STAIN_TOKEN)
        first = stain[:2] + wipe.first(obs) + wipe.offset[:2] - in_hand(obs)[:2]
        return np.array([*first, carry_height]), 0.0, 1.0

    def down(obs):
        stain, _ = token_pose(obs, STAIN_TOKEN)
        first = stain[:2] + wipe.first(obs) + wipe.offset[:2] - in_hand(obs)[:2]
        return np.array([*first, wipe.height()]), 0.0, 1.0

    def up(obs):
        return np.array([*_wrist(obs)[:2], carry_height]), 0.0, 1.0

    def back(obs):
        return np.array([*(start(obs)[:2] - in_hand(obs)[:2]), carry_height]), 0.0, 1.0

    def lower(obs):
        z = memo.get("bottom_offset", hz) + 0.006  # sponge bottom 6 mm above the table
        return np.array([*(start(obs)[:2] - in_hand(obs)[:2]), z]), 0.0, 1.0

    def release(obs):
        return lower(obs)[0], 0.0, 0.0

    def retreat(obs):
        return np.array([*start(obs)[:2], carry_height + 0.1]), 0.0, 0.0

    return [
        Phase("approach", above, tol=0.015, timeout=40, max_step=0.035, group="grasp", yaw_tol=0.15),
        Phase("descend", at, tol=0.006, timeout=20, max_step=0.02, group="grasp"),
        Phase("close", close, tol=1.0, hold=5, timeout=8, group="grasp"),
        Phase("lift", lift, tol=0.015, timeout=20, max_step=0.03, noisy=False, yaw_tol=0.2),
        Phase("to_stain", over_stain, tol=0.015, timeout=30, max_step=0.025, noisy=False),
        Phase("press", down, tol=0.006, timeout=15, max_step=0.015, noisy=False),
        Phase("wipe", wipe, tol=1e-6, timeout=120, max_step=0.02, noisy=False),
        Phase("raise", up, tol=0.015, timeout=15, max_step=0.03, noisy=False),
        Phase("carry_back", back, tol=0.02, timeout=40, max_step=0.03, group="place"),
        Phase("lower", lower, tol=0.008, timeout=20, max_step=0.02, group="place"),
        Phase("release", release, tol=1.0, hold=4, timeout=6, group="place"),
        Phase("retreat", retreat, tol=0.02, timeout=1000, max_step=0.03, noisy=False),
    ]


class TableExpert(WaypointExpert):
    """Teleoperation surrogate for Table, for any embodiment."""

    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: TableConfig = TableConfig(),
                 noise_model: NoiseModel = NoiseModel()):
        self.memo = StartMemo()
        self.wipe = WipePattern(cfg, self.memo)
        super().__init__(table_phases(cfg, self.memo, self.wipe), noise=noise, seed=seed,
                         noise_model=noise_model)

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.memo.clear()
        n, nm = self.noise, self.noise_model
        # the wipe pattern's persistent offset: std pos_std·noise in xy, a quarter of it in z
        self.wipe.reset(self.rng.normal(0.0, n * nm.pos_std, 3) * np.array([1.0, 1.0, 0.25]))
