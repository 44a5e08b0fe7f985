"""Path generator: safe operational space Ω and the desired-position projection, eqs. (10)–(15).

Frames (docs/equations.md, errata): z_T, the target's third axis, lies along the cylinder's axis pointing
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
target atan2 is singular, so inside a horizontal deadband the previous ψ_d is held. ψ_d follows the
bearing ψ_bt with its rate ψ̇_bt (relative kinematics, :func:`bridge.core.relkin.bearing_and_rate`)
as feed-forward, within the vehicle's yaw-rate and yaw-acceleration limits: the rate that closes
the remaining error is the braking curve √(2 a_max |e|) (deadbeat when a_max is infinite), added to
ψ̇_bt, clamped to ±``yaw_rate_max`` and changed by at most ``yaw_accel_max`` dt per step. The
shaped rate ψ̇_d goes to the flight controller as the attitude setpoint's yaw-rate feed-forward, so
its yaw loop does not lag by ψ̇/K_ψ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from bridge.core import kernels
from bridge.core.checks import rot_allclose as _R
from bridge.core.frames import Mat3, Vec3, wrap_pi
from bridge.errors import InvalidInputError


def _v(name: str, x: object) -> Vec3:
    a = np.asarray(x, dtype=float)
    # a float sum is finite iff every entry is (overflow aside: then checked exactly)
    if a.shape != (3,) or (not math.isfinite(sum(a.tolist())) and not np.isfinite(a).all()):
        raise InvalidInputError(f"{name} must be a finite 3-vector, got {x!r}")
    return a


def _angle(u: Vec3, r: Vec3) -> float:
    """∠(u, r) ∈ [0, π], robust near 0 and π (atan2 of the cross and dot products)."""
    return _angle_f(*u.tolist(), *r.tolist())


def _angle_f(u0: float, u1: float, u2: float, r0: float, r1: float, r2: float) -> float:
    c0, c1, c2 = u1 * r2 - u2 * r1, u2 * r0 - u0 * r2, u0 * r1 - u1 * r0
    return math.atan2(math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), u0 * r0 + u1 * r1 + u2 * r2)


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
        R = _R("R_IT", R_IT)
        return self._project(_v("p_I", p_I), p_t, R)

    def _project(self, p: Vec3, p_t: Vec3, R_IT: Mat3) -> Vec3:
        """:meth:`project` of inputs already checked (``_v``, ``_R``)."""
        # plain floats from here: numpy's per-call cost dominates 3-vector algebra
        t0, t1, t2 = p_t.tolist()
        p0, p1, p2 = p.tolist()
        (x0, _, z0), (x1, _, z1), (x2, _, z2) = R_IT.tolist()
        r0, r1, r2 = p0 - t0, p1 - t1, p2 - t2
        u0, u1, u2 = -z0, -z1, -z2
        n = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        if n < 1e-9:
            # At the target itself no direction exists: go straight up (β = 0), then (13)–(14).
            r0, r1, r2 = u0 * self.l_min, u1 * self.l_min, u2 * self.l_min
            n = self.l_min
        beta = _angle_f(u0, u1, u2, r0, r1, r2)
        # (13): rotate into the cone band about the (unit, erratum (12)) axis r_k
        if beta < self.beta_min or beta > self.beta_max:
            target_beta = self.beta_min if beta < self.beta_min else self.beta_max
            k0, k1, k2 = u1 * r2 - u2 * r1, u2 * r0 - u0 * r2, u0 * r1 - u1 * r0
            kn = math.sqrt(k0 * k0 + k1 * k1 + k2 * k2)
            if kn < 1e-9 * n:
                # fallback: above/below the target, use u × x_T
                k0, k1, k2 = u1 * x2 - u2 * x1, u2 * x0 - u0 * x2, u0 * x1 - u1 * x0
                kn = math.sqrt(k0 * k0 + k1 * k1 + k2 * k2)
            s = (target_beta - beta) / kn
            r0, r1, r2 = _rotate(k0 * s, k1 * s, k2 * s, r0, r1, r2)
        # (14): clamp the length
        if n < self.l_min:
            c = self.l_min / n
            r0, r1, r2 = r0 * c, r1 * c, r2 * c
        elif n > self.l_max:
            c = self.l_max / n
            r0, r1, r2 = r0 * c, r1 * c, r2 * c
        return np.array([t0 + r0, t1 + r1, t2 + r2])  # (15)


def station_point(space: SafeSpace, p_t_I: Vec3, R_IT: Mat3, psi: float) -> Vec3:
    """The middle of Ω seen along the heading ψ [rad]: p_t + l_s (cos β_s u − sin β_s h), with
    l_s, β_s the middles of the shell and of the cone band, u = −z_T the upward vertical and h the
    unit horizontal heading [cos ψ, sin ψ, 0] made ⊥ u. A vehicle there with yaw ψ has the target
    dead ahead (bearing ψ) and is as far from every face of Ω as it can be."""
    p_t = _v("p_t_I", p_t_I)
    u = -_R("R_IT", R_IT)[:, 2]
    if not math.isfinite(psi):
        raise InvalidInputError("psi is not finite")
    h = np.array([math.cos(psi), math.sin(psi), 0.0])
    h = h - float(h @ u) * u
    n = float(np.linalg.norm(h))
    if n < 1e-6:
        raise InvalidInputError("the target's axis is horizontal: no station along the heading")
    h /= n
    l_s = 0.5 * (space.l_min + space.l_max)
    b_s = 0.5 * (space.beta_min + space.beta_max)
    return np.asarray(p_t + l_s * (math.cos(b_s) * u - math.sin(b_s) * h), dtype=float)


def _rotate(
    w0: float, w1: float, w2: float, r0: float, r1: float, r2: float
) -> tuple[float, float, float]:
    """exp_so3(w) @ r (Rodrigues, the same series as :func:`bridge.core.frames.exp_so3`)."""
    th = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    if th < 1e-9:
        a, b = 1.0, 0.5
    else:
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
    c0, c1, c2 = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0  # w × r
    d0, d1, d2 = w1 * c2 - w2 * c1, w2 * c0 - w0 * c2, w0 * c1 - w1 * c0  # w × (w × r)
    return r0 + a * c0 + b * d0, r1 + a * c1 + b * d1, r2 + a * c2 + b * d2


def _bearing_and_rate_f(rx: float, ry: float, rdx: float, rdy: float) -> tuple[float, float]:
    """:func:`bridge.core.relkin.bearing_and_rate` from the horizontal relative position
    (r_x, r_y) = p_t − p_b [m] and velocity (ṙ_x, ṙ_y) = v_t − v_b [m/s], Σ_I, already checked:
    the same arithmetic on floats (same results, same error above the target)."""
    h2 = rx * rx + ry * ry
    if h2 < 1e-12:
        raise InvalidInputError("the target is directly above or below O: no bearing")
    return math.atan2(ry, rx), (rx * rdy - ry * rdx) / h2


_F64 = np.dtype(np.float64)
_ZERO3: Vec3 = np.zeros(3)  # the default velocities (read-only: shared)
_ZERO3.flags.writeable = False


def _kernel_args_ok(
    p_b_I: object, p_t_I: object, R_IT: object, v_b_I: object, v_t_I: object
) -> bool:
    """The compiled update's argument types: C-contiguous float64 arrays, 1-D vectors (or None for
    the velocities) and a 3×3 R_IT; another type takes the float path (numba would otherwise
    compile a variant). The vectors' lengths are the kernel's to check."""
    for a in (p_b_I, p_t_I, v_b_I, v_t_I):
        if a is not None and not (
            type(a) is np.ndarray and a.dtype == _F64 and a.ndim == 1 and a.flags.c_contiguous
        ):
            return False
    return (
        p_b_I is not None
        and p_t_I is not None
        and type(R_IT) is np.ndarray
        and R_IT.dtype == _F64
        and R_IT.shape == (3, 3)
        and R_IT.flags.c_contiguous
    )


class PathSetpoint(NamedTuple):
    p_bd_I: Vec3  # [m] desired position of O, Σ_I
    psi_d: float  # [rad] desired yaw
    yaw_rate_d: float = 0.0  # [rad/s] ψ̇_d, the yaw-rate feed-forward for the FC


@dataclass(frozen=True)
class PathGeneratorParams:
    """The yaw setpoint's limits. They have no defaults here: the config schema (``[control]``,
    ``bridge.app.config.ControlConfig``) holds them with their units, ranges and sources, and
    ``bridge.app.control_stack.path_generator_params`` builds this class from it."""

    yaw_rate_max: float  # [rad/s] limit of ψ̇_d: config control.yaw_rate_max_deg_s
    yaw_accel_max: float  # [rad/s²] limit of ψ̈_d (inf: rate-limited slew only): config
    # control.yaw_accel_max_deg_s2
    yaw_deadband_m: float = 0.15  # hold ψ_d when the target is closer than this horizontally

    def __post_init__(self) -> None:
        if not (self.yaw_rate_max > 0.0 and self.yaw_accel_max > 0.0):
            raise InvalidInputError("yaw_rate_max and yaw_accel_max must be > 0")


class PathGenerator:
    """Eqs. (10)–(15) plus the yaw setpoint. ``update(p_b_I, p_t_I, R_IT, psi_current, dt)``."""

    def __init__(self, space: SafeSpace, params: PathGeneratorParams) -> None:
        self.space = space
        self.params = params
        # the compiled update's parameters (kernels.path_step gives the order)
        self._k_prm = np.array(
            [
                space.l_min,
                space.l_max,
                space.beta_min,
                space.beta_max,
                params.yaw_rate_max,
                params.yaw_accel_max,
                params.yaw_deadband_m,
            ],
            dtype=float,
        )
        self.reset()

    def reset(self) -> None:
        self._psi_d: float | None = None
        self._yaw_rate = 0.0
        self.inside = False  # whether the last vehicle position was inside Ω

    def update(
        self,
        p_b_I: Vec3,
        p_t_I: Vec3,
        R_IT: Mat3,
        psi_current: float,
        dt: float,
        v_b_I: Vec3 | None = None,
        v_t_I: Vec3 | None = None,
        psi_goal: float | None = None,
    ) -> PathSetpoint:
        """→ (p_bd_I, ψ_d, ψ̇_d). ``psi_current`` [rad] seeds ψ_d on the first call; ``dt`` [s] > 0;
        ``v_b_I``, ``v_t_I`` [m/s] (default zero) give the bearing rate for the feed-forward.
        ``psi_goal`` [rad]: a fixed heading for ψ_d to turn to (goal rate 0) instead of the
        bearing, within the same limits."""
        if kernels.ENABLED and _kernel_args_ok(p_b_I, p_t_I, R_IT, v_b_I, v_t_I):
            # the whole update, its input checks included, in one compiled call; an input that
            # fails them takes the path below, which raises with its name
            prm = self.params
            ok, o = kernels.path_step(
                p_b_I,
                p_t_I,
                R_IT,
                float(psi_current),
                float(dt),
                _ZERO3 if v_b_I is None else v_b_I,
                _ZERO3 if v_t_I is None else v_t_I,
                math.nan if psi_goal is None else float(psi_goal),
                psi_goal is not None,
                math.nan if self._psi_d is None else self._psi_d,
                self._psi_d is not None,
                self._yaw_rate,
                self._k_prm,
            )
            if ok:
                _, _, _, psi_d, rate, inside = o.tolist()
                self._psi_d, self._yaw_rate, self.inside = psi_d, rate, inside != 0.0
                return PathSetpoint(o[0:3], psi_d, rate)
        if not (math.isfinite(dt) and dt > 0.0):
            raise InvalidInputError(f"dt must be finite and > 0, got {dt!r}")
        if not math.isfinite(psi_current):
            raise InvalidInputError("psi_current is not finite")
        # each input checked once, here (project and the bearing get them checked)
        p_b = _v("p_b_I", p_b_I)
        p_t = _v("p_t_I", p_t_I)
        p_d = self.space._project(p_b, p_t, _R("R_IT", R_IT))
        b0, b1, b2 = p_b.tolist()
        d0, d1, d2 = p_d.tolist()
        # = np.allclose(p_d, p_b, atol=1e-9, rtol=0.0)
        self.inside = abs(d0 - b0) <= 1e-9 and abs(d1 - b1) <= 1e-9 and abs(d2 - b2) <= 1e-9
        if self.inside:
            p_d = p_b.copy()

        prev = wrap_pi(psi_current) if self._psi_d is None else self._psi_d
        q0, q1, _ = p_t.tolist()
        dx, dy = q0 - b0, q1 - b1
        prm = self.params
        if psi_goal is not None:
            if not math.isfinite(psi_goal):
                raise InvalidInputError("psi_goal is not finite")
            goal, goal_rate = wrap_pi(psi_goal), 0.0
        # atan2 is singular above the target: hold inside the deadband
        elif math.hypot(dx, dy) < prm.yaw_deadband_m:
            goal, goal_rate = prev, 0.0
        else:
            vb0, vb1 = (0.0, 0.0) if v_b_I is None else _v("v_b_I", v_b_I).tolist()[:2]
            vt0, vt1 = (0.0, 0.0) if v_t_I is None else _v("v_t_I", v_t_I).tolist()[:2]
            goal, goal_rate = _bearing_and_rate_f(dx, dy, vt0 - vb0, vt1 - vb1)
        err = wrap_pi(goal - prev)
        a_max = prm.yaw_accel_max
        r_fb = err / dt  # deadbeat …
        if math.isfinite(a_max):  # … or the braking curve that stops on the goal within a_max
            r_fb = math.copysign(min(abs(r_fb), math.sqrt(2.0 * a_max * abs(err))), err)
        rate = max(-prm.yaw_rate_max, min(prm.yaw_rate_max, goal_rate + r_fb))
        if math.isfinite(a_max):
            dr = a_max * dt
            rate = max(self._yaw_rate - dr, min(self._yaw_rate + dr, rate))
        psi_d = wrap_pi(prev + rate * dt)
        self._psi_d, self._yaw_rate = psi_d, rate
        return PathSetpoint(p_d, psi_d, rate)
