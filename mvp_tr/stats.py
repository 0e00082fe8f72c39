"""Success-rate intervals and paired comparisons for the fixed-variation protocol.

With K = 16 trials per model a success rate is coarse; the Wilson score interval behaves well at
0 and K (unlike the normal approximation) and is what a one-seed report shows. Because every model
runs at the same variations, two models are compared with the exact McNemar test on the discordant
variations (paired), not with two independent intervals.

Over several seeds the trials are not independent: the trials of one seed share a policy, those
of one variation share a start state. :func:`cluster_bootstrap` gives the pooled rate's interval
by resampling seeds and variations (a two-way cluster bootstrap), and :func:`paired_difference`
the paired difference of two models over the same (seed, variation) cells, resampled the same way.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["wilson_interval", "success_summary", "mcnemar_exact", "cluster_bootstrap", "paired_difference",
           "resampled_means"]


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


def _grid(outcomes) -> np.ndarray:
    """``[seeds][variations]`` booleans as a float array ``[S, K]`` (every seed the same K)."""
    rows = [list(map(bool, r)) for r in outcomes]
    if not rows or not rows[0]:
        raise ValueError("need at least one seed with at least one trial")
    if len({len(r) for r in rows}) != 1:
        raise ValueError(f"every seed must have the same variations, got lengths {sorted({len(r) for r in rows})}")
    return np.asarray(rows, dtype=np.float64)


def resampled_means(grids: Sequence[np.ndarray], draws: int, seed: int) -> np.ndarray:
    """Means of each grid over ``draws`` two-way resamples (seeds and variations with replacement),
    the same resampled cells for every grid (paired). Returns ``[len(grids), draws]``.

    Example:
        >>> m = resampled_means([np.ones((2, 3)), np.zeros((2, 3))], draws=4, seed=0)
        >>> m.shape, float(m[0].min()), float(m[1].max())
        ((2, 4), 1.0, 0.0)
    """
    s, k = grids[0].shape
    rng = np.random.default_rng(seed)
    out = np.empty((len(grids), draws))
    for start in range(0, draws, 1000):  # blocks bound the memory: [block, S, K] per grid
        n = min(1000, draws - start)
        rows = rng.integers(0, s, size=(n, s)) if s > 1 else np.zeros((n, 1), dtype=np.int64)
        cols = rng.integers(0, k, size=(n, k))
        for g, grid in enumerate(grids):
            out[g, start:start + n] = grid[rows[:, :, None], cols[:, None, :]].mean(axis=(1, 2))
    return out


def cluster_bootstrap(outcomes, *, draws: int = 10000, seed: int = 0, level: float = 0.95) -> dict:
    """Pooled success over seeds x variations with an interval that respects the clustering.

    With one seed this is the Wilson interval over the variations (the trials are independent
    given the policy); with two or more, the percentile interval of a two-way cluster bootstrap
    that resamples seeds and variations independently with replacement, widened where needed to
    contain the Wilson interval of all pooled trials: clustering can only add uncertainty, and a
    percentile bootstrap collapses to a point when every trial agrees (27 of 27 is not certainty).

    Args:
        outcomes: ``[seeds][variations]`` per-trial success (the same variations for every seed).

    Returns:
        ``{"success_rate", "ci95": [lo, hi], "per_seed": [...], "n_seeds", "n_variations", "method"}``.

    Example:
        >>> r = cluster_bootstrap([[True] * 12 + [False] * 4, [True] * 8 + [False] * 8])
        >>> r["success_rate"], r["n_seeds"], r["method"]
        (0.625, 2, 'two-way cluster bootstrap over seeds and variations')
    """
    grid = _grid(outcomes)
    s, k = grid.shape
    out = {"success_rate": float(grid.mean()), "per_seed": [float(r) for r in grid.mean(axis=1)],
           "n_seeds": s, "n_variations": k}
    if s == 1:
        return {**out, "ci95": list(wilson_interval(int(grid.sum()), k)), "method": "Wilson over variations"}
    means = resampled_means([grid], draws, seed)[0]
    tail = (1 - level) / 2
    lo, hi = np.quantile(means, [tail, 1 - tail])
    w_lo, w_hi = wilson_interval(int(grid.sum()), grid.size)
    return {**out, "ci95": [min(float(lo), w_lo), max(float(hi), w_hi)],
            "method": "two-way cluster bootstrap over seeds and variations"}


def paired_difference(a, b, *, draws: int = 10000, seed: int = 0, level: float = 0.95) -> dict:
    """Paired comparison of two models over the same (seed, variation) cells.

    The difference of pooled rates ``a - b`` with the percentile interval of the same two-way
    cluster bootstrap (both models resampled on the same cells), and the exact McNemar p-value over
    all cells (which treats cells as independent). ``distinguishable`` needs both: the interval
    excludes 0 *and* ``p < 1 - level``. Each alone is too eager somewhere: McNemar ignores that
    one seed's trials share a policy, and the percentile bootstrap is too narrow when few cells
    differ (4 of 16 one way: the interval excludes 0, while the exact p is 0.125).

    Example:
        >>> d = paired_difference([[True] * 16] * 3, [[False] * 16] * 3)
        >>> d["difference"], d["distinguishable"]
        (1.0, True)
        >>> few = paired_difference([[True] * 4 + [False] * 12], [[False] * 16])
        >>> few["ci95"][0] > 0, round(few["mcnemar_p"], 3), few["distinguishable"]
        (True, 0.125, False)
    """
    ga, gb = _grid(a), _grid(b)
    if ga.shape != gb.shape:
        raise ValueError(f"paired outcomes need the same seeds x variations, got {ga.shape} and {gb.shape}")
    diff = float(ga.mean() - gb.mean())
    if ga.shape[0] == 1 and (ga == gb).all():
        lo = hi = 0.0
    else:
        ma, mb = resampled_means([ga, gb], draws, seed)
        tail = (1 - level) / 2
        lo, hi = (float(v) for v in np.quantile(ma - mb, [tail, 1 - tail]))
    p = mcnemar_exact(ga.ravel().astype(bool).tolist(), gb.ravel().astype(bool).tolist())
    return {"difference": diff, "ci95": [lo, hi], "mcnemar_p": p,
            "distinguishable": bool((lo > 0 or hi < 0) and p < 1 - level)}
