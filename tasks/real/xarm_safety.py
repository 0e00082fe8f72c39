"""What keeps the real xArm7 safe besides the shared :class:`tasks.safety.SafetyLayer`: the joint table
from the serial, the workspace box through forward kinematics, the guard log, and the SDK's replies read
one way (:func:`sdk_reply`, :func:`checked`); the guarded channel every command to the controller leaves
through is :class:`tasks.real.xarm_link.XArmLink`.

Facts (xarm-python-sdk 1.18; ``docs/real.md``, the xArm7 env): an xArm7's serial starts with
``"XS"`` (the SDK's ``axis_map = {5: 'F', 6: 'I', 7: 'S'}``); ``sn[2:6]`` in [1305, 8500) selects the
``X4_1305`` joint table (``XArm._is_out_of_joint_range``); the controller's TCP boundary is
``[x_max, x_min, y_max, y_min, z_max, z_min]`` mm, set on with reduced and fence mode.

Example:
    >>> table_for_serial("XS130512345678"), table_for_serial("XS120012345678")
    ('X4_1305', 'X4')
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from mvp_tr.core.errors import UserError
from tasks.safety import JOINT_TABLES

__all__ = ["CONTROLLER_ERRORS", "API_CODES", "describe_code", "table_for_serial", "check_serial_table", "Workspace",
           "GuardLog", "GUARD_KINDS", "READY_STATES", "SETTING_OK", "IS_REAL_FIRMWARE", "MOTION_MODE",
           "ONLINE_PLANNING_FIRMWARE", "check_firmware", "checked", "sdk_reply",
           "connect_xarm", "xarm7_table"]

log = logging.getLogger(__name__)
READY_STATES = (0, 1, 2)  # xArm states in which servo targets are executed (3: paused, 4: stopped)
#: the mode the env moves the arm in: joint online trajectory planning (``set_servo_angle(wait=False)`` with a joint
#: speed and acceleration; a new target replans from the current velocity). Mode 1 (``set_servo_angle_j``) executes
#: each target at the full speed at once: a 5 Hz step of 0.1 rad is a jerk
MOTION_MODE = 6
#: the firmware from which the controller plans online (mode 6 / 7 interrupt the running motion with continuous
#: velocity: UFACTORY, xArm-Python-SDK issues #40 and #48; older firmware finishes each target first)
ONLINE_PLANNING_FIRMWARE = (1, 11, 0)
#: the codes of a settings call that returns the reply's raw status (``set_tcp_offset``, ``set_reduced_*``,
#: ``set_fence_mode``, ``set_collision_sensitivity``, ``clean_warn``) that mean it was executed: 0, and 2 (only a
#: warning is active; the SDK's own ``_check_code`` counts WAR_CODE as success); 1 (an error is active) is not
SETTING_OK = (0, 2)
#: the firmware from which ``get_servo_angle(is_real=True)`` reads the measured joints (the SDK's own gate in
#: ``XArm.get_servo_angle``: ``version_is_ge(1, 9, 110)``); older firmware returns the controller's targets
IS_REAL_FIRMWARE = (1, 9, 110)

#: controller error codes the env names when it aborts (``xarm_api_code.md``); any nonzero code aborts
CONTROLLER_ERRORS = {
    1: "emergency stop button pushed", 2: "emergency IO triggered", 3: "three-state switch released",
    22: "self-collision", 23: "joint angle exceeds limit", 24: "speed exceeds limit",
    30: "feedback speed exceeds limit", 31: "collision caused abnormal current", 35: "safety boundary limit"}
#: API return codes of motion calls (``xarm.x3.code.APIState``); any nonzero code aborts
API_CODES = {
    -1: "not connected", -2: "not ready (motion not enabled or state not set)", -3: "API exception",
    -7: "joint limit", -8: "out of range (SDK joint-limit check)", -9: "emergency stop",
    1: "the controller has an uncleared error", 2: "the controller has an uncleared warning",
    3: "reply timeout", 9: "state not ready", 10: "invalid result", 12: "parameter error"}
#: guard kinds the xArm env adds to the safety layer's counts (events are "<kind>[ detail]")
GUARD_KINDS = ("stall", "stale_frame", "repeated_frame", "watchdog_hold", "workspace", "sdk_error", "disconnected",
               "not_ready", "estop", "camera_error", "motion_refused")


def describe_code(code: int, *, controller: bool) -> str:
    """A short text for a controller error code (``controller=True``) or an API return code."""
    table = CONTROLLER_ERRORS if controller else API_CODES
    return table.get(int(code), "see the xArm SDK's xarm_api_code.md")


def table_for_serial(sn) -> str:
    """The xArm7 joint table of a robot serial, as the SDK chooses it: ``"X4_1305"`` when ``sn[2:6]``
    is in [1305, 8500), else ``"X4"``; ``ValueError`` for a serial that is not an xArm7's."""
    text = sn if isinstance(sn, str) else ""
    if not (len(text) >= 6 and text[:2].upper() == "XS" and text[2:6].isdigit()):
        raise ValueError(f"robot serial {sn!r} is not an xArm7 serial ('XS' + digits, as XArmAPI.sn reports; 'XF' is an "
                         "xArm5, 'XI' an xArm6): this env drives the xArm7 only; check the ip of the arm")
    return "X4_1305" if 1305 <= int(text[2:6]) < 8500 else "X4"


def xarm7_table(api, requested: str | None) -> tuple[str, str]:
    """``(serial, joint table)`` of a connected arm; ``ValueError`` unless it is an xArm7 X4 whose serial's table
    agrees with ``requested`` (None: take the serial's)."""
    serial = api.sn or checked(api.get_robot_sn(), "get_robot_sn")
    table = check_serial_table(serial, requested)
    if getattr(api, "axis", 7) != 7 or getattr(api, "device_type", 7) not in (7, 71305):
        raise ValueError(f"the arm {serial} reports {api.axis} axes, type {api.device_type}: this env drives the "
                         "xArm7 X4 (J4 -11..225 deg) only")
    return serial, table


def check_serial_table(sn, requested: str | None) -> str:
    """The joint table for serial ``sn``; an explicit ``requested`` table must agree with it."""
    table = table_for_serial(sn)
    if requested is not None and requested != table:
        if requested not in JOINT_TABLES:
            raise ValueError(f"joint_table={requested!r} is unknown; use None (from the serial) or one of {sorted(JOINT_TABLES)}")
        raise ValueError(f"joint_table={requested!r} disagrees with the arm's serial {sn!r}, whose table is {table!r} "
                         "(sn[2:6] in [1305, 8500) -> X4_1305); leave joint_table=None to use the serial's")
    return table


class Workspace:
    """An axis-aligned TCP box in the robot base frame (mm), checked through forward kinematics.

    Args:
        box_mm: ``(x_min, x_max, y_min, y_max, z_min, z_max)``.
        kinematics: a :class:`tasks.real.kinematics.ArmKinematics`.

    Example:
        >>> from tasks.real.kinematics import ArmKinematics
        >>> from tasks.robots import HOME
        >>> box = Workspace((150, 700, -400, 400, -110, 600), ArmKinematics())
        >>> box.violation_mm(HOME)
        0.0
    """

    def __init__(self, box_mm, kinematics):
        box = np.asarray(box_mm, dtype=np.float64).reshape(-1)
        if box.shape != (6,) or not np.isfinite(box).all() or not (box[0::2] < box[1::2]).all():
            raise ValueError(f"workspace_mm={tuple(box_mm)} must be (x_min, x_max, y_min, y_max, z_min, z_max) in mm, "
                             "each min < max")
        self.low, self.high = box[0::2], box[1::2]  # [3] each
        self.kinematics = kinematics

    def violation_mm(self, q7) -> float:
        """How far (mm) the TCP at joints ``q7`` is outside the box (0 inside)."""
        p = self.kinematics.tcp_mm(q7)
        return float(max(0.0, (self.low - p).max(), (p - self.high).max()))

    def allows(self, new_q7, current_q7) -> bool:
        """A target is allowed inside the box, or (a robot started outside) when it does not go farther out."""
        v_new = self.violation_mm(new_q7)
        return v_new == 0.0 or v_new <= self.violation_mm(current_q7) + 1e-6

    def boundary(self, margin_mm: float = 0.0) -> list[int]:
        """The controller's reduced-mode boundary ``[x_max, x_min, y_max, y_min, z_max, z_min]`` (mm, ints), the box
        grown by ``margin_mm`` so the env's own check acts first and the controller's is the backstop."""
        lo, hi = np.floor(self.low - margin_mm), np.ceil(self.high + margin_mm)
        return [int(v) for v in (hi[0], lo[0], hi[1], lo[1], hi[2], lo[2])]


class GuardLog:
    """Guard events between two reads (:meth:`take`), counted by kind into the safety layer's ``counts``
    and logged once per kind (thread-safe: the watchdog and the SDK's report thread fire too).

    Args:
        counts: the :class:`tasks.safety.SafetyLayer` ``counts`` dict (the env's ``safety_counts()``).
    """

    def __init__(self, counts: dict):
        for kind in GUARD_KINDS:
            counts.setdefault(kind, 0)
        self.counts = counts
        self._events: list[str] = []
        self._lock = threading.Lock()
        self._logged: set[str] = set()

    def fire(self, event: str, *, counted: bool = True, error: bool = False) -> str:
        """Record ``event`` (``"<kind>[ detail]"``); ``counted=False`` for kinds the safety layer counts itself."""
        kind = event.split(" ", 1)[0]
        with self._lock:
            self._events.append(event)
            if counted:
                self.counts[kind] = self.counts.get(kind, 0) + 1
            first = kind not in self._logged
            self._logged.add(kind)
        if error:
            log.error("xArm guard: %s", event)
        elif first and counted:  # the safety layer logs its own kinds
            log.warning("xArm guard: %s (further %s events are only counted)", event, kind)
        return event

    def take(self) -> list[str]:
        """The events since the last call (oldest first), and forget them."""
        with self._lock:
            events, self._events = self._events, []
        return events


def connect_xarm(ip: str, *, report: bool = True):
    """A connected ``xarm.wrapper.XArmAPI`` (radians); one clear error when the SDK is missing or the arm is not there.
    ``report=False``: no report socket (the e-stop's second connection: the SDK then asks for the state)."""
    try:
        from xarm.wrapper import XArmAPI
    except ImportError as err:
        raise ImportError(f"the xArm env needs xarm-python-sdk: pip install -e '.[real]' -c constraints.txt ({err})") from err
    api = XArmAPI(ip, is_radian=True, do_not_open=True, **({} if report else {"enable_report": False}))
    try:
        api.connect()
    except Exception as err:  # the SDK raises a bare Exception
        raise ConnectionError(f"cannot connect to the xArm at {ip} ({err}); check the cable, the ip and that the "
                              "controller is on (or pass dry_run=True)") from err
    return api


def check_firmware(version) -> None:
    """``RuntimeError`` before anything moves unless ``version`` (``XArmAPI.version_number``) plans online (mode 6)."""
    need = ".".join(map(str, ONLINE_PLANNING_FIRMWARE))
    if not (isinstance(version, tuple) and len(version) == 3 and tuple(version) >= ONLINE_PLANNING_FIRMWARE):
        have = ".".join(map(str, version)) if isinstance(version, tuple) else repr(version)
        raise RuntimeError(f"xArm firmware {have} is older than {need}: the env moves the arm in mode {MOTION_MODE} "
                           f"(joint online trajectory planning), which needs firmware >= {need}; update the controller "
                           "(UFACTORY Studio: Settings > General > Firmware update); nothing has moved")


def sdk_reply(result, name: str) -> tuple[int, object]:
    """An SDK reply as ``(code, value)``: an int code -> ``(code, None)``; ``(code, value)`` as is; a reply list
    ``[code, ...]`` (``set_fence_mode`` returns the SDK's whole reply) -> ``(code, the rest or None)``. Any other
    shape is one :class:`UserError` naming the call and the reply (an SDK this env was not written for).

    Example:
        >>> sdk_reply(0, "set_mode"), sdk_reply((0, [1, 2]), "get_err_warn_code"), sdk_reply([2], "set_fence_mode")
        ((0, None), (0, [1, 2]), (2, None))
    """
    def is_code(v) -> bool:
        return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

    if is_code(result):
        return int(result), None
    if isinstance(result, (tuple, list)) and result and is_code(result[0]):
        rest = list(result[1:])
        if isinstance(result, tuple) and len(rest) == 1:
            return int(result[0]), rest[0]
        return int(result[0]), rest or None
    raise UserError(f"xArm {name} returned {result!r}, not an SDK reply (an int code, (code, value) or [code, ...]); "
                    "this env is written for xarm-python-sdk 1.18 (pip install -e '.[real]' -c constraints.txt)")


def checked(result, name: str, ok=(0,)):
    """An SDK reply (any shape :func:`sdk_reply` takes) -> its value; ``RuntimeError`` naming a code not in ``ok``."""
    code, value = sdk_reply(result, name)
    if code not in ok:
        what = "a controller error is active" if code == 1 and 1 not in ok else describe_code(code, controller=False)
        raise RuntimeError(f"xArm {name} failed with API code {code} ({what})")
    return value
