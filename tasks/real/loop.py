"""Pacing a real-robot control loop: :class:`RateLoop` (a fixed period that measures itself) and
:class:`Watchdog` (a thread that acts when the loop stops coming back).

A real loop cannot rely on its body fitting the period: a policy can stall, the xArm SDK has
occasional ~190 ms call stalls (xArm-Python-SDK#154), a camera can time out. :class:`RateLoop`
sleeps to the next deadline, records each period it actually ran, counts overruns and warns once
when the body does not fit; after an overrun it starts the next period *from now* — it never
shortens later periods to catch up (a catch-up would command in a burst what should have been
spread over time; ``../shared/reference/reliability-matrix.md`` R10).

Example:
    >>> loop = RateLoop(0.01)
    >>> for _ in range(5):
    ...     _ = loop.wait()
    >>> loop.stats()["count"]
    4
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

import numpy as np

__all__ = ["RateLoop", "Watchdog"]

log = logging.getLogger(__name__)


class RateLoop:
    """Paces a loop to ``period_s`` and measures the period it actually keeps.

    The first :meth:`wait` (and the first after :meth:`restart`) starts the clock and returns 0.
    Each later call sleeps until ``period_s`` after the previous deadline; when the body already
    took longer than that, it does not sleep, counts an overrun, warns once, and the next deadline
    is ``period_s`` from now (no catch-up; likewise after a sleep that woke > 10 % late).

    Args:
        period_s: the period (0.2 s = 5 Hz).
        history: how many measured periods :attr:`periods` keeps (the oldest are dropped).
        clock, sleep: time source and sleep (``time.monotonic`` / ``time.sleep``; tests pass fakes).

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
        if now < self._deadline:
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

    Args:
        timeout_s: allowed silence (the xArm env uses 2 control periods).
        on_timeout: called from the watchdog thread (keep it short and thread-safe).
        name: thread name.

    Attributes:
        fired: how many times ``on_timeout`` was called.

    Example:
        >>> hits = []
        >>> dog = Watchdog(0.02, lambda: hits.append(1)).start()
        >>> dog.arm(); time.sleep(0.1); dog.close()
        >>> len(hits)
        1
    """

    def __init__(self, timeout_s: float, on_timeout: Callable[[], None], *, name: str = "watchdog"):
        if not timeout_s > 0:
            raise ValueError(f"timeout_s={timeout_s!r} must be > 0")
        self.timeout_s = float(timeout_s)
        self.on_timeout = on_timeout
        self.fired = 0
        self._last = time.monotonic()
        self._armed = False
        self._lapsed = False  # fired already for the current silence
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> "Watchdog":
        self._thread.start()
        return self

    def kick(self) -> None:
        """The loop is alive: restart the timeout (a kick from ``on_timeout`` itself does not count)."""
        if threading.current_thread() is self._thread:
            return
        self._last = time.monotonic()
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

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def _run(self) -> None:
        poll = min(self.timeout_s / 4.0, 0.05)
        while not self._stop.wait(poll):
            if self._armed and not self._lapsed and time.monotonic() - self._last > self.timeout_s:
                self._lapsed = True
                self.fired += 1
                try:
                    self.on_timeout()
                except Exception:  # the watchdog must outlive a failing handler; the loop sees the fault
                    log.exception("watchdog handler failed")
