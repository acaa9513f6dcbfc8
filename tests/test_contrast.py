"""Guidance between two separately trained policies (models/contrast.py)."""

from __future__ import annotations

import pytest
import torch

from dgacrl.models.contrast import ContrastPolicy
from tests.model_helpers import tiny_models


def _pair():
    (pos_models, batch), (neg_models, _) = tiny_models(seed=0), tiny_models(seed=1)
    neg = neg_models.policy
    neg.action_normalizer.load_state_dict(pos_models.policy.action_normalizer.state_dict())  # one initialization
    return pos_models.policy, neg, batch


def test_guidance_one_is_the_positive_policy_and_zero_the_negative():
    pos, neg, batch = _pair()
    both = ContrastPolicy(pos, neg)
    noise = torch.randn(batch.batch_size[0], pos.horizon, pos.action_dim, generator=torch.Generator().manual_seed(0))
    ctx = both.encode(batch, indicator=1)
    torch.testing.assert_close(both.sample(ctx, noise=noise, guidance=1.0), pos.sample(pos.encode(batch, indicator=1), noise=noise))
    torch.testing.assert_close(both.sample(ctx, noise=noise, guidance=0.0), neg.sample(neg.encode(batch, indicator=1), noise=noise))
    far = both.sample(ctx, noise=noise, guidance=2.0)
    assert far.shape == noise.shape and not torch.allclose(far, both.sample(ctx, noise=noise, guidance=1.0))


def test_one_step_extrapolates_linearly_away_from_the_negative():
    pos, neg, batch = _pair()
    both = ContrastPolicy(pos, neg)
    noise = torch.randn(batch.batch_size[0], pos.horizon, pos.action_dim, generator=torch.Generator().manual_seed(1))
    ctx = both.encode(batch)
    a = {w: both.sample(ctx, noise=noise, steps=1, guidance=w) for w in (0.0, 1.0, 2.0)}
    torch.testing.assert_close(a[2.0] - a[1.0], a[1.0] - a[0.0], rtol=1e-4, atol=1e-5)  # one Euler step: linear in w


def test_policies_with_other_normalizers_are_refused():
    (pos_models, _), (neg_models, _) = tiny_models(seed=0), tiny_models(seed=3)
    with torch.no_grad():
        for b in neg_models.policy.action_normalizer.buffers():
            if b.is_floating_point():
                b.add_(1.0)
    with pytest.raises(ValueError, match="normalize actions differently"):
        ContrastPolicy(pos_models.policy, neg_models.policy)
