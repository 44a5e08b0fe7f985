"""Motive's frame → NED, and the rigid-body pivot → the body's reference point.

Motive's world frame Σ_M is right-handed. **Y-up** (Motive's default streaming setting): +Y up,
+X and +Z on the ground plane as set by the calibration square (+Z along its long leg, +X along
its short leg), so ``x × y = z``. **Z-up** (streaming option): +Z up, +X, +Y on the ground.

At zero yaw alignment Motive's +X axis points north:

* Y-up: ``N = x, E = z, D = −y``
* Z-up: ``N = x, E = −y, D = −z``

A configured yaw ``yaw_align`` [rad] is the heading of Motive's +X axis measured from north
towards east (a rotation about NED's down axis): ``R_IM = Rz(yaw_align) · R_canon``. An optional
``origin_I`` is Motive's origin expressed in NED.

Rigid bodies: Motive streams the pivot position ``p_P_M`` and ``q_MR`` (rigid-body frame Σ_R →
Σ_M). Σ_R is the frame Motive assigned when the rigid body was created; ``q_RB`` (Σ_B → Σ_R) says
how the vehicle's FRD frame (or the target's Σ_T) sits in it. The default assumes the body was
created level with its forward axis along Motive's +X, i.e. ``R_RB = R_canon^T``, so that a body
that has not moved since creation reads ``R_IB = Rz(yaw_align)``. The pivot offset ``r_po_B`` is
the vector from the pivot P to the reference point (O for the vehicle, T for the target) in Σ_B:
``p_O_I = p_P_I + R_IB r_po_B``. Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge.core.frames import quat_to_rot, rot_to_quat, rot_zyx
from bridge.errors import InvalidInputError
from bridge.types import F64

# Σ_M → NED at zero yaw: rows are N, E, D expressed in Motive coordinates.
_R_CANON_Y_UP: F64 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
_R_CANON_Z_UP: F64 = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


class UpAxis(enum.Enum):
    Y = "y"
    Z = "z"


def r_canon(up: UpAxis) -> F64:
    """Σ_M → NED at zero yaw alignment."""
    return (_R_CANON_Y_UP if up is UpAxis.Y else _R_CANON_Z_UP).copy()


def _vec3(v: object, what: str) -> F64:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{what} must be 3 finite numbers, got {v!r}")
    return a


def _quat(q: object, what: str) -> F64:
    a = np.asarray(q, dtype=float).reshape(-1)
    if a.shape != (4,) or not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{what} must be 4 finite numbers (w, x, y, z), got {q!r}")
    n = float(np.linalg.norm(a))
    if abs(n - 1.0) > 1e-3:
        raise InvalidInputError(f"{what} is not a unit quaternion (norm {n})")
    return a / n


# The per-sample paths (this module's motive_to_ned, the SITL emulator's capture) work on plain
# floats: numpy's per-call cost dominates 3-vector and 3×3 algebra.
Mat9 = tuple[float, float, float, float, float, float, float, float, float]  # 3×3, row-major


def mat9(R: object) -> Mat9:
    """A 3×3 matrix as a row-major 9-tuple of floats."""
    r = [float(c) for c in np.asarray(R, dtype=float).reshape(9)]
    return r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8]


def mat9_mul(a: Mat9, b: Mat9) -> Mat9:
    """Product of two row-major 3×3 matrices."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = b
    return (
        a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
        a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
        a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8,
    )  # fmt: skip


def unit_quat_mat9(q: object, what: str) -> Mat9:
    """R (row-major) of a (w, x, y, z) quaternion that must be 4 finite numbers of unit norm
    (within 1e-3); normalised. :class:`InvalidInputError` otherwise."""
    w, x, y, z = _floats(q, 4, what, " (w, x, y, z)")
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if abs(n - 1.0) > 1e-3:
        raise InvalidInputError(f"{what} is not a unit quaternion (norm {n})")
    w, x, y, z = w / n, x / n, y / n, z / n
    return (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )  # fmt: skip


def _floats(v: object, n: int, what: str, kind: str) -> tuple[float, ...]:
    """``n`` finite floats from a tuple, list or array."""
    try:
        seq: Any = v.tolist() if isinstance(v, np.ndarray) else v
        out = tuple(float(c) for c in seq)
    except (TypeError, ValueError):
        out = ()
    if len(out) != n or not all(math.isfinite(c) for c in out):
        raise InvalidInputError(f"{what} must be {n} finite numbers{kind}, got {v!r}")
    return out


@dataclass(frozen=True)
class MotiveAlignment:
    """How Motive's world sits in NED (see module docstring)."""

    up: UpAxis = UpAxis.Y
    yaw_align: float = 0.0  # [rad] heading of Motive +X from north, towards east
    origin_I: F64 = field(default_factory=lambda: np.zeros(3))  # [m] Motive origin in NED
    _R_IM: F64 = field(init=False, repr=False, compare=False)
    _rows: Mat9 = field(init=False, repr=False, compare=False)  # R_IM, row-major
    _origin: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not math.isfinite(self.yaw_align):
            raise InvalidInputError("yaw_align must be finite")
        object.__setattr__(self, "origin_I", _vec3(self.origin_I, "origin_I"))
        object.__setattr__(self, "_R_IM", rot_zyx(0.0, 0.0, self.yaw_align) @ r_canon(self.up))
        object.__setattr__(self, "_rows", mat9(self._R_IM))
        object.__setattr__(self, "_origin", tuple(float(c) for c in self.origin_I))

    @property
    def R_IM(self) -> F64:
        """Σ_M → Σ_I (NED)."""
        return self._R_IM.copy()


@dataclass(frozen=True)
class RigidBodyMount:
    """Where the body's reference frame sits relative to its Motive rigid body."""

    r_po_B: F64 = field(default_factory=lambda: np.zeros(3))  # [m] pivot → O (or T), in Σ_B
    q_RB: F64 | None = None  # Σ_B → Σ_R (w, x, y, z); None = created level, facing Motive +X
    _R_RB: dict[UpAxis, F64] = field(init=False, repr=False, compare=False)
    _rows: dict[UpAxis, Mat9] = field(init=False, repr=False, compare=False)
    _r_po: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "r_po_B", _vec3(self.r_po_B, "r_po_B"))
        if self.q_RB is not None:
            object.__setattr__(self, "q_RB", _quat(self.q_RB, "q_RB"))
        object.__setattr__(
            self,
            "_R_RB",
            {up: r_canon(up).T if self.q_RB is None else quat_to_rot(self.q_RB) for up in UpAxis},
        )
        object.__setattr__(self, "_rows", {up: mat9(R) for up, R in self._R_RB.items()})
        object.__setattr__(self, "_r_po", tuple(float(c) for c in self.r_po_B))

    def R_RB(self, up: UpAxis) -> F64:
        """Σ_B → Σ_R."""
        return self._R_RB[up].copy()


_NO_MOUNT = RigidBodyMount()


def motive_to_ned(
    p_P_M: object, q_MR: object, align: MotiveAlignment, mount: RigidBodyMount | None = None
) -> tuple[F64, F64]:
    """Pivot pose in Motive's frame → reference-point pose ``(p_I, q_IB)`` in NED:
    ``R_IB = R_IM R_MR R_RB``, ``p_I = origin_I + R_IM p_P_M + R_IB r_po_B``.

    Runs once per mocap sample, so it is written on plain floats; the matrix form is
    :func:`ned_to_motive`'s inverse (tested against it)."""
    mount = mount or _NO_MOUNT
    px, py, pz = _floats(p_P_M, 3, "p_P_M", "")
    m = align._rows
    R_IB = mat9_mul(mat9_mul(m, unit_quat_mat9(q_MR, "q_MR")), mount._rows[align.up])
    rx, ry, rz = mount._r_po
    ox, oy, oz = align._origin
    p_I = np.array(
        (
            ox + m[0] * px + m[1] * py + m[2] * pz + R_IB[0] * rx + R_IB[1] * ry + R_IB[2] * rz,
            oy + m[3] * px + m[4] * py + m[5] * pz + R_IB[3] * rx + R_IB[4] * ry + R_IB[5] * rz,
            oz + m[6] * px + m[7] * py + m[8] * pz + R_IB[6] * rx + R_IB[7] * ry + R_IB[8] * rz,
        )
    )
    return p_I, rot_to_quat(np.array(R_IB).reshape(3, 3))


def ned_to_motive(
    p_I: object, q_IB: object, align: MotiveAlignment, mount: RigidBodyMount | None = None
) -> tuple[F64, F64]:
    """Inverse of :func:`motive_to_ned`: reference-point pose in NED → pivot pose in Motive's frame
    ``(p_P_M, q_MR)`` (the emulator's view of the world)."""
    mount = mount or _NO_MOUNT
    p = _vec3(p_I, "p_I")
    R_IB = quat_to_rot(_quat(q_IB, "q_IB"))
    R_IM = align._R_IM
    p_P_I = p - R_IB @ mount.r_po_B
    p_P_M = R_IM.T @ (p_P_I - align.origin_I)
    R_MR = R_IM.T @ R_IB @ mount._R_RB[align.up].T
    return p_P_M, rot_to_quat(R_MR)
