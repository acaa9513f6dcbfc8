"""Glue between data and models: shapes from the data, windows from the model config, normalizers.

One source of truth: the model preset fixes H', H and γ (``shapes.history``, ``shapes.chunk``,
``value.gamma``); the data fixes D, Lz, Lp and the instruction vocabulary.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from dgacrl.data.windows import EpisodeWindows, WindowConfig
from dgacrl.models.config import ModelsConfig
from dgacrl.models.factory import fit_normalizers, make_models


def models_config(model: Mapping | ModelsConfig, dims: Mapping | None = None, vocab_size: int | None = None
                  ) -> ModelsConfig:
    """The validated model config with the data's token/point sizes (``dims``: D, Lz, Lp) and vocabulary."""
    mc = model if isinstance(model, ModelsConfig) else ModelsConfig.from_dict(model)
    changes = {}
    if dims:
        changes.update(token_dim=int(dims["D"]), max_tokens=int(dims["Lz"]), n_points=int(dims["Lp"]))
    if vocab_size is not None:
        changes["vocab_size"] = int(vocab_size)
    return mc.with_shapes(**changes) if changes else mc


def window_config(model: Mapping | ModelsConfig, indicator: int = 2) -> WindowConfig:
    """Training windows that match the model: H' = shapes.history, H = shapes.chunk, γ = value.gamma."""
    mc = models_config(model)
    return WindowConfig(history=mc.shapes.history, chunk=mc.shapes.chunk, gamma=mc.value.gamma, indicator=indicator)


def build_models(mc: ModelsConfig) -> nn.ModuleDict:
    return make_models(mc)


@torch.no_grad()
def fit_on_dataset(models: nn.ModuleDict, dataset: EpisodeWindows, n: int = 4096, seed: int = 0) -> None:
    """Fit every normalizer on up to ``n`` random windows of ``dataset``."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(dataset), generator=g)[:n]
    fit_normalizers(models, dataset.__getitems__(idx))
