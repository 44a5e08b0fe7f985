"""The FC's position controller for its built-in modes (PX4 mc_pos_control, simplified).

The inner loop (attitude → rate → torque) is the core's :mod:`bridge.core.attitude_control`.
Frames: Σ_I NED, Σ_B FRD; quaternions (w, x, y, z), ``q_IB`` maps Σ_B → Σ_I.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bridge.core.frames import E3, rot_to_quat

F64 = NDArray[np.float64]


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
