"""Clock mapping against a simulated remote clock with offset, drift and random delays."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.core.clock_sync import (
    ClockSampleRejected,
    LatencyMapper,
    LatencyMapperConfig,
    SyncReject,
    TimesyncEstimator,
)


class RemoteClock:
    """t_remote = offset + (1 + drift) t_local, with an optional step at t_step."""

    def __init__(self, offset, drift, t_step=math.inf, step=0.0):
        self.offset, self.drift, self.t_step, self.step = offset, drift, t_step, step

    def __call__(self, t_local):
        jump = self.step if t_local >= self.t_step else 0.0
        return self.offset + jump + (1.0 + self.drift) * t_local


def delays(rng, n, spikes=0.05):
    """One-way link delays [s]: 0.2 ms floor + exponential jitter, and rare 5–30 ms spikes."""
    d = 2e-4 + rng.exponential(5e-4, n)
    spike = rng.random(n) < spikes
    d[spike] += rng.uniform(0.005, 0.03, spike.sum())
    return d


def run_timesync(remote, duration=60.0, hz=10.0, seed=0, est=None):
    rng = np.random.default_rng(seed)
    est = est or TimesyncEstimator()
    n = int(duration * hz)
    up, down = delays(rng, n), delays(rng, n)
    errs = []
    for k in range(n):
        t0 = 100.0 + k / hz
        tc1_req, ts1 = est.request(t0)
        assert tc1_req == 0
        t_remote_stamp = t0 + up[k]
        tc1 = round(remote(t_remote_stamp) * 1e9)
        t_back = t_remote_stamp + down[k]
        est.on_response(tc1, ts1, t_back)
        if est.converged:
            # Map a remote stamp taken now back to local and compare.
            errs.append(est.to_local(remote(t_back)) - t_back)
    return est, np.array(errs)


def test_timesync_offset_and_drift():
    remote = RemoteClock(offset=-1234.5678, drift=40e-6)
    est, errs = run_timesync(remote)
    print(
        f"TIMESYNC mapped-time error: max {np.abs(errs).max() * 1e6:.0f} µs, "
        f"rms {np.sqrt((errs**2).mean()) * 1e6:.0f} µs; drift {est.drift * 1e6:.1f} ppm (true "
        f"{-40e6 / (1e6 + 40):.1f}); rejections {dict(est.rejections)}"
    )
    assert np.abs(errs).max() < 5e-4
    assert abs(est.drift - (-40e-6)) < 10e-6
    assert est.rejections[SyncReject.RTT_TOO_HIGH] > 0  # the spikes were gated
    t = 150.0
    assert est.to_remote(est.to_local(remote(t))) == pytest.approx(remote(t), abs=1e-9)


def test_timesync_relearns_after_jump_and_reboot():
    remote = RemoteClock(offset=50.0, drift=-20e-6, t_step=130.0, step=-0.5)
    est, errs = run_timesync(remote, duration=60.0)
    assert est.resets >= 1
    assert abs(errs[-100:]).max() < 5e-4  # last 10 s after the step
    # FC reboot: its clock restarts near zero, tc1 goes backwards → immediate restart.
    reboot = RemoteClock(offset=-160.0 - 100.0, drift=-20e-6)
    est, errs = run_timesync(reboot, duration=20.0, seed=2, est=est)
    assert abs(errs[-50:]).max() < 5e-4


def test_timesync_rejects_foreign_and_bad_answers():
    est = TimesyncEstimator()
    with pytest.raises(ClockSampleRejected):
        est.to_local(1.0)
    _, ts1 = est.request(10.0)
    assert est.on_response(123, ts1 + 1, 10.001).reason is SyncReject.NOT_OURS
    assert est.on_response(123, ts1, math.nan).reason is SyncReject.NON_FINITE
    assert est.on_response(123, ts1, 9.0).reason is SyncReject.NEGATIVE_RTT
    _, ts1 = est.request(11.0)
    assert est.on_response(123, ts1, 11.5).reason is SyncReject.RTT_TOO_HIGH
    assert sum(est.rejections.values()) == 4 and not est.synchronised
    assert TimesyncEstimator.reply(77, 2.0) == (2_000_000_000, 77)


def run_mocap(remote, duration=30.0, hz=240.0, seed=0, latency=0.004):
    rng = np.random.default_rng(seed)
    m = LatencyMapper(LatencyMapperConfig(min_network_delay_s=2e-4))  # the floor in delays()
    n = int(duration * hz)
    d = delays(rng, n, spikes=0.02)
    t_cap = 5.0 + np.arange(n) / hz
    t_arr = t_cap + latency + d
    errs = []
    for k in np.argsort(t_arr, kind="stable"):  # frames are handled in arrival order
        t_tx = t_cap[k] + latency
        try:
            got = m.map(remote(t_tx), latency * (1.0 + remote.drift), t_arr[k])
        except ClockSampleRejected:
            continue  # a large clock step is believed only once confirmed
        if t_cap[k] > 8.0:
            errs.append((t_cap[k], got - t_cap[k]))
    errs.sort()
    return m, np.array([e for _, e in errs])


def test_mocap_capture_time_with_offset_drift_jitter():
    remote = RemoteClock(offset=3600.25, drift=-50e-6)
    m, errs = run_mocap(remote)
    print(
        f"mocap capture-time error: max {np.abs(errs).max() * 1e6:.0f} µs, "
        f"mean {errs.mean() * 1e6:.0f} µs; drift {m.drift * 1e6:.1f} ppm"
    )
    assert np.abs(errs).max() < 1e-4  # jitter up to 30 ms does not leak in
    assert abs(m.drift - 50e-6) < 10e-6


@pytest.mark.parametrize("step", [-0.03, 0.03, 2.0])
def test_mocap_step_is_relearned(step):
    remote = RemoteClock(offset=-7.0, drift=20e-6, t_step=20.0, step=step)
    m, errs = run_mocap(remote, duration=30.0)
    assert m.resets >= 1
    # errs index 0 is t_cap = 8 s; after the step plus the confirmation time, mapping is good again.
    after = errs[int((20.0 + 0.5 - 8.0) * 240) :]
    assert np.abs(after).max() < 1e-4


def test_mocap_rejects_bad_samples():
    m = LatencyMapper()
    with pytest.raises(ClockSampleRejected):
        m.to_local(1.0)
    m.observe(1.0, 2.0)
    with pytest.raises(ClockSampleRejected) as ei:
        m.observe(math.nan, 2.1)
    assert ei.value.reason is SyncReject.NON_FINITE
    with pytest.raises(ClockSampleRejected) as ei:
        m.observe(1.1, 1.9)
    assert ei.value.reason is SyncReject.TIME_BACKWARDS
    with pytest.raises(ClockSampleRejected):
        m.map(1.2, -0.001, 2.2)
    assert sum(m.rejections.values()) == 3


@settings(max_examples=50, deadline=None)
@given(st.floats(-1e5, 1e5), st.floats(-1e-4, 1e-4), st.floats(0.0, 0.01))
def test_mocap_mapping_never_after_arrival(offset, drift, jitter):
    rng = np.random.default_rng(1)
    m = LatencyMapper()
    remote = RemoteClock(offset, drift)
    t_tx = 1.0 + np.arange(200) / 120
    t_arr = t_tx + rng.uniform(0, jitter, 200)
    for k in np.argsort(t_arr):
        t = m.map(remote(t_tx[k]), 0.003, t_arr[k])
        assert t <= t_arr[k] - 0.003


def test_timesync_driver_interface_matches_on_response():
    """``update(t_tx, t_remote, t_rx)`` (the vehicle drivers' timesync interface) is the same
    filter as the wire-level ``on_response``."""
    rng = np.random.default_rng(9)
    remote = RemoteClock(offset=-20.0, drift=10e-6)
    a, b = TimesyncEstimator(), TimesyncEstimator()
    assert not b.synced
    for k in range(200):
        t0 = 10.0 + 0.1 * k
        t_r = remote(t0 + 3e-4 + rng.exponential(2e-4))
        t1 = t0 + 1e-3 + rng.exponential(4e-4)
        _, ts1 = a.request(t0)
        ra = a.on_response(round(t_r * 1e9), ts1, t1)
        rb = b.update(ts1 * 1e-9, round(t_r * 1e9) * 1e-9, t1)
        assert ra.accepted == rb
    assert b.synced and a.offset_s == pytest.approx(b.offset_s, abs=1e-9)
    assert b.to_local(remote(25.0)) == pytest.approx(25.0, abs=3e-4)
    assert not b.update(math.nan, 1.0, 2.0)


@settings(max_examples=50, deadline=None)
@given(st.floats(-1e6, 1e6), st.floats(-2e-4, 2e-4), st.floats(0.0, 1e4))
def test_timesync_maps_are_inverse(offset, drift, t):
    est = TimesyncEstimator()
    remote = RemoteClock(offset, drift)
    for k in range(60):
        t0 = 1.0 + 0.1 * k
        _, ts1 = est.request(t0)
        est.on_response(round(remote(t0 + 5e-4) * 1e9), ts1, t0 + 1e-3)
    assert est.converged
    assert est.to_remote(est.to_local(t)) == pytest.approx(t, abs=1e-6)
    assert est.to_local(remote(5.0)) == pytest.approx(5.0, abs=2e-4)


def _steady(m, t0, n, offset=100.0, hz=240.0, delay=3e-4, refused=None):
    """n frames of a steady mocap clock (t_mocap = t_local − offset) from NUC time t0; with a
    list ``refused``, rejected frames are appended to it instead of raising."""
    for k in range(n):
        t = t0 + k / hz
        try:
            m.map(t - offset + delay - 0.004, 0.004, t + delay)
        except ClockSampleRejected as e:
            if refused is None:
                raise
            refused.append(e.reason)
    return t0 + n / hz


def test_mocap_one_future_stamp_is_refused_and_changes_nothing():
    m = LatencyMapper()
    t = _steady(m, 10.0, 720)  # past the mapper's start-up (startup_s)
    resets, off = m.resets, m.offset_at(t)
    with pytest.raises(ClockSampleRejected) as ei:
        m.map(t - 100.0 + 10.0, 0.004, t)  # stamped 10 s ahead
    assert ei.value.reason is SyncReject.FUTURE
    assert m.resets == resets and m.offset_at(t) == pytest.approx(off, abs=1e-9)
    got = m.map(t + 0.01 - 100.0 - 0.004, 0.004, t + 0.0103)
    assert 0.0 < (t + 0.0103) - got < 0.01  # a real frame: a few ms old at arrival, not 10 s


def test_mocap_past_stamps_beside_a_live_stream_never_confirm_a_step():
    m = LatencyMapper()
    t = _steady(m, 10.0, 720)
    resets = m.resets
    for k in range(480):  # a 4.5 s replay interleaved with the live frames for 2 s
        tk = t + k / 240
        with pytest.raises(ClockSampleRejected) as ei:
            m.map(tk - 100.0 - 4.5, 0.004, tk)
        assert ei.value.reason is SyncReject.PAST
        m.map(tk - 100.0 - 0.004 + 3e-4, 0.004, tk + 3e-4)
    assert m.resets == resets


def test_mocap_a_large_step_needs_a_consistent_run():
    m = LatencyMapper()
    t = _steady(m, 10.0, 720)
    # isolated future stamps, 10 s then 20 s ahead, never agree: no step however long
    for k in range(200):
        tk = t + k / 240
        with pytest.raises(ClockSampleRejected):
            m.map(tk - 100.0 + (10.0 if k % 2 else 20.0), 0.004, tk)
    assert m.resets == 0 or m.offset_at(tk) == pytest.approx(100.0, abs=0.01)
    # a real 2 s step (every frame agrees) is believed after jump_confirm_s / _samples
    refused = []
    _steady(m, tk + 0.01, 240, offset=98.0, refused=refused)
    assert m.offset_at(tk + 1.0) == pytest.approx(98.0, abs=0.01)
    assert 10 <= len(refused) <= 0.35 * 240 and set(refused) == {SyncReject.FUTURE}


def test_mocap_start_up_learns_a_lower_delay_at_once():
    """The first frame came late (a session starting): the next, 80 ms "earlier", re-seeds."""
    m = LatencyMapper()
    m.map(1.0 - 100.0, 0.004, 1.0 + 0.08)
    got = m.map(1.09 - 100.0, 0.004, 1.09 + 3e-4)
    assert got == pytest.approx(1.09 - 0.004, abs=1e-3)


def test_mocap_returns_at_once_to_the_model_before_a_false_step_up():
    """Delays of 80 ms for 0.4 s (a starved receiver) look like a clock step up; when they end,
    the frames fit the model from before and are mapped at once, not refused as FUTURE."""
    m = LatencyMapper()
    t = _steady(m, 10.0, 720)
    resets = m.resets
    for k in range(96):  # sent on time, received 80 ms late for 0.4 s
        tk = t + k / 240
        m.map(tk - 100.0 - 0.004, 0.004, tk + 0.08)
    assert m.resets > resets  # taken for a step up of the offset
    refused = []
    _steady(m, t + 0.4 + 0.081, 240, refused=refused)  # the delays are over
    assert refused == []
    assert m.offset_at(t + 2.0) == pytest.approx(100.0043, abs=2e-3)
