"""A fake Allegro hand v4 on a python-can bus (the virtual interface), for tests and dry runs.

:class:`FakeAllegroHand` answers as the hand does (:mod:`tasks.real.allegro_protocol` has the protocol):
finger positions streamed at the ``SET_PERIOD`` period and on RTR requests, the hand info and the
serial on request, servo on/off; it applies each received PWM command through the vendor's torque
constant to simple per-joint dynamics (inertia and viscous damping, no gravity), so a PD loop moves
its joints toward the target. It can inject the faults the driver must catch: the over-temperature
bit, the internal-communication-fault bit, silence (it stops answering but keeps listening), no
hand info (positions still stream), lost fingers (``lost_fingers``: those stop reporting), and
garbage frames (an unknown id, a short and an extended pose frame, an error frame) amid each
report. Every frame it received is recorded.
"""

from __future__ import annotations

import threading
import time
from collections import Counter

import numpy as np

from tasks.real.allegro_protocol import (COUNT_TO_RAD, FINGER_POSE, HAND_INFO, SERIAL, SET_PERIOD, SET_TORQUE,
                                         STATUS_COMM_FAULT, STATUS_OVER_TEMPERATURE, STATUS_SERVO_ON, SYSTEM_OFF,
                                         SYSTEM_ON, HandInfo, command_of, frame_id, pack4, unpack4)
from tasks.sim.hand import HAND_HOME

__all__ = ["FakeAllegroHand", "INJECTIONS"]

INJECTIONS = ("over_temperature", "comm_fault", "silence", "no_info", "garbage")
_Q_MAX = 32767 * COUNT_TO_RAD  # the encoder's range (about 2.9 rad)


class FakeAllegroHand:
    """A simulated Allegro hand answering on ``bus_channel`` of python-can's virtual interface.

    Args:
        bus_channel: the virtual channel the driver opens (any hashable name).
        q0: initial joint angles ``[16]`` (default :data:`tasks.sim.hand.HAND_HOME`).
        hardware_major: hand version in the hand info (4; 3 selects the 8 V constants).
        temperature_c: the temperature it reports.
        inertia, damping: per-joint dynamics ``tau = I qdd + b qd`` (kg m^2, N m s/rad).
        bus: an open ``can.BusABC`` to answer on instead.

    Attributes:
        q, qd: float64 ``[16]`` the true joint angles and velocities.
        pwm: int ``[16]`` the last PWM command per joint; ``torque_frames``: every torque frame
            received, ``(time.monotonic(), finger, (pwm x 4))``; ``received``: a count per message id.

    Example:
        >>> hand = FakeAllegroHand("doc-fake")
        >>> hand.inject("over_temperature")
        >>> hand.info().over_temperature
        True
        >>> hand.close()
    """

    def __init__(self, bus_channel="allegro-fake", *, q0=None, hardware_major: int = 4, temperature_c: int = 35,
                 inertia: float = 0.002, damping: float = 0.02, serial: str = "A080R", bus=None):
        import can

        self._can = can
        self.bus = bus or can.Bus(interface="virtual", channel=bus_channel)
        self._own_bus = bus is None
        self.q = np.array(HAND_HOME if q0 is None else q0, dtype=np.float64).copy()
        self.qd = np.zeros(16)
        self.pwm = np.zeros(16, dtype=np.int64)
        self.hardware_major, self.temperature_c = int(hardware_major), int(temperature_c)
        self.tau_to_pwm = 1200.0 if hardware_major == 4 else 800.0
        self.inertia, self.damping, self.serial = float(inertia), float(damping), serial
        self.servo_on = False
        self.period_s = 0.0
        self.torque_frames: list[tuple[float, int, tuple[int, ...]]] = []
        self.received: Counter = Counter()
        self.lost_fingers: set[int] = set()
        self._injected: set[str] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"fake-allegro-{bus_channel}", daemon=True)
        self._thread.start()

    # ---- fault injection -------------------------------------------------------------------------
    def inject(self, what: str, on: bool = True) -> None:
        """Switch an injected fault on or off: one of :data:`INJECTIONS`."""
        if what not in INJECTIONS:
            raise ValueError(f"unknown injection {what!r}; choose one of {INJECTIONS}")
        (self._injected.add if on else self._injected.discard)(what)
        if what == "over_temperature":
            self.temperature_c = 80 if on else 35

    def info(self) -> HandInfo:
        """The hand info it answers with now."""
        status = (STATUS_SERVO_ON if self.servo_on else 0) | (
            STATUS_OVER_TEMPERATURE if "over_temperature" in self._injected else 0) | (
            STATUS_COMM_FAULT if "comm_fault" in self._injected else 0)
        return HandInfo(self.hardware_major << 8, 0x0101, True, self.temperature_c, status)

    @property
    def last_pwm(self) -> np.ndarray:
        return self.pwm.copy()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        if self._own_bus:
            self.bus.shutdown()

    # ---- the hand --------------------------------------------------------------------------------
    def _run(self) -> None:
        last = next_tick = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            self._integrate(now - last)
            last = now
            if self.period_s and now >= next_tick:
                for f in range(4):
                    self._send_pose(f)
                    if f == 1:  # mid-report, so a misparsed frame would land in the next complete set
                        self._send_garbage()
                next_tick = max(next_tick + self.period_s, now)
            wait = next_tick - now if self.period_s else 0.002
            msg = self.bus.recv(timeout=min(max(wait, 0.0), 0.002))
            if msg is not None:
                self._handle(msg)

    def _integrate(self, dt: float) -> None:
        n = max(1, int(np.ceil(dt / 5e-4)))
        tau = (self.pwm / self.tau_to_pwm) if self.servo_on else np.zeros(16)
        h = dt / n
        for _ in range(n):  # semi-implicit Euler
            self.qd += h * (tau - self.damping * self.qd) / self.inertia
            self.q += h * self.qd
        hit = np.abs(self.q) > _Q_MAX
        self.q[hit], self.qd[hit] = np.sign(self.q[hit]) * _Q_MAX, 0.0

    def _handle(self, msg) -> None:
        cmd = command_of(msg.arbitration_id)
        self.received[cmd] += 1
        if msg.is_remote_frame:
            if FINGER_POSE <= cmd < FINGER_POSE + 4:
                self._send_pose(cmd - FINGER_POSE)
            elif cmd == HAND_INFO and "no_info" not in self._injected:
                self._send(HAND_INFO, self.info().to_bytes())
            elif cmd == SERIAL:
                self._send(SERIAL, self.serial.encode("ascii")[:8].ljust(8, b"\0"))
        elif cmd == SYSTEM_ON:
            self.servo_on = True
        elif cmd == SYSTEM_OFF:
            self.servo_on = False
            self.pwm[:] = 0
        elif cmd == SET_PERIOD and msg.dlc >= 2:
            self.period_s = int.from_bytes(bytes(msg.data[:2]), "little", signed=True) / 1000.0
        elif SET_TORQUE <= cmd < SET_TORQUE + 4 and msg.dlc == 8:
            f = cmd - SET_TORQUE
            values = unpack4(msg.data)
            self.pwm[4 * f:4 * f + 4] = values
            self.torque_frames.append((time.monotonic(), f, values))

    def _send_pose(self, finger: int) -> None:
        if finger in self.lost_fingers:
            return
        counts = np.clip(np.round(self.q[4 * finger:4 * finger + 4] / COUNT_TO_RAD), -32768, 32767)
        self._send(FINGER_POSE + finger, pack4(counts))

    def _send_garbage(self) -> None:
        if "garbage" not in self._injected:
            return
        msg = self._can.Message
        for frame in (msg(arbitration_id=0x7F0, is_extended_id=False, data=b"\xff" * 8),            # unknown id
                      msg(arbitration_id=frame_id(FINGER_POSE), is_extended_id=False, data=b"\x7f\x7f\x7f"),  # short
                      msg(arbitration_id=frame_id(FINGER_POSE + 1), is_extended_id=True, data=b"\x7f" * 8),
                      msg(is_error_frame=True, is_extended_id=False)):
            if "silence" not in self._injected:
                self.bus.send(frame)

    def _send(self, command: int, data: bytes) -> None:
        if "silence" not in self._injected:
            self.bus.send(self._can.Message(arbitration_id=frame_id(command), is_extended_id=False, data=data))
