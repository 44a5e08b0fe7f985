"""``aerograsp campaign``: the plan, the statistics, the tables against the runs' own reports,
resume after a kill, crash retries, the Ray engine, and one campaign of real missions."""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from campaign_helpers import fake_metrics, fake_run

from bridge.app.campaign import (
    RunSpec,
    Sweep,
    build_sweep,
    load_records,
    main,
    mission_success,
    run_campaign,
    run_sim,
    wilson_interval,
)
from bridge.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_wilson_interval_known_values() -> None:
    # Wilson (1927) score intervals at 95 %, as tabulated (e.g. Newcombe 1998, Table I: 0/10,
    # 1/10 ... ; Agresti & Coull 1998)
    for (k, n), (lo, hi) in {
        (0, 10): (0.0, 0.2775),
        (1, 10): (0.0179, 0.4042),
        (5, 10): (0.2366, 0.7634),
        (8, 10): (0.4902, 0.9433),
        (10, 10): (0.7225, 1.0),
        (81, 263): (0.2553, 0.3662),
        (15, 148): (0.0624, 0.1605),
    }.items():
        got = wilson_interval(k, n)
        assert got == pytest.approx((lo, hi), abs=1e-4), (k, n, got)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


def test_plan_expands_the_sweep_and_ids_are_stable(tmp_path: Path) -> None:
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(
        'scenarios = ["circle", "figure8"]\nspeeds = [0.3, 0.7]\nseeds = 3\nseed_base = 100\n'
        '[set]\n"failsafe.mocap_stale_s" = 0.3\n[vary]\n"mission.track_settle_s" = [2.0, 3.0]\n'
    )
    ns = _args(["--sweep", str(sweep_file), "--profiles", "px4-com,px4"])
    s = build_sweep(ns)
    runs = s.runs()
    assert len(runs) == 2 * 2 * 2 * 2 * 3
    assert {r.seed for r in runs} == {100, 101, 102}
    assert len({r.run_id for r in runs}) == len(runs)
    assert runs[0].run_id == build_sweep(ns).runs()[0].run_id  # same options, same id
    argv = runs[0].sim_argv("/tmp/x")
    assert argv[:3] == ["sim", "--scenario", "circle"]
    assert "failsafe.mocap_stale_s=0.3" in argv and "mission.track_settle_s=2.0" in argv
    # a different option is a different run
    other = Sweep(scenarios=("circle",), seeds=1, wind=False).runs()[0]
    assert other.run_id != Sweep(scenarios=("circle",), seeds=1).runs()[0].run_id
    with pytest.raises(ConfigError):
        Sweep(scenarios=("spiral",)).runs()
    with pytest.raises(ConfigError):
        build_sweep(_args(["--vary", "nodot=1,2"]))
    assert main(["--scenarios", "spiral", "--out", str(tmp_path / "c")]) == 2


def _args(argv: list[str]) -> Any:
    import argparse

    ap = argparse.ArgumentParser()
    for flag in ("--sweep", "--scenarios", "--speeds", "--profiles", "--carrier"):
        ap.add_argument(flag, default=None)
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--seed-base", type=int, default=None)
    ap.add_argument("--max-duration", type=float, default=None)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--vary", action="append", default=[])
    ap.add_argument("--no-wind", action="store_true")
    ap.add_argument("--realtime", action="store_true")
    return ap.parse_args(argv)


def _check_table_against_reports(out: Path, n_cases: int, seeds: int) -> dict[str, Any]:
    """campaign.json's per-case numbers recomputed from each run's own metrics.json."""
    res = json.loads((out / "campaign.json").read_text())
    assert len(res["cases"]) == n_cases
    records = load_records(out)
    md = (out / "campaign.md").read_text()
    for row in res["cases"]:
        mine = [
            r
            for r in records.values()
            if (r["spec"]["scenario"], r["spec"]["speed_mps"], r["spec"]["profile"])
            == (row["scenario"], row["speed_mps"], row["profile"])
        ]
        assert len(mine) == seeds == row["runs"]
        reports = [json.loads((Path(r["report_dir"]) / "metrics.json").read_text()) for r in mine]
        ok = [m for m in reports if mission_success(m)]
        assert row["successes"] == len(ok)
        assert row["grasps"] == sum(1 for m in reports if m["grasped"])
        ee = [m["ee_error_at_grasp_m"] for m in reports if m["ee_error_at_grasp_m"] is not None]
        if ee:
            assert row["ee_error_at_grasp_m"]["median"] == pytest.approx(statistics.median(ee))
            assert row["ee_error_at_grasp_m"]["p95"] <= max(ee) + 1e-12
        tg = [m["grasp_time_s"] for m in reports if m["grasp_time_s"] is not None]
        if tg:
            assert row["grasp_time_s"]["median"] == pytest.approx(statistics.median(tg))
        kinds: dict[str, int] = {}
        for m in reports:
            for k in {f["failsafe"] for f in m["failsafes"]}:
                kinds[k] = kinds.get(k, 0) + 1
        assert row["failsafes"] == kinds
        lo, hi = wilson_interval(len(ok), len(reports))
        assert row["success_ci95"] == pytest.approx([lo, hi])
        assert f"| {row['scenario']} | {row['speed_mps']:g} | {row['profile']} |" in md
        assert f"{row['successes']}/{row['runs']}" in md
    assert (out / "plots" / "success_vs_speed.png").stat().st_size > 0
    assert (out / "plots" / "ee_error.png").stat().st_size > 0
    return res


def test_small_campaign_table_matches_the_runs_reports(tmp_path: Path) -> None:
    out = tmp_path / "camp"
    sweep = Sweep(scenarios=("circle", "figure8"), speeds_mps=(0.3,), seeds=2, seed_base=1)
    lines: list[str] = []
    res = run_campaign(sweep, out, workers=2, run_fn=fake_run, echo=lines.append)
    _check_table_against_reports(out, n_cases=2, seeds=2)
    # seed 1: grasp with a failsafe, seed 2: clean grasp → 2/2 per case
    assert [c["successes"] for c in res["cases"]] == [2, 2]
    assert res["cases"][0]["failsafes"] == {"mocap_stale": 1}
    progress = [ln for ln in lines if ln.startswith("[")]
    assert len(progress) == 4 and progress[-1].startswith("[4/4]")
    assert all("ETA" in ln and "failures so far 0" in ln for ln in progress)
    rec = next(iter(load_records(out).values()))
    assert rec["status"] == "ok" and rec["code"]["source_sha256"] and len(rec["attempts"]) == 1
    assert rec["spec"]["seed"] in (1, 2) and rec["spec"]["profile"] == "px4-com"
    # run again: nothing left to do, the same table
    again = run_campaign(sweep, out, workers=2, run_fn=fake_run, echo=lines.append)
    assert any("4 finished before, 0 to run" in ln for ln in lines)
    assert again["cases"] == res["cases"]


def test_crashes_are_retried_once_counted_and_kept(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("FAKE_RUN_CRASH_ONCE", "2")
    monkeypatch.setenv("FAKE_RUN_CRASH_ALWAYS", "4")
    monkeypatch.setenv("FAKE_RUN_RAISE", "5")
    out = tmp_path / "camp"
    sweep = Sweep(scenarios=("line",), seeds=4, seed_base=2)  # seeds 2, 3, 4, 5
    res = run_campaign(sweep, out, workers=2, run_fn=fake_run, echo=lambda s: None)
    (row,) = res["cases"]
    assert row["runs"] == 4  # the crashed runs stay in the count
    assert row["crashes"] == 2 and row["retried"] == 3
    assert row["successes"] == 1  # seed 2 after its retry; seed 3 is a reach timeout
    assert row["success_ci95"] == pytest.approx(list(wilson_interval(1, 4)))
    assert row["outcomes"] == {
        "aborted: reach timeout": 1,
        "crashed: run function raised RuntimeError('fake bridge exception')": 1,
        "crashed: world crashed (exit -11)": 1,
        "success": 1,
    }
    failed = {f["cause"] for f in res["failed_runs"]}
    assert failed == {
        "world crashed (exit -11)",
        "run function raised RuntimeError('fake bridge exception')",
    }
    assert all(f["attempts"] == 2 for f in res["failed_runs"])
    # failed runs had their retry: a new invocation leaves them alone
    lines: list[str] = []
    run_campaign(sweep, out, workers=2, run_fn=fake_run, echo=lines.append)
    assert any("4 finished before, 0 to run" in ln for ln in lines)


@pytest.mark.timeout(120)
def test_a_mission_whose_world_cannot_start_is_a_crash_with_its_cause(tmp_path: Path) -> None:
    # a real aerograsp sim process: its world refuses a target faster than the carrier
    res = run_sim(RunSpec("circle", 0.9, "px4-com", 0), str(tmp_path / "a1"), timeout_s=100)
    assert res["status"] == "crashed" and res["metrics"] is None
    assert res["cause"].startswith("exit 2") and "carrier limit" in res["cause"]
    assert (tmp_path / "a1" / "console.log").exists()
    with pytest.raises(ConfigError, match="limit"):
        Sweep(speeds_mps=(0.9,)).runs()
    Sweep(speeds_mps=(0.9,), carrier="husky").runs()


def _ledger(path: Path) -> list[tuple[str, str]]:
    if not path.exists():
        return []
    return [tuple(ln.split(" ", 1)) for ln in path.read_text().splitlines() if ln]  # type: ignore[misc]


@pytest.mark.timeout(120)
def test_resume_after_a_kill_runs_nothing_twice(tmp_path: Path) -> None:
    out = tmp_path / "camp"
    ledger = tmp_path / "ledger.txt"
    env = dict(
        os.environ,
        PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]),
        FAKE_RUN_LEDGER=str(ledger),
        FAKE_RUN_SLEEP_S="0.4",
    )
    cmd = [
        sys.executable, "-m", "bridge.cli", "campaign",
        "--scenarios", "line,circle", "--speeds", "0.3,0.5", "--seeds", "3",
        "--workers", "2", "--out", str(out), "--no-plots",
        "--run-fn", "campaign_helpers:fake_run",
    ]  # fmt: skip
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end:
        if sum(1 for r in load_records(out).values() if r.get("status") == "ok") >= 4:
            break
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)  # no clean-up at all
    p.wait(timeout=10)
    first = _ledger(ledger)
    recs = load_records(out)
    finished = {rid for rid, r in recs.items() if r["status"] == "ok"}
    started = {rid for k, rid in first if k == "start"}
    assert 4 <= len(finished) < 12
    assert started - finished, "the kill should catch runs in flight"
    assert any(r["status"] == "running" for r in recs.values())
    # restart: the same command, to the end
    env["FAKE_RUN_SLEEP_S"] = "0"
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert f"{len(finished)} finished before, {12 - len(finished)} to run" in r.stdout
    second = _ledger(ledger)[len(first) :]
    rerun = {rid for k, rid in second if k == "start"}
    assert not (rerun & finished), "a finished run ran again"
    assert rerun == {rid for rid in recs} - finished | (rerun - set(recs))
    recs = load_records(out)
    assert len(recs) == 12 and all(r["status"] == "ok" for r in recs.values())
    for rid in started - finished:
        assert [a["status"] for a in recs[rid]["attempts"]] == ["interrupted", "ok"]
    res = json.loads((out / "campaign.json").read_text())
    assert sum(c["runs"] for c in res["cases"]) == 12
    assert sum(c["retried"] for c in res["cases"]) == 0  # an interruption is not a crash
    assert sum(c["interrupted"] for c in res["cases"]) == len(started - finished)


@pytest.mark.timeout(300)
def test_ray_engine_gives_the_same_results(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Ray 2.x dropped local_mode: a one-machine Ray on loopback, its workers on this tree
    ray = pytest.importorskip("ray")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    sweep = Sweep(scenarios=("circle", "random"), speeds_mps=(0.3, 0.7), seeds=2)
    local = run_campaign(sweep, tmp_path / "local", workers=2, run_fn=fake_run, echo=lambda s: None)
    tree = os.pathsep.join([str(ROOT), str(ROOT / "tests")])
    ray.init(
        _node_ip_address="127.0.0.1",
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {"PYTHONPATH": tree}},
    )
    try:
        on_ray = run_campaign(
            sweep, tmp_path / "ray", ray_address="local", run_fn=fake_run, echo=lambda s: None
        )
    finally:
        ray.shutdown()
    assert on_ray["engine"] == "ray local"
    assert on_ray["cases"] == local["cases"]
    assert len(load_records(tmp_path / "ray")) == 8


def test_fake_metrics_cover_both_outcomes() -> None:
    # the fakes must exercise the success rule both ways, or the table tests prove little
    ok = fake_metrics(RunSpec("line", 0.3, "px4-com", 2))
    bad = fake_metrics(RunSpec("line", 0.3, "px4-com", 3))
    assert mission_success(ok) and not mission_success(bad)
    assert not mission_success({**ok, "phases": ok["phases"][:-1]})  # never landed
    assert not mission_success({**ok, "outcome": "failsafe: mocap_lost"})


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_real_missions_campaign(tmp_path: Path) -> None:
    """2 cases × 2 seeds of real aerograsp sim missions on 2 workers; the table against the
    missions' own metrics.json."""
    out = tmp_path / "camp"
    sweep = Sweep(scenarios=("line", "circle"), speeds_mps=(0.3,), seeds=2, seed_base=1)
    res = run_campaign(sweep, out, workers=2, echo=print)
    for rid, rec in load_records(out).items():
        assert rec["status"] == "ok", (rid, rec.get("cause"))
        assert (Path(rec["report_dir"]) / "run.jsonl").exists()
        assert rec["code"]["source_sha256"]
    _check_table_against_reports(out, n_cases=2, seeds=2)
    assert res["runs_finished"] == 4
