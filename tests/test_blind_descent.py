"""Blind-descent velocity: dead reckoning against its closed form, the FC's velocity first, the
staleness rules and the touchdown impact (bridge.core.blind_descent)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.app.config import FailsafeConfig
from bridge.core.blind_descent import (
    FC_VELOCITY_MAX_AGE_S,
    IMU_MAX_AGE_S,
    BlindDescentParams,
    BlindSamples,
    BlindState,
    blind_step,
)
from bridge.core.frames import quat_from_euler_zyx, rot_zyx
from bridge.core.params import G0
from bridge.errors import InvalidInputError

P = BlindDescentParams(FailsafeConfig().touchdown_decel_mps2)
LEVEL = quat_from_euler_zyx(0.0, 0.0, 0.0)
AT_REST_B = np.array([0.0, 0.0, -G0])  # specific force of a level vehicle at rest (FRD)


def _imu(t: float, f_B, q=LEVEL, v_mocap=(0.0, 0.0, 0.0), dt: float = 0.01, **kw) -> BlindSamples:
    return BlindSamples(
        t=t,
        dt=dt,
        v_mocap_I=np.array(v_mocap, dtype=float),
        imu_f_B=np.asarray(f_B, dtype=float),
        imu_t=t,
        q_IB=q,
        **kw,
    )


def _run(samples: list[BlindSamples], s: BlindState | None = None):
    s = s or BlindState()
    out = []
    for x in samples:
        s, v = blind_step(s, x, P)
        out.append(v)
    return s, out


def test_level_at_rest_keeps_the_velocity_gravity_cancels():
    """f_B = (0, 0, −g) level: a_I = 0. With g of the wrong sign it would gain 2 g per second."""
    s, vs = _run([_imu(0.01 * k, AT_REST_B, v_mocap=(0.3, -0.2, 0.5)) for k in range(200)])
    assert vs[-1] == pytest.approx([0.3, -0.2, 0.5], abs=1e-12)
    assert not s.impact


def test_free_fall_gains_g_downward_in_ned():
    """No specific force (free fall): v_z grows by g per second, downward (+z in NED)."""
    _, vs = _run([_imu(0.01 * k, np.zeros(3)) for k in range(100)])
    assert vs[-1] == pytest.approx([0.0, 0.0, G0 * 100 * 0.01], rel=1e-12)


@given(
    roll=st.floats(-0.6, 0.6),
    pitch=st.floats(-0.6, 0.6),
    yaw=st.floats(-math.pi, math.pi),
    bias=st.tuples(*[st.floats(-0.5, 0.5)] * 3),
    v0=st.tuples(*[st.floats(-2.0, 2.0)] * 3),
    dt=st.floats(1e-3, 0.1),
    n=st.integers(1, 50),
)
def test_integration_matches_the_closed_form_with_gravity_and_bias(
    roll, pitch, yaw, bias, v0, dt, n
):
    """A vehicle held at a constant attitude whose accelerometer reads the rest specific force
    plus a bias b_B: v(n dt) = v₀ + n dt (R_IB (f_rest + b_B) + g e₃) = v₀ + n dt R_IB b_B."""
    q = quat_from_euler_zyx(roll, pitch, yaw)
    R = rot_zyx(roll, pitch, yaw)
    b_B = np.array(bias)
    f_rest_B = R.T @ np.array([0.0, 0.0, -G0])  # what it reads at rest: −g along NED z, in Σ_B
    xs = [_imu(k * dt, f_rest_B + b_B, q=q, v_mocap=v0, dt=dt) for k in range(n)]
    _, vs = _run(xs)
    expected = np.array(v0) + n * dt * (R @ b_B)
    assert vs[-1] == pytest.approx(expected, abs=1e-9)


def test_the_fcs_velocity_wins_while_fresh_and_the_integration_starts_from_it():
    v_fc = np.array([0.1, 0.0, 0.4])
    x = _imu(1.0, np.zeros(3), fc_v_I=v_fc, fc_v_t=1.0 - (FC_VELOCITY_MAX_AGE_S - 0.01))
    s, v = blind_step(BlindState(), x, P)
    assert v == pytest.approx(v_fc) and s.v_I == pytest.approx(v_fc)
    # the FC's velocity goes stale: integrate on from it, not from the mocap velocity
    x2 = _imu(
        1.01,
        np.zeros(3),
        v_mocap=(5.0, 5.0, 5.0),
        fc_v_I=v_fc,
        fc_v_t=1.01 - (FC_VELOCITY_MAX_AGE_S + 1e-6),
    )
    _, v2 = blind_step(s, x2, P)
    assert v2 == pytest.approx(v_fc + np.array([0.0, 0.0, G0 * 0.01]))


def test_a_non_finite_fc_velocity_is_not_used():
    x = _imu(1.0, AT_REST_B, v_mocap=(0.0, 0.0, 0.3), fc_v_I=np.array([math.nan, 0, 0]), fc_v_t=1.0)
    _, v = blind_step(BlindState(), x, P)
    assert v == pytest.approx([0.0, 0.0, 0.3])


def test_the_first_cycle_starts_from_the_last_mocap_velocity():
    _, v = blind_step(BlindState(), _imu(0.0, AT_REST_B, v_mocap=(0.2, 0.1, -0.3)), P)
    assert v == pytest.approx([0.2, 0.1, -0.3])


def test_no_velocity_without_a_fresh_imu_sample_but_the_state_is_kept():
    s0 = BlindState(np.array([0.0, 0.0, 0.5]))
    stale = BlindSamples(
        t=2.0,
        dt=0.01,
        v_mocap_I=np.zeros(3),
        imu_f_B=np.zeros(3),
        imu_t=2.0 - IMU_MAX_AGE_S - 1e-6,
        q_IB=LEVEL,
    )
    s, v = blind_step(s0, stale, P)
    assert v is None and s.v_I == pytest.approx([0.0, 0.0, 0.5])
    young = BlindSamples(
        t=2.0,
        dt=0.01,
        v_mocap_I=np.zeros(3),
        imu_f_B=np.zeros(3),
        imu_t=2.0 - IMU_MAX_AGE_S + 1e-6,
        q_IB=LEVEL,
    )
    assert blind_step(s0, young, P)[1] is not None
    for x in (
        BlindSamples(t=2.0, dt=0.01, v_mocap_I=np.zeros(3)),  # no IMU, no attitude
        BlindSamples(t=2.0, dt=0.01, v_mocap_I=np.zeros(3), imu_f_B=np.zeros(3), imu_t=2.0),
        BlindSamples(
            t=2.0, dt=0.01, v_mocap_I=np.zeros(3), imu_f_B=np.zeros(3), imu_t=math.nan, q_IB=LEVEL
        ),
        BlindSamples(
            t=2.0,
            dt=0.01,
            v_mocap_I=np.zeros(3),
            imu_f_B=np.array([0, 0, math.nan]),
            imu_t=2.0,
            q_IB=LEVEL,
        ),
    ):
        s, v = blind_step(s0, x, P)
        assert v is None and s.v_I == pytest.approx([0.0, 0.0, 0.5])


def test_impact_is_a_hard_upward_deceleration_and_latches():
    th = P.touchdown_decel_mps2
    # the gear pushes up: specific force beyond −g, i.e. a_I,z = −(th ± 0.1) (upward in NED)
    s, _ = blind_step(BlindState(), _imu(0.0, [0.0, 0.0, -G0 - (th - 0.1)]), P)
    assert not s.impact
    s, _ = blind_step(s, _imu(0.01, [0.0, 0.0, -G0 - (th + 0.1)]), P)
    assert s.impact
    # a hard *downward* acceleration of the same size is no touchdown (sign check)
    s_down, _ = blind_step(BlindState(), _imu(0.0, [0.0, 0.0, -G0 + (th + 0.1)]), P)
    assert not s_down.impact
    # latched: back at rest, and while the FC's velocity is used
    s, _ = blind_step(s, _imu(0.02, AT_REST_B), P)
    assert s.impact
    s, _ = blind_step(s, _imu(0.03, AT_REST_B, fc_v_I=np.zeros(3), fc_v_t=0.03), P)
    assert s.impact


def test_impact_is_seen_in_the_ned_frame_whatever_the_attitude():
    """Tilted 30° in roll on the ground: the gear's push is along NED −z, read in Σ_B."""
    roll = math.radians(30.0)
    R = rot_zyx(roll, 0.0, 0.0)
    f_B = R.T @ np.array([0.0, 0.0, -G0 - (P.touchdown_decel_mps2 + 1.0)])
    s, _ = blind_step(BlindState(), _imu(0.0, f_B, q=quat_from_euler_zyx(roll, 0.0, 0.0)), P)
    assert s.impact


@pytest.mark.parametrize("bad", [0.0, -4.0, math.nan, math.inf])
def test_params_reject_a_bad_threshold(bad):
    with pytest.raises(InvalidInputError):
        BlindDescentParams(bad)
