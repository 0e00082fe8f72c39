"""An in-process fake of ``xarm.wrapper.XArmAPI`` (xarm-python-sdk 1.18), for the guard tests and ``dry_run=True``.

It keeps the vendor's names, argument names and return conventions (checked against the
installed packages by the tests), records every call, and injects a real robot's faults: latency and
stalls (xArm-Python-SDK#154), controller errors and warnings, a lost link.

Example:
    >>> api = FakeXArmAPI(is_radian=True)
    >>> [api.motion_enable(True), api.set_mode(1), api.set_state(0)]
    [0, 0, 0]
    >>> api.set_servo_angle_j([0, 0, 0, 3.0, 0, 0, 0])
    0
    >>> api.set_servo_angle_j([0, 2.5, 0, 0, 0, 0, 0])   # J2 past the table: API code -8
    -8
"""

from __future__ import annotations

import functools
import math
import threading
import time
from typing import NamedTuple

import numpy as np

from tasks.real.fakes.xarm_motion import online_plan, table_name
from tasks.robots import HOME
from tasks.safety import joint_table

__all__ = ["FakeXArmAPI", "FakeConnection", "Call", "FAKE_ONLY"]

NOT_CONNECTED, OUT_OF_RANGE, HAS_ERROR, STATE_NOT_READY = -1, -8, 1, 9  # xarm.x3.code.APIState
#: members of the fakes that the vendor packages do not have (fault injection and inspection)
FAKE_ONLY = frozenset({"calls", "commands", "inject_error", "inject_warning", "drop_connection", "second_connection",
                       "stall_next", "fail_next", "move_by_hand", "joints", "latency_s", "refuse_connect", "gripper_target", "stall",
                       "repeat", "unplug", "plug", "fail_starts", "serial", "kinematics", "firmware", "clock"})


class Call(NamedTuple):
    """One recorded call: method name, positional and keyword arguments, the fake's ``clock()`` at entry."""

    name: str
    args: tuple
    kwargs: dict
    t: float


def _sdk(kind: str = "set", *, needs_connection: bool = True):
    """Under the connection's one command lock (the SDK's ``UxbusCmd.lock``, held until the reply is in): record
    the call (its time is when the command goes out), apply a forced code or the not-connected convention, act,
    then hold the reply for the injected latency / stall (the command has acted; every other call on this
    connection waits, as with the SDK; :meth:`FakeXArmAPI.second_connection` has its own lock)."""

    def deco(fn):
        @functools.wraps(fn)
        def wrapper(self, *args, **kwargs):
            name = fn.__name__
            with self._cmd_lock:
                self.calls.append(Call(name, args, kwargs, self.clock()))
                delay = self.latency_s + self._take(self._stalls, name, 0.0)
                forced = self._take(self._fails, name, None)
                if forced is not None:
                    result = {"set": forced, "list": [forced]}.get(kind, (forced, None))
                elif needs_connection and not self._connected:  # xarm_is_connected: an int even where a list is usual
                    result = NOT_CONNECTED if kind in ("set", "list") else (NOT_CONNECTED, "xArm is not connect")
                else:
                    with self._lock:
                        self._advance()
                        result = fn(self, *args, **kwargs)
                if delay > 0:
                    self._sleep(delay)
                return result

        return wrapper

    return deco


class FakeXArmAPI:
    """A faithful stand-in for ``xarm.wrapper.XArmAPI`` (the surface the xArm env uses) with
    first-order joint dynamics toward the servo target.

    Return shapes are the SDK's (``xarm/x3/*.py``): most calls an int code, getters ``(code, value)``,
    ``set_fence_mode`` the whole reply list ``[code]`` (but ``-1`` when not connected); the settings calls
    that return the reply's raw status (``clean_error``, ``clean_warn``, ``set_tcp_offset``,
    ``set_reduced_*``, ``set_fence_mode``, ``set_collision_sensitivity``) give 1 while a controller error
    is active and 2 while only a warning is; ``set_tcp_load`` is a queued motion command (9 before the arm
    is ready to move, as the SDK's ``_check_code(is_move_cmd=True)``); ``set_collision_sensitivity`` ends
    with the SDK's own ``set_state(0)``; ``get_servo_angle()`` returns the last target (the controller's
    GET_JOINT_POS), ``get_servo_angle(is_real=True)`` the measured joints on firmware >= 1.9.110.

    Controller semantics kept: ``set_mode`` takes effect at ``set_state(0)``; ``set_state(0)`` needs
    motion enabled and no error; ``set_servo_angle_j`` targets move the arm only in mode 1 (first-order, at
    most ``max_speed``), ``set_servo_angle(wait=False)`` targets only in mode 6, joint online trajectory
    planning (each joint under the command's ``speed`` / ``mvacc``, the SDK's clamps, and the reduced-mode
    joint speed: :func:`tasks.real.fakes.xarm_motion.online_plan`), both in states 0-2 (else API code 9, or 1
    with an uncleared error); ``check_joint_limit`` returns -8 for a target past the
    joint table of the serial (the SDK's own rule); ``emergency_stop()`` puts the arm in state 4 until
    ``motion_enable(True)`` + ``set_state(0)``; an enabled reduced-mode TCP boundary raises controller
    error 35 for a target outside it; a dropped connection makes every call return -1.

    Args:
        port, is_radian, do_not_open: as ``XArmAPI`` (``do_not_open=False`` connects at once).
        serial: the robot serial ``sn`` (xArm7 serials start with ``"XS"``; ``sn[2:6]`` in [1305, 8500)
            selects the X4_1305 joint table).
        q0: initial joints [7] (rad); default the home pose.
        tau_s: time constant of the joint servo; ``max_speed``: rad/s cap (the servo mode's 180 deg/s).
        latency_s: added to every call.
        check_joint_limit: the SDK's client-side joint-range check (default True, as in the SDK).
        firmware: the controller's version ``(major, minor, revision)`` (``version_number``).
        clock: the time its joints move on and its calls are stamped with (``time.monotonic``; a test's
            :class:`tasks.real.loop.ManualClock`, whose ``sleep`` then holds the injected latency and stalls).

    Attributes (fake only, :data:`FAKE_ONLY`): ``calls`` (list of :class:`Call`), ``joints`` (true q [7]),
    :meth:`commands`, :meth:`inject_error`, :meth:`drop_connection`, :meth:`stall_next`,
    :meth:`fail_next`, :meth:`move_by_hand`, ``refuse_connect``.
    """

    def __init__(self, port=None, is_radian=False, do_not_open=False, *, serial: str = "XS120300000000", q0=None,
                 tau_s: float = 0.02, max_speed: float = math.pi, latency_s: float = 0.0,
                 check_joint_limit: bool = True, firmware: tuple = (2, 5, 0), clock=time.monotonic, **kwargs):
        self._port, self._default_is_radian, self.serial = port, bool(is_radian), serial
        self.clock, self._sleep = clock, getattr(clock, "sleep", time.sleep)
        self.calls: list[Call] = []
        self.latency_s, self.refuse_connect = float(latency_s), False
        self._stalls, self._fails = {}, {}  # method (None: any) -> one-off stall s / forced API codes left
        self._lock, self._connected = threading.RLock(), False  # the arm's state (the controller side)
        self._cmd_lock = threading.Lock()  # this connection's one command lock (the SDK side)
        self._seconds: list[FakeConnection] = []
        self._q = np.array(HOME if q0 is None else q0, dtype=np.float64)
        self._target, self._v = self._q.copy(), np.zeros(7)
        self._plan = (math.radians(20), math.radians(500))  # mode 6: speed, acceleration (the SDK's defaults)
        self._tau, self._max_speed, self._check_joint_limit = float(tau_s), float(max_speed), bool(check_joint_limit)
        self._mode = self._pending_mode = self._error = self._warn = 0
        self._state, self._enabled, self._error_latched = 4, False, False
        self._callbacks, self._boundary = [], None  # error/warn callbacks; the reduced-mode TCP boundary (mm)
        self._reduced, self._reduced_speed, self._collision, self._fence = False, None, 3, False
        self._tcp_offset = [0.0] * 6  # [x, y, z] mm, [roll, pitch, yaw] (the SDK's tcp_offset)
        self._tcp_load, self._report_callbacks = [0.0, [0.0, 0.0, 0.0]], []
        self._reduced_tcp_speed, self._rebound = 1000.0, 0
        self.firmware = tuple(int(v) for v in firmware)
        self._grip, self.gripper_target, self._grip_enabled = 850.0, 850.0, False
        self._t = clock()
        self.kinematics = None  # ArmKinematics, built on first use (get_position, the reduced-mode boundary)
        if not do_not_open:
            self.connect()

    # ---- fake internals -------------------------------------------------------------------------
    @staticmethod
    def _take(table: dict, name: str, default):
        for key in (name, None):
            if key in table:
                return table.pop(key)
        return default

    def _advance(self) -> None:
        now = self.clock()
        dt, self._t = now - self._t, now
        if dt <= 0:
            return
        if self._mode in (1, 6) and self._state in (0, 1, 2) and not self._error:
            speed = min(self._max_speed, self._reduced_speed or math.inf) if self._reduced else self._max_speed
            if self._mode == 1:
                step = (self._target - self._q) * (1.0 - math.exp(-dt / self._tau))
                self._q += np.clip(step, -speed * dt, speed * dt)
            else:
                self._q, self._v, _, _ = online_plan(self._q, self._v, self._target, min(speed, self._plan[0]),
                                                  self._plan[1], min(dt, 1.0))
            self._state = 1 if np.abs(self._target - self._q).max() > 1e-4 else 2
        else:
            self._v = np.zeros(7)
        self._grip += (self.gripper_target - self._grip) * (1.0 - math.exp(-dt / 0.05))

    def _table(self) -> np.ndarray:
        return joint_table(table_name(self.serial))

    def _kin(self):
        if self.kinematics is None:
            from tasks.real.kinematics import ArmKinematics

            self.kinematics = ArmKinematics()
        return self.kinematics

    def _raise(self, code: int, *, notify: bool = True) -> None:
        self._error, self._state = int(code), 4
        self._target = self._q.copy()
        for callback in list(self._callbacks) if notify else []:
            callback({"error_code": self._error, "warn_code": self._warn})

    # ---- fault injection and inspection (not on XArmAPI) ----------------------------------------
    def inject_warning(self, code: int) -> None:
        """Raise controller warning ``code`` (the arm keeps going; raw-status calls return 2 until ``clean_warn``)."""
        with self._lock:
            self._warn = int(code)
            for callback in list(self._callbacks):
                callback({"error_code": self._error, "warn_code": self._warn})

    def _status(self) -> int:
        """The raw status a reply carries now: 1 an error is active, 2 only a warning (UxbusState ERR_CODE / WAR_CODE)."""
        return 1 if self._error else 2 if self._warn else 0

    def _ready(self) -> bool:
        return self._enabled and self._state not in (4, 5) and not self._error

    def inject_error(self, code: int, *, latched: bool = False, notify: bool = True) -> None:
        """Raise controller error ``code`` (the arm stops, state 4); ``latched``: ``clean_error`` cannot clear it
        (an E-stop button still pressed); ``notify=False``: the report thread's callbacks do not fire (yet)."""
        with self._lock:
            self._advance()
            self._error_latched = latched
            self._raise(code, notify=notify)

    def drop_connection(self) -> None:
        """The network is gone: ``connected`` is False and every call returns -1 (on every connection)."""
        self._connected = False
        for other in self._seconds:
            other._connected = False

    def second_connection(self) -> FakeConnection:
        """Another ``XArmAPI`` connected to the same controller (the controller takes several; the env's e-stop
        uses one): its own command lock, so a call stalled here does not hold it up."""
        other = FakeConnection(self)
        self._seconds.append(other)
        return other

    def stall_next(self, seconds: float, method: str | None = None) -> None:
        """The next call (of ``method``, or any) blocks ``seconds`` before it acts (xArm-Python-SDK#154)."""
        self._stalls[method] = float(seconds)

    def fail_next(self, method: str, code: int) -> None:
        """The next call of ``method`` returns API code ``code`` without acting."""
        self._fails[method] = int(code)

    def move_by_hand(self, q7) -> None:
        """Kinesthetic teaching: put the joints at ``q7`` (only in manual mode 2, like the real arm)."""
        with self._lock:
            if self._mode != 2:
                raise RuntimeError(f"the arm is in mode {self._mode}, not manual mode 2: it cannot be moved by hand")
            self._q[:] = self._target[:] = np.asarray(q7, dtype=np.float64)

    @property
    def joints(self) -> np.ndarray:
        with self._lock:
            self._advance()
            return self._q.copy()

    def commands(self) -> np.ndarray:
        """Every ``set_servo_angle_j`` / ``set_servo_angle`` target received, in rad: float64 ``[n, 7]``."""
        rows = []
        for c in self.calls:
            if c.name == "set_servo_angle_j":
                rows.append(self._rad(c.args[0] if c.args else c.kwargs["angles"], c.kwargs.get("is_radian")))
            elif c.name == "set_servo_angle":
                rows.append(self._rad(c.args[1] if len(c.args) > 1 else c.kwargs["angle"], c.kwargs.get("is_radian")))
        return np.array(rows, dtype=np.float64).reshape(-1, 7)

    def _rad(self, values, is_radian) -> np.ndarray:
        is_radian = self._default_is_radian if is_radian is None else is_radian
        values = np.asarray(values, dtype=np.float64)[:7]
        return values if is_radian else np.radians(values)

    # ---- XArmAPI surface ------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def default_is_radian(self) -> bool:
        return self._default_is_radian

    @property
    def sn(self):
        return self.serial if self._connected else None

    @property
    def axis(self) -> int:
        return 7

    @property
    def device_type(self) -> int:
        return 7  # XCONF.Robot.Type.XARM7_X4

    @property
    def mode(self) -> int:
        return self._mode

    @property
    def state(self) -> int:
        with self._lock:
            self._advance()
            return self._state

    @property
    def error_code(self) -> int:
        return self._error

    @property
    def warn_code(self) -> int:
        return self._warn

    @property
    def has_error(self) -> bool:
        return self._error != 0

    @property
    def version_number(self) -> tuple:
        return self.firmware

    @property
    def tcp_offset(self) -> list:
        return list(self._tcp_offset)

    @property
    def tcp_load(self) -> list:
        return [self._tcp_load[0], list(self._tcp_load[1])]

    @property
    def collision_sensitivity(self) -> int:
        return self._collision

    def connect(self, port=None, baudrate=None, timeout=None, axis=None, **kwargs):
        self.calls.append(Call("connect", (), {"port": port}, self.clock()))
        if self.refuse_connect:
            raise Exception(f"can not connect to port/ip {port or self._port}")  # what the SDK raises
        self._connected = True

    def disconnect(self):
        self.calls.append(Call("disconnect", (), {}, self.clock()))
        self._connected = False

    @_sdk("get")
    def get_robot_sn(self):
        return 0, self.serial

    @_sdk("get")
    def get_version(self):
        return 0, f"7,7,{self.serial},AC1201000000,v{'.'.join(map(str, self.firmware))}"

    @_sdk("get")
    def get_err_warn_code(self, show=False, lang="en"):
        return 0, [self._error, self._warn]

    @_sdk()
    def motion_enable(self, enable=True, servo_id=None):
        self._enabled = bool(enable)
        if not enable:
            self._state = 4
        return 0

    @_sdk()
    def set_mode(self, mode=0, detection_param=0):
        self._pending_mode = int(mode)
        return 0

    @_sdk()
    def set_state(self, state=0):
        if state in (3, 4, 6):
            self._state, self._target = (4 if state == 6 else state), self._q.copy()
        elif state == 0 and self._enabled and not self._error:
            self._state, self._mode = 0, self._pending_mode
            self._target, self._v = self._q.copy(), np.zeros(7)
        return 0

    @_sdk()
    def clean_error(self):
        if not self._error_latched:
            self._error = 0
        return self._status()

    @_sdk()
    def clean_warn(self):
        self._warn = 0
        return self._status()

    @_sdk()
    def emergency_stop(self):
        self._state, self._target = 4, self._q.copy()  # XArmAPI.emergency_stop returns None

    @_sdk("get")
    def get_servo_angle(self, servo_id=None, is_radian=None, is_real=False):
        is_radian = self._default_is_radian if is_radian is None else is_radian
        measured = is_real and self.firmware >= (1, 9, 110)  # else GET_JOINT_POS: the controller's target
        q = [round(float(v if is_radian else math.degrees(v)), 6) for v in (self._q if measured else self._target)]
        return 0, (q if servo_id is None or servo_id == 8 else q[servo_id - 1])

    @_sdk("get")
    def get_position(self, is_radian=None):
        is_radian = self._default_is_radian if is_radian is None else is_radian
        pos, quat = self._kin().fk(self._q)
        w, x, y, z = quat
        rpy = [math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)), math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
               math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))]
        return 0, [*(pos * 1000.0).round(6).tolist(), *[round(a if is_radian else math.degrees(a), 6) for a in rpy]]

    def _refuse_target(self, q) -> int | None:
        """The SDK's and the controller's checks of a joint target, as both servo calls make them: the
        joint table (XArm._is_out_of_joint_range: the serial's table, 0.1 deg of slack), an active error,
        a state that is not ready, and the reduced-mode boundary (controller error 35). None: accepted."""
        if self._check_joint_limit:
            table, slack = self._table(), math.radians(0.1)
            if ((q < table[:, 0] - slack) | (q > table[:, 1] + slack)).any():
                return OUT_OF_RANGE
        if self._error:
            return HAS_ERROR
        if not self._enabled or self._state not in (0, 1, 2):
            return STATE_NOT_READY
        if (self._reduced or self._fence) and self._boundary is not None:
            x_max, x_min, y_max, y_min, z_max, z_min = self._boundary
            x, y, z = self._kin().tcp_mm(q)
            if not (x_min <= x <= x_max and y_min <= y <= y_max and z_min <= z <= z_max):
                self._raise(35)  # controller error 35: safety boundary limit
                return HAS_ERROR
        return None

    @_sdk()
    def set_servo_angle_j(self, angles, speed=None, mvacc=None, mvtime=None, is_radian=None, **kwargs):
        q = self._rad(angles, is_radian)
        refused = self._refuse_target(q)
        if refused is not None:
            return refused
        if self._mode == 1:  # other modes: the controller ignores servo targets (the SDK only warns)
            self._target = q.copy()
        return 0

    @_sdk()
    def set_servo_angle(self, servo_id=None, angle=None, speed=None, mvacc=None, mvtime=None, relative=False,
                        is_radian=None, wait=False, timeout=None, radius=None, **kwargs):
        assert (servo_id is None or servo_id == 8) and angle is not None and not relative and not wait, \
            "the fake takes all seven joints, absolute, wait=False (what the env sends)"
        is_radian = self._default_is_radian if is_radian is None else is_radian
        q = self._rad(angle, is_radian)
        refused = self._refuse_target(q)
        if refused is not None:
            return refused
        to_rad = (lambda v: float(v)) if is_radian else math.radians
        spd = self._plan[0] if speed is None else to_rad(speed)  # XArm.__get_joint_motion_params' clamps
        acc = self._plan[1] if mvacc is None else to_rad(mvacc)
        self._plan = (min(max(spd, 0.0), math.pi), min(max(acc, 0.0), 20.0))
        if self._mode == 6:  # in mode 0 the controller would queue it: not modelled (the env uses mode 6)
            self._target = q.copy()
        return 0

    @_sdk()
    def set_reduced_tcp_boundary(self, boundary):
        b = list(map(int, boundary))  # the SDK's ordering: [x_max, x_min, y_max, y_min, z_max, z_min]
        self._boundary = [max(b[0], b[1]), min(b[0], b[1]), max(b[2], b[3]), min(b[2], b[3]), max(b[4], b[5]), min(b[4], b[5])]
        return self._status()

    @_sdk()
    def set_reduced_max_joint_speed(self, speed, is_radian=None):
        is_radian = self._default_is_radian if is_radian is None else is_radian
        self._reduced_speed = float(speed if is_radian else math.radians(speed))
        return self._status()

    @_sdk()
    def set_reduced_mode(self, on):
        self._reduced = bool(on)
        return self._status()

    @_sdk("list")
    def set_fence_mode(self, on):
        self._fence = bool(on)
        return [self._status()]  # XArm.set_fence_mode returns the reply list, not its code

    @_sdk("get")
    def get_reduced_states(self, is_radian=None):
        is_radian = self._default_is_radian if is_radian is None else is_radian
        speed = math.pi if self._reduced_speed is None else self._reduced_speed
        jrange = [float(v) for row in self._table() for v in row]
        return 0, [int(self._reduced), list(self._boundary or [0] * 6), self._reduced_tcp_speed,
                   speed if is_radian else round(math.degrees(speed), 1),
                   jrange if is_radian else [round(math.degrees(v), 2) for v in jrange], int(self._fence), self._rebound]

    @_sdk()
    def set_tcp_offset(self, offset, is_radian=None, wait=True, **kwargs):
        is_radian = self._default_is_radian if is_radian is None else is_radian
        self._tcp_offset = [float(v if is_radian or i < 3 else math.radians(v)) for i, v in enumerate(offset[:6])]
        return self._status()

    @_sdk()
    def set_tcp_load(self, weight, center_of_gravity, wait=False, **kwargs):
        if self._error:
            return HAS_ERROR
        if not self._ready():  # a queued motion command: the SDK's _check_code(is_move_cmd=True)
            return STATE_NOT_READY
        self._tcp_load = [float(weight), [float(v) for v in center_of_gravity[:3]]]
        return 0

    @_sdk()
    def set_collision_sensitivity(self, value, wait=True):
        assert isinstance(value, int) and 0 <= value <= 5  # the SDK's own check
        self._collision = int(value)
        code = self._status()
        if self._enabled and not self._error:  # XArm.set_collision_sensitivity ends with self.set_state(0)
            self._state, self._mode, self._target = 0, self._pending_mode, self._q.copy()
        return code

    @_sdk()
    def register_report_callback(self, callback=None, report_cartesian=True, report_joints=True, report_state=True,
                                 report_error_code=True, report_warn_code=True, report_mtable=True, report_mtbrake=True,
                                 report_cmd_num=True):
        if callback is not None and callback not in self._report_callbacks:
            self._report_callbacks.append(callback)
            callback({"error_code": self._error, "warn_code": self._warn, "state": self._state})  # always fresh here
        return True

    @_sdk(needs_connection=False)
    def release_report_callback(self, callback=None):
        self._report_callbacks = [] if callback is None else [c for c in self._report_callbacks if c is not callback]
        return True

    @_sdk()
    def register_error_warn_changed_callback(self, callback=None):
        if callback is not None and callback not in self._callbacks:
            self._callbacks.append(callback)
        return True

    @_sdk(needs_connection=False)
    def release_error_warn_changed_callback(self, callback=None):
        self._callbacks = [] if callback is None else [c for c in self._callbacks if c is not callback]
        return True

    @_sdk()
    def set_gripper_enable(self, enable, **kwargs):
        self._grip_enabled = bool(enable)
        return 0

    @_sdk()
    def set_gripper_mode(self, mode, **kwargs):
        return 0

    @_sdk()
    def set_gripper_position(self, pos, wait=False, speed=None, auto_enable=False, timeout=None, **kwargs):
        if self._grip_enabled or auto_enable:
            self.gripper_target = float(min(max(pos, -10.0), 850.0))
        return 0

    @_sdk("get")
    def get_gripper_position(self, **kwargs):
        return 0, int(round(self._grip))


class FakeConnection:
    """A second ``XArmAPI`` connection to a :class:`FakeXArmAPI`'s controller (:meth:`FakeXArmAPI.second_connection`,
    made for the e-stop): the SDK surface an e-stop needs, its own command lock; calls are recorded in the arm's
    ``calls``."""

    def __init__(self, arm: FakeXArmAPI):
        self._arm, self._cmd_lock, self._connected = arm, threading.Lock(), True

    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def default_is_radian(self) -> bool:
        return self._arm.default_is_radian

    @property
    def state(self) -> int:
        return self._arm.state

    @property
    def error_code(self) -> int:
        return self._arm.error_code

    def connect(self, port=None, baudrate=None, timeout=None, axis=None, **kwargs):
        self._connected = self._arm.connected

    def disconnect(self):
        self._connected = False

    def emergency_stop(self):
        with self._cmd_lock:
            arm = self._arm
            arm.calls.append(Call("emergency_stop", (), {"connection": 2}, arm.clock()))
            if self._connected:
                with arm._lock:
                    arm._advance()
                    arm._state, arm._target = 4, arm._q.copy()
