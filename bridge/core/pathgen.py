"""Path generator: safe operational space Ω and the desired-position projection, eqs. (10)–(15).

Frames (DESIGN.md errata): z_T, the target's third axis, lies along the cylinder's axis pointing
DOWN; the cone angle β is measured from the upward vertical u = −r_Zt, so the shell-and-cone Ω
sits above the target. With r = p_b − p_t (the paper's r_Tpb, Σ_I):

* (10) l_min ≤ ‖r‖ ≤ l_max,   (11) β_min ≤ ∠(u, r) ≤ β_max;
* (12) r_k = (u × r)/‖u × r‖ — erratum: divided by ‖u × r‖ (unit axis). Directly above or below
  the target it is undefined; the fallback axis is u × x_T (target x axis), normalised, which tilts r
  towards +x_T;
* (13) rotate r about r_k by β_min − β or β_max − β into the cone band (a rotation about u × r by
  a positive angle moves r away from u, i.e. increases β);
* (14) clamp the length into [l_min, l_max];   (15) p_b,d = p_t + r'.

Inside Ω the desired position is the current one; projecting twice changes nothing (a rotation
keeps the length, the length clamp keeps the direction).

The yaw setpoint points the vehicle's x axis at the target, from its current position; above the
target atan2 is singular, so inside a horizontal deadband the previous ψ_d is held, and ψ_d moves
at most ``yaw_rate_max`` per second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from bridge.core.dynamics import cross3
from bridge.core.frames import Mat3, Vec3, exp_so3, wrap_pi
from bridge.errors import InvalidInputError


def _v(name: str, x: object) -> Vec3:
    a = np.asarray(x, dtype=float)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise InvalidInputError(f"{name} must be a finite 3-vector, got {x!r}")
    return a


def _R(name: str, x: object) -> Mat3:
    a = np.asarray(x, dtype=float)
    if a.shape != (3, 3) or not np.isfinite(a).all():
        raise InvalidInputError(f"{name} must be a finite 3×3 matrix")
    if not np.allclose(a.T @ a, np.eye(3), atol=1e-3) or abs(np.linalg.det(a) - 1.0) > 1e-3:
        raise InvalidInputError(f"{name} is not a rotation matrix")
    return a


def _angle(u: Vec3, r: Vec3) -> float:
    """∠(u, r) ∈ [0, π], robust near 0 and π (atan2 of the cross and dot products)."""
    return math.atan2(float(np.linalg.norm(cross3(u, r))), float(u @ r))


@dataclass(frozen=True)
class SafeSpace:
    """Ω of eqs. (10)–(11): lengths [m], cone angles [rad] from the upward vertical −z_T."""

    l_min: float
    l_max: float
    beta_min: float
    beta_max: float

    def __post_init__(self) -> None:
        vals = (self.l_min, self.l_max, self.beta_min, self.beta_max)
        if not all(math.isfinite(v) for v in vals):
            raise InvalidInputError(f"SafeSpace bounds must be finite: {vals}")
        if not 0.0 < self.l_min <= self.l_max:
            raise InvalidInputError("need 0 < l_min <= l_max")
        if not 0.0 <= self.beta_min <= self.beta_max <= math.pi:
            raise InvalidInputError("need 0 <= beta_min <= beta_max <= π")

    def contains(self, p_I: Vec3, p_t_I: Vec3, R_IT: Mat3, tol: float = 1e-9) -> bool:
        """Eqs. (10)–(11) for the point p_I [m, Σ_I] around a target at p_t_I with attitude R_IT."""
        r = _v("p_I", p_I) - _v("p_t_I", p_t_I)
        u = -_R("R_IT", R_IT)[:, 2]
        n = float(np.linalg.norm(r))
        if not self.l_min - tol <= n <= self.l_max + tol:
            return False
        b = _angle(u, r)
        return self.beta_min - tol <= b <= self.beta_max + tol

    def project(self, p_I: Vec3, p_t_I: Vec3, R_IT: Mat3) -> Vec3:
        """Eqs. (12)–(15): the desired position p_b,d [m, Σ_I] for a vehicle at p_I."""
        p_t = _v("p_t_I", p_t_I)
        R_IT = _R("R_IT", R_IT)
        r = _v("p_I", p_I) - p_t
        u = -R_IT[:, 2]
        n = float(np.linalg.norm(r))
        if n < 1e-9:
            # At the target itself no direction exists: go straight up (β = 0), then (13)–(14).
            r = u * self.l_min
            n = self.l_min
        beta = _angle(u, r)
        # (13): rotate into the cone band about the (unit, erratum (12)) axis r_k
        if beta < self.beta_min or beta > self.beta_max:
            target_beta = self.beta_min if beta < self.beta_min else self.beta_max
            k = cross3(u, r)
            kn = float(np.linalg.norm(k))
            if kn < 1e-9 * n:
                k = cross3(u, R_IT[:, 0])  # fallback: above/below the target, use u × x_T
                kn = float(np.linalg.norm(k))
            r = exp_so3(k * ((target_beta - beta) / kn)) @ r
        # (14): clamp the length
        if n < self.l_min:
            r = r * (self.l_min / n)
        elif n > self.l_max:
            r = r * (self.l_max / n)
        return p_t + r  # (15)


class PathSetpoint(NamedTuple):
    p_bd_I: Vec3  # [m] desired position of O, Σ_I
    psi_d: float  # [rad] desired yaw


@dataclass(frozen=True)
class PathGeneratorParams:
    yaw_deadband_m: float = 0.15  # hold ψ_d when the target is closer than this horizontally
    yaw_rate_max: float = math.radians(45.0)  # [rad/s] slew limit of ψ_d


class PathGenerator:
    """Eqs. (10)–(15) plus the yaw setpoint. ``update(p_b_I, p_t_I, R_IT, psi_current, dt)``."""

    def __init__(self, space: SafeSpace, params: PathGeneratorParams | None = None) -> None:
        self.space = space
        self.params = params or PathGeneratorParams()
        self.reset()

    def reset(self) -> None:
        self._psi_d: float | None = None
        self.inside = False  # whether the last vehicle position was inside Ω

    def update(
        self, p_b_I: Vec3, p_t_I: Vec3, R_IT: Mat3, psi_current: float, dt: float
    ) -> PathSetpoint:
        """→ (p_bd_I, ψ_d). ``psi_current`` [rad] seeds ψ_d on the first call; ``dt`` [s] > 0."""
        if not (math.isfinite(dt) and dt > 0.0):
            raise InvalidInputError(f"dt must be finite and > 0, got {dt!r}")
        if not math.isfinite(psi_current):
            raise InvalidInputError("psi_current is not finite")
        p_b = _v("p_b_I", p_b_I)
        p_t = _v("p_t_I", p_t_I)
        p_d = self.space.project(p_b, p_t, R_IT)
        self.inside = bool(np.allclose(p_d, p_b, atol=1e-9, rtol=0.0))
        if self.inside:
            p_d = p_b.copy()

        prev = wrap_pi(psi_current) if self._psi_d is None else self._psi_d
        dx, dy = float(p_t[0] - p_b[0]), float(p_t[1] - p_b[1])
        # atan2 is singular above the target: hold inside the deadband
        goal = prev if math.hypot(dx, dy) < self.params.yaw_deadband_m else math.atan2(dy, dx)
        step = self.params.yaw_rate_max * dt
        err = wrap_pi(goal - prev)
        psi_d = wrap_pi(prev + max(-step, min(step, err)))
        self._psi_d = psi_d
        return PathSetpoint(p_d, psi_d)
