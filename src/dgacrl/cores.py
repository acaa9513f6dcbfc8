"""How many processes and torch threads a job uses: decided here, once, for every command.

Oversubscribing the cores (more busy threads than cores) makes MuJoCo stepping and small-batch inference
25-60x slower here, so a budget never exceeds ``usable_cores()``: ``workers`` env worker processes with
``threads`` torch threads each, ``workers x threads <= cores``; the main process waits while workers run.
Rollout workers default to one torch thread: the policy's small batches gain nothing from more, and its
numerics (so the actions of an episode) depend on the thread count, which must not depend on the machine.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity; ``DGACRL_CORES`` overrides, e.g. beside other jobs)."""
    env = os.environ.get("DGACRL_CORES")
    if env:
        if not env.isdigit() or int(env) < 1:
            raise ValueError(f"DGACRL_CORES must be a positive integer, got {env!r}.")
        return int(env)
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


@dataclass(frozen=True)
class CoreBudget:
    """``workers`` processes x ``threads`` torch threads each (``workers * threads <= cores``)."""

    workers: int
    threads: int
    cores: int

    def apply(self) -> int:
        """Set this process's torch threads to ``threads`` (one worker's); returns the previous count."""
        prev = torch.get_num_threads()
        torch.set_num_threads(self.threads)
        return prev


def core_budget(workers: int | None = None, threads: int | None = None, tasks: int | None = None) -> CoreBudget:
    """The budget for ``tasks`` independent pieces of work (episodes; None: unbounded).

    ``workers`` None: as many as the usable cores hold at ``threads`` each (at most ``tasks``); ``threads``
    None: 1 (see the module docstring).
    Raises ``ValueError`` saying what to set when ``workers x threads`` exceeds the usable cores."""
    cores = usable_cores()
    for name, v in (("workers", workers), ("threads", threads)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ValueError(f"{name} must be an integer >= 1 (or null: decided from the {cores} usable cores), "
                             f"got {name}={v!r}.")
    if workers is None:
        workers = max(1, cores // (threads or 1))
        if tasks is not None:
            workers = max(1, min(workers, tasks))
    threads = 1 if threads is None else threads
    if workers * threads > cores:
        raise ValueError(f"workers={workers} x threads={threads} exceeds the {cores} usable cores (oversubscribed, "
                         f"25-60x slower): set workers <= {cores // threads} or threads <= {max(1, cores // workers)}"
                         " (or null to decide from the cores; DGACRL_CORES overrides the count).")
    return CoreBudget(workers=workers, threads=threads, cores=cores)
