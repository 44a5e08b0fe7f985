"""A/B benchmark of the control cycle: two revisions' ``aerograsp bench`` side by side, one run.

    python bench/ab_cycle.py                          # 93eae11 (A) against HEAD (B)
    python bench/ab_cycle.py --base 93eae11 --rev perf --reps 7 --cycles 10000
    python bench/ab_cycle.py --rev .                  # B = this checkout as it is (uncommitted)
    python bench/ab_cycle.py --json -- --imu-per-cycle 0 --inner px4   # after --: bench options

Each revision is checked out into a temporary ``git worktree`` (detached, removed afterwards) and
its own ``bridge.bench`` runs there as a whole process on this interpreter, ``--reps`` times,
alternating A B B A A B … so that a drift in machine load hits both sides alike. Every process
checks that it imported ``bridge`` from its own checkout. Absolute cycle times do not travel
between machines (or between loads on one machine): only the ratio of two versions measured in
one run means anything, so the script prints, per stage and for the full cycle, the median over
the runs of each run's median and p99 [µs], their spread, and the ratio A / B (> 1: B is
cheaper), with the load average (``os.getloadavg``, what ``uptime`` prints) before and after.
The full cycle's ratio is also given on the thread-CPU clock (``total_cpu``), which leaves out the
time a process sat preempted on a loaded machine.

Run from the repository root (``bench/`` is not installed); needs ``git``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

DEFAULT_BASE = "93eae11"
STAGES = ("estimator", "target_estimator", "pathgen", "outer_loop", "inner_loop", "arm")

# Runs the revision's own bench in a process whose ``bridge`` must come from ``root``.
_RUNNER = (
    "import sys, pathlib\n"
    "root = pathlib.Path(sys.argv[1]).resolve()\n"
    "sys.path.insert(0, str(root))\n"
    "import bridge, bridge.bench\n"
    "src = pathlib.Path(bridge.__file__).resolve()\n"
    "if root not in src.parents:\n"
    "    raise SystemExit(f'bridge imported from {src}, not from {root}')\n"
    "raise SystemExit(bridge.bench.main(sys.argv[2:]))\n"
)


def _git(repo: Path, *args: str) -> str:
    r = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"git {' '.join(args)}: {r.stderr.strip()}")
    return r.stdout.strip()


def _bench_once(root: Path, bench_args: list[str]) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=str(root), PYTHONHASHSEED="0")
    r = subprocess.run(
        [sys.executable, "-c", _RUNNER, str(root), "--json", *bench_args],
        capture_output=True,
        text=True,
        cwd=root,
        env=env,
    )
    if r.returncode != 0:
        raise SystemExit(f"bench in {root} failed ({r.returncode}):\n{r.stderr[-2000:]}")
    out: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def _order(reps: int) -> list[int]:
    """0 = A, 1 = B: A B B A A B B A …"""
    seq: list[int] = []
    for i in range(reps):
        seq += [0, 1] if i % 2 == 0 else [1, 0]
    return seq


def _summary(runs: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per stage (and ``total``, ``total_cpu``): median over runs of each run's median / p99."""
    out: dict[str, dict[str, float]] = {}
    for name in (*STAGES, "total", "total_cpu"):
        rows = [
            r["total"]
            if name == "total"
            else r["total_cpu"]
            if name == "total_cpu"
            else r["stages"].get(name)
            for r in runs
        ]
        if any(x is None for x in rows):
            continue
        med = [float(x["median_us"]) for x in rows]
        p99 = [float(x["p99_us"]) for x in rows]
        out[name] = {
            "median_us": statistics.median(med),
            "median_min_us": min(med),
            "median_max_us": max(med),
            "p99_us": statistics.median(p99),
            "p99_min_us": min(p99),
            "p99_max_us": max(p99),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    bench_args: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, bench_args = argv[:i], argv[i + 1 :]
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default=DEFAULT_BASE, help=f"revision A (default {DEFAULT_BASE})")
    ap.add_argument(
        "--rev",
        default="HEAD",
        help="revision B (default HEAD; '.' = this checkout, uncommitted changes too)",
    )
    ap.add_argument("--reps", type=int, default=5, help="processes per revision (default 5)")
    ap.add_argument("--cycles", type=int, default=10_000, help="cycles per process (default 10000)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    if a.reps < 1 or a.cycles < 1:
        ap.error("need --reps >= 1 and --cycles >= 1")
    repo = Path(_git(Path.cwd(), "rev-parse", "--show-toplevel"))
    revs = [a.base, a.rev]
    shas = [
        _git(repo, "rev-parse", "--verify", f"{r}^{{commit}}") if r != "." else "working tree"
        for r in revs
    ]
    load_before = os.getloadavg()
    runs: list[list[dict[str, Any]]] = [[], []]
    with tempfile.TemporaryDirectory(prefix="ab_cycle_") as tmp:
        roots: list[Path] = []
        added: list[Path] = []
        try:
            for k, r in enumerate(revs):
                if r == ".":
                    roots.append(repo)
                    continue
                wt = Path(tmp) / ("A" if k == 0 else "B")
                _git(repo, "worktree", "add", "--detach", str(wt), shas[k])
                added.append(wt)
                roots.append(wt)
            t0 = time.monotonic()
            for n, k in enumerate(_order(a.reps)):
                if not a.json:
                    print(f"[{n + 1}/{2 * a.reps}] {'AB'[k]} ({revs[k]})", file=sys.stderr)
                runs[k].append(_bench_once(roots[k], ["--cycles", str(a.cycles), *bench_args]))
            wall = time.monotonic() - t0
        finally:
            for wt in added:
                _git(repo, "worktree", "remove", "--force", str(wt))
    load_after = os.getloadavg()
    sa, sb = _summary(runs[0]), _summary(runs[1])
    ratio = {k: sa[k]["median_us"] / sb[k]["median_us"] for k in sa if k in sb}
    ratio_p99 = {k: sa[k]["p99_us"] / sb[k]["p99_us"] for k in sa if k in sb}
    result = {
        "A": {"rev": revs[0], "sha": shas[0], "summary": sa},
        "B": {"rev": revs[1], "sha": shas[1], "summary": sb},
        "ratio_median": ratio,  # A / B of the medians (> 1: B cheaper)
        "ratio_p99": ratio_p99,
        "reps": a.reps,
        "cycles": a.cycles,
        "bench_args": bench_args,
        "loadavg_before": load_before,
        "loadavg_after": load_after,
        "cpus": os.cpu_count(),
        "wall_s": wall,
        "bench_options": {
            k: runs[1][0][k] for k in ("rate_hz", "imu_per_cycle", "mocap_delay_ms", "inner")
        },
    }
    if a.json:
        print(json.dumps(result))
        return 0
    print(
        f"A = {revs[0]} ({shas[0][:10]}), B = {revs[1]} ({shas[1][:10]}); {a.reps} processes "
        f"each, {a.cycles} cycles per process, alternating; bench options "
        f"{result['bench_options']}"
    )
    print("median over processes of each process's median / p99 [µs] (min–max of the medians)")
    print(
        f"{'stage':<18}{'A median':>10}{'B median':>10}{'A/B':>7}{'A p99':>10}{'B p99':>10}"
        f"{'A/B':>7}   {'A range':>15} {'B range':>15}"
    )
    for k in (*STAGES, "total", "total_cpu"):
        if k not in ratio:
            continue
        x, y = sa[k], sb[k]
        print(
            f"{k:<18}{x['median_us']:>10.1f}{y['median_us']:>10.1f}{ratio[k]:>7.2f}"
            f"{x['p99_us']:>10.1f}{y['p99_us']:>10.1f}{ratio_p99[k]:>7.2f}   "
            f"{x['median_min_us']:>7.1f}–{x['median_max_us']:<7.1f} "
            f"{y['median_min_us']:>7.1f}–{y['median_max_us']:<7.1f}"
        )
    print(
        f"full cycle A/B: {ratio['total']:.2f} (wall clock), {ratio['total_cpu']:.2f} "
        f"(thread CPU time); load average before {load_before[0]:.2f} {load_before[1]:.2f} "
        f"{load_before[2]:.2f}, after {load_after[0]:.2f} {load_after[1]:.2f} "
        f"{load_after[2]:.2f}; {os.cpu_count()} CPUs; {wall:.0f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
