"""The doctor's comparison rows as pure verdicts: FC TIMESYNC, the mocap clock, FC vs mocap yaw."""

from __future__ import annotations

import math

from bridge.app.doctor import (
    MAX_TIMESYNC_RTT_S,
    Verdict,
    mocap_clock_check,
    timesync_check,
    wrap_pi,
    yaw_check,
)


def test_timesync_unsynchronised_fails_slow_warns_fast_passes() -> None:
    assert timesync_check(False, math.nan, math.nan, 12).verdict is Verdict.FAIL
    slow = timesync_check(True, 2 * MAX_TIMESYNC_RTT_S, 5.0, 12)
    assert slow.verdict is Verdict.WARN
    ok = timesync_check(True, 0.001, -3.25, 12)
    assert ok.verdict is Verdict.PASS and "-3.250 s" in ok.detail and "1.0 ms" in ok.detail
    assert timesync_check(True, math.nan, 0.0, 3).verdict is Verdict.WARN  # no RTT: not fine


def test_mocap_clock_latency_over_the_gate_fails_jitter_warns() -> None:
    steady = [100.0 + 0.0001 * (i % 3) for i in range(200)]
    assert mocap_clock_check([0.006] * 200, steady, 0.5).verdict is Verdict.PASS
    assert mocap_clock_check([0.006] * 200, steady, 0.005).verdict is Verdict.FAIL
    jumpy = [100.0 + (0.8 if i % 2 else 0.0) for i in range(200)]
    assert mocap_clock_check([0.006] * 200, jumpy, 0.5).verdict is Verdict.WARN
    # a few late outliers (5 %) do not count as spread
    late = [100.0 + (0.9 if i < 5 else 0.0) for i in range(200)]
    assert mocap_clock_check([0.006] * 200, late, 0.5).verdict is Verdict.PASS
    assert mocap_clock_check([], [], 0.5).verdict is Verdict.FAIL


def test_yaw_agreement_wraps_and_has_a_sign() -> None:
    d = math.radians
    assert yaw_check(d(359.0), d(1.0), 5.0).verdict is Verdict.PASS  # 2° apart across north
    assert yaw_check(d(-179.0), d(179.0), 5.0).verdict is Verdict.PASS
    bad = yaw_check(d(0.0), d(30.0), 5.0)
    assert bad.verdict is Verdict.FAIL and "-30.0°" in bad.detail
    assert "+30.0°" in yaw_check(d(30.0), d(0.0), 5.0).detail
    assert yaw_check(None, 0.0, 5.0).verdict is Verdict.FAIL
    assert yaw_check(0.0, None, 5.0).verdict is Verdict.FAIL
    assert wrap_pi(3 * math.pi) == -math.pi
