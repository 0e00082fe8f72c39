"""Each guard of the xArm7 core against the SDK fake: each test fails when its guard is removed.

The assertions are on what the fake SDK *received* (``FakeXArmAPI.calls`` / ``commands()``), not on
what the env says it did.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from tasks.real.fakes import FakeRealSense, FakeXArmAPI
from tasks.real.loop import ManualClock
from tasks.real.kinematics import ArmKinematics
from tasks.real.xarm import XArmConfig
from tasks.robots import HOME
from tasks.safety import joint_table
from tests.tasks.real.conftest import call_names, push_past_the_table

MOVING = np.full(8, 0.05)
BIG_BOX = (-1000, 1000, -1000, 1000, -1000, 1500)
MOTION = {"motion_enable", "set_mode", "set_state", "set_servo_angle", "set_servo_angle_j", "set_gripper_position"}


def _fake(**kw) -> FakeXArmAPI:
    return FakeXArmAPI(is_radian=True, **kw)


# ---- joint table from the serial -----------------------------------------------------------------------
@pytest.mark.parametrize("serial, table", [("XS130512345678", "X4_1305"), ("XS849912345678", "X4_1305"),
                                           ("XS130412345678", "X4"), ("XS850012345678", "X4")])
def test_joint_table_comes_from_the_serial(xarm_core, serial, table):
    core = xarm_core(_fake(serial=serial))
    assert core.serial == serial and core.table == table == core.safety.table
    assert np.allclose(core.safety.upper[:7], joint_table(table)[:, 1] - core.config.joint_margin)


@pytest.mark.parametrize("serial", ["XI130012345678", "XF130012345678", "XSab12345678", "XS12", "", None])
def test_an_unknown_serial_is_one_clear_error_before_anything_moves(xarm_core, serial):
    api = _fake(serial=serial)
    with pytest.raises(ValueError, match="not an xArm7 serial"):
        xarm_core(api)
    assert not MOTION & set(call_names(api))


def test_an_explicit_joint_table_must_agree_with_the_serial(xarm_core):
    api = _fake(serial="XS130512345678")
    with pytest.raises(ValueError, match="disagrees with the arm's serial 'XS130512345678'.*X4_1305"):
        xarm_core(api, joint_table="X4")
    assert not MOTION & set(call_names(api))
    assert xarm_core(_fake(serial="XS130512345678"), joint_table="X4_1305").table == "X4_1305"


# ---- the per-step cap and the joint table ----------------------------------------------------------------
@pytest.mark.parametrize("serial", ["XS120300000000", "XS130500000000"])
def test_the_sdk_never_receives_an_over_cap_or_out_of_table_target(xarm_core, serial):
    api = _fake(serial=serial, check_joint_limit=False)  # the env's guard must hold, not the SDK's check
    core = xarm_core(api, workspace_mm=BIG_BOX)
    core.reset()
    cmds = push_past_the_table(core, api.commands, 40, tol=1e-9)
    assert cmds[-1][3] == pytest.approx(core.safety.lower[3])
    pulses = [c.args[0] for c in api.calls if c.name == "set_gripper_position"]
    assert 0 <= min(pulses) and max(pulses) <= 850 and np.abs(np.diff([850, *pulses])).max() <= 0.25 * 850 + 1


# ---- the ramp from the measured pose -----------------------------------------------------------------------
def test_reset_starts_at_the_measured_pose_and_ramps_over_capped_steps(xarm_core):
    start = HOME + np.array([0.5, 0.2, -0.3, -0.3, 0.4, 0.3, -0.6])
    api = _fake(q0=start)
    core = xarm_core(api, ramp_steps=5, ramp_max_delta=0.05, workspace_mm=BIG_BOX)
    core.reset()
    cmds = api.commands()
    assert np.allclose(cmds[0], start, atol=1e-6)  # the first command is the measured pose (libfranka's rule)
    assert np.abs(np.diff(cmds, axis=0)).max() <= 0.05 + 1e-9
    assert len(cmds) - 1 >= math.ceil(0.6 / 0.05)
    assert np.allclose(cmds[-1], core.home[:7]) and np.allclose(core.target, core.home)
    near = _fake(q0=HOME + 0.01)
    xarm_core(near, ramp_steps=5).reset()
    assert len(near.commands()) - 1 >= 5  # even a short way takes ramp_steps steps


# ---- the workspace box and the controller's reduced mode --------------------------------------------------
def test_targets_whose_tcp_leaves_the_box_are_held_and_counted(xarm_core):
    kin = ArmKinematics()
    box = (100, 700, -400, 400, kin.tcp_mm(HOME)[2] - 100, 600)  # ~40 mm per 0.1 rad of J2
    api = _fake()
    core = xarm_core(api, workspace_mm=box)
    core.reset()
    n0, guards = len(api.commands()), []
    down = np.zeros(8)
    down[1] = 0.1  # J2 forward: the TCP goes down
    for _ in range(20):
        info = core.step(down)[4]
        guards += info["guards"]
    cmds = api.commands()[n0:]
    assert min(kin.tcp_mm(c)[2] for c in cmds) >= box[4] - 1e-6
    assert not np.allclose(cmds[0], cmds[-1])  # it moved until the box stopped it
    assert "workspace" in guards and core.safety.counts["workspace"] >= 1 and info["safety_violation"]


def test_setup_configures_the_controllers_reduced_mode_before_anything_moves(xarm_core):
    api = _fake()
    xarm_core(api, workspace_mm=(150, 700, -400, 400, -110, 600), controller_margin_mm=20, reduced_max_joint_speed=0.8)
    names = call_names(api)
    boundary = next(c for c in api.calls if c.name == "set_reduced_tcp_boundary")
    assert boundary.args[0] == [720, 130, 420, -420, 620, -130]  # [x_max, x_min, y_max, y_min, z_max, z_min]
    on = next(c for c in api.calls if c.name == "set_reduced_mode")
    assert on.args == (True,) and names.index("set_reduced_tcp_boundary") < names.index("set_reduced_mode")
    speed = next(c for c in api.calls if c.name == "set_reduced_max_joint_speed")
    assert speed.args == (0.8,) and speed.kwargs == {"is_radian": True}
    assert "set_servo_angle" not in names and "motion_enable" not in names
    # the controller checks its boundary at its own TCP offset: ours (the gripper's 172 mm) is set before it,
    # and fence mode (the safety-boundary switch) is on with reduced mode
    tcp = next(c for c in api.calls if c.name == "set_tcp_offset")
    assert tcp.args[0] == [0, 0, 172.0, 0, 0, 0] and names.index("set_tcp_offset") < names.index("set_reduced_tcp_boundary")
    assert next(c for c in api.calls if c.name == "set_fence_mode").args == (True,)


def test_the_controller_boundary_is_the_backstop(xarm_core):
    kin = ArmKinematics()
    api = _fake()
    core = xarm_core(api, workspace_mm=(100, 700, -400, 400, kin.tcp_mm(HOME)[2] - 30, 600), controller_margin_mm=0)
    core.reset()
    core.workspace.allows = lambda *a: True  # the env's own box check removed: the controller's must stop it
    down = np.zeros(8)
    down[1] = 0.1
    for _ in range(12):
        _, _, terminated, _, info = core.step(down)
        if terminated:
            break
    assert terminated and api.error_code == 35 and "sdk_error 35" in core.guards + info["guards"]


# ---- NaN / inf / shape ------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad, guard", [(np.full(8, np.nan), "nan_action"), (np.array([0, 0, np.inf, 0, 0, 0, 0, 0]), "nan_action"),
                                        (np.zeros(7), "bad_action"), ("go", "bad_action"), (np.zeros((2, 8)), "bad_action")])
def test_a_bad_action_commands_no_motion_holds_and_flags(xarm_core, bad, guard):
    api = _fake()
    core = xarm_core(api)
    core.reset()
    core.step(MOVING)
    target, n0 = core.target.copy(), len(api.commands())
    _, _, _, _, info = core.step(bad)
    held = api.commands()[n0:]
    assert len(held) >= 1 and np.allclose(held, target[:7])  # the hold re-sends the target: nothing moves
    assert np.isfinite(api.commands()).all() and np.array_equal(core.target, target)
    assert guard in info["guards"] and info["safety_violation"]


# ---- stalls, the watchdog, the 5 Hz loop, stale and repeated frames -----------------------------------------
def test_a_policy_stall_holds_and_then_does_not_catch_up(xarm_core):
    clock = ManualClock()
    core = xarm_core(watchdog=False, clock=clock)
    api = core.api
    core.reset()
    core.step(np.zeros(8))
    target, n0 = core.target.copy(), len(api.commands())
    clock.sleep((core.config.stall_periods + 1) * core.config.control_dt)  # the policy takes too long
    info = core.step(np.full(8, 0.1))[4]
    assert "stall" in info["guards"] and np.allclose(api.commands()[n0:], target[:7])
    info = core.step(np.full(8, 0.1))[4]  # on time again: one capped step from the held target, no jump
    assert "stall" not in info["guards"]
    step = np.abs(api.commands()[-1] - target[:7]).max()
    assert 0.05 < step <= core.config.max_delta + 1e-9


def test_the_watchdog_thread_holds_once_when_no_step_comes(xarm_core):
    clock = ManualClock()
    core = xarm_core(clock=clock)
    api = core.api
    timeout = core.config.stall_periods * core.config.control_dt
    core.reset()
    core.step(MOVING)
    clock.settle(threads=2)  # the watchdog and the camera's reader wait on the clock
    t_end, target = clock(), core.target.copy()
    clock.sleep(3 * timeout)
    holds = [c for c in api.calls if c.name == "set_servo_angle" and c.t > t_end]
    assert len(holds) == 1 and np.allclose(holds[0].kwargs["angle"], target[:7])
    look = min(timeout / 4, 0.05)  # the watchdog's look interval
    assert timeout <= holds[0].t - t_end <= timeout + look + 1e-9  # only after stall_periods silent periods
    info = core.step(np.zeros(8))[4]
    assert "watchdog_hold" in info["guards"] and "stall" in info["guards"]


def test_a_stale_frame_holds_instead_of_stepping_the_policy(xarm_core):
    clock = ManualClock()
    rs = FakeRealSense(clock=clock, sleep=clock.sleep)
    core = xarm_core(rs=rs, camera_timeout_s=2.0, clock=clock)
    api = core.api
    core.reset()
    core.step(np.zeros(8))
    rs.stall(0.6)  # frames stop; the camera's own timeout is longer, so the newest frame just ages
    stale_steps = []
    for _ in range(30):  # 1.5 s: through the stall and out of it
        before, n0 = core.target.copy(), len(api.commands())
        info = core.step(MOVING)[4]
        if "stale_frame" in info["guards"]:
            stale_steps.append((api.commands()[n0:], before))
    # frames older than 4 periods of 50 ms: from 0.2 s into the 0.6 s stall to its end, one step per period
    assert 6 <= len(stale_steps) <= 9
    for cmds, before in stale_steps:
        assert np.allclose(cmds, before[:7])  # held, the policy's action not applied
    assert "stale_frame" not in info["guards"] and not np.allclose(core.target, before)  # fresh frames: moving again


def test_a_repeated_frame_holds(xarm_core):
    rs = FakeRealSense()
    api = _fake()
    core = xarm_core(api, rs=rs)
    core.reset()
    core.step(np.zeros(8))
    rs.repeat(100_000)  # the camera keeps delivering the same frame number
    for _ in range(5):  # the observation before the repeat may still carry a new frame
        if "repeated_frame" in core.step(MOVING)[4]["guards"]:
            break
    target = core.target.copy()
    guards = [core.step(MOVING)[4]["guards"] for _ in range(3)]
    assert all("repeated_frame" in g for g in guards) and np.allclose(core.target, target)  # held each time
    rs._repeat = 0
    for _ in range(3):
        info = core.step(MOVING)[4]
    assert "repeated_frame" not in info["guards"] and not np.allclose(core.target, target)


def test_a_camera_past_its_reconnects_ends_the_episode(xarm_core):
    rs = FakeRealSense()
    api = _fake()
    core = xarm_core(api, rs=rs, camera_timeout_s=0.05, reconnect_attempts=1)
    core.reset()
    rs.unplug()
    camera = core.cameras["wrist"]
    deadline = time.monotonic() + 3
    while camera.error is None and time.monotonic() < deadline:
        core.step(np.zeros(8))
    n0 = len(api.commands())
    _, _, terminated, _, info = core.step(MOVING)
    assert terminated and "camera_error" in core.guards + info["guards"]
    core.step(MOVING)
    assert len(api.commands()) == n0


def test_a_190_ms_sdk_stall_keeps_5_hz_without_catch_up(xarm_core):
    clock = ManualClock()
    core = xarm_core(control_dt=0.2, clock=clock)
    api = core.api
    core.reset()
    core.step(np.zeros(8))
    n_before = len(core.loop.periods)
    api.stall_next(0.19, "set_servo_angle")  # xArm-Python-SDK#154
    for _ in range(4):
        core.step(np.full(8, 0.1))
    periods = core.loop.periods[n_before:]
    assert periods == pytest.approx([0.2] * 4) and core.loop.overruns == 0  # none shortened to make up for the stall
    assert np.abs(np.diff(api.commands(), axis=0)).max() <= 0.1 + 1e-9


def test_the_default_loop_is_5_hz_and_holds_on_a_stall(xarm_core):
    defaults = XArmConfig()
    assert (defaults.control_dt, defaults.stall_periods, defaults.frame_max_age_periods) == (0.2, 2.0, 2.0)
    clock = ManualClock()
    core = xarm_core(control_dt=0.2, stall_periods=2.0, frame_max_age_periods=2.0, clock=clock)
    api = core.api
    assert core.loop.period_s == 0.2
    core.reset()
    for _ in range(5):
        core.step(np.zeros(8))
    stats = core.loop.stats()
    # on the driven clock every period is exactly 200 ms (the wall-time p99 is benchmarks/real_loop.py's)
    assert stats["count"] >= 5 and stats["p50"] == pytest.approx(0.2) and stats["max"] == pytest.approx(0.2)
    target, n0 = core.target.copy(), len(api.commands())
    clock.sleep(0.45)  # > 2 periods of 200 ms
    assert "stall" in core.step(MOVING)[4]["guards"] and np.allclose(api.commands()[n0:], target[:7])


# ---- SDK errors, API codes, lost connection, e-stop -------------------------------------------------------
@pytest.mark.parametrize("notify", [True, False], ids=["callback", "polled"])
@pytest.mark.parametrize("code", [1, 2, 3, 22, 23, 24, 30, 31, 35])
def test_a_controller_error_ends_the_episode_and_refuses_motion(xarm_core, code, notify):
    """The error latches like the e-stop: ``reset()`` refuses naming the code (it used to clear it and re-enable
    silently), only ``enable()`` clears it."""
    api = _fake()
    core = xarm_core(api)
    core.reset()
    core.step(MOVING)
    api.inject_error(code, notify=notify)  # notify=False: seen in error_code before the report thread's callback
    n0 = len(api.commands())
    _, _, terminated, _, info = core.step(MOVING)
    assert terminated and f"sdk_error {code}" in info["guards"] and info["safety_violation"]
    _, _, terminated, _, info = core.step(MOVING)
    assert terminated and "motion_refused" in info["guards"]
    assert len(api.commands()) == n0
    with pytest.raises(RuntimeError, match=rf"controller error {code} \(.+\) is latched.+call enable\(\) before reset"):
        core.reset()
    assert len(api.commands()) == n0 and core.latched.startswith(f"controller error {code} ")
    core.enable()  # the explicit re-enable clears it
    core.reset()  # re-enabled: ramps from the measured pose
    assert api.error_code == 0 and not core.safety.episode_flagged and core.latched is None
    _, _, terminated, _, _ = core.step(MOVING)
    assert not terminated and len(api.commands()) > n0


def test_the_sdk_error_callback_latches_the_fault_at_once(xarm_core):
    api = _fake()
    core = xarm_core(api)
    core.reset()
    api.inject_error(31)  # between two steps, from the SDK's report thread
    assert core.link.fault == "sdk_error 31" and not core.hold()
    assert not core.watchdog.armed  # the watchdog does not re-send either


def test_an_error_that_cannot_be_cleared_blocks_the_reset(xarm_core):
    api = _fake()
    core = xarm_core(api, enable_timeout_s=0.2)
    core.reset()
    api.inject_error(1, latched=True)  # the E-stop button is still pressed
    assert core.step(MOVING)[2]
    with pytest.raises(RuntimeError, match=r"controller error 1 \(emergency stop button pushed\) is latched"):
        core.reset()
    with pytest.raises(RuntimeError, match=r"did not become ready.*error 1 \(emergency stop button pushed\)"):
        core.enable()
    assert core.latched.startswith("controller error 1 ")  # a failed enable keeps the latch
    with pytest.raises(RuntimeError, match="is latched"):
        core.reset()


@pytest.mark.parametrize("code", [-8, -2, 1, 9])
def test_a_nonzero_api_code_of_a_motion_call_aborts(xarm_core, code):
    api = _fake()
    core = xarm_core(api)
    core.reset()
    api.fail_next("set_servo_angle", code)
    _, _, terminated, _, info = core.step(MOVING)
    assert terminated and f"sdk_error api={code}" in info["guards"]
    n0 = len(api.commands())
    assert core.step(MOVING)[2] and len(api.commands()) == n0


def test_a_lost_connection_ends_the_episode_with_a_clear_error(xarm_core):
    api = _fake()
    core = xarm_core(api)
    core.reset()
    core.step(MOVING)
    api.drop_connection()
    t_drop = time.monotonic()
    _, _, terminated, _, info = core.step(MOVING)
    assert terminated and "disconnected" in info["guards"]
    assert not {"set_servo_angle", "set_servo_angle_j"} & set(call_names(api, t_drop))  # not even attempted on a dead link
    with pytest.raises(ConnectionError, match="lost the connection"):
        core.reset()


def test_estop_stops_at_once_and_latches_until_enable(xarm_core):
    clock = ManualClock()
    core = xarm_core(clock=clock)
    api = core.api
    core.reset()
    core.step(MOVING)
    t0 = clock()
    core.stop()
    stop = next(c for c in api.calls if c.name == "emergency_stop")
    assert stop.t == t0 and api.state == 4 and "estop" in core._guards._events  # no wait on the way (wall time: below)
    n0 = len(api.commands())
    for _ in range(3):
        _, _, terminated, _, info = core.step(MOVING)
        assert terminated and info["safety_violation"]
    clock.settle(threads=2)
    clock.sleep(4 * core.config.stall_periods * core.config.control_dt)  # nor does the watchdog re-send
    assert len(api.commands()) == n0 and core.watchdog.fired == 0
    for call in (core.reset, lambda: core.set_teaching(True)):
        with pytest.raises(RuntimeError, match="e-stop is latched"):
            call()
    measured = api.joints
    core.enable()  # the explicit re-enable: its first command is the measured pose
    assert np.allclose(api.commands()[n0], measured, atol=1e-5)
    core.reset()
    assert not core.step(MOVING)[2]


def test_estop_is_not_delayed_by_a_stalled_sdk_call(xarm_core):
    api = _fake()
    core = xarm_core(api)
    core.reset()
    api.stall_next(0.4, "set_servo_angle")
    stepping = threading.Thread(target=core.step, args=(MOVING,))
    stepping.start()
    time.sleep(0.05)  # the step is inside the stalled call
    t0 = time.monotonic()
    core.stop()
    stop = next(c for c in api.calls if c.name == "emergency_stop")
    stepping.join()
    assert stop.t - t0 < 0.01  # not after the 0.4 s call


# ---- mode and state -------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode, state", [(0, 0), (1, 0), (2, 0), (6, 3), (6, 4)])
def test_servo_commands_only_in_mode_6_and_a_ready_state(xarm_core, mode, state):
    """Mode 1 is refused too: its targets would run at the full speed at once (the env used to move in mode 1)."""
    api = _fake()
    core = xarm_core(api)
    core.reset()
    api.set_mode(mode)  # someone switched the arm (pendant, UFACTORY Studio)
    api.set_state(state)
    n0 = len(api.commands())
    _, _, terminated, _, info = core.step(MOVING)
    assert len(api.commands()) == n0 and terminated
    assert any(g.startswith("not_ready") for g in info["guards"])


# ---- kinesthetic teaching and the absolute command path ---------------------------------------------------
def test_teaching_commands_nothing_and_records_the_measured_change(xarm_core):
    clock = ManualClock()
    core = xarm_core(clock=clock)
    api = core.api
    core.reset()
    core.set_teaching(True)
    assert api.mode == 2 and call_names(api)[-2:] == ["set_mode", "set_state"]
    n0, moved = len(api.commands()), np.array([0.1, -0.05, 0.0, 0.1, 0.0, 0.0, 0.0])
    api.move_by_hand(api.joints + moved)
    _, _, terminated, _, info = core.step(np.full(8, 0.1))  # the joint deltas are not commanded
    assert not terminated and len(api.commands()) == n0
    assert np.allclose(info["action"][:7], moved, atol=1e-4) and api.gripper_target < 850  # the gripper follows
    clock.settle(threads=2)
    clock.sleep(4 * core.config.stall_periods * core.config.control_dt)  # no watchdog holds in manual mode
    assert len(api.commands()) == n0 and core.watchdog.fired == 0
    held = api.joints
    core.set_teaching(False)  # mode 6 again from where the operator left the arm: no jump
    assert api.mode == 6 and np.allclose(api.commands()[n0], held, atol=1e-5)
    assert not core.step(np.zeros(8))[2]


def test_teaching_after_an_estop_moves_nothing_not_even_the_gripper(xarm_core):
    api = _fake()
    core = xarm_core(api)
    core.reset()
    core.set_teaching(True)
    core.stop()
    t_stop = next(c.t for c in api.calls if c.name == "emergency_stop")
    action = np.zeros(8)
    action[7] = 0.25
    core.step(action)
    assert not [c for c in api.calls if c.t >= t_stop and c.name in ("set_gripper_position", "set_servo_angle", "set_servo_angle_j")]


def test_teaching_a_controller_error_still_ends_the_episode(xarm_core):
    api = _fake()
    core = xarm_core(api)
    core.reset()
    core.set_teaching(True)
    api.inject_error(31, notify=False)  # no callback: only the per-step poll can see it
    n = len([c for c in api.calls if c.name == "set_gripper_position"])
    action = np.zeros(8)
    action[7] = 0.25
    _, _, terminated, _, info = core.step(action)
    assert terminated and "sdk_error 31" in info["guards"]
    assert len([c for c in api.calls if c.name == "set_gripper_position"]) == n  # the gripper did not follow


def test_command_goes_through_the_same_guards(xarm_core):
    api = _fake()
    core = xarm_core(api)
    core.reset()
    far = core.target.copy()
    far[0] += 1.0
    got = core.command(far)
    assert got[0] - core.home[0] == pytest.approx(0.1) and "delta_clipped" in core.guards
    assert np.allclose(api.commands()[-1], got[:7])
    n0 = len(api.commands())
    core.command(np.full(8, np.nan))
    assert "nan_action" in core.guards and np.allclose(api.commands()[n0:], got[:7])


def test_a_fault_while_teaching_ends_the_episode_and_latches_until_enable(xarm_core):
    """A controller error while teaching latches too (reset() used to clear it silently and go back to manual mode):
    reset() and set_teaching(True) refuse naming it; enable() clears it, then teaching again."""
    api = _fake()
    core = xarm_core(api)
    core.reset()
    core.set_teaching(True)
    api.inject_error(31)
    assert core.step(np.zeros(8))[2]
    for call in (core.reset, lambda: core.set_teaching(True)):
        with pytest.raises(RuntimeError, match=r"controller error 31 \(collision caused abnormal current\) is latched"):
            call()
    assert api.error_code == 31
    core.enable()
    core.set_teaching(True)
    core.reset()  # teaching: nothing commanded
    assert api.error_code == 0 and api.mode == 2 and not core.step(np.zeros(8))[2]
