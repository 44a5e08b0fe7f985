"""The FC's own sensors and estimate: IMU noise model, attitude filter, EKF2-like vision fusion.

The flight controller never sees the world's position: its local position is the forwarded
``VISION_POSITION_ESTIMATE`` / ``ODOMETRY`` fused with its accelerometer, as EKF2 does indoors.
Without vision it dead-reckons, and after ``EKF2_NOAID_TOUT`` the position is invalid.
Frames: Σ_I NED, Σ_B FRD, quaternions (w, x, y, z).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from bridge.core.frames import euler_zyx, quat_to_rot, rot_to_quat, rot_zyx, wrap_pi
from bridge.types import F64


@dataclass(frozen=True)
class ImuNoise:
    """Pixhawk 4 BMI055 densities (docs/parameters.md, IMU) and PX4 Gazebo random walks."""

    gyro_nd: float = math.radians(0.014)  # [rad/s/√Hz] BMI055
    accel_nd: float = 150e-6 * 9.80665  # [m/s²/√Hz] BMI055 150 µg/√Hz
    gyro_rw: float = 3.9e-5  # [rad/s²/√Hz] Gazebo iris model
    accel_rw: float = 6e-3  # [m/s³/√Hz] Gazebo iris model
    gyro_bias0: float = math.radians(0.1)  # [rad/s] turn-on bias σ (estimate)
    accel_bias0: float = 0.05  # [m/s²] turn-on bias σ (estimate)


_EYE = np.eye(3)


def _exp_so3(w: tuple[float, float, float]) -> F64:
    """Rodrigues (as :func:`bridge.core.frames.exp_so3`), on plain floats."""
    x, y, z = w
    th2 = x * x + y * y + z * z
    if th2 < 1e-18:
        a, b = 1.0, 0.5
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    return np.array(
        [
            [1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
            [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
            [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)],
        ]
    )


class ImuModel:
    """Gyro/accel = truth + bias (random walk) + white noise, sampled every step."""

    def __init__(self, rng: np.random.Generator, noise: ImuNoise | None = None) -> None:
        self.n = noise or ImuNoise()
        self.rng = rng
        self.gyro_bias = rng.normal(0.0, self.n.gyro_bias0, 3)
        self.accel_bias = rng.normal(0.0, self.n.accel_bias0, 3)

    def sample(self, omega_B: F64, acc_B: F64, dt: float) -> tuple[F64, F64]:
        dt = max(dt, 1e-4)
        sq = math.sqrt(dt)
        n = self.n
        # One draw of 12 standard normals: the same stream (and values) as four normal() calls
        # of 3 (random walks, then white noise), at a quarter of the call overhead.
        z = self.rng.standard_normal(12)
        self.gyro_bias += (n.gyro_rw * sq) * z[0:3]
        self.accel_bias += (n.accel_rw * sq) * z[3:6]
        gyro = omega_B + self.gyro_bias + (n.gyro_nd / sq) * z[6:9]
        acc = acc_B + self.accel_bias + (n.accel_nd / sq) * z[9:12]
        return gyro, acc


class AttitudeFilter:
    """Gyro integration with tilt and yaw corrections.

    Tilt: a multirotor's accelerometer alone cannot observe tilt (without drag the specific
    force always points along −z_B), EKF2 gets it from the vision-aided velocity. This filter
    does not re-derive that estimator: it pulls its tilt toward the world's tilt (``up_ref_B``)
    with the bandwidth such an aided filter has, so tilt errors stay small and correlated, as on
    the vehicle. Without a reference it falls back to the accelerometer (valid near 1 g at rest).
    Yaw: only from the forwarded vision yaw (EKF2_EV_CTRL yaw, magnetometer off); without
    vision it drifts with the gyro bias.
    """

    def __init__(self, q0_IB: F64, k_tilt: float = 1.0, k_yaw: float = 1.0) -> None:
        self.R = quat_to_rot(q0_IB)
        self.k_tilt = k_tilt
        self.k_yaw = k_yaw
        self.gyro_bias = np.zeros(3)

    @property
    def q_IB(self) -> F64:
        return rot_to_quat(self.R)

    def update(
        self, gyro_B: F64, acc_B: F64, dt: float, g: float = 9.80665, up_ref_B: F64 | None = None
    ) -> None:
        R = self.R
        # up_pred = Rᵀ (−e3): minus the last row of R
        _, _, (r20, r21, r22) = R.tolist()
        ux, uy, uz = -r20, -r21, -r22
        cx = cy = cz = 0.0
        a: list[float] | None = None
        if up_ref_B is not None:
            a = [float(c) for c in up_ref_B]
        else:
            na = float(np.linalg.norm(acc_B))
            if abs(na - g) < 0.15 * g:
                # The accelerometer measures specific force: "up" when not accelerating.
                a = [float(c) / na for c in acc_B]
        if a is not None:  # k · (a × up_pred)
            k = self.k_tilt
            cx = k * (a[1] * uz - a[2] * uy)
            cy = k * (a[2] * ux - a[0] * uz)
            cz = k * (a[0] * uy - a[1] * ux)
        wx, wy, wz = (gyro_B - self.gyro_bias).tolist()
        R1 = R @ _exp_so3(((wx + cx) * dt, (wy + cy) * dt, (wz + cz) * dt))
        # Back onto SO(3): one Newton step of the polar decomposition, R (3 I − RᵀR) / 2 — the
        # nearest rotation (what u vᵀ of the SVD gives) to rounding, for R this close to one.
        self.R = R1 @ (1.5 * _EYE - 0.5 * (R1.T @ R1))

    def correct_yaw(self, yaw_meas: float, dt_gain: float) -> None:
        phi, theta, psi = euler_zyx(self.R)
        dpsi = wrap_pi(yaw_meas - psi)
        k = min(1.0, self.k_yaw * dt_gain)
        self.R = rot_zyx(phi, theta, psi + k * dpsi)

    def reset_yaw(self, yaw: float) -> None:
        phi, theta, _ = euler_zyx(self.R)
        self.R = rot_zyx(phi, theta, yaw)


class VisionPositionEstimator:
    """Per-axis (p, v, accelerometer bias) Kalman filter, predicted with the IMU, corrected by
    delayed vision positions (and velocities from ODOMETRY). EKF2-like validity flags."""

    def __init__(
        self,
        acc_noise: float = 0.35,  # EKF2_ACC_NOISE [m/s²]
        ev_delay_s: float = 0.0,  # EKF2_EV_DELAY
        noaid_timeout_s: float = 5.0,  # EKF2_NOAID_TOUT
        dead_reckon_after_s: float = 0.2,
        bias_noise: float = 3e-3,  # EKF2_ACC_B_NOISE [m/s³]
    ) -> None:
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.b = np.zeros(3)  # accelerometer bias as seen in Σ_I [m/s²]
        self.P = np.array([np.diag([100.0, 10.0, 0.01]) for _ in range(3)])
        self.acc_noise = acc_noise
        self.bias_noise = bias_noise
        self.ev_delay_s = ev_delay_s
        self.noaid_timeout_s = noaid_timeout_s
        self.dead_reckon_after_s = dead_reckon_after_s
        self.t_last_aid: float | None = None
        self.initialised = False
        self.reset_counter = 0
        self.hist: deque[tuple[float, F64, F64]] = deque(maxlen=400)
        self._FQ: tuple[float, F64, F64, F64] | None = None
        self.t = 0.0

    def predict(self, t: float, a_I: F64, dt: float) -> None:
        self.t = t
        if not self.initialised:
            return
        a = a_I - self.b
        self.p = self.p + self.v * dt + 0.5 * a * dt * dt
        self.v = self.v + a * dt
        if self._FQ is None or self._FQ[0] != dt:  # the FC steps at a fixed rate: cache F, Q
            F = np.array([[1.0, dt, -0.5 * dt * dt], [0.0, 1.0, -dt], [0.0, 0.0, 1.0]])
            q = self.acc_noise**2
            Q = np.zeros((3, 3))
            Q[:2, :2] = q * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt * dt]])
            Q[2, 2] = self.bias_noise**2 * dt
            self._FQ = (dt, F, F.T.copy(), Q)
        _, F, Ft, Q = self._FQ
        self.P = F @ self.P @ Ft + Q  # the three axes at once (P is (3, 3, 3))
        self.hist.append((t, self.p.copy(), self.v.copy()))

    def _state_at(self, t: float) -> tuple[F64, F64]:
        for th, ph, vh in reversed(self.hist):
            if th <= t:
                return ph, vh
        return self.p, self.v

    def _update(self, i: int, row: int, y: float, R: float, gate: bool) -> None:
        Pi = self.P[i]
        S = Pi[row, row] + R
        if gate and y * y > 25.0 * S:  # 5σ innovation gate
            return
        K = Pi[:, row] / S
        self.p[i] += K[0] * y
        self.v[i] += K[1] * y
        self.b[i] += K[2] * y
        self.P[i] = Pi - np.outer(K, Pi[row, :])

    def fuse_position(
        self, t: float, p_meas: F64, sigma: float, v_meas: F64 | None = None, sigma_v: float = 0.1
    ) -> None:
        """Vision sample arriving at FC time ``t`` (measured at t − ``ev_delay_s``)."""
        if not np.all(np.isfinite(p_meas)):
            return
        if not self.initialised or (
            self.t_last_aid is not None and t - self.t_last_aid > self.noaid_timeout_s
        ):
            # (Re)initialise on the first sample / after the aiding was lost, as EKF2 resets.
            self.p = np.array(p_meas, dtype=float)
            self.v = np.zeros(3) if v_meas is None else np.array(v_meas, dtype=float)
            keep_b = self.initialised
            if not keep_b:
                self.b = np.zeros(3)
            self.P = np.array([np.diag([sigma**2, 1.0, 0.01]) for _ in range(3)])
            self.initialised = True
            self.reset_counter += 1
            self.hist.clear()
            self.t_last_aid = t
            return
        p_then, v_then = self._state_at(t - self.ev_delay_s)
        for i in range(3):
            self._update(i, 0, float(p_meas[i] - p_then[i]), sigma**2, True)
        if v_meas is not None and np.all(np.isfinite(v_meas)):
            for i in range(3):
                self._update(i, 1, float(v_meas[i] - v_then[i]), sigma_v**2, True)
        self.t_last_aid = t

    def aiding_age(self, t: float) -> float:
        return math.inf if self.t_last_aid is None else t - self.t_last_aid

    def valid(self, t: float) -> bool:
        return self.initialised and self.aiding_age(t) <= self.noaid_timeout_s

    def dead_reckoning(self, t: float) -> bool:
        return self.valid(t) and self.aiding_age(t) > self.dead_reckon_after_s
