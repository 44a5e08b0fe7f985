"""A small rigid-body hex-rotor for testing the FC without the JSBSim FDM.

Paper eqs. (3)–(5) with the CoM offset r_OC^B: gravity acts at C, so it adds the torque
r_OC × m R^T g e₃ about O (eq. 5 writes F e₃ for m g R^T e₃, equal in hover); the translational
terms of eq. (3) are kept. First-order motors, the THR_MDL_FAC thrust law, yaw drag torque and a
flat floor (NED z = 0) that the landing gear rests on. Semi-implicit Euler; call at ≥ 500 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bridge.core.frames import E3, exp_so3, rot_to_quat
from bridge.core.params import G0, HexParams
from bridge.types import F64
from sim.fc.mixer import HexMixer, command_to_thrust


@dataclass
class RigidHexState:
    """What the world knows (same field names as the FDM's TruthState)."""

    t: float
    p_I: F64
    v_I: F64
    q_IB: F64
    omega_B: F64
    acc_B: F64  # specific force at O in Σ_B [m/s²] (accelerometer truth)
    R_IB: F64 = field(default_factory=lambda: np.eye(3))


class RigidHex:
    def __init__(
        self,
        params: HexParams | None = None,
        mass_kg: float | None = None,
        r_oc_B: F64 | None = None,
        g: float = G0,
        p0_I: F64 | None = None,
        dt: float = 0.002,
    ) -> None:
        self.dt = dt
        self.hp = params or HexParams()
        self.m = self.hp.mass_kg if mass_kg is None else mass_kg
        self.J = self.hp.inertia_matrix()
        self.J_inv = np.linalg.inv(self.J)
        self.r_oc = np.zeros(3) if r_oc_B is None else np.asarray(r_oc_B, float)
        self.g = g
        self.mixer = HexMixer(self.hp)
        self.gear_z = self.hp.gear_height_m
        self.p = np.array([0.0, 0.0, -self.gear_z]) if p0_I is None else np.array(p0_I, float)
        self.v = np.zeros(3)
        self.R = np.eye(3)
        self.w = np.zeros(3)
        self.wdot = np.zeros(3)
        self.t_rotor = np.zeros(self.hp.n_rotors)
        self.acc_B = -g * E3
        self.t = 0.0

    def step(self, u: F64, dt: float | None = None) -> None:
        dt = self.dt if dt is None else dt
        hp = self.hp
        t_cmd = command_to_thrust(np.asarray(u, float), hp.thrust_model_factor)
        tau = np.where(t_cmd > self.t_rotor, hp.motor_tau_up_s, hp.motor_tau_down_s)
        self.t_rotor += (t_cmd - self.t_rotor) * (1.0 - np.exp(-dt / tau))
        Mx, My, Mz, F = self.mixer.wrench(self.t_rotor)
        M = np.array([Mx, My, Mz])
        Rg_B = self.R.T @ (self.g * E3)
        # eq. (5): gravity at C gives r_OC × m g (in Σ_B) about O.
        M_tot = M + np.cross(self.r_oc, self.m * Rg_B) - np.cross(self.w, self.J @ self.w)
        self.wdot = self.J_inv @ M_tot
        # eq. (3): v̇ = g e₃ − F/m R e₃ − R(ω̇ × r + ω × (ω × r)).
        coriolis = np.cross(self.wdot, self.r_oc) + np.cross(self.w, np.cross(self.w, self.r_oc))
        a_I = self.g * E3 - (F / self.m) * (self.R @ E3) - self.R @ coriolis
        self.w = self.w + self.wdot * dt
        self.R = self.R @ exp_so3(self.w * dt)
        self.v = self.v + a_I * dt
        self.p = self.p + self.v * dt
        # Floor: the gear cannot go below z = 0; on contact the vehicle sits level and still.
        z_floor = -self.gear_z
        if self.p[2] >= z_floor:
            self.p[2] = z_floor
            if self.v[2] > 0:
                self.v[:] = 0.0
                a_I = np.zeros(3)
            if self.m * self.g > F:
                self.v[:2] = 0.0
                self.w[:] = 0.0
                psi = np.arctan2(self.R[1, 0], self.R[0, 0])
                c, s = np.cos(psi), np.sin(psi)
                self.R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
                a_I = np.zeros(3)
        u_, _, vt = np.linalg.svd(self.R)
        self.R = u_ @ vt
        self.acc_B = self.R.T @ (a_I - self.g * E3)
        self.t += dt

    @property
    def r_oc_B(self) -> F64:
        return self.r_oc.copy()

    def state(self) -> RigidHexState:
        return RigidHexState(
            self.t,
            self.p.copy(),
            self.v.copy(),
            rot_to_quat(self.R),
            self.w.copy(),
            self.acc_B.copy(),
            self.R.copy(),
        )
