"""PushCube: push a wooden cube into a marked target region on the table.

* Cube: a 5 cm wooden cube (free joint, 60 g, dark oak colour, friction 0.6 against the table).
  Target: a 10 x 10 cm green patch, 1 mm thick, drawn on the table (visual only; it does not
  collide).
* Random resets: the cube uniformly in x in [0.38, 0.54] m, y in [-0.12, 0.12] m with a random yaw
  in [-45, 45] deg; the target centre 10..15 cm from the cube in a uniformly random direction,
  redrawn until it lies in x in [0.32, 0.62], y in [-0.22, 0.22] (so the cube never starts in
  it); the robot's joints uniformly within ``robot_noise`` (0.1 rad) of the home pose.
* Variations k = 0..15: robot at home, cube (yaw 0) at the centre of cell k of a 4 x 4 grid over
  the cube area (x index ``k // 4`` from the robot outwards, y index ``k % 4`` from -y: x in
  {0.40, 0.44, 0.48, 0.52}, y in {-0.09, -0.03, 0.03, 0.09}); target 12 cm away in direction
  ``theta = s * (90 - 20 * (ix - 1.5))`` deg with ``s = +1`` for ``iy < 2`` and -1 otherwise
  (across the table towards the other side, slanting away from the robot for near cubes).
* Validation variations j = 0..8: robot at home, cube (yaw 0) at interior corner j of that grid
  (:func:`tasks.sim.core.val_point`: x in {0.42, 0.46, 0.50} by ``ix = j // 3``, y in
  {-0.06, 0.0, 0.06} by ``iy = j % 3``); target 12 cm away in direction
  ``theta = s * (90 - 20 * (ix - 1))`` deg, ``s = +1`` for ``iy == 0``, -1 for ``iy == 2`` and, on
  the centre line ``iy == 1``, +1 for even ``ix`` and -1 for odd.
* Success: the cube's centre (x, y) is inside the patch (within 5 cm of its centre along both
  table axes). The episode terminates on success; step limit 60 (12 s).
* Expert (:class:`tasks.experts.PushExpert`): closed gripper as the pusher; line up 2 cm behind
  the cube on the cube-to-target line, lower to 1.5 cm above the table, push while steering
  (the line is recomputed every step); back off and line up again if the cube turns away.
"""

from __future__ import annotations

import functools
import math

import mujoco
import numpy as np

from tasks import register_task
from tasks.sim import ArmTask, grid_point, val_point
from tasks.sim.grasp import body_yaw
from tasks.experts import PUSH_PRIVILEGED, PushExpert, push_privileged

__all__ = ["PushCube"]

AREA_LOW = np.array([0.38, -0.12])
AREA_HIGH = np.array([0.54, 0.12])
TABLE_LOW = np.array([0.32, -0.22])  # where the target may lie
TABLE_HIGH = np.array([0.62, 0.22])
HALF = 0.025  # cube half size, m
PATCH = 0.05  # target half size, m
PUSH_Z = 0.015  # TCP height while pushing


@register_task("push_cube")
class PushCube(ArmTask):
    """Push a wooden cube into a green target patch: success when the cube centre is inside it."""

    default_max_steps = 60
    expert_class = PushExpert
    privileged_names = PUSH_PRIVILEGED  # what PushExpert reads (tasks/experts.py)

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        target = spec.worldbody.add_body(name="target", pos=[0.45, 0.12, 0.0], mocap=True)
        target.add_geom(name="target", type=mujoco.mjtGeom.mjGEOM_BOX, size=[PATCH, PATCH, 0.0005],
                        pos=[0, 0, 0.0005], rgba=[0.15, 0.62, 0.3, 1.0], contype=0, conaffinity=0)
        self.add_free_box(spec, "cube", HALF, mass=0.06, rgba=[0.55, 0.36, 0.18, 1.0], friction=[0.6, 0.01, 0.001])

    def place_objects(self, variation: int | None, split: str = "test") -> None:
        if variation is None:
            xy = self.rng.uniform(AREA_LOW, AREA_HIGH)
            yaw = self.rng.uniform(-np.pi / 4, np.pi / 4)
            while True:
                theta, dist = self.rng.uniform(-np.pi, np.pi), self.rng.uniform(0.10, 0.15)
                tgt = xy + dist * np.array([math.cos(theta), math.sin(theta)])
                if np.all(tgt >= TABLE_LOW) and np.all(tgt <= TABLE_HIGH):
                    break
        elif split == "test":
            xy, yaw = grid_point(variation, AREA_LOW, AREA_HIGH), 0.0
            ix, iy = variation // 4, variation % 4
            theta = math.radians((1 if iy < 2 else -1) * (90 - 20 * (ix - 1.5)))
            tgt = xy + 0.12 * np.array([math.cos(theta), math.sin(theta)])
        else:
            xy, yaw = val_point(variation, AREA_LOW, AREA_HIGH), 0.0
            ix, iy = variation // 3, variation % 3
            s = 1 if iy == 0 or (iy == 1 and ix % 2 == 0) else -1
            theta = math.radians(s * (90 - 20 * (ix - 1)))
            tgt = xy + 0.12 * np.array([math.cos(theta), math.sin(theta)])
        self.set_free_body("cube", [xy[0], xy[1], HALF], yaw)
        self.data.mocap_pos[self._target_mocap] = [tgt[0], tgt[1], 0.0]

    # ---- privileged state for the expert ---------------------------------------------------------
    def target_xy(self) -> np.ndarray:
        """Centre ``[2]`` of the target patch (m)."""
        return self.data.mocap_pos[self._target_mocap, :2].copy()

    @functools.cached_property
    def _target_mocap(self) -> int:
        """Mocap index of the target patch (looked up once: read every step by the success check)."""
        return int(self.model.body("target").mocapid[0])

    def push_state(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        """``(cube_xy [2], target_xy [2], back, push_z)`` for :class:`tasks.experts.PushExpert`."""
        cube = self.data.body("cube").xpos[:2].copy()
        tgt = self.target_xy()
        rel = math.atan2(tgt[1] - cube[1], tgt[0] - cube[0]) - body_yaw(self, "cube")
        back = HALF * (abs(math.cos(rel)) + abs(math.sin(rel)))  # support of the square along the push
        return cube, tgt, back, PUSH_Z

    def object_yaw(self) -> float:
        """The cube's yaw (rad)."""
        return body_yaw(self, "cube")

    def privileged_state(self) -> np.ndarray:
        return push_privileged(self)

    def is_success(self) -> bool:
        off = self.data.body("cube").xpos[:2] - self.target_xy()
        return bool(np.all(np.abs(off) <= PATCH))
