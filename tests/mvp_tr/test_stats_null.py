"""The multi-seed rule of ``mvp_tr.stats`` by simulation: its level under a null where two encoders
are equally good but every training seed's policy has its own quality, the coverage of the pooled
interval, and that the rule it replaced fails the same check (so this file can fail).

The model (``mvp_tr.stats.simulate_benchmarks``): ``logit p[m, s, v] = mu + v_v + u_{m,s}``, variation
effects ``v_v ~ N(0, 1)`` drawn per simulated benchmark and shared by the two models, seed effects
``u_{m,s} ~ N(0, SD^2)`` independent per model and seed, ``mu`` giving each benchmark a base rate
drawn uniformly in [0.2, 0.9], K = 16 variations. 4000 benchmarks per configuration: a rate of 5 %
is then estimated within about +-0.7 points (two standard errors).
"""

from __future__ import annotations

import numpy as np
import pytest

from mvp_tr.stats import (mcnemar_exact, power, resampled_means, seed_interval, seed_test, simulate_benchmarks,
                          wilson_interval)

K, SIMS = 16, 4000


def _null(sd: float, n_seeds: int, seed: int = 20261223):
    """(cells [SIMS, 2, S, K], expected [SIMS, 2]) of two equally good encoders."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(0.2, 0.9, SIMS)
    return simulate_benchmarks(rng, SIMS, n_seeds, np.stack([base, base], axis=1), seed_sd=sd, variations=K)


@pytest.mark.parametrize("sd", [1.0, 1.5])
@pytest.mark.parametrize("n_seeds", [3, 5])
def test_seed_level_rule_holds_its_level_and_covers_the_expected_rate(sd, n_seeds):
    cells, expected = _null(sd, n_seeds)
    k = cells.sum(axis=-1)  # [SIMS, 2, S]: all the rule reads
    _, _, _, p = seed_test(k[:, 0], k[:, 1], K)
    false_positive = float((p < 0.05).mean())
    rate, lo, hi = seed_interval(k, K)  # both models' pooled intervals: 2 x SIMS of them
    coverage = float(((lo <= expected) & (expected <= hi)).mean())
    print(f"SD {sd}, {n_seeds} seeds: false positives {false_positive:.4f}, coverage {coverage:.4f}")
    assert false_positive <= 0.06
    assert coverage >= 0.93
    # the old interval was widened to contain the Wilson interval of all pooled trials: the floor already does
    pooled = k.sum(axis=-1)
    wilson = np.array([wilson_interval(int(x), n_seeds * K) for x in pooled.ravel()]).reshape(*pooled.shape, 2)
    assert ((wilson[..., 0] < lo) | (wilson[..., 1] > hi)).mean() < 0.001


def _old_rule(cells: np.ndarray, draws: int = 1000, seed: int = 0) -> np.ndarray:
    """The rule before 2026-12-23: exact McNemar over all pooled (seed, variation) cells, p < 0.05,
    and the 95 % percentile interval of a two-way cluster bootstrap (seeds and variations resampled
    independently, the same cells for both models) excluding 0."""
    apart = np.zeros(len(cells), dtype=bool)
    for i, (a, b) in enumerate(zip(cells[:, 0], cells[:, 1])):
        if mcnemar_exact(a.ravel().tolist(), b.ravel().tolist()) < 0.05:  # then the bootstrap decides
            ma, mb = resampled_means([a.astype(float), b.astype(float)], draws, seed)
            lo, hi = np.quantile(ma - mb, [0.025, 0.975])
            apart[i] = lo > 0 or hi < 0
    return apart


def test_the_old_pooled_cell_rule_fails_the_same_null():
    cells, _ = _null(1.5, 3)
    old = float(_old_rule(cells).mean())
    k = cells.sum(axis=-1)
    new = float((seed_test(k[:, 0], k[:, 1], K)[3] < 0.05).mean())
    print(f"SD 1.5, 3 seeds: old rule {old:.4f}, seed-level rule {new:.4f}")
    assert old > 0.06 and new <= 0.06


def test_power_is_there_for_a_large_difference_and_grows_with_seeds():
    three, five = power(3, 0.4, sims=2000), power(5, 0.4, sims=2000)
    assert 0 < three < five
    assert power(1, 0.4) == 0.0  # one seed: the seed-level test cannot run
    rng = np.random.default_rng(7)  # a large true difference, the rule on the simulated counts directly
    k = simulate_benchmarks(rng, 2000, 5, [0.75, 0.35], seed_sd=1.0)[0].sum(axis=-1)
    d, _, _, p = seed_test(k[:, 0], k[:, 1], K)
    assert ((p < 0.05) & (d > 0)).mean() > 0.3 and ((p < 0.05) & (d < 0)).mean() == 0


def test_the_simulated_benchmarks_have_the_rates_asked_for():
    rng = np.random.default_rng(3)
    cells, expected = simulate_benchmarks(rng, 400, 200, [0.8, 0.3], seed_sd=1.5)
    assert expected.mean(axis=0) == pytest.approx([0.8, 0.3], abs=0.03)  # over variation draws
    per_benchmark = cells.mean(axis=(2, 3))  # 200 seeds: close to the expected rate of each benchmark
    assert np.abs(per_benchmark - expected).mean() < 0.03
    with pytest.raises(ValueError, match="strictly between"):
        simulate_benchmarks(rng, 2, 2, [1.0, 0.5])
