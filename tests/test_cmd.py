"""``aerograsp cmd``: the console script sends a command to the service's own command subscriber
over a real Zenoh session and reads the service's acknowledgement (its published ``command``
event)."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bridge.app import config as cfgmod
from bridge.app.mission import Command
from bridge.app.service import Service
from bridge.app.telemetry import RunLog
from drivers.zenoh_session import free_tcp_endpoint, open_session

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


async def _cli(*args: str) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "bridge.cli", "cmd", *args,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV, cwd=ROOT,
    )  # fmt: skip
    out, err = await asyncio.wait_for(proc.communicate(), 300)  # liveness bound
    return int(proc.returncode or 0), out.decode(), err.decode()


@pytest.mark.timeout(600)
def test_cmd_reaches_the_service_and_reads_its_ack(tmp_path: Path) -> None:
    ep = free_tcp_endpoint()
    session = open_session("peer", [ep], [])
    cfg = cfgmod.from_dict({"telemetry": {"log_dir": str(tmp_path)}})
    log = RunLog(
        tmp_path / "run.jsonl",
        {},
        publish=lambda k, b: session.put(k, b),
        key_prefix=cfg.telemetry.key_prefix,
    )
    # the service's command path only: no device is touched before run()
    svc = Service(cfg, vehicle=None, arm=None, mocap=None, run_log=log, zenoh_session=session)  # type: ignore[arg-type]

    # the operator's copy of the service's config: cmd connects where the service listens
    op_cfg = tmp_path / "service.toml"
    op_cfg.write_text(f'[mocap]\nmode = "peer"\nlisten = ["{ep}"]\nconnect = []\n')

    async def body() -> list[tuple[int, str, str]]:
        sub = svc.listen_for_commands()
        try:
            return [
                await _cli("abort", "--config", str(op_cfg), "--timeout", "30"),
                await _cli("resume", "--zenoh-connect", ep, "--timeout", "30"),
            ]
        finally:
            sub.undeclare()

    try:
        results = asyncio.run(body())
    finally:
        log.close()
        session.close()
    for (rc, out, err), cmd in zip(results, ("abort", "resume"), strict=True):
        assert rc == 0, out + err
        assert out.startswith(f"{cmd}: acknowledged by the service at t = "), out
    got = [e["command"] for e in svc.s.events if e["what"] == "command"]
    assert got == ["abort", "resume"]
    assert svc.mission._pending == [Command.ABORT, Command.RESUME]


def test_cmd_without_a_service_says_so_and_exits_1() -> None:
    ep = free_tcp_endpoint()
    session = open_session("peer", [ep], [])  # a Zenoh network with no service on it
    try:
        rc, out, err = asyncio.run(_cli("start", "--zenoh-connect", ep, "--timeout", "0.5"))
    finally:
        session.close()
    assert rc == 1, out + err
    assert "no acknowledgement" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_a_listen_endpoint_is_reached_on_loopback() -> None:
    from bridge.app.cmd import reachable

    assert reachable("tcp/0.0.0.0:7447") == "tcp/127.0.0.1:7447"
    assert reachable("tcp/[::]:7447") == "tcp/[::1]:7447"
    assert reachable("tcp/10.0.0.2:7447") == "tcp/10.0.0.2:7447"


def test_cmd_usage_errors() -> None:
    rc, _out, err = asyncio.run(_cli("takeoff"))
    assert rc == 2 and "invalid choice" in err
    rc, _out, err = asyncio.run(_cli("start", "--config", "no/such.toml"))
    assert rc == 2 and "no/such.toml" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    rc, _out, err = asyncio.run(_cli("start", "--zenoh-connect", "127.0.0.1:7447"))
    assert rc == 2 and "tcp/127.0.0.1:7447" in err and "Traceback" not in err


@pytest.mark.timeout(600)
def test_cmd_with_a_session_file_reaches_the_service(tmp_path: Path) -> None:
    """``--zenoh-config FILE``: mode and endpoints come from the file (the lab's operator file
    adds TLS; tests/test_install_doc.py runs that one through the router)."""
    ep = free_tcp_endpoint()
    session = open_session("peer", [ep], [])
    cfg = cfgmod.from_dict({"telemetry": {"log_dir": str(tmp_path)}})
    log = RunLog(tmp_path / "run.jsonl", {}, publish=lambda k, b: session.put(k, b),
                 key_prefix=cfg.telemetry.key_prefix)  # fmt: skip
    svc = Service(cfg, vehicle=None, arm=None, mocap=None, run_log=log, zenoh_session=session)  # type: ignore[arg-type]
    conf = tmp_path / "operator.json5"
    conf.write_text(f'{{ mode: "peer", connect: {{ endpoints: ["{ep}"] }} }}\n')

    async def body() -> tuple[int, str, str]:
        sub = svc.listen_for_commands()
        try:
            return await _cli("pause", "--zenoh-config", str(conf), "--timeout", "30")
        finally:
            sub.undeclare()

    try:
        rc, out, err = asyncio.run(body())
    finally:
        log.close()
        session.close()
    assert rc == 0 and out.startswith("pause: acknowledged by the service"), out + err
    rc, _out, err = asyncio.run(_cli("start", "--zenoh-config", str(tmp_path / "none.json5")))
    assert rc == 2 and "no such file" in err and "Traceback" not in err
