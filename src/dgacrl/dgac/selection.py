"""Candidate selection over predicted values (Alg. 1 last line; ablations V1-V5 of Tab. ablation_dgac).

A selector maps the predicted values ``V_{t+H-1}^(n)`` of ``N`` candidates ``[B, N]`` and one uniform draw
``u [B]`` in ``[0, 1)`` per state (drawn by the caller with the state's noise, so a choice does not depend on
how states are batched; only the random selector reads it) to the chosen candidate ``[B]`` (long):

| name     | paper            | choice                                                                  |
|----------|------------------|-------------------------------------------------------------------------|
| "max"    | Ours             | ``argmax_n V^(n)``                                                      |
| "random" | V3 (Rand. Val.)  | uniform over the ``N`` candidates                                       |
| "median" | V4 (Med. Val.)   | the median-ranked candidate (lower median for even ``N``)               |
| "min"    | V5 (Min. Val.)   | ``argmin_n V^(n)``                                                      |

Two modes act at the transform level, without a candidate pool (``TRANSFORM_MODES``):
``"reference"`` (V2: copy the retrieved reference's own action chunk) and ``"none"`` (V1: no repair).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

Selector = Callable[[Tensor, Tensor], Tensor]


def select_max(values: Tensor, u: Tensor | None = None) -> Tensor:
    """``[B, N] -> [B]``: ``argmax_n`` (Ours)."""
    return values.argmax(dim=1)


def select_min(values: Tensor, u: Tensor | None = None) -> Tensor:
    """``[B, N] -> [B]``: ``argmin_n`` (V5)."""
    return values.argmin(dim=1)


def select_median(values: Tensor, u: Tensor | None = None) -> Tensor:
    """``[B, N] -> [B]``: the candidate of rank ``(N - 1) // 2`` in ascending value (V4, lower median)."""
    order = values.argsort(dim=1)
    return order[:, (values.shape[1] - 1) // 2]


def select_random(values: Tensor, u: Tensor | None = None) -> Tensor:
    """``[B, N], u [B] -> [B]``: candidate ``floor(u N)``, uniform over candidates, ignoring the values (V3).

    Without ``u`` it draws from torch's global generator.
    """
    B, N = values.shape
    if u is None:
        u = torch.rand(B, device=values.device)
    return (u.to(values.device) * N).long().clamp_(0, N - 1)


#: name -> selector over a candidate pool; add an entry to plug in another ranking (e.g. a VLM, V6).
SELECTIONS: dict[str, Selector] = {
    "max": select_max,
    "random": select_random,
    "median": select_median,
    "min": select_min,
}
#: Modes handled by ``DGACTransform`` itself: V2 copies the reference chunk, V1 repairs nothing.
TRANSFORM_MODES = ("reference", "none")


def valid_selections() -> list[str]:
    """Every accepted ``DGACConfig.selection``: the registered selectors, then the transform-level modes."""
    return [*SELECTIONS, *TRANSFORM_MODES]


def get_selector(name: str) -> Selector:
    """``SELECTIONS[name]``; an unknown name raises ``ValueError`` listing the valid ones."""
    if name not in SELECTIONS:
        hint = " (a transform-level mode: it has no candidate selector)" if name in TRANSFORM_MODES else ""
        raise ValueError(f"unknown candidate selection {name!r}{hint}; valid: {valid_selections()}")
    return SELECTIONS[name]


def check_selection(name: str) -> str:
    """``name`` if it is a selector or a transform-level mode, else ``ValueError`` listing the valid ones."""
    if name not in SELECTIONS and name not in TRANSFORM_MODES:
        raise ValueError(f"unknown DGAC selection {name!r}; valid: {valid_selections()}")
    return name
