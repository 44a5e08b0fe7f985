"""The FC's own control laws: PX4-like attitude P, rate PID (``px4``) or rate PD + ΔM
(``px4-com``, paper eqs. 22–25), and a PX4-like position controller for the built-in modes.

Frames: Σ_I NED, Σ_B FRD; quaternions (w, x, y, z), ``q_IB`` maps Σ_B → Σ_I. Rate controllers
output torques in N m: PX4's gains are unitless (normalised torque), so they are multiplied by
the airframe's torque scale (:meth:`sim.fc.mixer.HexMixer.torque_scale`) as PX4's control
allocation effectively does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bridge.core.frames import E3, quat_conj, quat_mul, quat_to_rot, rot_to_quat

F64 = NDArray[np.float64]


def _quat_between(a: F64, b: F64) -> F64:
    """Shortest rotation (w, x, y, z) taking unit vector a onto unit vector b."""
    c = float(np.dot(a, b))
    axis = np.cross(a, b)
    if c < -1.0 + 1e-9:
        # 180°: any axis orthogonal to a.
        ortho = np.cross(a, np.array([1.0, 0.0, 0.0]))
        if np.linalg.norm(ortho) < 1e-6:
            ortho = np.cross(a, np.array([0.0, 1.0, 0.0]))
        ortho /= np.linalg.norm(ortho)
        return np.array([0.0, *ortho])
    q = np.array([1.0 + c, axis[0], axis[1], axis[2]])
    return np.asarray(q / np.linalg.norm(q), dtype=float)


@dataclass
class AttitudeGains:
    roll_p: float = 6.5  # MC_ROLL_P
    pitch_p: float = 6.5  # MC_PITCH_P
    yaw_p: float = 2.8  # MC_YAW_P
    yaw_weight: float = 0.4  # MC_YAW_WEIGHT
    max_rate: tuple[float, float, float] = (
        math.radians(220.0),
        math.radians(220.0),
        math.radians(200.0),
    )  # MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX


def attitude_rate_sp(q_IB: F64, q_sp: F64, gains: AttitudeGains, yawspeed_ff: float = 0.0) -> F64:
    """PX4 mc_att_control: rate setpoint ω_d [rad/s] in Σ_B. Tilt is corrected first (reduced
    attitude), yaw with MC_YAW_WEIGHT, error 2·imag(q⁻¹ q_d) — i.e. ω_d = −K_p e_R (eq. 23 with
    the sign erratum)."""
    R = quat_to_rot(q_IB)
    Rd = quat_to_rot(q_sp)
    e_z, e_z_d = R[:, 2], Rd[:, 2]
    qd = q_sp / np.linalg.norm(q_sp)
    q_red = quat_mul(_quat_between(e_z, e_z_d), q_IB)
    if abs(q_red[1]) > 1 - 1e-5 or abs(q_red[2]) > 1 - 1e-5:
        q_red = qd
    q_mix = quat_mul(quat_conj(q_red), qd)
    if q_mix[0] < 0:
        q_mix = -q_mix
    w = min(1.0, max(-1.0, float(q_mix[0])))
    z = min(1.0, max(-1.0, float(q_mix[3])))
    yw = gains.yaw_weight
    qd = quat_mul(
        q_red, np.array([math.cos(yw * math.acos(w)), 0.0, 0.0, math.sin(yw * math.asin(z))])
    )
    qe = quat_mul(quat_conj(q_IB), qd)
    if qe[0] < 0:
        qe = -qe
    eq = 2.0 * qe[1:]
    k = np.array([gains.roll_p, gains.pitch_p, gains.yaw_p])
    rate = eq * k
    if yawspeed_ff != 0.0:
        rate = rate + R.T @ E3 * yawspeed_ff
    lim = np.asarray(gains.max_rate)
    return np.asarray(np.clip(rate, -lim, lim), dtype=float)


@dataclass
class RateGains:
    p: tuple[float, float, float] = (0.15, 0.15, 0.2)  # MC_*RATE_P
    i: tuple[float, float, float] = (0.2, 0.2, 0.1)  # MC_*RATE_I
    d: tuple[float, float, float] = (0.003, 0.003, 0.0)  # MC_*RATE_D
    i_lim: tuple[float, float, float] = (0.3, 0.3, 0.3)  # MC_*R_INT_LIM
    d_cutoff_hz: float = 30.0  # MC_DTERM_CUTOFF


class RatePID:
    """``px4`` profile: PX4 mc_rate_control. Torque [N m] = scale ⊙ (P e + I ∫e − D ω̇_f)."""

    def __init__(self, gains: RateGains, torque_scale: F64) -> None:
        self.g = gains
        self.scale = np.asarray(torque_scale, dtype=float)
        self.integral = np.zeros(3)
        self._omega_prev: F64 | None = None
        self._domega = np.zeros(3)

    def reset(self) -> None:
        self.integral[:] = 0.0
        self._omega_prev = None
        self._domega[:] = 0.0

    def update(self, rate_sp: F64, omega_B: F64, dt: float, integrate: bool = True) -> F64:
        e = rate_sp - omega_B
        if self._omega_prev is not None and dt > 0:
            raw = (omega_B - self._omega_prev) / dt
            a = dt / (dt + 1.0 / (2 * math.pi * self.g.d_cutoff_hz))
            self._domega += a * (raw - self._domega)
        self._omega_prev = omega_B.copy()
        Kp, Ki, Kd = (np.asarray(x) for x in (self.g.p, self.g.i, self.g.d))
        if integrate:
            # PX4 shrinks the integration for large errors (400 °/s gives zero).
            i_factor = np.clip(1.0 - (e / math.radians(400.0)) ** 2, 0.0, 1.0)
            lim = np.asarray(self.g.i_lim)
            self.integral = np.clip(self.integral + i_factor * Ki * e * dt, -lim, lim)
        tau = Kp * e + self.integral - Kd * self._domega
        return np.asarray(self.scale * tau, dtype=float)


class RatePDCom:
    """``px4-com`` profile, paper eqs. (24)–(25): M_d = K_p e_ω + K_d ė_ω − ΔM,
    ΔM = r_OC^B × F_d e₃ [N m] with F_d [N] the commanded collective thrust."""

    def __init__(self, gains: RateGains, torque_scale: F64) -> None:
        self.g = gains
        self.scale = np.asarray(torque_scale, dtype=float)
        self._e_prev: F64 | None = None
        self._de = np.zeros(3)

    def reset(self) -> None:
        self._e_prev = None
        self._de[:] = 0.0

    def update(self, rate_sp: F64, omega_B: F64, dt: float, r_oc_B: F64, F_d: float) -> F64:
        e = rate_sp - omega_B
        if self._e_prev is not None and dt > 0:
            raw = (e - self._e_prev) / dt
            a = dt / (dt + 1.0 / (2 * math.pi * self.g.d_cutoff_hz))
            self._de += a * (raw - self._de)
        self._e_prev = e.copy()
        P, D = np.asarray(self.g.p), np.asarray(self.g.d)
        dM = np.cross(r_oc_B, F_d * E3)  # eq. (25)
        return np.asarray(self.scale * (P * e + D * self._de) - dM, dtype=float)  # eq. (24)


@dataclass
class PosGains:
    xy_p: float = 0.95  # MPC_XY_P
    z_p: float = 1.0  # MPC_Z_P
    xy_vel_p: float = 1.8  # MPC_XY_VEL_P_ACC
    xy_vel_i: float = 0.4  # MPC_XY_VEL_I_ACC
    xy_vel_d: float = 0.2  # MPC_XY_VEL_D_ACC
    z_vel_p: float = 4.0  # MPC_Z_VEL_P_ACC
    z_vel_i: float = 2.0  # MPC_Z_VEL_I_ACC
    z_vel_d: float = 0.0  # MPC_Z_VEL_D_ACC
    xy_vel_max: float = 2.0  # MPC_XY_VEL_MAX (lowered for indoor flight)
    z_vel_max_up: float = 1.5  # MPC_Z_VEL_MAX_UP
    z_vel_max_dn: float = 1.0  # MPC_Z_VEL_MAX_DN
    tilt_max: float = math.radians(35.0)  # MPC_TILTMAX_AIR
    thr_min: float = 0.05  # MPC_THR_MIN
    thr_max: float = 1.0  # MPC_THR_MAX


def attitude_from_thrust(thr_I: F64, yaw: float) -> tuple[F64, float]:
    """PX4 bodyzToAttitude: (q_sp, collective thrust) from the NED thrust vector (pointing up,
    i.e. negative z) and yaw ψ [rad]."""
    mag = float(np.linalg.norm(thr_I))
    body_z = -thr_I / mag if mag > 1e-6 else E3.copy()
    y_c = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    body_x = np.cross(y_c, body_z)
    if body_z[2] < 0:
        body_x = -body_x
    if abs(body_z[2]) < 1e-6:
        body_x = np.array([0.0, 0.0, 1.0])
    body_x /= np.linalg.norm(body_x)
    body_y = np.cross(body_z, body_x)
    R = np.column_stack([body_x, body_y, body_z])
    return rot_to_quat(R), mag


class PositionController:
    """PX4 mc_pos_control, simplified: P on position, PID on velocity → acceleration → thrust
    vector with hover thrust → attitude setpoint. NED."""

    def __init__(self, gains: PosGains | None = None) -> None:
        self.g = gains or PosGains()
        self.vel_int = np.zeros(3)
        self._v_prev: F64 | None = None

    def reset(self) -> None:
        self.vel_int[:] = 0.0
        self._v_prev = None

    def update(
        self,
        p_I: F64,
        v_I: F64,
        p_sp: F64 | None,
        v_ff: F64,
        yaw_sp: float,
        hover_thr: float,
        dt: float,
        g: float = 9.80665,
    ) -> tuple[F64, float]:
        """(q_sp, normalised collective thrust). ``p_sp`` None → velocity control on ``v_ff``;
        NaN components of p_sp mean "velocity only" on that axis."""
        G = self.g
        v_sp = np.array(v_ff, dtype=float)
        if p_sp is not None:
            e_p = p_sp - p_I
            kp = np.array([G.xy_p, G.xy_p, G.z_p])
            mask = np.isfinite(e_p)
            v_sp = np.where(mask, v_sp + kp * np.where(mask, e_p, 0.0), v_sp)
        vxy = float(np.hypot(v_sp[0], v_sp[1]))
        if vxy > G.xy_vel_max:
            v_sp[:2] *= G.xy_vel_max / vxy
        v_sp[2] = min(max(v_sp[2], -G.z_vel_max_up), G.z_vel_max_dn)
        e_v = v_sp - v_I
        dv = np.zeros(3) if self._v_prev is None or dt <= 0 else (v_I - self._v_prev) / dt
        self._v_prev = v_I.copy()
        kp = np.array([G.xy_vel_p, G.xy_vel_p, G.z_vel_p])
        ki = np.array([G.xy_vel_i, G.xy_vel_i, G.z_vel_i])
        kd = np.array([G.xy_vel_d, G.xy_vel_d, G.z_vel_d])
        acc = kp * e_v + self.vel_int - kd * dv
        # Thrust vector in units of normalised thrust (PX4: hover thrust ↔ g).
        thr = hover_thr * (acc / g - E3)
        # Tilt limit, then thrust limits.
        up = -thr[2]
        up = min(max(up, G.thr_min), G.thr_max)
        horiz = thr[:2]
        hmax = up * math.tan(G.tilt_max)
        hn = float(np.linalg.norm(horiz))
        saturated = hn > hmax
        if saturated:
            horiz = horiz * (hmax / hn)
        thr = np.array([horiz[0], horiz[1], -up])
        mag = float(np.linalg.norm(thr))
        if mag > G.thr_max:
            thr *= G.thr_max / mag
        # Anti-windup: integrate only when not saturated.
        if not saturated:
            self.vel_int += ki * e_v * dt
            self.vel_int = np.clip(self.vel_int, -3.0, 3.0)
        return attitude_from_thrust(thr, yaw_sp)
