"""Teleoperation: what an operator's device asks for -> the delta action a robot core takes.

A :class:`Teleop` joins one device (:mod:`tasks.real.teleop_devices`, :class:`HandKeypointStream`,
:class:`KinestheticTeaching`) to one core with the ``TaskEnv`` surface (the real xArm7 or Allegro,
their fakes, or a simulated task) and is what :func:`mvp_tr.deploy.record.record_demos` runs each step:

- **xArm7, pose or twist devices** (:class:`ArmTeleop`): the Vive pose (while the grip clutch is
  held, its motion since engagement moves the end-effector target) or a keyboard / SpaceMouse twist
  moves an end-effector target in the robot base frame, kept within a leash of the measured TCP;
  :meth:`tasks.real.kinematics.ArmKinematics.ik`, warm-started from the measured joints, turns it
  into an absolute joint target; the action is that target minus the core's commanded target.
  The core's safety layer caps it, and the action recorded is the one it actually sent.
- **Allegro, hand keypoints** (:class:`HandTeleop`): 21 keypoints -> :class:`tasks.retarget.HandRetargeter`
  (warm-started from the hand's joints at each episode start) -> 16 joint targets, the same way.
- **Kinesthetic teaching** (:class:`KinestheticTeaching`): the arm in manual mode
  (``core.set_teaching(True)`` for the episode), no joint commanded (only the gripper, from the
  keys), the recorded action the measured change of the joints.

Example:
    >>> from tasks import make_sim
    >>> from tasks.real.teleop_devices import KeyboardTeleop
    >>> core = make_sim("reach_block", image_size=32)
    >>> teleop = Teleop(KeyboardTeleop(keys=["w"]), ArmTeleop())
    >>> state = core.reset()["state"]
    >>> teleop.device.start(); teleop.begin(core, state)
    >>> action = teleop.action(teleop.device.read(), core, state)
    >>> action.shape, bool(np.abs(action).max() > 0)
    ((8,), True)
    >>> core.close()
"""

from __future__ import annotations

import json
import logging
import socket
import time

import mujoco
import numpy as np

from mvp_tr.core.errors import UserError
from tasks.real.base import robot_spec
from tasks.real.teleop_devices import EVENTS, Command, KeyboardTeleop, SpaceMouseTeleop, ViveController

__all__ = ["Teleop", "ArmTeleop", "HandTeleop", "KinestheticTeaching", "HandKeypointStream", "HAND_PORT",
           "DEVICES", "make_device", "make_teleop", "check_device", "arm_retargeting", "hand_retargeting"]

log = logging.getLogger(__name__)

DEVICES = ("vive", "keyboard", "spacemouse", "kinesthetic", "hand")


def check_device(robot: str, device: str) -> None:
    """Refuse an unknown robot or device, or a device that cannot drive that robot (its registry entry's
    ``devices``: :func:`tasks.real.base.register_robot`), in one clear line."""
    takes = robot_spec(robot).devices
    if device not in DEVICES:
        raise UserError(f"unknown device {device!r}; choose one of {list(DEVICES)}")
    if device not in takes:
        raise UserError(f"device={device} cannot drive robot={robot}; it takes {list(takes)}")


def _rotvec_quat(rotvec: np.ndarray) -> np.ndarray:
    """Quaternion ``[4]`` (wxyz) of a rotation vector ``[3]`` (rad)."""
    quat, angle = np.array([1.0, 0.0, 0.0, 0.0]), float(np.linalg.norm(rotvec))
    if angle > 0:
        mujoco.mju_axisAngle2Quat(quat, np.asarray(rotvec, dtype=np.float64) / angle, angle)
    return quat


def _mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
    return out


def _inv(q: np.ndarray) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_negQuat(out, np.asarray(q, dtype=np.float64))
    return out


class ArmTeleop:
    """End-effector commands -> absolute xArm7 targets ``[8]`` (7 joints rad + gripper) through IK.

    Args:
        kinematics: a :class:`tasks.real.kinematics.ArmKinematics` (default: the X4 table).
        scale: robot motion per metre of Vive motion.
        leash_m, leash_rad: how far the end-effector target may run ahead of the measured TCP.
        ik_iters: IK iterations per step.

    Example:
        >>> from tasks.robots import HOME
        >>> arm = ArmTeleop()
        >>> arm.reset(np.append(HOME, 0.0))
        >>> q = arm.target(Command(delta=np.array([0.01, 0, 0, 0, 0, 0])), np.append(HOME, 0.0))
        >>> dx = arm.kinematics.fk(q[:7])[0] - arm.kinematics.fk(HOME)[0]
        >>> bool(abs(dx[0] - 0.01) < 1e-3 and abs(dx[1:]).max() < 1e-3)
        True
    """

    def __init__(self, kinematics=None, *, scale: float = 1.0, leash_m: float = 0.05, leash_rad: float = 0.5,
                 ik_iters: int = 100):
        if kinematics is None:
            from tasks.real.kinematics import ArmKinematics

            kinematics = ArmKinematics()
        if not (scale > 0 and leash_m > 0 and leash_rad > 0):
            raise UserError(f"scale={scale}, leash_m={leash_m} and leash_rad={leash_rad} must be > 0")
        self.kinematics, self.scale, self.leash_m, self.leash_rad = kinematics, float(scale), leash_m, leash_rad
        self.ik_iters = int(ik_iters)
        self._pos = self._quat = self._anchor = None
        self._gripper = 0.0

    def reset(self, state) -> None:
        """Start from the measured state ``[8]``: the target is the current TCP pose and gripper."""
        self._pos, self._quat = self.kinematics.fk(np.asarray(state[:7], dtype=np.float64))
        self._gripper, self._anchor = float(state[7]), None

    def target(self, command: Command, state) -> np.ndarray:
        """Absolute target ``[8]`` for ``command`` from the measured ``state [8]``."""
        q = np.asarray(state[:7], dtype=np.float64)
        if self._pos is None:
            self.reset(state)
        if command.clutch and command.position is not None:
            if self._anchor is None:  # engaged now: remember where the device and the target were
                self._anchor = (command.position, command.orientation, self._pos, self._quat)
            dev_pos, dev_quat, pos0, quat0 = self._anchor
            self._pos = pos0 + self.scale * (command.position - dev_pos)
            self._quat = _mul(_mul(command.orientation, _inv(dev_quat)), quat0)
        else:
            self._anchor = None
        if command.delta is not None:
            self._pos = self._pos + command.delta[:3]
            self._quat = _mul(_rotvec_quat(command.delta[3:]), self._quat)
        self._leash(q)
        joints = self.kinematics.ik(self._pos, self._quat, q, iters=self.ik_iters)
        if command.gripper is not None:
            self._gripper = min(max(float(command.gripper), 0.0), 1.0)
        return np.append(joints, self._gripper)

    def _leash(self, q: np.ndarray) -> None:
        pos, quat = self.kinematics.fk(q)
        ahead = self._pos - pos
        if np.linalg.norm(ahead) > self.leash_m:
            self._pos = pos + ahead * (self.leash_m / np.linalg.norm(ahead))
        err = np.zeros(3)
        mujoco.mju_subQuat(err, self._quat, quat)  # quat * exp(err) = target, in the TCP frame
        if np.linalg.norm(err) > self.leash_rad:
            self._quat = _mul(quat, _rotvec_quat(err * (self.leash_rad / np.linalg.norm(err))))


class HandTeleop:
    """Hand keypoints ``[21, 3]`` -> Allegro joint targets ``[16]`` with :class:`tasks.retarget.HandRetargeter`.

    Args:
        retargeter: default ``HandRetargeter(method, scaling=scaling)``.
        method, scaling: dex-retargeting's method and robot/human size ratio (1.6 for an adult hand).
    """

    def __init__(self, retargeter=None, *, method: str = "vector", scaling: float = 1.6):
        if retargeter is None:
            from tasks.retarget import HandRetargeter

            retargeter = HandRetargeter(method, scaling=scaling)
        self.retargeter, self._target = retargeter, None

    def reset(self, state) -> None:
        self._target = np.asarray(state, dtype=np.float64).copy()
        self.retargeter.reset(self._target)

    def target(self, command: Command, state) -> np.ndarray:
        if self._target is None:
            self.reset(state)
        if command.keypoints is not None:  # no fresh keypoints: hold the last target
            self._target = self.retargeter.retarget(command.keypoints)
        return self._target.copy()


class KinestheticTeaching:
    """Kinesthetic teaching: the operator moves the arm by hand (xArm manual mode) and the joints are recorded.

    Episode events and the gripper come from ``events`` (a :class:`KeyboardTeleop` on the terminal
    by default: Enter = start / stop, ``x`` = discard, ``g`` = gripper, ``q`` = quit); its motion keys are ignored.
    """

    teaching = True

    def __init__(self, events=None):
        self.events = events if events is not None else KeyboardTeleop()

    def start(self) -> None:
        self.events.start()

    def read(self) -> Command:
        cmd = self.events.read()
        return Command(gripper=cmd.gripper, event=cmd.event)

    def close(self) -> None:
        self.events.close()
HAND_PORT = 9870


class HandKeypointStream:
    """21 hand keypoints per UDP datagram (a hand tracker on this or another machine).

    A datagram is either 63 little-endian float32 (252 bytes: points 0..20, x y z each, metres) or
    UTF-8 JSON ``{"keypoints": [[x, y, z] x 21], "event": "toggle"}`` (``event`` optional, one of
    :data:`EVENTS`). Each :meth:`read` drains the socket and returns the newest keypoints, or none
    once the last packet is older than ``max_age_s`` (the hand then holds). Points in the layout and
    right-hand convention of :mod:`tasks.retarget`; ``mirror=True`` flips x (a left hand, a selfie view).

    A MediaPipe-on-webcam sender (``pip install mediapipe opencv-python``)::

        import json, socket, cv2, mediapipe as mp
        sock, cap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), cv2.VideoCapture(0)
        hands = mp.solutions.hands.Hands(max_num_hands=1)
        while cap.isOpened():
            ok, frame = cap.read()
            res = hands.process(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)) if ok else None
            if res and res.multi_hand_world_landmarks:
                kp = [[p.x, p.y, p.z] for p in res.multi_hand_world_landmarks[0].landmark]
                sock.sendto(json.dumps({"keypoints": kp}).encode(), ("127.0.0.1", 9870))

    Args:
        host, port: where to listen (``port=0``: any free port, see :attr:`address`).
        sock: a bound datagram socket to use instead (tests).
        max_age_s: newest keypoints older than this are dropped.
        mirror: flip the x coordinate of every point.

    Raises:
        UserError: from :meth:`read`, on a datagram that is not 21 x 3 numbers.
    """

    def __init__(self, host: str = "0.0.0.0", port: int = HAND_PORT, *, sock=None, max_age_s: float = 0.5,
                 mirror: bool = False):
        self.host, self.port, self.sock, self.max_age_s, self.mirror = host, port, sock, float(max_age_s), mirror
        self._last, self._stamp = None, -np.inf

    @property
    def address(self) -> tuple:
        """The (host, port) the stream listens on."""
        return self.sock.getsockname()

    def start(self) -> None:
        if self.sock is None:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind((self.host, self.port))
        self.sock.setblocking(False)

    def read(self) -> Command:
        event = None
        while True:
            try:
                packet, sender = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            kp, ev = self.parse(packet, sender)
            event = ev or event
            if kp is not None:
                self._last, self._stamp = kp, time.monotonic()
        fresh = time.monotonic() - self._stamp <= self.max_age_s
        return Command(keypoints=self._last if fresh else None, event=event)

    def parse(self, packet: bytes, sender=None) -> tuple[np.ndarray | None, str | None]:
        """One datagram -> (keypoints ``[21, 3]`` float64 or None, event or None)."""
        event = None
        if packet[:1] == b"{":
            try:
                msg = json.loads(packet)
                values, event = msg.get("keypoints"), msg.get("event")
                kp = None if values is None else np.asarray(values, dtype=np.float64)
            except (ValueError, TypeError, AttributeError) as e:
                raise UserError(f"hand packet from {sender} is not valid keypoint JSON ({e}); send "
                                '{"keypoints": [[x, y, z] x 21]}') from None
            if event is not None and event not in EVENTS:
                raise UserError(f"hand packet from {sender} has event {event!r}; use one of {list(EVENTS)}")
        elif len(packet) % 4 == 0:
            kp = np.frombuffer(packet, dtype="<f4").astype(np.float64)
        else:
            kp = np.zeros(len(packet))  # not float32s: reported below by its size
        if kp is not None and kp.size != 63:
            raise UserError(f"hand packet from {sender} holds {kp.size} numbers (shape {list(kp.shape)}); send 21 "
                            "keypoints x 3 (63 float32, or JSON {\"keypoints\": [[x, y, z] x 21]}) in metres")
        if kp is not None:
            kp = kp.reshape(21, 3) * ([-1.0, 1.0, 1.0] if self.mirror else 1.0)
        return kp, event

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


class Teleop:
    """One device driving one robot core, step by step (what :func:`mvp_tr.deploy.record.record_demos` runs).

    Per episode: :meth:`begin`, then each step ``action(device.read(), core, state)`` before
    ``core.step`` and ``recorded(core, state, next_state)`` after it (the action to store), and
    :meth:`end`. The commanded target the delta is taken from is ``core.target`` (the safety layer's
    running target) where the core has one, else the measured state.

    Args:
        device: a teleoperation device (``start`` / ``read`` / ``close``).
        mapper: :class:`ArmTeleop` or :class:`HandTeleop`; None for :class:`KinestheticTeaching`.
    """

    def __init__(self, device, mapper=None):
        self.device, self.mapper = device, mapper
        self.teaching = bool(getattr(device, "teaching", False))
        if mapper is None and not self.teaching:
            raise ValueError("Teleop needs a mapper (ArmTeleop / HandTeleop) for a device that is not kinesthetic")
        self._base = None

    @staticmethod
    def commanded(core, state) -> np.ndarray:
        target = getattr(core, "target", None)
        return np.asarray(state if target is None else target, dtype=np.float64).copy()

    def begin(self, core, state) -> None:
        """Start an episode from the measured ``state`` (kinesthetic: switch the arm to teaching)."""
        if self.teaching:
            core.set_teaching(True)
        else:
            self.mapper.reset(state)

    def action(self, command: Command, core, state) -> np.ndarray:
        """The delta action float32 ``[action_dim]`` to send for ``command``; when teaching only the
        gripper's (the arm is moved by hand, the xArm env still drives the gripper from the action)."""
        self._base = self.commanded(core, state)
        if self.teaching:
            action = np.zeros(core.action_dim, dtype=np.float32)
            if command.gripper is not None:
                action[-1] = command.gripper - float(state[-1])
            return action
        return (self.mapper.target(command, state) - self._base).astype(np.float32)

    def recorded(self, core, state, next_state) -> np.ndarray:
        """The action to store for the step just taken: the core's own account where it keeps one
        (``core.last_action``: the delta the safety layer sent, the measured change when teaching), else
        the change of the commanded target or, when teaching, of the measured state."""
        last = getattr(core, "last_action", None)
        if last is not None:
            return np.asarray(last, dtype=np.float32).copy()
        if self.teaching:
            return (np.asarray(next_state, np.float64) - np.asarray(state, np.float64)).astype(np.float32)
        return (self.commanded(core, next_state) - self._base).astype(np.float32)

    def end(self, core) -> None:
        if self.teaching:
            core.set_teaching(False)


def make_device(name: str, **options):
    """A teleoperation device by name (:data:`DEVICES`); ``options`` go to its class.

    ``"vive"`` :class:`ViveController`, ``"keyboard"`` :class:`KeyboardTeleop`, ``"spacemouse"``
    :class:`SpaceMouseTeleop`, ``"kinesthetic"`` :class:`KinestheticTeaching`, ``"hand"`` :class:`HandKeypointStream`.

    Example:
        >>> float(make_device("keyboard", keys=["w"]).read().delta[0])
        0.01
    """
    classes = {"vive": ViveController, "keyboard": KeyboardTeleop, "spacemouse": SpaceMouseTeleop,
               "kinesthetic": KinestheticTeaching, "hand": HandKeypointStream}
    if name not in classes:
        raise UserError(f"unknown device {name!r}; choose one of {list(DEVICES)}")
    return classes[name](**options)


def make_teleop(core, device, **options) -> Teleop:
    """The :class:`Teleop` of ``device`` on ``core`` (a real robot's or the simulated one's): none for kinesthetic
    teaching, else the mapper its robot registered (``register_robot(..., retarget=...)``: :func:`arm_retargeting`
    for the xArm7, :func:`hand_retargeting` for the Allegro hand), found by the core's ``embodiment``; ``options``
    go to the mapper (``scale=``, ``method=``, ``scaling=`` ...)."""
    if getattr(device, "teaching", False):
        if not hasattr(core, "set_teaching"):
            raise UserError(f"kinesthetic teaching needs the real xArm (or its dry-run fake), not "
                            f"{type(core).__name__}")
        return Teleop(device)
    spec = robot_spec(str(getattr(core, "embodiment", None)))
    if spec.retarget is None:
        raise UserError(f"robot={spec.name} registers no teleop retargeting (register_robot(..., retarget=...))")
    return Teleop(device, spec.resolve("retarget")(core, **options))


def arm_retargeting(core, **options) -> ArmTeleop:
    """The xArm7's mapper: :class:`ArmTeleop` (IK) on the core's joint table."""
    from tasks.real.kinematics import ArmKinematics

    table = getattr(getattr(core, "safety", None), "table", "X4")
    return ArmTeleop(ArmKinematics(table=table), **options)


def hand_retargeting(core, **options) -> HandTeleop:
    """The Allegro hand's mapper: :class:`HandTeleop` (human hand keypoints to its 16 joints)."""
    return HandTeleop(**options)
