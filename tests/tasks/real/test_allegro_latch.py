"""The Allegro hand's stop: an e-stop latched apart from the other faults (never swallowed by an earlier trip),
CAN sends that cannot block the loop, and a trip's zero torque retried and followed by the vendor's servo-off."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest

can = pytest.importorskip("can", reason="python-can is the [real] extra: pip install -e '.[real]' -c constraints.txt")

from tasks.real.allegro import AllegroConfig, AllegroReal  # noqa: E402
from tasks.real.allegro_can import AllegroCAN  # noqa: E402
from tasks.real.fakes import FakeAllegroHand  # noqa: E402
from tasks.real.allegro_protocol import SET_TORQUE, SYSTEM_OFF, SYSTEM_ON, HandFault  # noqa: E402

_CHANNELS = itertools.count()
TIMEOUT_MS = 300.0   # the fake hand is a thread of this process: a loaded machine can miss the hardware's 50 ms
FAST = {"comm_timeout_ms": TIMEOUT_MS, "reset_timeout_s": 5.0}


def _until(predicate, timeout_s=3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.005)
    return predicate()


@pytest.fixture
def rig():
    channel = f"test-allegro-latch-{next(_CHANNELS)}"
    hand = FakeAllegroHand(channel)
    driver = AllegroCAN(channel, "virtual", timeout_ms=TIMEOUT_MS)
    yield hand, driver
    driver.close()
    hand.close()


def test_an_estop_after_another_fault_latches_and_reset_does_not_drive_home(rig):
    """Before: the e-stop after an over-temperature trip was swallowed (the trip returned early), and the next
    reset() cleared the fault and drove the hand home without the operator's word."""
    hand, driver = rig
    core = AllegroReal(AllegroConfig(cameras=(), **FAST), driver=driver)
    core.reset()
    hand.inject("over_temperature")
    assert _until(lambda: driver.fault == "over_temperature")
    offs = hand.received[SYSTEM_OFF]
    core.stop()
    assert driver.estopped and driver.fault == "over_temperature"
    assert _until(lambda: hand.received[SYSTEM_OFF] > offs)   # the stop goes out again, not swallowed
    hand.inject("over_temperature", on=False)
    with pytest.raises(HandFault, match="latched"):
        core.reset()
    with pytest.raises(HandFault, match="latched.*until enable"):
        driver.set_target(np.zeros(16))
    assert not hand.servo_on   # nothing drives the hand while latched
    core.enable()
    assert not driver.estopped and driver.fault is None and _until(lambda: hand.servo_on)
    assert core.reset()["state"].shape == (16,)


def test_a_fault_alone_is_cleared_by_reset_once_the_hand_is_healthy(rig):
    hand, driver = rig
    core = AllegroReal(AllegroConfig(cameras=(), **FAST), driver=driver)
    core.reset()
    hand.inject("comm_fault")
    assert _until(lambda: driver.fault == "comm_fault") and not driver.estopped
    assert _until(lambda: not hand.servo_on)   # the trip's servo-off reached the hand
    hand.inject("comm_fault", on=False)
    core.reset()
    assert driver.fault is None and _until(lambda: hand.servo_on)


class _FullQueueBus:
    """A virtual bus whose transmit queue is full for the next ``full`` torque frames: python-can raises
    ``CanOperationError`` once ``send``'s timeout passes (socketcan: ENOBUFS); every timeout is recorded."""

    def __init__(self, channel):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.full = 0
        self.timeouts = []

    def send(self, msg, timeout=None):
        self.timeouts.append(timeout)
        if self.full and SET_TORQUE <= (msg.arbitration_id >> 2) < SET_TORQUE + 4:
            self.full -= 1
            raise can.CanOperationError("Transmit buffer full")
        self.bus.send(msg, timeout)

    def recv(self, timeout=None):
        return self.bus.recv(timeout)

    def shutdown(self):
        self.bus.shutdown()


def test_a_full_transmit_queue_trips_the_hand_then_zero_torque_is_retried_and_the_servo_switched_off():
    """Before: bus.send had no timeout (a full queue could block the loop), and a trip sent zero torque once."""
    channel = f"test-allegro-txq-{next(_CHANNELS)}"
    hand = FakeAllegroHand(channel)
    bus = _FullQueueBus(channel)
    driver = AllegroCAN(channel, "virtual", bus=bus, timeout_ms=TIMEOUT_MS, send_timeout_ms=5.0)
    try:
        driver.open()
        driver.set_target(driver.joints())
        assert _until(lambda: driver.cycles > 5)
        assert set(bus.timeouts) == {0.005}   # every frame bounded
        offs = hand.received[SYSTEM_OFF]
        bus.full = 2   # the cycle's torque frame fails, then the trip's first zero-torque try
        assert _until(lambda: driver.fault == "can_error")
        assert "Transmit buffer full" in driver.fault_message
        assert _until(lambda: hand.received[SYSTEM_OFF] > offs and not hand.servo_on)
        assert _until(lambda: not hand.pwm.any())   # the retried zero torque arrived
        driver.reset()
        assert driver.fault is None and _until(lambda: hand.servo_on) and hand.received[SYSTEM_ON] >= 2
    finally:
        driver.close()
        hand.close()
        bus.shutdown()


def test_a_send_timeout_out_of_range_is_one_clear_error():
    from mvp_tr.core.errors import UserError

    with pytest.raises(UserError, match="send_timeout_ms=0"):
        AllegroCAN("x", "virtual", send_timeout_ms=0)
