"""benchmarks.cell_cost: each measured stage is scaled by what grows with it (demos, epochs, variations)."""

from __future__ import annotations

import argparse

import pytest

from benchmarks.cell_cost import PAPER, scale


def test_each_stage_scales_by_what_grows_with_it():
    args = argparse.Namespace(demos=4, variations=2, epochs=20, e2e_epochs=1)
    res = {"timings": {"demos_s": 2.0, "evaluate_s": 3.0},
           "encoders": {"mae": {"trainable": False, "features_s": 5.0, "bc_s": 1.0},
                        "scratch": {"trainable": True, "features_s": 0.3, "bc_s": 10.0},
                        "oracle_state": {"trainable": False, "bc_s": 0.5}}}
    rows = {stage: (measured, scaled) for stage, measured, scaled, _ in scale(res, args)}
    passes = {stage: n for stage, _, _, n in scale(res, args, frames=200)}
    assert (passes["mae: features"], passes["mae: BC"], passes["scratch: BC (end to end)"], passes["demos"]) == \
        (200, 200 * 20, 200 * 1, None)
    per_demo = PAPER["demos"] / 4
    assert rows["demos"] == (2.0, pytest.approx(2.0 * per_demo))
    assert rows["mae: features"] == (5.0, pytest.approx(5.0 * per_demo))
    assert rows["mae: BC"] == (1.0, pytest.approx(1.0 * per_demo * 400 / 20))
    assert rows["scratch: BC (end to end)"] == (10.0, pytest.approx(10.0 * per_demo * 400 / 1))
    assert rows["oracle_state: BC"][1] == pytest.approx(0.5 * per_demo * 20)
    assert rows["evaluation"] == (3.0, pytest.approx(3.0 * 16 / 2))
    assert "scratch: features" not in rows  # end to end: no feature cache
