"""The "MIT mode" CAN servo protocol (MIT Mini Cheetah actuators; CubeMars AK, many others):
a sans-IO codec. Bytes in, values out; no bus.

Host → actuator (standard 11-bit id = the actuator's CAN id), 8 data bytes, big-endian bit fields::

    p_des 16 bit | v_des 12 bit | kp 12 bit | kd 12 bit | t_ff 12 bit

The actuator applies ``τ = kp (p_des − p) + kd (v_des − v) + t_ff`` and answers on the master's
id with 6 bytes (``id | p 16 | v 12 | τ 12``), some firmwares adding temperature [°C + 40]
and an error code (8 bytes). Each field is a fixed-point value spread linearly over its range
(:class:`MitLimits`, model dependent: they must match the actuator's firmware).

Special frames: ``FF×7 FC`` enter motor mode, ``FF×7 FD`` exit (limp), ``FF×7 FE`` set the
present position as zero. A command whose fields all hit their maxima would equal one of them;
:func:`encode_command` nudges the torque field by one count to keep it a command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bridge.errors import InvalidInputError, ProtocolError

ENTER_MOTOR_MODE = b"\xff" * 7 + b"\xfc"
EXIT_MOTOR_MODE = b"\xff" * 7 + b"\xfd"
SET_ZERO = b"\xff" * 7 + b"\xfe"
SPECIAL = {ENTER_MOTOR_MODE: "enter", EXIT_MOTOR_MODE: "exit", SET_ZERO: "zero"}


@dataclass(frozen=True, slots=True)
class MitLimits:
    """Field ranges: p, v, t symmetric (±); kp, kd from 0. Defaults: the Mini Cheetah actuator."""

    p_max: float = 12.5  # [rad]
    v_max: float = 65.0  # [rad/s]
    kp_max: float = 500.0  # [N·m/rad]
    kd_max: float = 5.0  # [N·m·s/rad]
    t_max: float = 18.0  # [N·m]


@dataclass(frozen=True, slots=True)
class MitCommand:
    p: float
    v: float
    kp: float
    kd: float
    t_ff: float


@dataclass(frozen=True, slots=True)
class MitFeedback:
    motor_id: int
    p: float  # [rad]
    v: float  # [rad/s]
    t: float  # [N·m] (current × torque constant in the firmware)
    temperature_C: float | None = None
    error: int = 0


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """Linear fixed point, clamped to [lo, hi] like the actuators' firmware."""
    if not math.isfinite(x):
        raise InvalidInputError(f"MIT field must be finite, got {x}")
    x = min(hi, max(lo, x))
    return round((x - lo) * ((1 << bits) - 1) / (hi - lo))


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def resolution(lim: MitLimits) -> MitCommand:
    """One count of each command field (for tolerances)."""
    return MitCommand(
        2 * lim.p_max / 65535,
        2 * lim.v_max / 4095,
        lim.kp_max / 4095,
        lim.kd_max / 4095,
        2 * lim.t_max / 4095,
    )


def encode_command(cmd: MitCommand, lim: MitLimits = MitLimits()) -> bytes:
    p = float_to_uint(cmd.p, -lim.p_max, lim.p_max, 16)
    v = float_to_uint(cmd.v, -lim.v_max, lim.v_max, 12)
    kp = float_to_uint(cmd.kp, 0.0, lim.kp_max, 12)
    kd = float_to_uint(cmd.kd, 0.0, lim.kd_max, 12)
    t = float_to_uint(cmd.t_ff, -lim.t_max, lim.t_max, 12)
    data = bytes(
        (
            p >> 8,
            p & 0xFF,
            v >> 4,
            ((v & 0xF) << 4) | (kp >> 8),
            kp & 0xFF,
            kd >> 4,
            ((kd & 0xF) << 4) | (t >> 8),
            t & 0xFF,
        )
    )
    if data in SPECIAL:
        return encode_command(
            MitCommand(cmd.p, cmd.v, cmd.kp, cmd.kd, cmd.t_ff - 2 * lim.t_max / 4095), lim
        )
    return data


def decode_command(data: bytes, lim: MitLimits = MitLimits()) -> MitCommand:
    if len(data) != 8:
        raise ProtocolError(f"MIT command must be 8 bytes, got {len(data)}")
    if bytes(data) in SPECIAL:
        raise ProtocolError(f"frame is the special {SPECIAL[bytes(data)]!r} frame, not a command")
    p = (data[0] << 8) | data[1]
    v = (data[2] << 4) | (data[3] >> 4)
    kp = ((data[3] & 0xF) << 8) | data[4]
    kd = (data[5] << 4) | (data[6] >> 4)
    t = ((data[6] & 0xF) << 8) | data[7]
    return MitCommand(
        uint_to_float(p, -lim.p_max, lim.p_max, 16),
        uint_to_float(v, -lim.v_max, lim.v_max, 12),
        uint_to_float(kp, 0.0, lim.kp_max, 12),
        uint_to_float(kd, 0.0, lim.kd_max, 12),
        uint_to_float(t, -lim.t_max, lim.t_max, 12),
    )


def encode_feedback(fb: MitFeedback, lim: MitLimits = MitLimits()) -> bytes:
    if not 0 <= fb.motor_id <= 0xFF:
        raise ProtocolError(f"motor id {fb.motor_id} does not fit a byte")
    p = float_to_uint(fb.p, -lim.p_max, lim.p_max, 16)
    v = float_to_uint(fb.v, -lim.v_max, lim.v_max, 12)
    t = float_to_uint(fb.t, -lim.t_max, lim.t_max, 12)
    data = bytes((fb.motor_id, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF))
    if fb.temperature_C is not None:
        temp = round(min(215.0, max(-40.0, fb.temperature_C))) + 40
        data += bytes((temp, fb.error & 0xFF))
    return data


def decode_feedback(data: bytes, lim: MitLimits = MitLimits()) -> MitFeedback:
    if len(data) not in (6, 8):
        raise ProtocolError(f"MIT feedback must be 6 or 8 bytes, got {len(data)}")
    p = (data[1] << 8) | data[2]
    v = (data[3] << 4) | (data[4] >> 4)
    t = ((data[4] & 0xF) << 8) | data[5]
    temp = float(data[6] - 40) if len(data) == 8 else None
    err = data[7] if len(data) == 8 else 0
    return MitFeedback(
        data[0],
        uint_to_float(p, -lim.p_max, lim.p_max, 16),
        uint_to_float(v, -lim.v_max, lim.v_max, 12),
        uint_to_float(t, -lim.t_max, lim.t_max, 12),
        temp,
        err,
    )
