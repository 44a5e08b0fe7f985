"""Escalating failsafes: pure checks with documented thresholds (``FailsafeConfig``).

The monitor turns one snapshot of health facts into a tuple of active :class:`Failsafe` records;
the mission picks the most severe and moves to its safe phase (never to a milder one). Modelled on
MRS UAV System's escalation and Agilicious's Guard: the checks know nothing of how the safe state
is flown.

| kind | threshold (default) | safe phase | why |
|---|---|---|---|
| fc_link_lost | no MAVLink traffic (heartbeat or attitude) for 1.5 s | fc_control | we cannot command; PX4's own offboard-loss failsafe flies |
| left_offboard | FC mode ≠ OFFBOARD while we fly it | fc_control | battery/RC/FC failsafe took over: stop commanding, stow |
| mocap_stale | vehicle pose older than 100 ms | blind_descent | indoors the FC's position *is* mocap: descend level on a thrust ramp, disarm on touchdown |
| tilt | tilt > 45° | abort_land | the attitude loop is failing |
| tracking_error | ‖p_b − p_b,d‖ > 1.5 m | abort_land | position control failing |
| geofence | outside the NED box | abort_land | |
| low_battery | < 20 % | abort_land | |
| arm_fault | servo silent > 200 ms or hardware error | hold | vehicle keeps position, arm stops |
| target_lost | target pose older than 0.5 s while grasping | hold | abort the grasp |
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.app.config import FailsafeConfig
from bridge.app.phases import PHASES, Phase


class FailsafeKind(enum.Enum):
    FC_LINK_LOST = "fc_link_lost"
    LEFT_OFFBOARD = "left_offboard"
    MOCAP_STALE = "mocap_stale"
    TILT = "tilt"
    TRACKING_ERROR = "tracking_error"
    GEOFENCE = "geofence"
    LOW_BATTERY = "low_battery"
    ARM_FAULT = "arm_fault"
    TARGET_LOST = "target_lost"


_ACTION: dict[FailsafeKind, tuple[int, Phase]] = {
    FailsafeKind.FC_LINK_LOST: (9, Phase.FC_CONTROL),
    FailsafeKind.LEFT_OFFBOARD: (8, Phase.FC_CONTROL),
    FailsafeKind.MOCAP_STALE: (7, Phase.BLIND_DESCENT),
    FailsafeKind.TILT: (6, Phase.ABORT_LAND),
    FailsafeKind.TRACKING_ERROR: (5, Phase.ABORT_LAND),
    FailsafeKind.GEOFENCE: (5, Phase.ABORT_LAND),
    FailsafeKind.LOW_BATTERY: (4, Phase.ABORT_LAND),
    FailsafeKind.ARM_FAULT: (2, Phase.HOLD),
    FailsafeKind.TARGET_LOST: (1, Phase.HOLD),
}


@dataclass(frozen=True)
class Failsafe:
    kind: FailsafeKind
    detail: str

    @property
    def severity(self) -> int:
        return _ACTION[self.kind][0]

    def action_phase(self) -> Phase:
        return _ACTION[self.kind][1]


@dataclass(frozen=True)
class Health:
    """Facts for the checks. Ages [s] are NaN when the stream never arrived."""

    airborne: bool
    commanding: bool  # we are flying the vehicle in OFFBOARD (so leaving it is a failsafe)
    fc_link_age_s: float
    offboard: bool
    mocap_age_s: float
    target_age_s: float
    grasping: bool  # REACH/GRASP phases: target loss matters
    arm_age_s: float
    arm_hw_error: bool
    tilt_rad: float
    tracking_error_m: float
    p_b_I: NDArray[np.float64]
    battery_fraction: float


@dataclass(frozen=True)
class FailsafeThresholds:
    """The monitor's thresholds: each field is the ``[failsafe]`` key of the same name
    (``FailsafeConfig``, the one source of the defaults, ranges and units), an angle ``*_rad``
    the key ``*_deg`` in radians. :meth:`from_config` builds it from that list of fields."""

    mocap_stale_s: float
    fc_link_timeout_s: float
    arm_silent_s: float
    target_lost_s: float
    geofence_min_I: tuple[float, float, float]
    geofence_max_I: tuple[float, float, float]
    max_tilt_rad: float
    max_tracking_error_m: float
    low_battery_fraction: float

    @classmethod
    def from_config(cls, fs: FailsafeConfig | None = None) -> FailsafeThresholds:
        """From ``[failsafe]`` (None: its defaults)."""
        fs = FailsafeConfig() if fs is None else fs
        return cls(**{f.name: config_value(fs, f.name) for f in dataclasses.fields(cls)})


def config_value(fs: FailsafeConfig, name: str) -> Any:
    """The value of threshold ``name`` in ``fs``: the key of that name, or for ``X_rad`` the key
    ``X_deg`` converted to radians."""
    if name.endswith("_rad"):
        return math.radians(getattr(fs, name.removesuffix("_rad") + "_deg"))
    return getattr(fs, name)


@dataclass(frozen=True)
class PhaseFacts:
    """The phase-dependent flags of :class:`Health`, from the phase table."""

    airborne: bool  # the airborne checks run
    commanding: bool  # we fly the vehicle in OFFBOARD: losing the link or OFFBOARD is a failsafe
    grasping: bool  # target loss is a failsafe
    tracking_checked: bool  # the tracking error is a failsafe


def phase_facts(phase: Phase, landed: bool, seen_offboard: bool) -> PhaseFacts:
    """What the monitor checks in ``phase``: nothing airborne once the FC reports landed, and the
    link and OFFBOARD checks only after OFFBOARD was first reached."""
    r = PHASES[phase]
    airborne = r.airborne and not landed
    return PhaseFacts(
        airborne=airborne,
        commanding=airborne and seen_offboard,
        grasping=r.grasping,
        tracking_checked=r.tracking_checked,
    )


def _stale(age: float, limit: float) -> bool:
    return not math.isfinite(age) or age > limit


def check(h: Health, th: FailsafeThresholds) -> tuple[Failsafe, ...]:
    out: list[Failsafe] = []
    if h.commanding and _stale(h.fc_link_age_s, th.fc_link_timeout_s):
        out.append(
            Failsafe(FailsafeKind.FC_LINK_LOST, f"nothing from the FC for {h.fc_link_age_s:.2f} s")
        )
    if h.commanding and not h.offboard:
        out.append(Failsafe(FailsafeKind.LEFT_OFFBOARD, "flight controller left OFFBOARD"))
    if h.airborne:
        if _stale(h.mocap_age_s, th.mocap_stale_s):
            out.append(
                Failsafe(FailsafeKind.MOCAP_STALE, f"vehicle pose {h.mocap_age_s * 1e3:.0f} ms old")
            )
        if h.tilt_rad > th.max_tilt_rad:
            out.append(Failsafe(FailsafeKind.TILT, f"tilt {math.degrees(h.tilt_rad):.0f}°"))
        if h.tracking_error_m > th.max_tracking_error_m:
            out.append(
                Failsafe(FailsafeKind.TRACKING_ERROR, f"tracking error {h.tracking_error_m:.2f} m")
            )
        lo, hi = np.asarray(th.geofence_min_I), np.asarray(th.geofence_max_I)
        p = np.asarray(h.p_b_I, dtype=float)
        if np.all(np.isfinite(p)) and (np.any(p < lo) or np.any(p > hi)):
            out.append(
                Failsafe(FailsafeKind.GEOFENCE, f"position {np.round(p, 2).tolist()} outside box")
            )
        if h.battery_fraction < th.low_battery_fraction:
            out.append(Failsafe(FailsafeKind.LOW_BATTERY, f"battery {h.battery_fraction:.0%}"))
        if _stale(h.arm_age_s, th.arm_silent_s) or h.arm_hw_error:
            why = "hardware error" if h.arm_hw_error else f"silent {h.arm_age_s * 1e3:.0f} ms"
            out.append(Failsafe(FailsafeKind.ARM_FAULT, f"arm {why}"))
        if h.grasping and _stale(h.target_age_s, th.target_lost_s):
            out.append(
                Failsafe(FailsafeKind.TARGET_LOST, f"target pose {h.target_age_s:.2f} s old")
            )
    return tuple(out)
