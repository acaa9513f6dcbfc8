"""The embodiment interface: what every robot (and the human hand) exposes to the environment.

An embodiment turns the embodiment-agnostic wrist command (paper: ``a_t = [xi_t, c_t]``, an absolute
wrist pose in the world frame plus closure in [0, 1]) into actuator controls, and reads back the wrist
state ``s_t`` in the same layout. The *grasp frame* is the same convention for every embodiment:

- origin between the finger pads, where an object is held;
- +z is the approach direction (from the wrist towards the fingertips);
- +y is the direction in which the fingers open.

A top-down grasp therefore has z = (0, 0, -1) in the world.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class Workspace:
    """Axis-aligned box of reachable grasp-frame positions (world frame, metres)."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]

    def clip(self, pos: np.ndarray) -> tuple[np.ndarray, bool]:
        """Clip ``pos [3]`` into the box; returns the clipped position and whether it changed."""
        clipped = np.clip(pos, self.low, self.high)
        return clipped, bool(np.any(np.abs(clipped - pos) > 1e-9))


class Embodiment(ABC):
    """A robot or hand in the scene. Lifecycle: ``build`` (into the scene spec) → ``bind`` (compiled
    model) → per episode ``reset`` → per control step ``command`` then ``advance`` (the physics
    substeps)."""

    name: str = ""
    workspace: Workspace
    #: name of the grasp-frame site (full name in the compiled scene model)
    grasp_site: str = ""

    @abstractmethod
    def build(self, spec: mujoco.MjSpec) -> None:
        """Add bodies, joints, actuators and the grasp site to the scene spec."""

    @abstractmethod
    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Look up ids in the compiled scene model; called once after compilation."""

    @abstractmethod
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Put the embodiment in its home configuration (open hand, wrist above the table)."""

    @abstractmethod
    def command(self, model: mujoco.MjModel, data: mujoco.MjData, pos: np.ndarray, rot: np.ndarray,
                closure: float) -> None:
        """Set ``data.ctrl`` / mocap so the grasp frame tracks ``pos [3]``, ``rot [3, 3]`` and the
        fingers reach ``closure`` in [0, 1] (0 open, 1 closed)."""

    def advance(self, model: mujoco.MjModel, data: mujoco.MjData, n_substeps: int) -> None:
        """Run the physics of one control step (``n_substeps`` steps) after ``command``. Default: plain
        ``mj_step`` — a robot's joint servos track their setpoints continuously by themselves; an
        embodiment whose setpoint is a kinematic target (the hand's mocap) moves it within the step."""
        mujoco.mj_step(model, data, n_substeps)

    @abstractmethod
    def closure(self, model: mujoco.MjModel, data: mujoco.MjData) -> float:
        """Measured hand closure in [0, 1] from the finger joints."""

    @property
    @abstractmethod
    def contact_geom_ids(self) -> np.ndarray:
        """Ids of every geom of the embodiment (for contact queries such as "is it touching X")."""

    def wrist_pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Measured grasp-frame pose: position [3] and rotation matrix [3, 3] in the world frame."""
        return data.site_xpos[self._site_id].copy(), data.site_xmat[self._site_id].reshape(3, 3).copy()

    @property
    def home_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Grasp-frame pose after ``reset`` (position [3], rotation [3, 3])."""
        return self._home_pos.copy(), self._home_rot.copy()

    _site_id: int = -1
    _home_pos: np.ndarray
    _home_rot: np.ndarray


def top_down_rotation(yaw: float = 0.0) -> np.ndarray:
    """Grasp-frame rotation [3, 3] for a top-down grasp: z down, fingers opening along yaw + 90°."""
    c, s = np.cos(yaw), np.sin(yaw)
    # x = (c, s, 0), z = (0, 0, -1), y = z × x
    x_axis = np.array([c, s, 0.0])
    z_axis = np.array([0.0, 0.0, -1.0])
    y_axis = np.cross(z_axis, x_axis)
    return np.stack([x_axis, y_axis, z_axis], axis=1)


def front_rotation(roll: float = 0.0) -> np.ndarray:
    """Grasp-frame rotation [3, 3] for a horizontal grasp approaching along world +x (into a microwave or a
    drawer from the front): z = (1, 0, 0); at ``roll`` 0 the fingers open along world y (y = (0, -1, 0), as
    in ``top_down_rotation(0)``), ``roll`` turns them about the approach axis."""
    c, s = np.cos(roll), np.sin(roll)
    rot_x = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    return rot_x @ np.stack([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]], axis=1)


def prefixed_geom_ids(model: mujoco.MjModel, prefix: str) -> np.ndarray:
    """Ids of every geom on a body whose name starts with ``prefix`` (an attached robot's geoms)."""
    bodies = {i for i in range(model.nbody) if model.body(i).name.startswith(prefix)}
    return np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] in bodies])


def site_pose(model: mujoco.MjModel, qpos: np.ndarray, site: str) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics: position [3] and rotation [3, 3] of ``site`` at configuration ``qpos [nq]``."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    sid = model.site(site).id
    return data.site_xpos[sid].copy(), data.site_xmat[sid].reshape(3, 3).copy()
