"""The real robots on their vendors' Python packages: the xArm7 (``xarm-python-sdk``) with a RealSense
wrist camera (``pyrealsense2``), the Allegro hand (``python-can``), teleoperation; each a task core
with the simulated robot's ``TaskEnv`` surface, and faithful fakes of the vendor surfaces for tests
and ``dry_run=True`` (docs/real.md).

Names are resolved on first use, so ``import tasks.real`` needs none of the ``[real]`` extra; the
vendor packages are imported only when a real robot or camera is built.

Example:
    >>> import tasks.real
    >>> env = tasks.real.make_xarm_env("reach_block", dry_run=True, camera_warmup_s=0)
    >>> env.core.serial, env.core.table
    ('XS120300000000', 'X4')
    >>> env.close()
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "tasks.real.camera": ("CameraError", "Frame", "RealSenseCamera", "mvp_crop"),
    "tasks.real.loop": ("RateLoop", "Watchdog"),
    "tasks.real.kinematics": ("ArmKinematics",),
    "tasks.real.xarm": ("XArmConfig", "XArmReal", "make_xarm_env"),
    "tasks.real.xarm_safety": ("XArmLink", "Workspace", "table_for_serial"),
    "tasks.real.fakes": ("FakeXArmAPI", "FakeRealSense"),
    "tasks.real.allegro": ("AllegroConfig", "AllegroReal", "AllegroCAN", "make_allegro_env"),
    "tasks.real.allegro_fake": ("FakeAllegroHand",),
    "tasks.real.teleop": ("Teleop", "make_teleop", "make_device"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module 'tasks.real' has no attribute {name!r}")
    value = getattr(importlib.import_module(_WHERE[name]), name)
    globals()[name] = value  # resolved once
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
