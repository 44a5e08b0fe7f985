"""Newtons → MAVLink normalised collective thrust, for the vehicle backends.

The identified curves live in :mod:`bridge.core.thrust_curve`. A backend holds whatever curve the
service configured (the same object, so the hover-thrust estimator's updates apply at once) and
calls it through :func:`normalized`. Default: :class:`~bridge.core.thrust_curve.HoverThrustCurve`
(PX4 with THR_MDL_FAC: normalised thrust linear in force, pinned by the hover point,
``u = u_hover · F / (m g)``) for the nominal airframe plus arm.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from bridge.core.params import AircraftParams
from bridge.core.thrust_curve import HoverThrustCurve
from bridge.errors import ConfigError, InvalidInputError

ThrustMap = Callable[[float], Any]  # N → float or a ThrustCommand (``thrust_norm``, ``saturated``)


def default_curve(hover_thrust: float = 0.37, mass_kg: float | None = None) -> HoverThrustCurve:
    if mass_kg is None:
        p = AircraftParams()
        mass_kg = p.hex.mass_kg + p.arm_mass_kg
    try:
        return HoverThrustCurve(mass_kg, hover_thrust)
    except InvalidInputError as e:
        raise ConfigError(f"thrust curve: {e}") from None


def as_thrust_map(curve: Any, hover_thrust: float = 0.37) -> ThrustMap:
    """Accept a ``bridge.core.thrust_curve.ThrustCurve`` (its ``to_normalized``), any callable
    N → u, or None (the default hover-scaled curve)."""
    if curve is None:
        curve = default_curve(hover_thrust)
    f = getattr(curve, "to_normalized", None)
    if callable(f):
        return f  # type: ignore[no-any-return]
    if callable(curve):
        return curve  # type: ignore[no-any-return]
    raise ConfigError(f"thrust_curve {curve!r} is neither callable nor a thrust curve object")


def normalized(thrust_map: ThrustMap, thrust_N: float) -> tuple[float, bool]:
    """(u in [0, 1], saturated) for a thrust [N]; raises ConfigError if the curve gives NaN."""
    r: Any = thrust_map(thrust_N)
    u = float(r.thrust_norm if hasattr(r, "thrust_norm") else r)
    sat = bool(getattr(r, "saturated", False))
    if u != u:  # NaN
        raise ConfigError(f"thrust curve returned NaN for {thrust_N} N")
    if u < 0.0 or u > 1.0:
        sat = True
        u = min(max(u, 0.0), 1.0)
    return u, sat
