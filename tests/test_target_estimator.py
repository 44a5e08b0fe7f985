"""Target estimator on line and circle paths at 0.3 m/s with mocap noise and latency."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.core import frames as fr
from bridge.core.estimator import Reject, SampleRejected
from bridge.core.target_estimator import TargetEstimator
from bridge.types import RigidBodyPose, Stamp

SPEED = 0.3


def line(t):
    h = math.radians(30.0)
    p = np.array([SPEED * t * math.cos(h), SPEED * t * math.sin(h), -0.4])
    v = np.array([SPEED * math.cos(h), SPEED * math.sin(h), 0.0])
    return p, v, h, 0.0


def circle(t, radius=1.0):
    w = SPEED / radius
    p = np.array([radius * math.sin(w * t), radius * (1 - math.cos(w * t)), -0.4])
    v = np.array([SPEED * math.cos(w * t), SPEED * math.sin(w * t), 0.0])
    return p, v, fr.wrap_pi(w * t + 0.2), w  # asset x axis 0.2 rad off the direction of travel


def run(path, duration=12.0, hz=120.0, delay=0.012, seed=0, sp=5e-4, sa=8.7e-4):
    rng = np.random.default_rng(seed)
    est = TargetEstimator()
    ev, ey, er = [], [], []
    for k in range(int(duration * hz)):
        t = k / hz
        p, _, yaw, _ = path(t)
        q = fr.quat_from_euler_zyx(rng.normal(0, sa), rng.normal(0, sa), yaw + rng.normal(0, sa))
        assert est.update_pose(p + rng.normal(0, sp, 3), q, t)
        t_now = t + delay  # the sample is consumed 'delay' after capture: predict to now
        if t_now > 4.0:
            s = est.state_at(t_now)
            p_n, v_n, yaw_n, r_n = path(t_now)
            ev.append(np.linalg.norm(s.v_I - v_n))
            ey.append(abs(fr.wrap_pi(s.yaw - yaw_n)))
            er.append(abs(s.yaw_rate - r_n))
            assert np.linalg.norm(s.p_I - p_n) < 5e-3
    return est, np.array(ev), np.array(ey), np.array(er)


@pytest.mark.parametrize("name,path", [("line", line), ("circle", circle)])
def test_velocity_and_yaw_rate(name, path):
    _, ev, ey, er = run(path)
    print(
        f"{name} @0.3 m/s: |v| err rms {np.sqrt((ev**2).mean()) * 1e3:.1f} mm/s "
        f"(max {ev.max() * 1e3:.1f}), yaw err rms {math.degrees(np.sqrt((ey**2).mean())):.3f} deg, "
        f"yaw-rate err rms {np.sqrt((er**2).mean()):.4f} rad/s"
    )
    assert np.sqrt((ev**2).mean()) < 0.015 and ev.max() < 0.045
    assert np.sqrt((ey**2).mean()) < math.radians(0.3)
    assert np.sqrt((er**2).mean()) < 0.025


def test_yaw_rate_converges_on_circle():
    est, *_ = run(circle, duration=10.0)
    s = est.state_at(est.t_last)
    assert abs(s.yaw_rate - SPEED / 1.0) < 0.02
    # The predicted position 0.5 s ahead follows the arc, not the tangent.
    t = est.t_last + 0.5
    assert np.linalg.norm(est.state_at(t).p_I - circle(t)[0]) < 0.01


def start(t):
    """Starts from rest at 0.5 m/s² up to 0.3 m/s (TurtleBot-like), heading north."""
    t1 = SPEED / 0.5
    if t < 2.0:
        return np.array([0.0, 0.0, -0.4]), np.zeros(3), 0.0, 0.0
    tau = t - 2.0
    s = 0.25 * tau**2 if tau < t1 else 0.25 * t1**2 + SPEED * (tau - t1)
    v = 0.5 * tau if tau < t1 else SPEED
    return np.array([s, 0.0, -0.4]), np.array([v, 0.0, 0.0]), 0.0, 0.0


def test_start_from_rest_lag_is_bounded():
    rng = np.random.default_rng(2)
    est = TargetEstimator()
    worst = 0.0
    for k in range(6 * 120):
        t = k / 120
        p, _, yaw, _ = start(t)
        est.update_pose(p + rng.normal(0, 5e-4, 3), fr.quat_from_euler_zyx(0, 0, yaw), t)
        if t > 1.0:
            worst = max(worst, float(np.linalg.norm(est.state_at(t).v_I - start(t)[1])))
    print(f"start 0.5 m/s² → 0.3 m/s: worst velocity error {worst * 1e3:.1f} mm/s")
    assert worst < 0.06


def test_yaw_wraps_through_pi():
    est = TargetEstimator()
    for k in range(200):
        t = k / 100
        yaw = fr.wrap_pi(math.pi - 0.5 + 0.5 * t)  # crosses ±π at t = 1 s
        est.update_pose(np.zeros(3), fr.quat_from_euler_zyx(0, 0, yaw), t)
    s = est.state_at(1.99)
    assert abs(fr.wrap_pi(s.yaw - (math.pi - 0.5 + 0.5 * 1.99))) < 0.01
    assert abs(s.yaw_rate - 0.5) < 0.05


def test_rejections_stale_and_reset():
    est = TargetEstimator()
    assert est.stale(0.0)
    with pytest.raises(SampleRejected):
        est.state_at(0.0)
    q = np.array([1.0, 0, 0, 0])
    assert est.update_pose([0, 0, 0], q, 1.0)
    assert not est.stale(1.1) and est.stale(1.3)
    cases = [
        (est.update_pose([0, math.nan, 0], q, 1.1), Reject.NON_FINITE),
        (est.update_pose([0, 0, 0], [1, 0, 0], 1.1), Reject.BAD_SHAPE),
        (est.update_pose([0, 0, 0], [math.inf, 0, 0, 0], 1.1), Reject.NON_FINITE),
        (est.update_pose([0, 0, 0], q, 0.9), Reject.TIME_BACKWARDS),
        (est.update_pose([0, 0, 0], q, 1.0), Reject.DUPLICATE),
        (est.update_pose([0, 0, 0], 0.5 * q, 1.1), Reject.BAD_QUATERNION),
        (est.update_pose([3, 0, 0], q, 1.01), Reject.INNOVATION_GATE),
        (
            est.update_rigid_body(
                RigidBodyPose("t", Stamp(1.1, 1.1), np.zeros(3), q, tracking_valid=False)
            ),
            Reject.TRACKING_LOST,
        ),
    ]
    for res, reason in cases:
        assert not res and res.reason is reason
    assert sum(est.rejections.values()) == len(cases)
    assert est.t_last == 1.0
    with pytest.raises(SampleRejected):
        est.state_at(0.5)
    est.reset()
    assert not est.initialised and est.stale(1.0)


@settings(max_examples=30, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(0.001, 0.2), st.floats(-5, 5), st.floats(-5, 5), st.floats(-math.pi, math.pi)
        ),
        min_size=2,
        max_size=40,
    )
)
def test_covariance_symmetric_psd(samples):
    est = TargetEstimator()
    t = 0.0
    for dt, x, y, yaw in samples:
        t += dt
        est.update_pose([x, y, -0.4], fr.quat_from_euler_zyx(0, 0, yaw), t)
        P = est.covariance()
        assert np.allclose(P, P.T, atol=1e-12)
        assert np.linalg.eigvalsh(P).min() > -1e-12


def test_pose_fusion_same_as_with_numpy_inverse(monkeypatch: pytest.MonkeyPatch) -> None:
    """The direct LAPACK inverse (``inv_small``) against np.linalg.inv: same states and P."""
    import bridge.core.target_estimator as te_mod

    def run() -> list[np.ndarray]:
        rng = np.random.default_rng(3)
        e = TargetEstimator()
        out: list[np.ndarray] = []
        for k in range(150):
            t = 0.01 * k
            q = fr.quat_from_euler_zyx(0.0, 0.0, 3.1 + 0.02 * k)  # yaw across ±π
            if k % 2:
                q = -q
            e.update_pose(np.array([0.3 * t, 0.0, -0.4]) + rng.normal(0, 5e-4, 3), q, t)
            s = e.state_at(t + 0.005)
            out += [s.p_I, s.v_I, np.array([s.yaw, s.yaw_rate]), s.q_IT]
        out.append(e.covariance())
        return out

    new = run()
    monkeypatch.setattr(te_mod, "inv_small", np.linalg.inv)
    ref = run()
    for a, b in zip(new, ref, strict=True):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-15)


def test_coordinated_turn_acceleration_is_the_centripetal_one():
    from bridge.core.target_estimator import coordinated_turn_acceleration
    from bridge.errors import InvalidInputError

    # clockwise seen from above in NED (r > 0): heading north, the centre lies east
    v, r = np.array([1.0, 0.0, 0.0]), 1.0  # 1 m/s on a 1 m circle
    a = coordinated_turn_acceleration(v, r)
    assert np.allclose(a, [0.0, 1.0, 0.0])  # v²/R towards the centre
    # finite differences of the turning velocity, and the lead turns it with v
    dt = 1e-6
    for lead in (0.0, 0.26):

        def v_at(t):
            c, s = math.cos(r * t), math.sin(r * t)
            return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], 0.0])

        fd = (v_at(lead + dt) - v_at(lead - dt)) / (2 * dt)
        assert np.allclose(coordinated_turn_acceleration(v, r, lead), fd, atol=1e-6)
    assert np.allclose(coordinated_turn_acceleration(np.array([0.5, 0.2, 0.1]), 0.0), 0.0)
    with pytest.raises(InvalidInputError):
        coordinated_turn_acceleration(np.array([np.nan, 0.0, 0.0]), 0.1)
