"""Seeded wind gusts: mean wind plus a first-order Gauss–Markov gust per NED axis.

A Dryden-like low-pass of white noise: ``ġ = −g/τ + σ √(2/τ) ξ`` per axis (stationary std σ,
correlation time τ), integrated exactly for a fixed step. The drag force on the vehicle is
``F_I = ½ ρ C_dA |v_rel| v_rel`` with ``v_rel = v_wind_I − v_O_I``. Off unless constructed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.types import F64

RHO_AIR = 1.225  # [kg/m³] sea-level ISA


@dataclass(frozen=True)
class WindConfig:
    mean_I: tuple[float, float, float] = (0.0, 0.0, 0.0)  # [m/s] NED
    sigma_mps: tuple[float, float, float] = (0.5, 0.5, 0.2)  # gust std per axis
    tau_s: float = 2.0  # gust correlation time
    cd_area_m2: float = 0.12  # estimate: C_d·A of the frame, arm and gear (0.3 m² × 0.4)


class WindModel:
    """Wind velocity and drag force; deterministic for a given ``seed``."""

    def __init__(self, config: WindConfig | None = None, seed: int = 0) -> None:
        self.config = config or WindConfig()
        if self.config.tau_s <= 0.0:
            raise ValueError("WindConfig.tau_s must be > 0")
        self._rng = np.random.default_rng(seed)
        self._gust_I = np.zeros(3)
        self._sigma = np.asarray(self.config.sigma_mps, dtype=float)
        self._mean = np.asarray(self.config.mean_I, dtype=float)

    @property
    def wind_I(self) -> F64:
        return self._mean + self._gust_I

    def update(self, dt: float) -> F64:
        """Advance the gust by ``dt`` [s]; return the wind velocity [m/s, NED]."""
        a = math.exp(-dt / self.config.tau_s)
        self._gust_I = a * self._gust_I + self._sigma * math.sqrt(1.0 - a * a) * (
            self._rng.standard_normal(3)
        )
        return self.wind_I

    def drag_force_I(self, v_body_I: F64) -> F64:
        """Drag force [N, NED] on a body moving at ``v_body_I`` [m/s, NED] in the current wind."""
        v_rel = self.wind_I - np.asarray(v_body_I, dtype=float)
        k = 0.5 * RHO_AIR * self.config.cd_area_m2 * float(np.linalg.norm(v_rel))
        return np.asarray(k * v_rel, dtype=float)
