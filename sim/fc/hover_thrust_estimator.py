"""Hover thrust estimator (PX4 mc_hover_thrust_estimator), reduced to a gated low-pass."""

from __future__ import annotations

from bridge.core.frames import E3
from bridge.types import F64

TAU_S = 2.0  # low-pass time constant
MIN_TILT_COS = 0.9  # only nearly level (cos of the tilt) ...
MAX_ACC_MPS2 = 2.0  # ... and nearly unaccelerated vertically
HOVER_MIN, HOVER_MAX = 0.1, 0.8  # PX4's MPC_THR_HOVER range


def update_hover_thrust(
    hover: float, thrust: float, R_IB: F64, acc_B: F64, g: float, dt: float
) -> float:
    """The hover thrust (normalised) after ``dt`` [s] in air: the vertical share of the
    collective ``thrust`` that balances the measured vertical acceleration (specific force
    ``acc_B`` [m/s²] FRD, attitude ``R_IB``); unchanged outside the gates."""
    if R_IB[2, 2] < MIN_TILT_COS:
        return hover
    a_up = -(R_IB @ acc_B + g * E3)[2]
    if abs(a_up) > MAX_ACC_MPS2:
        return hover
    meas = thrust * R_IB[2, 2] * g / (a_up + g)
    hover += (dt / TAU_S) * (meas - hover)
    return min(max(hover, HOVER_MIN), HOVER_MAX)
