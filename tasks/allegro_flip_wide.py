"""AllegroFlipWide: :mod:`tasks.allegro_flip` with the cube anywhere the two pushing fingers can tip
it, and one target face.

allegro_flip counts any other face up as success, the cube knocked off the palm included, and puts
the cube in a 1.9 x 4.4 cm box that the fingers' sweep covers wherever they go: every encoder scores
100 % there. This variant keeps the cube, the expert, the 50 steps and the splits' layout, and

* widens the placement box to where the expert tips the cube toward the wrist and it stays on the
  palm, mapped on a 7 x 11 grid at yaw 0 and +-20 deg: x in [-0.045, 0.005] m, y in
  [-0.045, 0.015] m (5 x 6 cm); random resets keep the yaw in [-20, 20] deg, the fixed
  variations (centres of a 4 x 4 grid over the box; validation: its interior corners) yaw 0;
* counts one face only: success when the face that looked away from the wrist at the reset (the
  cube's +x face) points up (within 25 deg of world +z) and the cube still rests on the palm (its
  centre within 1 cm of its resting height): the cube tipped toward the wrist, not rolled
  sideways or dropped.

Example:
    >>> import tasks
    >>> core = tasks.make_sim("allegro_flip_wide", image_size=16)
    >>> core.set_variation(0)
    >>> _ = core.reset()
    >>> [round(float(v), 4) for v in core.cube_pos()[:2]], core.is_success()
    ([-0.0387, -0.0375], False)
"""

from __future__ import annotations

import numpy as np

from tasks import register_task
from tasks.allegro_flip import HALF, UPRIGHT_COS, AllegroFlip
from tasks.sim.hand import PALM_TOP

__all__ = ["AllegroFlipWide", "WIDE_LOW", "WIDE_HIGH"]

WIDE_LOW = np.array([-0.045, -0.045])
WIDE_HIGH = np.array([0.005, 0.015])
TARGET_FACE = (0, 1.0)  # the cube's +x axis up: tipped about its near (wrist-side) bottom edge
ON_PALM = 0.01  # m: the cube's centre within this of its resting height


@register_task("allegro_flip_wide")
class AllegroFlipWide(AllegroFlip):
    """allegro_flip over a 5 x 6 cm box, success only with the far face up and the cube on the palm."""

    variant_of = "allegro_flip"

    area = (WIDE_LOW, WIDE_HIGH)

    def is_success(self) -> bool:
        axis, sign, cos = self.up_face()
        resting = abs(self.cube_pos()[2] - (PALM_TOP + HALF)) <= ON_PALM
        return (axis, sign) == TARGET_FACE and cos >= UPRIGHT_COS and resting
