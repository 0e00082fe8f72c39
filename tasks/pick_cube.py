"""PickCube: grasp a yellow cube and lift it at least 5 cm.

* Cube: a 5 cm yellow cube (free joint, 80 g, friction 1) resting on the table. Random resets
  place it uniformly in x in [0.35, 0.55] m, y in [-0.10, 0.10] m (20 x 20 cm in front of the
  robot) with a random yaw in [-45, 45] deg, and draw the robot's initial joints uniformly within
  ``robot_noise`` (0.1 rad) of the home pose; gripper open.
* Variations k = 0..15: robot at the home pose, cube at the centre of cell k of a 4 x 4 grid over
  that area (x index ``k // 4`` from the robot outwards, y index ``k % 4`` from -y, i.e.
  x in {0.375, 0.425, 0.475, 0.525}, y in {-0.075, -0.025, 0.025, 0.075}) with yaw
  ``(k % 3 - 1) * 20`` deg (-20, 0 or 20: the grasp must turn the wrist).
* Validation variations j = 0..8: robot at home, cube at interior corner j of that grid
  (:func:`tasks.sim.core.val_point`: x in {0.40, 0.45, 0.50} by ``j // 3``, y in
  {-0.05, 0.0, 0.05} by ``j % 3``), yaw ``(j % 3 - 1) * 20`` deg.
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
from tasks.sim import ArmTask, grid_point, val_point
from tasks.sim.grasp import GRIP_CONTACT, body_yaw, fingers_touch, grasp_height
from tasks.experts import PICK_PRIVILEGED, PickExpert, pick_privileged

__all__ = ["PickCube"]

AREA_LOW = np.array([0.35, -0.10])
AREA_HIGH = np.array([0.55, 0.10])
HALF = 0.025  # cube half size, m
LIFT = 0.05  # success height above rest, m
@register_task("pick_cube")
class PickCube(ArmTask):
    """Pick a yellow cube: success when it is held with both fingers >= 5 cm above its rest height."""

    default_max_steps = 60
    expert_class = PickExpert
    privileged_names = PICK_PRIVILEGED  # what PickExpert reads (tasks/experts.py)

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        self.add_free_box(spec, "cube", HALF, mass=0.08, rgba=[0.95, 0.78, 0.08, 1.0], friction=[1.0, 0.01, 0.001],
                          **GRIP_CONTACT)

    def place_objects(self, variation: int | None, split: str = "test") -> None:
        if variation is None:
            xy = self.rng.uniform(AREA_LOW, AREA_HIGH)
            yaw = self.rng.uniform(-np.pi / 4, np.pi / 4)
        else:
            point = grid_point if split == "test" else val_point
            xy, yaw = point(variation, AREA_LOW, AREA_HIGH), math.radians((variation % 3 - 1) * 20)
        self.set_free_body("cube", [xy[0], xy[1], HALF], yaw)

    # ---- privileged state for the expert ---------------------------------------------------------
    def grasp_pose(self) -> tuple[np.ndarray, float, float]:
        """``(tcp_pos [3], jaw_yaw, period)`` of a grasp across two opposite cube faces."""
        pos = self.data.body("cube").xpos.copy()
        pos[2] = grasp_height(pos[2])
        return pos, body_yaw(self, "cube"), math.pi / 2

    def privileged_state(self) -> np.ndarray:
        return pick_privileged(self)

    def object_z(self) -> float:
        return float(self.data.body("cube").xpos[2])

    def is_success(self) -> bool:
        return self.object_z() >= HALF + LIFT and fingers_touch(self, "cube")
