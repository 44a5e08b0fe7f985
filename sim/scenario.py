"""Configuration of the SITL world: what runs, where it listens, and the target's scenario.

Defaults match the bridge's SITL config (``bridge/app/config.py``): the FC speaks MAVLink 2 from
UDP 127.0.0.1:14580 to the bridge at 127.0.0.1:14540; the world's Zenoh session listens on
tcp/127.0.0.1:7447 (mocap samples and the sim clock); everything stays on loopback.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from bridge.core.params import HexParams, TargetParams
from bridge.errors import ConfigError
from sim.fdm.wind import WindConfig
from sim.target import PathKind, PullOutModel, TargetPath

SCENARIOS = ("line", "circle", "figure8", "random")
_KIND = {
    "line": PathKind.LINE,
    "circle": PathKind.CIRCLE,
    "figure8": PathKind.FIGURE_EIGHT,
    "random": PathKind.RANDOM_WALK,
}


def scenario_path(name: str, seed: int = 0, speed_mps: float = 0.3) -> TargetPath:
    """The target carrier's path for a named scenario; 2 m north of the vehicle's start."""
    if name not in _KIND:
        raise ConfigError(f"scenario {name!r} is not one of {SCENARIOS}")
    kind = _KIND[name]
    if kind is PathKind.LINE:
        # shuttles east–west across the arena, 2 m north of the take-off point
        return TargetPath(
            kind, speed_mps, origin_I=(2.0, -1.5), heading=math.pi / 2, line_length_m=3.0, seed=seed
        )
    if kind is PathKind.CIRCLE:
        return TargetPath(kind, speed_mps, origin_I=(2.0, 0.0), radius_m=1.0, seed=seed)
    if kind is PathKind.FIGURE_EIGHT:
        return TargetPath(kind, speed_mps, origin_I=(2.0, 0.0), radius_m=1.2, seed=seed)
    return TargetPath(kind, speed_mps, origin_I=(2.0, 0.0), arena_radius_m=2.0, seed=seed)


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
    mav_host: str = "127.0.0.1"
    mav_port: int = 14580  # 0 = ephemeral
    mav_peer: tuple[str, int] | None = ("127.0.0.1", 14540)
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
