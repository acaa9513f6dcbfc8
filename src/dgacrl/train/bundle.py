"""The model bundle: policy, dynamics and value weights + everything needed to rebuild them.

``save_bundle`` writes ``models.pt`` atomically; ``load_bundle`` rebuilds the models and fails with a
clear message on a missing, corrupt or mismatched file. Later stages (adaptation, self-improvement)
start from a bundle, not from a Lightning checkpoint.
"""

from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

import torch
from torch import nn

from dgacrl.data.windows import WindowConfig
from dgacrl.models.config import ModelsConfig
from dgacrl.models.language import InstructionVocab
from dgacrl.world_state import EFFECTOR_FORMAT_NOTE

BUNDLE_FORMAT = "dgacrl-models"
BUNDLE_VERSION = 2  # 2: models of the world state with the effector (dgacrl.world_state)


class BundleError(RuntimeError):
    """A model bundle that cannot be used; the message says why and what to do."""


def save_bundle(path: str | os.PathLike, models: nn.ModuleDict, mc: ModelsConfig, window: WindowConfig,
                vocab: InstructionVocab, extra: dict | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": BUNDLE_FORMAT, "version": BUNDLE_VERSION, "model_cfg": mc.to_dict(),
               "window": asdict(window), "vocab": vocab.to_list(), "extra": extra or {},
               "state": {name: m.state_dict() for name, m in models.items()}}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_bundle(path: str | os.PathLike, expect_dims: dict | None = None):
    """Rebuild ``(models, info)`` from a bundle; ``info`` holds ``config``, ``window``, ``vocab``, ``extra``.
    ``expect_dims`` (``{"D", "Lz", "Lp"}`` of a dataset) must match the bundle's shapes."""
    from dgacrl.models.factory import make_models

    path = Path(path)
    if not path.is_file():
        raise BundleError(f"No model bundle at {path}; run `dgacrl pretrain` first or fix the path.")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise BundleError(f"{path} is not a readable model bundle ({type(err).__name__}: {err}); it may be "
                          "truncated. A bundle of `dgacrl improve`'s cache is rebuilt by the next run (the unreadable "
                          "file is kept beside it); a run's own stage bundle (RUN/STAGE/models.pt): redo the stage "
                          "and every later one with `dgacrl improve ... out=RUN redo=STAGE`; a `dgacrl pretrain` "
                          "bundle: run it again.") from None
    if not isinstance(payload, dict) or payload.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{path} is not a dgacrl model bundle.")
    if payload["version"] == 1:
        raise BundleError(f"{path} has bundle version 1, which {EFFECTOR_FORMAT_NOTE}; re-train it on a corpus "
                          "recorded with this dgacrl (`dgacrl record-human`, then `dgacrl pretrain`, or "
                          "`dgacrl improve` with a new cache=).")
    if payload["version"] != BUNDLE_VERSION:
        raise BundleError(f"{path} has bundle version {payload['version']}, this dgacrl reads {BUNDLE_VERSION}.")
    mc = ModelsConfig.from_dict(payload["model_cfg"])
    have = {"D": mc.shapes.token_dim, "Lz": mc.shapes.max_tokens, "Lp": mc.shapes.n_points}
    for k, v in (expect_dims or {}).items():
        if k in have and have[k] != v:
            raise BundleError(f"{path} was trained with {k}={have[k]} but the data has {k}={v}; use a bundle "
                              "trained on data with the same token/point layout.")
    models = make_models(mc)
    for name, model in models.items():
        try:
            model.load_state_dict(payload["state"][name])
        except (RuntimeError, KeyError) as err:
            raise BundleError(f"{path}: the {name} weights do not fit the model built from the bundle's "
                              f"config ({str(err).splitlines()[0]}).") from None
    models.eval()
    info = {"config": mc, "window": WindowConfig(**payload["window"]), "vocab": InstructionVocab(payload["vocab"]),
            "extra": payload["extra"]}
    return models, info
