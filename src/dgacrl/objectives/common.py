"""Shared plumbing of the model-wrapping LossModules: key remapping and the output TensorDict."""

from __future__ import annotations

import dataclasses

from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule


class ModelLoss(LossModule):
    """A LossModule around a model whose ``loss(td, ...)`` reads the default keys of ``dgacrl.keys``.

    Subclasses declare ``_AcceptedKeys`` (defaults = the ``dgacrl.keys`` names the model reads) and
    ``_out_keys``. ``set_keys(name=other_key)`` makes the loss read ``other_key`` instead: the input is
    shallow-copied with the entry placed under the default name, so the model code never changes.
    """

    _out_keys: tuple[str, ...] = ()

    def __init__(self, model):
        super().__init__()
        self.model = model

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list:
        return [getattr(self.tensor_keys, f.name) for f in dataclasses.fields(self.tensor_keys)]

    @property
    def out_keys(self) -> list[str]:
        return list(self._out_keys)

    def _remap(self, td: TensorDictBase) -> TensorDictBase:
        defaults = self._AcceptedKeys()
        moved = [(getattr(defaults, f.name), getattr(self.tensor_keys, f.name))
                 for f in dataclasses.fields(defaults)
                 if getattr(self.tensor_keys, f.name) != getattr(defaults, f.name)]
        if not moved:
            return td
        out = td.copy()
        for default, custom in moved:
            value = td.get(custom, None)
            if value is not None:
                out.set(default, value)
        return out

    @staticmethod
    def _output(losses: dict) -> TensorDict:
        return TensorDict({k: v for k, v in losses.items()}, batch_size=[])
