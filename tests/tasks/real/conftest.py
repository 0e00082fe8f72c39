"""Fixtures of the real-robot tests: the xArm7 core on the SDK and camera fakes, fast."""

from __future__ import annotations

import numpy as np
import pytest

from tasks.real.camera import RealSenseCamera
from tasks.real.fakes import FakeRealSense, FakeXArmAPI
from tasks.real.xarm import XArmConfig, XArmReal

# 20 Hz instead of 5 Hz keeps the tests short; the stall / frame-age limits (in periods) are doubled to
# 200 ms so a loaded test machine does not trip them where a test is not about them (the defaults, 2
# periods at 5 Hz, are tested in test_xarm_guards.py::test_the_default_loop_is_5_hz_and_holds_on_a_stall)
FAST = {"control_dt": 0.05, "image_size": 32, "camera_warmup_s": 0.0, "camera_fps": 250, "stall_periods": 4.0,
        "frame_max_age_periods": 4.0}


@pytest.fixture
def xarm_core():
    """``make(api=None, rs=None, fps=250, task="reach_block", estop_api="second", **config) -> XArmReal`` on the fakes
    (closed after); ``estop_api="second"``: a :class:`FakeXArmAPI`'s second connection (as the env opens one on a real
    arm), ``None``: the e-stop goes through ``api``."""
    made = []

    def make(api=None, *, rs=None, fps: int = 250, task: str | None = "reach_block", camera_timeout_s: float = 1.0,
             reconnect_attempts: int = 3, estop_api="second", **config):
        api = FakeXArmAPI(is_radian=True) if api is None else api
        if isinstance(estop_api, str):
            estop_api = api.second_connection() if isinstance(api, FakeXArmAPI) else None
        camera = RealSenseCamera(rs=FakeRealSense() if rs is None else rs, fps=fps, warmup_s=0.0,
                                 timeout_s=camera_timeout_s, reconnect_attempts=reconnect_attempts, reconnect_wait_s=0.01)
        made.append(camera)
        core = XArmReal(XArmConfig(**{**FAST, **config}), task, api=api, camera=camera, estop_api=estop_api)
        made.append(core)
        return core

    yield make
    for thing in reversed(made):
        thing.close()


def new_commands(api: FakeXArmAPI, since: int) -> np.ndarray:
    """The joint targets [n, 7] (``set_servo_angle``, ``set_servo_angle_j``) the fake received after its first ``since`` ones."""
    return api.commands()[since:]


def call_names(api: FakeXArmAPI, since_t: float = -np.inf) -> list[str]:
    return [c.name for c in api.calls if c.t >= since_t]
