"""Joint-limit guard shared by the arm backends (pure: arrays in, arrays out)."""

from __future__ import annotations

import numpy as np

from bridge.types import F64


def limit_rates(q: F64, dq_meas: F64, dq_cmd: F64, q_min: F64, q_max: F64,
                horizon_s: float) -> F64:
    """Zero every commanded rate [rad/s] that would carry its joint past a limit [rad] by the
    next cycle: ``q`` was measured about ``horizon_s`` ago and the command holds for about as
    long again, so ``q + (dq_meas + dq_cmd)·horizon`` predicts the joint at the next cycle.
    Rates pointing back inside the range always pass."""
    q_next = q + (dq_meas + dq_cmd) * horizon_s
    out = ((q_next >= q_max) | (q >= q_max)) & (dq_cmd > 0)
    out |= ((q_next <= q_min) | (q <= q_min)) & (dq_cmd < 0)
    return np.where(out, 0.0, dq_cmd)
