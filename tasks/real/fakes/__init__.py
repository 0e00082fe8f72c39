"""Faithful fakes of the vendor surfaces the real stack drives, for tests and ``dry_run=True``; one module per
vendor surface, each checked against the installed vendor package by the tests:

* :mod:`~tasks.real.fakes.xarm_controller`: the xArm controller on TCP, which the unmodified xarm-python-sdk
  talks to (``python -m tasks.real.fakes.xarm_controller``);
* :mod:`~tasks.real.fakes.xarm_sdk`: ``xarm.wrapper.XArmAPI`` in process (the SDK's return shapes, status bits
  and command lock), the fast fake of every guard test;
* :mod:`~tasks.real.fakes.xarm_motion`: the joint motion of servo modes 1 and 6, which both xArm fakes run;
* :mod:`~tasks.real.fakes.allegro`: the Allegro hand's CAN side (a ``python-can`` bus);
* :mod:`~tasks.real.fakes.realsense`: the ``pyrealsense2`` module;
* :mod:`~tasks.real.fakes.teleop`: OpenVR, the hand-keypoint stream and scripted keys of the teleop devices.

Names resolve on first use, so ``import tasks.real.fakes`` imports none of them.

Example:
    >>> from tasks.real.fakes import FakeXArmAPI
    >>> FakeXArmAPI(is_radian=True).get_servo_angle()[0]
    0
"""

from __future__ import annotations

from mvp_tr.core.lazy import lazy_exports

_EXPORTS = {
    "tasks.real.fakes.xarm_controller": ("FakeController", "ServoCommand"),
    "tasks.real.fakes.xarm_sdk": ("FakeXArmAPI", "FakeConnection", "Call", "FAKE_ONLY"),
    "tasks.real.fakes.xarm_motion": ("online_plan", "servo_j"),
    "tasks.real.fakes.allegro": ("FakeAllegroHand",),
    "tasks.real.fakes.realsense": ("FakeRealSense",),
    "tasks.real.fakes.teleop": ("FakeOpenVR", "FAKE_OPENVR_NAMES", "dry_run_device", "DRY_RUN_DEVICES"),
}

__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
