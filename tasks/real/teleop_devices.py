"""Teleoperation devices: each reads what the operator wants this 200 ms step as a :class:`Command`.

Every device has ``start()``, ``read() -> Command`` (never blocks; called once per control step)
and ``close()``, and takes its transport as an argument (a module, a file descriptor, a callable), so
tests and ``dry_run`` use the same parsing code as the hardware. Episode boundaries come from the
device as :attr:`Command.event`: ``"toggle"`` (start an episode when idle, stop and keep it when
recording), ``"discard"`` (drop the episode being recorded), ``"quit"`` (end the session).

- :class:`ViveController`: SteamVR through ``openvr`` (IVRSystem): the pose (grip = clutch), trigger =
  gripper, menu = toggle, trackpad press = discard.
- :class:`KeyboardTeleop`: a terminal (non-blocking stdin in cbreak mode): w/s a/d r/f = +-x +-y +-z,
  u/o i/k j/l = +-rx +-ry +-rz, g = gripper, Enter = toggle, x = discard, q = quit.
- :class:`SpaceMouseTeleop`: a 3Dconnexion SpaceMouse through Linux evdev (``/dev/input/eventN``):
  6 axes = end-effector twist; click button 0 = gripper, button 1 = toggle, both together = discard.
- :class:`tasks.real.teleop.HandKeypointStream` (beside the hand's retargeting): 21 hand keypoints per
  UDP datagram.
"""

from __future__ import annotations

import logging
import os
import select
import struct
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from mvp_tr.core.errors import UserError

__all__ = ["EVENTS", "Command", "ViveController", "VR_TO_BASE", "KeyboardTeleop", "TerminalKeys", "KEYMAP",
           "SpaceMouseTeleop", "INPUT_EVENT", "SPACEMOUSE_AXES", "find_spacemouse"]

log = logging.getLogger(__name__)
INSTALL = "pip install -e '.[real]' -c constraints.txt"
EVENTS = ("toggle", "discard", "quit")


@dataclass
class Command:
    """What the operator wants this control step; unset fields mean "no change".

    Attributes:
        position, orientation: the device's pose in the robot base frame, float64 ``[3]`` m and
            quaternion ``[4]`` (w, x, y, z); it moves the arm only while ``clutch`` is held.
        clutch: pose-following engaged (the motion since engagement moves the end effector).
        delta: end-effector twist for this step in the base frame, float64 ``[6]``
            (dx, dy, dz in m; rx, ry, rz in rad).
        gripper: gripper command, 0 open .. 1 closed.
        keypoints: 21 hand keypoints float64 ``[21, 3]`` (m, MediaPipe layout; :mod:`tasks.retarget`).
        event: one of :data:`EVENTS` or None.
    """

    position: np.ndarray | None = None
    orientation: np.ndarray | None = None
    clutch: bool = False
    delta: np.ndarray | None = None
    gripper: float | None = None
    keypoints: np.ndarray | None = None
    event: str | None = None


def _mat2quat(rot: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot, dtype=np.float64).ravel())
    return quat


# ----------------------------------------------------------------------------- HTC Vive (SteamVR)
#: SteamVR standing frame (+x right, +y up, -z forward of the play area) -> robot base (+x forward,
#: +y left, +z up) for an operator facing the robot's +x: base = VR_TO_BASE @ vr
VR_TO_BASE = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


class ViveController:
    """An HTC Vive controller through SteamVR's ``openvr`` API (IVRSystem, legacy input).

    Each :meth:`read` takes the controller pose (``getDeviceToAbsoluteTrackingPose``, standing
    universe), maps it into the robot base frame with ``calibration`` (a rotation ``[3, 3]``,
    default :data:`VR_TO_BASE`) and reads ``getControllerState``: grip held = ``clutch``, trigger
    axis = ``gripper`` (0..1); button presses come from ``pollNextEvent`` (so a tap shorter than
    the 200 ms step is not lost): application menu = ``"toggle"``, trackpad press = ``"discard"``.
    A lost pose (``bPoseIsValid`` false) releases the clutch, so the arm holds until re-engaged.

    Args:
        openvr: the ``openvr`` module or an object with its surface (tests, dry runs); default imports it.
        calibration: rotation ``[3, 3]`` from the SteamVR frame to the robot base frame.
        role: ``"right"`` or ``"left"`` hand controller; ``index`` overrides it with a device index.

    Example:
        >>> from tasks.real.fakes import FakeOpenVR
        >>> vive = ViveController(openvr=FakeOpenVR([{"position": [0.0, 1.0, 0.0], "grip": True}]))
        >>> vive.start(); cmd = vive.read(); vive.close()
        >>> cmd.clutch, cmd.position.round(3).tolist()
        (True, [0.0, 0.0, 1.0])
    """

    def __init__(self, *, openvr=None, calibration=None, role: str = "right", index: int | None = None):
        if role not in ("right", "left"):
            raise UserError(f"role={role!r}: use 'right' or 'left' (the hand holding the Vive controller)")
        cal = np.asarray(VR_TO_BASE if calibration is None else calibration, dtype=np.float64)
        if cal.shape != (3, 3) or not np.allclose(cal @ cal.T, np.eye(3), atol=1e-6) or np.linalg.det(cal) < 0:
            raise UserError(f"calibration must be a rotation matrix [3, 3] (SteamVR -> robot base), got {cal.tolist()}")
        self.calibration, self.role, self.index = cal, role, index
        self._ovr, self._system, self._poses, self._event = openvr, None, None, None

    def start(self) -> None:
        if self._ovr is None:
            try:
                import openvr
            except ImportError as e:
                raise UserError(f"the Vive controller needs openvr ({e}): {INSTALL}") from None
            self._ovr = openvr
        ovr = self._ovr
        try:
            self._system = ovr.init(ovr.VRApplication_Other)
        except ovr.OpenVRError as e:
            raise UserError(f"SteamVR did not start ({e}): install and run SteamVR with the Vive's base "
                            "stations and controller on") from None
        if self.index is None:
            self.index = self._find()
        self._poses = (ovr.TrackedDevicePose_t * ovr.k_unMaxTrackedDeviceCount)()
        self._event = ovr.VREvent_t()

    def _find(self) -> int:
        ovr = self._ovr
        role = getattr(ovr, f"TrackedControllerRole_{self.role.capitalize()}Hand")
        for i in range(ovr.k_unMaxTrackedDeviceCount):
            if (self._system.getTrackedDeviceClass(i) == ovr.TrackedDeviceClass_Controller
                    and self._system.getControllerRoleForTrackedDeviceIndex(i) == role):
                return i
        raise UserError(f"SteamVR tracks no {self.role}-hand controller: switch it on, pair it in SteamVR, "
                        "or pass index=<device index>")

    def read(self) -> Command:
        ovr, system, i = self._ovr, self._system, self.index
        event = None
        while system.pollNextEvent(self._event):
            e = self._event
            if e.eventType == ovr.VREvent_ButtonPress and e.trackedDeviceIndex == i:
                if e.data.controller.button == ovr.k_EButton_SteamVR_Touchpad:
                    event = "discard"
                elif e.data.controller.button == ovr.k_EButton_ApplicationMenu and event is None:
                    event = "toggle"
        poses = system.getDeviceToAbsoluteTrackingPose(ovr.TrackingUniverseStanding, 0, self._poses)
        ok, state = system.getControllerState(i)
        trigger = float(state.rAxis[ovr.k_EButton_SteamVR_Trigger - ovr.k_EButton_Axis0].x) if ok else None
        pose = poses[i]
        if not (ok and pose.bPoseIsValid):
            log.warning("Vive controller %d: no valid pose this step; the clutch is released", i)
            return Command(gripper=trigger, event=event)
        m = np.array([[pose.mDeviceToAbsoluteTracking.m[r][c] for c in range(4)] for r in range(3)])  # [3, 4]
        return Command(position=self.calibration @ m[:, 3], orientation=_mat2quat(self.calibration @ m[:, :3]),
                       clutch=bool(state.ulButtonPressed & (1 << ovr.k_EButton_Grip)),
                       gripper=min(max(trigger, 0.0), 1.0), event=event)

    def close(self) -> None:
        if self._system is not None:
            self._ovr.shutdown()
            self._system = None


# ----------------------------------------------------------------------------- keyboard
#: key -> (twist component 0..5, sign); each component moves at most one step per read however
#: often the key auto-repeats within the 200 ms step
KEYMAP = {"w": (0, 1), "s": (0, -1), "a": (1, 1), "d": (1, -1), "r": (2, 1), "f": (2, -1),
          "u": (3, 1), "o": (3, -1), "i": (4, 1), "k": (4, -1), "j": (5, 1), "l": (5, -1)}
_KEY_EVENTS = {"\n": "toggle", "\r": "toggle", "x": "discard", "q": "quit"}


class TerminalKeys:
    """Characters typed on a terminal (or any readable file descriptor) since the last call, non-blocking.

    On a TTY :meth:`start` switches it to cbreak mode (keys arrive without Enter, no echo) and
    :meth:`close` restores it; a pipe or file is read as it is.

    Args:
        fd: file descriptor to read (default: stdin).
    """

    def __init__(self, fd: int | None = None):
        self.fd, self._saved = fd, None

    def start(self) -> None:
        import sys
        import termios
        import tty

        if self.fd is None:
            self.fd = sys.stdin.fileno()
        if os.isatty(self.fd):
            self._saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)

    def __call__(self) -> str:
        out = b""
        while select.select([self.fd], [], [], 0)[0]:
            chunk = os.read(self.fd, 4096)
            if not chunk:  # end of file: nothing more will come
                break
            out += chunk
        return out.decode(errors="replace")

    def close(self) -> None:
        if self._saved is not None:
            import termios

            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self._saved = None


class KeyboardTeleop:
    """End-effector steps from key presses (:data:`KEYMAP`): ``step_mm`` / ``step_rad`` per 200 ms step.

    ``g`` toggles the gripper (open <-> closed), Enter = ``"toggle"``, ``x`` = ``"discard"``,
    ``q`` = ``"quit"``. Opposite keys in one step cancel.

    Args:
        keys: where keys come from: None (the terminal, :class:`TerminalKeys`), a file descriptor,
            a callable returning the characters typed since its last call, or a list of strings
            (one per read; scripted runs).
        step_mm, step_rad: translation and rotation per step while a key is pressed.

    Example:
        >>> kb = KeyboardTeleop(keys=["wwg", "\\n"], step_mm=10)
        >>> kb.start(); a, b = kb.read(), kb.read(); kb.close()
        >>> a.delta[:3].tolist(), a.gripper, b.event
        ([0.01, 0.0, 0.0], 1.0, 'toggle')
    """

    def __init__(self, keys=None, *, step_mm: float = 10.0, step_rad: float = 0.05):
        if not (0 < step_mm <= 50 and 0 < step_rad <= 0.3):
            raise UserError(f"step_mm={step_mm} / step_rad={step_rad} per step: use (0, 50] mm and (0, 0.3] rad")
        if keys is None or isinstance(keys, int):
            keys = TerminalKeys(keys)
        elif not callable(keys):
            script = iter(list(keys))
            keys = lambda: next(script, "")  # noqa: E731
        self.keys, self.gripper = keys, 0.0
        self.scale = np.array([step_mm / 1000] * 3 + [step_rad] * 3)

    def start(self) -> None:
        getattr(self.keys, "start", lambda: None)()

    def read(self) -> Command:
        typed = self.keys()
        direction = np.zeros(6)
        for key in set(typed.lower()):
            if key in KEYMAP:
                axis, sign = KEYMAP[key]
                direction[axis] += sign
        if "g" in typed.lower():
            self.gripper = 1.0 - self.gripper
        event = next((e for e in ("quit", "discard", "toggle") if any(_KEY_EVENTS.get(c) == e for c in typed)), None)
        return Command(delta=direction * self.scale, gripper=self.gripper, event=event)

    def close(self) -> None:
        getattr(self.keys, "close", lambda: None)()


# ----------------------------------------------------------------------------- SpaceMouse (evdev)
#: ``struct input_event`` of linux/input.h on 64-bit Linux: struct timeval (long tv_sec, long
#: tv_usec), __u16 type, __u16 code, __s32 value -- 24 bytes, native alignment
INPUT_EVENT = struct.Struct("llHHi")
EV_KEY, EV_REL, EV_ABS = 1, 2, 3
BTN_0, BTN_1 = 0x100, 0x101
#: base twist component <- (evdev axis code, sign): the cap pushed away from the operator = +x,
#: left = +y, up = +z (3Dconnexion axes: x right, y toward the user, z down); rotations alike
SPACEMOUSE_AXES = ((1, -1), (0, -1), (2, -1), (4, -1), (3, -1), (5, -1))


def find_spacemouse(devices: str | os.PathLike = "/proc/bus/input/devices") -> Path:
    """The ``/dev/input/eventN`` of the first 3Dconnexion device in the kernel's input device list."""
    text = Path(devices).read_text() if Path(devices).exists() else ""
    for block in text.split("\n\n"):
        name = next((line for line in block.splitlines() if line.startswith("N: Name=")), "")
        if any(s in name.lower() for s in ("3dconnexion", "spacemouse", "spacenavigator")) or "Vendor=256f" in block:
            handlers = next((line for line in block.splitlines() if line.startswith("H: Handlers=")), "")
            ev = [h for h in handlers.split("=", 1)[-1].split() if h.startswith("event")]
            if ev:
                return Path("/dev/input") / ev[0]
    raise UserError(f"no 3Dconnexion SpaceMouse in {devices}: plug it in, or pass path=/dev/input/eventN")


class SpaceMouseTeleop:
    """A 3Dconnexion SpaceMouse read straight from its Linux evdev node (no spacenavd needed).

    Each :meth:`read` drains the node (``struct input_event`` records, :data:`INPUT_EVENT`):
    ``EV_REL`` axes 0-5 (SpaceNavigator-era devices) are averaged over the step and read as 0 when
    no report came; ``EV_ABS`` axes 0-5 (newer models) keep their last value. Each axis ``/ full_scale``,
    with a ``deadzone``, times ``step_mm`` / ``step_rad`` gives the twist (:data:`SPACEMOUSE_AXES`
    maps the device axes to the base frame; flip a sign there if an axis moves the wrong way). Buttons
    act on release: button 0 toggles the gripper, button 1 = ``"toggle"``, both pressed together
    = ``"discard"``. The node needs read access (``input`` group or a udev rule).

    Args:
        path: the event node; default :func:`find_spacemouse`.
        source: instead of a node, a callable returning the bytes read since its last call.
        full_scale, deadzone, step_mm, step_rad, axes: the mapping above.

    Example:
        >>> ev = INPUT_EVENT.pack(0, 0, EV_REL, 1, -350) + INPUT_EVENT.pack(0, 0, 0, 0, 0)   # push away
        >>> sm = SpaceMouseTeleop(source=iter([ev]).__next__, step_mm=10)
        >>> sm.start(); sm.read().delta[:3].tolist()
        [0.01, 0.0, 0.0]
    """

    def __init__(self, path: str | os.PathLike | None = None, *, source=None, full_scale: float = 350.0,
                 deadzone: float = 0.1, step_mm: float = 10.0, step_rad: float = 0.05, axes=SPACEMOUSE_AXES):
        if not (full_scale > 0 and 0 <= deadzone < 1):
            raise UserError(f"full_scale={full_scale} must be > 0 and deadzone={deadzone} in [0, 1)")
        self.path, self.source, self.full_scale, self.deadzone = path, source, float(full_scale), float(deadzone)
        self.axes = tuple((int(code), float(sign)) for code, sign in axes)
        self.scale = np.array([step_mm / 1000] * 3 + [step_rad] * 3)
        self.gripper, self._fd, self._buf = 0.0, None, b""
        self._abs, self._down, self._chord = np.zeros(6), set(), set()

    def start(self) -> None:
        if self.source is None:
            path = Path(self.path) if self.path is not None else find_spacemouse()
            try:
                self._fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
            except PermissionError:
                raise UserError(f"cannot read {path}: add yourself to the 'input' group or add a udev rule "
                                "for the 3Dconnexion device (vendor 256f/046d)") from None
            self.source = self._read_fd

    def _read_fd(self) -> bytes:
        out = b""
        while True:
            try:
                chunk = os.read(self._fd, INPUT_EVENT.size * 64)
            except BlockingIOError:
                break
            if not chunk:
                break
            out += chunk
        return out

    def read(self) -> Command:
        data = self._buf + (self.source() or b"")
        n = len(data) // INPUT_EVENT.size * INPUT_EVENT.size
        self._buf = data[n:]  # a partial record waits for its rest
        rel_sum, rel_n, event = np.zeros(6), np.zeros(6), None
        for _, _, kind, code, value in INPUT_EVENT.iter_unpack(data[:n]):
            if kind == EV_REL and code < 6:
                rel_sum[code] += value
                rel_n[code] += 1
            elif kind == EV_ABS and code < 6:
                self._abs[code] = value
            elif kind == EV_KEY and code in (BTN_0, BTN_1):
                event = self._button(code, value) or event
        raw = np.where(rel_n > 0, rel_sum / np.maximum(rel_n, 1), self._abs) / self.full_scale   # [6]
        raw = np.where(np.abs(raw) < self.deadzone, 0.0, np.clip(raw, -1.0, 1.0))
        twist = np.array([sign * raw[code] for code, sign in self.axes]) * self.scale + 0.0  # no -0.0
        return Command(delta=twist, gripper=self.gripper, event=event)

    def _button(self, code: int, value: int) -> str | None:
        if value:  # press (1) or auto-repeat (2)
            self._down.add(code)
            self._chord.add(code)
            return None
        self._down.discard(code)
        if self._down or not self._chord:
            return None
        chord, self._chord = self._chord, set()
        if len(chord) > 1:
            return "discard"
        if chord == {BTN_0}:
            self.gripper = 1.0 - self.gripper
            return None
        return "toggle"

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
