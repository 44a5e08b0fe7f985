"""Frames and rotation math: eq. (1) Z-Y-X Euler rotation, S(·), S⁻¹(·), quaternions.

Conventions (docs/conventions.md): Σ_I is NED, Σ_B is FRD. ``R_IB`` (the paper's R_b) maps a vector from
Σ_B to Σ_I: ``v_I = R_IB @ v_B``. Euler angles are Z-Y-X (yaw ψ, then pitch θ, then roll φ), so
``R_IB = Rz(ψ) Ry(θ) Rx(φ)``, exactly eq. (1). Quaternions are (w, x, y, z), Hamilton, and
``q_IB`` rotates Σ_B vectors into Σ_I (same meaning as ``R_IB``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from bridge.core import kernels
from bridge.errors import InvalidInputError

Vec3 = NDArray[np.float64]
Mat3 = NDArray[np.float64]
Quat = NDArray[np.float64]

E1: Vec3 = np.array([1.0, 0.0, 0.0])
E2: Vec3 = np.array([0.0, 1.0, 0.0])
E3: Vec3 = np.array([0.0, 0.0, 1.0])

# Loose unit-norm tolerance of the cheap rotation checks here (as bridge.core.checks.rot): it
# catches garbage and non-rotations, not float drift. NaN fails every comparison.
_ROT_TOL = 1e-3


def _finite_angles(phi: float, theta: float, psi: float) -> None:
    if not (math.isfinite(phi) and math.isfinite(theta) and math.isfinite(psi)):
        raise InvalidInputError(f"Euler angles must be finite, got {(phi, theta, psi)!r}")


def rot_zyx(phi: float, theta: float, psi: float) -> Mat3:
    """Eq. (1): R_b = Rz(ψ) Ry(θ) Rx(φ), Σ_B → Σ_I. Angles [rad] (finite, else
    :class:`InvalidInputError`)."""
    _finite_angles(phi, theta, psi)
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array(
        [
            [ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
            [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
            [-st, sf * ct, cf * ct],
        ]
    )


def _fast(a: object, shape: tuple[int, ...]) -> bool:
    """True for a float64 ndarray of ``shape``: its ``tolist()`` gives the plain floats (the cheap
    path; anything else goes the general way)."""
    return type(a) is np.ndarray and a.shape == shape and a.dtype == _F64


_F64 = np.dtype(np.float64)  # against a dtype, == is 3× cheaper than against the scalar type


def euler_zyx(R: Mat3) -> tuple[float, float, float]:
    """Inverse of :func:`rot_zyx`: (φ, θ, ψ) [rad], θ in [-π/2, π/2]. A matrix whose first
    column or last row is not a unit vector (garbage, NaN, a scaled matrix) raises
    :class:`InvalidInputError` instead of returning clamped angles."""
    if _fast(R, (3, 3)):
        (r00, _, _), (r10, _, _), (r20, r21, r22) = R.tolist()
    else:
        r00, r10 = float(R[0, 0]), float(R[1, 0])
        r20, r21, r22 = float(R[2, 0]), float(R[2, 1]), float(R[2, 2])
    if not (
        abs(r00 * r00 + r10 * r10 + r20 * r20 - 1.0) <= _ROT_TOL
        and abs(r20 * r20 + r21 * r21 + r22 * r22 - 1.0) <= _ROT_TOL
    ):
        raise InvalidInputError(f"not a rotation matrix: {R!r}")
    theta = -math.asin(max(-1.0, min(1.0, r20)))
    phi = math.atan2(r21, r22)
    psi = math.atan2(r10, r00)
    return phi, theta, psi


def skew(v: Vec3) -> Mat3:
    """S(v): ``skew(a) @ b == np.cross(a, b)``."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def vee(M: Mat3) -> Vec3:
    """S⁻¹(M): the vector of a skew-symmetric matrix (antisymmetric part taken)."""
    return np.array(
        [0.5 * (M[2, 1] - M[1, 2]), 0.5 * (M[0, 2] - M[2, 0]), 0.5 * (M[1, 0] - M[0, 1])]
    )


def quat_to_rot(q: Quat) -> Mat3:
    """Rotation matrix of a unit quaternion (w, x, y, z). Normalises defensively."""
    if kernels.ENABLED and _fast(q, (4,)) and q.flags.c_contiguous:
        # compiled (numpy builds the matrix in a third of the time); NaN: not a rotation, the
        # path below says so
        Rk: Mat3 = kernels.quat_to_rot(q)
        if Rk[0, 0] == Rk[0, 0]:
            return Rk
    w, x, y, z = q.tolist() if _fast(q, (4,)) else (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-9:
        raise InvalidInputError(f"quaternion is not a rotation: {q!r}")
    w, x, y, z = w / n, x / n, y / n, z / n
    # from a flat tuple: numpy builds that a third faster than from nested lists
    return np.array(
        (
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        )
    ).reshape(3, 3)


def rot_to_quat(R: Mat3) -> Quat:
    """Unit quaternion (w, x, y, z) with w >= 0 of a rotation matrix (Shepperd's method).
    A non-rotation (its quaternion's norm is not 1) or NaN raises :class:`InvalidInputError`."""
    if _fast(R, (3, 3)):
        (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = R.tolist()
    else:
        m00, m01, m02 = float(R[0, 0]), float(R[0, 1]), float(R[0, 2])
        m10, m11, m12 = float(R[1, 0]), float(R[1, 1]), float(R[1, 2])
        m20, m21, m22 = float(R[2, 0]), float(R[2, 1]), float(R[2, 2])
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not abs(n - 1.0) <= _ROT_TOL:  # exactly 1 for a rotation; NaN fails too
        raise InvalidInputError(f"not a rotation matrix: {R!r}")
    if w < 0.0:
        n = -n
    out: Quat = np.array([w / n, x / n, y / n, z / n])
    return out


def quat_mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product a ⊗ b, (w, x, y, z)."""
    aw, ax, ay, az = a.tolist() if _fast(a, (4,)) else (float(c) for c in a)
    bw, bx, by, bz = b.tolist() if _fast(b, (4,)) else (float(c) for c in b)
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conj(q: Quat) -> Quat:
    """Conjugate (inverse of a unit quaternion)."""
    return np.array([q[0], -q[1], -q[2], -q[3]], dtype=float)


def quat_from_euler_zyx(phi: float, theta: float, psi: float) -> Quat:
    """Quaternion (w, x, y, z), w ≥ 0, of eq. (1)'s rotation: the product of the three
    half-angle quaternions q_z(ψ) q_y(θ) q_x(φ) (no matrix on the way)."""
    _finite_angles(phi, theta, psi)
    cf, sf = math.cos(0.5 * phi), math.sin(0.5 * phi)
    ct, st = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cp, sp = math.cos(0.5 * psi), math.sin(0.5 * psi)
    w = cp * ct * cf + sp * st * sf
    x = cp * ct * sf - sp * st * cf
    y = cp * st * cf + sp * ct * sf
    z = sp * ct * cf - cp * st * sf
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return np.array([w / n, x / n, y / n, z / n])


def exp_so3(w: Vec3) -> Mat3:
    """Rodrigues: rotation by angle ‖w‖ about w/‖w‖ (w in the frame being rotated)."""
    th = float(np.linalg.norm(w))
    if not math.isfinite(th):
        raise InvalidInputError(f"rotation vector is not finite: {w!r}")
    K = skew(w)
    if th < 1e-9:
        return np.eye(3) + K + 0.5 * (K @ K)
    return np.eye(3) + (math.sin(th) / th) * K + ((1.0 - math.cos(th)) / (th * th)) * (K @ K)


def wrap_pi(a: float) -> float:
    """Wrap an angle to [-π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi
