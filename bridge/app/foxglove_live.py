"""A live Foxglove view of a running service: the run log's messages on a Foxglove WebSocket
server (``foxglove-sdk``, the optional extra ``aerograsp[foxglove]``; off by default).

``telemetry.foxglove_ws = "127.0.0.1:8765"`` starts the server; Foxglove connects with
"Open connection → Foxglove WebSocket → ws://127.0.0.1:8765". The channels, schemas and
messages are the MCAP log's (:mod:`bridge.app.mcap_log`), so a layout made on a recorded run
works live and the other way round. Bind to loopback unless the lab network is trusted: the
server has no authentication.
"""

from __future__ import annotations

import json
from typing import Any

from bridge.app.mcap_log import CHANNELS, SCHEMAS, record_messages
from bridge.errors import ConfigError


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` → (host, port); ConfigError if malformed (port 0 = any free port)."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"telemetry.foxglove_ws: expected HOST:PORT, got {text!r}")
    return host.strip("[]"), int(port)


class FoxgloveLive:
    """A Foxglove WebSocket server with the run log's channels; :meth:`write` logs a record."""

    def __init__(self, listen: str) -> None:
        try:
            import foxglove
        except ImportError:
            raise ConfigError(
                "telemetry.foxglove_ws needs foxglove-sdk (pip install 'aerograsp[foxglove]')"
            ) from None
        host, port = parse_listen(listen)
        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(
                name="aerograsp", host=host, port=port, context=self._ctx
            )
        except Exception as e:  # the SDK's own error type: an address in use, a bad host
            raise ConfigError(f"telemetry.foxglove_ws {listen}: cannot listen ({e})") from e
        self._channels = {
            topic: foxglove.Channel(
                topic,
                schema=foxglove.Schema(
                    name=name,
                    encoding="jsonschema",
                    data=json.dumps(SCHEMAS[name], separators=(",", ":")).encode("utf-8"),
                ),
                message_encoding="json",
                context=self._ctx,
            )
            for topic, name in CHANNELS.items()
        }

    @property
    def port(self) -> int:
        return int(self._server.port)

    def write(self, rec: dict[str, Any], line: str) -> None:
        for topic, t_ns, data in record_messages(rec, line):
            self._channels[topic].log(data, log_time=t_ns)

    def close(self) -> None:
        self._server.stop()
