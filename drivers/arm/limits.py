"""Joint calibration and joint-limit guard shared by the arm backends (pure: arrays in/out)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from bridge.errors import ConfigError
from bridge.types import F64
from drivers.arm.base import N_JOINTS

DEFAULT_Q_LIMIT = math.pi - 0.1  # [rad] when the config gives none


def joint_vector(v: Sequence[float] | float | None, default: float, name: str) -> F64:
    """One finite value per joint from a scalar, a sequence of ``N_JOINTS`` or None (default)."""
    if v is None:
        return np.full(N_JOINTS, default)
    try:
        a = np.broadcast_to(np.asarray(v, dtype=float), (N_JOINTS,)).copy()
    except ValueError as e:
        raise ConfigError(f"{name} must be {N_JOINTS} values, got {v!r}") from e
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{name} must be {N_JOINTS} finite values, got {v!r}")
    return a


def joint_calibration(
    directions: Sequence[float] | None,
    zero_offsets: Sequence[float] | None,
    q_min: Sequence[float] | float | None,
    q_max: Sequence[float] | float | None,
) -> tuple[F64, F64, F64, F64]:
    """Validated (directions ±1, zero offsets [rad], q_min, q_max [rad]) for
    ``q_k = direction_k · (actuator angle − zero_offset_k)``; limits default to ±DEFAULT_Q_LIMIT."""
    d = joint_vector(directions, 1.0, "directions")
    if not np.all(np.abs(d) == 1.0):
        raise ConfigError("directions must be +1 or -1")
    z = joint_vector(zero_offsets, 0.0, "zero_offsets")
    lo = joint_vector(q_min, -DEFAULT_Q_LIMIT, "q_min")
    hi = joint_vector(q_max, DEFAULT_Q_LIMIT, "q_max")
    if np.any(lo >= hi):
        raise ConfigError("q_min must be below q_max")
    return d, z, lo, hi


def limit_rates(q: F64, dq_meas: F64, dq_cmd: F64, q_min: F64, q_max: F64, horizon_s: float) -> F64:
    """Zero every commanded rate [rad/s] that would carry its joint past a limit [rad] by the
    next cycle: ``q`` was measured about ``horizon_s`` ago and the command holds for about as
    long again, so ``q + (dq_meas + dq_cmd)·horizon`` predicts the joint at the next cycle.
    Rates pointing back inside the range always pass."""
    q_next = q + (dq_meas + dq_cmd) * horizon_s
    out = ((q_next >= q_max) | (q >= q_max)) & (dq_cmd > 0)
    out |= ((q_next <= q_min) | (q <= q_min)) & (dq_cmd < 0)
    return np.where(out, 0.0, dq_cmd)
