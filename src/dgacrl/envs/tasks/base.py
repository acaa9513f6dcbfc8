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


#: Episode budgets, the one place they are set: control steps (0.1 s each) before the time limit cuts an
#: episode of each task (``ManipulationEnv`` applies it; ``max_steps`` in a task's config overrides it
#: for one env). The paper gives no episode durations; each budget is 1.8–3.7 times its scripted expert's
#: mean length at noise 0 (docs/tasks.md "Episode budgets"), so a slow but correct policy is not cut off
#: while a stuck one still ends.
EPISODE_STEPS: dict[str, int] = {
    # Franka tasks and the Box scene's atomic interactions
    "box": 120, "push": 80, "lift": 80, "move": 120, "push_box": 80, "sweep": 220,
    # Stretch tasks
    "socks": 260, "kitchen": 260, "microwave": 260, "table": 220, "basketball": 150,
    # atomic interactions of the Stretch scenes
    "open_drawer": 100, "close_drawer": 100, "pick_sock": 80, "press_button": 60, "close_lid": 100,
    "open_door": 150,
}


@dataclass(frozen=True)
class TaskConfig:
    """What every task's config shares. ``max_steps``: this env's episode budget in control steps;
    None (default) = the task's entry of ``EPISODE_STEPS``."""

    max_steps: int | None = None

    def __post_init__(self) -> None:
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps=} (None: the task's budget in "
                             "EPISODE_STEPS).")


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
    props: list[Prop]
    cfg: TaskConfig

    @property
    def max_steps(self) -> int:
        """The episode budget (control steps): ``cfg.max_steps`` if set, else ``EPISODE_STEPS[name]``."""
        override = getattr(self.cfg, "max_steps", None)
        if override is not None:
            return int(override)
        if self.name not in EPISODE_STEPS:
            raise KeyError(f"Task {self.name!r} has no episode budget: add it to EPISODE_STEPS "
                           "(dgacrl/envs/tasks/base.py) or pass max_steps in its config.")
        return EPISODE_STEPS[self.name]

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
