"""Compiled kernels of the control cycle's small dense algebra (optional: numba).

The estimators' covariance algebra and the vehicle estimator's replay, the target estimator's
update, the IK (J_W's SVD and what follows it), the path generator and the outer and inner loops
are a few thousand floating-point operations spread over dozens of numpy calls (or Python float
expressions) on 3×3 … 15×15 arrays: on such sizes the per-call cost is most of the time. With the ``jit`` extra installed (numba), the
functions here are compiled once (cached on disk beside this file) and run those steps as plain
loops; without it, ``ENABLED`` is False and the callers keep their numpy forms. Each kernel states
the numpy expression it computes; ``tests/test_cycle_equivalence.py`` holds both to the reference
forms on random inputs (results agree to rounding: the same sums in another order).

``AEROGRASP_NO_JIT=1`` in the environment disables the kernels (A/B comparisons, debugging).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numpy as np

from bridge.types import F64

_Fn = TypeVar("_Fn", bound=Callable[..., Any])

_numba: Any = None
try:
    if os.environ.get("AEROGRASP_NO_JIT", "") not in ("", "0"):
        raise ImportError("disabled by AEROGRASP_NO_JIT")
    import numba as _numba
except ImportError:
    _numba = None
ENABLED = _numba is not None


def _njit(fn: _Fn) -> _Fn:
    if _numba is None:
        return fn
    return cast(_Fn, _numba.njit(cache=True, nogil=True, error_model="numpy")(fn))


# --- frames ------------------------------------------------------------------------------------


@_njit
def quat_to_rot(q: F64) -> F64:
    """``frames.quat_to_rot`` of a (w, x, y, z) array, normalised first, the same arithmetic; NaN
    in R[0, 0] when its norm is not finite or below 1e-9 (no rotation)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    n = math.sqrt(w * w + x * x + y * y + z * z)
    R = np.empty((3, 3))
    if not (math.isfinite(n) and n >= 1e-9):
        R[0, 0] = math.nan
        return R
    w, x, y, z = w / n, x / n, y / n, z / n
    R[0, 0], R[0, 1], R[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    R[1, 0], R[1, 1], R[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    R[2, 0], R[2, 1], R[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    return R


# --- vehicle ESKF (15-state inertial, 12-state constant-velocity) ------------------------------

# The inertial step's F as 45 (row, column) entries: the identity outside the attitude block,
# δp/δv, δv/δθ, δv/δb_a, the attitude block R(dq)ᵀ, δθ/δb_g (order of the values in
# _inertial_step_values).
_INERTIAL_NZ_ROWS = np.array(
    [0, 1, 2, 3, 4, 5, 9, 10, 11, 12, 13, 14, 0, 1, 2]
    + [3 + i for i in range(3) for _ in range(3)] * 2
    + [6 + i for i in range(3) for _ in range(3)]
    + [6, 7, 8],
    dtype=np.int64,
)
_INERTIAL_NZ_COLS = np.array(
    [0, 1, 2, 3, 4, 5, 9, 10, 11, 12, 13, 14, 3, 4, 5]
    + [6, 7, 8] * 3
    + [9, 10, 11] * 3
    + [6, 7, 8] * 3
    + [12, 13, 14],
    dtype=np.int64,
)


@_njit
def _inertial_step_values(u: Any, dt: float) -> F64:
    """F's 45 entries (order of _INERTIAL_NZ_*) from u = (R row-major, a_B, dq) of one step."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = (
        u[0],
        u[1],
        u[2],
        u[3],
        u[4],
        u[5],
        u[6],
        u[7],
        u[8],
    )
    a0, a1, a2, dw, dx, dy, dz = u[9], u[10], u[11], u[12], u[13], u[14], u[15]
    md = -dt
    v = np.empty(45)
    for i in range(12):
        v[i] = 1.0
    v[12] = dt
    v[13] = dt
    v[14] = dt
    # −dt R S(a_B)
    v[15] = md * (r01 * a2 - r02 * a1)
    v[16] = md * (r02 * a0 - r00 * a2)
    v[17] = md * (r00 * a1 - r01 * a0)
    v[18] = md * (r11 * a2 - r12 * a1)
    v[19] = md * (r12 * a0 - r10 * a2)
    v[20] = md * (r10 * a1 - r11 * a0)
    v[21] = md * (r21 * a2 - r22 * a1)
    v[22] = md * (r22 * a0 - r20 * a2)
    v[23] = md * (r20 * a1 - r21 * a0)
    # −dt R
    v[24] = md * r00
    v[25] = md * r01
    v[26] = md * r02
    v[27] = md * r10
    v[28] = md * r11
    v[29] = md * r12
    v[30] = md * r20
    v[31] = md * r21
    v[32] = md * r22
    # R(dq)ᵀ
    v[33] = 1 - 2 * (dy * dy + dz * dz)
    v[34] = 2 * (dx * dy + dw * dz)
    v[35] = 2 * (dx * dz - dw * dy)
    v[36] = 2 * (dx * dy - dw * dz)
    v[37] = 1 - 2 * (dx * dx + dz * dz)
    v[38] = 2 * (dy * dz + dw * dx)
    v[39] = 2 * (dx * dz + dw * dy)
    v[40] = 2 * (dy * dz - dw * dx)
    v[41] = 1 - 2 * (dx * dx + dy * dy)
    v[42] = md
    v[43] = md
    v[44] = md
    return v


@_njit
def _sandwich_sparse(P: F64, rows: Any, cols: Any, vals: F64) -> F64:
    """F P Fᵀ for F given by its nonzero entries (rows[e], cols[e], vals[e])."""
    n = P.shape[0]
    FP = np.zeros((n, n))
    for e in range(rows.shape[0]):
        r, c, f = rows[e], cols[e], vals[e]
        for j in range(n):
            FP[r, j] += f * P[c, j]
    out = np.zeros((n, n))
    for e in range(rows.shape[0]):
        r, c, f = rows[e], cols[e], vals[e]
        for i in range(n):
            out[i, r] += FP[i, c] * f
    return out


@_njit
def cov_step_inertial(P: F64, u: Any, q_rate: F64, dt: float) -> F64:
    """F P Fᵀ + diag(q_rate) dt of one inertial step (F from ``u`` = (R, a_B, dq), as
    ``estimator._inertial_F``)."""
    out = _sandwich_sparse(P, _INERTIAL_NZ_ROWS, _INERTIAL_NZ_COLS, _inertial_step_values(u, dt))
    for i in range(P.shape[0]):
        out[i, i] += q_rate[i] * dt
    return out


@_njit
def cov_chain_inertial(P: F64, U: F64, dts: F64, q_rate: F64) -> F64:
    """The covariances after each of k inertial steps from ``P`` (k×n×n): step i is
    :func:`cov_step_inertial` with u = U[i] (k×16) and dts[i], the same arithmetic in one call."""
    k = U.shape[0]
    n = P.shape[0]
    out = np.empty((k, n, n))
    cur = P
    for i in range(k):
        cur = _sandwich_sparse(
            cur, _INERTIAL_NZ_ROWS, _INERTIAL_NZ_COLS, _inertial_step_values(U[i], dts[i])
        )
        for a in range(n):
            cur[a, a] += q_rate[a] * dts[i]
        out[i] = cur
    return out


# The constant-velocity step's F (12×12) as 24 (row, column) entries: the identity outside the
# attitude block, δp/δv, R(dq)ᵀ, δθ/δω (order of the values in cov_step_cv).
_CV_NZ_ROWS = np.array(
    [0, 1, 2, 3, 4, 5, 9, 10, 11, 0, 1, 2]
    + [6 + i for i in range(3) for _ in range(3)]
    + [6, 7, 8],
    dtype=np.int64,
)
_CV_NZ_COLS = np.array(
    [0, 1, 2, 3, 4, 5, 9, 10, 11, 3, 4, 5] + [6, 7, 8] * 3 + [9, 10, 11], dtype=np.int64
)


@_njit
def cov_step_cv(
    P: F64, dw: float, dx: float, dy: float, dz: float, dt: float, qa: float, qw: float
) -> F64:
    """½ (P' + P'ᵀ), P' = F P Fᵀ + Q of one constant-velocity step (F from the unit dq and dt,
    Q the discretised white-noise acceleration with densities² ``qa``, ``qw``), as
    ``VehicleEstimator._step_cv``."""
    v = np.ones(24)
    v[9] = dt
    v[10] = dt
    v[11] = dt
    v[12] = 1 - 2 * (dy * dy + dz * dz)
    v[13] = 2 * (dx * dy + dw * dz)
    v[14] = 2 * (dx * dz - dw * dy)
    v[15] = 2 * (dx * dy - dw * dz)
    v[16] = 1 - 2 * (dx * dx + dz * dz)
    v[17] = 2 * (dy * dz + dw * dx)
    v[18] = 2 * (dx * dz + dw * dy)
    v[19] = 2 * (dy * dz - dw * dx)
    v[20] = 1 - 2 * (dx * dx + dy * dy)
    v[21] = dt
    v[22] = dt
    v[23] = dt
    out = _sandwich_sparse(P, _CV_NZ_ROWS, _CV_NZ_COLS, v)
    d3, d2 = dt**3 / 3.0, dt**2 / 2.0
    for a0 in (0, 6):
        qd = qa if a0 == 0 else qw
        for j in range(3):
            a, b = a0 + j, a0 + 3 + j
            out[a, a] += qd * d3
            out[a, b] += qd * d2
            out[b, a] += qd * d2
            out[b, b] += qd * dt
    n = P.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            t = 0.5 * (out[i, j] + out[j, i])
            out[i, j] = t
            out[j, i] = t
    return out


@_njit
def _chol_inv(S: F64) -> F64:
    """S⁻¹ of a symmetric positive-definite matrix by Cholesky (NaNs if S is not SPD)."""
    m = S.shape[0]
    L = np.zeros((m, m))
    for j in range(m):
        d = S[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return np.full((m, m), np.nan)
        L[j, j] = math.sqrt(d)
        for i in range(j + 1, m):
            s = S[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    # L⁻¹ (lower), then S⁻¹ = L⁻ᵀ L⁻¹
    Li = np.zeros((m, m))
    for j in range(m):
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, m):
            s = 0.0
            for k in range(j, i):
                s -= L[i, k] * Li[k, j]
            Li[i, j] = s / L[i, i]
    out = np.empty((m, m))
    for i in range(m):
        for j in range(i, m):
            s = 0.0
            for k in range(j, m):
                s += Li[k, i] * Li[k, j]
            out[i, j] = s
            out[j, i] = s
    return out


_POSE_IDX = np.array([0, 1, 2, 6, 7, 8], dtype=np.int64)


@_njit
def pose_nis(P: F64, r: F64, rdiag: F64) -> float:
    """rᵀ (H P Hᵀ + R)⁻¹ r, H selecting (δp, δθ) = error-state indices 0–2, 6–8."""
    S = np.empty((6, 6))
    for a in range(6):
        for b in range(6):
            S[a, b] = P[_POSE_IDX[a], _POSE_IDX[b]]
        S[a, a] += rdiag[a]
    Si = _chol_inv(S)
    nis = 0.0
    for a in range(6):
        for b in range(6):
            nis += r[a] * Si[a, b] * r[b]
    return nis


@_njit
def pose_update(P: F64, r: F64, rdiag: F64) -> tuple[F64, F64]:
    """(δx, P⁺) of a pose update: K = P Hᵀ S⁻¹, δx = K r, Joseph form
    (I − KH) P (I − KH)ᵀ + K R Kᵀ, then the attitude reset G P Gᵀ (G = I but its attitude block
    I − ½ S(δθ)) and ½ (P + Pᵀ): ``VehicleEstimator._update``."""
    return _pose_fuse(P, r, rdiag)[1:]


@_njit
def pose_fuse(P: F64, r: F64, rdiag: F64) -> tuple[float, F64, F64]:
    """(NIS, δx, P⁺): :func:`pose_nis` and :func:`pose_update` of one pose with S⁻¹ shared (the
    gate and the update of ``update_pose`` see the same state)."""
    return _pose_fuse(P, r, rdiag)


@_njit
def _pose_fuse(P: F64, r: F64, rdiag: F64) -> tuple[float, F64, F64]:
    n = P.shape[0]
    S = np.empty((6, 6))
    for a in range(6):
        for b in range(6):
            S[a, b] = P[_POSE_IDX[a], _POSE_IDX[b]]
        S[a, a] += rdiag[a]
    Si = _chol_inv(S)
    nis = 0.0
    for a in range(6):
        for b in range(6):
            nis += r[a] * Si[a, b] * r[b]
    K = np.zeros((n, 6))
    for i in range(n):
        for b in range(6):
            s = 0.0
            for a in range(6):
                s += P[i, _POSE_IDX[a]] * Si[a, b]
            K[i, b] = s
    dx = np.zeros(n)
    for i in range(n):
        s = 0.0
        for b in range(6):
            s += K[i, b] * r[b]
        dx[i] = s
    # A = P − K (P Hᵀ)ᵀ
    A = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            s = P[i, j]
            for b in range(6):
                s -= K[i, b] * P[j, _POSE_IDX[b]]
            A[i, j] = s
    # P1 = A − (A Hᵀ − K R) Kᵀ
    M = np.empty((n, 6))
    for i in range(n):
        for b in range(6):
            M[i, b] = A[i, _POSE_IDX[b]] - K[i, b] * rdiag[b]
    P1 = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            s = A[i, j]
            for b in range(6):
                s -= M[i, b] * K[j, b]
            P1[i, j] = s
    # reset: rows then columns 6..8 multiplied by Gb = I − ½ S(δθ)
    d0, d1, d2 = 0.5 * dx[6], 0.5 * dx[7], 0.5 * dx[8]
    g = np.empty((3, 3))  # entry by entry: a nested list literal costs more than the update
    g[0, 0], g[0, 1], g[0, 2] = 1.0, d2, -d1
    g[1, 0], g[1, 1], g[1, 2] = -d2, 1.0, d0
    g[2, 0], g[2, 1], g[2, 2] = d1, -d0, 1.0
    T = np.empty((3, n))
    for a in range(3):
        for j in range(n):
            T[a, j] = g[a, 0] * P1[6, j] + g[a, 1] * P1[7, j] + g[a, 2] * P1[8, j]
    for a in range(3):
        for j in range(n):
            P1[6 + a, j] = T[a, j]
    C = np.empty((n, 3))
    for i in range(n):
        for a in range(3):
            C[i, a] = P1[i, 6] * g[a, 0] + P1[i, 7] * g[a, 1] + P1[i, 8] * g[a, 2]
    for i in range(n):
        for a in range(3):
            P1[i, 6 + a] = C[i, a]
    out = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            s = 0.5 * (P1[i, j] + P1[j, i])
            out[i, j] = s
            out[j, i] = s
    return nis, dx, out


@_njit
def _imu_at(ts: F64, us: F64, t: float) -> F64:
    """``estimator._ImuLog.at_f``: the IMU value (acc, gyro) at ``t``, linear between samples,
    held before the first and after the last."""
    n = ts.shape[0]
    lo, hi = 0, n
    while lo < hi:  # bisect_right
        mid = (lo + hi) // 2
        if t < ts[mid]:
            hi = mid
        else:
            lo = mid + 1
    out = np.empty(6)
    if lo >= n or lo == 0:
        j = n - 1 if lo >= n else 0
        for c in range(6):
            out[c] = us[j, c]
        return out
    t0 = ts[lo - 1]
    a = (t - t0) / (ts[lo] - t0)
    for c in range(6):
        out[c] = us[lo - 1, c] + a * (us[lo, c] - us[lo - 1, c])
    return out


@_njit
def _inertial_nominal(x: F64, dt: float, u: F64, g: float, uF: F64) -> None:
    """``VehicleEstimator._step_inertial``'s nominal step on x = (p, v, q, b_a, b_g) in place;
    writes (R row-major, a_B, dq) of the step, from which F follows, to ``uF``."""
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)
    r10, r11, r12 = 2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
    r20, r21, r22 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)
    a0, a1, a2 = u[0] - x[10], u[1] - x[11], u[2] - x[12]  # a_B
    t0, t1, t2 = (u[3] - x[13]) * dt, (u[4] - x[14]) * dt, (u[5] - x[15]) * dt  # θ
    ang = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    if ang < 1e-12:
        dw, dx, dy, dz = 1.0, 0.5 * t0, 0.5 * t1, 0.5 * t2
    else:
        sa = math.sin(0.5 * ang) / ang
        dw, dx, dy, dz = math.cos(0.5 * ang), sa * t0, sa * t1, sa * t2
    # velocity increment with the attitude at mid-step: R (a_B + ½ θ × a_B) dt
    m0 = (a0 + 0.5 * (t1 * a2 - t2 * a1)) * dt
    m1 = (a1 + 0.5 * (t2 * a0 - t0 * a2)) * dt
    m2 = (a2 + 0.5 * (t0 * a1 - t1 * a0)) * dt
    dv0 = r00 * m0 + r01 * m1 + r02 * m2
    dv1 = r10 * m0 + r11 * m1 + r12 * m2
    dv2 = r20 * m0 + r21 * m1 + r22 * m2 + g * dt
    vx, vy, vz = x[3], x[4], x[5]
    x[0] = x[0] + (vx + 0.5 * dv0) * dt
    x[1] = x[1] + (vy + 0.5 * dv1) * dt
    x[2] = x[2] + (vz + 0.5 * dv2) * dt
    x[3], x[4], x[5] = vx + dv0, vy + dv1, vz + dv2
    nw = qw * dw - qx * dx - qy * dy - qz * dz
    nx = qw * dx + qx * dw + qy * dz - qz * dy
    ny = qw * dy - qx * dz + qy * dw + qz * dx
    nz = qw * dz + qx * dy - qy * dx + qz * dw
    n = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    if nw < 0.0:
        n = -n
    x[6], x[7], x[8], x[9] = nw / n, nx / n, ny / n, nz / n
    uF[0], uF[1], uF[2], uF[3], uF[4], uF[5] = r00, r01, r02, r10, r11, r12
    uF[6], uF[7], uF[8], uF[9], uF[10], uF[11] = r20, r21, r22, a0, a1, a2
    uF[12], uF[13], uF[14], uF[15] = dw, dx, dy, dz


@_njit
def _propagate_inertial(
    x: F64, P: F64, t0: float, t: float, ts: F64, us: F64, q_rate: F64, step: float, g: float
) -> tuple[float, F64]:
    """``VehicleEstimator._propagate`` with the covariance (inertial model): x in place from
    ``t0`` to ``t`` in sub-steps of at most ``step``, the IMU interpolated at mid-step; returns
    (the time reached, the covariance)."""
    uF = np.empty(16)
    st = t0
    while t - st > 1e-12:
        dt = min(t - st, step)
        _inertial_nominal(x, dt, _imu_at(ts, us, st + 0.5 * dt), g, uF)
        P = _sandwich_sparse(P, _INERTIAL_NZ_ROWS, _INERTIAL_NZ_COLS, _inertial_step_values(uF, dt))
        for a in range(P.shape[0]):
            P[a, a] += q_rate[a] * dt
        st += dt
    return st, P


@_njit
def pose_replay_inertial(
    x0: F64,
    P0: F64,
    t0: float,
    t: float,
    z_p: F64,
    z_q: F64,
    rdiag: F64,
    tail_t: F64,
    ts: F64,
    us: F64,
    q_rate: F64,
    prm: F64,
) -> tuple[float, bool, F64, F64]:
    """A delayed pose fused at its capture time and the log after it replayed, inertial model,
    in one call: the state x0 = (p, v, q, b_a, b_g) with covariance P0 at ``t0`` propagated to the
    capture time ``t``, gated (NIS), updated (``_pose_fuse``, the correction injected as
    ``VehicleEstimator._inject``) and propagated to each later event's time ``tail_t`` (IMU
    samples ``ts``, ``us`` (acc, gyro)); the same arithmetic as ``update_pose`` → ``_replay``
    with the covariances computed at once. ``prm``: (max_step_s, gate_nis, g). Returns (NIS,
    gated, X, Ps): X (1 + len(tail_t)) × 17 rows (t, p, v, q, b_a, b_g) and their covariances
    Ps, the pose's state first; gated (NIS above the gate): nothing after the NIS computed."""
    m = tail_t.shape[0]
    X = np.empty((m + 1, 17))
    Ps = np.empty((m + 1, 15, 15))
    step, gate, g = prm[0], prm[1], prm[2]
    x = x0.copy()
    st, P = _propagate_inertial(x, P0, t0, t, ts, us, q_rate, step, g)
    r = _pose_residual(x, z_p, z_q)
    nis, dxa, P = _pose_fuse(P, r, rdiag)
    if nis > gate:
        return nis, True, X, Ps
    # inject δx (attitude: normalise(q ⊗ Exp(δθ)), w ≥ 0)
    for i in range(6):
        x[i] += dxa[i]
    for i in range(9, 15):
        x[i + 1] += dxa[i]
    t0_, t1_, t2_ = dxa[6], dxa[7], dxa[8]
    ang = math.sqrt(t0_ * t0_ + t1_ * t1_ + t2_ * t2_)
    if ang < 1e-12:
        dw, dx, dy, dz = 1.0, 0.5 * t0_, 0.5 * t1_, 0.5 * t2_
    else:
        sa = math.sin(0.5 * ang) / ang
        dw, dx, dy, dz = math.cos(0.5 * ang), sa * t0_, sa * t1_, sa * t2_
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    nw = qw * dw - qx * dx - qy * dy - qz * dz
    nx = qw * dx + qx * dw + qy * dz - qz * dy
    ny = qw * dy - qx * dz + qy * dw + qz * dx
    nz = qw * dz + qx * dy - qy * dx + qz * dw
    n = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    if nw < 0.0:
        n = -n
    x[6], x[7], x[8], x[9] = nw / n, nx / n, ny / n, nz / n
    X[0, 0] = st
    X[0, 1:] = x
    Ps[0] = P
    for j in range(m):
        st, P = _propagate_inertial(x, P, st, tail_t[j], ts, us, q_rate, step, g)
        X[j + 1, 0] = st
        X[j + 1, 1:] = x
        Ps[j + 1] = P
    return nis, False, X, Ps


@_njit
def pose_fuse_cv(
    x0: F64,
    P0: F64,
    t0: float,
    t: float,
    z_p: F64,
    z_q: F64,
    rdiag: F64,
    prm: F64,
) -> tuple[float, bool, F64, F64]:
    """The newest pose fused in the constant-velocity model, in one call: the state x0 = (p, v,
    q, ω_B) with covariance P0 at ``t0`` propagated to the capture time ``t`` (sub-steps of at most
    max_step_s, ``VehicleEstimator._step_cv`` with :func:`cov_step_cv`), gated (NIS), updated
    (``_pose_fuse``) and the correction injected (``VehicleEstimator._inject``): the same
    arithmetic as ``update_pose`` with no later event to replay. ``prm``: (max_step_s, gate_nis,
    cv_acc_density², cv_angacc_density²). Returns (NIS, gated, X, Ps) as
    :func:`pose_replay_inertial` (one row: t, p, v, q, ω_B)."""
    X = np.empty((1, 14))
    Ps = np.empty((1, 12, 12))
    step, gate, qa, qw = prm[0], prm[1], prm[2], prm[3]
    x = x0.copy()
    P = P0
    st = t0
    while t - st > 1e-12:
        dt = min(t - st, step)
        a0, a1, a2 = x[10] * dt, x[11] * dt, x[12] * dt
        ang = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        if ang < 1e-12:
            dw, dx, dy, dz = 1.0, 0.5 * a0, 0.5 * a1, 0.5 * a2
        else:
            sa = math.sin(0.5 * ang) / ang
            dw, dx, dy, dz = math.cos(0.5 * ang), sa * a0, sa * a1, sa * a2
        x[0], x[1], x[2] = x[0] + x[3] * dt, x[1] + x[4] * dt, x[2] + x[5] * dt
        _qmul_unit_into(x, dw, dx, dy, dz)
        P = cov_step_cv(P, dw, dx, dy, dz, dt, qa, qw)
        st += dt
    r = _pose_residual(x, z_p, z_q)
    nis, dxa, P = _pose_fuse(P, r, rdiag)
    if nis > gate:
        return nis, True, X, Ps
    for i in range(6):
        x[i] += dxa[i]
    _qmul_exp_into(x, dxa[6], dxa[7], dxa[8])
    for i in range(3):
        x[10 + i] += dxa[9 + i]
    X[0, 0] = st
    X[0, 1:] = x
    Ps[0] = P
    return nis, False, X, Ps


@_njit
def _qmul_unit_into(x: F64, dw: float, dx: float, dy: float, dz: float) -> None:
    """x[6:10] ← normalise(x[6:10] ⊗ dq) with w ≥ 0 (``estimator._qmul_unit``)."""
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    nw = qw * dw - qx * dx - qy * dy - qz * dz
    nx = qw * dx + qx * dw + qy * dz - qz * dy
    ny = qw * dy - qx * dz + qy * dw + qz * dx
    nz = qw * dz + qx * dy - qy * dx + qz * dw
    n = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    if nw < 0.0:
        n = -n
    x[6], x[7], x[8], x[9] = nw / n, nx / n, ny / n, nz / n


@_njit
def _qmul_exp_into(x: F64, t0: float, t1: float, t2: float) -> None:
    """x[6:10] ← normalise(x[6:10] ⊗ Exp(θ)) with w ≥ 0 (``estimator._qmul_exp``)."""
    ang = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    if ang < 1e-12:
        _qmul_unit_into(x, 1.0, 0.5 * t0, 0.5 * t1, 0.5 * t2)
    else:
        sa = math.sin(0.5 * ang) / ang
        _qmul_unit_into(x, math.cos(0.5 * ang), sa * t0, sa * t1, sa * t2)


@_njit
def _pose_residual(x: F64, z_p: F64, z_q: F64) -> F64:
    """[p − p̂; Log(q̂⁻¹ ⊗ q)] with p̂ = x[0:3], q̂ = x[6:10] (``VehicleEstimator._residual``)."""
    pw, px, py, pz = x[6], x[7], x[8], x[9]
    mw, mx, my, mz = z_q[0], z_q[1], z_q[2], z_q[3]
    w = pw * mw + px * mx + py * my + pz * mz
    qx = pw * mx - px * mw - py * mz + pz * my
    qy = pw * my + px * mz - py * mw - pz * mx
    qz = pw * mz - px * my + py * mx - pz * mw
    if w < 0.0:
        w, qx, qy, qz = -w, -qx, -qy, -qz
    sn = math.sqrt(qx * qx + qy * qy + qz * qz)
    k = 2.0 if sn < 1e-12 else 2.0 * math.atan2(sn, w) / sn
    return np.array([z_p[0] - x[0], z_p[1] - x[1], z_p[2] - x[2], k * qx, k * qy, k * qz])


@_njit
def predict_state(
    x0: F64, inertial: bool, t0: float, t: float, ts: F64, us: F64, step: float, g: float
) -> F64:
    """``VehicleEstimator.state_at``'s prediction: the nominal state x0 — (p, v, q, b_a, b_g)
    inertial, (p, v, q, ω_B) constant-velocity — from ``t0`` to ``t`` in sub-steps of at most
    ``step`` (``_propagate`` without the covariance; the IMU samples ``ts``, ``us`` interpolated
    at mid-step), then the body rate at ``t`` (inertial: the gyro there less b_g). Returns
    (p, v, q, ω_B) (13)."""
    x = x0.copy()
    uF = np.empty(16)
    st = t0
    while t - st > 1e-12:
        dt = min(t - st, step)
        if inertial:
            _inertial_nominal(x, dt, _imu_at(ts, us, st + 0.5 * dt), g, uF)
        else:
            a0, a1, a2 = x[10] * dt, x[11] * dt, x[12] * dt
            ang = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            if ang < 1e-12:
                dw, dx, dy, dz = 1.0, 0.5 * a0, 0.5 * a1, 0.5 * a2
            else:
                sa = math.sin(0.5 * ang) / ang
                dw, dx, dy, dz = math.cos(0.5 * ang), sa * a0, sa * a1, sa * a2
            x[0], x[1], x[2] = x[0] + x[3] * dt, x[1] + x[4] * dt, x[2] + x[5] * dt
            _qmul_unit_into(x, dw, dx, dy, dz)
        st += dt
    out = np.empty(13)
    for i in range(10):
        out[i] = x[i]
    if inertial:
        u = _imu_at(ts, us, t)
        out[10], out[11], out[12] = u[3] - x[13], u[4] - x[14], u[5] - x[15]
    else:
        out[10], out[11], out[12] = x[10], x[11], x[12]
    return out


# --- target EKF (8 states, coordinated turn) ---------------------------------------------------

_TGT_H = np.array([0, 1, 2, 6], dtype=np.int64)
# F's nonzero entries: the identity but rows 3–4's diagonal, then the model's entries in the order
# target_estimator writes them.
_TGT_NZ_ROWS = np.array(
    [0, 1, 2, 5, 6, 7, 0, 0, 1, 1, 3, 3, 4, 4, 3, 4, 0, 1, 2, 6], dtype=np.int64
)
_TGT_NZ_COLS = np.array(
    [0, 1, 2, 5, 6, 7, 3, 4, 3, 4, 3, 4, 3, 4, 7, 7, 7, 7, 5, 7], dtype=np.int64
)
_TGT_Q_PAIRS = np.array([[0, 3], [1, 4], [2, 5], [6, 7]], dtype=np.int64)


@_njit
def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@_njit
def target_pose_fuse(
    p: F64,
    q: F64,
    t: float,
    t_last: float,
    x: F64,
    P: F64,
    max_step: float,
    qd: F64,
    rdiag: F64,
) -> tuple[bool, float, F64, F64, float, float]:
    """``TargetEstimator.update_pose`` of an initialised filter up to its gate, in one call: the
    pose's checks (``estimator.check_pose``: finite, shapes, |‖q‖ − 1| ≤ 1e-2, then q normalised
    with w ≥ 0), its Z-Y-X angles (``target_estimator._euler_of_quat``), capture time after the
    last pose's, and :func:`target_fuse` with z = (p, ψ). Returns (ok, NIS, x⁺, P⁺, φ, θ); ok
    False: a check failed (nothing else computed: the caller's general path finds the reason)."""
    nan = math.nan
    if not (
        math.isfinite(t)
        and t > t_last
        and p.shape[0] == 3
        and q.shape[0] == 4
        and math.isfinite(p[0])
        and math.isfinite(p[1])
        and math.isfinite(p[2])
        and math.isfinite(q[0])
        and math.isfinite(q[1])
        and math.isfinite(q[2])
        and math.isfinite(q[3])
    ):
        return False, nan, x, P, nan, nan
    w, qx, qy, qz = q[0], q[1], q[2], q[3]
    n = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
    if abs(n - 1.0) > 1e-2:
        return False, nan, x, P, nan, nan
    n = n if w >= 0.0 else -n
    w, qx, qy, qz = w / n, qx / n, qy / n, qz / n
    # _euler_of_quat (which normalises once more)
    n2 = w * w + qx * qx + qy * qy + qz * qz
    r2 = math.sqrt(n2)
    w, qx, qy, qz = w / r2, qx / r2, qy / r2, qz / r2
    theta = -math.asin(max(-1.0, min(1.0, 2 * (qx * qz - w * qy))))
    phi = math.atan2(2 * (qy * qz + w * qx), 1 - 2 * (qx * qx + qy * qy))
    psi = math.atan2(2 * (qx * qy + w * qz), 1 - 2 * (qy * qy + qz * qz))
    z = np.array([p[0], p[1], p[2], psi])
    nis, x1, P1 = target_fuse(x, P, t - t_last, max_step, qd, z, rdiag)
    return True, nis, x1, P1, phi, theta


@_njit
def target_predict(x: F64, dt_total: float, max_step: float, phi: float, theta: float) -> F64:
    """``TargetEstimator.state_at``'s prediction: x over ``dt_total`` in steps of at most
    ``max_step`` (``_predict`` without the covariance), ψ wrapped, and q_IT (w, x, y, z) of
    (φ, θ, ψ) (``frames.quat_from_euler_zyx``). Returns (x (8), q (4)); NaN in q when an angle
    is not finite (the caller's general path then raises)."""
    px, py, pz, vx, vy, vz, yaw, r = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]
    while dt_total > 1e-12:
        dt = min(dt_total, max_step)
        dt_total -= dt
        cs, sn = math.cos(r * dt), math.sin(r * dt)
        vx1, vy1 = cs * vx - sn * vy, sn * vx + cs * vy
        px += 0.5 * dt * (vx + vx1)
        py += 0.5 * dt * (vy + vy1)
        pz += dt * vz
        vx, vy = vx1, vy1
        yaw += r * dt
    out = np.empty(12)
    out[0], out[1], out[2], out[3] = px, py, pz, vx
    out[4], out[5], out[6], out[7] = vy, vz, _wrap_pi(yaw), r
    psi = out[6]
    if not (math.isfinite(phi) and math.isfinite(theta) and math.isfinite(psi)):
        out[8:] = math.nan
        return out
    cf, sf = math.cos(0.5 * phi), math.sin(0.5 * phi)
    ct, st = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cp, sp = math.cos(0.5 * psi), math.sin(0.5 * psi)
    w = cp * ct * cf + sp * st * sf
    qx = cp * ct * sf - sp * st * cf
    qy = cp * st * cf + sp * ct * sf
    qz = sp * ct * cf - cp * st * sf
    n = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
    if w < 0.0:
        n = -n
    out[8], out[9], out[10], out[11] = w / n, qx / n, qy / n, qz / n
    return out


@_njit
def target_fuse(
    x: F64, P: F64, dt_total: float, max_step: float, qd: F64, z: F64, rdiag: F64
) -> tuple[float, F64, F64]:
    """(NIS, x⁺, P⁺) of one target pose z = (p, ψ): the prediction over ``dt_total`` in steps of at
    most ``max_step`` (x and F P Fᵀ + Q, as ``TargetEstimator._predict``), then the EKF update
    with the Joseph form, ψ wrapped (as ``TargetEstimator.update_pose``)."""
    px, py, pz, vx, vy, vz, yaw, r = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]
    vals = np.ones(20)
    Pc = P.copy()
    while dt_total > 1e-12:
        dt = min(dt_total, max_step)
        dt_total -= dt
        cs, sn = math.cos(r * dt), math.sin(r * dt)
        vx1, vy1 = cs * vx - sn * vy, sn * vx + cs * vy
        vals[6] = 0.5 * dt * (1 + cs)
        vals[7] = -0.5 * dt * sn
        vals[8] = 0.5 * dt * sn
        vals[9] = 0.5 * dt * (1 + cs)
        vals[10] = cs
        vals[11] = -sn
        vals[12] = sn
        vals[13] = cs
        vals[14] = -dt * vy1
        vals[15] = dt * vx1
        vals[16] = -0.5 * dt * dt * vy1
        vals[17] = 0.5 * dt * dt * vx1
        vals[18] = dt
        vals[19] = dt
        Pc = _sandwich_sparse(Pc, _TGT_NZ_ROWS, _TGT_NZ_COLS, vals)
        d3, d2 = dt**3 / 3.0, dt**2 / 2.0
        for k in range(4):
            a, b = _TGT_Q_PAIRS[k, 0], _TGT_Q_PAIRS[k, 1]
            Pc[a, a] += qd[k] * d3
            Pc[a, b] += qd[k] * d2
            Pc[b, a] += qd[k] * d2
            Pc[b, b] += qd[k] * dt
        px += 0.5 * dt * (vx + vx1)
        py += 0.5 * dt * (vy + vy1)
        pz += dt * vz
        vx, vy = vx1, vy1
        yaw += r * dt
    xp = np.array([px, py, pz, vx, vy, vz, yaw, r])
    res = np.array([z[0] - px, z[1] - py, z[2] - pz, _wrap_pi(z[3] - yaw)])
    S = np.empty((4, 4))
    for a in range(4):
        for b in range(4):
            S[a, b] = Pc[_TGT_H[a], _TGT_H[b]]
        S[a, a] += rdiag[a]
    Si = _chol_inv(S)
    nis = 0.0
    for a in range(4):
        for b in range(4):
            nis += res[a] * Si[a, b] * res[b]
    K = np.zeros((8, 4))
    for i in range(8):
        for b in range(4):
            t = 0.0
            for a in range(4):
                t += Pc[i, _TGT_H[a]] * Si[a, b]
            K[i, b] = t
    A = np.empty((8, 8))
    for i in range(8):
        for j in range(8):
            t = Pc[i, j]
            for b in range(4):
                t -= K[i, b] * Pc[j, _TGT_H[b]]
            A[i, j] = t
    P1 = np.empty((8, 8))
    for i in range(8):
        for j in range(8):
            t = A[i, j]
            for b in range(4):
                t += (K[i, b] * rdiag[b] - A[i, _TGT_H[b]]) * K[j, b]
            P1[i, j] = t
    out = np.empty((8, 8))
    for i in range(8):
        for j in range(i, 8):
            t = 0.5 * (P1[i, j] + P1[j, i])
            out[i, j] = t
            out[j, i] = t
    for i in range(8):
        t = 0.0
        for b in range(4):
            t += K[i, b] * res[b]
        xp[i] += t
    xp[6] = _wrap_pi(xp[6])
    return nis, xp, out


# --- arm IK (eqs. 27–28) after the SVD of J_W --------------------------------------------------


@_njit
def ik_solve(
    J: F64,
    U: F64,
    s: F64,
    Vt: F64,
    D_T: F64,
    D_J: F64,
    W: F64,
    V: F64,
    alpha: float,
    eps: float,
    max_null_rate: float,
    sigma_damp: float,
    lambda_max: float,
) -> tuple[F64, float, F64, float]:
    """(q̇ before limits, f, ∇f, σ_min) of eq. (27) from J and the SVD (U, s, Vᵀ) of
    J_W = D_T J D_J: ``arm_ik._analyse_svd`` (f, ∇f, the null vector n) and the two branches of
    ``ArmIk.solve`` (the SVD pseudo-inverse plus λ n; damped normal equations (AᵀA + λ²I) q̇ =
    Aᵀb, solved by Cholesky, below ``sigma_damp``)."""
    m = 6
    nj = J.shape[1]
    P = 1.0
    for i in range(m):
        P *= s[i]
    others = np.empty(m)
    acc = 1.0
    for i in range(m):
        others[i] = acc
        acc *= s[i]
    acc = 1.0
    for i in range(m - 1, -1, -1):
        others[i] *= acc
        acc *= s[i]
    # M[j] = (A_j, B_j) = Σ_i w̃_ij (∏_{l≠i} σ_l) ũ_i, ũ_i = D_T u_i, w̃_i = D_J v_i
    M = np.zeros((nj, m))
    for j in range(nj):
        for i in range(m):
            w = Vt[i, j] * D_J[j] * others[i]
            for cc in range(m):
                M[j, cc] += w * U[cc, i] * D_T[cc]
    tx = np.empty((nj, 3))
    cx = np.empty((nj, 3))
    for j in range(nj):
        a0, a1, a2, b0, b1, b2 = M[j, 0], M[j, 1], M[j, 2], M[j, 3], M[j, 4], M[j, 5]
        v0, v1, v2, w0, w1, w2 = J[0, j], J[1, j], J[2, j], J[3, j], J[4, j], J[5, j]
        tx[j, 0] = v1 * a2 - v2 * a1 + w1 * b2 - w2 * b1
        tx[j, 1] = v2 * a0 - v0 * a2 + w2 * b0 - w0 * b2
        tx[j, 2] = v0 * a1 - v1 * a0 + w0 * b1 - w1 * b0
        cx[j, 0] = w1 * a2 - w2 * a1
        cx[j, 1] = w2 * a0 - w0 * a2
        cx[j, 2] = w0 * a1 - w1 * a0
    dP = np.zeros(nj)
    s0 = s1 = s2 = 0.0
    for k in range(nj - 1, -1, -1):
        dP[k] = J[3, k] * s0 + J[4, k] * s1 + J[5, k] * s2
        s0 += tx[k, 0]
        s1 += tx[k, 1]
        s2 += tx[k, 2]
    s0 = s1 = s2 = 0.0
    for k in range(nj):
        s0 += cx[k, 0]
        s1 += cx[k, 1]
        s2 += cx[k, 2]
        dP[k] -= J[0, k] * s0 + J[1, k] * s1 + J[2, k] * s2
    f = 1.0 / (P + eps)
    ff = f * f
    grad = np.empty(nj)
    for k in range(nj):
        grad[k] = -dP[k] * ff
    n = np.empty(nj)
    nn = 0.0
    for j in range(nj):
        n[j] = D_J[j] * Vt[m, j]
        nn += n[j] * n[j]
    nn = math.sqrt(nn)
    for j in range(nj):
        n[j] /= nn
    smin = s[m - 1]
    # eq. (27): [J; (W n)ᵀ] q̇ = [V_d; c], c the capped self-motion rhs
    Wn = np.empty(nj)
    ng = 0.0
    nWn = 0.0
    nmax = 0.0
    for j in range(nj):
        Wn[j] = W[j] * n[j]
        ng += n[j] * grad[j]
        nWn += n[j] * Wn[j]
        nmax = max(nmax, abs(n[j]))
    c = -alpha * ng
    c_max = max_null_rate * nWn / max(nmax, 1e-12)
    c = max(-c_max, min(c_max, c))
    dq = np.empty(nj)
    if smin >= sigma_damp:
        y = np.empty(m)  # Σ⁻¹ Uᵀ D_T V
        for i in range(m):
            t = 0.0
            for r in range(m):
                t += U[r, i] * (D_T[r] * V[r])
            y[i] = t / s[i]
        Wx = 0.0
        for j in range(nj):
            t = 0.0
            for i in range(m):
                t += y[i] * Vt[i, j]
            dq[j] = D_J[j] * t
            Wx += Wn[j] * dq[j]
        lam = (c - Wx) / nWn
        for j in range(nj):
            dq[j] += lam * n[j]
    else:
        u = 1.0 - max(0.0, smin) / sigma_damp
        lam2 = lambda_max * lambda_max * u * u
        A = np.empty((nj, nj))
        b = np.empty(nj)
        for r in range(m):
            for j in range(nj):
                A[r, j] = J[r, j]
            b[r] = V[r]
        for j in range(nj):
            A[m, j] = Wn[j]
        b[m] = c
        N = np.empty((nj, nj))
        for i in range(nj):
            for j in range(nj):
                t = 0.0
                for r in range(nj):
                    t += A[r, i] * A[r, j]
                N[i, j] = t
            N[i, i] += lam2
        Ni = _chol_inv(N)
        Atb = np.empty(nj)
        for i in range(nj):
            t = 0.0
            for r in range(nj):
                t += A[r, i] * b[r]
            Atb[i] = t
        for i in range(nj):
            t = 0.0
            for j in range(nj):
                t += Ni[i, j] * Atb[j]
            dq[i] = t
    return dq, f, grad, smin


@_njit
def ik_rate_limits(
    dq: F64, q: F64, q_lower: F64, q_upper: F64, dq_max: F64, margin: float
) -> tuple[F64, float, bool]:
    """``ArmIk._apply_limits``' common case: q̇ scaled by one factor so |q̇_i| ≤ q̇_max,i; (q̇,
    scale, ok) with ok False when a joint still violates its tapered position bound (the caller
    then saturates)."""
    nj = dq.shape[0]
    rmax = abs(dq[0]) / dq_max[0]
    for i in range(1, nj):
        r = abs(dq[i]) / dq_max[i]
        if r > rmax:
            rmax = r
    out = dq.copy()
    sc = 1.0
    if rmax > 1.0:
        sc = 1.0 / rmax
        for i in range(nj):
            out[i] = dq[i] / rmax
    for i in range(nj):
        y = dq_max[i]
        u = (q_upper[i] - q[i]) / margin
        u = 0.0 if u < 0.0 else u
        ub = y * (1.0 if u > 1.0 else u)
        w = (q[i] - q_lower[i]) / margin
        w = 0.0 if w < 0.0 else w
        lb = -y * (1.0 if w > 1.0 else w)
        o_hi, o_lo = out[i] - ub, lb - out[i]
        if (o_lo if o_lo > o_hi else o_hi) > 1e-12:
            return out, sc, False
    return out, sc, True


@_njit
def ik_step(
    J: F64, U: F64, s: F64, Vt: F64, V: F64, q: F64, alpha: float, C: F64, g: F64
) -> tuple[F64, F64, float, float, float, bool, float]:
    """One IK step from J and the SVD (U, s, Vᵀ) of J_W = D_T J D_J: :func:`ik_solve`,
    :func:`ik_rate_limits` and the task residual ‖J q̇ − V_d‖, in one call. ``C`` (6, 7): rows
    D_T (first 6 entries), D_J, W, q_lower, q_upper, q̇_max; ``g``: (eps, max_null_rate,
    sigma_damp, lambda_max, limit_margin). Returns (q̇ before limits, q̇, f, σ_min, rate scale,
    ok, residual); ok False: the caller saturates (and recomputes the residual)."""
    dq, f, _, smin = ik_solve(
        J, U, s, Vt, C[0, :6].copy(), C[1].copy(), C[2].copy(), V, alpha, g[0], g[1], g[2], g[3]
    )
    out, sc, ok = ik_rate_limits(dq, q, C[3].copy(), C[4].copy(), C[5].copy(), g[4])
    e2 = 0.0
    for r in range(J.shape[0]):
        t = -V[r]
        for j in range(J.shape[1]):
            t += J[r, j] * out[j]
        e2 += t * t
    return dq, out, f, smin, sc, ok, math.sqrt(e2)


@_njit
def svd_jacobi(A: F64, V0t: F64) -> tuple[F64, F64, F64, bool]:
    """(U, s, Vᵀ, ok) of an m×n matrix, m < n (the IK's 6×7 J_W), as ``np.linalg.svd(A,
    full_matrices=True)`` up to the signs of the pairs (u_i, v_i) and the choice of the null
    space's basis: one-sided Jacobi (Hestenes) on A's columns, V the accumulated rotations (n×n,
    its last n − m rows span null(A)), U = A v_i / σ_i but its last column, the unit vector
    orthogonal to the others (defined at σ_min = 0 too). ``V0t`` (n×n, rows near orthonormal,
    e.g. the last call's Vᵀ or the identity): the rotation to start from, orthonormalised first
    (modified Gram–Schmidt); from a nearby matrix's Vᵀ one or two sweeps converge. ok False
    (results not to be used): no convergence in 40 sweeps, a non-finite entry, or rank < m − 1."""
    m, n = A.shape
    # Aᵀ's rows are A's columns (contiguous); Vt's rows collect the rotations of V's columns
    Vt0 = V0t.copy()
    for i in range(n):
        for _rep in range(2):
            for k in range(i):
                d = 0.0
                for r in range(n):
                    d += Vt0[i, r] * Vt0[k, r]
                for r in range(n):
                    Vt0[i, r] -= d * Vt0[k, r]
        d = 0.0
        for r in range(n):
            d += Vt0[i, r] * Vt0[i, r]
        d = math.sqrt(d)
        if not d > 0.5:  # not a rotation to start from
            return np.zeros((m, m)), np.zeros(m), np.eye(n), False
        for r in range(n):
            Vt0[i, r] /= d
    # (A V0)ᵀ: its rows are the columns to orthogonalise (contiguous); Vt0's rows collect the
    # rotations of V's columns
    Bt = np.empty((n, m))
    for j in range(n):
        for r in range(m):
            t = 0.0
            for k in range(n):
                t += A[r, k] * Vt0[j, k]
            Bt[j, r] = t
    ok = False
    # a column below this squared norm is zero to working precision (A's null direction): its
    # rotations would only stir rounding noise
    fro2 = 0.0
    for r in range(m):
        for j in range(n):
            fro2 += A[r, j] * A[r, j]
    tiny = 1e-30 * fro2
    nrm = np.empty(n)  # squared column norms, recomputed every sweep, updated per rotation
    for _ in range(40):
        for j in range(n):
            t = 0.0
            for r in range(m):
                t += Bt[j, r] * Bt[j, r]
            nrm[j] = t
        rotated = False
        for p in range(n - 1):
            for q in range(p + 1, n):
                al = nrm[p]
                be = nrm[q]
                if al < tiny or be < tiny:
                    continue
                ga = 0.0
                for r in range(m):
                    ga += Bt[p, r] * Bt[q, r]
                if not abs(ga) > 1e-15 * math.sqrt(al * be):
                    continue  # orthogonal to working precision
                rotated = True
                zeta = (be - al) / (2.0 * ga)
                if abs(zeta) > 1e8:
                    t = 0.5 / zeta
                else:
                    t = math.copysign(1.0, zeta) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                c = 1.0 / math.sqrt(1.0 + t * t)
                sn = c * t
                for r in range(m):
                    bp, bq = Bt[p, r], Bt[q, r]
                    Bt[p, r] = c * bp - sn * bq
                    Bt[q, r] = sn * bp + c * bq
                for r in range(n):
                    vp, vq = Vt0[p, r], Vt0[q, r]
                    Vt0[p, r] = c * vp - sn * vq
                    Vt0[q, r] = sn * vp + c * vq
                nrm[p] = al - t * ga
                nrm[q] = be + t * ga
        if not rotated:
            ok = True
            break
    B = Bt.T
    V = Vt0.T
    sig = np.empty(n)
    for j in range(n):
        t = 0.0
        for r in range(m):
            t += B[r, j] * B[r, j]
        sig[j] = math.sqrt(t)
    # columns by decreasing norm (selection sort: n is 7)
    order = np.arange(n)
    for i in range(n):
        k = i
        for j in range(i + 1, n):
            if sig[order[j]] > sig[order[k]]:
                k = j
        order[i], order[k] = order[k], order[i]
    s = np.empty(m)
    Vt = np.empty((n, n))
    for i in range(n):
        for r in range(n):
            Vt[i, r] = V[r, order[i]]
    U = np.zeros((m, m))
    for i in range(m):
        s[i] = sig[order[i]]
    if not (math.isfinite(s[0]) and s[m - 2] > 1e-12 * s[0]):
        return U, s, Vt, False
    for i in range(m - 1):
        j = order[i]
        for r in range(m):
            U[r, i] = B[r, j] / s[i]
    # the last column: the standard basis vector with the largest part orthogonal to the other
    # columns, that part normalised (twice Gram-Schmidt), signed like A v_m
    best = -1.0
    for e in range(m):
        w = np.zeros(m)
        w[e] = 1.0
        for _rep in range(2):
            for i in range(m - 1):
                d = 0.0
                for r in range(m):
                    d += U[r, i] * w[r]
                for r in range(m):
                    w[r] -= d * U[r, i]
        nw = 0.0
        for r in range(m):
            nw += w[r] * w[r]
        if nw > best:
            best = nw
            for r in range(m):
                U[r, m - 1] = w[r]
    nw = math.sqrt(best)
    d = 0.0
    jl = order[m - 1]
    for r in range(m):
        d += U[r, m - 1] * B[r, jl]
    sg = -1.0 if d < 0.0 else 1.0
    for r in range(m):
        U[r, m - 1] *= sg / nw
    return U, s, Vt, ok


@_njit
def ik_step_jw(
    J: F64, DTDJ: F64, V: F64, q: F64, alpha: float, C: F64, g: F64, Vt_warm: F64
) -> tuple[bool, F64, F64, float, float, float, bool, float]:
    """:func:`ik_step` with the SVD of J_W = D_T J D_J (``DTDJ`` = D_T D_Jᵀ, 6×7) by
    :func:`svd_jacobi` in the same call, started from ``Vt_warm`` (7×7), which is then
    overwritten with this call's Vᵀ (the next call's start). A leading False: that SVD failed
    (the rest is not to be used, the caller takes LAPACK's; ``Vt_warm`` is reset to I)."""
    JW = np.empty(J.shape)
    for r in range(J.shape[0]):
        for j in range(J.shape[1]):
            JW[r, j] = J[r, j] * DTDJ[r, j]
    U, s, Vt, ok_svd = svd_jacobi(JW, Vt_warm)
    if not ok_svd:
        Vt_warm[:, :] = np.eye(J.shape[1])
        z = np.zeros(J.shape[1])
        return False, z, z, math.nan, math.nan, math.nan, False, math.nan
    Vt_warm[:, :] = Vt
    dq, out, f, smin, sc, ok, res = ik_step(J, U, s, Vt, V, q, alpha, C, g)
    return True, dq, out, f, smin, sc, ok, res


# --- inner loop, eqs. (22)–(25) -----------------------------------------------------------------


@_njit
def _rot_ok(a: F64) -> bool:
    """``checks.rot_f``'s test (same comparisons): finite, columns orthonormal and det +1 to 1e-3."""
    a00, a01, a02 = a[0, 0], a[0, 1], a[0, 2]
    a10, a11, a12 = a[1, 0], a[1, 1], a[1, 2]
    a20, a21, a22 = a[2, 0], a[2, 1], a[2, 2]
    det = (
        (a10 * a21 - a20 * a11) * a02
        + (a20 * a01 - a00 * a21) * a12
        + (a00 * a11 - a10 * a01) * a22
    )
    return bool(
        -1e-3 <= a00 * a00 + a10 * a10 + a20 * a20 - 1.0 <= 1e-3
        and -1e-3 <= a01 * a01 + a11 * a11 + a21 * a21 - 1.0 <= 1e-3
        and -1e-3 <= a02 * a02 + a12 * a12 + a22 * a22 - 1.0 <= 1e-3
        and -1e-3 <= a00 * a01 + a10 * a11 + a20 * a21 <= 1e-3
        and -1e-3 <= a00 * a02 + a10 * a12 + a20 * a22 <= 1e-3
        and -1e-3 <= a01 * a02 + a11 * a12 + a21 * a22 <= 1e-3
        and -1e-3 <= det - 1.0 <= 1e-3
    )


@_njit
def _exp3(v0: float, v1: float, v2: float) -> F64:
    """exp_so3 (``attitude_control._exp9``'s series) as a 3×3 array."""
    th = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if th < 1e-9:
        a, b = 1.0, 0.5
    else:
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
    t2 = th * th
    E = np.empty((3, 3))
    E[0, 0], E[0, 1], E[0, 2] = (
        1.0 + b * (v0 * v0 - t2),
        -a * v2 + b * v0 * v1,
        a * v1 + b * v0 * v2,
    )
    E[1, 0], E[1, 1], E[1, 2] = (
        a * v2 + b * v0 * v1,
        1.0 + b * (v1 * v1 - t2),
        -a * v0 + b * v1 * v2,
    )
    E[2, 0], E[2, 1], E[2, 2] = (
        -a * v1 + b * v0 * v2,
        a * v0 + b * v1 * v2,
        1.0 + b * (v2 * v2 - t2),
    )
    return E


@_njit
def _mul3(a: F64, b: F64) -> F64:
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
    return out


@_njit
def geometric_attitude_step(
    R: F64,
    Rd: F64,
    omega: F64,
    r_oc: F64,
    dt: float,
    F_d: float,
    prm: F64,
    omega_prev: F64,
    has_prev: bool,
    omega_dot_f: F64,
) -> tuple[bool, F64]:
    """One step of ``GeometricAttitudeController.update`` (eqs. (22)–(25) with yaw weighting,
    the rate limits, the D-term low-pass and ΔM; the torque clamp stays with the caller), the
    same arithmetic. ``prm``: (yaw_weight, k_R (3), rate_max (3), k_p,ω (3), k_d,ω (3),
    d_cutoff_hz, compensation 0/1). Returns (ok, out) with out = (M, ω_d, e_R, ΔM, ω̇ filtered,
    ω) (18); ok False: an input failed its check (out not to be used; the caller's checks then
    name it)."""
    out = np.empty(18)
    if not (
        _rot_ok(R)
        and _rot_ok(Rd)
        and math.isfinite(omega[0] + omega[1] + omega[2])
        and math.isfinite(r_oc[0] + r_oc[1] + r_oc[2])
        and math.isfinite(dt)
        and dt > 0.0
        and math.isfinite(F_d)
        and F_d >= 0.0
    ):
        return False, out
    # yaw-weighted setpoint (attitude_control._yaw_weighted_setpoint_f)
    w = min(1.0, max(0.0, prm[0]))
    if w >= 1.0:
        Rsp = Rd
    else:
        z0, z1, z2 = R[0, 2], R[1, 2], R[2, 2]
        d0, d1, d2 = Rd[0, 2], Rd[1, 2], Rd[2, 2]
        a0, a1, a2 = z1 * d2 - z2 * d1, z2 * d0 - z0 * d2, z0 * d1 - z1 * d0
        sn = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        c = z0 * d0 + z1 * d1 + z2 * d2
        if sn < 1e-9:
            if c > 0.0:
                R_red = R
            else:
                R_red = _mul3(_exp3(R[0, 0] * math.pi, R[1, 0] * math.pi, R[2, 0] * math.pi), R)
        else:
            k = math.atan2(sn, c) / sn
            R_red = _mul3(_exp3(a0 * k, a1 * k, a2 * k), R)
        x0, y0, q0 = R_red[0, 0], R_red[0, 1], R_red[0, 2]
        x1, y1, q1 = R_red[1, 0], R_red[1, 1], R_red[1, 2]
        x2, y2, q2 = R_red[2, 0], R_red[2, 1], R_red[2, 2]
        alpha = math.atan2(
            y0 * Rd[0, 0] + y1 * Rd[1, 0] + y2 * Rd[2, 0],
            x0 * Rd[0, 0] + x1 * Rd[1, 0] + x2 * Rd[2, 0],
        )
        ca, sa = math.cos(w * alpha), math.sin(w * alpha)
        Rsp = np.empty((3, 3))
        Rsp[0, 0], Rsp[0, 1], Rsp[0, 2] = ca * x0 + sa * y0, -sa * x0 + ca * y0, q0
        Rsp[1, 0], Rsp[1, 1], Rsp[1, 2] = ca * x1 + sa * y1, -sa * x1 + ca * y1, q1
        Rsp[2, 0], Rsp[2, 1], Rsp[2, 2] = ca * x2 + sa * y2, -sa * x2 + ca * y2, q2
    # eq. (22) (attitude_control._attitude_error_f)
    e21 = Rsp[0, 2] * R[0, 1] + Rsp[1, 2] * R[1, 1] + Rsp[2, 2] * R[2, 1]
    e12 = Rsp[0, 1] * R[0, 2] + Rsp[1, 1] * R[1, 2] + Rsp[2, 1] * R[2, 2]
    e02 = Rsp[0, 0] * R[0, 2] + Rsp[1, 0] * R[1, 2] + Rsp[2, 0] * R[2, 2]
    e20 = Rsp[0, 2] * R[0, 0] + Rsp[1, 2] * R[1, 0] + Rsp[2, 2] * R[2, 0]
    e10 = Rsp[0, 1] * R[0, 0] + Rsp[1, 1] * R[1, 0] + Rsp[2, 1] * R[2, 0]
    e01 = Rsp[0, 0] * R[0, 1] + Rsp[1, 0] * R[1, 1] + Rsp[2, 0] * R[2, 1]
    e = (0.5 * (e21 - e12), 0.5 * (e02 - e20), 0.5 * (e10 - e01))
    # eq. (23), erratum sign, rate limits; the D-term filter; eq. (24); eq. (25)
    a = 1.0
    if has_prev:
        cut = prm[13]
        if cut > 0.0:
            rc = 1.0 / (2.0 * math.pi * cut)
            a = dt / (rc + dt)
    for i in range(3):
        m = prm[4 + i]
        wd = min(max(-prm[1 + i] * e[i], -m), m)
        f = omega_dot_f[i]
        if has_prev:
            f += a * ((omega[i] - omega_prev[i]) / dt - f)
        out[3 + i] = wd
        out[6 + i] = e[i]
        out[12 + i] = f
        out[15 + i] = omega[i]
        out[i] = prm[7 + i] * (wd - omega[i]) - prm[10 + i] * f
    if prm[14] != 0.0:
        d0, d1 = r_oc[1] * F_d, -r_oc[0] * F_d
        out[9], out[10], out[11] = d0, d1, 0.0
        out[0], out[1], out[2] = out[0] - d0, out[1] - d1, out[2] - 0.0
    else:
        out[9] = out[10] = out[11] = 0.0
    return True, out


# --- outer loop, eqs. (16)–(21) -----------------------------------------------------------------

# Length of position_control_step's ``prm`` (its docstring gives the order).
PC_PRM_LEN = 30


@_njit
def _fin3(a: F64) -> bool:
    return a.shape[0] == 3 and math.isfinite(a[0] + a[1] + a[2])


@_njit
def position_control_step(
    p: F64,
    v: F64,
    R: F64,
    w: F64,
    pd: F64,
    c: F64,
    vt: F64,
    at: F64,
    wd: F64,
    psi_d: float,
    m: float,
    dt: float,
    prm: F64,
    integ: F64,
    v_prev: F64,
    has_v_prev: bool,
    v_dot_f: F64,
    w_dot_f: F64,
    has_w_dot_f: bool,
) -> tuple[bool, F64]:
    """One step of ``PositionController.update`` (eq. (16) with the velocity limits, the velocity
    PID and its D-term filter, Δ_B, the saturations, eqs. (19)–(21) and q_d, the anti-windup), the
    same arithmetic, its input checks included. Inputs p, v, ω, p_d, r_OC, v_t, a_t, ω̇ (3 each),
    R_IB (3×3), ψ_d, m, dt; state: the I term, the last v (if ``has_v_prev``), v̇ filtered, ω̇
    filtered (if ``has_w_dot_f``). ``prm``: k_p (3), k_p,v (3), k_i,v (3), k_d,v (3),
    integrator_max (3), v_max_xy, v_max_up, v_max_down, thrust_min_N, thrust_max_N, d_cutoff_hz,
    g, compensation, omega_dot_compensation, omega_dot_cutoff_hz, velocity_feedforward,
    acceleration_feedforward (flags 0/1), heading (0 paper, 1 euler), tan and cos of tilt_max.
    Returns (ok, out), out = (R_d row-major (9), q_d (4), F_d, a_cmd (3), v_d (3), f (3), Δ_I
    (3), saturation velocity, tilt, thrust_max, thrust_min, integrator (5, 0/1), the I term (3),
    v (3), v̇ filtered (3), ω̇ filtered (3)) (43); ok False: an input failed its check or R_d is
    undefined (out not to be used: the float path then raises with the input's name)."""
    out = np.empty(43)
    if not (
        _fin3(p)
        and _fin3(v)
        and _rot_ok(R)
        and _fin3(w)
        and _fin3(pd)
        and math.isfinite(psi_d)
        and math.isfinite(m)
        and m > 0.0
        and _fin3(c)
        and _fin3(vt)
        and _fin3(at)
        and _fin3(wd)
        and math.isfinite(dt)
        and dt > 0.0
    ):
        return False, out
    at0, at1, at2 = at[0], at[1], at[2]
    if prm[26] == 0.0:
        at0 = at1 = at2 = 0.0
    # (16) position P + target-velocity feed-forward, then velocity limits
    vd0, vd1, vd2 = prm[0] * (pd[0] - p[0]), prm[1] * (pd[1] - p[1]), prm[2] * (pd[2] - p[2])
    if prm[25] != 0.0:
        vd0, vd1, vd2 = vd0 + vt[0], vd1 + vt[1], vd2 + vt[2]
    sat_v = False
    h = math.hypot(vd0, vd1)
    if h > prm[15]:
        s = prm[15] / h
        vd0, vd1 = vd0 * s, vd1 * s
        sat_v = True
    if vd2 < -prm[16] or vd2 > prm[17]:
        vd2 = min(max(vd2, -prm[16]), prm[17])
        sat_v = True
    # velocity PID → desired acceleration of O (NED)
    e0, e1, e2 = vd0 - v[0], vd1 - v[1], vd2 - v[2]
    f0_, f1_, f2_ = v_dot_f[0], v_dot_f[1], v_dot_f[2]
    if has_v_prev:
        a = 1.0
        if prm[20] > 0.0:
            rc = 1.0 / (2.0 * math.pi * prm[20])
            a = dt / (rc + dt)
        f0_ += a * ((v[0] - v_prev[0]) / dt - f0_)
        f1_ += a * ((v[1] - v_prev[1]) / dt - f1_)
        f2_ += a * ((v[2] - v_prev[2]) / dt - f2_)
    i0, i1, i2 = integ[0], integ[1], integ[2]
    ac0 = at0 + prm[3] * e0 + i0 + prm[9] * (at0 - f0_)
    ac1 = at1 + prm[4] * e1 + i1 + prm[10] * (at1 - f1_)
    ac2 = at2 + prm[5] * e2 + i2 + prm[11] * (at2 - f2_)
    # eq. (3) inverted: F R_b e₃ = m (g e₃ − a_cmd − R_b Δ)
    if has_w_dot_f:
        b = 1.0
        if prm[24] > 0.0:
            rc = 1.0 / (2.0 * math.pi * prm[24])
            b = dt / (rc + dt)
        g0, g1, g2 = w_dot_f[0], w_dot_f[1], w_dot_f[2]
        g0, g1, g2 = g0 + b * (wd[0] - g0), g1 + b * (wd[1] - g1), g2 + b * (wd[2] - g2)
    else:
        g0, g1, g2 = wd[0], wd[1], wd[2]
    out[40], out[41], out[42] = g0, g1, g2
    if prm[22] != 0.0:
        if prm[23] == 0.0:
            g0 = g1 = g2 = 0.0
        w0, w1, w2 = w[0], w[1], w[2]
        c0, c1, c2 = c[0], c[1], c[2]
        # Δ_B = ω̇ × r_OC + ω × (ω × r_OC), then R_b Δ_B
        x0, x1, x2 = w1 * c2 - w2 * c1, w2 * c0 - w0 * c2, w0 * c1 - w1 * c0
        D0 = (g1 * c2 - g2 * c1) + (w1 * x2 - w2 * x1)
        D1 = (g2 * c0 - g0 * c2) + (w2 * x0 - w0 * x2)
        D2 = (g0 * c1 - g1 * c0) + (w0 * x1 - w1 * x0)
        di0 = R[0, 0] * D0 + R[0, 1] * D1 + R[0, 2] * D2
        di1 = R[1, 0] * D0 + R[1, 1] * D1 + R[1, 2] * D2
        di2 = R[2, 0] * D0 + R[2, 1] * D1 + R[2, 2] * D2
    else:
        di0 = di1 = di2 = 0.0
    fx, fy, fz = -ac0 - di0, -ac1 - di1, prm[21] - ac2 - di2
    # saturations: vertical floor, tilt, maximum thrust (vertical priority), minimum thrust
    sat_min = sat_max = sat_tilt = False
    fz_floor = (prm[18] / m) * prm[29] if prm[18] > 0 else 1e-3
    if fz < fz_floor:
        fz = fz_floor
        sat_min = True
    h = math.hypot(fx, fy)
    h_max = fz * prm[28]
    if h > h_max:
        s = h_max / h
        fx, fy = fx * s, fy * s
        h = h_max
        sat_tilt = True
    f_max = prm[19] / m
    if math.sqrt(fx * fx + fy * fy + fz * fz) > f_max:
        sat_max = True
        if fz >= f_max:
            fx, fy, fz = 0.0, 0.0, f_max
        else:
            s = math.sqrt(f_max * f_max - fz * fz) / h
            fx, fy = fx * s, fy * s
    f_min = prm[18] / m
    n = math.sqrt(fx * fx + fy * fy + fz * fz)
    if n < f_min:
        s = f_min / n
        fx, fy, fz = fx * s, fy * s, fz * s
        n = f_min
        sat_min = True
    # (19)–(21) (position_control.desired_rotation_f)
    z0, z1, z2 = fx / n, fy / n, fz / n
    if prm[27] == 0.0:
        cp, sp = math.cos(psi_d), math.sin(psi_d)
        y0, y1, y2 = -z2 * sp, z2 * cp, z0 * sp - z1 * cp  # b_z × [cψ, sψ, 0]
        ny = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
        if ny < 1e-6:
            return False, out
        y0, y1, y2 = y0 / ny, y1 / ny, y2 / ny  # erratum (20): normalised
        x0, x1, x2 = y1 * z2 - y2 * z1, y2 * z0 - y0 * z2, y0 * z1 - y1 * z0  # (21)
    else:
        yc0, yc1 = -math.sin(psi_d), math.cos(psi_d)
        x0, x1, x2 = yc1 * z2, -yc0 * z2, yc0 * z1 - yc1 * z0  # [−sψ, cψ, 0] × b_z
        nx = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        if nx < 1e-6:
            return False, out
        x0, x1, x2 = x0 / nx, x1 / nx, x2 / nx
        y0, y1, y2 = z1 * x2 - z2 * x1, z2 * x0 - z0 * x2, z0 * x1 - z1 * x0
    out[0], out[1], out[2] = x0, y0, z0
    out[3], out[4], out[5] = x1, y1, z1
    out[6], out[7], out[8] = x2, y2, z2
    # q_d (frames.rot_to_quat of R_d = [[x0, y0, z0], [x1, y1, z1], [x2, y2, z2]], w ≥ 0)
    tr = x0 + y1 + z2
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        qw, qx, qy, qz = 0.25 * s, (y2 - z1) / s, (z0 - x2) / s, (x1 - y0) / s
    elif x0 > y1 and x0 > z2:
        s = 2.0 * math.sqrt(1.0 + x0 - y1 - z2)
        qw, qx, qy, qz = (y2 - z1) / s, 0.25 * s, (y0 + x1) / s, (z0 + x2) / s
    elif y1 > z2:
        s = 2.0 * math.sqrt(1.0 + y1 - x0 - z2)
        qw, qx, qy, qz = (z0 - x2) / s, (y0 + x1) / s, 0.25 * s, (z1 + y2) / s
    else:
        s = 2.0 * math.sqrt(1.0 + z2 - x0 - y1)
        qw, qx, qy, qz = (x1 - y0) / s, (z0 + x2) / s, (z1 + y2) / s, 0.25 * s
    nq = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if not abs(nq - 1.0) <= 1e-3:
        return False, out
    if qw < 0.0:
        nq = -nq
    out[9], out[10], out[11], out[12] = qw / nq, qx / nq, qy / nq, qz / nq
    out[13] = m * n
    # anti-windup: integrate after the output, only away from the active saturation
    n0, n1, n2 = prm[6] * e0 * dt, prm[7] * e1 * dt, prm[8] * e2 * dt
    if sat_max and n2 < 0.0:
        n2 = 0.0
    if sat_min and n2 > 0.0:
        n2 = 0.0
    if (sat_tilt or sat_max) and ac0 * n0 + ac1 * n1 > 0.0:
        n0 = n1 = 0.0
    im0, im1, im2 = prm[12], prm[13], prm[14]
    i0 = min(max(i0 + n0, -im0), im0)
    i1 = min(max(i1 + n1, -im1), im1)
    i2 = min(max(i2 + n2, -im2), im2)
    sat_i = abs(i0) >= im0 or abs(i1) >= im1 or abs(i2) >= im2
    out[14], out[15], out[16] = ac0, ac1, ac2
    out[17], out[18], out[19] = vd0, vd1, vd2
    out[20], out[21], out[22] = fx, fy, fz
    out[23], out[24], out[25] = di0, di1, di2
    out[26] = 1.0 if sat_v else 0.0
    out[27] = 1.0 if sat_tilt else 0.0
    out[28] = 1.0 if sat_max else 0.0
    out[29] = 1.0 if sat_min else 0.0
    out[30] = 1.0 if sat_i else 0.0
    out[31], out[32], out[33] = i0, i1, i2
    out[34], out[35], out[36] = v[0], v[1], v[2]
    out[37], out[38], out[39] = f0_, f1_, f2_
    return True, out


# --- path generator, eqs. (10)–(15) and ψ_d -------------------------------------------------------


@_njit
def _rot_allclose_ok(a: F64) -> bool:
    """``checks.rot_allclose``'s test (same comparisons): finite, RᵀR ≈ I as np.allclose(atol=1e-3)
    judges it, det within 1e-3 of +1."""
    a00, a01, a02 = a[0, 0], a[0, 1], a[0, 2]
    a10, a11, a12 = a[1, 0], a[1, 1], a[1, 2]
    a20, a21, a22 = a[2, 0], a[2, 1], a[2, 2]
    if not math.isfinite(a00 + a01 + a02 + a10 + a11 + a12 + a20 + a21 + a22):
        return False
    td = 1e-3 + 1e-5
    ok_diag = (
        -td <= a00 * a00 + a10 * a10 + a20 * a20 - 1.0 <= td
        and -td <= a01 * a01 + a11 * a11 + a21 * a21 - 1.0 <= td
        and -td <= a02 * a02 + a12 * a12 + a22 * a22 - 1.0 <= td
    )
    ok_off = (
        -1e-3 <= a00 * a01 + a10 * a11 + a20 * a21 <= 1e-3
        and -1e-3 <= a00 * a02 + a10 * a12 + a20 * a22 <= 1e-3
        and -1e-3 <= a01 * a02 + a11 * a12 + a21 * a22 <= 1e-3
    )
    det = (
        a00 * (a11 * a22 - a12 * a21)
        - a01 * (a10 * a22 - a12 * a20)
        + a02 * (a10 * a21 - a11 * a20)
    )
    return bool(ok_diag and ok_off and abs(det - 1.0) <= 1e-3)


@_njit
def _angle_f(u0: float, u1: float, u2: float, r0: float, r1: float, r2: float) -> float:
    c0, c1, c2 = u1 * r2 - u2 * r1, u2 * r0 - u0 * r2, u0 * r1 - u1 * r0
    return math.atan2(math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), u0 * r0 + u1 * r1 + u2 * r2)


@_njit
def path_step(
    p_b: F64,
    p_t: F64,
    R_IT: F64,
    psi_current: float,
    dt: float,
    v_b: F64,
    v_t: F64,
    psi_goal: float,
    has_goal: bool,
    psi_prev: float,
    has_prev: bool,
    yaw_rate_prev: float,
    prm: F64,
) -> tuple[bool, F64]:
    """One ``PathGenerator.update``: Ω's projection (eqs. (12)–(15), ``SafeSpace._project``) and
    the shaped ψ_d with the bearing feed-forward, the same arithmetic, its input checks included.
    ``prm``: l_min, l_max, β_min, β_max, yaw_rate_max, yaw_accel_max, yaw_deadband_m. Returns
    (ok, out), out = (p_bd (3), ψ_d, ψ̇_d, inside 0/1) (6); ok False: an input failed its check
    or the bearing is undefined (out not to be used: the float path then raises)."""
    out = np.empty(6)
    if not (
        math.isfinite(dt)
        and dt > 0.0
        and math.isfinite(psi_current)
        and p_b.shape[0] == 3
        and math.isfinite(p_b[0] + p_b[1] + p_b[2])
        and p_t.shape[0] == 3
        and math.isfinite(p_t[0] + p_t[1] + p_t[2])
        and _rot_allclose_ok(R_IT)
    ):
        return False, out
    l_min, l_max, beta_min, beta_max = prm[0], prm[1], prm[2], prm[3]
    t0, t1, t2 = p_t[0], p_t[1], p_t[2]
    b0, b1, b2 = p_b[0], p_b[1], p_b[2]
    x0, x1, x2 = R_IT[0, 0], R_IT[1, 0], R_IT[2, 0]
    r0, r1, r2 = b0 - t0, b1 - t1, b2 - t2
    u0, u1, u2 = -R_IT[0, 2], -R_IT[1, 2], -R_IT[2, 2]
    n = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    if n < 1e-9:  # at the target itself: straight up (β = 0), then (13)–(14)
        r0, r1, r2 = u0 * l_min, u1 * l_min, u2 * l_min
        n = l_min
    beta = _angle_f(u0, u1, u2, r0, r1, r2)
    # (13): rotate into the cone band about the unit axis r_k (erratum (12))
    if beta < beta_min or beta > beta_max:
        target_beta = beta_min if beta < beta_min else beta_max
        k0, k1, k2 = u1 * r2 - u2 * r1, u2 * r0 - u0 * r2, u0 * r1 - u1 * r0
        kn = math.sqrt(k0 * k0 + k1 * k1 + k2 * k2)
        if kn < 1e-9 * n:  # above/below the target: u × x_T
            k0, k1, k2 = u1 * x2 - u2 * x1, u2 * x0 - u0 * x2, u0 * x1 - u1 * x0
            kn = math.sqrt(k0 * k0 + k1 * k1 + k2 * k2)
        s = (target_beta - beta) / kn
        w0, w1, w2 = k0 * s, k1 * s, k2 * s
        # exp_so3(w) r (pathgen._rotate)
        th = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        if th < 1e-9:
            a, b = 1.0, 0.5
        else:
            a, b = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
        c0, c1, c2 = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0
        d0, d1, d2 = w1 * c2 - w2 * c1, w2 * c0 - w0 * c2, w0 * c1 - w1 * c0
        r0, r1, r2 = r0 + a * c0 + b * d0, r1 + a * c1 + b * d1, r2 + a * c2 + b * d2
    # (14): clamp the length
    if n < l_min:
        c = l_min / n
        r0, r1, r2 = r0 * c, r1 * c, r2 * c
    elif n > l_max:
        c = l_max / n
        r0, r1, r2 = r0 * c, r1 * c, r2 * c
    d0, d1, d2 = t0 + r0, t1 + r1, t2 + r2  # (15)
    inside = abs(d0 - b0) <= 1e-9 and abs(d1 - b1) <= 1e-9 and abs(d2 - b2) <= 1e-9
    if inside:
        d0, d1, d2 = b0, b1, b2
    # ψ_d (PathGenerator.update)
    prev = psi_prev if has_prev else _wrap_pi(psi_current)
    dx, dy = t0 - b0, t1 - b1
    if has_goal:
        if not math.isfinite(psi_goal):
            return False, out
        goal, goal_rate = _wrap_pi(psi_goal), 0.0
    elif math.hypot(dx, dy) < prm[6]:
        goal, goal_rate = prev, 0.0
    else:
        if not (
            v_b.shape[0] == 3
            and math.isfinite(v_b[0] + v_b[1] + v_b[2])
            and v_t.shape[0] == 3
            and math.isfinite(v_t[0] + v_t[1] + v_t[2])
        ):
            return False, out
        h2 = dx * dx + dy * dy
        if h2 < 1e-12:
            return False, out
        goal = math.atan2(dy, dx)
        goal_rate = (dx * (v_t[1] - v_b[1]) - dy * (v_t[0] - v_b[0])) / h2
    err = _wrap_pi(goal - prev)
    a_max = prm[5]
    r_fb = err / dt  # deadbeat …
    if math.isfinite(a_max):  # … or the braking curve that stops on the goal within a_max
        r_fb = math.copysign(min(abs(r_fb), math.sqrt(2.0 * a_max * abs(err))), err)
    rate = max(-prm[4], min(prm[4], goal_rate + r_fb))
    if math.isfinite(a_max):
        dr = a_max * dt
        rate = max(yaw_rate_prev - dr, min(yaw_rate_prev + dr, rate))
    out[0], out[1], out[2] = d0, d1, d2
    out[3] = _wrap_pi(prev + rate * dt)
    out[4] = rate
    out[5] = 1.0 if inside else 0.0
    return True, out


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now, not inside the first control cycle."""
    if not ENABLED:
        return
    quat_to_rot(np.array([1.0, 0.0, 0.0, 0.0]))
    P = np.eye(15) * 1e-2
    # the argument types the estimator passes (u: a tuple of 16 floats)
    u = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    cov_step_inertial(P, u, np.ones(15), 0.004)
    cov_step_cv(np.eye(12), 1.0, 0.0, 0.0, 0.0, 0.01, 1.0, 4.0)
    r = np.zeros(6)
    pose_nis(P, r, np.ones(6))
    pose_update(P, r, np.ones(6))
    pose_update(np.eye(12), r, np.ones(6))
    pose_fuse(P, r, np.ones(6))
    pose_fuse(np.eye(12), r, np.ones(6))
    cov_chain_inertial(P, np.array([u, u]), np.array([0.004, 0.004]), np.ones(15))
    target_fuse(np.zeros(8), np.eye(8), 0.01, 0.02, np.ones(4), np.zeros(4), np.ones(4))
    q1 = np.array([1.0, 0.0, 0.0, 0.0])
    target_pose_fuse(
        np.zeros(3), q1, 0.01, 0.0, np.zeros(8), np.eye(8), 0.02, np.ones(4), np.ones(4)
    )
    target_predict(np.zeros(8), 0.01, 0.02, 0.0, 0.0)
    J = np.eye(6, 7)
    U, sv, Vt = np.linalg.svd(J, full_matrices=True)
    one7 = np.ones(7)
    for smin_damp in (0.0, 10.0):  # both branches
        ik_solve(
            J, U, sv, Vt, np.ones(6), one7, one7, np.zeros(6), 0.05, 1e-3, 0.5, smin_damp, 0.05
        )
    ik_rate_limits(np.zeros(7), np.zeros(7), -one7, one7, one7, 0.25)
    C = np.ones((6, 7))
    C[3] = -1.0
    ik_step(
        J, U, sv, Vt, np.zeros(6), np.zeros(7), 0.05, C, np.array([1e-3, 0.5, 0.02, 0.05, 0.25])
    )
    I3, z3 = np.eye(3), np.zeros(3)
    prm = np.ones(15)
    for yw in (0.4, 1.0):  # both setpoint branches
        prm[0] = yw
        geometric_attitude_step(I3, I3, z3, z3, 0.01, 10.0, prm, z3, True, z3)
    # the argument types the estimator's replay passes (one IMU interval and one later event)
    x0 = np.zeros(16)
    x0[6] = 1.0
    imu_u = np.array([[0.0, 0.0, -9.8, 0.0, 0.0, 0.0]] * 2)
    pose_replay_inertial(
        x0,
        P,
        0.0,
        0.004,
        np.zeros(3),
        np.array([1.0, 0.0, 0.0, 0.0]),
        np.ones(6),
        np.array([0.008]),
        np.array([0.0, 0.004]),
        imu_u,
        np.ones(15),
        np.array([0.01, 200.0, 9.8]),
    )
    x_cv = np.zeros(13)
    x_cv[6] = 1.0
    for xs, inertial in ((x0, True), (x_cv, False)):
        predict_state(xs, inertial, 0.0, 0.01, np.array([0.0, 0.004]), imu_u, 0.01, 9.8)
    pose_fuse_cv(
        x_cv,
        np.eye(12),
        0.0,
        0.004,
        np.zeros(3),
        np.array([1.0, 0.0, 0.0, 0.0]),
        np.ones(6),
        np.array([0.01, 200.0, 1.0, 4.0]),
    )
    z3r = np.zeros(3)
    for has in (False, True):  # both filter branches
        position_control_step(
            z3r,
            z3r,
            I3,
            z3r,
            z3r,
            z3r,
            z3r,
            z3r,
            z3r,
            0.0,
            4.0,
            0.01,
            np.ones(PC_PRM_LEN),
            z3r,
            z3r,
            has,
            z3r,
            z3r,
            has,
        )
    path_step(
        z3r,
        np.array([1.0, 0.0, 0.0]),
        I3,
        0.0,
        0.01,
        z3r,
        z3r,
        math.nan,
        False,
        math.nan,
        False,
        0.0,
        np.array([0.45, 0.75, 0.2, 0.7, 0.8, 3.0, 0.15]),
    )
    ik_step_jw(
        J,
        np.ones((6, 7)),
        np.zeros(6),
        np.zeros(7),
        0.05,
        C,
        np.array([1e-3, 0.5, 0.02, 0.05, 0.25]),
        np.eye(7),
    )
