"""The target: the paper's cylinder (Sec. II-A; 6 cm × 24 cm, 90 g) on a TurtleBot-like carrier.

The carrier is a unicycle (velocity along its heading, ``ψ̇ = ω``) limited to the carrier's
maximum speed, tangential acceleration and yaw rate (TargetParams, docs/parameters.md: Kobuki 0.7 m/s,
180 °/s). It starts at rest and drives one of four paths on the floor plane ``D = 0``:

* ``line`` — shuttles along a segment, braking to a stop at each end and turning in place;
* ``circle`` — constant curvature ``1/radius``;
* ``figure_eight`` — a lemniscate of Gerono ``(a sin u, a sin u cos u)`` (``a = radius``) from the
  curve parameter ``phase_rad``, forwards or in ``reverse``;
* ``random_walk`` — arcs of random curvature and length drawn from the seed, turning back towards
  the centre whenever it leaves ``arena_radius``.

The speed it aims for is the path's ``speed_mps``, or, with a :class:`SpeedProfile`, a seeded
schedule around it: cruise segments at a factor of it (capped at the carrier's maximum), and stops
with a dwell before it restarts. The actual speed follows that aim at no more than the carrier's
acceleration; the line brakes so as to stop exactly at its ends. Where a path's curvature would ask
for more than the yaw-rate limit, the speed is cut to ``ω_max / |κ|`` at once (the scenarios in
:mod:`sim.scenario` size their curves so that this never happens; a hand-made path may brake
harder there than the acceleration limit). Yaw acceleration is not limited: the random walk's arcs
and the line's in-place turns start their yaw rate in one step.

Frames: Σ_T sits at the cylinder's centre, ``z_T`` along its axis pointing **down** (docs/conventions.md
Errata), ``x_T`` along the carrier's heading: ``R_IT = Rz(ψ)``. The cylinder stands upright in a
holder whose rim is ``carrier_top_height_m`` above the floor, so ``p_T = (x, y, −(h_top + H/2))``.

The world calls ``step(t, dt)`` once per world step, reads ``pose()`` / ``velocity()`` for the
OptiTrack emulator's truth, asks :meth:`GroundTarget.gripper_encloses` whether a closing gripper
would capture the cylinder, and, once grasped, drives :class:`PullOutModel` (the holder's
resistance while the cylinder is pulled out: the contact disturbance of the paper's Remark 2).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from bridge.core.frames import quat_to_rot, wrap_pi
from bridge.core.params import CARRIER_SPEED_CEILING_MPS, TargetParams
from bridge.errors import ConfigError
from bridge.types import F64


class PathKind(enum.Enum):
    LINE = "line"
    CIRCLE = "circle"
    FIGURE_EIGHT = "figure_eight"
    RANDOM_WALK = "random_walk"


@dataclass(frozen=True)
class SpeedProfile:
    """A seeded schedule of the speed the carrier aims for, relative to the path's nominal speed.

    Segments alternate: a cruise of ``cruise_s`` [s] (uniform in the range) at ``factor`` × nominal
    (uniform in ``factor_range``, capped at the carrier's maximum), then with probability
    ``stop_prob`` a stop of ``stop_s`` [s] (the carrier brakes, waits, and drives on)."""

    seed: int = 0
    factor_range: tuple[float, float] = (0.7, 1.15)
    cruise_s: tuple[float, float] = (3.0, 8.0)
    stop_prob: float = 0.25
    stop_s: tuple[float, float] = (0.5, 2.0)

    def validate(self) -> None:
        lo, hi = self.factor_range
        if not (0.0 < lo <= hi) or not (0.0 < self.cruise_s[0] <= self.cruise_s[1]):
            raise ConfigError(f"speed profile ranges must be positive and ordered: {self}")
        if not (0.0 <= self.stop_prob <= 1.0) or not (0.0 <= self.stop_s[0] <= self.stop_s[1]):
            raise ConfigError(f"speed profile stop settings out of range: {self}")


class _SpeedSchedule:
    """The segments of a :class:`SpeedProfile`, drawn lazily; ``aim(t)`` [m/s] at sim time t."""

    def __init__(self, profile: SpeedProfile, nominal_mps: float, max_mps: float) -> None:
        self._p = profile
        self._rng = np.random.default_rng([profile.seed % 2**63, 2])
        self._nominal = nominal_mps
        self._max = max_mps
        self._t_end = 0.0
        self._v = 0.0
        self._stop_next = False

    def aim(self, t: float) -> float:
        p = self._p
        while t >= self._t_end:
            if self._stop_next:
                self._v = 0.0
                self._t_end += float(self._rng.uniform(*p.stop_s))
                self._stop_next = False
            else:
                f = float(self._rng.uniform(*p.factor_range))
                self._v = min(f * self._nominal, self._max)
                self._t_end += float(self._rng.uniform(*p.cruise_s))
                self._stop_next = bool(self._rng.uniform() < p.stop_prob)
        return self._v

    @property
    def peak_mps(self) -> float:
        return min(self._p.factor_range[1] * self._nominal, self._max)


@dataclass(frozen=True)
class TargetPath:
    """Which path and where. ``origin_I``: (N, E) [m] of the line's start, the circle's and
    figure-eight's centre, the random walk's start and arena centre. ``heading`` [rad] orients the
    line and the figure-eight's long axis, is the circle's initial heading (the tangent, so it
    sets where on the circle the carrier starts) and the random walk's initial heading.
    ``phase_rad``: the figure-eight's start parameter u; ``reverse``: trace it with u decreasing.
    ``speed_profile``: None drives at ``speed_mps`` throughout."""

    kind: PathKind | str = PathKind.CIRCLE
    speed_mps: float = 0.3
    origin_I: tuple[float, float] = (0.0, 0.0)
    heading: float = 0.0
    radius_m: float = 1.0  # circle radius; figure-eight half length a
    line_length_m: float = 3.0
    clockwise: bool = True  # circle: seen from above (NED: ω > 0 turns clockwise)
    arena_radius_m: float = 2.5
    # random walk: a disc it turns away from (the vehicle's take-off point), (N, E) and radius [m]
    keepout_I: tuple[float, float] | None = None
    keepout_radius_m: float = 0.0
    phase_rad: float = 0.0
    reverse: bool = False
    speed_profile: SpeedProfile | None = None
    seed: int = 0


class GroundTarget:
    """Unicycle carrier + cylinder. State: ``(x, y)`` [m] NED, heading ψ [rad], speed v [m/s], yaw
    rate ω [rad/s]."""

    def __init__(self, path: TargetPath | None = None, params: TargetParams | None = None) -> None:
        self.params = params or TargetParams()
        self.path = path or TargetPath()
        try:
            self.kind = PathKind(self.path.kind)
        except ValueError:
            raise ConfigError(
                f"target path {self.path.kind!r} is not one of {[k.value for k in PathKind]}"
            ) from None
        p = self.params
        if not (0.0 < p.carrier_max_speed_mps <= CARRIER_SPEED_CEILING_MPS):
            raise ConfigError(
                f"carrier_max_speed_mps = {p.carrier_max_speed_mps} outside (0, "
                f"{CARRIER_SPEED_CEILING_MPS}] m/s"
            )
        if not (p.carrier_max_accel_mps2 > 0.0 and p.carrier_max_yaw_rate > 0.0):
            raise ConfigError("carrier_max_accel_mps2 and carrier_max_yaw_rate must be positive")
        sp = self.path.speed_mps
        if not (math.isfinite(sp) and 0.0 <= sp <= p.carrier_max_speed_mps):
            raise ConfigError(
                f"target speed {sp} m/s outside [0, {p.carrier_max_speed_mps}] (carrier limit)"
            )
        if self.path.speed_profile is not None:
            self.path.speed_profile.validate()
        self._schedule = (
            _SpeedSchedule(self.path.speed_profile, sp, p.carrier_max_speed_mps)
            if self.path.speed_profile is not None
            else None
        )
        if self.path.radius_m <= 0 or self.path.line_length_m <= 0 or self.path.arena_radius_m <= 0:
            raise ConfigError("target path sizes must be positive")
        self._rng = np.random.default_rng(self.path.seed)
        ox, oy = self.path.origin_I
        self.t = 0.0
        self.v = 0.0
        self.omega = 0.0
        self._u = self.path.phase_rad  # curve parameter (figure-eight)
        self._u_dir = -1.0 if self.path.reverse else 1.0
        self._seg_left = 0.0  # random walk: metres left on this arc
        self._kappa = 0.0  # random walk: curvature of this arc
        self._line_dir = 1  # line: +1 outbound, −1 back
        self._line_s = 0.0  # line: distance along the segment
        self._turning = False
        self.held: tuple[F64, F64] | None = None  # pose override once pulled out and carried
        h0 = self.path.heading
        if self.kind is PathKind.CIRCLE:
            R = self.path.radius_m
            # start on the circle, heading tangent; centre to the right when clockwise (NED)
            side = 1.0 if self.path.clockwise else -1.0
            self.x = ox + side * R * math.sin(h0)
            self.y = oy - side * R * math.cos(h0)
            self.psi = h0
        elif self.kind is PathKind.FIGURE_EIGHT:
            self.x, self.y = self._fig8_point(self._u)
            self.psi = self._fig8_heading(self._u)
        else:
            self.x, self.y = ox, oy
            self.psi = h0

    # --- path geometry ----------------------------------------------------------------------

    def _fig8_point(self, u: float) -> tuple[float, float]:
        a = self.path.radius_m
        lx, ly = a * math.sin(u), a * math.sin(u) * math.cos(u)
        c, s = math.cos(self.path.heading), math.sin(self.path.heading)
        ox, oy = self.path.origin_I
        return ox + c * lx - s * ly, oy + s * lx + c * ly

    def _fig8_deriv(self, u: float) -> tuple[float, float, float, float]:
        a = self.path.radius_m
        return a * math.cos(u), a * math.cos(2 * u), -a * math.sin(u), -2 * a * math.sin(2 * u)

    def _fig8_heading(self, u: float) -> float:
        dx, dy, _, _ = self._fig8_deriv(u)
        d = self._u_dir
        return wrap_pi(math.atan2(d * dy, d * dx) + self.path.heading)

    def _fig8_curvature(self, u: float) -> float:
        dx, dy, ddx, ddy = self._fig8_deriv(u)
        return float((dx * ddy - dy * ddx) / math.pow(dx * dx + dy * dy, 1.5))

    @property
    def peak_speed_mps(self) -> float:
        """The fastest speed the path ever aims for [m/s] (nominal, or the profile's peak)."""
        return self._schedule.peak_mps if self._schedule is not None else self.path.speed_mps

    def _aim(self) -> float:
        return self._schedule.aim(self.t) if self._schedule is not None else self.path.speed_mps

    def _speed_for(self, kappa: float, dt: float, v_goal: float | None = None) -> float:
        """The speed after this step [m/s]: towards the aim (or ``v_goal``) at no more than the
        carrier's acceleration, then cut where the curvature would exceed the yaw-rate limit."""
        goal = self._aim() if v_goal is None else v_goal
        dv = self.params.carrier_max_accel_mps2 * dt
        v = self.v + max(-dv, min(dv, goal - self.v))
        if abs(kappa) > 1e-12:
            v = min(v, self.params.carrier_max_yaw_rate / abs(kappa))
        return max(0.0, v)

    # --- dynamics ---------------------------------------------------------------------------

    def _arc(self, v: float, omega: float, dt: float) -> None:
        """Exact unicycle integration over dt at constant (v, ω)."""
        if abs(omega) < 1e-9:
            self.x += v * dt * math.cos(self.psi)
            self.y += v * dt * math.sin(self.psi)
        else:
            p1 = self.psi + omega * dt
            self.x += v / omega * (math.sin(p1) - math.sin(self.psi))
            self.y -= v / omega * (math.cos(p1) - math.cos(self.psi))
        self.psi = wrap_pi(self.psi + omega * dt)
        self.v, self.omega = v, omega

    def step(self, t: float, dt: float) -> None:
        """Advance from ``t`` by ``dt`` [s] (the target's state is then at ``t + dt``)."""
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt must be finite and >= 0, got {dt}")
        if dt == 0:
            return
        if self.kind is PathKind.CIRCLE:
            kappa = (1.0 if self.path.clockwise else -1.0) / self.path.radius_m
            v = self._speed_for(kappa, dt)
            self._arc(v, v * kappa, dt)
        elif self.kind is PathKind.FIGURE_EIGHT:
            self._step_fig8(dt)
        elif self.kind is PathKind.LINE:
            self._step_line(dt)
        else:
            self._step_random(dt)
        self.t = t + dt

    def _step_fig8(self, dt: float) -> None:
        # Advance the curve parameter by arc length v·dt (midpoint rule), then sit on the curve:
        # the robot's velocity is the curve's tangent, so the unicycle constraint holds exactly.
        u0 = self._u
        kappa = self._fig8_curvature(u0)
        v = self._speed_for(kappa, dt)
        dx, dy, _, _ = self._fig8_deriv(u0)
        du = self._u_dir * v * dt / math.hypot(dx, dy)
        dxm, dym, _, _ = self._fig8_deriv(u0 + 0.5 * du)
        du = self._u_dir * v * dt / math.hypot(dxm, dym)
        self._u = u0 + du
        psi1 = self._fig8_heading(self._u)
        self.omega = wrap_pi(psi1 - self.psi) / dt
        self.x, self.y = self._fig8_point(self._u)
        self.psi, self.v = psi1, v

    def _step_line(self, dt: float) -> None:
        L = self.path.line_length_m
        want = wrap_pi(self.path.heading + (0.0 if self._line_dir > 0 else math.pi))
        if self._turning:
            err = wrap_pi(want - self.psi)
            w_max = 0.5 * self.params.carrier_max_yaw_rate
            w = max(-w_max, min(w_max, err / dt))
            self._arc(0.0, w, dt)
            if abs(wrap_pi(want - self.psi)) < 1e-9:
                self._turning = False
            return
        left = (L - self._line_s) if self._line_dir > 0 else self._line_s
        # the fastest speed from which braking at a_max still stops by the end, with one step of
        # margin so that the last steps never brake harder than a_max: left = v²/(2a) + v·dt
        a = self.params.carrier_max_accel_mps2
        v_stop = -a * dt + math.sqrt((a * dt) ** 2 + 2.0 * a * left)
        v = self._speed_for(0.0, dt, min(self._aim(), v_stop))
        ds = min(v * dt, left)
        self._arc(ds / dt, 0.0, dt)
        self._line_s += self._line_dir * ds
        if left - ds <= 1e-6:  # within a micrometre: the end (the approach converges quadratically)
            self._line_dir = -self._line_dir
            self._turning = True

    def _step_random(self, dt: float) -> None:
        v = self._speed_for(0.0, dt)
        # curvatures the yaw-rate limit allows at the path's peak speed, so no arc needs a brake
        k_max = min(self.params.carrier_max_yaw_rate / max(self.peak_speed_mps, 1e-6), 1.0 / 0.6)
        ox, oy = self.path.origin_I
        dxo, dyo = ox - self.x, oy - self.y
        ko = self.path.keepout_I
        if ko is not None and math.hypot(self.x - ko[0], self.y - ko[1]) < (
            self.path.keepout_radius_m + 1.0 / k_max
        ):
            # closing in on the keep-out disc: turn away from its centre as hard as allowed (a
            # quarter turn at the tightest radius keeps it outside)
            err = wrap_pi(math.atan2(self.y - ko[1], self.x - ko[0]) - self.psi)
            self._kappa = math.copysign(k_max, err) if abs(err) > 0.5 * math.pi else 0.0
            self._seg_left = 0.3
        elif math.hypot(dxo, dyo) > self.path.arena_radius_m:
            # outside the arena: turn towards the centre as hard as allowed
            err = wrap_pi(math.atan2(dyo, dxo) - self.psi)
            self._kappa = math.copysign(k_max, err) if abs(err) > 0.2 else 0.0
            self._seg_left = 0.3
        elif self._seg_left <= 0.0:
            self._kappa = float(self._rng.uniform(-k_max, k_max))
            self._seg_left = float(self._rng.uniform(0.5, 1.5))
        self._arc(v, v * self._kappa, dt)
        self._seg_left -= v * dt

    # --- outputs ----------------------------------------------------------------------------

    @property
    def height_T(self) -> float:
        """D coordinate of T [m] (negative: above the floor)."""
        p = self.params
        return -(p.carrier_top_height_m + 0.5 * p.height_m)

    def pose(self) -> tuple[F64, F64]:
        """``(p_T_I [m] NED, q_IT (w, x, y, z))``."""
        if self.held is not None:
            return self.held[0].copy(), self.held[1].copy()
        # A pure yaw: q = (cos ψ/2, 0, 0, sin ψ/2), w ≥ 0 for ψ in [−π, π] (= quat_from_euler_zyx)
        h = 0.5 * self.psi
        c, s = math.cos(h), math.sin(h)
        q = np.array([c, 0.0, 0.0, s]) if c >= 0.0 else np.array([-c, 0.0, 0.0, -s])
        return np.array([self.x, self.y, self.height_T]), q

    def velocity(self) -> tuple[F64, F64]:
        """``(v_T_I [m/s] NED, ω_T_I [rad/s])`` of the carrier (zero once held)."""
        if self.held is not None:
            return np.zeros(3), np.zeros(3)
        return (
            np.array([self.v * math.cos(self.psi), self.v * math.sin(self.psi), 0.0]),
            np.array([0.0, 0.0, self.omega]),
        )

    def hold(self, p_T_I: F64, q_IT: F64) -> None:
        """Once pulled out, the cylinder moves with the gripper: the world sets its pose."""
        self.held = (np.asarray(p_T_I, dtype=float).copy(), np.asarray(q_IT, dtype=float).copy())

    def gripper_encloses(
        self,
        p_ee_I: F64,
        R_IE: F64,
        opening_m: float,
        *,
        closing_axis_E: tuple[float, float, float] = (0.0, 1.0, 0.0),
        max_tilt_rad: float = math.radians(20.0),
        radial_tol_m: float = 0.005,
        axial_margin_m: float = 0.02,
    ) -> bool:
        """Would closing the gripper now capture the cylinder?

        ``p_ee_I`` is the centre between the finger tips, ``R_IE`` Σ_E → Σ_I, the fingers close
        along ``closing_axis_E``. True when the fingers are open wider than the cylinder, the
        closing axis is within ``max_tilt_rad`` of perpendicular to the cylinder axis, the centre
        lies within ``axial_margin_m`` of the cylinder's ends (along the axis), and the cylinder
        fits inside the open gap: radial distance ≤ opening/2 − radius + ``radial_tol_m``.
        """
        p = self.params
        radius = 0.5 * p.diameter_m
        if not math.isfinite(opening_m) or opening_m < p.diameter_m:
            return False
        p_T, q_IT = self.pose()
        a_I = quat_to_rot(q_IT) @ np.array([0.0, 0.0, 1.0])  # the cylinder's axis z_T
        d = np.asarray(p_ee_I, dtype=float) - p_T
        h = float(d @ a_I)
        if abs(h) > 0.5 * p.height_m - axial_margin_m:
            return False
        r = float(np.linalg.norm(d - h * a_I))
        if r > 0.5 * opening_m - radius + radial_tol_m:
            return False
        c_I = np.asarray(R_IE, dtype=float) @ np.asarray(closing_axis_E, dtype=float)
        c_I = c_I / np.linalg.norm(c_I)
        return abs(float(c_I @ a_I)) <= math.sin(max_tilt_rad)


@dataclass
class PullOutModel:
    """The holder's grip on the cylinder while it is pulled out (Remark 2's contact disturbance).

    ``s`` [m] is the cylinder's upward displacement out of the holder, ``s_dot`` [m/s] its rate.
    Until break-away the holder is a stiff spring (``stiffness · s``); once that exceeds
    ``static_N`` the cylinder slips: Coulomb ``kinetic_N`` plus viscous ``damping · ṡ``, until
    ``s ≥ depth_m``, when it is free (force 0, ``released``). :meth:`force` returns the magnitude of
    the resisting force, acting along +z_T (down) on the cylinder, hence on the gripper holding it.
    The defaults (estimates) make the pull-out a few newtons, comparable with the 0.9 N weight.
    """

    static_N: float = 4.0
    kinetic_N: float = 2.0
    damping_Ns_per_m: float = 8.0
    stiffness_N_per_m: float = 2000.0
    depth_m: float = 0.05
    slipping: bool = False
    released: bool = False

    def force(self, s: float, s_dot: float) -> float:
        if not (math.isfinite(s) and math.isfinite(s_dot)):
            raise ValueError("pull-out displacement and rate must be finite")
        if self.released:
            return 0.0
        if s >= self.depth_m:
            self.released = True
            return 0.0
        if s <= 0.0:
            return 0.0
        if not self.slipping:
            f = self.stiffness_N_per_m * s
            if f <= self.static_N:
                return f
            self.slipping = True
        return self.kinetic_N + self.damping_Ns_per_m * max(0.0, s_dot)

    def force_I(self, s: float, s_dot: float, q_IT: F64 | None = None) -> F64:
        """The same force as a NED vector (along z_T; upright cylinder → +D)."""
        f = self.force(s, s_dot)
        if q_IT is None:
            return np.array([0.0, 0.0, f])
        out: F64 = f * (quat_to_rot(q_IT) @ np.array([0.0, 0.0, 1.0]))
        return out
