"""Frames and rotation math: eq. (1) Z-Y-X Euler rotation, S(·), S⁻¹(·), quaternions.

Conventions (DESIGN.md): Σ_I is NED, Σ_B is FRD. ``R_IB`` (the paper's R_b) maps a vector from
Σ_B to Σ_I: ``v_I = R_IB @ v_B``. Euler angles are Z-Y-X (yaw ψ, then pitch θ, then roll φ), so
``R_IB = Rz(ψ) Ry(θ) Rx(φ)``, exactly eq. (1). Quaternions are (w, x, y, z), Hamilton, and
``q_IB`` rotates Σ_B vectors into Σ_I (same meaning as ``R_IB``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Vec3 = NDArray[np.float64]
Mat3 = NDArray[np.float64]
Quat = NDArray[np.float64]

E1: Vec3 = np.array([1.0, 0.0, 0.0])
E2: Vec3 = np.array([0.0, 1.0, 0.0])
E3: Vec3 = np.array([0.0, 0.0, 1.0])


def rot_zyx(phi: float, theta: float, psi: float) -> Mat3:
    """Eq. (1): R_b = Rz(ψ) Ry(θ) Rx(φ), Σ_B → Σ_I. Angles [rad]."""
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


def euler_zyx(R: Mat3) -> tuple[float, float, float]:
    """Inverse of :func:`rot_zyx`: (φ, θ, ψ) [rad], θ in [-π/2, π/2]."""
    theta = -math.asin(max(-1.0, min(1.0, float(R[2, 0]))))
    phi = math.atan2(float(R[2, 1]), float(R[2, 2]))
    psi = math.atan2(float(R[1, 0]), float(R[0, 0]))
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
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion is not a rotation: {q!r}")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: Mat3) -> Quat:
    """Unit quaternion (w, x, y, z) with w >= 0 of a rotation matrix (Shepperd's method)."""
    m = R
    tr = float(m[0, 0] + m[1, 1] + m[2, 2])
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array(
            [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        )
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array(
            [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        )
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array(
            [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        )
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array(
            [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        )
    q = q / np.linalg.norm(q)
    out: Quat = q if q[0] >= 0.0 else -q
    return out


def quat_mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product a ⊗ b, (w, x, y, z)."""
    aw, ax, ay, az = (float(c) for c in a)
    bw, bx, by, bz = (float(c) for c in b)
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
    """Quaternion (w, x, y, z) of eq. (1)'s rotation."""
    return rot_to_quat(rot_zyx(phi, theta, psi))


def exp_so3(w: Vec3) -> Mat3:
    """Rodrigues: rotation by angle ‖w‖ about w/‖w‖ (w in the frame being rotated)."""
    th = float(np.linalg.norm(w))
    K = skew(w)
    if th < 1e-9:
        return np.eye(3) + K + 0.5 * (K @ K)
    return np.eye(3) + (math.sin(th) / th) * K + ((1.0 - math.cos(th)) / (th * th)) * (K @ K)


def wrap_pi(a: float) -> float:
    """Wrap an angle to [-π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi
