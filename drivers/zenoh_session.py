"""Open a Zenoh session from explicit endpoints (no multicast scouting).

The project never relies on multicast discovery: every process names the endpoints it listens on
and connects to (``tcp/127.0.0.1:7447`` …), so the same configuration works on a lab network with
multicast disabled and on CI runners. Peer mode connects sessions directly; client mode goes
through a router (a Zenoh session in ``"router"`` mode or ``zenohd``).

A lab session also loads a Zenoh JSON5 config file (``config_file``, see ``deploy/zenoh-*.json5``):
the TLS certificates of mutual TLS (``transport/link/tls``) and, on the router, the access
control. Mode and endpoints given here go over the file's; multicast scouting is off either way.
TLS files the config names must exist and be readable, or :class:`ConfigError` says which.

Zenoh has no asyncio API: subscriber callbacks run on a Zenoh-owned thread (docs/dependencies.md). Keep them
tiny and hand the bytes to the event loop with ``loop.call_soon_threadsafe``.
"""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import zenoh

from bridge.errors import ConfigError, LinkError

MODES = ("peer", "client", "router")
# The certificate and key paths of transport/link/tls (Zenoh 1.x).
TLS_FILE_KEYS = (
    "root_ca_certificate",
    "listen_private_key",
    "listen_certificate",
    "connect_private_key",
    "connect_certificate",
)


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
    mode: str | None = "peer",
    listen: Iterable[str] | None = (),
    connect: Iterable[str] | None = (),
    extra: Mapping[str, Any] | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """A :class:`zenoh.Config` with multicast scouting off and the given endpoints.

    ``config_file``: a Zenoh JSON5 config to start from; ``mode``, ``listen`` or ``connect``
    given as None keep the file's. ``extra`` maps config paths (``"transport/link/tx/..."``) to
    JSON-able values, applied last.
    """
    if mode is not None and mode not in MODES:
        raise ConfigError(f"zenoh mode {mode!r} is not one of {MODES}")
    for ep in [*(listen or ()), *(connect or ())]:
        if not isinstance(ep, str) or "/" not in ep:
            raise ConfigError(f"zenoh endpoint {ep!r} is not like 'tcp/127.0.0.1:7447'")
    if config_file is not None:
        conf = _from_file(Path(config_file))
    else:
        conf = zenoh.Config()
        mode = mode or "peer"
        listen, connect = listen or (), connect or ()
    try:
        if mode is not None:
            conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        if listen is not None:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect is not None:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        for key, value in (extra or {}).items():
            conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as e:
        raise ConfigError(f"zenoh config: {e}") from None
    view = {k: json.loads(conf.get_json(k)) for k in ("mode", "listen", "connect")}
    view["tls"] = json.loads(conf.get_json("transport/link/tls"))
    if view["mode"] == "client" and not _endpoints(view, "connect"):
        raise ConfigError("zenoh client mode needs at least one connect endpoint")
    for ep in _endpoints(view, "listen"):
        if "/[::]:" in ep or "/0.0.0.0:" in ep:
            # Zenoh's default when a file names no listener; lab sessions name their interface
            raise ConfigError(
                f"zenoh listen endpoint {ep}: listen on a named address (loopback or the lab "
                "network), not on every interface"
            )
    _check_tls(view, config_file)
    return conf


def _from_file(p: Path) -> zenoh.Config:
    if not p.is_file():
        raise ConfigError(f"zenoh config {p}: no such file")
    try:
        return zenoh.Config.from_file(str(p))
    except zenoh.ZError as e:
        raise ConfigError(f"zenoh config {p}: {e}") from None


def _endpoints(view: dict[str, Any], which: str) -> list[str]:
    eps = (view.get(which) or {}).get("endpoints") or []
    if isinstance(eps, dict):  # per-mode form: {router: [...], peer: [...], client: [...]}
        eps = eps.get(view.get("mode") or "peer", [])
    return [str(e) for e in eps]


def _check_tls(view: dict[str, Any], config_file: str | Path | None) -> None:
    """TLS endpoints need the TLS files, and those must be there (Zenoh's own error does not
    say which file is missing)."""
    tls = view.get("tls") or {}
    where = f"zenoh config {config_file}" if config_file is not None else "zenoh config"
    for key in TLS_FILE_KEYS:
        path = tls.get(key)
        if path and not os.access(str(path), os.R_OK):
            raise ConfigError(f"{where}: transport/link/tls/{key}: cannot read {path}")
    uses_tls = any(
        e.startswith("tls/") for e in _endpoints(view, "listen") + _endpoints(view, "connect")
    )
    if uses_tls and not tls.get("root_ca_certificate"):
        raise ConfigError(f"{where}: tls/ endpoints need transport/link/tls/root_ca_certificate")


def open_session(
    mode: str | None = "peer",
    listen: Iterable[str] | None = (),
    connect: Iterable[str] | None = (),
    extra: Mapping[str, Any] | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Session:
    """Open a session (blocking, a few ms on loopback). Close it with ``session.close()``.

    Raises :class:`ConfigError` for a bad config, :class:`LinkError` (naming the endpoints) when
    Zenoh cannot open it (a client whose router does not answer, an endpoint already taken, a
    certificate it refuses)."""
    conf = make_config(mode, listen, connect, extra, config_file)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        # Zenoh's text ends with the Rust source location: keep the reason only
        why = (str(e).strip().splitlines() or [repr(e)])[0].split("  at ")[0].strip(" '\"")
        raise LinkError(
            f"cannot open a Zenoh {mode or 'configured'} session (connect "
            f"{list(connect or [])}, listen {list(listen or [])}): {why}"
        ) from e


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/HOST:PORT`` with a port that was free a moment ago (tests, demos)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = s.getsockname()[1]
    return f"tcp/{host}:{port}"
