"""The control stack: the core's laws wired for the mission's intents. Pure (no I/O, no clock).

The service calls :meth:`ControlStack.vehicle_step` at the vehicle loop rate and
:meth:`ControlStack.arm_step` at the arm loop rate with the current estimate and the mission's
:class:`~bridge.app.mission.Intent`; each returns what to send and what to log. Time ``t`` [s] is
the NUC clock, passed in.

Vehicle setpoints by intent (all in Σ_I NED):
``TAKEOFF`` a vertical ramp over the take-off point; ``FOLLOW`` the path generator (eqs. 10–15)
with the target velocity (eq. 16) and acceleration as feed-forward (the coordinated turn's, taken
``accel_ff_lead_s`` ahead for the FC's attitude response, plus the along-track acceleration of
:mod:`bridge.core.target_accel`), and the yaw at the target with its bearing rate sent as the
FC's yaw-rate feed-forward; with ``follow_station``, from the first entry into Ω, the station
behind the target (``pathgen.station_point``) on the bearing at entry, the yaw held on it; ``HOLD`` the position at entry; ``RETREAT`` a
climb ramp over the position at entry; ``LAND`` a descent ramp to touchdown; ``BLIND_DESCENT``
a level attitude with a thrust ramp below hover (no position feedback left).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from bridge.app.config import Config, ControlConfig
from bridge.app.mission import ArmIntent, Intent, VehicleIntent
from bridge.core import kernels
from bridge.core.arm_control import (
    ArmTaskController,
    ArmTaskGains,
    GraspDetector,
    JointTrajectory,
    TargetViewFilter,
    periodic_swing,
    stow_trajectory,
    track_trajectory,
    unstow_trajectory,
)
from bridge.core.arm_model import Q_READY, Q_STOW, ArmModel
from bridge.core.frames import E3, euler_zyx, quat_from_euler_zyx, quat_to_rot, rot_to_quat, rot_zyx
from bridge.core.hover_thrust import HoverThrustEstimator, HoverThrustParams
from bridge.core.params import G0, AircraftParams
from bridge.core.pathgen import PathGenerator, PathGeneratorParams, SafeSpace, station_point
from bridge.core.position_control import (
    PositionControlInput,
    PositionController,
    PositionControlParams,
    desired_rotation,
)
from bridge.core.relkin import (
    following_rotation_rate_I,
    relative_state,
    target_angular_velocity_I,
)
from bridge.core.target_accel import AlongTrackAcceleration, AlongTrackParams
from bridge.core.target_estimator import coordinated_turn_acceleration
from bridge.core.thrust_curve import HoverThrustCurve
from bridge.types import F64

# The reach's approach: the open fingers start this far behind the grasp point along the approach
# axis and close in at this rate, so they arrive from the side instead of sweeping through the
# cylinder (2 s at 40 mm/s: slow against the arm loop's 1/K_p = 0.67 s).
REACH_STANDOFF_M = 0.08  # [m]
REACH_STANDOFF_RATE_MPS = 0.04  # [m/s]


@dataclass
class VehicleCommand:
    """What the vehicle loop sends and logs."""

    send: bool  # False: send nothing (FC in charge)
    q_d: F64  # (w, x, y, z)
    F_d: float  # [N]
    thrust_norm: float
    r_oc_B: F64
    p_bd_I: F64
    psi_d: float
    euler_d: tuple[float, float, float]
    in_omega: bool
    omega_dist_m: float  # signed distance to Ω's boundary, > 0 inside [m]
    tracking_error_m: float
    at_takeoff_altitude: bool
    yaw_rate_d: float = math.nan  # [rad/s] yaw-rate feed-forward for the FC (NaN: none)


@dataclass
class ArmCommand:
    dq: F64  # [rad/s] goal joint rates
    arm_at_goal: bool
    grasp_aligned: bool
    ee_err_m: float  # ‖p_e − p_t‖ (grasp point) [m]
    p_e_B: F64


@dataclass
class TargetView:
    """The target's estimate at the control time."""

    p_I: F64
    v_I: F64
    q_IT: F64
    yaw_rate: float


@dataclass
class VehicleView:
    p_I: F64
    v_I: F64
    q_IB: F64
    omega_B: F64


@dataclass(frozen=True, slots=True)
class _Cycle:
    """One vehicle cycle's inputs, shared by the intents' steps."""

    t: float
    dt: float
    veh: VehicleView
    tgt: TargetView | None
    landed: bool
    v_blind: F64 | None  # dead-reckoned velocity [m/s] NED, for BLIND_DESCENT
    impact: bool
    m: float  # [kg] total mass
    R_IB: F64
    psi: float  # [rad] the vehicle's ZYX yaw
    r_oc_B: F64


@dataclass(frozen=True, slots=True)
class _Setpoint:
    """What an intent asks of the position loop (Σ_I NED)."""

    p_I: F64
    psi: float
    v_ff_I: F64 = field(default_factory=lambda: np.zeros(3))
    a_ff_I: F64 = field(default_factory=lambda: np.zeros(3))
    yaw_rate: float = math.nan  # [rad/s] feed-forward for the FC (NaN: none)


def position_control_params(
    c: ControlConfig, compensation: bool | None = None
) -> PositionControlParams:
    """The outer loop's parameters from ``[control]`` (the one source of their defaults);
    ``compensation`` None: the config's."""
    return PositionControlParams(
        k_p=c.pos_kp,
        k_pv=c.vel_kp,
        k_iv=c.vel_ki,
        k_dv=c.vel_kd,
        v_max_xy=c.max_speed_mps,
        tilt_max=math.radians(c.max_tilt_deg),
        compensation=c.compensation if compensation is None else compensation,
    )


def path_generator_params(c: ControlConfig) -> PathGeneratorParams:
    """The yaw setpoint's limits from ``[control]`` (the one source of their defaults)."""
    return PathGeneratorParams(
        yaw_rate_max=math.radians(c.yaw_rate_max_deg_s),
        yaw_accel_max=math.radians(c.yaw_accel_max_deg_s2),
    )


def omega_signed_distance(space: SafeSpace, p_I: F64, p_t_I: F64, R_IT: F64) -> float:
    """Approximate signed distance [m] of ``p_I`` to Ω's boundary (> 0 inside): the smallest
    margin of the four constraints (10)–(11), angles converted to arc length at the radius."""
    r = p_I - p_t_I
    n = float(np.linalg.norm(r))
    if n < 1e-9:
        return -space.l_min
    u = -R_IT[:, 2]  # upward vertical of the target (z_T points down)
    beta = math.acos(max(-1.0, min(1.0, float(r @ u) / n)))
    return min(
        n - space.l_min, space.l_max - n, (beta - space.beta_min) * n, (space.beta_max - beta) * n
    )


@dataclass
class ControlStack:
    cfg: Config
    arm: ArmModel = field(default_factory=ArmModel.load)
    aircraft: AircraftParams = field(default_factory=AircraftParams)

    def __post_init__(self) -> None:
        kernels.warm_up()  # compiled (or loaded from the cache) before the first cycle
        c = self.cfg
        s = c.safe_space
        self.space = SafeSpace(
            s.l_min_m, s.l_max_m, math.radians(s.beta_min_deg), math.radians(s.beta_max_deg)
        )
        self.path = PathGenerator(self.space, path_generator_params(c.control))
        self.compensation = c.control.compensation
        self.pos = PositionController(self._pos_params(self.compensation))
        self.hover = HoverThrustEstimator(
            HoverThrustParams(hover_thrust_init=c.vehicle.hover_thrust)
        )
        self.payload_kg = 0.0
        self.thrust = HoverThrustCurve(self.arm.total_mass(), c.vehicle.hover_thrust)
        # gains slower than the defaults (2 /s): the arm moves slowly against the vehicle. No
        # Cartesian speed cap: the IK scales q̇ to the servos' rate limits (URDF, from the
        # XM540/XM430 no-load speeds), i.e. the end effector's speed limit in the commanded
        # direction through the Jacobian.
        self.task = ArmTaskController(
            self.arm, gains=ArmTaskGains(kp_pos=1.5, kp_rot=1.5, v_max=math.inf)
        )
        self.grasp = GraspDetector(c.mission.capture_tolerance_m, c.mission.capture_dwell_s)
        self._veh_mode: VehicleIntent | None = None
        self._t_mode = 0.0
        self._p_entry = np.zeros(3)
        self._psi_entry = 0.0
        self._z_sp = 0.0
        self._arm_mode: ArmIntent | None = None
        self._traj: JointTrajectory | None = None
        self._traj_goal: F64 | None = None
        self._t_reach = 0.0
        self._last_u = 0.0
        self._v_prev: F64 | None = None
        self._vz_int = 0.0
        self._t_still = math.nan
        self._t_blind_max = math.inf
        self._gear_height_m = self.aircraft.hex.gear_height_m  # O above the floor when landed
        self.touchdown = False  # ground contact detected in LAND / BLIND_DESCENT
        self.q_arm: F64 = Q_STOW.copy()
        self.swing_period_s = 6.0  # Fig. 6; ≥ 5.2 s keeps the shoulder under 1.9 rad/s
        self.swing_t0: float | None = None
        self.view = TargetViewFilter(c.control.arm_view_cutoff_hz, c.control.arm_lead_s)
        self.along = AlongTrackAcceleration(AlongTrackParams(tau_s=c.control.along_track_tau_s))
        self._in_omega = False
        self._psi_station = math.nan  # [rad] heading of the station in Ω (latched on entry)
        self._yaw_rate_d = 0.0  # [rad/s] the last ψ̇_d sent (the arm's view rotates with it)
        self._gripper_was_closed = False
        self._t_reopen = -math.inf  # when the swing proper started (experiment A)

    def _detect_touchdown(self, t: float, still_while_descending: bool) -> None:
        """Ground contact: commanded down, not moving, for ``failsafe.touchdown_dwell_s`` (the
        FC's land detector wants low thrust, which only comes after this says so)."""
        if not still_while_descending:
            self._t_still = math.nan
        elif not math.isfinite(self._t_still):
            self._t_still = t
        elif t - self._t_still > self.cfg.failsafe.touchdown_dwell_s:
            self.touchdown = True

    def _pos_params(self, compensation: bool) -> PositionControlParams:
        return position_control_params(self.cfg.control, compensation)

    # -- model updates ----------------------------------------------------------------------
    def set_compensation(self, on: bool) -> None:
        """ΔF on/off (experiment A); keeps the integrator so the switch is bumpless."""
        if on == self.compensation:
            return
        integ = self.pos.integrator_I.copy()
        self.compensation = on
        self.pos = PositionController(self._pos_params(on))
        self.pos.seed_integrator(integ)

    def set_payload(self, attached: bool) -> None:
        self.payload_kg = self.aircraft.target.mass_kg if attached else 0.0
        self.thrust.mass_kg = self.arm.total_mass(self.payload_kg)

    def r_oc_B(self) -> F64:
        return self.arm.com_offset(self.q_arm, self.payload_kg)

    def mass(self) -> float:
        return self.arm.total_mass(self.payload_kg)

    # -- vehicle ------------------------------------------------------------------------------
    def vehicle_step(
        self,
        t: float,
        dt: float,
        intent: Intent,
        veh: VehicleView,
        tgt: TargetView | None,
        landed: bool,
        acc_z_I: float | None = None,
        v_blind: F64 | None = None,
        impact: bool = False,
    ) -> VehicleCommand:
        R = quat_to_rot(veh.q_IB)
        _, _, psi = euler_zyx(R)
        cy = _Cycle(t, dt, veh, tgt, landed, v_blind, impact, self.mass(), R, psi, self.r_oc_B())
        mode = intent.vehicle
        if mode is not self._veh_mode:
            self._enter(mode, cy)
        # hover-thrust estimation: kinematic vertical acceleration vs the thrust we commanded
        if (
            acc_z_I is not None
            and math.isfinite(acc_z_I)
            and mode in (VehicleIntent.HOLD, VehicleIntent.FOLLOW, VehicleIntent.RETREAT)
            and not landed
        ):
            est = self.hover.update(acc_z_I, min(1.0, max(0.0, self._last_u)), dt, airborne=True)
            if est.valid:
                self.thrust.hover_thrust = est.hover_thrust
        return _VEHICLE_STEPS[mode](self, cy)

    def _enter(self, mode: VehicleIntent, cy: _Cycle) -> None:
        """A new vehicle intent: record where it starts."""
        self._veh_mode = mode
        self._t_mode = cy.t
        self._p_entry = cy.veh.p_I.copy()
        self._psi_entry = cy.psi
        self._z_sp = float(cy.veh.p_I[2])
        self._vz_int = 0.0
        self._t_still = math.nan
        self.touchdown = False
        if mode in (VehicleIntent.IDLE, VehicleIntent.TAKEOFF):
            self.pos.reset()
            self.path.reset()
        self.along.reset()
        self._psi_station = math.nan

    def _level(
        self, cy: _Cycle, send: bool, q_d: F64, F: float, u: float, p_bd: F64, psi_d: float
    ) -> VehicleCommand:
        """A command outside the position loop (no Ω, no tracking error)."""
        return VehicleCommand(
            send, q_d, F, u, cy.r_oc_B, p_bd, psi_d, (0.0, 0.0, psi_d), False, math.nan, 0.0,
            False,
        )  # fmt: skip

    def _step_none(self, cy: _Cycle) -> VehicleCommand:
        level_q = quat_from_euler_zyx(0.0, 0.0, self._psi_entry)
        return self._level(cy, False, level_q, 0.0, 0.0, np.full(3, math.nan), math.nan)

    def _step_idle(self, cy: _Cycle) -> VehicleCommand:
        """Level, zero thrust: keeps the offboard stream alive (PX4 needs it before OFFBOARD)."""
        self._last_u = 0.0
        level_q = quat_from_euler_zyx(0.0, 0.0, self._psi_entry)
        return self._level(cy, True, level_q, 0.0, 0.0, cy.veh.p_I.copy(), self._psi_entry)

    def _step_takeoff(self, cy: _Cycle) -> VehicleCommand:
        mc = self.cfg.mission
        z_goal = -mc.takeoff_altitude_m
        climbed = mc.takeoff_climb_rate_mps * (cy.t - self._t_mode)
        self._z_sp = max(z_goal, self._p_entry[2] - climbed)
        p_d = np.array([self._p_entry[0], self._p_entry[1], self._z_sp])
        at_alt = abs(float(cy.veh.p_I[2]) - z_goal) < mc.takeoff_reached_m
        return self._track(cy, _Setpoint(p_d, self._psi_entry), at_alt)

    def _step_hold(self, cy: _Cycle) -> VehicleCommand:
        return self._track(cy, _Setpoint(self._p_entry.copy(), self._psi_entry))

    def _step_follow(self, cy: _Cycle) -> VehicleCommand:
        tgt, veh = cy.tgt, cy.veh
        if tgt is None:
            return self._step_hold(cy)
        R_IT = quat_to_rot(tgt.q_IT)
        station = self.cfg.control.follow_station
        if station and self._in_omega and not math.isfinite(self._psi_station):
            # Latched on the first entry into Ω, for the rest of FOLLOW: the bearing to the
            # target from where the vehicle is, so the station starts next to it. Were it
            # re-latched after each exit, a yaw lagging the bearing would put the new station
            # on the far side of the target (a 0.4 m jump); were it ψ_d itself, the station
            # would chase the vehicle round the target.
            dx, dy = float(tgt.p_I[0] - veh.p_I[0]), float(tgt.p_I[1] - veh.p_I[1])
            self._psi_station = math.atan2(dy, dx) if math.hypot(dx, dy) > 1e-3 else cy.psi
        # At the station the target is dead ahead along its heading, so that heading is the
        # yaw reference: the bearing from the vehicle differs from it only by the tracking
        # error, which the station's short horizontal distance (l_s sin β_s ≈ 0.21 m) turns
        # into tens of degrees, and yawing after it swings the arm's base under the grasp.
        latched = station and math.isfinite(self._psi_station)
        sp = self.path.update(
            veh.p_I, tgt.p_I, R_IT, cy.psi, cy.dt, veh.v_I, tgt.v_I,
            psi_goal=self._psi_station if latched else None,
        )  # fmt: skip
        p_d = sp.p_bd_I
        if latched:
            p_d = station_point(self.space, tgt.p_I, R_IT, self._psi_station)
        v_ff = tgt.v_I.copy()
        v_ff[2] = 0.0
        lead = self.cfg.control.accel_ff_lead_s
        a_ff = coordinated_turn_acceleration(v_ff, tgt.yaw_rate, lead)
        a_s = self.along.update(v_ff, cy.dt)
        if self.cfg.control.along_track_feedforward:
            # the speed change, taken constant over the lead along the turning track
            cr, sr = math.cos(tgt.yaw_rate * lead), math.sin(tgt.yaw_rate * lead)
            a_ff += np.array([cr * a_s[0] - sr * a_s[1], sr * a_s[0] + cr * a_s[1], 0.0])
        return self._track(cy, _Setpoint(p_d, sp.psi_d, v_ff, a_ff, sp.yaw_rate_d))

    def _step_retreat(self, cy: _Cycle) -> VehicleCommand:
        mc = self.cfg.mission
        z_goal = self._p_entry[2] - mc.retreat_climb_m
        climbed = mc.retreat_climb_rate_mps * (cy.t - self._t_mode)
        self._z_sp = max(z_goal, self._p_entry[2] - climbed)
        p_d = np.array([self._p_entry[0], self._p_entry[1], self._z_sp])
        return self._track(cy, _Setpoint(p_d, self._psi_entry))

    def _step_land(self, cy: _Cycle) -> VehicleCommand:
        if cy.landed or self.touchdown:
            return self._step_idle(cy)
        fs = self.cfg.failsafe
        self._z_sp = self._p_entry[2] + fs.descent_rate_mps * (cy.t - self._t_mode)
        self._z_sp = min(self._z_sp, fs.land_setpoint_max_z_m)
        self._detect_touchdown(
            cy.t,
            self._z_sp > float(cy.veh.p_I[2]) + fs.land_pressing_m
            and abs(float(cy.veh.v_I[2])) < fs.touchdown_still_mps,
        )
        p_d = np.array([self._p_entry[0], self._p_entry[1], self._z_sp])
        return self._track(cy, _Setpoint(p_d, self._psi_entry))

    def _step_blind_descent(self, cy: _Cycle) -> VehicleCommand:
        """No mocap, so no position. Dead-reckoned velocity (the FC's, else the integrated IMU)
        drifts within seconds, so it is trusted only briefly: for ``blind_trust_s`` a
        vertical-speed loop on it (and horizontal braking for ``blind_brake_s``), thrust capped at
        hover so no velocity error can make it climb; after that, level attitude and an open-loop
        ``blind_thrust_deficit`` below the hover-thrust estimate until touchdown. Touchdown: the
        vehicle stops while commanded down (while velocity is trusted), an impact seen by the
        accelerometer, or the fall time from the last known height has run out."""
        fs = self.cfg.failsafe
        t, v_blind = cy.t, cy.v_blind
        t_in = t - self._t_mode
        if t_in == 0.0:
            h = max(0.0, -float(cy.veh.p_I[2]) - self._gear_height_m)
            fall_s = math.sqrt(2.0 * h / (fs.blind_thrust_deficit * G0))
            self._t_blind_max = (
                fs.blind_trust_s + fs.blind_fall_time_factor * fall_s + fs.blind_fall_margin_s
            )
        a = np.zeros(3)  # desired NED acceleration
        if t_in < fs.blind_trust_s and v_blind is not None and np.all(np.isfinite(v_blind)):
            e = fs.descent_rate_mps - float(v_blind[2])
            lim = fs.blind_vz_int_max
            self._vz_int = max(-lim, min(lim, self._vz_int + fs.blind_vz_ki * e * cy.dt))
            a[2] = fs.blind_vz_kp * e + self._vz_int
            if t_in < fs.blind_brake_s:
                a[:2] = np.clip(-fs.blind_brake_kp * v_blind[:2], -fs.blind_brake_max,
                                fs.blind_brake_max)  # fmt: skip
            self._detect_touchdown(
                t,
                abs(float(v_blind[2])) < fs.touchdown_still_mps
                and e > fs.blind_touchdown_error_mps
                and t_in > fs.blind_touchdown_after_s,
            )
        else:
            a[2] = fs.blind_thrust_deficit * G0
        if cy.impact or t_in > self._t_blind_max:
            self.touchdown = True
        f = G0 * E3 - a
        f[2] = min(1.0 * G0, max(fs.blind_min_thrust * G0, float(f[2])))
        q_d = quat_from_euler_zyx(0.0, 0.0, self._psi_entry)
        if np.linalg.norm(f[:2]) > 1e-6:
            q_d = rot_to_quat(desired_rotation(f / np.linalg.norm(f), self._psi_entry))
        F = cy.m * float(np.linalg.norm(f))
        if cy.landed or self.touchdown:
            F = 0.0
        u = self.thrust.to_normalized(F).thrust_norm
        self._last_u = u
        return self._level(cy, True, q_d, F, u, np.full(3, math.nan), self._psi_entry)

    def _track(self, cy: _Cycle, sp: _Setpoint, at_alt: bool = False) -> VehicleCommand:
        """The position loop on ``sp``, and Ω membership for the mission."""
        veh, tgt = cy.veh, cy.tgt
        out = self.pos.update(
            PositionControlInput(
                p_b_I=veh.p_I,
                v_b_I=veh.v_I,
                R_IB=cy.R_IB,
                omega_B=veh.omega_B,
                p_bd_I=sp.p_I,
                psi_d=sp.psi,
                m=cy.m,
                r_oc_B=cy.r_oc_B,
                v_t_I=sp.v_ff_I,
                a_t_I=sp.a_ff_I,
            ),
            cy.dt,
        )
        F = out.F_d
        u = self.thrust.to_normalized(F).thrust_norm
        self._last_u = u
        dist = math.nan
        inside = False
        if tgt is not None:
            R_IT = quat_to_rot(tgt.q_IT)
            dist = omega_signed_distance(self.space, veh.p_I, tgt.p_I, R_IT)
            ss = self.cfg.safe_space
            # hysteresis: tracking noise around the boundary does not toggle membership
            tol = ss.exit_tolerance_m if self._in_omega else ss.enter_tolerance_m
            inside = dist >= -tol
        self._in_omega = inside
        self._yaw_rate_d = sp.yaw_rate if math.isfinite(sp.yaw_rate) else 0.0
        return VehicleCommand(
            send=True,
            q_d=out.q_d,
            F_d=F,
            thrust_norm=u,
            r_oc_B=cy.r_oc_B,
            p_bd_I=sp.p_I,
            psi_d=sp.psi,
            euler_d=euler_zyx(out.R_d),
            in_omega=inside,
            omega_dist_m=dist,
            tracking_error_m=float(np.linalg.norm(veh.p_I - sp.p_I)),
            at_takeoff_altitude=at_alt,
            yaw_rate_d=sp.yaw_rate,
        )

    # -- arm ------------------------------------------------------------------------------------
    def _plan(self, goal: F64, q: F64, t: float) -> None:
        if self._traj_goal is not None and np.array_equal(goal, self._traj_goal):
            return
        self._traj_goal = goal.copy()
        if goal is Q_STOW or np.array_equal(goal, Q_STOW):
            self._traj = stow_trajectory(self.arm, q, t)
        else:
            self._traj = unstow_trajectory(self.arm, q, t, goal)

    def arm_step(
        self, t: float, dt: float, intent: Intent, q: F64, veh: VehicleView, tgt: TargetView | None
    ) -> ArmCommand:
        self.q_arm = np.asarray(q, dtype=float).copy()
        mode = intent.arm
        if self._gripper_was_closed and not intent.gripper_closed:
            self.grasp.reset()  # a missed grasp: the dwell starts again once the fingers reopen
            self._t_reopen = t
        self._gripper_was_closed = intent.gripper_closed
        if mode is not self._arm_mode:
            self._arm_mode = mode
            self._traj_goal = None
            if mode is ArmIntent.REACH:
                self._t_reach = t
                self.grasp.reset()
                self.view.reset()
        p_e_B, _ = self.arm.fk(self.q_arm)
        ee_err = math.nan
        rel = None
        if tgt is not None:
            R = quat_to_rot(veh.q_IB)
            R_IT = quat_to_rot(tgt.q_IT)
            rel = relative_state(
                veh.p_I,
                veh.v_I,
                R,
                veh.omega_B,
                tgt.p_I,
                tgt.v_I,
                R_IT,
                target_angular_velocity_I(tgt.yaw_rate, R_IT),
            )
            ee_err = float(np.linalg.norm(p_e_B - rel.p_bt_B))
        zero = np.zeros(7)
        if mode in (ArmIntent.HOLD, ArmIntent.LIMP):
            return ArmCommand(zero, True, False, ee_err, p_e_B)
        if mode is ArmIntent.SWING:
            # experiment A (Fig. 6): move to roll π/4, pitch −π/2 (the swing's rest point), then
            # q₂ = (π/2) sin(2π (t − T/4) / T): starts at −π/2 with zero rate, no velocity jump
            T = self.swing_period_s
            start = np.zeros(7)
            start[0], start[1] = math.pi / 4, -math.pi / 2
            if self._traj_goal is None or not np.array_equal(self._traj_goal, start):
                self._traj_goal = start.copy()
                self._traj = JointTrajectory.plan(self.q_arm, start, t, self.arm.dq_max)
            assert self._traj is not None
            if not self._traj.done(t):
                dq = track_trajectory(self._traj, self.q_arm, t, dq_max=self.arm.dq_max)
                return ArmCommand(dq, False, False, ee_err, p_e_B)
            if self.swing_t0 is None:
                self.swing_t0 = t
            q_ref, dq_ref, _ = periodic_swing(t - self.swing_t0 - T / 4, np.zeros(7), period_s=T)
            dq = dq_ref + 4.0 * (q_ref - self.q_arm)
            return ArmCommand(dq, True, False, ee_err, p_e_B)
        if mode in (ArmIntent.STOW, ArmIntent.READY):
            goal = Q_STOW if mode is ArmIntent.STOW else Q_READY
            self._plan(goal, self.q_arm, t)
            assert self._traj is not None
            dq = track_trajectory(self._traj, self.q_arm, t, dq_max=self.arm.dq_max)
            done = self._traj.done(t) and float(np.max(np.abs(self.q_arm - goal))) < 0.08
            return ArmCommand(dq, done, False, ee_err, p_e_B)
        # REACH: unstow to the ready pose first, then servo the end effector (Sec. IV-C)
        self._plan(Q_READY, self.q_arm, self._t_reach)
        assert self._traj is not None
        if not self._traj.done(t) or rel is None:
            dq = track_trajectory(self._traj, self.q_arm, t, dq_max=self.arm.dq_max)
            return ArmCommand(dq, False, False, ee_err, p_e_B)
        # standoff along the approach axis shrinks to zero so the open fingers arrive sideways
        t_servo = t - self._traj.t_end
        standoff = max(0.0, REACH_STANDOFF_M - REACH_STANDOFF_RATE_MPS * t_servo)
        standoff_rate = -REACH_STANDOFF_RATE_MPS if standoff > 0.0 else 0.0
        # The arm must not chase the vehicle's fast attitude motion (ω × p_bt, −ω): the arm's
        # recoil would feed it — a reaction-wheel loop through eq. (5) that the SITL showed growing
        # at ~1.3 Hz. The paper's premise is the same: relative arm motion slow against the
        # vehicle's dynamics. So its view of the target is split: the smooth part of p_bt's rate,
        # v_view = R_bᵀ(v_t − v_b) − ω_s × p_bt, is the feed-forward as it is, where ω_s is the
        # rotation the vehicle makes on purpose (not its measured rate): the commanded yaw rate
        # plus the tilt that follows the target's acceleration in the heading frame
        # (relkin.following_rotation_rate_I; a steady coordinated turn is pure yaw). The position
        # goes through TargetViewFilter: the smooth part unfiltered and arm_lead_s ahead (it
        # intercepts where the target will be when the servos have answered), the rest low-passed.
        R_IB = quat_to_rot(veh.q_IB)
        v_view = np.zeros(3)
        if tgt is not None:
            w_s_I = following_rotation_rate_I(self._yaw_rate_d, tgt.v_I, tgt.yaw_rate)
            v_view = R_IB.T @ (tgt.v_I - veh.v_I) - np.cross(R_IB.T @ w_s_I, rel.p_bt_B)
        p_view = self.view.update(rel.p_bt_B, v_view, dt)
        out = self.task.update(
            self.q_arm,
            p_view,
            v_view,
            rel.R_BT,
            dt,
            standoff_m=standoff,
            standoff_rate_mps=standoff_rate,
        )
        # the grasp decision looks at the unfiltered error: close only when really there
        out_err = rel.p_bt_B - p_e_B
        reopening = t - self._t_reopen < 0.6  # fingers need ~0.4 s to open again
        err = float(np.linalg.norm(out_err)) if standoff == 0.0 and not reopening else math.inf
        aligned = self.grasp.update(err, dt)
        return ArmCommand(out.dq_d, False, aligned, ee_err, p_e_B)


_VEHICLE_STEPS: dict[VehicleIntent, Callable[[ControlStack, _Cycle], VehicleCommand]] = {
    VehicleIntent.NONE: ControlStack._step_none,
    VehicleIntent.IDLE: ControlStack._step_idle,
    VehicleIntent.TAKEOFF: ControlStack._step_takeoff,
    VehicleIntent.HOLD: ControlStack._step_hold,
    VehicleIntent.FOLLOW: ControlStack._step_follow,
    VehicleIntent.RETREAT: ControlStack._step_retreat,
    VehicleIntent.LAND: ControlStack._step_land,
    VehicleIntent.BLIND_DESCENT: ControlStack._step_blind_descent,
}


__all__ = [
    "ArmCommand",
    "ControlStack",
    "TargetView",
    "VehicleCommand",
    "VehicleView",
    "omega_signed_distance",
    "position_control_params",
    "rot_zyx",
]
