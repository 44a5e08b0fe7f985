"""``aerograsp doctor`` against the SITL world (wall clock, no bridge): a healthy world passes;
a world whose servo 4 is silent fails on that servo's row."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from test_run_sitl import _config

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT), JSBSIM_DEBUG="0")


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _doctor(tmp_path: Path, extra: list[str]) -> subprocess.CompletedProcess[str]:
    from bridge.app.sim_demo import WorldProcess, world_args

    peer = _free_port(socket.SOCK_DGRAM)
    zep = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
    args = world_args("px4-com", "line", 0, 0.3, peer, zep, extra)
    with WorldProcess(args) as world:
        cfg = tmp_path / "sitl.toml"
        cfg.write_text(_config(world.endpoints, tmp_path / "runs"))
        return subprocess.run(
            [sys.executable, "-m", "bridge.cli", "doctor", "--config", str(cfg)],
            capture_output=True, text=True, timeout=300, cwd=ROOT, env=ENV,  # liveness bound
        )  # fmt: skip


def _row(out: str, item: str) -> list[str]:
    line = next(ln for ln in out.splitlines() if ln.startswith(item + " "))
    return line[len(item) :].split()


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_doctor_passes_a_healthy_world_and_fails_a_silent_servo(tmp_path: Path) -> None:
    r = _doctor(tmp_path, [])
    assert r.returncode == 0, r.stdout + r.stderr
    for k in range(1, 8):
        assert _row(r.stdout, f"servo {k} (joint {k})")[0] == "PASS", r.stdout
    assert _row(r.stdout, "servo 8 (gripper)")[0] == "PASS"
    assert _row(r.stdout, "FC link")[0] == "PASS"
    assert _row(r.stdout, "FC disarmed")[0] == "PASS"
    assert _row(r.stdout, "FC EV fusion")[:3] == ["PASS", "EKF2_EV_CTRL", "="]
    # the SITL FC keeps two defaults of its own (tests/test_sim_fc_modules.py NOT_DEPLOYED)
    fc_params = _row(r.stdout, "FC parameters")
    assert fc_params[0] == "WARN" and "EKF2_EVP_NOISE" in " ".join(fc_params), r.stdout
    assert _row(r.stdout, "mocap body hex")[0] == "PASS", r.stdout
    assert _row(r.stdout, "mocap body target")[0] == "PASS", r.stdout
    assert "ready for flight" in r.stdout

    r = _doctor(tmp_path, ["--fault", "0:servo_silent=4"])
    assert r.returncode == 1, r.stdout + r.stderr
    assert _row(r.stdout, "servo 4 (joint 4)")[:2] == ["FAIL", "no"], r.stdout
    assert _row(r.stdout, "servo 3 (joint 3)")[0] == "PASS"
    assert "NOT READY: 1 FAIL" in r.stdout


def _doctor_twice(tmp_path: Path, mocap_extra: str) -> list[subprocess.CompletedProcess[str]]:
    """``aerograsp doctor`` on one world: with the world's config, then with ``mocap_extra``
    added to its ``[mocap]`` section."""
    from bridge.app.sim_demo import WorldProcess, world_args

    peer = _free_port(socket.SOCK_DGRAM)
    zep = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
    out = []
    with WorldProcess(world_args("px4-com", "line", 0, 0.3, peer, zep, [])) as world:
        for extra in ("", mocap_extra):
            cfg = tmp_path / "sitl.toml"
            text = _config(world.endpoints, tmp_path / "runs")
            cfg.write_text(text.replace("[mocap]\n", "[mocap]\n" + extra, 1))
            # the rows under test do not depend on the stream rate, which a loaded machine lowers
            cmd = [sys.executable, "-m", "bridge.cli", "doctor", "--config", str(cfg)]
            cmd += ["--min-rate", "10"]
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT, env=ENV)
            out.append(r)
    return out


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_doctor_clock_and_yaw_rows_pass_aligned_and_fail_misaligned(tmp_path: Path) -> None:
    # Motive's +X taken as 30° east of north while the world's points north; a latency bound
    # below the emulator's reported exposure-to-transmit latency
    good, bad = _doctor_twice(tmp_path, "yaw_offset_deg = 30.0\nmax_latency_s = 0.001\n")
    assert good.returncode == 0, good.stdout + good.stderr
    assert _row(good.stdout, "FC clock")[0] in ("PASS", "WARN"), good.stdout  # WARN: slow RTT
    assert _row(good.stdout, "FC clock")[1] == "TIMESYNC", good.stdout
    assert _row(good.stdout, "mocap clock")[0] in ("PASS", "WARN"), good.stdout
    yaw = _row(good.stdout, "yaw agreement")
    assert yaw[0] == "PASS", good.stdout
    assert abs(float(yaw[-1].rstrip("°"))) < 1.0, good.stdout  # "differ by X°"

    assert bad.returncode == 1, bad.stdout + bad.stderr
    yaw = _row(bad.stdout, "yaw agreement")
    assert yaw[0] == "FAIL", bad.stdout
    # the FC says north; mocap, rotated by the wrong offset, says 30° east of it
    i = yaw.index("differ")
    assert float(yaw[i + 2].rstrip("°")) == pytest.approx(-30.0, abs=1.0), bad.stdout
    clock = _row(bad.stdout, "mocap clock")
    assert clock[0] == "FAIL" and "max_latency_s" in " ".join(clock), bad.stdout
    assert _row(bad.stdout, "FC clock")[0] in ("PASS", "WARN"), bad.stdout
