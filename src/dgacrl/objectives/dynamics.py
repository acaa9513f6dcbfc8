"""``DynamicsLoss``: flow-matching loss of ``CDiTDynamics`` (paper Eq. humanpretrain, visual term x100)."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from dgacrl import keys
from dgacrl.models.dynamics import CDiTDynamics
from dgacrl.objectives.common import ModelLoss


class DynamicsLoss(ModelLoss):
    """``loss_points + loss_visual`` (visual weighted by ``cfg.visual_weight``); logs ``mse_points/visual``."""

    @dataclass
    class _AcceptedKeys:
        tokens: NestedKey = keys.TOKENS
        token_mask: NestedKey = keys.TOKEN_MASK
        points: NestedKey = keys.POINTS
        point_visible: NestedKey = keys.POINT_VISIBLE
        action_chunk: NestedKey = keys.ACTION_CHUNK
        future_tokens: NestedKey = keys.FUTURE_TOKENS
        future_points: NestedKey = keys.FUTURE_POINTS
        instruction_id: NestedKey = keys.INSTRUCTION_ID
        lang: NestedKey = keys.LANG

    default_keys = _AcceptedKeys
    _out_keys = ("loss_points", "loss_visual", "mse_points", "mse_visual")

    def __init__(self, dynamics: CDiTDynamics):
        super().__init__(dynamics)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        out = self.model.loss(self._remap(tensordict))
        out.pop("loss_dynamics")  # = loss_points + loss_visual; a trainer sums the loss_* entries
        return self._output(out)
