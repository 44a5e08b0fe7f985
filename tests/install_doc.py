"""``deploy/INSTALL.md`` as a list of commands, each mapped to a SITL run or skipped with a reason.

:func:`commands` extracts every command line of the page: the lines of its ``sh`` blocks and the
inline code spans that start like a command (``sudo``, ``aerograsp``, ``cat``, ``cd``,
``systemctl``, ``journalctl``, ``param``, a ``deploy/*.sh`` script), ``&&`` chains split into their
parts. :data:`RULES` says what the SITL check does with each: run it (mapped onto the world by
:class:`PathMap`) or skip it, with the reason. A command no rule matches, or a rule no command
matches, fails the check: the page cannot drift from what is run.
"""

from __future__ import annotations

import re
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
INSTALL = ROOT / "deploy" / "INSTALL.md"
COMMAND_WORDS = {"sudo", "aerograsp", "cat", "cd", "systemctl", "journalctl", "param"}


@dataclass(frozen=True)
class DocCommand:
    text: str  # whitespace-normalised
    line: int  # 1-based line of INSTALL.md where it starts


def _is_command(span: str) -> bool:
    """A span that starts like a command and has arguments (``aerograsp plot`` names one)."""
    words = span.split()
    if len(words) < 2:
        return False
    return words[0] in COMMAND_WORDS or words[0].endswith(".sh")


def _split(text: str, line: int) -> list[DocCommand]:
    return [DocCommand(" ".join(p.split()), line) for p in text.split("&&") if p.strip()]


def commands(md: str) -> list[DocCommand]:
    """Every command line of the page ``md``, in order."""
    out: list[DocCommand] = []
    lines = md.splitlines()
    prose: list[tuple[int, str]] = []  # (line number, text) of the current run of prose

    def flush_prose() -> None:
        text = "\n".join(t for _, t in prose)
        starts = [0]
        for _, t in prose:
            starts.append(starts[-1] + len(t) + 1)
        for m in re.finditer(r"`([^`]+)`", text):
            if _is_command(m.group(1)):
                k = max(i for i, s in enumerate(starts[:-1]) if s <= m.start())
                out.extend(_split(m.group(1), prose[k][0]))
        prose.clear()

    fence = False
    for n, ln in enumerate(lines, 1):
        if ln.strip().startswith("```"):
            if not fence:
                flush_prose()
            fence = not fence
            continue
        if fence:
            if ln.strip() and not ln.strip().startswith("#"):
                out.extend(_split(ln, n))
        else:
            prose.append((n, ln))
    flush_prose()
    return out


@dataclass(frozen=True)
class Rule:
    """What the SITL check does with the commands matching ``pattern``: ``run`` with the handler
    ``name``, or skip for ``reason``."""

    name: str
    pattern: str
    run: bool
    reason: str = ""


_NO_ROOT = "needs root and a system user; the check runs as the current user"
RULES: tuple[Rule, ...] = (
    Rule("useradd", r"^sudo useradd ", False, _NO_ROOT),
    Rule("mkdir", r"^sudo mkdir -p ", True),
    Rule("chown", r"^sudo chown aerograsp:", False, _NO_ROOT),
    Rule("clone", r"^sudo git clone ", False, "the checkout under test stands for the clone"),
    Rule("cd", r"^cd /opt/aerograsp$", True),
    Rule(
        "venv",
        r"^sudo python3 -m venv ",
        False,
        "installing into a new venv needs the registry: the project's venv runs the checkout",
    ),
    Rule(
        "pip",
        r"^sudo \.venv/bin/pip install ",
        False,
        "installing into a new venv needs the registry: the project's venv runs the checkout",
    ),
    Rule(
        "udev-rules",
        r"^sudo cp deploy/99-aerograsp\.rules ",
        False,
        "udev rules name USB adapters: the world's devices are a pty and UDP sockets",
    ),
    Rule(
        "udevadm",
        r"^sudo udevadm ",
        False,
        "udev rules name USB adapters: the world's devices are a pty and UDP sockets",
    ),
    Rule(
        "latency-timer",
        r"^cat /sys/bus/usb-serial/",
        False,
        "a USB serial adapter's latency timer: the world's servo bus is a pty",
    ),
    Rule("config", r"^sudo cp deploy/nuc\.toml /etc/aerograsp/nuc\.toml$", True),
    Rule("keys-new", r"aerograsp keys new ", True),
    Rule("keys-provision", r"aerograsp keys provision ", True),
    Rule("check", r"aerograsp run --config \S+ --check$", True),
    Rule("params-check", r"^aerograsp px4-params check ", True),
    Rule("params-apply", r"^aerograsp px4-params apply ", True),
    Rule("params-export", r"^aerograsp px4-params export ", True),
    Rule("param-load", r"^param load ", True),  # MAVProxy's reader: pymavlink's mavparm
    Rule("certs", r"^deploy/zenoh-certs\.sh ", True),
    Rule("relay", r"^aerograsp natnet-relay ", True),
    Rule("subcommand", r"^aerograsp [a-z0-9-]+$", True),  # a name in prose: it must exist
    Rule("calibrate", r"^aerograsp calibrate pivot ", True),
    Rule("doctor", r"^aerograsp doctor --config ", True),
    Rule(
        "unit-install",
        r"^sudo cp deploy/aerograsp\.service ",
        False,
        "installing a systemd unit needs root: the check starts the unit's ExecStart itself",
    ),
    Rule(
        "daemon-reload",
        r"^sudo systemctl daemon-reload$",
        False,
        "systemd: the check starts the unit's ExecStart itself",
    ),
    Rule("enable", r"^sudo systemctl enable --now aerograsp$", True),
    Rule("journal", r"^journalctl ", False, "the journal: the check reads the service's output"),
    Rule("stop", r"^systemctl stop aerograsp$", True),
    Rule("cmd", r"^aerograsp cmd [a-z]+ ", True),
    Rule("run-start", r"^aerograsp run --config \S+ --start$", True),
)


def rule_for(cmd: DocCommand) -> Rule | None:
    hits = [r for r in RULES if re.search(r.pattern, cmd.text)]
    return hits[0] if hits else None


@dataclass
class PathMap:
    """The hardware's paths and addresses → the SITL check's: a fake root for ``/etc/aerograsp``,
    ``/opt/aerograsp`` and ``/var/log/aerograsp``, the world's NatNet server for Motive, loopback
    for the mocap PC."""

    root: Path
    natnet: str = "127.0.0.1:1510"  # host:port of the world's NatNet command socket

    @property
    def etc(self) -> Path:
        return self.root / "etc" / "aerograsp"

    @property
    def opt(self) -> Path:
        return self.root / "opt" / "aerograsp"

    @property
    def logs(self) -> Path:
        return self.root / "var" / "log" / "aerograsp"

    def text(self, s: str) -> str:
        """Paths and placeholders in ``s`` (a command, a config file) mapped."""
        host, port = self.natnet.rsplit(":", 1)
        s = s.replace("--config ...", "--config /etc/aerograsp/nuc.toml")
        s = s.replace("<Motive IP>", f"{host} --command-port {port}")
        s = s.replace("<mocap PC address>", "127.0.0.1")
        s = s.replace("/opt/aerograsp/.venv/bin/aerograsp", "aerograsp")
        for hw, here in (
            ("/etc/aerograsp", self.etc),
            ("/opt/aerograsp", self.opt),
            ("/var/log/aerograsp", self.logs),
        ):
            s = s.replace(hw, str(here))
        return s

    def argv(self, cmd: str) -> list[str]:
        """The command as an argv: ``sudo``/``sudo -u USER`` dropped, ``aerograsp`` as the
        checkout's console script."""
        args = shlex.split(self.text(cmd))
        if args[:2] == ["sudo", "-u"]:
            args = args[3:]
        elif args[:1] == ["sudo"]:
            args = args[1:]
        if args and args[0] == "aerograsp":
            args = [sys.executable, "-m", "bridge.cli", *args[1:]]
        return args


def set_toml(text: str, section: str, key: str, value: str) -> str:
    """``text`` with ``key = ...`` in ``[section]`` set to the TOML ``value`` (its comment kept);
    a key the section lacks is added under its header."""
    head = re.search(rf"^\[{re.escape(section)}\]\s*$", text, re.M)
    if head is None:
        raise KeyError(f"no [{section}] in the config")
    nxt = re.search(r"^\[", text[head.end() :], re.M)
    end = head.end() + (nxt.start() if nxt else len(text) - head.end())
    body = text[head.end() : end]
    pat = re.compile(rf"^({re.escape(key)}\s*=\s*)([^#\n]*?)(\s*(#.*)?)$", re.M)
    if pat.search(body):
        body = pat.sub(lambda m: m.group(1) + value + m.group(3), body, count=1)
    else:
        body = f"\n{key} = {value}" + body
    return text[: head.end()] + body + text[end:]


def exec_start(unit: str) -> str:
    """The ``ExecStart=`` command of a systemd unit's text."""
    m = re.search(r"^ExecStart=(.+)$", unit, re.M)
    if m is None:
        raise KeyError("no ExecStart= in the unit")
    return m.group(1).strip()
