"""Stretch task "Basketball" (paper Appendix, "Manipulation Tasks for Hello Robot Stretch 3").

Initial state: a mini basketball hoop mounted at the back-left of the workspace (larger x, +y) above an
open box that catches the ball; a small ball on the seat of a small sofa, at a random spot on the seat.
Subgoals: (a) reach toward the ball; (b) grasp it from the sofa; (c) lift it and move it toward the
hoop; (d) drop it through the hoop.
Success: the ball has passed through the hoop (latched in ``after_step`` when its centre crosses the
ring's plane downwards inside the ring) and rests in the box, released.

The ball is a light 6 cm sphere (small enough for the Stretch gripper's ~11 cm and the hand's ~9 cm
opening; the real task's mini basketball is larger). The hoop is a ring of capsules on a pole, the
sofa a seat block with a backrest; hoop, box and sofa are static bodies at fixed poses.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import mujoco
import numpy as np

from dgacrl.envs.embodiments.base import Embodiment
from dgacrl.envs.props import Prop
from dgacrl.envs.tasks.base import Task, TaskConfig, TaskStatus, in_contact, set_free_pose

PREFIX = "basketball/"
BALL = PREFIX + "ball"
SOFA = PREFIX + "sofa"
HOOP = PREFIX + "hoop"
BOX = PREFIX + "box"


@dataclass(frozen=True)
class BasketballConfig(TaskConfig):
    """Sizes (m, kg), fixed poses and the ball's randomization range of the Basketball task.

    Defaults keep every prop and every expert waypoint inside the Stretch's guaranteed reach
    (x in [0.15, 0.48], y in [-0.28, 0.28], z <= 0.4 above the table).
    """

    ball_radius: float = 0.03
    ball_mass: float = 0.03
    # hoop: a horizontal ring (centre, radius of the tube's centreline, tube radius) of n capsules
    hoop_center: tuple[float, float, float] = (0.40, 0.16, 0.24)
    hoop_radius: float = 0.06
    hoop_tube: float = 0.006
    hoop_segments: int = 8
    # catching box under the hoop (centred under the ring)
    box_inner_half: float = 0.075
    box_wall: float = 0.006
    box_height: float = 0.06
    # sofa: seat block + backrest at the far (+x) side
    sofa_center: tuple[float, float] = (0.26, -0.14)
    seat_half: tuple[float, float, float] = (0.08, 0.11, 0.02)  # seat top at 2 * seat_half[2]
    back_thickness: float = 0.03
    back_height: float = 0.08  # above the seat top
    # ball start on the seat, relative to the sofa centre ~ U(-a, a) per axis
    ball_x_range: float = 0.035
    ball_y_range: float = 0.07
    rest_speed: float = 0.05  # m/s, "rests"
    reach_distance: float = 0.06  # m between grasp point and ball centre for "reached"

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("ball_radius", "ball_mass", "hoop_radius", "hoop_tube", "box_inner_half", "box_wall",
                     "box_height", "back_thickness", "back_height", "rest_speed", "reach_distance"):
            if getattr(self, name) <= 0:
                raise ValueError(f"BasketballConfig.{name} must be positive, got {getattr(self, name)}.")
        if min(self.seat_half) <= 0:
            raise ValueError(f"seat_half must be positive, got {self.seat_half}.")
        if self.hoop_segments < 3:
            raise ValueError(f"hoop_segments must be >= 3 to close a ring, got {self.hoop_segments}.")
        if self.hoop_radius - self.hoop_tube <= self.ball_radius * 1.2:
            raise ValueError(f"The ball (radius {self.ball_radius}) does not pass the ring: raise hoop_radius "
                             f"(now {self.hoop_radius}) above {self.ball_radius * 1.2 + self.hoop_tube:.3f}.")
        if self.box_inner_half <= self.hoop_radius:
            raise ValueError(f"box_inner_half={self.box_inner_half} must exceed hoop_radius={self.hoop_radius} "
                             "so that a ball through the ring lands in the box.")
        if self.hoop_center[2] <= self.box_height + 2 * self.ball_radius:
            raise ValueError(f"hoop_center z={self.hoop_center[2]} must be above the box rim plus the ball "
                             f"({self.box_height + 2 * self.ball_radius:.3f}).")
        if self.ball_x_range < 0 or self.ball_y_range < 0:
            raise ValueError(f"Got ball_x_range={self.ball_x_range}, ball_y_range={self.ball_y_range}; "
                             "half-ranges must be >= 0.")
        usable_x = self.seat_half[0] - self.back_thickness / 2 - self.ball_radius
        if self.ball_x_range > usable_x or self.ball_y_range > self.seat_half[1] - self.ball_radius:
            raise ValueError(f"The ball's start range ({self.ball_x_range}, {self.ball_y_range}) leaves the "
                             f"seat; keep it within ({usable_x:.3f}, {self.seat_half[1] - self.ball_radius:.3f}).")

    @property
    def seat_top(self) -> float:
        return 2 * self.seat_half[2]

    @property
    def seat_center_x(self) -> float:
        """x of the free part of the seat (in front of the backrest)."""
        return self.sofa_center[0] - self.back_thickness / 2


class BasketballTask(Task):
    name = "basketball"
    instruction = "put the ball through the hoop"
    subgoals = ("reach", "grasp", "lift_move", "drop")

    def __init__(self, cfg: BasketballConfig = BasketballConfig()):
        self.cfg = cfg
        c = cfg
        r = c.ball_radius
        outer = c.box_inner_half + c.box_wall
        ring = c.hoop_radius + c.hoop_tube
        self.props = [
            Prop(BALL, "ball", (r, r, r)),
            Prop(SOFA, "sofa", (c.seat_half[0], c.seat_half[1], (c.seat_top + c.back_height) / 2)),
            Prop(HOOP, "hoop", (ring, ring, c.hoop_tube)),
            Prop(BOX, "box", (outer, outer, c.box_height / 2)),
        ]

    # --- scene ---------------------------------------------------------------------------------
    def build(self, spec: mujoco.MjSpec) -> None:
        c = self.cfg
        box_t, cap = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CAPSULE
        ball = spec.worldbody.add_body(name=BALL, pos=[c.seat_center_x, c.sofa_center[1], c.seat_top + c.ball_radius])
        ball.add_freejoint()
        ball.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[c.ball_radius, 0, 0], mass=c.ball_mass,
                      rgba=[0.95, 0.45, 0.1, 1], friction=[1.0, 0.01, 0.002], condim=6)
        # Sofa: seat block and backrest (static, origin on the table under the seat's centre).
        sofa = spec.worldbody.add_body(name=SOFA, pos=[*c.sofa_center, 0.0])
        cushion = dict(type=box_t, rgba=[0.45, 0.3, 0.55, 1], friction=[1.0, 0.01, 0.002])
        sofa.add_geom(size=list(c.seat_half), pos=[0, 0, c.seat_half[2]], **cushion)
        back_h = (c.seat_top + c.back_height) / 2
        sofa.add_geom(size=[c.back_thickness / 2, c.seat_half[1], back_h],
                      pos=[c.seat_half[0] - c.back_thickness / 2, 0, back_h], **cushion)
        # Hoop: a ring of capsules in the horizontal plane z = hoop_center z, on a pole at its back (+x).
        hx, hy, hz = c.hoop_center
        hoop = spec.worldbody.add_body(name=HOOP, pos=[hx, hy, hz])
        metal = dict(type=cap, rgba=[0.9, 0.2, 0.15, 1], friction=[0.6, 0.005, 0.0001])
        angles = np.linspace(0.0, 2 * np.pi, c.hoop_segments + 1)
        for a0, a1 in itertools.pairwise(angles):
            p0 = c.hoop_radius * np.array([np.cos(a0), np.sin(a0), 0.0])
            p1 = c.hoop_radius * np.array([np.cos(a1), np.sin(a1), 0.0])
            hoop.add_geom(size=[c.hoop_tube, 0, 0], fromto=[*p0, *p1], **metal)
        pole_x = c.box_inner_half + c.box_wall + 0.015
        post = dict(type=cap, rgba=[0.6, 0.6, 0.65, 1])
        hoop.add_geom(size=[0.008, 0, 0], fromto=[pole_x, 0, -hz, pole_x, 0, 0.02], **post)  # pole
        hoop.add_geom(size=[0.005, 0, 0], fromto=[c.hoop_radius + c.hoop_tube, 0, 0, pole_x, 0, 0.02], **post)
        # Catching box under the ring (static, origin at the bottom of its floor).
        box = spec.worldbody.add_body(name=BOX, pos=[hx, hy, 0.0])
        h, w, a = c.box_height / 2, c.box_wall / 2, c.box_inner_half + c.box_wall / 2
        wall = dict(type=box_t, rgba=[0.25, 0.45, 0.8, 1])
        box.add_geom(size=[a + w, a + w, w], pos=[0, 0, w], **wall)  # floor
        for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            size = [w, a + w, h] if sx else [a + w, w, h]
            box.add_geom(size=size, pos=[sx * a, sy * a, h], **wall)

    def bind(self, model, data) -> None:
        super().bind(model, data)
        self._ball_id = model.body(BALL).id
        self._ball_dadr = model.jnt_dofadr[model.body_jntadr[self._ball_id]]
        self._sofa_geoms = np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] == model.body(SOFA).id])

    # --- episode -------------------------------------------------------------------------------
    def reset(self, model, data, rng) -> None:
        c = self.cfg
        offset = rng.uniform([-c.ball_x_range, -c.ball_y_range], [c.ball_x_range, c.ball_y_range])
        #: this episode's ball start xy ``[2]``
        self.ball_start = np.array([c.seat_center_x, c.sofa_center[1]]) + offset
        set_free_pose(model, data, BALL, [*self.ball_start, c.seat_top + c.ball_radius + 1e-4],
                      rng.uniform(-np.pi, np.pi))
        self._prev_ball = None
        #: latched in ``after_step``: the ball's centre crossed the ring's plane downwards inside the ring
        self.passed = False

    # --- state queries -------------------------------------------------------------------------
    def ball_pos(self, data) -> np.ndarray:
        return data.xpos[self._ball_id].copy()

    def ball_speed(self, data) -> float:
        d = self._ball_dadr
        return float(np.linalg.norm(data.qvel[d:d + 3]))

    def touched(self, model, data, embodiment: Embodiment) -> bool:
        return in_contact(model, data, self._ball_id, embodiment.contact_geom_ids)

    def held(self, model, data, embodiment: Embodiment) -> bool:
        """The ball is grasped: hand closed, ball at the grasp point and touched by the hand."""
        grasp_pos, _ = embodiment.wrist_pose(data)
        return bool(embodiment.closure(model, data) > 0.15
                    and np.linalg.norm(self.ball_pos(data) - grasp_pos) < self.cfg.ball_radius + 0.02
                    and self.touched(model, data, embodiment))

    def in_ring(self, xy: np.ndarray) -> bool:
        """Whether a ball centre at ``xy`` lies inside the ring's clear opening (the ball fits through)."""
        c = self.cfg
        return bool(np.linalg.norm(np.asarray(xy) - np.array(c.hoop_center[:2]))
                    < c.hoop_radius - c.hoop_tube - 0.5 * c.ball_radius)

    def in_box(self, data) -> bool:
        """The ball's centre is within the box's walls and below its rim."""
        c = self.cfg
        rel = self.ball_pos(data) - np.array([*c.hoop_center[:2], 0.0])
        return bool(np.all(np.abs(rel[:2]) < c.box_inner_half) and rel[2] < c.box_height)

    # --- task state ----------------------------------------------------------------------------
    def after_step(self, model, data, embodiment: Embodiment) -> None:
        p = self.ball_pos(data)
        z_h = self.cfg.hoop_center[2]
        prev = self._prev_ball
        if not self.passed and prev is not None and prev[2] > z_h >= p[2]:
            s = (prev[2] - z_h) / (prev[2] - p[2])  # where the centre crossed the ring's plane
            if self.in_ring(prev[:2] + s * (p[:2] - prev[:2])):
                self.passed = True
        self._prev_ball = p

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        c = self.cfg
        p = self.ball_pos(data)
        touched = self.touched(model, data, embodiment)
        if self.passed and self.in_box(data) and self.ball_speed(data) < c.rest_speed and not touched:
            return TaskStatus(True, len(self.subgoals))
        held = self.held(model, data, embodiment)
        lifted = p[2] - c.ball_radius > c.seat_top + 0.02
        near_hoop = np.linalg.norm(p[:2] - np.array(c.hoop_center[:2])) < c.hoop_radius + 0.05
        if self.passed or (near_hoop and p[2] > c.hoop_center[2]):  # carried over the ring or dropping
            return TaskStatus(False, 3)
        if held and lifted:
            return TaskStatus(False, 2)
        grasp_pos, _ = embodiment.wrist_pose(data)
        if np.linalg.norm(grasp_pos - p) < c.reach_distance:
            return TaskStatus(False, 1)
        return TaskStatus(False, 0)
