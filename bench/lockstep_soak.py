"""Soak the lockstep SITL: many starts and short flights, optionally beside busy processes.

    python bench/lockstep_soak.py [--runs 50] [--seconds 5] [--busy 2] [--out DIR]

Each run is an ordinary ``aerograsp sim`` flight (its own world process, ephemeral ports) of
``--seconds`` of sim time (take-off and approach). ``--busy N`` starts N bounded busy-loop
processes beside the runs, as a loaded machine would have. Counted per run, from the report
folder and the process output: start-up deaths (no metrics.json, or a traceback), failsafes,
driver timeouts (``DeviceTimeout`` / write timeouts in the output), lockstep data timeouts (the
world's counters). Prints a summary line; nothing is asserted (a benchmark, not a test).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

BUSY = "import time\nt = time.monotonic() + {s}\nwhile time.monotonic() < t: pass\n"


def one_run(k: int, seconds: float, out: Path, seed: int) -> dict[str, object]:
    cmd = [
        sys.executable,
        "-m",
        "bridge.cli",
        "sim",
        "--scenario",
        "random",
        "--seed",
        str(seed),
        "--max-duration",
        str(seconds),
        "--quiet",
        "--out",
        str(out),
    ]
    w0 = time.monotonic()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    wall = time.monotonic() - w0
    text = p.stdout + p.stderr
    rec: dict[str, object] = {"run": k, "seed": seed, "rc": p.returncode, "wall_s": round(wall, 1)}
    mpath = out / "metrics.json"
    rec["started"] = mpath.exists() and "Traceback" not in text
    if mpath.exists():
        m = json.loads(mpath.read_text())
        rec["outcome"] = m.get("outcome")
        rec["failsafes"] = [f.get("failsafe", f.get("kind")) for f in m.get("failsafes") or []]
        rec["misses"] = m.get("deadline_misses")
    rec["driver_timeouts"] = len(re.findall(r"DeviceTimeout|Write timeout", text))
    wlog = out / "world.log"
    if wlog.exists():
        for ln in wlog.read_text().splitlines():
            if ln.startswith("world: counters "):
                ck = json.loads(ln.removeprefix("world: counters ")).get("clock", {})
                rec["data_timeouts"] = ck.get("data_timeouts")
                rec["handshakes"] = ck.get("handshakes")
    return rec


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=5.0, help="sim seconds per flight")
    ap.add_argument("--busy", type=int, default=2, help="busy-loop processes beside the runs")
    ap.add_argument("--seed-base", type=int, default=100)
    ap.add_argument("--out", default="soak", help="report folders and soak.jsonl")
    a = ap.parse_args(argv)
    if a.runs < 1 or a.seconds <= 0 or a.busy < 0:
        ap.error("--runs >= 1, --seconds > 0, --busy >= 0")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    hogs = [subprocess.Popen([sys.executable, "-c", BUSY.format(s=3600)]) for _ in range(a.busy)]
    recs = []
    try:
        with open(out / "soak.jsonl", "w") as f:
            for k in range(a.runs):
                rec = one_run(k, a.seconds, out / f"run-{k:03d}", a.seed_base + k)
                rec["load"] = round(os.getloadavg()[0], 1)
                recs.append(rec)
                f.write(json.dumps(rec) + "\n")
                f.flush()
                print(json.dumps(rec), flush=True)
    finally:
        for h in hogs:
            h.kill()
    deaths = sum(not r["started"] for r in recs)
    fs = sum(bool(r.get("failsafes")) for r in recs)
    dto = sum(int(r["driver_timeouts"]) for r in recs)  # type: ignore[call-overload]
    lto = sum(int(r.get("data_timeouts") or 0) for r in recs)  # type: ignore[call-overload]
    walls = sorted(float(r["wall_s"]) for r in recs)  # type: ignore[arg-type]
    loads = [float(r["load"]) for r in recs]  # type: ignore[arg-type]
    print(
        f"{len(recs)} lockstep starts + {a.seconds:g} s flights beside {a.busy} busy processes "
        f"(load {min(loads):.1f}–{max(loads):.1f}): start-up deaths {deaths}, runs with a "
        f"failsafe {fs}, driver timeouts {dto}, lockstep data timeouts {lto}; wall per run "
        f"median {walls[len(walls) // 2]:.1f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
