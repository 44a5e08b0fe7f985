"""``aerograsp sim`` stopped with SIGTERM (kill, systemd, a CI runner) unwinds like Ctrl-C: its
world process ends and the run's private signing-key directory is removed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.timeout(600)  # liveness bound
def test_sigterm_stops_the_world_and_removes_the_key_directory(tmp_path: Path) -> None:
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    out = tmp_path / "report"
    env = {**os.environ, "TMPDIR": str(tmp)}
    p = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "sim", "--max-duration", "300", "--quiet",
         "--out", str(out)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 500
        while not (out / "run.jsonl").exists():  # the bridge is up and logging: mid-run
            assert p.poll() is None, p.communicate()[0]
            assert time.monotonic() < deadline
            time.sleep(0.2)
        keys = list(tmp.glob("aerograsp-keys-*"))
        assert len(keys) == 1 and (keys[0] / "bridge.key").exists()
        world = _children(p.pid)
        assert world
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode != 0
    assert not list(tmp.glob("aerograsp-keys-*"))
    for pid in world:
        end = time.monotonic() + 20
        while _alive(pid) and time.monotonic() < end:
            time.sleep(0.1)
        assert not _alive(pid), f"world process {pid} outlived the run"
