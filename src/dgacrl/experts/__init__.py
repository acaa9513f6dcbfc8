"""Scripted demonstrators (teleoperation surrogates) and, later, the human-video recorder."""

from __future__ import annotations

from dgacrl.experts.box import BoxExpert
from dgacrl.experts.waypoints import Phase, WaypointExpert

EXPERTS = {"box": BoxExpert}


def make_expert(env, noise: float = 0.0, seed: int | None = None) -> WaypointExpert:
    """The scripted expert of ``env``'s task (``env`` may be wrapped); ``reset()`` / ``act(obs)``."""
    task = env.unwrapped.task
    if task.name not in EXPERTS:
        raise ValueError(f"No scripted expert for task {task.name!r}; known: {sorted(EXPERTS)}.")
    return EXPERTS[task.name](noise=noise, seed=seed, cfg=task.cfg)


__all__ = ["make_expert", "WaypointExpert", "Phase", "EXPERTS"]
