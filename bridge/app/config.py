"""Service configuration: TOML, validated on load, every error names the bad key.

The schema is a tree of frozen dataclasses. Each key is declared once, by :func:`setting`, with
its default, unit, allowed range and the source of both; :func:`load` walks the TOML table against
the schema and rejects unknown keys, wrong types and values outside the declared range with
:class:`~bridge.errors.ConfigError` (``"control.pos_kp[0]: must be in (0, 10], got -1"``). No
other exception escapes :func:`load`, whatever the file holds (``bench/fuzz_config.py``). The
defaults are the nominal SITL values; hardware configs (``deploy/nuc.toml``) override what
differs. Angles in config are degrees where the key says ``_deg``; everything else SI.

``python -m bridge.app.config`` prints the key reference of ``docs/config.md`` from the schema.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar, get_type_hints

from bridge.errors import ConfigError
from drivers.arm.settings import ARM_DEFAULTS
from drivers.mocap.base import MOCAP_STALE_S
from drivers.mocap.gate import GateConfig
from drivers.vehicle.settings import LINK_DEFAULTS

_GATE = GateConfig()  # the mocap backend's plausibility bounds; this config sets them
_LINK = LINK_DEFAULTS  # the vehicle backends' link defaults; this config sets them
_ARM = ARM_DEFAULTS  # the arm backends' defaults; this config sets them

T = TypeVar("T")

MAX_FILE_BYTES = 1 << 20  # a config is a few kB; a larger file is a mistake, not a config


@dataclass(frozen=True)
class Spec:
    """What a key accepts beyond its type. Numeric bounds apply to a number or to each element of
    an array of numbers; ``choices`` and ``text`` to a string or each string of an array."""

    unit: str
    meaning: str
    source: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[Any, ...] | None = None
    length: tuple[int, int] | None = None  # element count of a variable-length array
    text: Callable[[str], str | None] | None = None  # returns what is wrong with a string

    def describe(self) -> str:
        parts = []
        if self.choices is not None:
            parts.append("one of " + ", ".join(_show(c) for c in self.choices))
        if self.lo is not None or self.hi is not None:
            lo = "−∞" if self.lo is None else _num(self.lo)
            hi = "∞" if self.hi is None else _num(self.hi)
            parts.append(f"{'(' if self.lo_open else '['}{lo}, {hi}{')' if self.hi_open else ']'}")
        if self.length is not None:
            a, b = self.length
            parts.append(f"{a}–{b} elements" if a != b else f"{a} elements")
        if self.text is not None and self.text.__doc__:
            parts.append(self.text.__doc__.strip())
        return "; ".join(parts)

    def problem(self, v: Any) -> str | None:
        """What is wrong with the (type-checked) value ``v``, or None."""
        if isinstance(v, tuple):
            if self.length is not None and not self.length[0] <= len(v) <= self.length[1]:
                return f"must have {self.describe_length()}, got {len(v)}"
            for i, x in enumerate(v):
                p = self._scalar(x)
                if p is not None:
                    return f"[{i}]: {p}"
            return None
        return self._scalar(v)

    def describe_length(self) -> str:
        assert self.length is not None
        a, b = self.length
        return f"{a}–{b} elements" if a != b else f"{a} elements"

    def _scalar(self, x: Any) -> str | None:
        if self.choices is not None and x not in self.choices:
            return f"must be one of {', '.join(_show(c) for c in self.choices)}, got {_show(x)}"
        if isinstance(x, int | float) and not isinstance(x, bool):
            bad_lo = self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo)
            bad_hi = self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi)
            if bad_lo or bad_hi:
                lo = "−∞" if self.lo is None else _num(self.lo)
                hi = "∞" if self.hi is None else _num(self.hi)
                rng = f"{'(' if self.lo_open else '['}{lo}, {hi}{')' if self.hi_open else ']'}"
                return f"must be in {rng}, got {_show(x)}"
        if isinstance(x, str) and self.text is not None:
            why = self.text(x)
            if why is not None:
                return f"{why}, got {_show(x)}"
        return None


def setting(
    default: Any,
    unit: str = "",
    meaning: str = "",
    source: str = "",
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    choices: tuple[Any, ...] | None = None,
    length: tuple[int, int] | int | None = None,
    text: Callable[[str], str | None] | None = None,
) -> Any:
    """A config key: its default, unit, meaning, allowed range and where both come from."""
    if isinstance(length, int):
        length = (length, length)
    spec = Spec(
        unit=unit,
        meaning=meaning,
        source=source,
        lo=gt if gt is not None else ge,
        hi=lt if lt is not None else le,
        lo_open=gt is not None,
        hi_open=lt is not None,
        choices=choices,
        length=length,
        text=text,
    )
    return field(default=default, metadata={"spec": spec})


def spec_of(f: dataclasses.Field[Any]) -> Spec | None:
    s = f.metadata.get("spec")
    return s if isinstance(s, Spec) else None


# -- string checks ---------------------------------------------------------------------------


def _nonempty(s: str) -> str | None:
    """non-empty, printable, ≤ 256 characters"""
    if not s or len(s) > 256 or not s.isprintable():
        return "must be a non-empty printable string of at most 256 characters"
    return None


def _path(s: str) -> str | None:
    """a file system path"""
    if _nonempty(s) is not None or "\0" in s:
        return "must be a non-empty path of at most 256 characters"
    return None


def _path_or_empty(s: str) -> str | None:
    """a file system path, or empty for none"""
    return None if s == "" else _path(s)


_KEY_CHUNK = re.compile(r"[A-Za-z0-9_.\-]+")


def _zenoh_key(s: str) -> str | None:
    """a Zenoh key without wildcards (chunks of A–Z a–z 0–9 _ . - joined by /)"""
    if len(s) > 128 or not all(_KEY_CHUNK.fullmatch(c) for c in s.split("/")):
        return "must be a Zenoh key of chunks [A-Za-z0-9_.-] separated by '/', no wildcards"
    return None


_LISTEN = re.compile(r"(\[[0-9A-Fa-f:]+\]|[A-Za-z0-9.\-]+):[0-9]{1,5}")


def _listen_or_off(s: str) -> str | None:
    """empty (off) or HOST:PORT"""
    if s == "":
        return None
    if len(s) > 128 or not _LISTEN.fullmatch(s) or int(s.rsplit(":", 1)[1]) > 65535:
        return "must be empty (off) or HOST:PORT, e.g. 127.0.0.1:8765"
    return None


def _body_name(s: str) -> str | None:
    """a Motive rigid-body name usable as one Zenoh key chunk"""
    if len(s) > 64 or not _KEY_CHUNK.fullmatch(s):
        return "must be a rigid-body name of [A-Za-z0-9_.-], at most 64 characters"
    return None


_ENDPOINT = re.compile(r"(tcp|udp|tls|quic)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.\-]+):(\d{1,5})")


def _zenoh_endpoint(s: str) -> str | None:
    """a Zenoh endpoint PROTO/HOST:PORT (tcp, udp, tls, quic)"""
    m = _ENDPOINT.fullmatch(s)
    if m is None or not 0 <= int(m.group(3)) <= 65535:
        return "must be a Zenoh endpoint like tcp/127.0.0.1:7447 (tcp, udp, tls or quic)"
    return None


_MAV_URL = re.compile(r"(udpin|udpout|udp|tcp|tcpin):[A-Za-z0-9.\-\[\]:]*:(\d{1,5})")
_MAVSDK_URL = re.compile(r"(udpin|udpout|udp|tcp|tcpin|serial)://\S+")


def _mavlink_url(s: str) -> str | None:
    """udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, udpin://HOST:PORT or a serial device"""
    if _nonempty(s) is not None or any(c.isspace() for c in s):
        return "must be a MAVLink connection string (udpin:HOST:PORT or a serial device)"
    if s.startswith("/") or _MAVSDK_URL.fullmatch(s):
        return None
    m = _MAV_URL.fullmatch(s)
    if m is None or int(m.group(2)) > 65535:
        return "must be a MAVLink connection string (udpin:HOST:PORT or a serial device)"
    return None


# -- the schema ------------------------------------------------------------------------------

_PX4 = "PX4 parameter reference"
_DXL = "ROBOTIS DYNAMIXEL X-series e-Manual"
_DXL_IDS = "DYNAMIXEL Protocol 2.0: ids 0–252 (253 reserved, 254 broadcast)"
_DXL_BAUDS = (9600, 57600, 115200, 1_000_000, 2_000_000, 3_000_000, 4_000_000, 4_500_000)
_HERE = "this project: the SITL figure of merit (docs/sitl.md)"
_ROOM = "an indoor mocap volume: tens of metres"


@dataclass(frozen=True)
class VehicleConfig:
    backend: str = setting(
        "pymavlink", "", "vehicle backend", "drivers/registry.py",
        choices=("pymavlink", "mavsdk"),
    )  # fmt: skip
    url: str = setting(
        _LINK.url, "",
        "MAVLink connection: udpin:HOST:PORT, or a serial device (/dev/pixhawk)",
        "pymavlink mavutil / MAVSDK connection strings", text=_mavlink_url,
    )  # fmt: skip
    baud: int = setting(
        _LINK.baud, "Bd", "serial baud rate", "PX4 SER_TEL2_BAUD",
        ge=9600, le=3_000_000,
    )  # fmt: skip
    setpoint_rate_hz: float = setting(
        _LINK.setpoint_rate_hz, "Hz", "SET_ATTITUDE_TARGET rate, also the vehicle loop rate",
        "PX4 offboard needs ≥ 2 Hz; ≥ 250 Hz capable (docs/conventions.md)", ge=10, le=1000,
    )  # fmt: skip
    cycle_on_mocap: bool = setting(
        False, "", "run the vehicle loop when a vehicle pose is fused and its setpoint slot is "
        "free (0.9 periods after the last cycle), the setpoint period as the longest interval",
        "measured: docs/benchmarks.md (latency)",
    )  # fmt: skip
    imu_extrapolation: bool = setting(
        True, "", "carry the mocap-only estimate from the newest pose to the control time with "
        "the FC's accelerometer (HIGHRES_IMU, when ≤ 50 ms old) instead of a constant velocity",
        "measured: docs/control.md (velocity lag in turns)",
    )  # fmt: skip
    vision_rate_hz: float = setting(
        _LINK.vision_rate_hz, "Hz", "mocap forwarded to the FC as VISION_POSITION_ESTIMATE",
        "docs/conventions.md: 30–50 Hz, never the mocap rate", ge=1, le=100,
    )  # fmt: skip
    heartbeat_timeout_s: float = setting(
        _LINK.heartbeat_timeout_s, "s", "no FC HEARTBEAT this long → link_lost vehicle event",
        "PX4 beats at 1 Hz: one lost heartbeat is not a dead link", ge=1.2, le=10,
    )  # fmt: skip
    signing: bool = setting(
        True, "", "MAVLink 2 signing: sign what is sent, drop unsigned or badly signed input "
        "(pymavlink backend; the mavsdk backend cannot sign)", "MAVLink 2 message signing",
    )  # fmt: skip
    signing_key_file: str = setting(
        "/etc/aerograsp/mavlink-signing.key", "",
        "32-byte signing key, 64 hex digits; mode 0600 (`aerograsp keys new`)",
        "MAVLink 2 message signing", text=_path,
    )  # fmt: skip
    signing_link_id: int = setting(
        _LINK.signing_link_id, "", "MAVLink 2 signing link id of the bridge", "MAVLink 2 message signing",
        ge=0, le=255,
    )  # fmt: skip
    hover_thrust: float = setting(
        _LINK.hover_thrust, "1", "normalised hover thrust seed, refined online", "PX4 MPC_THR_HOVER",
        ge=0.05, le=0.9,
    )  # fmt: skip


@dataclass(frozen=True)
class ArmConfig:
    backend: str = setting(
        "dynamixel", "", "arm backend", "drivers/registry.py", choices=("dynamixel", "can")
    )
    port: str = setting(
        "/dev/ttyUSB0", "", "serial device of the U2D2 (Dynamixel)", "deploy/99-aerograsp.rules",
        text=_path,
    )  # fmt: skip
    baud: int = setting(
        _ARM.baud, "Bd", "Dynamixel bus baud rate", f"{_DXL}, Baud Rate (8)", choices=_DXL_BAUDS
    )
    joint_ids: tuple[int, ...] = setting(
        _ARM.joint_ids, "", "servo ids (Dynamixel) or actuator CAN ids of joints 1…7 "
        "(distinct)", _DXL_IDS,
        ge=0, le=252, length=7,
    )  # fmt: skip
    gripper_id: int = setting(
        _ARM.gripper_id, "", "servo or actuator id of the gripper (not a joint's)", _DXL_IDS,
        ge=0, le=252,
    )  # fmt: skip
    directions: tuple[float, ...] = setting(
        (1.0,) * 7, "", "sign of each servo relative to the model's joint axis", "arm wiring",
        choices=(-1.0, 1.0), length=7,
    )  # fmt: skip
    zero_offsets_rad: tuple[float, ...] = setting(
        (0.0,) * 7, "rad", "servo angle at the model's q = 0", "arm calibration",
        ge=-math.pi, le=math.pi, length=7,
    )  # fmt: skip
    watchdog_ms: int = setting(
        _ARM.watchdog_ms, "ms", "servo-side watchdog: the servos stop by themselves this long "
        "after the bridge goes silent", f"{_DXL}, Bus Watchdog (98): 1–127 × 20 ms", ge=20, le=2540,
    )  # fmt: skip
    rate_hz: float = setting(100.0, "Hz", "arm loop rate", _HERE, ge=10, le=1000)
    can_channel: str = setting(
        _ARM.can_channel, "", "python-can channel (CAN backend)",
        "python-can; SocketCAN's first bus on the vehicle", text=_nonempty,
    )  # fmt: skip
    can_interface: str = setting(
        _ARM.can_interface, "", "python-can interface (CAN backend; tests use virtual)",
        "python-can", text=_nonempty,
    )  # fmt: skip


@dataclass(frozen=True)
class MocapConfig:
    backend: str = setting("zenoh", "", "mocap backend", "drivers/registry.py", choices=("zenoh",))
    mode: str = setting(
        "peer", "", "Zenoh session mode", "Zenoh configuration", choices=("peer", "client")
    )
    connect: tuple[str, ...] = setting(
        ("tcp/127.0.0.1:7447",), "",
        "Zenoh endpoints to connect to (multicast scouting is always off)",
        "Zenoh configuration", text=_zenoh_endpoint, length=(0, 16),
    )  # fmt: skip
    listen: tuple[str, ...] = setting(
        (), "", "Zenoh endpoints to listen on", "Zenoh configuration",
        text=_zenoh_endpoint, length=(0, 16),
    )  # fmt: skip
    zenoh_config: str = setting(
        "", "", "Zenoh JSON5 session config loaded first: mutual-TLS certificates "
        "(deploy/zenoh-bridge.json5); mode, connect and listen above go over it; empty: none",
        "Zenoh configuration", text=_path_or_empty,
    )  # fmt: skip
    vehicle_body: str = setting(
        "hex", "", "Motive rigid-body name of the vehicle", "Motive", text=_body_name
    )
    target_body: str = setting(
        "target", "", "Motive rigid-body name of the target", "Motive", text=_body_name
    )
    up_axis: str = setting(
        "y", "", "Motive's streaming up axis (must match the payload's flag)",
        "Motive streams Y-up by default", choices=("y", "z"),
    )  # fmt: skip
    yaw_offset_deg: float = setting(
        0.0, "deg", "heading of Motive's +X axis from north towards east", "mocap calibration",
        ge=-180, le=180,
    )  # fmt: skip
    vehicle_pivot_B: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0), "m", "rigid-body pivot → O, in Σ_B", "mocap calibration; the vehicle "
        "is < 1 m across", ge=-1, le=1,
    )  # fmt: skip
    target_pivot_T: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0), "m", "rigid-body pivot → T, in Σ_T", "mocap calibration", ge=-1, le=1
    )
    workspace_min_I: tuple[float, float, float] = setting(
        _GATE.workspace_min_I, "m", "mocap samples outside this NED box are rejected as "
        "implausible", _ROOM, ge=-500, le=500,
    )  # fmt: skip
    workspace_max_I: tuple[float, float, float] = setting(
        _GATE.workspace_max_I, "m", "upper corner of the plausible NED box", _ROOM, ge=-500, le=500
    )
    max_latency_s: float = setting(
        _GATE.max_latency_s, "s", "samples whose reported latency exceeds this are rejected",
        "Motive reports tens of ms; a pose this old is useless for control", gt=0, le=1,
    )  # fmt: skip
    max_speed_mps: float = setting(
        _GATE.max_speed_mps, "m/s", "a body that jumps faster than this between samples is rejected",
        "a hex-rotor indoors flies < 5 m/s", gt=0, le=100,
    )  # fmt: skip


@dataclass(frozen=True)
class ControlConfig:
    pos_kp: tuple[float, float, float] = setting(
        (1.0, 1.0, 1.2), "1/s", "position gain K_p, N/E/D (eq. 16)",
        f"{_PX4} MPC_XY_P / MPC_Z_P, range widened", gt=0, le=10,
    )  # fmt: skip
    vel_kp: tuple[float, float, float] = setting(
        (3.0, 3.0, 4.0), "1/s", "velocity P gain (eq. 17)",
        f"{_PX4} MPC_XY_VEL_P_ACC / MPC_Z_VEL_P_ACC (1.8, 4); x, y stiffer here", gt=0, le=30,
    )  # fmt: skip
    vel_ki: tuple[float, float, float] = setting(
        (0.4, 0.4, 1.0), "1/s²", "velocity I gain",
        f"{_PX4} MPC_XY_VEL_I_ACC / MPC_Z_VEL_I_ACC (0.4, 2); z softer here", ge=0, le=60,
    )  # fmt: skip
    vel_kd: tuple[float, float, float] = setting(
        (0.2, 0.2, 0.0), "1", "velocity D gain (on the measurement)",
        f"{_PX4} MPC_XY_VEL_D_ACC", ge=0, le=10,
    )  # fmt: skip
    max_tilt_deg: float = setting(
        30.0, "deg", "tilt limit of the outer loop's thrust vector",
        f"{_PX4} MPC_TILTMAX_AIR (45), tighter indoors", gt=0, le=60,
    )  # fmt: skip
    max_speed_mps: float = setting(
        2.0, "m/s", "horizontal speed limit of v_d", f"{_PX4} MPC_XY_VEL_MAX", gt=0, le=10
    )
    compensation: bool = setting(
        True, "", "CoM compensation ΔF (outer loop) and the COM_OFS offset sent to the FC (ΔM); "
        "experiment A switches it", "the paper, Sec. IV",
    )  # fmt: skip
    yaw_rate_max_deg_s: float = setting(
        200.0, "deg/s", "limit of ψ̇_d: the FC's own yaw-rate limit (sim/fc too)",
        f"{_PX4} MC_YAWRATE_MAX default", gt=0, le=400,
    )  # fmt: skip
    yaw_accel_max_deg_s2: float = setting(
        45.0, "deg/s²", "limit of ψ̈_d: half the yaw torque authority over the yaw inertia "
        "(k_m·n·min(T_h, T_max − T_h) = 0.01 m · 6 · 7.35 N = 0.44 N m at 4.5 kg, I_zz = 0.28 "
        "kg m² with the arm reaching: 1.58 rad/s² = 90 °/s²; half stays for disturbances and "
        "the mixer's roll/pitch priority)", "bridge.core.params.HexParams, docs/parameters.md", gt=0, le=360,
    )  # fmt: skip
    accel_ff_lead_s: float = setting(
        0.15, "s", "lead of the target-acceleration feed-forward: the transport (half the 100 Hz "
        "setpoint period) plus the FC's attitude response 1/MC_ROLL_P (0.005 + 1/6.97 s for the "
        "SITL FC's tuned gains; 0.255 s on stock PX4, MC_ROLL_P 4.0): set it for your FC's gains",
        "sim/fc/params.py TUNED_GAINS; docs/control.md", ge=0, le=0.5,
    )  # fmt: skip
    along_track_tau_s: float = setting(
        0.03, "s", "low-pass time constant of the target's along-track acceleration (the change "
        "of speed the coordinated-turn estimate leaves out), fed forward with the turn's: three "
        "control periods keep its noise as a tilt (0.1°) below the mocap's rotation noise, and "
        "its lag far below the FC's attitude response (0.25 s)",
        "docs/control.md; docs/parameters.md (OptiTrack noise)", ge=0, le=1,
    )  # fmt: skip
    along_track_feedforward: bool = setting(
        True, "", "feed the target's along-track acceleration forward (starts, stops, speed "
        "changes); without it a ramp leaves e_p = a_s/(K_p K_p,v)", "docs/control.md",
    )  # fmt: skip
    follow_station: bool = setting(
        True, "", "from the first entry into Ω hold Ω's middle behind the target along the "
        "bearing at entry (pathgen.station_point), with the yaw on that bearing, instead of the "
        "current position and the yaw after the bearing (eq. (15) as printed)",
        "SITL measurement, figure-eight 1.0 m/s",
    )  # fmt: skip
    arm_view_cutoff_hz: float = setting(
        1.0, "Hz", "low-pass of the vehicle-attitude part of the arm's target view (the arm "
        "must not chase the vehicle's own attitude motion); the translation is lag-compensated",
        "recoil loop through eq. (5), ~1.3 Hz in the SITL", gt=0, le=50,
    )  # fmt: skip
    arm_lead_s: float = setting(
        0.02, "s", "lead of the arm's target view: one arm cycle plus the servo's velocity "
        "response", "sim/servos/servo.py (tau 10 ms)", ge=0, le=0.2,
    )  # fmt: skip


@dataclass(frozen=True)
class SafeSpaceConfig:
    """Ω of eqs. (10)–(11): shell l_min…l_max around T, cone β_min…β_max from the upward vertical.

    Defaults keep the whole of Ω inside the arm's side-grasp workspace (bridge.core.arm_control
    .ArmTaskController.reachable: wrist centre 0.03–0.38 m from the shoulder, 0.12 m below O):
    target 0.14–0.28 m ahead of and 0.35–0.49 m below O."""

    l_min_m: float = setting(
        0.42, "m", "inner radius of the shell around T (< l_max_m)", "the arm's workspace",
        gt=0, le=3,
    )  # fmt: skip
    l_max_m: float = setting(0.52, "m", "outer radius", "the arm's workspace", gt=0, le=3)
    beta_min_deg: float = setting(
        20.0, "deg", "cone angle from the upward vertical, lower bound (< beta_max_deg)",
        "eq. (11)", ge=0, lt=90,
    )  # fmt: skip
    beta_max_deg: float = setting(33.0, "deg", "upper bound", "eq. (11)", gt=0, le=90)
    enter_tolerance_m: float = setting(
        0.02, "m", "Ω membership hysteresis: in once within this of Ω (signed distance)",
        "tracking noise at the boundary in the SITL at 1 m/s (±0.02 m)", ge=0, le=0.1,
    )  # fmt: skip
    exit_tolerance_m: float = setting(
        0.05, "m", "out once more than this outside Ω (≥ enter_tolerance_m): the arm's reach "
        "margin plus the tracking noise", "ArmTaskController.reachable (0.03 m) + 0.02 m",
        ge=0, le=0.2,
    )  # fmt: skip


@dataclass(frozen=True)
class MissionConfig:
    takeoff_altitude_m: float = setting(
        1.5, "m", "height above the take-off point", _ROOM, ge=0.3, le=10
    )
    takeoff_climb_rate_mps: float = setting(
        0.5, "m/s", "climb speed of the take-off ramp", f"{_PX4} MPC_TKO_SPEED (1.5), slower "
        "indoors", gt=0, le=3,
    )  # fmt: skip
    takeoff_reached_m: float = setting(
        0.1, "m", "height error within which the take-off altitude counts as reached", _HERE,
        gt=0, le=1,
    )  # fmt: skip
    track_settle_s: float = setting(
        3.0, "s", "step I: inside Ω this long before reaching", "the paper, Sec. V-B", ge=0, le=60
    )
    # The fingers centre the cylinder only if it is within ~15 mm of the gap's middle when they
    # meet it (half of (open gap − diameter) minus what the cylinder moves while they close); a
    # wider tolerance closes on nothing (docs/parameters.md, Arm, gripper and target).
    capture_tolerance_m: float = setting(
        0.015, "m", "EE–target error that counts as aligned (what the closing fingers can "
        "still centre; set it for your gripper)", "the gripper's geometry", gt=0, le=0.1,
    )  # fmt: skip
    capture_dwell_s: float = setting(
        0.3, "s", "aligned this long → close the gripper", _HERE, ge=0, le=5
    )
    pull_out_s: float = setting(1.5, "s", "duration of pull_out", _HERE, ge=0, le=10)
    retreat_climb_m: float = setting(0.6, "m", "climb of the retreat ramp", _HERE, ge=0, le=3)
    retreat_climb_rate_mps: float = setting(
        0.4, "m/s", "climb speed of the retreat ramp (slower than take-off: the target hangs "
        "below the gripper)", _HERE, gt=0, le=3,
    )  # fmt: skip
    reach_timeout_s: float = setting(
        15.0, "s", "reach longer than this → retry or abort_land", _HERE, gt=0, le=120
    )
    omega_exit_grace_s: float = setting(
        0.3, "s", "a stay in Ω counts as unbroken across exits shorter than this", _HERE,
        ge=0, le=2,
    )  # fmt: skip
    track_timeout_s: float = setting(
        30.0, "s", "track (or approach) without settling this long → re-approach, then abort "
        "('cannot follow')", _HERE, ge=5, le=600,
    )  # fmt: skip
    max_track_attempts: int = setting(2, "", "track attempts before the abort", _HERE, ge=1, le=10)
    gripper_open_m: float = setting(
        0.12, "m", "finger opening when open", "bridge.core.arm_control GRIPPER_MAX_OPENING_M",
        gt=0, le=0.12,
    )  # fmt: skip
    yaw_agreement_deg: float = setting(
        10.0, "deg", "preflight: FC heading vs mocap yaw", "PX4 EKF2 EV yaw fusion", gt=0, le=45
    )
    min_battery_fraction: float = setting(
        0.3, "1", "preflight: battery needed to start (> failsafe.low_battery_fraction)",
        "LiPo practice", gt=0, le=1,
    )  # fmt: skip
    # -- grasp detection (bridge.app.observation) --
    grasp_settle_s: float = setting(
        0.3, "s", "grasp: the gripper is commanded closed this long before its stall is read as "
        "holding the object (the fingers are still travelling before)", _HERE, ge=0, le=5,
    )  # fmt: skip


@dataclass(frozen=True)
class FailsafeConfig:
    mocap_stale_s: float = setting(
        MOCAP_STALE_S, "s", "vehicle pose age → mocap_stale",
        "PX4 EKF2 EV timeout is 0.2 s; the bridge acts first", gt=0, le=1,
    )  # fmt: skip
    fc_link_timeout_s: float = setting(
        1.5, "s", "HEARTBEAT age → fc_link_lost", "PX4 COM_OF_LOSS_T (1 s)", gt=0, le=10
    )
    arm_silent_s: float = setting(
        0.2, "s", "servo status age → arm_fault", "two arm cycles at 10 Hz", gt=0, le=2
    )
    target_lost_s: float = setting(
        0.5, "s", "target pose age in reach/grasp → target_lost", _HERE, gt=0, le=5
    )
    geofence_min_I: tuple[float, float, float] = setting(
        (-6.0, -6.0, -4.0), "m", "NED box, lower corner (< geofence_max_I on every axis)", _ROOM,
        ge=-500, le=500,
    )  # fmt: skip
    geofence_max_I: tuple[float, float, float] = setting(
        (6.0, 6.0, 0.5), "m", "NED box, upper corner", _ROOM, ge=-500, le=500
    )
    max_tilt_deg: float = setting(
        45.0, "deg", "tilt → tilt failsafe (> control.max_tilt_deg)", "attitude loop failing",
        gt=0, le=90,
    )  # fmt: skip
    max_tracking_error_m: float = setting(
        1.5, "m", "‖p_b − p_b,d‖ → tracking_error", _HERE, gt=0, le=10
    )
    low_battery_fraction: float = setting(
        0.2, "1", "battery → low_battery", f"{_PX4} BAT_LOW_THR (0.15)", gt=0, lt=1
    )
    descent_rate_mps: float = setting(
        0.4, "m/s", "descent speed of land, abort_land and blind_descent",
        f"{_PX4} MPC_LAND_SPEED (0.7)", gt=0, le=2,
    )  # fmt: skip
    land_setpoint_max_z_m: float = setting(
        0.5, "m", "lowest point (NED z) of the land ramp's setpoint: through the floor it keeps "
        "pressing down gently instead of running away", _HERE, ge=0, le=2,
    )  # fmt: skip
    touchdown_dwell_s: float = setting(
        1.0, "s", "land, blind_descent: commanded down and not moving this long → touchdown "
        "(the FC's land detector wants low thrust, which only comes after this)",
        "PX4 land detector: ground contact, then maybe landed, then landed", gt=0, le=5,
    )  # fmt: skip
    touchdown_still_mps: float = setting(
        0.1, "m/s", "vertical speed below which the vehicle counts as not moving (touchdown)",
        f"{_PX4} LNDMC_Z_VEL_MAX (0.5), tighter on mocap velocity", gt=0, le=1,
    )  # fmt: skip
    land_pressing_m: float = setting(
        0.15, "m", "land: the setpoint this far below the vehicle counts as commanded down "
        "(touchdown detection)", _HERE, gt=0, le=1,
    )  # fmt: skip
    blind_trust_s: float = setting(
        2.0, "s", "blind_descent: the dead-reckoned velocity (the FC's, else the integrated IMU) "
        "drives a vertical-speed loop this long after mocap loss; then open loop",
        "dead-reckoned velocity drifts within seconds", gt=0, le=10,
    )  # fmt: skip
    blind_brake_s: float = setting(
        1.5, "s", "blind_descent: horizontal braking on the dead-reckoned velocity this long",
        "dead-reckoned velocity drifts within seconds", ge=0, le=10,
    )  # fmt: skip
    blind_vz_kp: float = setting(
        1.5, "1/s", "blind_descent: vertical-speed P gain", _HERE, ge=0, le=10
    )
    blind_vz_ki: float = setting(
        0.3, "1/s²", "blind_descent: vertical-speed I gain", _HERE, ge=0, le=10
    )
    blind_vz_int_max: float = setting(
        1.0, "m/s²", "blind_descent: clamp of the vertical-speed integrator", _HERE, ge=0, le=5
    )
    blind_brake_kp: float = setting(
        1.0, "1/s", "blind_descent: horizontal braking gain on the dead-reckoned velocity", _HERE,
        ge=0, le=10,
    )  # fmt: skip
    blind_brake_max: float = setting(
        1.0, "m/s²", "blind_descent: per-axis limit of the braking acceleration", _HERE,
        ge=0, le=5,
    )  # fmt: skip
    blind_thrust_deficit: float = setting(
        0.02, "1", "blind_descent: open-loop thrust this fraction of the weight below hover once "
        "the velocity is no longer trusted", "the hover-thrust estimate's error is below it",
        gt=0, le=0.2,
    )  # fmt: skip
    blind_min_thrust: float = setting(
        0.9, "1", "blind_descent: floor of the vertical loop's thrust as a fraction of the weight "
        "(its ceiling is hover, so no velocity error can make it climb)", _HERE, gt=0, lt=1,
    )  # fmt: skip
    blind_fall_time_factor: float = setting(
        1.3, "1", "blind_descent: touchdown assumed after blind_trust_s + FACTOR·√(2h/(deficit·g))"
        " + blind_fall_margin_s from the last known height h", _HERE, ge=1, le=5,
    )  # fmt: skip
    blind_fall_margin_s: float = setting(
        1.0, "s", "blind_descent: margin of the fall-time bound", _HERE, ge=0, le=10
    )
    blind_touchdown_error_mps: float = setting(
        0.2, "m/s", "blind_descent, velocity trusted: descending this much slower than commanded "
        "while still counts as commanded down (touchdown detection)", _HERE, gt=0, le=2,
    )  # fmt: skip
    blind_touchdown_after_s: float = setting(
        0.5, "s", "blind_descent: touchdown detection starts this long after mocap loss (the "
        "vertical loop settles first)", _HERE, ge=0, le=5,
    )  # fmt: skip
    # -- blind-descent touchdown (bridge.core.blind_descent) --
    touchdown_decel_mps2: float = setting(
        4.0, "m/s²", "blind_descent: an upward acceleration (NED a_z below minus this, from the "
        "FC's accelerometer) marks the touchdown; the descent's own thrust, capped at hover, "
        "never accelerates it upward",
        "landing on the gear at 0.5–1 m/s decelerates at tens of m/s²", gt=1, le=50,
    )  # fmt: skip


_LIFE = "docs/lifecycle.md"


@dataclass(frozen=True)
class LifecycleConfig:
    state_timeout_s: float = setting(
        5.0, "s", "start: the FC's armed and landed state (HEARTBEAT, EXTENDED_SYS_STATE) must "
        "be read within this, else the vehicle is taken as airborne",
        "PX4 streams HEARTBEAT at 1 Hz, EXTENDED_SYS_STATE at 5 Hz", ge=0.5, le=60,
    )  # fmt: skip
    adopt_hold_s: float = setting(
        5.0, "s", "a vehicle found armed in the air at start: hold this long in OFFBOARD, then "
        "land (0: land at once)", _LIFE, ge=0, le=60,
    )  # fmt: skip
    takeover_timeout_s: float = setting(
        3.0, "s", "an adopted vehicle not in OFFBOARD within this is handed to the FC's Land",
        "PX4 accepts OFFBOARD once setpoints stream (COM_OF_LOSS_T 1 s)", gt=0, le=30,
    )  # fmt: skip
    stop_action: str = setting(
        "land", "", "SIGTERM/SIGINT while the bridge flies the vehicle: the FC mode it is handed "
        "to before the bridge exits (land: AUTO.LAND, hold: AUTO.LOITER, which needs a vision "
        "source the bridge no longer forwards)", _LIFE, choices=("land", "hold"),
    )  # fmt: skip


@dataclass(frozen=True)
class TelemetryConfig:
    key_prefix: str = setting(
        "aerograsp/telemetry", "", "live records on KEY_PREFIX/tick and KEY_PREFIX/event",
        "Zenoh key expressions", text=_zenoh_key,
    )  # fmt: skip
    command_key: str = setting(
        "aerograsp/cmd", "", "operator commands (start, pause, resume, abort, release)",
        "Zenoh key expressions", text=_zenoh_key,
    )  # fmt: skip
    rate_hz: float = setting(20.0, "Hz", "tick records per second", _HERE, ge=1, le=100)
    log_dir: str = setting(
        "runs", "", "folder of the run logs (aerograsp run writes "
        "LOG_DIR/run-YYYYmmdd-HHMMSS.jsonl)", "", text=_path,
    )  # fmt: skip
    mcap: bool = setting(
        True, "", "also write the run log as MCAP beside the JSONL file (same name, .mcap): "
        "Foxglove's pose/transform/log schemas and the records as written", "the MCAP format",
    )  # fmt: skip
    foxglove_ws: str = setting(
        "", "", "live Foxglove WebSocket view on HOST:PORT (e.g. 127.0.0.1:8765; empty: off; "
        "needs the extra aerograsp[foxglove])", "Foxglove WebSocket protocol", text=_listen_or_off,
    )  # fmt: skip


# -- [ros2]: the optional ROS 2 view (rmw_zenoh's wire format), kept apart from the rest ------

_RMWZ = "rmw_zenoh (docs/design.md; its router rmw_zenohd listens on tcp/[::]:7447)"


def _ros_namespace(s: str) -> str | None:
    """'/' or a ROS namespace like /lab/hex1"""
    from drivers.ros2.rmw_zenoh import check_namespace

    return check_namespace(s)


def _ros_name(s: str) -> str | None:
    """a ROS name token ([A-Za-z_][A-Za-z0-9_]*)"""
    from drivers.ros2.rmw_zenoh import check_name

    return check_name(s)


@dataclass(frozen=True)
class Ros2Config:
    enable: bool = setting(
        False, "", "publish mocap, estimates and mission phase as ROS 2 topics over Zenoh "
        "(docs/ros2.md; needs the extra aerograsp[ros2])", _RMWZ,
    )  # fmt: skip
    domain_id: int = setting(0, "", "ROS_DOMAIN_ID of the topics", "ROS 2 (DDS domains)", ge=0,
                             le=232)  # fmt: skip
    namespace: str = setting(
        "/", "", "ROS namespace of the node and its relative topics", "ROS 2 names",
        text=_ros_namespace,
    )  # fmt: skip
    node_name: str = setting("aerograsp", "", "ROS node name", "ROS 2 names", text=_ros_name)
    mode: str = setting(
        "peer", "", "Zenoh session mode of the ROS 2 session, as rmw_zenoh's own (peer: starts "
        "without the router and connects when it comes up; client: refuses to start without "
        "it)", _RMWZ, choices=("peer", "client"),
    )  # fmt: skip
    connect: tuple[str, ...] = setting(
        ("tcp/127.0.0.1:7447",), "", "Zenoh endpoints of the ROS 2 router (rmw_zenohd)", _RMWZ,
        text=_zenoh_endpoint, length=(0, 16),
    )  # fmt: skip
    listen: tuple[str, ...] = setting(
        (), "", "Zenoh endpoints the ROS 2 session listens on", _RMWZ, text=_zenoh_endpoint,
        length=(0, 16),
    )  # fmt: skip
    zenoh_config: str = setting(
        "", "", "Zenoh JSON5 config of the ROS 2 session, loaded first; empty: none", _RMWZ,
        text=_path_or_empty,
    )  # fmt: skip
    rate_hz: float = setting(
        20.0, "Hz", "publication rate of odometry, TF and clock (every k-th telemetry tick; at "
        "most telemetry.rate_hz)", _HERE, ge=0.1, le=100,
    )  # fmt: skip
    mocap: bool = setting(
        True, "", "mocap/<body>/pose (geometry_msgs/PoseStamped) for the vehicle and target "
        "bodies: the newest pose at each telemetry tick, each sample once", "REP 103/105",
    )  # fmt: skip
    odometry: bool = setting(
        True, "", "vehicle/odom and target/odom (nav_msgs/Odometry) from the estimates",
        "REP 105",
    )  # fmt: skip
    tf: bool = setting(True, "", "/tf (tf2_msgs/TFMessage): world → vehicle and world → target",
                       "REP 105")  # fmt: skip
    phase: bool = setting(
        True, "", "mission/phase (std_msgs/String): on each change and once a second", _HERE
    )
    clock: bool = setting(
        False, "", "/clock (rosgraph_msgs/Clock) from the bridge clock, for ROS nodes run with "
        "use_sim_time (the header stamps are on this clock)", "ROS 2 Clock and Time design",
    )  # fmt: skip
    world_frame: str = setting(
        "map", "", "frame_id of the ENU world (mocap's NED origin)", "REP 105", text=_ros_name
    )
    vehicle_frame: str = setting(
        "base_link", "", "frame_id of the vehicle body (FLU at O)", "REP 105", text=_ros_name
    )
    target_frame: str = setting(
        "target", "", "frame_id of the target (its Σ_T as a FLU-style frame: x, −y, −z)", _HERE,
        text=_ros_name,
    )  # fmt: skip


@dataclass(frozen=True)
class Config:
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    arm: ArmConfig = field(default_factory=ArmConfig)
    mocap: MocapConfig = field(default_factory=MocapConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    safe_space: SafeSpaceConfig = field(default_factory=SafeSpaceConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    lifecycle: LifecycleConfig = field(default_factory=LifecycleConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    ros2: Ros2Config = field(default_factory=Ros2Config)


# -- loading ---------------------------------------------------------------------------------


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def _show(v: Any, limit: int = 60) -> str:
    """A one-line, bounded rendering of a value from a file (never str() of a huge int)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return repr(v) if abs(v) < 10**30 else ("-" if v < 0 else "") + "<huge integer>"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        r = repr(v[: limit + 1])
        return r if len(v) <= limit else r[:-1] + "…'"
    if isinstance(v, list | tuple):
        return f"an array of {len(v)}"
    if isinstance(v, dict):
        return "a table"
    return type(v).__name__


def _key(k: str) -> str:
    return k if _KEY_CHUNK.fullmatch(k) and len(k) <= 60 else _show(k)


def _coerce(path: str, tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: must be a table, got {_show(value)}")
        return _build(tp, value, path)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: must be an array, got {_show(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            if len(value) > 64:
                raise ConfigError(f"{path}: must have at most 64 elements, got {len(value)}")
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
            raise ConfigError(f"{path}: must be true or false, got {_show(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: must be an integer, got {_show(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: must be a number, got {_show(value)}")
        if isinstance(value, int) and abs(value) > 10**300:
            raise ConfigError(f"{path}: must be finite, got {_show(value)}")
        if not math.isfinite(value):
            raise ConfigError(f"{path}: must be finite, got {_show(value)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: must be a string, got {_show(value)}")
        return value
    raise ConfigError(f"{path}: unsupported schema type {tp!r}")


def _build(cls: type[T], table: dict[str, Any], prefix: str = "") -> T:
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(table) - set(fields))
    if unknown:
        where = prefix or "top level"
        shown = ", ".join(_key(k) for k in unknown[:5]) + (" …" if len(unknown) > 5 else "")
        raise ConfigError(f"{where}: unknown key(s) {shown} (known: {', '.join(fields)})")
    kwargs: dict[str, Any] = {}
    for name, value in table.items():
        path = f"{prefix}.{name}" if prefix else name
        v = _coerce(path, hints[name], value)
        spec = spec_of(fields[name])
        why = spec.problem(v) if spec is not None else None
        if why is not None:
            raise ConfigError(f"{path}{why}" if why.startswith("[") else f"{path}: {why}")
        kwargs[name] = v
    return cls(**kwargs)


def _validate_cross(cfg: Config) -> None:
    """Checks that involve two keys; each names the key to change."""
    s = cfg.safe_space
    if not s.l_min_m < s.l_max_m:
        raise ConfigError(f"safe_space.l_max_m: must exceed l_min_m ({s.l_max_m} <= {s.l_min_m})")
    if not s.beta_min_deg < s.beta_max_deg:
        raise ConfigError("safe_space.beta_max_deg: must exceed beta_min_deg")
    if not s.enter_tolerance_m <= s.exit_tolerance_m:
        raise ConfigError("safe_space.exit_tolerance_m: must be >= enter_tolerance_m")
    fs = cfg.failsafe
    for name, lo, hi in (
        ("failsafe.geofence_max_I", fs.geofence_min_I, fs.geofence_max_I),
        ("mocap.workspace_max_I", cfg.mocap.workspace_min_I, cfg.mocap.workspace_max_I),
    ):
        if not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise ConfigError(f"{name}: every axis must exceed the lower corner ({lo} vs {hi})")
    if fs.max_tilt_deg <= cfg.control.max_tilt_deg:
        raise ConfigError(
            f"failsafe.max_tilt_deg: must exceed control.max_tilt_deg ({fs.max_tilt_deg} <= "
            f"{cfg.control.max_tilt_deg}), or every commanded tilt trips it"
        )
    if cfg.mission.min_battery_fraction <= fs.low_battery_fraction:
        raise ConfigError(
            "mission.min_battery_fraction: must exceed failsafe.low_battery_fraction "
            f"({cfg.mission.min_battery_fraction} <= {fs.low_battery_fraction})"
        )
    a = cfg.arm
    if len(set(a.joint_ids)) != len(a.joint_ids):
        raise ConfigError(f"arm.joint_ids: must be distinct, got {list(a.joint_ids)}")
    if a.gripper_id in a.joint_ids:
        raise ConfigError(f"arm.gripper_id: {a.gripper_id} is also a joint's id")
    m = cfg.mocap
    if m.vehicle_body == m.target_body:
        raise ConfigError("mocap.target_body: must differ from vehicle_body")
    if m.mode == "client" and not m.connect:
        raise ConfigError("mocap.connect: a client session needs at least one endpoint")
    t = cfg.telemetry
    if t.command_key == t.key_prefix or t.command_key.startswith(t.key_prefix + "/"):
        raise ConfigError("telemetry.command_key: must not lie under telemetry.key_prefix")
    v = cfg.vehicle
    if v.backend == "mavsdk" and v.signing:
        raise ConfigError(
            "vehicle.signing: the mavsdk backend cannot sign MAVLink (MAVSDK's Python API has "
            'no signing setup); use backend = "pymavlink" or set signing = false'
        )


def from_dict(table: dict[str, Any]) -> Config:
    cfg = _build(Config, table)
    _validate_cross(cfg)
    return cfg


def parse(text: str, name: str = "config") -> Config:
    """A config from TOML text. Raises only :class:`ConfigError`, with a one-line message."""
    try:
        table = tomllib.loads(text)
    except RecursionError:
        raise ConfigError(f"{name}: not valid TOML: nested too deeply") from None
    except ValueError as e:  # TOMLDecodeError; an integer past Python's digit limit
        raise ConfigError(f"{name}: not valid TOML: {_one_line(str(e))}") from None
    try:
        return from_dict(table)
    except ConfigError as e:
        raise ConfigError(f"{name}: {_one_line(str(e))}") from e
    except RecursionError:
        raise ConfigError(f"{name}: nested too deeply") from None


def load(path: str | Path) -> Config:
    p = Path(path)
    try:
        with p.open("rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except OSError as e:
        raise ConfigError(f"cannot read config {p}: {e.strerror or e}") from e
    return from_bytes(raw, str(p))


def from_bytes(raw: bytes, name: str = "config") -> Config:
    """A config from the bytes of a file. Raises only :class:`ConfigError`, on one line."""
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(f"{name}: larger than {MAX_FILE_BYTES} bytes: not a config")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{name}: not valid TOML: not UTF-8 at byte {e.start}") from None
    return parse(text, name)


def _one_line(s: str) -> str:
    s = " ".join(s.split())
    return s if len(s) <= 400 else s[:399] + "…"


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


# -- the reference ---------------------------------------------------------------------------


def sections() -> list[tuple[str, type[Any]]]:
    hints = get_type_hints(Config)
    return [(f.name, hints[f.name]) for f in dataclasses.fields(Config)]


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v + '"'
    if isinstance(v, tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def reference_markdown() -> str:
    """One table per section: key, default, unit, meaning, allowed values, source."""
    out: list[str] = []
    for name, cls in sections():
        out += [f"### `[{name}]`", "", "| key | default | unit | meaning | allowed | source |"]
        out.append("|---|---|---|---|---|---|")
        for f in dataclasses.fields(cls):
            s = spec_of(f)
            assert s is not None, f"{name}.{f.name} has no spec"
            allowed = s.describe() or ("true or false" if isinstance(f.default, bool) else "")
            out.append(
                f"| `{f.name}` | `{_toml_value(f.default)}` | {s.unit} | {s.meaning} | "
                f"{allowed} | {s.source} |"
            )
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":
    sys.stdout.write(reference_markdown())
