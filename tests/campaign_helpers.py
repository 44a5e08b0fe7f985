"""A cheap stand-in for the mission run function of ``aerograsp campaign`` (tests only).

It writes a ``metrics.json`` like a mission's report, derived from the seed, so that the campaign's
scheduling, resume and tables can be tested in seconds. Behaviour from the environment (so that a
campaign started as a child process can use it too):

* ``FAKE_RUN_LEDGER``: a file; every call appends ``start RUN_ID`` and, when it returns, ``end
  RUN_ID`` (one line each, appended atomically);
* ``FAKE_RUN_SLEEP_S``: seconds each run takes;
* ``FAKE_RUN_CRASH_ONCE`` / ``FAKE_RUN_CRASH_ALWAYS``: comma-separated seeds whose run crashes on
  its first attempt / on every attempt; ``FAKE_RUN_RAISE``: seeds whose run function raises.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from bridge.app.campaign import RunSpec


def _seeds(name: str) -> set[int]:
    return {int(x) for x in os.environ.get(name, "").split(",") if x.strip()}


def _ledger(line: str) -> None:
    path = os.environ.get("FAKE_RUN_LEDGER")
    if path:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, (line + "\n").encode())
        finally:
            os.close(fd)


def fake_metrics(spec: RunSpec) -> dict[str, Any]:
    """Seed 3k: the reach times out; 3k+1: a mocap-stale failsafe fires but the grasp succeeds;
    3k+2: a clean grasp. EE error and grasp time grow with the seed and the speed."""
    s = spec.seed
    grasped = s % 3 != 0
    phases = [{"t": 5.0, "phase": "takeoff"}, {"t": 20.0, "phase": "reach"}]
    if grasped:
        phases += [{"t": 20.0 + s, "phase": "pull_out"}, {"t": 40.0, "phase": "done"}]
    else:
        phases += [{"t": 35.0, "phase": "abort_land"}, {"t": 45.0, "phase": "done"}]
    return {
        "outcome": "grasped" if grasped else "aborted: reach timeout",
        "grasped": grasped,
        "grasp_time_s": 20.0 + s + 10 * spec.speed_mps if grasped else None,
        "ee_error_at_grasp_m": 0.004 + 0.001 * s + 0.01 * spec.speed_mps if grasped else None,
        "phases": phases,
        "failsafes": [{"failsafe": "mocap_stale", "detail": "fake"}] if s % 3 == 1 else [],
        "scenario": spec.scenario,
        "profile": spec.profile,
        "seed": s,
        "target_speed_mps": spec.speed_mps,
    }


def fake_run(spec: RunSpec, out_dir: str) -> dict[str, Any]:
    _ledger(f"start {spec.run_id}")
    time.sleep(float(os.environ.get("FAKE_RUN_SLEEP_S", "0")))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    first = out.name == "attempt-1"
    if spec.seed in _seeds("FAKE_RUN_RAISE"):
        raise RuntimeError("fake bridge exception")
    if spec.seed in _seeds("FAKE_RUN_CRASH_ALWAYS") or (
        first and spec.seed in _seeds("FAKE_RUN_CRASH_ONCE")
    ):
        _ledger(f"end {spec.run_id}")
        return {"status": "crashed", "cause": "world crashed (exit -11)", "metrics": None}
    m = fake_metrics(spec)
    (out / "metrics.json").write_text(json.dumps(m))
    _ledger(f"end {spec.run_id}")
    return {"status": "ok", "cause": None, "metrics": m, "report_dir": str(out)}
