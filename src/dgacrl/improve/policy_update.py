"""Policy extraction (paper, "Policy Extraction"): the policy re-trained from an initialization bundle with the
method's objective — CFGRL's advantage-conditioned flow loss (indicator dropout), AWR weights, or BC."""

from __future__ import annotations

from pathlib import Path

from dgacrl import keys
from dgacrl.config import ImproveConfig
from dgacrl.improve.run_setup import trainer_settings
from dgacrl.train.bundle import load_bundle
from dgacrl.train.module import LossWeights


def train_policy(cfg: ImproveConfig, init: Path, train_set, out: Path, objective: str, steps: int):
    """Policy extraction from the human-pretrained initialization (paper: same init every iteration)."""
    from dgacrl.objectives import FlowBCLoss
    from dgacrl.train.fit import fit

    models, info = load_bundle(init)
    policy = models["policy"]
    if objective == "cfgrl":
        loss = FlowBCLoss(policy, indicator_dropout=cfg.cfgrl.p_uncond)
    elif objective == "awr":
        loss = FlowBCLoss(policy, weight_key=keys.SAMPLE_WEIGHT)
    elif cfg.cfgrl.bc_uncond:  # BC: the null branch learns the demos too, so CFG contrasts with BC, not the hand
        loss = FlowBCLoss(policy, indicator_dropout=cfg.cfgrl.p_uncond)
    else:
        loss = None
    policy.train()
    fit(models, train_set, LossWeights(policy=1.0, dynamics=0.0, value=0.0), steps, str(out), trainer_settings(cfg),
        policy_objective=loss, seed=cfg.seed)
    return models["policy"]
