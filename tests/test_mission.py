"""The mission state machine: the normal path, operator commands, failsafe escalation."""

import math

import numpy as np
import pytest

from bridge.app.failsafe import Failsafe, FailsafeKind, FailsafeThresholds, Health, check
from bridge.app.mission import (
    SAFE_PHASES,
    ArmIntent,
    Command,
    Mission,
    MissionParams,
    Observation,
    Phase,
    VehicleIntent,
)

GOOD = dict(fc_link_ok=True, mocap_ok=True, target_ok=True, arm_ok=True, yaw_agrees=True)


def fly_to(m: Mission, phase: Phase, t0: float = 0.0) -> float:
    """Drive a mission along the nominal path until ``phase``; returns the time."""
    t = t0
    m.command(Command.START)
    steps = [
        dict(),  # PREFLIGHT → ARMING
        dict(armed=True, offboard=True),  # → TAKEOFF
        dict(armed=True, offboard=True, landed=False, at_takeoff_altitude=True),  # → APPROACH
        dict(armed=True, offboard=True, landed=False, in_omega=True),  # → TRACK
    ]
    for extra in steps:
        if m.phase is phase:
            return t
        t += 0.01
        m.update(Observation(t=t, **GOOD, **extra))
    while m.phase is Phase.TRACK and m.phase is not phase:
        t += 0.1
        m.update(Observation(t=t, **GOOD, armed=True, offboard=True, landed=False, in_omega=True))
    return t


def test_nominal_path_reaches_done_with_grasp():
    m = Mission(MissionParams(track_settle_s=1.0, pull_out_s=0.5, retreat_s=0.5))
    t = fly_to(m, Phase.REACH)
    assert m.phase is Phase.REACH
    air = dict(**GOOD, armed=True, offboard=True, landed=False, in_omega=True)
    i = m.update(Observation(t=t + 0.1, **air))
    assert i.vehicle is VehicleIntent.FOLLOW and i.arm is ArmIntent.REACH and not i.gripper_closed
    i = m.update(Observation(t=t + 0.2, **air, grasp_aligned=True))
    assert m.phase is Phase.GRASP and i.gripper_closed
    i = m.update(Observation(t=t + 0.3, **air, gripper_closed_on_object=True))
    assert m.phase is Phase.PULL_OUT and i.payload_attached and i.gripper_closed
    for k in range(30):
        i = m.update(Observation(t=t + 0.4 + 0.1 * k, **air, arm_at_goal=True))
    assert m.phase is Phase.LAND and i.gripper_closed and i.arm is ArmIntent.STOW
    i = m.update(Observation(t=t + 10, **GOOD, armed=True, offboard=True, landed=True))
    assert i.request_disarm
    m.update(Observation(t=t + 11, **GOOD, armed=False, landed=True))
    assert m.phase is Phase.DONE and m.outcome == "grasped"
    phases = [tr.dst for tr in m.transitions]
    assert phases[:6] == [
        Phase.PREFLIGHT,
        Phase.ARMING,
        Phase.TAKEOFF,
        Phase.APPROACH,
        Phase.TRACK,
        Phase.REACH,
    ]
    assert all(tr.reason for tr in m.transitions)


def test_track_settle_restarts_when_omega_is_left():
    m = Mission(MissionParams(track_settle_s=1.0))
    t = fly_to(m, Phase.TRACK)
    air = dict(**GOOD, armed=True, offboard=True, landed=False)
    m.update(Observation(t=t + 0.9, **air, in_omega=False))
    m.update(Observation(t=t + 1.5, **air, in_omega=True))
    assert m.phase is Phase.TRACK
    m.update(Observation(t=t + 2.0, **air, in_omega=True))
    assert m.phase is Phase.REACH


def test_preflight_waits_then_fails_with_the_missing_items():
    m = Mission(MissionParams(preflight_timeout_s=1.0))
    m.command(Command.START)
    m.update(
        Observation(
            t=0.0, fc_link_ok=True, mocap_ok=True, target_ok=True, arm_ok=False, yaw_agrees=False
        )
    )
    assert m.phase is Phase.PREFLIGHT
    m.update(Observation(t=2.0, fc_link_ok=True, mocap_ok=True, target_ok=True))
    assert m.phase is Phase.DONE
    assert "arm" in m.outcome and "yaw agreement" in m.outcome


@pytest.mark.parametrize("phase", [Phase.TAKEOFF, Phase.APPROACH, Phase.TRACK, Phase.REACH])
def test_abort_in_air_lands(phase):
    m = Mission(MissionParams(track_settle_s=0.5))
    t = fly_to(m, phase)
    m.command(Command.ABORT)
    i = m.update(Observation(t=t + 0.1, **GOOD, armed=True, offboard=True, landed=False))
    assert m.phase is Phase.ABORT_LAND
    assert i.vehicle is VehicleIntent.LAND and i.arm is ArmIntent.STOW and not i.gripper_closed


def test_abort_on_ground_is_done():
    m = Mission()
    m.command(Command.START)
    m.update(Observation(t=0.0))
    m.command(Command.ABORT)
    m.update(Observation(t=0.1))
    assert m.phase is Phase.DONE and m.outcome.startswith("aborted")


def test_abort_while_arming_is_done_only_once_the_fc_is_seen_disarmed():
    """The arm command may have been taken while its HEARTBEAT is late or the link dropped: an
    abort in ARMING never ends the run on a stale "disarmed" (a live, disarmed FC does end it)."""
    m = Mission()
    t = fly_to(m, Phase.ARMING)
    assert m.phase is Phase.ARMING
    m.command(Command.ABORT)
    lost = dict(GOOD, fc_link_ok=False)
    i = m.update(Observation(t=t + 0.1, **lost, armed=False, landed=True))
    assert m.phase is Phase.ABORT_LAND and not i.request_arm
    for k in range(20):  # link still down: the FC's last word is stale, nothing ends
        m.update(Observation(t=t + 0.2 + 0.1 * k, **lost, armed=False, landed=True))
    assert m.phase is Phase.ABORT_LAND
    i = m.update(Observation(t=t + 3.0, **GOOD, armed=True, landed=True))  # it had armed
    assert m.phase is Phase.ABORT_LAND and i.request_disarm
    m.update(Observation(t=t + 3.5, **GOOD, armed=False, landed=True))
    assert m.phase is Phase.DONE and m.outcome == "aborted: operator (on ground)"


def test_landing_ends_only_on_the_fcs_live_word():
    m = Mission(MissionParams(track_settle_s=0.5))
    t = fly_to(m, Phase.TRACK)
    m.command(Command.ABORT)
    m.update(Observation(t=t + 0.1, **GOOD, armed=True, offboard=True, landed=False))
    assert m.phase is Phase.ABORT_LAND
    m.update(Observation(t=t + 5.0, **dict(GOOD, fc_link_ok=False), armed=False, landed=True))
    assert m.phase is Phase.ABORT_LAND
    m.update(Observation(t=t + 5.1, **GOOD, armed=False, landed=True))
    assert m.phase is Phase.DONE


def test_failsafes_escalate_never_down():
    m = Mission(MissionParams(track_settle_s=0.5))
    t = fly_to(m, Phase.REACH)
    air = dict(**GOOD, armed=True, offboard=True, landed=False)
    m.update(Observation(t=t + 0.1, **air, failsafes=(Failsafe(FailsafeKind.TARGET_LOST, "x"),)))
    assert m.phase is Phase.HOLD
    m.update(Observation(t=t + 0.2, **air, failsafes=(Failsafe(FailsafeKind.MOCAP_STALE, "x"),)))
    assert m.phase is Phase.BLIND_DESCENT
    m.update(Observation(t=t + 0.3, **air, failsafes=(Failsafe(FailsafeKind.ARM_FAULT, "x"),)))
    assert m.phase is Phase.BLIND_DESCENT  # not a milder one
    i = m.update(
        Observation(t=t + 0.4, **air, failsafes=(Failsafe(FailsafeKind.LEFT_OFFBOARD, "x"),))
    )
    assert m.phase is Phase.FC_CONTROL and i.vehicle is VehicleIntent.NONE
    assert m.outcome == "failsafe: left_offboard"
    assert m.phase in SAFE_PHASES


def test_pause_holds_and_resume_continues():
    m = Mission(MissionParams(track_settle_s=0.5))
    t = fly_to(m, Phase.TRACK)
    m.command(Command.PAUSE)
    air = dict(**GOOD, armed=True, offboard=True, landed=False, in_omega=True)
    i = m.update(Observation(t=t + 5, **air))
    assert m.phase is Phase.TRACK and i.vehicle is VehicleIntent.HOLD and i.arm is ArmIntent.HOLD
    m.command(Command.RESUME)
    m.update(Observation(t=t + 6, **air))
    assert m.phase is Phase.REACH


def _health(**kw):
    base = dict(
        airborne=True,
        commanding=True,
        fc_link_age_s=0.1,
        offboard=True,
        mocap_age_s=0.01,
        target_age_s=0.01,
        grasping=False,
        arm_age_s=0.01,
        arm_hw_error=False,
        tilt_rad=0.05,
        tracking_error_m=0.1,
        p_b_I=np.array([0.0, 0.0, -1.5]),
        battery_fraction=0.9,
    )
    base.update(kw)
    return Health(**base)


def test_failsafe_thresholds():
    th = FailsafeThresholds.from_config()
    assert check(_health(), th) == ()
    kinds = lambda h: {f.kind for f in check(h, th)}  # noqa: E731
    assert kinds(_health(mocap_age_s=0.11)) == {FailsafeKind.MOCAP_STALE}
    assert kinds(_health(mocap_age_s=0.09)) == set()
    assert kinds(_health(mocap_age_s=math.nan)) == {FailsafeKind.MOCAP_STALE}
    assert kinds(_health(fc_link_age_s=2.0)) == {FailsafeKind.FC_LINK_LOST}
    assert kinds(_health(offboard=False)) == {FailsafeKind.LEFT_OFFBOARD}
    assert kinds(_health(tilt_rad=math.radians(50))) == {FailsafeKind.TILT}
    assert kinds(_health(p_b_I=np.array([7.0, 0, -1]))) == {FailsafeKind.GEOFENCE}
    assert kinds(_health(battery_fraction=0.1)) == {FailsafeKind.LOW_BATTERY}
    assert kinds(_health(arm_age_s=0.5)) == {FailsafeKind.ARM_FAULT}
    assert kinds(_health(target_age_s=1.0)) == set()  # only matters while grasping
    assert kinds(_health(target_age_s=1.0, grasping=True)) == {FailsafeKind.TARGET_LOST}
    # on the ground nothing but the link checks apply
    assert kinds(_health(airborne=False, commanding=False, mocap_age_s=5.0)) == set()


def test_reach_timeout_retries_once_then_aborts():
    m = Mission(MissionParams(track_settle_s=0.5, reach_timeout_s=2.0, max_reach_attempts=2))
    t = fly_to(m, Phase.REACH)
    air = dict(**GOOD, armed=True, offboard=True, landed=False, in_omega=True)
    m.update(Observation(t=t + 2.5, **air))
    assert m.phase is Phase.TRACK and "retry 2 of 2" in m.transitions[-1].reason
    i = m.update(Observation(t=t + 2.6, **air))
    assert i.arm is ArmIntent.STOW  # back to step I: arm still
    m.update(Observation(t=t + 3.2, **air))
    assert m.phase is Phase.REACH
    m.update(Observation(t=t + 5.5, **air))
    assert m.phase is Phase.ABORT_LAND and m.outcome == "aborted: reach timeout"


# ---------------------------------------------------------------------- the phase table


def test_every_phase_has_a_row_and_the_sets_come_from_it():
    from bridge.app.phases import PHASES

    assert set(PHASES) == set(Phase)
    assert {p for p, r in PHASES.items() if r.safe} == SAFE_PHASES
    # each safe state a failsafe can pick outranks the flying phases
    for k in FailsafeKind:
        dst = Failsafe(k, "").action_phase()
        assert dst in SAFE_PHASES and PHASES[dst].rank > PHASES[Phase.TRACK].rank


def test_experiment_is_airborne():
    from bridge.app.mission import AIRBORNE_PHASES

    assert Phase.EXPERIMENT in AIRBORNE_PHASES


def _dead(pf):
    """Every airborne failsafe condition at once, with the phase's own flags."""
    return _health(
        airborne=pf.airborne,
        commanding=pf.commanding,
        grasping=pf.grasping,
        fc_link_age_s=5.0,
        mocap_age_s=5.0,
        tilt_rad=math.radians(69),
        p_b_I=np.array([20.0, 0.0, -1.0]),
        battery_fraction=0.01,
    )


def test_failsafes_fire_during_the_hover_swing_experiment():
    from bridge.app.failsafe import phase_facts

    pf = phase_facts(Phase.EXPERIMENT, landed=False, seen_offboard=True)
    kinds = {f.kind for f in check(_dead(pf), FailsafeThresholds.from_config())}
    assert {
        FailsafeKind.FC_LINK_LOST,
        FailsafeKind.MOCAP_STALE,
        FailsafeKind.TILT,
        FailsafeKind.GEOFENCE,
        FailsafeKind.LOW_BATTERY,
    } <= kinds
    # and the mission acts on them from EXPERIMENT
    m = Mission(MissionParams(experiment_s=30.0))
    m.command(Command.START)
    t = 0.0
    for extra in (
        dict(),
        dict(armed=True, offboard=True),
        dict(armed=True, offboard=True, landed=False, at_takeoff_altitude=True),
    ):
        t += 0.01
        m.update(Observation(t=t, **GOOD, **extra))
    assert m.phase is Phase.EXPERIMENT
    fs = check(_dead(pf), FailsafeThresholds.from_config())
    m.update(Observation(t=t + 0.1, **GOOD, armed=True, offboard=True, landed=False, failsafes=fs))
    assert m.phase is Phase.FC_CONTROL


@pytest.mark.parametrize("phase", list(Phase))
def test_airborne_rows_get_every_airborne_failsafe(phase):
    from bridge.app.failsafe import phase_facts
    from bridge.app.phases import PHASES

    th = FailsafeThresholds.from_config()
    kinds = {f.kind for f in check(_dead(phase_facts(phase, False, True)), th)}
    if PHASES[phase].airborne:
        assert FailsafeKind.MOCAP_STALE in kinds and FailsafeKind.FC_LINK_LOST in kinds
    else:
        assert kinds == set()
    # once the FC reports landed nothing airborne is checked
    assert check(_dead(phase_facts(phase, True, True)), th) == ()


def test_track_forgives_short_exits_from_omega():
    m = Mission(MissionParams(track_settle_s=1.0, omega_exit_grace_s=0.3))
    t = fly_to(m, Phase.TRACK)
    air = dict(**GOOD, armed=True, offboard=True, landed=False)
    k = 0
    # in Ω for 0.5 s, out for 0.2 s (shorter than the grace), in again: the stay is unbroken
    for dt, inside in ((0.5, True), (0.2, False), (0.31, True)):
        for _ in range(round(dt / 0.01)):
            k += 1
            m.update(Observation(t=t + 0.01 * k, **air, in_omega=inside))
    assert m.phase is Phase.REACH
    # an exit longer than the grace starts the stay again
    m = Mission(MissionParams(track_settle_s=1.0, omega_exit_grace_s=0.3))
    t = fly_to(m, Phase.TRACK)
    k = 0
    for dt, inside in ((0.5, True), (0.4, False), (0.9, True)):
        for _ in range(round(dt / 0.01)):
            k += 1
            m.update(Observation(t=t + 0.01 * k, **air, in_omega=inside))
    assert m.phase is Phase.TRACK
    for _ in range(15):
        k += 1
        m.update(Observation(t=t + 0.01 * k, **air, in_omega=True))
    assert m.phase is Phase.REACH


def test_track_timeout_retries_then_aborts_cleanly_with_the_reason():
    m = Mission(MissionParams(track_settle_s=3.0, track_timeout_s=10.0, max_track_attempts=2))
    t = fly_to(m, Phase.TRACK)
    air = dict(**GOOD, armed=True, offboard=True, landed=False)
    k = 0

    def run(seconds: float) -> None:
        nonlocal k
        for _ in range(round(seconds / 0.1)):
            k += 1
            # 1.2 s in Ω, 0.8 s out: never the 3 s a reach needs
            m.update(Observation(t=t + 0.1 * k, **air, in_omega=(k % 20) < 12))

    run(10.2)
    back = [tr for tr in m.transitions if tr.dst is Phase.APPROACH and tr.src is Phase.TRACK]
    assert len(back) == 1 and "retry 2 of 2" in back[0].reason
    assert "longest stay in Ω 1.2 s" in back[0].reason  # from the last sample outside
    assert m.phase is Phase.TRACK  # re-entered at once: the settle time starts over
    run(10.2)
    assert m.phase is Phase.ABORT_LAND
    assert m.outcome.startswith("aborted: cannot follow the target in Ω")
    i = m.update(Observation(t=t + 0.1 * k + 0.1, **air))
    assert i.vehicle is VehicleIntent.LAND and i.arm is ArmIntent.STOW


def test_approach_that_never_reaches_omega_aborts_cleanly():
    m = Mission(MissionParams(track_timeout_s=10.0))
    t = fly_to(m, Phase.APPROACH)
    air = dict(**GOOD, armed=True, offboard=True, landed=False, in_omega=False)
    m.update(Observation(t=t + 9.9, **air))
    assert m.phase is Phase.APPROACH
    i = m.update(Observation(t=t + 10.1, **air))
    assert m.phase is Phase.ABORT_LAND and i.vehicle is VehicleIntent.LAND
    assert m.outcome == "aborted: cannot follow the target in Ω (never reached Ω)"
