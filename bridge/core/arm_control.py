"""End-effector control of the arm (paper Sec. IV-C, Fig. 5), stow/unstow, grasp decision, gripper.

Position: the target's relative position p_bt^B (eq. 6) and velocity v_bt^B (eq. 8) come in
(computed by the relative-kinematics module); the P law with the relative-velocity feed-forward is

    v_e,d^B = K_p (p_ref^B − p_e^B) + v_bt^B

Orientation (choice of this implementation — the paper does not print one): a side grasp of the
vertical cylinder. With z_T the cylinder axis (pointing down) and h the unit vector ⊥ z_T along
the horizontal direction from the shoulder to the target,

    z_E,d = cos τ · h + sin τ · z_T     approach axis, tilted down by τ (default 0: ⊥ cylinder)
    y_E,d = (z_T × h) / ‖z_T × h‖        fingers' closing direction: horizontal, ⊥ cylinder axis
    x_E,d = y_E,d × z_E,d                (= −z_T for τ = 0: along the cylinder, pointing up)

The two-finger gripper is symmetric under a half turn about z_E, so of R_d and R_d·Rz(π) the one
nearer to the current orientation is used (no needless wrist-roll half turns). Then
ω_e,d^B = K_R log(R_d R_eᵀ)^∨ + ω_ref, and q̇_d from eq. (27). ω_ref is the rate at which R_d
turns as the target moves (the orientation analogue of the v_bt feed-forward): with
P = 1 − z_T z_Tᵀ and ρ = ‖P (p_t − p_shoulder)‖, h turns about z_T at ω_ref = h × (P v_bt) / ρ
(z_T taken constant: the target rides a ground robot).

Everything here is pure: time enters as arguments (``t``, ``dt``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from bridge.core.arm_ik import ArmIk, IkResult
from bridge.core.arm_model import N_JOINTS, Q_READY, Q_STOW, ArmModel
from bridge.core.params import AircraftParams
from bridge.errors import ConfigError, InvalidInputError
from bridge.types import F64

GRIPPER_MAX_OPENING_M = AircraftParams().gripper_max_opening_m  # 0.12 m, Table II


def _finite(a: object, shape: tuple[int, ...], what: str) -> F64:
    x = np.asarray(a, dtype=float)
    if x.shape != shape:
        raise InvalidInputError(f"{what} must have shape {shape}, got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise InvalidInputError(f"{what} contains NaN/Inf: {a!r}")
    return x


def _unit_axis(R_BT: F64) -> F64:
    """z_T (third column of R_BT), normalised; R_BT must be (close to) a rotation."""
    if not np.allclose(R_BT.T @ R_BT, np.eye(3), atol=1e-3):
        raise InvalidInputError(f"R_BT is not a rotation matrix: {R_BT!r}")
    z = R_BT[:, 2]
    return np.asarray(z / np.linalg.norm(z), dtype=float)


# ------------------------------------------------------------------------------ orientation
def grasp_orientation(
    p_g_B: object,
    R_BT: object,
    shoulder_B: object,
    approach_tilt: float = 0.0,
    R_BE_now: object = None,
) -> F64:
    """Desired R_BE for a side grasp of the cylinder whose axis is z_T = R_BT e₃ (module doc).

    ``p_g_B``: grasp point [m, Σ_B]; ``shoulder_B``: arm base [m, Σ_B]; ``approach_tilt`` τ
    [rad] tilts the approach axis down along z_T; ``R_BE_now`` (optional) picks the nearer of the
    two finger-symmetric solutions. Directly below the shoulder the approach falls back to the
    projection of x_B (forward), then of y_B."""
    p_g = _finite(p_g_B, (3,), "p_g_B")
    R = _finite(R_BT, (3, 3), "R_BT")
    s = _finite(shoulder_B, (3,), "shoulder_B")
    tau = float(approach_tilt)
    if not math.isfinite(tau) or abs(tau) > 1.2:
        raise InvalidInputError(f"approach_tilt must be within ±1.2 rad, got {approach_tilt!r}")
    z_t = _unit_axis(R)
    h = None
    for cand in (p_g - s, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        hp = cand - float(cand @ z_t) * z_t
        nrm = float(np.linalg.norm(hp))
        if nrm > 1e-3 * max(1.0, float(np.linalg.norm(cand))) and nrm > 1e-6:
            h = hp / nrm
            break
    assert h is not None  # x_B and y_B cannot both be parallel to z_t
    z_e = math.cos(tau) * h + math.sin(tau) * z_t
    y_e = np.cross(z_t, h)
    y_e /= np.linalg.norm(y_e)
    x_e = np.cross(y_e, z_e)
    R_d = np.column_stack([x_e, y_e, z_e])
    if R_BE_now is not None:
        Rn = _finite(R_BE_now, (3, 3), "R_BE_now")
        if float(Rn[:, 1] @ y_e) < 0.0:  # half turn about z_E: same grasp, nearer to now
            R_d = np.column_stack([-x_e, -y_e, z_e])
    return R_d


def grasp_orientation_rate(
    p_g_B: object, v_g_B: object, R_BT: object, shoulder_B: object, rho_min: float = 0.05
) -> F64:
    """ω_ref [rad/s, Σ_B]: angular velocity of :func:`grasp_orientation`'s R_d when the grasp
    point moves at ``v_g_B`` (z_T constant). Zero within ``rho_min`` of the shoulder's vertical,
    where the approach direction is ill-defined."""
    p_g = _finite(p_g_B, (3,), "p_g_B")
    v = _finite(v_g_B, (3,), "v_g_B")
    R = _finite(R_BT, (3, 3), "R_BT")
    s = _finite(shoulder_B, (3,), "shoulder_B")
    z_t = _unit_axis(R)
    d = p_g - s
    hp = d - float(d @ z_t) * z_t
    rho = float(np.linalg.norm(hp))
    if rho < rho_min:
        return np.zeros(3)
    h = hp / rho
    vp = v - float(v @ z_t) * z_t
    return np.asarray(np.cross(h, vp) / rho, dtype=float)


# ------------------------------------------------------------------------------ task control
@dataclass(frozen=True)
class ArmTaskGains:
    """Gains of the end-effector law (Sec. IV-C)."""

    kp_pos: float = 2.0  # [1/s]
    kp_rot: float = 2.0  # [1/s]
    # [m/s] cap on ‖v_e,d‖ (P term + feed-forward); inf: none, the IK's scaling to the joint-rate
    # limits alone bounds the speed (the servos' limit through the Jacobian, in that direction)
    v_max: float = 0.4
    w_max: float = 1.5  # [rad/s] cap on ‖ω_e,d‖ (inf: none, as v_max)
    approach_tilt: float = 0.0  # τ [rad]

    def __post_init__(self) -> None:
        for k in ("kp_pos", "kp_rot", "v_max", "w_max"):
            v = getattr(self, k)
            capped = k in ("v_max", "w_max")
            if math.isnan(v) or v < 0.0 or (math.isinf(v) and not capped):
                raise ConfigError(f"ArmTaskGains.{k} must be >= 0 (finite gains), got {v!r}")
        if not math.isfinite(self.approach_tilt) or abs(self.approach_tilt) > 1.2:
            raise ConfigError("ArmTaskGains.approach_tilt must be within ±1.2 rad")


@dataclass(frozen=True)
class ArmTaskOutput:
    """One step of the end-effector law."""

    dq_d: F64  # [rad/s] joint-rate goals (to ``Arm.cycle``)
    q_next: F64  # [rad] q + dq_d dt, clipped to the limits (for position-mode servos)
    V_d: F64  # [m/s, rad/s] desired twist [v_e,d^B; ω_e,d^B]
    p_ref_B: F64  # [m] position reference of Σ_E's origin
    R_d: F64  # desired R_BE
    e_p_B: F64  # [m] p_ref − p_e
    e_R: F64  # [rad] log(R_d R_eᵀ), Σ_B
    ik: IkResult


def _clip_norm(v: F64, vmax: float) -> F64:
    n = float(np.linalg.norm(v))
    return v if n <= vmax or n == 0.0 else v * (vmax / n)


class ArmTaskController:
    """6-D end-effector control → eq. (27). Stateless apart from configuration."""

    def __init__(
        self,
        arm: ArmModel,
        ik: ArmIk | None = None,
        gains: ArmTaskGains | None = None,
    ) -> None:
        self.arm = arm
        self.ik = ik if ik is not None else ArmIk(arm)
        self.gains = gains if gains is not None else ArmTaskGains()

    def reference(
        self,
        p_t_B: object,
        R_BT: object,
        grasp_offset_T: object = None,
        standoff_m: float = 0.0,
        R_BE_now: object = None,
    ) -> tuple[F64, F64]:
        """(p_ref_B, R_d): the grasp point p_t + R_BT·offset_T, backed off by ``standoff_m``
        along the approach axis (the mission ramps it to 0 so the open fingers arrive from
        the side instead of sweeping through the cylinder)."""
        p_t = _finite(p_t_B, (3,), "p_t_B")
        R = _finite(R_BT, (3, 3), "R_BT")
        off = np.zeros(3) if grasp_offset_T is None else _finite(grasp_offset_T, (3,), "offset")
        d = float(standoff_m)
        if not math.isfinite(d) or d < 0.0:
            raise InvalidInputError(f"standoff_m must be finite and >= 0, got {standoff_m!r}")
        p_g = p_t + R @ off
        R_d = grasp_orientation(p_g, R, self.arm.mount_B, self.gains.approach_tilt, R_BE_now)
        return p_g - d * R_d[:, 2], R_d

    def reachable(
        self,
        p_t_B: object,
        R_BT: object,
        grasp_offset_T: object = None,
        standoff_m: float = 0.0,
        margin: float = 0.03,
    ) -> bool:
        """True if the side-grasp pose for this target can be reached: the wrist centre (one hand
        length behind Σ_E along the approach axis) lies within ``margin`` [m] of neither the
        stretched nor the folded elbow (S-R-S arm: the elbow alone sets that distance)."""
        p_ref, R_d = self.reference(p_t_B, R_BT, grasp_offset_T, standoff_m)
        l1, l2, l3 = self.arm.segment_lengths()
        d = float(np.linalg.norm(p_ref - l3 * R_d[:, 2] - self.arm.mount_B))
        # folded limit: elbow at its upper stop
        q4 = float(self.arm.q_upper[self.arm.joint_names.index("elbow_pitch")])
        d_min = math.sqrt(l1 * l1 + l2 * l2 + 2.0 * l1 * l2 * math.cos(q4))
        return d_min + margin <= d <= l1 + l2 - margin

    def update(
        self,
        q: object,
        p_t_B: object,
        v_t_B: object,
        R_BT: object,
        dt: float,
        w_ff_B: object = None,
        grasp_offset_T: object = None,
        standoff_m: float = 0.0,
        standoff_rate_mps: float = 0.0,
    ) -> ArmTaskOutput:
        """One control step. ``q`` [rad] measured joints; ``p_t_B`` [m] target position relative
        to O (eq. 6), ``v_t_B`` [m/s] its relative velocity v_bt^B (eq. 8, the feed-forward),
        ``R_BT`` target orientation in Σ_B, ``dt`` [s] control period, ``w_ff_B`` [rad/s]
        optional angular feed-forward (e.g. −ω_b^B while the vehicle yaws), ``standoff_m`` d [m]
        and its rate ``standoff_rate_mps`` ḋ [m/s] (the reference's own motion is fed forward).

        The position feed-forward is the reference's rate, ṗ_ref = v_bt − ḋ z_E − d (ω_ref × z_E)
        for p_ref = p_g − d z_E: without the ḋ term a standoff shrinking at ḋ trails by |ḋ|/K_p
        when it reaches zero, and the grasp would start from that lag."""
        qa = _finite(q, (N_JOINTS,), "q")
        v_t = _finite(v_t_B, (3,), "v_t_B")
        w_ff = np.zeros(3) if w_ff_B is None else _finite(w_ff_B, (3,), "w_ff_B")
        if not math.isfinite(dt) or dt <= 0.0:
            raise InvalidInputError(f"dt must be finite and > 0, got {dt!r}")
        p_e, R_e = self.arm.fk(qa)
        p_ref, R_d = self.reference(p_t_B, R_BT, grasp_offset_T, standoff_m, R_e)
        g = self.gains
        e_p = p_ref - p_e
        e_R = np.asarray(pin.log3(R_d @ R_e.T), dtype=float)
        # R_d is defined by the grasp point (before the standoff); its rate from v_bt (a grasp
        # offset along z_T does not move with the target's yaw)
        p_g = p_ref + float(standoff_m) * R_d[:, 2]
        w_ref = grasp_orientation_rate(p_g, v_t, R_BT, self.arm.mount_B)
        rate = float(standoff_rate_mps)
        if not math.isfinite(rate):
            raise InvalidInputError(f"standoff_rate_mps must be finite, got {standoff_rate_mps!r}")
        z_e = R_d[:, 2]
        v_ref = v_t - rate * z_e - float(standoff_m) * np.cross(w_ref, z_e)
        v_d = _clip_norm(g.kp_pos * e_p + v_ref, g.v_max)
        w_d = _clip_norm(g.kp_rot * e_R + w_ref + w_ff, g.w_max)
        V_d = np.concatenate([v_d, w_d])
        res = self.ik.solve(qa, V_d)
        q_next = np.clip(qa + res.dq * dt, self.arm.q_lower, self.arm.q_upper)
        return ArmTaskOutput(res.dq, q_next, V_d, p_ref, R_d, e_p, e_R, res)


class TargetViewFilter:
    """The arm's view of the target [m, Σ_B]: lag-free for the smooth part of its motion, low-passed
    for the rest (the vehicle's attitude wobble, which the arm must not chase).

    ``update(p_bt_B, v_smooth_B, dt)`` takes the measured relative position and the part of its
    rate that is smooth (e.g. translation and commanded yaw, no roll/pitch rates) and returns
    LPF(p) + τ LPF(v_smooth) + lead · v_smooth, τ the discrete first-order filter's ramp lag. As
    H (1 + τ s) = 1 for H = 1/(1 + τ s), the smooth part comes out unfiltered and ``lead_s`` [s]
    ahead (interception), the rest low-passed at ``cutoff_hz`` [Hz]."""

    def __init__(self, cutoff_hz: float, lead_s: float = 0.0) -> None:
        if not (
            math.isfinite(cutoff_hz) and cutoff_hz > 0.0 and math.isfinite(lead_s) and lead_s >= 0.0
        ):
            raise ConfigError("TargetViewFilter: need cutoff_hz > 0 and lead_s >= 0, finite")
        self.cutoff_hz = float(cutoff_hz)
        self.lead_s = float(lead_s)
        self.reset()

    def reset(self) -> None:
        self._p: F64 | None = None
        self._v = np.zeros(3)

    def update(self, p_bt_B: object, v_smooth_B: object, dt: float) -> F64:
        p = _finite(p_bt_B, (3,), "p_bt_B")
        v = _finite(v_smooth_B, (3,), "v_smooth_B")
        if not math.isfinite(dt) or dt <= 0.0:
            raise InvalidInputError(f"dt must be finite and > 0, got {dt!r}")
        a = 1.0 - math.exp(-2.0 * math.pi * self.cutoff_hz * dt)
        tau = dt * (1.0 - a) / a  # ramp lag of p_k = p_{k-1} + a (x_k − p_{k-1}) [s]
        if self._p is None:
            self._p, self._v = p - tau * v, v.copy()
        else:
            self._p = self._p + a * (p - self._p)
            self._v = self._v + a * (v - self._v)
        return np.asarray(self._p + tau * self._v + self.lead_s * v, dtype=float)


# ------------------------------------------------------------------------------ trajectories
# Quintic with zero end velocities and accelerations: s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ on τ ∈ [0, 1];
# peak ds/dτ = 15/8 at τ = ½, peak |d²s/dτ²| = 10/√3 at τ = ½ ∓ √3/6.
_QUINTIC_VMAX = 15.0 / 8.0
_QUINTIC_AMAX = 10.0 / math.sqrt(3.0)


@dataclass(frozen=True)
class JointTrajectory:
    """Smooth (quintic, rest-to-rest) joint-space motion q0 → q1 from ``t0`` over ``duration``."""

    q0: F64
    q1: F64
    t0: float
    duration: float

    @classmethod
    def plan(
        cls,
        q0: object,
        q1: object,
        t0: float,
        dq_max: object,
        ddq_max: object = None,
        rate_fraction: float = 0.5,
        min_duration: float = 0.5,
    ) -> JointTrajectory:
        """Shortest quintic keeping every |q̇_i| ≤ rate_fraction·dq_max_i and |q̈_i| ≤ ddq_max_i
        (default 2 rad/s²)."""
        a = _finite(q0, (N_JOINTS,), "q0")
        b = _finite(q1, (N_JOINTS,), "q1")
        vm = _finite(dq_max, (N_JOINTS,), "dq_max") * float(rate_fraction)
        am = np.full(N_JOINTS, 2.0) if ddq_max is None else _finite(ddq_max, (N_JOINTS,), "ddq")
        if not (0.0 < rate_fraction <= 1.0) or np.any(vm <= 0.0) or np.any(am <= 0.0):
            raise InvalidInputError("rate limits must be positive (rate_fraction in (0, 1])")
        if not math.isfinite(t0):
            raise InvalidInputError(f"t0 must be finite, got {t0!r}")
        d = np.abs(b - a)
        T = max(
            float(min_duration),
            float(np.max(_QUINTIC_VMAX * d / vm)),
            float(np.max(np.sqrt(_QUINTIC_AMAX * d / am))),
        )
        return cls(a.copy(), b.copy(), float(t0), T)

    @property
    def t_end(self) -> float:
        return self.t0 + self.duration

    def done(self, t: float) -> bool:
        return t >= self.t_end

    def _tau(self, t: float) -> float:
        if not math.isfinite(t):
            raise InvalidInputError(f"t must be finite, got {t!r}")
        return min(1.0, max(0.0, (t - self.t0) / self.duration))

    def sample(self, t: float) -> tuple[F64, F64]:
        """(q [rad], q̇ [rad/s]) at time t [s]; held at the ends outside [t0, t_end]."""
        q, dq, _ = self.sample_full(t)
        return q, dq

    def sample_full(self, t: float) -> tuple[F64, F64, F64]:
        """(q, q̇, q̈) at time t."""
        x = self._tau(t)
        T = self.duration
        s = x**3 * (10.0 - 15.0 * x + 6.0 * x * x)
        ds = 30.0 * x * x * (1.0 - x) ** 2 / T
        dds = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / (T * T)
        d = self.q1 - self.q0
        return self.q0 + s * d, ds * d, dds * d


def periodic_swing(
    t: float,
    q_base: object,
    period_s: float = 6.0,
    amplitude: float = math.pi / 2,
    roll: float = math.pi / 4,
) -> tuple[F64, F64, F64]:
    """(q, q̇, q̈) of the paper's disturbance experiment (Sec. V-A, Fig. 6): shoulder roll held at
    ``roll``, shoulder pitch q₂(t) = A sin(2π t / T), the other joints at ``q_base``. Start it
    from q_base with roll set and q₂ = 0 (e.g. via :class:`JointTrajectory`): q̇₂(0) = 2πA/T.
    Mind the rate limit: 2πA/T must stay below the shoulder's q̇_max (1.9 rad/s), so T ≥ 5.2 s
    for A = π/2."""
    qb = _finite(q_base, (N_JOINTS,), "q_base")
    if not (math.isfinite(t) and math.isfinite(period_s) and period_s > 0.0):
        raise InvalidInputError("t and period_s must be finite, period_s > 0")
    w = 2.0 * math.pi / period_s
    q = qb.copy()
    dq = np.zeros(N_JOINTS)
    ddq = np.zeros(N_JOINTS)
    q[0] = roll
    q[1] = amplitude * math.sin(w * t)
    dq[1] = amplitude * w * math.cos(w * t)
    ddq[1] = -amplitude * w * w * math.sin(w * t)
    return q, dq, ddq


def stow_trajectory(arm: ArmModel, q_now: object, t0: float) -> JointTrajectory:
    """From ``q_now`` to :data:`bridge.core.arm_model.Q_STOW` (folded under the frame)."""
    return JointTrajectory.plan(q_now, Q_STOW, t0, arm.dq_max)


def unstow_trajectory(
    arm: ArmModel, q_now: object, t0: float, q_ready: object = None
) -> JointTrajectory:
    """From ``q_now`` to the "ready to reach" pose (default :data:`Q_READY`)."""
    target = Q_READY if q_ready is None else _finite(q_ready, (N_JOINTS,), "q_ready")
    if not arm.within_limits(target):
        raise InvalidInputError("q_ready is outside the joint limits")
    return JointTrajectory.plan(q_now, target, t0, arm.dq_max)


def track_trajectory(
    traj: JointTrajectory, q: object, t: float, kp: float = 4.0, dq_max: object = None
) -> F64:
    """Joint-rate goal following ``traj``: q̇_ref(t) + kp (q_ref(t) − q), rate-clipped."""
    qa = _finite(q, (N_JOINTS,), "q")
    q_ref, dq_ref = traj.sample(t)
    dq = dq_ref + float(kp) * (q_ref - qa)
    if dq_max is not None:
        m = _finite(dq_max, (N_JOINTS,), "dq_max")
        r = float(np.max(np.abs(dq) / m))
        if r > 1.0:
            dq = dq / r
    return dq


# ------------------------------------------------------------------------------ grasp decision
class GraspDetector:
    """Decides to close the gripper: the end-effector error stayed below ``capture_tol_m`` for
    ``dwell_s`` without interruption. Leaving ``release_tol_m`` (hysteresis) restarts the dwell.
    Once it fires it stays True until :meth:`reset`."""

    def __init__(
        self, capture_tol_m: float = 0.015, dwell_s: float = 0.2, release_tol_m: float | None = None
    ) -> None:
        rel = 1.5 * capture_tol_m if release_tol_m is None else release_tol_m
        if not (capture_tol_m > 0.0 and dwell_s >= 0.0 and rel >= capture_tol_m):
            raise ConfigError("GraspDetector: need tol > 0, dwell >= 0, release_tol >= tol")
        if not all(math.isfinite(x) for x in (capture_tol_m, dwell_s, rel)):
            raise ConfigError("GraspDetector: parameters must be finite")
        self.capture_tol_m = float(capture_tol_m)
        self.release_tol_m = float(rel)
        self.dwell_s = float(dwell_s)
        self._inside = False
        self._t_in = 0.0
        self.fired = False

    def reset(self) -> None:
        self._inside = False
        self._t_in = 0.0
        self.fired = False

    @property
    def time_inside_s(self) -> float:
        return self._t_in if self._inside else 0.0

    def update(self, err_norm: float, dt: float) -> bool:
        """Feed ‖p_ref − p_e‖ [m] every control step of ``dt`` [s]; True = close the gripper.
        A NaN/Inf error counts as "outside" (a lost target must not trigger a grasp)."""
        if not math.isfinite(dt) or dt < 0.0:
            raise InvalidInputError(f"dt must be finite and >= 0, got {dt!r}")
        if self.fired:
            return True
        e = float(err_norm)
        if not math.isfinite(e) or e < 0.0:
            self._inside = False
            self._t_in = 0.0
            return False
        if self._inside:
            if e > self.release_tol_m:
                self._inside = False
                self._t_in = 0.0
            else:
                self._t_in += dt
        elif e <= self.capture_tol_m:
            self._inside = True
            self._t_in = 0.0
        if self._inside and self._t_in >= self.dwell_s - 1e-12:
            self.fired = True
        return self.fired


# ------------------------------------------------------------------------------ gripper
@dataclass(frozen=True)
class GripperCommand:
    """Goal for ``Arm.set_gripper``: opening [m] in [0, 0.12] and an optional current limit [A]
    (the under-actuated fingers stall on the object at that current)."""

    opening_m: float
    current_limit_A: float | None = None

    def __post_init__(self) -> None:
        o = self.opening_m
        if not math.isfinite(o) or o < 0.0 or o > GRIPPER_MAX_OPENING_M + 1e-12:
            raise InvalidInputError(
                f"gripper opening must be within [0, {GRIPPER_MAX_OPENING_M}] m, got {o!r}"
            )
        c = self.current_limit_A
        if c is not None and (not math.isfinite(c) or c <= 0.0):
            raise InvalidInputError(f"gripper current limit must be finite and > 0, got {c!r}")


def gripper_open(opening_m: float = GRIPPER_MAX_OPENING_M) -> GripperCommand:
    """Open to ``opening_m`` [m] (default fully, 0.12 m)."""
    return GripperCommand(float(opening_m))


def gripper_pregrasp(object_diameter_m: float, clearance_m: float = 0.03) -> GripperCommand:
    """Open just enough for an object of ``object_diameter_m`` plus ``clearance_m`` per side·2,
    capped at the maximum opening."""
    d = float(object_diameter_m)
    if not math.isfinite(d) or d <= 0.0 or d > GRIPPER_MAX_OPENING_M:
        raise InvalidInputError(
            f"object diameter must be in (0, 0.12] m, got {object_diameter_m!r}"
        )
    return GripperCommand(min(GRIPPER_MAX_OPENING_M, d + 2.0 * float(clearance_m)))


def gripper_close(current_limit_A: float = 0.6) -> GripperCommand:
    """Close fully; the fingers stop on the object at ``current_limit_A`` (estimate: 0.6 A on the
    gripper's XM430 is a firm grip well below its current limit, 1193 × 2.69 mA ≈ 3.2 A)."""
    return GripperCommand(0.0, float(current_limit_A))
