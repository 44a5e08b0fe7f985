"""Newtons ↔ normalised thrust: round trips, closed forms, clamping and saturation flags."""

import itertools
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.core import thrust_curve as tc
from bridge.core.params import G0, HexParams
from bridge.errors import InvalidInputError

HP = HexParams()
FMAX = HP.max_total_thrust_N
CURVES = [
    tc.LinearThrustCurve(FMAX),
    tc.RotorModelThrustCurve(FMAX, 0.35),
    tc.RotorModelThrustCurve(FMAX, 0.0),
    tc.RotorModelThrustCurve(FMAX, 1.0),
    tc.HoverThrustCurve(4.5, 0.4),
]


@pytest.mark.parametrize("curve", CURVES, ids=lambda c: type(c).__name__)
@given(st.floats(0.0, 1.0))
def test_round_trip(curve, u):
    F = curve.to_newtons(u)
    cmd = curve.to_normalized(F)
    assert cmd.thrust_norm == pytest.approx(u, abs=1e-12)
    assert not cmd.saturated


@pytest.mark.parametrize("curve", CURVES, ids=lambda c: type(c).__name__)
def test_monotonic_and_clamped(curve):
    us = [curve.to_normalized(F).thrust_norm for F in range(0, 200, 5)]
    assert all(b >= a for a, b in itertools.pairwise(us))
    hi = curve.to_normalized(1e4)
    assert hi.thrust_norm == 1.0 and hi.saturated_high and hi.saturated
    lo = curve.to_normalized(-3.0)
    assert lo.thrust_norm == 0.0 and lo.saturated_low
    assert curve.to_normalized(0.0) == tc.ThrustCommand(0.0)
    with pytest.raises(InvalidInputError):
        curve.to_normalized(math.nan)


def test_closed_forms():
    assert tc.LinearThrustCurve(FMAX).to_normalized(FMAX / 2).thrust_norm == pytest.approx(0.5)
    # rotor model: at u = 0.5, T/T_max = 0.35·0.25 + 0.65·0.5 = 0.4125
    rm = tc.RotorModelThrustCurve(FMAX, 0.35)
    assert rm.to_normalized(0.4125 * FMAX).thrust_norm == pytest.approx(0.5)
    # an unlinearised FC needs MORE command than the linear map for the same mid-range force
    assert rm.to_normalized(0.4 * FMAX).thrust_norm > 0.4
    # hover scaling: hovering force gives exactly the hover thrust
    h = tc.HoverThrustCurve(4.5, 0.37)
    assert h.to_normalized(4.5 * G0).thrust_norm == pytest.approx(0.37)
    h.hover_thrust = 0.5
    h.mass_kg = 4.59  # grasped the 90 g target
    assert h.to_normalized(4.59 * G0).thrust_norm == pytest.approx(0.5)


def test_factory_and_validation():
    assert isinstance(tc.thrust_curve("linear"), tc.LinearThrustCurve)
    assert isinstance(tc.thrust_curve("rotor_model"), tc.RotorModelThrustCurve)
    assert isinstance(tc.thrust_curve("hover", mass_kg=4.5, hover_thrust=0.4), tc.HoverThrustCurve)
    for bad in (
        lambda: tc.thrust_curve("cubic"),
        lambda: tc.thrust_curve("hover"),
        lambda: tc.HoverThrustCurve(4.5, 1.2),
        lambda: tc.HoverThrustCurve(0.0, 0.4),
        lambda: tc.RotorModelThrustCurve(FMAX, 1.5),
        lambda: tc.LinearThrustCurve(0.0),
    ):
        with pytest.raises(InvalidInputError):
            bad()
