"""Nominal physical parameters of the paper's aerial manipulator, with their sources.

The bridge's config starts from these; the SITL world uses them as its *truth* (and may perturb
them: battery sag, a mis-identified thrust curve), so the bridge must estimate what it cannot know.
Sources are docs/parameters.md rows and the paper's Tables I–II; "estimate" means no source.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

G0 = 9.80665  # [m/s²] standard gravity (the sim reads JSBSim's WGS84 value; the bridge uses this)


@dataclass(frozen=True)
class HexParams:
    """Hex-rotor (Table I) without the arm. Body frame FRD, origin O at the hex-rotor CoM."""

    mass_kg: float = 3.0  # Table I
    # Inertia about O [kg m²]: estimate — 6 × 0.25 kg motor/arm assemblies on a 0.40 m radius
    # ring plus a 1.5 kg central body (0.2 × 0.2 × 0.15 m box).
    inertia_B: tuple[float, float, float] = (0.13, 0.13, 0.25)
    arm_length_m: float = 0.40  # rotor radius: 80 cm diagonal / 2 (Table I)
    n_rotors: int = 6
    # Hex-X: rotor i at azimuth 30° + 60° i from body x (FRD, seen from above), PX4 "hexa x".
    rotor_azimuth0_rad: float = math.radians(30.0)
    max_thrust_per_rotor_N: float = 20.6  # E800 2.1 kgf (docs/parameters.md)
    min_thrust_per_rotor_N: float = 0.0
    yaw_moment_per_thrust_m: float = 0.01  # E800 13" prop (docs/parameters.md)
    motor_tau_up_s: float = 0.03  # estimate: docs/parameters.md gives 0.03–0.05 s for the real E800
    motor_tau_down_s: float = 0.045  # estimate: spin-down slower, 1.5 × τ_up (PX4 Gazebo iris: 2×)
    # PX4 THR_MDL_FAC: per-rotor thrust T/T_max = f u² + (1 - f) u, u ∈ [0, 1]. f = 0.35 from the
    # quadratic fit 1.2 / 7.5 / 16.5 N at 1100 / 1500 / 1900 µs (docs/parameters.md: 5.4 u² + 9.9 u + 1.2).
    thrust_model_factor: float = 0.35
    # Landing gear: four contact points [m] in FRD; frame height 40 cm (Table I), O assumed 0.10 m
    # below the top plate (estimate).
    gear_contacts_B: tuple[tuple[float, float, float], ...] = (
        (0.20, 0.20, 0.30),
        (0.20, -0.20, 0.30),
        (-0.20, 0.20, 0.30),
        (-0.20, -0.20, 0.30),
    )
    # Where the arm's base (URDF root) is bolted, in Σ_B [m]: estimate, under the frame's centre.
    arm_mount_B: tuple[float, float, float] = (0.0, 0.0, 0.12)
    battery_cells: int = 6  # 6S LiPo (paper, Sec. II-A)
    battery_capacity_Ah: float = 10.0  # estimate for a 15 min flight (Table I)

    @property
    def gear_height_m(self) -> float:
        """[m] O above a level floor when the vehicle stands on its gear: the lowest contact."""
        return max(c[2] for c in self.gear_contacts_B)

    def inertia_matrix(self) -> NDArray[np.float64]:
        return np.diag(np.asarray(self.inertia_B, dtype=float))

    def rotor_positions_B(self) -> NDArray[np.float64]:
        """(6, 3) rotor hub positions in Σ_B [m] (hubs in the plane z = 0)."""
        az = self.rotor_azimuth0_rad + np.arange(self.n_rotors) * (2.0 * math.pi / self.n_rotors)
        L = self.arm_length_m
        return np.stack([L * np.cos(az), L * np.sin(az), np.zeros_like(az)], axis=1)

    def rotor_spin_dirs(self) -> NDArray[np.float64]:
        """+1 = counter-clockwise seen from above (reaction yaw torque positive about −z_B... see
        ``sim``/mixer docs); alternating around the ring as on a hex-X."""
        return np.array([(-1.0) ** i for i in range(self.n_rotors)])

    @property
    def max_total_thrust_N(self) -> float:
        return self.n_rotors * self.max_thrust_per_rotor_N


# The fastest carrier the SITL world accepts [m/s]: a Husky-class base (docs/parameters.md: Clearpath
# Husky 1.0 m/s) with headroom for a speed profile that varies around its nominal speed.
CARRIER_SPEED_CEILING_MPS = 1.2


@dataclass(frozen=True)
class TargetParams:
    """The paper's cylinder (Sec. II-A) on a TurtleBot-like carrier (docs/parameters.md).

    The carrier limits bound every path the world drives: speed [m/s], tangential acceleration
    [m/s²] (speeding up and braking) and yaw rate [rad/s]."""

    diameter_m: float = 0.06
    height_m: float = 0.24
    mass_kg: float = 0.09
    carrier_max_speed_mps: float = (
        0.7  # TurtleBot2 / Kobuki (docs/parameters.md); CARRIERS has the others
    )
    carrier_max_yaw_rate: float = math.pi  # 180 °/s Kobuki
    # estimate: no published Kobuki figure; a small indoor base ramps to full speed in ~1.5 s
    carrier_max_accel_mps2: float = 0.5
    carrier_top_height_m: float = 0.40  # estimate: cylinder base height above the floor


# Carrier presets for the world's ``--carrier`` (limits from docs/parameters.md where it has them).
CARRIERS: dict[str, TargetParams] = {
    "turtlebot2": TargetParams(),
    # Husky: 1.0 m/s (spec sheet); yaw rate and acceleration have no published figure, so they
    # are estimates: the Kobuki's yaw rate, a heavier base's gentler 0.4 m/s² ramp
    "husky": TargetParams(carrier_max_speed_mps=1.0, carrier_max_accel_mps2=0.4),
}


@dataclass(frozen=True)
class AircraftParams:
    hex: HexParams = field(default_factory=HexParams)
    target: TargetParams = field(default_factory=TargetParams)
    arm_mass_kg: float = 1.5  # Table II
    arm_reach_m: float = 0.534  # Table II
    gripper_max_opening_m: float = 0.12  # Table II
