"""Eqs. (27)–(28): the task is met exactly, the self-motion descends f, ∇f and ∂J/∂q against
finite differences, limits and singular configurations."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from bridge.core import kernels
from bridge.core.arm_ik import (
    ArmIk,
    IkParams,
    jacobian_derivatives,
    null_space_vector,
    objective,
)
from bridge.core.arm_model import Q_READY, Q_STOW, ArmModel
from bridge.errors import ConfigError, InvalidInputError

ARM = ArmModel.load()
IK = ArmIk(ARM)


def q_strategy(margin: float = 0.3) -> st.SearchStrategy[np.ndarray]:
    lo, hi = ARM.q_lower + margin, ARM.q_upper - margin
    return st.tuples(*[st.floats(float(a), float(b)) for a, b in zip(lo, hi, strict=True)]).map(
        np.array
    )


twist = st.tuples(*[st.floats(-0.3, 0.3)] * 6).map(np.array)


def sigma_min(q: np.ndarray) -> float:
    return objective(ARM.jacobian(q), IK.D_T, IK.D_J, IK.params.eps)[1]


@settings(max_examples=80, deadline=None)
@given(q_strategy(), twist)
def test_task_met_exactly_when_feasible(q: np.ndarray, V: np.ndarray) -> None:
    assume(sigma_min(q) > 0.05)
    # small twist: no rate limit, and a generous position margin
    V = V * 0.1
    r = IK.solve(q, V, alpha=0.0)
    J = ARM.jacobian(q)
    assert not r.singular
    if not r.saturated and r.rate_scale == 1.0:
        assert np.allclose(J @ r.dq, V, atol=1e-10)
        # with α = 0, eq. (27) is the W-weighted minimum-norm solution: q̇ = W⁻¹Jᵀ(JW⁻¹Jᵀ)⁻¹V
        Wi = np.diag(1.0 / IK.W_diag)
        dq_ref = Wi @ J.T @ np.linalg.solve(J @ Wi @ J.T, V)
        assert np.allclose(r.dq, dq_ref, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(q_strategy(), twist)
def test_null_space_term_keeps_the_task(q: np.ndarray, V: np.ndarray) -> None:
    assume(sigma_min(q) > 0.05)
    V = V * 0.1
    r0 = IK.solve(q, V, alpha=0.0)
    r1 = IK.solve(q, V)
    assume(not r0.saturated and not r1.saturated and r0.rate_scale == r1.rate_scale == 1.0)
    J = ARM.jacobian(q)
    assert np.allclose(J @ r1.dq, V, atol=1e-10)
    # the difference is pure self-motion
    n = null_space_vector(J)
    d = r1.dq - r0.dq
    assert np.allclose(d, (d @ n) * n, atol=1e-10)


@settings(max_examples=60, deadline=None)
@given(q_strategy())
def test_self_motion_descends_f(q: np.ndarray) -> None:
    assume(sigma_min(q) > 0.03)
    f0, g = IK.objective_and_gradient(q)
    r = IK.solve(q, np.zeros(6))
    assume(float(np.linalg.norm(r.dq)) > 1e-6 and not r.saturated)
    # first order: ḟ = ∇f·q̇ = −α (nᵀ∇f)² / nᵀWn ≤ 0
    assert float(g @ r.dq) < 0.0
    h = 1e-5 / float(np.max(np.abs(r.dq)))  # a 1e-5 rad step along the self-motion
    assume(-float(g @ r.dq) * h > 1e-8)  # not at a stationary point of f along null(J)
    assert IK.objective(q + h * r.dq) < f0
    assert np.allclose(ARM.jacobian(q) @ r.dq, 0.0, atol=1e-10)


def test_self_motion_integrated_lowers_f_and_holds_the_ee() -> None:
    # near the shoulder singularity (shoulder roll ∥ upper-arm roll when the upper arm is
    # horizontal), which the elbow swivel can move away from
    q = np.array([0.3, 1.4, 0.5, 1.0, 0.4, 0.8, 0.2])
    p0, R0 = ARM.fk(q)
    f0 = IK.objective(q)
    dt = 0.01
    for _ in range(200):
        q = q + dt * IK.solve(q, np.zeros(6)).dq
    p1, R1 = ARM.fk(q)
    assert IK.objective(q) < 0.97 * f0
    assert np.linalg.norm(p1 - p0) < 2e-3  # Euler drift only
    assert np.linalg.norm(pin.log3(R1 @ R0.T)) < 5e-3


@settings(max_examples=40, deadline=None)
@given(q_strategy(0.05))
def test_gradient_vs_central_differences(q: np.ndarray) -> None:
    assume(sigma_min(q) > 1e-3)  # f has a kink where σ̄₆ = |…| crosses zero (rank loss)
    f, g = IK.objective_and_gradient(q)
    h = 1e-6
    fd = np.array(
        [(IK.objective(q + h * e) - IK.objective(q - h * e)) / (2 * h) for e in np.eye(7)]
    )
    assert np.allclose(g, fd, rtol=1e-5, atol=1e-5 * max(1.0, float(np.max(np.abs(fd)))))
    assert math.isclose(f, IK.objective(q))


@settings(max_examples=40, deadline=None)
@given(q_strategy(0.0))
def test_jacobian_derivatives_vs_finite_differences(q: np.ndarray) -> None:
    H = jacobian_derivatives(ARM.jacobian(q))
    h = 1e-6
    for k in range(7):
        e = np.zeros(7)
        e[k] = h
        fd = (ARM.jacobian(q + e) - ARM.jacobian(q - e)) / (2 * h)
        assert np.allclose(H[k], fd, atol=1e-8)


def test_jacobian_derivatives_match_pinocchio_time_variation() -> None:
    # with q̇ = e_k, dJ/dt (LOCAL_WORLD_ALIGNED, frame ee) is ∂J/∂q_k in the arm_base axes
    q = Q_READY + 0.2
    H = jacobian_derivatives(ARM.jacobian(q))
    m = ARM.model
    d = m.createData()
    for k in range(7):
        v = np.zeros(7)
        v[k] = 1.0
        pin.computeJointJacobiansTimeVariation(m, d, q, v)
        pin.updateFramePlacements(m, d)
        dJ = pin.getFrameJacobianTimeVariation(
            m, d, ARM.ee_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        # LOCAL_WORLD_ALIGNED dJ/dt also contains the frame-origin velocity shift; compare via
        # the time derivative of the point Jacobian: d/dt[J] = Σ_k ∂J/∂q_k q̇_k
        assert np.allclose(H[k][3:], dJ[3:], atol=1e-9)
        assert np.allclose(H[k][:3], dJ[:3], atol=1e-9)


def test_null_space_vector_sign_is_continuous() -> None:
    q = Q_READY + np.array([0.2, 0.1, 0.3, 0.0, -0.2, 0.1, 0.4])
    dq = np.array([0.3, -0.2, 0.5, 0.1, 0.2, -0.4, 0.1])
    prev = null_space_vector(ARM.jacobian(q))
    for i in range(1, 100):
        J = ARM.jacobian(q + 0.01 * i * dq)
        n = null_space_vector(J)
        assert np.allclose(J @ n, 0.0, atol=1e-12)
        assert math.isclose(float(np.linalg.norm(n)), 1.0)
        assert float(n @ prev) > 0.9  # no sign flip between neighbours
        prev = n


@pytest.mark.parametrize(
    "q",
    [
        np.zeros(7),  # arm straight down: elbow extended and three roll axes aligned
        np.array([0.0, 0.7, 0.0, 0.0, 0.0, 0.0, 0.0]),  # straight arm tilted forward
        np.array([0.0, 0.3, 0.0, 1.2, 0.0, 0.0, 0.0]),  # forearm and wrist roll aligned
        np.array([0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0]),  # shoulder roll ∥ upper-arm roll
    ],
)
def test_singular_configurations_without_nan(q: np.ndarray) -> None:
    V = np.array([0.1, -0.05, 0.2, 0.3, 0.1, -0.2])
    r = IK.solve(q, V)
    assert np.all(np.isfinite(r.dq))
    assert np.all(np.abs(r.dq) <= ARM.dq_max + 1e-12)
    f, g = IK.objective_and_gradient(q)
    assert math.isfinite(f) and np.all(np.isfinite(g))
    if r.sigma_min < IK.params.sigma_damp:
        assert r.singular
    # damped least squares still goes "the right way": the achieved twist correlates with V_d
    Vr = ARM.jacobian(q) @ r.dq
    assert float(Vr @ V) > 0.0


def test_rate_limits_scale_uniformly() -> None:
    q = Q_READY.copy()
    V = np.array([2.0, 0.5, -1.0, 0.0, 0.0, 0.0])  # far beyond what the servos can do
    r0 = IK.solve(q, V * 1e-3, alpha=0.0)
    r = IK.solve(q, V, alpha=0.0)
    assert r.rate_scale < 1.0
    assert math.isclose(float(np.max(np.abs(r.dq) / ARM.dq_max)), 1.0, rel_tol=1e-9)
    # same direction as the unconstrained solution
    u0 = r0.dq / np.linalg.norm(r0.dq)
    u = r.dq / np.linalg.norm(r.dq)
    assert np.allclose(u, u0, atol=1e-9)
    # and the achieved twist is the scaled request
    assert np.allclose(ARM.jacobian(q) @ r.dq, r.rate_scale * V, atol=1e-9)


def test_position_limit_stops_the_joint_and_the_others_keep_the_task() -> None:
    q = Q_READY.copy()
    q[3] = ARM.q_upper[3] - 1e-4  # elbow at its stop
    # the twist a pure elbow flexion would make: its minimum-norm solution flexes the elbow
    J = ARM.jacobian(q)
    V = 0.05 * J[:, 3] / np.linalg.norm(J[:, 3])
    Wi = np.diag(1.0 / IK.W_diag)
    assert (Wi @ J.T @ np.linalg.solve(J @ Wi @ J.T, V))[3] > 0.0
    r = IK.solve(q, V, alpha=0.0)
    assert 3 in r.saturated
    lb, ub = IK.joint_rate_bounds(q)
    assert r.dq[3] <= ub[3] + 1e-12 and ub[3] < 0.01
    assert np.all(r.dq >= lb - 1e-12) and np.all(r.dq <= ub + 1e-12)
    # the other six joints re-solve the task: at least as good as clamping the elbow alone, and
    # the least-squares optimum over the free joints (the elbow is the only joint that changes
    # the shoulder-wrist distance, so an exact solution does not exist here)
    free = [0, 1, 2, 4, 5, 6]
    dq_clamp = Wi @ J.T @ np.linalg.solve(J @ Wi @ J.T, V)
    dq_clamp[3] = r.dq[3]
    assert r.residual < np.linalg.norm(J @ dq_clamp - V)
    x, *_ = np.linalg.lstsq(J[:, free], V - J[:, 3] * r.dq[3], rcond=None)
    assert r.residual <= np.linalg.norm(J[:, free] @ x - (V - J[:, 3] * r.dq[3])) + 1e-4


def test_position_limit_roll_joint_is_compensated_exactly() -> None:
    # a roll joint at its stop: the remaining six joints can still make the twist
    q = Q_READY + np.array([0.2, 0.1, 0.0, 0.0, 0.3, 0.1, 0.2])
    q[2] = ARM.q_upper[2] - 1e-4
    J = ARM.jacobian(q)
    V = 0.05 * J[:, 2] / np.linalg.norm(J[:, 2])
    r = IK.solve(q, V, alpha=0.0)
    assert 2 in r.saturated
    assert r.residual < 1e-9
    assert r.dq[2] <= IK.joint_rate_bounds(q)[1][2] + 1e-12


def test_joint_beyond_limit_only_moves_back() -> None:
    q = Q_STOW.copy()
    q[3] = ARM.q_upper[3] + 0.01
    lb, ub = IK.joint_rate_bounds(q)
    assert ub[3] == 0.0 and lb[3] < 0.0
    for V in np.eye(6) * 0.05:
        r = IK.solve(q, V)
        assert r.dq[3] <= 1e-12


def test_bad_inputs() -> None:
    with pytest.raises(InvalidInputError):
        IK.solve(Q_READY, np.array([0, 0, math.nan, 0, 0, 0]))
    with pytest.raises(InvalidInputError):
        IK.solve(Q_READY, np.zeros(5))
    with pytest.raises(InvalidInputError):
        IK.solve(np.full(7, math.inf), np.zeros(6))
    with pytest.raises(ConfigError):
        IkParams(W_diag=(1.0, 1.0, 1.0, 1.0, 1.0, 1.0, -1.0))
    with pytest.raises(ConfigError):
        IkParams(eps=0.0)


def test_benchmark_print() -> None:
    import time

    n = 500
    t0 = time.perf_counter()
    for _ in range(n):
        IK.solve(Q_READY, np.array([0.05, 0.0, 0.02, 0.0, 0.1, 0.0]))
    print(f"ArmIk.solve: {(time.perf_counter() - t0) / n * 1e6:.0f} us/call")


# --- direct LAPACK gufuncs (SVD, solve) against numpy.linalg ------------------------------------


def test_svd_full_and_solve_small_match_numpy() -> None:
    from bridge.core.arm_ik import _solve_small, _svd_full

    rng = np.random.default_rng(2)
    for _ in range(100):
        A = rng.normal(size=(6, 7))
        for M in (A, A * 1e-9, np.vstack([A[:5], A[4:5] * (1 + 1e-13)])):  # incl. rank 5
            for x, y in zip(_svd_full(M), np.linalg.svd(M, full_matrices=True), strict=True):
                assert np.array_equal(x, y)
        B = rng.normal(size=(7, 7))
        AtA = B.T @ B
        AtA.ravel()[::8] += rng.uniform(1e-6, 1e-2)
        b = rng.normal(size=7)
        assert np.array_equal(_solve_small(AtA, b), np.linalg.solve(AtA, b))
    assert [x.shape for x in _svd_full(np.zeros((6, 7)))] == [(6, 6), (6,), (7, 7)]
    with pytest.warns(RuntimeWarning), pytest.raises(np.linalg.LinAlgError):
        _solve_small(np.zeros((7, 7)), np.ones(7))


@settings(max_examples=40, deadline=None)
@given(q_strategy(0.0), twist)
def test_solve_same_as_with_numpy_linalg(q: np.ndarray, V: np.ndarray) -> None:
    """IK through the direct gufuncs and through numpy.linalg: same result (both branches; the
    numpy forms: the compiled kernel takes its SVD from neither)."""
    import bridge.core.arm_ik as ik_mod

    svd, sol, jit = ik_mod._svd_full, ik_mod._solve_small, kernels.ENABLED
    try:
        kernels.ENABLED = False
        new = IK.solve(q, V)
        ik_mod._svd_full = lambda A: np.linalg.svd(A, full_matrices=True)  # type: ignore[assignment]
        ik_mod._solve_small = np.linalg.solve
        ref = IK.solve(q, V)
    finally:
        ik_mod._svd_full, ik_mod._solve_small, kernels.ENABLED = svd, sol, jit
    assert new.singular == ref.singular and new.saturated == ref.saturated
    assert np.allclose(new.dq, ref.dq, rtol=1e-12, atol=1e-15)
    assert new.sigma_min == ref.sigma_min and new.f == ref.f


def test_solve_same_as_numpy_near_singular() -> None:
    """Singular branch (stretched arm, σ_min < sigma_damp) and a wrist singularity."""
    import bridge.core.arm_ik as ik_mod

    V = np.array([0.05, -0.02, 0.03, 0.1, 0.0, -0.1])
    qs = [
        np.zeros(7),
        np.array([0.0, 0.3, 0.0, 1e-7, 0.0, 0.5, 0.0]),
        np.array([0.2, 0.6, 0.0, 1.2, 0.0, 1e-9, 0.0]),
    ]
    for q in qs:
        q = ARM.clip_to_limits(q)
        svd, sol, jit = ik_mod._svd_full, ik_mod._solve_small, kernels.ENABLED
        try:
            kernels.ENABLED = False  # the numpy forms (see above)
            new = IK.solve(q, V)
            ik_mod._svd_full = lambda A: np.linalg.svd(A, full_matrices=True)  # type: ignore[assignment]
            ik_mod._solve_small = np.linalg.solve
            ref = IK.solve(q, V)
        finally:
            ik_mod._svd_full, ik_mod._solve_small, kernels.ENABLED = svd, sol, jit
        assert np.allclose(new.dq, ref.dq, rtol=1e-12, atol=1e-15)
        assert new.singular == ref.singular
    assert IK.solve(ARM.clip_to_limits(np.zeros(7)), V).singular


def _analyse_svd_batched(
    J: np.ndarray, D_T: np.ndarray, D_J: np.ndarray, eps: float
) -> tuple[float, np.ndarray, float]:
    """The previous batched form of ∇f (S(a_i) stacks and triangular masks), kept as a check."""
    E = np.array(
        [[0, 0, 0, 0, 0, -1, 0, 1, 0], [0, 0, 1, 0, 0, 0, -1, 0, 0], [0, -1, 0, 1, 0, 0, 0, 0, 0]],
        dtype=float,
    )
    gt = np.tril(np.ones((7, 7)), -1)
    le = np.triu(np.ones((7, 7)))
    U, s, Vt = np.linalg.svd(J * (D_T[:, None] * D_J[None, :]), full_matrices=True)
    others = np.array([math.prod(np.delete(s, i).tolist()) for i in range(6)])
    Ut = U.T * D_T[None, :]
    W = Vt[:6] * (D_J[None, :] * others[:, None])
    S = (Ut.reshape(12, 3) @ E).reshape(6, 2, 3, 3)
    abxz = (S.reshape(12, 3, 3) @ J[3:]).reshape(6, 6, 7)
    axv = S[:, 0] @ J[:3]
    WJ = J[None, :, :] * W[:, None, :]
    dP = ((WJ @ gt) * abxz).sum(axis=(0, 1)) - ((WJ[:, 3:] @ le) * axv).sum(axis=(0, 1))
    f = 1.0 / (float(np.prod(s)) + eps)
    return f, -dP * f * f, float(s[-1])


def test_gradient_same_as_batched_and_tensor_forms() -> None:
    """∇f of eq. (28) in floats against the batched form and the full ∂J/∂q tensor form, on
    random q (half of them at or next to the elbow/wrist singularities) and random D_T, D_J."""
    from bridge.core.arm_ik import _analyse_reference, _analyse_svd

    rng = np.random.default_rng(8)
    n_regular = 0
    for trial in range(300):
        q = ARM.clip_to_limits(rng.uniform(ARM.q_lower, ARM.q_upper))
        if trial % 4 == 1:
            q[3] = 1e-9 * rng.normal()  # elbow stretched
        elif trial % 4 == 2:
            q[5] = 0.0  # wrist aligned
        J = ARM.jacobian(q)
        D_T, D_J = IK.D_T, IK.D_J
        if trial % 2:
            D_T = D_T * rng.uniform(0.5, 2.0, 6)
            D_J = rng.uniform(0.5, 2.0, 7)
        f, g, smin, n, *_ = _analyse_svd(J, D_T, D_J, 1e-3)
        assert g.shape == (7,) and g.dtype == np.float64 and n.shape == (7,)
        fb, gb, sb = _analyse_svd_batched(J, D_T, D_J, 1e-3)
        fr, gr, sr, nr = _analyse_reference(J, D_T, D_J, 1e-3)
        scale = float(np.abs(gr).max())
        assert scale > 0.0
        # the same J_W as the batched form: 1e-12 everywhere, singularities included
        assert np.abs(g - gb).max() <= 1e-12 * scale
        assert smin == sb and math.isclose(f, fb, rel_tol=1e-12)
        # the tensor form rounds D_T J D_J in another order: at a singularity its SVD sees a
        # slightly different matrix (f, σ_min, null(J) move by ~1e-11 there), so 1e-12 away from
        # them only
        if smin > 0.05:
            n_regular += 1
            assert np.abs(g - gr).max() <= 1e-12 * scale
            assert math.isclose(f, fr, rel_tol=1e-12) and abs(smin - sr) <= 1e-12
            assert abs(abs(float(n @ nr)) - 1.0) < 1e-12
        else:
            assert np.abs(g - gr).max() <= 1e-9 * scale
    assert n_regular >= 50
    # J = 0 (no rank at all): P = 0, ∇P = 0 (products of ≥ 5 zero singular values)
    f, g, smin, *_ = _analyse_svd(np.zeros((6, 7)), IK.D_T, IK.D_J, 1e-3)
    assert f == 1e3 and smin == 0.0 and np.all(g == 0.0)


def _apply_limits_reference(
    ik: ArmIk, q: np.ndarray, J: np.ndarray, V: np.ndarray, dq: np.ndarray
) -> tuple[np.ndarray, float, tuple[int, ...]]:
    """The limit step's common case as written before (builtins min/max)."""
    arm = ik.arm
    m = ik.params.limit_margin
    d = dq.tolist()
    dm = arm.dq_max.tolist()
    rmax = max(abs(x) / y for x, y in zip(d, dm, strict=True))
    sc = 1.0 if rmax <= 1.0 else 1.0 / rmax
    if rmax > 1.0:
        d = [x / rmax for x in d]
    for x, qi, lo, hi, y in zip(
        d, q.tolist(), arm.q_lower.tolist(), arm.q_upper.tolist(), dm, strict=True
    ):
        ub = y * min(max((hi - qi) / m, 0.0), 1.0)
        lb = -y * min(max((qi - lo) / m, 0.0), 1.0)
        if max(x - ub, lb - x) > 1e-12:
            break
    else:
        return np.array(d), sc, ()
    return ik._apply_limits_saturating(q, J, V, dq)


def test_apply_limits_same_as_builtin_min_max_form() -> None:
    """Rate scaling and the taper near the stops: random q (inside, at and past the stops), random
    q̇ (zero, within and over the rate limits), bit for bit against the previous form."""
    rng = np.random.default_rng(4)
    lo, hi = ARM.q_lower, ARM.q_upper
    n_sat = n_free = 0
    for trial in range(400):
        q = rng.uniform(lo - 0.1, hi + 0.1)
        if trial % 5 == 0:
            k = int(rng.integers(7))
            q[k] = hi[k] if trial % 2 else lo[k]  # at a stop
        dq = rng.normal(size=7) * ARM.dq_max * rng.choice([0.0, 0.01, 0.5, 3.0])
        J = ARM.jacobian(np.clip(q, lo, hi))
        V = J @ dq
        new = IK._apply_limits(q, J, V, dq.copy())
        ref = _apply_limits_reference(IK, q, J, V, dq.copy())
        assert np.array_equal(new[0], ref[0]) and new[1] == ref[1] and new[2] == ref[2]
        n_sat += bool(ref[2])
        n_free += not ref[2]
    assert n_sat > 20 and n_free > 20


def test_damping_schedule_is_c1_at_the_switch() -> None:
    from bridge.core.arm_ik import damping_sq

    sd, lm = 0.02, 0.05
    assert damping_sq(sd, sd, lm) == 0.0 and damping_sq(0.5, sd, lm) == 0.0
    assert damping_sq(0.0, sd, lm) == pytest.approx(lm * lm)
    h = 1e-7  # one-sided slope of λ² at the switch is zero
    assert abs(damping_sq(sd - h, sd, lm) - 0.0) / h < 1e-4
    s = np.linspace(0.0, sd, 50)
    assert np.all(np.diff([damping_sq(x, sd, lm) for x in s]) <= 0.0)  # falls as σ rises


def test_joint_rates_are_continuous_across_the_damping_switch() -> None:
    """Along a path into the elbow singularity, ‖dq̇/dq‖ is the same just below and just above
    σ_min = sigma_damp: no jump in the rates the servos get when the solve starts damping."""
    ik = ArmIk(ARM)
    V = np.array([0.05, 0.02, -0.03, 0.1, -0.05, 0.02])

    def at(s: float) -> Any:
        q = Q_READY.copy()
        q[3] = s  # the elbow straightens towards s = 0 (rank loss)
        return ik.solve(q, V, alpha=0.0)

    lo, hi = 0.0, 0.3
    assert at(lo).sigma_min < ik.params.sigma_damp < at(hi).sigma_min
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if at(mid).sigma_min < ik.params.sigma_damp else (lo, mid)
    s0, h = 0.5 * (lo + hi), 1e-4

    def slope(a: float, b: float) -> float:
        return float(np.linalg.norm(at(b).dq - at(a).dq)) / (b - a)

    below, above = slope(s0 - 2 * h, s0 - h), slope(s0 + h, s0 + 2 * h)
    assert at(s0 - h).singular and not at(s0 + h).singular
    assert max(below, above) / min(below, above) < 1.5, (below, above)
