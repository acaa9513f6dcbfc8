"""TorchRL wrapper: the gymnasium env as a ``torchrl.envs.EnvBase`` with the info entries as keys.

Every episode is reset from a seed of its own (``EpisodeSeeds``), written to ``episode_seed`` at every step,
so an episode is a function of its seed whichever worker runs it and whatever ran before it; ``InitTracker``
marks the first step of each episode (``is_init``), which the deployed policy (``eval/policy_module.py``)
reads to restart its history and chunk.
"""

from __future__ import annotations

from collections.abc import Iterable

import gymnasium as gym
import numpy as np
import torch
from torchrl.data import Composite, Unbounded
from torchrl.envs import GymWrapper, InitTracker, TransformedEnv
from torchrl.envs.gym_like import default_info_dict_reader

from dgacrl import keys

#: ``episode_seed`` of an episode run after the scheduled seeds ran out (a collector's spare episode; any
#: negative seed is a spare: collectors give worker w the spare seed -1 - w)
SPARE_SEED = -1


class EpisodeSeeds(gym.Wrapper):
    """Resets episode k from its own seed: ``seeds[k]``, or (``seeds`` None) the k-th draw of
    ``default_rng(seed)``; after a finite ``seeds`` runs out, episodes are spares (``SPARE_SEED``, reset from
    the env's own generator) that collectors run on while other workers finish. ``reset(seed=s)`` still
    resets from ``s``. ``info["episode_seed"]`` holds the episode's seed at every step (``spare``, < 0, on spares)."""

    def __init__(self, env: gym.Env, seeds: Iterable[int] | None = None, seed: int | None = None,
                 spare: int = SPARE_SEED):
        super().__init__(env)
        if spare >= 0:
            raise ValueError(f"the spare episodes' seed must be negative (seeds are >= 0), got spare={spare}.")
        self._seeds = None if seeds is None else iter([int(s) for s in seeds])
        self._rng = np.random.default_rng(seed)
        self.spare = self.episode_seed = int(spare)

    def _next_seed(self) -> int:
        if self._seeds is None:
            return int(self._rng.integers(2**31 - 1))
        return next(self._seeds, self.spare)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self.episode_seed = self._next_seed() if seed is None else int(seed)
        obs, info = self.env.reset(seed=None if self.episode_seed < 0 else self.episode_seed,
                                   options=options)
        return obs, {**info, keys.EPISODE_SEED: np.int64(self.episode_seed)}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, keys.EPISODE_SEED: np.int64(self.episode_seed)}


def make_torchrl_env(task: str = "box", embodiment: str = "franka", seed: int | None = None,
                     device: str | torch.device = "cpu", seeds: Iterable[int] | None = None,
                     spare: int = SPARE_SEED, **kwargs) -> TransformedEnv:
    """``make_env(...)`` as a TorchRL env: ``GymWrapper`` + ``InitTracker``; ``success``, ``subgoal``,
    ``invalid``, ``clipped`` and ``episode_seed`` from ``info`` are written to the step TensorDict (scalars).
    Episodes are reset from ``seeds`` in order (then spares, ``episode_seed = spare``), or from seeds drawn from
    ``default_rng(seed)`` (``EpisodeSeeds``). ``kwargs`` go to ``make_env`` (``obs``, ``task_kwargs``, ...)."""
    from dgacrl.envs.registry import make_env

    base = GymWrapper(EpisodeSeeds(make_env(task=task, embodiment=embodiment, **kwargs), seeds, seed, spare), device=device)
    info_spec = Composite(
        {
            keys.SUCCESS: Unbounded(shape=(), dtype=torch.bool),
            keys.SUBGOAL: Unbounded(shape=(), dtype=torch.int64),
            keys.INVALID: Unbounded(shape=(), dtype=torch.bool),
            keys.CLIPPED: Unbounded(shape=(), dtype=torch.bool),
            keys.EPISODE_SEED: Unbounded(shape=(), dtype=torch.int64),
        }
    )
    base.set_info_dict_reader(default_info_dict_reader([*keys.INFO_KEYS, keys.EPISODE_SEED], spec=info_spec))
    return TransformedEnv(base, InitTracker(init_key=keys.IS_INIT))
