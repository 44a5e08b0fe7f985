"""The target: the paper's cylinder (Sec. II-A; 6 cm × 24 cm, 90 g) on a TurtleBot-like carrier.

The carrier is a unicycle (velocity along its heading, ``ψ̇ = ω``) limited to the carrier's
maximum speed and yaw rate (TargetParams, PARAMS.md: Kobuki 0.7 m/s, 180 °/s). It drives one of
four seeded paths at a configured speed (default 0.3 m/s), on the floor plane ``D = 0``:

* ``line`` — shuttles along a segment, turning in place at each end;
* ``circle`` — constant speed and curvature ``1/radius``;
* ``figure_eight`` — a lemniscate of Gerono ``(a sin u, a sin u cos u)`` (``a = radius``), traced at
  constant speed (curvature ≤ ``1/a``);
* ``random_walk`` — arcs of random curvature and length drawn from the seed, turning back towards
  the centre whenever it leaves ``arena_radius``.

Frames: Σ_T sits at the cylinder's centre, ``z_T`` along its axis pointing **down** (DESIGN.md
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
from numpy.typing import NDArray

from bridge.core.frames import quat_to_rot, wrap_pi
from bridge.core.params import TargetParams
from bridge.errors import ConfigError

F64 = NDArray[np.float64]


class PathKind(enum.Enum):
    LINE = "line"
    CIRCLE = "circle"
    FIGURE_EIGHT = "figure_eight"
    RANDOM_WALK = "random_walk"


@dataclass(frozen=True)
class TargetPath:
    """Which path and where. ``origin_I``: (N, E) [m] of the line's start, the circle's and
    figure-eight's centre, the random walk's start and arena centre. ``heading`` [rad] orients the
    line and the figure-eight's long axis, and is the random walk's initial heading."""

    kind: PathKind | str = PathKind.CIRCLE
    speed_mps: float = 0.3
    origin_I: tuple[float, float] = (0.0, 0.0)
    heading: float = 0.0
    radius_m: float = 1.0  # circle radius; figure-eight half length a
    line_length_m: float = 3.0
    clockwise: bool = True  # circle: seen from above (NED: ω > 0 turns clockwise)
    arena_radius_m: float = 2.5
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
            raise ConfigError(f"target path {self.path.kind!r} is not one of {[k.value for k in PathKind]}") from None
        p = self.params
        sp = self.path.speed_mps
        if not (math.isfinite(sp) and 0.0 <= sp <= p.carrier_max_speed_mps):
            raise ConfigError(f"target speed {sp} m/s outside [0, {p.carrier_max_speed_mps}] (carrier limit)")
        if self.path.radius_m <= 0 or self.path.line_length_m <= 0 or self.path.arena_radius_m <= 0:
            raise ConfigError("target path sizes must be positive")
        self._rng = np.random.default_rng(self.path.seed)
        ox, oy = self.path.origin_I
        self.t = 0.0
        self.v = 0.0
        self.omega = 0.0
        self._u = 0.0  # curve parameter (figure-eight)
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
            self.x, self.y = ox, oy
            self.psi = self._fig8_heading(0.0)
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
        return wrap_pi(math.atan2(dy, dx) + self.path.heading)

    def _fig8_curvature(self, u: float) -> float:
        dx, dy, ddx, ddy = self._fig8_deriv(u)
        return float((dx * ddy - dy * ddx) / math.pow(dx * dx + dy * dy, 1.5))

    def _speed_for(self, kappa: float) -> float:
        """The configured speed, reduced where the curvature would exceed the yaw-rate limit."""
        v = self.path.speed_mps
        if abs(kappa) > 1e-12:
            v = min(v, self.params.carrier_max_yaw_rate / abs(kappa))
        return v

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
            v = self._speed_for(kappa)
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
        v = self._speed_for(kappa)
        dx, dy, _, _ = self._fig8_deriv(u0)
        du = v * dt / math.hypot(dx, dy)
        dxm, dym, _, _ = self._fig8_deriv(u0 + 0.5 * du)
        du = v * dt / math.hypot(dxm, dym)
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
        v = self.path.speed_mps
        left = (L - self._line_s) if self._line_dir > 0 else self._line_s
        ds = min(v * dt, left)
        self._arc(ds / dt, 0.0, dt)
        self.v = v if ds > 0 else 0.0
        self._line_s += self._line_dir * ds
        if ds >= left - 1e-12:
            self._line_dir = -self._line_dir
            self._turning = True

    def _step_random(self, dt: float) -> None:
        v = self.path.speed_mps
        k_max = min(self.params.carrier_max_yaw_rate / max(v, 1e-6), 1.0 / 0.6)
        ox, oy = self.path.origin_I
        dxo, dyo = ox - self.x, oy - self.y
        if math.hypot(dxo, dyo) > self.path.arena_radius_m:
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
