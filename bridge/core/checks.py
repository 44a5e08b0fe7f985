"""Cheap input checks for the control laws (they run at 100–250 Hz).

Each raises :class:`~bridge.errors.InvalidInputError` naming the argument. The ``*_f`` variants
return plain floats for the float fast paths of the controllers; same checks, same errors.
"""

from __future__ import annotations

import math

import numpy as np

from bridge.core.dynamics import cross3
from bridge.core.frames import Mat3, Vec3
from bridge.errors import InvalidInputError

F9 = tuple[float, float, float, float, float, float, float, float, float]
_EYE3 = np.eye(3)


def vec3(name: str, v: object) -> Vec3:
    """A finite (3,) array."""
    a = np.asarray(v, dtype=float)
    if a.shape != (3,):
        raise InvalidInputError(f"{name} must have shape (3,), got {a.shape}")
    if not math.isfinite(float(a[0]) + float(a[1]) + float(a[2])):
        raise InvalidInputError(f"{name} is not finite: {a!r}")
    return a


def vec3_f(name: str, v: object) -> tuple[float, float, float]:
    """:func:`vec3` as plain floats."""
    a = np.asarray(v, dtype=float)
    if a.shape != (3,):
        raise InvalidInputError(f"{name} must have shape (3,), got {a.shape}")
    x, y, z = a.tolist()
    if not math.isfinite(x + y + z):
        raise InvalidInputError(f"{name} is not finite: {a!r}")
    return x, y, z


def rot(name: str, R: object) -> Mat3:
    """A rotation matrix. Loose orthonormality check (catches garbage or a non-rotation, not float
    drift); written without np.allclose/det, which would dominate a 250 Hz update. NaN fails."""
    a = np.asarray(R, dtype=float)
    if a.shape != (3, 3):
        raise InvalidInputError(f"{name} must have shape (3, 3), got {a.shape}")
    err = float(np.abs(a.T @ a - _EYE3).max())
    det = float(cross3(a[:, 0], a[:, 1]) @ a[:, 2])
    if not (err <= 1e-3 and abs(det - 1.0) <= 1e-3):
        if not np.isfinite(a).all():
            raise InvalidInputError(f"{name} is not finite")
        raise InvalidInputError(f"{name} is not a rotation matrix")
    return a


def rot_f(name: str, R: object) -> tuple[F9, Mat3]:
    """:func:`rot` in floats: (row-major entries, the array)."""
    a = np.asarray(R, dtype=float)
    if a.shape != (3, 3):
        raise InvalidInputError(f"{name} must have shape (3, 3), got {a.shape}")
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a.tolist()
    # AᵀA − I entry-wise and det(A) = (a₀ × a₁)·a₂ over columns; NaN fails every comparison
    # (chained comparisons: a generator over the six would cost more than the arithmetic)
    det = (
        (a10 * a21 - a20 * a11) * a02
        + (a20 * a01 - a00 * a21) * a12
        + (a00 * a11 - a10 * a01) * a22
    )
    if not (
        -1e-3 <= a00 * a00 + a10 * a10 + a20 * a20 - 1.0 <= 1e-3
        and -1e-3 <= a01 * a01 + a11 * a11 + a21 * a21 - 1.0 <= 1e-3
        and -1e-3 <= a02 * a02 + a12 * a12 + a22 * a22 - 1.0 <= 1e-3
        and -1e-3 <= a00 * a01 + a10 * a11 + a20 * a21 <= 1e-3
        and -1e-3 <= a00 * a02 + a10 * a12 + a20 * a22 <= 1e-3
        and -1e-3 <= a01 * a02 + a11 * a12 + a21 * a22 <= 1e-3
        and -1e-3 <= det - 1.0 <= 1e-3
    ):
        if not np.isfinite(a).all():
            raise InvalidInputError(f"{name} is not finite")
        raise InvalidInputError(f"{name} is not a rotation matrix")
    return (a00, a01, a02, a10, a11, a12, a20, a21, a22), a


def rot_allclose(name: str, x: object) -> Mat3:
    """A rotation matrix as ``np.allclose(RᵀR, I, atol=1e-3)`` (rtol 1e-5) and |det R − 1| ≤ 1e-3
    judge it, in plain floats: the check of the kinematics functions (relkin, pathgen)."""
    a = np.asarray(x, dtype=float)
    if a.shape != (3, 3):
        raise InvalidInputError(f"{name} must be a finite 3×3 matrix")
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a.tolist()
    if not math.isfinite(a00 + a01 + a02 + a10 + a11 + a12 + a20 + a21 + a22) and not (
        np.isfinite(a).all()
    ):
        raise InvalidInputError(f"{name} must be a finite 3×3 matrix")
    # RᵀR ≈ I (entry-wise, as np.allclose(atol=1e-3) with rtol 1e-5) and det ≈ +1, in floats
    # (chained comparisons: generators over the entries would cost more than the arithmetic)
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
    if not (ok_diag and ok_off) or abs(det - 1.0) > 1e-3:
        raise InvalidInputError(f"{name} is not a rotation matrix")
    return a


def scalar(name: str, x: float, *, positive: bool = False, nonneg: bool = False) -> float:
    """A finite float (optionally > 0 or ≥ 0)."""
    v = float(x)
    if not math.isfinite(v):
        raise InvalidInputError(f"{name} is not finite: {x!r}")
    if positive and v <= 0.0:
        raise InvalidInputError(f"{name} must be > 0, got {v}")
    if nonneg and v < 0.0:
        raise InvalidInputError(f"{name} must be >= 0, got {v}")
    return v
