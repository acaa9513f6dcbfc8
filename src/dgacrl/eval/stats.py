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


def difference_interval(s1: int, n1: int, s2: int, n2: int, z: float = 1.959964) -> tuple[float, float, float]:
    """``(diff, lo, hi)``: the difference of two success rates ``s2/n2 - s1/n1`` and its interval by Newcombe's
    hybrid score method (his method 10: the two Wilson intervals combined), at the confidence level of ``z``. An
    interval that excludes 0 says the two rates differ at that level (two independent samples; on the same
    evaluation seeds it is conservative)."""
    p1, p2 = s1 / n1, s2 / n2
    l1, u1 = wilson_interval(s1, n1, z)
    l2, u2 = wilson_interval(s2, n2, z)
    d = p2 - p1
    return d, d - float(np.hypot(p2 - l2, u1 - p1)), d + float(np.hypot(u2 - p2, p1 - l1))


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
