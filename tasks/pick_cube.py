"""PickCube: grasp a yellow cube and lift it at least 5 cm.

* Cube: a 5 cm yellow cube (free joint, 80 g, friction 1) resting on the table. Random resets
  place it uniformly in x in [0.35, 0.55] m, y in [-0.10, 0.10] m (20 x 20 cm in front of the
  robot) with a random yaw in [-45, 45] deg, and draw the robot's initial joints uniformly within
  ``robot_noise`` (0.1 rad) of the home pose; gripper open.
* Variations k = 0..15: robot at the home pose, cube at the centre of cell k of a 4 x 4 grid over
  that area (x index ``k // 4`` from the robot outwards, y index ``k % 4`` from -y, i.e.
  x in {0.375, 0.425, 0.475, 0.525}, y in {-0.075, -0.025, 0.025, 0.075}) with yaw
  ``(k % 3 - 1) * 20`` deg (-20, 0 or 20: the grasp must turn the wrist).
* Success: the cube's centre is at least 5 cm above its resting height (z >= 7.5 cm) while both
  fingers touch it (held, not thrown). The episode terminates on success; step limit 60 (12 s).
* Expert (:class:`tasks.experts.PickExpert`): approach 10 cm above the cube with the jaw axis
  turned to the nearest cube face, descend until the finger tips are 1.7 cm above the table,
  close, lift 15 cm; re-grasp if the cube slips.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from tasks import register_task
from tasks.base import Task, grid_point
from tasks.experts import PickExpert

__all__ = ["PickCube", "fingers_touch", "body_yaw"]

AREA_LOW = np.array([0.35, -0.10])
AREA_HIGH = np.array([0.55, 0.10])
HALF = 0.025  # cube half size, m
LIFT = 0.05  # success height above rest, m
# Stiffer contacts on grasped objects (their solmix makes them win the mix with the fingers' defaults):
# MuJoCo's default solref (0.02 s) lets the light fingers sink ~1 cm into an object at 40 N and the
# grip creep; 0.008 s (2 physics steps) and dmax 0.99 keep it to a few mm.
GRIP_SOLREF = [0.008, 1.0]
GRIP_SOLIMP = [0.95, 0.99, 0.001, 0.5, 2.0]
GRIP_SOLMIX = 100.0
GRASP_DEPTH = 0.005  # TCP this far below the object's centre (never below 8 mm above the table)


def fingers_touch(core: Task, body: str) -> bool:
    """Whether both gripper fingers are in contact with ``body`` (any of its geoms) right now.

    Example:
        >>> from tasks import make_core
        >>> core = make_core("pick_cube", image_size=32)
        >>> _ = core.reset()
        >>> fingers_touch(core, "cube")
        False
    """
    m, d = core.model, core.data
    if d.ncon == 0:
        return False
    bodies = m.geom_bodyid[d.contact.geom[: d.ncon]]  # [ncon, 2]
    target = m.body(body).id
    left, right = m.body("left_finger").id, m.body("right_finger").id
    touched = set()
    for b1, b2 in bodies:
        if b1 == target:
            touched.add(b2)
        elif b2 == target:
            touched.add(b1)
    return left in touched and right in touched


def body_yaw(core: Task, body: str) -> float:
    """Yaw (rad, about world z) of a body's x axis."""
    rot = core.data.body(body).xmat.reshape(3, 3)
    return math.atan2(rot[1, 0], rot[0, 0])


def grasp_height(centre_z: float) -> float:
    """TCP height for a side grasp of an object whose centre is at ``centre_z`` (m)."""
    return max(centre_z - GRASP_DEPTH, 0.008)


@register_task("pick_cube")
class PickCube(Task):
    """Pick a yellow cube: success when it is held with both fingers >= 5 cm above its rest height."""

    default_max_steps = 60
    expert_class = PickExpert

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        self.add_free_box(spec, "cube", HALF, mass=0.08, rgba=[0.95, 0.78, 0.08, 1.0], friction=[1.0, 0.01, 0.001],
                          solref=GRIP_SOLREF, solimp=GRIP_SOLIMP, solmix=GRIP_SOLMIX)

    def place_objects(self, variation: int | None) -> None:
        if variation is None:
            xy = self.rng.uniform(AREA_LOW, AREA_HIGH)
            yaw = self.rng.uniform(-np.pi / 4, np.pi / 4)
        else:
            xy, yaw = grid_point(variation, AREA_LOW, AREA_HIGH), math.radians((variation % 3 - 1) * 20)
        self.set_free_body("cube", [xy[0], xy[1], HALF], yaw)

    # ---- privileged state for the expert ---------------------------------------------------------
    def grasp_pose(self) -> tuple[np.ndarray, float, float]:
        """``(tcp_pos [3], jaw_yaw, period)`` of a grasp across two opposite cube faces."""
        pos = self.data.body("cube").xpos.copy()
        pos[2] = grasp_height(pos[2])
        return pos, body_yaw(self, "cube"), math.pi / 2

    def object_z(self) -> float:
        return float(self.data.body("cube").xpos[2])

    def is_success(self) -> bool:
        return self.object_z() >= HALF + LIFT and fingers_touch(self, "cube")
