"""What every stage of a ``dgacrl improve`` run builds the same way: its env, its instruction, its trainer
settings and its log line (shared by ``improve/loop.py``, ``improve/iteration.py`` and the analysis tools)."""

from __future__ import annotations

import logging
from dataclasses import replace

from dgacrl.config import ImproveConfig, TrainerSchema
from dgacrl.eval.collect import RolloutEnv

logger = logging.getLogger(__name__)


def log(msg: str, level: int = logging.INFO) -> None:
    """The pipeline's log line ``[improve] msg`` (``logging``; under ``dgacrl improve`` Hydra shows it on the console
    and keeps it in RUN_DIR/improve.log). ``stacklevel=2``: the record names the caller's function and line."""
    logger.log(level, f"[improve] {msg}", stacklevel=2)


def run_env(cfg: ImproveConfig, info: dict | None):
    """The task's gymnasium env, observing what the bundle's models read (``info``; None: the env's defaults)."""
    from dgacrl.envs import make_env

    if info is None:
        return make_env(cfg.task, cfg.robot)
    return make_env(cfg.task, cfg.robot, obs={"history": info["window"].history,
                                              "n_points": info["config"].shapes.n_points})


def rollout_env(cfg: ImproveConfig, info: dict) -> RolloutEnv:
    """``run_env`` as what the rollout workers build (``eval.collect.RolloutEnv``)."""
    return RolloutEnv(cfg.task, cfg.robot, {"history": info["window"].history,
                                            "n_points": info["config"].shapes.n_points})


def task_instruction(cfg: ImproveConfig) -> str:
    """The instruction of ``cfg.task`` (what the demos, rollouts and evaluation are conditioned on)."""
    from dgacrl.envs.registry import TASKS

    return TASKS[cfg.task][0]().instruction


def trainer_settings(cfg: ImproveConfig, policy: bool = False) -> TrainerSchema:
    """``cfg.trainer`` with the profile's batch size (the steps are set per stage). ``trainer.ema_decay`` averages
    the policy stages only (``policy``: BC and the extractions); f and V's fine-tuning keeps its last iterate
    (its stages, 100 steps at the quick profile, are shorter than the average's horizon)."""
    t = replace(cfg.trainer, batch_size=cfg.profile.batch_size)
    return t if policy else replace(t, ema_decay=None)
