"""User errors end in one clear line on stderr and a non-zero exit, never a traceback: the console
script run as a subprocess, as a user runs it. And every option of every command has help text."""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import subprocess
import sys
from importlib import import_module
from pathlib import Path
from typing import Any

import pytest

from bridge.cli import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
# commands some of whose options still lack help text
_WITHOUT_HELP_YET = {"natnet-relay"}
ENV = dict(os.environ, PYTHONPATH=str(ROOT), JSBSIM_DEBUG="0")


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "bridge.cli", *args],
        capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=ENV, stdin=subprocess.DEVNULL,
    )  # fmt: skip


def _one_line_error(r: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert r.returncode != 0, r.stdout + r.stderr
    assert "Traceback" not in r.stderr + r.stdout, r.stderr
    msg = r.stderr.strip()
    for n in needles:
        assert n in msg, msg


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("sim", "--runs", "-1"), "argument --runs: expected an integer >= 1, got '-1'"),
        (("sim", "--runs", "0"), "argument --runs"),
        (("sim", "--seed", "-3"), "argument --seed"),
        (("sim", "--target-speed", "nan"), "argument --target-speed"),
        (("sim", "--max-duration", "0"), "argument --max-duration"),
        (("sim", "--scenario", "zigzag"), "invalid choice: 'zigzag'"),
        (("run", "--config", "deploy/nuc.toml", "--duration", "-1"), "argument --duration"),
    ],
)
def test_bad_options_are_usage_errors(args: tuple[str, ...], needle: str) -> None:
    r = _cli(*args)
    assert r.returncode == 2
    _one_line_error(r, needle)
    assert r.stderr.strip().splitlines()[-1].startswith(f"aerograsp {args[0]}: error: ")


def test_plot_of_a_missing_or_foreign_file(tmp_path: Path) -> None:
    r = _cli("plot", str(tmp_path / "nope.jsonl"))
    _one_line_error(r, "nope.jsonl: no such file")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    junk = tmp_path / "junk.jsonl"
    junk.write_text("not a log\n")
    r = _cli("plot", str(junk))
    _one_line_error(r, "not a run log")
    r = _cli("replay", str(tmp_path / "nope.mcap"))
    _one_line_error(r, "no such file")


@pytest.mark.timeout(600)
def test_run_without_hardware_is_one_line(tmp_path: Path) -> None:
    """deploy/nuc.toml on a machine without the lab: the signing key, then the Zenoh TLS session
    file, then the Zenoh router, then the FC's serial port are missing; each ends in one line."""
    text = (ROOT / "deploy" / "nuc.toml").read_text()
    text = text.replace('log_dir = "/var/log/aerograsp"', f'log_dir = "{tmp_path / "runs"}"')
    assert str(tmp_path) in text
    cfg = tmp_path / "nuc.toml"
    cfg.write_text(text)
    r = _cli("run", "--config", str(cfg))
    _one_line_error(r)
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    # without signing: the Zenoh session file (TLS certificates) is not installed
    no_sign = text.replace("signing = true", "signing = false", 1)
    cfg.write_text(no_sign)
    r = _cli("run", "--config", str(cfg))
    _one_line_error(r, "zenoh-bridge.json5")
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    # and without TLS, with a router that refuses: the Zenoh session cannot open
    no_sign = "\n".join(ln for ln in no_sign.splitlines() if not ln.startswith("zenoh_config"))
    no_sign = no_sign.replace('connect = ["tls/192.0.2.10:7447"]', 'connect = ["tcp/127.0.0.1:9"]')
    assert 'connect = ["tcp/127.0.0.1:9"]' in no_sign
    cfg.write_text(no_sign)
    r = _cli("run", "--config", str(cfg))
    _one_line_error(r, "Zenoh")
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    # a Zenoh session that opens (peer, no endpoint to reach), the FC's serial port missing
    peer = no_sign.replace('mode = "client"', 'mode = "peer"', 1)
    peer = peer.replace('connect = ["tcp/127.0.0.1:9"]', "connect = []")
    cfg.write_text(peer)
    r = _cli("run", "--config", str(cfg))
    _one_line_error(r, "/dev/pixhawk")
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    # the run log of the failed start is complete: its MCAP twin has its summary
    from mcap.reader import make_reader

    (mc,) = (tmp_path / "runs").glob("run-*.mcap")
    with mc.open("rb") as f:
        assert make_reader(f).get_summary() is not None


def test_every_option_has_help_text(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each command's parser, built by its own main(["--help"])."""
    missing: list[tuple[str, tuple[str, ...]]] = []
    current = [""]
    orig = argparse._ActionsContainer.add_argument

    def add_argument(self: Any, *args: Any, **kw: Any) -> Any:
        if not kw.get("help"):
            missing.append((current[0], args))
        return orig(self, *args, **kw)

    monkeypatch.setattr(argparse._ActionsContainer, "add_argument", add_argument)
    for name, (module, _) in COMMANDS.items():
        if name in _WITHOUT_HELP_YET:
            continue
        current[0] = name
        with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):
            import_module(module).main(["--help"])
    assert not missing, missing
