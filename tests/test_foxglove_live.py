"""The live Foxglove view: RunLog records on a Foxglove WebSocket server (foxglove-sdk), read by a
minimal client of the Foxglove WebSocket protocol over a real loopback TCP connection."""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("foxglove")

from bridge.app.foxglove_live import FoxgloveLive, parse_listen
from bridge.app.mcap_log import CHANNELS
from bridge.app.telemetry import RunLog
from bridge.errors import ConfigError


class WsClient:
    """RFC 6455 client, just enough for the Foxglove protocol: text (JSON) and binary frames."""

    def __init__(self, port: int, subprotocol: str = "foxglove.sdk.v1") -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {subprotocol}\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            assert chunk, "closed during the handshake"
            head += chunk
        status, _, self._buf = head.partition(b"\r\n\r\n")
        assert status.startswith(b"HTTP/1.1 101"), status

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(65536)
            assert chunk, "connection closed"
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def recv(self) -> tuple[int, bytes]:
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._read(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._read(8))[0]
        return b0 & 0x0F, self._read(n)

    def send_text(self, obj: Any) -> None:
        data = json.dumps(obj).encode()
        mask = os.urandom(4)
        head = bytes([0x81]) + (
            bytes([0x80 | len(data)])
            if len(data) < 126
            else bytes([0x80 | 126]) + struct.pack(">H", len(data))
        )
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def close(self) -> None:
        self.sock.close()


def test_listen_address_is_checked() -> None:
    assert parse_listen("127.0.0.1:8765") == ("127.0.0.1", 8765)
    for bad in ("8765", "127.0.0.1:", "127.0.0.1:99999", ":80"):
        with pytest.raises(ConfigError):
            parse_listen(bad)


@pytest.mark.timeout(300)
def test_a_client_sees_the_channels_and_the_runs_poses(tmp_path: Path) -> None:
    live = FoxgloveLive("127.0.0.1:0")
    log = RunLog(tmp_path / "run.jsonl", {"seed": 1}, live=live)
    cl = WsClient(live.port)
    try:
        channels: dict[str, dict[str, Any]] = {}
        t_end = time.monotonic() + 60  # liveness bound
        while len(channels) < len(CHANNELS) and time.monotonic() < t_end:
            op, data = cl.recv()
            if op == 1:
                msg = json.loads(data)
                if msg.get("op") == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"]})
        assert set(CHANNELS) <= set(channels)
        pose_ch = channels["/vehicle/pose"]
        assert (pose_ch["encoding"], pose_ch["schemaName"]) == ("json", "foxglove.PoseInFrame")
        assert pose_ch.get("schemaEncoding", "jsonschema") == "jsonschema"
        cl.send_text({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": pose_ch["id"]}]})
        # ticks until one reaches the new subscription (earlier ones went to no subscriber)
        got = None
        k = 0
        while got is None and time.monotonic() < t_end:
            k += 1
            log.tick(t=0.05 * k, phase="track", p_b_I=np.array([1.0, -2.0, -1.5 - 0.01 * k]),
                     euler=np.zeros(3))  # fmt: skip
            cl.sock.settimeout(0.2)
            try:
                while True:
                    op, data = cl.recv()
                    if op == 2 and data[0] == 0x01:  # MessageData
                        sub_id, t_ns = struct.unpack_from("<IQ", data, 1)
                        got = (sub_id, t_ns, json.loads(data[13:]))
                        break
            except TimeoutError:
                continue
        assert got is not None, "no message on the subscription"
        sub_id, t_ns, msg = got
        assert sub_id == 7
        k_msg = round(t_ns / 0.05e9)
        assert msg["frame_id"] == "ned"
        p = msg["pose"]["position"]
        assert [p["x"], p["y"], p["z"]] == pytest.approx([1.0, -2.0, -1.5 - 0.01 * k_msg])
    finally:
        cl.close()
        log.close()


def test_the_config_switch_builds_the_view() -> None:
    from bridge.app import config as cfgmod
    from bridge.app.service import live_view

    assert live_view(cfgmod.from_dict({})) is None  # off by default
    with pytest.raises(ConfigError, match="foxglove_ws"):
        cfgmod.from_dict({"telemetry": {"foxglove_ws": "nowhere"}})
    v = live_view(cfgmod.from_dict({"telemetry": {"foxglove_ws": "127.0.0.1:0"}}))
    assert v is not None and v.port > 0
    v.close()
