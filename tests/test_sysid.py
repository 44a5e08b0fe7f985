"""Rate-loop identification (bridge.core.sysid) on data from an independently simulated plant."""

from __future__ import annotations

import numpy as np
import pytest
from sysid_helpers import simulate_plant

from bridge.core.sysid import _LFSR_TAPS, identify_rate_axis, log_chirp, prbs
from bridge.core.tuning import design_axis
from bridge.errors import IdentificationError, InvalidInputError, TuningError

T = 0.004  # the SITL FC's 250 Hz
M_FS = 20.18  # [N·m] the hex's full-scale roll torque (max_torque_B)
J_TRUE = 0.25  # [kg m²]
TAU_TRUE = 0.035  # [s]
D_TRUE = 0.006  # [s]


@pytest.mark.parametrize("order", sorted(_LFSR_TAPS))
def test_prbs_has_maximal_period_and_balance(order: int) -> None:
    n = 2**order - 1
    s = prbs(order, 2 * n)
    assert np.array_equal(s[:n], s[n:])  # periodic with 2^n − 1 …
    for p in range(1, n):  # … and with no shorter period
        if n % p == 0:
            assert not np.array_equal(s[:p], s[p : 2 * p])
    assert s[:n].sum() == 1.0  # one more +1 than −1 in a period (m-sequence)


def test_prbs_hold_and_bad_input() -> None:
    s = prbs(7, 20, hold=4, amplitude=0.5)
    assert set(np.unique(s)) <= {-0.5, 0.5}
    assert all(len(set(s[i : i + 4])) == 1 for i in range(0, 20, 4))
    with pytest.raises(InvalidInputError):
        prbs(8, 10)
    with pytest.raises(InvalidInputError):
        prbs(7, 10, seed=128)


def test_log_chirp_sweeps_its_band() -> None:
    """Half-periods between zero crossings match f(t) = f0 (f1/f0)^(t/D) at their midpoints."""
    c = log_chirp(0.5, 20.0, 10.0, T)
    i = np.nonzero(np.signbit(c[1:]) != np.signbit(c[:-1]))[0]
    zc = (i + c[i] / (c[i] - c[i + 1])) * T  # linear interpolation between the samples
    t_mid = 0.5 * (zc[1:] + zc[:-1])
    f_est = 0.5 / np.diff(zc)
    f_law = 0.5 * 40.0 ** (t_mid / 10.0)
    assert f_est[0] < 1.0 and f_est[-1] > 15.0
    np.testing.assert_allclose(f_est[:-1], f_law[:-1], rtol=0.08)


def _open_loop(u: np.ndarray, b: float, noise: float = 0.01, seed: int = 0):
    return simulate_plant(T, len(u), b, TAU_TRUE, D_TRUE, lambda k, _m: float(u[k]),
                          bias=0.4, noise=noise, seed=seed)  # fmt: skip


def _closed_loop(exc: np.ndarray, b: float, noise: float = 0.01, seed: int = 0):
    """A weak rate P loop holds the vehicle (as in flight); the excitation adds to its output."""

    def ctl(k: int, meas: float) -> float:
        return float(exc[k]) - 0.15 * meas

    return simulate_plant(T, len(exc), b, TAU_TRUE, D_TRUE, ctl, bias=0.4, noise=noise, seed=seed)


def _check(model, rel: float = 0.10) -> None:
    assert model.inertia_kgm2(M_FS) == pytest.approx(J_TRUE, rel=rel)
    assert model.tau_m_s == pytest.approx(TAU_TRUE, rel=rel)
    assert model.delay_s == pytest.approx(D_TRUE, rel=rel)
    assert model.bias_rad_s2 == pytest.approx(0.4, rel=0.2)
    assert model.vaf > 0.9
    assert model.at_bound == ()


@pytest.mark.parametrize("loop", ["open", "closed"])
def test_prbs_recovers_inertia_lag_and_delay(loop: str) -> None:
    exc = prbs(9, 5000, hold=2, amplitude=0.05, seed=3)
    run = _open_loop if loop == "open" else _closed_loop
    u, w = run(exc, M_FS / J_TRUE)
    _check(identify_rate_axis(u, w, T))


def test_chirp_recovers_inertia_lag_and_delay() -> None:
    exc = log_chirp(0.3, 30.0, 20.0, T, amplitude=0.05)
    u, w = _closed_loop(exc, M_FS / J_TRUE)
    _check(identify_rate_axis(u, w, T))


def test_noise_level_degrades_gracefully() -> None:
    """Ten times the gyro noise: still within 10 % (the regressors carry no noise)."""
    exc = prbs(10, 6000, hold=2, amplitude=0.05, seed=5)
    u, w = _closed_loop(exc, M_FS / J_TRUE, noise=0.05, seed=1)
    m = identify_rate_axis(u, w, T, min_vaf=0.3)
    assert m.inertia_kgm2(M_FS) == pytest.approx(J_TRUE, rel=0.10)
    assert m.tau_m_s == pytest.approx(TAU_TRUE, rel=0.10)


def test_wrong_sign_plant_is_identified_as_such_and_refused_by_the_tuning() -> None:
    """A swapped motor pair or a mixer sign error: +torque accelerates the body negatively."""
    exc = prbs(9, 5000, hold=2, amplitude=0.05, seed=3)
    u, w = _open_loop(exc, -M_FS / J_TRUE)
    m = identify_rate_axis(u, w, T)
    assert m.b < 0.0
    assert -M_FS / m.b == pytest.approx(J_TRUE, rel=0.10)
    with pytest.raises(TuningError, match="not positive"):
        design_axis(m, axis="roll")


def test_no_excitation_and_bad_input_are_typed_errors() -> None:
    u = np.zeros(1000)
    with pytest.raises(IdentificationError, match="constant"):
        identify_rate_axis(u, np.zeros(1000), T)
    with pytest.raises(IdentificationError, match="samples"):
        identify_rate_axis(np.ones(50), np.zeros(50), T)
    with pytest.raises(InvalidInputError):
        identify_rate_axis(np.ones(500), np.zeros(499), T)
    with pytest.raises(InvalidInputError):
        identify_rate_axis(np.full(500, np.nan), np.zeros(500), T)
    with pytest.raises(InvalidInputError):
        identify_rate_axis(np.ones(500), np.zeros(500), 0.0)


def test_unrelated_rate_is_rejected_by_the_fit_quality() -> None:
    rng = np.random.default_rng(0)
    u = prbs(9, 3000, hold=2, amplitude=0.05)
    w = np.cumsum(rng.standard_normal(3000)) * 0.01  # a random walk the input did not cause
    with pytest.raises(IdentificationError, match="explains only"):
        identify_rate_axis(u, w, T)
