"""Reference rigid-body dynamics with CoM offset, eqs. (2)–(5), and an RK4 integrator.

State (Σ_I NED, Σ_B FRD, origin O at the hex-rotor CoM):
``p_I`` [m] and ``v_I`` [m/s] of O, ``R_IB`` (Σ_B → Σ_I), ``omega_B`` [rad/s].
Inputs: collective thrust ``F_N`` [N] acting at O along −z_B (the thrust force is −F R_IB e₃),
torque ``M_B`` [N·m] of the rotors in Σ_B (a couple: the same about O and C), CoM offset
``r_oc_B`` [m] (O → C in Σ_B), total mass ``m`` [kg], gravity ``g`` [m/s²], and the inertia
``I_C_B`` [kg m²] **about the system CoM C**, in Σ_B (``ArmModel.inertia_C``).

Eq. (5) is Euler's equation about C: the thrust acts at O, so about C it has the moment
(O − C) × (−F e₃) = r_OC × F e₃, and gravity, acting at C, has none. It is exact with the inertia
about C; with the inertia about O (``ArmModel.inertia_O`` = I_C + m (|r|² 1 − r rᵀ)) it would not
be (the m r × a_O coupling of an off-CoM reference point is missing), which a pinocchio
free-flyer test pins. As the paper assumes (slow arm), ṙ_OC terms are neglected: r_OC is held
constant over a step. Eq. (5) contains no ω̇ on its right side, eq. (3) does: ω̇ is computed from
(5) first and then substituted into (3).

This model is what the closed-loop tests and the SITL's reference checks integrate; the SITL itself
flies JSBSim.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.core.frames import E3, Mat3, Vec3, skew
from bridge.core.params import G0
from bridge.errors import InvalidInputError


@dataclass(frozen=True, slots=True)
class RigidBodyState:
    """(p_I, v_I, R_IB, omega_B); see the module docstring for frames and units."""

    p_I: Vec3
    v_I: Vec3
    R_IB: Mat3
    omega_B: Vec3

    @staticmethod
    def at_rest(p_I: Vec3 | None = None, R_IB: Mat3 | None = None) -> RigidBodyState:
        return RigidBodyState(
            np.zeros(3) if p_I is None else np.asarray(p_I, dtype=float),
            np.zeros(3),
            np.eye(3) if R_IB is None else np.asarray(R_IB, dtype=float),
            np.zeros(3),
        )


@dataclass(frozen=True, slots=True)
class RigidBodyStateDot:
    """Time derivative of :class:`RigidBodyState`: (ṗ_I, v̇_I, Ṙ_IB, ω̇_B)."""

    p_dot_I: Vec3
    v_dot_I: Vec3
    R_dot_IB: Mat3
    omega_dot_B: Vec3


def cross3(a: Vec3, b: Vec3) -> Vec3:
    """a × b for 3-vectors; ~10× cheaper than ``np.cross`` on single vectors (hot loops)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _finite(name: str, a: object, shape: tuple[int, ...]) -> np.ndarray:
    x = np.asarray(a, dtype=float)
    if x.shape != shape:
        raise InvalidInputError(f"{name} must have shape {shape}, got {x.shape}")
    if not np.isfinite(x).all():
        raise InvalidInputError(f"{name} is not finite")
    return x


def _check_inputs(
    state: RigidBodyState, F_N: float, M_B: Vec3, r_oc_B: Vec3, m: float, I_C_B: Mat3, g: float
) -> tuple[Vec3, Vec3, Mat3]:
    _finite("p_I", state.p_I, (3,))
    _finite("v_I", state.v_I, (3,))
    _finite("R_IB", state.R_IB, (3, 3))
    _finite("omega_B", state.omega_B, (3,))
    for name, x in (("F_N", F_N), ("m", m), ("g", g)):
        if not math.isfinite(float(x)):
            raise InvalidInputError(f"{name} is not finite: {x!r}")
    if m <= 0.0:
        raise InvalidInputError(f"mass must be > 0, got {m}")
    J = _finite("I_C_B", I_C_B, (3, 3))
    return _finite("M_B", M_B, (3,)), _finite("r_oc_B", r_oc_B, (3,)), J


def derivative(
    state: RigidBodyState,
    F_N: float,
    M_B: Vec3,
    r_oc_B: Vec3,
    m: float,
    I_C_B: Mat3,
    g: float = G0,
) -> RigidBodyStateDot:
    """Eqs. (2)–(5) → state derivative (``I_C_B``: inertia about C, see the module docstring)."""
    M, r, J = _check_inputs(state, F_N, M_B, r_oc_B, m, I_C_B, g)
    return _derivative(state.v_I, state.R_IB, state.omega_B, float(F_N), M, r, m, J, g)


def _derivative(
    v: Vec3, R: Mat3, w: Vec3, F: float, M: Vec3, r: Vec3, m: float, J: Mat3, g: float
) -> RigidBodyStateDot:
    Fe3 = np.array([0.0, 0.0, F])
    # eq. (5) about C: ω̇ = I_C⁻¹ (M − ω × I_C ω + r_OC × F e₃)
    w_dot = np.asarray(np.linalg.solve(J, M - cross3(w, J @ w) + cross3(r, Fe3)), dtype=np.float64)
    # eq. (3): v̇ = g e₃ − (F/m) R e₃ − R (ω̇ × r_OC + ω × (ω × r_OC))
    delta = cross3(w_dot, r) + cross3(w, cross3(w, r))
    v_dot = g * E3 - (F / m) * R[:, 2] - R @ delta
    # eq. (4): Ṙ = R S(ω); eq. (2): ṗ = v
    R_dot: Mat3 = R @ skew(w)
    return RigidBodyStateDot(v.copy(), v_dot, R_dot, w_dot)


def _orthonormalize(R: Mat3) -> Mat3:
    """Nearest rotation (polar decomposition via SVD): removes RK4's drift off SO(3)."""
    U, _, Vt = np.linalg.svd(R)
    Q: Mat3 = U @ Vt
    if np.linalg.det(Q) < 0.0:
        U[:, -1] = -U[:, -1]
        Q = U @ Vt
    return Q


def step(
    state: RigidBodyState,
    F_N: float,
    M_B: Vec3,
    r_oc_B: Vec3,
    m: float,
    I_C_B: Mat3,
    dt: float,
    g: float = G0,
) -> RigidBodyState:
    """One classical RK4 step of eqs. (2)–(5) with inputs held over ``dt`` [s]; R re-orthonormalised."""
    if not (math.isfinite(dt) and dt > 0.0):
        raise InvalidInputError(f"dt must be finite and > 0, got {dt!r}")
    M, r, J = _check_inputs(state, F_N, M_B, r_oc_B, m, I_C_B, g)
    F = float(F_N)
    p0, v0, R0, w0 = state.p_I, state.v_I, state.R_IB, state.omega_B

    k1 = _derivative(v0, R0, w0, F, M, r, m, J, g)
    h = 0.5 * dt
    k2 = _derivative(
        v0 + h * k1.v_dot_I, R0 + h * k1.R_dot_IB, w0 + h * k1.omega_dot_B, F, M, r, m, J, g
    )
    k3 = _derivative(
        v0 + h * k2.v_dot_I, R0 + h * k2.R_dot_IB, w0 + h * k2.omega_dot_B, F, M, r, m, J, g
    )
    k4 = _derivative(
        v0 + dt * k3.v_dot_I, R0 + dt * k3.R_dot_IB, w0 + dt * k3.omega_dot_B, F, M, r, m, J, g
    )
    s = dt / 6.0
    p = p0 + s * (k1.p_dot_I + 2 * k2.p_dot_I + 2 * k3.p_dot_I + k4.p_dot_I)
    v = v0 + s * (k1.v_dot_I + 2 * k2.v_dot_I + 2 * k3.v_dot_I + k4.v_dot_I)
    R = R0 + s * (k1.R_dot_IB + 2 * k2.R_dot_IB + 2 * k3.R_dot_IB + k4.R_dot_IB)
    w = w0 + s * (k1.omega_dot_B + 2 * k2.omega_dot_B + 2 * k3.omega_dot_B + k4.omega_dot_B)
    out = RigidBodyState(p, v, _orthonormalize(R), w)
    if not all(np.isfinite(x).all() for x in (out.p_I, out.v_I, out.R_IB, out.omega_B)):
        raise InvalidInputError("integration diverged (non-finite state); reduce dt")
    return out


def rotational_energy(state: RigidBodyState, I_B: Mat3) -> float:
    """½ ωᵀ I ω [J]: conserved by eq. (5) when M = 0 and F = 0 (torque-free body; test invariant)."""
    w = state.omega_B
    return 0.5 * float(w @ (np.asarray(I_B, dtype=float) @ w))
