"""Small dense linear algebra on the control cycle's hot path, bit-identical to ``np.linalg``.

numpy.linalg's LAPACK gufuncs are called directly: on 4×4 … 7×7 matrices the public wrappers
spend about as much time checking and converting their arguments as LAPACK spends computing
(same LAPACK call, same result bit for bit). The gufuncs live in a private numpy module; if a
numpy release moves them, everything here falls back to the public functions (only slower). A
non-finite result (singular matrix, no convergence) also goes to the public function, which
raises ``LinAlgError`` as it always did.
"""

from __future__ import annotations

import importlib
import math
from typing import Any

import numpy as np

from bridge.types import F64

try:
    _LA: Any = importlib.import_module("numpy.linalg._umath_linalg")
except ImportError:  # a numpy without it: the public functions only
    _LA = None
_INV = getattr(_LA, "inv", None)
_SVD_F = getattr(_LA, "svd_f", None)
_SOLVE1 = getattr(_LA, "solve1", None)


def inv_small(S: F64) -> F64:
    """``np.linalg.inv(S)`` for a float64 square matrix known to be invertible in practice (an
    innovation covariance H P Hᵀ + R with R > 0)."""
    if _INV is not None:
        out: F64 = _INV(S, signature="d->d")
        if math.isfinite(float(out.sum())):
            return out
    return np.asarray(np.linalg.inv(S), dtype=np.float64)


def svd_full(A: F64) -> tuple[F64, F64, F64]:
    """``np.linalg.svd(A, full_matrices=True)`` of a finite float64 m×n matrix (U, s, Vᵀ)."""
    if _SVD_F is not None and A.shape[0] <= A.shape[1]:
        U, s, Vt = _SVD_F(A, signature="d->ddd")
        if math.isfinite(float(s.sum())):
            return U, s, Vt
    U, s, Vt = np.linalg.svd(A, full_matrices=True)
    return U, s, Vt


def solve_small(A: F64, b: F64) -> F64:
    """``np.linalg.solve(A, b)`` for a float64 square ``A`` and a vector ``b``."""
    if _SOLVE1 is not None:
        x: F64 = _SOLVE1(A, b, signature="dd->d")
        if math.isfinite(float(x.sum())):
            return x
    return np.asarray(np.linalg.solve(A, b), dtype=np.float64)


__all__ = ["inv_small", "solve_small", "svd_full"]
