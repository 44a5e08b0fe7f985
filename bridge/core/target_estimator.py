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
from typing import NamedTuple, TypeGuard

import numpy as np
from numpy.typing import ArrayLike

from bridge.core import kernels
from bridge.core.estimator import FusionResult, Reject, SampleRejected, check_pose
from bridge.core.frames import quat_from_euler_zyx, wrap_pi
from bridge.core.linalg import inv_small
from bridge.errors import InvalidInputError
from bridge.types import F64, RigidBodyPose

_H_IDX = np.array([0, 1, 2, 6])
_TAKE_PHT = np.arange(8)[:, None] * 8 + _H_IDX[None, :]  # flat indices of P[:, _H_IDX]
_TAKE_HPHT = _H_IDX[:, None] * 8 + _H_IDX[None, :]  # of P[_H_IDX][:, _H_IDX]
# Entries of F that differ from I (row, col), in the order _predict writes them.
_F_ROWS = np.array([0, 0, 1, 1, 3, 3, 4, 4, 3, 4, 0, 1, 2, 6])
_F_COLS = np.array([3, 4, 3, 4, 3, 4, 3, 4, 7, 7, 7, 7, 5, 7])
_F_FLAT = _F_ROWS * 8 + _F_COLS  # flat indices: F.put is one cheap call
# Process-noise entries (a, a), (a, b), (b, a), (b, b) of the four white-noise pairs, flat.
_Q_PAIRS = ((0, 3), (1, 4), (2, 5), (6, 7))
_Q_FLAT = np.array([i * 8 + j for a, b in _Q_PAIRS for i, j in ((a, a), (a, b), (b, a), (b, b))])


def _euler_of_quat(q: F64) -> tuple[float, float, float]:
    """euler_zyx(quat_to_rot(q)) from the (unit) quaternion directly, in floats."""
    w, x, y, z = q.tolist()
    n = w * w + x * x + y * y + z * z
    w, x, y, z = (c / math.sqrt(n) for c in (w, x, y, z))
    theta = -math.asin(max(-1.0, min(1.0, 2 * (x * z - w * y))))
    phi = math.atan2(2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
    psi = math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))
    return phi, theta, psi


_F64 = np.dtype(np.float64)


def _kernel_vec_ok(a: object) -> TypeGuard[F64]:
    """A C-contiguous 1-D float64 array: the compiled update's argument type (another takes the
    general path; numba would otherwise compile a variant). Its length is the kernel's to check."""
    return type(a) is np.ndarray and a.dtype == _F64 and a.ndim == 1 and a.flags.c_contiguous


@dataclass(frozen=True)
class TargetEstimatorConfig:
    """Noise model (estimates for a TurtleBot-class carrier, docs/parameters.md) and timing."""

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
        c = self.cfg
        self._F = np.eye(8)  # work buffer of _predict (only its off-identity entries change)
        self._qd = (
            c.acc_density_xy**2,
            c.acc_density_xy**2,
            c.acc_density_z**2,
            c.yaw_acc_density**2,
        )
        self._q_dt = math.nan
        self._qd_arr = np.array(self._qd)
        sp, sy = (
            c.mocap_pos_std_m,
            c.mocap_yaw_std_rad,
        )  # the default rdiag, as update_pose forms it
        self._rdiag = np.array([sp * sp, sp * sp, sp * sp, sy * sy])
        self._q_mat = np.zeros((8, 8))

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
        if (
            kernels.ENABLED
            and self._x is not None
            and pos_std_m is None
            and yaw_std_rad is None
            and _kernel_vec_ok(p_I)
            and _kernel_vec_ok(q_IT)
        ):
            # checks, angles, prediction and update in one compiled call; a pose that fails a
            # check or the gate takes the path below (same arithmetic), which says why
            ok, nis, x, P, phi, theta = kernels.target_pose_fuse(
                p_I,
                q_IT,
                t,
                self._t,
                self._x,
                self._P,
                self.cfg.max_step_s,
                self._qd_arr,
                self._rdiag,
            )
            if ok and not nis > self.cfg.gate_nis:
                self._gated_in_row = 0
                self._x, self._P, self._t = x, P, t
                self._roll_pitch = (phi, theta)
                self.fused += 1
                return FusionResult(True, nis=nis)
        chk = check_pose(p_I, q_IT, t)
        if isinstance(chk, Reject):
            return self._reject(chk)
        p, q = chk
        sp = self.cfg.mocap_pos_std_m if pos_std_m is None else float(pos_std_m)
        sy = self.cfg.mocap_yaw_std_rad if yaw_std_rad is None else float(yaw_std_rad)
        if not (math.isfinite(sp) and math.isfinite(sy) and sp > 0 and sy > 0):
            return self._reject(Reject.NON_FINITE)
        phi, theta, psi = _euler_of_quat(q)
        rdiag = np.array([sp * sp, sp * sp, sp * sp, sy * sy])
        if self._x is None:
            self._initialise(t, p, psi, rdiag, (phi, theta))
            return FusionResult(True)
        if t == self._t:
            return self._reject(Reject.DUPLICATE)
        if t < self._t:
            return self._reject(Reject.TIME_BACKWARDS)
        if kernels.ENABLED:
            nis, x, P = kernels.target_fuse(
                self._x,
                self._P,
                t - self._t,
                self.cfg.max_step_s,
                self._qd_arr,
                np.array([*p.tolist(), psi]),
                rdiag,
            )
            if nis > self.cfg.gate_nis:
                return self._gated(t, p, psi, rdiag, (phi, theta), nis)
            self._gated_in_row = 0
            self._x, self._P, self._t = x, P, t
            self._roll_pitch = (phi, theta)
            self.fused += 1
            return FusionResult(True, nis=nis)
        x, P = self._predict(self._x, self._P, t - self._t, with_cov=True)
        xl = x.tolist()
        p0, p1, p2 = p.tolist()
        r = np.array([p0 - xl[0], p1 - xl[1], p2 - xl[2], wrap_pi(psi - xl[6])])
        PHt = P.take(_TAKE_PHT)
        S = P.take(_TAKE_HPHT)
        S.ravel()[::5] += rdiag
        S_inv = inv_small(S)
        nis = float(r @ S_inv @ r)
        if nis > self.cfg.gate_nis:
            return self._gated(t, p, psi, rdiag, (phi, theta), nis)
        self._gated_in_row = 0
        K = PHt @ S_inv  # S symmetric: K = P Hᵀ S⁻¹
        # Joseph form (I − KH) P (I − KH)ᵀ + K R Kᵀ (stays symmetric PSD), (I − KH) P = P − K (P Hᵀ)ᵀ
        A = P - K @ PHt.T
        P = A - A.take(_TAKE_PHT) @ K.T + (K * rdiag) @ K.T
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
        if kernels.ENABLED:
            rp = self._roll_pitch
            o = kernels.target_predict(self._x, t - self._t, self.cfg.max_step_s, rp[0], rp[1])
            if o[8] == o[8]:  # not NaN: the angles were finite
                return TargetState(o[0:3], o[3:6], float(o[6]), float(o[7]), o[8:12])
        x, _ = self._predict(self._x, self._P, t - self._t, with_cov=False)
        yaw = wrap_pi(float(x[6]))
        q = quat_from_euler_zyx(self._roll_pitch[0], self._roll_pitch[1], yaw)
        return TargetState(x[0:3], x[3:6], yaw, float(x[7]), q)  # x is _predict's own copy

    def covariance(self) -> F64:
        if self._x is None:
            raise SampleRejected(Reject.NOT_INITIALISED)
        return self._P.copy()

    # --- internals ----------------------------------------------------------------------------

    def _reject(self, reason: Reject, nis: float = math.nan) -> FusionResult:
        self.rejections[reason] += 1
        return FusionResult(False, reason, nis)

    def _gated(
        self, t: float, p: F64, psi: float, rdiag: F64, rp: tuple[float, float], nis: float
    ) -> FusionResult:
        """A pose outside the gate: rejected, or the filter restarted on it after
        ``reset_after_gated`` in a row."""
        self._gated_in_row += 1
        if self._gated_in_row >= self.cfg.reset_after_gated:
            self.resets += 1
            self._initialise(t, p, psi, rdiag, rp)
            return FusionResult(True, nis=nis)
        return self._reject(Reject.INNOVATION_GATE, nis)

    def _initialise(
        self, t: float, p: F64, psi: float, rdiag: F64, rp: tuple[float, float]
    ) -> None:
        c = self.cfg
        self._x = np.array([p[0], p[1], p[2], 0.0, 0.0, 0.0, psi, 0.0])
        self._P = np.diag(
            [
                rdiag[0],
                rdiag[1],
                rdiag[2],
                c.init_vel_std**2,
                c.init_vel_std**2,
                c.init_vel_std**2,
                rdiag[3],
                c.init_yaw_rate_std**2,
            ]
        )
        self._t = t
        self._roll_pitch = rp
        self._gated_in_row = 0

    def _q_of(self, dt: float) -> F64:
        """Discretised white-noise process covariance of one step of ``dt`` (8×8; the last one
        is kept, the step is nearly always the same: capture-time differences agree to rounding,
        so a step within 1e-12 relative reuses it)."""
        if abs(dt - self._q_dt) > 1e-12 * dt or not math.isfinite(self._q_dt):
            d3, d2 = dt**3 / 3.0, dt**2 / 2.0
            Q = np.zeros(64)
            Q[_Q_FLAT] = [v for qd in self._qd for v in (qd * d3, qd * d2, qd * d2, qd * dt)]
            self._q_dt, self._q_mat = dt, Q.reshape(8, 8)
        return self._q_mat

    def _predict(self, x: F64, P: F64, dt_total: float, *, with_cov: bool) -> tuple[F64, F64]:
        c = self.cfg
        px, py, pz, vx, vy, vz, yaw, r = x.tolist()
        while dt_total > 1e-12:
            dt = min(dt_total, c.max_step_s)
            dt_total -= dt
            cs, sn = math.cos(r * dt), math.sin(r * dt)
            vx1, vy1 = cs * vx - sn * vy, sn * vx + cs * vy
            if with_cov:
                # p' = p + dt (v + v')/2, v' = Rot(r dt) v; ∂v'/∂r = dt J v'.
                F = self._F
                F.put(
                    _F_FLAT,
                    (
                        0.5 * dt * (1 + cs),
                        -0.5 * dt * sn,
                        0.5 * dt * sn,
                        0.5 * dt * (1 + cs),
                        cs,
                        -sn,
                        sn,
                        cs,
                        -dt * vy1,
                        dt * vx1,
                        -0.5 * dt * dt * vy1,
                        0.5 * dt * dt * vx1,
                        dt,
                        dt,
                    ),
                )
                P = F @ P @ F.T
                P += self._q_of(dt)
            px += 0.5 * dt * (vx + vx1)
            py += 0.5 * dt * (vy + vy1)
            pz += dt * vz
            vx, vy = vx1, vy1
            yaw += r * dt
        return np.array([px, py, pz, vx, vy, vz, yaw, r]), P


def coordinated_turn_acceleration(v_I: ArrayLike, yaw_rate: float, lead_s: float = 0.0) -> F64:
    """a_t [m/s², Σ_I NED] of the coordinated-turn model, ``lead_s`` [s] ahead: the horizontal
    velocity turns at the yaw rate r, so a_t = r J v_xy (J the +90° rotation about NED z, i.e.
    a_t = ω × v_t with ω = r e₃), and ``lead_s`` later v_xy has turned by r·lead_s. v_z is constant
    in the model: a_z = 0."""
    v = np.asarray(v_I, dtype=float)
    r, lead = float(yaw_rate), float(lead_s)
    if v.shape != (3,) or not (np.isfinite(v).all() and math.isfinite(r) and math.isfinite(lead)):
        raise InvalidInputError(f"v_I, yaw_rate and lead_s must be finite, got {v_I!r}, {r!r}")
    c, s = math.cos(r * lead), math.sin(r * lead)
    vx, vy = c * v[0] - s * v[1], s * v[0] + c * v[1]
    return np.array([-r * vy, r * vx, 0.0])
