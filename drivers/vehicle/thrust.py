"""Newtons → MAVLink normalised collective thrust, for the vehicle backends.

The identified curve lives in ``bridge.core.thrust_curve``; this module adapts whatever is
configured to a plain ``Callable[[float], float]`` (N → [0, 1]) and provides the fallback: PX4
with THR_MDL_FAC set linearises the rotor curve, so normalised collective thrust is linear in
force and pinned by the hover point, ``u = u_hover · F / (m g)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from bridge.core.params import G0, AircraftParams
from bridge.errors import ConfigError

ThrustMap = Callable[[float], float]


class LinearThrustCurve:
    """``u = hover_thrust · F / hover_force_N`` (PX4 with THR_MDL_FAC; hover_thrust ≈ MPC_THR_HOVER)."""

    def __init__(self, hover_thrust: float = 0.37, hover_force_N: float | None = None) -> None:
        if hover_force_N is None:
            p = AircraftParams()
            hover_force_N = (p.hex.mass_kg + p.arm_mass_kg) * G0
        if not 0.0 < hover_thrust < 1.0 or not hover_force_N > 0.0:
            raise ConfigError(f"thrust curve: hover_thrust {hover_thrust} must be in (0, 1) and "
                              f"hover_force_N {hover_force_N} > 0")
        self.hover_thrust = float(hover_thrust)
        self.hover_force_N = float(hover_force_N)

    def __call__(self, thrust_N: float) -> float:
        return self.hover_thrust * thrust_N / self.hover_force_N

    def inverse(self, u: float) -> float:
        return u * self.hover_force_N / self.hover_thrust


def as_thrust_map(curve: Any, hover_thrust: float = 0.37) -> ThrustMap:
    """Accept a callable N → u, an object with ``normalized``/``to_normalized``/``newtons_to_normalized``
    (the core's curve), or None (the linear fallback)."""
    if curve is None:
        return LinearThrustCurve(hover_thrust)
    for name in ("to_normalized", "normalized", "newtons_to_normalized", "thrust_to_normalized",
                 "to_normalised", "normalised"):
        f = getattr(curve, name, None)
        if callable(f):
            return f  # type: ignore[no-any-return]
    if callable(curve):
        return curve  # type: ignore[no-any-return]
    raise ConfigError(f"thrust_curve {curve!r} is neither callable nor a thrust curve object")
