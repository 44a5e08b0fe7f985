"""Offboard setpoints (PX4 mavlink_receiver → offboard_control_mode / trajectory_setpoint /
vehicle_attitude_setpoint): SET_ATTITUDE_TARGET and SET_POSITION_TARGET_LOCAL_NED parsed into
one :class:`OffboardSetpoint`. Sans-IO: a parser returns None for a message PX4 would drop."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as M

from bridge.types import F64

OFFBOARD_SETPOINT_FRESH_S = 0.5  # PX4 offboard_control_mode timeout for entering OFFBOARD

# SET_ATTITUDE_TARGET type_mask bits
ATT_IGNORE_ROLL_RATE = 1
ATT_IGNORE_PITCH_RATE = 2
ATT_IGNORE_YAW_RATE = 4
ATT_IGNORE_THRUST = 64
ATT_IGNORE_ATTITUDE = 128
# SET_POSITION_TARGET_LOCAL_NED type_mask bits
POS_IGNORE_POSITION = 7
POS_IGNORE_VELOCITY = 56
POS_IGNORE_YAW = 1024
POS_IGNORE_YAW_RATE = 2048


class SetpointKind(enum.Enum):
    """What an offboard setpoint commands."""

    NONE = "none"
    ATTITUDE = "attitude"  # q_IB + collective thrust (+ yaw-rate feed-forward)
    RATES = "rates"  # body rates + collective thrust
    THRUST = "thrust"  # collective thrust only (attitude and rates masked)
    POSITION = "position"  # position and/or velocity (NED) + yaw


@dataclass
class OffboardSetpoint:
    """The last offboard setpoint; ``t`` is its arrival on the FC clock [s]."""

    t: float = -math.inf
    kind: SetpointKind = SetpointKind.NONE
    q_IB: F64 | None = None  # (w, x, y, z)
    rates_B: F64 | None = None  # [rad/s] FRD
    thrust: float = 0.0  # normalised [0, 1]
    p_I: F64 | None = None  # [m] NED
    v_I: F64 | None = None  # [m/s] NED
    yaw: float = math.nan  # [rad]; NaN: hold the current yaw
    yaw_rate: float = 0.0  # [rad/s] feed-forward
    type_mask: int = 0

    def fresh(self, now: float, window_s: float) -> bool:
        """A setpoint arrived within ``window_s`` [s] of FC time ``now``."""
        return now - self.t <= window_s and self.kind != SetpointKind.NONE


def parse_attitude_target(msg: Any, fct: float, last_thrust: float) -> OffboardSetpoint | None:
    """SET_ATTITUDE_TARGET at FC time ``fct``; a masked thrust keeps ``last_thrust``."""
    tm = int(msg.type_mask)
    sp = OffboardSetpoint(t=fct, type_mask=tm, thrust=last_thrust)
    if not tm & ATT_IGNORE_THRUST:
        thr = float(msg.thrust)
        if not math.isfinite(thr):
            return None
        sp.thrust = min(max(thr, 0.0), 1.0)
    rates = np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate], float)
    masked = [tm & ATT_IGNORE_ROLL_RATE, tm & ATT_IGNORE_PITCH_RATE, tm & ATT_IGNORE_YAW_RATE]
    rates = np.where(masked, 0.0, rates)
    if not np.all(np.isfinite(rates)):
        return None
    all_rates = ATT_IGNORE_ROLL_RATE | ATT_IGNORE_PITCH_RATE | ATT_IGNORE_YAW_RATE
    if not tm & ATT_IGNORE_ATTITUDE:
        q = np.array(msg.q, dtype=float)
        n = float(np.linalg.norm(q))
        if not np.all(np.isfinite(q)) or n < 0.5:
            return None
        sp.kind = SetpointKind.ATTITUDE
        sp.q_IB = q / n
        sp.yaw_rate = 0.0 if tm & ATT_IGNORE_YAW_RATE else float(rates[2])
    elif (tm & all_rates) != all_rates:
        sp.kind = SetpointKind.RATES
        sp.rates_B = rates
    else:
        sp.kind = SetpointKind.THRUST
    return sp


def parse_position_target(msg: Any, fct: float) -> OffboardSetpoint | None:
    """SET_POSITION_TARGET_LOCAL_NED at FC time ``fct`` (LOCAL_NED only; accelerations are not
    used)."""
    if msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED:
        return None
    tm = int(msg.type_mask)
    p = (
        None
        if (tm & POS_IGNORE_POSITION) == POS_IGNORE_POSITION
        else np.array([msg.x, msg.y, msg.z], float)
    )
    v = (
        None
        if (tm & POS_IGNORE_VELOCITY) == POS_IGNORE_VELOCITY
        else np.array([msg.vx, msg.vy, msg.vz], float)
    )
    if (p is not None and not np.all(np.isfinite(p))) or (
        v is not None and not np.all(np.isfinite(v))
    ):
        return None
    if p is None and v is None:
        return None
    sp = OffboardSetpoint(t=fct, kind=SetpointKind.POSITION, p_I=p, v_I=v, type_mask=tm)
    sp.yaw = math.nan if tm & POS_IGNORE_YAW else float(msg.yaw)
    sp.yaw_rate = 0.0 if tm & POS_IGNORE_YAW_RATE else float(msg.yaw_rate)
    return sp
