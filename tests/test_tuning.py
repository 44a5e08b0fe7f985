"""Rate/attitude gains (bridge.core.tuning): margins checked by an independent exact
discretisation on a fine grid and by time-domain probes on an independently simulated plant."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sysid_helpers import Pid, simulate_plant

from bridge.core.sysid import RateAxisModel
from bridge.core.tuning import (
    PidGains,
    RateLoopSpec,
    default_specs,
    design_axis,
    evaluate_axis,
)
from bridge.errors import TuningError

T = 0.004
# The SITL hex with the arm reaching (roll): J ≈ 0.245 kg m², 20.18 N·m full scale.
MODEL = RateAxisModel(
    b=20.18 / 0.245, tau_m_s=0.0375, delay_s=0.0015, bias_rad_s2=0.0, sample_period_s=T,
    vaf=1.0, vaf_window_s=0.5,
)  # fmt: skip


def _exact_loop(model: RateAxisModel, g: PidGains, w: np.ndarray, cutoff_hz: float) -> np.ndarray:
    """L(e^{jωT}) from the exact zero-order-hold state-space discretisation of
    ẋ = [[0, b], [0, −1/τ]] x + [0, 1/τ] u(t − d), d = nT + δ (modified z-transform), and the
    PID's difference equations — a different computation from the library's aliasing sum."""
    b, tau, d = model.b, model.tau_m_s, model.delay_s
    n = math.floor(d / T)
    dl = d - n * T

    def phi(t: float) -> np.ndarray:
        e = math.exp(-t / tau)
        return np.array([[1.0, b * tau * (1.0 - e)], [0.0, e]])

    def gam(t: float) -> np.ndarray:  # ∫_0^t e^{As} ds B
        e = math.exp(-t / tau)
        return np.array([b * (t - tau * (1.0 - e)), 1.0 - e])

    Phi = phi(T)
    G2 = gam(T - dl)  # acts on u_{k−n}
    G1 = phi(T - dl) @ gam(dl)  # acts on u_{k−n−1}
    z = np.exp(1j * w * T)
    out = np.empty(w.shape, dtype=complex)
    for i, zi in enumerate(z):
        resolvent = np.linalg.inv(zi * np.eye(2) - Phi)
        out[i] = (resolvent @ (G2 + G1 / zi))[0] * zi ** (-n)
    a = T / (T + 1.0 / (2.0 * math.pi * cutoff_hz))
    zinv = 1.0 / z
    C = g.P + g.I * T * zinv / (1 - zinv) + g.D * (1 - zinv) / T * a / (1 - (1 - a) * zinv)
    return C * out


def _grid_margins(w: np.ndarray, L: np.ndarray) -> tuple[float, float, float]:
    """(crossover, PM [deg], GM [dB]) by nearest grid point on a dense grid."""
    mag = np.abs(L)
    ph = np.degrees(np.unwrap(np.angle(L)))
    ph -= 360.0 * np.ceil(ph[0] / 360.0)
    ic = int(np.nonzero(mag < 1.0)[0][0])
    i180 = int(np.nonzero(ph < -180.0)[0][0])
    return float(w[ic]), float(180.0 + ph[ic]), float(-20.0 * np.log10(mag[i180]))


def _grows(model: RateAxisModel, g: PidGains, *, gain_scale=1.0, extra_delay=0.0) -> bool:
    """Rate step on the independently simulated plant: does the loop diverge?"""
    pid = Pid(g.P, g.I, g.D, T, 30.0)
    n = round(3.0 / T)
    _, w = simulate_plant(T, n, model.b * gain_scale, model.tau_m_s,
                          model.delay_s + extra_delay, lambda _k, m: pid(1.0, m))  # fmt: skip
    if not np.isfinite(w).all():
        return True
    late = np.abs(w[-round(0.5 / T) :] - 1.0).max()
    return bool(late > 0.5)


@pytest.fixture(scope="module")
def tuned():
    return design_axis(MODEL, RateLoopSpec(), "roll")


def test_margins_agree_with_an_exact_discretisation(tuned) -> None:
    w = np.geomspace(1.0, 0.99 * math.pi / T, 60000)
    wc, pm, gm = _grid_margins(w, _exact_loop(MODEL, tuned.gains, w, 30.0))
    assert tuned.rate.crossover_rad_s == pytest.approx(wc, rel=0.002)
    assert tuned.rate.phase_margin_deg == pytest.approx(pm, abs=0.3)
    assert tuned.rate.gain_margin_db == pytest.approx(gm, abs=0.1)


def test_the_rule_meets_its_stated_margins(tuned) -> None:
    spec = RateLoopSpec()
    assert tuned.rate.phase_margin_deg >= spec.phase_margin_deg - 1e-6
    assert tuned.rate.gain_margin_db >= spec.gain_margin_db
    assert tuned.attitude.phase_margin_deg >= spec.phase_margin_deg - 1e-6
    assert tuned.attitude.gain_margin_db >= spec.gain_margin_db
    # PD zero on the motor pole, integrator corner ω_c / 5
    assert pytest.approx(MODEL.tau_m_s) == tuned.gains.D / tuned.gains.P
    assert pytest.approx(tuned.rate.crossover_rad_s / 5, rel=0.02) == tuned.gains.I / tuned.gains.P


def test_gain_margin_is_where_the_time_domain_loop_goes_unstable(tuned) -> None:
    k = 10.0 ** (tuned.rate.gain_margin_db / 20.0)
    assert not _grows(MODEL, tuned.gains)
    assert not _grows(MODEL, tuned.gains, gain_scale=0.85 * k)
    assert _grows(MODEL, tuned.gains, gain_scale=1.15 * k)


def test_phase_margin_is_the_delay_the_loop_tolerates(tuned) -> None:
    wc = tuned.rate.crossover_rad_s
    d_max = math.radians(tuned.rate.phase_margin_deg) / wc
    assert not _grows(MODEL, tuned.gains, extra_delay=0.85 * d_max)
    assert _grows(MODEL, tuned.gains, extra_delay=1.2 * d_max)


def test_closed_loop_steps_are_stable_and_meet_the_bandwidth(tuned) -> None:
    g = tuned.gains
    pid = Pid(g.P, g.I, g.D, T, 30.0)
    _, w = simulate_plant(T, round(1.0 / T), MODEL.b, MODEL.tau_m_s, MODEL.delay_s,
                          lambda _k, m: pid(1.0, m))  # fmt: skip
    t10 = np.nonzero(w >= 0.1)[0][0] * T
    t90 = np.nonzero(w >= 0.9)[0][0] * T
    bw = tuned.rate.bandwidth_rad_s
    assert t90 - t10 <= 1.3 * 2.2 / bw  # first-order equivalent of the −3 dB bandwidth
    assert w.max() < 1.35  # overshoot
    assert abs(w[-round(0.2 / T) :] - 1.0).max() < 0.02  # settled
    # Attitude step through the attitude P on top
    pid = Pid(g.P, g.I, g.D, T, 30.0)
    th = [0.0]

    def att(_k: int, m: float) -> float:
        u = pid(tuned.attitude_p * (1.0 - th[0]), m)
        th[0] += m * T
        return u

    _, w = simulate_plant(T, round(2.0 / T), MODEL.b, MODEL.tau_m_s, MODEL.delay_s, att)
    assert np.isfinite(w).all()
    assert th[0] == pytest.approx(1.0, abs=0.03)


def test_fixed_crossover_and_infeasible_requests() -> None:
    a = design_axis(MODEL, RateLoopSpec(crossover_rad_s=30.0), "pitch")
    assert a.rate.crossover_rad_s == pytest.approx(30.0, rel=0.01)
    with pytest.raises(TuningError, match="lower the crossover"):
        design_axis(MODEL, RateLoopSpec(crossover_rad_s=150.0), "pitch")
    slow = RateAxisModel(b=80.0, tau_m_s=0.2, delay_s=0.05, bias_rad_s2=0.0,
                         sample_period_s=T, vaf=1.0, vaf_window_s=0.5)  # fmt: skip
    with pytest.raises(TuningError):
        design_axis(slow, RateLoopSpec(crossover_rad_s=40.0), "roll")


def test_yaw_rule_is_pi_within_its_saturation_cap() -> None:
    yaw = RateAxisModel(b=1.236 / 0.27, tau_m_s=0.0375, delay_s=0.0015, bias_rad_s2=0.0,
                        sample_period_s=T, vaf=1.0, vaf_window_s=0.5)  # fmt: skip
    a = design_axis(yaw, default_specs()["yaw"], "yaw")
    assert a.gains.D == 0.0
    assert a.gains.P <= 1.0 + 1e-9
    assert a.rate.phase_margin_deg >= 45.0


def test_wrong_sign_is_refused() -> None:
    bad = RateAxisModel(b=-80.0, tau_m_s=0.03, delay_s=0.0, bias_rad_s2=0.0, sample_period_s=T,
                        vaf=1.0, vaf_window_s=0.5)  # fmt: skip
    with pytest.raises(TuningError, match="not positive"):
        design_axis(bad, axis="pitch")


def test_evaluate_reports_the_defaults_in_the_same_form() -> None:
    d = evaluate_axis(MODEL, PidGains(0.2, 0.2, 0.003), 4.0)
    assert 5.0 < d.rate.crossover_rad_s < 30.0
    assert d.rate.phase_margin_deg > 45.0
    assert d.px4_params() == {
        "MC_ROLLRATE_P": 0.2, "MC_ROLLRATE_I": 0.2, "MC_ROLLRATE_D": 0.003, "MC_ROLL_P": 4.0,
    }  # fmt: skip
