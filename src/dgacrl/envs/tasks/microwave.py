"""Stretch task "Microwave" (paper Appendix, "Manipulation Tasks for Hello Robot Stretch 3").

Initial state: a microwave with its door closed stands on the right of the table, its open front facing
the robot (−x); a drink of random shape (can, bottle or carton) and colour stands inside it; a blue plate
lies at a random spot in the centre-left region of the counter.
Subgoals: (a) open the door; (b) reach toward the drink inside; (c) take the drink out; (d) place it onto
the plate. Success: the drink is out of the microwave, upright on the plate, released and at rest.

Geometry (world frame: x away from the robot, y to its left): the door hangs on a vertical hinge at the
microwave's right front edge and swings out to the right, clear of the way to the plate. A pull tab
(the "handle") sticks out beyond the left side wall at the door's free edge, so a gripper can pinch it
with one finger behind it. The hinge has friction, so the door stays where it is left.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dgacrl.envs.embodiments.base import Embodiment
from dgacrl.envs.props import Prop
from dgacrl.envs.tasks.base import Task, TaskConfig, TaskStatus, in_contact, set_free_pose

PREFIX = "microwave/"
SHELL = PREFIX + "shell"
DOOR = PREFIX + "door"
HINGE = PREFIX + "hinge"
HANDLE = PREFIX + "handle"
DRINK = PREFIX + "drink"
PLATE = PREFIX + "plate"
#: drink shapes: name -> (MuJoCo geom type, (min radius or half side, max), (min height, max)) in metres
DRINK_SHAPES: dict[str, tuple[int, tuple[float, float], tuple[float, float]]] = {
    "can": (int(mujoco.mjtGeom.mjGEOM_CYLINDER), (0.024, 0.029), (0.09, 0.115)),
    "bottle": (int(mujoco.mjtGeom.mjGEOM_CYLINDER), (0.02, 0.023), (0.12, 0.14)),
    "carton": (int(mujoco.mjtGeom.mjGEOM_BOX), (0.021, 0.026), (0.09, 0.12)),
}
BLUE = (0.15, 0.3, 0.85, 1.0)


@dataclass(frozen=True)
class MicrowaveConfig(TaskConfig):
    """Sizes (m, kg, rad) and randomization ranges of the Microwave task."""

    width: float = 0.24  # outer size of the shell along y
    depth: float = 0.24  # along x
    height: float = 0.22
    wall: float = 0.01
    front_x: float = 0.37  # x of the front face (the door plane) before jitter
    right_y: float = -0.275  # y of the right side (the hinge side) before jitter
    jitter: float = 0.01  # the microwave's position ~ U(±jitter) in x and y
    door_thickness: float = 0.012
    door_mass: float = 0.3
    door_damping: float = 0.4  # N·m·s/rad
    door_friction: float = 0.06  # N·m, keeps the door where it is left
    door_range: float = 1.92  # rad (110°), the hinge limit; articulation = angle / door_range
    open_angle: float = 1.31  # rad (75°) from which the door counts as open
    tab_width: float = 0.06  # how far the pull tab reaches beyond the left side wall
    tab_height: float = 0.1  # the tab spans the top tab_height of the door
    drink_mass: float = 0.12
    drink_depth: float = 0.085  # drink centre this far behind the front face
    drink_jitter: float = 0.01
    drink_shapes: tuple[str, ...] = ("can", "bottle", "carton")
    plate_radius: float = 0.065
    plate_thickness: float = 0.012
    plate_mass: float = 0.25
    plate_x: tuple[float, float] = (0.21, 0.31)  # the centre-left region of the counter
    plate_y: tuple[float, float] = (0.07, 0.2)
    upright_cos: float = 0.96  # the drink's axis within ~16° of vertical
    rest_speed: float = 0.05  # m/s

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.rest_speed <= 0:
            raise ValueError(f"Need rest_speed > 0; got {self.rest_speed=}.")
        unknown = [s for s in self.drink_shapes if s not in DRINK_SHAPES]
        if not self.drink_shapes or unknown:
            raise ValueError(f"drink_shapes={self.drink_shapes!r} must be a non-empty subset of "
                             f"{tuple(DRINK_SHAPES)}; drop {unknown}.")
        for name in ("width", "depth", "height", "wall", "door_thickness", "door_mass", "drink_mass",
                     "plate_radius", "plate_thickness", "plate_mass", "tab_width", "tab_height"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}.")
        if not 0 < self.open_angle < self.door_range <= np.pi:
            raise ValueError(f"Need 0 < open_angle < door_range <= pi; got {self.open_angle=} and "
                             f"{self.door_range=}.")
        if self.tab_height > self.height:
            raise ValueError(f"tab_height={self.tab_height} exceeds height={self.height}; lower it.")
        inner_h = self.height - 2 * self.wall
        tallest = max(DRINK_SHAPES[s][2][1] for s in self.drink_shapes)
        if tallest > inner_h - 0.02:
            raise ValueError(f"The tallest drink ({tallest} m) does not fit the cavity "
                             f"({inner_h:.3f} m high): raise height to >= {tallest + 0.02 + 2 * self.wall:.3f}.")
        widest = max(DRINK_SHAPES[s][1][1] for s in self.drink_shapes) * np.sqrt(2)
        if not widest + self.drink_jitter < self.drink_depth < self.depth - self.wall - widest - self.drink_jitter:
            raise ValueError(f"drink_depth={self.drink_depth} puts the drink outside the cavity; choose it in "
                             f"({widest + self.drink_jitter:.3f}, "
                             f"{self.depth - self.wall - widest - self.drink_jitter:.3f}).")
        for name in ("plate_x", "plate_y"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name}={getattr(self, name)} must be (low, high) with low <= high.")
        if not 0 < self.upright_cos <= 1:
            raise ValueError(f"upright_cos must be in (0, 1], got {self.upright_cos}.")

    @property
    def door_width(self) -> float:
        """Width (m) of the door panel (= the shell's width; the tab comes on top of it)."""
        return self.width


def _box(body, half, pos, rgba, **kw):
    return body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(pos), rgba=list(rgba), **kw)


class MicrowaveTask(Task):
    """Take the drink out of the microwave and put it upright on the blue plate. Props (token order):
    0 microwave shell, 1 door (articulation = hinge angle / ``door_range``), 2 handle (the pull tab),
    3 drink, 4 plate."""

    name = "microwave"
    instruction = "take the drink out of the microwave and put it on the blue plate"
    subgoals = ("open_door", "reach_drink", "take_out", "place_on_plate")

    def __init__(self, cfg: MicrowaveConfig = MicrowaveConfig()):
        self.cfg = cfg
        c = cfg
        self.props = [
            Prop(SHELL, "microwave", (c.depth / 2, c.width / 2, c.height / 2)),
            Prop(DOOR, "door", (c.door_thickness / 2, c.door_width / 2, c.height / 2), joint=HINGE,
                 joint_range=(0.0, c.door_range)),
            Prop(HANDLE, "handle", (c.door_thickness / 2, c.tab_width / 2, c.tab_height / 2)),
            Prop(DRINK, "drink", (0.025, 0.025, 0.05)),  # half-extent set per episode (shape)
            Prop(PLATE, "plate", (c.plate_radius, c.plate_radius, c.plate_thickness / 2)),
        ]

    # --- scene -----------------------------------------------------------------------------------
    def build(self, spec: mujoco.MjSpec) -> None:
        c = self.cfg
        grey, dark = (0.82, 0.82, 0.84, 1.0), (0.2, 0.2, 0.22, 1.0)
        # Shell: body origin at the centre of its footprint (z = 0 on the table); open towards −x.
        shell = spec.worldbody.add_body(name=SHELL, pos=[c.front_x + c.depth / 2, c.right_y + c.width / 2, 0])
        d, w, h, t = c.depth / 2, c.width / 2, c.height / 2, c.wall / 2
        _box(shell, (d, w, t), (0, 0, t), grey)  # floor
        _box(shell, (d, w, t), (0, 0, c.height - t), grey)  # roof
        _box(shell, (t, w, h), (d - t, 0, h), grey)  # back
        _box(shell, (d, t, h), (0, w - t, h), grey)  # left
        _box(shell, (d, t, h), (0, -w + t, h), grey)  # right (hinge side)
        # Door: body origin at the panel centre; the hinge runs along its right (−y) edge.
        td = c.door_thickness / 2
        door = shell.add_body(name=DOOR, pos=[-d - td, 0, h])
        unit = np.degrees(1.0) if spec.compiler.degree else 1.0  # MjSpec reads hinge ranges in its unit
        door.add_joint(name=HINGE, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], pos=[0, -w, 0],
                       range=[0.0, c.door_range * unit], limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                       damping=c.door_damping, frictionloss=c.door_friction, armature=0.002)
        _box(door, (td, w, h), (0, 0, 0), dark, mass=c.door_mass)
        handle = door.add_body(name=HANDLE, pos=[0, w + c.tab_width / 2, h - c.tab_height / 2])
        _box(handle, (td, c.tab_width / 2, c.tab_height / 2), (0, 0, 0), grey, mass=0.02,
             friction=[1.2, 0.02, 0.0005])
        # A static parent is welded to the world, so MuJoCo's parent-child filter does not apply here.
        spec.add_exclude(bodyname1=SHELL, bodyname2=DOOR)
        spec.add_exclude(bodyname1=SHELL, bodyname2=HANDLE)
        # Drink: one geom whose type and size are set per episode (built at the largest size, so the
        # compiled bounding volumes stay conservative).
        drink = spec.worldbody.add_body(name=DRINK, pos=[0.45, -0.15, 0.1])
        drink.add_freejoint()
        r_max = max(DRINK_SHAPES[s][1][1] for s in DRINK_SHAPES)
        hz_max = max(DRINK_SHAPES[s][2][1] for s in DRINK_SHAPES) / 2
        drink.add_geom(name=DRINK, type=mujoco.mjtGeom.mjGEOM_BOX, size=[r_max, r_max, hz_max],
                       mass=c.drink_mass, rgba=[0.8, 0.2, 0.2, 1], friction=[1.0, 0.01, 0.0002], condim=4)
        plate = spec.worldbody.add_body(name=PLATE, pos=[0.26, 0.13, c.plate_thickness / 2])
        plate.add_freejoint()
        plate.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[c.plate_radius, c.plate_thickness / 2, 0],
                       mass=c.plate_mass, rgba=list(BLUE), friction=[1.0, 0.01, 0.0002])

    def bind(self, model, data) -> None:
        super().bind(model, data)
        self._shell_id = model.body(SHELL).id
        self._door_id = model.body(DOOR).id
        self._drink_id = model.body(DRINK).id
        self._plate_id = model.body(PLATE).id
        self._drink_geom = model.geom(DRINK).id
        self._hinge_qadr = int(model.jnt_qposadr[model.joint(HINGE).id])
        self._hinge_dadr = int(model.jnt_dofadr[model.joint(HINGE).id])
        self._drink_dadr = int(model.jnt_dofadr[model.body_jntadr[self._drink_id]])
        self._shell_pos0 = model.body_pos[self._shell_id].copy()

    # --- episode ---------------------------------------------------------------------------------
    def reset(self, model, data, rng) -> None:
        c = self.cfg
        jitter = rng.uniform(-c.jitter, c.jitter, 2)
        model.body_pos[self._shell_id, :2] = self._shell_pos0[:2] + jitter
        data.qpos[self._hinge_qadr] = 0.0
        data.qvel[self._hinge_dadr] = 0.0
        self.drink_shape = str(rng.choice(list(c.drink_shapes)))
        half_height = self._set_drink_shape(model, self.drink_shape, rng)
        front = c.front_x + jitter[0]
        centre_y = c.right_y + c.width / 2 + jitter[1]
        drink_xy = [front + c.drink_depth, centre_y] + rng.uniform(-c.drink_jitter, c.drink_jitter, 2)
        set_free_pose(model, data, DRINK, [*drink_xy, c.wall + half_height + 1e-4], rng.uniform(-np.pi, np.pi))
        for _ in range(10_000):
            plate_xy = rng.uniform([c.plate_x[0], c.plate_y[0]], [c.plate_x[1], c.plate_y[1]])
            if self.plate_clear(plate_xy, front, centre_y):
                break
        else:
            raise RuntimeError(f"MicrowaveTask: no plate position in plate_x={c.plate_x}, plate_y={c.plate_y} "
                               "clear of the microwave and its door's swing in 10000 samples; move the region.")
        set_free_pose(model, data, PLATE, [*plate_xy, c.plate_thickness / 2 + 1e-4], 0.0)
        model.geom_rgba[self._drink_geom] = [*rng.uniform(0.1, 0.95, 3), 1.0]

    def plate_clear(self, plate_xy: np.ndarray, front: float, centre_y: float, margin: float = 0.01) -> bool:
        """Whether a plate at ``plate_xy`` [2] keeps clear of the shell (front face at x = ``front``,
        centre at y = ``centre_y``) and of the disc the door sweeps about its hinge."""
        c = self.cfg
        r = c.plate_radius + margin
        hinge = np.array([front - c.door_thickness / 2, centre_y - c.width / 2])
        in_shell = (front - r < plate_xy[0] < front + c.depth + r) and abs(plate_xy[1] - centre_y) < c.width / 2 + r
        return bool(not in_shell and np.linalg.norm(plate_xy - hinge) > c.door_width + r)

    def _set_drink_shape(self, model, shape: str, rng) -> float:
        """Give the drink geom the episode's ``shape`` with random size; returns its half height (m).
        Mass stays ``drink_mass``; the inertia is that of the solid shape."""
        gtype, (r_lo, r_hi), (h_lo, h_hi) = DRINK_SHAPES[shape]
        r, hz = rng.uniform(r_lo, r_hi), rng.uniform(h_lo, h_hi) / 2
        g, b, m = self._drink_geom, self._drink_id, self.cfg.drink_mass
        model.geom_type[g] = gtype
        if gtype == int(mujoco.mjtGeom.mjGEOM_CYLINDER):
            model.geom_size[g] = [r, hz, 0.0]
            ixx = m * (3 * r ** 2 + (2 * hz) ** 2) / 12
            inertia = [ixx, ixx, m * r ** 2 / 2]
        else:
            model.geom_size[g] = [r, r, hz]
            inertia = [m * (r ** 2 + hz ** 2) / 3, m * (r ** 2 + hz ** 2) / 3, m * 2 * r ** 2 / 3]
        model.geom_rbound[g] = float(np.sqrt(2 * r ** 2 + hz ** 2))
        model.geom_aabb[g] = [0, 0, 0, r, r, hz]
        model.body_inertia[b] = inertia
        self.props[3].half_extent = (float(r), float(r), float(hz))
        return float(hz)

    # --- state queries ---------------------------------------------------------------------------
    def door_angle(self, data) -> float:
        """Hinge angle (rad, 0 = closed)."""
        return float(data.qpos[self._hinge_qadr])

    def drink_local(self, data) -> np.ndarray:
        """Drink centre [3] in the shell frame (origin at the centre of the footprint)."""
        rel = data.xpos[self._drink_id] - data.xpos[self._shell_id]
        return data.xmat[self._shell_id].reshape(3, 3).T @ rel

    def drink_inside(self, data) -> bool:
        """Whether the drink's centre lies within the microwave's cavity (walls included)."""
        c, p = self.cfg, self.drink_local(data)
        return bool(abs(p[0]) < c.depth / 2 and abs(p[1]) < c.width / 2 and 0 < p[2] < c.height)

    def held(self, model, data, embodiment: Embodiment) -> bool:
        """The drink is grasped: hand closed around it (grasp point near its axis) and touching it."""
        grasp, _ = embodiment.wrist_pose(data)
        return bool(embodiment.closure(model, data) > 0.15
                    and np.linalg.norm(data.xpos[self._drink_id] - grasp) < 0.06
                    and in_contact(model, data, self._drink_id, embodiment.contact_geom_ids))

    def on_plate(self, data) -> bool:
        """The drink stands upright on the plate: its axis near vertical, its centre within the plate's
        rim, its bottom on the plate's top face."""
        c = self.cfg
        p, q = data.xpos[self._drink_id], data.xpos[self._plate_id]
        axis_z = float(data.xmat[self._drink_id].reshape(3, 3)[2, 2])
        bottom = p[2] - self.props[3].half_extent[2] * axis_z
        plate_top = q[2] + c.plate_thickness / 2
        return bool(axis_z >= c.upright_cos and np.linalg.norm(p[:2] - q[:2]) < c.plate_radius - 0.01
                    and abs(bottom - plate_top) < 0.012)

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        c = self.cfg
        inside = self.drink_inside(data)
        speed = float(np.linalg.norm(data.qvel[self._drink_dadr:self._drink_dadr + 3]))
        touched = in_contact(model, data, self._drink_id, embodiment.contact_geom_ids)
        if not inside and self.on_plate(data) and speed < c.rest_speed and not touched:
            return TaskStatus(True, len(self.subgoals))
        if not inside:
            return TaskStatus(False, 3)
        door_open = self.door_angle(data) >= c.open_angle
        grasp, _ = embodiment.wrist_pose(data)
        near = np.linalg.norm(grasp - data.xpos[self._drink_id]) < 0.04
        if door_open and (near or self.held(model, data, embodiment)):
            return TaskStatus(False, 2)
        if door_open:
            return TaskStatus(False, 1)
        return TaskStatus(False, 0)
