"""Outer loop: position P + target-velocity feed-forward → velocity PID → (R_d, F_d), eqs. (16)–(21).

Frames: Σ_I NED, Σ_B FRD (origin O). Implemented in the physically correct form of DESIGN.md's
errata for (17)–(19), derived from eq. (3):

* (16) v_d = K_p e_p + v_t, e_p = p_d − p (velocity-limited: horizontal norm, up, down);
* a_cmd = K_p,v e_v + K_i ∫e_v + K_d ė_v, e_v = v_d − v (NED, [m/s²]) — the desired acceleration
  of O. The I term is stored in m/s² (so it can be seeded), clamped per axis and integrated only
  when that does not push further into a thrust or tilt saturation (anti-windup). ė_v is taken on
  the measurement (−v̇, low-pass), so setpoint steps of the path generator do not kick it;
* Δ_B = ω̇ × r_OC + ω × (ω × r_OC) (eq. (3)'s CoM term, the paper's ΔF of eq. (18) plus the ω̇
  term it dropped; ω̇ is low-passed, see ``omega_dot_cutoff_hz``), f = g e₃ − a_cmd − R_b Δ_B with compensation on, f = g e₃ − a_cmd without;
  eq. (3) then asks for F R_b e₃ = m f, hence (19) b_z,d = f/‖f‖ and F_d = m‖f‖ (‖·‖ of the whole
  vector, not PX4's projection onto the current body axis: the attitude loop follows R_d);
* (20) b_y = (b_z × [cψ_d, sψ_d, 0]ᵀ)/‖…‖ (erratum: normalised), (21) b_x = b_y × b_z.
  Handedness: with b_z pointing DOWN (FRD), level flight gives b_y = e₃ × e₁ = e₂ and
  b_x = e₂ × e₃ = e₁, so R_d = [b_x b_y b_z] = Rz(ψ_d) with det +1 — the print is right for
  FRD/NED as it stands (it is Lee et al.'s construction, which is NED too). Under combined roll
  and pitch its Z-Y-X yaw differs slightly from ψ_d; ``heading="euler"`` (PX4's construction)
  makes the Euler yaw exactly ψ_d with the same b_z.

Saturations, in this order (PX4 mc_pos_control style): a floor on the vertical component of f (the
vehicle never commands thrust pointing down), the tilt limit (MPC_TILTMAX_AIR: the horizontal part
of f is shortened, the vertical kept), the maximum thrust (vertical priority: the horizontal part is
shortened first) and the minimum thrust (f is lengthened along its direction).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from bridge.core.dynamics import cross3
from bridge.core.frames import E3, Mat3, Quat, Vec3, rot_to_quat
from bridge.core.params import G0, HexParams
from bridge.errors import InvalidInputError

Tuple3 = tuple[float, float, float]
_EYE3 = np.eye(3)

_HEX = HexParams()


def _vec3(name: str, v: object) -> Vec3:
    a = np.asarray(v, dtype=float)
    if a.shape != (3,):
        raise InvalidInputError(f"{name} must have shape (3,), got {a.shape}")
    if not math.isfinite(float(a[0]) + float(a[1]) + float(a[2])):
        raise InvalidInputError(f"{name} is not finite: {a!r}")
    return a


def _rot(name: str, R: object) -> Mat3:
    a = np.asarray(R, dtype=float)
    if a.shape != (3, 3):
        raise InvalidInputError(f"{name} must have shape (3, 3), got {a.shape}")
    # Loose orthonormality check (catches garbage or a non-rotation, not float drift); written
    # without np.allclose/det, which dominate the cost of a 250 Hz update otherwise. NaN fails too.
    err = float(np.abs(a.T @ a - _EYE3).max())
    det = float(cross3(a[:, 0], a[:, 1]) @ a[:, 2])
    if not (err <= 1e-3 and abs(det - 1.0) <= 1e-3):
        if not np.isfinite(a).all():
            raise InvalidInputError(f"{name} is not finite")
        raise InvalidInputError(f"{name} is not a rotation matrix")
    return a


def _scalar(name: str, x: float) -> float:
    v = float(x)
    if not math.isfinite(v):
        raise InvalidInputError(f"{name} is not finite: {x!r}")
    return v


def com_acceleration_B(omega_B: Vec3, omega_dot_B: Vec3, r_oc_B: Vec3) -> Vec3:
    """Δ_B = ω̇ × r_OC + ω × (ω × r_OC) [m/s², Σ_B]: acceleration of C relative to O (eq. (3))."""
    return cross3(omega_dot_B, r_oc_B) + cross3(omega_B, cross3(omega_B, r_oc_B))


def desired_rotation(b_z: Vec3, psi_d: float, heading: Literal["paper", "euler"] = "paper") -> Mat3:
    """R_d = [b_x b_y b_z] from the unit thrust axis b_z (Σ_I, pointing down) and ψ_d [rad].

    ``heading="paper"``: eqs. (20)–(21), b_y ⊥ [cψ_d, sψ_d, 0] — the Z-Y-X yaw of R_d equals ψ_d
    when level and differs slightly under combined roll and pitch.
    ``heading="euler"``: b_x ⊥ [−sψ_d, cψ_d, 0] (PX4's construction), so the Z-Y-X yaw of R_d is
    exactly ψ_d. Both share b_z. Raises if b_z is (nearly) horizontal (R_d undefined)."""
    if heading == "paper":
        c = np.array([math.cos(psi_d), math.sin(psi_d), 0.0])
        b_y = cross3(b_z, c)
        n = float(np.linalg.norm(b_y))
        if n < 1e-6:
            raise InvalidInputError("desired thrust axis is parallel to the heading: R_d undefined")
        b_y /= n  # erratum (20): normalised
        b_x = cross3(b_y, b_z)  # (21)
    elif heading == "euler":
        y_c = np.array([-math.sin(psi_d), math.cos(psi_d), 0.0])
        b_x = cross3(y_c, b_z)
        n = float(np.linalg.norm(b_x))
        if n < 1e-6:
            raise InvalidInputError("desired thrust axis is horizontal: R_d undefined")
        b_x /= n
        b_y = cross3(b_z, b_x)
    else:
        raise InvalidInputError(f"heading must be 'paper' or 'euler', got {heading!r}")
    return np.column_stack((b_x, b_y, b_z))


@dataclass(frozen=True)
class PositionControlParams:
    """Gains and limits. Gains per NED axis (x, y, z). Defaults: a conservative indoor tune of the
    Table I hex-rotor, limits as PX4 defaults where one exists."""

    k_p: Tuple3 = (1.0, 1.0, 1.2)  # [1/s] eq. (16) (MPC_XY_P 0.95, MPC_Z_P 1.0)
    k_pv: Tuple3 = (2.0, 2.0, 4.0)  # [1/s] velocity P (MPC_XY_VEL_P_ACC 1.8, MPC_Z_VEL_P_ACC 4)
    k_iv: Tuple3 = (0.4, 0.4, 2.0)  # [1/s²] velocity I (MPC_XY_VEL_I_ACC 0.4, MPC_Z_VEL_I_ACC 2)
    k_dv: Tuple3 = (0.2, 0.2, 0.0)  # [-] velocity D (MPC_XY_VEL_D_ACC 0.2, MPC_Z_VEL_D_ACC 0)
    integrator_max: Tuple3 = (3.0, 3.0, 4.0)  # [m/s²] per-axis clamp of K_i∫e_v
    v_max_xy: float = 2.0  # [m/s] horizontal speed limit of v_d
    v_max_up: float = 1.0  # [m/s] (MPC_Z_VEL_MAX_UP 3; slower indoors)
    v_max_down: float = 1.0  # [m/s]
    tilt_max: float = math.radians(35.0)  # [rad] MPC_TILTMAX_AIR (PX4 default 45°)
    thrust_min_N: float = 0.12 * _HEX.max_total_thrust_N  # MPC_THR_MIN 0.12
    thrust_max_N: float = 1.0 * _HEX.max_total_thrust_N  # MPC_THR_MAX 1.0
    d_cutoff_hz: float = 5.0  # low-pass on the velocity derivative
    g: float = G0  # [m/s²]
    compensation: bool = True  # apply R_b Δ_B (experiment A compares on/off)
    # The ω̇ × r_OC part of Δ closes an acceleration loop (tilting needs ω̇, ω̇ changes Δ) of gain
    # ≈ ω_att² r_OC,z / g (≈ 1.2 for the Table I vehicle with the arm hanging 0.14 m below O): fed
    # raw at 100 Hz it oscillates (measured in tests/test_closed_loop.py), so ω̇ is low-passed.
    omega_dot_compensation: bool = True  # include ω̇ × r_OC (False: eq. (18) as printed)
    omega_dot_cutoff_hz: float = 10.0  # low-pass on the ω̇ input [Hz]
    velocity_feedforward: bool = True  # add v_t in eq. (16)
    heading: Literal["paper", "euler"] = "paper"  # "paper" = eq. (20) as printed; "euler" = ZYX yaw exactly ψ_d

    def __post_init__(self) -> None:
        if not 0.0 < self.tilt_max < math.pi / 2:
            raise InvalidInputError("tilt_max must lie in (0, π/2)")
        if self.heading not in ("paper", "euler"):
            raise InvalidInputError(f"heading must be 'paper' or 'euler', got {self.heading!r}")
        if not 0.0 <= self.thrust_min_N < self.thrust_max_N:
            raise InvalidInputError("need 0 <= thrust_min_N < thrust_max_N")


@dataclass(frozen=True, slots=True)
class PositionControlInput:
    """One outer-loop sample. p/v of O in Σ_I; ω, ω̇ in Σ_B; r_oc_B the CoM offset; m total mass."""

    p_b_I: Vec3
    v_b_I: Vec3
    R_IB: Mat3
    omega_B: Vec3
    p_bd_I: Vec3
    psi_d: float
    m: float
    r_oc_B: Vec3 = field(default_factory=lambda: np.zeros(3))
    v_t_I: Vec3 = field(default_factory=lambda: np.zeros(3))  # target velocity, eq. (16) FF
    omega_dot_B: Vec3 = field(default_factory=lambda: np.zeros(3))  # [rad/s²]


@dataclass(frozen=True, slots=True)
class Saturation:
    velocity: bool = False  # v_d limited
    tilt: bool = False  # thrust axis limited to tilt_max
    thrust_max: bool = False
    thrust_min: bool = False  # includes the vertical floor
    integrator: bool = False  # some I component at its clamp

    @property
    def any(self) -> bool:
        return self.velocity or self.tilt or self.thrust_max or self.thrust_min or self.integrator


@dataclass(frozen=True, slots=True)
class PositionControlOutput:
    R_d: Mat3  # desired attitude Σ_B → Σ_I
    q_d: Quat  # same as (w, x, y, z)
    F_d: float  # [N] collective thrust along −z_B
    a_cmd_I: Vec3  # [m/s²] velocity-PID output (desired acceleration of O, NED)
    v_d_I: Vec3  # [m/s] eq. (16) after limits
    f_I: Vec3  # [m/s²] g e₃ − a_cmd − R_b Δ after saturation; F_d R_d e₃ = m f_I
    delta_I: Vec3  # [m/s²] R_b Δ_B, the CoM compensation applied (zero when off)
    saturation: Saturation


class PositionController:
    """Eqs. (16)–(21). ``update(inp, dt) -> PositionControlOutput``; ``dt`` [s] since the last call."""

    def __init__(self, params: PositionControlParams | None = None) -> None:
        self.params = params or PositionControlParams()
        p = self.params
        self._kp = np.array(p.k_p, dtype=float)
        self._kpv = np.array(p.k_pv, dtype=float)
        self._kiv = np.array(p.k_iv, dtype=float)
        self._kdv = np.array(p.k_dv, dtype=float)
        self._imax = np.array(p.integrator_max, dtype=float)
        self._tan_tilt = math.tan(p.tilt_max)
        self.reset()

    def reset(self, integrator_I: Vec3 | None = None) -> None:
        """Clear the state; optionally seed the I term [m/s², NED] (see :meth:`seed_integrator`)."""
        self.integrator_I: Vec3 = np.zeros(3)
        self._v_prev: Vec3 | None = None
        self._v_dot_f: Vec3 = np.zeros(3)
        self._w_dot_f: Vec3 | None = None
        if integrator_I is not None:
            self.seed_integrator(integrator_I)

    def seed_integrator(self, integrator_I: Vec3) -> None:
        """Set K_i∫e_v [m/s², NED] directly, so that take-off or a switch into offboard starts
        without a thrust transient. A vehicle whose real hover thrust is (1 + ε) times the thrust
        curve's model hovers at a_z = −g ε (it needs more thrust than modelled): seed (0, 0, −g ε).
        """
        self.integrator_I = np.clip(_vec3("integrator_I", integrator_I), -self._imax, self._imax)

    def seed_hover(self, hover_thrust_true: float, hover_thrust_model: float) -> None:
        """Seed the vertical I term from a hover-thrust estimate (e.g. the FC's or
        :mod:`bridge.core.hover_thrust`) when the thrust curve still uses another value:
        I_z = −g (T_h,true / T_h,model − 1); the horizontal terms are zeroed."""
        t = _scalar("hover_thrust_true", hover_thrust_true)
        mdl = _scalar("hover_thrust_model", hover_thrust_model)
        if not (0.0 < t < 1.0 and 0.0 < mdl < 1.0):
            raise InvalidInputError("hover thrusts must lie in (0, 1)")
        self.seed_integrator(np.array([0.0, 0.0, -self.params.g * (t / mdl - 1.0)]))

    def update(self, inp: PositionControlInput, dt: float) -> PositionControlOutput:
        p = self.params
        dt = _scalar("dt", dt)
        if dt <= 0.0:
            raise InvalidInputError(f"dt must be > 0, got {dt}")
        p_b = _vec3("p_b_I", inp.p_b_I)
        v_b = _vec3("v_b_I", inp.v_b_I)
        R = _rot("R_IB", inp.R_IB)
        w = _vec3("omega_B", inp.omega_B)
        p_d = _vec3("p_bd_I", inp.p_bd_I)
        psi_d = _scalar("psi_d", inp.psi_d)
        m = _scalar("m", inp.m)
        if m <= 0.0:
            raise InvalidInputError(f"mass must be > 0, got {m}")
        r_oc = _vec3("r_oc_B", inp.r_oc_B)
        v_t = _vec3("v_t_I", inp.v_t_I)
        w_dot = _vec3("omega_dot_B", inp.omega_dot_B)

        # (16) position P + target-velocity feed-forward, then velocity limits
        v_d = self._kp * (p_d - p_b)
        if p.velocity_feedforward:
            v_d = v_d + v_t
        sat_v = False
        h = math.hypot(float(v_d[0]), float(v_d[1]))
        if h > p.v_max_xy:
            v_d[:2] *= p.v_max_xy / h
            sat_v = True
        if v_d[2] < -p.v_max_up or v_d[2] > p.v_max_down:
            v_d[2] = min(max(float(v_d[2]), -p.v_max_up), p.v_max_down)
            sat_v = True

        # velocity PID → desired acceleration of O (NED)
        e_v = v_d - v_b
        if self._v_prev is not None:
            a = _lpf_alpha(p.d_cutoff_hz, dt)
            self._v_dot_f += a * ((v_b - self._v_prev) / dt - self._v_dot_f)
        self._v_prev = v_b.copy()
        a_cmd = self._kpv * e_v + self.integrator_I - self._kdv * self._v_dot_f

        # eq. (3) inverted: F R_b e₃ = m (g e₃ − a_cmd − R_b Δ)
        if self._w_dot_f is None:
            self._w_dot_f = w_dot.copy()
        else:
            self._w_dot_f += _lpf_alpha(p.omega_dot_cutoff_hz, dt) * (w_dot - self._w_dot_f)
        if p.compensation:
            w_dot_c = self._w_dot_f if p.omega_dot_compensation else np.zeros(3)
            delta_I = R @ com_acceleration_B(w, w_dot_c, r_oc)
        else:
            delta_I = np.zeros(3)
        f = p.g * E3 - a_cmd - delta_I

        # saturations (see module docstring for the order)
        sat_min = sat_max = sat_tilt = False
        fz_floor = (p.thrust_min_N / m) * math.cos(p.tilt_max) if p.thrust_min_N > 0 else 1e-3
        if f[2] < fz_floor:
            f[2] = fz_floor
            sat_min = True
        h = math.hypot(float(f[0]), float(f[1]))
        h_max = float(f[2]) * self._tan_tilt
        if h > h_max:
            f[:2] *= h_max / h
            h = h_max
            sat_tilt = True
        f_max = p.thrust_max_N / m
        if float(np.linalg.norm(f)) > f_max:
            sat_max = True
            if f[2] >= f_max:
                f[:] = (0.0, 0.0, f_max)
            else:
                h_allowed = math.sqrt(f_max * f_max - float(f[2]) ** 2)
                f[:2] *= h_allowed / h
        f_min = p.thrust_min_N / m
        n = float(np.linalg.norm(f))
        if n < f_min:
            f *= f_min / n
            n = f_min
            sat_min = True

        b_z = f / n  # (19)
        R_d = desired_rotation(b_z, psi_d, p.heading)  # (20)–(21)
        F_d = m * n

        # anti-windup: integrate after the output, only away from the active saturation
        inc = self._kiv * e_v * dt
        if sat_max and inc[2] < 0.0:  # wants more thrust (more negative a_z) but is at max
            inc[2] = 0.0
        if sat_min and inc[2] > 0.0:
            inc[2] = 0.0
        if (sat_tilt or sat_max) and float(a_cmd[:2] @ inc[:2]) > 0.0:
            inc[:2] = 0.0
        self.integrator_I = np.clip(self.integrator_I + inc, -self._imax, self._imax)
        sat_i = bool(np.any(np.abs(self.integrator_I) >= self._imax))

        return PositionControlOutput(
            R_d=R_d,
            q_d=rot_to_quat(R_d),
            F_d=F_d,
            a_cmd_I=a_cmd,
            v_d_I=v_d,
            f_I=f,
            delta_I=delta_I,
            saturation=Saturation(sat_v, sat_tilt, sat_max, sat_min, sat_i),
        )


def _lpf_alpha(cutoff_hz: float, dt: float) -> float:
    if cutoff_hz <= 0.0:
        return 1.0
    rc = 1.0 / (2.0 * math.pi * cutoff_hz)
    return dt / (rc + dt)
