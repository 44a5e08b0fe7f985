"""``aerograsp sim``: the SITL world and the bridge against it, over the real transports.

The world runs in its own process (``aerograsp world``: JSBSim vehicle, PX4-like FC on MAVLink/UDP,
Dynamixel chain on a pty, OptiTrack emulator on Zenoh, the target robot); the bridge runs here with
the same service and drivers it uses on hardware, configured from the endpoints the world prints.
Nothing but MAVLink datagrams, serial bytes and Zenoh samples passes between them.

``aerograsp sim`` flies the grasp mission on a moving target and writes a report folder
(``metrics.json``, ``metrics.md``, PNG figures, the run log). ``aerograsp sim --experiment
hover-swing`` runs the paper's experiment A for both FC profiles and writes Table III and Fig. 7.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import os
import queue
import resource
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from bridge.app import config as cfgmod
from bridge.app import report
from bridge.app.cli_types import nonneg_float, nonneg_int, positive_float, positive_int
from bridge.app.config import Config
from bridge.app.control_stack import ControlStack
from bridge.app.mission import MissionParams
from bridge.app.service import Service, build_drivers, live_view, open_zenoh_session
from bridge.app.telemetry import RunLog, json_safe
from bridge.clock import Clock, MonotonicClock
from bridge.errors import AerograspError, ConfigError

log = logging.getLogger("aerograsp.sim")

# The SITL FC's named gain sets (sim.fc.params.GAIN_SETS; the world checks the name).
FC_GAIN_SETS = ("tuned", "px4-default")


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class WorldProcess:
    """``aerograsp world`` as a child process; :attr:`endpoints` from its JSON line."""

    def __init__(self, args: list[str], echo: bool = False, timeout_s: float = 60.0) -> None:
        self.cmd = [sys.executable, "-m", "bridge.cli", "world", *args]
        self.echo = echo
        self.timeout_s = timeout_s
        self.proc: subprocess.Popen[str] | None = None
        self.endpoints: dict[str, Any] = {}
        self.lines: list[str] = []
        self._q: queue.Queue[str | None] = queue.Queue()

    def _pump(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            self._q.put(line)
        self._q.put(None)

    def __enter__(self) -> WorldProcess:
        env = dict(os.environ, JSBSIM_DEBUG="0", PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            self.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
        )
        threading.Thread(target=self._pump, daemon=True, name="world-stdout").start()
        t_end = time.monotonic() + self.timeout_s
        while time.monotonic() < t_end:
            try:
                line = self._q.get(timeout=0.5)
            except queue.Empty:
                continue
            if line is None:
                raise RuntimeError(
                    "world exited before printing its endpoints:\n" + "".join(self.lines[-30:])
                )
            self.lines.append(line)
            if self.echo:
                print(f"[world] {line}", end="")
            s = line.strip()
            if s.startswith("{"):
                with contextlib.suppress(json.JSONDecodeError):
                    ep = json.loads(s)
                    if isinstance(ep, dict) and "mavlink" in ep:
                        self.endpoints = ep
                        threading.Thread(target=self._drain, daemon=True).start()
                        return self
        self.__exit__(None, None, None)
        raise RuntimeError(
            "world did not print its endpoints in time:\n" + "".join(self.lines[-30:])
        )

    def _drain(self) -> None:
        while True:
            line = self._q.get()
            if line is None:
                return
            self.lines.append(line)
            if self.echo:
                print(f"[world] {line}", end="")

    def wait_for_stop_line(self, timeout_s: float = 2.0) -> None:
        """Wait (briefly) for the world's last lines, its end state: they come after SIGINT,
        through the reader thread."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if any(ln.startswith("world: stopped at") for ln in self.lines):
                return
            time.sleep(0.02)

    def save_output(self, path: Path) -> None:
        """The world's console output so far (its summary, grasp attempts, end state)."""
        path.write_text("".join(self.lines), encoding="utf-8")

    def __exit__(self, *exc: object) -> None:
        if self.proc is None:
            return
        rc = self.proc.poll()
        if rc is not None and rc != 0:
            # the world died under the bridge: say how, or the bridge's errors make no sense
            time.sleep(0.2)  # let the reader thread collect the last lines
            tail = "".join(self.lines[-40:])
            print(
                f"aerograsp world exited with code {rc}; its last lines:\n{tail}", file=sys.stderr
            )
        if rc is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)


@dataclasses.dataclass(frozen=True)
class RunSigning:
    """A run's MAVLink signing: the world's flags and the bridge's key file (None: unsigned)."""

    world_args: list[str]
    bridge_key_file: str | None


@contextlib.contextmanager
def run_signing(signed: bool = True) -> Iterator[RunSigning]:
    """A fresh MAVLink 2 signing key for one run, removed afterwards.

    As on a provisioned vehicle, the FC boots with the key already in its storage (PX4 keeps it
    on the SD card, mode 0600, from a one-time ``aerograsp keys provision`` over USB) and the
    bridge reads its own copy; both are files of a private directory (0700), 0600 each. The
    world's FC signs from its first frame, so no unsigned SETUP_SIGNING window exists (which
    provisioning at every start would open to anyone on the link)."""
    import tempfile

    from drivers.vehicle import signing

    if not signed:
        yield RunSigning([], None)
        return
    with tempfile.TemporaryDirectory(prefix="aerograsp-keys-") as d:
        os.chmod(d, 0o700)
        key = signing.new_key()
        fc_key, bridge_key = Path(d) / "fc-storage.key", Path(d) / "bridge.key"
        signing.write_key_file(fc_key, key)
        signing.write_key_file(bridge_key, key)
        yield RunSigning(["--signing-key-file", str(fc_key)], str(bridge_key))


def sitl_config(
    ep: dict[str, Any],
    out_dir: Path,
    overrides: dict[str, Any] | None = None,
    signing_key_file: str | None = None,
) -> Config:
    """Bridge config for a running world's endpoints (everything on loopback); signed with
    ``signing_key_file`` (the world's FC must hold the same key), unsigned without."""
    if ep["mavlink"].get("signing") and signing_key_file is None:
        raise ConfigError("the world's FC signs MAVLink: the bridge needs its key file")
    vehicle: dict[str, Any] = {
        "backend": "pymavlink",
        "url": ep["mavlink"]["bridge_url"],
        "signing": signing_key_file is not None,
    }
    if signing_key_file is not None:
        vehicle["signing_key_file"] = signing_key_file
    table: dict[str, Any] = {
        "vehicle": vehicle,
        "arm": {"backend": "dynamixel", "port": ep["arm_pty"], "baud": 4_000_000},
        "mocap": {
            "backend": "zenoh",
            "mode": "peer",
            "connect": list(ep["zenoh_listen"]),
            "up_axis": ep.get("calibration", {}).get("up_axis", "y"),
            "vehicle_pivot_B": ep.get("calibration", {}).get("vehicle_pivot_B", [0.0, 0.0, 0.0]),
        },
        "telemetry": {"log_dir": str(out_dir)},
    }
    for section, values in (overrides or {}).items():
        table.setdefault(section, {}).update(values)
    return cfgmod.from_dict(table)


def _proc_usage(pid: int) -> tuple[float, float] | None:
    """(CPU seconds, peak RSS [MiB]) of a live process from /proc (Linux), or None."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    tick = os.sysconf("SC_CLK_TCK")
    cpu = (int(stat[11]) + int(stat[12])) / tick  # utime + stime
    hwm = next((ln.split()[1] for ln in status.splitlines() if ln.startswith("VmHWM:")), "0")
    return cpu, int(hwm) / 1024.0


class Footprint:
    """What a run cost this machine (wall-clock measurements, so not part of the lockstep
    contract): CPU share of one core and peak RSS per process, start-up time to links up."""

    def __init__(self) -> None:
        self.w0 = time.monotonic()
        self.cpu0 = _self_cpu()
        self.t_ready: float | None = None
        self.out: dict[str, Any] = {}

    def ready(self) -> None:
        self.t_ready = time.monotonic() - self.w0

    def finish(self, world: WorldProcess) -> None:
        wall = time.monotonic() - self.w0
        ru = resource.getrusage(resource.RUSAGE_SELF)
        self.out = {
            "wall_s": round(wall, 2),
            "ready_s": None if self.t_ready is None else round(self.t_ready, 2),
            "bridge": {
                "cpu_share": round((_self_cpu() - self.cpu0) / wall, 3) if wall > 0 else None,
                "rss_peak_mib": round(ru.ru_maxrss / 1024.0, 1),
            },
            "load_average": round(os.getloadavg()[0], 2),
        }
        pid = world.proc.pid if world.proc is not None else None
        u = _proc_usage(pid) if pid is not None else None
        if u is not None:
            self.out["world"] = {"cpu_share": round(u[0] / wall, 3), "rss_peak_mib": round(u[1], 1)}

    def as_dict(self) -> dict[str, Any]:
        return dict(self.out)

    def line(self) -> str:
        o = self.out
        b, w = o.get("bridge", {}), o.get("world", {})
        return (
            f"footprint: bridge {100 * (b.get('cpu_share') or 0):.0f} % of a core, "
            f"RSS {b.get('rss_peak_mib')} MiB; world {100 * (w.get('cpu_share') or 0):.0f} % "
            f"of a core, RSS {w.get('rss_peak_mib')} MiB; ready in {o.get('ready_s')} s; "
            f"{o.get('wall_s')} s wall, load {o.get('load_average')}"
        )


def _self_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def world_args(
    profile: str,
    scenario: str,
    seed: int,
    speed: float,
    mav_peer_port: int,
    zenoh_ep: str,
    extra: list[str] | None = None,
) -> list[str]:
    return [
        "--profile",
        profile,
        "--scenario",
        scenario,
        "--seed",
        str(seed),
        "--target-speed",
        str(speed),
        "--mav-port",
        "0",
        "--mav-peer",
        f"127.0.0.1:{mav_peer_port}",
        "--zenoh-listen",
        zenoh_ep,
        "--no-natnet",
        *(extra or []),
    ]


def build_service(
    cfg: Config,
    ep: dict[str, Any],
    out_dir: Path,
    header: dict[str, Any],
    session: Any,
    mission_params: MissionParams | None = None,
    experiment: str | None = None,
    experiment_switch_s: float = math.inf,
    clock: Clock | None = None,
) -> tuple[Service, RunLog]:
    """The bridge as ``aerograsp sim`` runs it against a world's endpoints: drivers from the
    config, a run log in ``out_dir`` published on ``session``, the service (not started).
    ``clock``: the wall clock by default; a started :class:`SimClockFollower` in lockstep."""
    clock = clock if clock is not None else MonotonicClock()
    stack = ControlStack(cfg)
    vehicle, arm, mocap = build_drivers(cfg, clock, stack, session)
    out_dir.mkdir(parents=True, exist_ok=True)
    run_log = RunLog(
        out_dir / "run.jsonl",
        {"config": cfgmod.to_dict(cfg), "endpoints": ep, **header},
        publish=lambda k, b: session.put(k, b),
        key_prefix=cfg.telemetry.key_prefix,
        mcap_path=out_dir / "run.mcap" if cfg.telemetry.mcap else None,
        live=live_view(cfg, clock, mocap),
    )
    svc = Service(
        cfg,
        vehicle=vehicle,
        arm=arm,
        mocap=mocap,
        stack=stack,
        clock=clock,
        run_log=run_log,
        zenoh_session=session,
        mission_params=mission_params,
        experiment=experiment,
        experiment_switch_s=experiment_switch_s,
    )
    return svc, run_log


async def fly(
    cfg: Config,
    ep: dict[str, Any],
    out_dir: Path,
    header: dict[str, Any],
    mission_params: MissionParams | None = None,
    experiment: str | None = None,
    experiment_switch_s: float = math.inf,
    max_duration_s: float = 120.0,
    progress: bool = True,
    on_ready: Any = None,
) -> tuple[str, Path]:
    """One bridge run against a world's endpoints; returns (outcome, log path).

    A lockstep world (``ep["lockstep"]``) is followed: the bridge's clock is the sim clock
    (:class:`SimClockFollower`) and the hand-over is data-causal (drivers.simclock), as PX4 SITL
    waits for the autopilot. ``on_ready()`` is called when the service's links are up."""
    from drivers.simclock import SimClockFollower, follow_sim_clock

    session = open_zenoh_session(cfg, lockstep=bool(ep.get("lockstep")))
    follower: SimClockFollower | None = None
    try:
        if ep.get("lockstep"):
            follower = await follow_sim_clock(session)
        svc, run_log = build_service(
            cfg,
            ep,
            out_dir,
            header,
            session,
            mission_params,
            experiment,
            experiment_switch_s,
            clock=follower,
        )
        if on_ready is not None:
            notify_ready = svc.notifier.ready

            def ready(msg: str) -> None:
                on_ready()
                notify_ready(msg)

            setattr(svc.notifier, "ready", ready)  # noqa: B010 (wraps a bound method)
        prog = asyncio.create_task(_progress(svc)) if progress else None
        try:
            outcome = await svc.run(start=True, max_duration_s=max_duration_s)
        finally:
            if prog is not None:
                prog.cancel()
            run_log.close()
        return outcome, run_log.path
    finally:
        if follower is not None:
            follower.close()
        session.close()  # type: ignore[no-untyped-call]


def _q(v: float, fmt: str, unit: str = "m") -> str:
    """A progress quantity: ``—`` while it is not known yet (no estimate, no arm command)."""
    width = int(fmt.split(".")[0]) + len(unit) + 1
    return f"{v:{fmt}} {unit}" if math.isfinite(v) else "—".rjust(width)


async def _progress(svc: Service) -> None:
    last = None
    while True:
        await asyncio.sleep(0.5)
        ph = svc.mission.phase.value
        v = svc.s.vcmd
        a = svc.s.acmd
        veh = svc.s.veh
        alt = -float(veh.p_I[2]) if veh is not None else math.nan
        ee = a.ee_err_m if a is not None else math.nan
        e_p = v.tracking_error_m if v is not None else math.nan
        line = (
            f"  t={svc.clock.now() - svc._t0:6.1f}s  phase={ph:<13} alt={_q(alt, '5.2f')}  "
            f"|e_p|={_q(e_p, '5.3f')}  |p_e-p_t|={_q(ee, '5.3f')}"
        )
        if ph != last:
            print(f"--> {ph}", flush=True)
            last = ph
        print(line, flush=True)


def _world_extra(a: argparse.Namespace) -> list[str]:
    """World flags from ``aerograsp sim``'s: lockstep unless --realtime, seeded gusts unless
    --no-wind, the target's carrier."""
    return (
        ([] if a.realtime else ["--lockstep"])
        + ([] if a.no_wind else ["--wind"])
        + ["--carrier", a.carrier]
        + (["--fc-gains", a.fc_gains] if a.fc_gains else [])
    )


def _iter_runs(a: argparse.Namespace) -> Iterator[tuple[str, int]]:
    for k in range(a.runs):
        yield a.scenario, a.seed + k


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["failsafe.mocap_stale_s=0.2", ...]`` → ``{"failsafe": {"mocap_stale_s": 0.2}}``."""
    import tomllib

    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not name:
            raise AerograspError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        try:
            v = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            v = value  # a bare word: take it as a string
        out.setdefault(section, {})[name] = v
    return out


def run_mission(a: argparse.Namespace) -> int:
    out_root = Path(a.out)
    results = []
    for scenario, seed in _iter_runs(a):
        out = out_root if a.runs == 1 else out_root / f"{scenario}-seed{seed}"
        peer = _free_port(socket.SOCK_DGRAM)
        zep = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
        print(
            f"SITL world: profile {a.profile}, target on a {scenario} at {a.target_speed} m/s, "
            f"seed {seed}, MAVLink {'unsigned' if a.unsigned else 'signed'}"
        )
        with run_signing(not a.unsigned) as sg:
            extra = _world_extra(a) + sg.world_args
            args = world_args(a.profile, scenario, seed, a.target_speed, peer, zep, extra)
            with WorldProcess(args, echo=a.verbose) as world:
                cfg = sitl_config(world.endpoints, out, parse_overrides(a.set), sg.bridge_key_file)
                header = {
                    "scenario": scenario,
                    "profile": a.profile,
                    "fc_gains": a.fc_gains or "tuned",
                    "seed": seed,
                    "run_kind": "mission",
                    "clock": "realtime" if a.realtime else "lockstep",
                    "wind": not a.no_wind,
                    "target_speed_mps": a.target_speed,
                    "carrier": a.carrier,
                    "mavlink_signing": sg.bridge_key_file is not None,
                }
                fp = Footprint()
                outcome, log_path = asyncio.run(
                    fly(
                        cfg,
                        world.endpoints,
                        out,
                        header,
                        max_duration_s=a.max_duration,
                        progress=not a.quiet,
                        on_ready=fp.ready,
                    )
                )
                fp.finish(world)
            world.wait_for_stop_line()
        world.save_output(out / "world.log")
        m = report.make_report(log_path, out)
        m["footprint"] = fp.as_dict()
        (out / "metrics.json").write_text(json.dumps(json_safe(m), indent=2, default=str))
        print(fp.line())
        results.append(m)
        print(f"outcome: {outcome}")
        print(report.metrics_table_markdown(m))
        print(f"report: {out}")
    ok = sum(1 for m in results if m["grasped"])
    if a.runs > 1:
        summary = {"runs": a.runs, "grasped": ok, "results": results}
        (out_root / "summary.json").write_text(
            json.dumps(json_safe(summary), indent=2, default=str)
        )
        print(f"grasped {ok}/{a.runs}")
    return 0 if ok == len(results) else 1


def run_hover_swing(a: argparse.Namespace) -> int:
    """Experiment A for each FC profile and gain set (the SITL vehicle's tune, then PX4's
    stock gains as the comparison row, unless ``--profile`` / ``--fc-gains`` pick one)."""
    out_root = Path(a.out)
    profiles = [a.profile] if a.profile_given else ["px4", "px4-com"]
    gain_sets = [a.fc_gains] if a.fc_gains else list(FC_GAIN_SETS)
    table: dict[str, Any] = {}
    half = a.swing_half_s
    for gains, prof in ((g, p) for g in gain_sets for p in profiles):
        label = f"{prof} ({gains})"
        out = out_root / gains / prof
        peer = _free_port(socket.SOCK_DGRAM)
        zep = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
        print(
            f"hover-swing, profile {prof}, {gains} gains: {half:.0f} s uncompensated, then "
            f"{half:.0f} s compensated"
        )
        with run_signing(not a.unsigned) as sg, contextlib.ExitStack() as stack:
            extra = ["--no-target", *_world_extra(a), "--fc-gains", gains, *sg.world_args]
            args = world_args(prof, "line", a.seed, 0.0, peer, zep, extra)
            world = stack.enter_context(WorldProcess(args, echo=a.verbose))
            over = parse_overrides(a.set)
            over.setdefault("control", {})["compensation"] = False
            cfg = sitl_config(world.endpoints, out, over, sg.bridge_key_file)
            mp = dataclasses.replace(
                MissionParams.from_config(cfg.mission),
                experiment_s=2 * half + 4.0,
                needs_target=False,
            )
            header = {
                "scenario": "hover-swing",
                "profile": prof,
                "fc_gains": gains,
                "seed": a.seed,
                "run_kind": "hover-swing",
                "clock": "realtime" if a.realtime else "lockstep",
                "wind": not a.no_wind,
                "t_switch_rel": half + 2.0,
            }
            outcome, log_path = asyncio.run(
                fly(
                    cfg,
                    world.endpoints,
                    out,
                    header,
                    mission_params=mp,
                    experiment="hover-swing",
                    experiment_switch_s=half + 2.0,
                    max_duration_s=a.max_duration,
                    progress=not a.quiet,
                )
            )
        world.wait_for_stop_line()
        world.save_output(out / "world.log")
        _hdr, ticks, events = report.load(log_path)
        t_exp = next(
            (
                e["t"]
                for e in events
                if e.get("what") == "transition" and e.get("dst") == "experiment"
            ),
            None,
        )
        if t_exp is None:
            print(f"{label}: the experiment did not start ({outcome})")
            table[label] = {}
            continue
        t_sw = t_exp + half + 2.0
        # the swing proper starts after the arm reached its start pose (~2 s): skip that part
        exp_ticks = [
            r
            for r in ticks
            if t_exp + 2.0 <= r["t"] <= t_exp + 2 * half + 4.0 and r.get("phase") == "experiment"
        ]
        table[label] = report.hover_swing_metrics(exp_ticks, t_sw)
        report.plot_hover_swing(exp_ticks, t_sw, out_root, f"{prof}-{gains}")
        print(f"{label}: {outcome}")
    md = report.table_iii_markdown(table)
    (out_root / "table_iii.md").write_text(md + "\n")
    (out_root / "metrics.json").write_text(
        json.dumps(
            json_safe(
                {"experiment": "hover-swing", "table_iii": table, "paper": report.PAPER_TABLE_III}
            ),
            indent=2,
        )
    )
    print(md)
    print(f"report: {out_root}")
    return 0 if all(table.values()) else 1


def _exit_on_sigterm(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="aerograsp sim",
        description="Start the SITL world and the bridge against it over real transports; grasp a "
        "moving target (default) or run the paper's hover-swing experiment; write a report.",
    )
    ap.add_argument(
        "--experiment",
        choices=("grasp", "hover-swing"),
        default="grasp",
        help="grasp a moving target (default) or the paper's hover-swing experiment A",
    )
    ap.add_argument(
        "--profile",
        choices=("px4", "px4-com"),
        default=None,
        help="FC profile (grasp default px4-com; hover-swing runs both unless given)",
    )
    ap.add_argument(
        "--fc-gains",
        choices=FC_GAIN_SETS,
        default=None,
        help="the FC's rate/attitude gains: 'tuned' (the SITL vehicle's tune, the FC's defaults) "
        "or 'px4-default' (stock PX4); hover-swing runs both unless given",
    )
    ap.add_argument(
        "--scenario",
        choices=("line", "circle", "figure8", "random"),
        default="line",
        help="the target's path (default line)",
    )
    ap.add_argument(
        "--target-speed", type=nonneg_float, default=0.3, help="target speed [m/s] (default 0.3)"
    )
    ap.add_argument(
        "--carrier",
        choices=("turtlebot2", "husky"),
        default="turtlebot2",
        help="the target's carrier (its speed, acceleration and yaw-rate limits; husky for "
        "targets faster than 0.7 m/s)",
    )
    ap.add_argument(
        "--seed", type=nonneg_int, default=0, help="scenario and noise seed (default 0)"
    )
    ap.add_argument(
        "--runs", type=positive_int, default=1, help="runs of seeds seed..seed+runs-1 (default 1)"
    )
    ap.add_argument("--out", default="report", help="report folder (default ./report)")
    ap.add_argument(
        "--max-duration", type=positive_float, default=120.0, help="[s] per run (default 120)"
    )
    ap.add_argument(
        "--swing-half-s", type=positive_float, default=15.0, help="hover-swing: seconds per half"
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a bridge config value (TOML syntax), e.g. --set failsafe.mocap_stale_s=0.2",
    )
    ap.add_argument(
        "--realtime",
        action="store_true",
        help="run the world on the wall clock instead of in lockstep with the bridge "
        "(lockstep, the default, is PX4 SITL's: the world waits for the bridge, so a busy "
        "machine slows the run down instead of starving the bridge)",
    )
    ap.add_argument(
        "--no-wind",
        action="store_true",
        help="no seeded gusts in the world (default: gusts of sim.fdm.wind, seeded by --seed)",
    )
    ap.add_argument(
        "--unsigned",
        action="store_true",
        help="MAVLink without signing (for third-party clients such as MAVSDK, which cannot "
        "sign); by default each run signs with a fresh key that the world's FC boots with",
    )
    ap.add_argument("--quiet", action="store_true", help="no progress lines")
    ap.add_argument(
        "-v", "--verbose", action="store_true", help="echo the world's output and log INFO"
    )
    a = ap.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if a.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    a.profile_given = a.profile is not None
    try:
        backend = parse_overrides(a.set).get("vehicle", {}).get("backend")
    except AerograspError as e:
        print(f"aerograsp sim: {e}", file=sys.stderr)
        return 2
    if backend == "mavsdk" and not a.unsigned:
        print(
            "aerograsp sim: the mavsdk backend cannot sign MAVLink: add --unsigned", file=sys.stderr
        )
        return 2
    if a.profile is None:
        a.profile = "px4-com"
    # SIGTERM (systemd, kill, a CI runner) unwinds like Ctrl-C: the world process is stopped and
    # the run's signing-key directory removed, instead of both outliving the run
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        if a.experiment == "hover-swing":
            return run_hover_swing(a)
        return run_mission(a)
    except (AerograspError, RuntimeError) as e:
        print(f"aerograsp sim: {e}", file=sys.stderr)
        return 2
