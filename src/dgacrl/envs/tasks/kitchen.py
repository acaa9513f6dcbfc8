"""Stretch task "Kitchen" (paper Appendix, "Manipulation Tasks for Hello Robot Stretch 3").

Initial state: a rice cooker stands on the left of the table, closed; a stove with two burners stands
on the right with a pan on its left or right burner; a sink stands in front of the stove; a randomly
selected vegetable (a sphere "tomato", a capsule "carrot" or a box "tofu") lies in the pan or in the sink.
Subgoals: (a) press the button to open the rice cooker lid; (b) reach toward the vegetable; (c) grasp it;
(d) transport it to the cooker; (e) place it into the cooker; (f) close the lid.
Success: the button has opened the cooker in this episode (subgoal a), the vegetable is inside the
cooker and the lid is fully closed.

The cooker's lid hangs on a hinge along its back edge. Pressing the button on the cooker's front ledge
(a spring-loaded slide) past ``press_depth`` releases the lid: ``after_step`` then drives the lid open
with a joint spring until it stands up at ``hold_angle``, and switches the spring off; hinge friction
keeps the lid open until the gripper pushes it back over (it then falls shut under gravity). A lid that
falls fully shut latches again, like a real cooker's catch: the button opens it again.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dgacrl.envs.embodiments.base import Embodiment
from dgacrl.envs.props import Prop
from dgacrl.envs.tasks.base import Task, TaskConfig, TaskStatus, in_contact, set_free_pose

PREFIX = "kitchen/"
COOKER = PREFIX + "cooker"
LID = PREFIX + "lid"
LID_HINGE = PREFIX + "lid_hinge"
BUTTON = PREFIX + "button"
BUTTON_SLIDE = PREFIX + "button_slide"
STOVE = PREFIX + "stove"
PAN = PREFIX + "pan"
SINK = PREFIX + "sink"
VEGETABLE = PREFIX + "vegetable"
#: vegetable shapes: name -> (geom type, size ranges [(lo, hi) per size entry]) in metres; a capsule lies
#: along the body's x axis (size = radius, half length of the cylinder part)
VEGETABLES: dict[str, tuple[int, tuple[tuple[float, float], ...]]] = {
    "tomato": (int(mujoco.mjtGeom.mjGEOM_SPHERE), ((0.021, 0.025),)),
    "carrot": (int(mujoco.mjtGeom.mjGEOM_CAPSULE), ((0.015, 0.018), (0.022, 0.03))),
    "tofu": (int(mujoco.mjtGeom.mjGEOM_BOX), ((0.019, 0.023), (0.019, 0.023), (0.016, 0.02))),
}
VEGETABLE_COLOURS = {"tomato": (0.85, 0.15, 0.1, 1.0), "carrot": (0.95, 0.5, 0.1, 1.0),
                     "tofu": (0.93, 0.9, 0.8, 1.0)}
BURNERS = ("left", "right")
SPOTS = ("pan", "sink")


@dataclass(frozen=True)
class KitchenConfig(TaskConfig):
    """Sizes (m, kg, rad, N/m) and randomization ranges of the Kitchen task. Positions are xy of body
    centres on the table before ``jitter``."""

    cooker_xy: tuple[float, float] = (0.33, 0.195)
    cooker_inner_half: float = 0.075  # half the inner width of the (square) pot
    cooker_wall: float = 0.01
    cooker_height: float = 0.1  # rim height above the table
    lid_thickness: float = 0.012
    lid_mass: float = 0.1
    lid_damping: float = 0.06  # N·m·s/rad (the released lid then settles at ~86°)
    lid_friction: float = 0.02  # N·m: holds the open lid up (gravity torque at hold_angle is smaller)
    lid_range: float = 1.75  # rad, the hinge limit (articulation = angle / lid_range)
    lid_spring: float = 0.3  # N·m/rad, drives the released lid open
    hold_angle: float = 1.4  # rad at which the opening spring switches off
    closed_angle: float = 0.03  # rad below which the lid counts as fully closed
    open_angle: float = 1.2  # rad above which the lid counts as open (subgoal a)
    ledge_depth: float = 0.09  # the button's ledge sticks out this far in front of the pot
    button_half: float = 0.015
    button_travel: float = 0.008
    button_stiffness: float = 200.0
    press_depth: float = 0.005  # m of button travel that releases the lid
    stove_xy: tuple[float, float] = (0.39, -0.105)
    stove_half: tuple[float, float] = (0.095, 0.185)
    stove_height: float = 0.02
    burner_offset: float = 0.095  # burners at stove y ± this (left = +y)
    pan_inner_half: float = 0.09  # roomy: the Stretch's open fingers span ~±8 cm
    pan_wall_height: float = 0.025
    pan_mass: float = 0.4
    sink_xy: tuple[float, float] = (0.18, -0.17)
    sink_inner_half: float = 0.09
    sink_depth: float = 0.05
    wall: float = 0.008  # walls of pan and sink
    vegetable_mass: float = 0.06
    vegetables: tuple[str, ...] = ("tomato", "carrot", "tofu")
    vegetable_jitter: float = 0.01  # the vegetable's xy in its pan or sink ~ U(±jitter)
    jitter: float = 0.01  # cooker, stove and sink positions ~ U(±jitter)

    def __post_init__(self) -> None:
        super().__post_init__()
        unknown = [v for v in self.vegetables if v not in VEGETABLES]
        if not self.vegetables or unknown:
            raise ValueError(f"vegetables={self.vegetables!r} must be a non-empty subset of "
                             f"{tuple(VEGETABLES)}; drop {unknown}.")
        for name in ("cooker_inner_half", "cooker_wall", "cooker_height", "lid_thickness", "lid_mass",
                     "button_half", "button_travel", "button_stiffness", "pan_inner_half", "pan_wall_height",
                     "sink_inner_half", "sink_depth", "wall", "vegetable_mass", "lid_spring"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}.")
        if not 0 < self.press_depth < self.button_travel:
            raise ValueError(f"press_depth={self.press_depth} must lie in (0, button_travel="
                             f"{self.button_travel}).")
        if not 0 < self.closed_angle < self.open_angle <= self.hold_angle < self.lid_range <= np.pi:
            raise ValueError("Need 0 < closed_angle < open_angle <= hold_angle < lid_range <= pi; got "
                             f"{self.closed_angle=}, {self.open_angle=}, {self.hold_angle=}, {self.lid_range=}.")
        if not self.lid_stays_open(self.hold_angle):
            raise ValueError(f"hold_angle={self.hold_angle} rad: there the lid's gravity torque exceeds "
                             f"lid_friction={self.lid_friction} N·m and the released lid falls shut; raise "
                             f"hold_angle above {self.min_open_angle:.3f} or lid_friction.")
        biggest = max(self.vegetable_extent(v) for v in self.vegetables)
        if 2 * biggest[2] > self.cooker_height - self.cooker_wall - 0.01:
            raise ValueError(f"The tallest vegetable ({2 * biggest[2]:.3f} m) would keep the lid open: raise "
                             f"cooker_height above {2 * biggest[2] + self.cooker_wall + 0.01:.3f}.")
        room = min(self.pan_inner_half, self.sink_inner_half) - self.vegetable_jitter
        if max(biggest[:2]) > room:
            raise ValueError(f"A vegetable (half length {max(biggest[:2]):.3f} m) does not fit the pan/sink with "
                             f"vegetable_jitter={self.vegetable_jitter}; lower the jitter or enlarge them.")
        if self.vegetable_jitter < 0 or self.jitter < 0:
            raise ValueError(f"Jitters must be >= 0; got {self.vegetable_jitter=} and {self.jitter=}.")

    @staticmethod
    def vegetable_extent(kind: str) -> tuple[float, float, float]:
        """Largest half-extent (body frame) of a vegetable ``kind``."""
        gtype, sizes = VEGETABLES[kind]
        hi = [s[1] for s in sizes]
        if gtype == int(mujoco.mjtGeom.mjGEOM_SPHERE):
            return hi[0], hi[0], hi[0]
        if gtype == int(mujoco.mjtGeom.mjGEOM_CAPSULE):
            return hi[0] + hi[1], hi[0], hi[0]
        return hi[0], hi[1], hi[2]

    @property
    def cooker_half(self) -> float:
        return self.cooker_inner_half + self.cooker_wall

    def lid_stays_open(self, angle: float) -> bool:
        """Whether hinge friction holds the lid at ``angle`` (rad) against its gravity torque
        ``m g (l / 2) cos(angle)``, l = the lid's depth 2 · ``cooker_half``."""
        return bool(self.lid_mass * 9.81 * self.cooker_half * np.cos(angle) < self.lid_friction)

    @property
    def min_open_angle(self) -> float:
        """Smallest angle (rad) at which an open lid stays up by friction alone."""
        return float(np.arccos(np.clip(self.lid_friction / (self.lid_mass * 9.81 * self.cooker_half), -1.0, 1.0)))


def _box(body, half, pos, rgba, **kw):
    return body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(pos), rgba=list(rgba), **kw)


def _open_box(body, inner_half: float, wall: float, height: float, floor_z: float, rgba, **kw) -> None:
    """Floor (top at ``floor_z + wall``) and four walls ``height`` tall above the floor's bottom."""
    a, w, h = inner_half + wall / 2, wall / 2, height / 2
    _box(body, (a + w, a + w, w), (0, 0, floor_z + w), rgba, **kw)
    for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        half = (w, a + w, h) if sx else (a + w, w, h)
        _box(body, half, (sx * a, sy * a, floor_z + h), rgba, **kw)


class KitchenTask(Task):
    """Put the vegetable into the rice cooker and close it. Props (token order): 0 cooker pot, 1 lid
    (articulation = hinge angle / ``lid_range``), 2 button (articulation = pressed depth / travel),
    3 stove, 4 pan, 5 sink, 6 vegetable."""

    name = "kitchen"
    instruction = "open the rice cooker, put the vegetable into it and close the lid"
    subgoals = ("press_button", "reach_vegetable", "grasp_vegetable", "transport", "place_in_cooker",
                "close_lid")

    def __init__(self, cfg: KitchenConfig = KitchenConfig()):
        self.cfg = cfg
        c = cfg
        ch = c.cooker_half
        self.props = [
            Prop(COOKER, "cooker", (ch, ch, c.cooker_height / 2)),
            Prop(LID, "lid", (ch, ch, c.lid_thickness / 2), joint=LID_HINGE, joint_range=(0.0, c.lid_range)),
            Prop(BUTTON, "button", (c.button_half, c.button_half, c.button_half / 2), joint=BUTTON_SLIDE,
                 joint_range=(0.0, -c.button_travel)),
            Prop(STOVE, "stove", (*c.stove_half, c.stove_height / 2)),
            Prop(PAN, "pan", (c.pan_inner_half + c.wall, c.pan_inner_half + c.wall, c.pan_wall_height / 2)),
            Prop(SINK, "sink", (c.sink_inner_half + c.wall, c.sink_inner_half + c.wall, c.sink_depth / 2)),
            Prop(VEGETABLE, "vegetable", (0.02, 0.02, 0.02)),  # half-extent set per episode (shape)
        ]
        self.lid_released = False  # the latch is open (the button released it; cleared when it re-latches)
        self.button_opened = False  # the button has released the lid at least once this episode
        self._lid_mode = "latched"  # the hinge spring: "latched", "opening" or "free" (``_set_lid_spring``)

    # --- scene -----------------------------------------------------------------------------------
    def build(self, spec: mujoco.MjSpec) -> None:
        c = self.cfg
        white, grey, dark = (0.92, 0.92, 0.9, 1.0), (0.6, 0.6, 0.62, 1.0), (0.15, 0.15, 0.17, 1.0)
        ch, t = c.cooker_half, c.cooker_wall
        # Cooker pot: origin at the centre of its footprint on the table.
        cooker = spec.worldbody.add_body(name=COOKER, pos=[*c.cooker_xy, 0.0])
        _open_box(cooker, c.cooker_inner_half, t, c.cooker_height, 0.0, white)
        ledge_top = c.cooker_height - 2 * c.button_half
        _box(cooker, (c.ledge_depth / 2, 0.03, ledge_top / 2), (-ch - c.ledge_depth / 2, 0, ledge_top / 2), grey)
        # Lid: origin at its centre; the hinge runs along its back (+x) edge; positive angles lift the front.
        unit = np.degrees(1.0) if spec.compiler.degree else 1.0  # MjSpec reads hinge ranges in its unit
        lid = cooker.add_body(name=LID, pos=[0, 0, c.cooker_height + c.lid_thickness / 2])
        lid.add_joint(name=LID_HINGE, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0], pos=[ch, 0, 0],
                      range=[0.0, c.lid_range * unit], limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                      damping=c.lid_damping, frictionloss=c.lid_friction, armature=0.0005)
        _box(lid, (ch, ch, c.lid_thickness / 2), (0, 0, 0), grey, mass=c.lid_mass)
        # Button on the ledge, pressed down along -z against a spring.
        button = cooker.add_body(name=BUTTON, pos=[-ch - c.ledge_depth / 2, 0, ledge_top + c.button_half / 2])
        button.add_joint(name=BUTTON_SLIDE, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1],
                         range=[-c.button_travel, 0.0], limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                         stiffness=c.button_stiffness, damping=2.0, armature=0.01)
        _box(button, (c.button_half, c.button_half, c.button_half / 2), (0, 0, 0), (0.9, 0.2, 0.2, 1), mass=0.01)
        # A static parent is welded to the world, so MuJoCo's parent-child filter does not apply here.
        spec.add_exclude(bodyname1=COOKER, bodyname2=LID)
        spec.add_exclude(bodyname1=COOKER, bodyname2=BUTTON)
        # Stove slab with two burners (left = +y).
        stove = spec.worldbody.add_body(name=STOVE, pos=[*c.stove_xy, 0.0])
        _box(stove, (*c.stove_half, c.stove_height / 2), (0, 0, c.stove_height / 2), dark)
        for sy in (1, -1):
            stove.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.05, 0.002, 0],
                           pos=[0, sy * c.burner_offset, c.stove_height + 0.002], rgba=[0.35, 0.1, 0.05, 1])
        # Pan: free, its origin at the bottom of its floor.
        pan = spec.worldbody.add_body(name=PAN, pos=[c.stove_xy[0], c.stove_xy[1] + c.burner_offset,
                                                    c.stove_height + 0.004])
        pan.add_freejoint()
        _open_box(pan, c.pan_inner_half, c.wall, c.pan_wall_height, 0.0, (0.25, 0.25, 0.27, 1),
                  mass=c.pan_mass / 5)
        # Sink: a static basin, origin at the centre of its footprint.
        sink = spec.worldbody.add_body(name=SINK, pos=[*c.sink_xy, 0.0])
        _open_box(sink, c.sink_inner_half, c.wall, c.sink_depth, 0.0, (0.75, 0.78, 0.8, 1))
        # Vegetable: one geom whose type and size are set per episode (built at the largest size, so the
        # compiled bounding volumes stay conservative).
        veg = spec.worldbody.add_body(name=VEGETABLE, pos=[*c.sink_xy, 0.05])
        veg.add_freejoint()
        big = max(max(c.vegetable_extent(v)) for v in VEGETABLES)
        veg.add_geom(name=VEGETABLE, type=mujoco.mjtGeom.mjGEOM_BOX, size=[big] * 3, mass=c.vegetable_mass,
                     rgba=[0.9, 0.2, 0.1, 1], friction=[1.0, 0.01, 0.003], condim=6)  # rolls little

    def bind(self, model, data) -> None:
        super().bind(model, data)
        self._ids = {n: model.body(n).id for n in (COOKER, LID, BUTTON, STOVE, PAN, SINK, VEGETABLE)}
        self._veg_geom = model.geom(VEGETABLE).id
        # geom_quat changes per episode (capsule): MuJoCo must not shortcut the geom's frame to the body's
        model.geom_sameframe[self._veg_geom] = 0
        lid_j, button_j = model.joint(LID_HINGE).id, model.joint(BUTTON_SLIDE).id
        self._lid_jid = lid_j
        self._lid_qadr, self._lid_dadr = int(model.jnt_qposadr[lid_j]), int(model.jnt_dofadr[lid_j])
        self._button_qadr, self._button_dadr = int(model.jnt_qposadr[button_j]), int(model.jnt_dofadr[button_j])
        self._veg_dadr = int(model.jnt_dofadr[model.body_jntadr[self._ids[VEGETABLE]]])
        self._pos0 = {n: model.body_pos[self._ids[n]].copy() for n in (COOKER, STOVE, SINK)}

    # --- episode ---------------------------------------------------------------------------------
    def footprints(self, centres: dict[str, np.ndarray], burner: str) -> dict[str, np.ndarray]:
        """Axis-aligned table footprints ``[x_lo, y_lo, x_hi, y_hi]`` of cooker (with its ledge), stove,
        sink and pan (on ``burner``) for body centres ``centres`` (xy of cooker, stove, sink)."""
        c = self.cfg
        ch, ph, sh = c.cooker_half, c.pan_inner_half + c.wall, c.sink_inner_half + c.wall
        (cx, cy), (sx, sy), (kx, ky) = centres[COOKER], centres[STOVE], centres[SINK]
        py = sy + (c.burner_offset if burner == "left" else -c.burner_offset)
        return {COOKER: np.array([cx - ch - c.ledge_depth, cy - ch, cx + ch, cy + ch]),
                STOVE: np.array([sx - c.stove_half[0], sy - c.stove_half[1], sx + c.stove_half[0],
                                 sy + c.stove_half[1]]),
                SINK: np.array([kx - sh, ky - sh, kx + sh, ky + sh]),
                PAN: np.array([sx - ph, py - ph, sx + ph, py + ph])}

    def layout_ok(self, centres: dict[str, np.ndarray], burner: str, margin: float = 0.004) -> bool:
        """No two of cooker, stove, sink overlap, and the pan touches neither cooker nor sink."""
        f = self.footprints(centres, burner)
        pairs = ((COOKER, STOVE), (COOKER, SINK), (STOVE, SINK), (PAN, SINK), (PAN, COOKER))
        return not any(np.all(f[a][:2] < f[b][2:] + margin) and np.all(f[b][:2] < f[a][2:] + margin)
                       for a, b in pairs)

    def reset(self, model, data, rng) -> None:
        c = self.cfg
        #: the episode's variant: pan burner, where the vegetable lies, which vegetable
        self.burner = str(rng.choice(BURNERS))
        self.spot = str(rng.choice(SPOTS))
        self.vegetable = str(rng.choice(list(c.vegetables)))
        for _ in range(10_000):
            centres = {n: self._pos0[n][:2] + rng.uniform(-c.jitter, c.jitter, 2) for n in (COOKER, STOVE, SINK)}
            if self.layout_ok(centres, self.burner):
                break
        else:
            raise RuntimeError(f"KitchenTask: no acceptable layout in 10000 samples (cooker, stove, sink and pan "
                               f"overlap); move cooker_xy / stove_xy / sink_xy apart in {c}.")
        for name, xy in centres.items():
            model.body_pos[self._ids[name], :2] = xy
        self._set_lid_spring(model, "latched")
        self.lid_released = False
        self.button_opened = False
        data.qpos[self._lid_qadr] = 0.0
        data.qvel[self._lid_dadr] = 0.0
        data.qpos[self._button_qadr] = 0.0
        data.qvel[self._button_dadr] = 0.0
        stove = model.body_pos[self._ids[STOVE]]
        pan_xy = stove[:2] + [0.0, c.burner_offset if self.burner == "left" else -c.burner_offset]
        set_free_pose(model, data, PAN, [*pan_xy, c.stove_height + 0.004 + 1e-4], 0.0)
        hz = self._set_vegetable(model, self.vegetable, rng)
        if self.spot == "pan":
            centre, floor = pan_xy, c.stove_height + 0.004 + c.wall
        else:
            centre, floor = model.body_pos[self._ids[SINK], :2], c.wall
        xy = centre + rng.uniform(-c.vegetable_jitter, c.vegetable_jitter, 2)
        set_free_pose(model, data, VEGETABLE, [*xy, floor + hz + 1e-3], rng.uniform(-np.pi, np.pi))

    def _set_vegetable(self, model, kind: str, rng) -> float:
        """Give the vegetable geom the shape ``kind`` with random size; returns its half height (m)."""
        gtype, ranges = VEGETABLES[kind]
        size = [float(rng.uniform(lo, hi)) for lo, hi in ranges]
        g, b, m = self._veg_geom, self._ids[VEGETABLE], self.cfg.vegetable_mass
        model.geom_type[g] = gtype
        model.geom_quat[g] = [1.0, 0.0, 0.0, 0.0]
        if gtype == int(mujoco.mjtGeom.mjGEOM_SPHERE):
            r = size[0]
            model.geom_size[g] = [r, 0.0, 0.0]
            half, inertia = (r, r, r), [0.4 * m * r ** 2] * 3
        elif gtype == int(mujoco.mjtGeom.mjGEOM_CAPSULE):
            r, hl = size
            model.geom_size[g] = [r, hl, 0.0]
            model.geom_quat[g] = [np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0]  # axis along body x
            half = (hl + r, r, r)
            iyy = m * ((2 * hl) ** 2 / 12 + r ** 2 / 4)
            inertia = [m * r ** 2 / 2, iyy, iyy]
        else:
            model.geom_size[g] = size
            half = tuple(size)
            a, b_, c_ = size
            inertia = [m * (b_ ** 2 + c_ ** 2) / 3, m * (a ** 2 + c_ ** 2) / 3, m * (a ** 2 + b_ ** 2) / 3]
        model.geom_rbound[g] = float(np.linalg.norm(half))
        # the geom-frame box: a capsule's axis is its geom z (turned onto the body's x by geom_quat)
        model.geom_aabb[g] = [0, 0, 0, half[1], half[2], half[0]] if gtype == int(
            mujoco.mjtGeom.mjGEOM_CAPSULE) else [0, 0, 0, *half]
        model.body_inertia[b] = inertia
        model.geom_rgba[g] = VEGETABLE_COLOURS[kind]
        self.props[6].half_extent = tuple(float(h) for h in half)
        return float(half[2])

    def _set_lid_spring(self, model, mode: str) -> None:
        """``"latched"``: a stiff spring holds the lid down. ``"opening"``: a spring drives it up.
        ``"free"``: no spring (hinge friction holds the lid where it is). The mode is task state (kept in
        snapshots); the spring lives in the model, hence ``sync_model``."""
        c = self.cfg
        if mode == "latched":
            model.jnt_stiffness[self._lid_jid], model.qpos_spring[self._lid_qadr] = 2.0, -0.05
        elif mode == "opening":
            model.jnt_stiffness[self._lid_jid], model.qpos_spring[self._lid_qadr] = c.lid_spring, c.lid_range
        elif mode == "free":
            model.jnt_stiffness[self._lid_jid] = 0.0
        else:
            raise ValueError(f"Unknown lid spring mode {mode!r}; choose 'latched', 'opening' or 'free'.")
        self._lid_mode = mode

    def sync_model(self, model) -> None:
        self._set_lid_spring(model, self._lid_mode)

    def after_step(self, model, data, embodiment: Embodiment) -> None:
        """The button releases the latch: the lid springs up to ``hold_angle``, then stays by friction;
        once pushed fully shut again it re-latches."""
        c = self.cfg
        if not self.lid_released and -data.qpos[self._button_qadr] >= c.press_depth:
            self.lid_released = self.button_opened = True
            self._set_lid_spring(model, "opening")
        elif self._lid_mode == "opening" and self.lid_angle(data) >= c.hold_angle:
            self._set_lid_spring(model, "free")
        elif self._lid_mode == "free" and self.lid_angle(data) < c.closed_angle:
            self.lid_released = False
            self._set_lid_spring(model, "latched")

    # --- state queries ---------------------------------------------------------------------------
    def lid_angle(self, data) -> float:
        """Hinge angle of the lid (rad, 0 = closed)."""
        return float(data.qpos[self._lid_qadr])

    def button_depth(self, data) -> float:
        """How far (m) the button is pressed in."""
        return float(-data.qpos[self._button_qadr])

    def vegetable_local(self, data) -> np.ndarray:
        """Vegetable centre [3] in the cooker frame (origin at the centre of its footprint)."""
        cid = self._ids[COOKER]
        return data.xmat[cid].reshape(3, 3).T @ (data.xpos[self._ids[VEGETABLE]] - data.xpos[cid])

    def in_cooker(self, data) -> bool:
        """The vegetable's centre lies inside the pot, below the rim."""
        c, p = self.cfg, self.vegetable_local(data)
        return bool(np.all(np.abs(p[:2]) < c.cooker_inner_half) and c.cooker_wall < p[2] < c.cooker_height)

    def over_cooker(self, data) -> bool:
        p = self.vegetable_local(data)
        return bool(np.all(np.abs(p[:2]) < self.cfg.cooker_inner_half))

    def held(self, model, data, embodiment: Embodiment) -> bool:
        """The vegetable is grasped: hand closed, vegetable at the grasp point and touched by the hand."""
        grasp, _ = embodiment.wrist_pose(data)
        vid = self._ids[VEGETABLE]
        return bool(embodiment.closure(model, data) > 0.15 and np.linalg.norm(data.xpos[vid] - grasp) < 0.05
                    and in_contact(model, data, vid, embodiment.contact_geom_ids))

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        c = self.cfg
        vid = self._ids[VEGETABLE]
        inside, closed = self.in_cooker(data), self.lid_angle(data) < c.closed_angle
        if inside and closed and self.button_opened:
            return TaskStatus(True, len(self.subgoals))
        if not self.lid_released:
            return TaskStatus(False, 0)
        held = self.held(model, data, embodiment)
        p = data.xpos[vid]
        if inside and not held:
            return TaskStatus(False, 5)
        if self.over_cooker(data) and (held or p[2] < c.cooker_height + 0.1):
            return TaskStatus(False, 4)
        if held and p[2] > self._resting_height(data) + 0.02:
            return TaskStatus(False, 3)
        grasp, _ = embodiment.wrist_pose(data)
        if held or np.linalg.norm(grasp - p) < 0.04:
            return TaskStatus(False, 2)
        return TaskStatus(False, 1)

    def _resting_height(self, data) -> float:
        """Height (m) of the vegetable's centre at rest in its starting container."""
        c = self.cfg
        floor = c.stove_height + 0.004 + c.wall if self.spot == "pan" else c.wall
        return floor + self.props[6].half_extent[2]
