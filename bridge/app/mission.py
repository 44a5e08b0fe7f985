"""The mission state machine: explicit phases, explicit reasons, no I/O.

``Mission.update(obs)`` takes one :class:`Observation` (built by the service from the estimator,
the drivers' telemetry and the failsafe monitor) and returns an :class:`Intent` that the service
executes (which setpoint generator flies the vehicle, what the arm does, which FC commands to
send). Every phase change is recorded with its time and reason in :attr:`Mission.transitions`.

Normal path (the paper's steps I–IV, Sec. V-B)::

    IDLE → PREFLIGHT → ARMING → TAKEOFF → APPROACH → TRACK (step I, arm still)
         → REACH (step II: unstow, servo the end effector onto the target)
         → GRASP (close the gripper) → PULL_OUT (step III) → RETREAT (climb)
         → STOW (with payload) → LAND → DONE (disarmed)

Safe states (entered from any phase by a failsafe or an abort; see ``bridge.app.failsafe``):
``ABORT_LAND`` (stow, land on mocap, disarm), ``BLIND_DESCENT`` (mocap lost: stow, level thrust
ramp down, disarm on touchdown), ``HOLD`` (arm fault or target lost: vehicle keeps position, arm
stowed; lands after ``hold_timeout_s``), ``FC_CONTROL`` (the FC left OFFBOARD or the link is lost:
stop commanding, stow, report; ends when the FC reports landed and disarmed, or on the
operator's ``release``), ``DONE``.

Start-up (``bridge.app.lifecycle``): a mission whose vehicle was found armed or airborne starts
with :meth:`Mission.adopt` in ``ADOPT`` (take OFFBOARD, hold ``adopt_hold_s``, then
``ABORT_LAND``; not in OFFBOARD within ``takeover_timeout_s``: the FC is asked to land and the
phase is ``FC_CONTROL``), in ``FC_CONTROL`` or in ``ABORT_LAND``, never in IDLE. A ``start`` is
taken only in IDLE with the vehicle landed and disarmed, and PREFLIGHT requires both: ARMING
(level, zero thrust) is never reached with an airborne vehicle.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from bridge.app.config import LifecycleConfig, MissionConfig
from bridge.app.failsafe import Failsafe
from bridge.app.phases import (
    AIRBORNE_PHASES,
    PHASES,
    SAFE_PHASES,
    ArmIntent,
    Phase,
    VehicleIntent,
    transition_allowed,
)
from bridge.errors import PhaseTransitionError

__all__ = [
    "AIRBORNE_PHASES",
    "PHASES",
    "SAFE_PHASES",
    "ArmIntent",
    "Command",
    "Intent",
    "Mission",
    "MissionParams",
    "Observation",
    "Phase",
    "Refusal",
    "Transition",
    "VehicleIntent",
]


class Command(enum.Enum):
    START = "start"
    PAUSE = "pause"  # hold where you are (vehicle HOLD, arm HOLD)
    RESUME = "resume"
    ABORT = "abort"
    RELEASE = "release"  # FC_CONTROL only: the bridge lets go of the vehicle, the run ends


@dataclass(frozen=True)
class Observation:
    """What the service knows this cycle. Times [s] on the NUC clock."""

    t: float
    fc_link_ok: bool = False
    armed: bool = False
    offboard: bool = False
    landed: bool = True
    mocap_ok: bool = False  # vehicle pose fresh
    target_ok: bool = False  # target pose fresh
    arm_ok: bool = False  # servos present, answering, error-free
    yaw_agrees: bool = False  # FC heading vs mocap yaw (preflight)
    battery_fraction: float = 1.0
    altitude_m: float = 0.0  # height above the take-off point (−z NED) [m]
    at_takeoff_altitude: bool = False
    in_omega: bool = False  # vehicle inside the safe operational space
    tracking_error_m: float = 0.0  # ‖p_b − p_b,d‖
    arm_at_goal: bool = False  # the commanded joint trajectory (stow/ready) has finished
    grasp_aligned: bool = False  # end effector within tolerance of the target for the dwell
    gripper_closed_on_object: bool = False  # opening stalled at the object's width, current high
    failsafes: tuple[Failsafe, ...] = ()


@dataclass(frozen=True)
class Intent:
    phase: Phase
    vehicle: VehicleIntent
    arm: ArmIntent
    gripper_closed: bool = False
    request_arm: bool = False  # service: stream setpoints, arm, then OFFBOARD
    request_disarm: bool = False
    request_offboard: bool = False  # ADOPT: stream setpoints, then OFFBOARD (never arm)
    request_fc_land: bool = False  # FC_CONTROL after a failed takeover: ask the FC to land
    payload_attached: bool = False  # the model (ΔF/ΔM, thrust map) includes the payload


@dataclass
class Transition:
    t: float
    src: Phase
    dst: Phase
    reason: str


@dataclass
class Refusal:
    """An operator command the mission did not take, and why (logged by the service)."""

    t: float
    command: Command
    reason: str


_CFG = MissionConfig()  # the one source of the configurable defaults
_LC = LifecycleConfig()


@dataclass
class MissionParams:
    track_settle_s: float = _CFG.track_settle_s
    omega_exit_grace_s: float = _CFG.omega_exit_grace_s  # exits shorter do not break a stay
    track_timeout_s: float = _CFG.track_timeout_s  # TRACK without settling → re-approach / abort
    max_track_attempts: int = _CFG.max_track_attempts
    reach_timeout_s: float = _CFG.reach_timeout_s
    max_reach_attempts: int = 2
    grasp_close_timeout_s: float = 2.0
    pull_out_s: float = _CFG.pull_out_s
    retreat_s: float = 2.0
    hold_timeout_s: float = 20.0
    arming_timeout_s: float = 10.0
    preflight_timeout_s: float = 30.0
    min_battery_fraction: float = _CFG.min_battery_fraction
    # experiment A (hover-swing): after take-off, hold and swing the arm for this long, then land
    experiment_s: float = 0.0  # 0 = the grasp mission
    needs_target: bool = True  # preflight requires the target's pose
    adopt_hold_s: float = _LC.adopt_hold_s
    takeover_timeout_s: float = _LC.takeover_timeout_s

    @classmethod
    def from_config(cls, mc: MissionConfig, lc: LifecycleConfig | None = None) -> MissionParams:
        lc = lc or LifecycleConfig()
        return cls(
            adopt_hold_s=lc.adopt_hold_s,
            takeover_timeout_s=lc.takeover_timeout_s,
            track_settle_s=mc.track_settle_s,
            omega_exit_grace_s=mc.omega_exit_grace_s,
            track_timeout_s=mc.track_timeout_s,
            max_track_attempts=mc.max_track_attempts,
            reach_timeout_s=mc.reach_timeout_s,
            pull_out_s=mc.pull_out_s,
            min_battery_fraction=mc.min_battery_fraction,
        )


@dataclass
class Mission:
    params: MissionParams = field(default_factory=MissionParams)
    phase: Phase = Phase.IDLE
    transitions: list[Transition] = field(default_factory=list)
    refusals: list[Refusal] = field(default_factory=list)
    _t_enter: float = 0.0
    _pending: list[Command] = field(default_factory=list)
    _paused: bool = False
    _payload: bool = False
    _gripper_closed: bool = False
    _reach_failures: int = 0
    _track_failures: int = 0
    _t_stay: float = math.nan  # start of the current stay in Ω (TRACK)
    _t_out: float = math.nan  # start of the current exit from Ω (TRACK; NaN while inside)
    _t_last_out: float = math.nan  # the last time seen outside Ω
    _best_stay: float = 0.0  # longest stay in Ω in this TRACK [s]
    _t_offboard: float = math.nan  # ADOPT: first seen in OFFBOARD
    _fc_land: bool = False  # FC_CONTROL: the FC is to be asked to land (a takeover failed)
    _adopted: bool = False  # started with the vehicle armed or airborne (``adopt``)
    _seen_offboard: bool = False
    outcome: str = ""  # "grasped", "aborted: ...", "failsafe: ..."

    # -- operator --------------------------------------------------------------------------
    def command(self, cmd: Command) -> None:
        self._pending.append(cmd)

    @property
    def payload_attached(self) -> bool:
        return self._payload

    # -- the machine -----------------------------------------------------------------------
    def adopt(self, t: float, phase: Phase, reason: str) -> None:
        """Start in ``phase`` instead of IDLE: the vehicle was found armed or not known to be on
        the ground (``bridge.app.lifecycle.start_phase``)."""
        if self.phase is not Phase.IDLE:
            raise PhaseTransitionError(f"adopt from {self.phase.value}: only from idle")
        if phase is not Phase.IDLE:
            self._adopted = True
            self.outcome = "adopted: " + reason.removeprefix("start: ")
            self._go(t, phase, reason)

    def hand_over(self, t: float, reason: str) -> None:
        """The service gave the vehicle back to the FC (a stop in the air): FC_CONTROL."""
        if transition_allowed(self.phase, Phase.FC_CONTROL):
            self.outcome = f"stopped: {reason}"
            self._go(t, Phase.FC_CONTROL, reason)

    def _go(self, t: float, dst: Phase, reason: str) -> None:
        if dst is self.phase:
            return
        if not transition_allowed(self.phase, dst):
            raise PhaseTransitionError(
                f"{self.phase.value} → {dst.value} is not in the phase table ({reason})"
            )
        self.transitions.append(Transition(t, self.phase, dst, reason))
        self.phase = dst
        self._t_enter = t
        if dst is Phase.TRACK:
            self._t_stay = self._t_out = math.nan
            self._best_stay = 0.0

    def _omega_stay(self, o: Observation) -> float:
        """Length [s] of the current stay in Ω; an exit shorter than ``omega_exit_grace_s`` does
        not end it (the boundary is crossed back and forth by tracking noise)."""
        grace = self.params.omega_exit_grace_s
        if o.in_omega:
            if not math.isnan(self._t_out) and o.t - self._t_out > grace:
                self._t_stay = self._t_last_out  # back after a real exit: a new stay
            self._t_out = math.nan
            if math.isnan(self._t_stay):
                self._t_stay = o.t
        else:
            if math.isnan(self._t_out):
                self._t_out = o.t
            self._t_last_out = o.t
            if o.t - self._t_out > grace:
                self._t_stay = math.nan
        stay = 0.0 if math.isnan(self._t_stay) else o.t - self._t_stay
        if o.in_omega:
            self._best_stay = max(self._best_stay, stay)
        return stay

    def _in_phase_for(self, t: float) -> float:
        return t - self._t_enter

    def _handle_commands(self, o: Observation) -> None:
        while self._pending:
            cmd = self._pending.pop(0)
            if cmd is Command.START:
                why = self._start_refused(o)
                if why is None:
                    self._go(o.t, Phase.PREFLIGHT, "operator: start")
                else:
                    self.refusals.append(Refusal(o.t, cmd, why))
            elif cmd is Command.RELEASE:
                if self.phase is Phase.FC_CONTROL:
                    air = "" if o.landed and not o.armed else " (in the air)"
                    self.outcome = f"released to the FC{air}: {self.outcome or 'operator'}"
                    self._go(o.t, Phase.DONE, f"operator: release{air}")
                else:
                    self.refusals.append(
                        Refusal(o.t, cmd, f"only in fc_control, not in {self.phase.value}")
                    )
            elif cmd is Command.ABORT:
                row = PHASES[self.phase]
                if row.grounded:
                    self.outcome = self.outcome or "aborted: operator (on ground)"
                    self._go(o.t, Phase.DONE, "operator: abort on the ground")
                elif self.phase is Phase.ARMING and o.landed:
                    # the arm command may have been taken without its HEARTBEAT seen yet (or the
                    # link dropped meanwhile): done only once the FC is seen disarmed
                    self.outcome = self.outcome or "aborted: operator (on ground)"
                    self._go(o.t, Phase.ABORT_LAND, "operator: abort on the ground while arming")
                elif not row.safe:
                    self.outcome = "aborted: operator"
                    self._go(o.t, Phase.ABORT_LAND, "operator: abort")
            elif cmd is Command.PAUSE:
                self._paused = True
            elif cmd is Command.RESUME:
                self._paused = False

    def _start_refused(self, o: Observation) -> str | None:
        if self.phase is not Phase.IDLE:
            return f"not idle but {self.phase.value}"
        if o.armed or not o.landed:
            return "the vehicle is " + ("armed" if o.armed else "not landed")
        return None

    def _handle_failsafes(self, o: Observation) -> None:
        if not o.failsafes:
            return
        worst = max(o.failsafes, key=lambda f: f.severity)
        target = worst.action_phase()
        if self._adopted and not self._seen_offboard:
            # the takeover has not happened: the FC flies the vehicle, and only the FC can land
            # it (a bridge-flown safe phase would stream setpoints nobody follows)
            if PHASES[Phase.FC_CONTROL].rank > PHASES[self.phase].rank:
                self._fc_land = True
                self.outcome = f"failsafe: {worst.kind.value}"
                self._go(
                    o.t,
                    Phase.FC_CONTROL,
                    f"failsafe {worst.kind.value} before the "
                    f"takeover ({worst.detail}): the FC lands it",
                )
            return
        # Never escalate *down*: a BLIND_DESCENT is not replaced by a HOLD, FC_CONTROL by nothing.
        if PHASES[target].rank > PHASES[self.phase].rank:
            self.outcome = f"failsafe: {worst.kind.value}"
            self._go(o.t, target, f"failsafe {worst.kind.value}: {worst.detail}")

    def update(self, o: Observation) -> Intent:
        self._seen_offboard = self._seen_offboard or o.offboard
        self._handle_commands(o)
        self._handle_failsafes(o)
        p = self.phase
        prm = self.params
        dt_phase = self._in_phase_for(o.t)

        if p is Phase.PREFLIGHT:
            missing = [
                name
                for name, ok in (
                    ("fc link", o.fc_link_ok),
                    ("mocap", o.mocap_ok),
                    ("target", o.target_ok or not prm.needs_target),
                    ("arm", o.arm_ok),
                    ("yaw agreement", o.yaw_agrees),
                    ("battery", o.battery_fraction >= prm.min_battery_fraction),
                    ("landed", o.landed),
                    ("disarmed", not o.armed),
                )
                if not ok
            ]
            if not missing:
                self._go(o.t, Phase.ARMING, "preflight passed")
            elif dt_phase > prm.preflight_timeout_s:
                self.outcome = f"aborted: preflight failed ({', '.join(missing)})"
                self._go(o.t, Phase.DONE, self.outcome)
        elif p is Phase.ARMING:
            if not o.landed and not (o.armed and o.offboard):
                # zero thrust is for a vehicle on the ground only: send nothing, the FC holds
                self.outcome = "aborted: the vehicle left the ground while arming"
                self._go(o.t, Phase.FC_CONTROL, self.outcome)
            elif o.armed and o.offboard:
                self._go(o.t, Phase.TAKEOFF, "armed, offboard")
            elif dt_phase > prm.arming_timeout_s:
                # armed without OFFBOARD, or armed unseen: disarmed and seen so before the end
                self.outcome = "aborted: could not arm / enter offboard"
                self._go(o.t, Phase.ABORT_LAND, self.outcome)
        elif p is Phase.TAKEOFF:
            if o.at_takeoff_altitude and prm.experiment_s > 0.0:
                self._go(o.t, Phase.EXPERIMENT, "take-off altitude reached: experiment")
            elif o.at_takeoff_altitude:
                self._go(o.t, Phase.APPROACH, "take-off altitude reached")
        elif p is Phase.EXPERIMENT:
            if dt_phase >= prm.experiment_s:
                self.outcome = self.outcome or "experiment complete"
                self._go(o.t, Phase.LAND, "experiment complete")
        elif p is Phase.APPROACH:
            if o.in_omega:
                self._go(o.t, Phase.TRACK, "inside Ω")
            elif dt_phase > prm.track_timeout_s and not self._paused:
                self.outcome = "aborted: cannot follow the target in Ω (never reached Ω)"
                self._go(o.t, Phase.ABORT_LAND, self.outcome)
        elif p is Phase.TRACK:
            stay = self._omega_stay(o)
            if o.in_omega and stay >= prm.track_settle_s and not self._paused:
                self._go(o.t, Phase.REACH, f"tracked inside Ω for {prm.track_settle_s:.1f} s")
            elif dt_phase > prm.track_timeout_s and not self._paused:
                # the vehicle cannot stay in Ω around this target: say so instead of following
                self._track_failures += 1
                best = f"longest stay in Ω {self._best_stay:.1f} s of {prm.track_settle_s:.1f} s"
                if self._track_failures < prm.max_track_attempts:
                    self._go(
                        o.t,
                        Phase.APPROACH,
                        f"track timeout ({best}): retry "
                        f"{self._track_failures + 1} of {prm.max_track_attempts}",
                    )
                else:
                    self.outcome = f"aborted: cannot follow the target in Ω ({best})"
                    self._go(o.t, Phase.ABORT_LAND, self.outcome)
        elif p is Phase.REACH:
            if o.grasp_aligned and not self._paused:
                self._gripper_closed = True
                self._go(o.t, Phase.GRASP, "end effector within tolerance for the dwell")
            elif dt_phase > prm.reach_timeout_s:
                self._reach_failures += 1
                if self._reach_failures < prm.max_reach_attempts:
                    # stow, settle inside Ω again and retry (the arm re-plans from scratch)
                    self._go(
                        o.t,
                        Phase.TRACK,
                        f"reach timeout: retry {self._reach_failures + 1}"
                        f" of {prm.max_reach_attempts}",
                    )
                else:
                    self.outcome = "aborted: reach timeout"
                    self._go(o.t, Phase.ABORT_LAND, self.outcome)
        elif p is Phase.GRASP:
            if o.gripper_closed_on_object:
                self._payload = True
                self._go(o.t, Phase.PULL_OUT, "gripper closed on the object")
            elif dt_phase > prm.grasp_close_timeout_s:
                # missed: open again and go back to reaching
                self._gripper_closed = False
                self._go(o.t, Phase.REACH, "gripper closed on nothing: retry")
        elif p is Phase.PULL_OUT:
            if dt_phase >= prm.pull_out_s:
                self._go(o.t, Phase.RETREAT, "pulled out")
        elif p is Phase.RETREAT:
            if dt_phase >= prm.retreat_s:
                self._go(o.t, Phase.STOW, "retreated")
        elif p is Phase.STOW:
            if o.arm_at_goal:
                self.outcome = self.outcome or "grasped"
                self._go(o.t, Phase.LAND, "stowed with payload")
        elif PHASES[p].lands:
            # the FC's own word, live: a stale "disarmed" (link lost) ends nothing
            if o.fc_link_ok and o.landed and not o.armed:
                self._go(o.t, Phase.DONE, "landed and disarmed")
        elif p is Phase.HOLD and dt_phase > prm.hold_timeout_s:
            self._go(o.t, Phase.ABORT_LAND, "hold timeout")
        elif p is Phase.ADOPT:
            if o.offboard:
                if math.isnan(self._t_offboard):
                    self._t_offboard = o.t
                if o.t - self._t_offboard >= prm.adopt_hold_s:
                    self._go(
                        o.t,
                        Phase.ABORT_LAND,
                        f"adopted: held {prm.adopt_hold_s:.1f} s in offboard, landing",
                    )
            elif dt_phase > prm.takeover_timeout_s:
                self._fc_land = True
                self._go(
                    o.t,
                    Phase.FC_CONTROL,
                    f"adopted: not in offboard after "
                    f"{prm.takeover_timeout_s:.1f} s, the FC lands it",
                )
        elif p is Phase.FC_CONTROL and o.fc_link_ok and o.landed and not o.armed:
            self._go(o.t, Phase.DONE, "the FC reports landed and disarmed")

        return self._intent(o)

    def _intent(self, o: Observation) -> Intent:
        p = self.phase
        row = PHASES[p]
        V, A = VehicleIntent, ArmIntent
        veh, arm = row.vehicle, row.arm
        if self._paused and row.pausable:
            veh, arm = V.HOLD, A.HOLD
        if not o.arm_ok and arm is not A.LIMP:
            # a faulted arm gets no motion commands; the failsafe monitor decides the vehicle side
            arm = A.HOLD if o.arm_ok else A.LIMP
        # an aborted grasp opens the gripper unless we hold the payload
        closed = self._gripper_closed if (self._payload or p is Phase.GRASP) else False
        if row.keeps_payload and self._payload:
            closed = True
        return Intent(
            phase=p,
            vehicle=veh,
            arm=arm,
            gripper_closed=closed,
            request_arm=p is Phase.ARMING and not (o.armed and o.offboard),
            request_disarm=row.lands and o.landed and o.armed,
            request_offboard=p is Phase.ADOPT and o.armed and not o.offboard,
            request_fc_land=p is Phase.FC_CONTROL and self._fc_land and o.armed,
            payload_attached=self._payload,
        )
