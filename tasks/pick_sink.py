"""PickSink: lift a detergent bottle out of a sink cluttered with toy plates, mugs and silverware.

* Sink: a stainless basin of boxes standing on the table, inner 30 x 40 cm (x in [0.31, 0.61] m,
  y in [-0.20, 0.20] m), floor top at z = 2 cm, rim at z = 11 cm.
* Bottle: a blue detergent bottle (flat box 6 x 4 x 15 cm with a white neck and cap, 250 g)
  standing on the sink floor, its top 6 cm above the rim.
* Clutter: up to two toy plates (12 cm), two mugs (6.4 cm, 7 cm tall, with handles) and a fork,
  a spoon and a knife lying on the sink floor. Each reset draws a clutter seed; from it come how
  many of each (1-2 plates, 1-2 mugs, 2-3 pieces of silverware) and where they lie (uniform
  positions and yaws, no two overlapping, none over the bottle): the arrangement varies without
  bound. Unused pieces wait under the table, out of view, parked
  (:meth:`tasks.sim.ArmTask.park_body`). Clutter collides through hidden boxes
  (box-box contacts rest flat), drawn as cylinders/ellipsoids.
* Random resets: bottle uniformly in x in [0.37, 0.55] m, y in [-0.14, 0.14] m with yaw in
  [-90, 90] deg; a fresh clutter seed from the task RNG; robot joints within ``robot_noise`` of home.
* Variations k = 0..15: robot at home, bottle at the centre of cell k of a 4 x 4 grid over the
  bottle area (x index ``k // 4``, y index ``k % 4``), yaw ``(k % 4) * 30 - 45`` deg, clutter seed
  ``1000 + k``.
* Validation variations j = 0..8: robot at home, bottle at interior corner j of that grid
  (:func:`tasks.sim.core.val_point`: x in {0.415, 0.46, 0.505} by ``j // 3``, y in
  {-0.07, 0.0, 0.07} by ``j % 3``), yaw ``(j % 4) * 30 - 45`` deg, clutter seed ``2000 + j``.
* Success: the bottle's lowest point is above the sink rim (z > 11 cm) while both fingers touch
  it. The episode terminates on success; step limit 60 (12 s).
* Expert (:class:`tasks.experts.PickExpert`): approach above the bottle with the jaws across its
  4 cm side, descend until the TCP is 4 cm below the bottle top (finger tips stay above the rim
  and the clutter), close, lift 15 cm.
* Controller: the paper uses the wider MLP [512, 256, 128] for this task
  (``PickSink.controller_hidden``).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from tasks import register_task
from tasks.sim import ArmTask, grid_point, val_point
from tasks.sim.grasp import GRIP_CONTACT, body_yaw, fingers_touch
from tasks.experts import PICK_PRIVILEGED, PickExpert, pick_privileged

__all__ = ["PickSink", "clutter_layout"]

SINK_CENTRE = np.array([0.46, 0.0])
INNER = np.array([0.15, 0.20])  # inner half sizes (x, y), m
FLOOR, RIM, WALL = 0.02, 0.11, 0.015  # floor top, rim height, wall half-thickness
BOTTLE = np.array([0.03, 0.02, 0.075])  # half sizes
AREA_LOW, AREA_HIGH = np.array([0.37, -0.14]), np.array([0.55, 0.14])
GRASP_BELOW_TOP = 0.04
BOX, CYL, ELL = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_ELLIPSOID
STEEL = [0.72, 0.74, 0.77, 1.0]
HIDDEN = 3  # geom group not drawn by default: collision boxes under the visual shapes

# clutter piece: (kind, footprint discs [(along, radius)], rest height of the body origin)
PLATES = ("plate_a", "plate_b")
MUGS = ("mug_a", "mug_b")
SILVER = ("fork", "spoon", "knife")
FOOTPRINT = {"plate": [(0.0, 0.062)], "mug": [(0.0, 0.05)],
             "silver": [(-0.06, 0.014), (-0.02, 0.014), (0.02, 0.014), (0.06, 0.016)]}
REST_Z = {"plate": FLOOR + 0.006, "mug": FLOOR + 0.035, "silver": FLOOR + 0.003}
BOTTLE_DISC = 0.05


def _kind(name: str) -> str:
    return "plate" if name in PLATES else "mug" if name in MUGS else "silver"


def clutter_layout(seed: int, bottle_xy, max_tries: int = 200) -> dict[str, tuple[float, float, float] | None]:
    """The clutter arrangement of a seed: ``{piece: (x, y, yaw) or None (not used)}``.

    Pieces are placed biggest first at uniform positions/yaws inside the sink; a draw that
    overlaps the bottle, a wall or an earlier piece is redrawn (a piece that finds no room in
    ``max_tries`` draws is left out).

    Example:
        >>> layout = clutter_layout(1000, (0.46, 0.0))
        >>> layout == clutter_layout(1000, (0.46, 0.0))
        True
    """
    rng = np.random.default_rng(seed)
    use = (list(PLATES[: rng.integers(1, 3)]) + list(MUGS[: rng.integers(1, 3)])
           + list(rng.permutation(SILVER)[: rng.integers(2, 4)]))
    discs = [(np.asarray(bottle_xy, dtype=np.float64), BOTTLE_DISC)]
    layout: dict[str, tuple[float, float, float] | None] = {name: None for name in PLATES + MUGS + SILVER}
    for name in use:
        for _ in range(max_tries):
            xy = SINK_CENTRE + rng.uniform(-INNER, INNER)
            yaw = float(rng.uniform(-np.pi, np.pi))
            axis = np.array([math.cos(yaw), math.sin(yaw)])
            mine = [(xy + along * axis, r) for along, r in FOOTPRINT[_kind(name)]]
            inside = all(np.all(np.abs(c - SINK_CENTRE) <= INNER - r) for c, r in mine)
            if inside and all(np.linalg.norm(c - c2) > r + r2 for c, r in mine for c2, r2 in discs):
                discs += mine
                layout[name] = (float(xy[0]), float(xy[1]), yaw)
                break
    return layout


def _park(i: int) -> list[float]:
    return [0.0 + 0.15 * i, -0.35]


@register_task("pick_sink")
class PickSink(ArmTask):
    """Lift a detergent bottle clear of a cluttered sink: success when its bottom is above the rim."""

    default_max_steps = 60
    expert_class = PickExpert
    privileged_names = PICK_PRIVILEGED  # what PickExpert reads (tasks/experts.py)
    controller_hidden = (512, 256, 128)

    def __init__(self, config=None, seed=None):
        super().__init__(config, seed)
        self.clutter_seed = 0

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        wb = spec.worldbody
        cx, cy = SINK_CENTRE
        ox, oy = INNER + 2 * WALL
        wb.add_geom(name="sink_floor", type=BOX, pos=[cx, cy, FLOOR / 2], size=[ox, oy, FLOOR / 2],
                    rgba=[0.6, 0.62, 0.65, 1], contype=1, conaffinity=3)
        hz = (RIM - FLOOR) / 2
        for name, pos, size in (("sink_wall_near", [cx - INNER[0] - WALL, cy], [WALL, oy]),
                                ("sink_wall_far", [cx + INNER[0] + WALL, cy], [WALL, oy]),
                                ("sink_wall_right", [cx, cy - INNER[1] - WALL], [INNER[0], WALL]),
                                ("sink_wall_left", [cx, cy + INNER[1] + WALL], [INNER[0], WALL])):
            wb.add_geom(name=name, type=BOX, pos=[pos[0], pos[1], FLOOR + hz], size=[size[0], size[1], hz],
                        rgba=STEEL, contype=1, conaffinity=3)
        bottle = wb.add_body(name="bottle", pos=[cx, cy, FLOOR + BOTTLE[2]])
        bottle.add_freejoint(name="bottle")
        bottle.add_geom(name="bottle", type=BOX, size=BOTTLE, mass=0.25, rgba=[0.1, 0.42, 0.85, 1],
                        contype=1, conaffinity=3, friction=[1.2, 0.01, 0.001], condim=4,
                        **GRIP_CONTACT)
        bottle.add_geom(name="bottle_label", type=BOX, size=[0.0005, 0.014, 0.035], pos=[BOTTLE[0], 0, -0.01],
                        rgba=[0.95, 0.95, 0.95, 1], contype=0, conaffinity=0, mass=0.001)
        bottle.add_geom(name="bottle_neck", type=CYL, size=[0.011, 0.012, 0], pos=[0, 0, BOTTLE[2] + 0.012],
                        rgba=[0.95, 0.95, 0.95, 1], contype=0, conaffinity=0, mass=0.005)
        bottle.add_geom(name="bottle_cap", type=CYL, size=[0.013, 0.007, 0], pos=[0, 0, BOTTLE[2] + 0.03],
                        rgba=[0.9, 0.15, 0.15, 1], contype=0, conaffinity=0, mass=0.005)
        for i, name in enumerate(PLATES + MUGS + SILVER):
            self._add_piece(wb, name, _kind(name), i)

    def _add_piece(self, wb, name: str, kind: str, i: int) -> None:
        body = wb.add_body(name=name, pos=_park(i) + [-0.75 + REST_Z[kind] - FLOOR])
        body.add_freejoint(name=name)
        vis = dict(contype=0, conaffinity=0, mass=0.001)
        col = dict(contype=1, conaffinity=3, group=HIDDEN, rgba=[1, 1, 1, 1], friction=[0.8, 0.01, 0.001])
        if kind == "plate":
            body.add_geom(name=f"{name}_col", type=BOX, size=[0.043, 0.043, 0.006], mass=0.08, **col)
            body.add_geom(name=f"{name}_rim", type=CYL, size=[0.06, 0.006, 0], rgba=[0.95, 0.95, 0.92, 1], **vis)
            body.add_geom(name=f"{name}_well", type=CYL, size=[0.04, 0.0065, 0], rgba=[0.84, 0.86, 0.9, 1], **vis)
        elif kind == "mug":
            colour = [0.8, 0.2, 0.15, 1] if name == "mug_a" else [0.15, 0.6, 0.55, 1]
            body.add_geom(name=f"{name}_col", type=BOX, size=[0.022, 0.022, 0.035], mass=0.1, **col)
            body.add_geom(name=f"{name}_body", type=CYL, size=[0.032, 0.035, 0], rgba=colour, **vis)
            body.add_geom(name=f"{name}_inside", type=CYL, size=[0.027, 0.0005, 0], pos=[0, 0, 0.035],
                          rgba=[0.2, 0.12, 0.08, 1], **vis)
            body.add_geom(name=f"{name}_handle", type=BOX, size=[0.009, 0.004, 0.022], pos=[0.039, 0, 0],
                          rgba=colour, **vis)
        else:  # silverware: handle along x, head at +x
            body.add_geom(name=f"{name}_col", type=BOX, size=[0.075, 0.007, 0.003], mass=0.03, **col)
            body.add_geom(name=f"{name}_handle", type=BOX, size=[0.05, 0.006, 0.003], pos=[-0.025, 0, 0],
                          rgba=STEEL, **vis)
            if name == "spoon":
                body.add_geom(name="spoon_head", type=ELL, size=[0.022, 0.014, 0.004], pos=[0.045, 0, 0],
                              rgba=STEEL, **vis)
            elif name == "fork":
                for j, y in enumerate((-0.0075, -0.0025, 0.0025, 0.0075)):
                    body.add_geom(name=f"fork_tine{j}", type=BOX, size=[0.02, 0.0014, 0.0015],
                                  pos=[0.045, y, 0], rgba=STEEL, **vis)
            else:
                body.add_geom(name="knife_blade", type=BOX, size=[0.04, 0.009, 0.0012], pos=[0.045, 0.002, 0],
                              rgba=[0.82, 0.83, 0.86, 1], **vis)

    def place_objects(self, variation: int | None, split: str = "test") -> None:
        if variation is None:
            xy = self.rng.uniform(AREA_LOW, AREA_HIGH)
            yaw = self.rng.uniform(-np.pi / 2, np.pi / 2)
            self.clutter_seed = int(self.rng.integers(2**31))
        else:
            xy = (grid_point if split == "test" else val_point)(variation, AREA_LOW, AREA_HIGH)
            yaw = math.radians((variation % 4) * 30 - 45)
            self.clutter_seed = (1000 if split == "test" else 2000) + variation
        self.set_free_body("bottle", [xy[0], xy[1], FLOOR + BOTTLE[2]], yaw)
        for i, (name, pose) in enumerate(clutter_layout(self.clutter_seed, xy).items()):
            z = REST_Z[_kind(name)]
            if pose is None:
                self.park_body(name, _park(i) + [-0.75 + z - FLOOR])
            else:
                self.set_free_body(name, [pose[0], pose[1], z], pose[2])

    # ---- privileged state for the expert ---------------------------------------------------------
    def bottle_bottom(self) -> float:
        """Height (m) of the bottle's lowest corner."""
        body = self.data.body("bottle")
        rot = body.xmat.reshape(3, 3)
        return float(body.xpos[2] - np.abs(rot[2]) @ BOTTLE)

    def grasp_pose(self) -> tuple[np.ndarray, float, float]:
        """``(tcp_pos [3], jaw_yaw, period)``: across the bottle's 4 cm side, 4 cm below its top."""
        pos = self.data.body("bottle").xpos.copy()
        pos[2] += BOTTLE[2] - GRASP_BELOW_TOP
        return pos, body_yaw(self, "bottle") + math.pi / 2, math.pi

    def privileged_state(self) -> np.ndarray:
        return pick_privileged(self)

    def object_z(self) -> float:
        return float(self.data.body("bottle").xpos[2])

    def is_success(self) -> bool:
        return self.bottle_bottom() > RIM and fingers_touch(self, "bottle")
