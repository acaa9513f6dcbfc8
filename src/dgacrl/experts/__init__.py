"""Scripted demonstrators (teleoperation surrogates) and the human-video corpus recorder."""

from __future__ import annotations

from dgacrl.experts.basketball import BasketballExpert
from dgacrl.experts.box import BoxExpert
from dgacrl.experts.interactions import LiftExpert, MoveExpert, PushBoxExpert, PushExpert
from dgacrl.experts.kitchen import KitchenExpert
from dgacrl.experts.microwave import MicrowaveExpert
from dgacrl.experts.socks import SocksExpert
from dgacrl.experts.suite_interactions import SUITE_INTERACTION_EXPERTS
from dgacrl.experts.sweep import SweepExpert
from dgacrl.experts.table import TableExpert
from dgacrl.experts.waypoints import Phase, WaypointExpert

#: task name -> expert class ``(noise, seed, cfg)``; the task's config carries the instruction parameters
EXPERTS = {"box": BoxExpert, "push": PushExpert, "lift": LiftExpert, "move": MoveExpert,
           "push_box": PushBoxExpert, "sweep": SweepExpert, "socks": SocksExpert, "kitchen": KitchenExpert,
           "microwave": MicrowaveExpert, "table": TableExpert, "basketball": BasketballExpert,
           **SUITE_INTERACTION_EXPERTS}


def make_expert(env, noise: float = 0.0, seed: int | None = None) -> WaypointExpert:
    """The scripted expert of ``env``'s task (``env`` may be wrapped); ``reset()`` / ``act(obs)``."""
    task = env.unwrapped.task
    if task.name not in EXPERTS:
        raise ValueError(f"No scripted expert for task {task.name!r}; known: {sorted(EXPERTS)}.")
    return EXPERTS[task.name](noise=noise, seed=seed, cfg=task.cfg)


__all__ = ["make_expert", "WaypointExpert", "Phase", "EXPERTS"]
