"""Stretch task "Socks" (paper Appendix, "Manipulation Tasks for Hello Robot Stretch 3").

Initial state: two socks at random positions on the tabletop; a drawer, initially open; a basket on
either the left or the right side of the table, empty or holding one of the two socks.
Subgoals: (a) pick one sock; (b) place it into the drawer; (c) pick the remaining sock; (d) place it
into the drawer; (e) close the drawer.
Success: both socks are inside the drawer and the drawer is fully closed.

Scene (world frame: base at the origin looking along +x, table top z = 0): a static cabinet (top plate,
two side walls, a back wall) whose drawer, an open-top tray on a slide joint along world x, opens
towards the robot (−x); closing it is a push along +x on its front panel, opening it a pull on the pull
tab in the middle of that panel (a fin to pinch). The slide has damping and dry
friction, so the drawer stays where it is pushed. A sock is a light rigid box (a rolled-up sock, not
cloth). The basket is a static open box (its position changes per episode through ``model.body_pos``).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dgacrl.envs.embodiments.base import Embodiment
from dgacrl.envs.props import Prop
from dgacrl.envs.tasks.base import Task, TaskConfig, TaskStatus, in_contact, set_free_pose

PREFIX = "socks/"
CABINET = PREFIX + "cabinet"
DRAWER = PREFIX + "drawer"
DRAWER_JOINT = PREFIX + "drawer_slide"
DRAWER_TAB = PREFIX + "drawer_tab"  # the pull tab geom (part of the drawer body)
SOCKS = (PREFIX + "sock_1", PREFIX + "sock_2")
BASKET = PREFIX + "basket"
#: rgba of the two socks (randomized colours of the paper are a rendering detail; the tokens carry none)
SOCK_RGBA = ((0.9, 0.35, 0.55, 1.0), (0.3, 0.7, 0.9, 1.0))

Rect = tuple[float, float, float, float]  # (x_lo, x_hi, y_lo, y_hi), world xy


@dataclass(frozen=True)
class SocksConfig(TaskConfig):
    """Sizes (m, kg), drawer dynamics and randomization ranges of the Socks task.

    The drawer body's origin is the centre of its tray floor's underside; ``drawer_closed_x`` is the x
    of that origin when the drawer is shut, ``drawer_travel`` how far it slides out towards the robot.
    """

    sock_half: tuple[float, float, float] = (0.04, 0.02, 0.015)  # a rolled-up sock, 8 × 4 × 3 cm
    sock_mass: float = 0.03
    drawer_inner_half: tuple[float, float] = (0.07, 0.075)  # tray inside, half x and half y
    drawer_wall: float = 0.008
    drawer_height: float = 0.05  # tray side walls, from the floor's underside
    drawer_face_height: float = 0.058  # front panel (pushed to close)
    #: the pull tab: a fin on the middle of the front panel's outer face, its top flush with the panel's,
    #: sticking out ``tab_length`` towards the robot; a gripper pinches its sides to pull the drawer out
    tab_length: float = 0.05
    tab_thickness: float = 0.012
    tab_height: float = 0.028
    drawer_lift: float = 0.003  # gap between the tray and the table top
    drawer_closed_x: float = 0.49
    drawer_travel: float = 0.14
    drawer_mass: float = 0.4
    drawer_damping: float = 4.0  # N s/m on the slide
    drawer_frictionloss: float = 0.6  # N of dry friction on the slide: it stays where pushed
    open_range: tuple[float, float] = (0.9, 1.0)  # initial opening, fraction of the travel
    closed_tol: float = 0.008  # m from the shut end that count as "fully closed"
    cabinet_height: float = 0.072  # top of the cabinet's top plate
    cabinet_wall: float = 0.01
    basket_inner_half: float = 0.1
    basket_wall: float = 0.008
    basket_height: float = 0.045
    basket_x: float = 0.36  # basket centre x; y = ±basket_y (left / right)
    basket_y: float = 0.22
    basket_jitter: float = 0.01  # m of uniform jitter of the basket centre
    p_sock_in_basket: float = 0.5  # probability that the basket holds one of the socks
    basket_sock_jitter: float = 0.012  # m around the basket centre
    #: xy region where table socks are sampled (inside the Stretch reach box)
    sock_x_range: tuple[float, float] = (0.16, 0.42)
    sock_y_range: tuple[float, float] = (-0.26, 0.26)
    sock_yaw: float = 0.5  # sock yaw ~ U(-a, a) about the x-aligned pose
    min_separation: float = 0.13  # m between two table socks (centres)
    #: the open fingers, modelled as discs of ``finger_radius`` (m) at ``finger_reach`` (m) from the sock
    #: centre along its local y (the finger-opening direction), must fit beside a table sock without
    #: landing on the basket, the drawer or the cabinet (Stretch SG3 open tips: ~8 cm; hand: 7 cm)
    finger_reach: float = 0.075
    finger_radius: float = 0.02
    obstacle_margin: float = 0.015  # m between a table sock's footprint and any obstacle
    rest_speed: float = 0.05  # m/s

    def __post_init__(self) -> None:
        super().__post_init__()
        hx, hy, hz = self.sock_half
        if min(self.sock_half) <= 0 or self.sock_mass <= 0:
            raise ValueError(f"Got {self.sock_half=} and {self.sock_mass=}; sizes and mass must be > 0.")
        ix, iy = self.drawer_inner_half
        if ix < hx + 0.005 or iy < 2 * hy + 0.01:
            raise ValueError(f"Got {self.drawer_inner_half=} for {self.sock_half=}: the tray must hold two "
                             f"socks side by side (inner half x >= {hx + 0.005:.3f}, half y >= "
                             f"{2 * hy + 0.01:.3f}); enlarge drawer_inner_half.")
        if self.drawer_travel < 2 * ix:
            raise ValueError(f"Got {self.drawer_travel=} < the tray length {2 * ix:.3f}: an open drawer "
                             "would keep part of the tray under the cabinet; raise drawer_travel.")
        if not 0 < self.open_range[0] <= self.open_range[1] <= 1:
            raise ValueError(f"open_range must satisfy 0 < lo <= hi <= 1, got {self.open_range=}.")
        if not 0 < self.closed_tol < self.open_range[0] * self.drawer_travel:
            raise ValueError(f"Got {self.closed_tol=}; it must be > 0 and below the initial opening "
                             f"{self.open_range[0] * self.drawer_travel:.3f} m.")
        if self.drawer_height <= hz * 2 + 0.008 or self.drawer_face_height < self.drawer_height:
            raise ValueError(f"Got {self.drawer_height=} and {self.drawer_face_height=}: the tray walls "
                             f"must be taller than a sock ({2 * hz:.3f} m) plus the floor, and the front "
                             "panel at least as tall as the walls.")
        if min(self.tab_length, self.tab_thickness, self.tab_height) <= 0 or self.tab_height > self.drawer_face_height:
            raise ValueError(f"Got {self.tab_length=}, {self.tab_thickness=}, {self.tab_height=}: the pull tab "
                             f"needs positive sizes and no more height than the front panel ({self.drawer_face_height}).")
        if self.cabinet_height <= self.drawer_lift + self.drawer_face_height + self.cabinet_wall:
            raise ValueError(f"Got {self.cabinet_height=}: the drawer (lift + face height + top plate "
                             f"= {self.drawer_lift + self.drawer_face_height + self.cabinet_wall:.3f} m) "
                             "must fit under it; raise cabinet_height or lower drawer_face_height.")
        if self.basket_inner_half < hx + 0.01 or self.basket_height <= 0:
            raise ValueError(f"Got {self.basket_inner_half=} and {self.basket_height=}: the basket must "
                             f"hold a sock (inner half >= {hx + 0.01:.3f}) and have walls (> 0).")
        gap = self.basket_y - self.basket_inner_half - self.basket_wall - self.basket_jitter - self.cabinet_half_y
        if gap < 0.002:
            raise ValueError(f"Got {self.basket_y=}: the basket (inner half {self.basket_inner_half}, jitter "
                             f"{self.basket_jitter}) would touch the drawer (half width {self.cabinet_half_y:.3f}); "
                             f"raise basket_y by at least {0.002 - gap:.3f}.")
        if not 0.0 <= self.p_sock_in_basket <= 1.0:
            raise ValueError(f"p_sock_in_basket must be a probability in [0, 1], got {self.p_sock_in_basket=}.")
        for name in ("sock_x_range", "sock_y_range"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name} must be (lo, hi) with lo <= hi, got {name}={(lo, hi)}.")

    # --- derived geometry (world frame) ----------------------------------------------------------
    @property
    def face_offset(self) -> float:
        """x of the front panel's outer face relative to the drawer origin (negative: towards the robot)."""
        return -(self.drawer_inner_half[0] + self.drawer_wall)

    @property
    def cabinet_half_y(self) -> float:
        return self.drawer_inner_half[1] + self.drawer_wall + 0.005 + self.cabinet_wall

    def cabinet_rect(self) -> Rect:
        x0 = self.drawer_closed_x + self.face_offset
        x1 = self.drawer_closed_x + self.drawer_inner_half[0] + self.drawer_wall + 0.005 + self.cabinet_wall
        return (x0, x1, -self.cabinet_half_y, self.cabinet_half_y)

    @property
    def tab_center(self) -> tuple[float, float, float]:
        """Centre of the pull tab in the drawer frame (x towards the back, z up from the floor's underside)."""
        return (self.face_offset - self.tab_length / 2, 0.0, self.drawer_face_height - self.tab_height / 2)

    def tray_rect(self, opening: float) -> Rect:
        """Outer footprint of the tray (with its front panel and pull tab) at ``opening`` m out."""
        cx = self.drawer_closed_x - opening
        ox = self.drawer_inner_half[0] + self.drawer_wall
        return (cx - ox - self.tab_length, cx + ox, -self.cabinet_half_y, self.cabinet_half_y)

    def basket_rect(self, center: np.ndarray) -> Rect:
        o = self.basket_inner_half + self.basket_wall
        return (center[0] - o, center[0] + o, center[1] - o, center[1] + o)


def rect_distance(p: np.ndarray, rect: Rect) -> float:
    """Distance from the xy point ``p`` to the rectangle ``rect`` (0 inside)."""
    x0, x1, y0, y1 = rect
    dx = max(x0 - p[0], 0.0, p[0] - x1)
    dy = max(y0 - p[1], 0.0, p[1] - y1)
    return float(np.hypot(dx, dy))


class SocksTask(Task):
    """Put both socks into the drawer and close it. Props (token order): drawer, sock 1, sock 2, basket."""

    name = "socks"
    instruction = "put the socks in the drawer and close it"
    subgoals = ("pick_sock_1", "place_sock_1", "pick_sock_2", "place_sock_2", "close_drawer")

    def __init__(self, cfg: SocksConfig = SocksConfig()):
        self.cfg = cfg
        c = cfg
        ix = c.drawer_inner_half[0]
        self.props = [
            Prop(DRAWER, "drawer", (ix + c.drawer_wall, c.cabinet_half_y, c.drawer_face_height / 2),
                 joint=DRAWER_JOINT, joint_range=(0.0, c.drawer_travel)),
            Prop(SOCKS[0], "sock", c.sock_half),
            Prop(SOCKS[1], "sock", c.sock_half),
            Prop(BASKET, "basket", (c.basket_inner_half + c.basket_wall,) * 2 + (c.basket_height / 2,)),
        ]

    # --- scene -----------------------------------------------------------------------------------
    def build(self, spec: mujoco.MjSpec) -> None:
        c = self.cfg
        box = mujoco.mjtGeom.mjGEOM_BOX
        ix, iy = c.drawer_inner_half
        w = c.drawer_wall / 2
        wood = dict(type=box, rgba=[0.72, 0.6, 0.45, 1])
        # cabinet: static body (no joint), origin at the closed drawer origin on the table
        cab = spec.worldbody.add_body(name=CABINET, pos=[c.drawer_closed_x, 0.0, 0.0])
        x0, x1, _, hy = [v - (c.drawer_closed_x if i < 2 else 0.0) for i, v in enumerate(c.cabinet_rect())]
        top_z = c.cabinet_height - c.cabinet_wall / 2
        recess = 0.015  # the top plate starts behind the closed face: room for the pushing fingers
        cab.add_geom(size=[(x1 - x0 - recess) / 2, hy, c.cabinet_wall / 2],
                     pos=[(x0 + recess + x1) / 2, 0, top_z], **wood)
        side_h = (c.cabinet_height - c.cabinet_wall) / 2
        for s in (-1, 1):
            cab.add_geom(size=[(x1 - x0 - 0.01) / 2, c.cabinet_wall / 2, side_h],
                         pos=[(x0 + 0.01 + x1) / 2, s * (hy - c.cabinet_wall / 2), side_h], **wood)
        cab.add_geom(size=[c.cabinet_wall / 2, hy - c.cabinet_wall, side_h],
                     pos=[x1 - c.cabinet_wall / 2, 0, side_h], **wood)
        # drawer: an open-top tray on a slide joint; q = how far it is out (towards −x)
        drawer = cab.add_body(name=DRAWER, pos=[0.0, 0.0, c.drawer_lift])
        drawer.add_joint(name=DRAWER_JOINT, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[-1, 0, 0],
                         range=[0.0, c.drawer_travel], damping=c.drawer_damping,
                         frictionloss=c.drawer_frictionloss, armature=0.05)
        tray = dict(type=box, rgba=[0.55, 0.4, 0.28, 1], mass=c.drawer_mass / 5,
                    friction=[1.0, 0.01, 0.0002])
        h = c.drawer_height / 2
        drawer.add_geom(size=[ix + 2 * w, iy + 2 * w, w], pos=[0, 0, w], **tray)  # floor
        drawer.add_geom(size=[w, iy + 2 * w, h], pos=[ix + w, 0, h], **tray)  # back
        for s in (-1, 1):
            drawer.add_geom(size=[ix, w, h], pos=[0, s * (iy + w), h], **tray)
        fh = c.drawer_face_height / 2
        drawer.add_geom(size=[w, c.cabinet_half_y, fh], pos=[-(ix + w), 0, fh],
                        **{**tray, "rgba": [0.78, 0.66, 0.5, 1]})  # front panel
        drawer.add_geom(name=DRAWER_TAB, size=[c.tab_length / 2, c.tab_thickness / 2, c.tab_height / 2],
                        pos=list(c.tab_center), **{**tray, "rgba": [0.45, 0.32, 0.22, 1]})
        spec.add_exclude(bodyname1=DRAWER, bodyname2="world")
        spec.add_exclude(bodyname1=DRAWER, bodyname2=CABINET)
        # socks: light rigid boxes with free joints
        for name, rgba in zip(SOCKS, SOCK_RGBA):
            sock = spec.worldbody.add_body(name=name, pos=[0.2, 0.0, c.sock_half[2]])
            sock.add_freejoint()
            sock.add_geom(type=box, size=list(c.sock_half), mass=c.sock_mass, rgba=list(rgba),
                          friction=[1.0, 0.01, 0.0002], condim=4)
        # basket: a static open box (moved per episode through model.body_pos)
        basket = spec.worldbody.add_body(name=BASKET, pos=[c.basket_x, c.basket_y, 0.0])
        bh, bw, ba = c.basket_height / 2, c.basket_wall / 2, c.basket_inner_half + c.basket_wall / 2
        wicker = dict(type=box, rgba=[0.8, 0.7, 0.4, 1])
        basket.add_geom(size=[ba + bw, ba + bw, bw], pos=[0, 0, bw], **wicker)
        for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            size = [bw, ba + bw, bh] if sx else [ba + bw, bw, bh]
            basket.add_geom(size=size, pos=[sx * ba, sy * ba, bh], **wicker)

    def bind(self, model, data) -> None:
        super().bind(model, data)
        self._drawer_id = model.body(DRAWER).id
        self._basket_id = model.body(BASKET).id
        self._drawer_qadr = int(model.jnt_qposadr[model.joint(DRAWER_JOINT).id])
        self._drawer_dadr = int(model.jnt_dofadr[model.joint(DRAWER_JOINT).id])
        self._sock_ids = [model.body(s).id for s in SOCKS]
        self._sock_dadr = [int(model.jnt_dofadr[model.body_jntadr[i]]) for i in self._sock_ids]

    # --- randomization ---------------------------------------------------------------------------
    def _sock_clear(self, p: np.ndarray, yaw: float, obstacles: list[Rect]) -> bool:
        """A table sock at ``p`` with ``yaw`` is graspable: its footprint and both open fingertips
        (``finger_reach`` along its local y) keep clear of every obstacle rectangle."""
        c = self.cfg
        radius = float(np.hypot(c.sock_half[0], c.sock_half[1]))
        across = np.array([-np.sin(yaw), np.cos(yaw)])
        fingers = (p + c.finger_reach * across, p - c.finger_reach * across)
        return all(rect_distance(p, r) >= radius + c.obstacle_margin
                   and all(rect_distance(f, r) >= c.finger_radius for f in fingers) for r in obstacles)

    def reset(self, model, data, rng) -> None:
        c = self.cfg
        opening = c.drawer_travel * rng.uniform(*c.open_range)
        data.qpos[self._drawer_qadr] = opening
        data.qvel[self._drawer_dadr] = 0.0
        #: +1: basket on the left (+y), -1: on the right
        self.basket_side = int(rng.choice((-1, 1)))
        basket_xy = np.array([c.basket_x, self.basket_side * c.basket_y]) + rng.uniform(-1, 1, 2) * c.basket_jitter
        model.body_pos[self._basket_id] = [*basket_xy, 0.0]
        #: index (0/1) of the sock that starts in the basket, or None (basket empty)
        self.sock_in_basket = int(rng.integers(2)) if rng.random() < c.p_sock_in_basket else None
        obstacles = [c.basket_rect(basket_xy), c.tray_rect(opening), c.cabinet_rect()]
        on_table = [i for i in range(2) if i != self.sock_in_basket]
        poses: dict[int, tuple[np.ndarray, float]] = {}
        for _ in range(10_000):
            trial = {i: (rng.uniform([c.sock_x_range[0], c.sock_y_range[0]], [c.sock_x_range[1], c.sock_y_range[1]]),
                         rng.uniform(-c.sock_yaw, c.sock_yaw)) for i in on_table}
            if not all(self._sock_clear(p, yaw, obstacles) for p, yaw in trial.values()):
                continue
            if len(trial) == 2 and np.linalg.norm(trial[0][0] - trial[1][0]) < c.min_separation:
                continue
            poses = trial
            break
        else:
            raise RuntimeError(f"SocksTask: no acceptable sock layout in 10000 samples; {c} is infeasible "
                               "(widen sock_x_range/sock_y_range or lower min_separation/finger_reach/finger_radius).")
        z_floor = c.basket_wall
        if self.sock_in_basket is not None:
            p = basket_xy + rng.uniform(-1, 1, 2) * c.basket_sock_jitter
            poses[self.sock_in_basket] = (p, rng.uniform(-c.sock_yaw, c.sock_yaw))
        for i, (p, yaw) in poses.items():
            z = c.sock_half[2] + 1e-4 + (z_floor if i == self.sock_in_basket else 0.0)
            set_free_pose(model, data, SOCKS[i], [*p, z], yaw)
        self.basket_xy = basket_xy

    # --- state -----------------------------------------------------------------------------------
    def opening(self, data) -> float:
        """How far (m) the drawer is out of the cabinet."""
        return float(data.qpos[self._drawer_qadr])

    def drawer_closed(self, data) -> bool:
        return self.opening(data) <= self.cfg.closed_tol

    def sock_in_drawer(self, data, i: int) -> bool:
        """Sock ``i``'s centre lies inside the tray walls, below their top."""
        c = self.cfg
        rel = data.xpos[self._sock_ids[i]] - data.xpos[self._drawer_id]
        ix, iy = c.drawer_inner_half
        return bool(abs(rel[0]) < ix and abs(rel[1]) < iy and 0.0 < rel[2] < c.drawer_height)

    def sock_held(self, model, data, embodiment: Embodiment, i: int) -> bool:
        """Sock ``i`` is grasped: hand closed, sock at the grasp point and touched by the hand."""
        grasp_pos, _ = embodiment.wrist_pose(data)
        sid = self._sock_ids[i]
        return bool(embodiment.closure(model, data) > 0.15
                    and np.linalg.norm(data.xpos[sid] - grasp_pos) < 0.05
                    and in_contact(model, data, sid, embodiment.contact_geom_ids))

    def sock_speed(self, data, i: int) -> float:
        d = self._sock_dadr[i]
        return float(np.linalg.norm(data.qvel[d:d + 3]))

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        inside = [self.sock_in_drawer(data, i) for i in range(2)]
        held = [self.sock_held(model, data, embodiment, i) for i in range(2)]
        placed = [inside[i] and not held[i] for i in range(2)]
        n_placed = sum(placed)
        if n_placed == 2:
            if self.drawer_closed(data):
                return TaskStatus(True, len(self.subgoals))
            return TaskStatus(False, 4)
        others_held = any(held[i] for i in range(2) if not placed[i])
        return TaskStatus(False, 2 * n_placed + int(others_held))
