"""Success-rate statistics."""

from __future__ import annotations

import math


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval ``(lo, hi)`` of a binomial proportion (``z`` = 1.96 by default)."""
    if n <= 0:
        raise ValueError(f"Need at least one episode for an interval, got {n=}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n], got {successes=} and {n=}")
    p = successes / n
    denom = 1 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, center - half), min(1.0, center + half)
