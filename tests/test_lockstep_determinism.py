"""Same seed, same run: a lockstep ``aerograsp sim`` flight is a function of its options and seed
only, on an idle machine and on one loaded by busy processes (docs/conventions.md, SITL time and data).

The flight is short (take-off and approach, ~7 s of sim time) but runs every channel: MAVLink
both ways, mocap on Zenoh, the servo bus, gusts, mocap noise, latency and dropouts.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

BUSY = "import time\nt = time.monotonic() + 240\nwhile time.monotonic() < t: pass\n"


def _fly(out: Path, extra: list[str]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    cmd = [
        sys.executable,
        "-m",
        "bridge.cli",
        "sim",
        "--scenario",
        "circle",
        "--seed",
        "3",
        "--max-duration",
        "7",
        "--quiet",
        "--out",
        str(out),
        *extra,
    ]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)  # liveness
    assert (out / "metrics.json").exists(), p.stdout + p.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    # what the run cost the machine (wall-clock CPU share, RSS) is the one machine-dependent key
    assert metrics.pop("footprint")["bridge"]["rss_peak_mib"] > 0
    lines = (out / "run.jsonl").read_text().splitlines()
    records = [json.loads(ln) for ln in lines[1:]]  # the header holds ports and pty names
    return metrics, records


@pytest.mark.slow
@pytest.mark.timeout(1500)  # liveness bound
@pytest.mark.parametrize(
    "extra", [[], ["--set", "vehicle.cycle_on_mocap=true"]], ids=["timer", "cycle_on_mocap"]
)
def test_same_seed_same_run_on_an_idle_and_a_loaded_machine(
    tmp_path: Path, extra: list[str]
) -> None:
    m1, r1 = _fly(tmp_path / "idle", extra)
    hogs = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(2)]
    try:
        m2, r2 = _fly(tmp_path / "loaded", extra)
    finally:
        for h in hogs:
            h.kill()
            h.wait(timeout=10)
    ticks = [r for r in r1 if r.get("kind") == "tick"]
    assert len(ticks) > 50 and any(r.get("phase") == "approach" for r in ticks), m1
    assert m1 == m2
    assert len(r1) == len(r2)
    for a, b in zip(r1, r2, strict=True):
        assert a == b
