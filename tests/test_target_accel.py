"""The target's along-track acceleration (bridge.core.target_accel) against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.core.target_accel import AlongTrackAcceleration, AlongTrackParams
from bridge.errors import InvalidInputError

DT = 0.01


def _heading(h: float) -> np.ndarray:
    return np.array([math.cos(h), math.sin(h), 0.0])


def test_constant_speed_change_on_a_line_is_found_along_the_track() -> None:
    # v = (0.2 + a t) along a heading: after a few τ the estimate is a along that heading
    est = AlongTrackAcceleration(AlongTrackParams(tau_s=0.1))
    a, h = 0.4, 0.7
    out = np.zeros(3)
    for k in range(200):
        out = est.update((0.2 + a * k * DT) * _heading(h), DT)
    assert np.allclose(out, a * _heading(h), atol=1e-9)


def test_a_turn_at_constant_speed_gives_no_along_track_term() -> None:
    # v = s (cos r t, sin r t): dv/dt is all across the track (the coordinated turn's r J v);
    # a filtered dv/dt would lag by r τ and read as a deceleration s r² τ (0.4 m/s² here)
    est = AlongTrackAcceleration(AlongTrackParams(tau_s=0.1))
    s, r = 1.0, 2.0
    for k in range(300):
        out = est.update(s * _heading(r * k * DT), DT)
        assert np.linalg.norm(out) < 1e-9


def test_speeding_up_in_a_turn_is_along_the_current_velocity() -> None:
    # s = s0 + a t on a circle: the along-track term is a v̂ (the finite difference of a linear
    # speed is exact, so once the filter has settled only rounding is left)
    est = AlongTrackAcceleration(AlongTrackParams(tau_s=0.05))
    a, r = 0.3, 1.5
    out = np.zeros(3)
    for k in range(400):
        t = k * DT
        out = est.update((0.4 + a * t) * _heading(r * t), DT)
    assert np.allclose(out, a * _heading(r * 399 * DT), atol=1e-6)


def test_step_response_is_first_order_with_tau() -> None:
    # a step of the acceleration from 0 to a at t = 0: a (1 − (1 − k)ⁿ), k = dt/(τ + dt), the
    # discrete first-order lag (→ a (1 − exp(−t/τ)) as dt → 0)
    tau = 0.1
    est = AlongTrackAcceleration(AlongTrackParams(tau_s=tau))
    a = 0.5
    est.update(0.5 * _heading(0.0), DT)
    k_f = DT / (tau + DT)
    for n in range(1, 60):
        out = est.update((0.5 + a * n * DT) * _heading(0.0), DT)
        assert out[0] == pytest.approx(a * (1.0 - (1.0 - k_f) ** n), rel=1e-9)
    assert out[0] == pytest.approx(a * (1.0 - math.exp(-59 * DT / tau)), abs=0.02 * a)


def test_a_stop_decelerates_along_the_track_and_ends_at_zero() -> None:
    est = AlongTrackAcceleration(AlongTrackParams(tau_s=0.0))
    h = _heading(-2.0)
    est.update(0.5 * h, DT)
    out = est.update(0.496 * h, DT)
    assert np.allclose(out, -0.4 * h)
    assert np.array_equal(est.update(np.zeros(3), DT), np.zeros(3))  # at rest: no direction


def test_first_sample_and_reset_give_zero() -> None:
    est = AlongTrackAcceleration()
    assert np.array_equal(est.update(np.array([0.3, 0.0, 0.0]), DT), np.zeros(3))
    est.update(np.array([0.4, 0.0, 0.0]), DT)
    est.reset()
    assert np.array_equal(est.update(np.array([0.9, 0.0, 0.0]), DT), np.zeros(3))


def test_bad_input_is_refused() -> None:
    est = AlongTrackAcceleration()
    with pytest.raises(InvalidInputError):
        est.update(np.array([math.nan, 0.0, 0.0]), DT)
    with pytest.raises(InvalidInputError):
        est.update(np.zeros(3), 0.0)
    with pytest.raises(InvalidInputError):
        AlongTrackParams(tau_s=-1.0)
