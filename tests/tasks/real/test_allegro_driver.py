"""The Allegro hand CAN driver against the fake hand on python-can's virtual bus: the vendor
protocol's encoding, the PWM clamp, the joint-limit clip, the PD position loop, and every trip
(over-temperature bit, internal-communication-fault bit, silence, CAN error, e-stop) -> zero torque."""

from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest

pytest.importorskip("can", reason="python-can is the [real] extra: pip install -e '.[real]' -c constraints.txt")

from tasks.real.allegro_can import AllegroCAN  # noqa: E402
from tasks.real.fakes import FakeAllegroHand  # noqa: E402
from tasks.real.allegro_protocol import (FINGER_POSE, HAND_INFO, SET_PERIOD, SET_TORQUE, SYSTEM_ON,  # noqa: E402
                                         HandFault, HandInfo, allegro_limits, command_of, frame_id, pwm_limits,
                                         torque_to_pwm)
from tasks.sim.hand import HAND_HOME  # noqa: E402

_CHANNELS = itertools.count()
V4_LIMITS = [375, 675, 450, 285] * 3 + [525, 405, 270, 270]
# the fake hand is a thread of this process: on a loaded machine it can miss 50 ms (the hardware default)
TIMEOUT_MS = 300.0


def _wait(predicate, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


@pytest.fixture
def channel():
    return f"test-allegro-{next(_CHANNELS)}"


@pytest.fixture
def hand(channel):
    fake = FakeAllegroHand(channel)
    yield fake
    fake.close()


@pytest.fixture
def driver(hand, channel):
    drv = AllegroCAN(channel, "virtual", timeout_ms=TIMEOUT_MS)
    drv.open()
    yield drv
    drv.close()


def _frames_since(hand, t0):
    return [(t, f, pwm) for t, f, pwm in list(hand.torque_frames) if t > t0]


def test_protocol_facts_of_the_vendor_driver():
    # candef.h ids on the wire shifted by 2 (pcan.cpp); 333.3 deg over the int16 range (AllegroHandDrv.cpp)
    assert [frame_id(c) for c in (SYSTEM_ON, SET_TORQUE + 3, FINGER_POSE, HAND_INFO, SET_PERIOD)] == [
        0x100, 0x18C, 0x080, 0x200, 0x204]
    assert command_of(0x18C | 0x3) == SET_TORQUE + 3
    assert pwm_limits(4).tolist() == V4_LIMITS
    assert pwm_limits(3).max() <= 800 and pwm_limits(3)[1] == 675
    info = HandInfo(0x0400, 0x0101, True, 41, 0x07)
    back = HandInfo.from_bytes(info.to_bytes())
    assert back == info and back.major == 4 and back.servo_on and back.over_temperature and back.comm_fault
    # (short) cast truncates toward zero; values past the clamp saturate
    assert torque_to_pwm([0.0101] + [-0.0101] + [0.0] * 14, pwm_limits())[:2].tolist() == [12, -12]
    with pytest.raises(ValueError, match="16 finite"):
        torque_to_pwm([math.nan] * 16, pwm_limits())


def test_open_handshake_and_joint_read(hand, driver):
    # vendor order: servo off, info, serial, period 3 ms, servo on; then positions stream
    assert hand.period_s == pytest.approx(0.003) and hand.servo_on
    assert driver.hand_info().major == 4 and driver.serial == "A080R" and driver.tau_to_pwm == 1200.0
    q = driver.read_joints()
    assert q.shape == (16,) and np.abs(q - hand.q).max() < 1e-3
    assert np.abs(q - HAND_HOME).max() < 1e-3


def test_torque_clamp_sent_pwm_never_exceeds_the_per_joint_limit(hand, driver):
    limits = np.array(V4_LIMITS)
    for sign in (1.0, -1.0):
        t0 = time.monotonic()
        sent = driver.command_torque(np.full(16, sign * 50.0))  # 60000 PWM asked on every joint
        assert np.array_equal(sent, sign * limits)
        assert _wait(lambda: len(_frames_since(hand, t0)) >= 40)
        frames = _frames_since(hand, t0)
        per_joint = np.zeros(16)
        for _, f, pwm in frames:
            per_joint[4 * f:4 * f + 4] = np.maximum(per_joint[4 * f:4 * f + 4], np.abs(pwm))
        assert np.array_equal(per_joint, limits)  # reached the limit and never passed it
        # the PD path goes through the same clamp: a target far off saturates, never more
        driver.set_target(HAND_HOME)
    driver.command_torque(np.zeros(16))


def test_driver_clips_targets_to_the_allegro_joint_limits(hand, driver):
    layer = allegro_limits()
    goal = driver.set_target(layer.upper + 1.0)
    assert np.array_equal(goal, layer.upper) and np.array_equal(driver.goal, layer.upper)
    assert _wait(lambda: np.abs(hand.q - layer.upper).max() < 0.01, 5.0)
    assert (hand.q <= layer.upper + 0.01).all()
    goal = driver.set_target(layer.lower - 1.0)
    assert np.array_equal(goal, layer.lower)


def test_nan_or_misshaped_commands_are_refused_and_change_nothing(hand, driver):
    goal = driver.set_target(HAND_HOME + 0.05)
    assert _wait(lambda: np.abs(hand.q - goal).max() < 0.005 and np.abs(hand.qd).max() < 0.01, 3.0)
    for bad in ([math.nan] * 16, np.zeros(15), [math.inf] + [0.0] * 15):
        with pytest.raises(ValueError):
            driver.set_target(bad)
        with pytest.raises(ValueError):
            driver.command_torque(bad)
    assert np.array_equal(driver.goal, goal)
    time.sleep(0.1)
    assert np.abs(hand.q - goal).max() < 0.005 and np.isfinite(hand.pwm).all()  # still holding the same goal


@pytest.mark.parametrize("poll", [False, True])
def test_position_loop_converges_on_the_fake_hand(hand, channel, poll):
    goal = allegro_limits().clip_target(HAND_HOME + np.linspace(-0.3, 0.4, 16))
    with AllegroCAN(channel, "virtual", poll=poll, max_speed=1.0, timeout_ms=TIMEOUT_MS) as drv:
        if poll:  # no stream: positions come as answers to RTR requests
            assert hand.period_s == 0.0
        drv.set_target(goal)
        assert _wait(lambda: np.abs(hand.q - goal).max() < 0.01, 5.0), np.abs(hand.q - goal).max()
        assert np.abs(drv.joints() - hand.q).max() < 0.005
    assert hand.received[FINGER_POSE] > (10 if poll else -1)


def test_nothing_is_written_before_all_four_fingers_reported(hand, channel):
    hand.lost_fingers = {3}  # the thumb never reports
    drv = AllegroCAN(channel, "virtual", open_timeout_s=0.3)
    with pytest.raises(HandFault, match="comm_timeout"):
        drv.open()
    # only the stop's zero torque (trip + close), never a command computed from three fingers
    assert len(hand.torque_frames) <= 8 and all(pwm == (0, 0, 0, 0) for _, _, pwm in hand.torque_frames)
    hand.lost_fingers = set()
    with AllegroCAN(channel, "virtual", timeout_ms=TIMEOUT_MS) as drv:
        drv.set_target(HAND_HOME + 0.2)
        assert _wait(lambda: any(pwm != (0, 0, 0, 0) for _, _, pwm in hand.torque_frames))
        hand.lost_fingers = {2}  # mid-run: the ring finger goes quiet -> writing stops at once
        t_lost = time.monotonic()
        time.sleep(0.06)
        late = [pwm for t, _, pwm in _frames_since(hand, t_lost + 0.015)]
        assert drv.fault is None and late == []
        # the hand info still answers: only the joint-report timeout catches a lost finger
        assert _wait(lambda: drv.fault is not None, 1.0)
        assert drv.fault == "comm_timeout" and "joint report" in drv.fault_message


@pytest.mark.parametrize("injection, kind", [("over_temperature", "over_temperature"), ("comm_fault", "comm_fault"),
                                             ("silence", "comm_timeout"), ("no_info", "comm_timeout")])
def test_a_fault_trips_to_zero_torque_and_refuses_commands_until_reset(hand, driver, injection, kind):
    driver.set_target(HAND_HOME + 0.3)
    assert _wait(lambda: np.abs(hand.pwm).max() > 0)
    hand.inject(injection)
    assert _wait(lambda: driver.fault is not None, 1.0)
    assert driver.fault == kind
    assert _wait(lambda: not hand.pwm.any(), 0.5)  # zero torque reached the hand
    with pytest.raises(HandFault, match=kind):
        driver.set_target(HAND_HOME)
    with pytest.raises(HandFault):
        driver.command_torque(np.zeros(16))
    with pytest.raises(HandFault):  # still faulty: the trip stays
        driver.reset(timeout_s=0.3)
    assert driver.fault == kind
    q = hand.q.copy()
    time.sleep(0.1)
    assert not hand.pwm.any() and np.abs(hand.q - q).max() < 0.05  # limp, no command reaches it
    hand.inject(injection, False)
    driver.reset()
    assert driver.fault is None
    assert np.abs(driver.goal - driver.joints()).max() < 0.01  # resumes holding where it is, not the old goal
    driver.set_target(HAND_HOME)


def test_the_hand_info_is_polled_and_its_temperature_reported(hand, driver):
    n = hand.received[HAND_INFO]
    assert _wait(lambda: hand.received[HAND_INFO] >= n + 2, 1.0)  # every info_period_s (0.1 s)
    hand.temperature_c = 47
    assert _wait(lambda: driver.hand_info().temperature_c == 47, 1.0)
    assert driver.fault is None


def test_garbage_frames_are_ignored_and_counted(hand, driver):
    hand.inject("garbage")
    goal = driver.set_target(HAND_HOME + 0.1)
    assert _wait(lambda: driver.bad_frames > 20, 2.0)
    assert _wait(lambda: np.abs(hand.q - goal).max() < 0.01, 5.0)
    # a misparsed garbage frame would read ~2.9 rad (0x7f7f counts); a moving hand lags a report by <= 0.02
    assert driver.fault is None and np.abs(driver.joints() - hand.q).max() < 0.05


def test_estop_and_a_can_error_trip(hand, driver):
    driver.stop()
    assert driver.fault == "estop" and _wait(lambda: not hand.pwm.any())
    with pytest.raises(HandFault, match="latched"):
        driver.reset()   # the e-stop waits for the operator's enable()
    driver.enable()
    driver._bus.shutdown()  # the interface goes away under the driver
    assert _wait(lambda: driver.fault == "can_error", 1.0)


def test_open_without_a_hand_or_on_a_faulty_one_fails_with_one_clear_error(channel):
    drv = AllegroCAN(channel, "virtual", open_timeout_s=0.2)
    with pytest.raises(HandFault, match="comm_timeout.*powered"):
        drv.open()
    with pytest.raises(HandFault, match="can_error: cannot open socketcan 'nocan7'.*ip link set"):
        AllegroCAN("nocan7").open()  # no such interface here (or no SocketCAN at all)
    hand = FakeAllegroHand(channel)
    hand.inject("over_temperature")
    try:
        with pytest.raises(HandFault, match="over_temperature"):
            AllegroCAN(channel, "virtual").open()
        assert all(pwm == (0, 0, 0, 0) for _, _, pwm in hand.torque_frames)
    finally:
        hand.close()


def test_bad_settings_are_user_errors():
    with pytest.raises(ValueError, match="period_ms"):
        AllegroCAN("x", "virtual", period_ms=0.1)
    with pytest.raises(ValueError, match="kp"):
        AllegroCAN("x", "virtual", kp=[-1.0] * 16)
