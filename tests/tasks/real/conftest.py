"""Fixtures of the real-robot tests: the xArm7 core on the SDK and camera fakes, fast."""

from __future__ import annotations

import random
import socket

import numpy as np
import pytest

from tasks.real.camera import RealSenseCamera
from tasks.real.fakes import FakeController, FakeRealSense, FakeXArmAPI
from tasks.real.xarm import XArmConfig, XArmReal

# 20 Hz instead of 5 Hz keeps the tests short; the stall / frame-age limits (in periods) are doubled to
# 200 ms so a loaded test machine does not trip them where a test is not about them (the defaults, 2
# periods at 5 Hz, are tested in test_xarm_guards.py::test_the_default_loop_is_5_hz_and_holds_on_a_stall)
FAST = {"control_dt": 0.05, "image_size": 32, "camera_warmup_s": 0.0, "camera_fps": 250, "stall_periods": 4.0,
        "frame_max_age_periods": 4.0}


@pytest.fixture
def xarm_core():
    """``make(api=None, rs=None, fps=250, task="reach_block", estop_api="second", clock=None, **config) -> XArmReal`` on
    the fakes (closed after); ``estop_api="second"``: a :class:`FakeXArmAPI`'s second connection (as the env opens one on
    a real arm), ``None``: the e-stop goes through ``api``. ``clock``: a :class:`ManualClock` the test drives; the core,
    its watchdog, the camera and the fakes (made here when not given) all run on it (see :func:`on_clock`)."""
    made, clocks = [], []

    def make(api=None, *, rs=None, fps: int = 250, task: str | None = "reach_block", camera_timeout_s: float = 1.0,
             reconnect_attempts: int = 3, estop_api="second", clock=None, **config):
        timing = {} if clock is None else {"clock": clock, "sleep": clock.sleep}
        api = FakeXArmAPI(is_radian=True, **({} if clock is None else {"clock": clock})) if api is None else api
        if isinstance(estop_api, str):
            estop_api = api.second_connection() if isinstance(api, FakeXArmAPI) else None
        camera = RealSenseCamera(rs=FakeRealSense(**timing) if rs is None else rs, fps=fps, warmup_s=0.0,
                                 timeout_s=camera_timeout_s, reconnect_attempts=reconnect_attempts, reconnect_wait_s=0.01,
                                 **({} if clock is None else {**timing, "wait": clock.wait}))
        made.append(camera)
        core = XArmReal(XArmConfig(**{**FAST, **config}), task, api=api, camera=camera, estop_api=estop_api,
                        **({} if clock is None else {"clock": clock}))
        made.append(core)
        if clock is not None:
            clocks.append(clock)
        return core

    yield make
    for clock in clocks:  # the camera's reader sleeps on the clock: let it go before closing
        clock.release()
    for thing in reversed(made):
        thing.close()


def new_commands(api: FakeXArmAPI, since: int) -> np.ndarray:
    """The joint targets [n, 7] (``set_servo_angle``, ``set_servo_angle_j``) the fake received after its first ``since`` ones."""
    return api.commands()[since:]


def call_names(api: FakeXArmAPI, since_t: float = -np.inf) -> list[str]:
    return [c.name for c in api.calls if c.t >= since_t]


PAST_THE_TABLE = np.array([0, 2.0, 0, -2.0, 0, 2.0, 0, 1.0])  # J2 past its top, J4 past its bottom, every step


def push_past_the_table(core, commands, steps: int, tol: float) -> np.ndarray:
    """Step ``core`` ``steps`` times with :data:`PAST_THE_TABLE` and check what reached the arm (``commands()``:
    its targets [n, 7]) stayed inside the table minus the margin, within the per-step cap, ending at the limit;
    returns those targets (from the last one before the push)."""
    n0, guards = len(commands()), set()
    for _ in range(steps):
        guards |= set(core.step(PAST_THE_TABLE)[4]["guards"])
    cmds = commands()[n0 - 1:]
    lower, upper = core.safety.lower[:7], core.safety.upper[:7]
    assert (cmds >= lower - tol).all() and (cmds <= upper + tol).all()
    assert np.abs(np.diff(cmds, axis=0)).max() <= core.config.max_delta + tol
    assert cmds[-1][1] == pytest.approx(upper[1], abs=tol) and {"delta_clipped", "limit_clipped"} <= guards
    return cmds


def free_loopback_host() -> str:
    """A loopback address (127.x.y.z) where nothing answers on the SDK's ports. Drawn from the OS's randomness, not
    the ``random`` module, which other tests seed: a seeded draw gave every run the same address, and one run's
    leftover server answered the next run's client."""
    draw = random.SystemRandom()
    for _ in range(20):
        host = f"127.{draw.randint(1, 254)}.{draw.randint(0, 255)}.{draw.randint(1, 254)}"
        try:
            socket.create_connection((host, 30002), timeout=0.05).close()
        except OSError:
            return host
    raise RuntimeError("20 loopback addresses all had a server on port 30002: old fake controllers still running?")


def start_controller(**kwargs) -> FakeController:
    """A :class:`FakeController` serving on its own loopback address (127.x.y.z), or a skip naming root: the SDK dials
    the fixed ports 502 and 30002."""
    host = free_loopback_host()
    ctl = FakeController(host, **kwargs)
    try:
        return ctl.start()
    except OSError as err:
        pytest.skip(f"cannot serve {host}:502 and :30002 ({err}): the SDK dials these fixed ports; run the tests as "
                    "root (or give python CAP_NET_BIND_SERVICE) to un-skip")
