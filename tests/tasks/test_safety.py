"""The action safety layer."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import tasks
from mvp_tr.core import keys
from tasks.safety import JOINT_TABLES, SafetyLayer, joint_table

DEG = math.pi / 180


def test_joint_tables_match_the_sdk():
    x4, x1305 = joint_table("X4"), joint_table("X4_1305")
    assert x4.shape == (7, 2)
    assert np.allclose(x4[1], [-118 * DEG, 120 * DEG], atol=1e-5)
    assert np.allclose(x4[3], [-11 * DEG, 225 * DEG], atol=1e-5)
    assert np.allclose(x4[5], [-97 * DEG, 180 * DEG], atol=1e-5)
    assert np.allclose(x1305[1], [-117 * DEG, 116 * DEG], atol=1e-5)
    assert np.allclose(x1305[3], [-6 * DEG, 225 * DEG], atol=1e-5)
    assert np.allclose(x4[[0, 2, 4, 6]], [[-2 * math.pi, 2 * math.pi]] * 4)
    assert set(JOINT_TABLES) == {"X4", "X4_1305"}
    with pytest.raises(ValueError, match="X4_1305"):
        joint_table("X3")


def test_per_step_delta_is_clipped_per_joint_and_counted():
    layer = SafetyLayer(max_delta=0.1, gripper_max_delta=0.25)
    target = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.5])
    action = np.array([0.5, -0.3, 0.05, 0.0, 2.0, -0.1, 0.0, 0.9])
    new, report = layer.apply(action, target)
    assert np.allclose(new - target, [0.1, -0.1, 0.05, 0.0, 0.1, -0.1, 0.0, 0.25])
    assert report.delta_clipped and not report.rejected
    assert layer.counts["delta_clipped"] == 1
    # an in-cap action (float32 at exactly the cap included) passes without an intervention
    new2, report2 = layer.apply(np.float32([0.1, -0.1, 0, 0, 0, 0, 0, 0.25]), new)
    assert not report2.delta_clipped and layer.counts["delta_clipped"] == 1
    assert np.abs(new2 - new).max() <= 0.25 + 1e-12


@pytest.mark.parametrize("table", ["X4", "X4_1305"])
def test_targets_outside_the_table_are_clipped_to_limit_minus_margin(table):
    margin = 0.05
    layer = SafetyLayer(max_delta=0.5, margin=margin, table=table)
    limits = joint_table(table)
    # policy drives J2 towards 125 deg and J4 towards -20 deg, one capped step at a time
    target = np.array([0.0, 2.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    for _ in range(10):
        target, report = layer.apply(np.array([0, 0.5, 0, -0.5, 0, 0, 0, -0.5]), target)
    assert target[1] == pytest.approx(limits[1, 1] - margin)
    assert target[3] == pytest.approx(limits[3, 0] + margin)
    assert target[7] == 0.0
    assert report.limit_clipped and layer.counts["limit_clipped"] == 10
    assert np.all(target[:7] >= limits[:, 0]) and np.all(target[:7] <= limits[:, 1])


@pytest.mark.parametrize("action, kind", [
    (np.full(8, np.nan), "nonfinite"),
    (np.array([0, 0, np.inf, 0, 0, 0, 0, 0.0]), "nonfinite"),
    (torch.tensor([0.0] * 7 + [-float("inf")]), "nonfinite"),
    (np.zeros(7), "bad_shape"),
    (np.zeros((2, 8)), "bad_shape"),
    (torch.zeros(1, 8), "bad_shape"),
    ("move", "bad_shape"),
    (None, "bad_shape"),
    ([[0.0, 1.0], [2.0]], "bad_shape"),
])
def test_invalid_actions_hold_the_target_and_flag_the_episode(action, kind):
    layer = SafetyLayer()
    target = np.array([0.1, -0.2, 0.3, 1.0, 0.0, 1.1, 0.0, 0.4])
    new, report = layer.apply(action, target)
    assert np.array_equal(new, target) and report.rejected
    assert layer.episode_flagged and layer.counts[kind] == 1
    assert sum(layer.counts.values()) == 1
    layer.reset()
    assert not layer.episode_flagged and layer.counts[kind] == 1  # counters survive the reset


def test_invalid_configuration_is_one_clear_error():
    with pytest.raises(ValueError, match="max_delta"):
        SafetyLayer(max_delta=0.0)
    with pytest.raises(ValueError, match="margin"):
        SafetyLayer(margin=-1)
    with pytest.raises(ValueError, match="joint table"):
        tasks.make_env("reach_block", image_size=16, joint_table="X99")


def test_env_reports_sticky_safety_violation_and_holds():
    env = tasks.make_env("reach_block", image_size=16, seed=0)
    env.set_variation(0)
    td = env.reset()
    target_before = env.core.target.copy()
    td["action"] = torch.full((8,), float("nan"))
    td = env.step(td)["next"]
    assert td[keys.SAFETY_VIOLATION].item()
    assert np.array_equal(env.core.target, target_before)
    td["action"] = torch.zeros(8)
    assert env.step(td)["next", keys.SAFETY_VIOLATION].item()  # flagged for the rest of the episode
    assert not env.reset()[keys.SAFETY_VIOLATION].item()
    assert env.safety.counts["nonfinite"] == 1


def _adversarial_action(rng, kind, step, cap):
    if kind == "random":
        return rng.uniform(-10 * cap, 10 * cap).astype(np.float32)
    if kind == "huge":
        return (rng.choice([-1.0, 1.0], size=8) * 1e6).astype(np.float32)
    if kind == "push":  # saturate every joint towards one limit, switching halfway
        return np.full(8, 1.0 if step < 25 else -1.0, dtype=np.float32)
    if kind == "nan":
        a = rng.uniform(-cap, cap).astype(np.float32)
        a[rng.integers(8)] = rng.choice([np.nan, np.inf, -np.inf])
        return a
    return np.zeros(int(rng.choice([1, 6, 7, 9, 16])) if step % 2 else (1, 8), dtype=np.float32)  # wrong shape


@pytest.mark.parametrize("table", ["X4", "X4_1305"])
def test_fuzz_no_joint_limit_violation_and_no_nan(table):
    """Random and adversarial actions through the env's own safety path, many episodes."""
    core = tasks.make_sim("reach_block", image_size=16, joint_table=table, seed=0)
    limits = joint_table(table)
    rng = np.random.default_rng(0)
    kinds = ("random", "huge", "push", "nan", "shape")
    worst = -np.inf
    for episode in range(20):
        kind = kinds[episode % len(kinds)]
        core.set_variation(episode % 16 if episode % 2 else None)
        core.reset()
        prev = core.target.copy()
        for step in range(50):
            core.step(_adversarial_action(rng, kind, step, core.safety.cap))
            q = core.data.qpos[core.arm_qpos]
            assert np.all(np.isfinite(core.data.qpos)) and np.all(np.isfinite(core.data.qvel))
            worst = max(worst, np.max(limits[:, 0] - q), np.max(q - limits[:, 1]))
            assert np.all(np.abs(core.target - prev) <= core.safety.cap + 1e-9)  # the per-step cap on the command stream
            assert np.all(core.target >= core.safety.lower) and np.all(core.target <= core.safety.upper)
            prev = core.target.copy()
    assert worst < -0.02, f"joint came within {-worst:.4f} rad of (or past) its table limit; margin is 0.05"
    counts = core.safety.counts
    assert counts["nonfinite"] == 4 * 50 and counts["bad_shape"] == 4 * 50
    assert counts["delta_clipped"] > 0 and counts["limit_clipped"] > 0
    core.close()
