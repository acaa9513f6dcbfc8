"""Tiny model fixtures shared by the model and objective tests (fast on one CPU thread)."""

from __future__ import annotations

import torch

from dgacrl.models import DataShapes, ModelsConfig, fit_normalizers, make_models
from dgacrl.models.synthetic import synthetic_windows

TINY = DataShapes(token_dim=5, max_tokens=3, n_points=8, history=4, chunk=5, vocab_size=4)
ARCH = dict(layers=2, heads=2, width=32)


def randomize_zero_inits(models) -> None:
    """Give the zero-initialized heads / adaLN modulations random weights, like a trained model has."""
    with torch.no_grad():
        for m in models.modules():
            if isinstance(m, torch.nn.Linear) and m.weight.abs().max() == 0:
                m.weight.normal_(0.0, 0.2)
        models.policy.indicator.weight.normal_(0.0, 1.0)


def tiny_models(shapes: DataShapes = TINY, seed: int = 0, randomize: bool = True, **extra):
    """(models in eval mode with fitted normalizers, a [8] synthetic window batch); `extra` per-model overrides."""
    torch.manual_seed(seed)
    cfg = ModelsConfig.from_dict({
        "shapes": vars(shapes),
        "policy": {**ARCH, "policy_history": 2, **extra.get("policy", {})},
        "dynamics": {**ARCH, "points_per_token": 2, **extra.get("dynamics", {})},
        "value": {**ARCH, "points_per_token": 2, **extra.get("value", {})},
    })
    models = make_models(cfg)
    batch = synthetic_windows(cfg.shapes, 8, seed=seed, n_real_tokens=2)
    fit_normalizers(models, batch)
    if randomize:
        randomize_zero_inits(models)
    return models.eval(), batch
