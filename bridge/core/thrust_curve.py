"""Collective thrust in newtons ↔ MAVLink normalised thrust (SET_ATTITUDE_TARGET.thrust, [0, 1]).

Three identified models, all clamped to [0, 1] with the saturation reported:

* :class:`LinearThrustCurve` — PX4 with THR_MDL_FAC set right linearises the rotors, so the
  normalised collective thrust is proportional to force: u = F / F_max,total.
* :class:`RotorModelThrustCurve` — a flight controller that passes u to the ESCs unlinearised
  (THR_MDL_FAC = 0) on rotors whose per-rotor thrust is T/T_max = f u² + (1 − f) u; the bridge then
  inverts that: u = (−(1 − f) + √((1 − f)² + 4 f t)) / (2 f), t = F / F_max,total.
* :class:`HoverThrustCurve` — PX4's own position-controller scaling: u = F / (m g) · u_hover,
  with u_hover from the online estimator (:mod:`bridge.core.hover_thrust`) or configuration.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

from bridge.core.params import G0, HexParams
from bridge.errors import InvalidInputError


@dataclass(frozen=True, slots=True)
class ThrustCommand:
    thrust_norm: float  # [0, 1], what goes on the wire
    saturated_low: bool = False  # the request was below 0 (clamped)
    saturated_high: bool = False  # the request exceeded 1 (clamped)

    @property
    def saturated(self) -> bool:
        return self.saturated_low or self.saturated_high


def _finite(name: str, x: float) -> float:
    v = float(x)
    if not math.isfinite(v):
        raise InvalidInputError(f"{name} is not finite: {x!r}")
    return v


class ThrustCurve(ABC):
    """Newtons ↔ normalised thrust. Subclasses implement the unclamped maps."""

    @abstractmethod
    def _normalized(self, F_N: float) -> float: ...

    @abstractmethod
    def _newtons(self, u: float) -> float: ...

    def to_normalized(self, F_N: float) -> ThrustCommand:
        """Collective thrust F [N] → normalised command, clamped to [0, 1]."""
        F = _finite("F_N", F_N)
        if F <= 0.0:
            return ThrustCommand(0.0, saturated_low=F < 0.0)
        u = self._normalized(F)
        if u > 1.0:
            return ThrustCommand(1.0, saturated_high=True)
        return ThrustCommand(u)

    def to_newtons(self, thrust_norm: float) -> float:
        """Normalised command (clamped to [0, 1]) → collective thrust [N]."""
        u = min(1.0, max(0.0, _finite("thrust_norm", thrust_norm)))
        return self._newtons(u)


class LinearThrustCurve(ThrustCurve):
    def __init__(self, max_total_thrust_N: float) -> None:
        self.F_max = _finite("max_total_thrust_N", max_total_thrust_N)
        if self.F_max <= 0.0:
            raise InvalidInputError("max_total_thrust_N must be > 0")

    def _normalized(self, F_N: float) -> float:
        return F_N / self.F_max

    def _newtons(self, u: float) -> float:
        return u * self.F_max


class RotorModelThrustCurve(ThrustCurve):
    def __init__(self, max_total_thrust_N: float, model_factor: float) -> None:
        self.F_max = _finite("max_total_thrust_N", max_total_thrust_N)
        self.f = _finite("model_factor", model_factor)
        if self.F_max <= 0.0:
            raise InvalidInputError("max_total_thrust_N must be > 0")
        if not 0.0 <= self.f <= 1.0:
            raise InvalidInputError("model_factor must lie in [0, 1] (PX4 THR_MDL_FAC)")

    def _normalized(self, F_N: float) -> float:
        t = F_N / self.F_max
        f = self.f
        if f < 1e-9:
            return t
        b = 1.0 - f
        # stable root of f u² + b u − t = 0 (no cancellation for small f)
        return 2.0 * t / (b + math.sqrt(b * b + 4.0 * f * t))

    def _newtons(self, u: float) -> float:
        return self.F_max * (self.f * u * u + (1.0 - self.f) * u)


class HoverThrustCurve(ThrustCurve):
    """u = F/(m g) · u_hover. Update ``hover_thrust`` from the estimator, ``mass_kg`` on grasp."""

    def __init__(self, mass_kg: float, hover_thrust: float, g: float = G0) -> None:
        self.mass_kg = mass_kg
        self.hover_thrust = hover_thrust
        self.g = _finite("g", g)

    @property
    def mass_kg(self) -> float:
        return self._m

    @mass_kg.setter
    def mass_kg(self, m: float) -> None:
        v = _finite("mass_kg", m)
        if v <= 0.0:
            raise InvalidInputError("mass_kg must be > 0")
        self._m = v

    @property
    def hover_thrust(self) -> float:
        return self._uh

    @hover_thrust.setter
    def hover_thrust(self, u_h: float) -> None:
        v = _finite("hover_thrust", u_h)
        if not 0.0 < v < 1.0:
            raise InvalidInputError(f"hover_thrust must lie in (0, 1), got {v}")
        self._uh = v

    def _normalized(self, F_N: float) -> float:
        return F_N / (self._m * self.g) * self._uh

    def _newtons(self, u: float) -> float:
        return u / self._uh * self._m * self.g


def thrust_curve(
    kind: str,
    hex_params: HexParams | None = None,
    mass_kg: float | None = None,
    hover_thrust: float | None = None,
) -> ThrustCurve:
    """Build a curve by configuration name: ``"linear" | "rotor_model" | "hover"``."""
    hp = hex_params or HexParams()
    if kind == "linear":
        return LinearThrustCurve(hp.max_total_thrust_N)
    if kind == "rotor_model":
        return RotorModelThrustCurve(hp.max_total_thrust_N, hp.thrust_model_factor)
    if kind == "hover":
        if mass_kg is None or hover_thrust is None:
            raise InvalidInputError("thrust curve 'hover' needs mass_kg and hover_thrust")
        return HoverThrustCurve(mass_kg, hover_thrust)
    raise InvalidInputError(f"unknown thrust curve {kind!r} (linear, rotor_model, hover)")
