"""Cross-fitted value models: V never judges an episode it was fine-tuned on (issue 10, cause 8).

In the paper's schedule V is fine-tuned on all collected data and then gates, scores and labels the very
failures it was fitted to. With a few dozen failed episodes V memorizes their outcome (docs/results.md,
default profile: median V −0.40 for stored failures against 0.64 for successes), so no failure passes
the recoverability test δ_v and every advantage of a stored episode is an in-sample fit. Cross-fitting
by episode removes that: the episodes are split into ``K`` folds, ``V_k`` is fine-tuned on every fold but
``k``, and each window of fold ``k`` is judged by ``V_k`` — its DGAC gate and candidates (with the reference
bank's values from the same ``V_k``) and its advantage.

- ``episode_folds``: the fold of every episode (a seeded permutation, balanced within successes and within
  failures so every ``V_k`` sees both outcomes).
- ``fit_crossfit_values``: the ``K`` fine-tuned value models, ``CrossFitValue``.
- ``CrossFitValue``: an ``nn.Module`` with the ``ValueModel`` interface that routes every window to its fold's
  ``V_k`` by ``keys.EPISODE``; ``fold_value(k)`` is ``V_k`` itself (for a per-fold DGAC transform).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

from dgacrl import keys


def episode_folds(success: Tensor, folds: int, seed: int = 0) -> Tensor:
    """``success [E]`` (bool per episode) -> ``fold [E]`` in ``0..folds-1``: successes and failures each dealt
    round-robin over the folds in a seeded random order."""
    if folds < 2:
        raise ValueError(f"cross-fitting needs folds >= 2, got {folds}")
    g = torch.Generator().manual_seed(int(seed))
    fold = torch.empty(len(success), dtype=torch.long)
    offset = 0
    for outcome in (True, False):
        idx = torch.nonzero(success == outcome).squeeze(-1)
        idx = idx[torch.randperm(len(idx), generator=g)]
        fold[idx] = (torch.arange(len(idx)) + offset) % folds
        offset += len(idx)  # the failures continue where the successes stopped: folds stay balanced in size
    return fold


class CrossFitValue(nn.Module):
    """``V(td) [B]``: each window scored by ``V_{fold[episode]}`` (``td[keys.EPISODE]`` indexes ``fold``).

    ``forward``, ``score_predictions`` and ``loss``-free evaluation only: it is a judge, not a trainee.
    """

    def __init__(self, values: list[nn.Module], fold: Tensor):
        super().__init__()
        self.values = nn.ModuleList(values)
        self.register_buffer("fold", fold.clone().long())

    @property
    def folds(self) -> int:
        return len(self.values)

    def fold_value(self, k: int) -> nn.Module:
        return self.values[k]

    def _route(self, td: TensorDictBase, fn) -> Tensor:
        fold = self.fold[td[keys.EPISODE].long()]
        out = None
        for k, value in enumerate(self.values):
            sel = fold == k
            if not bool(sel.any()):
                continue
            part = fn(value, td[sel])
            if out is None:
                out = part.new_zeros((len(fold), *part.shape[1:]))
            out[sel] = part
        return out

    def forward(self, td: TensorDictBase) -> Tensor:
        """``V_{fold}(o_t) [B]``."""
        return self._route(td, lambda v, part: v(part))


@dataclass
class CrossFitReport:
    """In-sample (V fine-tuned on everything) against out-of-fold values of the stored episodes' windows."""

    folds: int
    median_fail_in_sample: float
    median_fail_out_of_fold: float
    median_success_in_sample: float
    median_success_out_of_fold: float

    def to_dict(self) -> dict:
        return {k: (float(v) if isinstance(v, float) else v) for k, v in vars(self).items()}


def fit_crossfit_values(value: nn.Module, models: nn.ModuleDict, all_set, folds: int, steps: int, out: Path,
                        trainer_cfg, seed: int = 0) -> CrossFitValue:
    """``K`` copies of ``value`` (the V before this iteration's fine-tuning), ``V_k`` fine-tuned ``steps`` on the
    windows of every episode outside fold ``k`` (MSE + TD ×10, as the paper's fine-tuning) -> ``CrossFitValue``."""
    from dgacrl.data.windows import LabeledWindows
    from dgacrl.train.fit import fit_one

    fold = episode_folds(all_set.ep_success, folds, seed)
    frame_fold = fold[all_set.frame_episode]
    values = []
    for k in range(folds):
        v_k = copy.deepcopy(value)
        train = LabeledWindows(all_set, torch.nonzero(frame_fold != k).squeeze(-1))
        if steps > 0 and len(train):
            fit_one(models, "value", v_k, train, steps, str(Path(out) / f"fold{k}"), trainer_cfg, td=10.0,
                    seed=seed + k)
        values.append(v_k.eval())
    return CrossFitValue(values, fold)


@torch.no_grad()
def crossfit_report(in_sample: nn.Module, crossfit: CrossFitValue, all_set, max_windows: int = 2048,
                    seed: int = 0) -> CrossFitReport:
    """Medians of V over (up to ``max_windows`` random) windows of failed and of successful episodes, with the
    in-sample V and with the out-of-fold ``CrossFitValue``: how much of V's verdict was memorization."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(all_set), generator=g)[:max_windows]
    v_in, v_out, succ = [], [], []
    for chunk in idx.split(256):
        td = all_set.__getitems__(chunk)
        v_in.append(in_sample(td))
        v_out.append(crossfit(td))
        succ.append(all_set.ep_success[td[keys.EPISODE]])
    v_in, v_out, succ = torch.cat(v_in), torch.cat(v_out), torch.cat(succ)

    def med(v, mask):
        return float(v[mask].median()) if bool(mask.any()) else float("nan")

    return CrossFitReport(crossfit.folds, med(v_in, ~succ), med(v_out, ~succ), med(v_in, succ), med(v_out, succ))
