"""``make_models(cfg)``: the policy, dynamics and value models of one ``ModelsConfig`` (a preset name works)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from torch import nn

from dgacrl.models.config import ModelsConfig, load_model_config
from dgacrl.models.dynamics import CDiTDynamics
from dgacrl.models.layers import count_parameters
from dgacrl.models.policy import FlowPolicy
from dgacrl.models.value import ValueModel


def make_models(cfg: ModelsConfig | Mapping | str | Path = "cpu") -> nn.ModuleDict:
    """``ModuleDict(policy=FlowPolicy, dynamics=CDiTDynamics, value=ValueModel)``.

    ``cfg`` is a ``ModelsConfig``, a nested dict / OmegaConf node (``ModelsConfig.from_dict``) or a preset
    name / YAML path (``load_model_config``). Normalizers are unfitted: call each model's
    ``fit_normalizers(batch)`` (or ``fit_normalizers(models, batch)``) before training.
    """
    if isinstance(cfg, (str, Path)):
        cfg = load_model_config(cfg)
    elif not isinstance(cfg, ModelsConfig):
        cfg = ModelsConfig.from_dict(cfg)
    return nn.ModuleDict({
        "policy": FlowPolicy(cfg.policy),
        "dynamics": CDiTDynamics(cfg.dynamics),
        "value": ValueModel(cfg.value),
    })


def fit_normalizers(models: nn.ModuleDict, batch) -> None:
    """Fit every model's normalizers on one (large, representative) batch of training windows."""
    for m in models.values():
        m.fit_normalizers(batch)


def parameter_counts(models: nn.ModuleDict) -> dict[str, int]:
    """``{"policy": n, "dynamics": n, "value": n}`` trainable parameters."""
    return {name: count_parameters(m) for name, m in models.items()}
