"""``aerograsp cmd start|pause|resume|abort|release``: an operator command to a running service.

The command goes as UTF-8 text on the service's ``telemetry.command_key`` (default
``aerograsp/cmd``). The service logs every command it accepts as a ``command`` event, which it
publishes on ``<telemetry.key_prefix>/event``: that record is the acknowledgement this command
waits for (``--timeout``), then it prints the phase of the next telemetry tick. Exit 0 when
acknowledged, 1 when no service answered, 2 on a usage or config error.

With ``--zenoh-config FILE`` the session is the file's (mode, endpoints, TLS): in the lab an
operator's ``deploy/zenoh-operator.json5``, as the router's access control lets only the
``operator`` identity put on ``aerograsp/cmd``. Otherwise the session reaches the service the way
its config says (over ``mocap.zenoh_config`` when it names one): it connects to the service's
``[mocap]`` listen endpoints (a wildcard address as loopback) and to its connect endpoints (a
router, in client mode), or to the endpoints given with ``--zenoh-connect``. Zenoh peers do not
forward for each other: in peer mode the service must listen on an endpoint for this to reach it
(``mocap.listen``); two peers that only share a third one (the SITL world's session) do not hear
each other. Multicast scouting is off, as everywhere.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from typing import Any

from bridge.app.mission import Command
from bridge.errors import AerograspError

PROG = "aerograsp cmd"


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=PROG,
        description="Send an operator command to a running bridge service over Zenoh and wait "
        "for its acknowledgement.",
    )
    ap.add_argument(
        "command",
        choices=[c.value for c in Command],
        help="start the mission, pause (hold where you are), resume, abort (land), or release "
        "(in fc_control: the bridge lets go of the vehicle)",
    )
    ap.add_argument(
        "--config",
        metavar="FILE",
        help="the service's config: Zenoh endpoints from [mocap], keys from [telemetry]",
    )
    ap.add_argument(
        "--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; replaces the config's)",
    )  # fmt: skip
    ap.add_argument(
        "--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
        help="endpoint to listen on (repeatable)",
    )  # fmt: skip
    ap.add_argument(
        "--zenoh-config", metavar="FILE", default=None,
        help="Zenoh JSON5 session file (an operator's: deploy/zenoh-operator.json5, mutual TLS "
        "as 'operator', the one identity the lab router lets put commands); default the "
        "config's mocap.zenoh_config",
    )  # fmt: skip
    ap.add_argument(
        "--zenoh-mode", choices=("peer", "client"), default=None,
        help="Zenoh session mode (default: the config's, else peer)",
    )  # fmt: skip
    ap.add_argument(
        "--timeout", type=float, default=3.0, metavar="S",
        help="seconds to wait for the service's acknowledgement (default 3)",
    )  # fmt: skip
    ap.add_argument(
        "--no-wait", action="store_true", help="send and exit without waiting for an ack"
    )
    return ap


def reachable(endpoint: str) -> str:
    """A listen endpoint as a client connects to it: a wildcard address becomes loopback."""
    for wild, here in (("/0.0.0.0:", "/127.0.0.1:"), ("/[::]:", "/[::1]:")):
        endpoint = endpoint.replace(wild, here)
    return endpoint


class _Watch:
    """The first ``command`` event for ``cmd`` and the first tick after it (Zenoh thread)."""

    def __init__(self, cmd: str) -> None:
        self.cmd = cmd
        self.ack: dict[str, Any] | None = None
        self.tick: dict[str, Any] | None = None
        self.acked = threading.Event()
        self.ticked = threading.Event()

    def on_event(self, payload: bytes) -> None:
        try:
            rec = json.loads(payload)
        except ValueError:
            return
        mine = isinstance(rec, dict) and rec.get("command") == self.cmd
        if mine and rec.get("what") == "command" and self.ack is None:
            self.ack = rec
            self.acked.set()

    def on_tick(self, payload: bytes) -> None:
        if self.ack is None or self.tick is not None:
            return
        try:
            rec = json.loads(payload)
        except ValueError:
            return
        if isinstance(rec, dict):
            self.tick = rec
            self.ticked.set()


def send(session: Any, command: str, command_key: str, key_prefix: str, timeout_s: float) -> _Watch:
    """Put ``command`` on ``command_key``; wait up to ``timeout_s`` for the service's ack."""
    w = _Watch(command)
    subs = [
        session.declare_subscriber(
            f"{key_prefix}/event", lambda s: w.on_event(bytes(s.payload.to_bytes()))
        ),
        session.declare_subscriber(
            f"{key_prefix}/tick", lambda s: w.on_tick(bytes(s.payload.to_bytes()))
        ),
    ]
    try:
        # subscribers must be known to the service's session before the command goes out, or
        # its ack could pass unseen: a short settle, then the put
        pub = session.declare_publisher(command_key)
        t_end = time.monotonic() + min(1.0, timeout_s)
        while not pub.matching_status.matching and time.monotonic() < t_end:
            time.sleep(0.01)
        pub.put(command.encode("utf-8"))
        if timeout_s > 0 and w.acked.wait(timeout_s):
            w.ticked.wait(min(1.0, timeout_s))
        pub.undeclare()
    finally:
        for s in subs:
            s.undeclare()
    return w


def main(argv: list[str]) -> int:
    a = _parser().parse_args(argv)
    if not a.timeout >= 0:
        print(f"{PROG}: --timeout must be >= 0", file=sys.stderr)
        return 2
    from bridge.app import config as cfgmod
    from drivers.zenoh_session import open_session

    try:
        cfg = cfgmod.load(a.config) if a.config else cfgmod.from_dict({})
        m, tel = cfg.mocap, cfg.telemetry
        zconf = a.zenoh_config or m.zenoh_config or None
        if a.zenoh_config is not None and not a.zenoh_connect:
            connect: list[str] | None = None  # the session file's endpoints
        else:
            connect = a.zenoh_connect or [reachable(e) for e in m.listen] + list(m.connect)
        listen = list(a.zenoh_listen)
        if not connect and not listen and a.zenoh_config is None:
            print(
                f"{PROG}: no Zenoh endpoint: give --config or --zenoh-connect "
                "(multicast scouting is off)",
                file=sys.stderr,
            )
            return 2
        mode = a.zenoh_mode or (None if a.zenoh_config is not None else m.mode)
        session = open_session(mode, listen, connect, config_file=zconf)
    except AerograspError as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 2
    try:
        w = send(
            session, a.command, tel.command_key, tel.key_prefix, 0.0 if a.no_wait else a.timeout
        )
    finally:
        session.close()  # type: ignore[no-untyped-call]
    if a.no_wait:
        print(f"sent {a.command!r} on {tel.command_key}")
        return 0
    if w.ack is None:
        print(
            f"{PROG}: sent {a.command!r} on {tel.command_key}, no acknowledgement on "
            f"{tel.key_prefix}/event within {a.timeout:g} s (is the service running, on this "
            "Zenoh network?)",
            file=sys.stderr,
        )
        return 1
    line = f"{a.command}: acknowledged by the service at t = {float(w.ack.get('t', 0.0)):.2f} s"
    if w.tick is not None:
        line += f"; phase {w.tick.get('phase')}"
    print(line)
    return 0
