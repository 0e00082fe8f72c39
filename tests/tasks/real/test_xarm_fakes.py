"""FakeXArmAPI: its surface is the real ``xarm.wrapper.XArmAPI``'s (names, argument names, defaults), every
attribute the env touches exists on the real class, and it keeps the controller's semantics."""

from __future__ import annotations

import inspect
import math
import threading
import time

import numpy as np
import pytest

from tasks.real.fakes import FAKE_ONLY, FakeXArmAPI
from tasks.real.kinematics import ArmKinematics
from tasks.robots import HOME

XArmAPI = pytest.importorskip("xarm.wrapper", reason="the vendor SDK is the [real] extra: pip install -e '.[real]' -c constraints.txt").XArmAPI
_POSITIONAL = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)


def _sdk_names(obj) -> list[str]:
    return sorted(n for n in dir(obj) if not n.startswith("_") and n not in FAKE_ONLY)


def _assert_compatible(name: str):
    real, ours = inspect.getattr_static(XArmAPI, name), inspect.getattr_static(FakeXArmAPI, name)
    if isinstance(ours, property):
        assert isinstance(real, property), f"{name} is a property on the fake but not on XArmAPI"
        return
    real_sig, our_sig = inspect.signature(real), inspect.signature(ours)
    real_pos = [p.name for p in real_sig.parameters.values() if p.kind in _POSITIONAL]
    our_pos = [p.name for p in our_sig.parameters.values() if p.kind in _POSITIONAL]
    assert our_pos == real_pos, f"{name}{our_sig} vs XArmAPI.{name}{real_sig}"
    for p in our_sig.parameters.values():
        if p.kind in _POSITIONAL and p.default is not inspect.Parameter.empty:
            assert real_sig.parameters[p.name].default == p.default, f"{name}({p.name}=) default differs"
    has_kwargs = any(p.kind == inspect.Parameter.VAR_KEYWORD for p in real_sig.parameters.values())
    assert has_kwargs == any(p.kind == inspect.Parameter.VAR_KEYWORD for p in our_sig.parameters.values()), name


def test_every_sdk_member_of_the_fake_is_on_xarm_api_with_the_same_arguments():
    fake = FakeXArmAPI(do_not_open=True)
    names = _sdk_names(fake)  # instance attributes too: nothing unlisted may hide there
    assert {"set_servo_angle_j", "get_servo_angle", "emergency_stop", "set_reduced_tcp_boundary", "mode", "state",
            "error_code", "sn", "connected"} <= set(names)
    for name in names:
        _assert_compatible(name)
    real_init = inspect.signature(XArmAPI.__init__)
    ours = [p.name for p in inspect.signature(FakeXArmAPI.__init__).parameters.values() if p.kind in _POSITIONAL]
    assert ours == [p.name for p in real_init.parameters.values() if p.kind in _POSITIONAL]


def test_the_second_connection_has_the_sdks_surface():
    other = FakeXArmAPI(do_not_open=True).second_connection()
    names = [n for n in dir(other) if not n.startswith("_")]
    assert {"emergency_stop", "connected", "state", "disconnect"} <= set(names)
    for name in names:
        real, ours = inspect.getattr_static(XArmAPI, name), inspect.getattr_static(type(other), name)
        assert isinstance(ours, property) == isinstance(real, property), name
        if not isinstance(ours, property):
            real_pos = [p.name for p in inspect.signature(real).parameters.values() if p.kind in _POSITIONAL]
            our_pos = [p.name for p in inspect.signature(ours).parameters.values() if p.kind in _POSITIONAL]
            assert our_pos == real_pos[:len(our_pos)] and len(real_pos) == len(our_pos), (name, our_pos, real_pos)


class _Spy:
    """Records every attribute the env reads on the API it was given."""

    def __init__(self, inner):
        object.__setattr__(self, "_inner", inner)
        object.__setattr__(self, "used", set())

    def __getattr__(self, name):
        self.used.add(name)
        return getattr(self._inner, name)


def test_everything_the_env_touches_on_the_sdk_exists_on_xarm_api(xarm_core):
    fake = FakeXArmAPI(is_radian=True)
    spy = _Spy(fake)
    core = xarm_core(spy, control_dt=0.02)
    core.reset()
    for action in (np.full(8, 0.05), np.full(8, np.nan), np.zeros(3)):
        core.step(action)
    core.set_teaching(True)
    core.step(np.zeros(8))
    core.set_teaching(False)
    core.command(np.append(HOME, 0.5))
    core.stop()
    core.enable()
    fake.inject_error(31)
    core.step(np.zeros(8))
    core.close()
    assert spy.used, "the spy saw nothing"
    for name in sorted(spy.used):
        assert hasattr(XArmAPI, name), f"the env uses {name!r}, which XArmAPI does not have"
        _assert_compatible(name)


def test_mode_takes_effect_at_set_state_and_needs_motion_enabled():
    api = FakeXArmAPI(is_radian=True)
    assert api.state == 4 and api.mode == 0  # a fresh controller is stopped
    api.set_mode(1)
    assert api.mode == 0
    api.set_state(0)
    assert api.state == 4  # motion not enabled
    assert api.set_servo_angle_j(list(HOME)) == 9  # STATE_NOT_READY
    api.motion_enable(True)
    api.set_state(0)
    assert api.mode == 1 and api.state in (0, 1, 2)
    assert api.set_servo_angle_j(list(HOME)) == 0


def test_joint_limit_check_uses_the_serial_table_like_the_sdk():
    q = HOME.copy()
    q[1] = 2.06  # inside X4 (2.0944), outside X4_1305 (2.0246)
    for serial, code in (("XS120300000000", 0), ("XS130500000000", -8), ("XS850000000000", 0)):
        api = FakeXArmAPI(is_radian=True, serial=serial)
        api.motion_enable(True), api.set_mode(1), api.set_state(0)
        assert api.set_servo_angle_j(list(q)) == code, serial
    api = FakeXArmAPI(is_radian=True, serial="XS130500000000", check_joint_limit=False)
    api.motion_enable(True), api.set_mode(1), api.set_state(0)
    assert api.set_servo_angle_j(list(q)) == 0
    deg = FakeXArmAPI(is_radian=False)  # degrees in and out when is_radian is False, as the SDK
    assert deg.get_servo_angle()[1][3] == pytest.approx(math.degrees(HOME[3]), abs=1e-4)


def test_dynamics_follow_the_target_at_a_bounded_speed():
    api = FakeXArmAPI(is_radian=True, tau_s=0.02)
    api.motion_enable(True), api.set_mode(1), api.set_state(0)
    target = HOME + np.array([0.6, 0, 0, 0, 0, 0, 0])
    t0 = time.monotonic()
    api.set_servo_angle_j(list(target))
    time.sleep(0.05)
    partway = np.array(api.get_servo_angle(is_radian=True, is_real=True)[1])
    assert 0.0 < partway[0] - HOME[0] <= math.pi * (time.monotonic() - t0) + 1e-6  # the servo mode's 180 deg/s
    time.sleep(0.4)
    assert np.allclose(api.get_servo_angle(is_radian=True, is_real=True)[1], target, atol=1e-3)
    code, pose = api.get_position(is_radian=True)
    assert code == 0 and np.allclose(pose[:3], ArmKinematics().tcp_mm(api.joints), atol=1e-3)


def test_emergency_stop_latches_state_4_until_re_enabled():
    api = FakeXArmAPI(is_radian=True)
    api.motion_enable(True), api.set_mode(1), api.set_state(0)
    assert api.emergency_stop() is None and api.state == 4
    before = api.joints
    assert api.set_servo_angle_j(list(HOME + 0.1)) == 9
    time.sleep(0.05)
    assert np.allclose(api.joints, before)
    api.motion_enable(True), api.set_state(0)
    assert api.set_servo_angle_j(list(HOME)) == 0


def test_errors_callbacks_and_disconnect():
    api = FakeXArmAPI(is_radian=True)
    api.motion_enable(True), api.set_mode(1), api.set_state(0)
    seen = []
    assert api.register_error_warn_changed_callback(seen.append) is True
    api.inject_error(31)
    assert seen == [{"error_code": 31, "warn_code": 0}] and api.state == 4 and api.has_error
    assert api.set_servo_angle_j(list(HOME)) == 1  # HAS_ERROR
    api.clean_error()
    assert api.error_code == 0
    api.inject_error(1, latched=True)  # E-stop button still pressed
    api.clean_error()
    assert api.error_code == 1
    api.drop_connection()
    assert api.set_servo_angle_j(list(HOME)) == -1 and api.get_servo_angle()[0] == -1 and not api.connected
    api.fail_next("set_state", -2)
    api.refuse_connect = True
    with pytest.raises(Exception, match="can not connect"):
        api.connect()


def test_reduced_boundary_raises_controller_error_35():
    api = FakeXArmAPI(is_radian=True)
    api.motion_enable(True), api.set_mode(1), api.set_state(0)
    z = ArmKinematics().tcp_mm(HOME)[2]
    api.set_reduced_tcp_boundary([700, 100, 400, -400, 800, z - 10])
    api.set_reduced_mode(True)
    assert api.set_servo_angle_j(list(HOME)) == 0
    low = HOME.copy()
    low[1] += 0.3  # leans forward and down
    assert api.set_servo_angle_j(list(low)) == 1 and api.error_code == 35


def test_a_stalled_call_holds_its_connection_as_the_sdks_one_lock_but_not_a_second_connection():
    api = FakeXArmAPI(is_radian=True)
    other = api.second_connection()
    for stop, waits in ((api.emergency_stop, True), (other.emergency_stop, False)):
        api.stall_next(0.3, "get_servo_angle")
        t = threading.Thread(target=api.get_servo_angle)
        t.start()
        time.sleep(0.02)
        t0 = time.monotonic()
        stop()
        took = time.monotonic() - t0
        t.join()
        assert (took > 0.2) if waits else (took < 0.05), (waits, took)
        assert api.state == 4
        stalled = [c for c in api.calls if c.name == "get_servo_angle"][-1]
        assert stalled.t < t0
    api.drop_connection()
    assert not other.connected


def test_move_by_hand_needs_manual_mode():
    api = FakeXArmAPI(is_radian=True)
    api.motion_enable(True), api.set_mode(1), api.set_state(0)
    with pytest.raises(RuntimeError, match="manual mode 2"):
        api.move_by_hand(HOME)
    api.set_mode(2), api.set_state(0)
    api.move_by_hand(HOME + 0.1)
    assert np.allclose(api.joints, HOME + 0.1)
