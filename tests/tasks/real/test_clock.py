"""ManualClock, the time the real-robot tests drive: the driver moves it, other threads wake at their
deadlines in order and run until they wait on it again, a stuck thread is an error, not a hang."""

from __future__ import annotations

import threading

import pytest

from tasks.real.loop import ManualClock


def _sleeper(clock: ManualClock, dt: float, n: int, log: list) -> threading.Thread:
    def run():
        for _ in range(n):
            clock.sleep(dt)
            log.append((threading.current_thread().name, clock()))

    return threading.Thread(target=run, daemon=True)


def test_the_driver_moves_time_and_records_its_sleeps():
    clock = ManualClock(start=5.0)
    assert clock() == clock.now() == 5.0
    clock.advance(0.5)
    clock.sleep(0.25)
    clock.sleep(-1.0)  # a negative sleep is no sleep
    assert clock() == 5.75 and clock.sleeps == [0.25, 0.0]
    with pytest.raises(ValueError, match="only moves forward"):
        clock.advance(-0.1)
    assert clock() == 5.75


def test_other_threads_wake_at_their_deadlines_in_order():
    clock, log = ManualClock(), []
    fast, slow = _sleeper(clock, 0.25, 6, log), _sleeper(clock, 0.3125, 3, log)
    fast.name, slow.name = "fast", "slow"
    fast.start()
    slow.start()
    clock.settle(threads=2)
    assert log == []  # nothing runs before the driver moves time
    clock.advance(1.0)
    assert log == [("fast", 100.25), ("slow", 100.3125), ("fast", 100.5), ("slow", 100.625), ("fast", 100.75),
                   ("slow", 100.9375), ("fast", 101.0)]
    assert clock() == 101.0
    clock.advance(0.5)
    fast.join(1.0)
    slow.join(1.0)
    assert log[-2:] == [("fast", 101.25), ("fast", 101.5)] and len(log) == 9
    assert not fast.is_alive() and not slow.is_alive()


def test_wait_returns_when_the_event_is_set_or_the_timeout_passes():
    clock, event, seen = ManualClock(), threading.Event(), []

    def background():
        seen.append(clock.wait(event, 0.5))  # nobody sets it: False at 100.5
        seen.append(clock())
        clock.sleep(0.25)
        event.set()  # at 100.75

    thread = threading.Thread(target=background, daemon=True)
    thread.start()
    clock.settle(threads=1)
    assert clock.wait(event, 10.0) is True  # the driver's wait moves time until the event is set
    assert seen == [False, 100.5] and clock() == 100.75
    thread.join(1.0)
    assert clock.wait(event, 1.0) is True and clock() == 100.75  # already set: no time passes
    assert clock.wait(threading.Event(), 0.125) is False and clock() == 100.875


def test_a_background_wait_ends_when_the_driver_sets_its_event():
    clock, stop, looks = ManualClock(), threading.Event(), []

    def watcher():
        while not clock.wait(stop, 0.125):
            looks.append(clock())

    thread = threading.Thread(target=watcher, daemon=True)
    thread.start()
    clock.settle(threads=1)
    clock.advance(0.5)
    assert looks == [100.125, 100.25, 100.375, 100.5]
    stop.set()  # without moving time
    thread.join(1.0)
    assert not thread.is_alive() and len(looks) == 4


def test_the_driver_waiting_on_an_event_nobody_can_set_is_an_error():
    clock = ManualClock()
    with pytest.raises(RuntimeError, match="no thread on the clock can set"):
        clock.wait(threading.Event())


def test_a_thread_blocked_elsewhere_is_an_error_not_a_hang():
    clock, gate = ManualClock(settle_timeout_s=0.05), threading.Event()

    def stuck():
        clock.sleep(0.125)
        gate.wait(5.0)  # blocks on something the clock does not know

    thread = threading.Thread(target=stuck, name="stuck", daemon=True)
    thread.start()
    clock.settle(threads=1)
    with pytest.raises(RuntimeError, match="stuck.*did not come back"):
        clock.advance(0.25)
    gate.set()
    thread.join(1.0)
    clock.advance(0.25)  # it ended: the clock runs on
    assert clock() == 100.375


def test_settle_waits_for_the_threads_it_is_told_of():
    clock = ManualClock(settle_timeout_s=0.05)
    with pytest.raises(RuntimeError, match="0 of 1 threads wait"):
        clock.settle(threads=1)


def test_only_the_driver_drives_and_release_lets_the_others_go():
    clock, log, errors = ManualClock(), [], []

    def other():
        try:
            clock.advance(1.0)
        except RuntimeError as err:
            errors.append(str(err))

    thread = threading.Thread(target=other)
    thread.start()
    thread.join(1.0)
    assert errors and "only the thread that made the clock" in errors[0]
    sleeper = _sleeper(clock, 10.0, 1, log)
    sleeper.start()
    clock.settle(threads=1)
    with clock:  # leaving releases it
        pass
    sleeper.join(1.0)
    assert not sleeper.is_alive() and log[0][1] == 100.0  # released: returned without time moving
