"""`aerograsp replay`: timeline from a RunLog-written log, filters, bad lines, Zenoh re-publish."""

from __future__ import annotations

import io
import json
import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.app import replay as rp
from bridge.app.telemetry import RunLog
from bridge.cli import main as cli_main

PREFIX = "test/telemetry"


def _write_log(path: Path) -> Path:
    """10 s at 20 Hz: takeoff [0, 3), track [3, 6), reach [6, 10), one failsafe, vehicle events."""
    log = RunLog(
        path,
        {
            "run_kind": "mission",
            "scenario": "line",
            "profile": "px4",
            "seed": 7,
            "config": {"telemetry": {"key_prefix": PREFIX}},
        },
    )
    log.event(0.0, "start", version="0.1.0")
    phase = "takeoff"
    for k in range(200):
        t = k / 20.0
        if k == 60:
            log.event(t, "transition", src="takeoff", dst="track", reason="at altitude")
            phase = "track"
        if k == 120:
            log.event(t, "transition", src="track", dst="reach", reason="settled 3.0 s")
            phase = "reach"
        if k == 150:
            # a field named "kind" (as the service logs failsafes) replaces the record kind
            log.event(t, "failsafe", failsafe="target_lost", detail="target 0.6 s old", phase=phase)
            log.event(t, "vehicle_event", event="statustext", detail="[4] hello")
        p_b = np.array([0.1 * t, 0.0, -1.5])
        log.tick(
            t=t,
            phase=phase,
            p_b_I=p_b,
            p_bd_I=p_b + np.array([0.0, 0.03, -0.04]),  # |e_p| = 0.05 m
            ee_err_m=1.0 - 0.05 * t,
            omega_dist_m=math.nan,  # written as null
        )
    log.event(9.99, "outcome", outcome="failsafe: target_lost")
    log.close()
    return path


@pytest.fixture()
def log_path(tmp_path: Path) -> Path:
    return _write_log(tmp_path / "run.jsonl")


def _lines(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if ln.strip()]


def test_timeline_content(log_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["replay", str(log_path)]) == 0
    out = capsys.readouterr().out
    assert "scenario=line" in out and "profile=px4" in out and "experiment=mission" in out
    assert "PHASE     takeoff -> track  (at altitude)" in out
    assert "PHASE     track -> reach  (settled 3.0 s)" in out
    assert "FAILSAFE  target_lost: target 0.6 s old  [in reach]" in out
    assert "VEHICLE   statustext: [4] hello" in out
    assert "OUTCOME   failsafe: target_lost" in out
    status = [ln for ln in out.splitlines() if "p_b_I=" in ln]
    assert len(status) == 10  # one per second of log time
    first = status[3]  # t = 3.00, first tick of track
    assert first.split()[0] == "3.00" and "track" in first
    assert "|e_p|= 0.050 m" in first
    assert "|p_e-p_t|= 0.850 m" in first
    assert "( 0.30,   0.00,  -1.50)" in first.replace("(  0.30", "( 0.30")
    assert "replayed 200 ticks, 6 events" in out
    # time order: the transition to track comes before its first status line
    assert out.index("takeoff -> track") < out.index(first)


def test_phase_filter(log_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert rp.main([str(log_path), "--phase", "track"]) == 0
    out = capsys.readouterr().out
    status = [ln for ln in out.splitlines() if "p_b_I=" in ln]
    assert status and all(ln.split()[1] == "track" for ln in status)
    assert [ln.split()[0] for ln in status] == ["3.00", "4.00", "5.00"]
    # transitions into and out of the phase are shown; the failsafe (in reach) is not
    assert "takeoff -> track" in out and "track -> reach" in out
    assert "FAILSAFE" not in out and "START" not in out
    assert "replayed 60 ticks, 2 events" in out


def test_from_to(log_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert rp.main([str(log_path), "--from", "7.2", "--to", "8.0"]) == 0
    out = capsys.readouterr().out
    status = [ln for ln in out.splitlines() if "p_b_I=" in ln]
    assert [ln.split()[0] for ln in status] == ["7.20", "8.00"]
    assert "FAILSAFE  target_lost" in out  # t = 7.5
    assert "track -> reach" not in out
    assert "replayed 17 ticks, 2 events" in out  # 7.20 … 8.00 at 20 Hz, inclusive


def test_truncated_and_garbage_lines(log_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lines = _lines(log_path)
    n_ticks = sum(1 for ln in lines if '"kind":"tick"' in ln)
    bad = [
        lines[0],
        "\x00\x01garbage",
        '{"kind":"tick","t":NaN,"phase":"track"}',  # non-finite time
        '["not", "an", "object"]',
        *lines[1:-1],
    ]
    text = "\n".join(bad) + "\n" + lines[-1][: len(lines[-1]) // 2]  # crash mid-line
    log_path.write_text(text)
    assert rp.main([str(log_path)]) == 0
    out = capsys.readouterr().out
    assert "skipped 4 bad line(s) (line 2, 3, 4, " in out
    assert f"replayed {n_ticks} ticks" in out
    assert "OUTCOME" not in out  # the truncated record is the outcome


def test_pacing_follows_log_time(log_path: Path) -> None:
    """Scaled pacing: the wall-clock schedule is (t − t_first) / speed (fake clock)."""
    wall = [100.0]
    slept: list[float] = []

    def now() -> float:
        return wall[0]

    def sleep(dt: float) -> None:
        slept.append(dt)
        wall[0] += dt

    stats = rp.ReadStats()
    res = rp.replay(
        rp.read_records(log_path, stats),
        None,
        rp.Filter(2.0, 4.0),
        speed=4.0,
        now=now,
        sleep=sleep,
    )
    assert res.ticks == 41
    assert wall[0] - 100.0 == pytest.approx((4.0 - 2.0) / 4.0, abs=1e-9)
    assert all(s > 0 for s in slept)


def test_bad_arguments(log_path: Path, tmp_path: Path) -> None:
    assert rp.main([str(tmp_path / "missing.jsonl")]) == 2
    assert rp.main([str(log_path), "--speed", "-1"]) == 2
    assert rp.main([str(log_path), "--from", "5", "--to", "1"]) == 2
    assert rp.main([str(log_path), "--publish"]) == 2  # no endpoint: no scouting to fall back on
    assert rp.main([str(log_path), "--phase", "tracking"]) == 2  # not a mission phase


@pytest.mark.timeout(30)
def test_publish_on_zenoh(log_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from drivers.zenoh_session import free_tcp_endpoint, open_session

    ep = free_tcp_endpoint()
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        with lock:
            got.append((str(sample.key_expr), bytes(sample.payload.to_bytes())))

    sub_session = open_session("peer", listen=[ep])
    try:
        sub = sub_session.declare_subscriber(f"{PREFIX}/*", on_sample)
        rc = rp.main(
            [
                str(log_path),
                "--publish",
                "--zenoh-connect",
                ep,
                "--speed",
                "0",
                "--quiet",
                "--wait-subscriber",
                "10",
            ]
        )
        assert rc == 0
        want = [ln for ln in _lines(log_path)[1:]]
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            with lock:
                if len(got) >= len(want):
                    break
            time.sleep(0.02)
        sub.undeclare()  # type: ignore[no-untyped-call]
    finally:
        sub_session.close()  # type: ignore[no-untyped-call]
    err = capsys.readouterr().err
    assert f"published {len(want)} on {PREFIX}/{{tick,event}}" in err
    with lock:
        received = list(got)
    assert len(received) == len(want)
    # same bytes, same order, same keys as the live service would use
    for (key, payload), line in zip(received, want, strict=True):
        rec = json.loads(line)
        kind = "event" if "what" in rec else "tick"
        assert key == f"{PREFIX}/{kind}"
        assert payload.decode("utf-8") == line


def test_status_line_handles_missing_fields() -> None:
    line = rp.status_line({"t": 1.0, "phase": "arming"})
    assert "arming" in line and "|e_p|=" in line
    buf = io.StringIO()
    res = rp.replay(iter(()), buf, rp.Filter())
    assert res.ticks == 0 and buf.getvalue() == ""


_GARBAGE = st.text(
    alphabet=st.characters(codec="utf-8", exclude_characters="{\n\r"),
    min_size=1,
    max_size=40,
).filter(lambda s: s.strip() != "")


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.floats(0, 100, allow_nan=False).map(lambda t: ("tick", t)),
            st.floats(0, 100, allow_nan=False).map(lambda t: ("event", t)),
            _GARBAGE.map(lambda g: ("bad", g)),
        ),
        max_size=40,
    )
)
def test_parser_resynchronises_after_garbage(items: list[tuple[str, Any]]) -> None:
    """Every valid record survives any garbage around it; every garbage line is counted."""
    lines = [json.dumps({"kind": "header", "config": {}})]
    for kind, v in items:
        if kind == "tick":
            lines.append(json.dumps({"kind": "tick", "t": v, "phase": "track"}))
        elif kind == "event":
            lines.append(json.dumps({"kind": "event", "t": v, "what": "gripper", "closed": True}))
        else:
            lines.append(v)
    stats = rp.ReadStats()
    recs = list(rp.parse_lines(lines, stats))
    assert [r.kind for r in recs] == ["header"] + [k for k, _ in items if k != "bad"]
    assert stats.bad == sum(1 for k, _ in items if k == "bad")
