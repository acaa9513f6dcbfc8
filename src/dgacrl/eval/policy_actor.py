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
    guidance towards I = 1 (CFGRL); ``guidance`` = 1 samples the conditional policy."""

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
            ctx = self.policy.encode(td)
            ctx_uncond = self.policy.encode(td, indicator=2) if self.guidance != 1.0 else None
            noise = torch.randn((1, self.history.cfg.chunk, 20), generator=self.generator)
            chunk = self.policy.sample(ctx, noise=noise, steps=self.steps, guidance=self.guidance,
                                       ctx_uncond=ctx_uncond)[0]
            self._queue = list(chunk[: self.execute].cpu().numpy())
        return self._queue.pop(0)


class ConstantActor:
    """Plays one fixed action (e.g. the dataset's mean action): the floor baseline."""

    def __init__(self, action: np.ndarray):
        self.action = np.asarray(action, dtype=np.float32)

    def reset(self) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:
        return self.action
