"""Target estimator: the ground robot carrying the cylinder, from mocap poses alone.

State (Σ_I NED): ``[p_x, p_y, p_z, v_x, v_y, v_z, ψ, r]`` — position [m], velocity [m/s], yaw ψ of
Σ_T [rad] and yaw rate r [rad/s]. Motion model: coordinated turn — the horizontal velocity turns at
the yaw rate (``v̇_xy = r J v_xy``, J the +90° rotation about NED z), ``v_z`` and ``r`` constant,
driven by white acceleration / yaw-acceleration noise. A wheeled carrier turns its velocity with its
body, so r sharpens the velocity on curves without assuming the mocap asset's x axis is aligned
with the direction of travel. On a straight line it is the constant-velocity model.

Measurements: position and yaw of the rigid body (roll and pitch of Σ_T are kept from the last
pose, not filtered: the carrier drives on a floor). Each pose is fused at its capture time on the
NUC clock; :meth:`TargetEstimator.state_at` predicts to 'now'. Poses older than the newest fused one
are rejected (one stream, so out of order means a clock or transport fault).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bridge.core.estimator import FusionResult, Reject, SampleRejected, check_pose
from bridge.core.frames import euler_zyx, quat_from_euler_zyx, quat_to_rot, wrap_pi
from bridge.errors import InvalidInputError
from bridge.types import RigidBodyPose

F64 = NDArray[np.float64]

_H_IDX = np.array([0, 1, 2, 6])


@dataclass(frozen=True)
class TargetEstimatorConfig:
    """Noise model (estimates for a TurtleBot-class carrier, PARAMS.md) and timing."""

    # Smaller densities smooth more but lag a start/stop; these keep the velocity noise ~10 mm/s at
    # 120 Hz and the lag after a 0.5 m/s² start below ~40 mm/s.
    acc_density_xy: float = 0.15  # [m/s²/√Hz] horizontal white acceleration
    acc_density_z: float = 0.05  # [m/s²/√Hz] the floor is flat
    yaw_acc_density: float = 0.4  # [rad/s²/√Hz]
    mocap_pos_std_m: float = 1.0e-3  # OptiTrack + pivot calibration (estimate)
    mocap_yaw_std_rad: float = math.radians(0.1)
    init_vel_std: float = 0.5  # [m/s]
    init_yaw_rate_std: float = 1.0  # [rad/s]
    max_step_s: float = 0.02
    stale_after_s: float = 0.25  # no pose for this long: stale (PX4 COM_OF_LOSS_T is 1 s)
    gate_nis: float = 200.0  # 4-dof NIS gate (χ²₄ 99.9 % is 18.5, loose)
    reset_after_gated: int = 10

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if not (math.isfinite(v) and v > 0):
                raise InvalidInputError(f"TargetEstimatorConfig.{k} must be > 0, got {v!r}")


class TargetState(NamedTuple):
    """Target estimate at one time: NED position/velocity, yaw [rad], yaw rate [rad/s], and the
    attitude q_IT (w, x, y, z) with the filtered yaw."""

    p_I: F64
    v_I: F64
    yaw: float
    yaw_rate: float
    q_IT: F64


class TargetEstimator:
    """EKF on mocap poses of the target (see the module docstring). Pure: time is an argument."""

    def __init__(self, config: TargetEstimatorConfig | None = None) -> None:
        self.cfg = config or TargetEstimatorConfig()
        self.rejections: Counter[Reject] = Counter()
        self.fused = 0
        self.resets = 0
        self._x: F64 | None = None
        self._P = np.zeros((8, 8))
        self._t = math.nan
        self._roll_pitch = (0.0, 0.0)
        self._gated_in_row = 0

    @property
    def initialised(self) -> bool:
        return self._x is not None

    @property
    def t_last(self) -> float:
        """Capture time of the newest fused pose [s] (NaN before the first one)."""
        return self._t

    def reset(self) -> None:
        """Forget the state (rejection counters are kept)."""
        self._x = None
        self._t = math.nan
        self._gated_in_row = 0
        self.resets += 1

    def stale(self, t_now: float) -> bool:
        """True before the first pose or when the newest one is older than ``stale_after_s``."""
        return self._x is None or not (t_now - self._t <= self.cfg.stale_after_s)

    def update_rigid_body(self, pose: RigidBodyPose) -> FusionResult:
        if not pose.tracking_valid:
            return self._reject(Reject.TRACKING_LOST)
        return self.update_pose(pose.p_I, pose.q_IB, pose.stamp.t_local)

    def update_pose(
        self,
        p_I: ArrayLike,
        q_IT: ArrayLike,
        t_local: float,
        *,
        pos_std_m: float | None = None,
        yaw_std_rad: float | None = None,
    ) -> FusionResult:
        """Fuse the target's mocap pose (NED position [m], attitude (w, x, y, z)) captured at
        ``t_local`` on the NUC clock."""
        t = float(t_local)
        chk = check_pose(p_I, q_IT, t)
        if isinstance(chk, Reject):
            return self._reject(chk)
        p, q = chk
        sp = self.cfg.mocap_pos_std_m if pos_std_m is None else float(pos_std_m)
        sy = self.cfg.mocap_yaw_std_rad if yaw_std_rad is None else float(yaw_std_rad)
        if not (math.isfinite(sp) and math.isfinite(sy) and sp > 0 and sy > 0):
            return self._reject(Reject.NON_FINITE)
        phi, theta, psi = euler_zyx(quat_to_rot(q))
        rdiag = np.array([sp * sp, sp * sp, sp * sp, sy * sy])
        if self._x is None:
            self._initialise(t, p, psi, rdiag, (phi, theta))
            return FusionResult(True)
        if t == self._t:
            return self._reject(Reject.DUPLICATE)
        if t < self._t:
            return self._reject(Reject.TIME_BACKWARDS)
        x, P = self._predict(self._x, self._P, t - self._t, with_cov=True)
        r = np.array([p[0] - x[0], p[1] - x[1], p[2] - x[2], wrap_pi(psi - x[6])])
        PHt = P[:, _H_IDX]
        S = PHt[_H_IDX, :] + np.diag(rdiag)
        nis = float(r @ np.linalg.solve(S, r))
        if nis > self.cfg.gate_nis:
            self._gated_in_row += 1
            if self._gated_in_row >= self.cfg.reset_after_gated:
                self.resets += 1
                self._initialise(t, p, psi, rdiag, (phi, theta))
                return FusionResult(True, nis=nis)
            return self._reject(Reject.INNOVATION_GATE, nis)
        self._gated_in_row = 0
        K = np.linalg.solve(S, PHt.T).T
        IKH = np.eye(8)
        IKH[:, _H_IDX] -= K
        P = IKH @ P @ IKH.T + (K * rdiag) @ K.T  # Joseph form: stays symmetric PSD
        x = x + K @ r
        x[6] = wrap_pi(float(x[6]))
        self._x, self._P, self._t = x, 0.5 * (P + P.T), t
        self._roll_pitch = (phi, theta)
        self.fused += 1
        return FusionResult(True, nis=nis)

    def state_at(self, t: float) -> TargetState:
        """Prediction at NUC time ``t`` [s], which must not precede the newest capture time
        (raises :class:`SampleRejected` then, and before the first pose)."""
        if self._x is None:
            raise SampleRejected(Reject.NOT_INITIALISED)
        if not math.isfinite(t):
            raise SampleRejected(Reject.NON_FINITE, f"t = {t!r}")
        if t < self._t:
            raise SampleRejected(Reject.TOO_OLD, f"t = {t} < {self._t}")
        x, _ = self._predict(self._x, self._P, t - self._t, with_cov=False)
        yaw = wrap_pi(float(x[6]))
        q = quat_from_euler_zyx(self._roll_pitch[0], self._roll_pitch[1], yaw)
        return TargetState(x[0:3].copy(), x[3:6].copy(), yaw, float(x[7]), q)

    def covariance(self) -> F64:
        if self._x is None:
            raise SampleRejected(Reject.NOT_INITIALISED)
        return self._P.copy()

    # --- internals ----------------------------------------------------------------------------

    def _reject(self, reason: Reject, nis: float = math.nan) -> FusionResult:
        self.rejections[reason] += 1
        return FusionResult(False, reason, nis)

    def _initialise(self, t: float, p: F64, psi: float, rdiag: F64,
                    rp: tuple[float, float]) -> None:
        c = self.cfg
        self._x = np.array([p[0], p[1], p[2], 0.0, 0.0, 0.0, psi, 0.0])
        self._P = np.diag([rdiag[0], rdiag[1], rdiag[2], c.init_vel_std**2, c.init_vel_std**2,
                           c.init_vel_std**2, rdiag[3], c.init_yaw_rate_std**2])
        self._t = t
        self._roll_pitch = rp
        self._gated_in_row = 0

    def _predict(self, x: F64, P: F64, dt_total: float, *, with_cov: bool) -> tuple[F64, F64]:
        c = self.cfg
        x = x.copy()
        while dt_total > 1e-12:
            dt = min(dt_total, c.max_step_s)
            dt_total -= dt
            r = float(x[7])
            cs, sn = math.cos(r * dt), math.sin(r * dt)
            vx, vy = float(x[3]), float(x[4])
            vx1, vy1 = cs * vx - sn * vy, sn * vx + cs * vy
            if with_cov:
                F = np.eye(8)
                # p' = p + dt (v + v')/2, v' = Rot(r dt) v; ∂v'/∂r = dt J v'.
                F[0, 3], F[0, 4] = 0.5 * dt * (1 + cs), -0.5 * dt * sn
                F[1, 3], F[1, 4] = 0.5 * dt * sn, 0.5 * dt * (1 + cs)
                F[3, 3], F[3, 4], F[4, 3], F[4, 4] = cs, -sn, sn, cs
                F[3, 7], F[4, 7] = -dt * vy1, dt * vx1
                F[0, 7], F[1, 7] = -0.5 * dt * dt * vy1, 0.5 * dt * dt * vx1
                F[2, 5] = dt
                F[6, 7] = dt
                P = F @ P @ F.T
                for a, b, qd in ((0, 3, c.acc_density_xy**2), (1, 4, c.acc_density_xy**2),
                                 (2, 5, c.acc_density_z**2), (6, 7, c.yaw_acc_density**2)):
                    P[a, a] += qd * dt**3 / 3.0
                    P[a, b] += qd * dt**2 / 2.0
                    P[b, a] += qd * dt**2 / 2.0
                    P[b, b] += qd * dt
            x[0] += 0.5 * dt * (vx + vx1)
            x[1] += 0.5 * dt * (vy + vy1)
            x[2] += dt * x[5]
            x[3], x[4] = vx1, vy1
            x[6] += r * dt
        return x, P
