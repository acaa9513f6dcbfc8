"""Policy extraction (paper, "Policy Extraction"): the policy re-trained from an initialization bundle with the
method's objective — CFGRL's advantage-conditioned flow loss (indicator dropout), AWR weights, or BC."""

from __future__ import annotations

from pathlib import Path

import torch

from dgacrl import keys
from dgacrl.config import ImproveConfig
from dgacrl.improve.run_setup import trainer_settings
from dgacrl.models.policy import NULL_INDICATOR
from dgacrl.train.bundle import load_bundle
from dgacrl.train.module import LossWeights


def mixture_weights(groups: dict[str, torch.Tensor], fractions: dict[str, float | None]) -> torch.Tensor | None:
    """Per-window sampling weights ``[N]`` so that group g (a bool mask ``[N]`` of ``groups``; groups disjoint)
    fills ``fractions[g]`` of every batch, uniformly within it; windows in no fixed group share the rest in
    proportion to their number. ``None`` fractions are not fixed; all None: None (uniform sampling). An empty
    group's share goes to the others."""
    fixed = {g: float(f) for g, f in fractions.items() if f is not None and bool(groups[g].any())}
    if not fixed:
        return None
    n = len(next(iter(groups.values())))
    rest = torch.ones(n, dtype=torch.bool)
    for g in fixed:
        rest &= ~groups[g]
    total = sum(fixed.values())
    if total > 1 + 1e-9:
        raise ValueError(f"the fixed batch fractions {fixed} add up to more than 1.")
    rest_share = 1.0 - total if bool(rest.any()) else 0.0
    norm = total + rest_share  # < 1 only when every window is in a fixed group
    w = torch.zeros(n, dtype=torch.float64)
    for g, f in fixed.items():
        w[groups[g]] = f / norm / int(groups[g].sum())
    if rest_share > 0:
        w[rest] = rest_share / norm / int(rest.sum())
    return w


def extraction_sampling(cfg: ImproveConfig, dataset, repaired: torch.Tensor | None) -> torch.Tensor | None:
    """Sampling weights ``[N]`` of the extraction set ``dataset`` (``EpisodeWindows``) for ``cfg.demo_fraction`` /
    ``cfg.repair_fraction`` (``mixture_weights``); ``repaired [N]`` bool marks DGAC's relabeled windows (None:
    none). None where both fractions are None (the paper's uniform sampling)."""
    if cfg.demo_fraction is None and cfg.repair_fraction is None:
        return None
    demo = torch.tensor([m.get("source") == "demo" for m in dataset.metas])[dataset.frame_episode]
    rep = torch.zeros(len(dataset), dtype=torch.bool) if repaired is None else repaired.to(torch.bool)
    return mixture_weights({"demo": demo & ~rep, "repair": rep},
                           {"demo": cfg.demo_fraction, "repair": cfg.repair_fraction})


def extraction_indicator(cfg: ImproveConfig, indicator: torch.Tensor | None) -> torch.Tensor | None:
    """The indicator ``[N]`` the extraction trains each window with: the label I in {0, 1}, or with
    ``cfgrl.negative="unconditional"`` the I = 0 windows as null (2): they train only the unconditional branch."""
    if indicator is None or cfg.cfgrl.negative == "zero":
        return indicator
    ind = indicator.long()
    return torch.where(ind == 0, torch.full_like(ind, NULL_INDICATOR), ind)


#: parameter prefixes of the PolicyConfig switches that ``with_policy_overrides`` may add to a trained policy
ADDED_POLICY_PARAMETERS = ("indicator_time", "rel_embed", "rel_normalizer")


def with_policy_overrides(policy, overrides: dict):
    """``policy`` rebuilt with ``PolicyConfig`` fields ``overrides`` (e.g. ``indicator_in_time=True``,
    ``relative_effector=True``), its weights kept; the parameters the change adds keep their (zero) initialization
    (added normalizers are fitted by ``train_policy``). Any other mismatch raises."""
    from dataclasses import replace

    fresh = type(policy)(replace(policy.cfg, **overrides))
    try:
        missing, unexpected = fresh.load_state_dict(policy.state_dict(), strict=False)
    except RuntimeError as err:  # a weight of another shape
        raise ValueError(f"policy overrides {overrides} change weights beyond the added ones: "
                         f"{str(err).splitlines()[-1].strip()}") from None
    if unexpected or any(not k.startswith(ADDED_POLICY_PARAMETERS) for k in missing):
        raise ValueError(f"policy overrides {overrides} change weights beyond the added ones: missing {missing}, "
                         f"unexpected {unexpected}")
    return fresh


def train_policy(cfg: ImproveConfig, init: Path, train_set, out: Path, objective: str, steps: int,
                 policy_overrides: dict | None = None):
    """Policy extraction from ``init`` (paper: the human-pretrained policy every iteration) by ``objective``;
    ``policy_overrides``: ``with_policy_overrides`` before training (analysis tools)."""
    from dgacrl.objectives import FlowBCLoss
    from dgacrl.train.fit import fit

    models, info = load_bundle(init)
    if policy_overrides:
        models["policy"] = with_policy_overrides(models["policy"], policy_overrides)
    policy = models["policy"]
    if policy.cfg.relative_effector and not bool(policy.rel_normalizer.fitted):  # added by an override
        pick = torch.randperm(len(train_set), generator=torch.Generator().manual_seed(0))[:4096]
        policy.fit_relative(train_set.__getitems__(pick))
    if objective == "cfgrl":
        loss = FlowBCLoss(policy, indicator_dropout=cfg.cfgrl.p_uncond)
    elif objective == "awr":
        loss = FlowBCLoss(policy, weight_key=keys.SAMPLE_WEIGHT)
    elif cfg.cfgrl.bc_uncond:  # BC: the null branch learns the demos too, so CFG contrasts with BC, not the hand
        loss = FlowBCLoss(policy, indicator_dropout=cfg.cfgrl.p_uncond)
    else:
        loss = None
    policy.train()
    fit(models, train_set, LossWeights(policy=1.0, dynamics=0.0, value=0.0), steps, str(out),
        trainer_settings(cfg, policy=True),
        policy_objective=loss, seed=cfg.seed)
    return models["policy"]
