"""The xArm7 env through the real, unmodified vendor SDK (xarm-python-sdk 1.18) against
:mod:`tasks.real.fake_controller` on loopback, beside the in-process :class:`FakeXArmAPI`.

The SDK dials fixed ports (502 and the rich report's 30002; ``XCONF.SocketConf``), so each test serves
them on its own loopback address (127.x.y.z) and skips where they cannot be bound (not root).
"""

from __future__ import annotations

import logging
import math
import random
import threading
import time

import numpy as np
import pytest

from tasks.real.camera import RealSenseCamera
from tasks.real.fake_controller import FakeController
from tasks.real.fakes import FakeRealSense, FakeXArmAPI
from tasks.real.xarm import XArmConfig, make_xarm_env
from tasks.real.xarm_safety import connect_xarm
from tasks.robots import HOME
from tests.tasks.real.conftest import FAST

pytest.importorskip("xarm.wrapper")

MOVING = np.full(8, 0.05)
BIG_BOX = (-1000, 1000, -1000, 1000, -1000, 1500)


def _start(**kwargs) -> FakeController:
    host = f"127.{random.randint(1, 254)}.{random.randint(0, 255)}.{random.randint(1, 254)}"
    ctl = FakeController(host, **kwargs)
    try:
        return ctl.start()
    except OSError as err:
        pytest.skip(f"cannot serve {host}:502 and :30002 ({err}): the SDK dials these fixed ports; run the tests as "
                    "root (or give python CAP_NET_BIND_SERVICE) to un-skip")


@pytest.fixture
def controller():
    """``make(**FakeController kwargs) -> FakeController``, serving (closed after)."""
    made = []

    def make(**kwargs):
        made.append(_start(**kwargs))
        return made[-1]

    yield make
    for ctl in made:
        ctl.close()


class Arm:
    """One guard scenario's arm: the in-process fake (``"fake"``) or the real SDK + fake controller (``"sdk"``)."""

    def __init__(self, kind: str, controller, xarm_core):
        self.kind = kind
        if kind == "fake":
            self.api, self.ctl = FakeXArmAPI(is_radian=True), None
            self.estop_api = self.api.second_connection()
        else:
            self.ctl = controller()
            self.api = connect_xarm(self.ctl.host)
            self.estop_api = connect_xarm(self.ctl.host, report=False)  # as XArmReal opens one for itself
        self.make = xarm_core

    def core(self, **config):
        return self.make(self.api, estop_api=self.estop_api, **config)

    def inject_error(self, code: int) -> None:
        (self.api.inject_error if self.ctl is None else self.ctl.raise_error)(code)

    def stall_servo(self, seconds: float) -> None:
        if self.ctl is None:
            self.api.stall_next(seconds, "set_servo_angle_j")
        else:
            self.ctl.stall(seconds, register=29)

    @property
    def true_state(self) -> int:
        return self.api.state if self.ctl is None else self.ctl.state

    @property
    def joints(self) -> np.ndarray:
        return self.api.joints if self.ctl is None else self.ctl.joints

    def close(self) -> None:
        if self.ctl is not None:
            self.api.disconnect()
            self.estop_api.disconnect()


@pytest.fixture(params=["fake", "sdk"])
def arm(request, controller, xarm_core):
    made = Arm(request.param, controller, xarm_core)
    yield made
    made.close()


# ---- the guard tests' key scenarios on both ------------------------------------------------------------------
def test_connect_configure_enable_and_one_step(arm):
    core = arm.core()
    assert core.serial == "XS120300000000" and core.table == "X4" and core.link.is_real
    core.reset()
    before = arm.joints
    _, _, terminated, _, info = core.step(MOVING)
    assert not terminated and info["guards"] == []
    time.sleep(0.1)
    assert np.abs(arm.joints - before).max() > 0.01  # the arm moved toward the capped target
    if arm.ctl is not None:
        ctl = arm.ctl
        assert (ctl.reduced_mode, ctl.fence_mode, ctl.collision_sensitivity) == (1, 1, 3)
        assert ctl.boundary == core.workspace.boundary(core.config.controller_margin_mm)
        assert ctl.tcp_offset == pytest.approx([0, 0, 172, 0, 0, 0])
        assert ctl.tcp_load == pytest.approx([0.82, 0, 0, 48])
        assert ctl.reduced_joint_speed == pytest.approx(core.config.reduced_max_joint_speed)
        assert any(reg == 42 and payload for _, reg, payload in ctl.requests)  # get_servo_angle(is_real=True)
        assert not ctl.unknown
    else:
        assert arm.api.tcp_load == [0.82, [0.0, 0.0, 48.0]]


def test_an_injected_controller_error_ends_the_episode(arm):
    core = arm.core()
    core.reset()
    core.step(MOVING)
    arm.inject_error(31)
    held = arm.joints
    _, _, terminated, _, info = core.step(MOVING)
    assert terminated and info["safety_violation"]
    assert any(g in ("sdk_error 31", "sdk_error api=1") for g in info["guards"]), info["guards"]
    _, _, terminated, _, info = core.step(MOVING)
    assert terminated and "motion_refused" in info["guards"]
    time.sleep(0.1)
    assert np.allclose(arm.joints, held, atol=1e-6)  # nothing moved after the error
    core.reset()  # clears it, re-enables, ramps from the measured pose
    assert not core.step(MOVING)[2]


def test_estop_reaches_state_4_and_latches_until_enable(arm):
    core = arm.core()
    core.reset()
    core.step(MOVING)
    t0 = time.monotonic()
    core.estop()
    took = time.monotonic() - t0
    assert arm.true_state == 4 and took < 0.5
    held = arm.joints
    for _ in range(2):
        assert core.step(MOVING)[2]
    time.sleep(0.1)
    assert np.allclose(arm.joints, held, atol=1e-6)
    with pytest.raises(RuntimeError, match="e-stop is latched"):
        core.reset()
    core.enable()
    core.reset()
    assert not core.step(MOVING)[2] and arm.true_state in (0, 1, 2)


def test_a_stalled_reply_delays_one_step_without_catch_up(arm):
    core = arm.core(watchdog=False)
    core.reset()
    core.step(np.zeros(8))
    n0 = len(core.loop.periods)
    arm.stall_servo(0.3)  # xArm-Python-SDK#154: the reply comes late, the command has acted
    t0 = time.monotonic()
    assert not core.step(np.full(8, 0.1))[2]
    assert time.monotonic() - t0 >= 0.28
    target = core.target.copy()
    for _ in range(2):
        assert not core.step(np.full(8, 0.1))[2]
    assert min(core.loop.periods[n0:]) >= core.config.control_dt * 0.9  # no period shortened to catch up
    assert np.abs(core.target - target).max() <= 2 * core.config.max_delta + 1e-9


# ---- the SDK path only -----------------------------------------------------------------------------------------
def test_an_episode_through_make_xarm_env_and_the_sdk(controller, caplog):
    ctl = controller()
    camera = RealSenseCamera(rs=FakeRealSense(), fps=250, warmup_s=0.0, timeout_s=1.0)
    caplog.set_level(logging.INFO)
    env = make_xarm_env("reach_block", ip=ctl.host, dry_run=False, camera=camera, **{**FAST, "max_steps": 4})
    try:
        td = env.rollout(4)
        assert td["next", "observation", "state"].shape == (4, 8)
        assert env.core.steps == 4 and not td["next", "terminated"].any()
        assert len(ctl.servo_log) >= 5 and ctl.mode == 1 and ctl.state in (1, 2)
        first = ctl.servo_log[0]
        assert np.allclose(first.target, first.q, atol=1e-5)  # the first command is the measured pose
        jumps = np.abs(np.diff(ctl.servo_targets(), axis=0)).max()
        assert jumps <= 0.1 + 1e-5  # the env's cap reaches the controller: no full-speed jump
    finally:
        env.close()
        camera.close()
    # close put back what the controller had before
    assert (ctl.reduced_mode, ctl.fence_mode, ctl.boundary) == (0, 0, [0] * 6)
    assert ctl.tcp_offset == [0.0] * 6 and ctl.tcp_load == pytest.approx([0, 0, 0, 0])


def test_the_controller_executes_a_jump_at_full_speed(controller):
    ctl = controller()
    api = connect_xarm(ctl.host)
    try:
        assert [api.motion_enable(True), api.set_mode(1), api.set_state(0)] == [0, 0, 0]
        target = list(HOME)
        target[0] += 1.0
        assert api.set_servo_angle_j(target, is_radian=True) == 0  # what a missing cap would send
        time.sleep(0.15)
        assert ctl.peak_joint_speed == pytest.approx(math.pi) and ctl.servo_log[-1].speed == pytest.approx(math.pi)
        assert api.get_servo_angle(is_radian=True)[1][0] == pytest.approx(HOME[0] + 1.0, abs=1e-5)  # the target
        measured = api.get_servo_angle(is_radian=True, is_real=True)[1][0]
        assert HOME[0] + 0.2 < measured < HOME[0] + 1.0 - 1e-3  # still on its way
    finally:
        api.disconnect()


def test_a_latched_error_is_one_clear_error_before_anything_moves(controller):
    ctl = controller()
    ctl.raise_error(1, latched=True)  # the E-stop button is pressed
    camera = RealSenseCamera(rs=FakeRealSense(), fps=250, warmup_s=0.0, timeout_s=1.0)
    with pytest.raises(RuntimeError, match=r"keeps controller error 1 \(emergency stop button pushed\)"):
        make_xarm_env("reach_block", ip=ctl.host, camera=camera, **FAST)
    camera.close()
    assert not ctl.servo_log and ctl.reduced_mode == 0


def test_a_warning_does_not_stop_the_settings(controller):
    ctl = controller()
    camera = RealSenseCamera(rs=FakeRealSense(), fps=250, warmup_s=0.0, timeout_s=1.0)
    ctl.raise_warning(11)  # e.g. a warning at boot that clean_warn clears
    env = make_xarm_env("reach_block", ip=ctl.host, camera=camera, **FAST)
    try:
        assert ctl.warn_code == 0 and ctl.reduced_mode == 1
    finally:
        env.close()
        camera.close()


def test_a_dropped_connection_ends_the_episode(controller):
    ctl = controller()
    camera = RealSenseCamera(rs=FakeRealSense(), fps=250, warmup_s=0.0, timeout_s=1.0)
    env = make_xarm_env("reach_block", ip=ctl.host, camera=camera, **FAST)
    try:
        core = env.core
        core.reset()
        core.step(MOVING)
        ctl.drop()
        deadline = time.monotonic() + 3.0
        while core.api.connected and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not core.api.connected  # the SDK notices the closed socket
        _, _, terminated, _, info = core.step(MOVING)
        assert terminated and "disconnected" in info["guards"]
    finally:
        env.close()
        camera.close()


def test_a_reply_past_the_sdks_timeout_ends_the_episode(controller, xarm_core):
    ctl = controller()
    api = connect_xarm(ctl.host)
    try:
        core = xarm_core(api, watchdog=False)
        core.reset()
        ctl.stall(2.3, register=29)  # the SDK waits 2 s (XCONF.UxbusConf.SET_TIMEOUT) for a reply
        _, _, terminated, _, info = core.step(MOVING)
        assert terminated and "sdk_error api=3" in info["guards"]  # API code 3: reply timeout
    finally:
        api.disconnect()


@pytest.mark.parametrize("own_connection", [True, False], ids=["estop_connection", "one_connection"])
def test_estop_and_a_stalled_call(controller, xarm_core, own_connection):
    """The SDK sends every call of a connection under one lock (``UxbusCmd.lock``) and waits for its reply: on
    the one connection an e-stop from another thread goes out only after a stalled reply; on the env's own
    e-stop connection it goes out at once."""
    ctl = controller()
    api = connect_xarm(ctl.host)
    other = connect_xarm(ctl.host, report=False) if own_connection else None
    try:
        core = xarm_core(api, watchdog=False, estop_api=other)
        core.reset()
        ctl.stall(0.5, register=29)
        stepping = threading.Thread(target=core.step, args=(MOVING,))
        stepping.start()
        time.sleep(0.05)
        t0 = time.monotonic()
        core.estop()
        took = time.monotonic() - t0
        stepping.join()
        stop = next(t for t, reg, payload in ctl.requests if reg == 12 and payload[:1] == b"\x04")
        assert ctl.state == 4
        if own_connection:
            assert stop - t0 < 0.05 and took < 0.3, (stop - t0, took)
        else:
            assert 0.35 < stop - t0 < 0.7 and took >= 0.35, (stop - t0, took)
    finally:
        api.disconnect()
        if other is not None:
            other.disconnect()


# ---- the same calls, the same return values and types --------------------------------------------------------
SEQUENCE = [
    ("clean_error", (), {}), ("clean_warn", (), {}), ("get_err_warn_code", (), {}),
    ("set_tcp_offset", ([0, 0, 172, 0, 0, 0],), {"is_radian": True}),
    ("set_reduced_tcp_boundary", ([720, 130, 420, -420, 620, -130],), {}),
    ("set_reduced_max_joint_speed", (1.0,), {"is_radian": True}), ("set_reduced_mode", (True,), {}),
    ("set_fence_mode", (True,), {}), ("get_reduced_states", (), {"is_radian": True}),
    ("set_collision_sensitivity", (3,), {}), ("set_tcp_load", (0.82, [0, 0, 48]), {}),
    ("motion_enable", (True,), {}), ("set_mode", (1,), {}), ("set_state", (0,), {}),
    ("set_tcp_load", (0.82, [0, 0, 48]), {}), ("get_servo_angle", (), {"is_radian": True, "is_real": True}),
    ("set_servo_angle_j", (list(HOME),), {"is_radian": True}), ("set_gripper_mode", (0,), {}),
    ("set_gripper_enable", (True,), {}), ("set_gripper_position", (400,), {"wait": False}),
    ("get_gripper_position", (), {}), ("emergency_stop", (), {}), ("get_version", (), {}),
]


def _shape(value):
    if isinstance(value, (list, tuple)):
        return (type(value).__name__, [_shape(v) for v in value])
    return type(value).__name__


def test_the_fake_and_the_sdk_return_the_same_values_and_types(controller):
    ctl = controller()
    sdk = connect_xarm(ctl.host)
    fake = FakeXArmAPI(is_radian=True)
    try:
        time.sleep(0.3)  # a report in
        for name, args, kwargs in SEQUENCE:
            got_sdk, got_fake = getattr(sdk, name)(*args, **kwargs), getattr(fake, name)(*args, **kwargs)
            assert _shape(got_sdk) == _shape(got_fake), (name, got_sdk, got_fake)
            if name in ("get_servo_angle", "get_version"):
                assert got_sdk[0] == got_fake[0] == 0
            elif name == "get_reduced_states":
                assert got_sdk[1][:4] == got_fake[1][:4] and got_sdk[1][5:] == got_fake[1][5:], (got_sdk, got_fake)
            elif name != "get_gripper_position":
                assert got_sdk == got_fake, (name, got_sdk, got_fake)
        for who in (ctl, fake):  # an error is active: the raw-status calls carry its bit, a motion call is refused
            (who.raise_error if who is ctl else who.inject_error)(31)
        time.sleep(0.3)
        for name, args, kwargs in [("set_tcp_offset", ([0, 0, 172, 0, 0, 0],), {}), ("set_fence_mode", (True,), {}),
                                   ("set_servo_angle_j", (list(HOME),), {}), ("get_err_warn_code", (), {}),
                                   ("set_tcp_load", (0.82, [0, 0, 48]), {}), ("clean_warn", (), {})]:
            got_sdk, got_fake = getattr(sdk, name)(*args, **kwargs), getattr(fake, name)(*args, **kwargs)
            assert got_sdk == got_fake, (name, got_sdk, got_fake)
        fake.drop_connection()
        sdk.disconnect()
        assert sdk.set_fence_mode(True) == fake.set_fence_mode(True) == -1  # not a list when not connected
        assert sdk.get_servo_angle()[0] == fake.get_servo_angle()[0] == -1
    finally:
        sdk.disconnect()


def test_the_command_line_serves_and_injects_its_faults():
    import signal
    import socket
    import subprocess
    import sys

    host = f"127.{random.randint(1, 254)}.{random.randint(0, 255)}.{random.randint(1, 254)}"
    proc = subprocess.Popen([sys.executable, "-m", "tasks.real.fake_controller", "--host", host, "--error", "24",
                             "--warn", "11", "--at", "2"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 30.0
        while True:
            if proc.poll() is not None:
                out = proc.stdout.read()
                if "cannot bind" in out:
                    pytest.skip(f"the fake controller cannot bind {host}:502 ({out.strip()}); run as root to un-skip")
                raise AssertionError(out)
            try:
                socket.create_connection((host, 30002), timeout=0.2).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "the fake controller did not come up in 30 s"
                time.sleep(0.1)
        api = connect_xarm(host)
        try:
            assert [api.motion_enable(True), api.set_mode(1), api.set_state(0)] == [0, 0, 0]
            assert api.set_servo_angle_j(list(HOME), is_radian=True) == 0
            assert api.set_servo_angle_j(list(HOME), is_radian=True) == 1  # the error came with this reply
            time.sleep(0.45)
            assert (api.error_code, api.warn_code, api.state) == (24, 11, 4)
        finally:
            api.disconnect()
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0 and "request MOVE_SERVOJ" in out, out
