"""Inner loop, eqs. (22)–(25), and the stock-PX4 variant: signs, closed forms, yaw weighting."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.core import attitude_control as ac
from bridge.core import dynamics as dyn
from bridge.core.frames import E3, euler_zyx, exp_so3, rot_zyx
from bridge.errors import InvalidInputError

ang = st.floats(-math.pi, math.pi, allow_nan=False)
small = st.floats(-0.05, 0.05, allow_nan=False)
vec_small = st.tuples(small, small, small).map(np.array)
tilt = st.floats(-1.0, 1.0, allow_nan=False)

I_B = np.diag([0.15, 0.15, 0.27])


def _no_yw(**kw):
    return ac.GeometricAttitudeController(ac.GeometricAttitudeParams(yaw_weight=1.0, **kw))


@given(ang, tilt, ang, vec_small)
def test_eq22_error_is_the_rotation_past_the_setpoint(phi, theta, psi, th):
    R_d = rot_zyx(phi, theta, psi)
    R = R_d @ exp_so3(th)
    e = ac.attitude_error(R, R_d)
    assert np.allclose(e, th, atol=2e-4 * (1 + np.linalg.norm(th)))
    assert np.allclose(ac.attitude_error(R_d, R_d), 0.0, atol=1e-12)


def test_eq23_sign_is_negative_feedback():
    # Body rolled right past a level setpoint → commanded roll rate is negative (roll back left).
    c = _no_yw()
    w_d = c.rate_setpoint(rot_zyx(0.1, 0.0, 0.0), np.eye(3))
    assert w_d[0] < 0 and abs(w_d[1]) < 1e-12 and abs(w_d[2]) < 1e-12
    assert math.isclose(w_d[0], -6.5 * math.sin(0.1), rel_tol=1e-9)
    # Pitched nose-up past the setpoint → nose-down rate command.
    assert c.rate_setpoint(rot_zyx(0.0, 0.1, 0.0), np.eye(3))[1] < 0


def test_eq25_cancels_the_static_com_torque_of_eq5():
    """At the setpoint and at rest: M + r_OC × F e₃ (eq. (5)'s torque) must vanish, so ω̇ = 0."""
    c = ac.GeometricAttitudeController()
    r = np.array([0.05, -0.02, 0.1])
    F = 44.0
    M = c.update(np.eye(3), np.eye(3), np.zeros(3), 0.004, r, F)
    assert np.allclose(M, -np.cross(r, F * E3))
    s = dyn.RigidBodyState.at_rest()
    assert np.allclose(dyn.derivative(s, F, M, r, 4.5, I_B).omega_dot_B, 0.0, atol=1e-12)
    # CoM forward → uncompensated gravity torque is nose-down (negative pitch, FRD)
    assert np.cross([0.1, 0, 0], F * E3)[1] < 0
    # without compensation the torque at the setpoint is zero
    c0 = ac.GeometricAttitudeController(ac.GeometricAttitudeParams(compensation=False))
    assert np.allclose(c0.update(np.eye(3), np.eye(3), np.zeros(3), 0.004, r, F), 0.0)


def test_rate_pd_signs_and_d_on_measurement():
    c = _no_yw(d_cutoff_hz=0.0)
    dt = 0.004
    M0 = c.update(np.eye(3), np.eye(3), np.array([0.2, 0.0, 0.0]), dt, np.zeros(3), 40.0)
    assert M0[0] == pytest.approx(-2.0 * 0.2)  # first call: no derivative yet
    M1 = c.update(np.eye(3), np.eye(3), np.array([0.3, 0.0, 0.0]), dt, np.zeros(3), 40.0)
    # P: −2·0.3; D: −k_d·ω̇ = −0.03·(0.1/0.004)
    assert M1[0] == pytest.approx(-2.0 * 0.3 - 0.03 * 0.1 / dt)


@settings(max_examples=60)
@given(ang, tilt, ang, ang, tilt, ang, st.floats(0.0, 1.0))
def test_yaw_weighted_setpoint_keeps_full_tilt(p0, t0, y0, p1, t1, y1, w):
    R = rot_zyx(p0, t0, y0)
    R_d = rot_zyx(p1, t1, y1)
    R_sp = ac.yaw_weighted_setpoint(R, R_d, w)
    assert np.allclose(R_sp.T @ R_sp, np.eye(3), atol=1e-9)
    assert np.allclose(R_sp[:, 2], R_d[:, 2], atol=1e-9)  # thrust axis fully corrected
    assert np.allclose(ac.yaw_weighted_setpoint(R, R_d, 1.0), R_d)


def test_yaw_weight_scales_yaw_error_and_gain_compensates():
    R = np.eye(3)
    R_d = rot_zyx(0.0, 0.0, 0.04)
    R_sp = ac.yaw_weighted_setpoint(R, R_d, 0.4)
    assert euler_zyx(R_sp)[2] == pytest.approx(0.4 * 0.04)
    # small-error yaw rate: w·ψ_e · K/w = K ψ_e, for both controllers
    for c in (ac.GeometricAttitudeController(), ac.Px4AttitudeController()):
        w_d = c.rate_setpoint(R, R_d)
        assert w_d[2] == pytest.approx(2.8 * 0.04, rel=2e-3)
    # large yaw error: the weighted rate is smaller than the unweighted gain would give
    big = rot_zyx(0.0, 0.0, 2.5)
    assert ac.GeometricAttitudeController().rate_setpoint(R, big)[2] == pytest.approx(
        math.radians(200.0)
    )  # clamped by the yaw-rate limit
    c = ac.GeometricAttitudeController(ac.GeometricAttitudeParams(rate_max=(9.0, 9.0, 9.0)))
    assert c.rate_setpoint(R, big)[2] == pytest.approx(2.8 / 0.4 * math.sin(0.4 * 2.5), rel=1e-6)


@given(ang, tilt, ang, vec_small)
def test_px4_and_geometric_agree_for_small_errors(phi, theta, psi, th):
    R_d = rot_zyx(phi, theta, psi)
    R = R_d @ exp_so3(th)
    g = _no_yw().rate_setpoint(R, R_d)
    p = ac.Px4AttitudeController(ac.Px4AttitudeParams(yaw_weight=1.0)).rate_setpoint(R, R_d)
    assert np.allclose(g, p, atol=1e-3)
    assert np.allclose(g, -np.array([6.5, 6.5, 2.8]) * th, atol=2e-3)


def test_rate_limits():
    c = ac.GeometricAttitudeController()
    w_d = c.rate_setpoint(rot_zyx(1.2, -1.2, 0.0), np.eye(3))
    assert np.all(np.abs(w_d[:2]) <= math.radians(220.0) + 1e-12)


def test_max_torque_of_default_hex():
    # closed form for hex-X: Σy² = Σx² = 3L², 6 and 4 rotors carry roll and pitch; the common
    # roll/pitch scale is the pitch one (fewer rotors): sqrt(2·3L²)·T; yaw 6·k·T.
    m = ac.max_torque_B()
    L, T = 0.40, 20.6
    assert m == pytest.approx([math.sqrt(6) * L * T, math.sqrt(6) * L * T, 6 * 0.01 * T])


def test_px4_rate_pid_integrator_limit_and_units():
    c = ac.Px4AttitudeController(ac.Px4AttitudeParams(d_cutoff_hz=0.0))
    scale = ac.max_torque_B()
    R = np.eye(3)
    w = np.array([0.0, -0.5, 0.0])  # constant pitch-rate error +0.5 rad/s
    M = c.update(R, R, w, 0.004, np.zeros(3), 40.0)
    assert M[1] == pytest.approx(0.15 * 0.5 * scale[1])  # P only on the first step
    for _ in range(2500):  # 10 s: the integrator must stop at MC_PR_INT_LIM
        c.update(R, R, w, 0.004, np.zeros(3), 40.0)
    assert c.integrator[1] == pytest.approx(0.3)
    assert c.torque_norm[1] == pytest.approx(0.15 * 0.5 + 0.3)
    # large errors reduce the integration rate (PX4's i-factor), never reverse it
    c.reset()
    c.update(R, R, np.array([0.0, -math.radians(399.0), 0.0]), 0.004, np.zeros(3), 40.0)
    assert 0.0 <= c.integrator[1] < 1e-4


def test_px4_integrator_frozen_into_saturation():
    c = ac.Px4AttitudeController(ac.Px4AttitudeParams(rate_p=(10.0, 10.0, 10.0)))
    R = np.eye(3)
    for _ in range(100):
        c.update(R, R, np.array([-1.0, 0.0, 0.0]), 0.004, np.zeros(3), 40.0)
    assert c.saturated[0] and c.torque_norm[0] == 1.0
    assert c.integrator[0] == 0.0


@pytest.mark.parametrize("cls", [ac.GeometricAttitudeController, ac.Px4AttitudeController])
def test_rejects_nan_and_bad_shapes(cls):
    c = cls()
    good = (np.eye(3), np.eye(3), np.zeros(3), 0.004, np.zeros(3), 40.0)
    c.update(*good)
    for i, bad in [
        (0, np.full((3, 3), np.nan)),
        (1, np.diag([1.0, 1.0, -1.0])),
        (2, np.array([0.0, np.inf, 0.0])),
        (3, 0.0),
        (3, float("nan")),
        (4, np.zeros(2)),
        (5, float("nan")),
        (5, -1.0),
    ]:
        args = list(good)
        args[i] = bad
        with pytest.raises(InvalidInputError):
            c.update(*args)


rotvec = st.tuples(*[st.floats(-4.0, 4.0, allow_nan=False)] * 3).map(np.array)


@settings(max_examples=150)
@given(rotvec, rotvec, st.sampled_from(["random", "flipped", "equal"]))
def test_outputs_are_finite_and_bounded_for_any_attitudes(a, b, case):
    R = exp_so3(a)
    R_d = {"random": exp_so3(b), "flipped": R @ exp_so3(np.array([math.pi, 0, 0])), "equal": R}[
        case
    ]
    for c in (ac.GeometricAttitudeController(), ac.Px4AttitudeController()):
        M = c.update(R, R_d, np.zeros(3), 0.004, np.array([0.02, 0.0, 0.1]), 40.0)
        assert np.isfinite(M).all()
        assert np.all(np.abs(c.omega_d_B) <= np.array([3.84, 3.84, 3.50]))
