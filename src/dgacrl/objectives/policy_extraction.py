"""Policy extraction from advantages: ``CFGRLLoss`` (CFGRL / RECAP / ours) and ``AWRLoss`` (AWR baseline).

Both are ``FlowBCLoss`` (x-prediction flow matching, paper Eq. humanpretrain) with what the extraction
adds: CFGRL trains on the improvement indicator ``I = 1[A_hat > eps]`` of the data and drops it to null on a
fraction ``p_uncond`` of the samples, so one network holds ``pi(a | o, I)`` and ``pi(a | o)`` for
classifier-free guidance (paper Preliminaries, ``pi_hat ∝ pi_ref p(I | A_hat)^beta``); AWR weights each
sample by ``min(exp(A_hat / beta), w_max)`` (Appendix "Baseline Implementation Details"). How the guidance
weight ``w`` of ``FlowPolicy.sample`` plays CFGRL's ``beta``: docs/improvement.md.
"""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from dgacrl import keys
from dgacrl.improve.advantage import awr_weights
from dgacrl.models.policy import FlowPolicy, indicator_tensor
from dgacrl.objectives.flow_bc import FlowBCLoss

#: Probability of training a sample unconditionally (I -> null). CFG commonly uses 0.1-0.2.
DEFAULT_P_UNCOND = 0.1
#: AWR (Peng et al. 2019): temperature beta and the weight clip w_max.
DEFAULT_AWR_BETA = 1.0
DEFAULT_AWR_MAX_WEIGHT = 20.0


class CFGRLLoss(FlowBCLoss):
    """Advantage-conditioned flow BC: ``L_pi`` on ``(o, I)`` with ``I`` -> null (2) w.p. ``p_uncond``.

    Reads ``indicator [B]`` (``I in {0, 1}`` from ``improvement_indicator``; demos carry 1) and the
    ``FlowBCLoss`` keys; returns ``TensorDict(loss_policy=[])``. RECAP is this loss on D_succ ∪ D_fail
    (no repair); ours on D_succ ∪ D_repair.

    Args:
        policy: the ``FlowPolicy``.
        p_uncond: indicator dropout probability (default 0.1; 0 trains no unconditional branch, and then
            guidance with ``ctx_uncond`` has nothing to contrast with).
    """

    def __init__(self, policy: FlowPolicy, *, p_uncond: float = DEFAULT_P_UNCOND):
        super().__init__(policy, indicator_dropout=p_uncond)

    @property
    def p_uncond(self) -> float:
        return self.indicator_dropout

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        key = self.tensor_keys.indicator
        if tensordict.get(key, None) is None:
            raise KeyError(f"CFGRLLoss needs the improvement indicator {key!r} [B] in the batch: compute it with "
                           "dgacrl.improve.advantage.improvement_indicator (I = 1[A > eps]).")
        return super().forward(tensordict)


class AWRLoss(FlowBCLoss):
    """Advantage-weighted flow BC: ``mean_b w_b L_pi,b`` with ``w = min(exp(A / beta), max_weight)``.

    Reads ``advantage [B]`` and the ``FlowBCLoss`` keys; returns ``loss_policy`` and the detached
    ``awr_weight_mean``. The weights are not normalized (AWR's form).

    Args:
        policy: the ``FlowPolicy``.
        beta: temperature (default 1.0, AWR's).
        max_weight: weight clip (default 20, AWR's).
        indicator: the indicator every sample is trained with (default 1: AWR does not condition on I, and
            the policy keeps the demo indicator of its BC initialization, with which it is deployed);
            ``None`` keeps the batch's.
    """

    @dataclass
    class _AcceptedKeys(FlowBCLoss._AcceptedKeys):
        advantage: NestedKey = keys.ADVANTAGE

    default_keys = _AcceptedKeys
    _out_keys = ("loss_policy", "awr_weight_mean")

    def __init__(self, policy: FlowPolicy, *, beta: float = DEFAULT_AWR_BETA,
                 max_weight: float = DEFAULT_AWR_MAX_WEIGHT, indicator: int | None = 1):
        super().__init__(policy)
        if beta <= 0 or max_weight <= 0:
            raise ValueError(f"need beta > 0 and max_weight > 0, got {beta=}, {max_weight=}.")
        self.beta, self.max_weight, self.indicator = float(beta), float(max_weight), indicator

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = self._remap(tensordict)
        adv = td.get(keys.ADVANTAGE, None)
        if adv is None:
            raise KeyError(f"AWRLoss needs the advantage {self.tensor_keys.advantage!r} [B] in the batch "
                           "(dgacrl.improve.advantage.window_advantages).")
        w = awr_weights(adv.detach(), self.beta, self.max_weight)
        if self.indicator is not None:
            td = td.copy()
            td.set(keys.INDICATOR, indicator_tensor(self.indicator, td.batch_size[0], w.device))
        out = self.model.loss(td, weight=w)
        out["awr_weight_mean"] = w.mean()
        return self._output(out)
