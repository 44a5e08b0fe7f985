"""Path generator, eqs. (10)–(15): projection lands in Ω, is idempotent, identity inside Ω; yaw."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from bridge.core import pathgen as pg
from bridge.core.frames import rot_zyx, wrap_pi
from bridge.errors import InvalidInputError

OMEGA = pg.SafeSpace(l_min=0.35, l_max=0.6, beta_min=math.radians(10), beta_max=math.radians(50))
coord = st.floats(-3.0, 3.0, allow_nan=False)
pt = st.tuples(coord, coord, coord).map(np.array)
small = st.floats(-0.3, 0.3, allow_nan=False)
R_T = st.tuples(small, small, st.floats(-math.pi, math.pi)).map(lambda a: rot_zyx(*a))
YAW = pg.PathGeneratorParams(yaw_rate_max=math.radians(45.0), yaw_accel_max=math.inf)


@settings(max_examples=200)
@given(pt, pt, R_T)
def test_projection_lies_in_omega_and_is_idempotent(p, p_t, R_IT):
    p_d = OMEGA.project(p, p_t, R_IT)
    assert OMEGA.contains(p_d, p_t, R_IT, tol=1e-7)
    assert np.allclose(OMEGA.project(p_d, p_t, R_IT), p_d, atol=1e-9)


@settings(max_examples=200)
@given(
    st.floats(0.35, 0.6),
    st.floats(math.radians(10), math.radians(50)),
    st.floats(-math.pi, math.pi),
    pt,
    R_T,
)
def test_inside_omega_desired_is_current(length, beta, az, p_t, R_IT):
    # build a point of Ω in the target frame (z_T down: "up" is −z_T), then map to Σ_I
    r_T = length * np.array(
        [math.sin(beta) * math.cos(az), math.sin(beta) * math.sin(az), -math.cos(beta)]
    )
    p = p_t + R_IT @ r_T
    assume(OMEGA.contains(p, p_t, R_IT, tol=-1e-9))  # strictly inside (avoid boundary rounding)
    assert np.allclose(OMEGA.project(p, p_t, R_IT), p, atol=1e-12)
    gen = pg.PathGenerator(OMEGA, YAW)
    p_d, _, _ = gen.update(p, p_t, R_IT, 0.0, 0.01)
    assert gen.inside and np.array_equal(p_d, p)


def test_omega_sits_above_the_target():
    p_t = np.array([1.0, 2.0, -0.4])
    assert OMEGA.contains(p_t + np.array([0.1, 0.0, -0.45]), p_t, np.eye(3))  # above (NED −z)
    assert not OMEGA.contains(p_t + np.array([0.1, 0.0, 0.45]), p_t, np.eye(3))  # below
    # a far vehicle at 45° elevation is pulled in along its ray to l_max
    p = p_t + np.array([2.0, 0.0, -2.0])
    assert np.allclose(OMEGA.project(p, p_t, np.eye(3)), p_t + 0.6 * np.array([1, 0, -1]) / 2**0.5)
    # a vehicle level with the target (β = 90°) is rotated up to β_max, keeping its azimuth
    p_d = OMEGA.project(p_t + np.array([0.0, 0.5, 0.0]), p_t, np.eye(3))
    b = math.radians(50)
    assert np.allclose(p_d - p_t, 0.5 * np.array([0.0, math.sin(b), -math.cos(b)]))


def test_fallback_axis_directly_above_and_at_the_target():
    p_t = np.zeros(3)
    for p in (
        np.array([0.0, 0.0, -0.5]),
        np.array([0.0, 0.0, -3.0]),
        np.zeros(3),
        np.array([0.0, 0.0, 0.5]),
    ):
        p_d = OMEGA.project(p, p_t, np.eye(3))
        assert np.isfinite(p_d).all() and OMEGA.contains(p_d, p_t, np.eye(3), tol=1e-9)
    # straight above: tilted by β_min about u × x_T = (−e₃) × e₁ = −e₂, i.e. towards +x_T
    p_d = OMEGA.project(np.array([0.0, 0.0, -0.5]), p_t, np.eye(3))
    assert p_d[1] == pytest.approx(0.0, abs=1e-12) and p_d[0] > 0
    assert math.atan2(p_d[0], -p_d[2]) == pytest.approx(math.radians(10))


def test_yaw_points_at_the_target_with_rate_limit_and_deadband():
    gen = pg.PathGenerator(
        OMEGA, pg.PathGeneratorParams(yaw_rate_max=1.0, yaw_accel_max=math.inf, yaw_deadband_m=0.15)
    )
    p_t = np.array([0.0, 2.0, 0.0])  # east of the vehicle
    _, psi, _ = gen.update(np.zeros(3), p_t, np.eye(3), 0.0, 0.1)
    assert psi == pytest.approx(0.1)  # rate limited from the current yaw
    for _ in range(30):
        _, psi, _ = gen.update(np.zeros(3), p_t, np.eye(3), 0.0, 0.1)
    assert psi == pytest.approx(math.pi / 2)
    # directly above the target: hold ψ_d
    _, psi2, _ = gen.update(np.array([0.05, 1.95, -0.5]), p_t, np.eye(3), 0.0, 0.1)
    assert psi2 == pytest.approx(math.pi / 2)
    # wrap-around: from +170° towards −170° goes through 180°, not through 0
    gen = pg.PathGenerator(OMEGA, pg.PathGeneratorParams(yaw_rate_max=0.1, yaw_accel_max=math.inf))
    _, psi, _ = gen.update(
        np.zeros(3), np.array([-1.0, -0.18, 0.0]), np.eye(3), math.radians(170), 1.0
    )
    assert abs(wrap_pi(psi - math.radians(170))) == pytest.approx(0.1)
    assert abs(psi) > math.radians(170)


def test_a_fixed_yaw_goal_replaces_the_bearing_within_the_same_limits():
    prm = pg.PathGeneratorParams(yaw_rate_max=1.0, yaw_accel_max=2.0)
    gen = pg.PathGenerator(OMEGA, prm)
    p_t = np.array([0.0, 2.0, 0.0])  # east: the bearing is +90°, the goal −60°
    goal = math.radians(-60.0)
    rates, psi = [], 0.0
    for _ in range(300):
        _, psi, rate = gen.update(np.zeros(3), p_t, np.eye(3), 0.0, 0.01, psi_goal=goal)
        rates.append(rate)
    r = np.array(rates)
    assert psi == pytest.approx(goal, abs=1e-3) and abs(r[-1]) < 1e-2  # settled on the goal
    assert np.all(r[:50] < 0.0)  # turned towards it, away from the bearing
    assert np.all(np.abs(r) <= 1.0 + 1e-12)
    assert np.all(np.abs(np.diff(r)) <= 2.0 * 0.01 + 1e-12)
    # the goal's rate is zero: the bearing's rate (target moving) is not fed forward
    _, _, rate = gen.update(
        np.zeros(3),
        p_t,
        np.eye(3),
        0.0,
        0.01,
        np.zeros(3),
        np.array([1.0, 0.0, 0.0]),
        psi_goal=goal,
    )
    assert abs(rate) < 1e-2
    with pytest.raises(InvalidInputError):
        gen.update(np.zeros(3), p_t, np.eye(3), 0.0, 0.01, psi_goal=math.nan)


def test_rejects_bad_input():
    with pytest.raises(InvalidInputError):
        pg.SafeSpace(0.6, 0.3, 0.1, 0.5)
    with pytest.raises(InvalidInputError):
        pg.SafeSpace(0.3, 0.6, 0.5, 0.1)
    with pytest.raises(InvalidInputError):
        OMEGA.project(np.array([np.nan, 0, 0]), np.zeros(3), np.eye(3))
    gen = pg.PathGenerator(OMEGA, YAW)
    with pytest.raises(InvalidInputError):
        gen.update(np.zeros(3), np.zeros(3), np.eye(3), float("inf"), 0.01)
    with pytest.raises(InvalidInputError):
        gen.update(np.zeros(3), np.zeros(3), np.eye(3), 0.0, -0.01)


@given(st.floats(-math.pi, math.pi), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3))
def test_station_point_lies_in_omega_with_the_target_dead_ahead(psi, roll, pitch):
    R_IT = rot_zyx(roll, pitch, 0.7)
    p_t = np.array([1.0, -2.0, -0.52])
    p = pg.station_point(OMEGA, p_t, R_IT, psi)
    assert OMEGA.contains(p, p_t, R_IT, tol=-1e-6)  # strictly inside
    # it is Ω's middle: the projection leaves it where it is
    assert np.allclose(OMEGA.project(p, p_t, R_IT), p, atol=1e-12)
    if abs(roll) < 1e-9 and abs(pitch) < 1e-9:
        d = p_t - p
        assert math.atan2(d[1], d[0]) == pytest.approx(psi, abs=1e-9)  # bearing = ψ
        assert d[2] > 0  # the target below O (NED)
