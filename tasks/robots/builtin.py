"""The robot model the package carries: its MJCF files (``scene.xml`` including ``xarm7.xml``), the
xArm7's home pose and gripper travel, and the names of the robot models a task can be built with."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["ROBOTS_DIR", "SCENE_XML", "HOME", "GRIPPER_TRAVEL", "ROBOTS"]

ROBOTS_DIR = Path(__file__).resolve().parent
SCENE_XML = ROBOTS_DIR / "scene.xml"
HOME = np.array([0.0, -0.247, 0.0, 0.909, 0.0, 1.15644, 0.0])  # the home pose, rad (every reset starts from it)
GRIPPER_TRAVEL = 0.0425  # m each finger moves from open (85 mm gap) to closed
ROBOTS = ("builtin", "menagerie")  # robot models a task can be built with
