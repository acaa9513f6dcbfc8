"""Franka task "Sweep" (paper Appendix, "Manipulation Tasks for the Franka Panda").

Initial state: a brush and a dustpan on the table, the dustpan on the left or the right of the robot and
the brush on the other side; 2–4 small objects of random shape (cube / cylinder / sphere) and colour
between them.
Subgoals: (a) reach toward the brush and grasp it; (b) keep swiping until all objects are in the
dustpan; (c) place the brush down after all objects have been swept in.
Success: every object rests inside the dustpan AND the brush has been put down on the table afterwards.
Ordering is enforced by a latched failure (``after_step``): putting the brush down while an object is
still outside, an object leaving the dustpan again after all were in, or sweeping on after all were in
(the held brush's head, low enough to push an object, advancing more than ``sweep_on_travel`` along the
sweep direction) makes success impossible for the rest of the episode.

Frames: the dustpan frame has its origin at the centre of the pan's floor on the table (z = 0) and its
+y axis pointing *into* the pan (from the open entry towards the back wall); the sweep direction is that
axis. The brush frame has its origin under the centre of its head (on the table when it rests); the
head is wide along the brush's x axis and pushes with its ±y faces.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dgacrl.envs.embodiments.base import Embodiment
from dgacrl.envs.props import Prop
from dgacrl.envs.tasks.base import Task, TaskConfig, TaskStatus, in_contact, set_free_pose

BRUSH = "sweep/brush"
DUSTPAN = "sweep/dustpan"
MAX_OBJECTS = 4
OBJECTS = tuple(f"sweep/object{i}" for i in range(MAX_OBJECTS))
SHAPES = ("cube", "cylinder", "sphere")
#: where objects beyond this episode's count wait: under the table top (out of sight, no contacts,
#: gravity compensated); their tokens sit at z < PARKED_Z
PARK = np.array([0.45, 0.0, -0.3])
PARKED_Z = -0.1
SIDES = {"left": 1.0, "right": -1.0}


@dataclass(frozen=True)
class SweepConfig(TaskConfig):
    """Sizes (m), masses (kg) and randomization ranges of the Sweep task.

    Positions of the layout are given in the dustpan frame (``u`` across, ``v`` along the sweep
    direction, both relative to the pan's floor centre) except the dustpan's own table position.
    """

    # brush: a wide low head and a square handle post on top (grasped top-down)
    head_half: tuple[float, float, float] = (0.065, 0.012, 0.012)
    #: a square post; its top stays ~1 cm below the hand's knuckles at the grasp height
    handle_half: tuple[float, float, float] = (0.02, 0.02, 0.0375)
    grasp_height: float = 0.064  # grasp point above the head's bottom (brush frame z)
    brush_mass: float = 0.06
    # dustpan: a floor plate with an entry ramp, a back wall and side walls set back from the entry
    pan_inner_half: tuple[float, float] = (0.085, 0.05)  # (across u, along v)
    pan_wall: float = 0.006
    pan_lip: float = 0.025  # wall height above the table
    pan_floor: float = 0.003  # floor top above the table
    ramp_length: float = 0.025
    side_wall_setback: float = 0.03  # side walls start this far behind the entry (room for the head)
    # objects
    n_objects: tuple[int, int] = (2, 4)  # count ~ U{lo..hi}
    object_half: float = 0.011  # cube half-edge = cylinder radius and half-height = sphere radius
    object_mass: float = 0.015
    object_friction: float = 0.4  # sliding friction of the objects on everything they touch
    # randomization
    side: str | None = None  # "left" / "right" dustpan side; None = random per episode
    pan_x: tuple[float, float] = (0.40, 0.55)
    pan_abs_y: tuple[float, float] = (0.20, 0.26)
    pan_yaw: float = 0.1  # pan yaw ~ U(-a, a) about facing the brush along ±y
    brush_v: tuple[float, float] = (0.36, 0.44)  # brush distance behind the pan centre
    brush_u: float = 0.02  # brush offset across ~ U(-a, a)
    brush_yaw: float = 0.3  # brush yaw relative to the pan ~ U(-a, a)
    object_u: float = 0.035  # object offset across from the brush ~ U(-a, a)
    object_clearance: float = 0.10  # min distance (along v) of an object from the brush centre
    entry_clearance: float = 0.02  # min gap between an object and the foot of the ramp
    object_gap: float = 0.035  # min centre distance between objects
    #: xy region ((x_lo, x_hi), (y_lo, y_hi)) holding every prop (the Franka's low-reach workspace)
    reach: tuple[tuple[float, float], tuple[float, float]] = ((0.30, 0.65), (-0.40, 0.40))
    rest_speed: float = 0.05  # m/s, "rests"
    #: m the held, low brush head may still advance along the sweep direction after every object is in
    #: (the tail of a stroke: the expert measured <= 1.5 cm at noise 0, <= 3.2 cm at noise 0.5); more is
    #: "sweeping on" (the paper's failure: a further stroke or a push through the pan goes >= 5 cm)
    sweep_on_travel: float = 0.04

    def __post_init__(self) -> None:
        super().__post_init__()
        positive = ("head_half", "handle_half", "grasp_height", "brush_mass", "pan_inner_half", "pan_wall",
                    "pan_lip", "pan_floor", "ramp_length", "side_wall_setback", "object_half", "object_mass",
                    "object_friction", "brush_v", "object_clearance", "object_gap", "rest_speed", "sweep_on_travel")
        for name in positive:
            value = getattr(self, name)
            if any(x <= 0 for x in np.atleast_1d(value)):
                raise ValueError(f"SweepConfig.{name} must be positive, got {name}={value}.")
        for name in ("pan_yaw", "brush_u", "brush_yaw", "object_u", "entry_clearance"):
            if getattr(self, name) < 0:
                raise ValueError(f"SweepConfig.{name} is a half-range and must be >= 0, got {getattr(self, name)}.")
        if self.side is not None and self.side not in SIDES:
            raise ValueError(f"Unknown side={self.side!r}; choose 'left', 'right' or None (random).")
        lo, hi = self.n_objects
        if not (1 <= lo <= hi <= MAX_OBJECTS):
            raise ValueError(f"Got n_objects={self.n_objects}; need 1 <= lo <= hi <= {MAX_OBJECTS}.")
        for name in ("pan_x", "pan_abs_y", "brush_v"):
            a, b = getattr(self, name)
            if a > b:
                raise ValueError(f"SweepConfig.{name}={getattr(self, name)} must be (low, high) with low <= high.")
        if self.head_half[0] >= self.pan_inner_half[0]:
            raise ValueError(f"Got head_half[0]={self.head_half[0]} >= pan_inner_half[0]={self.pan_inner_half[0]}: "
                             "the brush head must fit between the dustpan's side walls.")
        if self.grasp_height <= 2 * self.head_half[2] or \
                self.grasp_height >= 2 * (self.head_half[2] + self.handle_half[2]):
            raise ValueError(f"grasp_height={self.grasp_height} must lie on the handle, between "
                             f"{2 * self.head_half[2]} and {2 * (self.head_half[2] + self.handle_half[2])}.")
        if self.object_u + self.object_half >= self.head_half[0]:
            raise ValueError(f"Got object_u={self.object_u}: objects must start within the head's width "
                             f"(object_u + object_half < head_half[0]={self.head_half[0]}).")

    @property
    def entry_v(self) -> float:
        """v of the pan's entry edge (the top of the ramp)."""
        return -self.pan_inner_half[1]


def pan_axes(pan_yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit axes ``e_u [2]`` (across) and ``e_v [2]`` (into the pan) of the dustpan frame in the world."""
    c, s = np.cos(pan_yaw), np.sin(pan_yaw)
    return np.array([c, s]), np.array([-s, c])


def to_pan(p_xy: np.ndarray, pan_pos: np.ndarray, pan_yaw: float) -> np.ndarray:
    """World xy ``[..., 2]`` → dustpan-frame (u, v) ``[..., 2]``."""
    e_u, e_v = pan_axes(pan_yaw)
    d = np.asarray(p_xy)[..., :2] - np.asarray(pan_pos)[:2]
    return np.stack([d @ e_u, d @ e_v], axis=-1)


def from_pan(uv: np.ndarray, pan_pos: np.ndarray, pan_yaw: float) -> np.ndarray:
    """Dustpan-frame (u, v) ``[..., 2]`` → world xy ``[..., 2]``."""
    e_u, e_v = pan_axes(pan_yaw)
    uv = np.asarray(uv, dtype=float)
    return np.asarray(pan_pos)[:2] + uv[..., :1] * e_u + uv[..., 1:2] * e_v


def object_inside(cfg: SweepConfig, uvz: np.ndarray, loose: bool = False) -> bool:
    """Whether an object centre (dustpan-frame ``(u, v, z)``) is inside the dustpan.

    Strict (default): wholly past the entry edge, between the side walls and resting low on the floor.
    ``loose``: its centre past the entry edge (the hysteresis for "it left the pan again").
    """
    u, v, z = uvz
    h = cfg.object_half
    if loose:
        return bool(v > cfg.entry_v and abs(u) < cfg.pan_inner_half[0] and z < cfg.pan_lip + 2 * h)
    return bool(v > cfg.entry_v + h and v < cfg.pan_inner_half[1] and abs(u) < cfg.pan_inner_half[0] - 0.3 * h
                and z < cfg.pan_floor + 2 * h)


class SweepTask(Task):
    name = "sweep"
    instruction = "sweep the objects into the dustpan"
    subgoals = ("reach_grasp_brush", "sweep", "place_brush")

    def __init__(self, cfg: SweepConfig = SweepConfig()):
        self.cfg = cfg
        c = cfg
        hx, hy, hz = c.head_half
        ri, rv = c.pan_inner_half
        self.props = [
            Prop(BRUSH, "brush", (hx, hy, hz + c.handle_half[2])),
            Prop(DUSTPAN, "dustpan", (ri + c.pan_wall, rv + (c.ramp_length + c.pan_wall) / 2, c.pan_lip / 2)),
            *[Prop(name, "cube", (c.object_half,) * 3) for name in OBJECTS],
        ]

    # --- scene ---------------------------------------------------------------------------------
    def build(self, spec: mujoco.MjSpec) -> None:
        c = self.cfg
        box, cyl, sph = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_SPHERE
        # Brush: head + handle post (one body, top-down grasp on the post).
        hx, hy, hz = c.head_half
        brush = spec.worldbody.add_body(name=BRUSH, pos=[0.45, -0.2, 0])
        brush.add_freejoint()
        m_head = c.brush_mass * 0.7
        # bristles slide on the table (priority: the head's friction, not the table's, counts)
        brush.add_geom(type=box, size=[hx, hy, hz], pos=[0, 0, hz], mass=m_head, rgba=[0.9, 0.75, 0.2, 1],
                       friction=[0.3, 0.005, 0.0001], priority=1)
        # rubber grip: its (higher-priority) contact parameters govern the finger contacts — high
        # torsional friction and stiff contacts keep the head from swinging in a two-point pinch
        brush.add_geom(type=box, size=list(c.handle_half), pos=[0, 0, 2 * hz + c.handle_half[2]],
                       mass=c.brush_mass - m_head, rgba=[0.35, 0.2, 0.1, 1], friction=[1.5, 0.05, 0.001],
                       condim=6, priority=1, solref=[0.005, 1.0])
        # Dustpan: static (its table pose is set per episode through model.body_pos / body_quat).
        ri, rv = c.pan_inner_half
        w, lip, fl = c.pan_wall, c.pan_lip, c.pan_floor
        pan = spec.worldbody.add_body(name=DUSTPAN, pos=[0.45, 0.25, 0])
        part = dict(type=box, rgba=[0.3, 0.55, 0.35, 1], friction=[0.6, 0.005, 0.0001])
        pan.add_geom(size=[ri + w, rv + w / 2, 0.005], pos=[0, w / 2, fl - 0.005], **part)  # floor
        theta = np.arctan2(fl, c.ramp_length)
        half_len = 0.5 * np.hypot(fl, c.ramp_length)
        t = 0.004
        top_centre = np.array([0.0, -rv - c.ramp_length / 2, fl / 2 - 0.0003])
        normal = np.array([0.0, -np.sin(theta), np.cos(theta)])
        pan.add_geom(size=[ri + w, half_len, t], pos=list(top_centre - t * normal),
                     quat=[np.cos(theta / 2), np.sin(theta / 2), 0, 0], **part)  # entry ramp
        pan.add_geom(size=[ri + w, w / 2, lip / 2], pos=[0, rv + w / 2, lip / 2], **part)  # back wall
        side_len = 2 * rv - c.side_wall_setback
        for sx in (-1, 1):
            pan.add_geom(size=[w / 2, side_len / 2 + w / 2, lip / 2],
                         pos=[sx * (ri + w / 2), rv - side_len / 2 + w / 2, lip / 2], **part)
        # Objects: each body carries a cube, a cylinder and a sphere of the same bounding box; one is
        # enabled per episode (the others lose collisions and turn invisible).
        h = c.object_half
        for i, name in enumerate(OBJECTS):
            body = spec.worldbody.add_body(name=name, pos=list(PARK + [0.05 * i, 0, 0]), gravcomp=1.0)
            body.add_freejoint()
            # the three shapes share the mass: similar inertia whichever is enabled
            # 3D-printed plastic slides easily: priority makes its friction (not the table's) count
            common = dict(rgba=[0.8, 0.3, 0.3, 1], friction=[c.object_friction, 0.005, 0.0002], condim=4,
                          mass=c.object_mass / len(SHAPES), priority=1)
            body.add_geom(name=f"{name}/cube", type=box, size=[h, h, h], **common)
            body.add_geom(name=f"{name}/cylinder", type=cyl, size=[h, h, 0], **common)
            body.add_geom(name=f"{name}/sphere", type=sph, size=[h, 0, 0], **{
                **common, "condim": 6, "friction": [c.object_friction, 0.005, 0.0005]})

    def bind(self, model, data) -> None:
        super().bind(model, data)
        self._brush_id = model.body(BRUSH).id
        self._pan_id = model.body(DUSTPAN).id
        self._brush_dadr = model.jnt_dofadr[model.body_jntadr[self._brush_id]]
        self._obj_ids = np.array([model.body(n).id for n in OBJECTS])
        self._obj_dadr = np.array([model.jnt_dofadr[model.body_jntadr[b]] for b in self._obj_ids])
        self._shape_geoms = np.array([[model.geom(f"{n}/{s}").id for s in SHAPES] for n in OBJECTS])
        self._table_geom = np.array([model.geom("table").id])
        self._grasp_local = np.array([0.0, 0.0, self.cfg.grasp_height])

    # --- episode -------------------------------------------------------------------------------
    def sample_layout(self, rng: np.random.Generator) -> dict:
        """Draw a layout: side, dustpan pose, brush pose (world) and object (u, v) in the pan frame.
        Raises ``RuntimeError`` if no layout inside ``reach`` is found in 10000 draws."""
        c = self.cfg
        h = c.object_half
        v_hi = c.entry_v - c.ramp_length - c.entry_clearance - h
        for _ in range(10_000):
            side = SIDES[c.side] if c.side is not None else float(rng.choice([1.0, -1.0]))
            yaw_p = (0.0 if side > 0 else np.pi) + rng.uniform(-c.pan_yaw, c.pan_yaw)
            pan = np.array([rng.uniform(*c.pan_x), side * rng.uniform(*c.pan_abs_y)])
            uv_b = np.array([rng.uniform(-c.brush_u, c.brush_u), -rng.uniform(*c.brush_v)])
            v_lo = uv_b[1] + c.object_clearance
            if v_lo > v_hi:
                continue
            n = int(rng.integers(c.n_objects[0], c.n_objects[1] + 1))
            uv_o: list[np.ndarray] = []
            for _ in range(200):
                p = np.array([uv_b[0] + rng.uniform(-c.object_u, c.object_u), rng.uniform(v_lo, v_hi)])
                if all(np.linalg.norm(p - q) >= c.object_gap for q in uv_o):
                    uv_o.append(p)
                    if len(uv_o) == n:
                        break
            if len(uv_o) < n:
                continue
            ri, rv = c.pan_inner_half
            corners = np.array([[sx * (ri + c.pan_wall), sv] for sx in (-1, 1)
                                for sv in (c.entry_v - c.ramp_length, rv + c.pan_wall)])
            pts = from_pan(np.vstack([corners, uv_b[None], np.array(uv_o)]), pan, yaw_p)
            (x0, x1), (y0, y1) = c.reach
            if np.all((pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)):
                return {"side": side, "pan_pos": pan, "pan_yaw": yaw_p, "brush_uv": uv_b,
                        "brush_pos": from_pan(uv_b, pan, yaw_p),
                        "brush_yaw": yaw_p + rng.uniform(-c.brush_yaw, c.brush_yaw), "objects_uv": np.array(uv_o)}
        raise RuntimeError(f"SweepTask: no layout inside reach={c.reach} in 10000 samples; {c} is infeasible "
                           "(widen reach or shrink pan_x / pan_abs_y / brush_v).")

    def reset(self, model, data, rng) -> None:
        c = self.cfg
        layout = self.sample_layout(rng)
        #: this episode's layout (side +1 = dustpan on the left, pan pose, brush pose, objects (u, v))
        self.layout = layout
        self.side = "left" if layout["side"] > 0 else "right"
        model.body_pos[self._pan_id] = [*layout["pan_pos"], 0.0]
        yaw = layout["pan_yaw"]
        model.body_quat[self._pan_id] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        set_free_pose(model, data, BRUSH, [*layout["brush_pos"], 1e-4], layout["brush_yaw"])
        n = len(layout["objects_uv"])
        self.n_active = n
        xy = from_pan(layout["objects_uv"], layout["pan_pos"], yaw)
        for i, name in enumerate(OBJECTS):
            prop = self.props[2 + i]
            active = i < n
            shape = int(rng.integers(len(SHAPES)))
            rgba = [*rng.uniform(0.1, 0.95, 3), 1.0]
            for k, g in enumerate(self._shape_geoms[i]):
                on = active and k == shape
                model.geom_contype[g] = model.geom_conaffinity[g] = int(on)
                model.geom_rgba[g] = rgba if on else [0, 0, 0, 0]
            prop.category = SHAPES[shape] if active else "cube"
            prop.present = active
            model.body_gravcomp[self._obj_ids[i]] = 0.0 if active else 1.0
            if active:
                set_free_pose(model, data, name, [*xy[i], c.object_half + 1e-4], rng.uniform(-np.pi, np.pi))
            else:
                set_free_pose(model, data, name, PARK + [0.05 * i, 0.0, 0.0], 0.0)
        self.object_shapes = [self.props[2 + i].category for i in range(n)]
        self._picked = False  # the brush has been grasped and lifted off the table
        self._all_in = False  # every object was inside the dustpan at some step
        #: why success became impossible (latched in ``after_step``), None while it is still possible
        self.failure: str | None = None
        #: after all objects are in: the smallest sweep-axis coordinate v (m) of the held, low brush in its
        #: current low stretch (None while it is lifted or let go), and the largest advance beyond it so far
        self._low_v_min: float | None = None
        self.sweep_on = 0.0

    # --- state queries -------------------------------------------------------------------------
    def pan_uvz(self, data, p: np.ndarray) -> np.ndarray:
        """World points ``[n, 3]`` → dustpan-frame (u, v, z) ``[n, 3]``."""
        pan = data.xpos[self._pan_id]
        yaw = float(np.arctan2(data.xmat[self._pan_id][3], data.xmat[self._pan_id][0]))
        return np.column_stack([to_pan(p[:, :2], pan, yaw), p[:, 2]])

    def objects_uvz(self, data) -> np.ndarray:
        """Dustpan-frame (u, v, z) ``[n_active, 3]`` of this episode's objects."""
        return self.pan_uvz(data, data.xpos[self._obj_ids[:self.n_active]])

    def objects_inside(self, data, loose: bool = False) -> np.ndarray:
        """Per active object, whether it is inside the dustpan (``object_inside``) ``[n_active]``."""
        return np.array([object_inside(self.cfg, q, loose) for q in self.objects_uvz(data)])

    def brush_speed(self, data) -> float:
        d = self._brush_dadr
        return float(np.linalg.norm(data.qvel[d:d + 3]))

    def objects_speed(self, data) -> float:
        """Largest linear speed (m/s) of the active objects."""
        return max(float(np.linalg.norm(data.qvel[d:d + 3])) for d in self._obj_dadr[:self.n_active])

    def brush_held(self, model, data, embodiment: Embodiment) -> bool:
        """Hand closed, grasp point at the handle's grasp point and touching the brush."""
        grasp_pos, _ = embodiment.wrist_pose(data)
        handle = data.xpos[self._brush_id] + data.xmat[self._brush_id].reshape(3, 3) @ self._grasp_local
        return bool(embodiment.closure(model, data) > 0.15 and np.linalg.norm(grasp_pos - handle) < 0.04
                    and in_contact(model, data, self._brush_id, embodiment.contact_geom_ids))

    def brush_uvz(self, data) -> np.ndarray:
        """Dustpan-frame (u, v, z) [3] of the brush origin (under the head's centre)."""
        return self.pan_uvz(data, data.xpos[self._brush_id][None])[0]

    def brush_on_table(self, model, data) -> bool:
        return in_contact(model, data, self._brush_id, self._table_geom)

    def brush_placed(self, model, data, embodiment: Embodiment) -> bool:
        """The brush rests on the table, upright, released (touched by no part of the embodiment)."""
        upright = data.xmat[self._brush_id][8] > 0.95
        return bool(upright and self.brush_on_table(model, data) and self.brush_speed(data) < self.cfg.rest_speed
                    and not in_contact(model, data, self._brush_id, embodiment.contact_geom_ids))

    # --- task state ----------------------------------------------------------------------------
    def after_step(self, model, data, embodiment: Embodiment) -> None:
        if not self._picked and self.brush_held(model, data, embodiment) and not self.brush_on_table(model, data):
            self._picked = True
        if self.failure is not None:
            return
        if self._all_in and not np.all(self.objects_inside(data, loose=True)):
            self.failure = "an object left the dustpan after all had been swept in"
        elif not self._all_in and np.all(self.objects_inside(data)):
            if self._picked:
                self._all_in = True
            else:  # the paper's order: grasp the brush, then sweep with it
                self.failure = "the objects got into the dustpan before the brush was picked up"
        elif self._picked and not self._all_in and self.brush_placed(model, data, embodiment):
            self.failure = "the brush was put down before all objects were in the dustpan"
        if self._all_in and self.failure is None:
            self._track_sweep_on(model, data, embodiment)
            if self.sweep_on > self.cfg.sweep_on_travel:
                self.failure = "the brush kept sweeping after all objects were in the dustpan"

    def _track_sweep_on(self, model, data, embodiment: Embodiment) -> None:
        """"Sweeping on": while the brush is held with its head low enough to push an object (bottom
        below the dustpan's lip), its advance along the sweep direction (+v) beyond the smallest v of
        this low stretch; lifting the brush or letting it go ends the stretch."""
        _, v, z = self.brush_uvz(data)
        if z < self.cfg.pan_lip and self.brush_held(model, data, embodiment):
            self._low_v_min = v if self._low_v_min is None else min(self._low_v_min, v)
            self.sweep_on = max(self.sweep_on, v - self._low_v_min)
        else:
            self._low_v_min = None

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        if not self._picked:
            return TaskStatus(False, 0)
        if not self._all_in:
            return TaskStatus(False, 1)
        success = (self.failure is None and bool(np.all(self.objects_inside(data)))
                   and self.objects_speed(data) < self.cfg.rest_speed
                   and self.brush_placed(model, data, embodiment))
        return TaskStatus(True, 3) if success else TaskStatus(False, 2)
