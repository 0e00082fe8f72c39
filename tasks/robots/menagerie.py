"""Robot models for the table-top scene: the built-in xArm7 (default) or MuJoCo Menagerie's.

``make_env(name, robot="menagerie", menagerie_path=...)`` (or ``MVP_TR_MENAGERIE=<path>`` in the
environment) builds every task around MuJoCo Menagerie's ``ufactory_xarm7/xarm7.xml`` (meshes and
the real four-bar xArm Gripper) from a local copy the user points at; nothing is downloaded. The
built-in primitive-geometry robot (``tasks/robots/xarm7.xml``) stays the default.

What the loader adapts so that the rest of the package runs unchanged on either robot:

* the scene is ``tasks/robots/scene.xml`` without its robot include, with Menagerie's arm attached
  at the same place (the arm's ``link_base`` at z = 0.12 m on the pedestal); compiler angles in
  radians and the ``implicitfast`` integrator as in the built-in model;
* a ``tcp`` site (= Menagerie's ``link_tcp``, 0.172 m from the gripper base) and the ``wrist``
  camera are added to ``xarm_gripper_base_link`` at the built-in model's poses;
* robot bodies get ``gravcomp`` (as the built-in model; the real controller compensates gravity)
  and robot geoms the built-in collision filter (``contype=2, conaffinity=1``: no self-contacts);
* the gripper command 0 (open) .. 1 (closed) maps to Menagerie's tendon actuator 0 .. 255, the
  proprio gripper value is ``left_driver_joint / 0.85 rad``; Menagerie's keyframe is dropped
  (resets set the joints explicitly).
"""

from __future__ import annotations

import contextlib
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import mujoco

from tasks.robots.builtin import GRIPPER_TRAVEL, ROBOTS, SCENE_XML

__all__ = ["ENV_VAR", "RobotSpec", "BUILTIN", "MENAGERIE", "build_scene", "find_menagerie_xml"]

ENV_VAR = "MVP_TR_MENAGERIE"
ROBOT_INCLUDE = '<include file="xarm7.xml"/>'
MENAGERIE_URL = "https://github.com/google-deepmind/mujoco_menagerie"

ARM_BODIES = ("link_base", "link1", "link2", "link3", "link4", "link5", "link6", "link7")
GRIPPER_BODY = "xarm_gripper_base_link"
# the built-in wrist camera and TCP, in the gripper-base frame (tasks/robots/xarm7.xml)
WRIST_CAMERA = dict(pos=[0.072, 0.0, 0.095], xyaxes=[0, 1, 0, 0.956, 0, 0.292], fovy=65.0)
TCP_POS = [0.0, 0.0, 0.172]
EMPTY_PREFIX_WARNING = "Attaching a spec with an empty prefix"


@dataclass(frozen=True)
class RobotSpec:
    """What the shared task machinery needs to know about a robot model's gripper.

    Args:
        name: ``"builtin"`` or ``"menagerie"``.
        gripper_joints: joints set to 0 (open) on reset; the first one is read for the proprio value.
        gripper_travel: travel of the first gripper joint from open (0) to closed (m or rad).
        gripper_ctrl: actuator command that closes the gripper (the command 1.0 maps to it).
    """

    name: str
    gripper_joints: tuple[str, ...]
    gripper_travel: float
    gripper_ctrl: float


BUILTIN = RobotSpec("builtin", ("left_finger", "right_finger"), GRIPPER_TRAVEL, GRIPPER_TRAVEL)
MENAGERIE = RobotSpec("menagerie", ("left_driver_joint", "right_driver_joint", "left_finger_joint",
                                    "right_finger_joint", "left_inner_knuckle_joint", "right_inner_knuckle_joint"),
                      0.85, 255.0)


def _missing(why: str) -> ValueError:
    return ValueError(f"robot='menagerie' {why}: pass menagerie_path=<your mujoco_menagerie checkout> "
                      f"(or its ufactory_xarm7 folder) to make_env, or set {ENV_VAR}; "
                      f"get it with `git clone {MENAGERIE_URL}`")


def find_menagerie_xml(path: str | os.PathLike | None = None) -> Path:
    """Locate Menagerie's ``ufactory_xarm7/xarm7.xml`` from a user-given path or ``$MVP_TR_MENAGERIE``.

    Args:
        path: the Menagerie checkout, its ``ufactory_xarm7`` folder, or the ``xarm7.xml`` file;
            ``None`` reads the ``MVP_TR_MENAGERIE`` environment variable.

    Raises:
        ValueError: no path was given, or it holds no ``xarm7.xml`` (one line naming the option,
            the environment variable and where to get Menagerie).

    Example:
        >>> find_menagerie_xml("~/mujoco_menagerie")  # doctest: +SKIP
        PosixPath('/home/me/mujoco_menagerie/ufactory_xarm7/xarm7.xml')
    """
    if path is None:
        path = os.environ.get(ENV_VAR) or None
    if path is None:
        raise _missing("needs a local copy of MuJoCo Menagerie and none was given")
    root = Path(path).expanduser()
    for candidate in (root, root / "xarm7.xml", root / "ufactory_xarm7" / "xarm7.xml"):
        if candidate.is_file() and candidate.name == "xarm7.xml":
            return candidate.resolve()
    raise _missing(f"found no ufactory_xarm7/xarm7.xml under {str(root)!r}")


def _table_scene() -> mujoco.MjSpec:
    text = SCENE_XML.read_text()
    if ROBOT_INCLUDE not in text:
        raise RuntimeError(f"{SCENE_XML} no longer includes the robot as {ROBOT_INCLUDE!r}; update tasks/robots/menagerie.py")
    spec = mujoco.MjSpec.from_string(text.replace(ROBOT_INCLUDE, ""))
    spec.compiler.degree = False  # task files give angles in radians, as under xarm7.xml's compiler
    spec.compiler.autolimits = True
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    return spec


def _menagerie_arm(xml: Path) -> mujoco.MjSpec:
    try:
        arm = mujoco.MjSpec.from_file(str(xml))
    except Exception as err:  # MuJoCo raises ValueError with the parser's message
        raise ValueError(f"could not parse Menagerie's {xml}: {err}") from None
    missing = [b for b in (*ARM_BODIES, GRIPPER_BODY) if arm.body(b) is None]
    if missing:
        raise ValueError(f"{xml} is not Menagerie's ufactory_xarm7 (no bodies {missing}); point "
                         f"menagerie_path / {ENV_VAR} at an unmodified copy")
    meshdir = Path(arm.meshdir) if arm.meshdir else Path()
    meshdir = meshdir if meshdir.is_absolute() else xml.parent / meshdir
    for mesh in arm.meshes:  # absolute files: the compiled scene resolves them from its own directory
        if mesh.file and not Path(mesh.file).is_absolute():
            mesh.file = str(meshdir / mesh.file)
    for key in list(arm.keys):
        arm.delete(key)
    for body in arm.bodies:
        if body.name != "world":
            body.gravcomp = 1.0
    for geom in arm.geoms:
        if geom.contype or geom.conaffinity:
            geom.contype, geom.conaffinity = 2, 1
    gripper = arm.body(GRIPPER_BODY)
    gripper.add_site(name="tcp", pos=TCP_POS, size=[0.006, 0.006, 0.006], rgba=[0, 1, 0, 0.6], group=3)
    gripper.add_camera(name="wrist", **WRIST_CAMERA)
    return arm


def build_scene(robot: str = "builtin", menagerie_path: str | os.PathLike | None = None
                ) -> tuple[mujoco.MjSpec, RobotSpec]:
    """The table-top scene spec with the chosen robot, before the task adds its objects.

    Args:
        robot: ``"builtin"`` (the package's own model) or ``"menagerie"``.
        menagerie_path: where Menagerie is (see :func:`find_menagerie_xml`); only for ``"menagerie"``.

    Returns:
        ``(spec, robot_spec)``: an uncompiled ``mujoco.MjSpec`` and the :class:`RobotSpec`.

    Example:
        >>> spec, rs = build_scene()
        >>> rs.name, spec.compile().nu
        ('builtin', 8)
    """
    if robot == "builtin":
        return mujoco.MjSpec.from_file(str(SCENE_XML)), BUILTIN
    if robot != "menagerie":
        raise ValueError(f"robot={robot!r} is unknown; choose one of {ROBOTS}")
    arm = _menagerie_arm(find_menagerie_xml(menagerie_path))
    spec = _table_scene()
    # An empty prefix keeps Menagerie's names (joint1.., link_tcp), which the tasks and tests look
    # up. MuJoCo then warns (here from C, at compile time from Python; empty_prefix_quiet) that
    # such a spec may not save to XML, which the package never does.
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: None)
    try:
        with empty_prefix_quiet():
            spec.worldbody.add_frame().attach_body(arm.body("link_base"), "", "")
    finally:
        mujoco.set_mju_user_warning(previous)
    return spec, MENAGERIE


@contextlib.contextmanager
def empty_prefix_quiet():
    """Silence MuJoCo's Python warning about a spec attached with an empty prefix (attach and compile)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=EMPTY_PREFIX_WARNING)
        yield
