"""Registries of tasks and embodiments, ``make_env`` and the Gymnasium IDs ``dgacrl/<Robot><Task>-v0``."""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym

from dgacrl.envs.embodiments.base import Embodiment
from dgacrl.envs.embodiments.franka import Franka
from dgacrl.envs.embodiments.hand import Hand
from dgacrl.envs.embodiments.stretch import Stretch
from dgacrl.envs.manip_env import ManipulationEnv
from dgacrl.envs.observation import ObservationConfig
from dgacrl.envs.tasks.base import Task
from dgacrl.envs.tasks.basketball import BasketballConfig, BasketballTask
from dgacrl.envs.tasks.box import BoxConfig, BoxTask
from dgacrl.envs.tasks.interactions import INTERACTIONS
from dgacrl.envs.tasks.kitchen import KitchenConfig, KitchenTask
from dgacrl.envs.tasks.microwave import MicrowaveConfig, MicrowaveTask
from dgacrl.envs.tasks.socks import SocksConfig, SocksTask
from dgacrl.envs.tasks.suite_interactions import SUITE_INTERACTIONS
from dgacrl.envs.tasks.sweep import SweepConfig, SweepTask
from dgacrl.envs.tasks.table import TableConfig, TableTask


def _task_factory(task_cls: type[Task], cfg_cls: type) -> Callable[..., Task]:
    """``factory(**task_kwargs) -> task_cls(cfg_cls(**task_kwargs))``."""
    return lambda **kw: task_cls(cfg_cls(**kw))


#: task name -> (factory(**task_kwargs) -> Task, embodiments it runs on)
TASKS: dict[str, tuple[Callable[..., Task], tuple[str, ...]]] = {
    "box": (lambda **kw: BoxTask(BoxConfig(**kw)), ("franka", "hand")),
    # atomic interactions in the Box scene (human-video corpus, instruction proposer); parameters such
    # as direction="left" / region="center" come through task_kwargs
    **{name: (_task_factory(task_cls, cfg_cls), ("franka", "hand"))
       for name, (task_cls, cfg_cls) in INTERACTIONS.items()},
    # the paper's task suite (Appendix "Manipulation Task Design Details"), each with its hand variant
    "sweep": (_task_factory(SweepTask, SweepConfig), ("franka", "hand")),
    "socks": (_task_factory(SocksTask, SocksConfig), ("stretch", "hand")),
    "kitchen": (_task_factory(KitchenTask, KitchenConfig), ("stretch", "hand")),
    "microwave": (_task_factory(MicrowaveTask, MicrowaveConfig), ("stretch", "hand")),
    "table": (_task_factory(TableTask, TableConfig), ("stretch", "hand")),
    "basketball": (_task_factory(BasketballTask, BasketballConfig), ("stretch", "hand")),
    # atomic interactions in the Socks, Kitchen and Microwave scenes (human-video corpus, proposer)
    **{name: (_task_factory(task_cls, cfg_cls), ("stretch", "hand"))
       for name, (task_cls, cfg_cls) in SUITE_INTERACTIONS.items()},
}
EMBODIMENTS: dict[str, Callable[[], Embodiment]] = {
    "franka": Franka,
    "hand": Hand,
    "stretch": Stretch,
}
#: version of what a simulated episode records (physics, tasks, observations, experts). Bump it with any change
#: that makes episodes differ: the caches of recorded corpora and models (``improve/loop.py``) and a run's
#: experience store are keyed by it, so data of an older simulation is never reused or mixed in silently.
#: 1: up to the hand's smoothed mocap target; 2: the mocap target moves within each control step.
SIM_VERSION = 2

_ROBOT_NAMES = {"franka": "Franka", "hand": "Hand", "stretch": "Stretch"}


def env_id(task: str, embodiment: str) -> str:
    """Gymnasium ID of a (task, embodiment) pair, e.g. ``dgacrl/FrankaBox-v0``, ``dgacrl/HandPushBox-v0``."""
    return f"dgacrl/{_ROBOT_NAMES[embodiment]}{''.join(w.capitalize() for w in task.split('_'))}-v0"


def make_env(task: str = "box", embodiment: str = "franka", seed: int | None = None,
             task_kwargs: dict | None = None, obs: ObservationConfig | dict | None = None,
             **env_kwargs) -> ManipulationEnv:
    """Build the gymnasium environment of ``task`` on ``embodiment``.

    ``task_kwargs`` override the task's config (e.g. ``{"max_steps": 80}``), ``obs`` the observation
    config (``ObservationConfig`` fields), ``env_kwargs`` go to ``ManipulationEnv`` (``n_substeps``,
    ``render_mode``, ...). With ``seed`` the first ``reset()`` is seeded.
    """
    if task not in TASKS:
        raise ValueError(f"Unknown task {task!r}; choose one of {sorted(TASKS)}.")
    factory, allowed = TASKS[task]
    if embodiment not in EMBODIMENTS:
        raise ValueError(f"Unknown embodiment {embodiment!r}; choose one of {sorted(EMBODIMENTS)}.")
    if embodiment not in allowed:
        raise ValueError(f"Task {task!r} runs on {allowed}, not on {embodiment!r}.")
    obs_cfg = obs if isinstance(obs, ObservationConfig) else ObservationConfig(**(obs or {}))
    env = ManipulationEnv(factory(**(task_kwargs or {})), EMBODIMENTS[embodiment](), obs=obs_cfg, **env_kwargs)
    if seed is not None:
        env.reset(seed=seed)
    return env


def register_envs() -> None:
    """Register ``dgacrl/<Robot><Task>-v0`` for every (task, embodiment) pair (idempotent)."""
    for task, (_, embodiments) in TASKS.items():
        for emb in embodiments:
            name = env_id(task, emb)
            if name not in gym.registry:
                gym.register(id=name, entry_point="dgacrl.envs.registry:make_env",
                             kwargs={"task": task, "embodiment": emb}, disable_env_checker=True)
