"""The xArm controller's side of the SDK's private Modbus-TCP protocol, as the fake controller
(:mod:`tasks.real.fakes.xarm_controller`) speaks it: the register ids it answers, the reply status bits, the
little-endian float32 fields, and the byte layout of the 587-byte rich report on port 30002 (the fields that
xarm-python-sdk 1.18.x parses).
"""

from __future__ import annotations

import struct

__all__ = ["REGISTERS", "ERR", "WARN", "NOT_READY", "INVALID", "REPORT_SIZE", "f32", "get_f32", "rich_report"]

#: the registers this controller answers (``xarm.core.config.x_config.XCONF.UxbusReg``)
REGISTERS = {
    1: "GET_VERSION", 2: "GET_ROBOT_SN", 11: "MOTION_EN", 12: "SET_STATE", 13: "GET_STATE", 14: "GET_CMDNUM",
    15: "GET_ERROR", 16: "CLEAN_ERR", 17: "CLEAN_WAR", 19: "SET_MODE", 23: "MOVE_JOINT", 29: "MOVE_SERVOJ", 35: "SET_TCP_OFFSET",
    36: "SET_LOAD_PARAM", 37: "SET_COLLIS_SENS", 38: "SET_TEACH_SENS", 41: "GET_TCP_POSE", 42: "GET_JOINT_POS",
    47: "SET_REDUCED_TRSV", 48: "SET_REDUCED_P2PV", 49: "GET_REDUCED_MODE", 50: "SET_REDUCED_MODE",
    52: "SET_LIMIT_XYZ", 53: "GET_REDUCED_STATE", 58: "SET_REDUCED_JRANGE", 59: "SET_FENSE_ON", 60: "SET_COLLIS_REB",
    124: "RS485_RTU", 127: "TGPIO_W16B", 128: "TGPIO_R16B", 253: "FEEDBACK_CHECK", 254: "SET_FEEDBACK_TYPE"}
ERR, WARN, NOT_READY, INVALID = 0x40, 0x20, 0x10, 0x08  # reply status bits (UxbusCmdTcp.check_private_protocol)
REPORT_SIZE = 587  # the longest rich report the SDK parses (fields up to rx_data[581:587])


def f32(values) -> bytes:
    """Little-endian float32s, as the protocol's float fields."""
    values = [float(v) for v in values]
    return struct.pack(f"<{len(values)}f", *values)


def get_f32(data: bytes, n: int, offset: int = 0) -> list[float]:
    """``n`` little-endian float32s of ``data`` from ``offset``."""
    return list(struct.unpack_from(f"<{n}f", data, offset))


def rich_report(ctl, *, pose, q, velocity) -> bytes:
    """The rich report packet of controller ``ctl`` (its state, mode, codes and settings) with the measured joints
    ``q`` [7] (rad), their ``velocity`` [7] and the TCP ``pose`` [x, y, z mm, roll, pitch, yaw rad]."""
    b = bytearray(REPORT_SIZE)
    struct.pack_into(">I", b, 0, REPORT_SIZE)
    b[4] = (ctl.state & 0x0F) | (ctl.mode << 4)
    struct.pack_into(">H", b, 5, ctl.cmdnum)
    b[7:35] = f32(q)
    b[35:59] = f32(pose)
    motors = 0xFF if ctl.enabled else 0x00
    b[87], b[88], b[89], b[90] = motors, motors, ctl.error_code, ctl.warn_code
    b[91:115] = f32(ctl.tcp_offset)
    b[115:131] = f32(ctl.tcp_load)
    b[131], b[132] = ctl.collision_sensitivity, ctl.teach_sensitivity
    b[133:145] = f32([0.0, 0.0, -1.0])
    b[145:151] = bytes([7, 7, 1, 7, 0, 0])
    b[181:201] = f32([1000.0, 1.0, 50000.0, 0.1, 1000.0])  # tcp jerk, min / max acc, min / max speed
    b[201:221] = f32([20.0, 0.01, 20.0, 0.0001, 4.0])  # joint jerk, min / max acc, min / max speed
    b[221:229] = f32([2.3, 2.7])
    b[245:252] = bytes([30] * 7)
    b[252:284] = f32([0.0, *velocity])
    b[341:355] = struct.pack(">7H", *([4800] * 7))
    b[494] = ctl.reduced_mode | (ctl.fence_mode << 1)
    b[495] = ctl.reduced_mode
    b[496:508] = struct.pack(">6h", *ctl.boundary)
    b[508:516] = f32([ctl.reduced_tcp_speed, ctl.reduced_joint_speed])
    b[516:572] = f32(ctl.reduced_joint_range)
    b[572], b[573] = ctl.fence_mode, ctl.collision_rebound
    return bytes(b)
