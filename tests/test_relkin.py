"""Relative kinematics, eqs. (6)–(9): finite differences of (6) along random smooth trajectories."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.core import relkin as rk
from bridge.core.frames import rot_zyx, vee
from bridge.errors import InvalidInputError

coef = st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=24, max_size=24).map(np.array)
H = 1e-5


def _traj(c):
    """Smooth random trajectories of the vehicle and of the target (positions and ZYX angles)."""

    def p(t, k):
        a = c[k : k + 3]
        b = c[k + 3 : k + 6]
        return a * np.sin(1.3 * t + b) + 0.5 * b * t

    def ang(t, k):
        a = c[k : k + 3]
        b = c[k + 3 : k + 6]
        e = 0.6 * a * np.sin(0.9 * t + 2 * b)
        return rot_zyx(e[0], e[1], e[2] + b[0] * t)

    return (lambda t: p(t, 0)), (lambda t: ang(t, 6)), (lambda t: p(t, 12)), (lambda t: ang(t, 18))


def _d(f, t):
    return (f(t + H) - f(t - H)) / (2 * H)


def _omega_body(R, t):
    return vee(R(t).T @ _d(R, t))  # R ω^ = Ṙ


def _omega_inertial(R, t):
    return vee(_d(R, t) @ R(t).T)  # ω^ R = Ṙ


@settings(max_examples=60)
@given(coef, st.floats(0.0, 5.0))
def test_velocity_is_the_derivative_of_eq6(c, t):
    p_b, R_b, p_t, _ = _traj(c)
    v_fd = _d(lambda s: rk.relative_position_B(p_b(s), p_t(s), R_b(s)), t)
    v = rk.relative_velocity_B(p_b(t), _d(p_b, t), p_t(t), _d(p_t, t), R_b(t), _omega_body(R_b, t))
    assert np.allclose(v, v_fd, atol=1e-6)


@settings(max_examples=60)
@given(coef, st.floats(0.0, 5.0))
def test_angular_velocity_is_the_derivative_of_the_relative_rotation(c, t):
    _, R_b, _, R_t = _traj(c)
    R_bt = rk.relative_rotation(R_b(t), R_t(t))
    dR = _d(lambda s: rk.relative_rotation(R_b(s), R_t(s)), t)
    w = rk.relative_angular_velocity_B(R_b(t), _omega_body(R_b, t), _omega_inertial(R_t, t))
    assert np.allclose(vee(dR @ R_bt.T), w, atol=1e-6)


def test_printed_eq8_differs_from_the_derivative():
    """The erratum is real: (8) as printed disagrees with d/dt (6) for a rotating vehicle."""
    R = np.eye(3)
    w = np.array([0.0, 0.0, 1.0])
    p_t = np.array([1.0, 0.0, 0.0])
    correct = rk.relative_velocity_B(np.zeros(3), np.zeros(3), p_t, np.zeros(3), R, w)
    printed = R.T @ (np.zeros(3) + np.cross(w, p_t))
    # yawing right (+z, FRD) makes a target dead ahead drift to the left in Σ_B (−y)
    assert correct[1] == pytest.approx(-1.0)
    assert not np.allclose(correct, printed)


def test_eq6_closed_form_and_bundle():
    R = rot_zyx(0.0, 0.0, math.pi / 2)  # facing east
    p = rk.relative_position_B(np.zeros(3), np.array([0.0, 2.0, 0.5]), R)
    assert np.allclose(p, [2.0, 0.0, 0.5])  # target dead ahead, below
    s = rk.relative_state(
        np.zeros(3),
        np.zeros(3),
        R,
        np.zeros(3),
        np.array([0.0, 2.0, 0.5]),
        np.zeros(3),
        np.eye(3),
        np.zeros(3),
    )
    assert np.allclose(s.p_bt_B, p) and np.allclose(s.R_BT, R.T)


def test_rejects_bad_input():
    with pytest.raises(InvalidInputError):
        rk.relative_position_B(np.array([np.nan, 0, 0]), np.zeros(3), np.eye(3))
    with pytest.raises(InvalidInputError):
        rk.relative_position_B(np.zeros(3), np.zeros(3), 2 * np.eye(3))
    with pytest.raises(InvalidInputError):
        rk.relative_angular_velocity_B(np.eye(3), np.zeros(2), np.zeros(3))


def test_relative_state_is_the_four_functions():
    """The bundle checks each input once and shares R_IBᵀ and p_bt: the same numbers as (6)–(9)
    one by one."""
    rng = np.random.default_rng(5)
    for _ in range(50):
        R_IB = rot_zyx(*rng.uniform(-3, 3, 3))
        R_IT = rot_zyx(*rng.uniform(-3, 3, 3))
        pb, vb, wb, pt, vt, wt = (rng.normal(size=3) for _ in range(6))
        s = rk.relative_state(pb, vb, R_IB, wb, pt, vt, R_IT, wt)
        assert np.allclose(s.p_bt_B, rk.relative_position_B(pb, pt, R_IB), rtol=0, atol=1e-15)
        assert np.allclose(
            s.v_bt_B, rk.relative_velocity_B(pb, vb, pt, vt, R_IB, wb), rtol=0, atol=1e-14
        )
        assert np.allclose(s.R_BT, rk.relative_rotation(R_IB, R_IT), rtol=0, atol=1e-15)
        assert np.allclose(
            s.omega_bt_B, rk.relative_angular_velocity_B(R_IB, wb, wt), rtol=0, atol=1e-15
        )


@pytest.mark.parametrize("bad", range(7))
def test_relative_state_rejects_each_bad_input(bad):
    args = [
        np.zeros(3),
        np.zeros(3),
        np.eye(3),
        np.zeros(3),
        np.ones(3),
        np.zeros(3),
        np.eye(3),
        np.zeros(3),
    ]
    reflection = np.diag([1.0, 1.0, -1.0])
    args[[0, 2, 2, 3, 5, 6, 7][bad]] = [
        np.array([np.nan, 0, 0]),
        reflection,
        np.full((3, 3), np.nan),
        np.zeros(2),
        np.array([0, np.inf, 0]),
        np.eye(3) * 1.01,
        np.zeros(4),
    ][bad]
    with pytest.raises(InvalidInputError):
        rk.relative_state(*args)


def test_rotation_check_tolerance():
    """Float drift (1e-4) passes, a 1 % scale or a reflection does not."""
    R = rot_zyx(0.3, -0.2, 1.0)
    rk.relative_rotation(R * (1 + 1e-4), R)
    for bad in (R * 1.01, R @ np.diag([1.0, -1.0, 1.0])):
        with pytest.raises(InvalidInputError):
            rk.relative_rotation(bad, R)


# ---- ω_s: the rotation a vehicle makes on purpose while following a coordinated turn
def _attitude_following(t: float, v: float, r: float, psi_rate: float, psi0: float) -> np.ndarray:
    """R_IB of a vehicle with the target's acceleration a(t) = r e₃ × v_xy(t) (the heading of
    v_xy turns at r), tilted exactly so that b_z ∥ g e₃ − a, and yawing at ``psi_rate``."""
    chi = r * t
    a = r * v * np.array([-math.sin(chi), math.cos(chi), 0.0])
    b = np.array([0.0, 0.0, 9.80665]) - a
    b /= np.linalg.norm(b)
    psi = psi0 + psi_rate * t
    c, s = math.cos(psi), math.sin(psi)
    bh = np.array([c * b[0] + s * b[1], -s * b[0] + c * b[1], b[2]])  # Rz(ψ)ᵀ b
    phi, theta = -math.asin(bh[1]), math.atan2(bh[0], bh[2])
    return rot_zyx(phi, theta, psi)


@pytest.mark.parametrize(
    ("v", "r", "psi_rate"),
    [(1.0, 1.0, 1.0), (1.0, -0.8, -0.8), (0.7, 1.2, 0.0), (1.0, 0.9, 0.4), (0.3, -1.5, 0.5)],
)
def test_following_rotation_rate_is_the_attitudes_rate(v, r, psi_rate):
    h, t0 = 1e-4, 0.37
    R0, R1 = (_attitude_following(t0 + d, v, r, psi_rate, 0.2) for d in (-h, h))
    R = _attitude_following(t0, v, r, psi_rate, 0.2)
    w_true = vee((R1 - R0) / (2 * h) @ R.T)  # Ṙ Rᵀ = S(ω_I)
    chi = r * t0
    v_I = v * np.array([math.cos(chi), math.sin(chi), 0.0])
    w = rk.following_rotation_rate_I(psi_rate, v_I, r)
    tilt = r * v / 9.80665
    # small-tilt model: exact up to O(tilt²) of the rates
    assert np.allclose(w, w_true, atol=2.0 * tilt**2 * (abs(r) + abs(psi_rate)) + 1e-6)
    if psi_rate == r:
        assert np.allclose(w, [0.0, 0.0, r])  # a steady coordinated turn is pure yaw
    # the inertial-ȧ form counts the bank's precession with the yaw: off by r ψ̇ v/g
    old = np.array([0.0, 0.0, psi_rate]) + r * r * np.cross([0.0, 0.0, 1.0], v_I) / 9.80665
    if abs(r * psi_rate) * v / 9.80665 > 0.02:
        assert np.linalg.norm(old - w_true) > 5 * np.linalg.norm(w - w_true)


def test_following_rotation_rate_rejects_bad_input():
    with pytest.raises(InvalidInputError):
        rk.following_rotation_rate_I(math.nan, [1.0, 0.0, 0.0], 0.5)
    with pytest.raises(InvalidInputError):
        rk.following_rotation_rate_I(0.1, [1.0, math.inf, 0.0], 0.5)
    with pytest.raises(InvalidInputError):
        rk.following_rotation_rate_I(0.1, [1.0, 0.0, 0.0], math.nan)


@pytest.mark.parametrize("r", [0.8, -1.3])
def test_target_angular_velocity_matches_the_estimators_yaw(r):
    """The target estimator integrates ψ += r dt about NED z (down, z_T for an upright
    cylinder): Ṙ_IT = S(ω_t,I) R_IT must hold for ω_t,I = r R_IT e₃."""
    from bridge.core.frames import quat_from_euler_zyx, quat_to_rot

    def R_of(yaw: float) -> np.ndarray:  # as TargetEstimator builds q_IT
        return quat_to_rot(quat_from_euler_zyx(0.0, 0.0, yaw))

    psi, h = 0.4, 1e-6
    R0, R1 = (R_of(psi + d * r) for d in (-h, h))
    R = R_of(psi)
    w_fd = vee((R1 - R0) / (2 * h) @ R.T)
    w = rk.target_angular_velocity_I(r, R)
    assert np.allclose(w, w_fd, atol=1e-8)
    assert np.allclose(w, [0.0, 0.0, r])
    with pytest.raises(InvalidInputError):
        rk.target_angular_velocity_I(math.nan, R)
