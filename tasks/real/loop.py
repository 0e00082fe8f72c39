"""Pacing a real-robot control loop: :class:`RateLoop` (a fixed period that measures itself),
:class:`Watchdog` (a thread that acts when the loop stops coming back), and :class:`ManualClock`
(time a test drives, for both and for the camera).

A real loop cannot rely on its body fitting the period: a policy can stall, the xArm SDK has
occasional ~190 ms call stalls (xArm-Python-SDK#154), a camera can time out. :class:`RateLoop`
sleeps to the next deadline, records each period it actually ran, counts overruns and warns once
when the body does not fit; after an overrun it starts the next period *from now* — it never
shortens later periods to catch up (a catch-up would command in a burst what should have been
spread over time; ``docs/reliability.md``, the 5 Hz loop under SDK stalls).

Everything here that reads or spends time takes it from an injected clock (``time.monotonic`` and
``time.sleep`` / ``Event.wait`` by default); tests pass a :class:`ManualClock` and assert order and
counts instead of wall time (``docs/testing.md``).

Example:
    >>> loop = RateLoop(0.01)
    >>> for _ in range(5):
    ...     _ = loop.wait()
    >>> loop.stats()["count"]
    4
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Callable

import numpy as np

__all__ = ["ManualClock", "RealTime", "REAL_TIME", "RateLoop", "Watchdog"]

log = logging.getLogger(__name__)


class RateLoop:
    """Paces a loop to ``period_s`` and measures the period it actually keeps.

    The first :meth:`wait` (and the first after :meth:`restart`) starts the clock and returns 0.
    Each later call sleeps until ``period_s`` after the previous deadline; when the body already
    took longer than that (past the deadline; a body that ends on it is on time), it does not sleep,
    counts an overrun, warns once, and the next deadline is ``period_s`` from now (no catch-up;
    likewise after a sleep that woke > 10 % late).

    Args:
        period_s: the period (0.2 s = 5 Hz).
        history: how many measured periods :attr:`periods` keeps (the oldest are dropped).
        clock, sleep: time source and sleep (``time.monotonic`` / ``time.sleep``; tests pass a
            :class:`ManualClock` and its ``sleep``).

    Attributes:
        periods: list of measured periods (s), oldest first.
        overruns: how many periods ran longer than ``period_s``.

    Example:
        >>> loop = RateLoop(0.2)
        >>> loop.wait()
        0.0
    """

    def __init__(self, period_s: float, *, history: int = 100_000, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        if not (isinstance(period_s, (int, float)) and 0.0 < period_s <= 60.0):
            raise ValueError(f"period_s={period_s!r} must be a number of seconds in (0, 60], e.g. 0.2 for 5 Hz")
        self.period_s = float(period_s)
        self.history = int(history)
        self.periods: list[float] = []
        self.overruns = 0
        self._clock, self._sleep = clock, sleep
        self._deadline: float | None = None  # end of the current period
        self._last: float | None = None  # when the previous wait() returned
        self._warned = False

    def restart(self) -> None:
        """Forget the running period (after a reset or a pause): the next :meth:`wait` starts the clock."""
        self._deadline = self._last = None

    def wait(self) -> float:
        """Sleep to the end of the current period; returns the measured period (s), 0 for the first call."""
        now = self._clock()
        if self._deadline is None:
            self._deadline, self._last = now + self.period_s, now
            return 0.0
        if now <= self._deadline:
            while now < self._deadline:  # sleep() may wake early on some platforms
                self._sleep(self._deadline - now)
                now = self._clock()
            self._deadline += self.period_s  # on time: keep the phase (no drift) ...
            if self._deadline - now < 0.9 * self.period_s:  # ... unless the sleep overslept: no catch-up either
                self._deadline = now + self.period_s
        else:
            self.overruns += 1
            if not self._warned:
                self._warned = True
                log.warning("control loop: the body took %.3f s, longer than the %.3f s period; running late "
                            "(no catch-up), further overruns are only counted (RateLoop.stats())",
                            now - self._last, self.period_s)
            self._deadline = now + self.period_s  # late: the next period starts now
        period, self._last = now - self._last, now
        self.periods.append(period)
        if len(self.periods) > self.history:
            del self.periods[: len(self.periods) - self.history]
        return period

    def stats(self) -> dict:
        """``{"p50", "p99", "max"}`` of the measured periods (s; NaN before any), ``"overruns"``, ``"count"``."""
        if not self.periods:
            return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "overruns": self.overruns, "count": 0}
        p = np.asarray(self.periods)
        return {"p50": float(np.percentile(p, 50)), "p99": float(np.percentile(p, 99)), "max": float(p.max()),
                "overruns": self.overruns, "count": int(p.size)}

    def __repr__(self) -> str:
        return f"RateLoop(period_s={self.period_s}, {self.stats()})"


class Watchdog:
    """A daemon thread that calls ``on_timeout()`` once when :meth:`kick` was not called for
    ``timeout_s`` while armed; kicking re-arms it for the next lapse.

    The thread looks every ``min(timeout_s / 4, 50 ms)`` (:meth:`check`), so it fires between
    ``timeout_s`` and ``timeout_s`` + one look after the last kick.

    Args:
        timeout_s: allowed silence (the xArm env uses 2 control periods).
        on_timeout: called from the watchdog thread (keep it short and thread-safe).
        name: thread name.
        clock: time source (``time.monotonic``); wait: ``wait(event, timeout) -> bool``, how the thread
            waits for its next look or for :meth:`close` (``Event.wait``). Tests pass a
            :class:`ManualClock` and its ``wait``, or call :meth:`check` themselves.

    Attributes:
        fired: how many times ``on_timeout`` was called.

    Example:
        >>> clock, hits = ManualClock(), []
        >>> dog = Watchdog(0.125, lambda: hits.append(clock()), clock=clock, wait=clock.wait).start()
        >>> clock.settle(threads=1)  # the thread waits on the clock, looking every 1/32 s
        >>> dog.arm(); clock.advance(0.5); dog.close()
        >>> hits  # the first look after 0.125 s of silence, once
        [100.15625]
    """

    def __init__(self, timeout_s: float, on_timeout: Callable[[], None], *, name: str = "watchdog",
                 clock: Callable[[], float] = time.monotonic,
                 wait: Callable[[threading.Event, float], bool] | None = None):
        if not timeout_s > 0:
            raise ValueError(f"timeout_s={timeout_s!r} must be > 0")
        self.timeout_s = float(timeout_s)
        self.on_timeout = on_timeout
        self.fired = 0
        self._clock = clock
        self._wait = wait if wait is not None else _event_wait
        self._last = clock()
        self._armed = False
        self._lapsed = False  # fired already for the current silence
        self._handling: threading.Thread | None = None  # the thread inside on_timeout
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> "Watchdog":
        self._thread.start()
        return self

    def kick(self) -> None:
        """The loop is alive: restart the timeout (a kick from ``on_timeout`` itself does not count)."""
        if threading.current_thread() is self._handling:
            return
        self._last = self._clock()
        self._lapsed = False

    def arm(self) -> None:
        """Start watching (kicks first, so arming never fires at once)."""
        self.kick()
        self._armed = True

    def disarm(self) -> None:
        self._armed = False

    @property
    def armed(self) -> bool:
        return self._armed

    def check(self) -> bool:
        """One look, as the thread takes them: when armed, silent for more than ``timeout_s`` and not
        fired yet for this silence, call ``on_timeout`` (its exception is logged) and return True."""
        if not (self._armed and not self._lapsed and self._clock() - self._last > self.timeout_s):
            return False
        self._lapsed = True
        self.fired += 1
        self._handling = threading.current_thread()
        try:
            self.on_timeout()
        except Exception:  # the watchdog must outlive a failing handler; the loop sees the fault
            log.exception("watchdog handler failed")
        finally:
            self._handling = None
        return True

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def _run(self) -> None:
        poll = min(self.timeout_s / 4.0, 0.05)
        while not self._wait(self._stop, poll):
            self.check()


def _event_wait(event: threading.Event, timeout: float | None) -> bool:
    return event.wait(timeout)


class RealTime:
    """The wall clock with :class:`ManualClock`'s surface: ``clock()`` (``time.monotonic``), ``clock.sleep(dt)`` and
    ``clock.wait(event, timeout)``. The default time of the real robots' envs; a test passes a ManualClock instead.

    Example:
        >>> clock = RealTime()
        >>> t = clock(); clock.sleep(0.0); clock() >= t
        True
    """

    def __call__(self) -> float:
        return time.monotonic()

    @staticmethod
    def sleep(dt: float) -> None:
        time.sleep(max(float(dt), 0.0))

    @staticmethod
    def wait(event: threading.Event, timeout: float | None = None) -> bool:
        return event.wait(timeout)


REAL_TIME = RealTime()


class ManualClock:
    """Time that a test drives: nothing moves it but the thread that made it (the driver).

    ``clock()`` (or :meth:`now`) reads it. In the driver, :meth:`sleep` and :meth:`wait` move it on,
    as :meth:`advance` does: time steps to each deadline of the other threads in order, and each
    woken thread runs until it waits on the clock again (or ends) before the next step. In any other
    thread (a :class:`Watchdog`'s, a camera's reader) ``sleep`` and ``wait`` block until the driver's
    time reaches their deadline; a ``wait`` also returns once its event is set. So what runs on the
    clock happens in the same order and the same number of times on every run, whatever the load.

    After starting a thread that waits on the clock, :meth:`settle` with ``threads=n`` waits until n
    threads wait on it (before that the driver does not know them). Before closing something whose
    thread sleeps on the clock without an event (a camera's reader), :meth:`release` it (also done
    on leaving ``with clock:``): from then on the other threads' sleeps and waits return at once.

    Args:
        start: the time it starts at (s).
        settle_timeout_s: wall-time bound of a settle: a thread that does not come back to the clock
            (blocked on something else) is a ``RuntimeError``, not a hang.

    Attributes:
        sleeps: the driver's :meth:`sleep` calls (s), in order.

    Example:
        >>> clock = ManualClock()
        >>> loop = RateLoop(0.25, clock=clock, sleep=clock.sleep)
        >>> loop.wait(); clock.advance(0.125); loop.wait(); clock()
        0.0
        0.25
        100.25
        >>> clock.sleeps
        [0.125]
    """

    def __init__(self, start: float = 100.0, *, settle_timeout_s: float = 10.0):
        self._now = float(start)
        self.settle_timeout_s = float(settle_timeout_s)
        self.sleeps: list[float] = []
        self._driver = threading.current_thread()
        self._cond = threading.Condition()
        self._parked: dict[threading.Thread, tuple[float, threading.Event | None]] = {}  # thread -> (deadline, event)
        self._known: set[threading.Thread] = set()  # other threads that have waited on the clock
        self._free = False

    def now(self) -> float:
        with self._cond:
            return self._now

    def __call__(self) -> float:
        return self.now()

    def advance(self, dt: float) -> None:
        """Move time on by ``dt`` s (driver only), waking the other threads at their deadlines in order."""
        self._driver_only("advance")
        if not dt >= 0:
            raise ValueError(f"ManualClock.advance({dt!r}): time only moves forward")
        with self._cond:
            self._run_until(self._now + float(dt), None)

    def sleep(self, dt: float) -> None:
        """The driver: :meth:`advance` by ``dt`` (recorded in :attr:`sleeps`); another thread: block until then."""
        dt = max(float(dt), 0.0)
        if threading.current_thread() is self._driver:
            self.sleeps.append(dt)
            with self._cond:
                self._run_until(self._now + dt, None)
        else:
            self._park(dt, None)

    def wait(self, event: threading.Event, timeout: float | None = None) -> bool:
        """``Event.wait`` on this clock: the driver moves time on until ``event`` is set or ``timeout``
        has passed; another thread blocks until one of those. Returns ``event.is_set()``."""
        if threading.current_thread() is self._driver:
            with self._cond:
                self._run_until(self._now + (math.inf if timeout is None else max(float(timeout), 0.0)), event)
        else:
            self._park(timeout, event)
        return event.is_set()

    def settle(self, threads: int = 0) -> None:
        """Wait (driver only) until every thread known to the clock waits on it again, and at least
        ``threads`` threads wait (after starting them: a thread is known from its first wait)."""
        self._driver_only("settle")
        with self._cond:
            self._settle(threads)

    def release(self) -> None:
        """Stop driving: the other threads' sleeps and waits return at once from now on (to close them)."""
        with self._cond:
            self._free = True
            self._cond.notify_all()

    def __enter__(self) -> "ManualClock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __repr__(self) -> str:
        return f"ManualClock(now={self._now!r}, waiting={len(self._parked)})"

    # ---- internals (self._cond held where noted) ---------------------------------------------------
    def _driver_only(self, what: str) -> None:
        if threading.current_thread() is not self._driver:
            raise RuntimeError(f"ManualClock.{what}: only the thread that made the clock ({self._driver.name}) "
                               "drives it")

    def _run_until(self, target: float, event: threading.Event | None) -> None:
        """(held) Step time to ``target`` through the other threads' deadlines, or until ``event`` is set."""
        while True:
            self._settle(0)
            if (event is not None and event.is_set()) or self._now >= target:
                return
            step = min((d for d, _ in self._parked.values() if d <= target), default=target)
            if math.isinf(step):
                raise RuntimeError("ManualClock: the driver waits with no timeout on an event that no thread on the "
                                   "clock can set (none waits with a deadline)")
            self._now = max(self._now, step)
            self._cond.notify_all()

    def _settled(self, thread: threading.Thread) -> bool:
        if not thread.is_alive():
            return True
        parked = self._parked.get(thread)
        return parked is not None and parked[0] > self._now and not (parked[1] is not None and parked[1].is_set())

    def _settle(self, threads: int) -> None:
        """(held) Wait until each known thread is parked with a deadline ahead (or has ended)."""
        end = time.monotonic() + self.settle_timeout_s  # wall time only bounds a hang; it is never measured
        while True:
            self._known = {t for t in self._known if t.is_alive()}
            busy = [t.name for t in self._known if not self._settled(t)]
            if not busy and len(self._parked) >= threads:
                return
            if self._free:
                return
            if time.monotonic() > end:
                waiting = f"{len(self._parked)} of {threads} threads wait on the clock"
                raise RuntimeError(f"ManualClock: {busy or waiting} did not come back to wait on the clock within "
                                   f"{self.settle_timeout_s} s of wall time (blocked on something else?)")
            self._cond.wait(0.002)

    def _park(self, timeout: float | None, event: threading.Event | None) -> None:
        """A thread other than the driver: block until the driver's time passes ``timeout`` or ``event`` is set."""
        me = threading.current_thread()
        with self._cond:
            if self._free:
                if event is not None and not event.is_set():
                    self._cond.wait(0.01)  # released: a short breath so a waiting loop does not spin
                return
            deadline = self._now + (math.inf if timeout is None else max(float(timeout), 0.0))
            if deadline <= self._now:
                return
            self._known.add(me)
            self._parked[me] = (deadline, event)
            self._cond.notify_all()  # a settling driver looks again
            try:
                while self._now < deadline and not self._free and not (event is not None and event.is_set()):
                    self._cond.wait(None if event is None else 0.005)  # an Event cannot notify: look again
            finally:
                del self._parked[me]
