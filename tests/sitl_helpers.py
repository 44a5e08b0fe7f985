"""Shared pieces of the tests that run ``aerograsp run`` against a SITL world process."""

from __future__ import annotations

import json
import socket
from pathlib import Path
from typing import Any


def free_port(kind: int) -> int:
    """A loopback port of ``kind`` (SOCK_DGRAM / SOCK_STREAM) that was free a moment ago."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def bridge_config(ep: dict[str, Any], log_dir: Path, extra: str = "") -> str:
    """An ``aerograsp run`` TOML config for the world's endpoints ``ep`` (unsigned MAVLink, the
    world's pty and Zenoh listener), with ``extra`` TOML sections appended."""
    cal = ep["calibration"]
    return f"""
[vehicle]
backend = "pymavlink"
url = "{ep["mavlink"]["bridge_url"]}"
signing = false

[arm]
backend = "dynamixel"
port = "{ep["arm_pty"]}"
baud = 4000000

[mocap]
backend = "zenoh"
mode = "peer"
connect = {json.dumps(ep["zenoh_listen"])}
up_axis = "{cal["up_axis"]}"
vehicle_pivot_B = {json.dumps(cal["vehicle_pivot_B"])}

[telemetry]
log_dir = "{log_dir}"
{extra}
"""
