"""Within-state ranking on a probe dump (``dgacrl probe ... dump=FILE``): V's scores of the dumped states,
the pair accuracies per class of pair, and the hand-relative feature MLP that says what a state's hand-object
geometry allows. Shared by ``tools/value_ranking.py`` (other value models) and ``tools/dynamics_ranking.py``
(other dynamics models)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from scipy.stats import rankdata
from torch import nn

from dgacrl import keys
from dgacrl.data.windows import EpisodeWindows
from dgacrl.eval.probe import pair_accuracy, pair_classes, selection_figures
from dgacrl.models.dynamics import object_anchors


def auc(score: np.ndarray, label: np.ndarray) -> float:
    """ROC-AUC of ``score`` for ``label`` (Mann-Whitney), NaN with one class only."""
    pos, neg = label.sum(), (~label).sum()
    if pos == 0 or neg == 0:
        return float("nan")
    r = rankdata(score)
    return float((r[label].sum() - pos * (pos + 1) / 2) / (pos * neg))


@torch.no_grad()
def score(value: nn.Module, records: list[dict], which: str) -> np.ndarray:
    """V of every record's ``which`` ("reached" / "predicted") states -> ``[S, K]``."""
    value.eval()
    out = []
    for r in records:
        s = r[which]
        out.append(value.predict_from(s[keys.TOKENS], s[keys.TOKEN_MASK], s[keys.POINTS], s[keys.POINT_VISIBLE],
                                      s[keys.WRIST], instruction_id=s.get(keys.INSTRUCTION_ID),
                                      lang=s.get(keys.LANG)).float().numpy())
    return np.stack(out)


class Outcomes(NamedTuple):
    """The dump's outcomes: ``success [S, K]`` after the policy continues, the pair classes of its
    candidates (``eval.probe.pair_classes``) and their kinds ``[S][K]``."""

    success: np.ndarray
    classes: dict[str, np.ndarray]
    kinds: list[list[str]]

    @classmethod
    def of(cls, records: list[dict]) -> Outcomes:
        """From a probe dump's records (``eval.probe.load_dump``)."""
        kinds = [list(r["kinds"]) for r in records]
        return cls(np.stack([r["success"].numpy() for r in records]).astype(bool), pair_classes(kinds), kinds)


def pair_figures(score: np.ndarray, outcomes: Outcomes, name: str) -> dict:
    """``score [S, K]`` -> ``{"pair_NAME": accuracy over all pairs, "pair_NAME_CLASS": per class of pair}`` and
    the pair counts (``"pairs"``, ``"pairs_CLASS"``)."""
    out = {}
    for c, keep in [("", None), *outcomes.classes.items()]:
        got = pair_accuracy(score, outcomes.success, keep)
        suffix = f"_{c}" if c else ""
        out[f"pair_{name}{suffix}"], out[f"pairs{suffix}"] = got.accuracy, got.pairs
    return out


def figures(v_real: np.ndarray, v_f: np.ndarray, outcomes: Outcomes) -> dict:
    """Pair accuracies of ``v_real`` (all pairs) and of ``v_f`` ``[S, K]`` (``pair_figures``: all pairs and per
    class), the pair counts, the AUC of ``v_real``, and the success of the DGAC candidate ``v_f`` ranks first
    against a random one of them (``eval.probe.selection_figures``)."""
    real = pair_accuracy(v_real, outcomes.success)
    sel = selection_figures(v_f, v_real, outcomes.success, outcomes.kinds)
    return {**pair_figures(v_f, outcomes, "v_f"), "pairs": real.pairs, "pair_v_real": real.accuracy,
            "auc_v_real": auc(v_real.ravel(), outcomes.success.ravel()),
            "picked_success": sel.success_selected, "random_success": sel.success_mean, "best_success": sel.success_best}


def hand_relative_features(tokens, points, wrist, g: int = 4):
    """``z [..., Lz, D], P [..., Lp, H', 3], s [..., 20] -> [..., F]``: both hands' positions minus every token
    position and point-group centroid (current frame), and the closures."""
    anchors = torch.cat(object_anchors(tokens, points, g), dim=-2)  # [..., L, 3]
    hands = torch.stack([wrist[..., 0:3], wrist[..., 10:13]], dim=-2)  # [..., 2, 3]
    rel = hands[..., None, :, :] - anchors[..., :, None, :]  # [..., L, 2, 3]
    return torch.cat([rel.flatten(-3), wrist[..., [9, 19]]], dim=-1)


def fit_feature_mlp(train: EpisodeWindows, records: list[dict], seed: int):
    """A plain MLP (64 hidden units, 800 full-batch AdamW steps) on ``hand_relative_features`` of the current
    frame with the episode's success as a logistic target, fitted on ``train`` -> ``scored(objects, wrist,
    on=None)``: its ``[S, K]`` scores of ``records`` (or of the records ``on``) with the objects of their state
    ``objects`` and the wrist of ``wrist`` ("reached" / "predicted" / "kinematic")."""
    td = train.__getitems__(torch.arange(len(train)))
    x = hand_relative_features(td[keys.TOKENS], td[keys.POINTS], td[keys.WRIST])
    y = train.ep_success[td[keys.EPISODE]].float()
    mu, sd = x.mean(0), x.std(0) + 1e-3
    torch.manual_seed(seed)
    mlp = nn.Sequential(nn.Linear(x.shape[1], 64), nn.GELU(), nn.Linear(64, 1))
    opt = torch.optim.AdamW(mlp.parameters(), 3e-3, weight_decay=1e-2)
    for _ in range(800):
        loss = nn.functional.binary_cross_entropy_with_logits(mlp((x - mu) / sd).squeeze(-1), y)
        opt.zero_grad()
        loss.backward()
        opt.step()

    def scored(objects: str, wrist: str, on: list[dict] | None = None) -> np.ndarray:
        with torch.no_grad():
            return np.stack([mlp((hand_relative_features(r[objects][keys.TOKENS], r[objects][keys.POINTS],
                                                         r[wrist][keys.WRIST]) - mu) / sd).squeeze(-1).numpy()
                             for r in (records if on is None else on)])

    return scored
