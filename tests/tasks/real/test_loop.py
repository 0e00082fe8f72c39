"""RateLoop (measured period, overruns, no catch-up, one warning) and Watchdog."""

from __future__ import annotations

import logging
import threading
import time

import pytest

from tasks.real.loop import RateLoop, Watchdog


class FakeClock:
    """A clock the loop's sleep advances; ``work(s)`` is the loop body taking ``s`` seconds."""

    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.now += s

    def work(self, s: float) -> None:
        self.now += s


def test_rate_loop_keeps_the_period_and_measures_it():
    clock = FakeClock()
    loop = RateLoop(0.2, clock=clock, sleep=clock.sleep)
    assert loop.wait() == 0.0  # starts the clock
    for _ in range(10):
        clock.work(0.05)
        assert loop.wait() == pytest.approx(0.2)
    stats = loop.stats()
    assert stats["p50"] == pytest.approx(0.2) and stats["p99"] == pytest.approx(0.2)
    assert stats["overruns"] == 0 and stats["count"] == 10


def test_rate_loop_never_catches_up_after_a_stall_and_warns_once(caplog):
    clock = FakeClock()
    loop = RateLoop(0.2, clock=clock, sleep=clock.sleep)
    loop.wait()
    clock.work(0.05)
    loop.wait()
    with caplog.at_level(logging.WARNING, logger="tasks.real.loop"):
        clock.work(0.65)  # a stall of more than 3 periods
        stalled = loop.wait()
        clock.work(0.45)  # and another overrun
        loop.wait()
        after = []
        for _ in range(3):
            clock.work(0.01)
            after.append(loop.wait())
    assert stalled == pytest.approx(0.65)
    # the periods after the stall are full periods: no shortened ones to make up the lost time
    assert after == pytest.approx([0.2, 0.2, 0.2])
    assert loop.overruns == 2 and loop.stats()["max"] == pytest.approx(0.65)
    warnings = [r for r in caplog.records if "longer than the 0.200 s period" in r.getMessage()]
    assert len(warnings) == 1


def test_rate_loop_restart_and_history():
    clock = FakeClock()
    loop = RateLoop(0.1, history=5, clock=clock, sleep=clock.sleep)
    loop.wait()
    for _ in range(8):
        loop.wait()
    assert len(loop.periods) == 5
    loop.restart()
    clock.work(3.0)  # a pause (a reset) is not a period
    assert loop.wait() == 0.0 and loop.overruns == 0


def test_rate_loop_on_the_real_clock():
    loop = RateLoop(0.02)
    loop.wait()
    for _ in range(10):
        loop.wait()
    stats = loop.stats()
    assert 0.018 <= stats["p50"] <= 0.03


@pytest.mark.parametrize("period", [0, -1, float("nan")])
def test_rate_loop_refuses_a_bad_period(period):
    with pytest.raises(ValueError, match="period_s"):
        RateLoop(period)


def test_watchdog_fires_once_per_silence_and_not_while_kicked():
    hits = []
    dog = Watchdog(0.04, lambda: hits.append(time.monotonic())).start()
    try:
        dog.arm()
        for _ in range(10):  # kicked every 10 ms: never fires
            time.sleep(0.01)
            dog.kick()
        assert hits == []
        time.sleep(0.2)  # one silence: one call
        assert len(hits) == 1
        dog.kick()
        time.sleep(0.15)
        assert len(hits) == 2 and dog.fired == 2
        dog.disarm()
        time.sleep(0.15)
        assert len(hits) == 2
    finally:
        dog.close()


def test_watchdog_survives_a_failing_handler_and_ignores_its_own_kicks():
    calls = []

    def handler():
        calls.append(1)
        dog.kick()  # a hold re-sends a command, whose send kicks: that must not re-arm the lapse
        raise RuntimeError("boom")

    dog = Watchdog(0.03, handler)
    dog.start().arm()
    time.sleep(0.25)
    assert len(calls) == 1
    dog.kick()
    time.sleep(0.15)
    assert len(calls) == 2 and dog._thread.is_alive()
    dog.close()
    assert not any(t.name == "watchdog" and t.is_alive() for t in threading.enumerate())


def test_rate_loop_does_not_shorten_the_next_period_after_an_oversleep():
    clock = FakeClock()
    late = [0.08]

    def sleep(s):  # the OS wakes the loop 80 ms late once
        clock.now += s + (late.pop() if late else 0.0)

    loop = RateLoop(0.2, clock=clock, sleep=sleep)
    loop.wait()
    assert loop.wait() == pytest.approx(0.28)
    clock.work(0.01)
    assert loop.wait() == pytest.approx(0.2) and loop.overruns == 0
