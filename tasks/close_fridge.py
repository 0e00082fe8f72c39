"""CloseFridge: push the open door of a toy fridge shut.

* Fridge: an open-fronted white carcass (18 cm wide, 16 cm deep, 26 cm tall; back, side, top and
  bottom panels and a shelf) welded to the table at the robot's front left, and a 1.5 cm door
  (300 g, a dark handle at its free edge) on a vertical hinge at one front corner. The front is
  turned by yaw 45 deg (about z) from facing the robot, so both the robot and the third-person
  table camera (front right) see into it. The hinge has damping and friction, so the door stays
  where it is left; its range is 0 (closed, flush with the carcass front) .. 100 deg (open).
* Random resets: fridge front centre uniform in x in [0.38, 0.46] m, y in [0.12, 0.22] m, yaw
  45 +- 10 deg; hinge side left or right with equal probability ("right" = the hinge at the
  fridge's right as one faces its front, the door's free edge on the left); door angle uniform
  in [30, 75] deg; robot joints uniform within ``robot_noise`` of home.
* Variations k = 0..15: robot at home, yaw 45 deg; hinge side ``"right" if k % 2 == 0 else
  "left"``; door angle ``40 deg if (k // 2) % 2 == 0 else 65 deg``; fridge front centre at corner
  ``c = k // 4`` of the location box, x in {0.40, 0.44} (``c // 2``), y in {0.14, 0.20} (``c % 2``).
  So every location sees both hinge sides at a small and a large opening angle.
* Validation variations j = 0..8: robot at home, yaw 45 deg; front centre on a 3 x 3 grid off the
  test corners, x in {0.39, 0.42, 0.45} (``j // 3``), y in {0.13, 0.17, 0.21} (``j % 3``); hinge
  ``"right" if j % 2 == 0 else "left"``; door ``50 deg if (j // 2) % 2 == 0 else 70 deg`` (test
  variations use 40 and 65 deg).
* Success: the door hinge angle is at most ``CLOSED_DEG`` = 3 deg (about 9 mm gap at the handle).
  The episode terminates on success; the step limit is 60 steps (12 s at 5 Hz).
* Expert (:class:`CloseFridgeExpert`): gripper closed into a compact pusher; DLS IK moves the TCP
  above a staging point outside the door's outer face near its free edge, descends to 2.5 cm
  below the door's top, then sweeps along the arc around the hinge (a target that leads the door
  by 15 deg, pressed 1 cm into the face) until the door reaches the carcass. Both hinge sides use
  the same geometry, mirrored by the hinge sign.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from tasks import register_task
from tasks.sim import ArmTask
from tasks.experts import TCP_NAMES, IKExpert

WIDTH, DEPTH, HEIGHT = 0.18, 0.16, 0.26  # carcass outer size, m
WALL = 0.01  # panel thickness, m
DOOR_T = 0.015  # door thickness, m
DOOR_RANGE = (0.0, math.radians(100.0))
CLOSED_DEG = 3.0
LOC_LOW = np.array([0.38, 0.12])  # front-centre box for random resets, m
LOC_HIGH = np.array([0.46, 0.22])
YAW0 = math.radians(45.0)  # the front faces between the robot and the table camera
YAW_RANGE = math.radians(10.0)
ANGLE_RANGE = (math.radians(30.0), math.radians(75.0))
VAR_X, VAR_Y = (0.40, 0.44), (0.14, 0.20)
VAR_ANGLES = (math.radians(40.0), math.radians(65.0))
VAL_X, VAL_Y = (0.39, 0.42, 0.45), (0.13, 0.17, 0.21)  # validation split: off the test corners
VAL_ANGLES = (math.radians(50.0), math.radians(70.0))
SIDES = ("right", "left")


@dataclass(frozen=True)
class FridgeLayout:
    """Where a close_fridge task puts the fridge: the random resets' ranges and both splits' fixed
    variations (m, rad). Test variation k: hinge ``SIDES[k % 2]``, door ``var_angles[(k // 2) % 2]``,
    front centre at corner ``c = k // 4`` (x ``var_x[c // 2]``, y ``var_y[c % 2]``), yaw
    ``YAW0 + var_yaw[c]``; validation variation j: x ``val_x[j // 3]``, y ``val_y[j % 3]``, yaw
    ``YAW0 + val_yaw[j % 3]``, hinge ``SIDES[j % 2]``, door ``val_angles[(j // 2) % 2]``."""

    loc_low: tuple = tuple(LOC_LOW)
    loc_high: tuple = tuple(LOC_HIGH)
    yaw_range: float = YAW_RANGE
    angle_range: tuple = ANGLE_RANGE
    var_x: tuple = VAR_X
    var_y: tuple = VAR_Y
    var_yaw: tuple = (0.0, 0.0, 0.0, 0.0)
    var_angles: tuple = VAR_ANGLES
    val_x: tuple = VAL_X
    val_y: tuple = VAL_Y
    val_yaw: tuple = (0.0, 0.0, 0.0)
    val_angles: tuple = VAL_ANGLES


#: close_fridge's own layout (the module docstring's numbers)
LAYOUT = FridgeLayout()

# expert geometry (m, rad)
PUSH_RADIUS = 0.80 * WIDTH  # distance from the hinge along the door where the TCP pushes
PUSH_BELOW_TOP = 0.025  # TCP height below the door's top edge: only the closed fingers touch
CONTACT = 0.018  # TCP distance from the door's outer face when the closed fingers touch it
PRESS = 0.010  # how far the sweep target is pressed into the face
STAGE_OUT = 0.07  # staging point distance from the outer face
LEAD = math.radians(15.0)  # the sweep target leads the door by this angle


def variation_params(k: int, split: str = "test", layout: FridgeLayout = LAYOUT) -> dict:
    """Fridge placement of fixed variation ``k`` of ``split`` (robot at home).

    Args:
        k: variation index in [0, 16) for ``"test"``, [0, 9) for ``"val"``.
        split: ``"test"`` or ``"val"``.
        layout: the task's :class:`FridgeLayout` (close_fridge's own by default).

    Returns:
        ``{"xy": [2] front centre (m), "yaw": 45 deg in rad (plus the layout's offset), "side": "right"|"left", "angle": door angle (rad)}``.

    Example:
        >>> p = variation_params(3)
        >>> p["side"], round(math.degrees(p["angle"])), p["xy"].tolist()
        ('left', 65, [0.4, 0.14])
    """
    g = layout
    if split == "val":
        return {"xy": np.array([g.val_x[k // 3], g.val_y[k % 3]]), "yaw": YAW0 + g.val_yaw[k % 3],
                "side": SIDES[k % 2], "angle": g.val_angles[(k // 2) % 2]}
    corner = k // 4
    return {"xy": np.array([g.var_x[corner // 2], g.var_y[corner % 2]]), "yaw": YAW0 + g.var_yaw[corner],
            "side": SIDES[k % 2], "angle": g.var_angles[(k // 2) % 2]}


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


class CloseFridgeExpert(IKExpert):
    """Close the door from its outer face: stage outside the free edge, descend, sweep around the hinge.

    Stateless: each step's goal is a function of the door angle and the TCP position, so it also
    recovers if it loses the door. Gripper closed (command 1) throughout: the closed fingers are
    the pusher.

    Args:
        env: a single close_fridge env (``TaskEnv``, gymnasium env or core); see
            :class:`tasks.experts.IKExpert` for the IK options.

    Example:
        >>> from tasks import make_env, expert
        >>> env = make_env("close_fridge", image_size=32, seed=0)
        >>> env.set_variation(3)
        >>> td = env.rollout(env.max_steps, policy=expert("close_fridge")(env))
        >>> bool(td["next", "success"][-1])
        True
    """

    def goal(self, core) -> tuple[np.ndarray, float]:
        theta = core.door_angle()
        z_push = HEIGHT - PUSH_BELOW_TOP
        tcp = core.tcp_pos()
        hinge = core.hinge_xy()
        u, n = core.door_frame(theta)  # [2] along the door (hinge -> free edge), outer normal
        rel = tcp[:2] - hinge
        outside, along = float(rel @ n), float(rel @ u)
        engaged = (outside > -0.01 and abs(tcp[2] - z_push) < 0.04
                   and 0.3 * WIDTH < along < WIDTH + 0.03)
        if engaged:
            aim = max(theta - LEAD, -math.radians(6.0))
            ua, na = core.door_frame(aim)
            xy = hinge + PUSH_RADIUS * ua + (CONTACT - PRESS) * na
            return np.array([xy[0], xy[1], z_push]), 1.0
        stage = hinge + PUSH_RADIUS * u + STAGE_OUT * n
        horiz = float(np.linalg.norm(stage - tcp[:2]))
        # high above the door while far from the staging point, descending as it gets close
        hover = min(PUSH_BELOW_TOP + 0.06, 2.0 * max(horiz - 0.015, 0.0))
        return np.array([stage[0], stage[1], z_push + hover]), 1.0


@register_task("close_fridge")
class CloseFridge(ArmTask):
    """Close a toy fridge's door: success when the hinge angle is <= 3 deg (see the module docstring).

    Example:
        >>> from tasks import make_sim
        >>> core = make_sim("close_fridge", image_size=32)
        >>> core.set_variation(0)
        >>> _ = core.reset()
        >>> core.side, round(math.degrees(core.door_angle())), core.is_success()
        ('right', 40, False)
    """

    default_max_steps = 60
    expert_class = CloseFridgeExpert
    layout = LAYOUT
    #: what CloseFridgeExpert reads: the door angle, the hinge, the door's frame (along, outer normal), the TCP
    privileged_names = ("door_angle", "hinge_x", "hinge_y", "along_x", "along_y", "normal_x", "normal_y", *TCP_NAMES)

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        box = mujoco.mjtGeom.mjGEOM_BOX
        white, grey = [0.93, 0.93, 0.95, 1.0], [0.78, 0.8, 0.84, 1.0]
        solid = dict(contype=1, conaffinity=3, friction=[0.6, 0.01, 0.001])
        fridge = spec.worldbody.add_body(name="fridge", pos=[0.5, 0.0, 0.0])
        hw, hd, hh, hwall = WIDTH / 2, DEPTH / 2, HEIGHT / 2, WALL / 2
        panels = {  # name: (centre in the fridge frame: x into the fridge, z up; half sizes)
            "back": ([DEPTH - hwall, 0, hh], [hwall, hw, hh]),
            "side_pos": ([hd, hw - hwall, hh], [hd, hwall, hh]),
            "side_neg": ([hd, -hw + hwall, hh], [hd, hwall, hh]),
            "top": ([hd, 0, HEIGHT - hwall], [hd, hw, hwall]),
            "bottom": ([hd, 0, hwall], [hd, hw, hwall]),
            "shelf": ([hd + hwall, 0, 0.45 * HEIGHT], [hd - hwall, hw - WALL, 0.004]),
        }
        for name, (pos, size) in panels.items():
            fridge.add_geom(name=f"fridge_{name}", type=box, pos=pos, size=size,
                            rgba=white if name != "shelf" else grey, **solid)
        # the door frame sits on the hinge axis; place_objects mirrors it for the hinge side
        door = fridge.add_body(name="fridge_door", pos=[-DOOR_T, -hw, 0.0])
        door.add_joint(name="fridge_door", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], range=DOOR_RANGE,
                       damping=0.3, frictionloss=0.05, armature=0.002)
        # 5 mm clear of the table: the door swings freely
        door.add_geom(name="fridge_door", type=box, pos=[DOOR_T / 2, hw, hh + 0.0025],
                      size=[DOOR_T / 2, hw, hh - 0.0025], mass=0.3, rgba=[0.86, 0.9, 0.96, 1.0], **solid)
        door.add_geom(name="fridge_handle", type=box, pos=[-0.008, WIDTH - 0.02, 0.62 * HEIGHT],
                      size=[0.006, 0.006, 0.05], rgba=[0.15, 0.15, 0.17, 1.0], contype=0, conaffinity=0, mass=0.0)

    def __init__(self, config=None, seed=None):
        super().__init__(config, seed)
        m = self.model
        self._fridge = m.body("fridge").id
        self._door_body = m.body("fridge_door").id
        self._door_jnt = m.joint("fridge_door").id
        self._door_qpos = m.jnt_qposadr[self._door_jnt]
        self._door_geom = m.geom("fridge_door").id
        self._handle_geom = m.geom("fridge_handle").id
        self.side, self.hinge_sign, self.fridge_yaw = "right", 1.0, 0.0

    def place_objects(self, variation: int | None, split: str = "test") -> None:
        g = self.layout
        if variation is None:
            xy = self.rng.uniform(g.loc_low, g.loc_high)
            yaw = YAW0 + self.rng.uniform(-g.yaw_range, g.yaw_range)
            side = SIDES[int(self.rng.integers(2))]
            angle = self.rng.uniform(*g.angle_range)
        else:
            p = variation_params(variation, split, g)
            xy, yaw, side, angle = p["xy"], p["yaw"], p["side"], p["angle"]
        self.set_fridge(xy, yaw, side, angle)

    def set_fridge(self, xy, yaw: float, side: str, angle: float) -> None:
        """Place the fridge, choose its hinge side and open the door (model fields and ``qpos``).

        The fridge is welded to the world, so its pose lives in the model; the hinge side mirrors
        the door (body, joint axis, geoms, mass centre). Body poses are recomputed here; ``reset``
        then runs ``mj_forward``.

        Args:
            xy: ``[2]`` world position of the carcass front centre (m).
            yaw: rotation about z (rad); 0 has the front facing the robot (-x).
            side: ``"right"`` or ``"left"`` hinge, as one faces the front.
            angle: door opening (rad), clipped to [0, 100 deg].

        Example:
            >>> from tasks import make_sim
            >>> core = make_sim("close_fridge", image_size=32)
            >>> core.set_fridge([0.5, 0.0], 0.0, "left", 0.5)
            >>> round(core.door_angle(), 3)
            0.5
        """
        if side not in SIDES:
            raise ValueError(f"hinge side {side!r}; use one of {SIDES}")
        m, d = self.model, self.data
        self.side = side
        self.hinge_sign = 1.0 if side == "right" else -1.0
        s, hw = self.hinge_sign, WIDTH / 2
        m.body_pos[self._fridge] = [xy[0], xy[1], 0.0]
        m.body_quat[self._fridge] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        m.body_pos[self._door_body] = [-DOOR_T, -s * hw, 0.0]
        m.jnt_axis[self._door_jnt] = [0.0, 0.0, s]
        m.geom_pos[self._door_geom][1] = s * hw
        m.body_ipos[self._door_body][1] = s * hw  # the door's centre of mass mirrors with it
        m.geom_pos[self._handle_geom][1] = s * (WIDTH - 0.02)
        d.qpos[self._door_qpos] = float(np.clip(angle, *DOOR_RANGE))
        d.qvel[m.jnt_dofadr[self._door_jnt]] = 0.0
        self.fridge_yaw = float(yaw)
        mujoco.mj_kinematics(m, d)

    # ---- privileged state for success and the expert --------------------------------------------
    def door_angle(self) -> float:
        """Door opening angle in rad (0 = closed, positive = open towards the robot)."""
        return float(self.data.qpos[self._door_qpos])

    def hinge_xy(self) -> np.ndarray:
        """World ``[2]`` position of the door's hinge axis."""
        return self.data.xpos[self._door_body][:2].copy()

    def door_frame(self, theta: float) -> tuple[np.ndarray, np.ndarray]:
        """World ``[2]`` unit vectors at door angle ``theta``: along the door (hinge to free edge), outer normal.

        In the fridge frame the closed door runs along ``(0, s)`` (s = +1 right hinge, -1 left) with
        its outer face towards ``-x``; opening rotates both by ``s * theta`` about z.
        """
        s = self.hinge_sign
        rot = _rot(self.fridge_yaw + s * theta)
        return rot @ np.array([0.0, s]), rot @ np.array([-1.0, 0.0])

    def privileged_state(self) -> np.ndarray:
        theta = self.door_angle()
        u, n = self.door_frame(theta)
        return np.array([theta, *self.hinge_xy(), *u, *n, *self.tcp_pos()], dtype=np.float32)

    def is_success(self) -> bool:
        return self.door_angle() <= math.radians(CLOSED_DEG)
