"""The controller settings of the xArm7 env on :class:`FakeXArmAPI` (the SDK's return shapes and raw status
codes): replies normalised, errors and warnings cleaned first, each setting read back, the payload set once the
arm is ready, the previous settings restored on close, measured joints from ``is_real``."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from mvp_tr.core.errors import UserError
from tasks.real.fakes import FakeXArmAPI
from tasks.real.xarm_safety import checked, sdk_reply
from tests.tasks.real.conftest import call_names

MOTION = {"motion_enable", "set_mode", "set_state", "set_servo_angle", "set_servo_angle_j", "set_gripper_position"}


@pytest.mark.parametrize("reply, expected", [(0, (0, None)), (9, (9, None)), ((0, [1.0, 2.0]), (0, [1.0, 2.0])),
                                             ((0, None), (0, None)), ([0], (0, None)), ([2, 7, 8], (2, [7, 8])),
                                             ((1, 2, 3), (1, [2, 3])), (np.int64(3), (3, None))])
def test_sdk_reply_takes_every_shape_the_sdk_returns(reply, expected):
    assert sdk_reply(reply, "call") == expected


@pytest.mark.parametrize("reply", [None, True, "0", 0.0, [], (), {"code": 0}, ("0", 1), [None]])
def test_an_unexpected_reply_is_one_user_error_naming_the_call(reply):
    with pytest.raises(UserError, match=r"xArm set_fence_mode returned .* not an SDK reply"):
        sdk_reply(reply, "set_fence_mode")


def test_checked_accepts_the_codes_asked_for():
    assert checked([2], "set_fence_mode", ok=(0, 2)) is None
    with pytest.raises(RuntimeError, match=r"set_tcp_offset failed with API code 1 \(a controller error is active\)"):
        checked(1, "set_tcp_offset", ok=(0, 2))


def test_errors_and_warnings_are_cleaned_before_the_settings(xarm_core):
    api = FakeXArmAPI(is_radian=True)
    api.inject_error(31)
    api.inject_warning(11)
    core = xarm_core(api)
    names = call_names(api)
    first = min(names.index(n) for n in ("set_tcp_offset", "set_reduced_tcp_boundary", "set_reduced_mode"))
    assert names.index("clean_error") < first and names.index("clean_warn") < first
    assert api.error_code == api.warn_code == 0 and core.link.previous is not None


def test_a_warning_that_stays_does_not_stop_the_settings(xarm_core, caplog):
    api = FakeXArmAPI(is_radian=True)
    api.inject_warning(11)
    api.clean_warn = lambda: 2  # a warning the controller keeps: every raw-status reply says 2
    with caplog.at_level(logging.WARNING):
        xarm_core(api)
    assert api._reduced and api._fence and api.set_tcp_offset([0, 0, 172, 0, 0, 0]) == 2
    assert any("warning 11 stays" in r.getMessage() for r in caplog.records)


def test_an_error_that_stays_is_one_clear_error_before_anything_moves(xarm_core):
    api = FakeXArmAPI(is_radian=True)
    api.inject_error(1, latched=True)  # the E-stop button is pressed
    with pytest.raises(RuntimeError, match=r"keeps controller error 1 \(emergency stop button pushed\) after clean_error"):
        xarm_core(api)
    assert not MOTION & set(call_names(api)) and "set_tcp_offset" not in call_names(api)


@pytest.mark.parametrize("broken, match", [
    ("set_fence_mode", r"fence is 0, not 1"),
    ("set_reduced_mode", r"reduced_mode is 0, not 1"),
    ("set_reduced_tcp_boundary", r"boundary is \[0, 0, 0, 0, 0, 0\], not \[720, 130, 420, -420, 620, -130\]"),
    ("set_tcp_offset", r"tcp_offset is \[0.0, 0.0, 0.0, 0.0, 0.0, 0.0\], not \[0.0, 0.0, 172.0"),
    ("set_collision_sensitivity", r"collision is 3, not 2"),
])
def test_a_setting_that_does_not_take_is_one_clear_error(xarm_core, broken, match):
    api = FakeXArmAPI(is_radian=True)
    setattr(api, broken, lambda *args, **kwargs: [0] if broken == "set_fence_mode" else 0)  # answers 0, does nothing
    with pytest.raises(RuntimeError, match=r"did not take its settings: .*" + match):
        xarm_core(api, readback_timeout_s=0.1, collision_sensitivity=2,
                  workspace_mm=(150, 700, -400, 400, -110, 600), controller_margin_mm=20)
    assert not MOTION & set(call_names(api))


def test_a_setting_that_raises_a_controller_error_is_one_clear_error(xarm_core):
    api = FakeXArmAPI(is_radian=True)
    real = api.set_fence_mode

    def fence_with_error(on):
        result = real(on)
        api.inject_error(35)
        return result

    api.set_fence_mode = fence_with_error
    with pytest.raises(RuntimeError, match=r"API code 1 \(a controller error is active\)|controller error 35"):
        xarm_core(api, readback_timeout_s=0.1)


def test_collision_sensitivitys_own_set_state_leaves_a_stopped_arm_stopped(xarm_core):
    api = FakeXArmAPI(is_radian=True)
    api.motion_enable(True)  # a previous session left the motors on, the arm stopped (state 4)
    assert api.state == 4
    xarm_core(api)
    assert api.state == 4  # XArm.set_collision_sensitivity ends with set_state(0); the env puts it back


def test_the_payload_is_set_once_the_arm_is_ready_and_read_back(xarm_core):
    api = FakeXArmAPI(is_radian=True)
    core = xarm_core(api, payload_kg=0.9, payload_com_mm=(1.0, 2.0, 50.0))
    assert "set_tcp_load" not in call_names(api) and api.tcp_load == [0.0, [0.0, 0.0, 0.0]]
    core.reset()
    names = call_names(api)
    assert names.index("set_state") < names.index("set_tcp_load") < names.index("set_servo_angle")
    assert api.tcp_load == [0.9, [1.0, 2.0, 50.0]]
    core.stop()
    core.enable()
    assert call_names(api).count("set_tcp_load") == 1  # the controller keeps it
    assert xarm_core(FakeXArmAPI(is_radian=True), gripper=False).link.payload is None


def test_a_payload_the_controller_refuses_is_one_clear_error(xarm_core):
    api = FakeXArmAPI(is_radian=True)
    core = xarm_core(api)
    api.fail_next("set_tcp_load", 9)
    with pytest.raises(RuntimeError, match=r"set_tcp_load failed with API code 9 \(state not ready\)"):
        core.reset()


def test_close_restores_the_controllers_previous_settings(xarm_core):
    api = FakeXArmAPI(is_radian=True)
    api.set_tcp_offset([0, 0, 100, 0, 0, 0])
    api.set_reduced_tcp_boundary([500, 100, 300, -300, 400, -50])
    api.set_reduced_max_joint_speed(2.0)
    api.set_collision_sensitivity(4)
    before = (api.tcp_offset, api.get_reduced_states()[1], api.collision_sensitivity, api.tcp_load)
    core = xarm_core(api, collision_sensitivity=2)
    core.reset()
    core.step(np.zeros(8))
    assert api._reduced and api._fence and api.collision_sensitivity == 2 and api.tcp_load[0] == pytest.approx(0.82)
    core.close()
    assert (api.tcp_offset, api.get_reduced_states()[1], api.collision_sensitivity, api.tcp_load) == before


@pytest.mark.parametrize("firmware", [(1, 9, 100), (1, 10, 9)])
def test_firmware_too_old_for_online_planning_is_one_error_before_anything_moves(xarm_core, firmware):
    """Mode 6 (joint online trajectory planning) needs firmware >= 1.11.0: an older controller would finish each
    target before the next instead of replanning. The env used servo mode 1 and only warned about is_real."""
    api = FakeXArmAPI(is_radian=True, firmware=firmware)
    with pytest.raises(RuntimeError, match=rf"firmware {'.'.join(map(str, firmware))} is older than 1\.11\.0.*mode 6"):
        xarm_core(api)
    assert not MOTION & set(call_names(api)) and not {n for n in call_names(api) if n.startswith("set_")}
    new = FakeXArmAPI(is_radian=True)  # 2.5.0: online planning, and measured joints (is_real, >= 1.9.110)
    core = xarm_core(new)
    core.reset()
    assert core.link.is_real and all(c.kwargs.get("is_real") for c in new.calls if c.name == "get_servo_angle")
    assert new.mode == 6
