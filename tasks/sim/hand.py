"""The Allegro hand's simulation core: :class:`HandTask`, the base of the ``allegro_*`` tasks.

The hand is the project's own right Allegro MJCF (``tasks/robots/allegro.xml``, from
the kinematic figures of Menagerie's ``wonik_allegro``; ``docs/hand.md``) palm up on a fixed wrist mount, or Menagerie's
``wonik_allegro`` right hand from a local copy (``robot="menagerie"``, :func:`build_hand_scene`).
It runs through the same machinery as the xArm7 (:class:`tasks.sim.core.TaskCore`): 5 Hz control,
**delta joint-angle targets** for the 16 joints through the shared safety layer
(:class:`tasks.safety.JointSafetyLayer`: per-step cap, the joint limits minus a margin, NaN /
shape guard that holds the target), 16 joint angles as proprio, the fixed variations of both
splits, and the same cameras (``wrist``: fixed to the hand's mount, looking at the palm;
``table``: a side view).

Joint order (state and action): index ``ffj0..3``, middle ``mfj0..3``, ring ``rfj0..3``, thumb
``thj0..3``; j0 of each finger is its base rotation, j1..j3 flex it toward the palm.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from tasks.robots import ROBOTS_DIR, empty_prefix_quiet
from tasks.safety import JointSafetyLayer
from tasks.sim.config import SimConfig
from tasks.sim.core import TaskCore

__all__ = ["HandConfig", "HandTask", "FINGERS", "HAND_JOINTS", "HAND_HOME", "PALM_TOP", "build_hand_scene", "hand_safety",
           "find_menagerie_hand_xml", "hand_joint_limits"]

HAND_XML = ROBOTS_DIR / "allegro.xml"
FINGERS = ("ff", "mf", "rf", "th")
HAND_JOINTS = tuple(f"{f}j{i}" for f in FINGERS for i in range(4))
#: the centre pose of resets (rad): fingers nearly straight, thumb turned out of the palm's way
HAND_HOME = np.array([0.0, 0.2, 0.2, 0.2] * 3 + [0.4, 0.2, 0.2, 0.2])
MOUNT_Z = 0.25                       # world height of the wrist mount (the palm frame's origin)
PALM_TOP = MOUNT_Z - 0.0093 + 0.0204  # world z of the palm's surface (palm box centre + half thickness)
MENAGERIE_ENV_VAR = "MVP_TR_MENAGERIE"


def hand_joint_limits(model: mujoco.MjModel) -> np.ndarray:
    """Joint ranges ``[16, 2]`` (rad) of :data:`HAND_JOINTS` in a compiled hand model."""
    return np.array([model.jnt_range[model.joint(j).id] for j in HAND_JOINTS], dtype=np.float64)


def find_menagerie_hand_xml(path: str | os.PathLike | None = None) -> Path:
    """Menagerie's ``wonik_allegro/right_hand.xml`` under ``path`` (a mujoco_menagerie checkout or
    its ``wonik_allegro`` folder), or under ``$MVP_TR_MENAGERIE``.

    Raises:
        ValueError: no path given and the variable unset, or the file is not there (the message
            says where it was looked for and where to get Menagerie).
    """
    path = path or os.environ.get(MENAGERIE_ENV_VAR)
    if not path:
        raise ValueError("robot=menagerie needs a local mujoco_menagerie checkout: pass menagerie_path=<dir> or set "
                         f"{MENAGERIE_ENV_VAR} (git clone https://github.com/google-deepmind/mujoco_menagerie)")
    root = Path(path).expanduser()
    for cand in (root / "wonik_allegro" / "right_hand.xml", root / "right_hand.xml"):
        if cand.is_file():
            return cand
    raise ValueError(f"no wonik_allegro/right_hand.xml under {root}; point menagerie_path at a mujoco_menagerie "
                     "checkout or its wonik_allegro folder")


def build_hand_scene(robot: str = "builtin", menagerie_path: str | None = None) -> mujoco.MjSpec:
    """The hand scene as an ``MjSpec``: the built-in MJCF, or the same scene with Menagerie's hand.

    For ``robot="menagerie"`` the built-in hand's ``palm`` body is removed and Menagerie's right
    hand is attached to the ``mount`` (its ``palm`` body carries the palm pose, quat 0 1 0 1, as
    the built-in one does); its joint names are
    Menagerie's own (``ffj0`` ... ``thj3``, as the built-in model), fingertip sites ``ff_tip`` ...
    are added at its tip bodies if it has none, and its geoms get the built-in collision filter.
    """
    spec = mujoco.MjSpec.from_file(str(HAND_XML))
    if robot == "builtin":
        return spec
    xml = find_menagerie_hand_xml(menagerie_path)
    spec.delete(spec.body("palm"))
    hand = mujoco.MjSpec.from_file(str(xml))
    for key in list(hand.keys):
        hand.delete(key)
    palm = hand.body("palm")
    if palm is None:
        raise ValueError(f"{xml} has no body named 'palm'; is it Menagerie's wonik_allegro right hand?")
    for finger in FINGERS:
        tip = hand.body(f"{finger}_tip")
        if tip is not None and hand.site(f"{finger}_tip") is None:
            tip.add_site(name=f"{finger}_tip", pos=[0, 0, 0], size=[0.004, 0, 0])
    for geom in hand.geoms:
        geom.contype, geom.conaffinity = 2, 1
    spec.body("mount").add_frame().attach_body(palm, "", "")
    return spec


@dataclass
class HandConfig(SimConfig):
    """Settings of the Allegro hand tasks: :class:`tasks.sim.core.SimConfig`'s, with the hand's
    defaults (``max_delta`` 0.1 rad per 200 ms step on every joint, ``joint_margin`` 0.02 rad,
    ``timestep`` 0.004 s as the arm: 50 sub-steps per step, ``robot_noise`` 0.05 rad). A task
    adds its own options in a subclass (:class:`tasks.allegro_reach.AllegroReachConfig`).
    """

    max_delta: float = 0.1
    joint_margin: float = 0.02
    robot_noise: float = 0.05

    def __post_init__(self):
        super().__post_init__()
        if not (0.0 < self.max_delta <= 0.5):
            raise ValueError(f"max_delta={self.max_delta} rad/step is outside (0, 0.5]; pick e.g. 0.1")
        if not (0.0 <= self.joint_margin < 0.1):
            raise ValueError(f"joint_margin={self.joint_margin} rad is outside [0, 0.1); pick e.g. 0.02")


class HandTask(TaskCore):
    """Base class of an Allegro hand task (16 joints, palm up, no gripper).

    Subclasses implement :meth:`add_objects`, :meth:`place_objects` and :meth:`is_success` as the
    arm's tasks do; :meth:`tip_pos` gives a fingertip's position.

    Example:
        >>> from tasks import make_sim
        >>> core = make_sim("allegro_reach", image_size=64)
        >>> obs = core.reset()
        >>> obs["state"].shape, obs["image"]["wrist"].shape
        ((16,), (64, 64, 3))
    """

    config_class = HandConfig
    embodiment = "allegro"
    state_dim = 16
    action_dim = 16

    @classmethod
    def menagerie_xml(cls, path=None) -> Path:
        return find_menagerie_hand_xml(path)

    def make_safety(self) -> JointSafetyLayer:
        return hand_safety(self.config.joint_margin, self.config.max_delta)

    def build_spec(self) -> mujoco.MjSpec:
        return build_hand_scene(self.config.robot, self.config.menagerie_path)

    def compile_spec(self, spec: mujoco.MjSpec) -> mujoco.MjModel:
        with empty_prefix_quiet():  # a Menagerie hand is attached with an empty name prefix
            return spec.compile()

    def bind_robot(self) -> None:
        m = self.model
        self.hand_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in HAND_JOINTS])
        self.hand_dofs = np.array([m.jnt_dofadr[m.joint(j).id] for j in HAND_JOINTS])
        self.hand_ctrl = np.array([_actuator_of(m, j) for j in HAND_JOINTS])
        self.tip_sites = {f: m.site(f"{f}_tip").id for f in FINGERS}
        limits = hand_joint_limits(m)
        if self.config.robot == "menagerie":  # Menagerie's own ranges bound the targets
            mg = self.config.joint_margin
            self.safety.lower, self.safety.upper = limits[:, 0] + mg, limits[:, 1] - mg

    def centre_pose(self) -> np.ndarray:
        """Joint angles ``[16]`` at the centre of the initial-pose randomisation."""
        return HAND_HOME.copy()

    def initial_target(self, rng) -> np.ndarray:
        q = self.centre_pose()
        if rng is not None:
            q = q + rng.uniform(-self.config.robot_noise, self.config.robot_noise, size=16)
        return self.safety.clip_target(q)

    def set_robot(self, target: np.ndarray) -> None:
        self.data.qpos[self.hand_qpos] = target

    def apply_ctrl(self) -> None:
        self.data.ctrl[self.hand_ctrl] = self.target

    def joint_state(self) -> np.ndarray:
        """Proprio ``[16]`` float32: the 16 joint angles (rad) in :data:`HAND_JOINTS` order."""
        return self.data.qpos[self.hand_qpos].astype(np.float32)

    def tip_pos(self, finger: str = "ff") -> np.ndarray:
        """World position ``[3]`` of a fingertip's site (the centre of its distal sphere)."""
        return self.data.site_xpos[self.tip_sites[finger]].copy()

    def finger_dofs(self, finger: str) -> np.ndarray:
        """The 4 dof indices of a finger (for its Jacobian columns)."""
        i = FINGERS.index(finger)
        return self.hand_dofs[4 * i:4 * i + 4]


def _actuator_of(model: mujoco.MjModel, joint: str) -> int:
    jid = model.joint(joint).id
    for a in range(model.nu):
        if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT and model.actuator_trnid[a, 0] == jid:
            return a
    raise ValueError(f"the hand model has no actuator on joint {joint!r}")


_LIMITS: np.ndarray | None = None


def hand_safety(margin: float = 0.02, max_delta: float = 0.1) -> JointSafetyLayer:
    """The shared safety layer on the built-in Allegro MJCF's joint limits minus ``margin`` (rad), capped at
    ``max_delta`` rad per step: the simulated hand's and the real driver's (``tasks.real.allegro``) bounds."""
    limits = _mae_sim_limits()  # known before any model is compiled: read from the built-in MJCF once
    return JointSafetyLayer(lower=limits[:, 0] + margin, upper=limits[:, 1] - margin, cap=max_delta,
                            label=f"the Allegro joint limits minus {margin} rad")


def _mae_sim_limits() -> np.ndarray:
    global _LIMITS
    if _LIMITS is None:
        _LIMITS = hand_joint_limits(mujoco.MjModel.from_xml_path(str(HAND_XML)))
    return _LIMITS.copy()
