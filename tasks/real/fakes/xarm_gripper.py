"""The xArm Gripper as the fake controller (:mod:`tasks.real.fakes.xarm_controller`) serves it: a Modbus-RTU slave
(id 8) on the arm's tool RS-485 port, which the SDK reaches through the controller's RS485_RTU register at the
gripper's 2 Mbaud. Its registers: enable (0x0100), mode (0x0101), speed (0x0303), target position (0x0700, pulses
-10..850), position (0x0702), error (0x000F; 0x0109 clears it). The jaws follow the target with a 50 ms lag.
"""

from __future__ import annotations

import math
import struct

__all__ = ["FakeGripper", "BAUDRATES", "GRIPPER_BAUD"]

#: the tool port's baud rates by index (what the controller's TGPIO baud register holds)
BAUDRATES = (4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600, 1000000, 1500000, 2000000, 2500000)
GRIPPER_BAUD = 2000000  # the SDK's default_gripper_baud
SLAVE = 8


class FakeGripper:
    """The gripper's registers and its jaws (positions in pulses, 850 open)."""

    def __init__(self):
        self.enabled, self.mode, self.speed, self.error = 0, 0, 0, 0
        self.target = self.pos = 850.0

    def advance(self, dt: float) -> None:
        """``dt`` s of motion toward the target (only while enabled)."""
        if self.enabled:
            self.pos += (self.target - self.pos) * (1.0 - math.exp(-dt / 0.05))

    def rtu(self, p: bytes, baud: int) -> tuple[bytes, bool]:
        """The reply to one Modbus-RTU request ``p`` (host id, slave, function, address, count, ...) sent at ``baud``;
        ``(b"", True)``: no answer (another slave, the wrong baud rate, a function it does not serve)."""
        if len(p) < 7 or p[1] != SLAVE or baud != GRIPPER_BAUD:
            return b"", True
        host, slave, func = p[0], p[1], p[2]
        addr, count = struct.unpack(">HH", p[3:7])
        if func == 0x10:
            values = p[8:8 + 2 * count]
            if addr == 0x0100:
                self.enabled = struct.unpack(">H", values[:2])[0]
            elif addr == 0x0101:
                self.mode = struct.unpack(">H", values[:2])[0]
            elif addr == 0x0303:
                self.speed = struct.unpack(">H", values[:2])[0]
            elif addr == 0x0700 and self.enabled:
                self.target = float(min(max(struct.unpack(">i", values[:4])[0], -10), 850))
            elif addr == 0x0109:
                self.error = 0
            return bytes([host, slave, func]) + p[3:7], False
        if func == 0x03:
            if addr == 0x0702:
                data = struct.pack(">i", int(round(self.pos)))
            elif addr == 0x000F:
                data = struct.pack(">H", self.error)
            else:
                data = bytes(2 * count)
            return bytes([host, slave, func, len(data)]) + data, False
        return b"", True
