"""Vehicle state estimator: error-state EKF over IMU + mocap pose, with latency compensation.

Nominal state (Σ_I NED, Σ_B FRD): position ``p_I`` [m], velocity ``v_I`` [m/s], attitude ``q_IB``
(w, x, y, z; rotates Σ_B into Σ_I), accelerometer bias ``b_a`` [m/s²] and gyro bias ``b_g``
[rad/s] (both Σ_B). The error state is 15-dimensional, ``[δp, δv, δθ, δb_a, δb_g]`` with the
attitude error in the body frame (``R_true = R_nom Exp(δθ)``), as in the usual ESKF and PX4 EKF2.

IMU model: ``acc_B = R_IBᵀ (a_I − g e₃) + b_a + n_a`` (specific force, ≈ (0, 0, −g) at rest level),
``gyro_B = ω_B + b_g + n_g``.

Without IMU (the first end-to-end path may only have mocap), the estimator runs a constant-velocity
/ constant-body-rate model, error state ``[δp, δv, δθ, δω_B]`` (12), driven by white acceleration
and angular acceleration noise. It switches to the inertial model on the first IMU sample and back
when the IMU goes silent for ``imu_timeout_s``. In that model the flight controller's body rates
(MAVLink ATTITUDE) can be fused as a direct measurement of ω_B (:meth:`VehicleEstimator.update_rates`).

Latency compensation: every sample carries its capture time on the NUC clock. The estimator keeps
a short log (``horizon_s``) of events (IMU samples and poses) with the filter state after each;
a pose captured in the past is inserted at its capture time and the events after it are replayed,
so the current state is what it would have been had the pose arrived without delay. IMU samples
are linearly interpolated between samples during propagation (the state between two IMU samples
is recomputed when the later one arrives).

Rejected samples (NaN/Inf, wrong shape, non-unit quaternion, time going backwards, older than the
log, duplicate, innovation gate) leave the state untouched; the reason is returned and counted.
"""

from __future__ import annotations

import bisect
import enum
import math
import operator
from collections import Counter
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from bridge.core import kernels
from bridge.core.frames import quat_mul, quat_to_rot, skew
from bridge.core.linalg import inv_small
from bridge.core.params import G0
from bridge.errors import InvalidInputError
from bridge.types import F64, AttitudeSample, ImuSample, RigidBodyPose

_I3 = np.eye(3)
_F64 = np.dtype(np.float64)
_G_I = np.array([0.0, 0.0, G0])  # gravity in NED [m/s²]

# --- shared result types (also used by the target estimator) ----------------------------------


class Reject(enum.Enum):
    """Why a sample was not used."""

    NON_FINITE = "non_finite"  # NaN or Inf in a value or a time
    BAD_SHAPE = "bad_shape"
    BAD_QUATERNION = "bad_quaternion"  # norm far from 1
    TIME_BACKWARDS = "time_backwards"  # older than the newest sample of the same stream
    TOO_OLD = "too_old"  # older than the latency-compensation log
    DUPLICATE = "duplicate"  # same capture time as a sample already fused
    INNOVATION_GATE = "innovation_gate"  # normalised innovation squared above the gate
    NOT_INITIALISED = "not_initialised"
    TRACKING_LOST = "tracking_lost"  # the mocap flagged the rigid body as not tracked


@dataclass(frozen=True, slots=True)
class FusionResult:
    """Outcome of offering one sample to an estimator. ``nis``: normalised innovation squared."""

    accepted: bool
    reason: Reject | None = None
    nis: float = math.nan

    def __bool__(self) -> bool:
        return self.accepted


_ACCEPTED = FusionResult(True)  # immutable: one shared instance for the common outcome


class SampleRejected(InvalidInputError):
    """Raised (by the ``*_or_raise`` helpers and :meth:`VehicleEstimator.state_at`) for a sample
    or a query the estimator cannot use; ``reason`` says why."""

    def __init__(self, reason: Reject, detail: str = "") -> None:
        super().__init__(f"{reason.value}: {detail}" if detail else reason.value)
        self.reason = reason


def _vec(x: ArrayLike, n: int) -> F64 | Reject:
    a = np.array(x, dtype=float)  # a copy: the caller may reuse its buffer
    if a.shape != (n,):
        return Reject.BAD_SHAPE
    # One float sum is finite iff every element is (barring overflow, checked exactly then).
    if not math.isfinite(sum(a.tolist())) and not np.all(np.isfinite(a)):
        return Reject.NON_FINITE
    return a


def _floats3(x: ArrayLike) -> tuple[float, float, float] | Reject:
    """A finite 3-vector as plain floats (no copy of the caller's buffer is kept)."""
    a = np.asarray(x, dtype=float)
    if a.shape != (3,):
        return Reject.BAD_SHAPE
    v0, v1, v2 = a.tolist()
    if not math.isfinite(v0 + v1 + v2) and not (
        math.isfinite(v0) and math.isfinite(v1) and math.isfinite(v2)
    ):
        return Reject.NON_FINITE
    return v0, v1, v2


def check_pose(p_I: ArrayLike, q_IB: ArrayLike, t: float) -> tuple[F64, F64] | Reject:
    """Validate a pose sample; returns (p_I, unit q_IB with w ≥ 0) or the reason to reject it."""
    if not math.isfinite(t):
        return Reject.NON_FINITE
    if (
        type(p_I) is np.ndarray
        and type(q_IB) is np.ndarray
        and p_I.shape == (3,)
        and q_IB.shape == (4,)
        and p_I.dtype == _F64
        and q_IB.dtype == _F64
    ):  # the driver's arrays: the same checks in plain floats
        p0, p1, p2 = p_I.tolist()
        w, x, y, z = q_IB.tolist()
        # a float sum is finite iff every entry is (overflow aside: the general path below)
        if math.isfinite(p0 + p1 + p2) and math.isfinite(w + x + y + z):
            n = math.sqrt(w * w + x * x + y * y + z * z)
            if abs(n - 1.0) > 1e-2:
                return Reject.BAD_QUATERNION
            n = n if w >= 0.0 else -n
            return np.array((p0, p1, p2)), np.array((w / n, x / n, y / n, z / n))
    p = _vec(p_I, 3)
    if isinstance(p, Reject):
        return p
    q = _vec(q_IB, 4)
    if isinstance(q, Reject):
        return q
    w, x, y, z = q.tolist()
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if abs(n - 1.0) > 1e-2:  # a wire or frame bug, not rounding
        return Reject.BAD_QUATERNION
    n = n if w >= 0.0 else -n
    return p, np.array([w / n, x / n, y / n, z / n])


# --- small SO(3) helpers ----------------------------------------------------------------------


def quat_exp(th: F64) -> F64:
    """Quaternion (w, x, y, z) of the rotation vector ``th`` [rad]."""
    a = math.sqrt(float(th[0] * th[0] + th[1] * th[1] + th[2] * th[2]))
    if a < 1e-12:
        return np.array([1.0, 0.5 * th[0], 0.5 * th[1], 0.5 * th[2]])
    s = math.sin(0.5 * a) / a
    return np.array([math.cos(0.5 * a), s * th[0], s * th[1], s * th[2]])


def quat_log(q: F64) -> F64:
    """Rotation vector [rad] of a unit quaternion (w, x, y, z), shortest way round."""
    if q[0] < 0.0:
        q = -q
    v = q[1:4]
    s = math.sqrt(float(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]))
    if s < 1e-12:
        return 2.0 * np.asarray(v, dtype=float)
    return (2.0 * math.atan2(s, float(q[0])) / s) * np.asarray(v, dtype=float)


def _exp_f(t0: float, t1: float, t2: float) -> tuple[float, float, float, float]:
    """quat_exp(θ) in floats."""
    ang = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    if ang < 1e-12:
        return 1.0, 0.5 * t0, 0.5 * t1, 0.5 * t2
    sa = math.sin(0.5 * ang) / ang
    return math.cos(0.5 * ang), sa * t0, sa * t1, sa * t2


def _qmul_exp(q: F64, t0: float, t1: float, t2: float) -> F64:
    """normalise(q ⊗ quat_exp(θ)) with w ≥ 0, in floats."""
    return _qmul_unit(q, *_exp_f(t0, t1, t2))


def _qmul_unit(q: F64, dw: float, dx: float, dy: float, dz: float) -> F64:
    """normalise(q ⊗ dq) with w ≥ 0, in floats."""
    qw, qx, qy, qz = q.tolist()
    nw = qw * dw - qx * dx - qy * dy - qz * dz
    nx = qw * dx + qx * dw + qy * dz - qz * dy
    ny = qw * dy - qx * dz + qy * dw + qz * dx
    nz = qw * dz + qx * dy - qy * dx + qz * dw
    n = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    if nw < 0.0:
        n = -n
    return np.array([nw / n, nx / n, ny / n, nz / n])


def _normalise(q: F64) -> F64:
    q = q / math.sqrt(float(q @ q))
    return q if q[0] >= 0.0 else -q


# --- configuration and state ------------------------------------------------------------------


@dataclass(frozen=True)
class EstimatorConfig:
    """Noise model and buffer sizes. Sources: PX4 ekf2 ``module.yaml`` defaults, docs/parameters.md."""

    gyro_noise: float = 0.015  # [rad/s] EKF2_GYR_NOISE
    acc_noise: float = 0.35  # [m/s²] EKF2_ACC_NOISE
    gyro_bias_rw: float = 1.0e-3  # [rad/s²] EKF2_GYR_B_NOISE
    acc_bias_rw: float = 3.0e-3  # [m/s³] EKF2_ACC_B_NOISE
    # EKF2 adds (noise·dt)² per IMU step. We propagate over variable intervals (a pose splits an IMU
    # step), so we use the equivalent density noise²·dt_imu per second: same at the nominal rate.
    imu_dt_nominal_s: float = 0.004  # 250 Hz
    # Mocap pose noise: OptiTrack Prime ±0.2–0.3 mm plus pivot calibration (estimate), rotation
    # noise ~0.05–0.1° (docs/parameters.md).
    mocap_pos_std_m: float = 1.0e-3
    mocap_att_std_rad: float = math.radians(0.1)
    # Constant-velocity model (no IMU): white-noise densities (estimate: the grasp manoeuvres are
    # gentle, ~1 m/s²; larger values track faster but double the velocity noise).
    cv_acc_density: float = 1.0  # [m/s²/√Hz]
    cv_angacc_density: float = 2.0  # [rad/s²/√Hz]
    # Initial uncertainty (EKF2 init values for the biases).
    init_vel_std: float = 1.0  # [m/s]
    init_acc_bias_std: float = 0.2  # [m/s²]
    init_gyro_bias_std: float = 0.1  # [rad/s]
    init_rate_std: float = 1.0  # [rad/s] (CV model)
    horizon_s: float = 0.25  # latency-compensation log length (EKF2_EV_DELAY ≤ 300 ms)
    # a measured acceleration extrapolates the mocap-only state no further than this past the
    # newest pose (a few mocap periods plus latency; beyond, mocap is stale anyway)
    accel_extrapolation_max_s: float = 0.05  # [s]
    # an acceleration beyond this is a bad sample (clipping, a glitch), not flight: not used
    accel_extrapolation_max_mps2: float = 2.0 * G0  # [m/s²]
    imu_timeout_s: float = 0.1  # no IMU for this long: fall back to the CV model
    max_step_s: float = 0.01  # sub-step long propagation intervals
    gate_nis: float = 200.0  # 6-dof NIS gate (χ²₆ 99.9 % is 22.5: loose against tuning errors)
    reset_after_gated: int = 10  # consecutive gated poses: re-initialise on the measurement

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if isinstance(v, float | int) and not (math.isfinite(v) and v > 0):
                raise InvalidInputError(f"EstimatorConfig.{k} must be finite and > 0, got {v!r}")


class VehicleState(NamedTuple):
    """Estimate at one time: NED position/velocity, attitude (w, x, y, z), FRD body rate."""

    p_I: F64
    v_I: F64
    q_IB: F64
    omega_B: F64


_EYE15 = np.eye(15)
_EYE12 = np.eye(12)
# Flat indices (12×12) of the CV step's F off the identity: δp/δv, the attitude block (row-major),
# δθ/δω; and of its process noise (a, a), (a, b), (b, a), (b, b) for the pairs (p_i, v_i), (θ_i, ω_i).
_F_CV_FLAT = np.array(
    [0 * 12 + 3, 1 * 12 + 4, 2 * 12 + 5]
    + [r * 12 + c for r in (6, 7, 8) for c in (6, 7, 8)]
    + [6 * 12 + 9, 7 * 12 + 10, 8 * 12 + 11]
)
_Q_CV_FLAT = np.array(
    [
        i * 12 + j
        for a in (0, 1, 2, 6, 7, 8)
        for b in (a + 3,)
        for i, j in ((a, a), (a, b), (b, a), (b, b))
    ]
)
_MAX_PENDING = 16  # propagation steps a covariance may defer before it is computed anyway
_MAX_PREDICT_STEPS = 50  # sub-steps of one prediction (state_at): a bounded cost per call
_NO_IMU_T = np.zeros(0)  # the IMU arguments of the CV model's prediction kernel (unused)
_NO_IMU_U = np.zeros((0, 6))


class _Cov:
    """An error-state covariance, or the propagation steps still to apply to a parent's.

    Most propagated covariances are never looked at: each IMU sample's interval is propagated
    once on arrival and again when the delayed pose is fused before it (latency compensation
    replays it). So the inertial step stores its transition (F's off-identity entries, Q) and the
    products F P Fᵀ + Q run on first use, once for every state sharing this object. Results are
    the same as computing them eagerly, step by step."""

    __slots__ = ("_P", "_parent", "_step", "depth", "n")

    def __init__(
        self,
        P: F64 | None,
        n: int,
        parent: _Cov | None = None,
        step: tuple[tuple[float, ...], F64, float] | None = None,
        depth: int = 0,
    ) -> None:
        self._P = P
        self.n = n
        self._parent = parent
        self._step = step
        self.depth = depth

    @staticmethod
    def of(P: F64) -> _Cov:
        return _Cov(P, int(P.shape[0]))

    def then(self, u: tuple[float, ...], q_rate: F64, dt: float) -> _Cov:
        """This covariance propagated by one inertial step (deferred; ``u`` as _inertial_F)."""
        c = _Cov(None, self.n, self, (u, q_rate, dt), self.depth + 1)
        if c.depth >= _MAX_PENDING:  # bound the chain (memory, one long catch-up)
            c.get()
        return c

    def get(self) -> F64:
        if self._P is not None:
            return self._P
        chain: list[_Cov] = []
        c: _Cov = self
        while c._P is None:
            chain.append(c)
            assert c._parent is not None
            c = c._parent
        P = c._P
        jit = kernels.ENABLED
        if jit and len(chain) > 1:  # the whole chain in one kernel call
            steps = [c._step for c in reversed(chain) if c._step is not None]
            q_rate = steps[0][1]
            if len(steps) == len(chain) and all(st[1] is q_rate for st in steps):
                Ps: F64 = kernels.cov_chain_inertial(
                    P, np.array([st[0] for st in steps]), np.array([st[2] for st in steps]), q_rate
                )
                for i, c in enumerate(reversed(chain)):
                    c._P, c._parent, c._step, c.depth = Ps[i], None, None, 0
                out: F64 = Ps[-1]
                return out
        for c in reversed(chain):
            assert c._step is not None
            u, q_rate, dt = c._step
            if jit:
                P = kernels.cov_step_inertial(P, u, q_rate, dt)
            else:
                F = _EYE15.copy()
                F.put(_F_FLAT, _inertial_F(u, dt))
                P = F @ P @ F.T
                P.ravel()[::16] += q_rate * dt  # the diagonal (P is C-contiguous: a view)
            c._P, c._parent, c._step, c.depth = P, None, None, 0
        return P


@dataclass(slots=True)
class _State:
    t: float
    p: F64
    v: F64
    q: F64
    ba: F64  # inertial model
    bg: F64  # inertial model
    w: F64  # CV model: body rate [rad/s]
    cov: _Cov  # P: 15×15 (inertial) or 12×12 (CV)
    # (p, v, q, b_a, b_g) packed (CV model: (p, v, q, ω_B)), when a fusion kernel made this state
    # (its next call starts from it); a copy has none: copies are the states that steps change
    x: F64 | None = None

    def copy(self) -> _State:
        # Shallow on purpose: every step and update rebinds new arrays, none is changed in place
        # (what leaves the estimator is copied), so the log's states can share them.
        return _State(self.t, self.p, self.v, self.q, self.ba, self.bg, self.w, self.cov)

    @property
    def P(self) -> F64:
        return self.cov.get()

    @P.setter
    def P(self, value: F64) -> None:
        self.cov = _Cov.of(value)

    @property
    def inertial(self) -> bool:
        return self.cov.n == 15


@dataclass(slots=True)
class _Entry:
    """One log event and the state right after it."""

    t: float
    kind: int  # _IMU, _POSE or _RATE
    z: tuple[F64, F64, F64] | None  # pose: (p, q, R diag); rate: (ω_B, unused, R diag)
    s: _State


_IMU = 0
_POSE = 1
_RATE = 2
_RATE_IDX = np.array([9, 10, 11])  # ω_B in the CV model's error state
_ATT = np.array([6, 7, 8])
_POSE_IDX = np.array([0, 1, 2, 6, 7, 8])
_DIAG15 = np.diag_indices(15)
# Flat indices (np.take is one C call, fancy indexing several) of P[:, _POSE_IDX] (15×15 P) and
# of P[_POSE_IDX][:, _POSE_IDX].
_TAKE_PHT15 = np.arange(15)[:, None] * 15 + _POSE_IDX[None, :]
_TAKE_HPHT = _POSE_IDX[:, None] * 15 + _POSE_IDX[None, :]
_TAKE_PHT12 = np.arange(12)[:, None] * 12 + _POSE_IDX[None, :]
_TAKE_HPHT12 = _POSE_IDX[:, None] * 12 + _POSE_IDX[None, :]
# Flat indices of the attitude block [6:9, 6:9] (row-major) of a 15×15 and a 12×12 matrix.
_G_ATT15 = (_ATT[:, None] * 15 + _ATT[None, :]).ravel()
_G_ATT12 = (_ATT[:, None] * 12 + _ATT[None, :]).ravel()


@dataclass
class _ImuLog:
    t: list[float] = field(default_factory=list)
    u: list[tuple[float, float, float, float, float, float]] = field(default_factory=list)

    def at_f(self, t: float) -> tuple[float, float, float, float, float, float] | None:
        """IMU value (acc, gyro as six floats) at ``t``: linear between samples, held after the
        last one."""
        ts = self.t
        n = len(ts)
        if n == 0:
            return None
        i = bisect.bisect_right(ts, t)
        if i >= n:
            return self.u[-1]
        if i == 0:
            return self.u[0]
        t0 = ts[i - 1]
        a = (t - t0) / (ts[i] - t0)
        u0, u1 = self.u[i - 1], self.u[i]
        return (
            u0[0] + a * (u1[0] - u0[0]),
            u0[1] + a * (u1[1] - u0[1]),
            u0[2] + a * (u1[2] - u0[2]),
            u0[3] + a * (u1[3] - u0[3]),
            u0[4] + a * (u1[4] - u0[4]),
            u0[5] + a * (u1[5] - u0[5]),
        )

    def at(self, t: float) -> tuple[F64, F64] | None:
        """IMU value (acc, gyro arrays) at ``t``: linear between samples, held after the last."""
        u = self.at_f(t)
        if u is None:
            return None
        return np.array(u[0:3]), np.array(u[3:6])

    def prune_before(self, t: float) -> None:
        """Drop samples older than the last one at or before ``t`` (it is still needed)."""
        ts = self.t
        i, n = 0, len(ts)
        while i + 1 < n and ts[i + 1] <= t:  # from the front: usually none or one to drop
            i += 1
        if i > 0:
            del self.t[:i], self.u[:i]


_ENTRY_T = operator.attrgetter("t")

# Where the inertial model's transition matrix F differs from I (row, column), in the order the
# values are written by _step_inertial: δp/δv, δv/δθ, δv/δb_a, δθ/δθ, δθ/δb_g.
_F_ROWS = np.array(
    [0, 1, 2]
    + [3 + i for i in range(3) for _ in range(3)] * 2
    + [6 + i for i in range(3) for _ in range(3)]
    + [6, 7, 8]
)
_F_COLS = np.array([3, 4, 5] + [6, 7, 8] * 3 + [9, 10, 11] * 3 + [6, 7, 8] * 3 + [12, 13, 14])
_F_FLAT = _F_ROWS * 15 + _F_COLS  # flat indices: F.put is one cheap call


def _rot_t_f(dw: float, dx: float, dy: float, dz: float) -> tuple[float, ...]:
    """R(dq)ᵀ row-major, dq unit (w, x, y, z)."""
    return (
        1 - 2 * (dy * dy + dz * dz),
        2 * (dx * dy + dw * dz),
        2 * (dx * dz - dw * dy),
        2 * (dx * dy - dw * dz),
        1 - 2 * (dx * dx + dz * dz),
        2 * (dy * dz + dw * dx),
        2 * (dx * dz + dw * dy),
        2 * (dy * dz - dw * dx),
        1 - 2 * (dx * dx + dy * dy),
    )


def _inertial_F(u: tuple[float, ...], dt: float) -> tuple[float, ...]:
    """The off-identity entries of the inertial step's F (order of _F_ROWS, _F_COLS) from
    (R row-major, a_B, dq) of that step."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22, a0, a1, a2, dw, dx, dy, dz = u
    md = -dt
    # R(dq)ᵀ
    e00, e01, e02 = 1 - 2 * (dy * dy + dz * dz), 2 * (dx * dy + dw * dz), 2 * (dx * dz - dw * dy)
    e10, e11, e12 = 2 * (dx * dy - dw * dz), 1 - 2 * (dx * dx + dz * dz), 2 * (dy * dz + dw * dx)
    e20, e21, e22 = 2 * (dx * dz + dw * dy), 2 * (dy * dz - dw * dx), 1 - 2 * (dx * dx + dy * dy)
    return (
        dt,
        dt,
        dt,
        # −dt R S(a_B)
        md * (r01 * a2 - r02 * a1),
        md * (r02 * a0 - r00 * a2),
        md * (r00 * a1 - r01 * a0),
        md * (r11 * a2 - r12 * a1),
        md * (r12 * a0 - r10 * a2),
        md * (r10 * a1 - r11 * a0),
        md * (r21 * a2 - r22 * a1),
        md * (r22 * a0 - r20 * a2),
        md * (r20 * a1 - r21 * a0),
        # −dt R
        md * r00,
        md * r01,
        md * r02,
        md * r10,
        md * r11,
        md * r12,
        md * r20,
        md * r21,
        md * r22,
        e00,
        e01,
        e02,
        e10,
        e11,
        e12,
        e20,
        e21,
        e22,
        md,
        md,
        md,
    )


class VehicleEstimator:
    """ESKF over IMU + mocap pose with latency compensation (see the module docstring).

    Pure: time comes in with every sample (``t_local`` on the NUC clock, seconds).
    """

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        self.cfg = config or EstimatorConfig()
        self.rejections: Counter[Reject] = Counter()
        self.fused_poses = 0
        self.resets = 0
        self._log: list[_Entry] = []
        # log[:_stale + 1] holds up-to-date states, the states after it are to be recomputed
        # (None: all up to date).
        self._stale: int | None = None
        self._imu = _ImuLog()
        self._gated_in_row = 0
        self._ba_keep = np.zeros(3)
        self._bg_keep = np.zeros(3)
        c = self.cfg
        self._rdiag_mocap = np.array([c.mocap_pos_std_m**2] * 3 + [c.mocap_att_std_rad**2] * 3)
        self._innov_cache: tuple[tuple[F64, ...], tuple[F64, F64, F64, float]] | None = None
        # the replay kernel's parameters (kernels.pose_replay_inertial)
        self._k_prm = np.array([c.max_step_s, c.gate_nis, G0])
        # … and the CV fusion kernel's (kernels.pose_fuse_cv; the densities² as _step_cv forms them)
        self._k_prm_cv = np.array(
            [c.max_step_s, c.gate_nis, c.cv_acc_density**2, c.cv_angacc_density**2]
        )
        # Process noise per second of propagation (every term is linear in dt, see the config).
        self._q15 = np.array(
            [0.0] * 3
            + [c.acc_noise**2 * c.imu_dt_nominal_s] * 3
            + [c.gyro_noise**2 * c.imu_dt_nominal_s] * 3
            + [c.acc_bias_rw**2] * 3
            + [c.gyro_bias_rw**2] * 3
        )

    # --- public API ---------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget everything (state, logs); rejection counters are kept."""
        self._log.clear()
        self._stale = None
        self._imu = _ImuLog()
        self._gated_in_row = 0
        self._ba_keep = np.zeros(3)
        self._bg_keep = np.zeros(3)
        self.resets += 1

    @property
    def initialised(self) -> bool:
        return bool(self._log)

    @property
    def inertial(self) -> bool:
        """True while the IMU model runs (False: mocap-only constant-velocity model)."""
        return bool(self._log) and self._log[-1].s.inertial

    @property
    def t_latest(self) -> float:
        """Capture time of the newest event fused [s] (NaN before initialisation)."""
        return self._log[-1].t if self._log else math.nan

    def predict(self, imu: ImuSample) -> FusionResult:
        """Offer one IMU sample (``imu.stamp.t_local`` is its capture time on the NUC clock)."""
        t = float(imu.stamp.t_local)
        acc = _floats3(imu.acc_B)
        gyro = _floats3(imu.gyro_B)
        bad = (
            Reject.NON_FINITE
            if not math.isfinite(t)
            else acc
            if isinstance(acc, Reject)
            else gyro
            if isinstance(gyro, Reject)
            else None
        )
        if bad is not None:
            return self._reject(bad)
        assert not isinstance(acc, Reject) and not isinstance(gyro, Reject)
        imu_log = self._imu
        if imu_log.t and t <= imu_log.t[-1]:
            return self._reject(Reject.DUPLICATE if t == imu_log.t[-1] else Reject.TIME_BACKWARDS)
        t_prev = imu_log.t[-1] if imu_log.t else -math.inf
        imu_log.t.append(t)
        imu_log.u.append(acc + gyro)
        if not self._log:
            imu_log.prune_before(t)
            return _ACCEPTED
        if not self._log[-1].s.inertial:
            self._switch_model(inertial=True, t=t)
            return _ACCEPTED
        # The interval after the previous IMU sample is recomputed with the interpolated value —
        # when a state after it is next needed (_fresh): a delayed pose usually arrives first
        # and replays that interval anyway.
        k = self._last_index_at_or_before(max(t_prev, self._log[0].t))
        if t <= self._log[0].t:
            # Older than the log (the IMU lags the mocap by more than the log holds): it still
            # shapes the interpolation after log[0], so replay everything after log[0].
            self._mark_stale(0)
        else:
            self._insert_after(k, _Entry(t, _IMU, None, self._log[k].s))
            self._mark_stale(k)
        self._prune()
        return _ACCEPTED

    def update_pose(
        self,
        p_I: ArrayLike,
        q_IB: ArrayLike,
        t_local: float,
        *,
        pos_std_m: float | None = None,
        att_std_rad: float | None = None,
    ) -> FusionResult:
        """Fuse a mocap pose (NED position of O [m], attitude (w, x, y, z)) captured at ``t_local``.

        ``t_local`` may lie in the past (up to ``horizon_s``): the pose is fused at that time and
        the estimate brought back to the newest event.
        """
        res = self._update_pose(p_I, q_IB, t_local, pos_std_m, att_std_rad)
        if self._stale is not None:  # e.g. rejected: the log is left up to date all the same
            self._fresh()
        return res

    def _update_pose(
        self,
        p_I: ArrayLike,
        q_IB: ArrayLike,
        t_local: float,
        pos_std_m: float | None,
        att_std_rad: float | None,
    ) -> FusionResult:
        t = float(t_local)
        chk = check_pose(p_I, q_IB, t)
        if isinstance(chk, Reject):
            return self._reject(chk)
        p, q = chk
        sp = self.cfg.mocap_pos_std_m if pos_std_m is None else float(pos_std_m)
        sa = self.cfg.mocap_att_std_rad if att_std_rad is None else float(att_std_rad)
        if not (math.isfinite(sp) and math.isfinite(sa) and sp > 0 and sa > 0):
            return self._reject(Reject.NON_FINITE)
        if pos_std_m is None and att_std_rad is None:
            rdiag = self._rdiag_mocap  # never changed in place
        else:
            rdiag = np.array([sp * sp] * 3 + [sa * sa] * 3)
        if not self._log:
            self._initialise(t, p, q, rdiag)
            return _ACCEPTED
        if t < self._log[0].t:
            return self._reject(Reject.TOO_OLD)
        use_imu = bool(self._imu.t) and t - self._imu.t[-1] <= self.cfg.imu_timeout_s
        if self._log[-1].s.inertial and not use_imu and t > self._log[-1].t:
            self._switch_model(inertial=False, t=self._log[-1].t)
        k = self._last_index_at_or_before(t)
        j = k
        while j >= 0 and self._log[j].t == t:
            if self._log[j].kind == _POSE:
                return self._reject(Reject.DUPLICATE)
            j -= 1
        # Gate against the state propagated to the capture time, before touching the log.
        if self._stale is not None and k > self._stale:
            self._fresh()
        replayed = self._fuse_replay_compiled(k, t, p, q, rdiag)
        if replayed is not None:  # the common case, in one kernel call: see there
            nis, gated, X, Ps = replayed
        else:
            s = self._log[k].s.copy()
            self._propagate(s, t)
            fused: tuple[F64, F64] | None = None
            if kernels.ENABLED:  # gate and update share the residual and S⁻¹: one kernel call
                nis, dxa, P_new = kernels.pose_fuse(s.P, self._residual(s, p, q), rdiag)
                fused = (dxa, P_new)
            else:
                nis = self._nis(s, p, q, rdiag)
            gated = nis > self.cfg.gate_nis
        if gated:
            self._gated_in_row += 1
            if self._gated_in_row >= self.cfg.reset_after_gated and t >= self._log[-1].t:
                self._reinitialise_at(t, p, q, rdiag)
                return FusionResult(True, nis=nis)
            return self._reject(Reject.INNOVATION_GATE, nis)
        self._gated_in_row = 0
        if replayed is not None:
            self._replay_from(k, _Entry(t, _POSE, (p, q, rdiag), self._log[k].s), X, Ps)
        else:
            self._replay(k, _Entry(t, _POSE, (p, q, rdiag), s), s_at_new=s, fused=fused)
        self.fused_poses += 1
        self._prune()
        return FusionResult(True, nis=nis)

    def _fuse_replay_compiled(
        self, k: int, t: float, p: F64, q: F64, rdiag: F64
    ) -> tuple[float, bool, F64, F64] | None:
        """(NIS, gated, X, Ps) of ``kernels.pose_replay_inertial``: the pose at ``t`` fused into
        log[k]'s state propagated to ``t``, and the states of the events after log[k] recomputed
        from it — what the gate, :meth:`_replay` and its propagations compute, in one call, the
        covariances at once (no deferred steps); in the constant-velocity model
        ``kernels.pose_fuse_cv`` for the newest event. None where neither applies (numba absent,
        a later pose in the log that the replay must fuse again, a later event in the CV model):
        the caller then takes the general path."""
        if not kernels.ENABLED:
            return None
        s0 = self._log[k].s
        tail = self._log[k + 1 :]
        if not s0.inertial:  # the constant-velocity model: the newest pose only
            if tail:
                return None
            x_cv = s0.x if s0.x is not None else np.concatenate((s0.p, s0.v, s0.q, s0.w))
            cv: tuple[float, bool, F64, F64] = kernels.pose_fuse_cv(
                x_cv, s0.P, s0.t, t, p, q, rdiag, self._k_prm_cv
            )
            return cv
        for e in tail:
            if e.kind == _POSE:
                return None
        imu = self._imu
        ts = imu.t
        if not ts:
            return None
        # The IMU samples every interpolation of the replay reads: from the last one at or
        # before log[k] to the first one after the last event (as _ImuLog.at_f brackets them).
        t_end = tail[-1].t if tail else t
        i0 = max(bisect.bisect_right(ts, s0.t) - 1, 0)
        i1 = min(bisect.bisect_right(ts, t_end) + 1, len(ts))
        x0 = s0.x if s0.x is not None else np.concatenate((s0.p, s0.v, s0.q, s0.ba, s0.bg))
        out: tuple[float, bool, F64, F64] = kernels.pose_replay_inertial(
            x0,
            s0.P,
            s0.t,
            t,
            p,
            q,
            rdiag,
            np.array([e.t for e in tail]),
            np.array(ts[i0:i1]),
            np.array(imu.u[i0:i1]),
            self._q15,
            self._k_prm,
        )
        return out

    def _replay_from(self, k: int, new: _Entry, X: F64, Ps: F64) -> None:
        """:meth:`_replay` of a pose ``new`` whose state and the later events' states the kernel
        computed (:meth:`_fuse_replay_compiled`; rows t, p, v, q, b_a, b_g (inertial) or t, p, v,
        q, ω_B (CV), and covariances)."""
        log = self._log
        tail = log[k + 1 :]
        del log[k + 1 :]
        s0 = new.s  # log[k]'s: what the other model's quantities are carried from
        if X.shape[1] == 14:  # the CV model (no later events)
            x = X[0]
            new.s = _State(
                float(x[0]),
                x[1:4],
                x[4:7],
                x[7:11],
                s0.ba,
                s0.bg,
                x[11:14],
                _Cov(Ps[0], 12),
                x[1:14],
            )
            log.append(new)
            if self._stale is not None and self._stale >= k:
                self._stale = None
            return
        for j, e in enumerate((new, *tail)):
            x = X[j]
            e.s = _State(
                float(x[0]),
                x[1:4],
                x[4:7],
                x[7:11],
                x[11:14],
                x[14:17],
                s0.w,
                _Cov(Ps[j], 15),
                x[1:17],
            )
            log.append(e)
        if self._stale is not None and self._stale >= k:
            self._stale = None

    def update_rigid_body(self, pose: RigidBodyPose) -> FusionResult:
        """:meth:`update_pose` from a driver sample (skipped if tracking is not valid)."""
        if not pose.tracking_valid:
            return self._reject(Reject.TRACKING_LOST)
        return self.update_pose(pose.p_I, pose.q_IB, pose.stamp.t_local)

    def update_rates(
        self, omega_B: ArrayLike, t_local: float, *, std_rad_s: float = 0.02
    ) -> FusionResult:
        """Fuse the flight controller's body rates [rad/s, FRD] (ATTITUDE's rollspeed… or
        ATTITUDE_QUATERNION's), captured at ``t_local``, in the mocap-only model, where they are
        the only direct measurement of ω_B. With IMU they add nothing to the gyro: ignored (the
        result is accepted, ``nis`` NaN). The FC's attitude itself is not fused: its EKF2 already
        fuses our mocap (external vision), so it is not an independent measurement."""
        t = float(t_local)
        w = _vec(omega_B, 3)
        if isinstance(w, Reject):
            return self._reject(w)
        if not math.isfinite(t) or not (math.isfinite(std_rad_s) and std_rad_s > 0):
            return self._reject(Reject.NON_FINITE)
        if not self._log:
            return self._reject(Reject.NOT_INITIALISED)
        if self._log[-1].s.inertial:
            return _ACCEPTED
        if t < self._log[0].t:
            return self._reject(Reject.TOO_OLD)
        k = self._last_index_at_or_before(t)
        j = k
        while j >= 0 and self._log[j].t == t:
            if self._log[j].kind == _RATE:
                return self._reject(Reject.DUPLICATE)
            j -= 1
        rdiag = np.full(3, std_rad_s * std_rad_s)
        if self._stale is not None and k > self._stale:
            self._fresh()
        s = self._log[k].s.copy()
        self._propagate(s, t)
        r = w - s.w
        S = s.P[np.ix_(_RATE_IDX, _RATE_IDX)] + np.diag(rdiag)
        nis = float(r @ np.linalg.solve(S, r))
        if nis > self.cfg.gate_nis:
            return self._reject(Reject.INNOVATION_GATE, nis)
        self._replay(k, _Entry(t, _RATE, (w, w, rdiag), s), s_at_new=s)
        self._prune()
        return FusionResult(True, nis=nis)

    def update_attitude_sample(self, sample: AttitudeSample) -> FusionResult:
        """:meth:`update_rates` from a driver sample (its ``omega_B``, at ``stamp.t_local``)."""
        return self.update_rates(sample.omega_B, sample.stamp.t_local)

    @property
    def t_last_pose(self) -> float:
        """Capture time of the newest fused pose [s] (NaN before initialisation)."""
        for e in reversed(self._log):
            if e.kind == _POSE:
                return e.t
        return self._log[0].t if self._log else math.nan

    def state_at(self, t: float, specific_force_B: ArrayLike | None = None) -> VehicleState:
        """Estimate at NUC time ``t`` [s]: propagated (nominal only) from the last event before it.

        ``specific_force_B`` f_B [m/s², FRD]: the FC's accelerometer at about ``t`` (≈ (0, 0, −g)
        at rest level). The mocap-only model uses a = R_IB f_B + g e₃ as a known input over the
        time since the newest pose (at most ``accel_extrapolation_max_s``): its velocity is
        otherwise the one at that pose's capture time, which in a 1 m/s² turn trails the truth
        by the pose's age × 1 m/s² (10–20 mm/s at 7 ms of mocap latency). An implausible a
        (beyond ``accel_extrapolation_max_mps2``) is not used. The inertial model has the IMU
        already and ignores it.

        Raises :class:`SampleRejected` before initialisation or for ``t`` older than the log.
        """
        if not self._log:
            raise SampleRejected(Reject.NOT_INITIALISED)
        if not math.isfinite(t):
            raise SampleRejected(Reject.NON_FINITE, f"t = {t!r}")
        if t < self._log[0].t:
            raise SampleRejected(Reject.TOO_OLD, f"t = {t} < {self._log[0].t}")
        f = None
        if specific_force_B is not None:
            f_ = _floats3(specific_force_B)
            if isinstance(f_, Reject):
                raise SampleRejected(f_, f"specific_force_B = {specific_force_B!r}")
            f = np.array(f_)
        self._fresh()
        s = self._log[self._last_index_at_or_before(t)].s
        ts = self._imu.t
        if kernels.ENABLED and t - s.t > 1e-12 and (ts or not s.inertial):
            # the prediction below in one compiled call (the same arithmetic; at an event's
            # time there is nothing to step and the float path is the cheaper)
            inertial = s.inertial
            x = s.x
            if x is None:
                x = np.concatenate(
                    (s.p, s.v, s.q, s.ba, s.bg) if inertial else (s.p, s.v, s.q, s.w)
                )
            ta, ua = _NO_IMU_T, _NO_IMU_U
            if inertial:  # the samples _propagate's interpolations read (see _fuse_replay…)
                i0 = max(bisect.bisect_right(ts, s.t) - 1, 0)
                i1 = min(bisect.bisect_right(ts, t) + 1, len(ts))
                ta, ua = np.array(ts[i0:i1]), np.array(self._imu.u[i0:i1])
            step = max(self.cfg.max_step_s, (t - s.t) / _MAX_PREDICT_STEPS)
            o = kernels.predict_state(x, inertial, s.t, t, ta, ua, step, G0)
            out = VehicleState(o[0:3], o[3:6], o[6:10], o[10:13])
        else:
            s = s.copy()
            self._propagate(s, t, with_cov=False)
            if s.inertial:
                u = self._imu.at_f(t)
                if u is None:
                    w = np.zeros(3)
                else:
                    b0, b1, b2 = s.bg.tolist()
                    w = np.array([u[3] - b0, u[4] - b1, u[5] - b2])
            else:
                w = np.array(s.w, dtype=float)
            out = VehicleState(s.p.copy(), s.v.copy(), s.q.copy(), w)
        if f is not None and not s.inertial:
            return self._carried_by_accel(out, t, f)
        return out

    def _carried_by_accel(self, st: VehicleState, t: float, f_B: F64) -> VehicleState:
        """``st`` (mocap-only model) carried over the newest pose's age with a = R_IB f_B + g e₃
        (see :meth:`state_at`); unchanged for an implausible a."""
        a = quat_to_rot(st.q_IB) @ f_B + _G_I
        if not float(np.linalg.norm(a)) <= self.cfg.accel_extrapolation_max_mps2:
            return st
        age = min(max(t - self.t_last_pose, 0.0), self.cfg.accel_extrapolation_max_s)
        return VehicleState(st.p_I + (0.5 * age * age) * a, st.v_I + a * age, st.q_IB, st.omega_B)

    def covariance(self) -> F64:
        """Error-state covariance after the newest event (15×15 inertial, 12×12 CV)."""
        if not self._log:
            raise SampleRejected(Reject.NOT_INITIALISED)
        self._fresh()
        return self._log[-1].s.P.copy()

    def biases(self) -> tuple[F64, F64]:
        """(accelerometer bias [m/s²], gyro bias [rad/s]) in Σ_B (zeros in the CV model)."""
        if not self._log:
            raise SampleRejected(Reject.NOT_INITIALISED)
        self._fresh()
        s = self._log[-1].s
        return s.ba.copy(), s.bg.copy()

    # --- internals ----------------------------------------------------------------------------

    def _reject(self, reason: Reject, nis: float = math.nan) -> FusionResult:
        self.rejections[reason] += 1
        return FusionResult(False, reason, nis)

    def _last_index_at_or_before(self, t: float) -> int:
        log = self._log
        if log and log[-1].t <= t:  # the common query: at or after the newest event
            return len(log) - 1
        return max(bisect.bisect_right(log, t, key=_ENTRY_T) - 1, 0)

    def _initialise(self, t: float, p: F64, q: F64, rdiag: F64) -> None:
        c = self.cfg
        inertial = bool(self._imu.t) and t - self._imu.t[-1] <= c.imu_timeout_s
        if inertial:
            P = np.diag(
                np.concatenate(
                    [
                        rdiag[:3],
                        [c.init_vel_std**2] * 3,
                        rdiag[3:],
                        [c.init_acc_bias_std**2] * 3,
                        [c.init_gyro_bias_std**2] * 3,
                    ]
                )
            )
        else:
            P = np.diag(
                np.concatenate(
                    [rdiag[:3], [c.init_vel_std**2] * 3, rdiag[3:], [c.init_rate_std**2] * 3]
                )
            )
        s = _State(
            t,
            p.copy(),
            np.zeros(3),
            q.copy(),
            self._ba_keep.copy(),
            self._bg_keep.copy(),
            np.zeros(3),
            _Cov.of(P),
        )
        self._log = [_Entry(t, _POSE, None, s)]
        self._stale = None
        self._gated_in_row = 0

    def _reinitialise_at(self, t: float, p: F64, q: F64, rdiag: F64) -> None:
        self.resets += 1
        self._initialise(t, p, q, rdiag)
        self._imu.prune_before(t)

    def _switch_model(self, *, inertial: bool, t: float) -> None:
        """Restart the log with the other model, seeded from the current estimate at ``t``."""
        c = self.cfg
        self._fresh()
        last = self._log[-1].s.copy()
        t = max(t, last.t)
        self._propagate(last, t)
        P9 = last.P[:9, :9]
        if inertial:
            P = np.zeros((15, 15))
            P[:9, :9] = P9
            P[9:12, 9:12] = np.eye(3) * c.init_acc_bias_std**2
            P[12:15, 12:15] = np.eye(3) * c.init_gyro_bias_std**2
            s = _State(
                t,
                last.p,
                last.v,
                last.q,
                self._ba_keep.copy(),
                self._bg_keep.copy(),
                np.zeros(3),
                _Cov.of(P),
            )
        else:
            self._ba_keep, self._bg_keep = last.ba.copy(), last.bg.copy()
            u = self._imu.at(t)
            w = (u[1] - last.bg) if u is not None else np.zeros(3)
            P = np.zeros((12, 12))
            P[:9, :9] = P9
            P[9:12, 9:12] = np.eye(3) * c.init_rate_std**2
            s = _State(t, last.p, last.v, last.q, last.ba, last.bg, w, _Cov.of(P))
        self._log = [_Entry(t, _IMU if inertial else _POSE, None, s)]
        self._stale = None

    def _insert_after(self, k: int, new: _Entry) -> None:
        """Put ``new`` into the log after log[k], in time order (its state to be recomputed)."""
        i = k + 1
        n = len(self._log)
        while i < n and self._log[i].t <= new.t:
            i += 1
        self._log.insert(i, new)

    def _mark_stale(self, k: int) -> None:
        """The states after log[k] need recomputing (by :meth:`_fresh`)."""
        self._stale = k if self._stale is None else min(self._stale, k)

    def _fresh(self) -> None:
        """Recompute the states the log holds as stale (see :meth:`predict`)."""
        if self._stale is not None:
            self._replay(self._stale, None)

    def _replay(
        self,
        k: int,
        new: _Entry | None,
        s_at_new: _State | None = None,
        fused: tuple[F64, F64] | None = None,
    ) -> None:
        """Keep log[:k+1], insert ``new`` in time order, recompute every state after log[k].

        ``s_at_new``: log[k]'s state already propagated to ``new.t`` (saves one propagation);
        ``fused``: (δx, P⁺) of the pose ``new`` at ``s_at_new``, already computed (by the gate)."""
        tail = self._log[k + 1 :]
        del self._log[k + 1 :]
        i = -1
        if new is not None:
            i = 0
            while i < len(tail) and tail[i].t <= new.t:
                i += 1
            tail.insert(i, new)
        s = self._log[k].s.copy()
        for j, e in enumerate(tail):
            first = j == 0 and i == 0 and s_at_new is not None
            if first:
                assert s_at_new is not None
                s = s_at_new.copy()
            else:
                self._propagate(s, e.t)
            if first and fused is not None:
                self._inject(s, fused[0].tolist(), s.cov.n)
                s.P = fused[1]
            elif e.kind == _POSE and e.z is not None:
                self._update(s, *e.z)
            elif e.kind == _RATE and e.z is not None and not s.inertial:
                self._update_rate(s, e.z[0], e.z[2])
            e.s = s.copy()
            self._log.append(e)
        if self._stale is not None and self._stale >= k:
            self._stale = None  # every state after log[k] is recomputed

    def _prune(self) -> None:
        log = self._log
        t_keep = log[-1].t - self.cfg.horizon_s
        imu_t = self._imu.t
        if (len(log) < 2 or log[1].t > t_keep) and (len(imu_t) < 2 or imu_t[1] > log[0].t):
            return  # nothing to drop
        # the last entry at or before t_keep, scanning from the front (usually one to drop)
        i, n = 0, len(log)
        while i + 1 < n and log[i + 1].t <= t_keep:
            i += 1
        if i > 0:
            if self._stale is not None:
                if self._stale < i:  # the base of the stale states would go: recompute first
                    self._fresh()
                else:
                    self._stale -= i
            del self._log[:i]
        self._imu.prune_before(self._log[0].t)

    def _propagate(self, s: _State, t: float, with_cov: bool = True) -> None:
        """Move ``s`` forward to time ``t`` (sub-stepped; IMU interpolated at mid-step).

        A prediction only (``with_cov`` False, :meth:`state_at`) takes at most
        ``_MAX_PREDICT_STEPS`` sub-steps: with no event for a long time (mocap and the FC link
        both gone) each cycle would otherwise step the whole growing gap again, and the loop
        that asks falls behind more with every cycle. That far out the estimate is an
        extrapolation the failsafes already distrust."""
        step = self.cfg.max_step_s
        if not with_cov:
            step = max(step, (t - s.t) / _MAX_PREDICT_STEPS)
        while t - s.t > 1e-12:
            dt = min(t - s.t, step)
            if s.inertial:
                u = self._imu.at_f(s.t + 0.5 * dt)
                assert u is not None
                self._step_inertial(s, dt, u, with_cov)
            else:
                self._step_cv(s, dt, with_cov)
            s.t += dt

    def _step_inertial(
        self,
        s: _State,
        dt: float,
        u: tuple[float, float, float, float, float, float],
        with_cov: bool,
    ) -> None:
        # Written out in floats: numpy's per-call cost dominates 3-vector and 3×3 algebra.
        ax, ay, az, gx, gy, gz = u
        bax, bay, baz = s.ba.tolist()
        bgx, bgy, bgz = s.bg.tolist()
        qw, qx, qy, qz = s.q.tolist()
        # R = R(q), q unit
        r00, r01, r02 = (
            1 - 2 * (qy * qy + qz * qz),
            2 * (qx * qy - qw * qz),
            2 * (qx * qz + qw * qy),
        )
        r10, r11, r12 = (
            2 * (qx * qy + qw * qz),
            1 - 2 * (qx * qx + qz * qz),
            2 * (qy * qz - qw * qx),
        )
        r20, r21, r22 = (
            2 * (qx * qz - qw * qy),
            2 * (qy * qz + qw * qx),
            1 - 2 * (qx * qx + qy * qy),
        )
        a0, a1, a2 = ax - bax, ay - bay, az - baz  # a_B
        t0, t1, t2 = (gx - bgx) * dt, (gy - bgy) * dt, (gz - bgz) * dt  # θ
        # dq = Exp(θ) (quat_exp)
        ang = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        if ang < 1e-12:
            dw, dx, dy, dz = 1.0, 0.5 * t0, 0.5 * t1, 0.5 * t2
        else:
            sa = math.sin(0.5 * ang) / ang
            dw, dx, dy, dz = math.cos(0.5 * ang), sa * t0, sa * t1, sa * t2
        # Velocity increment with the attitude at mid-step: R Exp(θ/2) a_B ≈ R (a_B + ½ θ × a_B).
        m0 = (a0 + 0.5 * (t1 * a2 - t2 * a1)) * dt
        m1 = (a1 + 0.5 * (t2 * a0 - t0 * a2)) * dt
        m2 = (a2 + 0.5 * (t0 * a1 - t1 * a0)) * dt
        dv0 = r00 * m0 + r01 * m1 + r02 * m2
        dv1 = r10 * m0 + r11 * m1 + r12 * m2
        dv2 = r20 * m0 + r21 * m1 + r22 * m2 + G0 * dt
        vx, vy, vz = s.v.tolist()
        px, py, pz = s.p.tolist()
        s.p = np.array(
            [px + (vx + 0.5 * dv0) * dt, py + (vy + 0.5 * dv1) * dt, pz + (vz + 0.5 * dv2) * dt]
        )
        s.v = np.array([vx + dv0, vy + dv1, vz + dv2])
        # q ⊗ dq, normalised, w ≥ 0
        nw = qw * dw - qx * dx - qy * dy - qz * dz
        nx = qw * dx + qx * dw + qy * dz - qz * dy
        ny = qw * dy - qx * dz + qy * dw + qz * dx
        nz = qw * dz + qx * dy - qy * dx + qz * dw
        n = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        if nw < 0.0:
            n = -n
        s.q = np.array([nw / n, nx / n, ny / n, nz / n])
        if not with_cov:
            return
        # F P Fᵀ + Q dt, computed when first needed (see _Cov) from R, a_B and dq
        s.cov = s.cov.then(
            (r00, r01, r02, r10, r11, r12, r20, r21, r22, a0, a1, a2, dw, dx, dy, dz), self._q15, dt
        )

    def _step_cv(self, s: _State, dt: float, with_cov: bool) -> None:
        # The nominal step in floats; F P Fᵀ + Q by one kernel or by flat-index numpy calls.
        w0, w1, w2 = s.w.tolist()
        dw, dx, dy, dz = _exp_f(w0 * dt, w1 * dt, w2 * dt)
        px, py, pz = s.p.tolist()
        vx, vy, vz = s.v.tolist()
        s.p = np.array([px + vx * dt, py + vy * dt, pz + vz * dt])
        s.q = _qmul_unit(s.q, dw, dx, dy, dz)
        if not with_cov:
            return
        c = self.cfg
        qa, qw = c.cv_acc_density**2, c.cv_angacc_density**2
        if kernels.ENABLED:
            s.P = kernels.cov_step_cv(s.P, dw, dx, dy, dz, dt, qa, qw)
            return
        # F = I but δp/δv = δθ/δω = I dt and the attitude block R(dq)ᵀ
        F = _EYE12.copy()
        F.put(_F_CV_FLAT, (dt, dt, dt, *_rot_t_f(dw, dx, dy, dz), dt, dt, dt))
        P = F @ s.P @ F.T
        # Discretised white-noise acceleration (position/velocity and angle/rate pairs).
        d3, d2 = dt**3 / 3.0, dt**2 / 2.0
        P.ravel()[_Q_CV_FLAT] += (qa * d3, qa * d2, qa * d2, qa * dt) * 3 + (
            qw * d3,
            qw * d2,
            qw * d2,
            qw * dt,
        ) * 3
        s.P = 0.5 * (P + P.T)

    @staticmethod
    def _residual(s: _State, p: F64, q: F64) -> F64:
        """[p − p̂; Log(q̂⁻¹ ⊗ q)] (quat_log of the conjugate product, in floats)."""
        pw, px, py, pz = s.q.tolist()
        mw, mx, my, mz = q.tolist()
        # conj(q̂) ⊗ q
        w = pw * mw + px * mx + py * my + pz * mz
        x = pw * mx - px * mw - py * mz + pz * my
        y = pw * my + px * mz - py * mw - pz * mx
        z = pw * mz - px * my + py * mx - pz * mw
        if w < 0.0:
            w, x, y, z = -w, -x, -y, -z
        sn = math.sqrt(x * x + y * y + z * z)
        k = 2.0 if sn < 1e-12 else 2.0 * math.atan2(sn, w) / sn
        a0, a1, a2 = p.tolist()
        b0, b1, b2 = s.p.tolist()
        return np.array([a0 - b0, a1 - b1, a2 - b2, k * x, k * y, k * z])

    def _innovation(self, s: _State, p: F64, q: F64, rdiag: F64) -> tuple[F64, F64, F64, float]:
        """(r, P Hᵀ, S⁻¹, NIS) of a pose measurement. The gate and the update of one pose see the
        same state and covariance (``update_pose`` gates on the state it then fuses into): the
        last result is kept and reused when ``s.P`` is the same array (never changed in place)."""
        if kernels.ENABLED:  # no S⁻¹ to share: the kernels recompute S (cheaper than a cache)
            P0 = s.P
            r = self._residual(s, p, q)
            return r, P0, P0, kernels.pose_nis(P0, r, rdiag)
        key = (s.P, s.p, s.q, p, q, rdiag)
        c = self._innov_cache
        if c is not None and all(a is b for a, b in zip(c[0], key, strict=True)):
            return c[1]
        r = self._residual(s, p, q)
        P0 = s.P
        if P0.shape[0] == 15:
            PHt, S = P0.take(_TAKE_PHT15), P0.take(_TAKE_HPHT)
        else:
            PHt, S = P0.take(_TAKE_PHT12), P0.take(_TAKE_HPHT12)
        S.ravel()[::7] += rdiag
        S_inv = inv_small(S)
        out = (r, PHt, S_inv, float(r @ S_inv @ r))
        self._innov_cache = (key, out)
        return out

    def _nis(self, s: _State, p: F64, q: F64, rdiag: F64) -> float:
        return self._innovation(s, p, q, rdiag)[3]

    def _update(self, s: _State, p: F64, q: F64, rdiag: F64) -> None:
        """Pose update: H selects δp and δθ; Joseph form keeps P symmetric PSD."""
        n = s.P.shape[0]
        if kernels.ENABLED:
            dxa, P_new = kernels.pose_update(s.P, self._residual(s, p, q), rdiag)
            self._inject(s, dxa.tolist(), n)
            s.P = P_new
            return
        r, PHt, S_inv, _ = self._innovation(s, p, q, rdiag)
        self._innov_cache = None
        K = PHt @ S_inv  # S symmetric: K = P Hᵀ S⁻¹
        dx = (K @ r).tolist()
        # Joseph form (I − KH) P (I − KH)ᵀ + K R Kᵀ, with (I − KH) P = P − K (P Hᵀ)ᵀ =: A and
        # A (I − KH)ᵀ + K R Kᵀ = A − (A Hᵀ − K R) Kᵀ.
        A = s.P - K @ PHt.T
        P = A - (A.take(_TAKE_PHT15 if n == 15 else _TAKE_PHT12) - K * rdiag) @ K.T
        self._inject(s, dx, n)
        d0, d1, d2 = dx[6], dx[7], dx[8]
        # G = I except its attitude block I − ½ S(δθ): P ← G P Gᵀ, then symmetrised.
        G = _EYE15.copy() if n == 15 else np.eye(n)
        # the attitude block by flat index (np.put: one C call, a slice assignment costs twice it)
        G.put(
            _G_ATT15 if n == 15 else _G_ATT12,
            (1.0, 0.5 * d2, -0.5 * d1, -0.5 * d2, 1.0, 0.5 * d0, 0.5 * d1, -0.5 * d0, 1.0),
        )
        P = G @ P @ G.T
        s.P = 0.5 * (P + P.T)

    @staticmethod
    def _inject(s: _State, dx: list[float], n: int) -> None:
        """Add the error-state correction δx to the nominal state (attitude: q ⊗ Exp(δθ))."""
        p0, p1, p2 = s.p.tolist()
        s.p = np.array([p0 + dx[0], p1 + dx[1], p2 + dx[2]])
        v0, v1, v2 = s.v.tolist()
        s.v = np.array([v0 + dx[3], v1 + dx[4], v2 + dx[5]])
        d0, d1, d2 = dx[6], dx[7], dx[8]
        s.q = _qmul_exp(s.q, d0, d1, d2)
        if n == 15:
            b0, b1, b2 = s.ba.tolist()
            s.ba = np.array([b0 + dx[9], b1 + dx[10], b2 + dx[11]])
            g0, g1, g2 = s.bg.tolist()
            s.bg = np.array([g0 + dx[12], g1 + dx[13], g2 + dx[14]])
        else:
            w0, w1, w2 = s.w.tolist()
            s.w = np.array([w0 + dx[9], w1 + dx[10], w2 + dx[11]])

    @staticmethod
    def _update_rate(s: _State, w: F64, rdiag: F64) -> None:
        """CV model: direct measurement of ω_B (H selects δω), Joseph form."""
        r = w - s.w
        PHt = s.P[:, _RATE_IDX]
        S = PHt[_RATE_IDX, :] + np.diag(rdiag)
        K = np.linalg.solve(S, PHt.T).T
        dx = K @ r
        IKH = np.eye(12)
        IKH[:, _RATE_IDX] -= K
        P = IKH @ s.P @ IKH.T + (K * rdiag) @ K.T
        s.p = s.p + dx[0:3]
        s.v = s.v + dx[3:6]
        dth = dx[6:9]
        s.q = _normalise(quat_mul(s.q, quat_exp(dth)))
        s.w = s.w + dx[9:12]
        Gb = _I3 - 0.5 * skew(dth)
        P[6:9, :] = Gb @ P[6:9, :]
        P[:, 6:9] = P[:, 6:9] @ Gb.T
        s.P = 0.5 * (P + P.T)
