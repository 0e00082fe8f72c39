"""AllegroReachWide: :mod:`tasks.allegro_reach` with the object anywhere the index fingertip can
reach, and the fingertip on the object's top.

allegro_reach places the object in a 2.8 x 2.2 cm patch, and its success radius is 2.2 cm: a
fingertip parked over the patch's centre is within reach of every placement, so a policy that
never looks solves it, and every encoder scores 100 % (the task measures nothing). This variant
keeps the objects, the splits' layout and the 50 steps, and

* widens the placement box to the index fingertip's whole reach on the palm, mapped with the
  expert on a 9 x 9 grid: x in [-0.046, -0.002] m, y in [-0.064, -0.016] m (4.4 x 4.8 cm). The
  fixed variations k = 0..15 are the centres of the 4 x 4 grid over that box, validation
  variation j its interior corner j, as in allegro_reach;
* asks for a touch: success when the fingertip's sphere centre is within 1.5 cm of the centre of
  the object's top (the 1.2 cm fingertip radius + 3 mm: the fingertip on the top, at most 9 mm
  off its centre), instead of 2.2 cm; the expert presses onto the top instead of stopping 4 mm
  above it. A fingertip parked over the box's centre now reaches 4 of the 16 variations (the
  central cells), not 16.

The distractor of ``distractor=<name>`` sits at (-0.024, 0.014) m, beside the box.

Example:
    >>> import tasks
    >>> core = tasks.make_sim("allegro_reach_wide", image_size=16)
    >>> core.set_variation(0)
    >>> _ = core.reset()
    >>> [round(float(v), 4) for v in core.object_top()[:2]]
    [-0.0405, -0.058]
"""

from __future__ import annotations

import numpy as np

from tasks import register_task
from tasks.allegro_reach import TIP_RADIUS, AllegroReach, AllegroReachExpert

__all__ = ["AllegroReachWide", "AllegroReachWideExpert", "WIDE_LOW", "WIDE_HIGH", "TOUCH_RADIUS"]

WIDE_LOW = np.array([-0.046, -0.064])
WIDE_HIGH = np.array([-0.002, -0.016])
TOUCH_RADIUS = TIP_RADIUS + 0.003


class AllegroReachWideExpert(AllegroReachExpert):
    """allegro_reach's expert, descending 2 mm into the top (the static object stops the fingertip on it)."""

    clearance = -0.002


@register_task("allegro_reach_wide")
class AllegroReachWide(AllegroReach):
    """allegro_reach over the index fingertip's whole reach on the palm (4.4 x 4.8 cm instead of 2.8 x 2.2),
    success on a touch of the top (1.5 cm instead of 2.2 cm)."""

    variant_of = "allegro_reach"
    expert_class = AllegroReachWideExpert
    area = (WIDE_LOW, WIDE_HIGH)
    success_radius = TOUCH_RADIUS
    distractor_xy = np.array([-0.024, 0.014])
