"""``JointModule``: one LightningModule that trains any subset of policy π, dynamics f and value V.

Human-video pretraining trains all three jointly (paper, Training Details); robot adaptation trains f and
V with the TD term (×10); policy initialization / extraction trains π. One module, configured by which
terms are on, instead of one trainer per stage.
"""

from __future__ import annotations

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


@dataclass(frozen=True)
class OptimConfig:
    """AdamW, lr 1e-4 (paper, all stages)."""

    lr: float = 1e-4
    weight_decay: float = 1e-4
    grad_clip: float = 1.0

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got lr={self.lr}.")


class NonFiniteLossError(FloatingPointError):
    """A loss term became NaN/inf; the message names the step and the term."""


class JointModule(L.LightningModule):
    """Trains ``policy``, ``dynamics`` and ``value`` (``nn.Module``s with a ``loss(td)`` method that
    returns a dict of ``loss_*`` tensors) on window batches (``dgacrl.data.windows``)."""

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
        params = [p for m, wt in ((self.policy, self.weights.policy), (self.dynamics, self.weights.dynamics),
                                  (self.value, self.weights.value)) if wt > 0 for p in m.parameters()]
        return torch.optim.AdamW(params, lr=self.optim.lr, weight_decay=self.optim.weight_decay)
