"""The mission's phases and the one table of what each phase means (:data:`PHASES`).

Every question about a phase — does the vehicle fly, do the airborne failsafes run, which
setpoint generator and arm mode does it use, does a failsafe outrank it, is its tracking error
scored in the report, which phases may follow it — is answered by its row here. The mission
(``bridge.app.mission``), the failsafe monitor (``bridge.app.failsafe``), the service and the
report read this table and list no phases of their own; ``tests/test_mission.py`` checks that
every :class:`Phase` has a row, and ``tests/test_lifecycle.py`` walks every transition.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from types import MappingProxyType


class Phase(enum.Enum):
    IDLE = "idle"
    PREFLIGHT = "preflight"
    ARMING = "arming"
    TAKEOFF = "takeoff"
    APPROACH = "approach"
    TRACK = "track"
    REACH = "reach"
    GRASP = "grasp"
    PULL_OUT = "pull_out"
    RETREAT = "retreat"
    STOW = "stow"
    LAND = "land"
    DONE = "done"
    # safe states
    ABORT_LAND = "abort_land"
    BLIND_DESCENT = "blind_descent"
    HOLD = "hold"
    FC_CONTROL = "fc_control"
    # a bridge that (re)starts and finds the vehicle armed in the air: hold, then land
    ADOPT = "adopt"
    # the paper's experiment A (hover while the arm swings), instead of TRACK…STOW
    EXPERIMENT = "experiment"


class VehicleIntent(enum.Enum):
    NONE = "none"  # send nothing (FC in charge, or on the ground disarmed)
    IDLE = "idle"  # on the ground: stream minimum-thrust level setpoints (needed to enter OFFBOARD)
    TAKEOFF = "takeoff"  # climb over the take-off point to the take-off altitude
    HOLD = "hold"  # hold the recorded position
    FOLLOW = "follow"  # path generator: stay in Ω around the target, yaw at the target (eqs. 10–15)
    RETREAT = "retreat"  # climb above the current position
    LAND = "land"  # descend on mocap to touchdown
    BLIND_DESCENT = "blind_descent"  # level attitude, thrust ramp below hover: no position feedback


class ArmIntent(enum.Enum):
    STOW = "stow"  # go to / stay in the stowed pose
    READY = "ready"  # unstow to the ready pose
    REACH = "reach"  # servo the end effector onto the target (eqs. 26–28)
    HOLD = "hold"  # zero joint rates
    LIMP = "limp"  # nothing sent (arm faulted)
    SWING = "swing"  # experiment A: shoulder roll π/4, shoulder pitch swinging (Fig. 6)


# A failsafe never leaves IDLE (nothing started) or DONE (landed and disarmed): they outrank all.
RANK_TERMINAL = 100


@dataclass(frozen=True)
class PhaseRow:
    """What one phase means. Columns:

    - ``airborne``: the bridge flies the vehicle and it may be off the ground, so the airborne
      failsafes (mocap, tilt, geofence, battery, arm, link, OFFBOARD) are checked. False in
      FC_CONTROL: the FC flies and the bridge has nothing left to command.
    - ``safe``: a safe state; an operator abort does not move out of it.
    - ``rank``: failsafe escalation; a failsafe moves the mission only to a phase of higher rank.
    - ``vehicle``, ``arm``: the setpoint generator and the arm mode the control stack runs.
    - ``grounded``: on the ground by construction (an abort ends the mission at once).
    - ``lands``: touchdown ends it: disarm is requested once landed, DONE once disarmed.
    - ``grasping``: losing the target is a failsafe (HOLD).
    - ``tracking_checked``: ‖p_b − p_b,d‖ is a failsafe; not while ramps and the approach
      legitimately start far from the setpoint.
    - ``scored``: the report's tracking-error statistics include this phase.
    - ``pausable``: an operator pause holds vehicle and arm here.
    - ``keeps_payload``: the gripper stays closed on a grasped payload.
    - ``color``: the report's shading of this phase (None: not shaded).
    """

    airborne: bool
    safe: bool
    rank: int
    vehicle: VehicleIntent
    arm: ArmIntent
    grounded: bool = False
    lands: bool = False
    grasping: bool = False
    tracking_checked: bool = False
    scored: bool = False
    pausable: bool = False
    keeps_payload: bool = False
    color: str | None = None


def _row(
    air: int, safe: int, rank: int, veh: VehicleIntent, arm: ArmIntent,
    grounded: int, lands: int, grasping: int, tracked: int, scored: int, pausable: int,
    payload: int, color: str | None,
) -> PhaseRow:  # fmt: skip
    return PhaseRow(
        airborne=bool(air),
        safe=bool(safe),
        rank=rank,
        vehicle=veh,
        arm=arm,
        grounded=bool(grounded),
        lands=bool(lands),
        grasping=bool(grasping),
        tracking_checked=bool(tracked),
        scored=bool(scored),
        pausable=bool(pausable),
        keeps_payload=bool(payload),
        color=color,
    )


_V, _A, _TOP = VehicleIntent, ArmIntent, RANK_TERMINAL

# fmt: off
PHASES: MappingProxyType[Phase, PhaseRow] = MappingProxyType({
    #                    air safe rank vehicle           arm       gnd lands grasp track score pause payload color
    Phase.IDLE:          _row(0, 0, _TOP, _V.NONE,         _A.STOW,  1, 0, 0, 0, 0, 0, 0, None),
    Phase.PREFLIGHT:     _row(0, 0, 0,    _V.NONE,          _A.STOW,  1, 0, 0, 0, 0, 0, 0, None),
    Phase.ARMING:        _row(0, 0, 0,    _V.IDLE,          _A.STOW,  0, 0, 0, 0, 0, 0, 0, None),
    Phase.TAKEOFF:       _row(1, 0, 0,    _V.TAKEOFF,       _A.STOW,  0, 0, 0, 0, 0, 0, 0, "#dddddd"),
    Phase.APPROACH:      _row(1, 0, 0,    _V.FOLLOW,        _A.STOW,  0, 0, 0, 0, 1, 1, 0, "#cce5ff"),
    Phase.TRACK:         _row(1, 0, 0,    _V.FOLLOW,        _A.STOW,  0, 0, 0, 1, 1, 1, 0, "#b3ffb3"),
    Phase.REACH:         _row(1, 0, 0,    _V.FOLLOW,        _A.REACH, 0, 0, 1, 1, 1, 1, 0, "#ffe0b3"),
    Phase.GRASP:         _row(1, 0, 0,    _V.FOLLOW,        _A.REACH, 0, 0, 1, 1, 1, 0, 0, "#ffb3b3"),
    Phase.PULL_OUT:      _row(1, 0, 0,    _V.RETREAT,       _A.HOLD,  0, 0, 0, 1, 1, 0, 1, "#e0b3ff"),
    Phase.RETREAT:       _row(1, 0, 0,    _V.RETREAT,       _A.HOLD,  0, 0, 0, 1, 1, 0, 1, "#ffffb3"),
    Phase.STOW:          _row(1, 0, 0,    _V.HOLD,          _A.STOW,  0, 0, 0, 1, 1, 0, 1, "#eeeeee"),
    Phase.LAND:          _row(1, 0, 0,    _V.LAND,          _A.STOW,  0, 1, 0, 1, 0, 0, 1, "#d9d9d9"),
    Phase.EXPERIMENT:    _row(1, 0, 0,    _V.HOLD,          _A.SWING, 0, 0, 0, 1, 1, 0, 0, "#d0f0f0"),
    Phase.DONE:          _row(0, 1, _TOP, _V.NONE,         _A.STOW,  1, 1, 0, 0, 0, 0, 0, None),
    Phase.HOLD:          _row(1, 1, 1,    _V.HOLD,          _A.STOW,  0, 0, 0, 1, 0, 0, 0, "#ffcc99"),
    Phase.ABORT_LAND:    _row(1, 1, 2,    _V.LAND,          _A.STOW,  0, 1, 0, 1, 0, 0, 0, "#ff9999"),
    Phase.BLIND_DESCENT: _row(1, 1, 3,    _V.BLIND_DESCENT, _A.STOW,  0, 1, 0, 1, 0, 0, 0, "#ff6666"),
    Phase.FC_CONTROL:    _row(0, 1, 4,    _V.NONE,          _A.STOW,  0, 0, 0, 0, 0, 0, 0, "#ff3333"),
    Phase.ADOPT:         _row(1, 1, 1,    _V.HOLD,          _A.STOW,  0, 0, 0, 1, 0, 0, 0, "#ffd699"),
})
# fmt: on

_P = Phase
# The phases each phase may move to by its own logic or an operator command. A failsafe may
# also move any phase to an ESCALATION phase of higher rank (:func:`transition_allowed`).
# IDLE's ADOPT, FC_CONTROL and ABORT_LAND are the start-up adoption of a vehicle found armed or
# airborne (``Mission.adopt``); ARMING is entered only from PREFLIGHT, PREFLIGHT only from IDLE.
# fmt: off
NEXT: MappingProxyType[Phase, frozenset[Phase]] = MappingProxyType({
    _P.IDLE:          frozenset({_P.PREFLIGHT, _P.DONE, _P.ADOPT, _P.FC_CONTROL, _P.ABORT_LAND}),
    _P.PREFLIGHT:     frozenset({_P.ARMING, _P.DONE}),
    _P.ARMING:        frozenset({_P.TAKEOFF, _P.ABORT_LAND, _P.FC_CONTROL}),
    _P.TAKEOFF:       frozenset({_P.APPROACH, _P.EXPERIMENT, _P.ABORT_LAND}),
    _P.EXPERIMENT:    frozenset({_P.LAND, _P.ABORT_LAND}),
    _P.APPROACH:      frozenset({_P.TRACK, _P.ABORT_LAND}),
    _P.TRACK:         frozenset({_P.REACH, _P.APPROACH, _P.ABORT_LAND}),
    _P.REACH:         frozenset({_P.GRASP, _P.TRACK, _P.ABORT_LAND}),
    _P.GRASP:         frozenset({_P.PULL_OUT, _P.REACH, _P.ABORT_LAND}),
    _P.PULL_OUT:      frozenset({_P.RETREAT, _P.ABORT_LAND}),
    _P.RETREAT:       frozenset({_P.STOW, _P.ABORT_LAND}),
    _P.STOW:          frozenset({_P.LAND, _P.ABORT_LAND}),
    _P.LAND:          frozenset({_P.DONE, _P.ABORT_LAND}),
    _P.HOLD:          frozenset({_P.ABORT_LAND}),
    _P.ABORT_LAND:    frozenset({_P.DONE}),
    _P.BLIND_DESCENT: frozenset({_P.DONE}),
    _P.FC_CONTROL:    frozenset({_P.DONE}),
    _P.ADOPT:         frozenset({_P.ABORT_LAND, _P.FC_CONTROL}),
    _P.DONE:          frozenset(),
})
# fmt: on

#: The safe phases a failsafe escalates to (``bridge.app.failsafe``).
ESCALATION = frozenset({Phase.HOLD, Phase.ABORT_LAND, Phase.BLIND_DESCENT, Phase.FC_CONTROL})


def transition_allowed(src: Phase, dst: Phase) -> bool:
    """Whether the mission may move from ``src`` to ``dst``: a listed successor, or a failsafe's
    safe phase that outranks ``src``."""
    return dst in NEXT[src] or (dst in ESCALATION and PHASES[dst].rank > PHASES[src].rank)


def phases_where(column: str) -> frozenset[Phase]:
    """The phases whose boolean ``column`` is set, e.g. ``phases_where("airborne")``."""
    return frozenset(p for p, r in PHASES.items() if getattr(r, column))


SAFE_PHASES = phases_where("safe")
AIRBORNE_PHASES = phases_where("airborne")
