"""Outer loop: position P + target-velocity feed-forward → velocity PID + target-acceleration
feed-forward → (R_d, F_d), eqs. (16)–(21).

Frames: Σ_I NED, Σ_B FRD (origin O). Implemented in the physically correct form of docs/equations.md's
errata for (17)–(19), derived from eq. (3):

* (16) v_d = K_p e_p + v_t, e_p = p_d − p (velocity-limited: horizontal norm, up, down);
* a_cmd = a_t + K_p,v e_v + K_i ∫e_v + K_d ė_v, e_v = v_d − v (NED, [m/s²]) — the desired
  acceleration of O, with the target's acceleration a_t as feed-forward (the reference's own
  acceleration: with it, following a target on a curve needs no tracking error to produce the
  centripetal acceleration). The I term is stored in m/s² (so it can be seeded), clamped per axis
  and integrated only when that does not push further into a thrust or tilt saturation
  (anti-windup). ė_v is taken as a_t − v̇ (v̇ measured, low-pass): the derivative of the reference
  velocity is a_t, not the path generator's setpoint steps, so steps do not kick it and the D term
  does not oppose the feed-forward;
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
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

from bridge.core import kernels
from bridge.core.checks import rot_f as _rot_f
from bridge.core.checks import scalar as _scalar
from bridge.core.checks import vec3 as _vec3
from bridge.core.checks import vec3_f as _vec3_f
from bridge.core.dynamics import cross3
from bridge.core.frames import Mat3, Quat, Vec3, rot_to_quat
from bridge.core.params import G0, HexParams
from bridge.errors import InvalidInputError

Tuple3 = tuple[float, float, float]

_HEX = HexParams()


def com_acceleration_B(omega_B: Vec3, omega_dot_B: Vec3, r_oc_B: Vec3) -> Vec3:
    """Δ_B = ω̇ × r_OC + ω × (ω × r_OC) [m/s², Σ_B]: acceleration of C relative to O (eq. (3))."""
    return cross3(omega_dot_B, r_oc_B) + cross3(omega_B, cross3(omega_B, r_oc_B))


def desired_rotation(b_z: Vec3, psi_d: float, heading: Literal["paper", "euler"] = "paper") -> Mat3:
    """R_d = [b_x b_y b_z] from the unit thrust axis b_z (Σ_I, pointing down) and ψ_d [rad].

    ``heading="paper"``: eqs. (20)–(21), b_y ⊥ [cψ_d, sψ_d, 0] — the Z-Y-X yaw of R_d equals ψ_d
    when level and differs slightly under combined roll and pitch.
    ``heading="euler"``: b_x ⊥ [−sψ_d, cψ_d, 0] (PX4's construction), so the Z-Y-X yaw of R_d is
    exactly ψ_d. Both share b_z. Raises :class:`InvalidInputError` if b_z is not a finite unit
    vector, ψ_d is not finite, or b_z is (nearly) horizontal (R_d undefined). The construction is
    :func:`desired_rotation_f`'s, the one implementation of eqs. (20)–(21)."""
    z0, z1, z2 = (float(c) for c in b_z)
    if not (abs(z0 * z0 + z1 * z1 + z2 * z2 - 1.0) <= 1e-6 and math.isfinite(psi_d)):
        raise InvalidInputError(
            f"b_z must be a finite unit vector and ψ_d finite: {b_z!r}, {psi_d!r}"
        )
    return desired_rotation_f(z0, z1, z2, float(psi_d), heading)


@dataclass(frozen=True)
class PositionControlParams:
    """Gains and limits. Gains per NED axis (x, y, z). The gains, the horizontal speed limit and
    the tilt limit have no defaults here: the config schema (``[control]``,
    ``bridge.app.config.ControlConfig``) holds them with their units, ranges and sources, and
    ``bridge.app.control_stack.position_control_params`` builds this class from it. The other
    limits are PX4 defaults where one exists."""

    k_p: Tuple3  # [1/s] eq. (16): config control.pos_kp
    k_pv: Tuple3  # [1/s] velocity P: config control.vel_kp
    k_iv: Tuple3  # [1/s²] velocity I: config control.vel_ki
    k_dv: Tuple3  # [-] velocity D: config control.vel_kd
    v_max_xy: float  # [m/s] horizontal speed limit of v_d: config control.max_speed_mps
    tilt_max: float  # [rad] tilt limit of the thrust vector: config control.max_tilt_deg
    integrator_max: Tuple3 = (3.0, 3.0, 4.0)  # [m/s²] per-axis clamp of K_i∫e_v
    v_max_up: float = 1.0  # [m/s] (MPC_Z_VEL_MAX_UP 3; slower indoors)
    v_max_down: float = 1.0  # [m/s]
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
    acceleration_feedforward: bool = True  # add a_t to a_cmd (and take ė_v = a_t − v̇)
    heading: Literal["paper", "euler"] = (
        "paper"  # "paper" = eq. (20) as printed; "euler" = ZYX yaw exactly ψ_d
    )

    def __post_init__(self) -> None:
        if not 0.0 < self.tilt_max < math.pi / 2:
            raise InvalidInputError("tilt_max must lie in (0, π/2)")
        if self.heading not in ("paper", "euler"):
            raise InvalidInputError(f"heading must be 'paper' or 'euler', got {self.heading!r}")
        if not 0.0 <= self.thrust_min_N < self.thrust_max_N:
            raise InvalidInputError("need 0 <= thrust_min_N < thrust_max_N")


# The shared default of the optional vector inputs: read-only, so no caller can change it for all.
_ZERO3: Vec3 = np.zeros(3)
_ZERO3.flags.writeable = False


class PositionControlInput(NamedTuple):
    """One outer-loop sample. p/v of O in Σ_I; ω, ω̇ in Σ_B; r_oc_B the CoM offset; m total mass.
    (A named tuple: built every cycle, and a frozen dataclass costs several times as much.)"""

    p_b_I: Vec3
    v_b_I: Vec3
    R_IB: Mat3
    omega_B: Vec3
    p_bd_I: Vec3
    psi_d: float
    m: float
    r_oc_B: Vec3 = _ZERO3
    v_t_I: Vec3 = _ZERO3  # target velocity, eq. (16) FF
    a_t_I: Vec3 = _ZERO3  # [m/s²] target acceleration FF
    omega_dot_B: Vec3 = _ZERO3  # [rad/s²]


class Saturation(NamedTuple):
    velocity: bool = False  # v_d limited
    tilt: bool = False  # thrust axis limited to tilt_max
    thrust_max: bool = False
    thrust_min: bool = False  # includes the vertical floor
    integrator: bool = False  # some I component at its clamp

    @property
    def any(self) -> bool:
        return self.velocity or self.tilt or self.thrust_max or self.thrust_min or self.integrator


class PositionControlOutput(NamedTuple):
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

    def __init__(self, params: PositionControlParams) -> None:
        self.params = params
        p = self.params
        self._kp = np.array(p.k_p, dtype=float)
        self._kpv = np.array(p.k_pv, dtype=float)
        self._kiv = np.array(p.k_iv, dtype=float)
        self._kdv = np.array(p.k_dv, dtype=float)
        self._imax = np.array(p.integrator_max, dtype=float)
        self._tan_tilt = math.tan(p.tilt_max)
        self._kp_f, self._kpv_f, self._kiv_f, self._kdv_f, self._imax_f = (
            tuple(float(x) for x in k) for k in (p.k_p, p.k_pv, p.k_iv, p.k_dv, p.integrator_max)
        )
        # the compiled step's parameters (kernels.position_control_step gives the order)
        self._k_prm = np.array(
            [
                *self._kp_f,
                *self._kpv_f,
                *self._kiv_f,
                *self._kdv_f,
                *self._imax_f,
                p.v_max_xy,
                p.v_max_up,
                p.v_max_down,
                p.thrust_min_N,
                p.thrust_max_N,
                p.d_cutoff_hz,
                p.g,
                float(p.compensation),
                float(p.omega_dot_compensation),
                p.omega_dot_cutoff_hz,
                float(p.velocity_feedforward),
                float(p.acceleration_feedforward),
                0.0 if p.heading == "paper" else 1.0,
                self._tan_tilt,
                math.cos(p.tilt_max),
            ],
            dtype=float,
        )
        assert self._k_prm.shape == (kernels.PC_PRM_LEN,)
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
        if kernels.ENABLED and _kernel_args_ok(inp):
            # the whole step, its input checks included, in one compiled call; an input that
            # fails them (or an undefined R_d) takes the path below, which raises with its name
            v_prev, w_dot_f = self._v_prev, self._w_dot_f
            ok, o = kernels.position_control_step(
                inp.p_b_I,
                inp.v_b_I,
                inp.R_IB,
                inp.omega_B,
                inp.p_bd_I,
                inp.r_oc_B,
                inp.v_t_I,
                inp.a_t_I,
                inp.omega_dot_B,
                float(inp.psi_d),
                float(inp.m),
                float(dt),
                self._k_prm,
                self.integrator_I,
                _ZERO3 if v_prev is None else v_prev,
                v_prev is not None,
                self._v_dot_f,
                _ZERO3 if w_dot_f is None else w_dot_f,
                w_dot_f is not None,
            )
            if ok:
                self.integrator_I = o[31:34]
                self._v_prev, self._v_dot_f, self._w_dot_f = o[34:37], o[37:40], o[40:43]
                sat = o[26:31].tolist()
                return PositionControlOutput(
                    o[0:9].reshape(3, 3),
                    o[9:13],
                    float(o[13]),
                    o[14:17],
                    o[17:20],
                    o[20:23],
                    o[23:26],
                    Saturation(
                        sat[0] != 0.0, sat[1] != 0.0, sat[2] != 0.0, sat[3] != 0.0, sat[4] != 0.0
                    ),
                )
        return self._update_f(inp, dt)

    def _update_f(self, inp: PositionControlInput, dt: float) -> PositionControlOutput:
        """:meth:`update` in plain floats (numpy's per-call cost dominates 3-vector algebra):
        without the compiled kernels, for other argument types, and where the kernel's checks
        fail (the checks here raise with the input's name)."""
        p = self.params
        dt = _scalar("dt", dt)
        if dt <= 0.0:
            raise InvalidInputError(f"dt must be > 0, got {dt}")
        p0, p1, p2 = _vec3_f("p_b_I", inp.p_b_I)
        v0, v1, v2 = _vec3_f("v_b_I", inp.v_b_I)
        (r00, r01, r02, r10, r11, r12, r20, r21, r22), _ = _rot_f("R_IB", inp.R_IB)
        w0, w1, w2 = _vec3_f("omega_B", inp.omega_B)
        d0, d1, d2 = _vec3_f("p_bd_I", inp.p_bd_I)
        psi_d = _scalar("psi_d", inp.psi_d)
        m = _scalar("m", inp.m)
        if m <= 0.0:
            raise InvalidInputError(f"mass must be > 0, got {m}")
        c0, c1, c2 = _vec3_f("r_oc_B", inp.r_oc_B)
        t0, t1, t2 = _vec3_f("v_t_I", inp.v_t_I)
        at0, at1, at2 = _vec3_f("a_t_I", inp.a_t_I)
        if not p.acceleration_feedforward:
            at0 = at1 = at2 = 0.0
        wd0, wd1, wd2 = _vec3_f("omega_dot_B", inp.omega_dot_B)
        kp0, kp1, kp2 = self._kp_f
        kv0, kv1, kv2 = self._kpv_f
        ki0, ki1, ki2 = self._kiv_f
        kd0, kd1, kd2 = self._kdv_f
        im0, im1, im2 = self._imax_f

        # (16) position P + target-velocity feed-forward, then velocity limits
        vd0, vd1, vd2 = kp0 * (d0 - p0), kp1 * (d1 - p1), kp2 * (d2 - p2)
        if p.velocity_feedforward:
            vd0, vd1, vd2 = vd0 + t0, vd1 + t1, vd2 + t2
        sat_v = False
        h = math.hypot(vd0, vd1)
        if h > p.v_max_xy:
            s = p.v_max_xy / h
            vd0, vd1 = vd0 * s, vd1 * s
            sat_v = True
        if vd2 < -p.v_max_up or vd2 > p.v_max_down:
            vd2 = min(max(vd2, -p.v_max_up), p.v_max_down)
            sat_v = True

        # velocity PID → desired acceleration of O (NED)
        e0, e1, e2 = vd0 - v0, vd1 - v1, vd2 - v2
        f0_, f1_, f2_ = self._v_dot_f.tolist()
        if self._v_prev is not None:
            a = _lpf_alpha(p.d_cutoff_hz, dt)
            q0, q1, q2 = self._v_prev.tolist()
            f0_ += a * ((v0 - q0) / dt - f0_)
            f1_ += a * ((v1 - q1) / dt - f1_)
            f2_ += a * ((v2 - q2) / dt - f2_)
            self._v_dot_f = np.array([f0_, f1_, f2_])
        self._v_prev = np.array([v0, v1, v2])
        i0, i1, i2 = self.integrator_I.tolist()
        ac0 = at0 + kv0 * e0 + i0 + kd0 * (at0 - f0_)
        ac1 = at1 + kv1 * e1 + i1 + kd1 * (at1 - f1_)
        ac2 = at2 + kv2 * e2 + i2 + kd2 * (at2 - f2_)

        # eq. (3) inverted: F R_b e₃ = m (g e₃ − a_cmd − R_b Δ)
        if self._w_dot_f is None:
            g0, g1, g2 = wd0, wd1, wd2
        else:
            g0, g1, g2 = self._w_dot_f.tolist()
            b = _lpf_alpha(p.omega_dot_cutoff_hz, dt)
            g0, g1, g2 = g0 + b * (wd0 - g0), g1 + b * (wd1 - g1), g2 + b * (wd2 - g2)
        self._w_dot_f = np.array([g0, g1, g2])
        if p.compensation:
            if not p.omega_dot_compensation:
                g0 = g1 = g2 = 0.0
            # Δ_B = ω̇ × r_OC + ω × (ω × r_OC), then R_b Δ_B
            x0, x1, x2 = w1 * c2 - w2 * c1, w2 * c0 - w0 * c2, w0 * c1 - w1 * c0
            D0 = (g1 * c2 - g2 * c1) + (w1 * x2 - w2 * x1)
            D1 = (g2 * c0 - g0 * c2) + (w2 * x0 - w0 * x2)
            D2 = (g0 * c1 - g1 * c0) + (w0 * x1 - w1 * x0)
            di0 = r00 * D0 + r01 * D1 + r02 * D2
            di1 = r10 * D0 + r11 * D1 + r12 * D2
            di2 = r20 * D0 + r21 * D1 + r22 * D2
        else:
            di0 = di1 = di2 = 0.0
        fx, fy, fz = -ac0 - di0, -ac1 - di1, p.g - ac2 - di2

        # saturations (see module docstring for the order)
        sat_min = sat_max = sat_tilt = False
        fz_floor = (p.thrust_min_N / m) * math.cos(p.tilt_max) if p.thrust_min_N > 0 else 1e-3
        if fz < fz_floor:
            fz = fz_floor
            sat_min = True
        h = math.hypot(fx, fy)
        h_max = fz * self._tan_tilt
        if h > h_max:
            s = h_max / h
            fx, fy = fx * s, fy * s
            h = h_max
            sat_tilt = True
        f_max = p.thrust_max_N / m
        if math.sqrt(fx * fx + fy * fy + fz * fz) > f_max:
            sat_max = True
            if fz >= f_max:
                fx, fy, fz = 0.0, 0.0, f_max
            else:
                s = math.sqrt(f_max * f_max - fz * fz) / h
                fx, fy = fx * s, fy * s
        f_min = p.thrust_min_N / m
        n = math.sqrt(fx * fx + fy * fy + fz * fz)
        if n < f_min:
            s = f_min / n
            fx, fy, fz = fx * s, fy * s, fz * s
            n = f_min
            sat_min = True

        # (19)–(21)
        R_d = desired_rotation_f(fx / n, fy / n, fz / n, psi_d, p.heading)
        F_d = m * n

        # anti-windup: integrate after the output, only away from the active saturation
        n0, n1, n2 = ki0 * e0 * dt, ki1 * e1 * dt, ki2 * e2 * dt
        if sat_max and n2 < 0.0:  # wants more thrust (more negative a_z) but is at max
            n2 = 0.0
        if sat_min and n2 > 0.0:
            n2 = 0.0
        if (sat_tilt or sat_max) and ac0 * n0 + ac1 * n1 > 0.0:
            n0 = n1 = 0.0
        i0 = min(max(i0 + n0, -im0), im0)
        i1 = min(max(i1 + n1, -im1), im1)
        i2 = min(max(i2 + n2, -im2), im2)
        self.integrator_I = np.array([i0, i1, i2])
        sat_i = abs(i0) >= im0 or abs(i1) >= im1 or abs(i2) >= im2

        return PositionControlOutput(
            R_d=R_d,
            q_d=rot_to_quat(R_d),
            F_d=F_d,
            a_cmd_I=np.array([ac0, ac1, ac2]),
            v_d_I=np.array([vd0, vd1, vd2]),
            f_I=np.array([fx, fy, fz]),
            delta_I=np.array([di0, di1, di2]),
            saturation=Saturation(sat_v, sat_tilt, sat_max, sat_min, sat_i),
        )


_F64 = np.dtype(np.float64)


def _kernel_args_ok(inp: PositionControlInput) -> bool:
    """The compiled step's argument types: C-contiguous float64 arrays, 1-D vectors and a 2-D R_IB
    (another type takes the float path; numba would otherwise compile a variant). The shapes are
    the kernel's to check."""
    for a in (
        inp.p_b_I,
        inp.v_b_I,
        inp.omega_B,
        inp.p_bd_I,
        inp.r_oc_B,
        inp.v_t_I,
        inp.a_t_I,
        inp.omega_dot_B,
    ):
        if not (type(a) is np.ndarray and a.dtype == _F64 and a.ndim == 1 and a.flags.c_contiguous):
            return False
    R = inp.R_IB
    return type(R) is np.ndarray and R.dtype == _F64 and R.shape == (3, 3) and R.flags.c_contiguous


def desired_rotation_f(z0: float, z1: float, z2: float, psi_d: float, heading: str) -> Mat3:
    """Eqs. (20)–(21): :func:`desired_rotation` for a unit b_z = (z0, z1, z2) given as floats,
    unchecked (the caller's b_z is a unit vector and ψ_d finite). Plain floats: numpy's per-call
    cost dominates 3-vector algebra, and this runs in every outer-loop and FC cycle. Raises
    :class:`InvalidInputError` when R_d is undefined (b_z along the heading, or horizontal)."""
    if heading == "paper":
        cp, sp = math.cos(psi_d), math.sin(psi_d)
        y0, y1, y2 = -z2 * sp, z2 * cp, z0 * sp - z1 * cp  # b_z × [cψ, sψ, 0]
        n = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
        if n < 1e-6:
            raise InvalidInputError("desired thrust axis is parallel to the heading: R_d undefined")
        y0, y1, y2 = y0 / n, y1 / n, y2 / n  # erratum (20): normalised
        x0, x1, x2 = y1 * z2 - y2 * z1, y2 * z0 - y0 * z2, y0 * z1 - y1 * z0  # (21)
    elif heading == "euler":
        yc0, yc1 = -math.sin(psi_d), math.cos(psi_d)
        x0, x1, x2 = yc1 * z2, -yc0 * z2, yc0 * z1 - yc1 * z0  # [−sψ, cψ, 0] × b_z
        n = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        if n < 1e-6:
            raise InvalidInputError("desired thrust axis is horizontal: R_d undefined")
        x0, x1, x2 = x0 / n, x1 / n, x2 / n
        y0, y1, y2 = z1 * x2 - z2 * x1, z2 * x0 - z0 * x2, z0 * x1 - z1 * x0
    else:
        raise InvalidInputError(f"heading must be 'paper' or 'euler', got {heading!r}")
    return np.array([[x0, y0, z0], [x1, y1, z1], [x2, y2, z2]])


def _lpf_alpha(cutoff_hz: float, dt: float) -> float:
    if cutoff_hz <= 0.0:
        return 1.0
    rc = 1.0 / (2.0 * math.pi * cutoff_hz)
    return dt / (rc + dt)
