"""What the service knows each vehicle cycle: the mission's :class:`Observation` and the failsafe
monitor's :class:`Health`, built from plain samples.

Pure: no I/O, no clock, no drivers. The service copies the drivers' newest samples into
:class:`ObservationInputs` and calls :func:`observe`; it logs the failsafes itself. The rules, each
pinned by ``tests/test_observation.py``:

- **Ages** [s] are ``t − t_sample`` of the newest sample, NaN when the stream never arrived. For
  the mission a stream is *fresh* when its age is finite and below its limit (:func:`fresh`);
  the failsafe monitor calls it *stale* when its age is NaN or above the limit
  (``bridge.app.failsafe``).
- **FC link**: the newest of HEARTBEAT and the attitude stream counts. HEARTBEAT is 1 Hz and the
  attitude stream 50–100 Hz, so one late heartbeat does not look like a dead link. Limit
  ``failsafe.fc_link_timeout_s``.
- **Mocap**: the newest valid pose of the backend or of the estimator, whichever is newer (the
  estimator may not have taken in the backend's newest pose yet when the vehicle loop wakes first
  after a stall of the event loop). Limits ``failsafe.mocap_stale_s`` (vehicle) and
  ``failsafe.target_lost_s`` (target).
- **Landed**: the FC's landed state when it reports one (ON_GROUND: landed; IN_AIR, TAKEOFF,
  LANDING: not), else O's height above the take-off point below
  :data:`~bridge.app.lifecycle.LANDED_ALTITUDE_M` (0 m without an estimate: landed). A touchdown
  detected by the control stack always counts as landed.
- **Yaw agreement** (preflight): |ψ_FC − ψ_mocap| wrapped to [−π, π) below
  ``mission.yaw_agreement_deg``; False while the FC's status, its attitude or the mocap yaw is
  missing.
- **Tilt**: the angle between the body's z axis and NED's, acos(R₃₃) [rad].
- **Grasp**: the gripper closed on the object once it has been commanded closed for more than
  ``mission.grasp_settle_s`` and the arm reports a grasp (``Arm.grasp_detected``).
- **Battery**: the FC's remaining fraction; unknown (NaN, no sample) counts as full.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.app.config import Config
from bridge.app.failsafe import FailsafeThresholds, Health, check, phase_facts
from bridge.app.lifecycle import LANDED_ALTITUDE_M
from bridge.app.mission import Observation
from bridge.app.phases import Phase
from bridge.core.frames import euler_zyx, quat_to_rot, wrap_pi
from bridge.types import F64, ArmState, FlightMode, LandedState, VehicleStatus

_AIRBORNE_STATES = (LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING)


@dataclass(frozen=True)
class ObservationParams:
    """Limits [s] of :attr:`thresholds` (the failsafes' own), the preflight yaw agreement [rad] and
    the gripper's settle time [s]; built from the config (:meth:`from_config`)."""

    thresholds: FailsafeThresholds
    yaw_agreement_rad: float
    grasp_settle_s: float

    @classmethod
    def from_config(cls, cfg: Config) -> ObservationParams:
        return cls(
            thresholds=FailsafeThresholds.from_config(cfg.failsafe),
            yaw_agreement_rad=math.radians(cfg.mission.yaw_agreement_deg),
            grasp_settle_s=cfg.mission.grasp_settle_s,
        )


@dataclass(frozen=True)
class FcSamples:
    """The FC's newest samples. Times [s] on the NUC clock, NaN: never arrived. ``q_IB``: the
    FC's attitude (w, x, y, z), Σ_B → Σ_I; ``battery_remaining`` in [0, 1], NaN: unknown."""

    heartbeat_t: float = math.nan
    attitude_t: float = math.nan
    q_IB: F64 | None = None
    status: VehicleStatus | None = None
    battery_remaining: float = math.nan


@dataclass(frozen=True)
class ControlFacts:
    """The control stack's last outputs that the mission reads (the defaults: nothing computed
    yet). ``tracking_error_m`` ‖p_b − p_b,d‖ [m]; ``touchdown``: ground contact detected."""

    tracking_error_m: float = 0.0
    at_takeoff_altitude: bool = False
    in_omega: bool = False
    arm_at_goal: bool = False
    grasp_aligned: bool = False
    touchdown: bool = False


@dataclass(frozen=True)
class GripperFacts:
    """``closed``: the gripper's last command (None: none yet), sent at ``closed_since`` [s];
    ``grasp_detected``: the arm's own grasp detection, read only once :func:`gripper_settled`."""

    closed: bool | None = None
    closed_since: float = math.nan
    grasp_detected: bool = False


@dataclass(frozen=True)
class ObservationInputs:
    """Everything :func:`observe` reads. Times [s] on the NUC clock, NaN: never.

    ``p_b_I`` [m, NED] and ``q_IB`` (w, x, y, z): the vehicle estimate (None: none yet);
    ``vehicle_pose_t``/``target_pose_t``: the newest valid mocap pose of each body (see
    :func:`newest`); ``mocap_yaw_rad``: the vehicle's yaw from its newest mocap pose;
    ``arm_state``: the arm's last state, read at ``arm_state_t``; ``seen_offboard``: the FC was in
    OFFBOARD at some earlier cycle; ``handing_over``: a stop hands the vehicle to the FC."""

    t: float
    phase: Phase
    fc: FcSamples
    p_b_I: F64 | None = None
    q_IB: F64 | None = None
    vehicle_pose_t: float = math.nan
    target_pose_t: float = math.nan
    mocap_yaw_rad: float = math.nan
    arm_state: ArmState | None = None
    arm_state_t: float = math.nan
    gripper: GripperFacts = GripperFacts()
    control: ControlFacts = ControlFacts()
    seen_offboard: bool = False
    handing_over: bool = False


# --------------------------------------------------------------------------- small rules
def newest(t_a: float, t_b: float) -> float:
    """The later of two sample times [s]; a NaN one does not count (NaN if both are)."""
    if not math.isfinite(t_a):
        return t_b
    if not math.isfinite(t_b):
        return t_a
    return max(t_a, t_b)


def age_s(t: float, t_sample: float) -> float:
    """Age [s] at ``t`` of a sample measured at ``t_sample``; NaN when there is none."""
    return t - t_sample if math.isfinite(t_sample) else math.nan


def fresh(age: float, limit_s: float) -> bool:
    """For the mission: the stream arrived and is younger than ``limit_s`` [s]."""
    return math.isfinite(age) and age < limit_s


def landed_guess(state: LandedState, altitude_m: float, touchdown: bool) -> bool:
    """Landed (module doc): the FC's landed state, else O's height [m] above the take-off point."""
    if touchdown or state is LandedState.ON_GROUND:
        return True
    if state in _AIRBORNE_STATES:
        return False
    return altitude_m < LANDED_ALTITUDE_M


def yaw_agrees(fc_yaw_rad: float, mocap_yaw_rad: float, tolerance_rad: float) -> bool:
    """|ψ_FC − ψ_mocap| (wrapped, so −179° and 179° are 2° apart) < ``tolerance_rad``."""
    return abs(wrap_pi(fc_yaw_rad - mocap_yaw_rad)) < tolerance_rad


def yaw_rad(q_IB: F64) -> float:
    """ψ of the Z-Y-X Euler angles (eq. 1) of ``q_IB`` (w, x, y, z) [rad]."""
    return float(euler_zyx(quat_to_rot(q_IB))[2])


def tilt_rad(q_IB: F64) -> float:
    """Angle [rad] between the body's z axis and NED's z axis: acos(R₃₃)."""
    R = quat_to_rot(q_IB)
    return math.acos(max(-1.0, min(1.0, float(R[2, 2]))))


def gripper_settled(t: float, g: GripperFacts, settle_s: float) -> bool:
    """Commanded closed for more than ``settle_s`` [s] at ``t``: its stall now means something."""
    return bool(g.closed) and math.isfinite(g.closed_since) and t - g.closed_since > settle_s


def fc_link_time(fc: FcSamples) -> float:
    """When the FC was last heard from [s]: HEARTBEAT or attitude, whichever is newer."""
    return newest(fc.heartbeat_t, fc.attitude_t)


# --------------------------------------------------------------------------- the builders
def _altitude_m(x: ObservationInputs) -> float:
    return -float(x.p_b_I[2]) if x.p_b_I is not None else 0.0


def _offboard(x: ObservationInputs) -> bool:
    return x.fc.status is not None and x.fc.status.mode is FlightMode.OFFBOARD


def _landed(x: ObservationInputs) -> bool:
    state = x.fc.status.landed if x.fc.status is not None else LandedState.UNDEFINED
    return landed_guess(state, _altitude_m(x), x.control.touchdown)


def _arm_hw_error(x: ObservationInputs) -> bool:
    return x.arm_state is not None and any(x.arm_state.hardware_errors)


def _battery(x: ObservationInputs) -> float:
    b = x.fc.battery_remaining
    return b if math.isfinite(b) else 1.0


def _tracking_error_m(x: ObservationInputs, tracking_checked: bool) -> float:
    return x.control.tracking_error_m if tracking_checked else 0.0


def health(x: ObservationInputs) -> Health:
    """The failsafe monitor's facts (``bridge.app.failsafe.check``) for this cycle."""
    offboard = _offboard(x)
    seen = (x.seen_offboard or offboard) and not x.handing_over
    pf = phase_facts(x.phase, _landed(x), seen)
    return Health(
        airborne=pf.airborne,
        commanding=pf.commanding,
        fc_link_age_s=age_s(x.t, fc_link_time(x.fc)),
        offboard=offboard,
        mocap_age_s=age_s(x.t, x.vehicle_pose_t),
        target_age_s=age_s(x.t, x.target_pose_t),
        grasping=pf.grasping,
        arm_age_s=age_s(x.t, x.arm_state_t),
        arm_hw_error=_arm_hw_error(x),
        tilt_rad=tilt_rad(x.q_IB) if x.q_IB is not None else 0.0,
        tracking_error_m=_tracking_error_m(x, pf.tracking_checked),
        p_b_I=x.p_b_I if x.p_b_I is not None else np.full(3, math.nan),
        battery_fraction=_battery(x),
    )


def observe(x: ObservationInputs, p: ObservationParams) -> Observation:
    """The mission's :class:`Observation` for this cycle, with the active failsafes."""
    th = p.thresholds
    h = health(x)
    fc = x.fc
    yaw_ok = (
        fc.status is not None
        and fc.q_IB is not None
        and math.isfinite(x.mocap_yaw_rad)
        and yaw_agrees(yaw_rad(fc.q_IB), x.mocap_yaw_rad, p.yaw_agreement_rad)
    )
    c = x.control
    return Observation(
        t=x.t,
        fc_link_ok=fresh(h.fc_link_age_s, th.fc_link_timeout_s),
        armed=bool(fc.status.armed) if fc.status is not None else False,
        offboard=h.offboard,
        landed=_landed(x),
        mocap_ok=fresh(h.mocap_age_s, th.mocap_stale_s),
        target_ok=fresh(h.target_age_s, th.target_lost_s),
        arm_ok=fresh(h.arm_age_s, th.arm_silent_s) and not h.arm_hw_error,
        yaw_agrees=yaw_ok,
        battery_fraction=h.battery_fraction,
        altitude_m=_altitude_m(x),
        at_takeoff_altitude=c.at_takeoff_altitude,
        in_omega=c.in_omega,
        tracking_error_m=h.tracking_error_m,
        arm_at_goal=c.arm_at_goal,
        grasp_aligned=c.grasp_aligned,
        gripper_closed_on_object=(
            gripper_settled(x.t, x.gripper, p.grasp_settle_s) and x.gripper.grasp_detected
        ),
        failsafes=check(h, th),
    )
