"""``aerograsp campaign``: a sweep of ``aerograsp sim`` missions, in parallel, resumable, with a
results table and plots.

A campaign is the product of scenarios × target speeds × FC profiles × variants (each variant one
set of bridge ``--set`` overrides, from ``--vary`` or a TOML sweep file) × seeds. Every run is an
ordinary ``aerograsp sim`` mission in its own process, with its own ephemeral ports and report
folder. Engines: a local pool of ``--workers`` runs at once (default: the machine's cores), or
Ray (``--ray auto|ADDRESS``, the ``cluster`` extra), which calls the same run function on the
cluster's workers.

The campaign folder (``--out``)::

    plan.json                   the sweep as last invoked, the code version
    runs/<run-id>/run.json      one run: its options and seed, code version, attempts, outcome
    runs/<run-id>/attempt-N/    that attempt's report folder (metrics.json, figures, run log,
                                console.log)
    campaign.json, campaign.md  per case: runs, successes, grasps, failsafes by kind, EE error at
                                grasp (median, p95), grasp time, Wilson 95 % interval
    plots/                      success rate vs target speed, EE error at grasp per case

Resuming: invoking the same campaign again skips finished runs, re-runs interrupted ones (the
campaign was stopped while they ran) and retries a crashed run once. A run that crashes the world
or the bridge, or does not finish within ``--run-timeout``, is a failure with its cause: it stays
in every count.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import dataclasses
import functools
import hashlib
import importlib
import itertools
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.app.telemetry import json_safe
from bridge.errors import ConfigError

SCENARIOS = ("line", "circle", "figure8", "random")
PROFILES = ("px4", "px4-com")
CARRIERS = ("turtlebot2", "husky")  # bridge.core.params.CARRIERS
MAX_ATTEMPTS = 2  # the first try and one retry of a crash
Z95 = 1.959963984540054  # two-sided 95 % normal quantile

RunFn = Callable[["RunSpec", str], dict[str, Any]]


# ---------------------------------------------------------------------- the plan (pure)
@dataclass(frozen=True)
class RunSpec:
    """Everything one run depends on: with the code version, it determines the run."""

    scenario: str
    speed_mps: float
    profile: str
    seed: int
    variant: tuple[tuple[str, Any], ...] = ()  # (SECTION.KEY, value) swept by --vary
    fixed_set: tuple[tuple[str, Any], ...] = ()  # (SECTION.KEY, value) for every run (--set)
    carrier: str = "turtlebot2"
    wind: bool = True
    realtime: bool = False
    max_duration_s: float = 120.0

    @property
    def case(self) -> tuple[str, float, str, str]:
        """The case this run is a sample of: everything but the seed."""
        return (self.scenario, self.speed_mps, self.profile, variant_label(self.variant))

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["variant"] = [list(kv) for kv in self.variant]
        d["fixed_set"] = [list(kv) for kv in self.fixed_set]
        return d

    @property
    def run_id(self) -> str:
        """Readable and unique: the case and seed, then a hash of every option."""
        digest = hashlib.sha256(json.dumps(self.as_dict(), sort_keys=True).encode()).hexdigest()
        var = variant_label(self.variant)
        tag = "" if var == "base" else "-" + re.sub(r"[^A-Za-z0-9.=_-]+", "_", var)[:40]
        return (
            f"{self.scenario}-{self.speed_mps:g}mps-{self.profile}{tag}-seed{self.seed}"
            f"-{digest[:8]}"
        )

    def sim_argv(self, out_dir: str) -> list[str]:
        """The ``aerograsp sim`` command line of this run."""
        argv = [
            "sim",
            "--scenario",
            self.scenario,
            "--target-speed",
            repr(self.speed_mps),
            "--profile",
            self.profile,
            "--seed",
            str(self.seed),
            "--carrier",
            self.carrier,
            "--max-duration",
            repr(self.max_duration_s),
            "--out",
            out_dir,
            "--quiet",
        ]
        for key, value in (*self.fixed_set, *self.variant):
            argv += ["--set", f"{key}={toml_value(value)}"]
        if not self.wind:
            argv.append("--no-wind")
        if self.realtime:
            argv.append("--realtime")
        return argv


def toml_value(v: Any) -> str:
    """A value as TOML (what ``--set`` parses)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return repr(v)


def variant_label(variant: Sequence[tuple[str, Any]]) -> str:
    return ",".join(f"{k}={toml_value(v)}" for k, v in variant) or "base"


@dataclass(frozen=True)
class Sweep:
    scenarios: tuple[str, ...] = ("circle", "figure8")
    speeds_mps: tuple[float, ...] = (0.3,)
    profiles: tuple[str, ...] = ("px4-com",)
    seeds: int = 20
    seed_base: int = 0
    vary: tuple[tuple[str, tuple[Any, ...]], ...] = ()  # SECTION.KEY → values (a product)
    fixed_set: tuple[tuple[str, Any], ...] = ()
    carrier: str = "turtlebot2"
    wind: bool = True
    realtime: bool = False
    max_duration_s: float = 120.0

    def validate(self) -> None:
        for s in self.scenarios:
            if s not in SCENARIOS:
                raise ConfigError(f"scenario {s!r} is not one of {SCENARIOS}")
        for p in self.profiles:
            if p not in PROFILES:
                raise ConfigError(f"profile {p!r} is not one of {PROFILES}")
        if self.carrier not in CARRIERS:
            raise ConfigError(f"carrier {self.carrier!r} is not one of {CARRIERS}")
        from bridge.core.params import CARRIERS as CARRIER_PARAMS

        vmax = CARRIER_PARAMS[self.carrier].carrier_max_speed_mps
        for v in self.speeds_mps:
            if not (math.isfinite(v) and 0.0 <= v <= vmax):
                raise ConfigError(
                    f"target speed {v} m/s outside [0, {vmax}] (the {self.carrier}'s limit; "
                    "--carrier husky goes to 1.0 m/s)"
                )
        if self.seeds < 1:
            raise ConfigError(f"seeds = {self.seeds}: a campaign needs at least one seed")
        if not (self.scenarios and self.speeds_mps and self.profiles):
            raise ConfigError("a campaign needs at least one scenario, speed and profile")
        for key, values in self.vary:
            _check_key(key)
            if not values:
                raise ConfigError(f"--vary {key}: no values")
        for key, _ in self.fixed_set:
            _check_key(key)
        if not (self.max_duration_s > 0):
            raise ConfigError(f"max duration {self.max_duration_s} s must be positive")

    def variants(self) -> list[tuple[tuple[str, Any], ...]]:
        keys = [k for k, _ in self.vary]
        return [
            tuple(zip(keys, combo, strict=True))
            for combo in itertools.product(*(v for _, v in self.vary))
        ]

    def runs(self) -> list[RunSpec]:
        """Every run, case by case (seeds innermost), in a stable order."""
        self.validate()
        out = []
        for scen, speed, prof, var in itertools.product(
            self.scenarios, self.speeds_mps, self.profiles, self.variants()
        ):
            for k in range(self.seeds):
                out.append(
                    RunSpec(
                        scen,
                        float(speed),
                        prof,
                        self.seed_base + k,
                        var,
                        self.fixed_set,
                        self.carrier,
                        self.wind,
                        self.realtime,
                        self.max_duration_s,
                    )
                )
        return out


def _check_key(key: str) -> None:
    section, dot, name = key.partition(".")
    if not (section and dot and name):
        raise ConfigError(f"override {key!r}: expected SECTION.KEY")


# ---------------------------------------------------------------------- statistics (pure)
def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (95 % by default); (0, 1) for n = 0."""
    if n <= 0:
        return (0.0, 1.0)
    if not (0 <= k <= n):
        raise ValueError(f"successes {k} outside [0, {n}]")
    p = k / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return (max(0.0, centre - half), min(1.0, centre + half))


def _quantile(xs: Sequence[float], q: float) -> float | None:
    """Linear-interpolated quantile (numpy's default method); None for no data."""
    if not xs:
        return None
    s = sorted(xs)
    pos = q * (len(s) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def mission_success(metrics: Mapping[str, Any]) -> bool:
    """A whole mission: grasped, then landed and disarmed with the cylinder (DONE) and nothing
    after the grasp overwrote the outcome (a failsafe does)."""
    phases = metrics.get("phases") or []
    return (
        metrics.get("outcome") == "grasped"
        and bool(metrics.get("grasped"))
        and bool(phases)
        and phases[-1].get("phase") == "done"
    )


def summarize_case(records: Sequence[Mapping[str, Any]], planned: int) -> dict[str, Any]:
    """One case's row from its finished runs' records (``run.json`` content)."""
    done = [r for r in records if r.get("status") in ("ok", "failed")]
    ok = [r for r in done if r["status"] == "ok" and r.get("metrics") is not None]
    metrics = [r["metrics"] for r in ok]
    successes = sum(1 for m in metrics if mission_success(m))
    grasps = sum(1 for m in metrics if m.get("grasped"))
    failsafes: Counter[str] = Counter()
    for m in metrics:
        for kind in sorted({str(f.get("failsafe")) for f in m.get("failsafes") or []}):
            failsafes[kind] += 1  # runs in which this failsafe fired
    outcomes: Counter[str] = Counter()
    for r in done:
        if r["status"] == "ok" and r.get("metrics") is not None:
            m = r["metrics"]
            outcomes[
                "success" if mission_success(m) else str(m.get("outcome") or "incomplete")
            ] += 1
        else:
            outcomes[f"crashed: {r.get('cause') or 'unknown'}"] += 1
    ee = [
        float(m["ee_error_at_grasp_m"]) for m in metrics if m.get("ee_error_at_grasp_m") is not None
    ]
    tg = [float(m["grasp_time_s"]) for m in metrics if m.get("grasp_time_s") is not None]
    n = len(done)
    lo, hi = wilson_interval(successes, n)
    return {
        "planned": planned,
        "runs": n,
        "successes": successes,
        "success_rate": successes / n if n else None,
        "success_ci95": [lo, hi] if n else None,
        "grasps": grasps,
        "crashes": n - len(ok),
        "retried": sum(
            1 for r in done if any(a.get("status") == "crashed" for a in r.get("attempts", [])[:-1])
        ),
        "interrupted": sum(
            1 for r in done for a in r.get("attempts", []) if a.get("status") == "interrupted"
        ),
        "failsafes": dict(sorted(failsafes.items())),
        "outcomes": dict(sorted(outcomes.items())),
        "ee_error_at_grasp_m": {
            "median": _quantile(ee, 0.5),
            "p95": _quantile(ee, 0.95),
            "n": len(ee),
        },
        "grasp_time_s": {"median": _quantile(tg, 0.5), "p95": _quantile(tg, 0.95), "n": len(tg)},
        "ee_errors_m": ee,
        "seeds": sorted(int(r["spec"]["seed"]) for r in done),
    }


def summarize(
    plan: Sequence[RunSpec], records: Mapping[str, Mapping[str, Any]]
) -> list[dict[str, Any]]:
    """Per case of the plan (in plan order): the case's keys and :func:`summarize_case`."""
    cases: dict[tuple[str, float, str, str], list[RunSpec]] = {}
    for spec in plan:
        cases.setdefault(spec.case, []).append(spec)
    rows = []
    for (scen, speed, prof, var), specs in cases.items():
        recs = [records[s.run_id] for s in specs if s.run_id in records]
        row = {"scenario": scen, "speed_mps": speed, "profile": prof, "variant": var}
        row.update(summarize_case(recs, len(specs)))
        rows.append(row)
    return rows


def _fmt(x: float | None, scale: float = 1.0, nd: int = 1) -> str:
    return "–" if x is None else f"{x * scale:.{nd}f}"


def markdown(rows: Sequence[Mapping[str, Any]], header: Mapping[str, Any]) -> str:
    lines = [
        "# Campaign results",
        "",
        f"Code: {header.get('code', {}).get('describe')} (source {str(header.get('code', {}).get('source_sha256'))[:12]}); "
        f"carrier {header.get('carrier')}; wind {'on' if header.get('wind') else 'off'}; "
        f"clock {'real time' if header.get('realtime') else 'lockstep'}.",
        "",
        "A success is a whole mission: take-off to landed and disarmed with the cylinder. A crashed "
        "run (world or bridge died, or timed out) counts as a failure.",
        "",
        "## Per case",
        "",
        "| scenario | speed [m/s] | profile | variant | runs | successes | rate [95 % CI] | grasps "
        "| EE error at grasp median / p95 [mm] | grasp time median / p95 [s] | failsafes (runs) "
        "| crashes (retried) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ci = r["success_ci95"]
        rate = (
            "–"
            if r["success_rate"] is None
            else f"{100 * r['success_rate']:.0f} % [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"
        )
        fs = ", ".join(f"{k} {v}" for k, v in r["failsafes"].items()) or "–"
        ee, tg = r["ee_error_at_grasp_m"], r["grasp_time_s"]
        runs = f"{r['runs']}" + ("" if r["runs"] == r["planned"] else f" of {r['planned']}")
        lines.append(
            f"| {r['scenario']} | {r['speed_mps']:g} | {r['profile']} | {r['variant']} | {runs} "
            f"| {r['successes']} | {rate} | {r['grasps']} | {_fmt(ee['median'], 1e3)} / {_fmt(ee['p95'], 1e3)} "
            f"| {_fmt(tg['median'])} / {_fmt(tg['p95'])} | {fs} | {r['crashes']} ({r['retried']}) |"
        )
    lines += [
        "",
        "## Outcomes",
        "",
        "| scenario | speed [m/s] | profile | variant | outcomes |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        oc = "; ".join(f"{k}: {v}" for k, v in r["outcomes"].items()) or "–"
        lines.append(
            f"| {r['scenario']} | {r['speed_mps']:g} | {r['profile']} | {r['variant']} | {oc} |"
        )
    # the envelope: success per scenario (rows) and speed (columns), per profile and variant
    groups = sorted({(r["profile"], r["variant"]) for r in rows})
    for prof, var in groups:
        sub = [r for r in rows if r["profile"] == prof and r["variant"] == var]
        speeds = sorted({r["speed_mps"] for r in sub})
        scens = list(dict.fromkeys(r["scenario"] for r in sub))
        lines += [
            "",
            f"## Whole-mission successes: profile {prof}, variant {var}",
            "",
            "| target speed | " + " | ".join(scens) + " |",
            "|---|" + "---|" * len(scens),
        ]
        for v in speeds:
            cells = []
            for s in scens:
                hit = [x for x in sub if x["scenario"] == s and x["speed_mps"] == v]
                cells.append(
                    f"{hit[0]['successes']}/{hit[0]['runs']}" if hit and hit[0]["runs"] else "–"
                )
            lines.append(f"| {v:g} m/s | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------- code version
_SOURCE_DIRS = ("bridge", "drivers", "sim")


def source_root() -> Path:
    """The tree this code is imported from (the directory holding ``bridge/``)."""
    return Path(__file__).resolve().parents[2]


def code_version() -> dict[str, Any]:
    """Package version, ``git describe`` of the tree (if it is a checkout) and a SHA-256 over the
    source files, so that a run records exactly what it ran, uncommitted edits included (read
    afresh each time, ~0.1 s: the tree may be edited while a campaign runs)."""
    from bridge import __version__

    root = source_root()
    h = hashlib.sha256()
    for d in _SOURCE_DIRS:
        for f in sorted((root / d).rglob("*")):
            if (
                f.is_file()
                and f.suffix in (".py", ".xml", ".urdf", ".json", ".toml")
                and "__pycache__" not in f.parts
            ):
                h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    describe = None
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        r = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--tags"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        )
        if r.returncode == 0:
            describe = r.stdout.strip()
    return {"package": __version__, "describe": describe, "source_sha256": h.hexdigest()}


# ---------------------------------------------------------------------- the run function
_live: set[subprocess.Popen[bytes]] = set()
_live_lock = threading.Lock()


def _pythonpath() -> str:
    """This source tree first, so that child processes run the code the campaign recorded."""
    rest = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    return os.pathsep.join([str(source_root()), *rest])


def _cause_from(console: str, rc: int | None) -> str | None:
    """Why a mission process did not give a usable result, from its output (None: it did)."""
    m = re.search(r"aerograsp world exited with code (-?\d+)", console)
    if m:
        return f"world crashed (exit {m.group(1)})"
    if rc is None:
        return None
    if rc < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-rc).name}"
        return f"killed by signal {-rc}"
    if rc not in (0, 1):
        last = [ln for ln in console.strip().splitlines() if ln.strip()]
        tail = last[-1] if last else ""
        return f"exit {rc}: {tail[:300]}"
    return None


def run_sim(spec: RunSpec, out_dir: str, timeout_s: float = 900.0) -> dict[str, Any]:
    """One run: ``aerograsp sim`` for ``spec`` as a child process writing its report to
    ``out_dir``. Returns the run's result: ``status`` "ok" (the mission produced its report;
    ``metrics`` holds metrics.json) or "crashed" with a ``cause``, and the wall time, host, load
    and code version. Never raises for a failed mission."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=_pythonpath())
    cmd = [sys.executable, "-m", "bridge.cli", *spec.sim_argv(str(out))]
    code = code_version()  # what the child imports as it starts
    t0 = time.monotonic()
    rc: int | None = None
    cause: str | None = None
    with open(out / "console.log", "wb") as log:
        proc = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
        with _live_lock:
            _live.add(proc)
        try:
            rc = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            cause = f"timeout: no end after {timeout_s:.0f} s wall"
            _stop_group(proc)
        finally:
            with _live_lock:
                _live.discard(proc)
    console = (out / "console.log").read_text(errors="replace")
    cause = cause or _cause_from(console, rc)
    metrics = None
    mpath = out / "metrics.json"
    if mpath.exists():
        try:
            metrics = json.loads(mpath.read_text())
        except json.JSONDecodeError as e:
            cause = cause or f"unreadable metrics.json: {e}"
    elif cause is None:
        last = [ln for ln in console.strip().splitlines() if ln.strip()]
        cause = f"exit {rc} without a report" + (f": {last[-1][:300]}" if last else "")
    return {
        "status": "crashed" if cause else "ok",
        "cause": cause,
        "rc": rc,
        "wall_s": time.monotonic() - t0,
        "metrics": metrics if not cause else None,
        "report_dir": str(out),
        "host": socket.gethostname(),
        "loadavg": list(os.getloadavg()),
        "code": code,
        "command": ["aerograsp", *spec.sim_argv(str(out))],
    }


def _stop_group(proc: subprocess.Popen[bytes]) -> None:
    """Stop a mission and its world (its own process group): SIGINT, then SIGKILL."""
    for sig, wait in ((signal.SIGINT, 10.0), (signal.SIGKILL, 5.0)):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=wait)
            return


def stop_live_runs() -> None:
    with _live_lock:
        procs = list(_live)
    for p in procs:
        _stop_group(p)


def _run_guarded(fn: RunFn, spec: RunSpec, out_dir: str) -> dict[str, Any]:
    """The run function, with its own exceptions turned into a crash with their cause."""
    t0 = time.monotonic()
    try:
        res = dict(fn(spec, out_dir))
    except Exception as e:  # a crash of the run function is a result, not a campaign crash
        res = {"status": "crashed", "cause": f"run function raised {e!r}", "metrics": None}
    res.setdefault("wall_s", time.monotonic() - t0)
    res.setdefault("report_dir", out_dir)
    return res


# ---------------------------------------------------------------------- engines
class LocalEngine:
    """Up to ``workers`` runs at once; each run is its own process (the run function starts it),
    so a thread per slot only waits for it."""

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise ConfigError(f"--workers {workers}: need at least 1")
        self.workers = workers
        self._pool = cf.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="campaign")
        self._futs: dict[cf.Future[dict[str, Any]], Any] = {}

    def submit(
        self, fn: RunFn, spec: RunSpec, out_dir: str, tag: Any, on_start: Callable[[Any], None]
    ) -> None:
        def job() -> dict[str, Any]:
            on_start(tag)
            return _run_guarded(fn, spec, out_dir)

        self._futs[self._pool.submit(job)] = tag

    def pending(self) -> int:
        return len(self._futs)

    def next_done(self) -> tuple[Any, dict[str, Any]]:
        done, _ = cf.wait(list(self._futs), return_when=cf.FIRST_COMPLETED)
        f = next(iter(done))
        tag = self._futs.pop(f)
        return tag, f.result()

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


class RayEngine:
    """The same run function as Ray tasks (Ray schedules them over the cluster's CPUs). Ray's own
    task retries are off: the campaign retries a crash once and counts it."""

    def __init__(self, address: str, cpus_per_run: float = 1.0) -> None:
        try:
            import ray
        except ImportError as e:
            raise ConfigError(
                "--ray needs Ray: pip install 'aerograsp[cluster]' (or pip install ray)"
            ) from e
        self._ray = ray
        if not ray.is_initialized():
            if address == "local":
                # a one-machine Ray on loopback, its workers importing this same source tree
                ray.init(
                    _node_ip_address="127.0.0.1",
                    include_dashboard=False,
                    log_to_driver=False,
                    runtime_env={"env_vars": {"PYTHONPATH": _pythonpath()}},
                )
            else:
                ray.init(address=address, include_dashboard=False, log_to_driver=False)
        self._remote = ray.remote(num_cpus=cpus_per_run, max_retries=0)(_run_guarded)
        self._refs: dict[Any, Any] = {}

    def submit(
        self, fn: RunFn, spec: RunSpec, out_dir: str, tag: Any, on_start: Callable[[Any], None]
    ) -> None:
        # Ray starts the task somewhere on the cluster: "running" means handed to Ray
        on_start(tag)
        self._refs[self._remote.remote(fn, spec, out_dir)] = tag

    def pending(self) -> int:
        return len(self._refs)

    def next_done(self) -> tuple[Any, dict[str, Any]]:
        ready, _ = self._ray.wait(list(self._refs), num_returns=1)
        ref = ready[0]
        tag = self._refs.pop(ref)
        try:
            res = self._ray.get(ref)
        except Exception as e:  # the worker died under the run: a crash with its cause
            res = {
                "status": "crashed",
                "cause": f"ray task failed: {type(e).__name__}: {e}"[:400],
                "metrics": None,
            }
        return tag, res

    def close(self) -> None:
        for ref in self._refs:
            with contextlib.suppress(Exception):
                self._ray.cancel(ref, force=True)


# ---------------------------------------------------------------------- the campaign folder
def _write_json(path: Path, obj: Any) -> None:
    """Atomic: a reader (or a resumed campaign) never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(json_safe(obj), indent=2, default=str))
    os.replace(tmp, path)


def load_records(out: Path) -> dict[str, dict[str, Any]]:
    recs = {}
    for f in sorted((out / "runs").glob("*/run.json")):
        with contextlib.suppress(json.JSONDecodeError, OSError):
            recs[f.parent.name] = json.loads(f.read_text())
    return recs


def _todo(spec: RunSpec, rec: Mapping[str, Any] | None) -> bool:
    """Does this run still need an attempt? Finished (ok, or failed after its retry): no."""
    if rec is None:
        return True
    st = rec.get("status")
    if st in ("ok", "failed"):
        return False
    crashes = sum(1 for a in rec.get("attempts", []) if a.get("status") == "crashed")
    return crashes < MAX_ATTEMPTS  # "running" (interrupted) or "crashed" with a retry left


@dataclass
class Progress:
    total: int
    already: int
    failures: int = 0
    done_now: int = 0
    t0: float = field(default_factory=time.monotonic)
    stream: Any = None

    def line(self, spec: RunSpec, res: Mapping[str, Any], final: str) -> str:
        self.done_now += 1
        done = self.already + self.done_now
        el = time.monotonic() - self.t0
        left = self.total - done
        eta = el / self.done_now * left if self.done_now else math.nan
        m = res.get("metrics") or {}
        what = (
            ("success" if mission_success(m) else str(m.get("outcome")))
            if res.get("status") == "ok"
            else f"{final}: {res.get('cause')}"
        )
        return (
            f"[{done}/{self.total}] {spec.scenario} {spec.speed_mps:g} m/s {spec.profile} "
            f"{variant_label(spec.variant)} seed {spec.seed}: {what} ({res.get('wall_s', 0):.0f} s)"
            f" | failures so far {self.failures} | ETA {_hms(eta)}"
        )


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    s = round(seconds)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def run_campaign(
    sweep: Sweep,
    out: Path,
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    run_fn: RunFn | None = None,
    run_timeout_s: float = 900.0,
    plots: bool = True,
    echo: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run (or resume) a campaign into ``out``; returns the content of ``campaign.json``."""
    plan = sweep.runs()
    out.mkdir(parents=True, exist_ok=True)
    code = code_version()
    fn: RunFn = run_fn if run_fn is not None else _default_run_fn(run_timeout_s)
    n_workers = workers or default_workers()
    header = {
        "sweep": _sweep_dict(sweep),
        "code": code,
        "carrier": sweep.carrier,
        "wind": sweep.wind,
        "realtime": sweep.realtime,
        "engine": f"ray {ray_address}" if ray_address else f"local, {n_workers} workers",
        "run_function": _fn_name(fn),
        "runs_planned": len(plan),
    }
    _write_json(out / "plan.json", {**header, "run_ids": [s.run_id for s in plan]})
    records = load_records(out)
    todo = [s for s in plan if _todo(s, records.get(s.run_id))]
    stale = [
        s.run_id
        for s in plan
        if s.run_id in records
        and not _todo(s, records[s.run_id])
        and (records[s.run_id].get("code") or {}).get("source_sha256") != code["source_sha256"]
    ]
    finished = len(plan) - len(todo)
    echo(
        f"campaign {out}: {len(plan)} runs in {len({s.case for s in plan})} cases; "
        f"{finished} finished before, {len(todo)} to run"
    )
    if stale:
        echo(f"note: {len(stale)} finished runs were made with other code (source hash differs)")
    prog = Progress(total=len(plan), already=finished)
    prog.failures = sum(
        1
        for s in plan
        if s.run_id in records
        and not _todo(s, records[s.run_id])
        and records[s.run_id].get("status") == "failed"
    )
    if todo:
        ledger = _Ledger(out, records)
        engine: LocalEngine | RayEngine = (
            RayEngine(ray_address) if ray_address else LocalEngine(n_workers)
        )
        try:
            for spec in todo:
                engine.submit(fn, spec, ledger.queue(spec), spec, ledger.started)
            while engine.pending():
                spec, res = engine.next_done()
                final = ledger.finished(spec, res)
                if final == "failed":
                    prog.failures += 1
                if final == "crashed":
                    echo(f"retrying {spec.run_id} once: {res.get('cause')}")
                    engine.submit(fn, spec, ledger.queue(spec), spec, ledger.started)
                    continue
                echo(prog.line(spec, res, final))
        except BaseException:
            stop_live_runs()
            engine.close()
            raise
        engine.close()
    result = write_results(out, plan, header, plots=plots)
    echo(f"results: {out / 'campaign.md'}")
    return result


class _Ledger:
    """The runs' records (``runs/<id>/run.json``), the campaign's only writer of them. An attempt
    is recorded when it starts (a run waiting in the queue has none): one left "running" by a
    campaign that was stopped is "interrupted" next time, which is not a crash."""

    def __init__(self, out: Path, records: dict[str, dict[str, Any]]) -> None:
        self.out = out
        self.records = records
        self._lock = threading.Lock()
        self._queued: dict[str, str] = {}

    def _write(self, rid: str) -> None:
        _write_json(self.out / "runs" / rid / "run.json", self.records[rid])

    def queue(self, spec: RunSpec) -> str:
        """The next attempt's report folder."""
        with self._lock:
            rid = spec.run_id
            rec = self.records.setdefault(rid, {"run_id": rid, "attempts": []})
            rec["spec"] = spec.as_dict()
            for a in rec["attempts"]:
                if a.get("status") == "running":
                    a["status"] = "interrupted"
            n = len(rec["attempts"]) + 1
            d = str(self.out / "runs" / rid / f"attempt-{n}")
            self._queued[rid] = d
            return d

    def started(self, spec: RunSpec) -> None:
        with self._lock:
            rid = spec.run_id
            rec = self.records[rid]
            d = self._queued.pop(rid)
            rec["attempts"].append(
                {
                    "n": len(rec["attempts"]) + 1,
                    "status": "running",
                    "started": time.time(),
                    "dir": d,
                }
            )
            rec["status"] = "running"
            rec["code"] = code_version()
            self._write(rid)

    def finished(self, spec: RunSpec, res: Mapping[str, Any]) -> str:
        """Record a result; returns the run's state: "ok", "crashed" (retry it) or "failed"."""
        with self._lock:
            rid = spec.run_id
            rec = self.records[rid]
            if rid in self._queued:  # an engine that never said it started (a lost task)
                self._queued.pop(rid)
                rec["attempts"].append({"n": len(rec["attempts"]) + 1, "status": "running"})
            rec["attempts"][-1].update(
                status=res.get("status", "crashed"),
                cause=res.get("cause"),
                wall_s=res.get("wall_s"),
                host=res.get("host"),
                loadavg=res.get("loadavg"),
                ended=time.time(),
            )
            if res.get("code"):
                rec["code"] = res["code"]  # what the worker ran (a cluster node may differ)
            if res.get("status") == "ok":
                final = "ok"
            else:
                crashes = sum(1 for a in rec["attempts"] if a.get("status") == "crashed")
                final = "failed" if crashes >= MAX_ATTEMPTS else "crashed"
            rec.update(
                status=final,
                cause=res.get("cause") if final != "ok" else None,
                metrics=res.get("metrics") if final == "ok" else None,
                report_dir=res.get("report_dir"),
            )
            self._write(rid)
            return final


def write_results(
    out: Path, plan: Sequence[RunSpec], header: Mapping[str, Any], plots: bool = True
) -> dict[str, Any]:
    records = load_records(out)
    rows = summarize(plan, records)
    crashes = [
        {"run_id": rid, "cause": r.get("cause"), "attempts": len(r.get("attempts", []))}
        for rid, r in records.items()
        if rid in {s.run_id for s in plan} and r.get("status") == "failed"
    ]
    result = {
        **header,
        "runs_finished": sum(r["runs"] for r in rows),
        "cases": rows,
        "failed_runs": crashes,
        "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    _write_json(out / "campaign.json", result)
    (out / "campaign.md").write_text(markdown(rows, header))
    if plots:
        plot_results(rows, out / "plots")
    return result


def plot_results(rows: Sequence[Mapping[str, Any]], out: Path) -> list[Path]:
    """Success rate vs target speed per scenario (Wilson 95 % bars), EE error at grasp per case."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    files = []
    fig, ax = plt.subplots(figsize=(7, 4.5))
    lines = sorted({(r["scenario"], r["profile"], r["variant"]) for r in rows})
    for scen, prof, var in lines:
        sub = sorted(
            (
                r
                for r in rows
                if (r["scenario"], r["profile"], r["variant"]) == (scen, prof, var) and r["runs"]
            ),
            key=lambda r: r["speed_mps"],
        )
        if not sub:
            continue
        x = [r["speed_mps"] for r in sub]
        y = [r["success_rate"] for r in sub]
        lo = [r["success_rate"] - r["success_ci95"][0] for r in sub]
        hi = [r["success_ci95"][1] - r["success_rate"] for r in sub]
        label = scen + ("" if len({(p, v) for _, p, v in lines}) == 1 else f" ({prof}, {var})")
        ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=4, label=label)
    ax.set_xlabel("target speed (nominal) [m/s]")
    ax.set_ylabel("whole-mission success rate")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("Success rate vs target speed (Wilson 95 % intervals)")
    files.append(out / "success_vs_speed.png")
    fig.tight_layout()
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(rows) + 2), 4.5))
    data = [[1e3 * e for e in r["ee_errors_m"]] for r in rows]
    labels = [
        f"{r['scenario']}\n{r['speed_mps']:g} m/s\n{r['profile']}"
        + ("" if r["variant"] == "base" else f"\n{r['variant'][:20]}")
        for r in rows
    ]
    pos = list(range(1, len(rows) + 1))
    nonempty = [(p, d) for p, d in zip(pos, data, strict=True) if d]
    if nonempty:
        ax.boxplot([d for _, d in nonempty], positions=[p for p, _ in nonempty], widths=0.5)
        for p, d in nonempty:
            ax.plot([p] * len(d), d, "k.", alpha=0.5)
    ax.set_xticks(pos, labels, fontsize=7)
    ax.set_xlim(0.5, len(rows) + 0.5)
    ax.set_ylabel("EE error at grasp [mm]")
    ax.set_title("End-effector error at grasp, per case")
    ax.grid(alpha=0.3, axis="y")
    files.append(out / "ee_error.png")
    fig.tight_layout()
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _default_run_fn(timeout_s: float) -> RunFn:
    return functools.partial(run_sim, timeout_s=timeout_s)  # picklable, for Ray


def _fn_name(fn: Any) -> str:
    f = getattr(fn, "func", fn)
    return f"{getattr(f, '__module__', '?')}.{getattr(f, '__qualname__', repr(f))}"


def _sweep_dict(s: Sweep) -> dict[str, Any]:
    d = dataclasses.asdict(s)
    d["vary"] = {k: list(v) for k, v in s.vary}
    d["fixed_set"] = {k: v for k, v in s.fixed_set}
    return d


# ---------------------------------------------------------------------- CLI
def _csv(text: str, conv: Callable[[str], Any] = str) -> tuple[Any, ...]:
    return tuple(conv(x.strip()) for x in text.split(",") if x.strip())


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word: a string


def _parse_set(items: Iterable[str]) -> tuple[tuple[str, Any], ...]:
    out = []
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        _check_key(key.strip())
        out.append((key.strip(), _parse_value(value.strip())))
    return tuple(out)


def _parse_vary(items: Iterable[str]) -> tuple[tuple[str, tuple[Any, ...]], ...]:
    out = []
    for item in items:
        key, sep, values = item.partition("=")
        if not sep:
            raise ConfigError(f"--vary {item!r}: expected SECTION.KEY=V1,V2,...")
        _check_key(key.strip())
        out.append((key.strip(), tuple(_parse_value(v.strip()) for v in values.split(","))))
    return tuple(out)


def sweep_from_toml(path: Path) -> dict[str, Any]:
    """A sweep file: the same names as the flags (``scenarios``, ``speeds``, ``profiles``,
    ``seeds``, ``seed_base``, ``carrier``, ``wind``, ``realtime``, ``max_duration``), ``[set]``
    (SECTION.KEY = value for every run) and ``[vary]`` (SECTION.KEY = [values], a product)."""
    try:
        d = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"sweep file {path}: {e}") from e
    known = {
        "scenarios",
        "speeds",
        "profiles",
        "seeds",
        "seed_base",
        "carrier",
        "wind",
        "realtime",
        "max_duration",
        "set",
        "vary",
    }
    unknown = set(d) - known
    if unknown:
        raise ConfigError(
            f"sweep file {path}: unknown keys {sorted(unknown)} (known: {sorted(known)})"
        )
    out: dict[str, Any] = {}
    for k in ("scenarios", "profiles"):
        if k in d:
            out[k] = tuple(str(x) for x in d[k])
    if "speeds" in d:
        out["speeds_mps"] = tuple(float(x) for x in d["speeds"])
    for k in ("seeds", "seed_base"):
        if k in d:
            out[k] = int(d[k])
    for k in ("carrier",):
        if k in d:
            out[k] = str(d[k])
    for k in ("wind", "realtime"):
        if k in d:
            out[k] = bool(d[k])
    if "max_duration" in d:
        out["max_duration_s"] = float(d["max_duration"])
    if "set" in d:
        out["fixed_set"] = tuple(sorted((str(k), v) for k, v in _flatten(d["set"]).items()))
    if "vary" in d:
        out["vary"] = tuple(
            (str(k), tuple(v if isinstance(v, list) else [v]))
            for k, v in _flatten(d["vary"]).items()
        )
    return out


def _flatten(table: Mapping[str, Any]) -> dict[str, Any]:
    """``{"control": {"k": 1}}`` or ``{"control.k": 1}`` → ``{"control.k": 1}``."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        if isinstance(v, dict):
            for k2, v2 in v.items():
                out[f"{k}.{k2}"] = v2
        else:
            out[k] = v
    return out


def _load_run_fn(spec: str) -> RunFn:
    mod, _, name = spec.partition(":")
    if not name:
        raise ConfigError(f"--run-fn {spec!r}: expected MODULE:FUNCTION")
    fn = getattr(importlib.import_module(mod), name, None)
    if not callable(fn):
        raise ConfigError(f"--run-fn {spec!r}: no such function")
    return fn  # type: ignore[no-any-return]


def build_sweep(a: argparse.Namespace) -> Sweep:
    kw: dict[str, Any] = sweep_from_toml(Path(a.sweep)) if a.sweep else {}
    if a.scenarios is not None:
        kw["scenarios"] = _csv(a.scenarios)
    if a.speeds is not None:
        kw["speeds_mps"] = _csv(a.speeds, float)
    if a.profiles is not None:
        kw["profiles"] = _csv(a.profiles)
    if a.seeds is not None:
        kw["seeds"] = a.seeds
    if a.seed_base is not None:
        kw["seed_base"] = a.seed_base
    if a.carrier is not None:
        kw["carrier"] = a.carrier
    if a.no_wind:
        kw["wind"] = False
    if a.realtime:
        kw["realtime"] = True
    if a.max_duration is not None:
        kw["max_duration_s"] = a.max_duration
    if a.set:
        kw["fixed_set"] = tuple(dict((*kw.get("fixed_set", ()), *_parse_set(a.set))).items())
    if a.vary:
        kw["vary"] = tuple(dict((*kw.get("vary", ()), *_parse_vary(a.vary))).items())
    s = Sweep(**kw)
    s.validate()
    return s


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="aerograsp campaign",
        description="Sweep aerograsp sim missions over scenarios × target speeds × FC profiles × "
        "variants × seeds, in parallel (local processes or Ray); resumable; writes campaign.json, "
        "campaign.md and plots.",
    )
    ap.add_argument(
        "--sweep", default=None, metavar="FILE.toml", help="sweep file (flags override it)"
    )
    ap.add_argument(
        "--scenarios", default=None, help="e.g. circle,figure8 (default circle,figure8)"
    )
    ap.add_argument(
        "--speeds", default=None, help="target speeds [m/s], e.g. 0.3,0.7 (default 0.3)"
    )
    ap.add_argument(
        "--profiles", default=None, help="FC profiles, e.g. px4-com,px4 (default px4-com)"
    )
    ap.add_argument("--seeds", type=int, default=None, help="seeds per case (default 20)")
    ap.add_argument("--seed-base", type=int, default=None, help="first seed (default 0)")
    ap.add_argument(
        "--carrier", choices=CARRIERS, default=None, help="target carrier (default turtlebot2)"
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="bridge config override for every run (TOML value), as aerograsp sim --set",
    )
    ap.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="SECTION.KEY=V1,V2",
        help="sweep a bridge config value (repeatable: the product of all)",
    )
    ap.add_argument("--no-wind", action="store_true", help="no seeded gusts")
    ap.add_argument(
        "--realtime", action="store_true", help="world on the wall clock (default lockstep)"
    )
    ap.add_argument(
        "--max-duration", type=float, default=None, help="[s] per mission (default 120)"
    )
    ap.add_argument(
        "--workers",
        type=int,
        default=None,
        help=f"local runs at once (default: cores, {default_workers()} here)",
    )
    ap.add_argument(
        "--ray",
        default=None,
        metavar="auto|ADDRESS|local",
        help="run on a Ray cluster instead (local: start one here)",
    )
    ap.add_argument(
        "--run-timeout",
        type=float,
        default=900.0,
        help="[s] wall time before a run counts as hung (default 900)",
    )
    ap.add_argument(
        "--out",
        default="campaign",
        help="campaign folder (default ./campaign); re-use it to resume",
    )
    ap.add_argument("--no-plots", action="store_true", help="write metrics only, no figures")
    ap.add_argument("--dry-run", action="store_true", help="list the runs and what is left to do")
    ap.add_argument("--run-fn", default=None, help=argparse.SUPPRESS)  # MODULE:FUNCTION (tests)
    a = ap.parse_args(argv)

    def _on_term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt  # stop the runs in flight, keep the records: resumable

    signal.signal(signal.SIGTERM, _on_term)
    try:
        sweep = build_sweep(a)
        out = Path(a.out)
        if a.dry_run:
            recs = load_records(out)
            for s in sweep.runs():
                state = "to run" if _todo(s, recs.get(s.run_id)) else recs[s.run_id]["status"]
                print(f"{s.run_id}: {state}")
            return 0
        fn = _load_run_fn(a.run_fn) if a.run_fn else None
        res = run_campaign(
            sweep,
            out,
            workers=a.workers,
            ray_address=a.ray,
            run_fn=fn,
            run_timeout_s=a.run_timeout,
            plots=not a.no_plots,
            echo=lambda s: print(s, flush=True),
        )
    except ConfigError as e:
        print(f"aerograsp campaign: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("aerograsp campaign: interrupted; run it again to resume", file=sys.stderr)
        return 130
    print(markdown(res["cases"], res).split("## Outcomes")[0].rstrip())
    return 0 if not res["failed_runs"] else 1
