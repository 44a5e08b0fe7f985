"""The lifecycle rules: what a (re)started bridge does with the vehicle it finds, the phase
table's transitions (ARMING is never reached with an airborne or armed vehicle), exit codes."""

from __future__ import annotations

import itertools

import pytest

from bridge.app.failsafe import Failsafe, FailsafeKind
from bridge.app.lifecycle import ExitCode, StartState, exit_code, start_phase
from bridge.app.mission import Command, Mission, MissionParams, Observation, Phase, VehicleIntent
from bridge.app.phases import ESCALATION, NEXT, PHASES, transition_allowed
from bridge.errors import PhaseTransitionError
from bridge.types import FlightMode, LandedState

GOOD = dict(fc_link_ok=True, mocap_ok=True, target_ok=True, arm_ok=True, yaw_agrees=True)
L = LandedState


# ---------------------------------------------------------------------- start-up


@pytest.mark.parametrize(
    ("state", "phase"),
    [
        (StartState(False, FlightMode.AUTO_LOITER, L.ON_GROUND), Phase.IDLE),
        (StartState(False, FlightMode.AUTO_LOITER, L.UNDEFINED, 0.30), Phase.IDLE),
        # the FC's landed state wins over the mocap height
        (StartState(False, FlightMode.AUTO_LOITER, L.IN_AIR, 0.30), Phase.FC_CONTROL),
        # nothing known: airborne
        (StartState(False, FlightMode.AUTO_LOITER, L.UNDEFINED), Phase.FC_CONTROL),
        (StartState(None), Phase.FC_CONTROL),
        (StartState(False, FlightMode.AUTO_LOITER, L.UNDEFINED, 1.2), Phase.FC_CONTROL),
        (StartState(True, FlightMode.OFFBOARD, L.IN_AIR, 0.83), Phase.ADOPT),
        (StartState(True, FlightMode.AUTO_LOITER, L.IN_AIR, 0.83), Phase.ADOPT),
        (StartState(True, FlightMode.AUTO_LOITER, L.UNDEFINED), Phase.ADOPT),
        (StartState(True, FlightMode.AUTO_LAND, L.LANDING, 0.5), Phase.FC_CONTROL),
        (StartState(True, FlightMode.POSCTL, L.IN_AIR, 1.0), Phase.FC_CONTROL),  # a pilot
        (StartState(True, FlightMode.OFFBOARD, L.ON_GROUND, 0.3), Phase.ABORT_LAND),
    ],
)
def test_start_phase_never_assumes_the_ground(state: StartState, phase: Phase) -> None:
    got, why = start_phase(state)
    assert got is phase, why
    assert why.startswith("start: ")
    assert (got is Phase.IDLE) == (state.armed is False and state.on_ground() is True)


def test_adopt_starts_in_the_safe_phase_and_start_is_refused() -> None:
    m = Mission()
    phase, why = start_phase(StartState(True, FlightMode.AUTO_LOITER, L.IN_AIR, 0.8))
    m.adopt(0.0, phase, why)
    assert m.phase is Phase.ADOPT and m.outcome.startswith("adopted: armed, in the air")
    m.command(Command.START)
    air = dict(**GOOD, armed=True, landed=False)
    i = m.update(Observation(t=0.01, **air))
    assert m.phase is Phase.ADOPT and i.vehicle is VehicleIntent.HOLD
    assert i.request_offboard and not i.request_arm
    assert [r.command for r in m.refusals] == [Command.START]
    assert "not idle but adopt" in m.refusals[0].reason
    with pytest.raises(PhaseTransitionError):
        m.adopt(0.02, Phase.ADOPT, "again")


def test_adopted_vehicle_is_held_then_landed_and_disarmed() -> None:
    m = Mission(MissionParams(adopt_hold_s=2.0))
    m.adopt(0.0, Phase.ADOPT, "start: test")
    air = dict(**GOOD, armed=True, landed=False)
    m.update(Observation(t=0.5, **air))  # not yet in OFFBOARD: asks for it
    i = m.update(Observation(t=1.0, **air, offboard=True))
    assert m.phase is Phase.ADOPT and not i.request_offboard
    m.update(Observation(t=2.9, **air, offboard=True))
    assert m.phase is Phase.ADOPT  # the hold counts from OFFBOARD
    i = m.update(Observation(t=3.0, **air, offboard=True))
    assert m.phase is Phase.ABORT_LAND and i.vehicle is VehicleIntent.LAND
    i = m.update(Observation(t=9.0, **GOOD, armed=True, offboard=True, landed=True))
    assert i.request_disarm
    m.update(Observation(t=10.0, **GOOD, armed=False, landed=True))
    assert m.phase is Phase.DONE and m.outcome.startswith("adopted")
    assert Phase.ARMING not in [tr.dst for tr in m.transitions]
    assert exit_code(m.phase, m.outcome, stopped=False) is ExitCode.SAFE_LANDED


def test_takeover_refused_hands_the_landing_to_the_fc() -> None:
    m = Mission(MissionParams(takeover_timeout_s=3.0))
    m.adopt(0.0, Phase.ADOPT, "start: test")
    air = dict(**GOOD, armed=True, landed=False)
    m.update(Observation(t=2.9, **air))
    assert m.phase is Phase.ADOPT
    i = m.update(Observation(t=3.1, **air))
    assert m.phase is Phase.FC_CONTROL and i.request_fc_land and i.vehicle is VehicleIntent.NONE
    m.update(Observation(t=8.0, **GOOD, armed=True, landed=True))
    assert m.phase is Phase.FC_CONTROL  # landed, still armed: PX4 disarms COM_DISARM_LAND later
    m.update(Observation(t=10.0, **GOOD, armed=False, landed=True))
    assert m.phase is Phase.DONE


@pytest.mark.parametrize("kind", list(FailsafeKind))
def test_a_failsafe_before_the_takeover_hands_the_landing_to_the_fc(kind: FailsafeKind) -> None:
    """Before OFFBOARD the FC flies the adopted vehicle: a bridge-flown safe phase (blind
    descent, abort land, hold) would stream setpoints nobody follows."""
    m = Mission()
    m.adopt(0.0, Phase.ADOPT, "start: test")
    air = dict(**GOOD, armed=True, landed=False)
    i = m.update(Observation(t=0.01, **air, failsafes=(Failsafe(kind, "x"),)))
    assert m.phase is Phase.FC_CONTROL and i.request_fc_land, m.transitions
    assert "before the takeover" in m.transitions[-1].reason
    # after the takeover the failsafes escalate as in any flight
    m2 = Mission()
    m2.adopt(0.0, Phase.ADOPT, "start: test")
    m2.update(Observation(t=0.5, **air, offboard=True))
    m2.update(Observation(t=0.6, **air, offboard=True, failsafes=(Failsafe(kind, "x"),)))
    want = Failsafe(kind, "x").action_phase()
    assert m2.phase is (want if PHASES[want].rank > PHASES[Phase.ADOPT].rank else Phase.ADOPT)


def test_fc_control_ends_on_landed_and_disarmed_or_on_release() -> None:
    m = Mission()
    m.adopt(0.0, Phase.FC_CONTROL, "start: test")
    m.command(Command.ABORT)  # not an exit: the FC has the vehicle
    m.update(Observation(t=1.0, **GOOD, armed=True, landed=False))
    assert m.phase is Phase.FC_CONTROL
    m.command(Command.RELEASE)
    m.update(Observation(t=1.1, **GOOD, armed=True, landed=False))
    assert m.phase is Phase.DONE and m.outcome.startswith("released to the FC (in the air)")
    assert exit_code(m.phase, m.outcome, stopped=False) is ExitCode.STOPPED
    m2 = Mission()
    m2.command(Command.RELEASE)  # only in FC_CONTROL
    m2.update(Observation(t=0.0))
    assert m2.phase is Phase.IDLE and m2.refusals[0].command is Command.RELEASE


@pytest.mark.parametrize(
    "obs", [dict(armed=True), dict(landed=False), dict(armed=True, landed=False)]
)
def test_start_refused_and_preflight_waits_unless_landed_and_disarmed(obs: dict) -> None:
    m = Mission()
    m.command(Command.START)
    m.update(Observation(t=0.0, **GOOD, **obs))
    assert m.phase is Phase.IDLE and m.refusals and "the vehicle is" in m.refusals[0].reason
    # a PREFLIGHT that sees the vehicle armed or airborne does not arm it
    m2 = Mission(MissionParams(preflight_timeout_s=1.0))
    m2.command(Command.START)
    m2.update(Observation(t=0.0))  # IDLE → PREFLIGHT (→ would be ARMING with GOOD)
    assert m2.phase is Phase.PREFLIGHT
    m2.update(Observation(t=0.5, **GOOD, **obs))
    assert m2.phase is Phase.PREFLIGHT
    m2.update(Observation(t=2.0, **GOOD, **obs))
    assert m2.phase is Phase.DONE
    assert any(w in m2.outcome for w in ("landed", "disarmed")), m2.outcome


# ---------------------------------------------------------------------- the phase table


def test_every_phase_has_its_transitions_and_arming_has_one_way_in() -> None:
    assert set(NEXT) == set(Phase) == set(PHASES)
    into_arming = {p for p in Phase if transition_allowed(p, Phase.ARMING)}
    assert into_arming == {Phase.PREFLIGHT}
    assert {p for p in Phase if transition_allowed(p, Phase.PREFLIGHT)} == {Phase.IDLE}
    assert not any(transition_allowed(p, Phase.IDLE) for p in Phase)
    assert {Failsafe(k, "").action_phase() for k in FailsafeKind} <= ESCALATION

    # from a phase where the vehicle may be in the air, ARMING is never reachable again
    def reach(src: Phase) -> set[Phase]:
        seen, todo = {src}, [src]
        while todo:
            p = todo.pop()
            for q in Phase:
                if q not in seen and transition_allowed(p, q):
                    seen.add(q)
                    todo.append(q)
        return seen

    for p in Phase:
        if PHASES[p].airborne or PHASES[p].safe:
            assert Phase.ARMING not in reach(p), p


_FAILSAFES: list[tuple[Failsafe, ...]] = [()] + [(Failsafe(k, "test"),) for k in FailsafeKind]
_COMMANDS: list[Command | None] = [None, *Command]


def test_walk_every_transition_never_arms_an_airborne_vehicle() -> None:
    """Every phase × every FC/vehicle state × every failsafe × every operator command, early in
    the phase and after every timeout, two cycles each: each transition taken is in the table
    (``Mission._go`` raises otherwise), and with the vehicle armed or off the ground ARMING is
    never entered and zero thrust (the IDLE intent) never commanded in the air."""
    params = (
        MissionParams(track_settle_s=0.5, adopt_hold_s=0.5),
        MissionParams(track_settle_s=0.5, adopt_hold_s=0.5, experiment_s=5.0),
    )
    taken: set[tuple[Phase, Phase]] = set()
    n = 0
    for prm, src, (armed, landed, offboard, progress), fs, cmd, dt in itertools.product(
        params,
        Phase,
        itertools.product((False, True), repeat=4),
        _FAILSAFES,
        _COMMANDS,
        (0.05, 1000.0),
    ):
        m = Mission(prm)
        m.phase, m._t_enter = src, 0.0
        if cmd is not None:
            m.command(cmd)
        for t in (dt, dt + 1.0):
            o = Observation(
                t=t, **GOOD, armed=armed, landed=landed, offboard=offboard,
                at_takeoff_altitude=progress, in_omega=progress, arm_at_goal=progress,
                grasp_aligned=progress, gripper_closed_on_object=progress, failsafes=fs,
            )  # fmt: skip
            before = m.phase
            i = m.update(o)
            n += 1
            if armed or not landed:
                assert Phase.ARMING not in [tr.dst for tr in m.transitions], (src, o, cmd)
                assert before is Phase.ARMING or not i.request_arm, (src, o, cmd)
            if not landed:
                assert i.vehicle is not VehicleIntent.IDLE, (src, o, cmd, m.phase)
        taken |= {(tr.src, tr.dst) for tr in m.transitions}
    # the walk took every transition of the table, start-up adoption aside
    listed = {(s, d) for s, ds in NEXT.items() for d in ds}
    adoption = {(Phase.IDLE, d) for d in (Phase.ADOPT, Phase.FC_CONTROL, Phase.ABORT_LAND)}
    missing = listed - adoption - taken
    assert not missing, sorted((a.value, b.value) for a, b in missing)
    assert n > 100_000


def test_exit_codes() -> None:
    assert exit_code(Phase.DONE, "grasped", False) is ExitCode.COMPLETED
    assert exit_code(Phase.DONE, "experiment complete", False) is ExitCode.COMPLETED
    assert exit_code(Phase.DONE, "failsafe: mocap_stale", False) is ExitCode.SAFE_LANDED
    assert exit_code(Phase.DONE, "aborted: operator", False) is ExitCode.SAFE_LANDED
    assert exit_code(Phase.TRACK, "stopped: SIGTERM", True) is ExitCode.STOPPED
    assert exit_code(Phase.IDLE, "", True) is ExitCode.STOPPED
    assert {int(c) for c in ExitCode} == {0, 1, 2, 3, 4}


def test_the_systemd_unit_restarts_a_crash_only() -> None:
    from pathlib import Path

    unit = (Path(__file__).resolve().parents[1] / "deploy" / "aerograsp.service").read_text()
    keys: dict[str, str] = {}
    for line in unit.splitlines():
        if "=" in line and not line.lstrip().startswith("#"):
            k, v = line.split("=", 1)
            keys.setdefault(k.strip(), v.strip())
    assert keys["Restart"] == "on-failure"  # a non-zero exit restarts, unless prevented:
    prevent = {int(x) for x in keys["RestartPreventExitStatus"].split()}
    assert prevent == {ExitCode.USAGE, ExitCode.SAFE_LANDED, ExitCode.STOPPED}
    assert ExitCode.CRASH not in prevent and ExitCode.COMPLETED == 0
    assert {int(x) for x in keys["SuccessExitStatus"].split()} == {ExitCode.STOPPED}
