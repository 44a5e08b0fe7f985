"""Relative kinematics of the target in Σ_B, eqs. (6)–(9), in the form derived from (6).

Erratum (docs/equations.md): (7)–(9) are loose as printed. Differentiating (6),
p_bt_B = R_IBᵀ (p_t − p_b), with Ṙ_IB = R_IB S(ω_B) (eq. (4)) gives

    v_bt_B = R_IBᵀ (v_t − v_b) − ω_B × p_bt_B,

whereas print (8) adds ω × (p_t − p_b) with the wrong sign and frame. The relative orientation is
R_BT = R_IBᵀ R_IT (what (7) means; Euler angles of it via ``frames.euler_zyx``), and with
Ṙ_IT = S(ω_t,I) R_IT, Ṙ_BT = S(ω_bt_B) R_BT where ω_bt_B = R_IBᵀ ω_t,I − ω_B — eq. (9) as
printed, read with ω_t in Σ_I. All outputs are in Σ_B (FRD); inputs name their frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.core.checks import rot_allclose as _R  # in floats: np.allclose costs more than (6)–(9)
from bridge.core.dynamics import cross3
from bridge.core.frames import Mat3, Vec3
from bridge.core.params import G0
from bridge.errors import InvalidInputError


def _v(name: str, x: object) -> Vec3:
    a = np.asarray(x, dtype=float)
    # a float sum is finite iff every entry is (overflow aside: then checked exactly)
    if a.shape != (3,) or (not math.isfinite(sum(a.tolist())) and not np.isfinite(a).all()):
        raise InvalidInputError(f"{name} must be a finite 3-vector, got {x!r}")
    return a


def relative_position_B(p_b_I: Vec3, p_t_I: Vec3, R_IB: Mat3) -> Vec3:
    """Eq. (6): p_bt_B = R_IBᵀ (p_t − p_b) [m], target T seen from O in Σ_B."""
    R = _R("R_IB", R_IB)
    return R.T @ (_v("p_t_I", p_t_I) - _v("p_b_I", p_b_I))


def relative_velocity_B(
    p_b_I: Vec3, v_b_I: Vec3, p_t_I: Vec3, v_t_I: Vec3, R_IB: Mat3, omega_B: Vec3
) -> Vec3:
    """d/dt of eq. (6): v_bt_B = R_IBᵀ (v_t − v_b) − ω_B × p_bt_B [m/s] (erratum to (8))."""
    R = _R("R_IB", R_IB)
    p_bt = R.T @ (_v("p_t_I", p_t_I) - _v("p_b_I", p_b_I))
    return R.T @ (_v("v_t_I", v_t_I) - _v("v_b_I", v_b_I)) - cross3(_v("omega_B", omega_B), p_bt)


def relative_rotation(R_IB: Mat3, R_IT: Mat3) -> Mat3:
    """(7) read as rotations: R_BT = R_IBᵀ R_IT maps Σ_T → Σ_B."""
    R: Mat3 = _R("R_IB", R_IB).T @ _R("R_IT", R_IT)
    return R


def relative_angular_velocity_B(R_IB: Mat3, omega_B: Vec3, omega_t_I: Vec3) -> Vec3:
    """Eq. (9): ω_bt_B = R_IBᵀ ω_t,I − ω_B [rad/s], so that Ṙ_BT = S(ω_bt_B) R_BT.

    ``omega_t_I`` is the target's angular velocity in Σ_I; for one given in Σ_T use
    ``R_IT @ omega_t_T``."""
    return _R("R_IB", R_IB).T @ _v("omega_t_I", omega_t_I) - _v("omega_B", omega_B)


@dataclass(frozen=True, slots=True)
class RelativeState:
    """Target relative to the vehicle, all in Σ_B."""

    p_bt_B: Vec3  # [m]
    v_bt_B: Vec3  # [m/s]
    R_BT: Mat3  # Σ_T → Σ_B
    omega_bt_B: Vec3  # [rad/s]


def relative_state(
    p_b_I: Vec3,
    v_b_I: Vec3,
    R_IB: Mat3,
    omega_B: Vec3,
    p_t_I: Vec3,
    v_t_I: Vec3,
    R_IT: Mat3,
    omega_t_I: Vec3,
) -> RelativeState:
    """Eqs. (6)–(9) in one call (each input checked once)."""
    R = _R("R_IB", R_IB)
    Rt = R.T
    p_bt = Rt @ (_v("p_t_I", p_t_I) - _v("p_b_I", p_b_I))
    w_B = _v("omega_B", omega_B)
    return RelativeState(
        p_bt,
        Rt @ (_v("v_t_I", v_t_I) - _v("v_b_I", v_b_I)) - cross3(w_B, p_bt),
        Rt @ _R("R_IT", R_IT),
        Rt @ _v("omega_t_I", omega_t_I) - w_B,
    )


def bearing_and_rate(p_b_I: Vec3, v_b_I: Vec3, p_t_I: Vec3, v_t_I: Vec3) -> tuple[float, float]:
    """Horizontal bearing ψ_bt = atan2(r_y, r_x) [rad] of the target seen from O, and its rate
    [rad/s], from the relative position r = p_t − p_b and velocity ṙ = v_t − v_b (Σ_I; eq. (6)
    rotated back by R_IB, so the vehicle's attitude drops out):

        ψ̇_bt = (r_x ṙ_y − r_y ṙ_x) / (r_x² + r_y²).

    The yaw that points x_B at the target is ψ_bt, and ψ̇_bt is its feed-forward. Directly above
    the target (r_x = r_y = 0) the bearing is undefined: raises."""
    r = _v("p_t_I", p_t_I) - _v("p_b_I", p_b_I)
    rd = _v("v_t_I", v_t_I) - _v("v_b_I", v_b_I)
    rx, ry = float(r[0]), float(r[1])
    h2 = rx * rx + ry * ry
    if h2 < 1e-12:
        raise InvalidInputError("the target is directly above or below O: no bearing")
    return math.atan2(ry, rx), (rx * float(rd[1]) - ry * float(rd[0])) / h2


def following_rotation_rate_I(
    yaw_rate_d: float, v_t_I: Vec3, yaw_rate_t: float, g: float = G0
) -> Vec3:
    """ω_s [rad/s, Σ_I NED]: the rotation a vehicle makes on purpose while it follows a target
    in a coordinated turn — its commanded yaw rate ``yaw_rate_d`` ψ̇_d about e₃ plus the tilt
    that tracks the target's acceleration, without the vehicle's own attitude wobble.

    Z-Y-X Euler angles: ω_I = ψ̇ e₃ + (tilt rates in the heading frame, the frame that yaws at
    ψ̇ e₃). With small tilt the body z axis is b_z ≈ e₃ − a/g, so in the heading frame it moves
    only as the acceleration moves there: ȧ_h = ȧ − ψ̇ e₃ × a, and the tilt rate is the
    minimal rotation −(e₃ × ȧ_h)/g. The target's coordinated turn (yaw rate r about e₃, speed
    v_xy) gives a = r e₃ × v_xy and ȧ = −r² v_xy, so

        ω_s = ψ̇_d e₃ − e₃ × (ȧ − ψ̇_d e₃ × a) / g = ψ̇_d e₃ + r (r − ψ̇_d) (e₃ × v_xy) / g.

    A vehicle yawing with the turn (ψ̇_d = r) banks by a constant angle in its heading frame:
    ω_s = r e₃, a pure yaw rotation. Differentiating with the inertial ȧ instead counts the
    bank's precession twice (an extra r² v/g about the horizontal)."""
    v = _v("v_t_I", v_t_I)
    wd, r = float(yaw_rate_d), float(yaw_rate_t)
    if not (math.isfinite(wd) and math.isfinite(r) and math.isfinite(g) and g > 0.0):
        raise InvalidInputError(
            f"yaw rates and g must be finite (g > 0), got {yaw_rate_d!r}, {yaw_rate_t!r}, {g!r}"
        )
    k = r * (r - wd) / g
    # e₃ × v_xy = (−v_y, v_x, 0)
    return np.array([-k * float(v[1]), k * float(v[0]), wd])


def target_angular_velocity_I(yaw_rate: float, R_IT: Mat3) -> Vec3:
    """ω_t,I [rad/s, NED] of a carrier turning at ``yaw_rate`` r [rad/s] (positive clockwise
    seen from above, as ψ in NED): it yaws about its own z_T, which points down along the
    cylinder, so ω_t,I = r R_IT e₃ (= r e₃ for an upright target)."""
    r = float(yaw_rate)
    if not math.isfinite(r):
        raise InvalidInputError(f"yaw_rate must be finite, got {yaw_rate!r}")
    R = _R("R_IT", R_IT)
    return np.array([r * float(R[0, 2]), r * float(R[1, 2]), r * float(R[2, 2])])
