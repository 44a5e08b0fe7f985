"""The service's lifecycle rules, pure: what a (re)started bridge does with the vehicle it
finds, and the exit code it leaves for systemd. See docs/lifecycle.md.

A bridge that starts or restarts never assumes the vehicle is on the ground. It reads the FC's
armed flag (HEARTBEAT ``base_mode``), landed state (EXTENDED_SYS_STATE) and, without a landed
state, the mocap height, within ``lifecycle.state_timeout_s``; what it cannot read counts as
airborne. :func:`start_phase` maps that onto the phase the mission starts in; only a vehicle
known to be on the ground and disarmed starts in IDLE, the one phase from which a ``start`` can
lead (through PREFLIGHT) to ARMING.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from bridge.app.phases import Phase
from bridge.core.params import HexParams
from bridge.types import FlightMode, LandedState

#: [m] Margin above the gear height within which the vehicle still counts as landed: mocap
#: noise and a floor that is not quite at the take-off point's height.
LANDED_MARGIN_M = 0.15

#: Height of O above the take-off point [m] below which the vehicle counts as landed when the FC
#: reports no landed state: the gear height (``HexParams.gear_height_m``) + ``LANDED_MARGIN_M``.
LANDED_ALTITUDE_M = HexParams().gear_height_m + LANDED_MARGIN_M

#: FC modes an adopted vehicle is taken over from (OFFBOARD after our stream stopped, Hold after
#: PX4's offboard-loss failsafe). Any other mode is flown by the FC or a pilot: left to them.
TAKEOVER_MODES = frozenset({FlightMode.OFFBOARD, FlightMode.AUTO_LOITER})


class ExitCode(enum.IntEnum):
    """``aerograsp run``'s exit status; ``deploy/aerograsp.service`` restarts on CRASH only."""

    COMPLETED = 0  # the mission ended as planned: landed and disarmed
    CRASH = 1  # an unexpected error (Python's own status for an uncaught exception)
    USAGE = 2  # bad arguments or config (argparse's status too): a restart cannot help
    SAFE_LANDED = 3  # ended in a safe state after a failsafe, an abort or an adoption: landed
    STOPPED = 4  # stopped by a signal, --duration or the operator; an airborne vehicle handed over


@dataclass(frozen=True)
class StartState:
    """What the bridge read of the vehicle at start. ``armed`` None: no HEARTBEAT;
    ``altitude_m`` NaN: no mocap pose [m, above the take-off point, −z NED]."""

    armed: bool | None
    mode: FlightMode = FlightMode.UNKNOWN
    landed: LandedState = LandedState.UNDEFINED
    altitude_m: float = math.nan

    def on_ground(self) -> bool | None:
        """True/False from the FC's landed state, else from the mocap height; None: unknown."""
        if self.landed is LandedState.ON_GROUND:
            return True
        if self.landed in (LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING):
            return False
        if math.isfinite(self.altitude_m):
            return self.altitude_m < LANDED_ALTITUDE_M
        return None

    def describe(self) -> str:
        armed = "no heartbeat" if self.armed is None else ("armed" if self.armed else "disarmed")
        ground = {True: "on the ground", False: "in the air", None: "landed state unknown"}
        alt = f", {self.altitude_m:.2f} m" if math.isfinite(self.altitude_m) else ""
        return f"{armed}, {ground[self.on_ground()]}{alt}, FC in {self.mode.value}"


def start_phase(s: StartState) -> tuple[Phase, str]:
    """The phase a mission starts in, and why. What is not known counts as airborne."""
    ground = s.on_ground()
    what = s.describe()
    if s.armed is False and ground is True:
        return Phase.IDLE, f"start: {what}"
    if s.armed is None or s.armed is False:
        # disarmed (or silent) and not known to be down: nothing to fly, watch until it is
        return Phase.FC_CONTROL, f"start: {what}: taken as airborne, watching until landed"
    if ground is True:
        return Phase.ABORT_LAND, f"start: {what}: adopted, disarming"
    if s.mode in TAKEOVER_MODES:
        return Phase.ADOPT, f"start: {what}: adopted, hold then land"
    return Phase.FC_CONTROL, f"start: {what}: the FC or a pilot flies it, watching until landed"


def exit_code(phase: Phase, outcome: str, stopped: bool) -> ExitCode:
    """The exit status of a run that ended in ``phase`` with ``outcome``; ``stopped``: ended by
    a signal, ``--duration`` or an operator release rather than by the mission."""
    if phase is Phase.DONE and not stopped and not outcome.startswith("released"):
        done_ok = outcome in ("grasped", "experiment complete")
        return ExitCode.COMPLETED if done_ok else ExitCode.SAFE_LANDED
    return ExitCode.STOPPED
