"""AllegroReach: the index fingertip reaches the top of an object resting on the palm (the paper's
visual reaching with the multi-finger hand).

* Objects: a catalogue of primitive shapes x colours x sizes (:data:`CATALOGUE`). The fixed split:
  **seen** (the 8 training objects, :data:`SEEN`): cube and ball in yellow, red, green and blue,
  medium size; **unseen** (45 held-out objects, :data:`UNSEEN`): every shape (cube, ball,
  cylinder, capsule, ellipsoid) in every colour (yellow, red, green, blue, wood, white, purple,
  orange, black) at the small size, so none equals a training object in all three attributes.
  The object is fixed to the palm where it is placed (a static body: the finger touches, it does
  not knock it away).
* Placement: the object's centre uniformly in the 2.8 x 2.2 cm patch of the palm the index finger can
  reach (x in [-0.046, -0.018] m, y in [-0.054, -0.032] m in the world frame: behind the index
  finger's base), for random resets; the fixed variations k = 0..15 put it at the centre of
  cell k of a 4 x 4 grid over the patch, and validation variation j at interior corner j.
* Objects per variation: ``objects="seen"`` (default): random resets draw one of the 8 seen
  objects (demos: about 10 per object at 80 demos), variation k uses seen object ``k % 8``;
  ``objects="unseen"``: variation k uses unseen object ``(16 * unseen_block + k) % 45``
  (blocks 0, 1, 2 cover all 45); a catalogue name (``objects="yellow_cube"``) uses that object
  everywhere. ``distractor=<name>`` adds a second object on the palm's far side (the probe study).
* Success: the index fingertip's sphere centre within 2.2 cm of the centre of the object's top
  (the 1.2 cm fingertip radius + 1 cm); the episode terminates on success; 50 steps (10 s at 5 Hz).
* Expert: per-finger DLS IK on MuJoCo's Jacobian moves the index fingertip 3 cm above the object's
  top, then down onto it; the other fingers hold their pose.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import mujoco
import numpy as np

from tasks import register_task
from tasks.sim import grid_point, val_point
from tasks.sim.hand import PALM_TOP, HandConfig, HandTask
from tasks.experts import FingerIKExpert

__all__ = ["AllegroReach", "AllegroReachConfig", "CATALOGUE", "SEEN", "UNSEEN", "object_info"]

SHAPES = ("cube", "ball", "cylinder", "capsule", "ellipsoid")
COLOURS = {
    "yellow": (0.95, 0.80, 0.10), "red": (0.85, 0.10, 0.10), "green": (0.15, 0.65, 0.20),
    "blue": (0.15, 0.30, 0.85), "wood": (0.62, 0.45, 0.26), "white": (0.92, 0.92, 0.90),
    "purple": (0.55, 0.20, 0.70), "orange": (0.95, 0.50, 0.10), "black": (0.08, 0.08, 0.08),
}
SIZES = {"small": 0.8, "medium": 1.0}  # scale of the shape's base dimensions below
BASE = {  # MuJoCo geom size at scale 1 (m); every object is about 2.5 cm tall
    "cube": (0.0125, 0.0125, 0.0125), "ball": (0.0125, 0, 0), "cylinder": (0.011, 0.0125, 0),
    "capsule": (0.009, 0.0035, 0), "ellipsoid": (0.0135, 0.0105, 0.0125),
}
GEOM_TYPES = {"cube": mujoco.mjtGeom.mjGEOM_BOX, "ball": mujoco.mjtGeom.mjGEOM_SPHERE,
              "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
              "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID}


def _name(colour: str, shape: str, size: str) -> str:
    return f"{colour}_{shape}" if size == "medium" else f"{size}_{colour}_{shape}"


CATALOGUE: tuple[str, ...] = tuple(_name(c, s, z) for z in SIZES for s in SHAPES for c in COLOURS)
SEEN: tuple[str, ...] = tuple(_name(c, s, "medium") for s in ("cube", "ball") for c in ("yellow", "red", "green", "blue"))
UNSEEN: tuple[str, ...] = tuple(_name(c, s, "small") for s, c in itertools.product(SHAPES, COLOURS))
assert len(SEEN) == 8 and len(UNSEEN) == 45 and not set(SEEN) & set(UNSEEN)

AREA_LOW = np.array([-0.046, -0.054])
AREA_HIGH = np.array([-0.018, -0.032])
DISTRACTOR_XY = np.array([-0.03, 0.0])  # the palm's middle, beside the reachable patch
PARK = np.array([0.0, 0.0, -0.5])       # under the table: where unused object geoms wait
TIP_RADIUS = 0.012
SUCCESS_RADIUS = TIP_RADIUS + 0.01


def object_info(name: str) -> tuple[str, str, str]:
    """``(colour, shape, size)`` of a catalogue object name (``"small_blue_ball"`` -> blue, ball, small).

    Raises:
        ValueError: the name is not in :data:`CATALOGUE` (the message lists the valid forms).
    """
    parts = name.split("_") if isinstance(name, str) else []
    size = "small" if parts and parts[0] == "small" else "medium"
    parts = parts[1:] if size == "small" else parts
    if len(parts) != 2 or parts[0] not in COLOURS or parts[1] not in SHAPES:
        raise ValueError(f"unknown object {name!r}: use '<colour>_<shape>' or 'small_<colour>_<shape>' with colour in "
                         f"{list(COLOURS)} and shape in {list(SHAPES)}, or objects='seen' / 'unseen'")
    return parts[0], parts[1], size


def _geom_size(shape: str, size: str) -> np.ndarray:
    return np.array(BASE[shape], dtype=np.float64) * SIZES[size]


def _half_height(shape: str, size: str) -> float:
    s = _geom_size(shape, size)
    return float({"cube": s[2], "ball": s[0], "cylinder": s[1], "capsule": s[0] + s[1], "ellipsoid": s[2]}[shape])


@dataclass
class AllegroReachConfig(HandConfig):
    """Settings of allegro_reach: :class:`tasks.sim.hand.HandConfig`'s, and

    Args:
        objects: which objects resets draw: ``"seen"`` (the 8 training objects), ``"unseen"`` (the
            45 held-out ones) or one catalogue name like ``"yellow_cube"`` (every reset).
        unseen_block: ``objects="unseen"`` only: variation k uses unseen object
            ``16 * unseen_block + k`` (mod 45), so blocks 0, 1, 2 together cover all 45.
        distractor: a second catalogue object placed in the palm's middle (the probe study), or None.
    """

    objects: str = "seen"
    unseen_block: int = 0
    distractor: str | None = None

    def __post_init__(self):
        super().__post_init__()
        if self.objects not in ("seen", "unseen"):
            object_info(self.objects)
        if self.distractor is not None:
            object_info(self.distractor)
        if isinstance(self.unseen_block, bool) or self.unseen_block not in (0, 1, 2):
            raise ValueError(f"unseen_block={self.unseen_block!r} must be 0, 1 or 2")


class AllegroReachExpert(FingerIKExpert):
    """Index fingertip to 3 cm above the object's top, then onto it."""

    finger = "ff"
    #: m between the fingertip's sphere and the object's top at the end of the descent (negative: pressed onto it)
    clearance = 0.004

    def goal(self, core) -> np.ndarray:
        top = core.object_top()
        tip = core.tip_pos("ff")
        horiz = np.linalg.norm(top[:2] - tip[:2])
        hover = TIP_RADIUS + self.clearance + min(0.03, 2.0 * horiz)
        return top + np.array([0.0, 0.0, hover])


@register_task("allegro_reach")
class AllegroReach(HandTask):
    """Reach the top of a seen or unseen object on the palm with the index fingertip."""

    config_class = AllegroReachConfig
    default_max_steps = 50
    expert_class = AllegroReachExpert
    #: what AllegroReachExpert reads: the object's top and the index fingertip
    privileged_names = ("top_x", "top_y", "top_z", "ff_tip_x", "ff_tip_y", "ff_tip_z")
    # the paper reports seen and unseen objects apart: the task's own variations are the seen ones,
    # three blocks of the unseen objects (48 trials at 16 variations) cover all 45 of them
    eval_sets = {"unseen": tuple({"objects": "unseen", "unseen_block": b} for b in range(3))}
    #: the placement box ``(low, high)`` of the object's centre (world x, y in m) and the distractor's place
    area = (AREA_LOW, AREA_HIGH)
    distractor_xy = DISTRACTOR_XY

    def __init__(self, config=None, seed=None):
        self.object_name = SEEN[0]
        self._heights: dict[str, float] = {}
        super().__init__(config, seed)

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        # one static body per slot ("object", "distractor") with one geom per shape; a reset shows
        # the slot's shape (size and colour set in the model) and sends the other geoms under the table
        for slot in ("object", "distractor"):
            body = spec.worldbody.add_body(name=slot, pos=PARK.tolist())
            for shape in SHAPES:
                body.add_geom(name=f"{slot}_{shape}", type=GEOM_TYPES[shape], size=_geom_size(shape, "medium"),
                              rgba=[1, 1, 1, 1], contype=1, conaffinity=3, friction=[1.0, 0.01, 0.001])

    def object_for(self, variation: int | None) -> str:
        """The catalogue object of a reset (``variation`` None: drawn with ``self.rng``)."""
        objects = self.config.objects
        if objects == "seen":
            return SEEN[self.rng.integers(len(SEEN)) if variation is None else variation % len(SEEN)]
        if objects == "unseen":
            if variation is None:
                return UNSEEN[self.rng.integers(len(UNSEEN))]
            return UNSEEN[(16 * self.config.unseen_block + variation) % len(UNSEEN)]
        return objects

    def place_objects(self, variation: int | None, split: str = "test") -> None:
        if variation is None:
            xy = self.rng.uniform(*self.area)
        else:
            xy = (grid_point if split == "test" else val_point)(variation, *self.area)
        self.object_name = self.object_for(variation)
        self._show("object", self.object_name, xy)
        if self.config.distractor is not None:
            self._show("distractor", self.config.distractor, self.distractor_xy)
        else:
            self.model.body_pos[self.model.body("distractor").id] = PARK

    def _show(self, slot: str, name: str, xy) -> None:
        m = self.model
        colour, shape, size = object_info(name)
        for s in SHAPES:
            g = m.geom(f"{slot}_{s}").id
            if s == shape:
                m.geom_size[g] = _geom_size(s, size)
                m.geom_rgba[g] = (*COLOURS[colour], 1.0)
                m.geom_pos[g] = 0.0
            else:
                m.geom_pos[g] = PARK - np.array([0.0, 0.0, 0.2])  # 20 cm further below
        b = m.body(slot).id
        m.body_pos[b] = (xy[0], xy[1], PALM_TOP + _half_height(shape, size))
        self._heights[slot] = 2.0 * _half_height(shape, size)

    def object_top(self, slot: str = "object") -> np.ndarray:
        """World position ``[3]`` of the centre of the top of the object in ``slot``."""
        pos = self.data.body(slot).xpos.copy()
        pos[2] += 0.5 * self._heights[slot]
        return pos

    def privileged_state(self) -> np.ndarray:
        return np.concatenate([self.object_top(), self.tip_pos("ff")]).astype(np.float32)

    #: m: success when the index fingertip's sphere centre is this close to the centre of the object's top
    success_radius = SUCCESS_RADIUS

    def is_success(self) -> bool:
        return bool(np.linalg.norm(self.tip_pos("ff") - self.object_top()) <= self.success_radius)

    def reached_distractor(self) -> bool:
        """Whether the index fingertip is at the distractor's top (the probe study's second count)."""
        if self.config.distractor is None:
            return False
        return bool(np.linalg.norm(self.tip_pos("ff") - self.object_top("distractor")) <= self.success_radius)
