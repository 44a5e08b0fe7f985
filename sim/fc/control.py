"""The FC's position controller for its built-in modes (PX4 mc_pos_control, simplified).

The inner loop (attitude → rate → torque) is the core's :mod:`bridge.core.attitude_control`.
Frames: Σ_I NED, Σ_B FRD; quaternions (w, x, y, z), ``q_IB`` maps Σ_B → Σ_I.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.core.frames import rot_to_quat
from bridge.core.position_control import desired_rotation_f
from bridge.errors import InvalidInputError
from bridge.types import F64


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
    i.e. negative z) and yaw ψ [rad]. R_sp is eqs. (20)–(21) in PX4's Euler-yaw form
    (:func:`bridge.core.position_control.desired_rotation_f`), with PX4's two special cases: a
    thrust pointing down flips body x and y (the construction would yaw by π), a horizontal one
    takes body x = e₃."""
    tx, ty, tz = (float(c) for c in thr_I)
    mag = math.sqrt(tx * tx + ty * ty + tz * tz)
    zx, zy, zz = (-tx / mag, -ty / mag, -tz / mag) if mag > 1e-6 else (0.0, 0.0, 1.0)
    R: F64 | None = None
    if abs(zz) >= 1e-6:
        try:
            R = desired_rotation_f(zx, zy, zz, yaw, "euler")
        except InvalidInputError:  # |b_x| rounded just below its bound: horizontal after all
            R = None
    if R is None:
        bx, by, bz = zy, -zx, 0.0  # body_y = body_z × e₃ for body_x = e₃
        R = np.array([[0.0, bx, zx], [0.0, by, zy], [1.0, bz, zz]])
    elif zz < 0:
        R[:, :2] = -R[:, :2]
    return rot_to_quat(R), mag


class FcPositionController:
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
        # Plain floats per axis (the numpy version spent its time in call overhead).
        G = self.g
        v_sp = [float(c) for c in v_ff]
        v = [float(c) for c in v_I]
        if p_sp is not None:
            for i, (ps, pi, kp) in enumerate(zip(p_sp, p_I, (G.xy_p, G.xy_p, G.z_p), strict=True)):
                e = float(ps) - float(pi)
                if math.isfinite(e):
                    v_sp[i] += kp * e
        vxy = math.hypot(v_sp[0], v_sp[1])
        if vxy > G.xy_vel_max:
            k = G.xy_vel_max / vxy
            v_sp[0] *= k
            v_sp[1] *= k
        v_sp[2] = min(max(v_sp[2], -G.z_vel_max_up), G.z_vel_max_dn)
        e_v = [a - b for a, b in zip(v_sp, v, strict=True)]
        vp = self._v_prev
        if vp is None or dt <= 0:
            dv = [0.0, 0.0, 0.0]
        else:
            dv = [(a - b) / dt for a, b in zip(v, vp.tolist(), strict=True)]
        self._v_prev = np.array(v)
        kp3 = (G.xy_vel_p, G.xy_vel_p, G.z_vel_p)
        ki3 = (G.xy_vel_i, G.xy_vel_i, G.z_vel_i)
        kd3 = (G.xy_vel_d, G.xy_vel_d, G.z_vel_d)
        vi = self.vel_int.tolist()
        acc = [kp3[i] * e_v[i] + vi[i] - kd3[i] * dv[i] for i in range(3)]
        # Thrust vector in units of normalised thrust (PX4: hover thrust ↔ g).
        h = hover_thr
        tx, ty, tz = h * (acc[0] / g), h * (acc[1] / g), h * (acc[2] / g - 1.0)
        # Tilt limit, then thrust limits.
        up = min(max(-tz, G.thr_min), G.thr_max)
        hmax = up * math.tan(G.tilt_max)
        hn = math.hypot(tx, ty)
        saturated = hn > hmax
        if saturated:
            tx, ty = tx * (hmax / hn), ty * (hmax / hn)
        tz = -up
        mag = math.sqrt(tx * tx + ty * ty + tz * tz)
        if mag > G.thr_max:
            k = G.thr_max / mag
            tx, ty, tz = tx * k, ty * k, tz * k
        # Anti-windup: integrate only when not saturated.
        if not saturated:
            self.vel_int = np.array(
                [min(max(vi[i] + ki3[i] * e_v[i] * dt, -3.0), 3.0) for i in range(3)]
            )
        return attitude_from_thrust(np.array([tx, ty, tz]), yaw_sp)
