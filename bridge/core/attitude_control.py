"""Inner loop: attitude P → body-rate controller, eqs. (22)–(25), and a stock-PX4 variant.

Frames: ``R_IB`` and ``R_d`` map Σ_B (FRD) → Σ_I (NED); rates ``omega_B`` [rad/s] and torques
``M_B`` [N·m] are in Σ_B about O; ``r_oc_B`` [m] is the CoM offset O→C in Σ_B; ``F_d`` [N] is the
collective thrust the outer loop commands (along −z_B).

Two controllers share one call signature (the SITL flight controller runs either at ≥ 250 Hz):

``update(R_IB, R_d, omega_B, dt, r_oc_B, F_d) -> M_B``

* :class:`GeometricAttitudeController` — the paper's inner loop (``px4-com`` profile):
  e_R = ½ S⁻¹(R_dᵀR − RᵀR_d) (22), ω_d = −K_R e_R (23, erratum: the print's sign is positive
  feedback), M = K_p,ω e_ω + K_d,ω ė_ω − ΔM (24) with ΔM = r_OC × F_d e₃ (25). In eq. (5) the CoM
  offset adds +r_OC × F e₃ to the torque, so subtracting ΔM cancels it exactly when F = F_d.
* :class:`Px4AttitudeController` — stock PX4 (``px4`` profile): mc_att_control's quaternion P with
  tilt priority and MC_YAW_WEIGHT, then mc_rate_control's rate PID with integrator limit, on
  *normalised* torque; the CoM-offset input is ignored, as on stock firmware. Normalised torque is
  converted to N·m with the airframe's full-scale torque :func:`max_torque_B` (documented there).

Both apply PX4's yaw weighting (MC_YAW_WEIGHT): the tilt error is corrected first, only the share
``yaw_weight`` of the yaw error enters the setpoint, and the yaw gain is divided by the weight so that
small yaw errors still see the nominal gain. The D term acts on the measured rate (−ω̇, low-pass
filtered), as PX4 does, so that the 100 Hz steps of R_d do not kick it (the paper writes ė_ω; they
agree when ω_d is constant).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.core import kernels
from bridge.core.checks import F9
from bridge.core.checks import rot as _rot
from bridge.core.checks import rot_f as _rot_pair
from bridge.core.checks import scalar as _scalar
from bridge.core.checks import vec3 as _vec3
from bridge.core.checks import vec3_f as _vec3_f
from bridge.core.dynamics import cross3
from bridge.core.frames import Mat3, Vec3, exp_so3, quat_mul, rot_to_quat, vee
from bridge.core.params import HexParams
from bridge.types import F64

Tuple3 = tuple[float, float, float]


# --- input checks (cheap: these run at the FC rate) -----------------------------------------


def _mul9(a: F9, b: F9) -> F9:
    """Product of two row-major 3×3 matrices."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = a
    b00, b01, b02, b10, b11, b12, b20, b21, b22 = b
    return (
        a00 * b00 + a01 * b10 + a02 * b20,
        a00 * b01 + a01 * b11 + a02 * b21,
        a00 * b02 + a01 * b12 + a02 * b22,
        a10 * b00 + a11 * b10 + a12 * b20,
        a10 * b01 + a11 * b11 + a12 * b21,
        a10 * b02 + a11 * b12 + a12 * b22,
        a20 * b00 + a21 * b10 + a22 * b20,
        a20 * b01 + a21 * b11 + a22 * b21,
        a20 * b02 + a21 * b12 + a22 * b22,
    )


def _exp9(v0: float, v1: float, v2: float) -> F9:
    """:func:`bridge.core.frames.exp_so3` (same series) as a row-major tuple."""
    th = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if th < 1e-9:
        a, b = 1.0, 0.5
    else:
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
    t2 = th * th
    # I + a S(v) + b S(v)², S(v)² = v vᵀ − ‖v‖² I
    return (
        1.0 + b * (v0 * v0 - t2),
        -a * v2 + b * v0 * v1,
        a * v1 + b * v0 * v2,
        a * v2 + b * v0 * v1,
        1.0 + b * (v1 * v1 - t2),
        -a * v0 + b * v1 * v2,
        -a * v1 + b * v0 * v2,
        a * v0 + b * v1 * v2,
        1.0 + b * (v2 * v2 - t2),
    )


def _yaw_weighted_setpoint_f(R: F9, Rd: F9, yaw_weight: float) -> F9:
    """:func:`yaw_weighted_setpoint` on row-major tuples."""
    w = min(1.0, max(0.0, yaw_weight))
    if w >= 1.0:
        return Rd
    _, _, z0, _, _, z1, _, _, z2 = R
    _, _, d0, _, _, d1, _, _, d2 = Rd
    a0, a1, a2 = z1 * d2 - z2 * d1, z2 * d0 - z0 * d2, z0 * d1 - z1 * d0
    s = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    c = z0 * d0 + z1 * d1 + z2 * d2
    if s < 1e-9:
        # Upside down: any axis ⊥ z works; take the body x axis.
        R_red = R if c > 0.0 else _mul9(_exp9(R[0] * math.pi, R[3] * math.pi, R[6] * math.pi), R)
    else:
        k = math.atan2(s, c) / s
        R_red = _mul9(_exp9(a0 * k, a1 * k, a2 * k), R)
    x0, y0, q0, x1, y1, q1, x2, y2, q2 = R_red
    # α: yaw of R_redᵀ R_d (its entries [1, 0] and [0, 0])
    alpha = math.atan2(y0 * Rd[0] + y1 * Rd[3] + y2 * Rd[6], x0 * Rd[0] + x1 * Rd[3] + x2 * Rd[6])
    ca, sa = math.cos(w * alpha), math.sin(w * alpha)
    # R_red Rz(w α)
    return (
        ca * x0 + sa * y0,
        -sa * x0 + ca * y0,
        q0,
        ca * x1 + sa * y1,
        -sa * x1 + ca * y1,
        q1,
        ca * x2 + sa * y2,
        -sa * x2 + ca * y2,
        q2,
    )


def _attitude_error_f(R: F9, Rsp: F9) -> tuple[float, float, float]:
    """Eq. (22) on row-major tuples: vee(R_spᵀ R), E_ij = col_i(R_sp) · col_j(R)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
    s00, s01, s02, s10, s11, s12, s20, s21, s22 = Rsp
    e21 = s02 * r01 + s12 * r11 + s22 * r21
    e12 = s01 * r02 + s11 * r12 + s21 * r22
    e02 = s00 * r02 + s10 * r12 + s20 * r22
    e20 = s02 * r00 + s12 * r10 + s22 * r20
    e10 = s01 * r00 + s11 * r10 + s21 * r20
    e01 = s00 * r01 + s10 * r11 + s20 * r21
    return 0.5 * (e21 - e12), 0.5 * (e02 - e20), 0.5 * (e10 - e01)


def _kernel_args_ok(R: object, Rd: object, w: object, c: object) -> bool:
    """The compiled step's argument types: C-contiguous float64 arrays of the right shapes (an
    other type takes the Python path; numba would otherwise compile a variant)."""
    return (
        type(R) is np.ndarray
        and type(Rd) is np.ndarray
        and type(w) is np.ndarray
        and type(c) is np.ndarray
        and R.shape == (3, 3)
        and Rd.shape == (3, 3)
        and w.shape == (3,)
        and c.shape == (3,)
        and R.dtype == _F64
        and Rd.dtype == _F64
        and w.dtype == _F64
        and c.dtype == _F64
        and R.flags.c_contiguous
        and Rd.flags.c_contiguous
        and w.flags.c_contiguous
        and c.flags.c_contiguous
    )


_F64 = np.dtype(np.float64)


def _lpf_alpha(cutoff_hz: float, dt: float) -> float:
    """First-order low-pass blend factor; cutoff <= 0 disables the filter."""
    if cutoff_hz <= 0.0:
        return 1.0
    rc = 1.0 / (2.0 * math.pi * cutoff_hz)
    return dt / (rc + dt)


# --- shared attitude-error pieces ---------------------------------------------------------------


def attitude_error(R_IB: Mat3, R_d: Mat3) -> Vec3:
    """Eq. (22): e_R = ½ S⁻¹(R_dᵀR − RᵀR_d) [rad, ≈ angle·axis in Σ_B for small errors].

    Sign: for R = R_d exp(S(θ)), e_R ≈ +θ (the body is rotated by +θ past the setpoint).
    Both must be rotations (:class:`InvalidInputError` otherwise)."""
    E = _rot("R_d", R_d).T @ _rot("R_IB", R_IB)
    # frames.vee already takes the antisymmetric part: vee(E) = ½ S⁻¹(E − Eᵀ).
    return vee(E)


def yaw_weighted_setpoint(R_IB: Mat3, R_d: Mat3, yaw_weight: float) -> Mat3:
    """PX4's tilt-priority setpoint: correct the full tilt, only ``yaw_weight`` ∈ [0, 1] of yaw.

    R_red = rotation taking the current thrust axis z_B onto the desired one (shortest arc, in Σ_I)
    applied to R_IB; the remainder R_redᵀR_d is a pure rotation about z_B by α; the returned setpoint
    is R_red Rz(w α). ``yaw_weight = 1`` returns ``R_d`` (to rounding)."""
    w = min(1.0, max(0.0, yaw_weight))
    if w >= 1.0:
        return R_d
    z = R_IB[:, 2]
    z_d = R_d[:, 2]
    axis = cross3(z, z_d)
    s = float(np.linalg.norm(axis))
    c = float(z @ z_d)
    if s < 1e-9:
        # Upside down: any axis ⊥ z works; take the body x axis.
        R_red = R_IB if c > 0.0 else exp_so3(R_IB[:, 0] * math.pi) @ R_IB
    else:
        R_red = exp_so3(axis * (math.atan2(s, c) / s)) @ R_IB
    R_mix = R_red.T @ R_d
    alpha = math.atan2(float(R_mix[1, 0]), float(R_mix[0, 0]))
    ca, sa = math.cos(w * alpha), math.sin(w * alpha)
    Rz = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
    R_out: Mat3 = R_red @ Rz
    return R_out


def _yaw_scaled_gain(k: Tuple3, yaw_weight: float) -> Vec3:
    g = np.array(k, dtype=float)
    if 1e-4 < yaw_weight < 1.0:
        g[2] /= yaw_weight
    return g


def max_torque_B(hex_params: HexParams | None = None) -> Vec3:
    """Body torque [N·m, Σ_B] of one unit of PX4 normalised torque, per axis.

    Follows PX4's control-allocation normalisation (pseudo-inverse allocator): with the
    effectiveness B (torque per unit actuator command, each rotor 0…T_max along −z_B) and its
    pseudo-inverse P, the roll and pitch columns of P are scaled by one common factor
    s_rp = max over roll/pitch of sqrt(‖P_col‖² / (n_nonzero/2)), the yaw column by its largest
    entry s_y; a unit normalised command then yields 1/s torque. Default hex-X (L = 0.40 m,
    20.6 N, k_yaw = 0.01 m): (20.2, 20.2, 1.24) N·m. Identify the real factor (step response)
    before trusting stock gains in N·m."""
    hp = hex_params or HexParams()
    pos = hp.rotor_positions_B()
    T = hp.max_thrust_per_rotor_N
    spin = hp.rotor_spin_dirs()
    # rotor i pushes −T e₃ at (x_i, y_i, 0): torque (−y_i T, x_i T, ±k T)
    B = np.vstack(
        (
            -pos[:, 1] * T,
            pos[:, 0] * T,
            spin * hp.yaw_moment_per_thrust_m * T,
            -np.ones(len(pos)) * T,
        )
    )
    P = np.linalg.pinv(B)
    scales = []
    for j in (0, 1):
        col = P[:, j]
        nz = int(np.count_nonzero(np.abs(col) > 1e-3 * np.abs(col).max()))
        scales.append(math.sqrt(float(col @ col) / (nz / 2.0)))
    s_rp = max(scales)
    s_y = float(np.abs(P[:, 2]).max())
    return np.array([1.0 / s_rp, 1.0 / s_rp, 1.0 / s_y])


# --- the paper's controller ---------------------------------------------------------------------


@dataclass(frozen=True)
class GeometricAttitudeParams:
    """Gains of eqs. (22)–(25). Default gains suit the Table I hex-rotor (I ≈ diag(0.13, 0.13,
    0.25) kg m² plus the arm): rate-loop crossover ≈ 15 rad/s, attitude P as PX4's MC_*_P."""

    k_R: Tuple3 = (6.5, 6.5, 2.8)  # [1/s] attitude P, eq. (23)
    k_p_omega: Tuple3 = (2.0, 2.0, 1.5)  # [N·m/(rad/s)] rate P, eq. (24)
    k_d_omega: Tuple3 = (0.03, 0.03, 0.0)  # [N·m/(rad/s²)] rate D, eq. (24)
    rate_max: Tuple3 = (math.radians(220.0), math.radians(220.0), math.radians(200.0))  # [rad/s]
    torque_max_B: Tuple3 | None = None  # [N·m] per-axis clamp of the output; None = no clamp
    yaw_weight: float = 0.4  # MC_YAW_WEIGHT
    d_cutoff_hz: float = 30.0  # D-term low-pass: the SITL FC's IMU_DGYRO_CUTOFF
    compensation: bool = True  # apply ΔM of eq. (25)


class GeometricAttitudeController:
    """Eqs. (22)–(25): attitude P → rate PD − ΔM. Output torque in N·m, Σ_B.

    Attributes after each ``update`` (for telemetry): ``omega_d_B``, ``e_R``, ``delta_M_B``."""

    def __init__(self, params: GeometricAttitudeParams | None = None) -> None:
        self.params = params or GeometricAttitudeParams()
        p = self.params
        self._k_R = _yaw_scaled_gain(p.k_R, p.yaw_weight)
        self._k_p = np.array(p.k_p_omega, dtype=float)
        self._k_d = np.array(p.k_d_omega, dtype=float)
        self._rate_max = np.array(p.rate_max, dtype=float)
        self._m_max = None if p.torque_max_B is None else np.array(p.torque_max_B, dtype=float)
        self._k_R_f = tuple(self._k_R.tolist())
        self._rate_max_f = tuple(self._rate_max.tolist())
        self._k_p_f = tuple(self._k_p.tolist())
        self._k_d_f = tuple(self._k_d.tolist())
        self._k_prm: F64 = np.array(
            [
                p.yaw_weight,
                *self._k_R_f,
                *self._rate_max_f,
                *self._k_p_f,
                *self._k_d_f,
                p.d_cutoff_hz,
                1.0 if p.compensation else 0.0,
            ]
        )
        self.omega_d_B: Vec3 = np.zeros(3)
        self.e_R: Vec3 = np.zeros(3)
        self.delta_M_B: Vec3 = np.zeros(3)
        self.reset()

    def reset(self) -> None:
        """Forget the derivative filter state (call on arming / mode change)."""
        self._omega_prev: Vec3 | None = None
        self._omega_dot_f: Vec3 = np.zeros(3)

    def rate_setpoint(self, R_IB: Mat3, R_d: Mat3) -> Vec3:
        """Eqs. (22)–(23) with yaw weighting and per-axis rate limits → ω_d [rad/s], Σ_B."""
        Rf = _rot_pair("R_IB", R_IB)[0]
        Rdf = _rot_pair("R_d", R_d)[0]
        return np.array(self._rate_setpoint_f(Rf, Rdf))

    def _rate_setpoint_f(self, R: F9, Rd: F9) -> tuple[float, float, float]:
        e0, e1, e2 = _attitude_error_f(R, _yaw_weighted_setpoint_f(R, Rd, self.params.yaw_weight))
        self.e_R = np.array([e0, e1, e2])
        k0, k1, k2 = self._k_R_f
        m0, m1, m2 = self._rate_max_f
        # eq. (23), erratum sign, then the per-axis rate limits
        return (
            min(max(-k0 * e0, -m0), m0),
            min(max(-k1 * e1, -m1), m1),
            min(max(-k2 * e2, -m2), m2),
        )

    def update(
        self, R_IB: Mat3, R_d: Mat3, omega_B: Vec3, dt: float, r_oc_B: Vec3, F_d: float
    ) -> Vec3:
        """One inner-loop step → M_B [N·m] about O in Σ_B."""
        if (
            kernels.ENABLED
            and type(self).rate_setpoint is GeometricAttitudeController.rate_setpoint
            and _kernel_args_ok(R_IB, R_d, omega_B, r_oc_B)
        ):
            # the whole step, its input checks included, in one compiled call (not for a
            # subclass that reshapes the rate setpoint); an input that fails them takes the
            # path below, whose checks raise with the input's name
            prev = self._omega_prev
            ok, out = kernels.geometric_attitude_step(
                R_IB,
                R_d,
                omega_B,
                r_oc_B,
                float(dt),
                float(F_d),
                self._k_prm,
                self._omega_dot_f if prev is None else prev,
                prev is not None,
                self._omega_dot_f,
            )
            if ok:
                self.omega_d_B, self.e_R, self.delta_M_B = out[3:6], out[6:9], out[9:12]
                if prev is not None:
                    self._omega_dot_f = out[12:15]
                self._omega_prev = out[15:18]
                M_k: Vec3 = out[0:3]
                if self._m_max is not None:
                    np.clip(M_k, -self._m_max, self._m_max, out=M_k)
                return M_k
        # Written out in plain floats: numpy's per-call cost dominates 3-vector algebra.
        R = _rot_pair("R_IB", R_IB)[0]
        Rd = _rot_pair("R_d", R_d)[0]
        o0, o1, o2 = _vec3_f("omega_B", omega_B)
        c0, c1, _ = _vec3_f("r_oc_B", r_oc_B)
        dt = _scalar("dt", dt, positive=True)
        F_d = _scalar("F_d", F_d, nonneg=True)

        if type(self).rate_setpoint is GeometricAttitudeController.rate_setpoint:
            w0, w1, w2 = self._rate_setpoint_f(R, Rd)
        else:  # a subclass reshapes the rate setpoint (the SITL FC's rate override, yaw ff)
            w0, w1, w2 = (float(x) for x in self.rate_setpoint(R_IB, R_d))
        self.omega_d_B = np.array([w0, w1, w2])
        f0, f1, f2 = self._omega_dot_f.tolist()
        if self._omega_prev is not None:
            a = _lpf_alpha(self.params.d_cutoff_hz, dt)
            q0, q1, q2 = self._omega_prev.tolist()
            f0 += a * ((o0 - q0) / dt - f0)
            f1 += a * ((o1 - q1) / dt - f1)
            f2 += a * ((o2 - q2) / dt - f2)
            self._omega_dot_f = np.array([f0, f1, f2])
        self._omega_prev = np.array([o0, o1, o2])
        # eq. (24), D on measurement: ė_ω = ω̇_d − ω̇ ≈ −ω̇ between outer-loop updates.
        kp0, kp1, kp2 = self._k_p_f
        kd0, kd1, kd2 = self._k_d_f
        M0 = kp0 * (w0 - o0) - kd0 * f0
        M1 = kp1 * (w1 - o1) - kd1 * f1
        M2 = kp2 * (w2 - o2) - kd2 * f2
        if self.params.compensation:
            # eq. (25): ΔM = r_OC × F_d e₃, subtracted to cancel +r_OC × F e₃ of eq. (5).
            d0, d1 = c1 * F_d, -c0 * F_d
            self.delta_M_B = np.array([d0, d1, 0.0])
            M0, M1, M2 = M0 - d0, M1 - d1, M2 - 0.0
        else:
            self.delta_M_B = np.zeros(3)
        M = np.array([M0, M1, M2])
        if self._m_max is not None:
            np.clip(M, -self._m_max, self._m_max, out=M)
        return M


# --- stock PX4 ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Px4AttitudeParams:
    """PX4 defaults (docs/parameters.md): mc_att_control and mc_rate_control, normalised-torque gains."""

    att_p: Tuple3 = (6.5, 6.5, 2.8)  # MC_ROLL_P, MC_PITCH_P, MC_YAW_P [1/s]
    yaw_weight: float = 0.4  # MC_YAW_WEIGHT
    rate_max: Tuple3 = (math.radians(220.0), math.radians(220.0), math.radians(200.0))
    rate_p: Tuple3 = (0.15, 0.15, 0.2)  # MC_*RATE_P [1/(rad/s)]
    rate_i: Tuple3 = (0.2, 0.2, 0.1)  # MC_*RATE_I [1/rad]
    rate_d: Tuple3 = (0.003, 0.003, 0.0)  # MC_*RATE_D [1/(rad/s²)]
    rate_ff: Tuple3 = (0.0, 0.0, 0.0)  # MC_*RATE_FF
    int_lim: Tuple3 = (0.3, 0.3, 0.3)  # MC_RR_INT_LIM, MC_PR_INT_LIM, MC_YR_INT_LIM
    d_cutoff_hz: float = 30.0  # D-term low-pass: the SITL FC's IMU_DGYRO_CUTOFF
    # Full-scale torque per unit normalised torque [N·m]; None = max_torque_B(HexParams()).
    torque_scale_B: Tuple3 | None = None


class Px4AttitudeController:
    """Stock PX4 inner loop: quaternion attitude P → rate PID on normalised torque → N·m.

    ``r_oc_B`` and ``F_d`` are accepted for signature compatibility and ignored (stock firmware has
    no torque feed-forward); the rate integrator absorbs a static CoM torque slowly instead.
    Attributes after ``update``: ``omega_d_B``, ``torque_norm`` (before the N·m conversion),
    ``integrator`` (normalised), ``saturated`` (per axis)."""

    def __init__(self, params: Px4AttitudeParams | None = None) -> None:
        self.params = params or Px4AttitudeParams()
        p = self.params
        self._k_att = _yaw_scaled_gain(p.att_p, p.yaw_weight)
        self._rate_max = np.array(p.rate_max, dtype=float)
        self._kp = np.array(p.rate_p, dtype=float)
        self._ki = np.array(p.rate_i, dtype=float)
        self._kd = np.array(p.rate_d, dtype=float)
        self._kff = np.array(p.rate_ff, dtype=float)
        self._ilim = np.array(p.int_lim, dtype=float)
        self._scale = (
            max_torque_B() if p.torque_scale_B is None else np.array(p.torque_scale_B, dtype=float)
        )
        self.omega_d_B: Vec3 = np.zeros(3)
        self.torque_norm: Vec3 = np.zeros(3)
        self.saturated = np.zeros(3, dtype=bool)
        self.reset()

    def reset(self) -> None:
        """Zero the rate integrator and the D filter (PX4 does this while landed)."""
        self.integrator: Vec3 = np.zeros(3)
        self._omega_prev: Vec3 | None = None
        self._omega_dot_f: Vec3 = np.zeros(3)

    def rate_setpoint(self, R_IB: Mat3, R_d: Mat3) -> Vec3:
        """mc_att_control: q_e = q⁻¹ ⊗ q_sp, ω_d = K ⊙ 2·sign(q_e,w)·vec(q_e), limited per axis."""
        R_IB, R_d = _rot("R_IB", R_IB), _rot("R_d", R_d)
        R_sp = yaw_weighted_setpoint(R_IB, R_d, self.params.yaw_weight)
        q = rot_to_quat(R_IB)
        q_inv = np.array([q[0], -q[1], -q[2], -q[3]])
        q_e = quat_mul(q_inv, rot_to_quat(R_sp))
        e = 2.0 * q_e[1:] if q_e[0] >= 0.0 else -2.0 * q_e[1:]
        w_d = self._k_att * e
        np.clip(w_d, -self._rate_max, self._rate_max, out=w_d)
        return w_d

    def update(
        self, R_IB: Mat3, R_d: Mat3, omega_B: Vec3, dt: float, r_oc_B: Vec3, F_d: float
    ) -> Vec3:
        """One inner-loop step → M_B [N·m] in Σ_B (normalised torque × ``torque_scale_B``)."""
        R_IB = _rot("R_IB", R_IB)
        R_d = _rot("R_d", R_d)
        omega_B = _vec3("omega_B", omega_B)
        _vec3("r_oc_B", r_oc_B)  # validated, then ignored (stock PX4)
        dt = _scalar("dt", dt, positive=True)
        _scalar("F_d", F_d, nonneg=True)

        w_d = self.rate_setpoint(R_IB, R_d)
        self.omega_d_B = w_d
        e = w_d - omega_B
        if self._omega_prev is not None:
            a = _lpf_alpha(self.params.d_cutoff_hz, dt)
            self._omega_dot_f += a * ((omega_B - self._omega_prev) / dt - self._omega_dot_f)
        self._omega_prev = omega_B.copy()

        u = self._kp * e + self.integrator - self._kd * self._omega_dot_f + self._kff * w_d
        sat_hi = u > 1.0
        sat_lo = u < -1.0
        self.saturated = sat_hi | sat_lo
        np.clip(u, -1.0, 1.0, out=u)
        self.torque_norm = u

        # mc_rate_control integrator: reduced for large errors (factor 1 − (e/400°/s)²), frozen in
        # the direction of output saturation, clamped to the integrator limit.
        e_lim = math.radians(400.0)
        i_factor = np.clip(1.0 - (e / e_lim) ** 2, 0.0, 1.0)
        inc = i_factor * self._ki * e * dt
        inc[(sat_hi & (inc > 0.0)) | (sat_lo & (inc < 0.0))] = 0.0
        self.integrator = np.clip(self.integrator + inc, -self._ilim, self._ilim)
        return u * self._scale
