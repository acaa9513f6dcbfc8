"""Franka task "Box" (paper Appendix, "Manipulation Tasks for the Franka Panda").

Initial state: a target object and an open box randomly placed on the workspace.
Subgoals: (a) reach toward the object and grasp it; (b) transport it to the box; (c) place it into the box.
Success: the object rests inside the box (within its walls, below the rim, nearly still, released).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dgacrl.envs.embodiments.base import Embodiment
from dgacrl.envs.props import Prop
from dgacrl.envs.tasks.base import Task, TaskConfig, TaskStatus, in_contact, set_free_pose

OBJECT = "box_task/object"
CONTAINER = "box_task/box"


@dataclass(frozen=True)
class BoxConfig(TaskConfig):
    """Sizes (m) and the randomization ranges of the Box task."""

    object_half: float = 0.024
    object_mass: float = 0.08
    box_inner_half: float = 0.085
    box_wall: float = 0.008
    box_height: float = 0.07
    x_range: tuple[float, float] = (0.36, 0.62)
    y_range: tuple[float, float] = (-0.26, 0.26)
    min_separation: float = 0.22
    object_yaw: float = np.pi / 4  # object yaw ~ U(-a, a)
    box_yaw: float = 0.35
    rest_speed: float = 0.05  # m/s, "rests"


class BoxTask(Task):
    name = "box"
    instruction = "put the cube in the box"
    subgoals = ("reach_grasp", "transport", "place")

    def __init__(self, cfg: BoxConfig = BoxConfig()):
        self.cfg = cfg
        c = cfg
        outer = c.box_inner_half + c.box_wall
        self.props = [
            Prop(OBJECT, "cube", (c.object_half,) * 3),
            Prop(CONTAINER, "box", (outer, outer, c.box_height / 2)),
        ]

    def build(self, spec: mujoco.MjSpec) -> None:
        c = self.cfg
        obj = spec.worldbody.add_body(name=OBJECT, pos=[0.5, 0, c.object_half])
        obj.add_freejoint()
        obj.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[c.object_half] * 3, mass=c.object_mass,
                     rgba=[0.85, 0.2, 0.2, 1], friction=[1.0, 0.01, 0.0002], condim=4)
        box = spec.worldbody.add_body(name=CONTAINER, pos=[0.5, 0.2, 0])
        box.add_freejoint()
        h, w, a = c.box_height / 2, c.box_wall / 2, c.box_inner_half + c.box_wall / 2
        wall = dict(type=mujoco.mjtGeom.mjGEOM_BOX, mass=0.12, rgba=[0.25, 0.45, 0.8, 1])
        box.add_geom(size=[a + w, a + w, w], pos=[0, 0, w], **wall)  # floor
        for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            size = [w, a + w, h] if sx else [a + w, w, h]
            box.add_geom(size=size, pos=[sx * a, sy * a, h], **wall)

    def bind(self, model, data) -> None:
        super().bind(model, data)
        self._obj_id = model.body(OBJECT).id
        self._box_id = model.body(CONTAINER).id
        self._obj_dadr = model.jnt_dofadr[model.body_jntadr[self._obj_id]]
        self._box_dadr = model.jnt_dofadr[model.body_jntadr[self._box_id]]

    def layout_ok(self, p_obj: np.ndarray, p_box: np.ndarray) -> bool:
        """Whether a sampled layout (object and box centres, xy ``[2]``) is acceptable; subclasses
        (the atomic interactions) add their own free-space constraints."""
        return bool(np.linalg.norm(p_obj - p_box) >= self.cfg.min_separation)

    def reset(self, model, data, rng) -> None:
        c = self.cfg
        for _ in range(10_000):
            p_obj = rng.uniform([c.x_range[0], c.y_range[0]], [c.x_range[1], c.y_range[1]])
            p_box = rng.uniform([c.x_range[0], c.y_range[0]], [c.x_range[1], c.y_range[1]])
            if self.layout_ok(p_obj, p_box):
                break
        else:
            raise RuntimeError(f"{type(self).__name__}: no acceptable layout in 10000 samples; {c} is infeasible.")
        #: initial xy positions of the object and the box (``[2]`` each), for displacement criteria
        self.object_start, self.box_start = p_obj, p_box
        set_free_pose(model, data, OBJECT, [*p_obj, c.object_half + 1e-4], rng.uniform(-c.object_yaw, c.object_yaw))
        set_free_pose(model, data, CONTAINER, [*p_box, 1e-4], rng.uniform(-c.box_yaw, c.box_yaw))

    def held(self, model, data, embodiment: Embodiment) -> bool:
        """The object is grasped: hand closed, object at the grasp point and touched by the hand."""
        grasp_pos, _ = embodiment.wrist_pose(data)
        return bool(embodiment.closure(model, data) > 0.15
                    and np.linalg.norm(data.xpos[self._obj_id] - grasp_pos) < 0.05
                    and in_contact(model, data, self._obj_id, embodiment.contact_geom_ids))

    def speed(self, data, body: str = OBJECT) -> float:
        """Linear speed (m/s) of the object or the box."""
        dadr = self._obj_dadr if body == OBJECT else self._box_dadr
        return float(np.linalg.norm(data.qvel[dadr:dadr + 3]))

    def _object_in_box_frame(self, data) -> np.ndarray:
        rel = data.xpos[self._obj_id] - data.xpos[self._box_id]
        return data.xmat[self._box_id].reshape(3, 3).T @ rel

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        c = self.cfg
        local = self._object_in_box_frame(data)
        over_box = bool(np.all(np.abs(local[:2]) < c.box_inner_half))
        inside = over_box and local[2] < c.box_height
        held = self.held(model, data, embodiment)
        lifted = data.xpos[self._obj_id][2] > c.object_half + 0.02
        success = inside and self.speed(data) < c.rest_speed and not in_contact(
            model, data, self._obj_id, embodiment.contact_geom_ids)
        if success:
            return TaskStatus(True, len(self.subgoals))
        if over_box and (held or inside):
            return TaskStatus(False, 2)
        if held and lifted:
            return TaskStatus(False, 1)
        return TaskStatus(False, 0)
