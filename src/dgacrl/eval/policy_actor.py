"""Closed-loop deployment of a flow policy one step at a time: receding-horizon chunks from a live history.

The step-by-step twin of the deployed TensorDict module (``eval/policy_module.py``, what rollouts run) for
code that snapshots and restores the policy's state between steps (the probe, DGAC's simulator scorers, the
adaptation controller): ``history.frames`` is its state, ``generator`` its noise. ``reset(seed)`` starts an
episode whose noise is the module's for an episode of that seed (a test keeps the two identical).
"""

from __future__ import annotations

import numpy as np
import torch

from dgacrl.data.windows import LiveHistory, WindowConfig


class PolicyActor:
    """``act(obs) -> [20]``: samples a chunk ``a_{t:t+H-1}`` every ``execute`` steps (receding horizon)
    and plays its first ``execute`` actions. ``guidance`` > 1 with ``indicator`` 1 is classifier-free
    guidance towards I = 1 (CFGRL); ``guidance`` = 1 samples the conditional policy. Subclasses that sample several
    chunks per decision (``improve.guided.GuidedActor``) set ``n_candidates`` and override ``choose``."""

    #: chunks sampled per decision (``sample_chunks``); ``choose`` picks the one played
    n_candidates: int = 1

    def __init__(self, policy, window: WindowConfig, instruction_id: int, execute: int | None = None,
                 indicator: int | None = None, guidance: float = 1.0, steps: int | None = None, seed: int = 0):
        self.policy, self.guidance, self.steps = policy, guidance, steps
        self.history = LiveHistory(window, instruction_id, indicator)
        self.execute = execute or max(1, window.chunk // 2)
        if not 1 <= self.execute <= window.chunk:
            raise ValueError(f"execute must be in [1, H={window.chunk}], got {self.execute}.")
        self.generator = torch.Generator().manual_seed(seed)
        self._queue: list[np.ndarray] = []

    def reset(self, seed: int | None = None) -> None:
        """A new episode; with ``seed`` (the env's reset seed) its noise is ``Generator().manual_seed(seed)``'s."""
        self.history.reset()
        self._queue = []
        if seed is not None:
            self.generator.manual_seed(int(seed))

    @torch.no_grad()
    def act(self, obs: dict) -> np.ndarray:
        self.history.push(obs)
        if not self._queue:
            td = self.history.context()
            chunks = self.sample_chunks(td, self.n_candidates)
            self._queue = list(chunks[self.choose(td, chunks), : self.execute].cpu().numpy())
        return self._queue.pop(0)

    def sample_chunks(self, td, n: int) -> torch.Tensor:
        """``[n, H, 20]`` chunks at the live context ``td [1]``: one noise draw ``[n, H, 20]`` from the actor's
        generator, CFG ``guidance`` as configured."""
        ctx = self.policy.encode(td)
        ctx_uncond = self.policy.encode(td, indicator=2) if self.guidance != 1.0 else None
        if n > 1:
            ctx = self.policy.expand_context(ctx, n)
            ctx_uncond = None if ctx_uncond is None else self.policy.expand_context(ctx_uncond, n)
        noise = torch.randn((n, self.history.cfg.chunk, 20), generator=self.generator)
        return self.policy.sample(ctx, noise=noise, steps=self.steps, guidance=self.guidance, ctx_uncond=ctx_uncond)

    def choose(self, td, chunks: torch.Tensor) -> int:
        """The index of the chunk of ``chunks [n, H, 20]`` to play: the plain policy samples one."""
        return 0


class ConstantActor:
    """Plays one fixed action (e.g. the dataset's mean action): the floor baseline."""

    def __init__(self, action: np.ndarray):
        self.action = np.asarray(action, dtype=np.float32)

    def reset(self) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:
        return self.action
