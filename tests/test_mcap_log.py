"""The MCAP run log: written by RunLog beside the JSONL file, read with the ``mcap`` library's own
reader (channels, schemas, messages), Foxglove's schemas and frames, and ``aerograsp plot`` /
``replay`` on the MCAP file giving what they give on the JSONL twin."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from bridge.app import mcap_log, report
from bridge.app import replay as rp
from bridge.app.telemetry import RunLog, read_log
from bridge.core.frames import quat_to_rot, rot_zyx


def _write(tmp: Path, n: int = 120) -> tuple[Path, Path, list[dict[str, Any]]]:
    """A run of ``n`` ticks at 20 Hz (takeoff, then track), with events; returns the paths and
    the tick fields as given."""
    jl, mc = tmp / "run.jsonl", tmp / "run.mcap"
    log = RunLog(jl, {"run_kind": "mission", "seed": 3}, mcap_path=mc, flush_every=7)
    log.event(0.0, "start", version="0.1.0")
    given: list[dict[str, Any]] = []
    phase = "takeoff"
    for k in range(n):
        t = k / 20.0
        if k == n // 2:
            log.event(t, "transition", src="takeoff", dst="track", reason="at altitude")
            phase = "track"
        if k == n // 2 + 5:
            log.event(t, "failsafe", failsafe="target_lost", detail="0.6 s", phase=phase)
        rec = {
            "t": t,
            "phase": phase,
            "p_b_I": np.array([0.1 * t, -0.2 * t, -1.5 - 0.01 * k]),
            "euler": np.array([0.05, -0.1, 0.3 + 0.01 * k]),
            "p_bd_I": np.array([0.1 * t + 0.02, -0.2 * t - 0.03, -1.5 - 0.01 * k + 0.04]),
            "euler_d": np.array([0.0, 0.0, 0.3]),
            "p_t_I": np.array([1.0 + 0.3 * t, 2.0, -0.6]),
            "p_e_I": np.array([0.5, 0.5, -0.9]),
            "thrust_N": 44.0 + 0.1 * k,
            "ee_err_m": 1.0 - 0.005 * k,
            "omega_dist_m": math.nan,
            "q": np.zeros(7),
        }
        given.append(rec)
        log.tick(**rec)
    log.event(n / 20.0, "outcome", outcome="stopped in track")
    log.close()
    return jl, mc, given


def _messages(path: Path) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    with path.open("rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append(
                {"log_time": msg.log_time, **json.loads(msg.data)}
            )
    return out


def test_mcap_lists_its_channels_and_foxglove_schemas(tmp_path: Path) -> None:
    _jl, mc, given = _write(tmp_path)
    with mc.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(mcap_log.CHANNELS) <= set(topics)
    for topic, name in mcap_log.CHANNELS.items():
        ch = topics[topic]
        schema = summary.schemas[ch.schema_id]
        assert (ch.message_encoding, schema.encoding, schema.name) == ("json", "jsonschema", name)
        assert json.loads(schema.data)["title"] == name
    st = summary.statistics
    assert st is not None
    n = len(given)
    counts = {topic: st.channel_message_counts[c.id] for topic, c in topics.items()}
    for topic in ("/aerograsp/tick", "/tf", "/vehicle/pose", "/vehicle/error", "/target/pose"):
        assert counts[topic] == n, topic
    assert counts["/aerograsp/event"] == counts["/events"] == 4
    assert counts["/aerograsp/header"] == 1
    assert st.message_end_time == round(n / 20.0 * 1e9)  # the outcome event comes last
    with mc.open("rb") as f:
        meta = list(make_reader(f).iter_metadata())
    assert json.loads(meta[0].metadata["header"])["seed"] == 3


def test_mcap_messages_decode_to_the_runs_numbers(tmp_path: Path) -> None:
    _jl, mc, given = _write(tmp_path)
    m = _messages(mc)
    for k in (0, 37, len(given) - 1):
        g = given[k]
        t_ns = round(g["t"] * 1e9)
        pose = m["/vehicle/pose"][k]
        assert pose["log_time"] == t_ns
        assert pose["timestamp"]["sec"] * 10**9 + pose["timestamp"]["nsec"] == t_ns
        assert pose["frame_id"] == "ned"
        p = pose["pose"]["position"]
        assert [p["x"], p["y"], p["z"]] == pytest.approx(g["p_b_I"].tolist())
        o = pose["pose"]["orientation"]
        R = quat_to_rot(np.array([o["w"], o["x"], o["y"], o["z"]]))
        np.testing.assert_allclose(R, rot_zyx(*g["euler"]), atol=1e-12)
        err = m["/vehicle/error"][k]
        e = g["p_b_I"] - g["p_bd_I"]
        assert [err["e_x"], err["e_y"], err["e_z"]] == pytest.approx(e.tolist())
        assert err["norm"] == pytest.approx(float(np.linalg.norm(e)))
        assert err["omega_dist_m"] is None  # NaN is not JSON
        tick = m["/aerograsp/tick"][k]
        assert tick["thrust_N"] == pytest.approx(g["thrust_N"])
        assert tick["p_t_I"] == pytest.approx(g["p_t_I"].tolist())
        tfs = {(x["parent_frame_id"], x["child_frame_id"]): x for x in m["/tf"][k]["transforms"]}
        tr = tfs[("ned", "target")]["translation"]
        assert [tr["x"], tr["y"], tr["z"]] == pytest.approx(g["p_t_I"].tolist())
        assert ("ned", "base_link") in tfs
    # world (x east, y north, z up) ← ned: north maps to +y, east to +x, down to −z
    q = m["/tf"][0]["transforms"][0]
    assert (q["parent_frame_id"], q["child_frame_id"]) == ("world", "ned")
    r = q["rotation"]
    R = quat_to_rot(np.array([r["w"], r["x"], r["y"], r["z"]]))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 1, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 0, -1], atol=1e-12)
    logs = m["/events"]
    assert [x["level"] for x in logs] == [2, 2, 3, 2]  # the failsafe is a warning
    assert "takeoff -> track (at altitude)" in logs[1]["message"]


def test_foxglove_messages_validate_against_their_schemas(tmp_path: Path) -> None:
    jsonschema = pytest.importorskip("jsonschema")
    _jl, mc, _given = _write(tmp_path, n=10)
    with mc.open("rb") as f:
        for schema, _channel, msg in make_reader(f).iter_messages():
            assert schema is not None
            jsonschema.validate(json.loads(msg.data), json.loads(schema.data))


def test_mcap_records_are_the_jsonl_lines(tmp_path: Path) -> None:
    jl, mc, _given = _write(tmp_path)
    assert list(mcap_log.read_lines(mc)) == jl.read_text().splitlines()
    assert list(read_log(mc)) == list(read_log(jl))


def test_a_cut_mcap_file_reads_up_to_the_cut(tmp_path: Path) -> None:
    """A crash leaves no summary and a partial chunk: what was flushed is still read."""
    jl, mc, _given = _write(tmp_path, n=2000)
    data = mc.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    lines = list(mcap_log.read_lines(cut))
    full = jl.read_text().splitlines()
    assert 0.3 * len(full) < len(lines) < len(full)
    assert lines == full[: len(lines)]


def test_plot_and_replay_read_the_mcap_log_as_its_jsonl_twin(tmp_path: Path) -> None:
    jl, mc, _given = _write(tmp_path)
    m_jl = report.make_report(jl, tmp_path / "rep_jl")
    m_mc = report.make_report(mc, tmp_path / "rep_mc")
    assert json.dumps(m_mc, sort_keys=True, default=str) == json.dumps(
        m_jl, sort_keys=True, default=str
    )
    assert (tmp_path / "rep_mc" / "fig10_vehicle_error.png").stat().st_size > 0
    outs = []
    for path in (jl, mc):
        buf = io.StringIO()
        res = rp.replay(rp.read_records(path, rp.ReadStats()), buf, rp.Filter())
        outs.append((buf.getvalue(), res.ticks, res.events))
    assert outs[0] == outs[1] and outs[0][1] == 120
