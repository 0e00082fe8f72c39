"""Robot models for the table-top scene: the built-in xArm7 (default) or MuJoCo Menagerie's.

The package ships its own MJCF (``scene.xml`` including ``xarm7.xml``: primitive geometry with the
real kinematics, joint limits, PD gains and gripper travel); ``robot="menagerie"`` builds the same
scene around Menagerie's ``ufactory_xarm7`` from a local copy (:mod:`tasks.robots.menagerie`).

Example:
    >>> spec, robot = build_scene()
    >>> robot.name, spec.compile().nu
    ('builtin', 8)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ROBOTS_DIR = Path(__file__).resolve().parent
SCENE_XML = ROBOTS_DIR / "scene.xml"
HOME = np.array([0.0, -0.247, 0.0, 0.909, 0.0, 1.15644, 0.0])  # the home pose, rad (every reset starts from it)
GRIPPER_TRAVEL = 0.0425  # m each finger moves from open (85 mm gap) to closed
ROBOTS = ("builtin", "menagerie")  # robot models a task can be built with

from tasks.robots.menagerie import (BUILTIN, MENAGERIE, RobotSpec, build_scene, empty_prefix_quiet,  # noqa: E402
                                    find_menagerie_xml)

__all__ = ["ROBOTS_DIR", "SCENE_XML", "HOME", "GRIPPER_TRAVEL", "ROBOTS", "RobotSpec", "BUILTIN", "MENAGERIE",
           "build_scene", "empty_prefix_quiet", "find_menagerie_xml"]
