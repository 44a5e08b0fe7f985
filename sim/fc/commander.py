"""Commander (PX4 commander): arming and disarming with their checks, mode switching, the
failsafes (offboard loss, low battery, position loss, RC override) and auto-disarm.

The checks and failsafe choices are pure functions; :class:`Commander` keeps the vehicle state
(armed, mode, RC, battery level, home) and reaches the rest of the FC through
:class:`CommanderHost`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from pymavlink.dialects.v20 import common as M

from bridge.types import F64, FlightMode, LandedState
from drivers.vehicle import px4_modes
from sim.fc.battery import BatteryLevel, battery_level
from sim.fc.land_detector import LandDetector, LandDetectorResult
from sim.fc.offboard import OFFBOARD_SETPOINT_FRESH_S, OffboardSetpoint, SetpointKind

FORCE_MAGIC = 21196.0  # ARM_DISARM param2 that skips the checks (MAVLink)

#: Modes that need a valid local position.
POSITION_MODES = frozenset(
    {FlightMode.POSCTL, FlightMode.AUTO_LOITER, FlightMode.AUTO_TAKEOFF, FlightMode.AUTO_RTL}
)
#: Modes that need the pilot's sticks.
RC_MODES = frozenset({FlightMode.MANUAL, FlightMode.STABILIZED, FlightMode.ALTCTL, FlightMode.ACRO})

BATTERY_TEXT = {
    BatteryLevel.LOW: "Low battery level",
    BatteryLevel.CRITICAL: "Critical battery level",
    BatteryLevel.EMERGENCY: "Emergency battery level",
}


# ------------------------------------------------------------------------------ pure rules


def arming_denial(
    landed: LandedState, level: BatteryLevel, mode: FlightMode, position_valid: bool
) -> str | None:
    """Why PX4's preflight checks refuse to arm (the STATUSTEXT), or None."""
    if landed != LandedState.ON_GROUND:
        return "Arming denied: not landed"
    if level >= BatteryLevel.CRITICAL:
        return "Arming denied: battery critical"
    if mode in POSITION_MODES and not position_valid:
        return "Arming denied: no position estimate"
    return None


def mode_denial(
    mode: FlightMode,
    position_valid: bool,
    rc_active: bool,
    offboard_sp: OffboardSetpoint,
    fct: float,
) -> str | None:
    """Why a switch to ``mode`` is refused (the STATUSTEXT), or None. ``offboard_sp``: the last
    offboard setpoint, ``fct`` the FC time [s]."""
    if mode == FlightMode.OFFBOARD:
        if rc_active:
            return "Offboard denied: RC override active"
        if not offboard_sp.fresh(fct, OFFBOARD_SETPOINT_FRESH_S):
            return "Switching to Offboard is currently not available"
        if offboard_sp.kind == SetpointKind.POSITION and not position_valid:
            return "Offboard denied: no position estimate"
    elif mode in POSITION_MODES:
        if not position_valid:
            return f"Switching to {mode.value} denied: no position"
    elif mode in RC_MODES:
        if not rc_active:
            return f"Switching to {mode.value} denied: no RC"
    elif mode == FlightMode.AUTO_MISSION:
        return "Mission denied: no mission"
    return None


def offboard_loss_mode(act: int, rc_active: bool, armed: bool, landed: LandedState) -> FlightMode:
    """COM_OBL_RC_ACT (0 Position, 1 Altitude, 2 Manual, 3 RTL, 4 Land, 5 Hold) → the mode
    to fall back to; without sticks the RC-based choices hold, and on the ground it is Hold."""
    if not armed or landed == LandedState.ON_GROUND:
        return FlightMode.AUTO_LOITER
    return {
        0: FlightMode.POSCTL if rc_active else FlightMode.AUTO_LOITER,
        1: FlightMode.AUTO_LOITER,
        2: FlightMode.AUTO_LOITER,
        3: FlightMode.AUTO_RTL,
        4: FlightMode.AUTO_LAND,
        5: FlightMode.AUTO_LOITER,
    }.get(act, FlightMode.AUTO_LOITER)


def battery_failsafe_mode(level: BatteryLevel, act: int, flying: bool) -> FlightMode | None:
    """COM_LOW_BAT_ACT (0 warn, 2 land, 3 RTL at critical / land at emergency) at a new
    battery ``level``: the failsafe mode, or None for a warning only."""
    if level <= BatteryLevel.LOW or act == 0 or not flying:
        return None
    if level == BatteryLevel.CRITICAL:
        return FlightMode.AUTO_RTL if act == 3 else FlightMode.AUTO_LAND
    return FlightMode.AUTO_LAND


# ------------------------------------------------------------------------------ state


class CommanderHost(Protocol):
    """What the commander needs of the rest of the FC."""

    t_world: float
    events: list[tuple[float, str]]
    sp: OffboardSetpoint

    def fc_time(self, t_world: float | None = None) -> float: ...

    def position_valid(self) -> bool: ...

    def local_position(self) -> F64 | None: ...

    def yaw(self) -> float: ...

    def statustext(self, text: str, severity: int = ...) -> None: ...

    def on_armed(self) -> None: ...

    def on_mode_entered(self, prev: FlightMode) -> None: ...

    def publish_home(self) -> None: ...


class Commander:
    """Vehicle state and its transitions. ``p`` reads a parameter; the landed state is the
    ``land_detector``'s."""

    def __init__(
        self, host: CommanderHost, p: Callable[[str], float], land_detector: LandDetector
    ) -> None:
        self._host = host
        self._p = p
        self._det = land_detector
        self.armed = False
        self.mode = FlightMode.AUTO_LOITER  # PX4 boots in Hold when no RC
        self.rc_active = False
        self._rc_request: bool | None = None
        self.bat_level = BatteryLevel.OK
        self.descend = False  # position-loss descent (PX4's DESCEND nav state) under AUTO_LAND
        self.home_I: F64 | None = None  # [m] NED, set at arming with a position
        self.home_yaw = 0.0  # [rad]
        self.commands: dict[int, Callable[[list[float]], int]] = {
            M.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            M.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            M.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            M.MAV_CMD_NAV_LAND: self._cmd_mode(FlightMode.AUTO_LAND),
            M.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_mode(FlightMode.AUTO_RTL),
        }

    @property
    def landed(self) -> LandedState:
        return self._det.landed

    # ---------------------------------------------------------------- commands
    def handle_command(self, cmd: int, prm: list[float]) -> int | None:
        """MAV_RESULT of a vehicle command (param1..7 in ``prm``), None if not the commander's."""
        fn = self.commands.get(cmd)
        return None if fn is None else fn(prm)

    def _cmd_arm_disarm(self, prm: list[float]) -> int:
        force = abs(prm[1] - FORCE_MAGIC) < 0.5
        if prm[0] >= 0.5:
            return self.arm(force)
        if self.landed == LandedState.ON_GROUND or force:
            self.disarm("commanded")
            return int(M.MAV_RESULT_ACCEPTED)
        self._host.statustext("Disarming denied: not landed")
        return int(M.MAV_RESULT_DENIED)

    def _cmd_set_mode(self, prm: list[float]) -> int:
        if not (int(prm[0]) & px4_modes.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return int(M.MAV_RESULT_UNSUPPORTED)
        mode = px4_modes.decode_set_mode(prm[1], prm[2])
        return self._result(self.set_mode(mode, "commanded"))

    def _cmd_takeoff(self, prm: list[float]) -> int:
        if not self.armed or not self._host.position_valid():
            why = "disarmed" if not self.armed else "no position"
            self._host.statustext("Takeoff denied: " + why)
            return int(M.MAV_RESULT_DENIED)
        return self._result(self.set_mode(FlightMode.AUTO_TAKEOFF, "commanded"))

    def _cmd_mode(self, mode: FlightMode) -> Callable[[list[float]], int]:
        return lambda prm: self._result(self.set_mode(mode, "commanded"))

    @staticmethod
    def _result(ok: bool) -> int:
        return int(M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_TEMPORARILY_REJECTED)

    # ---------------------------------------------------------------- arming
    def arm(self, force: bool) -> int:
        """Arm (``force`` skips the checks); MAV_RESULT."""
        if self.armed:
            return int(M.MAV_RESULT_ACCEPTED)
        host = self._host
        if not force:
            why = arming_denial(self.landed, self.bat_level, self.mode, host.position_valid())
            if why is not None:
                host.statustext(why)
                return int(M.MAV_RESULT_DENIED)
        self.armed = True
        self._det.on_arm(host.t_world)
        host.on_armed()
        p = host.local_position()
        if p is not None:
            self.home_I = p
            self.home_yaw = host.yaw()
            host.publish_home()
        host.statustext("Armed by external command", M.MAV_SEVERITY_INFO)
        return int(M.MAV_RESULT_ACCEPTED)

    def disarm(self, why: str) -> None:
        if self.armed:
            self.armed = False
            self._host.statustext(f"Disarmed ({why})", M.MAV_SEVERITY_INFO)

    def auto_disarm(self, t: float, res: LandDetectorResult) -> None:
        """COM_DISARM_PRFLT (armed, never took off) and COM_DISARM_LAND (landed) at world time
        ``t`` [s]; a value ≤ 0 turns either off."""
        det = self._det
        prflt, land = self._p("COM_DISARM_PRFLT"), self._p("COM_DISARM_LAND")
        if res.on_ground_idle and not det.was_in_air and t - det.t_armed > prflt > 0:
            self.disarm("auto preflight")
        if res.stayed_on_ground and det.was_in_air and t - det.t_landed_since > land > 0:
            self.disarm("landed")

    # ---------------------------------------------------------------- modes
    def set_mode(self, mode: FlightMode, why: str) -> bool:
        """Mode transition with PX4's checks; returns False (and says why) when refused."""
        if mode == FlightMode.UNKNOWN:
            return False
        host = self._host
        denial = mode_denial(mode, host.position_valid(), self.rc_active, host.sp, host.fc_time())
        if denial is not None:
            host.statustext(denial)
            return False
        prev = self.mode
        self.mode = mode
        self.descend = False
        host.on_mode_entered(prev)
        if prev != mode:
            host.events.append((host.t_world, f"mode {prev.value} -> {mode.value} ({why})"))
        return True

    def failsafe(self, mode: FlightMode, text: str) -> None:
        self._host.statustext(text, M.MAV_SEVERITY_CRITICAL)
        if not self.set_mode(mode, "failsafe"):
            # Without position, PX4 degrades to Land (descend) on attitude + thrust only.
            self.mode = FlightMode.AUTO_LAND
            self.descend = True
            self._host.events.append((self._host.t_world, "descend (no position)"))

    def on_landed(self) -> None:
        """The land detector saw the touchdown."""
        if self.mode in (FlightMode.AUTO_LAND, FlightMode.AUTO_RTL):
            self.descend = False

    # ---------------------------------------------------------------- failsafes
    def rc_override(self, active: bool) -> None:
        """The pilot's mode switch (taken at the next :meth:`update`)."""
        self._rc_request = bool(active)

    def update(self, remaining: float) -> None:
        """One cycle of RC, offboard-loss, battery (``remaining`` charge fraction) and
        position-loss checks."""
        host = self._host
        self._update_rc()
        fct = host.fc_time()
        if self.mode == FlightMode.OFFBOARD and not host.sp.fresh(fct, self._p("COM_OF_LOSS_T")):
            target = offboard_loss_mode(
                int(self._p("COM_OBL_RC_ACT")), self.rc_active, self.armed, self.landed
            )
            self.failsafe(target, "Failsafe activated: no offboard")
        self._update_battery(remaining)
        needs_pos = self.mode in POSITION_MODES or (
            self.mode == FlightMode.OFFBOARD and host.sp.kind == SetpointKind.POSITION
        )
        if self.armed and needs_pos and not host.position_valid():
            self.failsafe(FlightMode.AUTO_LAND, "Failsafe: no local position, descending")
            self.descend = True
        if self.mode == FlightMode.AUTO_LAND and not host.position_valid():
            self.descend = True

    def _update_rc(self) -> None:
        if self._rc_request is None:
            return
        host = self._host
        active, self._rc_request = self._rc_request, None
        if active and not self.rc_active:
            self.rc_active = True
            if self.mode == FlightMode.OFFBOARD:
                host.statustext("RC override: leaving Offboard", M.MAV_SEVERITY_WARNING)
                if not self.set_mode(FlightMode.POSCTL, "rc"):
                    self.failsafe(FlightMode.AUTO_LAND, "RC override without position")
            host.events.append((host.t_world, "rc override on"))
        elif not active:
            self.rc_active = False
            host.events.append((host.t_world, "rc override off"))

    def _update_battery(self, remaining: float) -> None:
        p = self._p
        lvl = battery_level(remaining, p("BAT_LOW_THR"), p("BAT_CRIT_THR"), p("BAT_EMERGEN_THR"))
        if lvl <= self.bat_level:
            return  # PX4 latches the worst level until reboot
        self.bat_level = lvl
        flying = self.armed and self.landed != LandedState.ON_GROUND
        mode = battery_failsafe_mode(lvl, int(p("COM_LOW_BAT_ACT")), flying)
        text = BATTERY_TEXT[lvl]
        if mode is None:
            self._host.statustext(text + ", land soon", M.MAV_SEVERITY_WARNING)
        elif lvl == BatteryLevel.CRITICAL:
            self.failsafe(mode, text + f": failsafe {mode.value}")
        else:
            self.failsafe(mode, text + ": landing")
