"""PickFruit: pick up one of eight toy fruits and lift it at least 5 cm.

* Fruits (free bodies of primitive geoms; sizes are real-world ones, shrunk where needed to fit the
  85 mm gripper; each round fruit has a hidden 12 mm flat foot so it does not roll):

  ========== ================================================ ============ ========
  fruit       shape                                            size (cm)    colour
  ========== ================================================ ============ ========
  apple       sphere + stem                                    7.2 dia.     red
  banana      three capsules in a flat arc (lying)             16 x 3.4     yellow
  lemon       ellipsoid, long axis horizontal                  6.8 x 5.2    lemon
  orange      sphere                                           7.4 dia.     orange
  peach       sphere                                           6.4 dia.     peach
  pear        ellipsoid base + ellipsoid neck + stem           6.4 x 10     green
  plum        ellipsoid                                        5.0 x 5.6    purple
  strawberry  ellipsoid + green calyx                          4.0 x 4.8    red
  ========== ================================================ ============ ========

  One fruit is on the table per episode; the other seven wait under the table, out of both
  cameras' view, parked (:meth:`tasks.sim.ArmTask.park_body`: no contacts, no gravity, not drawn).
* Random resets: the fruit's position uniformly in x in [0.35, 0.55] m, y in [-0.10, 0.10] m,
  its yaw uniformly in [-90, 90] deg, the robot's joints within ``robot_noise`` of home. The
  fruit is **balanced**: each reset takes the fruit with the fewest successful episodes so far
  (ties broken by the seeded RNG), so ``python -m recipes.collect task=pick_fruit demos=80`` records
  10 episodes of each fruit, whether or not some expert attempts fail (a failed attempt's fruit
  is simply drawn again). The counts are per env (``core.fruit_successes``), so a collection
  resumed in a new process is balanced only over the episodes recorded after the restart.
  ``core.fruit`` names the current fruit (also ``info["fruit"]`` of ``core.step``).
* Variations k = 0..15: robot at home, fruit ``FRUITS[k % 8]`` (every fruit twice) at the centre
  of cell k of a 4 x 4 grid over the same area (x index ``k // 4``, y index ``k % 4``), yaw
  ``(k % 4) * 45 - 45`` deg.
* Validation variations j = 0..8: robot at home, fruit ``FRUITS[j % 8]`` (the apple twice) at
  interior corner j of that grid (:func:`tasks.sim.core.val_point`: x in {0.40, 0.45, 0.50} by
  ``j // 3``, y in {-0.05, 0.0, 0.05} by ``j % 3``), yaw ``(j % 4) * 45 - 45`` deg. Like the test
  variations they are stateless: neither reads nor counts ``fruit_successes``.
* Success: the fruit's centre is at least 5 cm above its resting height while both fingers touch
  it. The episode terminates on success; step limit 60 (12 s).
* Expert (:class:`tasks.experts.PickExpert`): approach above the fruit (jaws across the
  banana's or lemon's narrow side), descend to 5 mm below its centre, close, lift.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from tasks import register_task
from tasks.sim import ArmTask, grid_point, val_point
from tasks.sim.grasp import GRIP_CONTACT, body_yaw, fingers_touch, grasp_height
from tasks.experts import PICK_PRIVILEGED, PickExpert, pick_privileged

__all__ = ["PickFruit", "FRUITS"]

AREA_LOW = np.array([0.35, -0.10])
AREA_HIGH = np.array([0.55, 0.10])
LIFT = 0.05
FOOT_Z = 0.001  # round fruits rest on a 4 mm foot; the round geom's bottom is 1 mm above the table
SPHERE, ELLIPSOID, CAPSULE, CYL = (mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_ELLIPSOID,
                                   mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER)
STEM = [0.35, 0.22, 0.1, 1.0]
LEAF = [0.2, 0.55, 0.15, 1.0]

# name: (rest height of the body origin (m), mass (kg), jaw yaw offset (rad) or None, geoms)
# each geom: (type, size, pos, rgba, collides, axis_yaw): a capsule with axis_yaw lies along that
# direction in the horizontal plane (None: the geom's own axes are the body's)
FRUIT_SPECS: dict[str, tuple] = {
    "apple": (0.036 + FOOT_Z, 0.15, None, [
        (SPHERE, [0.036], [0, 0, 0], [0.78, 0.1, 0.1, 1], True, None),
        (CAPSULE, [0.003, 0.008], [0, 0, 0.038], STEM, False, None)]),
    "banana": (0.017, 0.12, math.pi / 2, [
        (CAPSULE, [0.017, 0.035], [0, 0, 0], [0.95, 0.85, 0.25, 1], True, 0.0),
        (CAPSULE, [0.016, 0.03], [0.062, 0.013, 0], [0.95, 0.85, 0.25, 1], True, 0.45),
        (CAPSULE, [0.016, 0.03], [-0.062, 0.013, 0], [0.95, 0.85, 0.25, 1], True, -0.45),
        (SPHERE, [0.008], [0.09, 0.027, 0], STEM, False, None),
        (SPHERE, [0.008], [-0.09, 0.027, 0], STEM, False, None)]),
    "lemon": (0.026 + FOOT_Z, 0.1, math.pi / 2, [
        (ELLIPSOID, [0.034, 0.026, 0.026], [0, 0, 0], [0.98, 0.9, 0.2, 1], True, None),
        (SPHERE, [0.006], [0.033, 0, 0], [0.85, 0.8, 0.15, 1], False, None)]),
    "orange": (0.037 + FOOT_Z, 0.15, None, [
        (SPHERE, [0.037], [0, 0, 0], [1.0, 0.5, 0.05, 1], True, None)]),
    "peach": (0.032 + FOOT_Z, 0.12, None, [
        (SPHERE, [0.032], [0, 0, 0], [0.96, 0.6, 0.45, 1], True, None)]),
    "pear": (0.03 + FOOT_Z, 0.14, None, [
        (ELLIPSOID, [0.032, 0.032, 0.03], [0, 0, 0], [0.7, 0.8, 0.25, 1], True, None),
        (ELLIPSOID, [0.021, 0.021, 0.03], [0, 0, 0.035], [0.7, 0.8, 0.25, 1], True, None),
        (CAPSULE, [0.003, 0.01], [0, 0, 0.072], STEM, False, None)]),
    "plum": (0.028 + FOOT_Z, 0.07, None, [
        (ELLIPSOID, [0.025, 0.025, 0.028], [0, 0, 0], [0.38, 0.1, 0.35, 1], True, None)]),
    "strawberry": (0.024 + FOOT_Z, 0.03, None, [
        (ELLIPSOID, [0.02, 0.02, 0.024], [0, 0, 0], [0.86, 0.08, 0.12, 1], True, None),
        (CYL, [0.014, 0.003], [0, 0, 0.023], LEAF, False, None)]),
}
FRUITS = tuple(FRUIT_SPECS)


def _horizontal_axis_quat(yaw: float) -> np.ndarray:
    """Quaternion (w, x, y, z) turning local z onto the horizontal direction at ``yaw``: Rz(yaw) Ry(90 deg)."""
    qz = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    qy = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0])
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, qz, qy)
    return out


def _park(i: int, rest_z: float) -> list[float]:
    """Where fruit ``i`` waits, parked: on the floor under the table, out of both cameras' view."""
    return [0.0 + 0.12 * i, 0.35, -0.75 + rest_z]


@register_task("pick_fruit")
class PickFruit(ArmTask):
    """Pick one of eight fruits (balanced over random resets): success when lifted >= 5 cm and held."""

    default_max_steps = 60
    expert_class = PickExpert
    privileged_names = PICK_PRIVILEGED  # what PickExpert reads (tasks/experts.py)

    def __init__(self, config=None, seed=None):
        super().__init__(config, seed)
        self.fruit = FRUITS[0]
        self.fruit_successes = np.zeros(len(FRUITS), dtype=np.int64)
        self._counted = False
        self._rest_z = 0.0

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        for i, (name, (rest_z, mass, _, geoms)) in enumerate(FRUIT_SPECS.items()):
            body = spec.worldbody.add_body(name=name, pos=_park(i, rest_z))
            body.add_freejoint(name=name)
            body.add_geom(name=f"{name}_foot", type=CYL, size=[0.012, 0.002, 0], pos=[0, 0, 0.002 - rest_z],
                          rgba=geoms[0][3], mass=0.001, contype=1, conaffinity=3, friction=[1.0, 0.01, 0.001])
            collide_mass = mass / sum(g[4] for g in geoms)
            for j, (gtype, size, pos, rgba, collides, axis_yaw) in enumerate(geoms):
                geom = body.add_geom(name=f"{name}_{j}", type=gtype, size=list(size) + [0] * (3 - len(size)),
                                     pos=pos, rgba=rgba, mass=collide_mass if collides else 0.001,
                                     contype=1 if collides else 0, conaffinity=3 if collides else 0,
                                     friction=[1.2, 0.01, 0.001], condim=4 if collides else 3,
                                     **GRIP_CONTACT)
                if axis_yaw is not None:  # local z (the capsule axis) -> (cos a, sin a, 0)
                    geom.quat = _horizontal_axis_quat(axis_yaw)

    def place_objects(self, variation: int | None, split: str = "test") -> None:
        if variation is None:
            fewest = np.flatnonzero(self.fruit_successes == self.fruit_successes.min())
            index = int(self.rng.choice(fewest))
            xy = self.rng.uniform(AREA_LOW, AREA_HIGH)
            yaw = self.rng.uniform(-np.pi / 2, np.pi / 2)
        else:
            index = variation % len(FRUITS)
            point = grid_point if split == "test" else val_point
            xy, yaw = point(variation, AREA_LOW, AREA_HIGH), math.radians((variation % 4) * 45 - 45)
        for i, (name, spec) in enumerate(FRUIT_SPECS.items()):
            if i != index:
                self.park_body(name, _park(i, spec[0]))
        self.fruit = FRUITS[index]
        self._rest_z = FRUIT_SPECS[self.fruit][0]
        self.set_free_body(self.fruit, [xy[0], xy[1], self._rest_z], yaw)
        self._counted = False

    def step(self, action):
        """As :meth:`tasks.sim.ArmTask.step`; also counts the fruit's success once per random episode."""
        obs, reward, terminated, truncated, info = super().step(action)
        if info["success"] and self.variation is None and not self._counted:
            self.fruit_successes[FRUITS.index(self.fruit)] += 1
            self._counted = True
        info["fruit"] = self.fruit
        return obs, reward, terminated, truncated, info

    # ---- privileged state for the expert ---------------------------------------------------------
    def grasp_pose(self) -> tuple[np.ndarray, float | None, float]:
        """``(tcp_pos [3], jaw_yaw or None, period)`` of a side grasp of the current fruit."""
        pos = self.data.body(self.fruit).xpos.copy()
        pos[2] = grasp_height(pos[2])
        offset = FRUIT_SPECS[self.fruit][2]
        yaw = None if offset is None else body_yaw(self, self.fruit) + offset
        return pos, yaw, math.pi

    def privileged_state(self) -> np.ndarray:
        return pick_privileged(self)

    def object_z(self) -> float:
        return float(self.data.body(self.fruit).xpos[2])

    def is_success(self) -> bool:
        return self.object_z() >= self._rest_z + LIFT and fingers_touch(self, self.fruit)
