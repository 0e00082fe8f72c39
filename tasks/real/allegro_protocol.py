"""The Allegro hand v4 (Wonik / SimLab) CAN protocol: message ids, frame encoding, torque -> PWM
clamps, the hand-info status bits, and the Allegro joint bounds. The driver is
:class:`tasks.real.allegro_can.AllegroCAN`; the fake hand :class:`tasks.real.fakes.allegro.FakeAllegroHand`.

The protocol was learned from SimLab's public ROS driver (simlabrobotics/allegro_hand_ros_v4 @b19b18ea)
and written anew here:

- ``src/allegro_hand_driver/src/candrv/candef.h``: the message ids below;
- ``src/allegro_hand_driver/src/candrv/pcan.cpp``: a frame's 11-bit arbitration id is the message id
  shifted left by 2 (the low 2 bits are a device id, 0; masked off on receive); joint values and PWM
  commands are 4 little-endian int16 per finger (8 bytes); requests are remote (RTR) frames;
  ``SET_PERIOD`` carries 3 int16 periods in ms (positions, IMU, temperature), 0 stops the stream;
- ``src/allegro_hand_driver/src/AllegroHandDrv.cpp``: encoder value x 333.3 / 65536 deg = the angle;
  torque x ``_tau_cov_const`` (1200 for the v4 hand, 800 before) = PWM, clamped per joint to
  ``PWM_LIMIT_*`` (roll / near / middle / far, x 1.5) and to the global limit of the supply (1200 at
  12 V for v4, 800 at 8 V), then truncated to int16; ``_writeDevices`` sends nothing until all four
  fingers' positions arrived since the last write; the hand-info answer carries hardware / firmware
  version, right/left, the temperature (deg C) and a status byte (0x01 servo on, 0x02 high-temperature
  fault, 0x04 internal communication fault); ``init`` sets the position period to 3 ms;
- ``src/allegro_hand_controllers/src/allegro_node.cpp`` and ``allegro_node_pd.cpp``: the control cycle
  (read, all four fingers in, compute, write) and the PD law ``torque = (kp * error - kd * velocity) /
  _tau_cov_const`` with gains in PWM units (defaults :data:`KP_DEFAULT`, :data:`KD_DEFAULT`).

Joint order is the vendor's and :data:`tasks.sim.hand.HAND_JOINTS`': index, middle, ring ("pinky"
in the vendor's names), thumb, joints 0..3 of each.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from tasks.safety import JointSafetyLayer

__all__ = ["HandFault", "HandInfo", "allegro_limits", "pwm_limits", "supply", "torque_to_pwm", "frame_id",
           "command_of", "pack4", "unpack4", "KP_DEFAULT", "KD_DEFAULT", "COUNT_TO_RAD", "FAULTS", "SYSTEM_ON",
           "SYSTEM_OFF", "SET_TORQUE", "SET_PERIOD", "FINGER_POSE", "HAND_INFO", "SERIAL", "STATUS_SERVO_ON",
           "STATUS_OVER_TEMPERATURE", "STATUS_COMM_FAULT"]

SYSTEM_ON, SYSTEM_OFF = 0x40, 0x41
SET_TORQUE = 0x60    # + finger 0..3: int16 PWM x 4
SET_PERIOD = 0x81    # int16 x 3: position / IMU / temperature period in ms
FINGER_POSE = 0x20   # + finger: RTR; answer int16 encoder x 4
HAND_INFO = 0x80     # RTR; answer: hw version u16, fw version u16, type (0 right), temperature, status
SERIAL = 0x88        # RTR; answer: 8 ASCII characters
STATUS_SERVO_ON, STATUS_OVER_TEMPERATURE, STATUS_COMM_FAULT = 0x01, 0x02, 0x04
COUNT_TO_RAD = 333.3 / 65536.0 * math.pi / 180.0
_FINGER_PWM, _THUMB_PWM = (375.0, 675.0, 450.0, 285.0), (525.0, 405.0, 270.0, 270.0)
_SUPPLY = {4: (1200.0, 1200.0)}   # hardware major -> (torque-to-PWM constant, global PWM limit)
_OLDER_SUPPLY = (800.0, 800.0)
#: the vendor PD node's default gains (PWM per rad, PWM per rad/s), HAND_JOINTS order
KP_DEFAULT = np.array([600.0, 600, 600, 1000] * 3 + [1000.0, 1000, 1000, 600])
KD_DEFAULT = np.array([15.0, 20, 15, 15] * 3 + [30.0, 20, 20, 15])
#: what trips the driver: guard names as the env reports them
FAULTS = ("over_temperature", "comm_fault", "comm_timeout", "can_error", "estop")


def frame_id(command: int) -> int:
    """The 11-bit arbitration id of a message id (``command << 2``)."""
    return command << 2


def command_of(arbitration_id: int) -> int:
    """The message id of a received frame (the device bits masked off)."""
    return (arbitration_id & 0x7FC) >> 2


def pack4(values) -> bytes:
    """4 int16 little-endian (one finger's encoder values or PWM)."""
    return struct.pack("<4h", *(int(v) for v in values))


def unpack4(data) -> tuple[int, int, int, int]:
    return struct.unpack("<4h", bytes(data))


def supply(hardware_major: int = 4) -> tuple[float, float]:
    """``(torque-to-PWM constant, global PWM limit)`` of a hand version: (1200, 1200) for v4 at 12 V,
    (800, 800) for the older 8 V hands."""
    return _SUPPLY.get(hardware_major, _OLDER_SUPPLY)


def pwm_limits(hardware_major: int = 4) -> np.ndarray:
    """Per-joint PWM limits ``[16]`` of a hand version (v4: 375/675/450/285 per finger, thumb 525/405/270/270)."""
    return np.minimum(np.array(_FINGER_PWM * 3 + _THUMB_PWM), supply(hardware_major)[1])


def torque_to_pwm(torque, limits: np.ndarray, tau_to_pwm: float = 1200.0) -> np.ndarray:
    """Torques ``[16]`` -> the int16 PWM commands ``[16]``, each clamped to ``±limits``.

    Raises:
        ValueError: not 16 finite numbers (nothing is sent then).

    Example:
        >>> torque_to_pwm(np.full(16, 10.0), pwm_limits())[:4].tolist()
        [375, 675, 450, 285]
    """
    tau = np.asarray(torque, dtype=np.float64)
    if tau.shape != (16,) or not np.isfinite(tau).all():
        raise ValueError(f"a torque command is 16 finite numbers (N m), got {tau.shape} {tau.tolist()}")
    return np.trunc(np.clip(tau * tau_to_pwm, -limits, limits)).astype(np.int16)


def allegro_limits(margin: float = 0.02, max_delta: float = 0.1) -> JointSafetyLayer:
    """The shared safety layer on the Allegro joint limits minus ``margin``: the simulated hand's bounds
    (:func:`tasks.sim.hand.hand_safety`)."""
    from tasks.sim.hand import hand_safety

    return hand_safety(margin, max_delta)


class HandFault(RuntimeError):
    """The hand tripped (``kind`` in :data:`FAULTS`): zero torque is sent, commands are refused."""

    def __init__(self, kind: str, message: str):
        super().__init__(f"{kind}: {message}")
        self.kind = kind


@dataclass(frozen=True)
class HandInfo:
    """The hand-info answer: versions, side, temperature (deg C) and the status byte."""

    hardware_version: int
    firmware_version: int
    right: bool
    temperature_c: int
    status: int

    @property
    def major(self) -> int:
        return self.hardware_version >> 8

    @property
    def servo_on(self) -> bool:
        return bool(self.status & STATUS_SERVO_ON)

    @property
    def over_temperature(self) -> bool:
        return bool(self.status & STATUS_OVER_TEMPERATURE)

    @property
    def comm_fault(self) -> bool:
        return bool(self.status & STATUS_COMM_FAULT)

    @classmethod
    def from_bytes(cls, data) -> "HandInfo":
        d = bytes(data)
        return cls(d[0] | d[1] << 8, d[2] | d[3] << 8, d[4] == 0, d[5], d[6])

    def to_bytes(self) -> bytes:
        return struct.pack("<HHBBBx", self.hardware_version, self.firmware_version, 0 if self.right else 1,
                           self.temperature_c, self.status)


