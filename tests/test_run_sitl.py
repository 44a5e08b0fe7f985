"""``aerograsp run --sim-clock`` against a lockstep world: the service follows the sim clock.

The world (``aerograsp world --lockstep``) holds at t = 0 until a clock follower acks, then never
runs more than its lead ahead of the bridge. The service here is the console script itself, with a
TOML config written for the world's endpoints, as a lab would run it by hand.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sitl_helpers import bridge_config, free_port

_free_port = free_port
_config = bridge_config


@pytest.mark.slow
@pytest.mark.timeout(900)  # liveness bound
def test_run_follows_a_lockstep_world(tmp_path: Path) -> None:
    from bridge.app.sim_demo import WorldProcess, world_args
    from bridge.app.telemetry import read_log

    peer = _free_port(socket.SOCK_DGRAM)
    zep = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
    args = world_args("px4-com", "line", 0, 0.3, peer, zep, ["--lockstep"])
    with WorldProcess(args) as world:
        ep = world.endpoints
        assert ep["lockstep"] and ep["waits_for_follower"]
        cfg = tmp_path / "sitl.toml"
        cfg.write_text(_config(ep, tmp_path / "runs"))
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "bridge.cli",
                "run",
                "--config",
                str(cfg),
                "--sim-clock",
                "--duration",
                "4",
            ],
            capture_output=True,
            text=True,
            timeout=600,  # liveness bound
        )
        w_gone = time.monotonic()
        time.sleep(1.0)  # the bridge is gone: the world runs on at the wall clock's pace
    # not started (no --start): the mission idles until --duration ends it: exit 4 (stopped)
    assert "outcome: stopped in idle" in out.stdout, out.stdout + out.stderr
    assert out.returncode == 4
    logs = list((tmp_path / "runs").glob("run-*.jsonl"))
    assert len(logs) == 1, out.stdout
    recs = list(read_log(logs[0]))
    ticks = [r for r in recs if r.get("kind") == "tick"]
    # --duration is sim time: the run covered 4 s of the world's clock, at the telemetry rate
    assert ticks and 3.5 < ticks[-1]["t"] <= 4.2, ticks[-1]["t"] if ticks else None
    assert any(r.get("what") == "links_up" for r in recs), recs[:5]
    # the MCAP twin holds the same records (telemetry.mcap is on by default)
    assert list(read_log(logs[0].with_suffix(".mcap"))) == recs
    # the world followed the bridge (it waited for its acks), saw it go with its session, and
    # then ran at the wall clock's pace, not as fast as it could
    world.wait_for_stop_line()
    w_stop = time.monotonic()
    line = next(ln for ln in world.lines if ln.startswith("world: counters "))
    clock = json.loads(line.removeprefix("world: counters "))["clock"]
    assert clock["waited_s"] > 0.0 and clock["follower_gone"] is True, clock
    assert clock["followers"] == 1 and clock["data_timeouts"] == 0, clock
    stop = next(ln for ln in world.lines if ln.startswith("world: stopped at t = "))
    t_stop = float(stop.removeprefix("world: stopped at t = ").split()[0])
    assert t_stop <= ticks[-1]["t"] + 0.3 + (w_stop - w_gone), (t_stop, w_stop - w_gone)
