"""Typed samples that cross the driver/service seam.

Every sample carries ``stamp``: the time it was *measured* on its source's clock and that time
mapped onto the NUC's monotonic clock (docs/conventions.md, Time and clocks). Vectors name their frame: ``_I`` is
NED inertial, ``_B`` is FRD body. Quaternions are (w, x, y, z); ``q_IB`` rotates Σ_B into Σ_I.
Drivers add fields only in a backward-compatible way (new optional fields with defaults).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Stamp:
    """When a sample was measured: ``t_source`` on the source's clock, ``t_local`` on the NUC's
    monotonic clock (both [s])."""

    t_source: float
    t_local: float


# --- motion capture -------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RigidBodyPose:
    """One mocap rigid body, already converted to NED and moved from its pivot to the body's
    reference point (O for the vehicle, T for the target)."""

    name: str
    stamp: Stamp
    p_I: F64  # [m] NED position
    q_IB: F64  # (w, x, y, z), body (FRD-like) → NED
    tracking_valid: bool = True
    mean_marker_error: float = 0.0  # [m]
    frame_number: int = 0


# --- vehicle (flight controller) --------------------------------------------------------------


class FlightMode(enum.Enum):
    """PX4 main/sub modes the bridge cares about (decoded from HEARTBEAT.custom_mode)."""

    UNKNOWN = "unknown"
    MANUAL = "manual"
    ALTCTL = "altctl"
    POSCTL = "posctl"
    OFFBOARD = "offboard"
    STABILIZED = "stabilized"
    ACRO = "acro"
    AUTO_TAKEOFF = "auto.takeoff"
    AUTO_LOITER = "auto.loiter"
    AUTO_LAND = "auto.land"
    AUTO_RTL = "auto.rtl"
    AUTO_MISSION = "auto.mission"


class LandedState(enum.Enum):
    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass(frozen=True, slots=True)
class VehicleStatus:
    stamp: Stamp
    armed: bool
    mode: FlightMode
    landed: LandedState = LandedState.UNDEFINED
    system_status: int = 0  # MAV_STATE


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    stamp: Stamp
    q_IB: F64  # (w, x, y, z)
    omega_B: F64  # [rad/s] body rates, FRD


@dataclass(frozen=True, slots=True)
class ImuSample:
    stamp: Stamp
    acc_B: F64  # [m/s²] specific force, FRD (≈ (0, 0, -g) at rest level)
    gyro_B: F64  # [rad/s] FRD


@dataclass(frozen=True, slots=True)
class LocalPositionSample:
    """The FC's own estimate (LOCAL_POSITION_NED)."""

    stamp: Stamp
    p_I: F64  # [m] NED
    v_I: F64  # [m/s] NED


@dataclass(frozen=True, slots=True)
class BatterySample:
    stamp: Stamp
    voltage_V: float
    current_A: float
    remaining: float  # [0, 1]; NaN when unknown


class VehicleEventKind(enum.Enum):
    LINK_UP = "link_up"
    LINK_LOST = "link_lost"
    MODE_CHANGED = "mode_changed"
    LEFT_OFFBOARD = "left_offboard"  # the FC left OFFBOARD on its own (failsafe, RC, battery)
    ARMED = "armed"
    DISARMED = "disarmed"
    STATUSTEXT = "statustext"


@dataclass(frozen=True, slots=True)
class VehicleEvent:
    kind: VehicleEventKind
    t_local: float
    detail: str = ""


# --- arm ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ArmState:
    """Joint state of the 7-DoF arm plus gripper, in the model's joint convention (config applies
    direction and zero offsets), SI units."""

    stamp: Stamp
    q: F64  # [rad] (7,)
    dq: F64  # [rad/s] (7,)
    current_A: F64  # [A] (7,)
    gripper_pos: float = 0.0  # [m] opening
    gripper_current_A: float = 0.0
    hardware_errors: tuple[int, ...] = field(default_factory=tuple)  # per servo, 0 = none
