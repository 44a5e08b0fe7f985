"""The SITL FC's autotune samples on the wire: ``DEBUG_FLOAT_ARRAY`` named ``ATUNE`` (sans-IO).

One message per FC cycle of an excitation window (:mod:`sim.fc.autotune`): ``time_usec`` is
FC time [µs], ``array_id`` a sample counter (mod 2¹⁶, so a receiver sees a lost sample), and
``data`` holds :data:`ATUNE_FIELDS` (the rest zero): the normalised torque the rate controller
hands the mixer (PX4 ``vehicle_torque_setpoint.xyz``, excitation included), the gyro rate it
used [rad/s] FRD (PX4 ``vehicle_angular_velocity.xyz``), the excited axis (0 roll, 1 pitch,
2 yaw), the excitation itself and the autotune state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as M

ATUNE_NAME = "ATUNE"  # DEBUG_FLOAT_ARRAY.name of the excitation samples
# DEBUG_FLOAT_ARRAY.data layout of one sample
ATUNE_FIELDS = ("u_roll", "u_pitch", "u_yaw", "gyro_x", "gyro_y", "gyro_z", "axis", "exc", "state")


@dataclass(frozen=True, slots=True)
class AtuneSample:
    """One FC cycle of an excitation window: ``t_us`` FC time [µs], ``seq`` a counter of the
    samples (mod 2¹⁶), ``u`` the normalised torque into the mixer (roll, pitch, yaw; excitation
    included), ``gyro_B`` the rate the controller used [rad/s] FRD, ``axis`` the excited axis
    (0 roll, 1 pitch, 2 yaw), ``exc`` the excitation added to it."""

    t_us: int
    seq: int
    u: tuple[float, float, float]
    gyro_B: tuple[float, float, float]
    axis: int
    exc: float
    state: int


def atune_message(s: AtuneSample) -> Any:
    """DEBUG_FLOAT_ARRAY ``ATUNE`` of a sample (array_id = seq; data as :data:`ATUNE_FIELDS`)."""
    data = [*s.u, *s.gyro_B, float(s.axis), s.exc, float(s.state)]
    return M.MAVLink_debug_float_array_message(
        s.t_us, ATUNE_NAME.encode(), s.seq & 0xFFFF, data + [0.0] * (58 - len(data))
    )


def parse_atune(msg: Any) -> AtuneSample | None:
    """The sample in a DEBUG_FLOAT_ARRAY ``ATUNE`` (None for any other message)."""
    if msg.get_type() != "DEBUG_FLOAT_ARRAY":
        return None
    name = msg.name.decode() if isinstance(msg.name, bytes) else str(msg.name)
    if name.rstrip("\x00") != ATUNE_NAME:
        return None
    d = [float(x) for x in msg.data[: len(ATUNE_FIELDS)]]
    if not all(math.isfinite(x) for x in d):
        return None
    return AtuneSample(
        int(msg.time_usec), int(msg.array_id), (d[0], d[1], d[2]), (d[3], d[4], d[5]),
        int(d[6]), d[7], int(d[8]),
    )  # fmt: skip


__all__ = ["ATUNE_FIELDS", "ATUNE_NAME", "AtuneSample", "atune_message", "parse_atune"]
