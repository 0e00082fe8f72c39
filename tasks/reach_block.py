"""ReachBlock: bring the gripper tip to a red block on the table.

* Block: a 5 cm red cube (free joint, 100 g) resting on the table. Random resets place it uniformly
  in the 20 x 20 cm area x in [0.35, 0.55] m, y in [-0.10, 0.10] m in front of the robot with a
  random yaw in [-45, 45] deg, and draw the robot's initial joints uniformly within
  ``robot_noise`` (0.1 rad) of the home pose.
* Variations k = 0..15: robot at the home pose, block (yaw 0) at the centre of cell k of a 4 x 4
  grid over that area: x index ``k // 4`` (0: nearest the robot), y index ``k % 4`` (0: y most
  negative), i.e. x in {0.375, 0.425, 0.475, 0.525}, y in {-0.075, -0.025, 0.025, 0.075}.
* Validation variations j = 0..8: robot at home, block (yaw 0) at interior corner j of that grid
  (:func:`tasks.sim.core.val_point`: x index ``j // 3``, y index ``j % 3``), i.e. x in
  {0.40, 0.45, 0.50}, y in {-0.05, 0.0, 0.05}: 3.5 cm from the nearest test positions.
* Success: the TCP site (between the finger tips, 0.172 m from the gripper base) is within 3 cm
  of the centre of the block's top face. The episode terminates on success; the step limit is
  50 steps (10 s at 5 Hz).
* Expert: DLS IK moves the TCP above the block, then down to 1 cm above its top face, gripper open.
"""

from __future__ import annotations

import mujoco
import numpy as np

from tasks import register_task
from tasks.sim import ArmTask, grid_point, val_point
from tasks.experts import TCP_NAMES, IKExpert

AREA_LOW = np.array([0.35, -0.10])
AREA_HIGH = np.array([0.55, 0.10])
HALF = 0.025  # block half size, m
SUCCESS_RADIUS = 0.03


class ReachBlockExpert(IKExpert):
    """Approach from above (height shrinking with the horizontal distance), then descend."""

    def goal(self, core) -> tuple[np.ndarray, float]:
        top = core.block_top()
        horiz = np.linalg.norm(top[:2] - core.tcp_pos()[:2])
        hover = 0.01 + min(0.10, 1.5 * horiz)
        return top + np.array([0.0, 0.0, hover]), 0.0


@register_task("reach_block")
class ReachBlock(ArmTask):
    """Reach a red block: success when the TCP is within 3 cm of the block's top-face centre."""

    default_max_steps = 50
    expert_class = ReachBlockExpert
    #: what ReachBlockExpert reads: the block's top-face centre and the TCP
    privileged_names = ("top_x", "top_y", "top_z", *TCP_NAMES)

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        self.add_free_box(spec, "block", HALF, mass=0.1, rgba=[0.85, 0.08, 0.08, 1.0], friction=[1.0, 0.01, 0.001])

    def place_objects(self, variation: int | None, split: str = "test") -> None:
        if variation is None:
            xy = self.rng.uniform(AREA_LOW, AREA_HIGH)
            yaw = self.rng.uniform(-np.pi / 4, np.pi / 4)
        else:
            point = grid_point if split == "test" else val_point
            xy, yaw = point(variation, AREA_LOW, AREA_HIGH), 0.0
        self.set_free_body("block", [xy[0], xy[1], HALF], yaw)

    def block_top(self) -> np.ndarray:
        """World position ``[3]`` of the centre of the block's currently upward-facing face."""
        body = self.data.body("block")
        rot = body.xmat.reshape(3, 3)  # columns: the block's axes in world
        axis = int(np.argmax(np.abs(rot[2])))
        return body.xpos + HALF * np.sign(rot[2, axis]) * rot[:, axis]

    def privileged_state(self) -> np.ndarray:
        return np.concatenate([self.block_top(), self.tcp_pos()]).astype(np.float32)

    def is_success(self) -> bool:
        return bool(np.linalg.norm(self.tcp_pos() - self.block_top()) <= SUCCESS_RADIUS)
