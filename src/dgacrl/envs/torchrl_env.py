"""TorchRL env: the gymnasium ``ManipulationEnv`` as a ``torchrl.envs.EnvBase`` with the info entries as keys.

Every episode is reset from a seed of its own (``EpisodeSeeds``), written to ``episode_seed`` at every step,
so an episode is a function of its seed whichever worker runs it and whatever ran before it; ``InitTracker``
marks the first step of each episode (``is_init``), which the deployed policy (``eval/policy_module.py``)
reads to restart its history and chunk.
"""

from __future__ import annotations

import time
from collections.abc import Iterable

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from dgacrl import keys

#: seconds a spare episode's step sleeps (a worker whose seeds ran out idles instead of competing for the cores)
SPARE_IDLE_S = 0.005
#: ``episode_seed`` of an episode run after the scheduled seeds ran out (a collector's spare episode; any
#: negative seed is a spare: collectors give worker w the spare seed -1 - w)
SPARE_SEED = -1


class EpisodeSeeds:
    """Resets episode k from its own seed: ``seeds[k]``, or (``seeds`` None) the k-th draw of
    ``default_rng(seed)``; after a finite ``seeds`` runs out, episodes are spares (``spare`` < 0, reset from
    the env's last observation: each step ends the spare episode after ``SPARE_IDLE_S``, without physics) that
    collectors run on while other workers finish. ``reset(seed=s)`` still
    resets from ``s``. ``info["episode_seed"]`` holds the episode's seed at every step. Wraps a gymnasium env
    or anything with its ``reset`` / ``step`` / ``unwrapped`` (e.g. ``improve.adaptation.InteractionEpisode``)."""

    def __init__(self, env, seeds: Iterable[int] | None = None, seed: int | None = None, spare: int = SPARE_SEED):
        if spare >= 0:
            raise ValueError(f"the spare episodes' seed must be negative (seeds are >= 0), got spare={spare}.")
        self.env = env
        self._seeds = None if seeds is None else iter([int(s) for s in seeds])
        self._rng = np.random.default_rng(seed)
        self.spare = self.episode_seed = int(spare)
        self._last: tuple[dict, dict] | None = None  # the last (observation, info), what a spare idles on

    @property
    def unwrapped(self):
        return self.env.unwrapped

    @property
    def observation_space(self) -> gym.spaces.Dict:
        return getattr(self.env, "observation_space", None) or self.env.unwrapped.observation_space

    @property
    def action_space(self) -> gym.spaces.Box:
        return getattr(self.env, "action_space", None) or self.env.unwrapped.action_space

    def reseed(self, seed: int | None) -> None:
        """Draw the next episodes' seeds from ``default_rng(seed)`` (a finite ``seeds`` is dropped)."""
        self._seeds, self._rng = None, np.random.default_rng(seed)

    def _next_seed(self) -> int:
        if self._seeds is None:
            return int(self._rng.integers(2**31 - 1))
        return next(self._seeds, self.spare)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self.episode_seed = self._next_seed() if seed is None else int(seed)
        if self.episode_seed < 0 and self._last is not None:  # a spare: idle on the last observation
            return self._last[0], self._spare_info()
        obs, info = self.env.reset(seed=None if self.episode_seed < 0 else self.episode_seed, options=options)
        self._last = (obs, info)
        return obs, {**info, keys.EPISODE_SEED: np.int64(self.episode_seed)}

    def step(self, action):
        if self.episode_seed < 0 and self._last is not None:
            time.sleep(SPARE_IDLE_S)  # leave the cores to the workers that still run seeds
            return self._last[0], 0.0, False, True, self._spare_info()
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._last = (obs, info)
        return obs, reward, terminated, truncated, {**info, keys.EPISODE_SEED: np.int64(self.episode_seed)}

    def _spare_info(self) -> dict:
        return {**self._last[1], keys.SUCCESS: np.bool_(False), keys.SUBGOAL: np.int64(0),
                keys.INVALID: np.bool_(False), keys.CLIPPED: np.bool_(False),
                keys.EPISODE_SEED: np.int64(self.episode_seed)}

    def close(self) -> None:
        self.env.close()


class CameraFrames:
    """``env`` with the head camera's RGB ``[h, w, 3]`` uint8 added to every observation (``rgb``), as the
    recorders of human videos store it (``ManipulationEnv.render_camera``)."""

    def __init__(self, env, size: tuple[int, int]):
        self.env, self.size = env, (int(size[0]), int(size[1]))

    @property
    def unwrapped(self):
        return self.env.unwrapped

    @property
    def observation_space(self) -> gym.spaces.Dict:
        base = getattr(self.env, "observation_space", None) or self.env.unwrapped.observation_space
        return gym.spaces.Dict({**base.spaces, keys.RGB: gym.spaces.Box(0, 255, (*self.size, 3), np.uint8)})

    @property
    def action_space(self) -> gym.spaces.Box:
        return getattr(self.env, "action_space", None) or self.env.unwrapped.action_space

    def _frame(self, obs: dict) -> dict:
        return {**obs, keys.RGB: self.env.unwrapped.render_camera(*self.size)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self._frame(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._frame(obs), reward, terminated, truncated, info

    def close(self) -> None:
        self.env.close()


#: info entries written to every step: (key, dtype)
INFO_SPECS = ((keys.SUCCESS, torch.bool), (keys.SUBGOAL, torch.int64), (keys.INVALID, torch.bool),
              (keys.CLIPPED, torch.bool), (keys.EPISODE_SEED, torch.int64))


def _box_spec(space: gym.spaces.Box):
    dtype = torch.from_numpy(np.zeros(0, dtype=space.dtype)).dtype
    if np.issubdtype(space.dtype, np.floating) and not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        return Unbounded(shape=space.shape, dtype=dtype)
    if space.dtype == np.bool_:
        return Unbounded(shape=space.shape, dtype=torch.bool)
    return Bounded(low=torch.as_tensor(space.low), high=torch.as_tensor(space.high), shape=space.shape, dtype=dtype)


class ManipulationTorchEnv(EnvBase):
    """A ``ManipulationEnv`` (behind ``EpisodeSeeds``) as a TorchRL ``EnvBase``, batch ``[]``: the observation
    keys of its ``observation_space``, ``action [20]``, ``reward [1]``, ``done`` / ``terminated`` / ``truncated``
    ``[1]`` and the ``INFO_SPECS`` entries (scalars). What ``GymWrapper`` does for this env, without its generic
    conversion work (about a third of the cost of an env step here)."""

    def __init__(self, env: EpisodeSeeds, device: str | torch.device = "cpu"):
        super().__init__(device=device, batch_size=torch.Size([]))
        self._env = env
        space = env.observation_space
        self._obs_keys = list(space.spaces)
        self.observation_spec = Composite({**{k: _box_spec(space[k]) for k in self._obs_keys},
                                           **{k: Unbounded(shape=(), dtype=d) for k, d in INFO_SPECS}})
        self.action_spec = _box_spec(env.action_space)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32)
        self.done_spec = Composite({k: Categorical(2, shape=(1,), dtype=torch.bool)
                                    for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED)})

    @property
    def gym_env(self):
        """The wrapped env (``EpisodeSeeds``); ``.unwrapped`` is the ``ManipulationEnv``."""
        return self._env

    def _observation(self, obs: dict, info: dict, terminated: bool, truncated: bool) -> dict:
        out = {k: torch.tensor(obs[k]) for k in self._obs_keys}
        for k, dtype in INFO_SPECS:
            out[k] = torch.tensor(info[k], dtype=dtype)
        out[keys.TERMINATED] = torch.tensor([bool(terminated)])
        out[keys.TRUNCATED] = torch.tensor([bool(truncated)])
        out[keys.DONE] = torch.tensor([bool(terminated or truncated)])
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        obs, info = self._env.reset()
        return TensorDict(self._observation(obs, info, False, False), batch_size=self.batch_size)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, reward, terminated, truncated, info = self._env.step(tensordict.get(keys.ACTION).detach().cpu().numpy())
        out = self._observation(obs, info, terminated, truncated)
        out[keys.REWARD] = torch.tensor([float(reward)], dtype=torch.float32)
        return TensorDict(out, batch_size=self.batch_size)

    def _set_seed(self, seed: int | None) -> None:
        self._env.reseed(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self._env.close()
        super().close(raise_if_closed=raise_if_closed)


def as_torchrl_env(env, seeds: Iterable[int] | None = None, seed: int | None = None, spare: int = SPARE_SEED,
                   device: str | torch.device = "cpu") -> TransformedEnv:
    """A gymnasium ``ManipulationEnv`` (or a wrapper with its ``reset`` / ``step``) as the TorchRL env of
    ``make_torchrl_env``: ``ManipulationTorchEnv(EpisodeSeeds(env, seeds, seed, spare))`` + ``InitTracker``."""
    return TransformedEnv(ManipulationTorchEnv(EpisodeSeeds(env, seeds, seed, spare), device=device),
                          InitTracker(init_key=keys.IS_INIT))


def make_torchrl_env(task: str = "box", embodiment: str = "franka", seed: int | None = None,
                     device: str | torch.device = "cpu", seeds: Iterable[int] | None = None,
                     spare: int = SPARE_SEED, **kwargs) -> TransformedEnv:
    """``make_env(...)`` as a TorchRL env (``as_torchrl_env``): the observation keys, ``action``, ``reward``,
    ``done`` / ``terminated`` / ``truncated``, ``success``, ``subgoal``, ``invalid``, ``clipped``, ``episode_seed``
    and ``is_init`` (``InitTracker``). Episodes are reset from ``seeds`` in order (then spares, ``episode_seed =
    spare``), or from seeds drawn from ``default_rng(seed)`` (``EpisodeSeeds``). ``kwargs`` go to ``make_env``
    (``obs``, ``task_kwargs``, ...)."""
    from dgacrl.envs.registry import make_env

    return as_torchrl_env(make_env(task=task, embodiment=embodiment, **kwargs), seeds, seed, spare, device)
