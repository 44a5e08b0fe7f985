"""The hex-rotor's rotor table: the ONE place that says where each rotor is and which way it spins.

The SITL flight controller's mixer imports this module, so the FDM and the mixer cannot disagree.

Geometry (Σ_B = FRD, origin O at the hex-rotor CoM; from :class:`bridge.core.params.HexParams`):
rotor ``i`` (0-based) sits at azimuth ``30° + 60° i`` from the body x axis (forward), measured
towards +y (right), i.e. clockwise seen from above; hubs in the plane z_B = 0, radius 0.40 m::

                 x_B (forward)
          i=5 (330°) CW     i=0 (30°) CCW
     i=4 (270°) CCW    O ------ y_B (right)   i=1 (90°) CW
          i=3 (210°) CW     i=2 (150°) CCW

Spin direction ``d_i`` (``HexParams.rotor_spin_dirs()``): ``+1`` = the propeller turns
counter-clockwise seen from ABOVE (its angular velocity points up, along −z_B), ``−1`` = clockwise.
This is PX4's "hexa x" layout (PX4 motor 5 at 30° CCW, motor 1 at 90° CW, ...); only the numbering
differs (``PX4_MOTOR_INDEX`` maps ours to PX4's).

Forces and moments of rotor i with thrust T_i ≥ 0 [N] (what the FDM applies):
    f_i^B   = (0, 0, −T_i)                         (thrust pushes up = −z_B)
    tau_i^B = p_i^B × f_i^B + (0, 0, d_i k T_i)     (k = yaw_moment_per_thrust_m = 0.01 m)
i.e. the drag reaction of a CCW (d = +1) rotor yaws the body POSITIVE about z_B (FRD: nose to the
right, clockwise seen from above) — the body turns against its propeller. Sanity check against
PX4: to yaw right, PX4's mixer speeds up the CCW motors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bridge.core.params import HexParams
from bridge.types import F64

# Our rotor index → PX4 "hexa x" motor number (1-based, PX4 airframe geometry).
PX4_MOTOR_INDEX: tuple[int, ...] = (5, 1, 4, 6, 2, 3)


@dataclass(frozen=True)
class RotorTable:
    """Rotor hubs ``positions_B`` (6, 3) [m, FRD], ``spin_dirs`` (6,) (+1 CCW from above),
    yaw moment per newton of thrust ``k_yaw_m`` [m]."""

    positions_B: F64
    spin_dirs: F64
    k_yaw_m: float

    @classmethod
    def from_params(cls, params: HexParams | None = None) -> RotorTable:
        p = params or HexParams()
        return cls(
            positions_B=p.rotor_positions_B(),
            spin_dirs=p.rotor_spin_dirs(),
            k_yaw_m=float(p.yaw_moment_per_thrust_m),
        )

    @property
    def n(self) -> int:
        return int(self.spin_dirs.shape[0])

    def wrench_B(self, thrusts_N: F64) -> tuple[F64, F64]:
        """Total rotor force [N] and moment about O [N m], both in Σ_B, for per-rotor thrusts."""
        T = np.asarray(thrusts_N, dtype=float)
        f_B = np.array([0.0, 0.0, -float(T.sum())])
        tau = np.zeros(3)
        for i in range(self.n):
            tau += np.cross(self.positions_B[i], (0.0, 0.0, -T[i]))
        tau[2] += self.k_yaw_m * float(self.spin_dirs @ T)
        return f_B, tau

    def allocation_matrix(self) -> F64:
        """(4, 6) map from rotor thrusts [N] to (collective thrust magnitude [N] (upwards),
        τx, τy, τz [N m] about O in Σ_B). A mixer inverts it (pseudo-inverse + saturation)."""
        A = np.zeros((4, self.n))
        for i in range(self.n):
            x, y, _ = self.positions_B[i]
            A[0, i] = 1.0
            A[1, i] = -y  # (p × (0,0,−T))_x = −y T
            A[2, i] = x  # (p × (0,0,−T))_y = +x T
            A[3, i] = self.k_yaw_m * self.spin_dirs[i]
        return A
