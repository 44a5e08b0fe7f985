"""Hex-X control allocation with PX4-style saturation handling and THR_MDL_FAC.

Rotor i sits at ``HexParams.rotor_positions_B()[i]`` (FRD) and pushes ``-t_i T_max e₃``, with
t_i ∈ [0, 1] its *normalised thrust* (linear in force). The yaw reaction of rotor i is
``dir_i · k_m · T_max · t_i`` about z_B (``dir_i`` from ``HexParams.rotor_spin_dirs()``; +1 spins
counter-clockwise seen from above, so its drag torque on the body is clockwise seen from above,
i.e. positive about z_B down). Motor command u_i ∈ [0, 1] is index-aligned with the rotors; the
FDM must use the same ordering and the thrust law t = f u² + (1 − f) u (PX4 THR_MDL_FAC = f).

Desaturation follows PX4's sequential scheme (airmode off): keep roll/pitch, then collective
thrust (shifted only as much as roll/pitch need), then yaw (scaled down to fit).
"""

from __future__ import annotations

import math

import numpy as np

from bridge.core.params import HexParams
from bridge.types import F64
from sim.fdm.rotors import RotorTable


def thrust_to_command(t: F64, fac: float) -> F64:
    """Invert t = f u² + (1 − f) u for u ∈ [0, 1] (t clipped to [0, 1]); the rationalised root
    2t / (b + √(b² + 4ft)) stays exact as f → 0."""
    a, b = float(fac), 1.0 - float(fac)
    arr = np.asarray(t, dtype=float)
    out = []
    for x in arr.ravel().tolist():  # (plain floats: six rotors)
        x = min(max(x, 0.0), 1.0)
        den = b + math.sqrt(b * b + 4.0 * a * x) if x == x else math.nan  # NaN → 1 below
        out.append(2.0 * x / den if den > 0 else 1.0)
    return np.array(out).reshape(arr.shape)


def command_to_thrust(u: F64, fac: float) -> F64:
    """Normalised thrust of motor commands u ∈ [0, 1]: t = f u² + (1 − f) u."""
    u = np.clip(u, 0.0, 1.0)
    return np.asarray(fac * u * u + (1.0 - fac) * u, dtype=float)


class HexMixer:
    """Wrench (M_B [N m], collective thrust F [N]) → six normalised motor commands."""

    def __init__(self, params: HexParams, thr_mdl_fac: float | None = None) -> None:
        self.params = params
        self.fac = params.thrust_model_factor if thr_mdl_fac is None else float(thr_mdl_fac)
        # The FDM's rotor table is the one place geometry and spin directions are defined.
        rt = RotorTable.from_params(params)
        r, d = rt.positions_B, rt.spin_dirs
        tmax = params.max_thrust_per_rotor_N
        # Effectiveness B: normalised rotor thrusts t (6,) → [Mx, My, Mz, F] (F = thrust magnitude).
        # r × (−T e₃) = T (−y, x, 0).
        self.B = np.vstack(
            [
                -r[:, 1] * tmax,
                r[:, 0] * tmax,
                d * rt.k_yaw_m * tmax,
                np.full(params.n_rotors, tmax),
            ]
        )
        self.B_pinv = np.linalg.pinv(self.B)
        self.n = params.n_rotors
        self.tmax = tmax
        self._cols: tuple[list[float], list[float], list[float]] | None = None

    def allocation(self, M_B: F64, F: float) -> F64:
        """Normalised rotor thrusts t (6,) in [0, 1] after desaturation."""
        # Plain floats over the six rotors (numpy's call overhead dominated at this size).
        if self._cols is None:
            P = self.B_pinv
            self._cols = (P[:, 0].tolist(), P[:, 1].tolist(), P[:, 2].tolist())
        p0, p1, p2 = self._cols
        mx, my, mz = float(M_B[0]), float(M_B[1]), float(M_B[2])
        t_rp = [a * mx + b * my for a, b in zip(p0, p1, strict=True)]
        t_y = [c * mz for c in p2]
        thr = max(0.0, float(F)) / (self.n * self.tmax)
        # 1) roll/pitch: if their spread exceeds the range, scale them down (keep the ratio).
        spread = max(t_rp) - min(t_rp)
        if spread > 1.0:
            t_rp = [x / spread for x in t_rp]
        # 2) thrust: shift it only as far as roll/pitch need to fit into [0, 1].
        lo, hi = -min(t_rp), 1.0 - max(t_rp)
        thr = min(max(thr, lo), hi)
        t = [thr + x for x in t_rp]
        # 3) yaw: largest scale s in [0, 1] that keeps every rotor in range, thrust untouched.
        s = 1.0
        for ti, yi in zip(t, t_y, strict=True):
            if yi > 1e-12:
                s = min(s, (1.0 - ti) / yi)
            elif yi < -1e-12:
                s = min(s, -ti / yi)
        s = max(0.0, s)
        return np.array([min(max(ti + s * yi, 0.0), 1.0) for ti, yi in zip(t, t_y, strict=True)])

    def mix(self, M_B: F64, F: float) -> F64:
        """Motor commands u (6,) in [0, 1] for the wrench (THR_MDL_FAC applied)."""
        return thrust_to_command(self.allocation(M_B, F), self.fac)

    def wrench(self, t: F64) -> F64:
        """[Mx, My, Mz, F] produced by normalised rotor thrusts t."""
        return np.asarray(self.B @ t, dtype=float)


def hover_thrust(params: HexParams, mass_kg: float, g: float = 9.80665) -> float:
    """Normalised collective thrust that holds ``mass_kg`` (linear-in-force thrust)."""
    return mass_kg * g / (params.n_rotors * params.max_thrust_per_rotor_N)


__all__ = ["HexMixer", "command_to_thrust", "hover_thrust", "thrust_to_command"]
