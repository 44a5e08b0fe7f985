"""Velocity inverse kinematics of the 7-DoF arm: eqs. (26)–(28) (English & Maciejewski, ref. [23]).

    q̇_d = [ J_e^B(q) ; N_Jᵀ W ]⁻¹ [ V_d ; −α N_Jᵀ ∇f(q) ]                         (27)
    f(q) = 1 / (σ̄₁ σ̄₂ … σ̄₆ + ε),   σ̄_i singular values of J_W = D_T J_e^B D_J      (28)

J_e^B is 6×7 (eq. 26, from :class:`bridge.core.arm_model.ArmModel`), so null(J) is 1-D away from
singularities and the stacked matrix is 7×7. Its solution satisfies J q̇ = V_d exactly and, among
those, minimises ½ q̇ᵀ W q̇ + α ḟ: the self-motion descends f, i.e. moves away from singularities.

∇f is analytic: with P = ∏σ̄_i, ∂P/∂q_k = Σ_i (∏_{j≠i} σ̄_j) u_iᵀ (D_T ∂J/∂q_k D_J) v_i (no
division, so it stays finite at a singularity), ∂f/∂q_k = −∂P/∂q_k / (P + ε)², and ∂J/∂q_k of a
serial chain of revolute joints follows from J itself (see :func:`jacobian_derivatives`).

Where J loses rank the 7×7 system is singular: it is then solved by damped least squares
(singular-value filtering, damping growing as σ_min falls) and the result says so
(``IkResult.singular``). Joint-rate limits scale the whole q̇ (its direction is kept); joints
running into a position limit are slowed near the stop, saturated, and the task is re-solved with
the remaining joints (one joint fixed per pass).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from bridge.core import kernels
from bridge.core.arm_model import N_JOINTS, ArmModel
from bridge.core.linalg import solve_small as _solve_small
from bridge.core.linalg import svd_full as _svd_full
from bridge.errors import ConfigError, InvalidInputError
from bridge.types import F64


def _default_D_T() -> tuple[float, ...]:
    # Linear rows divided by the reach (0.534 m, Table II) so that J_W is dimensionless.
    L = 0.534
    return (1.0 / L, 1.0 / L, 1.0 / L, 1.0, 1.0, 1.0)


@dataclass(frozen=True)
class IkParams:
    """Gains and weights of eqs. (27)–(28).

    ``W_diag``: None = (min q̇_max / q̇_max)², i.e. rates measured against each servo's capacity,
    so the slow, heavy XM540 shoulder joints are the most expensive to move (which also keeps the
    CoM disturbance small). ``alpha`` [rad²/s per unit f-gradient] scales the self-motion.
    """

    alpha: float = 0.05
    W_diag: tuple[float, ...] | None = None
    D_T: tuple[float, ...] = field(default_factory=_default_D_T)
    D_J: tuple[float, ...] = (1.0,) * N_JOINTS
    eps: float = 1e-3  # ε of eq. (28): keeps f finite at a singularity
    sigma_damp: float = 0.02  # σ_min(J_W) below which the solve is damped (and flagged singular)
    lambda_max: float = 0.05  # damping at σ_min = 0
    limit_margin: float = 0.25  # [rad] from a position stop where joint rates start to be slowed
    max_null_rate: float = 0.5  # [rad/s] cap on the self-motion part (‖q̇_null‖∞)

    def __post_init__(self) -> None:
        vals = [self.alpha, self.eps, self.sigma_damp, self.lambda_max, self.limit_margin]
        if not all(math.isfinite(v) and v >= 0.0 for v in vals):
            raise ConfigError(f"IkParams: gains must be finite and >= 0: {self!r}")
        if self.eps <= 0.0 or self.limit_margin <= 0.0 or self.max_null_rate <= 0.0:
            raise ConfigError("IkParams: eps, limit_margin and max_null_rate must be > 0")
        if len(self.D_T) != 6 or len(self.D_J) != N_JOINTS:
            raise ConfigError("IkParams: D_T needs 6 entries, D_J needs 7")
        if any(d <= 0.0 for d in (*self.D_T, *self.D_J)):
            raise ConfigError("IkParams: D_T, D_J must be positive diagonals")
        if self.W_diag is not None and (
            len(self.W_diag) != N_JOINTS or any(not (w > 0.0) for w in self.W_diag)
        ):
            raise ConfigError("IkParams: W_diag needs 7 positive entries (W symmetric pos. def.)")


class IkResult(NamedTuple):
    """One solution of eq. (27) after limits. ``dq`` [rad/s]. (A named tuple: built every arm
    cycle, and a frozen dataclass costs several times as much.)"""

    dq: F64
    singular: bool  # damped solve: J q̇ = V_d is only approximated
    sigma_min: float  # smallest singular value of J_W
    f: float  # eq. (28) at q
    rate_scale: float  # uniform factor applied for the joint-rate limits (1 = none)
    saturated: tuple[int, ...]  # joints held at a position-limit bound
    residual: float  # ‖J q̇ − V_d‖ after everything


def jacobian_derivatives(J: F64) -> F64:
    """∂J/∂q_k for a serial chain of revolute joints, from its point Jacobian J = [J_v; J_ω].

    Returns H with H[k] = ∂J/∂q_k (7, 6, 7). Column j of J is [z_j × (p_e − p_j); z_j]; a joint
    k proximal to j (k < j) rotates that column rigidly: ∂J_j/∂q_k = [z_k × J_v,j; z_k × z_j];
    for k ≥ j only p_e moves: ∂J_v,j/∂q_k = z_j × J_v,k, ∂z_j/∂q_k = 0. Valid in any fixed frame.
    """
    Jv, Jw = J[:3], J[3:]  # (3, n) columns
    n = J.shape[1]
    # [·, k, j] entries, cross products written out (np.cross is slow on small broadcasts)
    zk_x_vj = _cross(Jw[:, :, None], Jv[:, None, :])
    zk_x_zj = _cross(Jw[:, :, None], Jw[:, None, :])
    zj_x_vk = _cross(Jw[:, None, :], Jv[:, :, None])
    prox = np.triu(np.ones((n, n), dtype=bool), 1)  # k < j
    H = np.empty((n, 6, n))
    H[:, :3, :] = np.transpose(np.where(prox, zk_x_vj, zj_x_vk), (1, 0, 2))
    H[:, 3:, :] = np.transpose(np.where(prox, zk_x_zj, 0.0), (1, 0, 2))
    return H


def _cross(a: F64, b: F64) -> F64:
    """Cross product along axis 0 with broadcasting over the other axes."""
    return np.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def objective(J: F64, D_T: F64, D_J: F64, eps: float) -> tuple[float, float]:
    """Eq. (28): (f, σ_min) of J_W = D_T J D_J."""
    s = np.linalg.svd(D_T[:, None] * J * D_J[None, :], compute_uv=False)
    return 1.0 / (float(np.prod(s[:6])) + eps), float(s[5])


def _analyse(J: F64, D_T: F64, D_J: F64, eps: float) -> tuple[float, F64, float, F64]:
    """(f, ∇f, σ_min, n): eq. (28) and its analytic gradient from one full SVD of J_W; n is a
    unit vector of null(J) (= D_J · null(J_W), unsigned)."""
    f, g, smin, n, _, _, _ = _analyse_svd(J, D_T, D_J, eps)
    return f, g, smin, n


def _analyse_svd(
    J: F64, D_T: F64, D_J: F64, eps: float
) -> tuple[float, F64, float, F64, F64, F64, F64]:
    """:func:`_analyse` plus the SVD it used, (U, s, Vt) of J_W.

    ∂P/∂q_k = Σ_i (∏_{j≠i} σ_j) ũ_iᵀ (∂J/∂q_k) w̃_i with ũ_i = D_T u_i = (a_i, b_i), w̃_i = D_J v_i.
    With :func:`jacobian_derivatives`' columns and the triple product, ũ_iᵀ ∂J/∂q_k w̃_i =
    (Σ_{j>k} w̃_ij J_v,j)·(a_i × z_k) + (Σ_{j>k} w̃_ij z_j)·(b_i × z_k)
    − (Σ_{j≤k} w̃_ij z_j)·(a_i × J_v,k). The sum over i moves inside the cross products: with
    (A_j, B_j) = Σ_i (∏_{l≠i} σ_l) w̃_ij ũ_i (one 7×6 product),
    ∂P/∂q_k = z_k · Σ_{j>k} (J_v,j × A_j + z_j × B_j) − J_v,k · Σ_{j≤k} (z_j × A_j):
    seven cross products and a running sum each way, in floats."""
    Jw = J * (D_T[:, None] * D_J[None, :])
    U, s, Vt = _svd_full(Jw)  # U 6×6, s 6, Vt 7×7
    sl = s.tolist()
    P = math.prod(sl)
    # ∏_{j≠i} σ_j without dividing by σ_i: prefix × suffix products
    n_s = len(sl)
    pre = [1.0] * n_s  # ∏_{j<i} σ_j
    for i in range(1, n_s):
        pre[i] = pre[i - 1] * sl[i - 1]
    others = pre[:]
    acc = 1.0  # ∏_{j>i} σ_j
    for i in range(n_s - 1, -1, -1):
        others[i] *= acc
        acc *= sl[i]
    # M[j] = (A_j, B_j) = Σ_i w̃_ij (∏_{l≠i} σ_l) ũ_i
    M = (Vt[:6].T * (D_J[:, None] * np.array(others)[None, :])) @ (U.T * D_T[None, :])
    jv0, jv1, jv2, z0, z1, z2 = J.tolist()
    n_j = len(jv0)
    t: list[tuple[float, float, float]] = []  # J_v,j × A_j + z_j × B_j
    c: list[tuple[float, float, float]] = []  # z_j × A_j
    for j, (a0, a1, a2, b0, b1, b2) in enumerate(M.tolist()):
        v0, v1, v2, w0, w1, w2 = jv0[j], jv1[j], jv2[j], z0[j], z1[j], z2[j]
        t.append(
            (
                v1 * a2 - v2 * a1 + w1 * b2 - w2 * b1,
                v2 * a0 - v0 * a2 + w2 * b0 - w0 * b2,
                v0 * a1 - v1 * a0 + w0 * b1 - w1 * b0,
            )
        )
        c.append((w1 * a2 - w2 * a1, w2 * a0 - w0 * a2, w0 * a1 - w1 * a0))
    dP = [0.0] * n_j
    s0 = s1 = s2 = 0.0  # Σ_{j>k} t_j
    for k in range(n_j - 1, -1, -1):
        dP[k] = z0[k] * s0 + z1[k] * s1 + z2[k] * s2
        t0, t1, t2 = t[k]
        s0, s1, s2 = s0 + t0, s1 + t1, s2 + t2
    s0 = s1 = s2 = 0.0  # Σ_{j≤k} c_j
    for k in range(n_j):
        c0, c1, c2 = c[k]
        s0, s1, s2 = s0 + c0, s1 + c1, s2 + c2
        dP[k] -= jv0[k] * s0 + jv1[k] * s1 + jv2[k] * s2
    f = 1.0 / (P + eps)
    ff = f * f
    n = D_J * Vt[6]
    n /= math.sqrt(float(n @ n))
    return f, np.array([-d * ff for d in dP]), sl[-1], n, U, s, Vt


def _analyse_reference(J: F64, D_T: F64, D_J: F64, eps: float) -> tuple[float, F64, float, F64]:
    """:func:`_analyse` through the full ∂J/∂q tensor (slower; kept to check the fast form)."""
    Jw = D_T[:, None] * J * D_J[None, :]
    U, s, Vt = np.linalg.svd(Jw, full_matrices=True)
    P = float(np.prod(s))
    pre = np.concatenate([[1.0], np.cumprod(s[:-1])])
    suf = np.concatenate([np.cumprod(s[::-1][:-1])[::-1], [1.0]])
    others = pre * suf
    dA = D_T[None, :, None] * jacobian_derivatives(J) * D_J[None, None, :]
    G = np.einsum("kii->ki", U.T[None, :, :] @ dA @ Vt[:6].T[None, :, :])
    dP = G @ others
    f = 1.0 / (P + eps)
    n = D_J * Vt[6]
    n /= np.linalg.norm(n)
    return f, -dP * f * f, float(s[-1]), n


def objective_and_gradient(J: F64, D_T: F64, D_J: F64, eps: float) -> tuple[float, F64, float]:
    """(f, ∇f (7,), σ_min) of eq. (28), ∇f analytic (module docstring)."""
    f, g, smin, _ = _analyse(J, D_T, D_J, eps)
    return f, g, smin


def null_space_vector(J: F64, prev: F64 | None = None) -> F64:
    """Unit spanning vector N_J of null(J) (6×7, rank 6), with a continuous sign: det([J; N_Jᵀ])
    > 0 (the signed 6×6 minors of J point this way). Near a rank loss that determinant vanishes;
    then the sign follows ``prev`` if given. Eq. (27) itself does not depend on the sign."""
    _, _, Vt = np.linalg.svd(J)
    n: F64 = np.array(Vt[-1], dtype=float)
    d = float(np.linalg.det(np.vstack([J, n[None, :]])))
    if prev is not None and abs(d) < 1e-9:
        if float(n @ prev) < 0.0:
            n = -n
    elif d < 0.0:
        n = -n
    return n


def damping_sq(sigma_min: float, sigma_damp: float, lambda_max: float) -> float:
    """λ² of the damped least squares below ``sigma_damp``: λ_max² (1 − σ_min/σ_damp)², zero
    with zero slope at σ_min = σ_damp (so q̇ and its derivative along q are continuous across the
    switch), λ_max² at σ_min = 0 (Nakamura & Hanafusa's schedule)."""
    if sigma_min >= sigma_damp:
        return 0.0
    u = 1.0 - max(0.0, sigma_min) / sigma_damp
    return lambda_max * lambda_max * u * u


def _damped_solve(A: F64, b: F64, sigma_damp: float, lambda_max: float) -> tuple[F64, bool, float]:
    """x ≈ A⁻¹ b by SVD; damped least squares when σ_min(A) < sigma_damp."""
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    smin = float(s[-1]) if s.size else 0.0
    if smin >= sigma_damp:
        return Vt.T @ ((U.T @ b) / s), False, smin
    lam2 = damping_sq(smin, sigma_damp, lambda_max)
    return Vt.T @ ((s / (s * s + lam2)) * (U.T @ b)), True, smin


def _solve_limited(A: F64, b: F64, sigma_damp: float, lambda_max: float) -> F64:
    """:func:`_damped_solve`'s x, without its SVD when A is square and clearly well conditioned:
    σ_min(A) = 1/‖A⁻¹‖₂ ≥ 1/‖A⁻¹‖_F, so 1/‖A⁻¹‖_F ≥ sigma_damp means the undamped branch, whose
    solution is then A⁻¹ b. Otherwise (or if A is singular) the SVD decides as before."""
    if A.shape[0] == A.shape[1]:
        try:
            A_inv = np.linalg.inv(A)
        except np.linalg.LinAlgError:
            A_inv = None
        if A_inv is not None:
            fro2 = float(A_inv.ravel() @ A_inv.ravel())
            if fro2 * sigma_damp * sigma_damp <= 1.0:
                x: F64 = A_inv @ b
                return x
    return _damped_solve(A, b, sigma_damp, lambda_max)[0]


def _scale_to_rates(dq: F64, dq_max: F64) -> tuple[F64, float]:
    """dq scaled by one factor s ≤ 1 so that |dq_i| ≤ dq_max_i; (dq, s)."""
    rmax = max((abs(dq) / dq_max).tolist())
    if rmax <= 1.0:
        return dq.copy(), 1.0
    return dq / rmax, 1.0 / rmax


class ArmIk:
    """Eq. (27) with the singularity-avoiding objective (28) on an :class:`ArmModel`."""

    def __init__(self, arm: ArmModel, params: IkParams | None = None) -> None:
        self.arm = arm
        self.params = params if params is not None else IkParams()
        p = self.params
        dqm = arm.dq_max
        w = (float(dqm.min()) / dqm) ** 2 if p.W_diag is None else np.asarray(p.W_diag, float)
        self.W_diag: F64 = np.asarray(w, dtype=float)
        self.D_T: F64 = np.asarray(p.D_T, dtype=float)
        self.D_J: F64 = np.asarray(p.D_J, dtype=float)
        self._DTDJ: F64 = self.D_T[:, None] * self.D_J[None, :]
        # the compiled kernel's constants (kernels.ik_step)
        self._k_C: F64 = np.zeros((6, N_JOINTS))
        self._k_C[0, :6] = self.D_T
        self._k_C[1:] = (self.D_J, self.W_diag, arm.q_lower, arm.q_upper, arm.dq_max)
        self._k_g: F64 = np.array(
            [p.eps, p.max_null_rate, p.sigma_damp, p.lambda_max, p.limit_margin]
        )
        # the last call's Vᵀ of J_W: the kernel's Jacobi SVD starts from it (q moves little
        # between calls: one or two sweeps); only the rounding of the result depends on it
        self._k_Vt: F64 = np.eye(N_JOINTS)

    # ---------------------------------------------------------------- objective (eq. 28)
    def objective(self, q: object) -> float:
        """f(q) of eq. (28)."""
        return objective(self.arm.jacobian(q), self.D_T, self.D_J, self.params.eps)[0]

    def objective_and_gradient(self, q: object) -> tuple[float, F64]:
        """(f(q), ∇f(q)) of eq. (28), gradient analytic."""
        f, g, _ = objective_and_gradient(self.arm.jacobian(q), self.D_T, self.D_J, self.params.eps)
        return f, g

    # ---------------------------------------------------------------- eq. (27)
    def solve(self, q: object, V_d: object, alpha: float | None = None) -> IkResult:
        """q̇_d [rad/s] for the desired end-effector twist V_d = [v_e,d^B; ω_e,d^B] (Σ_B, m/s and
        rad/s) at joint angles q [rad], then joint-rate and position limits."""
        J = self.arm.jacobian(q)  # validates q
        qa = np.asarray(q, dtype=float)
        V = np.asarray(V_d, dtype=float)
        # one float sum is finite iff every entry is (overflow aside, then checked exactly)
        if V.shape != (6,) or (not math.isfinite(sum(V.tolist())) and not np.all(np.isfinite(V))):
            raise InvalidInputError(f"V_d must be a finite (6,) twist, got {V_d!r}")
        p = self.params
        a = p.alpha if alpha is None else float(alpha)
        if not math.isfinite(a) or a < 0.0:
            raise InvalidInputError(f"alpha must be finite and >= 0, got {alpha!r}")

        if kernels.ENABLED:
            # J_W's SVD by one-sided Jacobi inside the kernel (LAPACK's call costs more than the
            # whole kernel); LAPACK's if it reports a failure (rank < 5, no convergence)
            ok_svd, dq0, d_lim, f, smin, scale, ok, res = kernels.ik_step_jw(
                J, self._DTDJ, V, qa, a, self._k_C, self._k_g, self._k_Vt
            )
            if not ok_svd:
                U, s, Vt = _svd_full(J * self._DTDJ)
                dq0, d_lim, f, smin, scale, ok, res = kernels.ik_step(
                    J, U, s, Vt, V, qa, a, self._k_C, self._k_g
                )
            sat: tuple[int, ...] = ()
            if not ok:
                d_lim, scale, sat = self._apply_limits_saturating(qa, J, V, dq0)
                e = J @ d_lim - V
                res = math.sqrt(float(e @ e))
            return IkResult(d_lim, smin < p.sigma_damp, smin, f, scale, sat, res)
        f, grad, smin, n, U, s, Vt = _analyse_svd(J, self.D_T, self.D_J, p.eps)
        Wn = self.W_diag * n
        # self-motion rhs, capped so a steep ∇f near a singularity cannot demand huge rates
        c = -a * float(n @ grad)
        nWn = float(n @ Wn)
        c_max = p.max_null_rate * nWn / max(max(map(abs, n.tolist())), 1e-12)
        c = max(-c_max, min(c_max, c))
        # eq. (27): [J; (W n)ᵀ] q̇ = [V_d; c]. Damping is decided on J_W's σ_min (the physical
        # rank measure), applied to that 7×7 system's SVD.
        dq: F64
        if smin >= p.sigma_damp:
            # A q̇ = b from the SVD already at hand: with J = D_T⁻¹ U Σ V₆ᵀ D_J⁻¹ (J_W's SVD),
            # x = D_J V₆ Σ⁻¹ Uᵀ D_T V solves J x = V, null(J) is n, and the last row fixes the
            # multiple of n: q̇ = x + λ n, λ = (c − (W n)·x) / (W n)·n. Equal to solving A (J has
            # full rank here: σ_min ≥ sigma_damp).
            x = self.D_J * ((U.T @ (self.D_T * V)) / s @ Vt[:6])
            dq = x + ((c - float(Wn @ x)) / nWn) * n
            singular = False
        else:
            A: F64 = np.empty((N_JOINTS, N_JOINTS))
            A[:6] = J
            A[6] = Wn
            b: F64 = np.empty(N_JOINTS)
            b[:6] = V
            b[6] = c
            lam2 = damping_sq(smin, p.sigma_damp, p.lambda_max)
            # Damped least squares V diag(σ/(σ² + λ²)) Uᵀ b = (AᵀA + λ²I)⁻¹ Aᵀ b: the normal
            # equations give the same x as the SVD for a fraction of its cost. Just below the
            # switch λ² is tiny: the undamped system is still well conditioned there (σ_min of
            # A is near sigma_damp), so the normal equations stay solvable.
            AtA = A.T @ A
            AtA.ravel()[:: N_JOINTS + 1] += lam2
            dq = _solve_small(AtA, A.T @ b)
            singular = True

        dq, scale, sat = self._apply_limits(qa, J, V, dq)
        e = J @ dq - V
        res = math.sqrt(float(e @ e))
        return IkResult(dq, singular, smin, f, scale, sat, res)

    # ---------------------------------------------------------------- limits
    def joint_rate_bounds(self, q: F64) -> tuple[F64, F64]:
        """(lb, ub) [rad/s] allowed per joint: ±q̇_max, tapered to 0 linearly over
        ``limit_margin`` towards a position stop; a joint past a stop may only move back."""
        arm = self.arm
        m = self.params.limit_margin
        # np.minimum/np.maximum: same as np.clip, a fraction of its call cost
        up = np.minimum(np.maximum((arm.q_upper - q) / m, 0.0), 1.0)
        dn = np.minimum(np.maximum((q - arm.q_lower) / m, 0.0), 1.0)
        return -arm.dq_max * dn, arm.dq_max * up

    def _apply_limits(self, q: F64, J: F64, V: F64, dq: F64) -> tuple[F64, float, tuple[int, ...]]:
        arm = self.arm
        # Common case first, in floats: after the uniform rate scaling no joint violates its
        # (tapered) bounds, so nothing is saturated. Same arithmetic as below.
        # min/max written as conditional expressions with the builtins' own comparisons (same
        # result for every float, NaN and −0.0 included; the calls cost more than the arithmetic)
        m = self.params.limit_margin
        d = dq.tolist()
        dm = arm.dq_max.tolist()
        rmax = abs(d[0]) / dm[0]
        for x, y in zip(d[1:], dm[1:], strict=True):
            r = abs(x) / y
            if r > rmax:
                rmax = r
        sc = 1.0 if rmax <= 1.0 else 1.0 / rmax
        if rmax > 1.0:
            d = [x / rmax for x in d]
        for x, qi, lo, hi, y in zip(
            d, q.tolist(), arm.q_lower.tolist(), arm.q_upper.tolist(), dm, strict=True
        ):
            u = (hi - qi) / m
            u = 0.0 if u < 0.0 else u
            ub = y * (1.0 if u > 1.0 else u)
            w = (qi - lo) / m
            w = 0.0 if w < 0.0 else w
            lb = -y * (1.0 if w > 1.0 else w)
            o_hi, o_lo = x - ub, lb - x
            if (o_lo if o_lo > o_hi else o_hi) > 1e-12:
                break
        else:
            return np.array(d), sc, ()
        return self._apply_limits_saturating(q, J, V, dq)

    def _apply_limits_saturating(
        self, q: F64, J: F64, V: F64, dq: F64
    ) -> tuple[F64, float, tuple[int, ...]]:
        arm = self.arm
        lb, ub = self.joint_rate_bounds(q)
        sat: list[int] = []
        # Rate limits first: one uniform factor keeps the direction of q̇.
        dq, scale = _scale_to_rates(dq, arm.dq_max)
        # Position limits (only the taper near a stop can still be violated now): saturate the
        # worst offender, re-solve the task with the others (W-weighted damped least squares),
        # repeat; then the rate limits once more (bounds contain 0, so scaling keeps them).
        for _ in range(N_JOINTS):
            over = np.maximum(dq - ub, lb - dq)
            if sat:
                over[sat] = -np.inf
            k = int(np.argmax(over))
            if over[k] <= 1e-12:
                break
            sat.append(k)
            dq[k] = ub[k] if dq[k] > ub[k] else lb[k]
            free = [i for i in range(N_JOINTS) if i not in sat]
            if not free:
                break
            r = scale * V - J[:, sat] @ dq[sat]
            wi = 1.0 / np.sqrt(self.W_diag[free])  # q̇_f = W^-1/2 x
            x = _solve_limited(
                J[:, free] * wi[None, :], r, self.params.sigma_damp, self.params.lambda_max
            )
            dq[free] = wi * x
        if sat:
            dq, s2 = _scale_to_rates(dq, arm.dq_max)
            scale *= s2
            dq = np.clip(dq, np.minimum(lb, 0.0), np.maximum(ub, 0.0))
        return dq, scale, tuple(sorted(sat))
