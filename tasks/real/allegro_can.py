"""The Allegro hand v4 driver over ``python-can``: :class:`AllegroCAN`, joint angles, clamped torque
commands and a joint-space PD position loop at the CAN rate.

The protocol (message ids, encoding, PWM clamps, status bits, with the vendor files it was learned
from) is in :mod:`tasks.real.allegro_protocol`. The driver follows the vendor's cycle (SimLab's
``src/allegro_hand_driver/src/AllegroHandDrv.cpp`` and ``src/allegro_hand_controllers/src/allegro_node.cpp``
in simlabrobotics/allegro_hand_ros_v4): read the four fingers' positions, and only once all four
arrived compute the torques and write them, one frame per finger.

What it adds (the vendor driver only prints the status byte at start-up and clamps no joint angle):
it polls the hand info every ``info_period_s`` and **trips** on the over-temperature or
communication-fault bit, on a communication timeout (no complete joint report within
``timeout_ms``, no hand info within ``info_timeout_s``) and on a CAN error; a trip sends zero torque
at once and every cycle after, and every command raises :class:`HandFault` until
:meth:`AllegroCAN.reset` finds the hand healthy again. Position targets are clipped into the
Allegro joint limits (:func:`tasks.real.allegro_protocol.allegro_limits`, the simulated hand's
bounds) and approached at ``max_speed`` rad/s.
"""

from __future__ import annotations

import logging
import struct
import threading
import time

import numpy as np

from mvp_tr.core.errors import UserError
from tasks.real.allegro_protocol import (COUNT_TO_RAD, FINGER_POSE, HAND_INFO, KD_DEFAULT, KP_DEFAULT, SERIAL,
                                         SET_PERIOD, SET_TORQUE, SYSTEM_OFF, SYSTEM_ON, HandFault, HandInfo,
                                         allegro_limits, command_of, frame_id, pack4, pwm_limits, supply,
                                         torque_to_pwm, unpack4)
from tasks.safety import JointSafetyLayer

__all__ = ["AllegroCAN", "INSTALL"]

log = logging.getLogger(__name__)
INSTALL = "pip install -e '.[real]' -c constraints.txt"
_STOP_ATTEMPTS = 3   # zero-torque sends on a trip before the servo-off


class AllegroCAN:
    """Allegro hand v4 driver: joint angles, clamped torque commands and a PD position loop over CAN.

    A background thread runs the vendor's cycle at the hand's rate (``period_ms``, 3 ms): read the
    four fingers' positions, and once all four arrived compute the torques (PD toward the target,
    or the raw torque command) and send them as clamped PWM, one frame per finger.

    Args:
        channel: the CAN channel (``"can0"``; any hashable name for ``interface="virtual"``).
        interface: python-can interface (``"socketcan"``, ``"pcan"``, ``"virtual"`` for tests).
        bus: an open ``can.BusABC`` to use instead (not shut down by :meth:`close`).
        kp, kd: PD gains ``[16]`` in PWM per rad and PWM per rad/s (default the vendor's).
        period_ms: the hand's position period (streamed: ``SET_PERIOD``), or the polling period.
        poll: request the four positions with RTR frames each period instead of streaming them.
        timeout_ms: trip ``comm_timeout`` when no complete joint report came for this long.
        info_period_s, info_timeout_s: hand-info polling period; trip when none answered that long.
        max_speed: rad/s at which the PD setpoint moves toward a new target.
        limits: the :class:`tasks.safety.JointSafetyLayer` whose bounds clip every target
            (default :func:`allegro_limits`).
        open_timeout_s: how long :meth:`open` waits for the hand's first answers.
        send_timeout_ms: how long one frame may wait for room in the transmit queue; past it the send
            fails and the hand trips ``can_error`` (a full queue never blocks the loop; raise the
            interface's queue with ``ip link set can0 txqueuelen 1000``).

    Attributes:
        fault: ``None`` or the kind of the trip (:data:`FAULTS`); ``fault_message`` says why.
        estopped: the e-stop latch, apart from the other faults: set by :meth:`stop` with ``"estop"``
            whatever else tripped before, cleared only by :meth:`enable`.
        info: the latest :class:`HandInfo`; ``serial`` the hand's serial characters.
        pwm_limit: float ``[16]``; ``last_pwm`` int16 ``[16]`` last sent; ``cycles``, ``bad_frames`` counts.

    Example:
        >>> from tasks.real.fakes import FakeAllegroHand
        >>> hand = FakeAllegroHand("doc-bus")
        >>> with AllegroCAN("doc-bus", "virtual") as drv:
        ...     drv.read_joints().shape, drv.hand_info().major
        ((16,), 4)
        >>> hand.close()
    """

    def __init__(self, channel="can0", interface: str = "socketcan", *, bus=None, kp=None, kd=None,
                 period_ms: float = 3.0, poll: bool = False, timeout_ms: float = 50.0, info_period_s: float = 0.1,
                 info_timeout_s: float = 0.5, max_speed: float = 0.5, limits: JointSafetyLayer | None = None,
                 open_timeout_s: float = 1.0, send_timeout_ms: float = 10.0):
        if not 1.0 <= period_ms <= 100.0:
            raise UserError(f"period_ms={period_ms} must be in [1, 100]; the vendor uses 3")
        if timeout_ms < 3 * period_ms or info_timeout_s < 2 * info_period_s:
            raise UserError(f"timeout_ms={timeout_ms} must be >= 3 periods and info_timeout_s={info_timeout_s} >= "
                            "2 info periods; e.g. timeout_ms=50, info_timeout_s=0.5")
        if not 0.0 < send_timeout_ms <= 1000.0:
            raise UserError(f"send_timeout_ms={send_timeout_ms} must be in (0, 1000]; e.g. 10")
        if not 0.0 < max_speed <= 5.0:
            raise UserError(f"max_speed={max_speed} rad/s must be in (0, 5]; e.g. 0.5")
        self.channel, self.interface, self.poll = channel, interface, bool(poll)
        self.kp, self.kd = _gains(kp, KP_DEFAULT, "kp"), _gains(kd, KD_DEFAULT, "kd")
        self.period_s, self.timeout_s = period_ms / 1000.0, timeout_ms / 1000.0
        self.info_period_s, self.info_timeout_s, self.open_timeout_s = info_period_s, info_timeout_s, open_timeout_s
        self.max_speed = float(max_speed)
        self.limits = limits or allegro_limits()
        self._bus, self._own_bus = bus, bus is None
        self.send_timeout_s = send_timeout_ms / 1000.0
        self.fault: str | None = None
        self.fault_message = ""
        self.estopped = False
        self.info: HandInfo | None = None
        self.serial: str | None = None
        self.pwm_limit, self.tau_to_pwm = pwm_limits(4), supply(4)[0]
        self.last_pwm = np.zeros(16, dtype=np.int16)
        self.cycles = self.bad_frames = self._n_info = 0
        self._lock = threading.Condition()
        self._send_lock = threading.Lock()  # python-can buses are not all safe to send on from two threads
        self._raw, self._q, self._v = np.zeros(16), np.zeros(16), np.zeros(16)
        self._reported = 0           # bit f: finger f reported since the last write
        self._mode, self._tau = "off", np.zeros(16)
        self._goal: np.ndarray | None = None
        self._setpoint: np.ndarray | None = None
        self._t_cycle = self._t_report = self._t_info = 0.0  # last cycle; last report and info as the watch sees them
        self._t_frame = self._t_sample = 0.0  # receive time of the newest position frame; of the last cycle's
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # ---- lifecycle -------------------------------------------------------------------------------
    def open(self) -> HandInfo:
        """Connect: servo off, request info and serial, set the period, servo on, start the loop,
        and wait for the hand info and a first complete joint report.

        Raises:
            HandFault: no answer within ``open_timeout_s`` (``comm_timeout``), or a fault bit set.
        """
        if self._thread is not None:
            return self.hand_info()
        if self._bus is None:
            try:
                import can
            except ImportError as e:
                raise UserError(f"the Allegro hand needs python-can ({e}): {INSTALL}") from None
            try:
                self._bus = can.Bus(interface=self.interface, channel=self.channel, bitrate=1_000_000)
            except (can.CanError, OSError, ValueError) as e:
                raise HandFault("can_error", f"cannot open {self.interface} {self.channel!r} ({e}); bring it up with "
                                "`sudo ip link set can0 up type can bitrate 1000000`") from None
        for _ in range(100):  # drop what queued before us (bounded, as the vendor's flush: a hand may be streaming)
            if self._bus.recv(timeout=0.0) is None:
                break
        self.fault, self.fault_message, self.info, self.cycles, self._reported, self._mode = None, "", None, 0, 0, "off"
        self._send(SYSTEM_OFF)
        self._send(HAND_INFO, rtr=True)
        self._send(SERIAL, rtr=True)
        self._send(SET_PERIOD, struct.pack("<3h", 0 if self.poll else round(self.period_s * 1000), 0, 0))
        self._send(SYSTEM_ON)
        self._t_report = self._t_info = time.monotonic() + self.open_timeout_s  # the first answers' grace
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"allegro-can-{self.channel}", daemon=True)
        self._thread.start()
        with self._lock:
            self._lock.wait_for(lambda: self.fault or (self.info is not None and self.cycles > 0),
                                timeout=self.open_timeout_s + 0.5)
        if self.fault in ("over_temperature", "comm_fault"):
            kind, why = self.fault, self.fault_message
            self.close()
            raise HandFault(kind, f"{why}: the Allegro hand on {self.channel!r} is not started; let it cool / power "
                                  "cycle it, then open again")
        if self.fault or not self.cycles:
            kind, why = self.fault or "comm_timeout", self.fault_message or "no complete answer"
            self.close()
            raise HandFault(kind, f"{why} from the Allegro hand on {self.interface} {self.channel!r}: is it "
                                  "powered, the channel up (ip link set can0 up type can bitrate 1000000)?")
        log.info("Allegro hand %s on %s: hw 0x%04x fw 0x%04x, %.1f C", self.serial, self.channel,
                 self.info.hardware_version, self.info.firmware_version, self.info.temperature_c)
        return self.info

    def close(self) -> None:
        """Stop the loop, send zero torque, stop the stream, servo off (and shut the bus down if ours)."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=1.0)
            self._thread = None
            try:
                self._write(np.zeros(16, dtype=np.int16))
                self._send(SET_PERIOD, bytes(6))
                self._send(SYSTEM_OFF)
            except Exception as e:  # noqa: BLE001 - the bus may be gone; nothing more to do
                log.warning("Allegro hand: closing on %s: %s", self.channel, e)
        if self._own_bus and self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> "AllegroCAN":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- reading ---------------------------------------------------------------------------------
    def joints(self) -> np.ndarray:
        """The latest complete joint report ``[16]`` (rad, HAND_JOINTS order)."""
        with self._lock:
            return self._q.copy()

    def read_joints(self, timeout_s: float | None = None) -> np.ndarray:
        """Wait for the next complete joint report (all four fingers) and return it ``[16]`` (rad).

        Raises:
            HandFault: none arrived within ``timeout_s`` (default ``timeout_ms``).
        """
        with self._lock:
            n = self.cycles
            if not self._lock.wait_for(lambda: self.cycles > n, timeout=timeout_s or self.timeout_s):
                raise HandFault("comm_timeout", f"no joint report within {(timeout_s or self.timeout_s) * 1e3:.0f} ms")
            return self._q.copy()

    def hand_info(self) -> HandInfo:
        """The latest hand info (temperature, status bits); ``HandFault`` if the hand never answered."""
        if self.info is None:
            raise HandFault("comm_timeout", "the hand has not answered the hand-info request")
        return self.info

    @property
    def goal(self) -> np.ndarray | None:
        """The clipped position target ``[16]`` (None before :meth:`set_target`)."""
        with self._lock:
            return None if self._goal is None else self._goal.copy()

    # ---- commands --------------------------------------------------------------------------------
    def set_target(self, q) -> np.ndarray:
        """PD position control toward ``q`` ``[16]`` (rad), clipped into the joint limits; returns the goal.

        Raises:
            HandFault: the driver has tripped; ValueError: ``q`` is not 16 finite numbers (goal kept).
        """
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (16,) or not np.isfinite(q).all():
            raise ValueError(f"a joint target is 16 finite angles (rad), got {q.shape}; the goal is kept")
        with self._lock:
            self._check()
            if self._mode != "position" or self._setpoint is None:
                self._setpoint = self._q.copy()
            self._goal, self._mode = self.limits.clip_target(q), "position"
            return self._goal.copy()

    def command_torque(self, torque) -> np.ndarray:
        """Raw torque mode: ``torque`` ``[16]`` (N m) each cycle; returns the clamped PWM it sends."""
        pwm = torque_to_pwm(torque, self.pwm_limit, self.tau_to_pwm)  # validates before anything changes
        with self._lock:
            self._check()
            self._tau, self._mode = np.asarray(torque, dtype=np.float64).copy(), "torque"
        return pwm

    def hold(self) -> np.ndarray:
        """Hold the measured pose (PD target = the latest joint report)."""
        return self.set_target(self.joints())

    def stop(self, kind: str = "estop", message: str = "stop requested") -> None:
        """Trip now: zero torque, commands refused until :meth:`reset` (``"estop"``: until :meth:`enable`).

        An e-stop is never swallowed by an earlier trip: it latches :attr:`estopped` and sends the zero
        torque and the servo-off again."""
        if kind == "estop":
            with self._lock:
                self.estopped = True
        self._trip(kind, message, again=kind == "estop")

    def enable(self, timeout_s: float = 1.0) -> None:
        """The operator's re-enable: clear the e-stop latch and any trip once the hand answers healthy.

        Raises:
            HandFault: the hand is still silent or still reports a fault (the latch and the trip stay).
        """
        self._clear(timeout_s, enable=True)

    def reset(self, timeout_s: float = 1.0) -> None:
        """Clear a trip once the hand answers again with no fault bit; the target becomes the measured pose.

        Raises:
            HandFault: the e-stop is latched (only :meth:`enable` clears it), or the hand is still silent
                or still reports the fault (the trip stays).
        """
        self._clear(timeout_s, enable=False)

    def _clear(self, timeout_s: float, *, enable: bool) -> None:
        if self.estopped and not enable:
            raise HandFault("estop", "the e-stop is latched: check the hand, then enable() it")
        if self.fault is None and not self.estopped:
            return
        with self._lock:
            n, n_info = self.cycles, self._n_info
        self._send(HAND_INFO, rtr=True)
        with self._lock:
            fresh = self._lock.wait_for(lambda: self.cycles > n and self._n_info > n_info, timeout=timeout_s)
            info = self.info
            if not fresh or info is None or info.over_temperature or info.comm_fault:
                why = "no fresh answer" if not fresh else f"status 0x{info.status:02x}, {info.temperature_c} C"
                raise HandFault(self.fault, f"cannot reset the Allegro hand: {why}")
            log.warning("Allegro hand: clearing the %s trip (%s)%s", self.fault, self.fault_message,
                        " and the e-stop latch" if self.estopped else "")
            self.fault, self.fault_message, self.estopped = None, "", False
            self._goal, self._setpoint, self._mode = self._q.copy(), self._q.copy(), "position"
            self._t_report = time.monotonic()
        self._send(SYSTEM_ON)   # the trip's servo-off undone: the PD loop holds the measured pose

    # ---- the loop --------------------------------------------------------------------------------
    def _run(self) -> None:
        next_info = next_poll = last = time.monotonic()
        while not self._stop.is_set():
            try:
                now = time.monotonic()
                if now - last > self.timeout_s / 2:  # this thread was not scheduled: the hand is not to blame
                    with self._lock:
                        self._t_report, self._t_info = self._t_report + now - last, self._t_info + now - last
                last = now
                if now >= next_info:
                    self._send(HAND_INFO, rtr=True)
                    next_info = now + self.info_period_s
                if self.poll and now >= next_poll:
                    for f in range(4):
                        self._send(FINGER_POSE + f, rtr=True)
                    next_poll = now + self.period_s
                msg = self._bus.recv(timeout=self.period_s)
                with self._lock:
                    if msg is not None:
                        self._parse(msg)
                    if self._reported == 0b1111 and self.info is not None:
                        self._cycle()
                    self._watch()
            except Exception as e:  # noqa: BLE001 - a CAN error (bus off, tx overflow ...) trips the hand
                self._trip("can_error", f"{type(e).__name__}: {e}")
                self._stop.wait(self.period_s)

    def _parse(self, msg) -> None:
        cmd = command_of(msg.arbitration_id)
        ok = not (msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame)
        if ok and FINGER_POSE <= cmd < FINGER_POSE + 4 and msg.dlc == 8:
            f = cmd - FINGER_POSE
            self._raw[4 * f:4 * f + 4] = np.array(unpack4(msg.data)) * COUNT_TO_RAD
            self._t_frame = msg.timestamp or time.time()  # when it was received (the interface's clock)
            self._reported |= 1 << f
        elif ok and cmd == HAND_INFO and msg.dlc >= 7:
            self._on_info(HandInfo.from_bytes(msg.data[:8].ljust(8, b"\0")))
        elif ok and cmd == SERIAL and msg.dlc == 8:
            self.serial = bytes(msg.data).decode("ascii", "replace").strip("\0 ")
        else:
            self.bad_frames += 1
            if self.bad_frames == 1:
                log.warning("Allegro hand: ignoring a malformed or unknown frame %s (further ones are counted)", msg)

    def _on_info(self, info: HandInfo) -> None:
        self.info, self._t_info, self._n_info = info, time.monotonic(), self._n_info + 1
        self.tau_to_pwm = supply(info.major)[0]
        self.pwm_limit = pwm_limits(info.major)
        if info.over_temperature:
            self._trip("over_temperature", f"the hand reports its high-temperature fault ({info.temperature_c} C)")
        elif info.comm_fault:
            self._trip("comm_fault", f"the hand reports an internal communication fault (status 0x{info.status:02x})")

    def _cycle(self) -> None:
        now, q = time.monotonic(), self._raw.copy()
        self._reported = 0
        if self.cycles:
            dt = min(max(now - self._t_cycle, 1e-4), 0.1)
            # velocity over the frames' own receive times: a backlog read in a burst is not a fast joint
            dt_sample = min(max(self._t_frame - self._t_sample, 1e-3), 0.1)
            self._v = 0.6 * self._v + 0.4 * (q - self._q) / dt_sample  # low-passed, as the vendor's node
        else:
            dt = self.period_s
        self._q, self._t_cycle, self._t_report, self._t_sample = q, now, now, self._t_frame
        if self.fault is not None or self._mode == "off":
            tau = np.zeros(16)
        elif self._mode == "torque":
            tau = self._tau
        else:
            step = self.max_speed * dt
            self._setpoint = self._setpoint + np.clip(self._goal - self._setpoint, -step, step)
            tau = (self.kp * (self._setpoint - q) - self.kd * self._v) / self.tau_to_pwm
        self._write(torque_to_pwm(tau, self.pwm_limit, self.tau_to_pwm))
        self.cycles += 1
        self._lock.notify_all()

    def _watch(self) -> None:
        now = time.monotonic()
        if self.fault is None and now - self._t_report > self.timeout_s:
            self._trip("comm_timeout", f"no complete joint report for {(now - self._t_report) * 1e3:.0f} ms")
        elif self.fault is None and now - self._t_info > self.info_timeout_s:
            self._trip("comm_timeout", f"no hand-info answer for {now - self._t_info:.2f} s")

    def _trip(self, kind: str, message: str, *, again: bool = False) -> None:
        """Stop the hand: zero torque (retried), then the vendor's servo-off. A second trip only logs,
        unless ``again`` (an e-stop), which sends the stop once more."""
        with self._lock:
            first = self.fault is None
            if not first and not again:
                return
            if first:
                self.fault, self.fault_message = kind, message
            self._mode = "off"
            self._lock.notify_all()
        log.error("Allegro hand stopped (%s): %s; zero torque until %s", kind, message,
                  "enable()" if self.estopped else "reset()")
        for attempt in range(_STOP_ATTEMPTS):
            try:
                self._write(np.zeros(16, dtype=np.int16))
                break
            except Exception as e:  # noqa: BLE001 - a full queue or a failed bus: try again, then servo off
                log.error("Allegro hand: zero torque not sent (try %d of %d): %s", attempt + 1, _STOP_ATTEMPTS, e)
        try:
            self._send(SYSTEM_OFF)
        except Exception as e:  # noqa: BLE001 - the bus itself failed: nothing more can be sent
            log.error("Allegro hand: could not send the servo-off: %s", e)

    def _check(self) -> None:
        if self.estopped:
            raise HandFault("estop", f"the e-stop is latched ({self.fault_message}); the hand refuses commands "
                                     "until enable()")
        if self.fault is not None:
            raise HandFault(self.fault, f"{self.fault_message}; the hand refuses commands until reset()")

    def _write(self, pwm: np.ndarray) -> None:
        for f in range(4):
            self._send(SET_TORQUE + f, pack4(pwm[4 * f:4 * f + 4]))
        self.last_pwm = pwm

    def _send(self, command: int, data: bytes = b"", *, rtr: bool = False) -> None:
        import can

        msg = can.Message(arbitration_id=frame_id(command), is_extended_id=False, is_remote_frame=rtr,
                          dlc=0 if rtr else len(data), data=None if rtr else data)
        with self._send_lock:
            self._bus.send(msg, timeout=self.send_timeout_s)   # a full transmit queue raises, never blocks


def _gains(value, default: np.ndarray, name: str) -> np.ndarray:
    g = default.copy() if value is None else np.broadcast_to(np.asarray(value, dtype=np.float64), (16,)).copy()
    if not (np.isfinite(g).all() and (g >= 0).all()):
        raise UserError(f"{name}={g.tolist()} must be 16 (or one) non-negative finite gains in PWM units")
    return g
