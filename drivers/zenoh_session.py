"""Open a Zenoh session from explicit endpoints (no multicast scouting).

The project never relies on multicast discovery: every process names the endpoints it listens on
and connects to (``tcp/127.0.0.1:7447`` …), so the same configuration works on a lab network with
multicast disabled and on CI runners. Peer mode connects sessions directly; client mode goes
through a router (a Zenoh session in ``"router"`` mode or ``zenohd``).

Zenoh has no asyncio API: subscriber callbacks run on a Zenoh-owned thread (FACTS.md). Keep them
tiny and hand the bytes to the event loop with ``loop.call_soon_threadsafe``.
"""

from __future__ import annotations

import json
import socket
from collections.abc import Iterable, Mapping
from typing import Any

import zenoh

from bridge.errors import ConfigError, LinkError

MODES = ("peer", "client", "router")


# A lockstep SITL pair (the world and the bridge that follows its clock) only ever gets slower on
# a loaded machine. Zenoh closes a link whose blocking publisher has waited 5 s for the peer to
# read (transport/link/tx/queue/congestion_control/block/wait_before_close, in µs): on a starved
# machine that dropped the bridge's session mid-run, the world took the follower for dead and
# ran on at the wall clock's pace. In lockstep a slow peer is not a dead one (its liveliness
# token, kept by Zenoh's lease, says when it is).
LOCKSTEP_EXTRA: dict[str, Any] = {
    "transport/link/tx/queue/congestion_control/block/wait_before_close": 24 * 3600 * 10**6,
}


def make_config(
    mode: str = "peer",
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A :class:`zenoh.Config` with multicast scouting off and the given endpoints.

    ``extra`` maps config paths (``"transport/link/tx/queue/..."``) to JSON-able values.
    """
    if mode not in MODES:
        raise ConfigError(f"zenoh mode {mode!r} is not one of {MODES}")
    listen = list(listen)
    connect = list(connect)
    for ep in [*listen, *connect]:
        if not isinstance(ep, str) or "/" not in ep:
            raise ConfigError(f"zenoh endpoint {ep!r} is not like 'tcp/127.0.0.1:7447'")
    if mode == "client" and not connect:
        raise ConfigError("zenoh client mode needs at least one connect endpoint")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    for key, value in (extra or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def open_session(
    mode: str = "peer",
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Session:
    """Open a session (blocking, a few ms on loopback). Close it with ``session.close()``.

    LinkError (naming the endpoints) when Zenoh cannot: a client whose router does not answer,
    a listen endpoint already taken."""
    conf = make_config(mode, listen, connect, extra)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        # Zenoh's text ends with the Rust source location: keep the reason only
        why = (str(e).strip().splitlines() or [repr(e)])[0].split("  at ")[0].strip(" '\"")
        raise LinkError(
            f"cannot open a Zenoh {mode} session (connect {list(connect)}, listen "
            f"{list(listen)}): {why}"
        ) from e


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/HOST:PORT`` with a port that was free a moment ago (tests, demos)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = s.getsockname()[1]
    return f"tcp/{host}:{port}"
