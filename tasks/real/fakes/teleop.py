"""Stand-ins for the teleoperation hardware: a fake of the ``openvr`` surface the Vive code uses, and
scripted operators for ``dry_run`` recording (:func:`dry_run_device`).

:class:`FakeOpenVR` has the names, constant values, ctypes layouts and method signatures of
``openvr`` 2.12 that :class:`tasks.real.teleop_devices.ViveController` calls (a test checks each
one against the real module, so the fake cannot drift). The scripted operators drive the *real*
device classes through their transports (the fake SteamVR, a key list, packed evdev records,
loopback UDP datagrams): a dry run exercises the same parsing code as the hardware.
"""

from __future__ import annotations

import ctypes
import json
import socket

import numpy as np

__all__ = ["FakeOpenVR", "FAKE_OPENVR_NAMES", "dry_run_device", "DRY_RUN_DEVICES"]


class _Matrix34(ctypes.Structure):
    _fields_ = [("m", (ctypes.c_float * 4) * 3)]


class _Vector3(ctypes.Structure):
    _fields_ = [("v", ctypes.c_float * 3)]


class _Axis(ctypes.Structure):
    _fields_ = [("x", ctypes.c_float), ("y", ctypes.c_float)]


class _Controller(ctypes.Structure):
    _fields_ = [("button", ctypes.c_uint32)]


class _EventData(ctypes.Union):
    _fields_ = [("controller", _Controller)]


class _OpenVRError(Exception):
    pass


class FakeOpenVR:
    """The ``openvr`` module as the Vive code sees it, replaying a script of controller frames.

    Each frame is a dict: ``position`` ``[3]`` (SteamVR frame, m), ``rotation`` ``[3, 3]``, ``grip``
    (held), ``trigger`` (0..1), ``press`` (buttons pressed at this frame: ``"menu"``, ``"trackpad"``),
    ``valid`` (pose valid). ``getControllerState`` (the last call of a read) moves to the next frame;
    the last one repeats, without its presses. The controller is device 3 (0 the headset).

    Args:
        frames: the script.
        available: False makes ``init`` fail as it does without SteamVR.
    """

    VRApplication_Other = 0
    TrackingUniverseStanding = 1
    k_unMaxTrackedDeviceCount = 64
    TrackedDeviceClass_Controller = 2
    TrackedControllerRole_LeftHand = 1
    TrackedControllerRole_RightHand = 2
    k_EButton_ApplicationMenu = 1
    k_EButton_Grip = 2
    k_EButton_Axis0 = 32
    k_EButton_SteamVR_Touchpad = 32
    k_EButton_SteamVR_Trigger = 33
    VREvent_ButtonPress = 200
    OpenVRError = _OpenVRError

    class TrackedDevicePose_t(ctypes.Structure):
        _fields_ = [("mDeviceToAbsoluteTracking", _Matrix34), ("vVelocity", _Vector3), ("vAngularVelocity", _Vector3),
                    ("eTrackingResult", ctypes.c_int32), ("bPoseIsValid", ctypes.c_ubyte),
                    ("bDeviceIsConnected", ctypes.c_ubyte)]

    class VRControllerState_t(ctypes.Structure):
        _fields_ = [("unPacketNum", ctypes.c_uint32), ("ulButtonPressed", ctypes.c_uint64),
                    ("ulButtonTouched", ctypes.c_uint64), ("rAxis", _Axis * 5)]

    class VREvent_t(ctypes.Structure):
        _fields_ = [("eventType", ctypes.c_uint32), ("trackedDeviceIndex", ctypes.c_uint32),
                    ("eventAgeSeconds", ctypes.c_float), ("data", _EventData)]

    CONTROLLER = 3

    def __init__(self, frames, *, available: bool = True):
        self.frames, self.available = [dict(f) for f in frames], available
        self.frame, self.calls, self._queue, self._queued_for = 0, [], [], -1

    # ---- module functions
    def init(self, applicationType, pStartupInfo=None):
        self.calls.append(("init", applicationType))
        if not self.available:
            raise self.OpenVRError("InitError_Init_PathRegistryNotFound: Unable to read VR Path Registry")
        return self

    def shutdown(self):
        self.calls.append(("shutdown",))

    # ---- IVRSystem methods
    def _current(self) -> dict:
        return self.frames[min(self.frame, len(self.frames) - 1)] if self.frames else {}

    def getTrackedDeviceClass(self, deviceIndex):
        return self.TrackedDeviceClass_Controller if deviceIndex == self.CONTROLLER else (1 if deviceIndex == 0 else 0)

    def getControllerRoleForTrackedDeviceIndex(self, deviceIndex):
        return self.TrackedControllerRole_RightHand if deviceIndex == self.CONTROLLER else 0

    def pollNextEvent(self, event):
        if self._queued_for != self.frame:
            self._queued_for = self.frame
            presses = self._current().get("press", ()) if self.frame < len(self.frames) else ()
            codes = {"menu": self.k_EButton_ApplicationMenu, "trackpad": self.k_EButton_SteamVR_Touchpad}
            self._queue = [codes[p] for p in presses]
        if not self._queue:
            return False
        event.eventType, event.trackedDeviceIndex = self.VREvent_ButtonPress, self.CONTROLLER
        event.data.controller.button = self._queue.pop(0)
        return True

    def getDeviceToAbsoluteTrackingPose(self, origin, predictedSecondsToPhotonsFromNow, trackedDevicePoseArray):
        f = self._current()
        pose = trackedDevicePoseArray[self.CONTROLLER]
        rot, pos = np.asarray(f.get("rotation", np.eye(3)), float), np.reshape(f.get("position", [0, 0, 0]), (3, 1))
        m = np.hstack([rot, pos])                                                   # [3, 4]
        for r in range(3):
            for c in range(4):
                pose.mDeviceToAbsoluteTracking.m[r][c] = m[r, c]
        pose.bPoseIsValid = pose.bDeviceIsConnected = int(f.get("valid", True))
        return trackedDevicePoseArray

    def getControllerState(self, controllerDeviceIndex):
        f, state = self._current(), self.VRControllerState_t()
        state.unPacketNum = self.frame
        state.ulButtonPressed = (1 << self.k_EButton_Grip) if f.get("grip") else 0
        state.rAxis[self.k_EButton_SteamVR_Trigger - self.k_EButton_Axis0].x = float(f.get("trigger", 0.0))
        self.frame += 1
        return controllerDeviceIndex == self.CONTROLLER, state


#: module-level names of ``openvr`` the fake stands in for, and the IVRSystem methods it implements
FAKE_OPENVR_NAMES = ("VRApplication_Other", "TrackingUniverseStanding", "k_unMaxTrackedDeviceCount",
                     "TrackedDeviceClass_Controller", "TrackedControllerRole_LeftHand",
                     "TrackedControllerRole_RightHand",
                     "k_EButton_ApplicationMenu", "k_EButton_Grip", "k_EButton_Axis0", "k_EButton_SteamVR_Touchpad",
                     "k_EButton_SteamVR_Trigger", "VREvent_ButtonPress", "OpenVRError", "TrackedDevicePose_t",
                     "VRControllerState_t", "VREvent_t", "init", "shutdown")
FAKE_IVRSYSTEM_METHODS = ("getTrackedDeviceClass", "getControllerRoleForTrackedDeviceIndex", "pollNextEvent",
                          "getDeviceToAbsoluteTrackingPose", "getControllerState")


# ----------------------------------------------------------------------------- scripted operators
DRY_RUN_DEVICES = ("vive", "keyboard", "spacemouse", "kinesthetic", "hand")


def _vive_script(episodes: int, steps: int) -> list[dict]:
    frames = []
    for _ in range(episodes):
        frames.append({"position": [0.0, 1.0, 0.0], "press": ["menu"]})
        for t in range(steps):   # forward (-z in SteamVR) 1 cm per step, the trigger closing
            frames.append({"position": [0.0, 1.0, -0.01 * (t + 1)], "grip": True, "trigger": t / max(steps - 1, 1)})
        frames.append({"position": [0.0, 1.0, -0.01 * steps], "press": ["menu"]})
    return frames


def _spacemouse_chunks(episodes: int, steps: int) -> list[bytes]:
    from tasks.real.teleop_devices import BTN_1, EV_KEY, EV_REL, INPUT_EVENT

    def click(code):
        return INPUT_EVENT.pack(0, 0, EV_KEY, code, 1) + INPUT_EVENT.pack(0, 0, EV_KEY, code, 0)

    push = INPUT_EVENT.pack(0, 0, EV_REL, 1, -300) + INPUT_EVENT.pack(0, 0, EV_REL, 2, -150)  # away and up
    return [click(BTN_1), *[push] * steps, click(BTN_1)] * episodes


class _LoopbackHand:
    """A :class:`~tasks.real.teleop.HandKeypointStream` fed by a scripted sender over loopback UDP."""

    def __init__(self, stream, packets: list[bytes]):
        self.stream, self.packets = stream, list(packets)
        self._out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def start(self) -> None:
        self.stream.start()

    def read(self):
        if self.packets:
            self._out.sendto(self.packets.pop(0), self.stream.address)
        return self.stream.read()

    def close(self) -> None:
        self._out.close()
        self.stream.close()


def _hand_packets(episodes: int, steps: int) -> list[bytes]:
    from tasks.retarget import allegro_keypoints
    from tasks.sim.hand import HAND_HOME

    closed = HAND_HOME + np.array([0.0, 0.5, 0.5, 0.5] * 3 + [0.3, 0.3, 0.3, 0.3])
    poses = np.linspace(HAND_HOME, closed, steps)
    kp = allegro_keypoints(poses) / 1.6                  # [steps, 21, 3]: human-sized (retargeting scales 1.6)
    packets = []
    for _ in range(episodes):
        packets.append(json.dumps({"keypoints": kp[0].tolist(), "event": "toggle"}).encode())
        packets += [k.astype("<f4").tobytes() for k in kp]
        packets.append(json.dumps({"event": "toggle"}).encode())
    return packets


class _HandOnTheArm:
    """The operator's hand in kinesthetic teaching: each read while the fake arm is in manual mode 2
    moves its joints a little (``FakeXArmAPI.move_by_hand``), as a person pushing the arm would."""

    def __init__(self, api, per_step=(0.02, 0.0, 0.0, 0.01, 0.0, 0.0, 0.01)):
        self.api, self.per_step = api, np.asarray(per_step, dtype=np.float64)

    def __call__(self) -> None:
        if self.api.mode == 2:
            self.api.move_by_hand(self.api.joints + self.per_step)


class _ScriptedKeys:
    """Scripted key presses (one string per read), with a hook run at each read."""

    def __init__(self, script: list[str], hook=None):
        self.script, self.hook = iter(script), hook

    def __call__(self) -> str:
        if self.hook is not None:
            self.hook()
        return next(self.script, "")


def dry_run_device(name: str, *, episodes: int = 2, steps: int = 5, env=None):
    """A teleoperation device of kind ``name`` (:data:`DRY_RUN_DEVICES`) driven by a scripted operator:
    ``episodes`` times: start an episode, ``steps`` steps of motion, stop it; then it idles.
    ``"kinesthetic"`` needs ``env``, a dry-run xArm env (its fake arm is the one moved by hand).

    Example:
        >>> dev = dry_run_device("keyboard", episodes=1, steps=2)
        >>> dev.start(); [dev.read().event for _ in range(4)]
        ['toggle', None, None, 'toggle']
    """
    from tasks.real import teleop_devices as td

    keys = (["\n"] + ["wr"] * (steps - 1) + ["wrg", "\n"]) * episodes
    if name == "vive":
        return td.ViveController(openvr=FakeOpenVR(_vive_script(episodes, steps)))
    if name == "keyboard":
        return td.KeyboardTeleop(keys=keys)
    if name == "kinesthetic":
        from tasks.real.teleop import KinestheticTeaching

        api = getattr(getattr(env, "core", None), "api", None)
        if not hasattr(api, "move_by_hand"):
            raise ValueError("the kinesthetic dry run needs env=make_xarm_env(dry_run=True): its fake arm is moved "
                             "by hand")
        return KinestheticTeaching(events=td.KeyboardTeleop(keys=_ScriptedKeys(keys, _HandOnTheArm(api))))
    if name == "spacemouse":
        chunks = iter(_spacemouse_chunks(episodes, steps))
        return td.SpaceMouseTeleop(source=lambda: next(chunks, b""))
    if name == "hand":
        from tasks.real.teleop import HandKeypointStream

        return _LoopbackHand(HandKeypointStream("127.0.0.1", 0), _hand_packets(episodes, steps))
    raise ValueError(f"no scripted operator for device {name!r}; choose one of {list(DRY_RUN_DEVICES)}")
