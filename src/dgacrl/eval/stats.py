"""Success-rate statistics."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval ``(lo, hi)`` of a binomial proportion at the confidence level of ``z`` (1.96:
    95%), by SciPy (``binomtest(...).proportion_ci(method="wilson")``)."""
    from scipy.stats import binomtest, norm

    if n <= 0:
        raise ValueError(f"Need at least one episode for an interval, got {n=}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n], got {successes=} and {n=}")
    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=1 - 2 * norm.sf(z), method="wilson")
    return max(0.0, float(ci.low)), min(1.0, float(ci.high))


@dataclass
class RolloutStats:
    """Outcome of ``episodes`` rollouts: successes, invalid (unstable) episodes, mean length."""

    episodes: int = 0
    successes: int = 0
    invalid: int = 0
    steps: list[int] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return self.successes / max(self.episodes, 1)

    @property
    def ci95(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.episodes)

    def as_dict(self) -> dict:
        lo, hi = self.ci95
        return {"success_rate": self.success_rate, "successes": self.successes, "episodes": self.episodes,
                "invalid": self.invalid, "ci95": [lo, hi], "mean_steps": float(np.mean(self.steps or [0]))}
