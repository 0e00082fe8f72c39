"""Success-rate intervals and paired comparisons for the fixed-variation protocol.

With K = 16 trials per model a success rate is coarse; the Wilson score interval behaves well at
0 and K (unlike the normal approximation) and is what the reports show. Because every model runs
at the same variations, two models are compared with the exact McNemar test on the discordant
variations (paired), not with two independent intervals.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

__all__ = ["wilson_interval", "success_summary", "mcnemar_exact"]


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95% by default).

    Example:
        >>> lo, hi = wilson_interval(8, 16)
        >>> round(lo, 3), round(hi, 3)
        (0.28, 0.72)
    """
    if n <= 0:
        raise ValueError(f"need at least one trial, got n={n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, {n}], got {successes}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # exact at the ends (the bound equals the rate there; floating point leaves ±1e-17)
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def success_summary(outcomes: Sequence[bool]) -> dict:
    """``{"success_rate", "ci95": [lo, hi], "successes": [...], "n"}`` for per-trial outcomes."""
    outcomes = [bool(o) for o in outcomes]
    k, n = sum(outcomes), len(outcomes)
    lo, hi = wilson_interval(k, n)
    return {"success_rate": k / n, "ci95": [lo, hi], "successes": outcomes, "n": n}


def mcnemar_exact(a: Sequence[bool], b: Sequence[bool]) -> float:
    """Two-sided exact McNemar p-value for paired outcomes of two models on the same trials.

    Example:
        >>> round(mcnemar_exact([True] * 10 + [False] * 6, [False] * 10 + [False] * 6), 4)
        0.002
    """
    if len(a) != len(b):
        raise ValueError(f"paired outcomes need equal lengths, got {len(a)} and {len(b)}")
    only_a = sum(1 for x, y in zip(a, b) if x and not y)
    only_b = sum(1 for x, y in zip(a, b) if y and not x)
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)
