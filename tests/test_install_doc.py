"""``deploy/INSTALL.md`` run step by step against one SITL world.

The page's commands (:mod:`install_doc`) run in its order, as the console script, on a fake root
(``/etc/aerograsp``, ``/opt/aerograsp``, ``/var/log/aerograsp`` under the test's folder): the
shipped ``nuc.toml`` with the world's devices and the mocap router's address set in it, the
shipped Zenoh session files with the test's certificates (made by ``deploy/zenoh-certs.sh``) and
the router's loopback address, the world's FC (signing key storage empty, as a new PX4), its
servo chain on a pty and its NatNet server standing for Motive, relayed by ``aerograsp
natnet-relay`` inside the TLS router with access control. The systemd unit's ``ExecStart`` runs
under a notify socket as systemd would; ``systemctl stop`` is its SIGTERM. What cannot run here
(``useradd``, udev, ``pip install``, the journal) is skipped by a rule that says why; a command of
the page that no rule knows fails the fast test below, so the page and this check cannot drift.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from install_doc import (
    INSTALL,
    RULES,
    DocCommand,
    PathMap,
    commands,
    exec_start,
    rule_for,
    set_toml,
)
from sitl_helpers import free_port

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT), JSBSIM_DEBUG="0", PYTHONUNBUFFERED="1")
LIVENESS_S = 300.0  # bound on any one step on a loaded machine (not a speed requirement)
PAST_PREFLIGHT = {"arming", "takeoff", "approach", "track", "reach", "grasp", "abort_land"}


def test_every_command_of_the_page_is_run_or_skipped_with_a_reason() -> None:
    cmds = commands(INSTALL.read_text())
    unknown = [c for c in cmds if rule_for(c) is None]
    assert not unknown, f"INSTALL.md commands the SITL check does not know: {unknown}"
    used = {rule_for(c).name for c in cmds}  # type: ignore[union-attr]
    stale = [r.name for r in RULES if r.name not in used]
    assert not stale, f"rules no command of INSTALL.md matches any more: {stale}"
    assert all(r.run or r.reason for r in RULES)
    # every aerograsp command is run, none skipped
    pm = PathMap(Path("/x"))
    ours = [c for c in cmds if pm.argv(c.text)[1:3] == ["-m", "bridge.cli"]]
    assert len(ours) >= 12 and all(rule_for(c).run for c in ours), ours  # type: ignore[union-attr]


def test_path_map_and_toml_edits(tmp_path: Path) -> None:
    pm = PathMap(tmp_path, natnet="127.0.0.1:4321")
    argv = pm.argv(
        "sudo -u aerograsp /opt/aerograsp/.venv/bin/aerograsp keys new --out /etc/aerograsp/k.key"
    )
    assert argv == [
        sys.executable,
        "-m",
        "bridge.cli",
        "keys",
        "new",
        "--out",
        str(tmp_path / "etc/aerograsp/k.key"),
    ]
    assert pm.argv("aerograsp natnet-relay --server <Motive IP>")[-4:] == [
        "--server",
        "127.0.0.1",
        "--command-port",
        "4321",
    ]
    text = '[vehicle]\nurl = "/dev/pixhawk"  # tty\n[arm]\nport = "/dev/u2d2"\n'
    out = set_toml(text, "vehicle", "url", '"udpin:127.0.0.1:9"')
    assert out.splitlines()[1] == 'url = "udpin:127.0.0.1:9"  # tty' and out.endswith(
        'port = "/dev/u2d2"\n'
    )
    assert "baud = 1" in set_toml(text, "arm", "baud", "1")


# ------------------------------------------------------------------------------ the SITL run
@dataclass
class Ctx:
    pm: PathMap
    work: Path
    world: Any
    router_ep: str
    cwd: Path = ROOT
    done: list[tuple[int, str, str]] = field(default_factory=list)  # (line, command, outcome)
    later: list[DocCommand] = field(default_factory=list)
    procs: dict[str, subprocess.Popen[str]] = field(default_factory=dict)
    logs: dict[str, Path] = field(default_factory=dict)
    outs: dict[str, Path] = field(default_factory=dict)
    notify: socket.socket | None = None

    def run(self, cmd: DocCommand, extra: list[str] | None = None, stdin: str | None = None,
            ok: tuple[int, ...] = (0,)) -> subprocess.CompletedProcess[str]:  # fmt: skip
        argv = self.pm.argv(cmd.text) + (extra or [])
        r = subprocess.run(argv, input=stdin, capture_output=True, text=True, cwd=self.cwd,
                           env=ENV, timeout=LIVENESS_S)  # fmt: skip
        out = r.stdout + r.stderr
        assert r.returncode in ok, (
            f"INSTALL.md:{cmd.line} `{cmd.text}` → exit {r.returncode}\n{out}"
        )
        assert "Traceback" not in out, out
        self.done.append((cmd.line, cmd.text, f"exit {r.returncode}"))
        return r

    def start(self, name: str, cmd: DocCommand, env: dict[str, str] | None = None,
              argv: list[str] | None = None) -> subprocess.Popen[str]:  # fmt: skip
        out = open(self.work / f"{name}.out", "w")  # noqa: SIM115 (the process keeps it)
        p = subprocess.Popen(argv or self.pm.argv(cmd.text), cwd=self.cwd, env=env or ENV,
                             stdout=out, stderr=subprocess.STDOUT, text=True)  # fmt: skip
        out.close()
        self.procs[name] = p
        self.outs[name] = self.work / f"{name}.out"
        return p

    def end(self, name: str) -> tuple[int, str]:
        """Wait for the background process ``name``: its exit status and output."""
        p = self.procs.pop(name)
        p.wait(timeout=LIVENESS_S)
        return int(p.returncode), self.outs[name].read_text()

    def output(self, name: str) -> str:
        return self.outs[name].read_text()


def _wait(cond: Any, what: str, timeout_s: float = LIVENESS_S) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"{what}: not within {timeout_s:g} s")
        time.sleep(0.2)


def _new_log(ctx: Ctx, before: set[Path]) -> Path | None:
    now = set(ctx.pm.logs.glob("run-*.jsonl")) - before
    return max(now, key=lambda p: p.stat().st_mtime) if now else None


def _phases(log: Path) -> set[str]:
    import json

    out = set()
    for ln in log.read_text().splitlines():
        try:
            rec = json.loads(ln)
        except ValueError:
            continue  # a line being written
        if rec.get("kind") == "tick":
            out.add(rec.get("phase"))
    return out


def _row(out: str, item: str) -> list[str]:
    line = next(ln for ln in out.splitlines() if ln.startswith(item + " "))
    return line[len(item) :].split()


def _h_mkdir(ctx: Ctx, c: DocCommand) -> None:
    ctx.run(c)


def _h_cd(ctx: Ctx, c: DocCommand) -> None:
    ctx.cwd = Path(ctx.pm.argv(c.text)[1])
    assert (ctx.cwd / "deploy" / "INSTALL.md").is_file()
    ctx.done.append((c.line, c.text, "cwd"))


def _h_config(ctx: Ctx, c: DocCommand) -> None:
    """The copy, then the page's edits: the world's devices, the router's address, the
    geofence of its room; the file's hardware paths mapped."""
    from bridge.app.config import from_dict

    ctx.run(c)
    ep = ctx.world.endpoints
    p = ctx.pm.etc / "nuc.toml"
    text = ctx.pm.text(p.read_text())
    fs = from_dict({}).failsafe  # the SITL room
    for section, key, value in (
        ("vehicle", "url", f'"{ep["mavlink"]["bridge_url"]}"'),
        ("arm", "port", f'"{ep["arm_pty"]}"'),
        ("mocap", "connect", f'["{ctx.router_ep}"]'),
        ("failsafe", "geofence_min_I", str(list(fs.geofence_min_I))),
        ("failsafe", "geofence_max_I", str(list(fs.geofence_max_I))),
    ):
        text = set_toml(text, section, key, value)
    p.write_text(text)


def _h_keys_new(ctx: Ctx, c: DocCommand) -> None:
    ctx.run(c)
    key = ctx.pm.etc / "mavlink-signing.key"
    assert stat.S_IMODE(key.stat().st_mode) == 0o600


def _h_keys_provision(ctx: Ctx, c: DocCommand) -> None:
    r = ctx.run(c)
    assert "signs with" in r.stdout, r.stdout
    # the FC stored the key (PX4: on its SD card)
    fc_key = ctx.work / "fc-sd" / "mavlink-signing.key"
    stored = fc_key.read_text().strip()
    assert stored == (ctx.pm.etc / "mavlink-signing.key").read_text().strip()


def _h_check(ctx: Ctx, c: DocCommand) -> None:
    assert "valid" in ctx.run(c).stdout


def _h_params_check(ctx: Ctx, c: DocCommand) -> None:
    r = ctx.run(c, ok=(0, 1))  # 1: the FC differs from the file
    assert "EKF2_EV_CTRL" in r.stdout, r.stdout


def _h_params_apply(ctx: Ctx, c: DocCommand) -> None:
    ctx.run(c, stdin="y\n")  # exit 0: the FC agrees with the file after it


def _h_params_export(ctx: Ctx, c: DocCommand) -> None:
    ctx.run(c)
    assert (ctx.cwd / "px4.parm").is_file()


def _h_param_load(ctx: Ctx, c: DocCommand) -> None:
    from pymavlink.mavparm import MAVParmDict

    from drivers.vehicle.params_file import parse_qgc_params

    name = c.text.split()[-1]
    d = MAVParmDict()
    assert d.load(str(ctx.cwd / name))
    want = {e.name for e in parse_qgc_params((ROOT / "deploy" / "px4-params.txt").read_text())}
    assert set(d) == want
    ctx.done.append((c.line, c.text, f"mavparm loaded {len(d)}"))


def _h_certs(ctx: Ctx, c: DocCommand) -> None:
    ctx.run(c)
    pki = ctx.cwd / "lab-pki"
    names = [
        n for n in ("router", "natnet-relay", "bridge", "operator") if (pki / f"{n}.pem").exists()
    ]
    if len(names) == 4:  # both lines ran: copy the identities to /etc/aerograsp/zenoh/, 0600
        dst = ctx.pm.etc / "zenoh"
        dst.mkdir(parents=True, exist_ok=True)
        for f in ["ca.pem"] + [f"{n}.{x}" for n in names for x in ("pem", "key")]:
            shutil.copy(pki / f, dst / f)
            os.chmod(dst / f, 0o600)


def _h_relay(ctx: Ctx, c: DocCommand) -> None:
    """The session files to /etc/aerograsp/ with the router's address, then the relay inside
    the router; ready once a pose crosses it to a session with the bridge's certificate."""
    from drivers.mocap.payload import key_for
    from drivers.zenoh_session import open_session

    for name in ("zenoh-router.json5", "zenoh-bridge.json5", "zenoh-operator.json5"):
        text = ctx.pm.text((ROOT / "deploy" / name).read_text())
        (ctx.pm.etc / name).write_text(text.replace("tls/192.0.2.10:7447", ctx.router_ep))
    ctx.start("relay", c)
    got = threading.Event()
    t_end = time.monotonic() + LIVENESS_S
    while True:  # the router's listener comes up a moment after the process
        try:
            s = open_session("client", None, [ctx.router_ep],
                             config_file=ctx.pm.etc / "zenoh-bridge.json5")  # fmt: skip
            break
        except Exception:
            assert ctx.procs["relay"].poll() is None, ctx.output("relay")
            assert time.monotonic() < t_end, "the relay's router never listened"
            time.sleep(0.5)
    try:
        sub = s.declare_subscriber(key_for("hex"), lambda _s: got.set())
        _wait(got.is_set, "a pose through the relay")
        sub.undeclare()
    finally:
        s.close()
    ctx.done.append((c.line, c.text, "running"))


def _h_subcommand(ctx: Ctx, c: DocCommand) -> None:
    ctx.run(c, extra=["--help"])


def _h_calibrate(ctx: Ctx, c: DocCommand) -> None:
    """Nobody tilts the SITL vehicle: the command must refuse the still recording; the page's
    paste step then takes the world's pivot."""
    r = ctx.run(c, extra=["--duration", "4"], ok=(1,))
    assert "roll and" in r.stderr and "pitch" in r.stderr, r.stderr
    p = ctx.pm.etc / "nuc.toml"
    pivot = ctx.world.endpoints["calibration"]["vehicle_pivot_B"]
    p.write_text(set_toml(p.read_text(), "mocap", "vehicle_pivot_B", str(list(pivot))))


def _h_doctor(ctx: Ctx, c: DocCommand) -> None:
    # the rows under test do not depend on the stream rate, which a loaded machine lowers
    r = ctx.run(c, extra=["--min-rate", "20"], stdin="y\n" * 8, ok=(0, 1))
    out = r.stdout
    # the clock rows measure delays, which a loaded machine stretches (a real-time world falls
    # behind and catches up): the only rows allowed to fail here
    fails = {ln[: ln.index("  FAIL  ")].strip() for ln in out.splitlines() if "  FAIL  " in ln}
    assert fails <= {"FC clock", "mocap clock"}, out
    for k in range(1, 8):
        assert _row(out, f"jog joint {k} (servo {k})")[0] == "PASS", out
    for row in ("FC link", "FC signing", "FC parameters", "FC EV fusion", "mocap body hex",
                "mocap body target", "yaw agreement"):  # fmt: skip
        assert _row(out, row)[0] == "PASS", out


def _unit_seconds(unit: str, key: str) -> float:
    m = re.search(rf"^{key}=(\d+)s$", unit, re.M)
    assert m is not None, key
    return float(m.group(1))


def _h_enable(ctx: Ctx, c: DocCommand) -> None:
    """The unit's ExecStart under a notify socket, restarted after a crash (exit 1) as its
    ``Restart=on-failure`` says; ready when it says READY=1."""
    unit = (ROOT / "deploy" / "aerograsp.service").read_text()
    assert "Restart=on-failure" in unit and "RestartPreventExitStatus=2 3 4" in unit
    addr = str(ctx.work / "notify.sock")
    ctx.notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ctx.notify.bind(addr)
    ctx.notify.settimeout(1.0)
    env = dict(ENV, NOTIFY_SOCKET=addr)
    before = set(ctx.pm.logs.glob("run-*.jsonl"))
    argv = ctx.pm.argv(exec_start(unit))
    p = ctx.start("service", c, env=env, argv=argv)
    restarts, crashes = 0, []
    t_end = time.monotonic() + LIVENESS_S
    while time.monotonic() < t_end:
        try:
            if "READY=1" in ctx.notify.recv(4096).decode().split("\n"):
                break
        except TimeoutError:
            pass
        if p.poll() is not None:
            # a real-time world on a loaded machine can miss the servo bus's reply bound at
            # start: exit 1, which the unit restarts (systemd's default start limit: 5)
            assert p.returncode == 1 and restarts < 5, ctx.output("service")
            crashes.append((ctx.output("service").strip().splitlines() or [""])[-1])
            time.sleep(_unit_seconds(unit, "RestartSec"))
            restarts += 1
            before = set(ctx.pm.logs.glob("run-*.jsonl"))
            p = ctx.start("service", c, env=env, argv=argv)
    else:
        raise AssertionError(f"no READY=1 within {LIVENESS_S:g} s: {ctx.output('service')}")
    _wait(lambda: _new_log(ctx, before) is not None, "the service's run log")
    ctx.logs["service"] = _new_log(ctx, before)  # type: ignore[assignment]
    ctx.done.append((c.line, c.text, f"READY=1 after {restarts} restart(s) {crashes}"))


def _h_cmd(ctx: Ctx, c: DocCommand) -> None:
    what = c.text.split()[2]
    log = ctx.logs["service"]
    if what == "abort":  # abort in flight: once the vehicle has left preflight
        _wait(lambda: bool(_phases(log) & PAST_PREFLIGHT), "the service past preflight")
    r = ctx.run(c, extra=["--timeout", "60"])
    assert r.stdout.startswith(f"{what}: acknowledged by the service"), r.stdout
    if what == "abort":
        rc, out = ctx.end("service")
        assert rc == 3 and "outcome:" in out, out  # ended in a safe state, landed, disarmed


def _h_run_start(ctx: Ctx, c: DocCommand) -> None:
    for attempt in range(3):
        before = set(ctx.pm.logs.glob("run-*.jsonl"))
        p = ctx.start("run", c)

        def started(p: subprocess.Popen[str] = p, before: set[Path] = before) -> bool:
            log = _new_log(ctx, before)
            return p.poll() is not None or (log is not None and bool(_phases(log) & PAST_PREFLIGHT))

        _wait(started, "--start past preflight")
        if p.poll() is None:
            break
        # by hand as under the unit: a start that missed the servo bus's reply bound on a
        # loaded machine (exit 1) is run again
        assert p.returncode == 1 and attempt < 2, ctx.output("run")
    ctx.done.append((c.line, c.text, f"started the mission (attempt {attempt + 1})"))


def _h_stop(ctx: Ctx, c: DocCommand) -> None:
    ctx.later.append(c)  # stops the service running last, once the page started it


HANDLERS = {name[3:].replace("_", "-"): fn for name, fn in globals().items()
            if name.startswith("_h_")}  # fmt: skip


@pytest.fixture
def world(tmp_path: Path) -> Iterator[Any]:
    from bridge.app.sim_demo import WorldProcess
    from drivers.zenoh_session import free_tcp_endpoint

    (tmp_path / "fc-sd").mkdir()
    args = [
        "--profile", "px4-com", "--scenario", "line", "--seed", "0", "--target-speed", "0.3",
        "--mav-port", "0", "--mav-peer", f"127.0.0.1:{free_port(socket.SOCK_DGRAM)}",
        # the world's own Zenoh session, which nobody joins: mocap reaches the bridge through
        # NatNet, the relay and the router only
        "--zenoh-listen", free_tcp_endpoint(), "--natnet-port", "0",
        "--signing-key-file", str(tmp_path / "fc-sd" / "mavlink-signing.key"),
    ]  # fmt: skip
    with WorldProcess(args) as w:
        yield w


@pytest.mark.slow
@pytest.mark.timeout(2400)
@pytest.mark.skipif(shutil.which("openssl") is None, reason="deploy/zenoh-certs.sh needs openssl")
def test_install_commands_run_against_the_sitl_world(tmp_path: Path, world: Any) -> None:
    from drivers.zenoh_session import free_tcp_endpoint

    assert world.endpoints["natnet"] and not world.endpoints["mavlink"]["signing"]
    pm = PathMap(tmp_path / "root", natnet=world.endpoints["natnet"])
    for d in (pm.root / "etc", pm.root / "var" / "log", pm.logs):
        d.mkdir(parents=True, exist_ok=True)
    # the clone the page makes in /opt/aerograsp: its deploy/ (the code runs from PYTHONPATH)
    pm.opt.mkdir(parents=True)
    (pm.opt / "deploy").symlink_to(ROOT / "deploy")
    ctx = Ctx(pm, tmp_path, world, "tls/" + free_tcp_endpoint().split("/", 1)[1])
    skipped: list[tuple[int, str, str]] = []
    try:
        for c in commands(INSTALL.read_text()):
            rule = rule_for(c)
            assert rule is not None, c
            if not rule.run:
                skipped.append((c.line, c.text, rule.reason))
                continue
            HANDLERS[rule.name](ctx, c)
        for c in ctx.later:  # systemctl stop: SIGTERM, the unit's KillSignal
            ctx.procs["run"].send_signal(signal.SIGTERM)
            rc, out = ctx.end("run")
            assert rc == 4, out  # stopped; an airborne vehicle handed to the FC first
            ctx.done.append((c.line, c.text, "SIGTERM → exit 4"))
        # the page's `aerograsp plot` on the service's run log
        r = subprocess.run([sys.executable, "-m", "bridge.cli", "plot", str(ctx.logs["service"])],
                           capture_output=True, text=True, cwd=ctx.cwd, env=ENV,
                           timeout=LIVENESS_S)  # fmt: skip
        assert r.returncode == 0, r.stdout + r.stderr
        assert list(ctx.logs["service"].with_suffix("").glob("*.png"))
    finally:
        for p in ctx.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
        if ctx.notify is not None:
            ctx.notify.close()
        report = ["run:"] + [f"  INSTALL.md:{n}  {t}  ({o})" for n, t, o in ctx.done]
        report += ["skipped:"] + [f"  INSTALL.md:{n}  {t}  ({why})" for n, t, why in skipped]
        print("\n".join(report))
    ran = {t for _, t, _ in ctx.done}
    for c in commands(INSTALL.read_text()):
        assert c.text in ran or any(c.text == t for _, t, _ in skipped), c
