"""Success-rate intervals and paired comparisons for the fixed-variation protocol.

The 16 variations are the benchmark's fixed test set. What a training seed adds is a new trained
policy: its demos, BC initialisation and batch order. A claim about an *encoder* is therefore a
claim about the policies its seeds produce, and the unit of replication is the seed, not the
(seed, variation) cell: the 16 trials of one seed share one policy, and one lucky or unlucky seed
moves all of them together.

* **One seed.** :func:`cluster_bootstrap` gives the Wilson interval over the variations, and
  :func:`paired_difference` the exact McNemar test on the discordant variations. Both are exact
  statements about *these trained policies* on these variations, not about the encoders: a second
  seed may well reverse them.
* **Two or more seeds.** Both are seed-level: the per-seed success rate of each model is one
  observation. The pooled rate's interval is a Student t interval over the per-seed rates, and two
  models are compared with a paired t test on the per-seed differences ``d_s = rate_a[s] -
  rate_b[s]`` (``S - 1`` degrees of freedom). The seed variance is floored by the binomial variance
  one seed's rate would have from its own trials (Agresti-Coull adjusted, ``p~ = (k + 2) / (K + 4)``
  per seed, ``p~ (1 - p~) / K`` averaged over seeds, summed over the two models), so that seeds that
  happen to agree exactly (16, 16, 16) are not taken for certainty. Everything needs only the
  per-seed success counts (:func:`pooled_from_counts`, :func:`difference_from_counts`), so a table
  that lists them can be re-derived.

The estimand of the pooled interval is the expected success on these fixed variations over
training seeds. ``tests/mvp_tr/test_stats_null.py`` checks the rule by simulation (seed quality on
the logit scale, a null where two encoders are equally good): the old rule (McNemar over all pooled
cells plus a two-way cluster bootstrap) said "distinguishable" in 9.6 % of such benchmarks with 3
seeds (nominal 5 %); this one in 1.5 %, and at most 4.1 % with 5 seeds.
:func:`power` says by the same simulation what a seed count buys, and :func:`min_seeds_to_resolve`
and :func:`seed_count_warning` when a seed count can never resolve a difference.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["wilson_interval", "success_summary", "mcnemar_exact", "cluster_bootstrap", "paired_difference",
           "resampled_means", "pooled_from_counts", "difference_from_counts", "seed_interval", "seed_test",
           "t_two_sided_p", "t_quantile", "simulate_benchmarks", "power", "power_table", "min_seeds_to_resolve",
           "seed_count_warning"]

SEED_TEST = "paired t over per-seed differences (df = seeds - 1), binomial variance floor"
SEED_INTERVAL = "t interval over per-seed rates (df = seeds - 1), binomial variance floor"
ONE_SEED_TEST = "exact McNemar over variations (one seed: about these two trained policies, not the encoders)"
ONE_SEED_INTERVAL = "Wilson over variations (one seed: about this trained policy, not the encoder)"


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

    Valid for trials that are independent given the two models: the variations of *one* seed
    (a statement about those two trained policies). Over several seeds the trials of a seed share
    a policy; pooling their cells here treats them as independent, which is wrong
    (:func:`paired_difference` uses the seed-level test there).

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
    from scipy.stats import binom

    return min(1.0, 2 * float(binom.cdf(min(only_a, only_b), n, 0.5)))


def _clopper_pearson(k: int, n: int, level: float) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval of a binomial proportion: the beta quantiles (scipy)."""
    from scipy.stats import beta

    tail = (1 - level) / 2
    lower = 0.0 if k == 0 else float(beta.ppf(tail, k, n - k + 1))
    upper = 1.0 if k == n else float(beta.ppf(1 - tail, k + 1, n - k))
    return lower, upper


# ------------------------------------------------------------------ Student t (scipy)
def _df(df) -> int:
    if int(df) != df or df < 1:
        raise ValueError(f"df must be a positive integer, got {df}")
    return int(df)


def t_two_sided_p(t, df: int) -> np.ndarray:
    """Two-sided p-value ``P(|T| >= |t|)`` of Student's t with an integer ``df`` >= 1 (scipy's;
    vectorised over ``t``; ``inf`` gives 0).

    Example:
        >>> round(float(t_two_sided_p(4.302652729911275, 2)), 6), float(t_two_sided_p(0.0, 5))
        (0.05, 1.0)
    """
    from scipy.stats import t as student_t

    return np.clip(2 * student_t.sf(np.abs(np.asarray(t, dtype=np.float64)), _df(df)), 0.0, 1.0)


def t_quantile(q: float, df: int) -> float:
    """The ``q`` quantile (0.5 < q < 1) of Student's t with integer ``df`` (scipy's).

    Example:
        >>> round(t_quantile(0.975, 2), 4), round(t_quantile(0.975, 30), 4)
        (4.3027, 2.0423)
    """
    from scipy.stats import t as student_t

    if not 0.5 < q < 1:
        raise ValueError(f"q must be in (0.5, 1), got {q}")
    return float(student_t.ppf(q, _df(df)))


# ------------------------------------------------------------------ the seed-level rule (vectorised)
def _counts(counts, variations: int) -> np.ndarray:
    k = np.asarray(counts, dtype=np.float64)
    if k.ndim < 1 or k.shape[-1] < 2:
        raise ValueError(f"the seed-level rule needs at least 2 seeds (the last axis), got shape {k.shape}")
    if variations < 1 or (k < 0).any() or (k > variations).any() or (k != np.round(k)).any():
        raise ValueError(f"per-seed counts must be integers in [0, {variations}]")
    return k


def _floor(k: np.ndarray, variations: int) -> np.ndarray:
    """The binomial variance one seed's rate has from its own trials: Agresti-Coull
    ``p~ (1 - p~) / K`` with ``p~ = (k + 2) / (K + 4)``, averaged over seeds."""
    pt = (k + 2) / (variations + 4)
    return (pt * (1 - pt) / variations).mean(axis=-1)


def _t_interval(mean, var, n_seeds: int, level: float):
    half = t_quantile(1 - (1 - level) / 2, n_seeds - 1) * np.sqrt(var / n_seeds)
    return mean - half, mean + half


def seed_interval(counts, variations: int, level: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rate, lo, hi) over the last axis of per-seed success counts ``[..., S]`` (S >= 2): the t
    interval over per-seed rates with the variance floored (see the module), clipped to [0, 1].

    Example:
        >>> rate, lo, hi = seed_interval([16, 16, 16], 16)
        >>> float(rate), round(float(lo), 3), float(hi)
        (1.0, 0.814, 1.0)
    """
    k = _counts(counts, variations)
    r = k / variations
    var = np.maximum(r.var(axis=-1, ddof=1), _floor(k, variations))
    mean = r.mean(axis=-1)
    lo, hi = _t_interval(mean, var, k.shape[-1], level)
    return mean, np.clip(lo, 0.0, 1.0), np.clip(hi, 0.0, 1.0)


def seed_test(counts_a, counts_b, variations: int, level: float = 0.95):
    """(difference, lo, hi, p) of ``a - b`` over the last axis of paired per-seed success counts
    ``[..., S]`` (S >= 2, seed ``s`` of ``a`` against seed ``s`` of ``b``): the paired t test on
    the per-seed differences of rate, variance floored by both models' binomial variance.

    Example:
        >>> d, lo, hi, p = seed_test([14, 15, 15], [7, 4, 8], 16)
        >>> round(float(d), 3), round(float(lo), 3), round(float(hi), 3), round(float(p), 4)
        (0.521, 0.141, 0.901, 0.0276)
    """
    ka, kb = _counts(counts_a, variations), _counts(counts_b, variations)
    if ka.shape != kb.shape:
        raise ValueError(f"paired counts need the same seeds, got shapes {ka.shape} and {kb.shape}")
    s = ka.shape[-1]
    d = (ka - kb) / variations
    var = np.maximum(d.var(axis=-1, ddof=1), _floor(ka, variations) + _floor(kb, variations))
    mean = d.mean(axis=-1)
    lo, hi = _t_interval(mean, var, s, level)
    p = t_two_sided_p(mean / np.sqrt(var / s), s - 1)
    return mean, np.clip(lo, -1.0, 1.0), np.clip(hi, -1.0, 1.0), p


def _scalar_counts(counts, variations: int) -> list[int]:
    k = [int(x) for x in counts]
    if not k or any(not 0 <= x <= variations or x != y for x, y in zip(k, counts)):
        raise ValueError(f"need at least one seed, each count in [0, {variations}], got {list(counts)}")
    return k


def pooled_from_counts(counts: Sequence[int], variations: int, *, level: float = 0.95) -> dict:
    """:func:`cluster_bootstrap`'s dict from per-seed success counts (``variations`` trials a seed).

    Example:
        >>> r = pooled_from_counts([11, 10, 15], 16)
        >>> round(r["success_rate"], 3), [round(x, 3) for x in r["ci95"]], r["n_seeds"]
        (0.75, [0.339, 1.0], 3)
    """
    k = _scalar_counts(counts, variations)
    out = {"success_rate": sum(k) / (len(k) * variations), "per_seed": [x / variations for x in k],
           "n_seeds": len(k), "n_variations": variations}
    if len(k) == 1:
        return {**out, "ci95": list(wilson_interval(k[0], variations)), "method": ONE_SEED_INTERVAL}
    _, lo, hi = seed_interval(k, variations, level)
    return {**out, "ci95": [float(lo), float(hi)], "method": SEED_INTERVAL}


def difference_from_counts(counts_a: Sequence[int], counts_b: Sequence[int], variations: int, *,
                           level: float = 0.95) -> dict:
    """:func:`paired_difference`'s dict from paired per-seed success counts (two or more seeds;
    one seed needs the per-variation outcomes: :func:`paired_difference`).

    Example:
        >>> d = difference_from_counts([16, 16, 16], [11, 10, 15], 16)
        >>> round(d["difference"], 3), round(d["p"], 3), d["distinguishable"]
        (0.25, 0.12, False)
    """
    ka, kb = _scalar_counts(counts_a, variations), _scalar_counts(counts_b, variations)
    if len(ka) != len(kb):
        raise ValueError(f"paired counts need the same seeds, got {len(ka)} and {len(kb)}")
    if len(ka) < 2:
        raise ValueError("one seed: compare the per-variation outcomes with paired_difference (exact McNemar)")
    d, lo, hi, p = (float(x) for x in seed_test(ka, kb, variations, level))
    return {"difference": d, "ci95": [lo, hi], "p": p, "method": SEED_TEST, "n_seeds": len(ka),
            "distinguishable": bool(p < 1 - level)}


# ------------------------------------------------------------------ the dicts the study reports
def _grid(outcomes) -> np.ndarray:
    """``[seeds][variations]`` booleans as a float array ``[S, K]`` (every seed the same K)."""
    rows = [list(map(bool, r)) for r in outcomes]
    if not rows or not rows[0]:
        raise ValueError("need at least one seed with at least one trial")
    if len({len(r) for r in rows}) != 1:
        raise ValueError(f"every seed must have the same variations, got lengths {sorted({len(r) for r in rows})}")
    return np.asarray(rows, dtype=np.float64)


def resampled_means(grids: Sequence[np.ndarray], draws: int, seed: int) -> np.ndarray:
    """Means of each grid over ``draws`` two-way resamples (rows and columns with replacement),
    the same resampled cells for every grid (paired). Returns ``[len(grids), draws]``. A grid of one
    row is a plain bootstrap over its columns (``mvp_tr.study.offline``'s episodes). Over seeds x variations
    this was the two-way cluster bootstrap of the success rate until 2026-12-23 (no longer the rule:
    ``tests/mvp_tr/test_stats_null.py``).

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


def cluster_bootstrap(outcomes, *, level: float = 0.95) -> dict:
    """Pooled success of one model over seeds x variations, with a seed-level interval.

    (The name is historical: it was a two-way cluster bootstrap until 2026-12-23.) One seed: the
    Wilson interval over the variations, about that trained policy. Two or more: the t interval
    over per-seed rates with the binomial variance floor (the module's docstring), whose estimand
    is the expected success on these variations over training seeds. The old bootstrap was widened
    to contain the Wilson interval of all pooled trials; this interval already contains it in every
    benchmark simulated by ``tests/mvp_tr/test_stats_null.py`` (the floor), so it is not widened.

    Args:
        outcomes: ``[seeds][variations]`` per-trial success (the same variations for every seed).

    Returns:
        ``{"success_rate", "ci95": [lo, hi], "per_seed": [...], "n_seeds", "n_variations", "method"}``.

    Example:
        >>> r = cluster_bootstrap([[True] * 12 + [False] * 4, [True] * 8 + [False] * 8])
        >>> r["success_rate"], r["n_seeds"], r["method"].split(" (")[0]
        (0.625, 2, 't interval over per-seed rates')
    """
    grid = _grid(outcomes)
    return pooled_from_counts([int(x) for x in grid.sum(axis=1)], grid.shape[1], level=level)


def paired_difference(a, b, *, level: float = 0.95) -> dict:
    """Paired comparison of two models over the same seeds (and, for one seed, variations).

    Two or more seeds: :func:`difference_from_counts`, the paired t test on per-seed differences
    of rate (the seed is the unit that was trained). One seed: the exact McNemar test over the
    variations, with the exact interval of the difference given the discordant count (Clopper-Pearson
    for the share of discordant variations won by ``a``; it excludes 0 exactly when p < 1 - level):
    a statement about these two trained policies, not the encoders, and ``method`` says so.

    Returns:
        ``{"difference", "ci95": [lo, hi], "p", "method", "n_seeds", "distinguishable"}``;
        ``distinguishable`` is ``p < 1 - level``.

    Example:
        >>> d = paired_difference([[True] * 16] * 3, [[False] * 16] * 3)
        >>> d["difference"], d["distinguishable"], round(d["p"], 4)
        (1.0, True, 0.0037)
        >>> few = paired_difference([[True] * 4 + [False] * 12], [[False] * 16])
        >>> round(few["p"], 3), few["distinguishable"], few["ci95"][0] <= 0
        (0.125, False, True)
        >>> few["method"]
        'exact McNemar over variations (one seed: about these two trained policies, not the encoders)'
    """
    ga, gb = _grid(a), _grid(b)
    if ga.shape != gb.shape:
        raise ValueError(f"paired outcomes need the same seeds x variations, got {ga.shape} and {gb.shape}")
    s, k = ga.shape
    if s > 1:
        return difference_from_counts([int(x) for x in ga.sum(axis=1)], [int(x) for x in gb.sum(axis=1)], k,
                                      level=level)
    only_a, only_b = int((ga > gb).sum()), int((gb > ga).sum())
    n = only_a + only_b
    p = mcnemar_exact(ga[0].astype(bool).tolist(), gb[0].astype(bool).tolist())
    lo, hi = _clopper_pearson(only_a, n, level) if n else (0.5, 0.5)
    return {"difference": (only_a - only_b) / k, "ci95": [n / k * (2 * lo - 1), n / k * (2 * hi - 1)], "p": p,
            "method": ONE_SEED_TEST, "n_seeds": 1, "distinguishable": bool(p < 1 - level)}


# ------------------------------------------------------------------ what a seed count buys
_GH_X, _GH_W = np.polynomial.hermite_e.hermegauss(48)
_GH_W = _GH_W / _GH_W.sum()


def _sigmoid(x):
    return 1 / (1 + np.exp(-x))


def _calibrate(rates: np.ndarray, sd: float) -> np.ndarray:
    """Logit means ``mu`` with ``E[sigmoid(mu + N(0, sd^2))] = rates`` (vectorised bisection)."""
    lo, hi = np.full(rates.shape, -30.0), np.full(rates.shape, 30.0)
    for _ in range(60):
        mid = (lo + hi) / 2
        low = (_sigmoid(mid[..., None] + sd * _GH_X) * _GH_W).sum(-1) < rates
        lo, hi = np.where(low, mid, lo), np.where(low, hi, mid)
    return (lo + hi) / 2


def simulate_benchmarks(rng: np.random.Generator, sims: int, n_seeds: int, rates, *, seed_sd: float = 1.0,
                        variations: int = 16, variation_sd: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Simulated benchmarks of M models: ``logit p[m, s, v] = mu_m + v_v + u_{m,s}`` with variation
    effects ``v_v ~ N(0, variation_sd^2)`` drawn per benchmark and shared by the models, seed effects
    ``u_{m,s} ~ N(0, seed_sd^2)`` independent per model and seed, and ``mu_m`` set so that model m's
    success, averaged over variation and seed draws, is ``rates[..., m]`` (shape ``[M]`` or
    ``[sims, M]``).

    Returns ``(cells, expected)``: ``cells`` booleans ``[sims, M, S, K]``, and ``expected[sims, M]``
    each model's expected success on that benchmark's drawn variations over seeds (the estimand of
    the pooled interval).
    """
    rates = np.broadcast_to(np.asarray(rates, dtype=np.float64), (sims, np.shape(rates)[-1]))
    if not ((rates > 0) & (rates < 1)).all():
        raise ValueError("rates must lie strictly between 0 and 1")
    mu = _calibrate(rates, math.hypot(seed_sd, variation_sd))  # [sims, M]
    v = rng.normal(0.0, variation_sd, (sims, 1, 1, variations))
    u = rng.normal(0.0, seed_sd, (sims, rates.shape[1], n_seeds, 1))
    cells = rng.random((sims, rates.shape[1], n_seeds, variations)) < _sigmoid(mu[..., None, None] + v + u)
    over_seeds = _sigmoid(mu[..., None, None] + v[:, :, 0, :, None] + seed_sd * _GH_X) @ _GH_W  # [sims, M, K]
    return cells, over_seeds.mean(axis=-1)


def power(n_seeds: int, difference: float, *, seed_sd: float = 1.0, base: float = 0.5, variations: int = 16,
          variation_sd: float = 1.0, sims: int = 4000, level: float = 0.95, seed: int = 0) -> float:
    """The chance that :func:`paired_difference` resolves a true ``difference`` (a - b, in success
    rate) in the right direction with ``n_seeds`` seeds, by simulation (:func:`simulate_benchmarks`;
    the two rates are ``base +- difference / 2``). One seed buys nothing about the encoders (the
    seed-level test cannot run): 0.0.

    Example:
        >>> power(1, 0.5), power(3, 0.5, sims=500) > power(3, 0.2, sims=500)
        (0.0, True)
    """
    if n_seeds < 2:
        return 0.0
    rates = [base + difference / 2, base - difference / 2]
    cells, _ = simulate_benchmarks(np.random.default_rng(seed), sims, n_seeds, rates, seed_sd=seed_sd,
                                   variations=variations, variation_sd=variation_sd)
    k = cells.sum(axis=-1)
    d, _, _, p = seed_test(k[:, 0], k[:, 1], variations, level)
    return float(((p < 1 - level) & (np.sign(d) == np.sign(difference))).mean())


def power_table(seeds: Sequence[int] = (2, 3, 5, 8), differences: Sequence[float] = (0.2, 0.3, 0.5),
                **kwargs) -> list[str]:
    """A markdown table of :func:`power` (rows: seed counts; columns: differences in points);
    ``kwargs`` go to :func:`power` (``seed_sd``, ``base``, ``variations``, ``sims``, ...).

    Example:
        >>> power_table((1, 2), (0.5,), sims=200)
        ['| seeds | 50 points |', '|---|---|', '| 1 | 0 % |', '| 2 | 0 % |']
    """
    lines = ["| seeds | " + " | ".join(f"{100 * d:.0f} points" for d in differences) + " |",
             "|---" * (len(differences) + 1) + "|"]
    for s in seeds:
        lines.append(f"| {s} | " + " | ".join(f"{100 * power(s, d, **kwargs):.0f} %" for d in differences) + " |")
    return lines


def _best_case_p(n_seeds: int, difference: float, base: float, variations: int) -> float:
    """p of the seed-level test when every seed shows exactly ``base +- difference / 2``."""
    ra, rb = base + difference / 2, base - difference / 2
    floor = sum(pt * (1 - pt) / variations for pt in ((variations * r + 2) / (variations + 4) for r in (ra, rb)))
    return float(t_two_sided_p(difference / math.sqrt(floor / n_seeds), n_seeds - 1))


def min_seeds_to_resolve(difference: float = 1.0, *, base: float = 0.5, variations: int = 16, level: float = 0.95,
                         max_seeds: int = 200) -> int | None:
    """The fewest seeds (>= 2) at which a ``difference`` can be resolved at all: in the most
    favourable data, every seed showing exactly the rates ``base +- difference / 2`` (no seed
    spread). ``None``: not within ``max_seeds``. Fewer seeds can never resolve it, whatever the
    encoders; :func:`power` says what more seeds buy in practice.

    Example:
        >>> min_seeds_to_resolve(), min_seeds_to_resolve(0.5), min_seeds_to_resolve(0.2)
        (2, 3, 6)
    """
    if not 0 < abs(difference) <= 1 or not 0 <= base - abs(difference) / 2 <= base + abs(difference) / 2 <= 1:
        raise ValueError(f"need 0 < |difference| <= 1 with base +- difference / 2 in [0, 1], got {difference}, {base}")
    for s in range(2, max_seeds + 1):
        if _best_case_p(s, abs(difference), base, variations) < 1 - level:
            return s
    return None


def seed_count_warning(n_seeds: int, variations: int = 16, *, level: float = 0.95) -> str | None:
    """A line for a study recipe to print when ``n_seeds`` limits what its comparisons can say
    (``None`` when a difference of 30 points or less can be resolved in the most favourable case).

    Example:
        >>> print(seed_count_warning(1))  # doctest: +ELLIPSIS
        one seed: comparisons are exact McNemar over the variations, about these trained policies, ... 2 seeds
        >>> print(seed_count_warning(2))
        2 seeds x 16 variations: no difference under 99 points can be resolved, even if every seed agrees
        >>> seed_count_warning(5) is None
        True
    """
    if n_seeds < 2:
        return ("one seed: comparisons are exact McNemar over the variations, about these trained policies, "
                "not the encoders; the seed-level test needs at least 2 seeds")
    lo, hi = 0.0, 1.0
    if _best_case_p(n_seeds, hi, 0.5, variations) >= 1 - level:
        return f"{n_seeds} seeds x {variations} variations can never resolve a difference, even 0 vs 100 %"
    for _ in range(40):  # the smallest difference resolvable when every seed agrees (base 0.5)
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if _best_case_p(n_seeds, mid, 0.5, variations) >= 1 - level else (lo, mid)
    if hi <= 0.3:
        return None
    return (f"{n_seeds} seeds x {variations} variations: no difference under {math.ceil(100 * hi)} points can be "
            "resolved, even if every seed agrees")
