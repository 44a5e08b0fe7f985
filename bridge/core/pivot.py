"""Pivot calibration: the offset r_PO^B from a mocap rigid body's pivot P to the vehicle's O.

Rotate the vehicle by hand about O (a fixed point: O rests on a stand or a ball joint under the
CoM) through roll and pitch while the mocap records the pivot's pose (p_P^I, R_IB). O does not
move, so every sample satisfies

    p_O^I = p_P,k^I + R_IB,k r_PO^B        ⇔        [I  −R_IB,k] [p_O^I; r_PO^B] = p_P,k^I

and the stacked system (3N × 6) is solved in the least-squares sense (the classic pivot
calibration of tracked tools). A rotation about one axis only leaves r_PO^B unobservable along
that axis: the fit refuses data whose smallest singular value (per sample) is below
``min_excitation`` (about the RMS rotation angle away from the mean attitude, in radians).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.errors import IdentificationError, InvalidInputError
from bridge.types import F64


@dataclass(frozen=True)
class PivotFit:
    """r_po_B [m] in Σ_B (the config's ``mocap.vehicle_pivot_B``), the fixed point p_O_I [m] in
    Σ_I (NED), the RMS residual [m], the excitation (smallest singular value per sample) and the
    number of samples."""

    r_po_B: F64
    p_O_I: F64
    rms_m: float
    excitation: float
    n: int


def fit_pivot(p_P_I: F64, R_IB: F64, min_excitation: float = 0.1) -> PivotFit:
    """Least-squares pivot fit from N ≥ 3 poses: ``p_P_I`` (N, 3) [m] NED, ``R_IB`` (N, 3, 3)."""
    p = np.asarray(p_P_I, dtype=float)
    R = np.asarray(R_IB, dtype=float)
    n = p.shape[0] if p.ndim == 2 else 0
    if p.shape != (n, 3) or R.shape != (n, 3, 3) or n < 3:
        raise InvalidInputError(
            f"need N >= 3 poses as (N, 3) and (N, 3, 3), got {p.shape}, {R.shape}"
        )
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(R))):
        raise InvalidInputError("poses hold NaN/Inf")
    A = np.zeros((3 * n, 6))
    A[:, :3] = np.tile(np.eye(3), (n, 1))
    A[:, 3:] = -R.reshape(3 * n, 3)
    b = p.reshape(3 * n)
    sv = np.linalg.svd(A, compute_uv=False)
    excitation = float(sv[-1] / math.sqrt(n))
    if excitation < min_excitation:
        raise IdentificationError(
            f"too little rotation to see the offset (excitation {excitation:.3f} < "
            f"{min_excitation:g}): rotate the vehicle about O in roll and in pitch, ±20° or more"
        )
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    res = A @ x - b
    rms = float(np.sqrt(np.mean(np.sum(res.reshape(n, 3) ** 2, axis=1))))
    return PivotFit(r_po_B=x[3:], p_O_I=x[:3], rms_m=rms, excitation=excitation, n=n)
