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

from mvp_tr.core.lazy import lazy_exports

_EXPORTS = {
    "tasks.real.camera": ("CameraError", "Frame", "RealSenseCamera", "mvp_crop"),
    "tasks.real.loop": ("RateLoop", "Watchdog", "ManualClock", "REAL_TIME"),
    "tasks.real.kinematics": ("ArmKinematics",),
    "tasks.real.xarm": ("XArmConfig", "XArmReal", "make_xarm_env"),
    "tasks.real.xarm_link": ("XArmLink",),
    "tasks.real.xarm_safety": ("Workspace", "table_for_serial"),
    "tasks.real.allegro": ("AllegroConfig", "AllegroReal", "make_allegro_env"),
    "tasks.real.allegro_can": ("AllegroCAN",),
    "tasks.real.base": ("Robot", "register_robot", "robot_spec", "list_robots", "make_robot_env"),
    "tasks.real.teleop": ("Teleop", "make_teleop", "make_device"),
}

__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
