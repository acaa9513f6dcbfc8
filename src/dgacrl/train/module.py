"""``JointModule``: one LightningModule that trains any subset of policy π, dynamics f and value V.

Human-video pretraining trains all three jointly (paper, Training Details); robot adaptation trains f and
V with the TD term (×10); policy initialization / extraction trains π. One module, configured by which
terms are on, instead of one trainer per stage.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import lightning as L
import torch
from tensordict import TensorDict


@dataclass(frozen=True)
class LossWeights:
    """Which models train and how their losses combine (paper: visual dynamics term ×100 is inside f;
    TD weight 10 once deployed on robots, 0 for human-video pretraining)."""

    policy: float = 1.0
    dynamics: float = 1.0
    value: float = 1.0
    td: float = 0.0

    def __post_init__(self) -> None:
        if min(self.policy, self.dynamics, self.value, self.td) < 0:
            raise ValueError(f"Loss weights must be >= 0, got {self}.")
        if self.policy == self.dynamics == self.value == 0:
            raise ValueError("All loss weights are 0: nothing would train. Enable policy, dynamics or value.")


#: learning-rate schedules of ``OptimConfig.schedule`` (``lr_factor``)
LR_SCHEDULES = ("constant", "cosine")


def lr_factor(step: int, schedule: str, warmup_steps: int, total_steps: int | None) -> float:
    """The multiplier of the base lr at optimizer step ``step`` (0-based): a linear warm-up ``(step + 1) / warmup``
    over the first ``warmup_steps``, then 1 ("constant") or a cosine decay to 0 at ``total_steps`` ("cosine")."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    if schedule == "constant":
        return 1.0
    progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


@dataclass(frozen=True)
class OptimConfig:
    """AdamW, lr 1e-4 (paper, all stages); ``schedule`` and ``warmup_steps`` as in ``lr_factor`` (default: the
    paper's constant lr, no warm-up)."""

    lr: float = 1e-4
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    schedule: str = "constant"
    warmup_steps: int = 0

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got lr={self.lr}.")
        if self.schedule not in LR_SCHEDULES:
            raise ValueError(f"lr schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.schedule!r}.")
        if isinstance(self.warmup_steps, bool) or not isinstance(self.warmup_steps, int) or self.warmup_steps < 0:
            raise ValueError(f"lr warm-up steps must be an integer >= 0, got {self.warmup_steps!r}.")

    @property
    def scheduled(self) -> bool:
        """Whether the lr changes over training (else the optimizer runs without a scheduler, as before)."""
        return self.schedule != "constant" or self.warmup_steps > 0


class NonFiniteLossError(FloatingPointError):
    """A loss term became NaN/inf; the message names the step and the term."""


class JointModule(L.LightningModule):
    """Trains ``policy``, ``dynamics`` and ``value`` (``nn.Module``s with a ``loss(td)`` method that
    returns a dict of ``loss_*`` tensors) on window batches (``dgacrl.data.windows``)."""

    #: FLOPs of a batch, for Lightning's ``ThroughputMonitor`` (not measured: it reports samples and batches only)
    flops_per_batch = None

    def __init__(self, policy: torch.nn.Module, dynamics: torch.nn.Module, value: torch.nn.Module,
                 weights: LossWeights = LossWeights(), optim: OptimConfig = OptimConfig(),
                 hparams: dict | None = None, policy_objective: torch.nn.Module | None = None):
        super().__init__()
        self.policy, self.dynamics, self.value = policy, dynamics, value
        # A TorchRL LossModule over the policy (e.g. CFGRL with indicator dropout, AWR weights); default:
        # the plain flow-matching BC loss of the policy.
        self.policy_objective = policy_objective
        self.weights, self.optim = weights, optim
        self.save_hyperparameters({"weights": asdict(weights), "optim": asdict(optim), **(hparams or {})})

    def compute_losses(self, batch: TensorDict) -> dict[str, torch.Tensor]:
        """All enabled loss terms and their weighted sum ``loss``."""
        w = self.weights
        terms: dict[str, torch.Tensor] = {}
        total = torch.zeros((), device=self.device)
        if w.policy > 0:
            out = dict(self.policy_objective(batch).items()) if self.policy_objective is not None \
                else self.policy.loss(batch)
            terms.update(out)
            total = total + w.policy * out["loss_policy"]
        if w.dynamics > 0:
            out = self.dynamics.loss(batch)
            terms.update(out)
            total = total + w.dynamics * out["loss_dynamics"]
        if w.value > 0:
            out = self.value.loss(batch, td_weight=w.td)
            terms.update(out)
            total = total + w.value * out["loss_value"]
            pw = float(getattr(getattr(self.value, "cfg", None), "prediction_weight", 0.0))
            if pw > 0:  # V also trained on f's predictions (ValueConfig.prediction_weight)
                terms["loss_value_prediction"] = pw * self.value.prediction_loss(batch, self.dynamics)
                total = total + w.value * terms["loss_value_prediction"]
        terms["loss"] = total
        return terms

    def _check_finite(self, terms: dict[str, torch.Tensor], stage: str) -> None:
        for name, value in terms.items():
            if not bool(torch.isfinite(value).all()):
                raise NonFiniteLossError(
                    f"{stage} step {self.global_step}: loss term {name!r} is {value.item()}. Lower the learning "
                    "rate, check the data with the episode validator, or resume from the last checkpoint.")

    def training_step(self, batch: TensorDict, batch_idx: int) -> torch.Tensor:
        terms = self.compute_losses(batch)
        self._check_finite(terms, "train")
        self.log_dict({f"train/{k}": v.detach() for k, v in terms.items()}, prog_bar=False,
                      batch_size=batch.batch_size[0])
        self.log("loss", terms["loss"].detach(), prog_bar=True, logger=False, batch_size=batch.batch_size[0])
        return terms["loss"]

    def validation_step(self, batch: TensorDict, batch_idx: int) -> None:
        terms = self.compute_losses(batch)
        self._check_finite(terms, "validation")
        self.log_dict({f"val/{k}": v for k, v in terms.items()}, batch_size=batch.batch_size[0])

    def configure_optimizers(self):
        """AdamW over the trained models; with a schedule (``OptimConfig.scheduled``) a ``LambdaLR`` of ``lr_factor``
        stepped every optimizer step (``interval: step``) over the trainer's ``max_steps``."""
        params = [p for m, wt in ((self.policy, self.weights.policy), (self.dynamics, self.weights.dynamics),
                                  (self.value, self.weights.value)) if wt > 0 for p in m.parameters()]
        opt = torch.optim.AdamW(params, lr=self.optim.lr, weight_decay=self.optim.weight_decay)
        if not self.optim.scheduled:
            return opt
        o = self.optim
        total = self.trainer.max_steps if self._trainer is not None else -1
        if o.schedule == "cosine" and (total is None or total < 1):
            raise ValueError("the cosine lr schedule decays over the training's max_steps; train with a Trainer "
                             "that sets max_steps.")
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: lr_factor(step, o.schedule, o.warmup_steps, total))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "frequency": 1}}
