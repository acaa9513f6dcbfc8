"""Stretch task "Table" (paper Appendix, "Manipulation Tasks for Hello Robot Stretch 3").

Initial state: a sponge on either the left or the right side of the table; a visible stain near the
centre of the tabletop.
Subgoals: (a) reach toward the sponge; (b) grasp it; (c) move it to the stained region; (d) wipe until
the stain is removed; (e) place the sponge back on the counter.
Success: the stain is sufficiently removed (≥ ``success_fraction`` of it) and, after that, the sponge
has been put back down: released, resting flat on the table, outside the stain region.

The stain is a grid of flat patches: visual-only geoms (``contype = conaffinity = 0``) of one static body
(moved per episode through ``model.body_pos``). ``after_step`` clears every patch whose centre lies
under the sponge while the sponge's bottom is within ``clear_height`` of the table top, and makes it
transparent (``model.geom_rgba``); the cleared fraction is the stain token's articulation.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dgacrl.envs.embodiments.base import Embodiment
from dgacrl.envs.props import Prop
from dgacrl.envs.tasks.base import Task, TaskConfig, TaskStatus, in_contact, set_free_pose

PREFIX = "table/"
SPONGE = PREFIX + "sponge"
STAIN = PREFIX + "stain"
STAIN_RGBA = (0.35, 0.22, 0.08, 1.0)
TABLE_GEOM = "table"  # the scene's table-top geom (envs/scene.py)


@dataclass(frozen=True)
class TableConfig(TaskConfig):
    """Sizes (m, kg), the wiping rule and the randomization ranges of the Table task."""

    sponge_half: tuple[float, float, float] = (0.045, 0.025, 0.02)  # 9 × 5 × 4 cm
    sponge_mass: float = 0.04
    stain_grid: tuple[int, int] = (4, 4)  # patches along x, y
    patch_size: float = 0.03  # m, side of one square patch
    stain_x_range: tuple[float, float] = (0.29, 0.35)  # stain centre ("near the centre" of the reach)
    stain_y_range: tuple[float, float] = (-0.03, 0.03)
    sponge_x_range: tuple[float, float] = (0.2, 0.42)
    sponge_abs_y_range: tuple[float, float] = (0.16, 0.25)  # |y|; the side (left +y / right −y) is random
    sponge_yaw: float = 0.4  # sponge yaw ~ U(-a, a)
    clear_height: float = 0.004  # m: a patch is wiped while the sponge's bottom is this close to the table
    success_fraction: float = 0.9  # share of patches that must be wiped
    table_friction: float = 0.3  # sliding friction between the (wet) sponge and the table top
    #: m between the sponge's centre and the stain's rectangle for "placed back outside the stain"
    place_clearance: float = 0.03
    rest_speed: float = 0.05  # m/s
    reach_distance: float = 0.06  # m between the grasp point and the sponge centre for "reached"

    def __post_init__(self) -> None:
        super().__post_init__()
        if min(self.sponge_half) <= 0 or self.sponge_mass <= 0:
            raise ValueError(f"Got {self.sponge_half=} and {self.sponge_mass=}; sizes and mass must be > 0.")
        if min(self.stain_grid) < 1 or self.patch_size <= 0:
            raise ValueError(f"Got {self.stain_grid=} and {self.patch_size=}; need >= 1 patch per side "
                             "and a positive patch size.")
        if self.table_friction < 0:
            raise ValueError(f"table_friction must be >= 0, got {self.table_friction=}.")
        if not 0.0 < self.success_fraction <= 1.0:
            raise ValueError(f"success_fraction must be in (0, 1], got {self.success_fraction=}.")
        if not 0.0 < self.clear_height < self.sponge_half[2]:
            raise ValueError(f"Got {self.clear_height=}; it must be > 0 and below the sponge's half "
                             f"height {self.sponge_half[2]} (a sponge lying on the table).")
        for name in ("stain_x_range", "stain_y_range", "sponge_x_range", "sponge_abs_y_range"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name} must be (lo, hi) with lo <= hi, got {name}={(lo, hi)}.")
        if self.sponge_abs_y_range[0] < 0:
            raise ValueError(f"sponge_abs_y_range holds |y| values, got {self.sponge_abs_y_range=}.")
        if self.rest_speed <= 0 or self.reach_distance <= 0 or self.place_clearance < 0:
            raise ValueError(f"Need rest_speed > 0, reach_distance > 0 and place_clearance >= 0; got "
                             f"{self.rest_speed=}, {self.reach_distance=}, {self.place_clearance=}.")

    @property
    def stain_half(self) -> tuple[float, float]:
        """Half extent (x, y) of the stain's rectangle."""
        return self.stain_grid[0] * self.patch_size / 2, self.stain_grid[1] * self.patch_size / 2


class TableTask(Task):
    """Wipe the stain with the sponge, then put the sponge back. Props: sponge, stain."""

    name = "table"
    instruction = "wipe the stain off the table with the sponge"
    subgoals = ("reach_sponge", "grasp_sponge", "move_to_stain", "wipe", "place_sponge")

    def __init__(self, cfg: TableConfig = TableConfig()):
        self.cfg = cfg
        sx, sy = cfg.stain_half
        self.props = [
            Prop(SPONGE, "sponge", cfg.sponge_half),
            Prop(STAIN, "stain", (sx, sy, 0.0005), state_fn=lambda data: self.cleared_fraction),
        ]
        n = cfg.stain_grid[0] * cfg.stain_grid[1]
        self._cleared = np.zeros(n, dtype=bool)

    @property
    def cleared_fraction(self) -> float:
        """Share of the stain's patches wiped so far in this episode."""
        return float(self._cleared.mean())

    def build(self, spec: mujoco.MjSpec) -> None:
        c = self.cfg
        box = mujoco.mjtGeom.mjGEOM_BOX
        sponge = spec.worldbody.add_body(name=SPONGE, pos=[0.3, 0.2, c.sponge_half[2]])
        sponge.add_freejoint()
        sponge.add_geom(name=SPONGE, type=box, size=list(c.sponge_half), mass=c.sponge_mass,
                        rgba=[0.95, 0.85, 0.2, 1], friction=[1.0, 0.01, 0.0002], condim=4)
        # a wet sponge slides on the table top (the grasp keeps the sponge's own friction): an explicit
        # contact pair replaces the table–sponge contact of the dynamic mechanism
        spec.add_pair(geomname1=SPONGE, geomname2=TABLE_GEOM, condim=3,
                      friction=[c.table_friction, c.table_friction, 0.005, 0.0001, 0.0001])
        stain = spec.worldbody.add_body(name=STAIN, pos=[0.32, 0.0, 0.0])
        nx, ny = c.stain_grid
        sx, sy = c.stain_half
        half = 0.47 * c.patch_size
        for i in range(nx):
            for j in range(ny):
                stain.add_geom(name=f"{STAIN}_{i}_{j}", type=box, size=[half, half, 0.0005],
                               pos=[-sx + (i + 0.5) * c.patch_size, -sy + (j + 0.5) * c.patch_size, 0.0006],
                               rgba=list(STAIN_RGBA), contype=0, conaffinity=0, mass=0.0)

    def bind(self, model, data) -> None:
        super().bind(model, data)
        self._sponge_id = model.body(SPONGE).id
        self._stain_id = model.body(STAIN).id
        self._sponge_dadr = int(model.jnt_dofadr[model.body_jntadr[self._sponge_id]])
        nx, ny = self.cfg.stain_grid
        self._patch_geoms = np.array([model.geom(f"{STAIN}_{i}_{j}").id for i in range(nx) for j in range(ny)])
        self._patch_local = model.geom_pos[self._patch_geoms, :2].copy()

    # --- randomization ---------------------------------------------------------------------------
    def reset(self, model, data, rng) -> None:
        c = self.cfg
        self.stain_xy = rng.uniform([c.stain_x_range[0], c.stain_y_range[0]], [c.stain_x_range[1], c.stain_y_range[1]])
        model.body_pos[self._stain_id] = [*self.stain_xy, 0.0]
        #: +1: sponge on the left (+y), -1: on the right
        self.sponge_side = int(rng.choice((-1, 1)))
        for _ in range(10_000):
            p = np.array([rng.uniform(*c.sponge_x_range), self.sponge_side * rng.uniform(*c.sponge_abs_y_range)])
            if self.distance_to_stain(p) >= c.place_clearance + 0.01:
                break
        else:
            raise RuntimeError(f"TableTask: no sponge position {c.place_clearance + 0.01:.3f} m clear of the "
                               f"stain in 10000 samples; {c} is infeasible (move sponge_abs_y_range outwards).")
        self.sponge_start = p
        set_free_pose(model, data, SPONGE, [*p, c.sponge_half[2] + 1e-4], rng.uniform(-c.sponge_yaw, c.sponge_yaw))
        self._cleared[:] = False
        self._paint(model)

    def _paint(self, model) -> None:
        alpha = np.where(self._cleared, 0.0, STAIN_RGBA[3])
        model.geom_rgba[self._patch_geoms, 3] = alpha

    # --- state -----------------------------------------------------------------------------------
    def distance_to_stain(self, p: np.ndarray) -> float:
        """Distance (m) from the xy point ``p`` to the stain's rectangle (0 over it)."""
        sx, sy = self.cfg.stain_half
        d = np.abs(np.asarray(p[:2]) - self.stain_xy) - (sx, sy)
        return float(np.linalg.norm(np.maximum(d, 0.0)))

    def sponge_bottom(self, data) -> float:
        """Height (m) of the sponge's lowest corner above the table top."""
        rot = data.xmat[self._sponge_id].reshape(3, 3)
        return float(data.xpos[self._sponge_id][2] - np.abs(rot[2]) @ np.asarray(self.cfg.sponge_half))

    def after_step(self, model, data, embodiment: Embodiment) -> None:
        """Wipe: clear the patches under the sponge while it is held and touches the table (a sponge
        shoved across the stain without a grasp does not wipe: subgoal (b) comes first)."""
        if self.sponge_bottom(data) > self.cfg.clear_height or not self.sponge_held(model, data, embodiment):
            return
        rot = data.xmat[self._sponge_id].reshape(3, 3)
        centres = self._patch_local + self.stain_xy  # world xy of the patch centres
        rel = centres - data.xpos[self._sponge_id][:2]
        local = rel @ rot[:2, :2]  # in the sponge frame (its x, y axes projected on the table)
        hx, hy, _ = self.cfg.sponge_half
        under = (np.abs(local[:, 0]) <= hx) & (np.abs(local[:, 1]) <= hy)
        if np.any(under & ~self._cleared):
            self._cleared |= under
            self._paint(model)

    def sponge_held(self, model, data, embodiment: Embodiment) -> bool:
        grasp_pos, _ = embodiment.wrist_pose(data)
        return bool(embodiment.closure(model, data) > 0.15
                    and np.linalg.norm(data.xpos[self._sponge_id] - grasp_pos) < 0.06
                    and in_contact(model, data, self._sponge_id, embodiment.contact_geom_ids))

    def sponge_speed(self, data) -> float:
        d = self._sponge_dadr
        return float(np.linalg.norm(data.qvel[d:d + 3]))

    def sponge_placed(self, model, data, embodiment: Embodiment) -> bool:
        """Released, resting flat on the table, its centre ``place_clearance`` away from the stain."""
        c = self.cfg
        flat = data.xmat[self._sponge_id][8] > 0.95
        return bool(flat and self.sponge_bottom(data) <= c.clear_height
                    and self.sponge_speed(data) < c.rest_speed
                    and self.distance_to_stain(data.xpos[self._sponge_id]) >= c.place_clearance
                    and not in_contact(model, data, self._sponge_id, embodiment.contact_geom_ids))

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        c = self.cfg
        if self.cleared_fraction >= c.success_fraction:
            if self.sponge_placed(model, data, embodiment):
                return TaskStatus(True, len(self.subgoals))
            return TaskStatus(False, 4)
        if self.cleared_fraction > 0:
            return TaskStatus(False, 3)
        held = self.sponge_held(model, data, embodiment)
        p = data.xpos[self._sponge_id]
        if held and self.distance_to_stain(p) <= max(c.sponge_half[:2]):
            return TaskStatus(False, 3)
        if held:
            return TaskStatus(False, 2)
        grasp_pos, _ = embodiment.wrist_pose(data)
        return TaskStatus(False, int(np.linalg.norm(grasp_pos - p) < c.reach_distance))
