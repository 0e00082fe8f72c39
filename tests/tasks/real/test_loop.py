"""RateLoop (measured period, overruns, no catch-up, one warning) and Watchdog, on a ManualClock the
test drives (order and counts, not wall time); one real-time test of each, marked slow.

The durations are binary fractions (1/4, 1/8, 1/32 s) so that sums of them are exact and a
boundary (a body that ends on the deadline, a silence of exactly the timeout) is that boundary."""

from __future__ import annotations

import logging
import threading
import time

import pytest

from tasks.real.loop import ManualClock, RateLoop, Watchdog


def _loop(period: float, **kw) -> tuple[RateLoop, ManualClock]:
    clock = ManualClock()
    return RateLoop(period, clock=clock, sleep=clock.sleep, **kw), clock


def test_rate_loop_keeps_the_period_and_measures_it():
    loop, clock = _loop(0.25)
    assert loop.wait() == 0.0 and clock.sleeps == []  # starts the clock
    for _ in range(10):
        clock.advance(0.0625)  # the body
        assert loop.wait() == 0.25
    assert clock.sleeps == [0.1875] * 10  # one sleep per period, for what the body left
    assert clock() == 100.0 + 10 * 0.25  # on the phase of the first call: no drift
    stats = loop.stats()
    assert stats["p50"] == stats["p99"] == stats["max"] == 0.25
    assert stats["overruns"] == 0 and stats["count"] == 10


def test_a_body_that_ends_on_the_deadline_is_on_time_and_one_past_it_is_an_overrun():
    loop, clock = _loop(0.25)
    loop.wait()
    clock.advance(0.25)  # exactly the period
    assert loop.wait() == 0.25 and loop.overruns == 0 and clock.sleeps == []
    clock.advance(0.25 + 2 ** -20)  # just past it
    assert loop.wait() == 0.25 + 2 ** -20 and loop.overruns == 1


def test_overruns_are_counted_one_per_late_period():
    loop, clock = _loop(0.25)
    loop.wait()
    bodies = [0.125, 0.375, 0.125, 0.5, 0.75, 0.125, 0.25, 0.3125, 0.0, 0.125]
    periods = []
    for body in bodies:
        clock.advance(body)
        periods.append(loop.wait())
    assert periods == [max(b, 0.25) for b in bodies]  # late periods start from now: nothing is made up
    assert loop.overruns == sum(b > 0.25 for b in bodies) == 4
    assert loop.stats()["count"] == len(bodies) and loop.stats()["max"] == 0.75


def test_rate_loop_never_catches_up_after_a_stall_and_warns_once(caplog):
    loop, clock = _loop(0.25)
    loop.wait()
    clock.advance(0.0625)
    loop.wait()
    with caplog.at_level(logging.WARNING, logger="tasks.real.loop"):
        clock.advance(0.8125)  # a stall of more than 3 periods
        stalled = loop.wait()
        t_stalled = clock()
        clock.advance(0.5)  # and another overrun
        loop.wait()
        after = []
        for _ in range(3):
            clock.advance(0.015625)
            after.append(loop.wait())
    assert stalled == 0.8125
    # the periods after the stall are full periods: no shortened ones to make up the lost time
    assert after == [0.25, 0.25, 0.25] and clock() == t_stalled + 0.5 + 3 * 0.25
    assert loop.overruns == 2 and loop.stats()["max"] == 0.8125
    warnings = [r for r in caplog.records if "longer than the 0.250 s period" in r.getMessage()]
    assert len(warnings) == 1


def test_rate_loop_restart_and_history():
    loop, clock = _loop(0.125, history=5)
    loop.wait()
    for _ in range(8):
        loop.wait()
    assert len(loop.periods) == 5 and clock() == 100.0 + 8 * 0.125
    loop.restart()
    clock.advance(3.0)  # a pause (a reset) is not a period
    assert loop.wait() == 0.0 and loop.overruns == 0 and len(loop.periods) == 5
    assert loop.wait() == 0.125  # and the next period is a whole one from the restart


def test_rate_loop_does_not_shorten_the_next_period_after_an_oversleep():
    clock = ManualClock()
    late = [0.125]

    def sleep(s):  # the OS wakes the loop 125 ms late once
        clock.advance(s + (late.pop() if late else 0.0))

    loop = RateLoop(0.25, clock=clock, sleep=sleep)
    loop.wait()
    assert loop.wait() == 0.375
    clock.advance(0.015625)
    assert loop.wait() == 0.25 and loop.overruns == 0


def test_rate_loop_sleeps_again_when_the_sleep_wakes_early():
    clock = ManualClock()
    sleeps = []

    def sleep(s):  # wakes after half of what was asked
        sleeps.append(s)
        clock.advance(s / 2)

    loop = RateLoop(0.25, clock=clock, sleep=sleep)
    loop.wait()
    assert loop.wait() == 0.25 and sleeps[:3] == [0.25, 0.125, 0.0625]


@pytest.mark.slow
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


# ---- the watchdog ------------------------------------------------------------------------------------------
def test_watchdog_fires_once_per_silence_and_not_while_kicked():
    clock, hits = ManualClock(), []
    dog = Watchdog(0.125, lambda: hits.append(clock()), clock=clock)  # checked by the test: no thread
    dog.arm()
    for _ in range(10):  # kicked every 1/16 s: never fires
        clock.advance(0.0625)
        dog.kick()
        assert not dog.check()
    assert hits == []
    t_kick = clock()
    clock.advance(0.125)  # a silence of exactly the timeout is not yet a lapse
    assert not dog.check()
    clock.advance(2 ** -20)
    assert dog.check() and hits == [t_kick + 0.125 + 2 ** -20]
    clock.advance(1.0)  # one silence: one call, however long
    assert not dog.check() and not dog.check() and len(hits) == 1
    dog.kick()
    clock.advance(0.25)
    assert dog.check() and len(hits) == 2 and dog.fired == 2
    dog.kick()
    dog.disarm()
    clock.advance(1.0)
    assert not dog.check() and len(hits) == 2
    dog.arm()  # arming kicks: it never fires at once
    assert not dog.check()


def test_watchdog_survives_a_failing_handler_and_ignores_its_own_kicks(caplog):
    clock, calls = ManualClock(), []

    def handler():
        calls.append(clock())
        dog.kick()  # a hold re-sends a command, whose send kicks: that must not re-arm the lapse
        raise RuntimeError("boom")

    dog = Watchdog(0.125, handler, clock=clock)
    dog.arm()
    clock.advance(0.25)
    with caplog.at_level(logging.ERROR, logger="tasks.real.loop"):
        assert dog.check()  # the handler's exception is logged, not raised
    assert [r.getMessage() for r in caplog.records] == ["watchdog handler failed"]
    clock.advance(0.25)
    assert not dog.check() and calls == [100.25]  # its own kick did not end the silence
    dog.kick()  # a kick from the loop does
    clock.advance(0.25)
    assert dog.check() and calls == [100.25, 100.75]


def test_the_watchdog_thread_on_the_driven_clock_fires_at_its_first_look_after_the_timeout():
    clock, hits = ManualClock(), []
    dog = Watchdog(0.125, lambda: hits.append((clock(), threading.current_thread().name)), clock=clock,
                   wait=clock.wait, name="dog").start()
    try:
        clock.settle(threads=1)  # it looks every 1/32 s from t = 100
        dog.arm()
        for _ in range(8):  # kicked every 1/16 s: never fires
            clock.advance(0.0625)
            dog.kick()
        assert hits == [] and clock() == 100.5
        clock.advance(1.0)  # silent from 100.5: looks at 100.625 (exactly the timeout, not yet), fires at 100.65625
        assert hits == [(100.65625, "dog")] and dog.fired == 1
        dog.kick()
        clock.advance(0.03125)
        dog.disarm()
        clock.advance(1.0)
        assert len(hits) == 1
    finally:
        dog.close()
    assert not dog._thread.is_alive()  # close() ends the thread although the clock stood still


@pytest.mark.slow
def test_watchdog_fires_on_the_real_clock_and_its_thread_ends_on_close():
    hits = []
    dog = Watchdog(0.04, lambda: hits.append(time.monotonic())).start()
    try:
        dog.arm()
        for _ in range(10):  # kicked every 10 ms: never fires
            time.sleep(0.01)
            dog.kick()
        assert hits == []
        t_kick = time.monotonic()
        dog.kick()
        time.sleep(0.2)  # one silence: one call, within the timeout and a look (10 ms) of the kick
        assert len(hits) == 1 and 0.04 <= hits[0] - t_kick < 0.15
    finally:
        dog.close()
    assert not any(t.name == "watchdog" and t.is_alive() for t in threading.enumerate())
