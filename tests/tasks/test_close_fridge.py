"""close_fridge: scene, randomisation, the 16 variations, the success threshold and the expert."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import tasks
from mvp_tr.core import keys
from tasks import close_fridge as cf


def zero_policy(tensordict):  # torchrl reads a policy's argument names: keep "tensordict"
    return tensordict.set("action", torch.zeros(8))


def _core(**kw):
    return tasks.make_sim("close_fridge", cameras=("wrist",), image_size=24, **kw)


def _free_edge(core) -> np.ndarray:
    """World xy [2] of the door's free edge on its outer face, from the simulator's geom pose."""
    m, d = core.model, core.data
    gid = m.geom("fridge_door").id
    rot = d.geom_xmat[gid].reshape(3, 3)
    along = np.sign(m.geom_pos[gid][1]) * rot[:, 1] * m.geom_size[gid][1]  # half the door along it, from the centre
    outer = -rot[:, 0] * m.geom_size[gid][0]  # the outer face is the geom's -x side (the hinge line)
    return (d.geom_xpos[gid] + along + outer)[:2]


def _rollout(core, policy, steps=None) -> tuple[bool, int]:
    for t in range(steps or core.max_steps):
        _, _, terminated, truncated, info = core.step(policy.act())
        if terminated or truncated:
            return bool(info["success"]), t + 1
    return bool(core.is_success()), steps


def test_registered_with_gym_id_and_defaults():
    assert "close_fridge" in tasks.list_tasks()
    assert tasks.gym_id("close_fridge") == "mvp_tr/CloseFridge-v0"
    env = tasks.make_env("close_fridge", image_size=24)
    assert env.max_steps == 60 and env.num_variations == 16
    env.close()


def test_variations_cover_both_hinges_two_angles_and_four_locations():
    params = [cf.variation_params(k) for k in range(16)]
    assert [p["side"] for p in params].count("left") == 8
    assert {round(math.degrees(p["angle"])) for p in params} == {40, 65}
    assert {tuple(np.round(p["xy"], 3)) for p in params} == {(0.40, 0.14), (0.40, 0.20), (0.44, 0.14), (0.44, 0.20)}
    # every location sees both sides at both angles
    combos = {(tuple(np.round(p["xy"], 3)), p["side"], round(math.degrees(p["angle"]))) for p in params}
    assert len(combos) == 16
    core = _core()
    for k in (0, 3, 13):
        core.set_variation(k)
        core.reset()
        p = params[k]
        assert core.side == p["side"] and abs(core.door_angle() - p["angle"]) < 1e-9
        assert np.allclose(core.data.xpos[core.model.body("fridge").id][:2], p["xy"])
        assert np.allclose(core.data.qpos[core.arm_qpos], tasks.robots.HOME)


@pytest.mark.parametrize("side", ["right", "left"])
def test_hinge_side_mirrors_the_door_and_it_opens_towards_the_robot(side):
    core = _core()
    core.reset()
    core.set_fridge([0.42, 0.17], cf.YAW0, side, 0.0)
    closed_edge = _free_edge(core)
    hinge = core.hinge_xy()
    assert abs(np.linalg.norm(closed_edge - hinge) - cf.WIDTH) < 1e-6
    # seen from the front (the robot's side), a right hinge sits on the viewer's right
    front_dir = -np.array([math.cos(cf.YAW0), math.sin(cf.YAW0)])  # outward normal of the front
    right_of_viewer = np.array([-front_dir[1], front_dir[0]])  # viewer faces -front_dir
    assert np.sign((hinge - closed_edge) @ right_of_viewer) == (1 if side == "right" else -1)
    core.set_fridge([0.42, 0.17], cf.YAW0, side, math.radians(60))
    open_edge = _free_edge(core)
    assert abs(np.linalg.norm(open_edge - hinge) - cf.WIDTH) < 1e-6
    assert (open_edge - closed_edge) @ front_dir > 0.08  # swung out of the front, towards the robot side
    door = core.model.body("fridge_door").id  # mass centre = the door panel's centre, on either side
    assert np.allclose(core.data.xipos[door], core.data.geom_xpos[core.model.geom("fridge_door").id], atol=1e-3)
    u, n = core.door_frame(core.door_angle())
    assert np.allclose(hinge + cf.WIDTH * u, open_edge, atol=1e-6)  # the expert's geometry matches the sim
    with pytest.raises(ValueError, match="hinge side"):
        core.set_fridge([0.42, 0.17], 0.0, "top", 0.3)


def test_random_resets_randomise_location_side_angle_and_robot():
    core = _core(seed=7)
    seen = []
    for _ in range(24):
        core.reset()
        xy = core.data.xpos[core.model.body("fridge").id][:2].copy()
        seen.append((xy, core.side, core.door_angle(), core.fridge_yaw, core.data.qpos[core.arm_qpos].copy()))
    xys = np.array([s[0] for s in seen])
    angles = np.degrees([s[2] for s in seen])
    yaws = np.degrees([s[3] for s in seen])
    assert ((xys >= cf.LOC_LOW - 1e-9) & (xys <= cf.LOC_HIGH + 1e-9)).all() and xys.std(axis=0).min() > 0.01
    assert {s[1] for s in seen} == {"left", "right"}
    assert 30 <= angles.min() and angles.max() <= 75 and angles.std() > 5
    assert 35 <= yaws.min() and yaws.max() <= 55 and yaws.std() > 2
    assert np.abs(np.array([s[4] for s in seen]) - tasks.robots.HOME).max() <= 0.1 + 1e-9
    again = _core(seed=7)
    again.reset()
    assert again.door_angle() == seen[0][2] and again.side == seen[0][1]


def test_success_threshold_is_three_degrees():
    core = _core()
    core.set_variation(0)
    core.reset()
    assert not core.is_success()
    for deg, expected in ((2.9, True), (0.0, True), (3.1, False), (10.0, False)):
        core.data.qpos[core._door_qpos] = math.radians(deg)
        assert core.is_success() is expected, deg


def test_door_stays_open_without_the_expert():
    """A do-nothing policy never closes the door: success is earned, not free."""
    env = tasks.make_env("close_fridge", image_size=24, seed=0)
    for k in (0, 1):
        env.set_variation(k)
        td = env.rollout(env.max_steps, policy=zero_policy)
        assert not td["next", keys.SUCCESS].any() and td.shape == (60,)
        assert abs(env.core.door_angle() - cf.variation_params(k)["angle"]) < math.radians(1.0)
    env.close()


def test_expert_16_variations_and_100_random_resets():  # ~6 s at 24 px: fast enough to always run
    """The issue's thresholds: >= 15/16 variations and >= 90 of 100 random resets (seed 1; tests/tasks/test_registry_and_adapters.py
    runs seed 0 through the torchrl env)."""
    core = _core(seed=0)
    policy = tasks.expert("close_fridge")(core)
    per_variation = []
    for k in range(16):
        core.set_variation(k)
        core.reset()
        per_variation.append(_rollout(core, policy)[0])
    assert sum(per_variation) >= 15, per_variation
    core.set_variation(None)
    core.seed(1)
    wins = 0
    for _ in range(100):
        core.reset()
        wins += _rollout(core, policy)[0]
    assert wins >= 90, f"{wins}/100 random resets"
    # the expert acts only through the capped interface: the safety layer never had to intervene
    assert core.safety.counts["delta_clipped"] == 0 and core.safety.counts["bad_shape"] == 0


def test_expert_closes_through_the_torchrl_env_and_terminates():
    env = tasks.make_env("close_fridge", cameras=("wrist", "table"), image_size=32, seed=0)
    env.set_variation(7)
    td = env.rollout(env.max_steps, policy=tasks.expert("close_fridge")(env))
    assert td["next", keys.SUCCESS][-1].item() and td["next", "terminated"][-1].item()
    assert td["next", "reward"][-1].item() == 1.0 and td.shape[0] < 30
    assert env.core.door_angle() <= math.radians(cf.CLOSED_DEG)
    env.close()
