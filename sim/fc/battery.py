"""Battery: the pack model (PX4 SITL's simulated battery, or a current model) and the warning
level that PX4's battery module derives from the remaining charge (BAT_LOW/CRIT/EMERGEN_THR)."""

from __future__ import annotations

import enum

import numpy as np

from bridge.types import F64


class BatteryLevel(enum.IntEnum):
    """PX4 battery_status.warning (ordered: a higher level is worse)."""

    OK = 0
    LOW = 1
    CRITICAL = 2
    EMERGENCY = 3


def battery_level(remaining: float, low: float, critical: float, emergency: float) -> BatteryLevel:
    """Warning level of a remaining charge fraction [0, 1] for the three thresholds (fractions,
    BAT_LOW_THR > BAT_CRIT_THR > BAT_EMERGEN_THR)."""
    if remaining < emergency:
        return BatteryLevel.EMERGENCY
    if remaining < critical:
        return BatteryLevel.CRITICAL
    if remaining < low:
        return BatteryLevel.LOW
    return BatteryLevel.OK


class Battery:
    """6S LiPo: coulomb counting, open-circuit voltage linear in charge, internal resistance."""

    def __init__(self, cells: int, capacity_Ah: float, r_int_ohm: float = 0.015) -> None:
        self.cells = cells
        self.capacity_Ah = capacity_Ah
        self.r_int = r_int_ohm
        self.remaining = 1.0
        self.consumed_mAh = 0.0
        self.current_A = 0.0
        self.voltage_V = self.ocv()

    def ocv(self) -> float:
        """Open-circuit voltage [V]: 3.5 V per cell empty, 4.2 V full."""
        return self.cells * (3.5 + 0.7 * max(0.0, self.remaining))

    def update(self, t_rotor: F64, dt: float, drain_s: float, min_frac: float) -> None:
        """Advance ``dt`` [s] at normalised rotor thrusts ``t_rotor``; ``drain_s`` > 0 drains
        linearly in that time (PX4 SITL's SIM_BAT_DRAIN) down to ``min_frac``."""
        # ≈ 5 A per E800 rotor at hover (7.4 N ≈ 0.36 of max), current ∝ thrust^1.5 (estimate).
        # (plain floats over the six rotors)
        self.current_A = 0.6 + sum(
            23.0 * min(max(x, 0.0), 1.0) ** 1.5 for x in np.asarray(t_rotor, dtype=float).tolist()
        )
        if drain_s > 0:
            self.remaining = max(min_frac, self.remaining - dt / drain_s)
            self.consumed_mAh = (1.0 - self.remaining) * self.capacity_Ah * 1000.0
        else:
            self.consumed_mAh += self.current_A * dt / 3.6
            self.remaining = max(min_frac, 1.0 - self.consumed_mAh / (self.capacity_Ah * 1000.0))
        self.voltage_V = self.ocv() - self.r_int * self.current_A
