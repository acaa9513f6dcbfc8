"""Classifier-free guidance between two separately trained flow policies (an analysis of the extraction).

CFGRL trains one network for ``π(a | o, I)`` and guides ``v_null + w (v_{I=1} − v_null)``. In this
repository's measurements the shared network's I = 1 branch learns close to the mixture of all the data
(docs/results.md). ``ContrastPolicy`` asks what the guidance is worth when the branches cannot mix. The
positive policy is trained on the good data only (e.g. BC on the demos) and the negative one on everything
(the loop's data: demos and rollouts). Sampling integrates

    v(a^τ, τ) = v_neg(a^τ, τ; h_neg) + w [v_pos(a^τ, τ; h_pos) − v_neg(a^τ, τ; h_neg)]

so ``w = 1`` is the positive policy alone and ``w > 1`` extrapolates away from the behaviour only the
negative data shows. It has the policy interface the deployed module reads (``encode``, ``sample``,
``horizon``, ``action_dim``, ``cfg``), so ``make_policy_module(ContrastPolicy(pos, neg), ..., guidance=w)``
rolls it out.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn

from dgacrl.models import flow


class ContrastPolicy(nn.Module):
    """``positive`` and ``negative``: two ``FlowPolicy`` of one architecture with the same action normalizer."""

    def __init__(self, positive: nn.Module, negative: nn.Module):
        super().__init__()
        if positive.horizon != negative.horizon or positive.action_dim != negative.action_dim:
            raise ValueError("the two policies must sample chunks of the same shape "
                             f"({positive.horizon}x{positive.action_dim} vs {negative.horizon}x{negative.action_dim}).")
        p, n = positive.action_normalizer.state_dict(), negative.action_normalizer.state_dict()
        if p.keys() != n.keys() or not all(torch.equal(p[k], n[k]) for k in p):
            raise ValueError("the two policies normalize actions differently: train both from one initialization "
                             "(their velocities are combined in the normalized action space).")
        self.positive, self.negative = positive, negative
        self.horizon, self.action_dim, self.cfg = positive.horizon, positive.action_dim, positive.cfg

    def encode(self, td: TensorDictBase, indicator: int | Tensor | None = None) -> TensorDict:
        """Both contexts ``{"positive": h_pos, "negative": h_neg}`` ``[B]``, each with ``indicator`` as given."""
        pos, neg = self.positive.encode(td, indicator=indicator), self.negative.encode(td, indicator=indicator)
        return TensorDict({"positive": pos, "negative": neg}, batch_size=pos.batch_size)

    @torch.no_grad()
    def sample(self, ctx: TensorDictBase, noise: Tensor | None = None, steps: int | None = None,
               guidance: float | Tensor = 1.0, ctx_uncond: TensorDictBase | None = None, **_: object) -> Tensor:
        """``[B, H, 20]`` (world frame) from noise ``[B, H, 20]``, guided with weight ``guidance`` from the
        negative towards the positive policy (module docstring). ``ctx_uncond`` is not used: the negative
        policy plays the unconditional branch."""
        pos, neg = ctx["positive"], ctx["negative"]

        def velocity(a: Tensor, tau: Tensor) -> Tensor:
            return flow.cfg_velocity(self.positive.velocity(a, tau, pos), self.negative.velocity(a, tau, neg),
                                     guidance)

        return self.positive.sample(pos, noise=noise, steps=steps, velocity_fn=velocity)
