"""The xArm7 env as a torchrl env: the simulated arm's keys and specs, rollouts, an adversarial fuzz
(as the safety layer's own fuzz) on the SDK fake, bad input before anything moves, imports without the vendor packages."""

from __future__ import annotations

import importlib
import sys
import time

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import tasks
from mvp_tr.core.keys import PRIVILEGED
from tasks.real.camera import RealSenseCamera
from tasks.real.fakes import FakeRealSense, FakeXArmAPI
from tasks.real.xarm import make_xarm_env
from tasks.robots import HOME
from tests.tasks.real.conftest import FAST


@pytest.fixture
def env():
    env = make_xarm_env("reach_block", dry_run=True, **FAST)
    yield env
    env.close()


def test_check_env_specs_passes_on_the_dry_run(env):
    check_env_specs(env)
    assert env.core.api.connected and env.core.serial.startswith("XS")


def test_keys_and_specs_are_the_simulated_arms():
    sim = tasks.make_env("reach_block", image_size=32)
    real = make_xarm_env("reach_block", dry_run=True, **FAST)
    try:
        for spec_of in (lambda e: e.full_observation_spec, lambda e: e.full_done_spec, lambda e: e.full_reward_spec):
            s, r = spec_of(sim), spec_of(real)
            # every key a policy reads; the simulator adds only its privileged state (oracle_state's input)
            assert set(s.keys(True, True)) - {PRIVILEGED} == set(r.keys(True, True)) and PRIVILEGED not in r.keys(True)
            for key in r.keys(True, True):
                assert (s[key].shape, s[key].dtype) == (r[key].shape, r[key].dtype), key
        assert torch.equal(sim.action_spec.space.low, real.action_spec.space.low)
        assert torch.equal(sim.action_spec.space.high, real.action_spec.space.high)
        assert real.max_steps == sim.max_steps == 50 and real.task_name == "reach_block"
        assert real.core.embodiment == tasks.task_class("reach_block").embodiment == "xarm7"
    finally:
        sim.close()
        real.close()


def test_random_and_scripted_rollouts(env):
    td = env.rollout(8)  # a random policy inside the action spec
    assert td["next", "observation", "state"].shape == (8, 8)
    assert td["next", "observation", "image", "wrist"].shape == (8, 32, 32, 3)
    assert torch.isfinite(td["next", "observation", "state"]).all()

    def sweep(tensordict):  # a scripted policy: J1 forward, the gripper closing
        tensordict["action"] = torch.tensor([0.05, 0, 0, 0, 0, 0, 0, 0.2])
        return tensordict

    first = env.reset()
    start = first["observation", "state"].clone()
    td = env.rollout(6, policy=sweep, auto_reset=False, tensordict=first)
    state = td["next", "observation", "state"]
    moved = env.core.target[0] - HOME[0]
    assert 0.15 - 1e-6 <= moved <= 0.3 + 1e-6 and abs(moved / 0.05 - round(moved / 0.05)) < 1e-6  # capped steps (a hold: none)
    # the fake plans each target under joint_acc (mode 6): at this test's 20 Hz (1 rad/s asked for) the arm lags
    # the targets while it accelerates, never passes them, and settles on the last one
    assert 0.02 <= state[-1, 0] - start[0] <= moved + 0.01
    time.sleep(1.0)
    assert env.core.measure()[0] == pytest.approx(env.core.target[0], abs=1e-3)
    assert (torch.diff(state[:, 0]) > -1e-6).all() and state[-1, 7] > 0.2  # the gripper closes


def test_fuzz_random_and_adversarial_actions_never_reach_the_sdk(xarm_core):
    api = FakeXArmAPI(is_radian=True, check_joint_limit=False)
    core = xarm_core(api, control_dt=0.01)
    core.reset()
    rng = np.random.default_rng(0)
    kinds = ["normal", "huge", "nan", "inf", "shape", "push"]
    push = None
    for i in range(300):
        kind = kinds[rng.integers(len(kinds))] if push is None else "push"
        if kind == "normal":
            action = rng.normal(0, 0.3, 8)
        elif kind == "huge":
            action = rng.uniform(-10, 10, 8)
        elif kind in ("nan", "inf"):
            action = rng.normal(0, 0.1, 8)
            action[rng.integers(8)] = np.nan if kind == "nan" else -np.inf
        elif kind == "shape":
            action = rng.normal(0, 0.1, int(rng.choice([0, 7, 9, 16])))
        else:  # 20 steps hard toward one joint limit (and out of the box)
            push = push if push is not None else (i + 20, rng.integers(7), rng.choice([-1.0, 1.0]))
            action = np.zeros(8)
            action[push[1]] = 5 * push[2]
            push = None if i >= push[0] else push
        core.step(action.astype(np.float32))
    cmds = api.commands()
    lower, upper, cap = core.safety.lower[:7], core.safety.upper[:7], core.config.max_delta
    assert len(cmds) > 300
    assert np.isfinite(cmds).all()
    assert (cmds[1:] >= lower - 1e-9).all() and (cmds[1:] <= upper + 1e-9).all()  # [0]: the measured start pose
    assert np.abs(np.diff(cmds, axis=0)).max() <= cap + 1e-9
    assert max(core.workspace.violation_mm(c) for c in cmds) == 0.0
    counts = core.safety.counts
    assert counts["nonfinite"] > 0 and counts["bad_shape"] > 0 and counts["delta_clipped"] > 0


def test_variation_and_step_limit(xarm_core):
    env = make_xarm_env("reach_block", dry_run=True, max_steps=3, **FAST)
    try:
        env.set_variation(5)
        td = env.reset()
        assert td["variation"].item() == 5
        td = env.rollout(10)
        assert td.shape == (3,) and td["next", "truncated"][-1].item() and not td["next", "terminated"].any()
        assert not td["next", "success"].any()  # the operator judges success on the real robot
    finally:
        env.close()


@pytest.mark.parametrize("options, match", [
    ({"task": "allegro_reach"}, "is for the allegro robot, not the xArm7"),
    ({"task": "no_such_task"}, "unknown task"),
    ({"bogus": 1}, "unknown option"),
    ({"cameras": ("wrist", "table")}, "pass a dict with one camera per name"),
    ({"home": (0, 2.0, 0, 0, 0, 0, 0), "workspace_mm": (100, 700, -400, 400, 0, 600)}, "home pose's TCP"),
    ({"ramp_max_delta": 0.5}, "ramp_max_delta"),
    ({"workspace_mm": (700, 100, -400, 400, 0, 600)}, "each min < max"),
])
def test_bad_options_are_one_clear_error_before_anything_moves(options, match):
    api = FakeXArmAPI(is_radian=True)
    task = options.pop("task", "reach_block")
    camera = None if "cameras" not in options else RealSenseCamera(rs=FakeRealSense(), warmup_s=0)
    with pytest.raises(ValueError, match=match):
        make_xarm_env(task, api=api, camera=camera, dry_run=True, **{**FAST, **options})
    assert not {"motion_enable", "set_servo_angle", "set_servo_angle_j"} & {c.name for c in api.calls}
    if camera is not None:
        camera.close()


def test_the_real_sdk_path_connects_and_disconnects(monkeypatch):
    xarm_wrapper = pytest.importorskip("xarm.wrapper", reason="the vendor SDK is the [real] extra: pip install -e '.[real]' -c constraints.txt")
    made = []

    def fake_sdk(ip, **kwargs):
        made.append(FakeXArmAPI(ip, **kwargs))
        return made[-1]

    monkeypatch.setattr(xarm_wrapper, "XArmAPI", fake_sdk)
    camera = RealSenseCamera(rs=FakeRealSense(), warmup_s=0)
    env = make_xarm_env("reach_block", ip="10.0.0.9", camera=camera, **FAST)
    assert made[0].default_is_radian and made[0].connected
    env.close()
    camera.close()
    assert not made[0].connected  # the env disconnects the arm it connected

    def refusing(ip, **kwargs):
        api = FakeXArmAPI(ip, **kwargs)
        api.refuse_connect = True
        return api

    monkeypatch.setattr(xarm_wrapper, "XArmAPI", refusing)
    with pytest.raises(ConnectionError, match="cannot connect to the xArm at 10.0.0.9"):
        make_xarm_env("reach_block", ip="10.0.0.9", camera=camera, **FAST)


def test_missing_sdk_is_one_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "xarm.wrapper", None)
    with pytest.raises(ImportError, match=r"xarm-python-sdk: pip install -e '\.\[real\]'"):
        make_xarm_env("reach_block", camera=RealSenseCamera(rs=FakeRealSense(), warmup_s=0), **FAST)


def test_import_and_dry_run_work_without_the_vendor_packages(monkeypatch):
    monkeypatch.setattr(tasks, "real", sys.modules["tasks.real"])  # restored after the fresh import below
    for name in [m for m in sys.modules if m == "tasks.real" or m.startswith("tasks.real.")]:
        monkeypatch.delitem(sys.modules, name)
    for name in {"xarm", "xarm.wrapper", "pyrealsense2"} | {m for m in sys.modules if m.split(".")[0] in ("xarm", "pyrealsense2")}:
        monkeypatch.setitem(sys.modules, name, None)  # as if not installed: importing them raises ImportError
    real = importlib.import_module("tasks.real")
    env = real.make_xarm_env("reach_block", dry_run=True, **FAST)
    try:
        assert env.rollout(2)["next", "observation", "state"].shape == (2, 8)
    finally:
        env.close()
    with pytest.raises(ImportError, match="pip install"):
        real.RealSenseCamera(warmup_s=0).start()
