"""The observation builder's rules (bridge.app.observation): the landed guess, link and stream
ages, yaw agreement across ±π, tilt, grasp detection and the failsafes they raise."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.app.config import Config
from bridge.app.failsafe import FailsafeKind
from bridge.app.lifecycle import LANDED_ALTITUDE_M
from bridge.app.observation import (
    ControlFacts,
    FcSamples,
    GripperFacts,
    ObservationInputs,
    ObservationParams,
    fresh,
    gripper_settled,
    health,
    landed_guess,
    newest,
    observe,
    tilt_rad,
    yaw_agrees,
)
from bridge.app.phases import Phase
from bridge.core.frames import quat_from_euler_zyx
from bridge.types import ArmState, FlightMode, LandedState, Stamp, VehicleStatus

CFG = Config()
P = ObservationParams.from_config(CFG)
FS = CFG.failsafe
T = 100.0  # [s] the cycle's time on the NUC clock


def _status(landed=LandedState.IN_AIR, armed=True, mode=FlightMode.OFFBOARD) -> VehicleStatus:
    return VehicleStatus(Stamp(0.0, T), armed=armed, mode=mode, landed=landed)


def _arm_state(errors: tuple[int, ...] = ()) -> ArmState:
    z = np.zeros(7)
    return ArmState(Stamp(0.0, T), z, z, z, hardware_errors=errors)


def _flying(**kw) -> ObservationInputs:
    """A healthy cycle in TRACK: in the air at 1.5 m, in OFFBOARD, every stream fresh."""
    base = ObservationInputs(
        t=T,
        phase=Phase.TRACK,
        fc=FcSamples(
            heartbeat_t=T - 0.5,
            attitude_t=T - 0.01,
            q_IB=quat_from_euler_zyx(0, 0, 0.3),
            status=_status(),
            battery_remaining=0.8,
        ),
        p_b_I=np.array([0.0, 0.0, -1.5]),
        q_IB=quat_from_euler_zyx(0.0, 0.0, 0.3),
        vehicle_pose_t=T - 0.005,
        target_pose_t=T - 0.01,
        mocap_yaw_rad=0.3,
        arm_state=_arm_state(),
        arm_state_t=T - 0.01,
        control=ControlFacts(tracking_error_m=0.1, in_omega=True),
        seen_offboard=True,
    )
    return replace(base, **kw)


def _kinds(x: ObservationInputs) -> set[FailsafeKind]:
    return {f.kind for f in observe(x, P).failsafes}


def test_a_healthy_cycle_is_ok_and_raises_nothing():
    o = observe(_flying(), P)
    assert o.fc_link_ok and o.mocap_ok and o.target_ok and o.arm_ok and o.yaw_agrees
    assert o.armed and o.offboard and not o.landed
    assert o.altitude_m == pytest.approx(1.5)  # −z NED
    assert o.battery_fraction == 0.8 and o.tracking_error_m == 0.1 and o.in_omega
    assert o.failsafes == ()


# ------------------------------------------------------------------ landed
@pytest.mark.parametrize(
    ("state", "alt", "touchdown", "landed"),
    [
        (LandedState.ON_GROUND, 2.0, False, True),  # the FC's word beats the height
        (LandedState.IN_AIR, 0.1, False, False),
        (LandedState.TAKEOFF, 0.1, False, False),
        (LandedState.LANDING, 0.1, False, False),
        (LandedState.UNDEFINED, LANDED_ALTITUDE_M - 0.01, False, True),  # no state: the height
        (LandedState.UNDEFINED, LANDED_ALTITUDE_M + 0.01, False, False),
        (LandedState.IN_AIR, 1.0, True, True),  # the stack's touchdown always counts
    ],
)
def test_landed_guess(state, alt, touchdown, landed):
    assert landed_guess(state, alt, touchdown) is landed


def test_landed_from_the_estimate_height_without_a_landed_state():
    low = _flying(
        fc=replace(_flying().fc, status=_status(LandedState.UNDEFINED)),
        p_b_I=np.array([0.0, 0.0, -(LANDED_ALTITUDE_M - 0.05)]),
    )
    assert observe(low, P).landed
    high = replace(low, p_b_I=np.array([0.0, 0.0, -(LANDED_ALTITUDE_M + 0.05)]))
    assert not observe(high, P).landed  # a sign error in −z would call 0.5 m up "landed"
    # no FC status and no estimate at all: on the ground (nothing is flying it)
    assert observe(ObservationInputs(t=T, phase=Phase.IDLE, fc=FcSamples()), P).landed


def test_landed_switches_the_airborne_failsafes_off():
    stale = _flying(vehicle_pose_t=T - 1.0)
    assert FailsafeKind.MOCAP_STALE in _kinds(stale)
    on_ground = replace(stale, fc=replace(stale.fc, status=_status(LandedState.ON_GROUND)))
    assert _kinds(on_ground) == set()


# ------------------------------------------------------------------ ages
def test_ages_and_freshness():
    assert newest(1.0, 2.0) == 2.0 and newest(math.nan, 2.0) == 2.0 and newest(1.0, math.nan) == 1.0
    assert math.isnan(newest(math.nan, math.nan))
    assert fresh(0.09, 0.1) and not fresh(0.11, 0.1) and not fresh(math.nan, 0.1)


def test_the_link_lives_on_attitude_while_heartbeats_are_late():
    fc = replace(_flying().fc, heartbeat_t=T - 10.0, attitude_t=T - 0.02)
    x = _flying(fc=fc)
    assert observe(x, P).fc_link_ok and FailsafeKind.FC_LINK_LOST not in _kinds(x)
    assert health(x).fc_link_age_s == pytest.approx(0.02)


@pytest.mark.parametrize("which", ["heartbeat", "attitude"])
def test_fc_link_lost_after_the_timeout_of_the_newest_stream(which):
    lim = FS.fc_link_timeout_s
    old = T - 100.0

    def fc(age: float) -> FcSamples:
        hb, att = (T - age, old) if which == "heartbeat" else (old, T - age)
        return replace(_flying().fc, heartbeat_t=hb, attitude_t=att)

    young, aged = _flying(fc=fc(lim - 0.01)), _flying(fc=fc(lim + 0.01))
    assert observe(young, P).fc_link_ok and FailsafeKind.FC_LINK_LOST not in _kinds(young)
    assert not observe(aged, P).fc_link_ok and FailsafeKind.FC_LINK_LOST in _kinds(aged)
    assert health(aged).fc_link_age_s == pytest.approx(lim + 0.01)


def test_a_never_heard_fc_is_lost_only_once_we_command_it():
    silent = _flying(fc=replace(_flying().fc, heartbeat_t=math.nan, attitude_t=math.nan))
    assert math.isnan(health(silent).fc_link_age_s) and not observe(silent, P).fc_link_ok
    assert FailsafeKind.FC_LINK_LOST in _kinds(silent)
    # before OFFBOARD was ever seen, and while a stop hands the vehicle over, we command nothing
    not_yet = replace(
        silent, seen_offboard=False, fc=replace(silent.fc, status=_status(mode=FlightMode.POSCTL))
    )
    assert FailsafeKind.FC_LINK_LOST not in _kinds(not_yet)
    handing = replace(silent, handing_over=True)
    assert FailsafeKind.FC_LINK_LOST not in _kinds(handing)


def test_offboard_seen_this_cycle_counts_as_commanding():
    x = _flying(
        seen_offboard=False, fc=replace(_flying().fc, heartbeat_t=math.nan, attitude_t=math.nan)
    )
    assert health(x).commanding  # the FC reports OFFBOARD now
    left = replace(x, fc=replace(x.fc, status=_status(mode=FlightMode.AUTO_LOITER)))
    assert not health(left).commanding


@pytest.mark.parametrize(
    ("field", "limit", "kind", "ok_attr"),
    [
        ("vehicle_pose_t", FS.mocap_stale_s, FailsafeKind.MOCAP_STALE, "mocap_ok"),
        ("arm_state_t", FS.arm_silent_s, FailsafeKind.ARM_FAULT, "arm_ok"),
    ],
)
def test_stream_limits(field, limit, kind, ok_attr):
    young = _flying(**{field: T - 0.9 * limit})
    aged = _flying(**{field: T - 1.1 * limit})
    never = _flying(**{field: math.nan})
    assert getattr(observe(young, P), ok_attr) and kind not in _kinds(young)
    for x in (aged, never):
        assert not getattr(observe(x, P), ok_attr) and kind in _kinds(x)


def test_target_lost_only_while_grasping():
    lim = FS.target_lost_s
    aged = _flying(target_pose_t=T - 1.1 * lim)
    assert not observe(aged, P).target_ok
    assert FailsafeKind.TARGET_LOST not in _kinds(aged)  # TRACK: the target may wander off
    assert FailsafeKind.TARGET_LOST in _kinds(replace(aged, phase=Phase.REACH))
    assert FailsafeKind.TARGET_LOST not in _kinds(
        _flying(phase=Phase.REACH, target_pose_t=T - 0.9 * lim)
    )


def test_an_arm_hardware_error_is_a_fault_even_when_fresh():
    x = _flying(arm_state=_arm_state((0, 0, 0x20, 0, 0, 0, 0, 0)))
    assert not observe(x, P).arm_ok and FailsafeKind.ARM_FAULT in _kinds(x)


# ------------------------------------------------------------------ yaw agreement
def _yaw_inputs(fc_yaw: float, mocap_yaw: float) -> ObservationInputs:
    fc = replace(_flying().fc, q_IB=quat_from_euler_zyx(0.0, 0.0, fc_yaw))
    return _flying(fc=fc, mocap_yaw_rad=mocap_yaw)


def test_yaw_agreement_wraps_around_pi():
    d = math.radians
    assert observe(_yaw_inputs(d(179.0), d(-179.0)), P).yaw_agrees  # 2° apart across ±π
    assert not observe(_yaw_inputs(d(170.0), d(-170.0)), P).yaw_agrees  # 20° apart
    assert not observe(_yaw_inputs(d(5.0), d(-6.0)), P).yaw_agrees  # 11° > 10°
    assert observe(_yaw_inputs(d(5.0), d(-4.0)), P).yaw_agrees


@given(
    psi=st.floats(-math.pi, math.pi),
    frac=st.floats(-0.99, 0.99),
    turns=st.integers(-2, 2),
)
def test_yaw_agreement_is_the_wrapped_difference(psi, frac, turns):
    tol = P.yaw_agreement_rad
    other = psi + frac * tol + 2.0 * math.pi * turns
    assert yaw_agrees(psi, other, tol)
    far = psi + math.copysign(tol, frac) * 1.01 + 2.0 * math.pi * turns
    assert not yaw_agrees(psi, far, tol)


def test_no_yaw_agreement_without_the_fcs_status_or_attitude_or_mocap():
    x = _yaw_inputs(0.3, 0.3)
    assert observe(x, P).yaw_agrees
    assert not observe(replace(x, fc=replace(x.fc, status=None)), P).yaw_agrees
    assert not observe(replace(x, fc=replace(x.fc, q_IB=None)), P).yaw_agrees
    assert not observe(replace(x, mocap_yaw_rad=math.nan), P).yaw_agrees


# ------------------------------------------------------------------ tilt, tracking, battery
@given(roll=st.floats(-1.4, 1.4), pitch=st.floats(-1.4, 1.4), yaw=st.floats(-3.1, 3.1))
def test_tilt_is_the_angle_between_body_and_ned_z(roll, pitch, yaw):
    # body z in NED is (cos φ sin θ …, …, cos φ cos θ): the tilt satisfies cos(tilt) = cos φ cos θ
    t = tilt_rad(quat_from_euler_zyx(roll, pitch, yaw))
    assert math.cos(t) == pytest.approx(math.cos(roll) * math.cos(pitch), abs=1e-9)


def test_tilt_failsafe():
    over = math.radians(FS.max_tilt_deg) + 0.02
    assert FailsafeKind.TILT in _kinds(_flying(q_IB=quat_from_euler_zyx(over, 0.0, 0.0)))
    assert FailsafeKind.TILT not in _kinds(_flying(q_IB=quat_from_euler_zyx(over - 0.04, 0, 0)))


def test_tracking_error_counts_only_where_the_phase_checks_it():
    far = ControlFacts(tracking_error_m=FS.max_tracking_error_m + 0.1)
    assert FailsafeKind.TRACKING_ERROR in _kinds(_flying(control=far))
    approach = _flying(control=far, phase=Phase.APPROACH)  # starts far from the setpoint
    assert observe(approach, P).tracking_error_m == 0.0
    assert FailsafeKind.TRACKING_ERROR not in _kinds(approach)


def test_unknown_battery_counts_as_full_and_low_battery_is_a_failsafe():
    unknown = _flying(fc=replace(_flying().fc, battery_remaining=math.nan))
    assert observe(unknown, P).battery_fraction == 1.0
    low = _flying(fc=replace(_flying().fc, battery_remaining=FS.low_battery_fraction - 0.01))
    assert FailsafeKind.LOW_BATTERY in _kinds(low)


# ------------------------------------------------------------------ grasp
def test_grasp_needs_the_gripper_settled_and_the_arms_detection():
    settle = P.grasp_settle_s
    closed = GripperFacts(closed=True, closed_since=T - settle - 0.01, grasp_detected=True)
    assert gripper_settled(T, closed, settle)
    assert observe(_flying(gripper=closed), P).gripper_closed_on_object
    early = replace(closed, closed_since=T - settle + 0.01)  # fingers still travelling
    assert not gripper_settled(T, early, settle)
    assert not observe(_flying(gripper=early), P).gripper_closed_on_object
    nothing = replace(closed, grasp_detected=False)  # closed on air
    assert not observe(_flying(gripper=nothing), P).gripper_closed_on_object
    for g in (
        GripperFacts(),
        replace(closed, closed=False),
        replace(closed, closed_since=math.nan),
    ):
        assert not gripper_settled(T, g, settle)
        assert not observe(_flying(gripper=g), P).gripper_closed_on_object
