"""Vehicle ESKF: convergence on a synthetic flight, latency compensation, biases, rejections,
covariance properties. The synthetic IMU is derived analytically from the trajectory."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.core import frames as fr
from bridge.core.estimator import (
    EstimatorConfig,
    Reject,
    SampleRejected,
    VehicleEstimator,
    quat_exp,
    quat_log,
)
from bridge.core.params import G0
from bridge.types import ImuSample, RigidBodyPose, Stamp

G_I = np.array([0.0, 0.0, G0])


def truth(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Circle (r = 1 m, 0.6 m/s) with a slow climb wave, yaw turning at 0.4 rad/s, and small
    roll/pitch waves: returns p_I, v_I, a_I, R_IB, ω_B."""
    r, w = 1.0, 0.6
    p = np.array([r * math.cos(w * t), r * math.sin(w * t), -1.5 + 0.2 * math.sin(0.7 * t)])
    v = np.array([-r * w * math.sin(w * t), r * w * math.cos(w * t), 0.14 * math.cos(0.7 * t)])
    a = np.array(
        [-r * w * w * math.cos(w * t), -r * w * w * math.sin(w * t), -0.098 * math.sin(0.7 * t)]
    )

    def R_of(tt: float) -> np.ndarray:
        return fr.rot_zyx(0.1 * math.sin(1.1 * tt), 0.08 * math.cos(0.9 * tt), 0.4 * tt)

    h = 1e-6
    R = R_of(t)
    Rdot = (R_of(t + h) - R_of(t - h)) / (2 * h)
    return p, v, a, R, fr.vee(R.T @ Rdot)


def imu_at(t, rng, ba=None, bg=None, sa=0.05, sg=0.003):
    _, _, a, R, w = truth(t)
    ba = np.zeros(3) if ba is None else ba
    bg = np.zeros(3) if bg is None else bg
    acc = R.T @ (a - G_I) + ba + rng.normal(0, sa, 3)
    gyro = w + bg + rng.normal(0, sg, 3)
    return ImuSample(Stamp(t, t), acc, gyro)


def pose_at(t, rng, sp=5e-4, sa=8.7e-4):  # 0.05°
    p, _, _, R, _ = truth(t)
    q = fr.quat_mul(fr.rot_to_quat(R), quat_exp(rng.normal(0, sa, 3)))
    return p + rng.normal(0, sp, 3), q


def att_err(q, R):
    return float(np.linalg.norm(quat_log(fr.quat_mul(fr.quat_conj(fr.rot_to_quat(R)), q))))


def run(
    duration,
    *,
    imu_hz=250.0,
    mocap_hz=120.0,
    delay=0.0,
    compensate=True,
    ba=None,
    bg=None,
    use_imu=True,
    seed=1,
    t_eval_from=3.0,
    imu_delay=0.0,
    fc_rates_hz=0.0,
    delay_jitter=0.0,
    specific_force=False,
):
    """Feed events in arrival order; return the estimator and per-sample errors at 'now'
    (``specific_force``: the true accelerometer reading at 'now', noisy, given to ``state_at``;
    a fifth column then holds the velocity error along the true acceleration)."""
    rng = np.random.default_rng(seed)
    rng_f = np.random.default_rng(seed + 200)  # its own stream: runs with and without pair up
    est = VehicleEstimator()
    events = []
    if use_imu:
        events += [(k / imu_hz + imu_delay, 0, k / imu_hz) for k in range(int(duration * imu_hz))]
    jit = np.random.default_rng(seed + 100).uniform(0.0, delay_jitter, int(duration * mocap_hz))
    events += [
        (k / mocap_hz + delay + jit[k], 1, k / mocap_hz) for k in range(int(duration * mocap_hz))
    ]
    if fc_rates_hz:  # the FC's ATTITUDE body rates, 8 ms old on arrival
        events += [
            (k / fc_rates_hz + 0.008, 2, k / fc_rates_hz)
            for k in range(int(duration * fc_rates_hz))
        ]
    events.sort()
    errs = []
    for t_arr, kind, t_cap in events:
        if kind == 2:
            if est.initialised:
                assert est.update_rates(truth(t_cap)[4] + rng.normal(0, 0.01, 3), t_cap)
        elif kind == 0:
            assert est.predict(imu_at(t_cap, rng, ba, bg))
        else:
            p, q = pose_at(t_cap, rng)
            res = est.update_pose(p, q, t_cap if compensate else t_arr)
            # Only at start-up may a pose predate the first one fused (shuffled arrivals).
            assert res.accepted or (res.reason is Reject.TOO_OLD and t_cap < 0.05), res
        if t_arr >= t_eval_from and est.initialised:
            p_t, v_t, a_t, R_t, w_t = truth(t_arr)
            f = R_t.T @ (a_t - G_I) + rng_f.normal(0, 0.05, 3) if specific_force else None
            s = est.state_at(t_arr, specific_force_B=f)
            errs.append(
                (
                    np.linalg.norm(s.p_I - p_t),
                    np.linalg.norm(s.v_I - v_t),
                    att_err(s.q_IB, R_t),
                    np.linalg.norm(s.omega_B - w_t),
                    float((s.v_I - v_t) @ a_t) / float(np.linalg.norm(a_t)),
                )
            )
    return est, np.array(errs)


def test_synthetic_imu_is_consistent():
    # Integrating the synthetic specific force and gyro reproduces the trajectory (test of the test).
    rng = np.random.default_rng(0)
    est = VehicleEstimator()
    p0, q0 = truth(0.0)[0], fr.rot_to_quat(truth(0.0)[3])
    est.predict(imu_at(0.0, rng, sa=0, sg=0))
    est.update_pose(p0, q0, 0.0)
    est._log[-1].s.v = truth(0.0)[1].copy()
    for k in range(1, 501):
        est.predict(imu_at(k * 0.002, rng, sa=0, sg=0))
    s = est.state_at(1.0)
    p, v, _, R, _ = truth(1.0)
    assert np.linalg.norm(s.p_I - p) < 1e-4
    assert np.linalg.norm(s.v_I - v) < 1e-4
    assert att_err(s.q_IB, R) < 1e-5


def test_converges_on_circle_with_rotation():
    est, e = run(8.0)
    rms = np.sqrt((e**2).mean(axis=0))
    print(
        f"ESKF rms errors p {rms[0] * 1e3:.2f} mm, v {rms[1] * 1e3:.1f} mm/s, "
        f"att {math.degrees(rms[2]):.3f} deg, omega {rms[3]:.4f} rad/s"
    )
    assert est.inertial
    assert rms[0] < 2e-3 and rms[1] < 0.03 and rms[2] < math.radians(0.2) and rms[3] < 0.02


def test_filter_is_consistent_nees():
    """With the filter's noise model equal to the simulated noise, the normalised estimation error
    squared of (δp, δv, δθ) averages to its 9 degrees of freedom: Jacobians, noise scaling and
    the error-state reset are right (an optimistic or pessimistic filter lands far off)."""
    cfg = EstimatorConfig(
        acc_noise=0.05,
        gyro_noise=0.003,
        imu_dt_nominal_s=1 / 250,
        mocap_pos_std_m=5e-4,
        mocap_att_std_rad=8.7e-4,
        acc_bias_rw=1e-4,
        gyro_bias_rw=1e-5,
    )
    rng = np.random.default_rng(3)
    est = VehicleEstimator(cfg)
    nees = []
    events = sorted([(k / 250, 0) for k in range(2000)] + [(k / 120 + 1e-5, 1) for k in range(960)])
    for t, kind in events:
        if kind == 0:
            est.predict(imu_at(t, rng))
            continue
        est.update_pose(*pose_at(t, rng), t)
        if t > 2.0:
            s = est._log[-1].s  # the state right after this update, at time s.t
            p, v, _, R, _ = truth(s.t)
            dth = quat_log(fr.quat_mul(fr.quat_conj(s.q), fr.rot_to_quat(R)))
            e = np.concatenate([p - s.p, v - s.v, dth])
            nees.append(float(e @ np.linalg.solve(s.P[:9, :9], e)))
    m = float(np.mean(nees))
    print(f"NEES (9 dof) mean {m:.2f} over {len(nees)} updates")
    assert 5.0 < m < 14.0


def test_latency_compensation_beats_naive_fusion():
    _, comp = run(6.0, delay=0.015, compensate=True)
    _, naive = run(6.0, delay=0.015, compensate=False)
    rc = np.sqrt((comp**2).mean(axis=0))
    rn = np.sqrt((naive**2).mean(axis=0))
    print(
        f"15 ms delay: compensated p {rc[0] * 1e3:.2f} mm att {math.degrees(rc[2]):.3f} deg; "
        f"naive p {rn[0] * 1e3:.2f} mm att {math.degrees(rn[2]):.3f} deg"
    )
    assert rc[0] < 2e-3 and rc[0] < 0.5 * rn[0]
    assert rc[2] < 0.5 * rn[2]


def test_poses_arriving_out_of_order_are_fused_at_their_capture_time():
    # Mocap latency 5-25 ms, uniformly random: at 120 Hz consecutive poses swap order often.
    est, e = run(5.0, delay=0.005, delay_jitter=0.02)
    rms = np.sqrt((e**2).mean(axis=0))
    print(f"shuffled poses: p {rms[0] * 1e3:.2f} mm att {math.degrees(rms[2]):.3f} deg")
    n_rej = sum(est.rejections.values())
    assert n_rej <= 3 and est.fused_poses == int(5.0 * 120) - 1 - n_rej
    assert rms[0] < 2e-3 and rms[2] < math.radians(0.1)


def test_imu_arriving_after_the_mocap_is_replayed():
    # The FC's IMU reaches the NUC 20 ms after capture, the mocap 5 ms: poses are fused before
    # the IMU covering their capture time arrives; the late IMU rewinds and replays them.
    est, late = run(6.0, delay=0.005, imu_delay=0.02)
    _, prompt = run(6.0, delay=0.005)
    rl = np.sqrt((late**2).mean(axis=0))
    rp = np.sqrt((prompt**2).mean(axis=0))
    print(
        f"IMU 20 ms late: p {rl[0] * 1e3:.2f} mm att {math.degrees(rl[2]):.3f} deg "
        f"(prompt IMU: p {rp[0] * 1e3:.2f} mm att {math.degrees(rp[2]):.3f} deg)"
    )
    assert est.inertial and sum(est.rejections.values()) == 0
    assert rl[0] < 2e-3 and rl[2] < math.radians(0.1)


def test_bias_estimation_converges():
    ba = np.array([0.15, -0.10, 0.12])
    bg = np.array([0.02, -0.015, 0.01])
    est, _ = run(20.0, ba=ba, bg=bg, imu_hz=200.0, mocap_hz=100.0)
    eba, ebg = est.biases()
    print(f"bias errors: acc {np.abs(eba - ba)} m/s², gyro {np.abs(ebg - bg)} rad/s")
    assert np.all(np.abs(ebg - bg) < 2e-3)
    assert np.all(np.abs(eba - ba) < 0.03)


def test_mocap_only_constant_velocity_mode():
    est, e = run(6.0, use_imu=False, delay=0.01)
    rms = np.sqrt((e**2).mean(axis=0))
    print(f"mocap-only rms p {rms[0] * 1e3:.2f} mm v {rms[1] * 1e3:.1f} mm/s omega {rms[3]:.3f}")
    assert not est.inertial
    assert rms[0] < 3e-3 and rms[1] < 0.07 and rms[3] < 0.15


def test_mocap_only_state_carried_to_now_with_the_accelerometer():
    """The CV model's velocity is the one at the newest pose's capture time: in the circle
    (0.36 m/s² centripetal) it trails along the acceleration by the filter's own lag plus
    a × the pose's age (here the mocap delay). The accelerometer as a known input over that
    age removes the second part; in the inertial model the reading is ignored (the IMU is
    already in it)."""
    for delay in (0.01, 0.03):
        _, plain = run(6.0, use_imu=False, delay=delay)
        _, imu = run(6.0, use_imu=False, delay=delay, specific_force=True)
        lag, lag_imu = float(np.mean(plain[:, 4])), float(np.mean(imu[:, 4]))
        a = 0.6**2
        print(f"delay {delay}: v along a {lag * 1e3:.1f} → {lag_imu * 1e3:.1f} mm/s")
        assert lag < -a * delay  # the lag is there, along −a
        assert abs((lag_imu - lag) - a * delay) < 0.2 * a * delay
        rp, ri = (np.sqrt((e[:, :2] ** 2).mean(axis=0)) for e in (plain, imu))
        assert ri[0] <= rp[0] * 1.02 and ri[1] <= rp[1]  # rms
    est, _ = run(3.0, use_imu=True, delay=0.01)
    s0 = est.state_at(est.t_latest + 0.02)
    s1 = est.state_at(est.t_latest + 0.02, specific_force_B=[5.0, 0.0, -G0])
    assert np.array_equal(s0.v_I, s1.v_I) and np.array_equal(s0.p_I, s1.p_I)


def test_state_at_specific_force_frame_cap_and_rejection():
    """a = R_IB f_B + g e₃ (a wrong frame or a missing g shows), over the age since the newest
    pose, capped at ``accel_extrapolation_max_s``; non-finite input is rejected."""
    est = VehicleEstimator()
    q = fr.rot_to_quat(fr.rot_zyx(0.0, 0.0, math.pi / 2))  # facing east: x_B = east
    assert est.update_pose([0.0, 0.0, -1.0], q, 1.0)
    t = 1.02
    s0 = est.state_at(t)
    s1 = est.state_at(t, specific_force_B=[2.0, 0.0, -G0])  # 2 m/s² forward = east
    assert np.allclose(s1.v_I - s0.v_I, [0.0, 2.0 * 0.02, 0.0], atol=1e-12)
    assert np.allclose(s1.p_I - s0.p_I, [0.0, 0.5 * 2.0 * 0.02**2, 0.0], atol=1e-12)
    cap = est.cfg.accel_extrapolation_max_s
    s2 = est.state_at(1.0 + 10 * cap, specific_force_B=[0.0, 0.0, -G0 - 1.0])  # 1 m/s² up
    s3 = est.state_at(1.0 + 10 * cap)
    assert np.allclose(s2.v_I - s3.v_I, [0.0, 0.0, -cap], atol=1e-12)
    # 3 g sideways is no flight of this vehicle: a bad sample, left out
    s4 = est.state_at(t, specific_force_B=[3.0 * G0, 0.0, -G0])
    assert np.array_equal(s4.v_I, s0.v_I) and np.array_equal(s4.p_I, s0.p_I)
    for bad in ([math.nan, 0.0, 0.0], [0.0, math.inf, 0.0], [1.0, 2.0]):
        with pytest.raises(SampleRejected):
            est.state_at(t, specific_force_B=bad)


def test_mocap_only_with_fc_body_rates():
    _, plain = run(6.0, use_imu=False, delay=0.01)
    est, e = run(6.0, use_imu=False, delay=0.01, fc_rates_hz=100.0)
    rp = np.sqrt((plain**2).mean(axis=0))
    rms = np.sqrt((e**2).mean(axis=0))
    print(
        f"mocap-only + FC rates at 100 Hz: omega rms {rms[3]:.4f} rad/s (without {rp[3]:.4f}), "
        f"att {math.degrees(rms[2]):.3f} deg (without {math.degrees(rp[2]):.3f})"
    )
    assert not est.inertial
    assert rms[3] < 0.5 * rp[3] and rms[3] < 0.04
    assert rms[2] <= rp[2] * 1.05


def test_switches_to_imu_and_back_on_timeout():
    rng = np.random.default_rng(3)
    est = VehicleEstimator()
    for k in range(60):  # 0.5 s mocap only
        est.update_pose(*pose_at(k / 120, rng), k / 120)
    assert not est.inertial
    t = 0.5
    for k in range(250):  # 1 s with IMU at 250 Hz and mocap
        t = 0.5 + k / 250
        assert est.predict(imu_at(t, rng))
        if k % 2 == 0:
            assert est.update_pose(*pose_at(t, rng), t)
    assert est.inertial
    for k in range(1, 40):  # IMU goes silent
        tk = t + k / 120
        assert est.update_pose(*pose_at(tk, rng), tk)
    assert not est.inertial
    s = est.state_at(tk)
    assert np.linalg.norm(s.p_I - truth(tk)[0]) < 5e-3


def test_rejections_are_typed_and_counted():
    rng = np.random.default_rng(4)
    est = VehicleEstimator(EstimatorConfig(horizon_s=0.1))
    with pytest.raises(SampleRejected) as ei:
        est.state_at(0.0)
    assert ei.value.reason is Reject.NOT_INITIALISED
    for k in range(100):
        est.predict(imu_at(k / 250, rng))
        if k % 2 == 0:
            est.update_pose(*pose_at(k / 250, rng), k / 250)
    before = est.state_at(est.t_latest)
    p, q = pose_at(0.3, rng)
    bad = [
        (
            est.predict(ImuSample(Stamp(1, 1), np.array([0, np.nan, 0]), np.zeros(3))),
            Reject.NON_FINITE,
        ),
        (est.predict(ImuSample(Stamp(0.2, 0.2), np.zeros(3), np.zeros(3))), Reject.TIME_BACKWARDS),
        (est.predict(imu_at(99 / 250, rng)), Reject.DUPLICATE),
        (est.predict(ImuSample(Stamp(1, 1), np.zeros(2), np.zeros(3))), Reject.BAD_SHAPE),
        (est.update_pose(p, q, math.inf), Reject.NON_FINITE),
        (est.update_pose([0, 0, math.nan], q, 0.39), Reject.NON_FINITE),
        (est.update_pose(p, 2 * q, 0.39), Reject.BAD_QUATERNION),
        (est.update_pose(p, q, 0.2), Reject.TOO_OLD),
        (est.update_pose(p, q, 98 / 250), Reject.DUPLICATE),
        (est.update_pose(p + 1.0, q, 0.395), Reject.INNOVATION_GATE),
        (
            est.update_rigid_body(
                RigidBodyPose("uav", Stamp(0.397, 0.397), p, q, tracking_valid=False)
            ),
            Reject.TRACKING_LOST,
        ),
    ]
    for res, reason in bad:
        assert not res.accepted and res.reason is reason
        assert not res
    assert sum(est.rejections.values()) == len(bad)
    assert est.rejections[Reject.NON_FINITE] == 3
    after = est.state_at(est.t_latest)
    for a, b in zip(before, after, strict=True):
        assert np.array_equal(a, b)  # nothing was touched
        a += 1.0  # the caller owns what it got: the estimator's log must not change
    for a, b in zip(after, est.state_at(est.t_latest), strict=True):
        assert np.array_equal(a, b)
    with pytest.raises(SampleRejected):
        est.state_at(0.0)
    est.reset()
    assert not est.initialised
    assert est.update_rates(np.zeros(3), 1.0).reason is Reject.NOT_INITIALISED


def test_gated_outliers_then_reset_on_persistent_jump():
    rng = np.random.default_rng(5)
    est = VehicleEstimator()
    for k in range(120):
        est.update_pose(*pose_at(k / 120, rng), k / 120)
    # The rigid body is re-defined 0.5 m away (persistent): after N gated samples, re-initialise.
    for k in range(120, 140):
        p, q = pose_at(k / 120, rng)
        est.update_pose(p + 0.5, q, k / 120)
    assert est.resets >= 1
    assert np.linalg.norm(est.state_at(139 / 120).p_I - (truth(139 / 120)[0] + 0.5)) < 0.02


finite = st.floats(-20, 20, allow_nan=False, allow_infinity=False)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 3),
            st.lists(finite, min_size=6, max_size=6),
            st.floats(0.0005, 0.02),
            st.floats(0.0, 0.03),
        ),
        min_size=5,
        max_size=60,
    ),
    st.booleans(),
)
def test_covariance_stays_symmetric_psd(ops, with_imu):
    est = VehicleEstimator()
    rng = np.random.default_rng(0)
    t = 0.0
    est.update_pose(np.zeros(3), np.array([1.0, 0, 0, 0]), t)
    for kind, xs, dt, lag in ops:
        t += dt
        if kind == 0 and with_imu:
            est.predict(
                ImuSample(
                    Stamp(t, t), np.array(xs[:3]) + np.array([0, 0, -G0]), 0.2 * np.array(xs[3:])
                )
            )
        elif kind == 3:
            est.update_rates(0.05 * np.array(xs[3:]), t - lag)
        else:
            q = fr.quat_mul(np.array([1.0, 0, 0, 0]), quat_exp(rng.normal(0, 0.01, 3)))
            est.update_pose(0.01 * np.array(xs[:3]), q, t - lag)
        P = est.covariance()
        assert np.all(np.isfinite(P))
        assert np.allclose(P, P.T, atol=1e-12 * max(1.0, np.abs(P).max()))
        assert np.linalg.eigvalsh(P).min() > -1e-9 * max(1.0, np.abs(P).max())


# --- fast small-matrix inverse (direct LAPACK gufunc) against np.linalg.inv ----------------------


def test_inv_small_matches_numpy_bit_for_bit_and_raises_on_singular() -> None:
    from bridge.core.linalg import inv_small

    rng = np.random.default_rng(11)
    for n in (4, 6):
        for scale in (1e-8, 1e-3, 1.0, 1e4):
            for _ in range(50):
                A = rng.normal(size=(n, n)) * scale
                S = A @ A.T + np.diag(rng.uniform(1e-9, 1.0, n)) * scale * scale
                ref = np.linalg.inv(S)
                got = inv_small(S)
                assert got.shape == (n, n) and got.dtype == np.float64
                assert np.array_equal(got, ref)
                assert got is not S
        # nearly singular (condition ~1e12) still equal to numpy
        S = np.diag([1.0] * (n - 1) + [1e-12])
        assert np.array_equal(inv_small(S), np.linalg.inv(S))
    with pytest.warns(RuntimeWarning), pytest.raises(np.linalg.LinAlgError):
        inv_small(np.zeros((6, 6)))


def test_pose_fusion_same_as_with_numpy_inverse(monkeypatch: pytest.MonkeyPatch) -> None:
    """The estimator with the direct gufunc and with np.linalg.inv: same states and P."""
    import bridge.core.estimator as est_mod

    def run() -> tuple[list[np.ndarray], np.ndarray]:
        rng = np.random.default_rng(5)
        e = VehicleEstimator()
        out: list[np.ndarray] = []
        t = 0.0
        for k in range(200):
            t = k * 0.004
            e.predict(
                ImuSample(
                    Stamp(t, t),
                    np.array([0.0, 0.0, -G0]) + rng.normal(0, 0.05, 3),
                    np.array([0.0, 0.0, 0.1]) + rng.normal(0, 0.003, 3),
                )
            )
            if k % 3 == 2:
                q = fr.quat_from_euler_zyx(0.01, -0.02, 0.1 * t)
                if k % 2:
                    q = -q  # the same rotation, other sign
                e.update_pose(rng.normal(0, 1e-3, 3), q, t - 0.008)
                s = e.state_at(t)
                out += [s.p_I, s.v_I, s.q_IB, s.omega_B]
        return out, e.covariance()

    new, P_new = run()
    monkeypatch.setattr(est_mod, "inv_small", np.linalg.inv)
    ref, P_ref = run()
    assert len(new) == len(ref) > 0
    for a, b in zip(new, ref, strict=True):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-15)
    assert np.allclose(P_new, P_ref, rtol=1e-12, atol=1e-18)


def _update_reference(s: object, p: np.ndarray, q: np.ndarray, rdiag: np.ndarray) -> tuple:
    """The pose update written out plainly with numpy: H, S = H P Hᵀ + R, K = P Hᵀ S⁻¹, Joseph
    form, injection, reset Jacobian G = I − ½ S(δθ) on the attitude block, symmetrised."""
    P = s.P  # type: ignore[attr-defined]
    n = P.shape[0]
    H = np.zeros((6, n))
    H[[0, 1, 2, 3, 4, 5], [0, 1, 2, 6, 7, 8]] = 1.0
    q_hat = s.q  # type: ignore[attr-defined]
    dq = fr.quat_mul(np.array([q_hat[0], -q_hat[1], -q_hat[2], -q_hat[3]]), q)
    if dq[0] < 0.0:
        dq = -dq
    sn = float(np.linalg.norm(dq[1:]))
    rot = 2.0 * dq[1:] if sn < 1e-12 else 2.0 * math.atan2(sn, dq[0]) / sn * dq[1:]
    r = np.concatenate([p - s.p, rot])  # type: ignore[attr-defined]
    R = np.diag(rdiag)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    IKH = np.eye(n) - K @ H
    Pj = IKH @ P @ IKH.T + K @ R @ K.T
    dx = K @ r
    G = np.eye(n)
    G[6:9, 6:9] = np.eye(3) - 0.5 * fr.skew(dx[6:9])
    Pn = G @ Pj @ G.T
    return dx, 0.5 * (Pn + Pn.T)


@pytest.mark.parametrize("with_imu", [True, False])
def test_update_same_as_plain_joseph_form(with_imu: bool) -> None:
    """One pose update (15-state inertial and 12-state CV model) against the textbook form."""
    rng = np.random.default_rng(21 if with_imu else 22)
    for trial in range(40):
        e = VehicleEstimator()
        t = 0.0
        for k in range(30):
            t = 0.004 * k
            if with_imu:
                e.predict(
                    ImuSample(
                        Stamp(t, t),
                        np.array([0.0, 0.0, -G0]) + rng.normal(0, 0.3, 3),
                        rng.normal(0, 0.2, 3),
                    )
                )
            if k % 5 == 4:
                e.update_pose(
                    rng.normal(0, 1e-3, 3), fr.quat_from_euler_zyx(*rng.normal(0, 0.01, 3)), t
                )
        s = e._log[-1].s.copy()
        assert s.inertial == with_imu
        z = rng.normal(0, 3e-3, 3)
        qz = fr.quat_from_euler_zyx(*rng.normal(0, 0.02, 3))
        if trial % 2:
            qz = -qz  # the same rotation, other sign
        if trial % 7 == 3:
            z, qz = s.p.copy(), s.q.copy()  # zero innovation
        rdiag = e._rdiag_mocap
        dx_ref, P_ref = _update_reference(s, z, qz, rdiag)
        p0, v0, q0 = s.p.copy(), s.v.copy(), s.q.copy()
        e._innov_cache = None
        e._update(s, z, qz, rdiag)
        assert np.allclose(s.p, p0 + dx_ref[:3], rtol=1e-12, atol=1e-15)
        assert np.allclose(s.v, v0 + dx_ref[3:6], rtol=1e-12, atol=1e-15)
        q_ref = fr.quat_mul(
            q0,
            np.concatenate([[1.0], 0.5 * dx_ref[6:9]])
            if np.linalg.norm(dx_ref[6:9]) < 1e-12
            else np.concatenate(
                [
                    [math.cos(0.5 * np.linalg.norm(dx_ref[6:9]))],
                    math.sin(0.5 * np.linalg.norm(dx_ref[6:9]))
                    * dx_ref[6:9]
                    / np.linalg.norm(dx_ref[6:9]),
                ]
            ),
        )
        q_ref = q_ref / np.linalg.norm(q_ref)
        q_ref = q_ref if q_ref[0] >= 0.0 else -q_ref
        assert np.allclose(s.q, q_ref, rtol=1e-12, atol=1e-15)
        scale = float(np.abs(P_ref).max())
        assert np.abs(s.P - P_ref).max() <= 1e-12 * scale
        assert np.array_equal(s.P, s.P.T)


@pytest.mark.parametrize("use_imu", [False, True])
def test_a_prediction_far_past_the_last_event_costs_a_bounded_number_of_steps(
    use_imu: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With mocap and the FC link both gone no event comes, and every cycle asks for the state
    further out; each prediction must cost the same (it once stepped the whole gap in 10 ms
    steps, every cycle), and a constant-velocity one stays exact however far it goes."""
    est, _ = run(2.0, use_imu=use_imu, t_eval_from=99.0)
    steps = {"n": 0}
    for name in ("_step_cv", "_step_inertial"):
        orig = getattr(est, name)

        def counted(*a, _orig=orig, **k):  # type: ignore[no-untyped-def]
            steps["n"] += 1
            return _orig(*a, **k)

        monkeypatch.setattr(est, name, counted)
    t0 = est.t_latest
    base = est.state_at(t0)
    for gap in (0.2, 5.0, 100.0, 3600.0):
        steps["n"] = 0
        s = est.state_at(t0 + gap)
        assert steps["n"] <= 50, (gap, steps["n"])
        assert np.all(np.isfinite(s.p_I)) and np.all(np.isfinite(s.q_IB))
        if not use_imu:
            assert np.allclose(s.p_I, base.p_I + base.v_I * gap, rtol=1e-9, atol=1e-9)
