"""``ValueLoss``: MSE to ``gamma^(T-t) r_T`` plus the weighted TD term of ``ValueModel`` (paper L_V, L_TD)."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from dgacrl import keys
from dgacrl.models.value import ValueModel
from dgacrl.objectives.common import ModelLoss


class ValueLoss(ModelLoss):
    """``loss_mse + loss_td`` with ``loss_td = td_weight * ||V_t - (r_t + gamma (1 - done) V_{t+1})||^2``.

    Args:
        value: the ``ValueModel``.
        td_weight: weight of the TD term (paper: 10 when deployed; default: the model config's, 0).
        gamma: discount (default: the model config's; must match the one of ``value_target``).

    ``set_keys(reward=("next", "reward"), done=("next", "done"))`` reads TorchRL-style transitions.
    """

    @dataclass
    class _AcceptedKeys:
        tokens: NestedKey = keys.TOKENS
        token_mask: NestedKey = keys.TOKEN_MASK
        points: NestedKey = keys.POINTS
        point_visible: NestedKey = keys.POINT_VISIBLE
        wrist: NestedKey = keys.WRIST
        value_target: NestedKey = keys.VALUE_TARGET
        reward: NestedKey = keys.REWARD
        done: NestedKey = keys.DONE
        next: NestedKey = keys.NEXT
        instruction_id: NestedKey = keys.INSTRUCTION_ID
        lang: NestedKey = keys.LANG

    default_keys = _AcceptedKeys
    _out_keys = ("loss_mse", "loss_td")

    def __init__(self, value: ValueModel, *, td_weight: float | None = None, gamma: float | None = None):
        super().__init__(value)
        self.td_weight = value.cfg.td_weight if td_weight is None else float(td_weight)
        self.gamma = value.cfg.gamma if gamma is None else float(gamma)
        if self.td_weight < 0 or not 0 < self.gamma <= 1:
            raise ValueError(f"need td_weight >= 0 and gamma in (0, 1], got {self.td_weight=}, {self.gamma=}")

    @property
    def out_keys(self) -> list[str]:
        return list(self._out_keys) + (["mse_td"] if self.td_weight > 0 else [])

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        out = self.model.loss(self._remap(tensordict), td_weight=self.td_weight, gamma=self.gamma)
        out.pop("loss_value")  # = loss_mse + loss_td
        return self._output(out)
