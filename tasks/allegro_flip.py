"""AllegroFlip: tip over a cube resting on the palm so that another face is up (the paper's
visual cube flipping with the multi-finger hand).

* Cube: a 3 cm orange cube (free joint, 30 g, friction 1) resting on the palm. Random resets put
  its centre uniformly in x in [-0.027, -0.008] m, y in [-0.042, 0.002] m (world frame: the part
  of the palm in front of the index and middle fingers' reach) with a yaw in [-20, 20] deg; the
  fixed variations k = 0..15 put it (yaw 0) at the centre of cell k of a 4 x 4 grid over that
  area, validation variation j at interior corner j.
* Success: a face other than the initial top face points up (its normal within 25 deg of world
  +z), i.e. the cube has turned over and settled on a side; the episode terminates on success;
  50 steps (10 s at 5 Hz). The paper evaluates 30 trials; this protocol uses the 16 fixed
  variations of every task (``variations=16``) and the 9 validation ones.
* Expert (a flip primitive on per-finger IK): the index and middle fingertips curl up and over
  to just behind the cube's top far edge (``over``), then sweep toward the wrist and down
  (``push``), tipping the cube about its near bottom edge.
"""

from __future__ import annotations

import mujoco
import numpy as np

from tasks import register_task
from tasks.experts import FingerIKExpert
from tasks.sim import grid_point, val_point
from tasks.sim.hand import FINGERS, PALM_TOP, HandTask

__all__ = ["AllegroFlip"]

HALF = 0.015
AREA_LOW = np.array([-0.027, -0.042])
AREA_HIGH = np.array([-0.008, 0.002])
MAX_YAW = np.deg2rad(20.0)
UPRIGHT_COS = float(np.cos(np.deg2rad(25.0)))
TIP_RADIUS = 0.012
PUSHERS = ("ff", "mf")
SPREAD = 0.008  # m each pushing fingertip sits off the cube's centre line (index -y, middle +y)
FF_MAX_Y, MF_MIN_Y = -0.022, -0.018  # the index's lane ends at y -0.022 m, the middle finger's starts at -0.018


class AllegroFlipExpert(FingerIKExpert):
    """Curl the index and middle fingers over the cube's far top edge, then sweep them toward the wrist."""

    def __init__(self, env, **kwargs):
        super().__init__(env, **kwargs)
        self._episode_step = -1
        self.phase = "over"

    def lanes(self, core, cube: np.ndarray) -> dict[str, float]:
        """Each pushing finger's world y: its tip SPREAD off the cube's centre line, inside the lane
        the finger reaches."""
        return {"ff": min(cube[1] - SPREAD, FF_MAX_Y), "mf": max(cube[1] + SPREAD, MF_MIN_Y)}

    def _goals(self, core) -> dict[str, np.ndarray]:
        c = core.cube_pos()
        top = c[2] + HALF
        if self.phase == "over":  # just behind the cube's top far edge
            x, z = c[0] + HALF + TIP_RADIUS + 0.006, top + 0.006
        else:  # toward the wrist and down
            x, z = c[0] - HALF - 0.05, top - 0.01
        return {f: np.array([x, y, z]) for f, y in self.lanes(core, c).items()}

    def act(self) -> np.ndarray:
        core = self.core
        if core.steps == 0 or core.steps < self._episode_step:  # a new episode began
            self.phase = "over"
        self._episode_step = core.steps
        goals = self._goals(core)
        # over -> push once both tips are behind the edge (x, z within 8 mm; y is each finger's lane)
        if self.phase == "over" and all(np.linalg.norm((core.tip_pos(f) - g)[[0, 2]]) < 0.008 for f, g in goals.items()):
            self.phase = "push"
            goals = self._goals(core)
        q = core.joint_state().astype(np.float64)
        want = core.target.copy()
        for f, goal in goals.items():
            i = FINGERS.index(f)
            want[4 * i:4 * i + 4] = q[4 * i:4 * i + 4] + self.finger_step(core, f, goal)
        cap = core.safety.cap
        return np.clip(want - core.target, -cap, cap).astype(np.float32)


@register_task("allegro_flip")
class AllegroFlip(HandTask):
    """Flip a cube resting on the palm: success when another face is up."""

    default_max_steps = 50
    expert_class = AllegroFlipExpert
    #: what AllegroFlipExpert reads: the cube's centre and its up axis (world z of each cube axis),
    #: the two pushing fingertips
    privileged_names = ("cube_x", "cube_y", "cube_z", "axis_x_up", "axis_y_up", "axis_z_up",
                        *(f"{f}_tip_{c}" for f in PUSHERS for c in "xyz"))
    #: the placement box ``(low, high)`` of the cube's centre (world x, y in m)
    area = (AREA_LOW, AREA_HIGH)

    def __init__(self, config=None, seed=None):
        self._initial_up = (2, 1.0)
        super().__init__(config, seed)

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        body = spec.worldbody.add_body(name="cube", pos=[-0.02, -0.02, PALM_TOP + HALF])
        body.add_freejoint(name="cube")
        body.add_geom(name="cube", type=mujoco.mjtGeom.mjGEOM_BOX, size=[HALF] * 3, mass=0.03,
                      rgba=[0.95, 0.45, 0.08, 1.0], contype=1, conaffinity=3, friction=[1.0, 0.01, 0.001])

    def place_objects(self, variation: int | None, split: str = "test") -> None:
        if variation is None:
            xy = self.rng.uniform(*self.area)
            yaw = self.rng.uniform(-MAX_YAW, MAX_YAW)
        else:
            xy, yaw = (grid_point if split == "test" else val_point)(variation, *self.area), 0.0
        self.set_free_body("cube", [xy[0], xy[1], PALM_TOP + HALF], yaw)
        self._initial_up = (2, 1.0)  # the cube's own +z face is up at every reset

    def cube_pos(self) -> np.ndarray:
        """World position ``[3]`` of the cube's centre."""
        return self.data.body("cube").xpos.copy()

    def up_face(self) -> tuple[int, float, float]:
        """``(axis, sign, cos)``: the cube axis closest to world +z, its sign, and the cosine between them."""
        rot = self.data.body("cube").xmat.reshape(3, 3)  # columns: the cube's axes in world
        axis = int(np.argmax(np.abs(rot[2])))
        return axis, float(np.sign(rot[2, axis])), float(abs(rot[2, axis]))

    def privileged_state(self) -> np.ndarray:
        rot = self.data.body("cube").xmat.reshape(3, 3)
        return np.concatenate([self.cube_pos(), rot[2], *(self.tip_pos(f) for f in PUSHERS)]).astype(np.float32)

    def is_success(self) -> bool:
        axis, sign, cos = self.up_face()
        return (axis, sign) != self._initial_up and cos >= UPRIGHT_COS
