"""Configuration of the SITL world: what runs, where it listens, and the target's scenario.

Defaults match the bridge's SITL config (``bridge/app/config.py``): the FC speaks MAVLink 2 from
UDP 127.0.0.1:14580 to the bridge at 127.0.0.1:14540; the world's Zenoh session listens on
tcp/127.0.0.1:7447 (mocap samples and the sim clock); everything stays on loopback.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from bridge.core.params import CARRIER_SPEED_CEILING_MPS, HexParams, TargetParams
from bridge.errors import ConfigError
from sim.fc.params import GAIN_SETS
from sim.fdm.wind import WindConfig
from sim.target import PathKind, PullOutModel, SpeedProfile, TargetPath

SCENARIOS = ("line", "circle", "figure8", "random")
FC_GAIN_SETS = tuple(GAIN_SETS)  # the FC's named gain sets (sim.fc.params)
_KIND = {
    "line": PathKind.LINE,
    "circle": PathKind.CIRCLE,
    "figure8": PathKind.FIGURE_EIGHT,
    "random": PathKind.RANDOM_WALK,
}

# The floor area the scenarios keep the target in, about the take-off origin (N, E = 0, 0) [m].
# The bridge's default geofence is the NED box ±6 m (bridge/app/config.py, FailsafeConfig): a
# vehicle that follows the target inside Ω (≤ 0.52 m from it horizontally) plus a tracking error
# stays well inside it. tests/test_scenario.py checks the two against each other.
ARENA_RADIUS_M = 4.0
# No path of line, circle or figure-eight comes closer to the take-off point than this [m]: the
# carrier never drives under the vehicle standing on the floor (0.8 m diagonal, Table I).
TAKEOFF_KEEPOUT_M = 1.0
# The vehicle's start position is drawn in this square about the origin (N and E) [m].
VEHICLE_START_OFFSET_M = 0.5
# Centre (circle, figure-eight, line midpoint, random-walk arena) distance from the origin [m].
_CENTRE_DIST_M = (1.8, 2.6)
_CIRCLE_RADIUS_M = (0.8, 1.3)
_FIG8_HALF_LENGTH_M = (1.0, 1.5)
_LINE_LENGTH_M = (2.0, 3.5)
_RANDOM_ARENA_M = 1.2
# Gerono's lemniscate (a sin u, a sin u cos u): the largest curvature is ≈ 4.79 / a
_FIG8_MAX_CURVATURE_X_A = 4.8
_TRIES = 200


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([seed % 2**63, stream])


def speed_profile(seed: int) -> SpeedProfile:
    """The seeded speed schedule every scenario drives (cruises around the nominal speed, stops)."""
    return SpeedProfile(seed=seed)


def vehicle_start_offset(seed: int) -> tuple[float, float]:
    """The vehicle's start (N, E) [m] on the floor for a seed, within ±VEHICLE_START_OFFSET_M."""
    r = _rng(seed, 11)
    h = VEHICLE_START_OFFSET_M
    return float(r.uniform(-h, h)), float(r.uniform(-h, h))


def path_points(path: TargetPath, n: int = 721) -> NDArray[np.float64]:
    """(n, 2) points (N, E) [m] on a line, circle or figure-eight path (its whole extent)."""
    ox, oy = path.origin_I
    kind = PathKind(path.kind)
    s = np.linspace(0.0, 1.0, n)
    if kind is PathKind.LINE:
        L = path.line_length_m
        return np.stack(
            [ox + s * L * math.cos(path.heading), oy + s * L * math.sin(path.heading)], axis=1
        )
    u = 2.0 * math.pi * s
    if kind is PathKind.CIRCLE:
        return np.stack([ox + path.radius_m * np.cos(u), oy + path.radius_m * np.sin(u)], axis=1)
    if kind is PathKind.FIGURE_EIGHT:
        a = path.radius_m
        lx, ly = a * np.sin(u), a * np.sin(u) * np.cos(u)
        c, sn = math.cos(path.heading), math.sin(path.heading)
        return np.stack([ox + c * lx - sn * ly, oy + sn * lx + c * ly], axis=1)
    raise ConfigError(f"path_points: a {kind.value} has no fixed extent")


def _fits(path: TargetPath) -> bool:
    r = np.linalg.norm(path_points(path), axis=1)
    return bool(r.max() <= ARENA_RADIUS_M and r.min() >= TAKEOFF_KEEPOUT_M)


def scenario_path(
    name: str, seed: int = 0, speed_mps: float = 0.3, carrier: TargetParams | None = None
) -> TargetPath:
    """The target carrier's path for a named scenario and seed, on ``carrier``'s limits.

    Every scenario varies with the seed (its own random stream, apart from the world's noise):
    where the path lies around the take-off point (a centre 1.8–2.6 m away at any bearing), its
    heading, direction of travel and the point on it where the carrier starts, its size (circle
    radius, figure-eight half length, line length) and the speed profile (:func:`speed_profile`:
    cruises at 0.7–1.15 × ``speed_mps`` capped at the carrier's limit, stops and restarts). Sizes
    leave the curvature low enough that the yaw-rate limit never binds at the profile's peak
    speed. Paths stay inside ARENA_RADIUS_M and outside TAKEOFF_KEEPOUT_M of the take-off
    origin: line, circle and figure-eight by construction, the random walk by turning back into a
    disc of 1.2 m about its centre and away from the take-off point."""
    if name not in _KIND:
        raise ConfigError(f"scenario {name!r} is not one of {SCENARIOS}")
    p = carrier or TargetParams()
    kind = _KIND[name]
    prof = speed_profile(seed)
    v_peak = min(prof.factor_range[1] * speed_mps, p.carrier_max_speed_mps)
    # the smallest radius of curvature the yaw-rate limit allows at the peak speed, with margin
    r_turn = 1.05 * v_peak / p.carrier_max_yaw_rate
    r = _rng(seed, 10)
    for _ in range(_TRIES):
        dist = float(r.uniform(*_CENTRE_DIST_M))
        bearing = float(r.uniform(-math.pi, math.pi))
        c = (dist * math.cos(bearing), dist * math.sin(bearing))
        heading = float(r.uniform(-math.pi, math.pi))
        if kind is PathKind.LINE:
            L = float(r.uniform(*_LINE_LENGTH_M))
            start = (c[0] - 0.5 * L * math.cos(heading), c[1] - 0.5 * L * math.sin(heading))
            path = TargetPath(kind, speed_mps, origin_I=start, heading=heading, line_length_m=L)
        elif kind is PathKind.CIRCLE:
            R = max(float(r.uniform(*_CIRCLE_RADIUS_M)), r_turn)
            cw = bool(r.uniform() < 0.5)
            # origin_I is the centre; the start point is where the tangent has this heading
            path = TargetPath(
                kind, speed_mps, origin_I=c, heading=heading, radius_m=R, clockwise=cw
            )
        elif kind is PathKind.FIGURE_EIGHT:
            a = max(float(r.uniform(*_FIG8_HALF_LENGTH_M)), _FIG8_MAX_CURVATURE_X_A * r_turn)
            path = TargetPath(
                kind,
                speed_mps,
                origin_I=c,
                heading=heading,
                radius_m=a,
                phase_rad=float(r.uniform(0.0, 2.0 * math.pi)),
                reverse=bool(r.uniform() < 0.5),
            )
        else:
            # it turns back once outside its disc: allow for the turn (radius ≥ 0.6 m)
            dist = min(dist, ARENA_RADIUS_M - _RANDOM_ARENA_M - 1.5 * max(r_turn, 0.6))
            c = (dist * math.cos(bearing), dist * math.sin(bearing))
            path = TargetPath(
                kind,
                speed_mps,
                origin_I=c,
                heading=heading,
                arena_radius_m=_RANDOM_ARENA_M,
                keepout_I=(0.0, 0.0),
                keepout_radius_m=TAKEOFF_KEEPOUT_M,
            )
            break
        if _fits(path):
            break
    else:
        raise ConfigError(
            f"scenario {name!r} at {speed_mps} m/s: no path fits the {ARENA_RADIUS_M} m arena "
            f"on this carrier (curves must be ≥ {r_turn:.2f} m in radius)"
        )
    return replace(path, speed_profile=prof, seed=seed)


@dataclass(frozen=True)
class ClockConfig:
    lockstep: bool = False
    rate: float = 1.0  # real-time mode: sim seconds per wall second
    publish_period_s: float = 0.002  # real time (and lockstep without a follower)
    max_gap_s: float = 0.020  # lockstep: longest free run between two hand-overs [s]
    wait_for_follower: bool = True  # lockstep: hold at t = 0 until the bridge acks
    # lockstep: a follower is gone when its liveliness token is; this is only a last resort [s]
    ack_timeout_s: float | None = None


@dataclass(frozen=True)
class DeviceClockConfig:
    offset_s: float
    drift_ppm: float


@dataclass(frozen=True)
class WorldConfig:
    """Everything :class:`sim.world.World` needs. Rates in Hz of sim time."""

    seed: int = 0
    dt: float = 0.001  # physics step (1 kHz)
    profile: str = "px4"  # FC profile: "px4" | "px4-com"
    scenario: str = "circle"
    target_speed_mps: float = 0.3
    target_path: TargetPath | None = None  # overrides the scenario's path
    clock: ClockConfig = field(default_factory=ClockConfig)
    hex: HexParams = field(default_factory=HexParams)
    target: TargetParams = field(default_factory=TargetParams)
    # Parts (each is left out cleanly when disabled or not importable).
    with_fc: bool = True
    with_servos: bool = True
    with_mocap: bool = True
    with_target: bool = True
    with_arm: bool = True  # arm point masses and recoil in the FDM (needs bridge.core.arm_model)
    with_zenoh: bool = True
    # Flight controller
    fc_rate_hz: float = 250.0
    fc_gains: str = "tuned"  # a named gain set of sim.fc.params.GAIN_SETS
    mav_host: str = "127.0.0.1"
    mav_port: int = 14580  # 0 = ephemeral
    mav_peer: tuple[str, int] | None = ("127.0.0.1", 14540)
    # the FC's signing key storage (read at boot, written by SETUP_SIGNING); None: unsigned
    fc_signing_key_file: str | None = None
    fc_clock: DeviceClockConfig = field(
        default_factory=lambda: DeviceClockConfig(offset_s=37.5, drift_ppm=20.0)
    )
    # Servos
    servo_rate_hz: float = 500.0  # servo models and the pty
    arm_rate_hz: float = 250.0  # arm point masses, recoil, load torques and the grasp check
    arm_sag: bool = True  # in the air, joints without torque sag under gravity
    backdrive_damping_Nms: float = 2.0  # estimate: back-driving a geared Dynamixel [N m s/rad]
    # Mocap
    mocap_rate_hz: float = 240.0
    # estimate: a rigid body briefly untracked in ~1 % of frames (a marker occluded by the arm or
    # a blade); Motive then streams it with the tracking-valid bit cleared
    mocap_dropout_prob: float = 0.01
    mocap_clock: DeviceClockConfig = field(
        default_factory=lambda: DeviceClockConfig(offset_s=1234.5, drift_ppm=30.0)
    )
    natnet_port: int | None = 0  # 0 = ephemeral command port; None = no NatNet
    vehicle_pivot_B: tuple[float, float, float] = (0.0, 0.0, -0.12)  # pivot → O [m]
    # Zenoh (mocap + clock)
    zenoh_listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    zenoh_connect: tuple[str, ...] = ()
    # Grasp
    pull_out: PullOutModel = field(default_factory=PullOutModel)
    holder_lateral_N_per_m: float = 400.0  # estimate: the holder's side stiffness…
    holder_lateral_max_N: float = 4.0  # …until the cylinder slides against it
    # Vehicle start and disturbances
    p0_I: tuple[float, float, float] | None = None  # None: on the floor at the origin
    yaw0_rad: float = 0.0
    wind: WindConfig | None = None

    def validate(self) -> None:
        if self.profile not in ("px4", "px4-com"):
            raise ConfigError(f"profile {self.profile!r} is not 'px4' or 'px4-com'")
        if self.fc_gains not in FC_GAIN_SETS:
            raise ConfigError(f"fc_gains {self.fc_gains!r} is not one of {FC_GAIN_SETS}")
        if self.scenario not in SCENARIOS:
            raise ConfigError(f"scenario {self.scenario!r} is not one of {SCENARIOS}")
        for name in ("fc_rate_hz", "servo_rate_hz", "arm_rate_hz", "mocap_rate_hz"):
            hz = getattr(self, name)
            if not (0.0 < hz <= 1.0 / self.dt):
                raise ConfigError(f"{name} = {hz} must be in (0, {1.0 / self.dt}] Hz")
        if not (0.0 <= self.mocap_dropout_prob < 1.0):
            raise ConfigError(f"mocap_dropout_prob = {self.mocap_dropout_prob} must be in [0, 1)")
        if not (0.0 < self.dt <= 0.004):
            raise ConfigError(f"dt = {self.dt} s must be in (0, 0.004]")
        vmax = self.target.carrier_max_speed_mps
        if not (0.0 < vmax <= CARRIER_SPEED_CEILING_MPS):
            raise ConfigError(
                f"target.carrier_max_speed_mps = {vmax} outside (0, {CARRIER_SPEED_CEILING_MPS}] m/s"
            )
        if not (0.0 <= self.target_speed_mps <= vmax):
            raise ConfigError(
                f"target speed {self.target_speed_mps} m/s outside [0, {vmax}] (carrier limit)"
            )
