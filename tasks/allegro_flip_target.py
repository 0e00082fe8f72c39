"""AllegroFlipTarget: two cubes on the palm, flip the marked one and leave the other standing.

:mod:`tasks.allegro_flip` and :mod:`tasks.allegro_flip_wide` rank nothing: the expert's sweep tips
the one cube wherever it lies, so a controller that never looks (``controller.use_image=false``)
flips it as often as any encoder. Here the motion depends on what only the camera shows:

* Two 3 cm orange cubes rest side by side on the palm, one in the lane between the index and
  middle fingers (world y ~ -0.024 m), the other in the lane between the middle and ring fingers
  (y ~ +0.024 m). The target carries a blue square (8 mm, ``marker``) on its top face; which
  lane holds it is the variation's ``side``; the proprio is the same either way. ``cue="colour"``
  makes the other cube blue instead (an easier cue: every encoder tells the colours apart).
* Random resets draw the side, the pair's x in [-0.027, -0.008] m and a common y shift in
  [-0.003, 0.003] m, each cube's yaw in [-10, 10] deg. The 16 fixed variations put the pair at the
  centres of a 4 x 4 grid over that box (yaw 0) with the target's side alternating like a
  chessboard (8 on each side, each side on every row and column of the grid); validation
  variation j sits at interior corner j of the grid, side ``j % 2``.
* Success: :mod:`tasks.allegro_flip_wide`'s on the target (its far face, the +x face at the reset,
  up within 25 deg, the cube still on the palm), while the other cube still stands on its bottom face (its +z axis
  within 25 deg of world +z) on the palm; the episode terminates on success; 50 steps.
* Expert: :class:`tasks.allegro_flip.AllegroFlipExpert`'s flip on the target with the two
  fingers on either side of its lane (index and middle, or middle and ring); the third finger and
  the thumb hold their reset pose.

A controller that cannot see which cube is marked flips the wrong cube, both or neither: it scores
about half at best. The one-cube tasks stay available by name.

Example:
    >>> import tasks
    >>> core = tasks.make_sim("allegro_flip_target", image_size=16)
    >>> core.set_variation(1)
    >>> _ = core.reset()
    >>> core.side, [round(float(v), 3) for v in core.cube_pos()[:2]], core.is_success()
    (1, [-0.025, 0.023], False)
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from tasks import register_task
from tasks.allegro_flip import HALF, SPREAD, UPRIGHT_COS, AllegroFlipExpert
from tasks.allegro_flip_wide import ON_PALM, AllegroFlipWide
from tasks.sim import grid_point, val_point
from tasks.sim.hand import PALM_TOP, HandConfig

__all__ = ["AllegroFlipTarget", "AllegroFlipTargetConfig", "LANE_Y", "PAIR_LOW", "PAIR_HIGH"]

LANE_Y = 0.024  # m: each cube's lane centre off the middle finger's line (world y = -LANE_Y, +LANE_Y)
PAIR_LOW = np.array([-0.027, -0.003])  # the pair's x and common y shift (m)
PAIR_HIGH = np.array([-0.008, 0.003])
MAX_YAW = np.deg2rad(10.0)
#: each side's two pushing fingers, the outer one first; the outer finger's lane ends LANE_END m
#: from the middle finger's line, the middle finger's lane SPLIT m from it
PUSHERS_OF = {0: ("ff", "mf"), 1: ("rf", "mf")}
LANE_END, SPLIT = 0.022, 0.018
ORANGE, BLUE = [0.95, 0.45, 0.08, 1.0], [0.15, 0.35, 0.9, 1.0]
CUES = ("marker", "colour")


@dataclass
class AllegroFlipTargetConfig(HandConfig):
    """Settings of allegro_flip_target: :class:`tasks.sim.hand.HandConfig`'s, and

    Args:
        cue: what tells the target from the other cube: ``"marker"`` (both cubes orange, a blue
            square on the target's top face) or ``"colour"`` (the target orange, the other cube blue).
        marker: the marker's width (m), ``cue="marker"`` only; at most the cube's 3 cm face.
    """

    cue: str = "marker"
    marker: float = 0.008

    def __post_init__(self):
        super().__post_init__()
        if self.cue not in CUES:
            raise ValueError(f"cue={self.cue!r}; choose one of {CUES}")
        if not (0.0 < self.marker <= 2 * HALF):
            raise ValueError(f"marker={self.marker} m is outside (0, {2 * HALF}]; pick e.g. 0.008")


class AllegroFlipTargetExpert(AllegroFlipExpert):
    """AllegroFlipExpert on the target cube, with the two fingers either side of its lane."""

    def lanes(self, core, cube: np.ndarray) -> dict[str, float]:
        """The outer tip SPREAD outside the cube's centre line, the middle one inside, each in its lane."""
        sign = 1.0 if core.side == 1 else -1.0  # the lane's side of the middle finger's line
        outer, middle = PUSHERS_OF[core.side]
        return {outer: sign * max(sign * cube[1] + SPREAD, LANE_END), middle: sign * min(sign * cube[1] - SPREAD, SPLIT)}


@register_task("allegro_flip_target")
class AllegroFlipTarget(AllegroFlipWide):
    """Flip the marked cube of two (which lane it is in varies), leave the other one standing."""

    variant_of = "allegro_flip"
    expert_class = AllegroFlipTargetExpert
    #: what the expert reads: the target's centre and up axis, the other cube's, the fingertips that
    #: push (index, middle, ring); the target's y tells the side
    privileged_names = ("cube_x", "cube_y", "cube_z", "axis_x_up", "axis_y_up", "axis_z_up",
                        "other_x", "other_y", "other_z", "other_axis_x_up", "other_axis_y_up", "other_axis_z_up",
                        *(f"{f}_tip_{c}" for f in ("ff", "mf", "rf") for c in "xyz"))
    area = (PAIR_LOW, PAIR_HIGH)

    config_class = AllegroFlipTargetConfig

    def __init__(self, config=None, seed=None):
        self.side = 0
        super().__init__(config, seed)

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        marker = self.config.cue == "marker"
        for name, y, rgba in (("cube", -LANE_Y, ORANGE), ("other", LANE_Y, ORANGE if marker else BLUE)):
            body = spec.worldbody.add_body(name=name, pos=[-0.02, y, PALM_TOP + HALF])
            body.add_freejoint(name=name)
            body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=[HALF] * 3, mass=0.03, rgba=rgba,
                          contype=1, conaffinity=3, friction=[1.0, 0.01, 0.001])
        if marker:  # a thin blue square on the target's top face: seen, never touched
            w = self.config.marker / 2
            spec.body("cube").add_geom(name="marker", type=mujoco.mjtGeom.mjGEOM_BOX, size=[w, w, 0.0005],
                                       pos=[0, 0, HALF], rgba=BLUE, contype=0, conaffinity=0, mass=1e-4)

    def place_objects(self, variation: int | None, split: str = "test") -> None:
        if variation is None:
            (x, dy), self.side = self.rng.uniform(*self.area), int(self.rng.integers(2))
            yaws = self.rng.uniform(-MAX_YAW, MAX_YAW, size=2)
        elif split == "test":
            (x, dy), self.side, yaws = grid_point(variation, *self.area), (variation // 4 + variation) % 2, (0.0, 0.0)
        else:
            (x, dy), self.side, yaws = val_point(variation, *self.area), variation % 2, (0.0, 0.0)
        target_y = LANE_Y if self.side == 1 else -LANE_Y
        self.set_free_body("cube", [x, target_y + dy, PALM_TOP + HALF], yaws[0])
        self.set_free_body("other", [x, -target_y + dy, PALM_TOP + HALF], yaws[1])
        self._initial_up = (2, 1.0)

    def _up_axis(self, body: str) -> np.ndarray:
        return self.data.body(body).xmat.reshape(3, 3)[2]  # world z of each of the body's axes

    def privileged_state(self) -> np.ndarray:
        tips = (self.tip_pos(f) for f in ("ff", "mf", "rf"))
        return np.concatenate([self.cube_pos(), self._up_axis("cube"), self.data.body("other").xpos,
                               self._up_axis("other"), *tips]).astype(np.float32)

    def is_success(self) -> bool:
        """allegro_flip_wide's success on the target, and the other cube still standing on the palm."""
        other = self.data.body("other")
        standing = self._up_axis("other")[2] >= UPRIGHT_COS and abs(other.xpos[2] - (PALM_TOP + HALF)) <= ON_PALM
        return bool(super().is_success() and standing)
