"""TorchRL wrapper: the gymnasium env as a ``torchrl.envs.EnvBase`` with the info entries as keys."""

from __future__ import annotations

import torch
from torchrl.data import Composite, Unbounded
from torchrl.envs import GymWrapper
from torchrl.envs.gym_like import default_info_dict_reader

from dgacrl import keys


def make_torchrl_env(task: str = "box", embodiment: str = "franka", seed: int | None = None,
                     device: str | torch.device = "cpu", **kwargs) -> GymWrapper:
    """``make_env(...)`` wrapped by TorchRL's ``GymWrapper``; ``success``, ``subgoal``, ``invalid``
    and ``clipped`` from ``info`` are written to the step TensorDict (scalars)."""
    from dgacrl.envs.registry import make_env

    env = GymWrapper(make_env(task=task, embodiment=embodiment, **kwargs), device=device)
    info_spec = Composite(
        {
            keys.SUCCESS: Unbounded(shape=(), dtype=torch.bool),
            keys.SUBGOAL: Unbounded(shape=(), dtype=torch.int64),
            keys.INVALID: Unbounded(shape=(), dtype=torch.bool),
            keys.CLIPPED: Unbounded(shape=(), dtype=torch.bool),
        }
    )
    env.set_info_dict_reader(default_info_dict_reader(list(keys.INFO_KEYS), spec=info_spec))
    if seed is not None:
        env.set_seed(seed)
    return env
