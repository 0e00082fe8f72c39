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

from tasks.robots.builtin import GRIPPER_TRAVEL, HOME, ROBOTS, ROBOTS_DIR, SCENE_XML
from tasks.robots.menagerie import (BUILTIN, MENAGERIE, RobotSpec, build_scene, empty_prefix_quiet,
                                    find_menagerie_xml)

__all__ = ["ROBOTS_DIR", "SCENE_XML", "HOME", "GRIPPER_TRAVEL", "ROBOTS", "RobotSpec", "BUILTIN", "MENAGERIE",
           "build_scene", "empty_prefix_quiet", "find_menagerie_xml"]
