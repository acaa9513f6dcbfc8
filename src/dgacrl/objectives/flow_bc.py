"""``FlowBCLoss``: x-prediction flow-matching behaviour cloning of ``FlowPolicy`` (paper Eq. humanpretrain)."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from dgacrl import keys
from dgacrl.models.policy import FlowPolicy, drop_indicator
from dgacrl.objectives.common import ModelLoss


class FlowBCLoss(ModelLoss):
    """``L_pi = ||a_hat^tau - a_{t:t+H-1}||^2`` over valid steps -> ``TensorDict(loss_policy=[])``.

    Args:
        policy: the ``FlowPolicy``.
        indicator_dropout: probability of replacing the indicator by null (2) per sample, so the policy
            also learns the unconditional field used by classifier-free guidance (CFGRL). 0 disables.
        weight_key: optional key of a per-sample weight ``[B]`` (e.g. AWR's clipped ``exp(A / beta)``).
    """

    @dataclass
    class _AcceptedKeys:
        hist_wrist: NestedKey = keys.HIST_WRIST
        hist_tokens: NestedKey = keys.HIST_TOKENS
        hist_token_mask: NestedKey = keys.HIST_TOKEN_MASK
        action_chunk: NestedKey = keys.ACTION_CHUNK
        action_mask: NestedKey = keys.ACTION_MASK
        indicator: NestedKey = keys.INDICATOR
        instruction_id: NestedKey = keys.INSTRUCTION_ID
        lang: NestedKey = keys.LANG

    default_keys = _AcceptedKeys
    _out_keys = ("loss_policy",)

    def __init__(self, policy: FlowPolicy, *, indicator_dropout: float = 0.0, weight_key: NestedKey | None = None):
        super().__init__(policy)
        if not 0.0 <= indicator_dropout <= 1.0:
            raise ValueError(f"indicator_dropout must be in [0, 1], got {indicator_dropout}")
        self.indicator_dropout = indicator_dropout
        self.weight_key = weight_key

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = self._remap(tensordict)
        if self.indicator_dropout > 0 and keys.INDICATOR in td.keys():
            td = td.copy()
            td.set(keys.INDICATOR, drop_indicator(td[keys.INDICATOR], self.indicator_dropout))
        weight = None if self.weight_key is None else tensordict.get(self.weight_key)
        return self._output(self.model.loss(td, weight=weight))
