"""The control cycle's pure core against its reference forms (``tests/oracle``), stream by stream.

The estimator, the target estimator, the path generator, the arm model and the IK were
restructured for speed (fused passes, validation at the boundary, structured small algebra,
optional compiled kernels).
Here the production modules and the reference forms they replaced see the same random inputs —
IMU and delayed, jittered, out-of-order poses, model switches, rejections, joint angles across the
workspace, at singularities and at the limits — and must agree:

* every fusion outcome (accepted, reason) exactly; NIS to 1e-7 relative;
* states to 1e-9 (m, m/s, rad, rad/s), covariances to 1e-9 relative to their largest entry
  (rounding: the same algebra in another order; a Kalman filter damps such differences);
* the path generator's setpoints bit for bit (the same float arithmetic, checked once);
* r_OC, J, FK to 1e-12; q̇ of the IK to max(1e-9, 1e-11 cond) relative to ‖q̇‖ (cond: the
  condition number of eq. (27)'s 7×7 system, which amplifies rounding in J), its flags exactly
  (away from the damping switch, where a flag is decided by a rounding-level σ_min difference).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from oracle import arm_ik as ik_ref
from oracle import arm_model as am_ref
from oracle import estimator as est_ref
from oracle import pathgen as pg_ref
from oracle import target_estimator as tgt_ref

from bridge.core import arm_ik, arm_model, estimator, kernels, pathgen, target_estimator
from bridge.core import frames as fr
from bridge.core.params import G0
from bridge.errors import InvalidInputError
from bridge.types import ImuSample, Stamp


@pytest.fixture(params=["kernels", "numpy"], autouse=True)
def kernel_mode(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Each test runs with the compiled kernels (if numba is installed) and with numpy alone."""
    if request.param == "kernels" and not kernels.ENABLED:
        pytest.skip("numba not installed (the jit extra)")
    if request.param == "numpy":
        monkeypatch.setattr(kernels, "ENABLED", False)
    return str(request.param)


STATE_ATOL = 1e-9
COV_RTOL = 1e-9
NIS_RTOL = 1e-7


def _same_result(a: object, b: object) -> None:
    assert bool(a) == bool(b), (a, b)
    ra, rb = getattr(a, "reason", None), getattr(b, "reason", None)
    assert (ra.value if ra else None) == (rb.value if rb else None), (a, b)
    na, nb = float(getattr(a, "nis", math.nan)), float(getattr(b, "nis", math.nan))
    assert (math.isnan(na) and math.isnan(nb)) or math.isclose(
        na, nb, rel_tol=NIS_RTOL, abs_tol=1e-9
    ), (na, nb)


def _close(a: object, b: object, atol: float = STATE_ATOL) -> None:
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert x.shape == y.shape
    assert np.allclose(x, y, rtol=0.0, atol=atol), np.max(np.abs(x - y))


def _close_cov(a: np.ndarray, b: np.ndarray) -> None:
    assert a.shape == b.shape
    scale = float(np.max(np.abs(b)))
    assert np.max(np.abs(a - b)) <= COV_RTOL * scale, np.max(np.abs(a - b)) / scale


def _events(
    rng: np.random.Generator,
    seconds: float,
    imu_hz: float,
    mocap_hz: float,
    delay: float,
    jitter: float,
    imu_gap: tuple[float, float] | None,
    rates_hz: float,
) -> list[tuple[float, int, float]]:
    ev: list[tuple[float, int, float]] = []
    for k in range(int(seconds * imu_hz)):
        t = k / imu_hz
        if imu_gap is None or not (imu_gap[0] <= t < imu_gap[1]):
            ev.append((t + 0.001, 0, t))
    jit = rng.uniform(0.0, jitter, int(seconds * mocap_hz))
    ev += [(k / mocap_hz + delay + jit[k], 1, k / mocap_hz) for k in range(int(seconds * mocap_hz))]
    if rates_hz:
        ev += [(k / rates_hz + 0.008, 2, k / rates_hz) for k in range(int(seconds * rates_hz))]
    ev.sort()
    return ev


def _truth(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    p = np.array([math.cos(0.6 * t), math.sin(0.6 * t), -1.5 + 0.2 * math.sin(0.7 * t)])
    a = np.array([-0.36 * math.cos(0.6 * t), -0.36 * math.sin(0.6 * t), -0.098 * math.sin(0.7 * t)])
    R = fr.rot_zyx(0.1 * math.sin(1.1 * t), 0.08 * math.cos(0.9 * t), 0.4 * t)
    w = np.array([0.11 * math.cos(1.1 * t), -0.072 * math.sin(0.9 * t), 0.4])
    return p, a, R, w


CASES = [
    # (imu_hz, mocap_hz, delay, jitter, imu gap, FC rates)
    (250.0, 120.0, 0.010, 0.0, None, 0.0),
    (200.0, 240.0, 0.004, 0.012, None, 0.0),  # poses out of order
    (250.0, 100.0, 0.020, 0.005, (1.2, 1.6), 50.0),  # IMU gap: CV model with FC rates and back
    (0.0, 120.0, 0.010, 0.003, None, 50.0),  # mocap only
]


@pytest.mark.parametrize("case", CASES)
def test_vehicle_estimator_same_as_reference(case: tuple) -> None:
    imu_hz, mocap_hz, delay, jitter, gap, rates_hz = case
    rng = np.random.default_rng(11)
    new, ref = estimator.VehicleEstimator(), est_ref.VehicleEstimator()
    evs = (
        _events(rng, 3.0, imu_hz, mocap_hz, delay, jitter, gap, rates_hz)
        if imu_hz
        else [
            e for e in _events(rng, 3.0, 1.0, mocap_hz, delay, jitter, None, rates_hz) if e[1] != 0
        ]
    )
    n_states = 0
    for k, (t_arr, kind, t_cap) in enumerate(evs):
        p, a, R, w = _truth(t_cap)
        if kind == 0:
            acc = R.T @ (a - np.array([0.0, 0.0, G0])) + rng.normal(0, 0.05, 3) + 0.05
            gyro = w + rng.normal(0, 0.003, 3) - 0.01
            s = ImuSample(Stamp(t_cap, t_cap), acc, gyro)
            _same_result(new.predict(s), ref.predict(s))
        elif kind == 1:
            q = fr.quat_mul(fr.rot_to_quat(R), est_ref.quat_exp(rng.normal(0, 8e-4, 3)))
            pp = p + rng.normal(0, 5e-4, 3)
            if k % 97 == 5:
                pp = pp + 0.5  # an outlier for the gate
            if k % 131 == 7:
                q = -q  # the other hemisphere: same rotation
            _same_result(new.update_pose(pp, q, t_cap), ref.update_pose(pp, q, t_cap))
        else:
            wm = w + rng.normal(0, 0.01, 3)
            if new.initialised:
                _same_result(new.update_rates(wm, t_cap), ref.update_rates(wm, t_cap))
        if new.initialised and k % 3 == 0:
            a_, b_ = new.state_at(t_arr), ref.state_at(t_arr)
            for x, y in zip(a_, b_, strict=True):
                _close(x, y)
            n_states += 1
        if new.initialised and k % 50 == 0:
            _close_cov(new.covariance(), ref.covariance())
    assert n_states > 100
    assert new.inertial == ref.inertial and new.fused_poses == ref.fused_poses
    assert {r.value: n for r, n in new.rejections.items()} == {
        r.value: n for r, n in ref.rejections.items()
    }
    _close_cov(new.covariance(), ref.covariance())
    for x, y in zip(new.biases(), ref.biases(), strict=True):
        _close(x, y)


def test_vehicle_estimator_rejections_same_as_reference() -> None:
    new, ref = estimator.VehicleEstimator(), est_ref.VehicleEstimator()
    bad_poses = [
        ([0, 0, math.nan], [1, 0, 0, 0], 0.1),
        ([0, 0], [1, 0, 0, 0], 0.1),
        ([0, 0, 0], [2, 0, 0, 0], 0.1),
        ([0, 0, 0], [1, 0, 0, 0], math.inf),
    ]
    # as lists and as float arrays (the plain-float check), overflowing sums included
    bad_poses += [(np.array(p, dtype=float), np.array(q, dtype=float), t) for p, q, t in bad_poses]
    bad_poses += [
        (np.array([1e308, 1e308, 0.0]), np.array([2.0, 0.0, 0.0, 0.0]), 0.1),
        (np.zeros(3), np.array([1.0, 0.0, 0.0, np.inf]), 0.1),
        (np.zeros(3), np.array([0.5, 0.5, 0.5, 0.6]), 0.1),
    ]
    for p, q, t in bad_poses:
        _same_result(new.update_pose(p, q, t), ref.update_pose(p, q, t))
    for s in (
        ImuSample(Stamp(0.0, 0.0), np.array([0, 0, math.inf]), np.zeros(3)),
        ImuSample(Stamp(0.0, 0.0), np.zeros(2), np.zeros(3)),
        ImuSample(Stamp(0.0, math.nan), np.zeros(3), np.zeros(3)),
        ImuSample(Stamp(0.0, 0.0), np.array([0.0, 0.0, -G0]), np.zeros(3)),
        ImuSample(Stamp(0.0, 0.0), np.array([0.0, 0.0, -G0]), np.zeros(3)),
    ):
        _same_result(new.predict(s), ref.predict(s))
    _same_result(
        new.update_pose([0, 0, -1], [1, 0, 0, 0], 0.0),
        ref.update_pose([0, 0, -1], [1, 0, 0, 0], 0.0),
    )
    _same_result(
        new.update_pose([0, 0, -1], [1, 0, 0, 0], 0.0),
        ref.update_pose([0, 0, -1], [1, 0, 0, 0], 0.0),
    )
    _same_result(
        new.update_pose([0, 0, -1], [1, 0, 0, 0], -1.0),
        ref.update_pose([0, 0, -1], [1, 0, 0, 0], -1.0),
    )
    assert {r.value: n for r, n in new.rejections.items()} == {
        r.value: n for r, n in ref.rejections.items()
    }


@pytest.mark.parametrize("turn", [0.0, 0.5])
def test_target_estimator_same_as_reference(turn: float) -> None:
    rng = np.random.default_rng(5)
    new, ref = target_estimator.TargetEstimator(), tgt_ref.TargetEstimator()
    t = 0.0
    for k in range(900):
        t += 1 / 120 + rng.uniform(-1e-4, 1e-4) + (0.05 if k % 200 == 150 else 0.0)
        yaw = turn * t + 3.1  # wraps through ±π
        p = np.array([0.3 * t, 0.2 * math.sin(turn * t), -0.4]) + rng.normal(0, 5e-4, 3)
        q = fr.quat_from_euler_zyx(0.01, -0.02, yaw + rng.normal(0, 1e-3))
        if k % 113 == 60:
            p = p + 1.0  # gated
        _same_result(new.update_pose(p, q, t), ref.update_pose(p, q, t))
        if k % 4 == 0:
            a_, b_ = new.state_at(t + 0.01), ref.state_at(t + 0.01)
            for x, y in zip(a_, b_, strict=True):
                _close(x, y)
    _same_result(new.update_pose(p, q, t - 1.0), ref.update_pose(p, q, t - 1.0))
    _same_result(new.update_pose(p, q, t), ref.update_pose(p, q, t))
    _close_cov(new.covariance(), ref.covariance())


ARM, ARM_REF = arm_model.ArmModel.load(), am_ref.ArmModel.load()
IK, IK_REF = arm_ik.ArmIk(ARM), ik_ref.ArmIk(ARM_REF)


def _qs(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    lo, hi = ARM.q_lower, ARM.q_upper
    qs = [rng.uniform(lo, hi) for _ in range(n)]
    qs += [
        ARM.clip_to_limits(np.zeros(7)),
        np.array([0.0, 0.3, 0.0, 1e-7, 0.0, 0.5, 0.0]),
        np.array([0.2, 0.6, 0.0, 1.2, 0.0, 1e-9, 0.0]),
        lo + 1e-3,
        hi - 0.05,
        arm_model.Q_READY,
        arm_model.Q_STOW,
    ]
    return [ARM.clip_to_limits(q) for q in qs]


def test_arm_model_same_as_reference() -> None:
    rng = np.random.default_rng(2)
    for q in _qs(rng, 200):
        _close(ARM.com_offset(q), ARM_REF.com_offset(q), 1e-12)
        _close(
            ARM.com_offset(q, 0.3, [0.0, 0.01, 0.02]),
            ARM_REF.com_offset(q, 0.3, [0.0, 0.01, 0.02]),
            1e-12,
        )
        _close(ARM.jacobian(q), ARM_REF.jacobian(q), 1e-12)
        for x, y in zip(ARM.fk(q), ARM_REF.fk(q), strict=True):
            _close(x, y, 1e-12)
        for x, y in zip(ARM.fk_and_jacobian(q), ARM_REF.fk_and_jacobian(q), strict=True):
            _close(x, y, 1e-12)
        _close(ARM.clip_to_limits(q + 0.3), ARM_REF.clip_to_limits(q + 0.3), 0.0)
        assert ARM.within_limits(q, 0.3) == ARM_REF.within_limits(q, 0.3)


def test_arm_ik_same_as_reference() -> None:
    rng = np.random.default_rng(3)
    n_singular = n_sat = 0
    for q in _qs(rng, 400):
        V = rng.uniform(-0.3, 0.3, 6) * rng.choice([0.01, 1.0, 5.0])
        a = float(rng.choice([0.0, 0.05, 2.0]))
        new, ref = IK.solve(q, V, alpha=a), IK_REF.solve(q, V, alpha=a)
        # Rounding in J (another pinocchio pass) and in the solve is amplified by the
        # conditioning of eq. (27)'s system, and near a singularity by ∇f's (∝ 1/σ²).
        J = ARM_REF.jacobian(q)
        n = ik_ref._analyse(J, IK.D_T, IK.D_J, IK.params.eps)[3]
        cond = float(np.linalg.cond(np.vstack([J, IK.W_diag * n])))
        tol = max(1e-9, 1e-11 * cond) * (float(np.linalg.norm(ref.dq)) + 1e-12)
        if abs(ref.sigma_min - IK.params.sigma_damp) > 1e-9:
            assert new.singular == ref.singular
            assert new.saturated == ref.saturated
            assert np.max(np.abs(new.dq - ref.dq)) <= tol, (q, V, cond)
            assert math.isclose(new.rate_scale, ref.rate_scale, rel_tol=1e-9)
            assert math.isclose(new.residual, ref.residual, rel_tol=1e-6, abs_tol=1e-9)
        assert math.isclose(new.f, ref.f, rel_tol=1e-9)
        assert math.isclose(new.sigma_min, ref.sigma_min, rel_tol=1e-9, abs_tol=1e-12)
        n_singular += ref.singular
        n_sat += bool(ref.saturated)
    assert n_singular >= 2 and n_sat >= 5  # both branches and the saturating path were seen


@pytest.mark.parametrize("rate_scale", [0.0, 1e-14, 1.0, 40.0])
def test_cv_step_same_as_reference(rate_scale: float) -> None:
    """One constant-velocity step (the mocap-only model) from random states: nominal state and
    F P Fᵀ + Q as the reference, including a zero and a rounding-level body rate (the small-angle
    branch of Exp) and fast spins."""
    rng = np.random.default_rng(17)
    new, ref = estimator.VehicleEstimator(), est_ref.VehicleEstimator()
    for _ in range(50):
        A = rng.normal(0, 0.1, (12, 12))
        P = A @ A.T + np.eye(12) * 1e-4
        q = fr.quat_from_euler_zyx(*rng.uniform(-1.0, 1.0, 3))
        args = (
            0.0,
            rng.normal(0, 2, 3),
            rng.normal(0, 1, 3),
            q,
            np.zeros(3),
            np.zeros(3),
            rng.normal(0, 1, 3) * rate_scale,
        )
        sn = estimator._State(*args, estimator._Cov.of(P.copy()))
        sr = est_ref._State(*args, est_ref._Cov.of(P.copy()))
        dt = float(rng.uniform(1e-4, 0.01))
        for with_cov in (False, True):
            new._step_cv(sn, dt, with_cov)
            ref._step_cv(sr, dt, with_cov)
            for x, y in ((sn.p, sr.p), (sn.v, sr.v), (sn.q, sr.q), (sn.w, sr.w)):
                _close(x, y)
            _close_cov(sn.P, sr.P)
        assert sn.q[0] >= 0.0 and abs(float(sn.q @ sn.q) - 1.0) < 1e-12


def test_path_generator_same_as_reference() -> None:
    """Ω projection and ψ_d with the bearing feed-forward (inputs checked once in ``update``):
    the same floats as the reference, call by call, through the deadband, ψ wrapping, a fixed
    heading goal, and the same errors for bad input."""
    rng = np.random.default_rng(23)
    args = (0.45, 0.75, math.radians(10.0), math.radians(40.0))
    new = pathgen.PathGenerator(
        pathgen.SafeSpace(*args),
        pathgen.PathGeneratorParams(yaw_rate_max=math.radians(45.0), yaw_accel_max=3.0),
    )
    ref = pg_ref.PathGenerator(
        pg_ref.SafeSpace(*args), pg_ref.PathGeneratorParams(yaw_accel_max=3.0)
    )
    for k in range(600):
        t = 0.01 * k
        p_t = np.array([0.3 * t, 0.2 * math.sin(t), -0.4])
        p_b = p_t + rng.normal(0.0, 0.6, 3) * (0.05 if k % 50 == 7 else 1.0)  # some in the deadband
        R_IT = fr.rot_zyx(0.02 * rng.normal(), 0.02 * rng.normal(), 4.0 * t)
        v_b = rng.normal(0.0, 0.5, 3) if k % 3 else None
        v_t = np.array([0.3, 0.2 * math.cos(t), 0.0]) if k % 4 else None
        goal = float(rng.uniform(-4, 4)) if k % 97 == 11 else None
        if k % 89 == 5:  # at the target itself, and directly above it (the fallback axis)
            p_b = p_t.copy() if k % 2 else p_t - 0.3 * R_IT[:, 2]
        if k == 0 and kernels.ENABLED:  # the compiled update must be the one taken
            assert pathgen._kernel_args_ok(p_b, p_t, R_IT, v_b, v_t)
        a = new.update(p_b, p_t, R_IT, 0.3, 0.01, v_b, v_t, goal)
        b = ref.update(p_b, p_t, R_IT, 0.3, 0.01, v_b, v_t, goal)
        assert np.array_equal(a.p_bd_I, b.p_bd_I) and a.psi_d == b.psi_d
        assert a.yaw_rate_d == b.yaw_rate_d and new.inside == ref.inside
        assert np.array_equal(new.space.project(p_b, p_t, R_IT), ref.space.project(p_b, p_t, R_IT))
    bad = [
        (np.array([np.nan, 0.0, 0.0]), np.zeros(3), np.eye(3), None),
        (np.zeros(3), np.zeros(2), np.eye(3), None),
        (np.zeros(3), np.array([1.0, 0.0, 0.0]), 2 * np.eye(3), None),
        (np.zeros(3), np.array([1.0, 0.0, 0.0]), np.eye(3), np.array([0.0, np.inf, 0.0])),
    ]
    for p_b, p_t, R_IT, v_b in bad:
        msgs = []
        for g in (new, ref):
            with pytest.raises(InvalidInputError) as e:
                g.update(p_b, p_t, R_IT, 0.0, 0.01, v_b)
            msgs.append(str(e.value))
        assert msgs[0] == msgs[1]
    ok = (np.zeros(3), np.array([1.0, 0.0, 0.0]), np.eye(3))
    R_nan = np.eye(3)
    R_nan[1, 2] = np.nan
    for args in (
        (*ok, math.nan, 0.01),
        (*ok, 0.0, 0.0),
        (*ok, 0.0, math.nan),
        (*ok, 0.0, 0.01, None, None, math.nan),
        (ok[0], ok[1], R_nan, 0.0, 0.01),
        (*ok, 0.0, 0.01, None, np.array([0.0, np.nan, 0.0])),
    ):
        msgs = []
        for g in (new, ref):
            with pytest.raises(InvalidInputError) as e:
                g.update(*args)  # type: ignore[arg-type]
            msgs.append(str(e.value))
        assert msgs[0] == msgs[1]
    # a bad velocity is not looked at inside the deadband (no bearing taken): both accept it
    p_t = np.array([0.05, 0.0, -0.6])
    for g in (new, ref):
        g.reset()
    a = new.update(np.zeros(3), p_t, np.eye(3), 0.2, 0.01, np.full(3, np.nan))
    b = ref.update(np.zeros(3), p_t, np.eye(3), 0.2, 0.01, np.full(3, np.nan))
    assert np.array_equal(a.p_bd_I, b.p_bd_I) and a.psi_d == b.psi_d
    assert a.yaw_rate_d == b.yaw_rate_d == 0.0


def _jacobi_forms() -> list[object]:
    """The SVD kernel compiled (if numba is installed) and as the plain Python it is written in."""
    f = kernels.svd_jacobi
    return [f, getattr(f, "py_func", f)]


def test_jacobi_svd_same_as_lapack() -> None:
    rng = np.random.default_rng(11)
    for form in _jacobi_forms():
        for k in range(60):
            A = rng.normal(size=(6, 7)) * float(rng.choice([1e-3, 1.0, 1e2]))
            if k % 3 == 0:
                A[:, 3] = 2.0 * A[:, 2]  # two dependent columns: rank 6 all the same
            if k % 4 == 0:
                A[5] = A[4] * (1.0 + 1e-9)  # σ_min ~1e-9 σ_max
            V0 = np.eye(7) if k % 2 else np.linalg.qr(rng.normal(size=(7, 7)))[0]
            U, s, Vt, ok = form(A, V0)  # type: ignore[operator]
            assert ok
            s_ref = np.linalg.svd(A, compute_uv=False)
            tol = 1e-13 * s_ref[0]
            assert np.max(np.abs(s - s_ref)) <= tol
            assert np.max(np.abs(U @ np.diag(s) @ Vt[:6] - A)) <= tol
            assert np.max(np.abs(U.T @ U - np.eye(6))) <= 1e-13
            assert np.max(np.abs(Vt @ Vt.T - np.eye(7))) <= 1e-13
            assert np.max(np.abs(A @ Vt[6])) <= tol  # the null vector
        # rank 4 (two σ zero), a non-finite entry, a start that is no rotation: refused
        A = rng.normal(size=(6, 7))
        A[4:] = 0.0
        assert not form(A, np.eye(7))[3]  # type: ignore[operator]
        A[0, 0] = math.nan
        assert not form(A, np.eye(7))[3]  # type: ignore[operator]
        assert not form(rng.normal(size=(6, 7)), np.zeros((7, 7)))[3]  # type: ignore[operator]


def test_arm_ik_warm_started_svd_same_as_reference() -> None:
    """Along a slow joint trajectory (the warm-started SVD converges in a sweep or two), after a
    jump, and with a warm start that is refused (LAPACK's SVD then): the same q̇ as the oracle."""
    ik = arm_ik.ArmIk(ARM)
    q = ARM.clip_to_limits(np.array([0.0, 0.6, 0.0, 1.2, 0.0, 0.6, 0.0]))
    V = np.array([0.05, 0.0, 0.02, 0.0, 0.01, 0.0])
    for k in range(300):
        if k == 150:
            q = ARM.clip_to_limits(np.array([0.5, 1.0, -0.3, 0.4, 0.2, -0.5, 0.1]))
        if k == 200:
            ik._k_Vt[:] = 0.0
        new, ref = ik.solve(q, V), IK_REF.solve(q, V)
        assert new.singular == ref.singular and new.saturated == ref.saturated
        assert np.max(np.abs(new.dq - ref.dq)) <= 1e-9 * (float(np.linalg.norm(ref.dq)) + 1e-12)
        assert math.isclose(new.f, ref.f, rel_tol=1e-9)
        assert math.isclose(new.sigma_min, ref.sigma_min, rel_tol=1e-9, abs_tol=1e-12)
        q = ARM.clip_to_limits(q + new.dq * 0.01)
        if not ARM.within_limits(q, 0.3):
            V = -V


def _both_forms(f: object) -> list[object]:
    """A kernel compiled (if numba is installed) and as the plain Python it is written in."""
    return [f, getattr(f, "py_func", f)]


def test_fused_estimator_kernels_same_as_their_parts() -> None:
    """cov_chain_inertial is cov_step_inertial k times; pose_fuse is pose_nis and pose_update."""
    rng = np.random.default_rng(12)
    q_rate = rng.uniform(0.0, 1e-2, 15)
    for chain, step, fuse in zip(
        _both_forms(kernels.cov_chain_inertial),
        _both_forms(kernels.cov_step_inertial),
        _both_forms(kernels.pose_fuse),
        strict=True,
    ):
        for k in (1, 2, 5):
            A = rng.normal(size=(15, 15)) * 0.1
            P = A @ A.T + np.eye(15) * 1e-4
            qs = [fr.quat_from_euler_zyx(*rng.uniform(-1, 1, 3)) for _ in range(k)]
            U = np.array(
                [
                    [
                        *fr.quat_to_rot(qs[i]).ravel(),
                        *rng.normal(size=3),
                        *fr.quat_from_euler_zyx(*rng.uniform(-0.01, 0.01, 3)),
                    ]
                    for i in range(k)
                ]
            )
            dts = rng.uniform(1e-3, 1e-2, k)
            Ps = chain(P, U, dts, q_rate)  # type: ignore[operator]
            cur = P
            for i in range(k):
                cur = step(cur, tuple(U[i].tolist()), q_rate, float(dts[i]))  # type: ignore[operator]
                _close_cov(Ps[i], cur)
        for n in (15, 12):
            A = rng.normal(size=(n, n)) * 0.05
            P = A @ A.T + np.eye(n) * 1e-5
            r = rng.normal(size=6) * 1e-3
            rdiag = rng.uniform(1e-7, 1e-5, 6)
            nis, dx, P1 = fuse(P, r, rdiag)  # type: ignore[operator]
            dx_ref, P1_ref = kernels.pose_update(P, r, rdiag)
            assert math.isclose(nis, kernels.pose_nis(P, r, rdiag), rel_tol=1e-12)
            _close(dx, dx_ref, 1e-15)
            _close_cov(P1, P1_ref)


def _attitude_controllers() -> list[tuple[str, dict[str, object]]]:
    return [
        ("default", {}),
        ("yaw_weight 1", {"yaw_weight": 1.0}),
        ("no compensation", {"compensation": False}),
        ("no D filter, clamp", {"d_cutoff_hz": 0.0, "torque_max_B": (0.5, 0.5, 0.2)}),
    ]


@pytest.mark.parametrize("name, kw", _attitude_controllers())
def test_inner_loop_same_as_float_path(
    name: str, kw: dict[str, object], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The compiled inner-loop step against the plain-float path over a sequence (the D-term
    filter's state carried): torques, ω_d, e_R, ΔM to 1e-12; upside-down and 180° yaw errors
    (the setpoint's special branches) included; a bad input raises the same error either way."""
    from bridge.core import attitude_control as ac

    rng = np.random.default_rng(13)
    prm = ac.GeometricAttitudeParams(**kw)  # type: ignore[arg-type]
    a, b = ac.GeometricAttitudeController(prm), ac.GeometricAttitudeController(prm)
    jit = kernels.ENABLED
    if jit:  # the compiled step must be the one taken (not the fallback)
        assert ac._kernel_args_ok(
            np.eye(3), fr.rot_zyx(0.1, 0.2, 0.3), np.zeros(3), rng.normal(size=3)
        )
    for k in range(300):
        R = fr.rot_zyx(*rng.uniform(-1.5, 1.5, 3)) if k % 50 else np.diag([1.0, -1.0, -1.0])
        Rd = fr.rot_zyx(*rng.uniform(-1.5, 1.5, 3)) if k % 37 else R @ fr.rot_zyx(0, 0, np.pi)
        if k % 50 == 0:
            Rd = np.eye(3)  # R upside down against it: thrust axes antiparallel
        w, c = rng.normal(size=3), rng.normal(size=3) * 0.1
        dt, F = float(rng.uniform(0.002, 0.02)), float(rng.uniform(0.0, 80.0))
        monkeypatch.setattr(kernels, "ENABLED", jit)
        Ma = a.update(R, Rd, w, dt, c, F)
        monkeypatch.setattr(kernels, "ENABLED", False)
        Mb = b.update(R, Rd, w, dt, c, F)
        for x, y in (
            (Ma, Mb),
            (a.omega_d_B, b.omega_d_B),
            (a.e_R, b.e_R),
            (a.delta_M_B, b.delta_M_B),
        ):
            _close(x, y, 1e-12)
    monkeypatch.setattr(kernels, "ENABLED", jit)
    R = np.eye(3)
    bad = [
        (2 * R, R, np.zeros(3), 0.01, np.zeros(3), 1.0),
        (R, np.full((3, 3), np.nan), np.zeros(3), 0.01, np.zeros(3), 1.0),
        (R, R, np.array([0.0, np.inf, 0.0]), 0.01, np.zeros(3), 1.0),
        (R, R, np.zeros(3), 0.0, np.zeros(3), 1.0),
        (R, R, np.zeros(3), 0.01, np.array([np.nan, 0.0, 0.0]), 1.0),
        (R, R, np.zeros(3), 0.01, np.zeros(3), -1.0),
        (R.T, R, [0.0, 0.0, 0.0], 0.01, np.zeros(3), math.nan),
    ]
    for args in bad:
        msgs = []
        for on in (jit, False):
            monkeypatch.setattr(kernels, "ENABLED", on)
            with pytest.raises(InvalidInputError) as e:
                ac.GeometricAttitudeController(prm).update(*args)  # type: ignore[arg-type]
            msgs.append(str(e.value))
        assert msgs[0] == msgs[1]


def test_relative_state_same_as_reference() -> None:
    """relkin.relative_state (inputs checked once, rotations in floats) against the reference
    form: the same outputs, and the same inputs accepted and refused, rotations perturbed around
    the bounds included (within 1e-12 of a bound the two sums may round apart: left out)."""
    from oracle import relkin as rk_ref

    from bridge.core import relkin

    rng = np.random.default_rng(14)

    def run(mod: object, args: list[object]) -> object:
        try:
            return mod.relative_state(*args)  # type: ignore[attr-defined]
        except InvalidInputError:
            return None

    n_refused = 0
    for k in range(400):
        R_IB = fr.rot_zyx(*rng.uniform(-3, 3, 3))
        R_IT = fr.rot_zyx(*rng.uniform(-3, 3, 3))
        if k % 2:  # a scale or shear near the bound
            E = np.eye(3) + rng.uniform(-1.2e-3, 1.2e-3, (3, 3)) * float(
                rng.choice([0.1, 0.5, 1.0])
            )
            R_IB = R_IB @ E
        args: list[object] = [
            R_IB if i == 2 else R_IT if i == 6 else rng.normal(size=3) for i in range(8)
        ]
        A = np.asarray(args[2])
        G = A.T @ A - np.eye(3)
        off = G[np.triu_indices(3, 1)]
        near = np.concatenate(
            [
                np.abs(np.abs(np.diag(G)) - 1.01e-3),
                np.abs(np.abs(off) - 1e-3),
                [abs(abs(np.linalg.det(A) - 1.0) - 1e-3)],
            ]
        )
        if np.min(near) < 1e-12:
            continue
        new, ref = run(relkin, args), run(rk_ref, args)
        assert (new is None) == (ref is None), (k, G)
        n_refused += new is None
        if new is not None and ref is not None:
            for f in ("p_bt_B", "v_bt_B", "R_BT", "omega_bt_B"):
                _close(getattr(new, f), getattr(ref, f), 1e-14)
    assert 20 <= n_refused <= 380  # both outcomes seen


def _position_controllers() -> list[tuple[str, dict[str, object]]]:
    return [
        ("default", {}),
        ("euler heading", {"heading": "euler"}),
        ("no compensation", {"compensation": False}),
        ("raw omega dot, no D filter", {"omega_dot_compensation": False, "d_cutoff_hz": 0.0}),
        (
            "no feed-forward, tight limits",
            {
                "velocity_feedforward": False,
                "acceleration_feedforward": False,
                "omega_dot_cutoff_hz": 0.0,
                "tilt_max": math.radians(20.0),
                "thrust_min_N": 0.0,
            },
        ),
    ]


@pytest.mark.parametrize("name, kw", _position_controllers())
def test_outer_loop_same_as_float_path(
    name: str, kw: dict[str, object], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The compiled outer-loop step against the plain-float path over a sequence (the D-term and
    ω̇ filters and the I term carried): R_d, q_d, F_d, a_cmd, v_d, f, Δ and the I term to 1e-12
    (relative for F_d), the saturation flags exactly, through every saturation (velocity, tilt,
    thrust floor and ceiling, the I clamp: errors of metres and large feed-forwards); an input
    that fails a check raises the same error either way, and list inputs (the float path) give
    the kernel's results."""
    from dataclasses import replace

    from bridge.app.config import ControlConfig
    from bridge.app.control_stack import position_control_params
    from bridge.core import position_control as pc

    rng = np.random.default_rng(17)
    prm = replace(position_control_params(ControlConfig()), **kw)  # type: ignore[arg-type]
    a, b = pc.PositionController(prm), pc.PositionController(prm)
    jit = kernels.ENABLED
    saturated: set[str] = set()

    def inp(k: int) -> pc.PositionControlInput:
        big = 3.0 if k % 7 == 0 else 0.3  # some cycles far from the setpoint: saturations
        return pc.PositionControlInput(
            p_b_I=rng.normal(0.0, big, 3),
            v_b_I=rng.normal(0.0, 0.5, 3),
            R_IB=fr.rot_zyx(*rng.uniform(-0.6, 0.6, 2), rng.uniform(-3.0, 3.0)),
            omega_B=rng.normal(0.0, 0.5, 3),
            p_bd_I=rng.normal(0.0, 0.1, 3),
            psi_d=float(rng.uniform(-4.0, 4.0)),
            m=float(rng.uniform(3.0, 6.0)),
            r_oc_B=rng.normal(0.0, 0.05, 3),
            v_t_I=rng.normal(0.0, 0.5, 3),
            # every 11th a hard climb: the thrust ceiling
            a_t_I=rng.normal(0.0, 0.3, 3) - (0.0, 0.0, 25.0 if k % 11 == 0 else 0.0),
            omega_dot_B=rng.normal(0.0, 1.0, 3),
        )

    if jit:  # the compiled step must be the one taken (not the fallback)
        assert pc._kernel_args_ok(inp(1))
    for k in range(400):
        x, dt = inp(k), float(rng.uniform(0.002, 0.02))
        if k % 100 == 50:  # the I term at its clamp
            for ctl in (a, b):
                ctl.seed_integrator(np.array(prm.integrator_max) * (1.0, -1.0, 1.0))
        monkeypatch.setattr(kernels, "ENABLED", jit)
        oa = a.update(x, dt)
        monkeypatch.setattr(kernels, "ENABLED", False)
        ob = b.update(x, dt)
        for u, w in (
            (oa.R_d, ob.R_d),
            (oa.q_d, ob.q_d),
            (oa.a_cmd_I, ob.a_cmd_I),
            (oa.v_d_I, ob.v_d_I),
            (oa.f_I, ob.f_I),
            (oa.delta_I, ob.delta_I),
            (a.integrator_I, b.integrator_I),
        ):
            _close(u, w, 1e-12)
        assert math.isclose(oa.F_d, ob.F_d, rel_tol=1e-12)
        assert oa.saturation == ob.saturation
        assert isinstance(oa.saturation.tilt, bool) and isinstance(oa.F_d, float)
        saturated |= {f for f in oa.saturation._fields if getattr(oa.saturation, f)}
    need = {"velocity", "tilt", "integrator"} | (
        {"thrust_max"} if prm.acceleration_feedforward else set()
    )
    assert need <= saturated, saturated  # (the ceiling needs the climbs' feed-forward)
    # lists take the float path and give the same numbers as the kernel did on arrays
    x = inp(3)
    c, d = pc.PositionController(prm), pc.PositionController(prm)
    monkeypatch.setattr(kernels, "ENABLED", jit)
    ol = c.update(pc.PositionControlInput(*(np.asarray(f).tolist() for f in x)), 0.01)
    oc = d.update(x, 0.01)
    _close(ol.R_d, oc.R_d, 1e-12)
    _close(ol.f_I, oc.f_I, 1e-12)
    ok = inp(5)
    bad = [
        ok._replace(p_b_I=np.array([np.nan, 0.0, 0.0])),
        ok._replace(v_b_I=np.zeros(4)),
        ok._replace(R_IB=2.0 * np.eye(3)),
        ok._replace(R_IB=np.full((3, 3), np.nan)),
        ok._replace(omega_B=np.array([0.0, np.inf, 0.0])),
        ok._replace(p_bd_I=np.zeros(2)),
        ok._replace(psi_d=math.nan),
        ok._replace(m=0.0),
        ok._replace(m=math.inf),
        ok._replace(r_oc_B=np.array([0.0, 0.0, np.nan])),
        ok._replace(v_t_I=np.array([np.inf, 0.0, 0.0])),
        ok._replace(a_t_I=np.array([0.0, np.nan, 0.0])),
        ok._replace(omega_dot_B=np.array([0.0, 0.0, -np.inf])),
    ]
    for x in bad:
        for dt in (0.01, 0.0, math.nan):
            msgs = []
            for on in (jit, False):
                monkeypatch.setattr(kernels, "ENABLED", on)
                with pytest.raises(InvalidInputError) as e:
                    pc.PositionController(prm).update(x, dt)
                msgs.append(str(e.value))
            assert msgs[0] == msgs[1]


@pytest.mark.parametrize(
    "imu_hz, delay, jitter, gap",
    [
        (200.0, 0.010, 0.0, None),
        (250.0, 0.004, 0.012, None),  # out of order
        (250.0, 0.020, 0.005, (1.2, 1.6)),  # IMU gap: the CV model and back
        (0.0, 0.010, 0.0, None),  # mocap only (the CV kernel)
        (0.0, 0.004, 0.012, None),
    ],
)
def test_compiled_replay_same_as_general_path(
    imu_hz: float,
    delay: float,
    jitter: float,
    gap: tuple[float, float] | None,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The inertial pose fusion and replay in one kernel (``kernels.pose_replay_inertial``), and
    the CV model's fusion of the newest pose (``kernels.pose_fuse_cv``), against the general path (propagation, gate, update, replay step by step, with its deferred
    covariances; held to the reference form above): the same outcomes, states to 1e-9,
    covariances to 1e-9 relative, through delayed and out-of-order poses (a later pose in the log:
    the general path), lone outliers and twelve in a row (gated: older than the newest IMU sample, so
    no re-initialisation), a NaN pose
    (rejected as a value) and a NaN query (a typed error)."""
    if not kernels.ENABLED:
        pytest.skip("the compiled replay needs numba")
    calls = 0
    real, real_cv = kernels.pose_replay_inertial, kernels.pose_fuse_cv

    def counted(*args: object) -> object:
        nonlocal calls
        calls += 1
        return real(*args)

    def counted_cv(*args: object) -> object:
        nonlocal calls
        calls += 1
        return real_cv(*args)

    monkeypatch.setattr(kernels, "pose_replay_inertial", counted)
    monkeypatch.setattr(kernels, "pose_fuse_cv", counted_cv)
    rng = np.random.default_rng(5)
    new, gen = estimator.VehicleEstimator(), estimator.VehicleEstimator()
    monkeypatch.setattr(gen, "_fuse_replay_compiled", lambda *a: None)
    evs = _events(rng, 3.0, imu_hz, 120.0, delay, jitter, gap, 0.0)
    n_pose = 0
    for k, (t_arr, kind, t_cap) in enumerate(evs):
        p, a, R, w = _truth(t_cap)
        if kind == 0:
            acc = R.T @ (a - np.array([0.0, 0.0, G0])) + rng.normal(0, 0.05, 3) + 0.05
            gyro = w + rng.normal(0, 0.003, 3) - 0.01
            s = ImuSample(Stamp(t_cap, t_cap), acc, gyro)
            _same_result(new.predict(s), gen.predict(s))
            continue
        n_pose += 1
        q = fr.quat_mul(fr.rot_to_quat(R), est_ref.quat_exp(rng.normal(0, 8e-4, 3)))
        pp = p + rng.normal(0, 5e-4, 3)
        if n_pose % 41 == 5 or 200 <= n_pose < 212:
            pp = pp + 0.5  # a lone outlier, then twelve in a row
        if n_pose % 53 == 9:
            pp = np.array([0.0, math.nan, 0.0])
        ra, rb = new.update_pose(pp, q, t_cap), gen.update_pose(pp, q, t_cap)
        _same_result(ra, rb)
        if new.initialised and k % 3 == 0:
            for x, y in zip(new.state_at(t_arr), gen.state_at(t_arr), strict=True):
                _close(x, y)
        if new.initialised and k % 25 == 0:
            _close_cov(new.covariance(), gen.covariance())
    assert new.resets == gen.resets and new.fused_poses == gen.fused_poses
    assert {r.value: n for r, n in new.rejections.items()} == {
        r.value: n for r, n in gen.rejections.items()
    }
    assert new.rejections[estimator.Reject.INNOVATION_GATE] >= 10
    assert new.rejections[estimator.Reject.NON_FINITE] >= 1
    assert calls > 0.5 * new.fused_poses, (calls, new.fused_poses)
    for x, y in zip(new.biases(), gen.biases(), strict=True):
        _close(x, y)
    with pytest.raises(InvalidInputError):
        new.state_at(math.nan)


def test_target_compiled_update_same_as_general_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """The target's pose checks, angles, prediction and update in one kernel
    (``kernels.target_pose_fuse``) and its prediction with q_IT (``kernels.target_predict``)
    against the general path, call by call: the same outcomes (reasons, NIS to 1e-7), states to
    1e-9, covariances to 1e-9 relative; through NaN, wrong shapes, quaternions off unit norm
    (within the tolerance and beyond), the other hemisphere, duplicates, time going backwards,
    lone outliers and more than ten in a row (the restart), list input and a custom noise (the general path
    either way)."""
    jit = kernels.ENABLED
    if not jit:
        pytest.skip("the compiled update needs numba")
    calls = {"fuse": 0, "predict": 0}
    real_f, real_p = kernels.target_pose_fuse, kernels.target_predict

    def fuse(*a: object) -> object:
        calls["fuse"] += 1
        return real_f(*a)

    def predict(*a: object) -> object:
        calls["predict"] += 1
        return real_p(*a)

    monkeypatch.setattr(kernels, "target_pose_fuse", fuse)
    monkeypatch.setattr(kernels, "target_predict", predict)
    rng = np.random.default_rng(29)
    a, b = target_estimator.TargetEstimator(), target_estimator.TargetEstimator()
    t = 0.0
    for k in range(600):
        t += 1.0 / 120.0 if k % 61 != 3 else -0.02  # sometimes backwards
        if k % 67 == 4:
            t -= 1.0 / 120.0  # a duplicate time
        p = np.array([0.4 * t, 0.1 * math.sin(t), -0.4]) + rng.normal(0, 5e-4, 3)
        q = fr.quat_from_euler_zyx(0.01 * rng.normal(), 0.01 * rng.normal(), 0.3 * t)
        kw: dict[str, float] = {}
        if k % 43 == 5 or 300 <= k < 316:
            p = p + 0.4  # a lone outlier, then more than ten in a row
        pa: object = p
        qa: object = q
        if k % 29 == 7:
            qa = q * 1.005  # off unit norm within the tolerance
        elif k % 29 == 8:
            qa = q * 1.05  # beyond it
        elif k % 29 == 9:
            qa = -q  # the other hemisphere
        elif k % 29 == 10:
            pa = np.array([0.0, math.nan, 0.0])
        elif k % 29 == 11:
            pa = np.zeros(2)
        elif k % 29 == 12:
            pa, qa = p.tolist(), q.tolist()
        elif k % 29 == 13:
            kw = {"pos_std_m": 2e-3}
        monkeypatch.setattr(kernels, "ENABLED", jit)
        ra = a.update_pose(pa, qa, t, **kw)  # type: ignore[arg-type]
        monkeypatch.setattr(kernels, "ENABLED", False)
        rb = b.update_pose(pa, qa, t, **kw)  # type: ignore[arg-type]
        _same_result(ra, rb)
        if a.initialised and k % 2 == 0:
            t_q = a.t_last + 0.012
            monkeypatch.setattr(kernels, "ENABLED", jit)
            sa = a.state_at(t_q)
            monkeypatch.setattr(kernels, "ENABLED", False)
            sb = b.state_at(t_q)
            for x, y in zip(sa, sb, strict=True):
                _close(x, y)
            _close_cov(a.covariance(), b.covariance())
    monkeypatch.setattr(kernels, "ENABLED", jit)
    assert a.resets == b.resets >= 1 and a.fused == b.fused
    assert {r.value: n for r, n in a.rejections.items()} == {
        r.value: n for r, n in b.rejections.items()
    }
    assert {"innovation_gate", "non_finite", "bad_shape", "bad_quaternion", "duplicate"} <= {
        r.value for r in a.rejections
    }
    assert calls["fuse"] > 300 and calls["predict"] > 200, calls
    with pytest.raises(InvalidInputError):
        a.state_at(math.nan)


def test_quat_to_rot_compiled_same_as_float_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """frames.quat_to_rot's compiled form against its float path: the same matrix bit for bit
    (non-unit quaternions normalised, either hemisphere, a non-contiguous view and a list take
    the float path), and the same error for no rotation (zero, tiny, NaN, Inf)."""
    rng = np.random.default_rng(31)
    jit = kernels.ENABLED
    qs = [rng.normal(size=4) * rng.uniform(0.5, 2.0) for _ in range(200)]
    qs += [np.array([1.0, 0.0, 0.0, 0.0]), np.array([-0.0, 0.0, 1.0, 0.0]), np.ones(8)[::2]]
    for q in qs:
        monkeypatch.setattr(kernels, "ENABLED", jit)
        a = fr.quat_to_rot(q)
        monkeypatch.setattr(kernels, "ENABLED", False)
        b = fr.quat_to_rot(q)
        assert np.array_equal(a, b) and a.shape == (3, 3)
    for bad in ([0.0, 0.0, 0.0, 0.0], [1e-10, 0, 0, 0], [math.nan, 0, 0, 1], [math.inf, 0, 0, 0]):
        msgs = []
        for on in (jit, False):
            monkeypatch.setattr(kernels, "ENABLED", on)
            with pytest.raises(InvalidInputError) as e:
                fr.quat_to_rot(np.array(bad))
            msgs.append(str(e.value))
        assert msgs[0] == msgs[1]


def test_com_offset_float_path_same_as_array_form() -> None:
    """ArmModel.com_offset's plain-float form (no payload) against the array form it replaces
    (``_arm_first_moment_B`` / total mass): bit for bit across the workspace, and a payload still
    takes the array form."""
    arm, ref = arm_model.ArmModel.load(), am_ref.ArmModel.load()
    assert arm._fast_com and arm._R_is_identity  # the shipped arm takes the float form
    rng = np.random.default_rng(37)
    m = arm.hex.mass_kg + arm.arm_mass_kg
    for _ in range(200):
        q = rng.uniform(arm.q_lower, arm.q_upper)
        a = arm.com_offset(q)
        b = arm._arm_first_moment_B(q) / m
        assert np.array_equal(a, b), (a, b)
        _close(arm.com_offset(q, 0.2), ref.com_offset(q, 0.2), 1e-12)
    with pytest.raises(InvalidInputError):
        arm.com_offset(np.full(7, np.nan))


@pytest.mark.parametrize("imu_hz", [250.0, 0.0])
def test_state_at_compiled_same_as_general_path(
    imu_hz: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``state_at``'s prediction in one kernel (``kernels.predict_state``) against its float
    path, inertial and constant-velocity: between events, at an event, and far past the last one
    (the bounded number of sub-steps), to 1e-9; NaN and too-old queries raise the same typed
    errors."""
    jit = kernels.ENABLED
    if not jit:
        pytest.skip("the compiled prediction needs numba")
    rng = np.random.default_rng(41)
    est = estimator.VehicleEstimator()
    calls = 0
    real = kernels.predict_state

    def counted(*args: object) -> object:
        nonlocal calls
        calls += 1
        return real(*args)

    monkeypatch.setattr(kernels, "predict_state", counted)
    for _, kind, t_cap in _events(rng, 1.5, imu_hz, 120.0, 0.01, 0.003, None, 0.0):
        p, a, R, w = _truth(t_cap)
        if kind == 0:
            acc = R.T @ (a - np.array([0.0, 0.0, G0])) + rng.normal(0, 0.05, 3)
            est.predict(ImuSample(Stamp(t_cap, t_cap), acc, w + rng.normal(0, 0.003, 3)))
        else:
            q = fr.quat_mul(fr.rot_to_quat(R), est_ref.quat_exp(rng.normal(0, 8e-4, 3)))
            est.update_pose(p + rng.normal(0, 5e-4, 3), q, t_cap)
        if est.initialised and rng.uniform() < 0.3:
            for dt in (-0.003, 0.0, 0.0021, 0.013, 3.0):
                t_q = est.t_latest + dt
                monkeypatch.setattr(kernels, "ENABLED", jit)
                xa = est.state_at(t_q)
                monkeypatch.setattr(kernels, "ENABLED", False)
                xb = est.state_at(t_q)
                for x, y in zip(xa, xb, strict=True):
                    _close(x, y)
    assert est.inertial == (imu_hz > 0) and calls > 100
    for bad in (math.nan, -1.0):
        msgs = []
        for on in (jit, False):
            monkeypatch.setattr(kernels, "ENABLED", on)
            with pytest.raises(InvalidInputError) as e:
                est.state_at(bad)
            msgs.append(str(e.value))
        assert msgs[0] == msgs[1]
