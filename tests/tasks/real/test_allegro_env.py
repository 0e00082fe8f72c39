"""The real Allegro hand as a torchrl env (dry run: the fake hand on a python-can virtual bus, the
fake RealSense): the simulated hand's keys and specs, the shared safety layer in front of the
driver, and each guard of docs/real.md's fault matrix as the env reports it."""

from __future__ import annotations

import contextlib
import itertools
import math
import time

import numpy as np
import pytest
import torch

pytest.importorskip("can", reason="python-can is the [real] extra: pip install -e '.[real]' -c constraints.txt")

import tasks  # noqa: E402
from mvp_tr.core.errors import UserError  # noqa: E402
from mvp_tr.core import keys  # noqa: E402
from tasks.real.allegro import AllegroConfig, AllegroReal, make_allegro_env  # noqa: E402
from tasks.real.allegro_can import AllegroCAN  # noqa: E402
from tasks.real.fakes import FakeAllegroHand  # noqa: E402
from tasks.real.allegro_protocol import HandFault  # noqa: E402
from tasks.sim.hand import HAND_HOME  # noqa: E402

_CHANNELS = itertools.count()
FAST = dict(control_dt=0.02, comm_timeout_ms=300.0)  # 50 Hz steps keep the file fast; the fake is a thread here


@pytest.fixture
def rig():
    """A fake hand and a driver on a private virtual channel: ``(hand, driver)``."""
    channel = f"test-allegro-env-{next(_CHANNELS)}"
    hand = FakeAllegroHand(channel, q0=HAND_HOME + 0.1)
    driver = AllegroCAN(channel, "virtual", timeout_ms=FAST["comm_timeout_ms"])
    yield hand, driver
    driver.close()
    hand.close()


def _settle(core, steps=10):
    for _ in range(steps):
        core.step(np.zeros(16, dtype=np.float32))


def _until(predicate, timeout_s=3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.01)
    return predicate()


def test_the_real_hand_has_the_simulated_hands_keys_and_specs():
    from torchrl.envs.utils import check_env_specs

    sim = tasks.make_env("allegro_reach", cameras=("wrist",), image_size=64)
    env = make_allegro_env("allegro_reach", dry_run=True, cameras=("wrist",), image_size=64, **FAST)
    try:
        # every key a policy reads; the simulator adds only its privileged state (oracle_state's input)
        expected = sim.observation_spec.clone()
        del expected[keys.PRIVILEGED]
        assert env.observation_spec == expected and keys.PRIVILEGED not in env.observation_spec.keys(True)
        assert env.action_spec == sim.action_spec and env.reward_spec == sim.reward_spec
        assert env.done_spec == sim.done_spec
        assert (env.max_steps, env.num_variations, env.state_dim) == (sim.max_steps, sim.num_variations, 16)
        check_env_specs(env)
        td = env.rollout(3)
        assert td["next", "observation", "image", "wrist"].shape == (3, 64, 64, 3)
        assert td["next", "observation", "image", "wrist"].dtype == torch.uint8
    finally:
        env.close()
        sim.close()


def test_state_only_dry_run_passes_check_env_specs():
    from torchrl.envs.utils import check_env_specs

    env = make_allegro_env(dry_run=True, cameras=(), **FAST)
    try:
        check_env_specs(env)
        env.set_variation(3)
        td = env.reset()
        assert td["variation"].item() == 3 and td["observation", "state"].dtype == torch.float32
        assert np.abs(td["observation", "state"].numpy() - HAND_HOME).max() < 0.05  # reset went home
    finally:
        env.close()


def test_joint_angle_clamp_at_our_layer(rig):
    hand, driver = rig
    core = AllegroReal(AllegroConfig(cameras=(), **FAST), driver=driver)
    core.reset()
    upper = core.safety.upper
    push = np.zeros(16, dtype=np.float32)
    push[[1, 13]] = 0.5  # ffj1 and thj1 toward their upper limits, 5x the per-step cap
    guards = set()
    for _ in range(30):
        before = core.target.copy()
        core.step(push)
        guards.update(core.guards)
        assert np.abs(core.target - before).max() <= core.safety.cap.max() + 1e-9
    assert core.target[1] == upper[1] and core.target[13] == upper[13]
    assert {"delta_clipped", "limit_clipped"} <= guards
    assert (driver.goal <= upper).all()
    assert _until(lambda: np.abs(hand.q[[1, 13]] - upper[[1, 13]]).max() < 0.01)  # at the bound, not past it
    assert (hand.q <= upper + 0.01).all()


@pytest.mark.parametrize("action, guard", [(np.full(16, math.nan, np.float32), "nan_action"),
                                           (np.zeros(15, np.float32), "bad_action")])
def test_an_invalid_action_holds_the_hand_and_flags_the_episode(rig, action, guard):
    hand, driver = rig
    core = AllegroReal(AllegroConfig(cameras=(), **FAST), driver=driver)
    core.reset()
    assert _until(lambda: np.abs(hand.q - driver.goal).max() < 0.005 and np.abs(hand.qd).max() < 0.01)
    target, goal, q = core.target.copy(), driver.goal, hand.q.copy()
    _, _, terminated, _, info = core.step(action)
    assert core.guards == [guard] and info["safety_violation"] and not terminated
    assert np.array_equal(core.target, target) and np.array_equal(driver.goal, goal)
    _settle(core, 3)
    assert np.abs(hand.q - q).max() < 0.01


@pytest.mark.parametrize("injection, kind", [("over_temperature", "over_temperature"), ("comm_fault", "comm_fault"),
                                             ("silence", "comm_timeout")])
def test_a_hand_fault_stops_and_terminates_the_episode(rig, injection, kind):
    hand, driver = rig
    env = make_allegro_env(driver=driver, cameras=(), **FAST)
    env.reset()
    hand.inject(injection)
    assert _until(lambda: driver.fault is not None, 2.0)
    td = env.step(env.rand_action())
    assert td["next", "terminated"].item() and td["next", "done"].item() and td["next", "safety_violation"].item()
    assert env.core.guards[-1] == kind and driver.fault == kind
    assert _until(lambda: not hand.pwm.any(), 0.5)  # zero torque reached the hand
    with pytest.raises(HandFault, match=kind):  # still faulty: the next episode does not start
        env.reset()
    hand.inject(injection, False)
    td = env.reset()
    assert driver.fault is None and not td["done"].item()
    env.close()


def test_a_stale_or_repeated_camera_frame_holds_the_target():
    from tasks.real.camera import RealSenseCamera
    from tasks.real.fakes import FakeRealSense

    rs = FakeRealSense()
    camera = RealSenseCamera(rs=rs, warmup_s=0.0).start()
    env = make_allegro_env(dry_run=True, camera=camera, cameras=("wrist",), image_size=32, control_dt=0.05,
                           comm_timeout_ms=300.0)
    core = env.core
    try:
        core.reset()
        move = np.full(16, 0.01, np.float32)
        for _ in range(10):  # fresh frames: the action moves the target
            before = core.target.copy()
            core.step(move)
            if not core.guards:
                break
        assert not core.guards and np.allclose(core.target - before, 0.01)
        rs.stall(1.0)  # no new frame: the newest one repeats, then ages past 2 control periods
        seen, held = set(), []
        for _ in range(8):
            before = core.target.copy()
            core.step(move)
            flags = {"stale_frame", "repeated_frame"} & set(core.guards)
            if flags:
                seen |= flags
                held.append(np.array_equal(core.target, before) and not core.last_action.any())
            if len(seen) == 2:
                break
        assert seen == {"stale_frame", "repeated_frame"} and held and all(held)
    finally:
        env.close()
        camera.close()


@contextlib.contextmanager
def _unpluggable_hand(timeout_s: float):
    """A dry-run hand env on a fake RealSense that the test can unplug: ``(rs, camera, env)``, reset."""
    from tasks.real.camera import RealSenseCamera
    from tasks.real.fakes import FakeRealSense

    rs = FakeRealSense()
    camera = RealSenseCamera(rs=rs, warmup_s=0.0, timeout_s=timeout_s, reconnect_attempts=1,
                             reconnect_wait_s=0.01).start()
    env = make_allegro_env(dry_run=True, camera=camera, cameras=("wrist",), image_size=32, **FAST)
    try:
        env.reset()
        yield rs, camera, env
    finally:
        env.close()
        camera.close()


def test_a_camera_failure_trips_the_hand_and_ends_the_episode():
    with _unpluggable_hand(0.1) as (rs, _, env):
        rs.unplug()
        deadline = time.monotonic() + 3.0
        while not env.core.driver.fault and time.monotonic() < deadline:
            td = env.step(env.rand_action())
        assert env.core.driver.fault == "camera_error" and td["next", "terminated"].item()
        assert "camera_error" in env.core.guards
        assert _until(lambda: not env.core.fake_hand.pwm.any(), 0.5)  # zero torque reached the fake hand


def test_a_camera_that_failed_since_the_last_observation_moves_nothing():
    with _unpluggable_hand(0.05) as (rs, camera, env):
        rs.unplug()
        assert _until(lambda: camera.error is not None, 3.0)  # failed between two steps
        target = env.core.target.copy()
        td = env.step(env.full_action_spec.one())
        assert env.core.driver.fault == "camera_error" and td["next", "terminated"].item()
        assert np.array_equal(env.core.target, target)  # the action was never applied


def test_command_goes_through_the_same_safety_path(rig):
    hand, driver = rig
    core = AllegroReal(AllegroConfig(cameras=(), **FAST), driver=driver)
    core.reset()
    start = core.target.copy()
    sent = core.command(core.safety.upper + 1.0)
    assert np.allclose(sent - start, np.minimum(core.safety.cap, core.safety.upper - start))
    assert "delta_clipped" in core.guards
    assert np.array_equal(core.command(np.full(16, math.nan)), sent) and core.guards == ["nan_action"]
    core.stop()
    assert driver.fault == "estop"
    with pytest.raises(HandFault):
        core.command(HAND_HOME)


def test_bad_input_is_one_clear_error_before_the_hand_moves(rig):
    hand, driver = rig
    with pytest.raises(UserError, match="needs a camera"):
        AllegroReal(AllegroConfig(cameras=("wrist",)), driver=driver)
    with pytest.raises(UserError, match="xarm7 robot, not the Allegro hand.*make_xarm_env"):
        AllegroReal(AllegroConfig(cameras=()), task="reach_block", driver=driver)
    with pytest.raises(ValueError, match="unknown option"):
        make_allegro_env(dry_run=True, cameras=(), gripper_max_delta=0.2)
    assert not hand.torque_frames  # nothing was ever sent


def test_the_estop_latches_until_an_explicit_enable(rig):
    hand, driver = rig
    core = AllegroReal(AllegroConfig(cameras=(), **FAST), driver=driver)
    core.reset()
    core.stop()
    with pytest.raises(HandFault, match="latched"):
        core.reset()  # a new trial does not clear the e-stop silently
    assert driver.fault == "estop"
    core.enable()
    assert core.reset()["state"].shape == (16,) and driver.fault is None
