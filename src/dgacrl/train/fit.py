"""Training any subset of π, f, V on a window dataset with the shared Lightning Trainer settings."""

from __future__ import annotations

import os

import lightning as L
from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint, WeightAveraging
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from torch import nn

from dgacrl.data.datamodule import WindowDataModule
from dgacrl.train.module import JointModule, LossWeights, OptimConfig


def ema_avg_fn(decay: float, warmup: bool = True):
    """``AveragedModel``'s ``avg_fn``: ``θ̄ ← d θ̄ + (1 − d) θ`` with ``d = decay``, or with the warm-up
    ``d_n = min(decay, (1 + n) / (10 + n))`` after ``n`` updates (TensorFlow's ``ExponentialMovingAverage`` with
    ``num_updates``): the average's horizon grows with the stage, so a 1,000-step stage does not end on its first
    iterates (0.999 alone keeps 37% of its weight there)."""

    def avg(averaged, current, num_averaged):
        n = float(num_averaged)
        d = min(decay, (1.0 + n) / (10.0 + n)) if warmup else decay
        return d * averaged + (1.0 - d) * current  # torch's get_ema_avg_fn form (buffers may be bool)

    return avg


def make_trainer(out: str, cfg, callbacks: list, max_steps: int, val: bool) -> L.Trainer:
    """The Lightning Trainer of every dgacrl training stage (CPU, progress bar, CSV + TensorBoard logs,
    a ``last.ckpt`` every ``checkpoint_every`` steps, the EMA of the weights where ``ema_decay`` is set, the lr in
    the logs (``lr-AdamW``) where it follows a schedule)."""
    ckpt = ModelCheckpoint(dirpath=os.path.join(out, "checkpoints"), save_last=True, save_top_k=0,
                           every_n_train_steps=cfg.checkpoint_every)
    if cfg.ema_decay is not None:  # the averaged weights replace the trained ones when fit ends; a resume keeps the EMA
        callbacks = [*callbacks, WeightAveraging(avg_fn=ema_avg_fn(cfg.ema_decay, cfg.ema_warmup))]
    if optim_config(cfg).scheduled:
        callbacks = [*callbacks, LearningRateMonitor(logging_interval="step")]
    loggers = [CSVLogger(os.path.join(out, "logs"), name="csv"),
               TensorBoardLogger(os.path.join(out, "logs"), name="tensorboard")]
    return L.Trainer(
        accelerator=cfg.accelerator, devices=cfg.devices, num_nodes=cfg.num_nodes, strategy=cfg.strategy,
        max_steps=max_steps, logger=loggers, callbacks=[ckpt, *callbacks],
        log_every_n_steps=cfg.log_every, val_check_interval=cfg.val_every if val else None,
        check_val_every_n_epoch=None, limit_val_batches=1.0 if val else 0, gradient_clip_val=cfg.grad_clip,
        enable_model_summary=False, num_sanity_val_steps=0, use_distributed_sampler=False,
    )



def optim_config(cfg) -> OptimConfig:
    """The optimizer settings of a ``TrainerSchema``: lr, weight decay, clipping, the lr schedule and its warm-up."""
    return OptimConfig(cfg.lr, cfg.weight_decay, cfg.grad_clip, getattr(cfg, "lr_schedule", "constant"),
                       getattr(cfg, "lr_warmup_steps", 0))


def fit(models: nn.ModuleDict, train_set, weights: LossWeights, steps: int, out: str, trainer_cfg,
        val_set=None, policy_objective: nn.Module | None = None, seed: int = 0, resume: bool = True) -> JointModule:
    """Train ``models`` in place for ``steps`` (AdamW, paper lr) with ``weights`` selecting the terms;
    checkpoints and logs under ``out``; resumes from ``out/checkpoints/last.ckpt`` when ``resume``."""
    L.seed_everything(seed, verbose=False)
    module = JointModule(models["policy"], models["dynamics"], models["value"], weights,
                         optim_config(trainer_cfg), policy_objective=policy_objective)
    dm = WindowDataModule(train_set, val_set, batch_size=trainer_cfg.batch_size, seed=seed)
    trainer = make_trainer(out, trainer_cfg, [], steps, val=val_set is not None)
    last = os.path.join(out, "checkpoints", "last.ckpt")
    trainer.fit(module, datamodule=dm, ckpt_path=last if resume and os.path.isfile(last) else None)
    for m in models.values():
        m.eval()
    return module


#: the three models of a bundle, by the name ``LossWeights`` gives their terms
MODEL_NAMES = ("policy", "dynamics", "value")


def fit_one(models, name: str, module: nn.Module, train_set, steps: int, out: str, trainer_cfg, td: float = 0.0,
            seed: int = 0, resume: bool = True) -> nn.Module:
    """Train ``module`` in place in ``models``' slot ``name`` ("policy" / "dynamics" / "value") for ``steps``:
    ``fit`` with only that model's loss term (``td``: the TD weight of a value fit), the other two models as
    given (a value loss that reads f, ``value.prediction_weight``, uses ``models["dynamics"]``). -> ``module``."""
    if name not in MODEL_NAMES:
        raise ValueError(f"name must be one of {list(MODEL_NAMES)}, got {name!r}")
    trio = nn.ModuleDict({k: module if k == name else models[k] for k in MODEL_NAMES})
    weights = LossWeights(**{k: float(k == name) for k in MODEL_NAMES}, td=td)
    fit(trio, train_set, weights, steps, out, trainer_cfg, seed=seed, resume=resume)
    return module
