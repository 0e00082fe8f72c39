"""A fake xArm7 controller on TCP that the unmodified vendor SDK (xarm-python-sdk 1.18) talks to.

``python -m tasks.real.fakes.xarm_controller [--host 127.0.0.1] [--port 502] [--report-port 30002] [--stall S]
[--error CODE] [--warn CODE] [--drop] [--at N]`` serves, on ``host``:

* the command port (the SDK always dials 502: ``XCONF.SocketConf.TCP_CONTROL_PORT``; it takes no port
  argument and treats any other port as a report socket) with the SDK's private Modbus-TCP framing: a
  request is ``transaction id u16 | protocol u16 (2, or 3 once the SDK sees firmware >= 1.8.6) | length
  u16 | register u8 | payload``; the reply echoes the first three fields, the register, then one
  status byte (0x40: an error is active, 0x20: a warning is active, 0x10: not ready to move, 0x08:
  invalid) and the register's data. Integers are big-endian, floats little-endian fp32 (``BytesData``);
* the "rich" report port (30002, the SDK's default ``report_type``): every ``report_interval_s``
  (0.2 s, as the real controller's normal and rich reports) a 587-byte packet in the layout the SDK's
  ``_handle_report_data`` parses (state, mode, joints, pose, error / warn codes, TCP offset and load,
  collision sensitivity, joint speeds, reduced-mode states).

The arm: seven joints on the project's joint table (from the serial, as the SDK chooses it), motors
that ``motion_enable`` switches, ``set_mode`` taking effect at ``set_state(0)``, states 0 (ready), 1
(moving), 2 (sleeping), 3 (paused), 4 (stopped). In servo mode 1 a ``set_servo_angle_j`` target is
executed at the full joint speed (pi rad/s, or the reduced-mode joint speed) at once: a large jump is a
full-speed move with an unbounded acceleration. In mode 6 (joint online trajectory planning, the env's
mode) a ``set_servo_angle`` target (MOVE_JOINT) is reached on a planned path that keeps each joint under
the command's speed and acceleration (and the reduced-mode joint speed), a new target replanning from
the current velocity (:func:`online_plan`). :attr:`FakeController.peak_joint_speed`,
:attr:`peak_joint_acc` and :attr:`servo_log` show what the joints did. A target
past the joint table raises controller error 23, one whose TCP leaves the reduced-mode boundary
(reduced or fence mode on) error 35. ``get_servo_angle()`` returns the last target (what the real
controller's GET_JOINT_POS returns), ``get_servo_angle(is_real=True)`` the measured joints. The xArm
Gripper answers Modbus-RTU on the tool RS-485 (register 124) and follows its target.

Fault injection, from the command line (``--at N``: on the N-th servo command) or the Python API:
:meth:`FakeController.stall` (the next reply is held N s), :meth:`raise_error` (the status bit, the
report's code, state 4), :meth:`raise_warning`, :meth:`drop` (every client socket is closed).

Example (``start()`` binds the ports; a report packet needs none):
    >>> ctl = FakeController("127.0.0.1")
    >>> packet = ctl.report()
    >>> len(packet), packet[4] & 0x0F, packet[4] >> 4   # bytes, state 4 (stopped), mode 0
    (587, 4, 0)
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import socket
import struct
import threading
import time
from typing import NamedTuple

import numpy as np

from tasks.real.fakes.xarm_gripper import BAUDRATES, GRIPPER_BAUD, FakeGripper
from tasks.real.fakes.xarm_motion import online_plan, servo_j, table_name
from tasks.real.fakes.xarm_wire import ERR, INVALID, NOT_READY, REGISTERS, WARN, f32, get_f32, rich_report
from tasks.safety import joint_table

__all__ = ["FakeController", "ServoCommand", "main"]

log = logging.getLogger(__name__)

class ServoCommand(NamedTuple):
    """One joint target the controller received (``set_servo_angle_j`` in mode 1, ``set_servo_angle`` in mode 6):
    ``time.monotonic()``, the target [7] (rad), the measured joints then [7], the joint speed (rad/s) it is executed
    at (0: not executed), the acceleration limit (rad/s^2; inf: mode 1's none) and the register (29 or 23)."""

    t: float
    target: np.ndarray
    q: np.ndarray
    speed: float
    acc: float = math.inf
    register: int = 29


class FakeController:
    """The xArm7 controller's TCP side (module docstring), in threads.

    Args:
        host: the address to serve on (any 127.x.y.z works on Linux: tests use their own so they do not collide).
        port, report_port: the command and the rich-report port (the SDK dials 502 and 30002).
        serial, control_box_sn, firmware: what ``get_version`` reports (``"7,7,<sn>,<box>,v<firmware>"``).
        q0: initial joints [7] (rad), default the project's home pose.
        max_speed: the servo mode's joint speed, rad/s.
        report_interval_s: the report period.
        tool_baud: the tool RS-485's baud rate at start (the SDK resets it to the gripper's 2 Mbaud, in ~1.3 s).

    Attributes:
        requests: ``(time, register, payload)`` of every request; servo_log: the :class:`ServoCommand` s;
        peak_joint_speed: the fastest joint speed reached (rad/s); unknown: registers it did not answer.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 502, report_port: int = 30002, *,
                 serial: str = "XS120300000000", control_box_sn: str = "AC1201000000", firmware: str = "2.5.0",
                 q0=None, max_speed: float = math.pi, report_interval_s: float = 0.2, tool_baud: int = GRIPPER_BAUD):
        from tasks.robots import HOME

        self.host, self.port, self.report_port = host, int(port), int(report_port)
        self.serial, self.control_box_sn, self.firmware = serial, control_box_sn, firmware
        self.table = joint_table(table_name(serial))
        self.max_speed, self.report_interval_s = float(max_speed), float(report_interval_s)
        self._lock = threading.RLock()
        self._q = np.array(HOME if q0 is None else q0, dtype=np.float64)
        self._target, self._velocity = self._q.copy(), np.zeros(7)
        self._plan = (math.pi, 20.0)  # mode 6: the last command's speed and acceleration limits
        self.mode = self._pending_mode = 0
        self.state, self.enabled, self.error_code, self.warn_code = 4, False, 0, 0
        self._latched = False
        self.cmdnum = 0
        self.tcp_offset = [0.0] * 6
        self.tcp_load = [0.0, 0.0, 0.0, 0.0]  # kg, centre of mass x, y, z mm
        self.collision_sensitivity, self.teach_sensitivity = 3, 3
        self.reduced_mode, self.fence_mode, self.collision_rebound = 0, 0, 0
        self.boundary = [0] * 6  # [x_max, x_min, y_max, y_min, z_max, z_min] mm
        self.reduced_tcp_speed, self.reduced_joint_speed = 1000.0, math.pi
        self.reduced_joint_range = [v for row in self.table for v in row]
        self.feedback_type, self.tgpio_baud_index = 0, BAUDRATES.index(int(tool_baud))
        self.gripper = FakeGripper()
        self.requests: list[tuple[float, int, bytes]] = []
        self.servo_log: list[ServoCommand] = []
        self._peak = self._peak_acc = 0.0
        self.unknown: set[int] = set()
        self._stalls: dict = {}  # register (None: any) -> seconds the next reply is held
        self._at: list[tuple[int, str, float]] = []  # (servo command number, action, value)
        self._t = time.monotonic()
        self._kin = None
        self._servers: list[socket.socket] = []
        self._clients: set[socket.socket] = set()
        self._threads: list[threading.Thread] = []
        self._alive = False

    # ---- lifecycle ------------------------------------------------------------------------------------
    def start(self) -> FakeController:
        """Bind both ports and serve; ``OSError`` when a port cannot be bound (502 needs root or CAP_NET_BIND_SERVICE)."""
        try:
            for port, handler in ((self.port, self._serve_commands), (self.report_port, self._serve_report)):
                server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                server.bind((self.host, port))
                server.listen(4)
                server.settimeout(0.1)
                self._servers.append(server)
                self._spawn(self._accept, server, handler)
        except OSError:
            self.close()
            raise
        self._alive = True
        return self

    def close(self) -> None:
        """Stop serving; every socket closed."""
        self._alive = False
        self.drop()
        for server in self._servers:
            server.close()
        self._servers.clear()
        deadline = time.monotonic() + 2.0  # one budget for all threads (daemons): Ctrl-C ends the server in ~2 s
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=max(0.0, deadline - time.monotonic()))
        self._threads.clear()

    def __enter__(self) -> FakeController:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _spawn(self, fn, *args) -> None:
        thread = threading.Thread(target=fn, args=args, daemon=True, name=f"fake-xarm-{fn.__name__}")
        self._threads.append(thread)
        thread.start()

    def _accept(self, server: socket.socket, handler) -> None:
        while self._servers and server in self._servers:
            try:
                conn, _ = server.accept()
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return
            conn.settimeout(0.1)
            self._clients.add(conn)
            self._spawn(handler, conn)

    # ---- fault injection and inspection ----------------------------------------------------------------
    def stall(self, seconds: float, register: int | None = None) -> None:
        """Hold the next reply (to ``register``, or any) ``seconds`` after the command has acted."""
        self._stalls[register] = float(seconds)

    def raise_error(self, code: int, *, latched: bool = False) -> None:
        """Controller error ``code``: the arm stops (state 4), every reply carries the error bit, the report the code;
        ``latched``: ``clean_error`` cannot clear it (an E-stop button still pressed)."""
        with self._lock:
            self._advance()
            self._fault(int(code))
            self._latched = latched

    def raise_warning(self, code: int) -> None:
        """Controller warning ``code`` (the warning bit and the report's code; the arm keeps going)."""
        with self._lock:
            self.warn_code = int(code)

    def drop(self) -> None:
        """The network is gone: every client socket is closed (the listening ports stay: a reconnect works)."""
        for conn in list(self._clients):
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            conn.close()
        self._clients.clear()

    def at_servo_command(self, n: int, action: str, value: float = 0.0) -> None:
        """On the ``n``-th servo command: ``"stall"`` its reply ``value`` s, ``"error"`` / ``"warn"`` code ``value``,
        or ``"drop"`` the connection."""
        if action not in ("stall", "error", "warn", "drop"):
            raise ValueError(f"action={action!r}: use 'stall', 'error', 'warn' or 'drop'")
        self._at.append((int(n), action, float(value)))

    def move_by_hand(self, q7) -> None:
        """Kinesthetic teaching: the joints are put at ``q7`` (only in manual mode 2, as on the real arm)."""
        with self._lock:
            if self.mode != 2:
                raise RuntimeError(f"the arm is in mode {self.mode}, not manual mode 2")
            self._q[:] = self._target[:] = np.asarray(q7, dtype=np.float64)

    @property
    def joints(self) -> np.ndarray:
        """The measured joints [7] (rad)."""
        with self._lock:
            self._advance()
            return self._q.copy()

    @property
    def peak_joint_speed(self) -> float:
        """The fastest joint speed the arm has reached (rad/s)."""
        with self._lock:
            self._advance()
            return self._peak

    @property
    def peak_joint_acc(self) -> float:
        """The largest joint acceleration the arm has had (rad/s^2; mode 1's instant speed change: speed / period)."""
        with self._lock:
            self._advance()
            return self._peak_acc

    def reset_peaks(self) -> None:
        """Start :attr:`peak_joint_speed` and :attr:`peak_joint_acc` again from now."""
        with self._lock:
            self._advance()
            self._peak = self._peak_acc = 0.0

    def servo_targets(self) -> np.ndarray:
        """Every servo target received, float64 ``[n, 7]`` (rad)."""
        return np.array([c.target for c in self.servo_log], dtype=np.float64).reshape(-1, 7)

    def register_names(self, since: float = -math.inf) -> list[str]:
        """The names of the registers requested after ``since`` (``time.monotonic()``), in order."""
        return [REGISTERS.get(reg, str(reg)) for t, reg, _ in self.requests if t >= since]

    # ---- the arm ---------------------------------------------------------------------------------------
    def _ready(self) -> bool:
        return self.enabled and self.state not in (4, 5) and not self.error_code

    def _speed(self) -> float:
        return min(self.max_speed, self.reduced_joint_speed) if self.reduced_mode else self.max_speed

    def _advance(self) -> None:
        now = time.monotonic()
        dt, self._t = now - self._t, now
        if dt <= 0:
            return
        moving = self.mode in (1, 6) and self.state in (0, 1, 2) and self._ready()
        if moving:
            before, v0 = self._q.copy(), self._velocity.copy()
            if self.mode == 1:  # each target at the full speed at once (1 ms steps: the speed and its jump are seen)
                self._q, self._velocity, acc, fastest = servo_j(self._q, v0, self._target, self._speed(), dt)
            else:
                speed, acc_limit = self._plan
                self._q, self._velocity, acc, fastest = online_plan(self._q, self._velocity, self._target,
                                                                    min(speed, self._speed()), acc_limit, dt)
            self._peak = max(self._peak, fastest)
            self._peak_acc = max(self._peak_acc, acc)
            if self.state != 0 or np.abs(self._q - before).max() > 0:
                self.state = 1 if np.abs(self._target - self._q).max() > 1e-6 else 2
        else:
            self._velocity = np.zeros(7)
        self.gripper.advance(dt)

    def _fault(self, code: int) -> None:
        self.error_code, self.state = code, 4
        self._target = self._q.copy()
        self._velocity = np.zeros(7)

    def _tcp_mm(self, q7) -> np.ndarray:
        if self._kin is None:
            from tasks.real.kinematics import ArmKinematics

            self._kin = ArmKinematics(table=table_name(self.serial))
        return self._kin.tcp_mm(q7)

    def _pose(self) -> list[float]:
        """The TCP pose [x, y, z mm, roll, pitch, yaw rad] of the measured joints."""
        if self._kin is None:
            self._tcp_mm(self._q)
        pos, (w, x, y, z) = self._kin.fk(self._q)
        rpy = [math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)), math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
               math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))]
        return [*(np.asarray(pos) * 1000.0).tolist(), *rpy]

    def _servo(self, payload: bytes, register: int = 29) -> None:
        """MOVE_SERVOJ (29, acted on in mode 1) or MOVE_JOINT (23, in mode 6: 7 joints, speed, acceleration, time)."""
        values = get_f32(payload, 10)
        target = np.array(values[:7], dtype=np.float64)
        q = self._q.copy()
        speed, acc = 0.0, math.inf
        mode = 1 if register == 29 else 6
        if register == 23:
            self._plan = (max(float(values[7]), 0.0), max(float(values[8]), 1e-6))
            acc = self._plan[1]
        if self.mode == mode and self.state in (0, 1, 2) and self._ready():
            if ((target < self.table[:, 0]) | (target > self.table[:, 1])).any():
                self._fault(23)  # joint angle exceeds limit
            elif (self.reduced_mode or self.fence_mode) and any(self.boundary):
                x_max, x_min, y_max, y_min, z_max, z_min = self.boundary
                x, y, z = self._tcp_mm(target)
                if not (x_min <= x <= x_max and y_min <= y <= y_max and z_min <= z <= z_max):
                    self._fault(35)  # safety boundary limit
                else:
                    self._target, speed = target, self._command_speed(register)
            else:
                self._target, speed = target, self._command_speed(register)
        self.servo_log.append(ServoCommand(time.monotonic(), target, q, speed if np.abs(target - q).max() > 0 else 0.0,
                                           acc, register))

    def _command_speed(self, register: int) -> float:
        return self._speed() if register == 29 else min(self._plan[0], self._speed())

    def _on_servo_number(self, n: int) -> float:
        """The actions scheduled at servo command ``n``; returns the seconds its reply is held."""
        held = 0.0
        for at, action, value in self._at:
            if at != n:
                continue
            if action == "stall":
                held = value
            elif action == "error":
                self._fault(int(value))
            elif action == "warn":
                self.warn_code = int(value)
            elif action == "drop":
                threading.Timer(0.0, self.drop).start()
        return held

    # ---- the command port ------------------------------------------------------------------------------
    def _serve_commands(self, conn: socket.socket) -> None:
        buffer = b""
        try:
            while conn in self._clients:
                try:
                    data = conn.recv(4096)
                except (TimeoutError, socket.timeout):
                    continue
                if not data:
                    return
                buffer += data
                while len(buffer) >= 6:
                    total = 6 + struct.unpack(">H", buffer[4:6])[0]
                    if len(buffer) < total:
                        break
                    frame, buffer = buffer[:total], buffer[total:]
                    replies, held = self._request(frame)
                    if held > 0:
                        time.sleep(held)
                    if conn not in self._clients:
                        return
                    for reply in replies:
                        conn.sendall(reply)
        except OSError:
            return
        finally:
            self._clients.discard(conn)
            conn.close()

    def _request(self, frame: bytes) -> tuple[list[bytes], float]:
        trans_id, prot_id = struct.unpack(">HH", frame[:4])
        if prot_id not in (2, 3) or len(frame) < 7:
            return [], 0.0  # the SDK's heartbeat (protocol 1) and standard Modbus-TCP: not answered here
        register, payload = frame[6], frame[7:]
        with self._lock:
            self._advance()
            self.requests.append((time.monotonic(), register, bytes(payload)))
            held = self._take_stall(register)
            data, invalid = self._handle(register, payload)
            if register in (23, 29):
                held = max(held, self._on_servo_number(len(self.servo_log)))
            status = (ERR if self.error_code else 0) | (WARN if self.warn_code else 0) | (0 if self._ready() else NOT_READY)
            status |= INVALID if invalid else 0
        head = struct.pack(">HHH", trans_id, prot_id, len(data) + 2)
        replies = [head + bytes([register, status]) + data]
        if register == 253:  # the motion-finished feedback the SDK's wait_all_task_finish waits for
            replies.append(struct.pack(">HHH", trans_id, prot_id, 7) + bytes([0xFF, register, 2, 0, 0, 0, 0]))
        return replies, held

    def _take_stall(self, register: int) -> float:
        for key in (register, None):
            if key in self._stalls:
                return self._stalls.pop(key)
        return 0.0

    def _handle(self, reg: int, p: bytes) -> tuple[bytes, bool]:
        """The reply data of register ``reg`` with payload ``p`` and whether the request was invalid."""
        if reg == 1:
            text = f"7,7,{self.serial},{self.control_box_sn},v{self.firmware}"
            return text.encode().ljust(40, b"\0")[:40], False
        if reg == 2:
            return f"{self.serial}\0{self.control_box_sn}\0".encode().ljust(40, b"\0")[:40], False
        if reg == 11:
            self.enabled = bool(p[1]) if len(p) >= 2 else self.enabled
            if not self.enabled:
                self.state, self._target = 4, self._q.copy()
            return b"", False
        if reg == 12:
            value = p[0]
            if value == 0 and self.enabled and not self.error_code:
                self.state, self.mode, self._target = 0, self._pending_mode, self._q.copy()
            elif value in (3, 4):
                self.state, self._target = value, self._q.copy()
            self._velocity = np.zeros(7)
            return b"", False
        if reg == 13:
            return bytes([self.state]), False
        if reg == 14:
            return struct.pack(">H", self.cmdnum), False
        if reg == 15:
            return bytes([self.error_code, self.warn_code]), False
        if reg == 16:
            if not self._latched:
                self.error_code = 0
            return b"", False
        if reg == 17:
            self.warn_code = 0
            return b"", False
        if reg == 19:
            self._pending_mode = p[0]
            return b"", False
        if reg in (23, 29):
            self._servo(p, reg)
            return b"", False
        if reg == 35:
            self.tcp_offset = get_f32(p, 6)
            return b"", False
        if reg == 36:
            if self._ready():  # a queued command: executed only when the arm is ready to move
                self.tcp_load = get_f32(p, 4)
            return b"", False
        if reg in (37, 38):
            if p[0] > 5:
                return b"", True
            setattr(self, "collision_sensitivity" if reg == 37 else "teach_sensitivity", p[0])
            return b"", False
        if reg == 41:
            return f32(self._pose()), False
        if reg == 42:
            if not p:
                return f32(self._target), False
            blocks = [self._q, self._velocity, np.zeros(7)][: max(1, min(3, p[0] & 0x0F))]
            return b"".join(f32(b) for b in blocks), False
        if reg == 47:
            self.reduced_tcp_speed = get_f32(p, 1)[0]
            return b"", False
        if reg == 48:
            self.reduced_joint_speed = get_f32(p, 1)[0]
            return b"", False
        if reg == 49:
            return bytes([self.reduced_mode]), False
        if reg == 50:
            self.reduced_mode = int(bool(p[0]))
            return b"", False
        if reg == 52:
            self.boundary = list(struct.unpack("<6i", p[:24]))
            return b"", False
        if reg == 53:
            return self._reduced_states(), False
        if reg == 58:
            self.reduced_joint_range = get_f32(p, 14)
            return b"", False
        if reg == 59:
            self.fence_mode = int(bool(p[0]))
            return b"", False
        if reg == 60:
            self.collision_rebound = int(bool(p[0]))
            return b"", False
        if reg == 124:
            baud = BAUDRATES[self.tgpio_baud_index] if 0 <= self.tgpio_baud_index < len(BAUDRATES) else 0
            return self.gripper.rtu(p, baud)
        if reg == 127:
            addr = struct.unpack(">H", p[1:3])[0]
            if addr == 0x1A0B:  # the tool RS-485 baud rate (the SDK's checkset_modbus_baud)
                self.tgpio_baud_index = int(round(get_f32(p, 1, 3)[0]))
            return b"", False
        if reg == 128:
            addr = struct.unpack(">H", p[1:3])[0]
            return struct.pack(">i", self.tgpio_baud_index if addr == 0x0A0B else 0), False
        if reg == 253:
            return b"", False
        if reg == 254:
            self.feedback_type = p[0] if p else 0
            return b"", False
        self.unknown.add(reg)
        return b"", True

    def _reduced_states(self) -> bytes:
        return (bytes([self.reduced_mode]) + struct.pack(">6h", *self.boundary)
                + f32([self.reduced_tcp_speed, self.reduced_joint_speed]) + f32(self.reduced_joint_range)
                + bytes([self.fence_mode, self.collision_rebound]))

    # ---- the report port -------------------------------------------------------------------------------
    def report(self) -> bytes:
        """One rich report packet (587 bytes) of the arm now."""
        with self._lock:
            self._advance()
            return rich_report(self, pose=self._pose(), q=self._q, velocity=self._velocity)

    def _serve_report(self, conn: socket.socket) -> None:
        try:
            while conn in self._clients:
                conn.sendall(self.report())
                time.sleep(self.report_interval_s)
        except OSError:
            return
        finally:
            self._clients.discard(conn)
            conn.close()


def main(argv=None) -> int:
    """The command line (module docstring); serves until Ctrl-C."""
    parser = argparse.ArgumentParser(prog="python -m tasks.real.fakes.xarm_controller", description=__doc__.split("\n\n")[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=502, help="command port (the SDK dials 502)")
    parser.add_argument("--report-port", type=int, default=30002, help="rich report port (the SDK dials 30002)")
    parser.add_argument("--serial", default="XS120300000000")
    parser.add_argument("--firmware", default="2.5.0", help="the version get_version reports (is_real needs >= 1.9.110)")
    parser.add_argument("--stall", type=float, default=0.0, metavar="SECONDS", help="hold the reply to servo command --at")
    parser.add_argument("--error", type=int, default=0, metavar="CODE", help="raise controller error CODE at servo command --at")
    parser.add_argument("--warn", type=int, default=0, metavar="CODE", help="raise controller warning CODE at servo command --at")
    parser.add_argument("--drop", action="store_true", help="drop the connection at servo command --at")
    parser.add_argument("--at", type=int, default=1, metavar="N", help="the servo command the faults fire at (default 1)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    ctl = FakeController(args.host, args.port, args.report_port, serial=args.serial, firmware=args.firmware)
    for action, value in (("stall", args.stall), ("error", args.error), ("warn", args.warn), ("drop", float(args.drop))):
        if value:
            ctl.at_servo_command(args.at, action, value)
    try:
        ctl.start()
    except OSError as err:
        parser.exit(2, f"cannot bind {args.host}:{args.port} / {args.report_port} ({err}); port 502 needs root or "
                       "CAP_NET_BIND_SERVICE\n")
    log.info("fake xArm7 controller on %s:%d (report %d), serial %s, firmware v%s", args.host, args.port, args.report_port,
             args.serial, args.firmware)
    seen = 0

    def log_requests() -> int:
        names = ctl.register_names()
        for name in names[seen:]:
            log.info("request %s", name)
        return len(names)

    # Ctrl-C / SIGTERM set an event rather than raise KeyboardInterrupt wherever the main thread happens to be (inside
    # a lock of the controller, say, which the shutdown below then needs)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        while not stop.wait(0.5):
            seen = log_requests()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        seen = log_requests()   # the requests since the last look too: a Ctrl-C right after them logs them
        ctl.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
