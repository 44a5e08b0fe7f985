"""Navigator (PX4 navigator + the auto flight tasks): the position setpoints of the AUTO modes
and of position hold — takeoff, hold (loiter/POSCTL with centred sticks), land, return.

Pure logic over the estimate it is given; the FC runs the position controller on what
:meth:`Navigator.setpoint` returns. OFFBOARD is not the navigator's (see :mod:`sim.fc.offboard`).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from bridge.types import F64, FlightMode, LandedState

TAKEOFF_REACHED_M = 0.15  # |z − z_takeoff| that completes AUTO_TAKEOFF
RTL_OVER_HOME_M = 0.2  # horizontal distance to home ...
RTL_STOPPED_MPS = 0.2  # ... and speed below which RTL starts its descent
IDLE_ON_GROUND_FRAC = 0.5  # of hover: armed on the ground in hold below this stays idle
DESCEND_FRAC = 0.85  # of hover: open-loop descent without position


class RtlPhase(enum.StrEnum):
    RETURN = "return"  # fly to above home at the current altitude
    LAND = "land"  # descend over home at MPC_LAND_SPEED


@dataclass(frozen=True, slots=True)
class PositionSetpoint:
    """For the position controller: ``p_I`` [m] NED (NaN components are velocity-controlled),
    velocity feed-forward ``v_I`` [m/s] NED, ``yaw`` [rad]."""

    p_I: F64
    v_I: F64
    yaw: float


@dataclass(frozen=True, slots=True)
class LevelSetpoint:
    """Level attitude at ``yaw`` [rad] with the thrust vector (0, 0, −``thrust``) (normalised);
    ``zero_thrust``: keep the attitude but command no thrust (idle)."""

    thrust: float
    yaw: float
    zero_thrust: bool = False


Setpoint = PositionSetpoint | LevelSetpoint


def land_setpoint(xy_I: F64, yaw: float, land_speed_mps: float) -> PositionSetpoint:
    """Descend at ``land_speed_mps`` over the horizontal position ``xy_I`` [m] NED."""
    return PositionSetpoint(
        np.array([xy_I[0], xy_I[1], math.nan]), np.array([0.0, 0.0, land_speed_mps]), yaw
    )


class Navigator:
    """Setpoints of the AUTO modes and of position hold, with the state they keep."""

    def __init__(self) -> None:
        self.hold_sp: F64 | None = None  # [m] NED hold / land position
        self.hold_yaw = 0.0  # [rad]
        self.takeoff_sp: F64 | None = None  # [m] NED
        self.rtl_phase = RtlPhase.RETURN
        self.takeoff_reached = False  # set by setpoint() when AUTO_TAKEOFF is done

    def on_mode_entered(
        self, mode: FlightMode, p_I: F64, yaw: float, home_I: F64 | None, takeoff_alt_m: float
    ) -> None:
        """A mode was entered at estimated position ``p_I`` (NaN without one) and ``yaw``."""
        if mode in (FlightMode.AUTO_LOITER, FlightMode.POSCTL, FlightMode.AUTO_LAND):
            self.hold_sp = p_I
            self.hold_yaw = yaw
        elif mode == FlightMode.AUTO_TAKEOFF:
            home_z = home_I[2] if home_I is not None else p_I[2]
            self.takeoff_sp = np.array([p_I[0], p_I[1], home_z - takeoff_alt_m])
            self.hold_yaw = yaw
        elif mode == FlightMode.AUTO_RTL:
            self.rtl_phase = RtlPhase.RETURN
            self.hold_yaw = yaw

    def on_takeoff_done(self) -> None:
        """Hold where the takeoff ended."""
        assert self.takeoff_sp is not None
        self.hold_sp = self.takeoff_sp.copy()

    def setpoint(
        self,
        mode: FlightMode,
        descend: bool,
        valid: bool,
        p_est: F64,
        v_est: F64,
        hover_thrust: float,
        thrust_cmd: float,
        landed: LandedState,
        home_I: F64 | None,
        land_speed_mps: float,
    ) -> Setpoint:
        """The setpoint of ``mode`` (any mode but OFFBOARD) from the estimate ``p_est`` /
        ``v_est`` [m, m/s] NED (``valid``: the estimate may be used); ``descend``: the
        position-loss descent of the commander's failsafe."""
        self.takeoff_reached = False
        ht = hover_thrust
        on_ground = landed == LandedState.ON_GROUND
        if mode == FlightMode.AUTO_LAND or descend:
            if valid and not descend:
                hs = self.hold_sp if self.hold_sp is not None else p_est
                return land_setpoint(hs, self.hold_yaw, land_speed_mps)
            return LevelSetpoint(DESCEND_FRAC * ht, self.hold_yaw)
        if mode == FlightMode.AUTO_TAKEOFF and valid and self.takeoff_sp is not None:
            sp = PositionSetpoint(self.takeoff_sp, np.zeros(3), self.hold_yaw)
            self.takeoff_reached = abs(p_est[2] - self.takeoff_sp[2]) < TAKEOFF_REACHED_M
            return sp
        if mode == FlightMode.AUTO_RTL and valid:
            home = home_I if home_I is not None else p_est
            if self.rtl_phase == RtlPhase.LAND:
                return land_setpoint(home, self.hold_yaw, land_speed_mps)
            z = p_est[2] if not on_ground else home[2]
            sp = PositionSetpoint(np.array([home[0], home[1], z]), np.zeros(3), self.hold_yaw)
            near = float(np.hypot(*(p_est[:2] - home[:2]))) < RTL_OVER_HOME_M
            if near and float(np.linalg.norm(v_est[:2])) < RTL_STOPPED_MPS:
                self.rtl_phase = RtlPhase.LAND  # over home and (nearly) stopped, as PX4's RTL
            return sp
        if valid and self.hold_sp is not None and np.all(np.isfinite(self.hold_sp)):
            # AUTO.LOITER / POSCTL with centred sticks.
            if on_ground and thrust_cmd < IDLE_ON_GROUND_FRAC * ht:
                # Armed on the ground in hold: idle (PX4 spools up only on takeoff).
                self.hold_sp = p_est.copy()
                return LevelSetpoint(1e-3, self.hold_yaw, zero_thrust=True)
            return PositionSetpoint(self.hold_sp, np.zeros(3), self.hold_yaw)
        if valid and self.hold_sp is not None:
            self.hold_sp = p_est.copy()
        return LevelSetpoint(DESCEND_FRAC * ht, self.hold_yaw, zero_thrust=on_ground)
