"""Hover-thrust estimator: convergence from a wrong start under noise, outlier gating, NED sign."""

import math
from dataclasses import replace

import numpy as np
import pytest

from bridge.app.config import ControlConfig
from bridge.app.control_stack import position_control_params
from bridge.core import hover_thrust as ht
from bridge.core import position_control as pc
from bridge.core import thrust_curve as tc
from bridge.core.params import G0
from bridge.errors import InvalidInputError

#: the outer loop as the service flies it: [control]'s defaults
PARAMS = position_control_params(ControlConfig())
#: a seed away from the vehicles' hover thrusts below, so convergence shows
SEED = ht.HoverThrustParams(hover_thrust_init=0.5)


def _samples(T_h, seconds, rate=50.0, noise=0.35, seed=1):
    """Synthetic flight: thrust wandering around hover, a_z (NED) from the model plus noise."""
    rng = np.random.default_rng(seed)
    n = int(seconds * rate)
    t = np.arange(n) / rate
    T = T_h * (1.0 + 0.08 * np.sin(1.1 * t) + 0.03 * np.sin(5.3 * t))
    a_up = G0 * T / T_h - G0
    a_z = -a_up + noise * rng.standard_normal(n)
    return T, a_z, 1.0 / rate


def test_converges_from_a_wrong_start():
    est = ht.HoverThrustEstimator(SEED)  # starts at 0.5
    T, a_z, dt = _samples(0.37, 30.0)
    for Ti, ai in zip(T, a_z, strict=True):
        e = est.update(ai, Ti, dt, airborne=True)
    assert e.hover_thrust == pytest.approx(0.37, abs=0.005)
    assert e.valid and e.std < 0.01
    # the adapted measurement variance approaches the true one (0.35²)
    assert 0.05 < e.acc_noise_var < 0.5


def test_sign_convention_ned():
    """Thrust above hover accelerates UP (a_z < 0 in NED): a vehicle seen accelerating up at the
    commanded 0.5 must have a lower hover thrust than 0.5."""
    est = ht.HoverThrustEstimator(SEED)
    for _ in range(100):
        e = est.update(-1.0, 0.5, 0.02, airborne=True)
    assert e.hover_thrust < 0.5
    assert e.hover_thrust == pytest.approx(0.5 * G0 / (G0 + 1.0), abs=0.01)


def test_rejects_outliers():
    T, a_z, dt = _samples(0.4, 20.0, seed=2)
    clean = ht.HoverThrustEstimator(SEED)
    dirty = ht.HoverThrustEstimator(SEED)
    rejected = 0
    for i, (Ti, ai) in enumerate(zip(T, a_z, strict=True)):
        clean.update(ai, Ti, dt, airborne=True)
        spike = 25.0 if (i % 37 == 0 and i > 200) else 0.0
        e = dirty.update(ai + spike, Ti, dt, airborne=True)
        if spike and not e.accepted:
            rejected += 1
            assert e.test_ratio > 1.0
    assert rejected > 15
    assert dirty.estimate.hover_thrust == pytest.approx(clean.estimate.hover_thrust, abs=0.003)
    assert dirty.estimate.hover_thrust == pytest.approx(0.4, abs=0.006)


def test_follows_a_real_change_after_consecutive_rejections():
    est = ht.HoverThrustEstimator(replace(SEED, adapt_noise=False, acc_noise_var_init=0.1))
    T, a_z, dt = _samples(0.4, 20.0, noise=0.3, seed=3)
    for Ti, ai in zip(T, a_z, strict=True):
        est.update(ai, Ti, dt, airborne=True)
    assert est.estimate.hover_thrust == pytest.approx(0.4, abs=0.01)
    T, a_z, dt = _samples(0.55, 20.0, noise=0.3, seed=4)  # heavy payload picked up
    for Ti, ai in zip(T, a_z, strict=True):
        est.update(ai, Ti, dt, airborne=True)
    assert est.estimate.hover_thrust == pytest.approx(0.55, abs=0.01)


def test_no_update_on_the_ground():
    est = ht.HoverThrustEstimator(SEED)
    for _ in range(200):
        e = est.update(0.0, 0.2, 0.02, airborne=False)  # on the ground: a = 0 at low thrust
    assert e.hover_thrust == 0.5 and not e.accepted and not e.valid
    assert e.std == pytest.approx(0.1)


def test_rejects_bad_input():
    est = ht.HoverThrustEstimator(SEED)
    for args in ((math.nan, 0.5, 0.02), (0.0, math.inf, 0.02), (0.0, 0.5, 0.0), (0.0, 1.5, 0.02)):
        with pytest.raises(InvalidInputError):
            est.update(*args, airborne=True)
    with pytest.raises(InvalidInputError):
        est.reset(1.2)


def test_closed_loop_with_thrust_curve_learns_the_true_hover_thrust():
    """Vertical loop: the bridge's hover-scaled thrust curve starts at 0.5, the vehicle really hovers
    at 0.42; the estimator (fed a_z and the commanded thrust) corrects the curve in flight."""
    m, u_h_true, dt = 4.5, 0.42, 0.02
    rng = np.random.default_rng(7)
    curve = tc.HoverThrustCurve(m, 0.5)
    est = ht.HoverThrustEstimator(SEED)
    ctrl = pc.PositionController(PARAMS)
    z, vz = 0.0, 0.0
    for k in range(1500):  # 30 s at 50 Hz
        p_d = np.array([0.0, 0.0, -0.3 * math.sin(0.4 * k * dt)])  # gentle altitude changes
        out = ctrl.update(
            pc.PositionControlInput(
                np.array([0, 0, z]), np.array([0, 0, vz]), np.eye(3), np.zeros(3), p_d, 0.0, m
            ),
            dt,
        )
        u = curve.to_normalized(out.F_d).thrust_norm
        a_z = G0 - G0 * u / u_h_true  # truth (NED)
        vz += a_z * dt
        z += vz * dt
        e = est.update(a_z + 0.3 * rng.standard_normal(), u, dt, airborne=True)
        curve.hover_thrust = e.hover_thrust
    assert est.estimate.hover_thrust == pytest.approx(u_h_true, abs=0.005)
    # with the curve right, the velocity integrator no longer has to carry a thrust bias
    assert abs(ctrl.integrator_I[2]) < 0.1
