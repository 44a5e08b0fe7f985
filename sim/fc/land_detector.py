"""Land detector (PX4 land_detector, multicopter): ground contact from thrust and motion.

Pure logic: the FC feeds the armed state, the collective thrust, the hover thrust, the
estimated vertical speed and the gyro rate each cycle; the detector keeps the landed state and
the times that the commander's auto-disarm reads (COM_DISARM_LAND, COM_DISARM_PRFLT).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bridge.types import LandedState

TAKEOFF_THRUST_FRAC = 0.75  # of hover thrust: on the ground, more than this for ...
TAKEOFF_TIME_S = 0.3  # ... this long means airborne
LANDING_THRUST_FRAC = 0.8  # of hover: a commanded descent that stalls at less than this ...
IDLE_THRUST_FRAC = 0.3  # ... or, outside landing modes, a nearly idle thrust ...
QUIET_VZ_MPS = 0.25  # ... with no vertical motion [m/s] ...
QUIET_GYRO_RADPS = 0.5  # ... and no rotation [rad/s] ...
LAND_TIME_S = 1.0  # ... for this long means landed


@dataclass(frozen=True, slots=True)
class LandDetectorInput:
    """One cycle's inputs: ``thrust`` and ``hover_thrust`` normalised, ``vz_mps`` the estimated
    vertical speed (NED, 0 without a valid estimate), ``gyro_radps`` the body-rate norm;
    ``landing`` when the mode commands a descent to the ground, ``takeoff`` in AUTO_TAKEOFF."""

    armed: bool
    thrust: float
    hover_thrust: float
    vz_mps: float
    gyro_radps: float
    landing: bool = False
    takeoff: bool = False


@dataclass(frozen=True, slots=True)
class LandDetectorResult:
    """What one update saw: ``on_ground_idle`` — on the ground with no take-off thrust (the
    preflight auto-disarm window); ``stayed_on_ground`` — on the ground before and after;
    ``just_landed`` — the in-air → on-ground transition happened now."""

    on_ground_idle: bool = False
    stayed_on_ground: bool = False
    just_landed: bool = False


class LandDetector:
    """Landed state machine: ON_GROUND → IN_AIR/TAKEOFF/LANDING → ON_GROUND."""

    def __init__(self) -> None:
        self.landed = LandedState.ON_GROUND
        self.t_armed = -math.inf  # [s] world time of the last arming
        self.t_landed_since = -math.inf  # [s] start of the current quiet (or landed) span
        self.was_in_air = False  # airborne since the last arming
        self._t_thrust_high = -math.inf
        # PX4's maybe_landed stage: a landing descent stalled at low thrust (ground contact),
        # before the quiet second that makes it ON_GROUND
        self.ground_contact = False

    def on_arm(self, t: float) -> None:
        """The vehicle was armed at world time ``t`` [s]."""
        self.t_armed = t
        self.t_landed_since = t
        self.was_in_air = False

    def update(self, t: float, i: LandDetectorInput) -> LandDetectorResult:
        """Advance to world time ``t`` [s]."""
        self.ground_contact = False
        if not i.armed:
            self.landed = LandedState.ON_GROUND
            self._t_thrust_high = -math.inf
            return LandDetectorResult()
        idle = False
        if self.landed == LandedState.ON_GROUND:
            # a landing mode on the ground never takes off (PX4 stays landed when Land or the
            # position-loss Descend is engaged on the ground, and auto-disarms), whatever its
            # open-loop descent thrust (DESCEND_FRAC of hover is above the take-off fraction)
            if i.thrust > TAKEOFF_THRUST_FRAC * i.hover_thrust and not i.landing:
                if not math.isfinite(self._t_thrust_high):
                    self._t_thrust_high = t
                if t - self._t_thrust_high > TAKEOFF_TIME_S:
                    self.landed = LandedState.IN_AIR
                    self.was_in_air = True
            else:
                self._t_thrust_high = -math.inf
                idle = True
            if self.landed == LandedState.ON_GROUND:
                return LandDetectorResult(on_ground_idle=idle, stayed_on_ground=True)
        # Landing modes command a descent: ground contact shows as less than ~hover thrust with
        # no vertical motion; elsewhere only a nearly idle thrust counts.
        low = LANDING_THRUST_FRAC if i.landing else IDLE_THRUST_FRAC
        self.ground_contact = (
            i.landing and i.thrust < low * i.hover_thrust and abs(i.vz_mps) < QUIET_VZ_MPS
        )
        quiet = (
            i.thrust < low * i.hover_thrust
            and abs(i.vz_mps) < QUIET_VZ_MPS
            and i.gyro_radps < QUIET_GYRO_RADPS
        )
        if i.landing:
            self.landed = LandedState.LANDING
        elif i.takeoff:
            self.landed = LandedState.TAKEOFF
        else:
            self.landed = LandedState.IN_AIR
        if not quiet:
            self.t_landed_since = math.inf
            return LandDetectorResult()
        if not math.isfinite(self.t_landed_since) or self.t_landed_since < self.t_armed:
            self.t_landed_since = t
        if t - self.t_landed_since > LAND_TIME_S:
            self.landed = LandedState.ON_GROUND
            self.t_landed_since = t
            return LandDetectorResult(just_landed=True)
        return LandDetectorResult()
