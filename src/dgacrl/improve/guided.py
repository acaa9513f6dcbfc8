"""Value-guided chunk selection while acting: DGAC's selection (Alg. 1 lines 3-6) applied online.

Offline DGAC repairs the failed states of finished rollouts: the policy learns one corrected chunk per state.
Here the same selection runs *during* the rollouts: at every chunk decision the actor samples ``N`` chunks
from the policy, scores each and executes the best, so the episode continues from the state the selected
chunk reached and every later decision is taken the same way. Its successful episodes are whole trajectories
in the layouts where the plain policy fails, the supervision a data-limited policy lacks.

| ``scorer`` | score of candidate ``a^(n)`` at ``o_t`` | runs on |
|---|---|---|
| ``learned`` | ``V(f(o_t, a^(n)))`` (``dgac.candidates.score_candidates``) | a real robot: models only |
| ``simulator`` | ``V(o_{t+H})``: snapshot, execute ``a^(n)`` open loop, restore | simulation only (analysis) |

``GuidedActor.act(obs) -> [20]`` is a ``PolicyActor`` (same history, ``execute``, guidance); with
``n_candidates = 1`` it is the plain policy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch
from torch import Tensor, nn

from dgacrl.data.windows import LiveHistory, WindowConfig
from dgacrl.dgac.candidates import score_candidates
from dgacrl.eval.policy_actor import PolicyActor
from dgacrl.improve.sim_scorer import Snapshot, check_can_snapshot, reached_values

#: valid ``scorer`` names of ``make_chunk_scorer``
CHUNK_SCORERS = ("learned", "simulator")


class ChunkScorer(Protocol):
    """``scorer(td [1], chunks [N, H, 20], history) -> [N]``: the score of each candidate at the live state
    ``td`` (``history``: the actor's ``LiveHistory``, ``o_t`` pushed)."""

    def __call__(self, td, chunks: Tensor, history: LiveHistory) -> Tensor: ...


class LearnedChunkScorer:
    """``V(f(o_t, a^(n)))`` with one dynamics noise draw per state shared by its candidates (as in DGAC)."""

    def __init__(self, dynamics: nn.Module, value: nn.Module, seed: int = 0, steps: int | None = None,
                 wrist_pose: str = "effector"):
        self.dynamics, self.value, self.steps, self.wrist_pose = dynamics, value, steps, wrist_pose
        self.generator = torch.Generator().manual_seed(seed)

    @torch.no_grad()
    def __call__(self, td, chunks: Tensor, history: LiveHistory) -> Tensor:
        f, N = self.dynamics, chunks.shape[0]
        eps_z = torch.randn(f.Lz, f.D, generator=self.generator).expand(1, N, f.Lz, f.D)
        eps_p = torch.randn(f.Lp, f.Hp, 3, generator=self.generator).expand(1, N, f.Lp, f.Hp, 3)
        return score_candidates(f, self.value, td, chunks[None], eps_z, eps_p, self.steps, self.wrist_pose)[0]


class SimulatorChunkScorer:
    """``V(o_{t+H})`` of the state each candidate really reaches: ``env`` (a ``ManipulationEnv``, the one the
    actor acts in) is snapshotted, every candidate executed open loop from it, and restored before the actor's
    own step. An analysis of simulation: a real robot cannot go back."""

    def __init__(self, env, value: nn.Module):
        check_can_snapshot(env, "simulator")
        self.env, self.base, self.value = env, env.unwrapped, value

    def __call__(self, td, chunks: Tensor, history: LiveHistory) -> Tensor:
        # o_t as DGAC's simulator scorer restores a state: the history before o_t, and o_t
        state = self.base.snapshot()
        snap = Snapshot(state, list(history.frames[:-1]), history.frames[-1])
        try:
            return reached_values(self.env, self.value, history.cfg, history.instruction_id, snap, chunks.numpy())
        finally:
            self.base.restore(state)


def make_chunk_scorer(name: str, value: nn.Module, dynamics: nn.Module | None = None, env=None, seed: int = 0,
                      steps: int | None = None, wrist_pose: str = "effector") -> ChunkScorer:
    """The scorer ``name`` (``CHUNK_SCORERS``); ``learned`` needs ``dynamics``, ``simulator`` the ``env``."""
    if name == "learned":
        if dynamics is None:
            raise ValueError("the learned chunk scorer needs the dynamics model f")
        return LearnedChunkScorer(dynamics, value, seed, steps, wrist_pose)
    if name == "simulator":
        if env is None:
            raise ValueError("the simulator chunk scorer needs the env the actor acts in")
        return SimulatorChunkScorer(env, value)
    raise ValueError(f"Unknown guided scorer {name!r}; choose one of {list(CHUNK_SCORERS)} ('learned': V(f(o, a)), "
                     "the method; 'simulator': V of the really reached state, simulation only).")


@dataclass
class GuidedStats:
    """Per episode: chunk decisions taken and the score spread among candidates (best minus mean)."""

    decisions: int = 0
    margins: list[float] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"decisions": self.decisions,
                "mean_margin": float(np.mean(self.margins)) if self.margins else float("nan")}


class GuidedActor(PolicyActor):
    """``act(obs) -> [20]``: every ``execute`` steps samples ``n_candidates`` chunks ``[N, H, 20]`` from the
    policy (``PolicyActor.sample_chunks``), scores them with ``scorer`` and plays the first ``execute`` actions of
    the best (``choose``)."""

    def __init__(self, policy, window: WindowConfig, instruction_id: int, scorer: ChunkScorer, n_candidates: int = 16,
                 execute: int | None = None, indicator: int | None = 1, guidance: float = 1.0,
                 steps: int | None = None, seed: int = 0):
        super().__init__(policy, window, instruction_id, execute, indicator, guidance, steps, seed)
        if n_candidates < 1:
            raise ValueError(f"n_candidates must be >= 1, got {n_candidates}.")
        self.scorer, self.n_candidates = scorer, n_candidates
        self.stats = GuidedStats()

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.stats = GuidedStats()

    def choose(self, td, chunks: Tensor) -> int:
        self.stats.decisions += 1
        if len(chunks) == 1:
            return 0
        scores = self.scorer(td, chunks.float(), self.history)
        best = int(torch.nan_to_num(scores, nan=-float("inf")).argmax())
        self.stats.margins.append(float(scores[best] - scores.nanmean()))
        return best
