"""DGAC scorers that replace the dynamics model by the simulator: **analysis tools of simulation, not the
method** (``dgac.scorer``). On a real robot one cannot go back to a failed state; in MuJoCo we can, so
these scorers measure the loop's ceiling: what DGAC's selection and the extraction can reach when the
score of a candidate is right.

| ``dgac.scorer`` | score of candidate ``a^(n)`` of failed state ``o_t`` |
|---|---|
| ``learned`` (the method) | ``V(f(o_t, a^(n)))``: f predicts, V scores (``DGACTransform``'s own) |
| ``simulator`` | ``V(o_{t+H})``: restore ``o_t``, execute ``a^(n)`` open loop, V of the really reached state |
| ``rollout`` | restore, execute ``a^(n)``, the policy continues to the episode's end: the realized return |

The rollout score is ``γ^{T-t'} r_T`` from the chunk's end ``t'`` (``r_T`` = +1 success, −1 time-out), V's own
training target, so every success outranks every failure.

Same loop, budgets, candidates (same noise), recoverability gate and selection rule; only the score the
selection reads changes. An unstable (invalid) execution scores −1, V's floor.

Restoring a failed state: a stored rollout is deterministic given its env seed and recorded actions.
``Replay`` re-runs each failed episode once from ``reset(seed)`` with its actions, checks every replayed
frame against the stored one (``ReplayDivergence`` if they differ) and snapshots the env
(``ManipulationEnv.snapshot``) at the states DGAC scores. The policy continuation of the ``rollout``
scorer draws its noise from one seed per state (``state_seed``), the same for every candidate of it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

from dgacrl import keys
from dgacrl.data.episode import episode_from_steps
from dgacrl.data.windows import WINDOW_FIELDS, EpisodeWindows, LiveHistory

#: valid ``dgac.scorer`` values; ``learned`` is the method, the others are simulation-only analyses
SCORERS = ("learned", "simulator", "rollout")
#: the score of an execution that made the simulator unstable (V's floor)
INVALID_SCORE = -1.0


def check_scorer(name: str) -> str:
    """``name`` if it is a scorer, else ``ValueError`` listing the valid ones."""
    if name not in SCORERS:
        raise ValueError(f"Unknown dgac.scorer={name!r}; choose one of {list(SCORERS)} ('learned' is the method: "
                         "V(f(o, a)); 'simulator' and 'rollout' execute the candidates in simulation).")
    return name


def check_can_snapshot(env, scorer: str = "simulator", who: str | None = None, instead: str | None = None) -> None:
    """``ValueError`` unless ``env`` (a gymnasium env) can ``snapshot()`` / ``restore()`` its state. The message
    names ``who`` restores states (default ``dgac.scorer=<scorer>``) and what to use ``instead``."""
    base = getattr(env, "unwrapped", env)
    if not (callable(getattr(base, "snapshot", None)) and callable(getattr(base, "restore", None))):
        raise ValueError(f"{who or f'dgac.scorer={scorer}'} restores failed states in the simulator, but the env "
                         f"{type(base).__name__} has no snapshot()/restore() (only simulated envs, "
                         f"ManipulationEnv, do); {instead or 'use dgac.scorer=learned'}.")


class ReplayDivergence(RuntimeError):
    """A replayed episode left its recorded trajectory (seed + recorded actions did not reproduce it)."""


def state_seed(seed: int, episode: int, step: int) -> int:
    """The continuation noise seed of state (store ``episode``, ``step``): the same for all its candidates."""
    return int(np.random.SeedSequence([int(seed), int(episode), int(step)]).generate_state(1)[0])


@dataclass
class Snapshot:
    """A failed state ready to restore: the env state, the live history before ``t`` (``LiveHistory.frames``
    of the deployed policy before it pushed ``o_t``: H' frames, or none at ``t = 0``) and ``o_t``."""

    state: dict
    frames: list[dict]
    obs: dict
    done: bool = False  # the episode ended at ``t`` (its last frame): nothing can be executed from it


def play_chunk(env, window, instruction_id: int, snap: Snapshot, chunk: np.ndarray):
    """Restore ``snap`` in ``env`` and play ``chunk [H, 20]`` open loop (stops where the episode ends). Returns
    ``(history, obs, info, done)``: the live history (``window``, I = 1) including the reached ``obs``, its info, done."""
    env.unwrapped.restore(snap.state)
    history = LiveHistory(window, instruction_id, indicator=1)
    history.frames = list(snap.frames)
    obs, info, done = snap.obs, {keys.INVALID: False, keys.SUCCESS: False}, False
    for a in chunk:
        history.push(obs)
        obs, _, terminated, truncated, info = env.step(a)
        done = terminated or truncated or bool(info[keys.INVALID])
        if done:
            break
    history.push(obs)
    return history, obs, info, done


@torch.no_grad()
def reached_values(env, value: nn.Module, window, instruction_id: int, snap: Snapshot, chunks: np.ndarray) -> Tensor:
    """``[N]``: V of the state each of ``chunks [N, H, 20]`` really reaches from ``snap`` (``play_chunk``), in one
    batch; a chunk that made the simulator unstable scores ``INVALID_SCORE``. The env is left where the last
    chunk took it."""
    scores, reached = [], []
    for chunk in chunks:
        history, _, info, _ = play_chunk(env, window, instruction_id, snap, chunk)
        if info[keys.INVALID]:
            scores.append(INVALID_SCORE)
            continue
        reached.append((len(scores), history.context()))
        scores.append(float("nan"))
    if reached:
        v = value(torch.cat([ctx for _, ctx in reached])).float()
        for (i, _), vi in zip(reached, v.tolist(), strict=True):
            scores[i] = vi
    return torch.tensor(scores, dtype=torch.float32)


class Replay:
    """Replays the episodes of ``dataset`` (windows of the experience store) from their seed with their
    recorded actions, one cursor at a time: ``at(episode, step)`` steps forward from the cursor (or resets
    the episode when asked for another one or an earlier step), so states requested in order replay each
    episode once. Every replayed frame is compared bit for bit with the stored one."""

    def __init__(self, env, dataset: EpisodeWindows):
        self.env, self.base, self.dataset = env, env.unwrapped, dataset
        self.window = dataset.cfg
        self._extrinsics = np.eye(4, dtype=np.float32)
        self._ep: int | None = None
        self.episodes = self.steps = 0

    def _check(self, obs: dict, ep: int, t: int) -> None:
        mine = episode_from_steps([obs], [np.zeros(20, np.float32)], [0.0], self._extrinsics)
        g = int(self.dataset.ep_start[ep]) + t
        stored = {k: self.dataset.field(k, [g])[0] for k in WINDOW_FIELDS}
        for k in stored.keys():
            if k in (keys.ACTION, keys.REWARD) or k not in mine.keys():
                continue
            if not torch.equal(mine[k][0], stored[k]):
                diff = (mine[k][0].double() - stored[k].double()).abs().max().item()
                meta = self.dataset.metas[ep]
                raise ReplayDivergence(
                    f"replaying episode {meta.get(keys.EPISODE, ep)} (seed {meta.get('seed')}, source "
                    f"{meta.get('source')}) from its seed and recorded actions diverged at step {t}: {k!r} "
                    f"differs from the stored frame (max |diff| {diff:.3g}). The simulator scorers need "
                    "deterministic episodes; record them with this env and code version, or use dgac.scorer=learned.")

    def at(self, ep: int, t: int) -> Snapshot:
        if not 0 <= t < int(self.dataset.ep_len[ep]):
            raise IndexError(f"step {t} is outside episode {ep} ({int(self.dataset.ep_len[ep])} frames)")
        if self._ep != ep or self._t > t:
            seed = self.dataset.metas[ep].get("seed")
            if seed is None:
                raise ReplayDivergence(f"episode {ep} has no 'seed' in its metadata: it cannot be replayed.")
            self._obs, _ = self.env.reset(seed=int(seed))
            self._history, self._ep, self._t, self._done = LiveHistory(self.window, 0), ep, 0, False
            self._check(self._obs, ep, 0)
            self.episodes += 1
        else:
            self.base.restore(self._state)  # the scorer executed candidates from the previous snapshot
        actions = self.dataset.field(keys.ACTION, self.dataset.episode_indices(ep))
        while self._t < t:
            self._history.push(self._obs)  # as the deployed policy's history: push o_t, then act
            self._obs, _, terminated, truncated, info = self.env.step(actions[self._t].numpy())
            self._t += 1
            self.steps += 1
            self._done = terminated or truncated
            if info[keys.INVALID]:
                raise ReplayDivergence(f"replaying episode {ep} went unstable at step {self._t}.")
            self._check(self._obs, ep, self._t)
        self._state = self.base.snapshot()
        return Snapshot(self._state, list(self._history.frames), self._obs, self._done)


@dataclass
class ScorerStats:
    """What a simulator scorer did (``as_dict()`` goes into the iteration's ``dgac`` stats)."""

    scorer: str
    states: int = 0  # states scored
    candidates: int = 0  # candidates executed
    seconds: float = 0.0
    skipped_states: int = 0  # states asked for but outside the subsample (not scored)
    terminal_states: int = 0  # states at an episode's last frame (not scored)
    replayed_episodes: int = 0
    replay_steps: int = 0
    successes: list[float] = field(default_factory=list)  # rollout: per state, fraction of candidates succeeding

    def as_dict(self) -> dict:
        out = {"scorer": self.scorer, "scored_states": self.states, "scored_candidates": self.candidates,
               "scorer_seconds": self.seconds, "skipped_states": self.skipped_states,
               "terminal_states": self.terminal_states,
               "replayed_episodes": self.replayed_episodes, "replay_steps": self.replay_steps}
        if self.scorer == "rollout":
            s = self.successes
            out["candidate_success"] = float(np.mean(s)) if s else float("nan")
            out["states_with_a_success"] = int(sum(x > 0 for x in s))
        return out


class SimulatorScorer:
    """``scorer(td [R], chunks [R, N, H, 20]) -> [R, N]`` for ``DGACTransform(scorer=...)``.

    ``td`` are windows of ``dataset`` (their ``episode`` is the dataset's episode index, ``step_count`` the
    frame); each is restored by ``Replay`` and every candidate is executed from it (``mode`` "simulator" or
    "rollout", module docstring). ``value`` is V (scored on the reached state's live history, as the policy
    sees it); ``actor`` (a ``PolicyActor``, rollout only) continues the episode, its noise reseeded per state
    with ``state_seed(seed, episode, step)``. ``states``: if given, only these ``(episode, step)`` pairs are
    scored, the others get NaN (not repaired; the ``rollout_states`` subsample). ``gamma`` discounts the
    rollout return (the value model's γ).
    """

    def __init__(self, mode: str, env, dataset: EpisodeWindows, value: nn.Module, instruction_id: int,
                 actor=None, seed: int = 0, gamma: float | None = None, states: set[tuple[int, int]] | None = None):
        check_scorer(mode)
        if mode == "learned":
            raise ValueError("the learned scorer is DGACTransform's own (scorer=None)")
        check_can_snapshot(env, mode)
        if mode == "rollout" and actor is None:
            raise ValueError("dgac.scorer=rollout needs the policy's actor to continue the episodes")
        self.mode, self.env, self.value, self.actor, self.seed = mode, env, value, actor, seed
        self.replay = Replay(env, dataset)
        self.dataset, self.instruction_id = dataset, instruction_id
        self.gamma = dataset.cfg.gamma if gamma is None else gamma
        self.states = states
        self.asked: list[tuple[int, int]] = []  # every (episode, step) asked for, in order
        self._stats = ScorerStats(mode)

    def reset_stats(self) -> None:
        """Forget the states asked for and the counts (the replay's counts stay)."""
        self.asked = []
        self._stats = ScorerStats(self.mode)

    def stats(self) -> dict:
        self._stats.replayed_episodes, self._stats.replay_steps = self.replay.episodes, self.replay.steps
        return self._stats.as_dict()

    @torch.no_grad()
    def __call__(self, td: TensorDictBase, chunks: Tensor) -> Tensor:
        t0 = time.perf_counter()
        R, N = chunks.shape[:2]
        scores = torch.full((R, N), float("nan"))
        models = [m for m in (self.value, getattr(self.actor, "policy", None)) if m is not None]
        flags = [m.training for m in models]
        for m in models:
            m.eval()
        try:
            self._score_rows(td, chunks, scores)
        finally:
            for m, f in zip(models, flags, strict=True):
                m.train(f)
        self._stats.seconds += time.perf_counter() - t0
        return scores

    def _score_rows(self, td: TensorDictBase, chunks: Tensor, scores: Tensor) -> None:
        R, N = chunks.shape[:2]
        for r in range(R):
            ep, t = int(td[keys.EPISODE][r]), int(td[keys.STEP][r])
            if t >= int(self.dataset.ep_len[ep]) - 1:  # the episode's last frame: nothing to execute from it
                self._stats.terminal_states += 1
                continue
            self.asked.append((ep, t))
            if self.states is not None and (ep, t) not in self.states:
                self._stats.skipped_states += 1
                continue
            snap = self.replay.at(ep, t)
            if snap.done:  # the replayed episode ended here: no candidate can be executed (not repaired)
                self._stats.terminal_states += 1
                continue
            scores[r] = self.score_state(snap, chunks[r].numpy(), state_seed(self.seed, self._store_id(ep), t))
            self._stats.states += 1
            self._stats.candidates += N

    def _store_id(self, ep: int) -> int:
        return int(self.dataset.metas[ep].get(keys.EPISODE, ep))

    def score_state(self, snap: Snapshot, chunks: np.ndarray, seed: int) -> Tensor:
        """Scores ``[N]`` of the candidates ``chunks [N, H, 20]`` executed from ``snap``."""
        if self.mode == "simulator":  # V of every really reached state, in one batch
            return reached_values(self.env, self.value, self.dataset.cfg, self.instruction_id, snap, chunks)
        scores = []
        for chunk in chunks:
            history, obs, info, done = self.execute(snap, chunk)
            scores.append(INVALID_SCORE if info[keys.INVALID] else self.continue_policy(history, obs, info, done, seed))
        self._stats.successes.append(float(np.mean([s > 0 for s in scores])))
        return torch.tensor(scores, dtype=torch.float32)

    def execute(self, snap: Snapshot, chunk: np.ndarray):
        """``play_chunk`` in this scorer's env: ``(history, obs, info, done)``."""
        return play_chunk(self.env, self.dataset.cfg, self.instruction_id, snap, chunk)

    def continue_policy(self, history: LiveHistory, obs: dict, info: dict, done: bool, seed: int) -> float:
        """The policy from the chunk's end to the episode's end (noise from ``seed``): ``γ^k r_T``, k steps."""
        actor = self.actor
        actor.reset()
        actor.history.frames = list(history.frames[:-1])  # act(obs) pushes the reached observation
        actor.generator.manual_seed(seed)
        k = 0
        while not done:
            obs, _, terminated, truncated, info = self.env.step(actor.act(obs))
            k += 1
            done = terminated or truncated or bool(info[keys.INVALID])
        if info[keys.INVALID]:
            return INVALID_SCORE
        if k == 0:  # the chunk itself ended the episode
            return 1.0 if info[keys.SUCCESS] else -1.0
        return float(self.gamma**k * (1.0 if info[keys.SUCCESS] else -1.0))

