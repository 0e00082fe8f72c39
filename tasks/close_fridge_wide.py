"""CloseFridgeWide: :mod:`tasks.close_fridge` over a wider start distribution.

close_fridge moves the fridge in an 8 x 10 cm box with its yaw within 10 deg, and every encoder
closes the door 81-96 % of the time (the random-weight ViT 81 %, the privileged-state bound 100 %):
too little room below the bound to rank encoders. This variant keeps the fridge, the door, the
success (hinge angle <= 3 deg), the expert and the 60 steps, and widens where the fridge stands
(the expert closes the door over all of it, mapped on a 7 x 8 grid of places at yaw 25, 45 and
65 deg, both hinge sides, doors at 30 and 80 deg):

* random resets: front centre x in [0.33, 0.51] m, y in [0.04, 0.28] m (18 x 24 cm), yaw
  45 +- 20 deg, door angle in [25, 85] deg, either hinge side;
* test variations k = 0..15: hinge ``"right" if k % 2 == 0 else "left"``, door 35 or 75 deg
  (``(k // 2) % 2``), front centre at corner ``c = k // 4`` of x in {0.36, 0.48}, y in
  {0.07, 0.25}, yaw 45 deg + (15, -15, -15, 15)[c];
* validation variations j = 0..8: x in {0.35, 0.42, 0.49} (``j // 3``), y in {0.09, 0.16, 0.23}
  (``j % 3``), yaw 45 deg + (-10, 0, 10)[j % 3], hinge ``"right" if j % 2 == 0 else "left"``, door
  45 or 80 deg (``(j // 2) % 2``).

Example:
    >>> import math, tasks
    >>> core = tasks.make_sim("close_fridge_wide", image_size=16)
    >>> core.set_variation(5)
    >>> _ = core.reset()
    >>> core.side, round(math.degrees(core.door_angle())), round(math.degrees(core.fridge_yaw))
    ('left', 35, 30)
"""

from __future__ import annotations

import math

from tasks import register_task
from tasks.close_fridge import CloseFridge, FridgeLayout

__all__ = ["CloseFridgeWide", "WIDE"]

_deg = math.radians
#: close_fridge_wide's layout
WIDE = FridgeLayout(
    loc_low=(0.33, 0.04), loc_high=(0.51, 0.28), yaw_range=_deg(20.0), angle_range=(_deg(25.0), _deg(85.0)),
    var_x=(0.36, 0.48), var_y=(0.07, 0.25), var_yaw=(_deg(15.0), _deg(-15.0), _deg(-15.0), _deg(15.0)),
    var_angles=(_deg(35.0), _deg(75.0)),
    val_x=(0.35, 0.42, 0.49), val_y=(0.09, 0.16, 0.23), val_yaw=(_deg(-10.0), 0.0, _deg(10.0)),
    val_angles=(_deg(45.0), _deg(80.0)))


@register_task("close_fridge_wide")
class CloseFridgeWide(CloseFridge):
    """close_fridge with the fridge anywhere in an 18 x 24 cm box at 45 +- 20 deg (see the module docstring)."""

    variant_of = "close_fridge"

    layout = WIDE
