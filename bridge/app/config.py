"""Service configuration: TOML, validated on load, every error names the bad key.

The schema is a tree of frozen dataclasses; :func:`load` walks the TOML table against it, rejects
unknown keys, wrong types and out-of-range values with :class:`~bridge.errors.ConfigError`
(``"control.pos_kp: must be > 0, got -1"``). Defaults are the nominal SITL values; hardware
configs (``deploy/nuc.toml``) override what differs. Angles in config are degrees where the key
says ``_deg``; everything else SI.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar, get_type_hints

from bridge.errors import ConfigError

T = TypeVar("T")


def _positive(x: float) -> bool:
    return x > 0


@dataclass(frozen=True)
class VehicleConfig:
    backend: str = "pymavlink"  # "pymavlink" | "mavsdk"
    url: str = "udpin:127.0.0.1:14540"
    baud: int = 921600
    setpoint_rate_hz: float = 100.0
    vision_rate_hz: float = 30.0
    heartbeat_timeout_s: float = 2.5  # PX4 beats at 1 Hz: one lost heartbeat is not a dead link
    signing_key_hex: str = ""
    # Normalised hover thrust first guess (PX4 MPC_THR_HOVER); the estimator refines it online.
    hover_thrust: float = 0.37


@dataclass(frozen=True)
class ArmConfig:
    backend: str = "dynamixel"  # "dynamixel" | "can"
    port: str = "/dev/ttyUSB0"
    baud: int = 4_000_000
    joint_ids: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7)
    gripper_id: int = 8
    directions: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    zero_offsets_rad: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    watchdog_ms: int = 100
    rate_hz: float = 100.0
    can_channel: str = "aerograsp"
    can_interface: str = "virtual"


@dataclass(frozen=True)
class MocapConfig:
    backend: str = "zenoh"
    mode: str = "peer"  # "peer" | "client"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    vehicle_body: str = "hex"
    target_body: str = "target"
    up_axis: str = "y"  # Motive default is Y-up
    yaw_offset_deg: float = 0.0  # Motive ground-plane x axis → north
    vehicle_pivot_B: tuple[float, float, float] = (0.0, 0.0, 0.0)  # pivot → O, in Σ_B [m]
    target_pivot_T: tuple[float, float, float] = (0.0, 0.0, 0.0)  # pivot → T, in Σ_T [m]


@dataclass(frozen=True)
class ControlConfig:
    pos_kp: tuple[float, float, float] = (1.0, 1.0, 1.2)
    vel_kp: tuple[float, float, float] = (3.0, 3.0, 4.0)
    vel_ki: tuple[float, float, float] = (0.4, 0.4, 1.0)
    vel_kd: tuple[float, float, float] = (0.2, 0.2, 0.0)
    max_tilt_deg: float = 30.0
    max_speed_mps: float = 2.0
    compensation: bool = True  # ΔF/ΔM (the paper's experiment A compares on/off)
    # [deg/s] limit of ψ̇_d: the FC's own yaw-rate limit, PX4 MC_YAWRATE_MAX default (sim/fc too).
    yaw_rate_max_deg_s: float = 200.0
    # [deg/s²] limit of ψ̈_d, (0, 360]: half the yaw torque authority over the yaw inertia.
    # Authority k_m·n·min(T_h, T_max − T_h) = 0.01 m · 6 · 7.35 N = 0.44 N m at 4.5 kg
    # (bridge.core.params.HexParams, PARAMS.md), I_zz = 0.28 kg m² with the arm reaching
    # (ArmModel.inertia_O): 1.58 rad/s² = 90 °/s²; half stays for disturbances and the mixer's
    # roll/pitch priority (tests/test_control_stack.py derives it).
    yaw_accel_max_deg_s2: float = 45.0
    # [s] lead of the target-acceleration feed-forward, [0, 0.5]: the vehicle's acceleration
    # follows the attitude setpoint after the transport (half the 100 Hz setpoint period, ~5 ms)
    # and the FC's attitude response 1/MC_ROLL_P = 0.25 s (sim/fc and PX4 MC_ROLL_P 4.0).
    # Measured trade-off (SITL, seed 1): on sustained turns it pays (circle 1.0 m/s: EE error at
    # the grasp 2.5 mm vs 14 mm with 0.01 s); on the figure-eight's short tight turns the
    # constant-turn-rate prediction over-rotates a_t (0.7 m/s: in Ω 55 % of the time vs 100 %
    # with 0.01 s, yet grasped, 9 mm vs 17 mm).
    accel_ff_lead_s: float = 0.26
    # Inside Ω, hold the middle of Ω behind the target along the yaw at entry into Ω
    # (pathgen.station_point) instead of the current position (eq. (15) as printed): position
    # feedback keeps the vehicle in Ω with the target ahead at the arm's ready point, so neither
    # the relative drift nor the yaw has to keep up with the bearing (measured in the SITL on the
    # figure-eight at 1.0 m/s; the commit message has the numbers).
    follow_station: bool = True
    # [Hz] low-pass of the vehicle-attitude part of the arm's target view, (0, 50]: the arm
    # must not chase the vehicle's own attitude motion (recoil loop through eq. (5), ~1.3 Hz in the
    # SITL); the translational part is compensated for the filter's lag.
    arm_view_cutoff_hz: float = 1.0
    # [s] lead of the arm's target view, [0, 0.2]: one arm cycle (10 ms at 100 Hz) plus the
    # servo's velocity response (tau 10 ms, sim/servos/servo.py; a Dynamixel's profile is faster).
    arm_lead_s: float = 0.02


@dataclass(frozen=True)
class SafeSpaceConfig:
    """Ω of eqs. (10)–(11): shell l_min…l_max around T, cone β_min…β_max from the upward vertical."""

    # Defaults keep the whole of Ω inside the arm's side-grasp workspace (bridge.core.arm_control
    # .ArmTaskController.reachable: wrist centre 0.03–0.38 m from the shoulder, 0.12 m below O):
    # target 0.14–0.28 m ahead of and 0.35–0.49 m below O.
    l_min_m: float = 0.42
    l_max_m: float = 0.52
    beta_min_deg: float = 20.0
    beta_max_deg: float = 33.0
    # Ω membership with hysteresis [m] (signed distance to Ω's boundary): in once within
    # enter_tolerance_m of Ω, out once more than exit_tolerance_m outside. The exit tolerance is
    # the arm's reach margin (ArmTaskController.reachable, 0.03 m) plus the tracking noise the SITL
    # shows around the boundary at 1 m/s (±0.02 m).
    enter_tolerance_m: float = 0.02
    exit_tolerance_m: float = 0.05


@dataclass(frozen=True)
class MissionConfig:
    takeoff_altitude_m: float = 1.5
    track_settle_s: float = 3.0  # step I: track inside Ω with the arm still
    # The fingers centre the cylinder only if it is within ~15 mm of the gap's middle when they
    # meet it (half of (open gap − diameter) minus what the cylinder moves while they close);
    # with 30 mm, 2 of 3 closings on the SITL figure-eight met nothing and had to be retried.
    capture_tolerance_m: float = 0.015
    capture_dwell_s: float = 0.3
    pull_out_s: float = 1.5
    retreat_climb_m: float = 0.6
    reach_timeout_s: float = 15.0
    # A stay in Ω counts as unbroken across exits shorter than this [s] (noise at the boundary).
    omega_exit_grace_s: float = 0.3
    # `track` without settling this long [s] → re-approach, then abort ("cannot follow").
    track_timeout_s: float = 30.0
    max_track_attempts: int = 2
    gripper_open_m: float = 0.12
    yaw_agreement_deg: float = 10.0  # preflight: FC heading vs mocap yaw
    min_battery_fraction: float = 0.3


@dataclass(frozen=True)
class FailsafeConfig:
    mocap_stale_s: float = 0.1
    fc_link_timeout_s: float = 1.5
    arm_silent_s: float = 0.2
    target_lost_s: float = 0.5
    geofence_min_I: tuple[float, float, float] = (-6.0, -6.0, -4.0)  # NED box [m]
    geofence_max_I: tuple[float, float, float] = (6.0, 6.0, 0.5)
    max_tilt_deg: float = 45.0
    max_tracking_error_m: float = 1.5
    low_battery_fraction: float = 0.2
    descent_rate_mps: float = 0.4  # the level thrust-ramp descent when mocap is lost


@dataclass(frozen=True)
class TelemetryConfig:
    key_prefix: str = "aerograsp/telemetry"
    command_key: str = "aerograsp/cmd"
    rate_hz: float = 20.0
    log_dir: str = "runs"


@dataclass(frozen=True)
class Config:
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    arm: ArmConfig = field(default_factory=ArmConfig)
    mocap: MocapConfig = field(default_factory=MocapConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    safe_space: SafeSpaceConfig = field(default_factory=SafeSpaceConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)


# Checks beyond types: key path → (predicate, message).
_CHECKS: dict[str, tuple[typing.Callable[[Any], bool], str]] = {
    "vehicle.backend": (lambda v: v in ("pymavlink", "mavsdk"), "must be 'pymavlink' or 'mavsdk'"),
    "vehicle.setpoint_rate_hz": (lambda v: 10 <= v <= 1000, "must be in [10, 1000]"),
    "vehicle.vision_rate_hz": (lambda v: 1 <= v <= 100, "must be in [1, 100] (30–50 Hz advised)"),
    "vehicle.hover_thrust": (lambda v: 0.05 <= v <= 0.9, "must be in [0.05, 0.9]"),
    "vehicle.heartbeat_timeout_s": (_positive, "must be > 0"),
    "arm.backend": (lambda v: v in ("dynamixel", "can"), "must be 'dynamixel' or 'can'"),
    "arm.joint_ids": (lambda v: len(v) == 7 and len(set(v)) == 7, "must be 7 distinct ids"),
    "arm.directions": (
        lambda v: len(v) == 7 and all(d in (-1.0, 1.0) for d in v),
        "must be 7 values of +1 or -1",
    ),
    "arm.zero_offsets_rad": (lambda v: len(v) == 7, "must have 7 values"),
    "arm.rate_hz": (lambda v: 10 <= v <= 1000, "must be in [10, 1000]"),
    "mocap.mode": (lambda v: v in ("peer", "client"), "must be 'peer' or 'client'"),
    "mocap.up_axis": (lambda v: v in ("y", "z"), "must be 'y' or 'z'"),
    "safe_space.l_min_m": (_positive, "must be > 0"),
    "safe_space.beta_min_deg": (lambda v: 0 <= v < 90, "must be in [0, 90)"),
    "safe_space.beta_max_deg": (lambda v: 0 < v <= 90, "must be in (0, 90]"),
    "control.max_tilt_deg": (lambda v: 0 < v <= 60, "must be in (0, 60]"),
    "control.yaw_rate_max_deg_s": (lambda v: 0 < v <= 400, "must be in (0, 400]"),
    "control.yaw_accel_max_deg_s2": (lambda v: 0 < v <= 360, "must be in (0, 360]"),
    "control.accel_ff_lead_s": (lambda v: 0 <= v <= 0.5, "must be in [0, 0.5]"),
    "control.arm_view_cutoff_hz": (lambda v: 0 < v <= 50, "must be in (0, 50]"),
    "control.arm_lead_s": (lambda v: 0 <= v <= 0.2, "must be in [0, 0.2]"),
    "safe_space.enter_tolerance_m": (lambda v: 0 <= v <= 0.1, "must be in [0, 0.1]"),
    "safe_space.exit_tolerance_m": (lambda v: 0 <= v <= 0.2, "must be in [0, 0.2]"),
    "mission.omega_exit_grace_s": (lambda v: 0 <= v <= 2, "must be in [0, 2]"),
    "mission.track_timeout_s": (lambda v: 5 <= v <= 600, "must be in [5, 600]"),
    "mission.max_track_attempts": (lambda v: 1 <= v <= 10, "must be in [1, 10]"),
    "failsafe.mocap_stale_s": (_positive, "must be > 0"),
    "mission.takeoff_altitude_m": (lambda v: 0.3 <= v <= 10, "must be in [0.3, 10]"),
    "mission.capture_tolerance_m": (_positive, "must be > 0"),
}


def _coerce(path: str, tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: must be a table, got {type(value).__name__}")
        return _build(tp, value, path)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: must be an array, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(f"{path}[{i}]", args[0], v) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}: must have {len(args)} elements, got {len(value)}")
        return tuple(
            _coerce(f"{path}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if origin in (types.UnionType, typing.Union):
        raise ConfigError(f"{path}: unsupported union type in schema")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{path}: must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: must be a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported schema type {tp!r}")


def _build(cls: type[T], table: dict[str, Any], prefix: str = "") -> T:
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(table) - names)
    if unknown:
        where = prefix or "top level"
        raise ConfigError(
            f"{where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(names))})"
        )
    kwargs: dict[str, Any] = {}
    for name, value in table.items():
        path = f"{prefix}.{name}" if prefix else name
        v = _coerce(path, hints[name], value)
        check = _CHECKS.get(path)
        if check is not None and not check[0](v):
            raise ConfigError(f"{path}: {check[1]}, got {v!r}")
        kwargs[name] = v
    return cls(**kwargs)


def _validate_cross(cfg: Config) -> None:
    s = cfg.safe_space
    if not s.l_min_m < s.l_max_m:
        raise ConfigError(f"safe_space.l_max_m: must exceed l_min_m ({s.l_max_m} <= {s.l_min_m})")
    if not s.beta_min_deg < s.beta_max_deg:
        raise ConfigError("safe_space.beta_max_deg: must exceed beta_min_deg")
    if not s.enter_tolerance_m <= s.exit_tolerance_m:
        raise ConfigError("safe_space.exit_tolerance_m: must be >= enter_tolerance_m")
    lo, hi = cfg.failsafe.geofence_min_I, cfg.failsafe.geofence_max_I
    if not all(a < b for a, b in zip(lo, hi, strict=True)):
        raise ConfigError("failsafe.geofence_max_I: every axis must exceed geofence_min_I")


def from_dict(table: dict[str, Any]) -> Config:
    cfg = _build(Config, table)
    _validate_cross(cfg)
    return cfg


def load(path: str | Path) -> Config:
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ConfigError(f"cannot read config {p}: {e.strerror}") from e
    try:
        table = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from e
    try:
        return from_dict(table)
    except ConfigError as e:
        raise ConfigError(f"{p}: {e}") from e


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain dict (tuples as lists) for reports and TOML round trips."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out
