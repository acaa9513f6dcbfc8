"""The task interface: props, initial-state randomization, ordered subgoals, success from sim state.

A task knows nothing about which embodiment runs it beyond the ``Embodiment`` interface (grasp pose,
closure, contact geoms), so N tasks × M embodiments cost O(N + M) code.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import mujoco
import numpy as np

from dgacrl.envs.embodiments.base import Embodiment
from dgacrl.envs.props import Prop


@dataclass(frozen=True)
class TaskStatus:
    """Task progress read from simulator state: ``subgoal`` is the index of the current subgoal
    (``len(subgoals)`` once everything is done) and ``success`` the paper's success criterion."""

    success: bool
    subgoal: int


class Task(ABC):
    """A manipulation task. Lifecycle: ``build`` → ``bind`` → per episode ``reset`` → ``evaluate``."""

    name: str = ""
    instruction: str = ""
    subgoals: tuple[str, ...] = ()
    max_steps: int = 100
    props: list[Prop]

    @abstractmethod
    def build(self, spec: mujoco.MjSpec) -> None:
        """Add the task's props to the scene spec (``self.props`` lists them)."""

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Resolve ids after compilation."""
        for prop in self.props:
            prop.bind(model)

    @abstractmethod
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Randomize the initial state (paper Appendix "Initial state")."""

    def after_step(self, model: mujoco.MjModel, data: mujoco.MjData, embodiment: Embodiment) -> None:
        """Advance task state that is not physics (e.g. stain patches cleared by contact, a latched
        failure); called once per control step, after the physics substeps and before ``evaluate``."""

    def sync_model(self, model: mujoco.MjModel) -> None:
        """Re-apply the model fields this task changes during an episode from its Python state (e.g.
        Kitchen's lid spring); ``ManipulationEnv.restore`` calls it, since snapshots share the model."""

    @abstractmethod
    def evaluate(self, model: mujoco.MjModel, data: mujoco.MjData, embodiment: Embodiment) -> TaskStatus:
        """Subgoal index and success criterion from the simulator state."""


def set_free_pose(model: mujoco.MjModel, data: mujoco.MjData, body: str, pos, yaw: float) -> None:
    """Place a free-joint body at ``pos [3]`` with rotation ``yaw`` about world z, at rest."""
    jid = model.body_jntadr[model.body(body).id]
    qadr, dadr = model.jnt_qposadr[jid], model.jnt_dofadr[jid]
    data.qpos[qadr:qadr + 3] = pos
    data.qpos[qadr + 3:qadr + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    data.qvel[dadr:dadr + 6] = 0.0


def in_contact(model: mujoco.MjModel, data: mujoco.MjData, body_id: int, geom_ids: np.ndarray) -> bool:
    """Whether any geom of ``body_id`` touches any geom in ``geom_ids``."""
    for i in range(data.ncon):
        c = data.contact[i]
        b1, b2 = model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]
        if (b1 == body_id and c.geom2 in geom_ids) or (b2 == body_id and c.geom1 in geom_ids):
            return True
    return False
