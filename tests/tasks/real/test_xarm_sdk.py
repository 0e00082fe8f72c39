"""The xArm7 env through the real, unmodified vendor SDK (xarm-python-sdk 1.18) against
:mod:`tasks.real.fakes.xarm_controller` on loopback, beside the in-process :class:`FakeXArmAPI`.

The SDK dials fixed ports (502 and the rich report's 30002; ``XCONF.SocketConf``), so each test serves
them on its own loopback address (127.x.y.z) and skips where they cannot be bound (not root).
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import pytest

from tasks.real.camera import RealSenseCamera
from tasks.real.fakes import FakeRealSense, FakeXArmAPI
from tasks.real.xarm import make_xarm_env
from tasks.real.xarm_safety import connect_xarm
from tasks.robots import HOME
from tests.tasks.real.conftest import FAST, free_loopback_host, push_past_the_table, start_controller

pytest.importorskip("xarm.wrapper", reason="the vendor SDK is the [real] extra: pip install -e '.[real]' -c constraints.txt")

MOVING = np.full(8, 0.05)
BIG_BOX = (-1000, 1000, -1000, 1000, -1000, 1500)


@pytest.fixture
def controller():
    """``make(**FakeController kwargs) -> FakeController``, serving (closed after)."""
    made = []

    def make(**kwargs):
        made.append(start_controller(**kwargs))
        return made[-1]

    yield make
    for ctl in made:
        ctl.close()


class Arm:
    """One guard scenario's arm: the in-process fake (``"fake"``) or the real SDK + fake controller (``"sdk"``)."""

    def __init__(self, kind: str, controller, xarm_core, *, q0=None):
        self.kind = kind
        if kind == "fake":
            self.api, self.ctl = FakeXArmAPI(is_radian=True, q0=q0), None
            self.estop_api = self.api.second_connection()
        else:
            self.ctl = controller(q0=q0)
            self.api = connect_xarm(self.ctl.host)
            self.estop_api = connect_xarm(self.ctl.host, report=False)  # as XArmReal opens one for itself
        self.make = xarm_core

    def commands(self) -> np.ndarray:
        """Every joint target the arm received [n, 7] (rad): the fake's calls, or the controller's servo log."""
        return self.api.commands() if self.ctl is None else self.ctl.servo_targets()

    def move_by_hand(self, q7) -> None:
        (self.api if self.ctl is None else self.ctl).move_by_hand(q7)

    def core(self, **config):
        return self.make(self.api, estop_api=self.estop_api, **config)

    def inject_error(self, code: int) -> None:
        (self.api.inject_error if self.ctl is None else self.ctl.raise_error)(code)

    def stall_servo(self, seconds: float) -> None:
        if self.ctl is None:
            self.api.stall_next(seconds, "set_servo_angle")
        else:
            self.ctl.stall(seconds, register=23)  # MOVE_JOINT: set_servo_angle in mode 6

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


@pytest.fixture(params=["fake", "sdk"])
def arm_at(request, controller, xarm_core):
    """``arm_at(q0) -> Arm`` starting at joints ``q0`` (closed after)."""
    made = []

    def make(q0):
        made.append(Arm(request.param, controller, xarm_core, q0=q0))
        return made[-1]

    yield make
    for a in made:
        a.close()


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


@pytest.mark.parametrize("code", [31, 35, 1], ids=["collision_31", "boundary_35", "estop_button_1"])
def test_a_controller_error_ends_the_episode_and_latches_until_enable(arm, code):
    """A collision, the safety boundary or the E-stop button during an episode ends it and latches like the e-stop:
    ``reset()`` refuses naming the code (it used to clear the error and re-enable silently); only ``enable()`` clears
    it."""
    core = arm.core()
    core.reset()
    core.step(MOVING)
    arm.inject_error(code)
    held = arm.joints
    _, _, terminated, _, info = core.step(MOVING)
    assert terminated and info["safety_violation"]
    assert any(g in (f"sdk_error {code}", "sdk_error api=1") for g in info["guards"]), info["guards"]
    _, _, terminated, _, info = core.step(MOVING)
    assert terminated and "motion_refused" in info["guards"]
    time.sleep(0.1)
    assert np.allclose(arm.joints, held, atol=1e-6)  # nothing moved after the error
    n = len(arm.api.commands()) if arm.ctl is None else len(arm.ctl.servo_log)
    with pytest.raises(RuntimeError, match=rf"controller error {code} \(.+\) is latched.*enable\(\) before reset"):
        core.reset()
    assert (len(arm.api.commands()) if arm.ctl is None else len(arm.ctl.servo_log)) == n  # nothing was sent
    assert core.latched.startswith(f"controller error {code} (")
    core.enable()  # the explicit re-enable clears it
    assert core.latched is None
    core.reset()  # ramps from the measured pose
    assert not core.step(MOVING)[2]


def test_set_mode_does_not_clear_the_estop(arm):
    """``XArmLink.set_mode`` used to clear the e-stop latch: a mode change (teaching) made the arm resettable."""
    core = arm.core()
    core.reset()
    core.stop()
    core.link.set_mode(1)
    assert core.link.estopped and core.latched == "the e-stop"
    with pytest.raises(RuntimeError, match="the e-stop is latched"):
        core.reset()
    core.enable()
    assert not core.link.estopped and core.latched is None


def test_estop_reaches_state_4_and_latches_until_enable(arm):
    core = arm.core()
    core.reset()
    core.step(MOVING)
    t0 = time.monotonic()
    core.stop()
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


def test_no_target_over_the_cap_or_past_the_table_reaches_the_arm(arm):
    core = arm.core(workspace_mm=BIG_BOX)
    core.reset()
    push_past_the_table(core, arm.commands, 25, tol=1e-6)  # the SDK's floats: fp32 on the wire


def test_reset_ramps_from_the_measured_pose_in_capped_steps(arm_at):
    start = HOME + np.array([0.3, 0.2, -0.2, -0.3, 0.3, 0.2, -0.4])
    arm = arm_at(start)
    core = arm.core(ramp_steps=5, ramp_max_delta=0.05, workspace_mm=BIG_BOX)
    core.reset()
    cmds = arm.commands()
    assert np.allclose(cmds[0], start, atol=1e-5)  # the first command is the measured pose
    assert np.abs(np.diff(cmds, axis=0)).max() <= 0.05 + 1e-6 and len(cmds) - 1 >= math.ceil(0.4 / 0.05)
    assert np.allclose(cmds[-1], core.home[:7], atol=1e-6)
    assert np.abs(arm.joints - core.home[:7]).max() < 5e-3  # settled there before the first observation


def test_a_target_leaving_the_workspace_box_is_held(arm):
    from tasks.real.kinematics import ArmKinematics

    kin = ArmKinematics()
    box = (100, 700, -400, 400, kin.tcp_mm(HOME)[2] - 100, 600)
    core = arm.core(workspace_mm=box)
    core.reset()
    n0, guards, down = len(arm.commands()), [], np.zeros(8)
    down[1] = 0.1  # J2 forward: the TCP goes down
    for _ in range(12):
        guards += core.step(down)[4]["guards"]
    cmds = arm.commands()[n0:]
    assert min(kin.tcp_mm(c)[2] for c in cmds) >= box[4] - 1e-3 and "workspace" in guards


def test_a_nan_action_holds_and_nothing_non_finite_reaches_the_arm(arm):
    core = arm.core()
    core.reset()
    core.step(MOVING)
    target, n0 = core.target.copy(), len(arm.commands())
    info = core.step(np.full(8, np.nan))[4]
    held = arm.commands()[n0:]
    assert len(held) >= 1 and np.allclose(held, target[:7], atol=1e-6) and np.isfinite(arm.commands()).all()
    assert "nan_action" in info["guards"] and info["safety_violation"]


def test_the_watchdog_re_sends_the_target_once_when_no_step_comes(arm):
    core = arm.core()
    core.reset()
    core.step(MOVING)
    target, n0 = core.target.copy(), len(arm.commands())
    time.sleep(3 * core.config.stall_periods * core.config.control_dt)
    holds = arm.commands()[n0:]
    assert len(holds) == 1 and np.allclose(holds[0], target[:7], atol=1e-6) and core.watchdog.fired == 1
    assert "watchdog_hold" in core.step(np.zeros(8))[4]["guards"]


@pytest.mark.parametrize("mode, state", [(1, 0), (6, 3)])
def test_no_servo_command_outside_mode_6_and_a_ready_state(arm, mode, state):
    core = arm.core()
    core.reset()
    arm.api.set_mode(mode)  # someone switched the arm (pendant, UFACTORY Studio), through the SDK
    arm.api.set_state(state)
    time.sleep(0.25)  # the report carries the new mode / state
    n0 = len(arm.commands())
    _, _, terminated, _, info = core.step(MOVING)
    assert len(arm.commands()) == n0 and terminated and any(g.startswith("not_ready") for g in info["guards"])


def test_teaching_commands_no_joint_and_records_the_measured_change(arm):
    core = arm.core()
    core.reset()
    core.set_teaching(True)
    n0, moved = len(arm.commands()), np.array([0.1, -0.05, 0.0, 0.1, 0.0, 0.0, 0.0])
    arm.move_by_hand(arm.joints + moved)
    time.sleep(0.25)  # the next report carries the moved joints
    _, _, terminated, _, info = core.step(np.full(8, 0.1))
    assert not terminated and len(arm.commands()) == n0 and np.allclose(info["action"][:7], moved, atol=1e-3)
    held = arm.joints
    core.set_teaching(False)  # mode 6 again from where the operator left the arm: no jump
    assert np.allclose(arm.commands()[n0], held, atol=1e-4)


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
        assert len(ctl.servo_log) >= 5 and ctl.mode == 6 and ctl.state in (1, 2)
        assert {c.register for c in ctl.servo_log} == {23}  # set_servo_angle (MOVE_JOINT), never a servo-mode jump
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
        ctl.stall(2.3, register=23)  # the SDK waits 2 s (XCONF.UxbusConf.SET_TIMEOUT) for a reply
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
        ctl.stall(0.5, register=23)
        stepping = threading.Thread(target=core.step, args=(MOVING,))
        stepping.start()
        time.sleep(0.05)
        t0 = time.monotonic()
        core.stop()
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
    ("set_servo_angle_j", (list(HOME),), {"is_radian": True}),
    ("set_servo_angle", (), {"angle": list(HOME), "speed": 1.0, "mvacc": 2.5, "is_radian": True, "wait": False}),
    ("set_gripper_mode", (0,), {}),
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
                                   ("set_servo_angle", (), {"angle": list(HOME), "wait": False}),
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

    host = free_loopback_host()
    proc = subprocess.Popen([sys.executable, "-m", "tasks.real.fakes.xarm_controller", "--host", host, "--error", "24",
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
            deadline = time.monotonic() + 5.0   # the SDK reads the codes from the next 5 Hz report: on a loaded
            while (api.error_code, api.warn_code, api.state) != (24, 11, 4) and time.monotonic() < deadline:
                time.sleep(0.05)                 # machine that can take a few periods
            assert (api.error_code, api.warn_code, api.state) == (24, 11, 4)
        finally:
            api.disconnect()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:  # never leave a server on the address behind: a later run would reach it
            proc.kill()
            out = proc.communicate()[0]
            raise AssertionError(f"the fake controller did not stop within 10 s of Ctrl-C:\n{out}") from None
    assert proc.returncode == 0 and "request MOVE_SERVOJ" in out, out


def test_the_stop_key_reaches_state_4_within_50_ms_while_a_call_is_stalled(controller, xarm_core):
    """The operator's key thread (``mvp_tr.deploy.loop.KeyListener``, what ``recipes.deploy`` reads the keys with)
    calls ``estop()`` the moment the key is typed, through the real SDK on the env's e-stop connection, while the
    control loop is stuck 0.5 s in a servo call whose reply is stalled. Measured on the controller: its receive time of
    SET_STATE(4) minus the key's time. The loop used to poll the key between steps: the stop waited for the stall."""
    from mvp_tr.deploy.loop import KeyListener

    ctl = controller()
    api, other = connect_xarm(ctl.host), connect_xarm(ctl.host, report=False)
    try:
        core = xarm_core(api, watchdog=False, estop_api=other)
        core.reset()
        core.step(MOVING)
        ctl.stall(0.5, register=23)
        typed = {}

        def keys():  # q is typed 100 ms into the stalled step (at typed["at"]) and waits there until read
            if "at" in typed and "read" not in typed and time.monotonic() >= typed["at"]:
                typed["read"] = time.monotonic()
                return "q"
            return None

        with KeyListener(keys, core.stop) as listener:
            typed["at"] = time.monotonic() + 0.1
            core.step(MOVING)  # stalled
            assert listener.wait_stopped(1.0)
        stop = next(t for t, reg, payload in ctl.requests if reg == 12 and payload[:1] == b"\x04")
        latency = stop - typed["at"]
        logging.getLogger(__name__).warning("key -> SET_STATE(4) on the controller: %.2f ms", latency * 1e3)
        assert ctl.state == 4 and latency <= 0.05, f"{latency * 1e3:.1f} ms"
        servo = [t for t, reg, _ in ctl.requests if reg == 23][-1]
        assert servo < stop < servo + 0.5  # inside the stall: the main connection was still waiting for its reply
    finally:
        api.disconnect()
        other.disconnect()


def test_the_largest_action_at_5_hz_keeps_joint_speed_and_acceleration_under_the_caps(controller, xarm_core):
    """Mode 6 through the real SDK: the largest allowed action (every joint +max_delta each 200 ms period) is planned
    by the controller under ``joint_speed`` / ``joint_acc``, measured on the controller's joints. The env used to send
    each 0.1 rad step in servo mode 1, executed at the full (reduced-mode) speed at once: the same targets replayed that
    way break both caps (the second half of the test), so the old env fails it."""
    ctl = controller()
    api = connect_xarm(ctl.host)
    try:
        core = xarm_core(api, control_dt=0.2, stall_periods=2.0, frame_max_age_periods=2.0, workspace_mm=BIG_BOX)
        cfg = core.config
        core.reset()
        ctl.reset_peaks()
        n0, q0 = len(ctl.servo_log), ctl.joints
        largest = np.append(np.full(7, cfg.max_delta), cfg.gripper_max_delta)
        for _ in range(5):
            assert not core.step(largest)[2]
        time.sleep(0.3)
        sent = ctl.servo_log[n0:]
        speed, acc = ctl.peak_joint_speed, ctl.peak_joint_acc
        logging.getLogger(__name__).warning("mode 6, the largest action at 5 Hz: peak %.3f rad/s, %.2f rad/s^2", speed, acc)
        assert sent and all(c.register == 23 and c.speed <= cfg.joint_speed + 1e-6 and c.acc <= cfg.joint_acc + 1e-5
                            for c in sent)
        assert speed <= cfg.joint_speed * (1 + 1e-6) and acc <= cfg.joint_acc * (1 + 1e-6), (speed, acc)
        assert np.abs(ctl.joints - q0).max() > 0.4  # it did follow: 5 steps of 0.1 rad
        targets = ctl.servo_targets()[n0:]
        # the same targets as the old env sent them: servo mode 1, one every 200 ms
        assert [api.set_mode(1), api.set_state(0)] == [0, 0]
        assert api.set_servo_angle_j(list(ctl.joints), is_radian=True) == 0
        time.sleep(0.1)
        ctl.reset_peaks()
        start = ctl.joints
        for target in targets:
            assert api.set_servo_angle_j(list(start - (target - targets[0])), is_radian=True) == 0  # back the same way
            time.sleep(0.2)
        old_speed, old_acc = ctl.peak_joint_speed, ctl.peak_joint_acc
        logging.getLogger(__name__).warning("mode 1, the same steps: peak %.3f rad/s, %.1f rad/s^2", old_speed, old_acc)
        assert old_acc > cfg.joint_acc and old_speed >= cfg.joint_speed * 0.99
    finally:
        api.disconnect()
