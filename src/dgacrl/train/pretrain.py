"""``dgacrl pretrain data=DIR out=DIR``: joint human-video pretraining of π, f, V, then held-out metrics.

Writes ``out/models.pt`` (the bundle later stages start from), ``out/checkpoints/last.ckpt`` (Lightning;
an interrupted run resumes from it), CSV + TensorBoard logs under ``out/logs`` and ``out/metrics.json``.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict

import lightning as L
import torch
from lightning.pytorch.callbacks import ThroughputMonitor
from lightning.pytorch.trainer.states import RunningStage

from dgacrl.config import PretrainConfig
from dgacrl.data.datamodule import EpisodeDataModule
from dgacrl.train.bundle import save_bundle
from dgacrl.train.fit import make_trainer, optim_config
from dgacrl.train.factory import build_models, fit_on_dataset, models_config, window_config
from dgacrl.train.module import JointModule, LossWeights

logger = logging.getLogger(__name__)


def _batch_size(batch) -> int:
    return int(batch.batch_size[0])


class TrainThroughput(ThroughputMonitor):
    """Lightning's ``ThroughputMonitor`` (``train/time``, ``train/samples`` and, over its window of 100 batches,
    ``train/device/samples_per_sec`` in the training's logs), with the whole training's samples per second: wall
    time from the start of training, validation excluded (the monitor's own accounting), data loading and logging
    included."""

    def __init__(self):
        super().__init__(batch_size_fn=_batch_size)

    @property
    def samples_per_s(self) -> float:
        throughput = self._throughputs.get(RunningStage.TRAINING)  # the monitor's Throughput of the fit stage
        try:
            m = throughput.compute()
        except (AttributeError, IndexError):  # no training batch yet
            return float("nan")
        return m["samples"] / m["time"] if m["time"] else float("nan")


def run_pretrain(cfg: PretrainConfig) -> dict:
    from dgacrl.eval.pretrain_metrics import dynamics_metrics, policy_metrics, value_metrics

    cfg.validate()
    torch.set_num_threads(cfg.trainer.threads)
    L.seed_everything(cfg.seed, verbose=False)
    os.makedirs(cfg.out, exist_ok=True)
    window = window_config(cfg.model, indicator=cfg.indicator)
    dm = EpisodeDataModule(cfg.data, window, batch_size=cfg.trainer.batch_size, val_fraction=cfg.val_fraction,
                           seed=cfg.seed)
    mc = models_config(cfg.model, dm.train_set.dims, vocab_size=len(dm.vocab))
    models = build_models(mc)
    fit_on_dataset(models, dm.train_set, seed=cfg.seed)
    policy, dynamics, value = models["policy"], models["dynamics"], models["value"]
    module = JointModule(policy, dynamics, value, LossWeights(),
                         optim_config(cfg.trainer),
                         hparams={"model": mc.to_dict(), "window": asdict(window), "vocab": dm.vocab.to_list()})
    meter = TrainThroughput()
    trainer = make_trainer(cfg.out, cfg.trainer, [meter], cfg.trainer.max_steps, val=dm.val_set is not None)
    last = os.path.join(cfg.out, "checkpoints", "last.ckpt")
    resume = last if os.path.isfile(last) else None
    if resume:
        logger.info(f"[pretrain] resuming from {resume}")
    t0 = time.perf_counter()
    trainer.fit(module, datamodule=dm, ckpt_path=resume)
    train_s = time.perf_counter() - t0
    bundle = save_bundle(os.path.join(cfg.out, "models.pt"), models, mc, window, dm.vocab,
                         extra={"stage": "pretrain", "steps": int(trainer.global_step)})
    logger.info(f"[pretrain] {trainer.global_step} steps in {train_s:.0f} s; bundle: {bundle}")

    for m in (policy, dynamics, value):
        m.eval()
    eval_set = dm.val_set or dm.train_set
    baseline, fits = None, []
    if cfg.metrics.per_object_baseline_steps > 0:  # f's per-object baseline (issue 10), on the same windows
        from dgacrl.eval.dynamics_baselines import fit_per_object_baseline

        baseline = fit_per_object_baseline(dm.train_set, steps=cfg.metrics.per_object_baseline_steps,
                                           seed=cfg.seed, threads=None, log=fits)
        logger.info(f"[pretrain] per-object baseline: {fits[0].steps} steps in {fits[0].seconds:.0f} s")
    metrics = {"dynamics": dynamics_metrics(dynamics, eval_set, max_windows=cfg.metrics.dynamics_windows,
                                            seed=cfg.seed, baseline=baseline),
               "value": value_metrics(value, eval_set)}
    logger.info(f"[pretrain] dynamics: {json.dumps(metrics['dynamics'])}")
    logger.info(f"[pretrain] value: {json.dumps(metrics['value'])}")
    if cfg.metrics.policy_episodes > 0:
        instruction = _instruction_for(cfg.metrics.policy_task, dm.vocab)
        mean_action = dm.train_set.action_stats()[0].numpy()
        metrics["policy"] = policy_metrics(policy, window, dm.vocab.id(instruction), mean_action,
                                           task=cfg.metrics.policy_task, embodiment=cfg.metrics.policy_embodiment,
                                           episodes=cfg.metrics.policy_episodes, seed=cfg.metrics.first_eval_seed)
        logger.info(f"[pretrain] policy: {json.dumps(metrics['policy'])}")
    metrics["throughput"] = {"joint_train_samples_per_s": meter.samples_per_s, "train_seconds": train_s,
                             "steps": int(trainer.global_step), "batch_size": cfg.trainer.batch_size}
    metrics["data"] = {"train_episodes": dm.train_set.num_episodes,
                       "val_episodes": dm.val_set.num_episodes if dm.val_set else 0,
                       "train_windows": len(dm.train_set), "evaluated_on": "val" if dm.val_set else "train"}
    with open(os.path.join(cfg.out, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=2)
    return metrics


def _instruction_for(task: str, vocab) -> str:
    from dgacrl.envs.registry import TASKS

    instruction = TASKS[task][0]().instruction
    vocab.id(instruction)  # raises with the vocabulary if the corpus never showed this task
    return instruction
