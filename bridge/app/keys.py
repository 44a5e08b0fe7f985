"""``aerograsp keys``: MAVLink 2 signing keys for the bridge and its flight controller.

``aerograsp keys new --out FILE`` writes a fresh random key (64 hex digits, mode 0600).
``aerograsp keys provision --config F [--key FILE] [--old-key FILE] [--url URL]`` sends it to
the FC in SETUP_SIGNING, then listens with the new key and succeeds only once a HEARTBEAT signed
with it arrives (SETUP_SIGNING has no acknowledgement; the FC signing is the proof). A FC with
no key takes an unsigned SETUP_SIGNING; one that already signs needs it signed with its current
key (``--old-key``), as PX4 does. The key crosses the link in the clear: provision over USB or a
cable, never over a radio.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from pathlib import Path
from typing import Any

from bridge.app import config as cfgmod
from bridge.errors import AerograspError, ConfigError, DeviceTimeout
from drivers.vehicle import mavlink_link as ml
from drivers.vehicle import signing


async def provision(
    url: str,
    key: bytes,
    *,
    old_key: bytes | None = None,
    baud: int = 921600,
    link_id: int = 0,
    timeout_s: float = 5.0,
    resend_s: float = 0.5,
) -> tuple[int, int]:
    """Provision ``key`` on the autopilot at ``url``; returns its (system, component).

    Raises DeviceTimeout when no autopilot answers, or it never signs with ``key``."""
    heartbeats: asyncio.Queue[Any] = asyncio.Queue()

    def on_message(m: Any, _t: float) -> None:
        if m.get_type() == "HEARTBEAT" and ml.heartbeat_is_autopilot(m):
            heartbeats.put_nowait(m)

    link = ml.MavlinkLink(url, on_message, time.monotonic, baud=baud, signing_key=old_key,
                          signing_link_id=link_id)  # fmt: skip
    await link.open()
    try:
        try:
            hb = await asyncio.wait_for(heartbeats.get(), timeout_s)
        except TimeoutError:
            raise DeviceTimeout(f"no autopilot HEARTBEAT on {url} within {timeout_s} s") from None
        sysid, compid = hb.get_srcSystem(), hb.get_srcComponent()
        link.send(signing.setup_signing_message(key, sysid, compid))
        # From here only frames signed with the new key get through.
        link.set_signing(key, link_id)
        while not heartbeats.empty():
            heartbeats.get_nowait()
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DeviceTimeout(
                    f"system {sysid} did not start signing with the key within {timeout_s} s "
                    f"({link.counters.rx_unsigned} unsigned, {link.counters.rx_bad_signature} "
                    "badly signed frames); a FC that already signs needs --old-key"
                )
            try:
                await asyncio.wait_for(heartbeats.get(), min(resend_s, left))
                return sysid, compid
            except TimeoutError:
                link.send(signing.setup_signing_message(key, sysid, compid))
    finally:
        await link.close()


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="aerograsp keys", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    new = sub.add_parser("new", help="write a new random signing key (mode 0600)")
    new.add_argument("--out", required=True, help="key file to create")
    new.add_argument("--force", action="store_true", help="replace an existing file")
    pro = sub.add_parser("provision", help="send the signing key to the FC (SETUP_SIGNING)")
    pro.add_argument("--config", required=True, help="bridge config: url, baud and key file")
    pro.add_argument("--key", help="key file (default: vehicle.signing_key_file)")
    pro.add_argument("--old-key", help="the FC's current key, if it already signs")
    pro.add_argument("--url", help="MAVLink connection (default: vehicle.url)")
    pro.add_argument("--timeout", type=float, default=5.0, help="seconds per step (default 5)")
    a = ap.parse_args(argv)
    try:
        if a.cmd == "new":
            signing.write_key_file(a.out, signing.new_key(), overwrite=a.force)
            print(f"{a.out}: new MAVLink signing key (mode 0600)")
            return 0
        cfg = cfgmod.load(a.config)
        key_file = a.key or cfg.vehicle.signing_key_file
        key = signing.read_key_file(key_file)
        old = signing.read_key_file(a.old_key) if a.old_key else None
        url = a.url or cfg.vehicle.url
        sysid, compid = asyncio.run(
            provision(url, key, old_key=old, baud=cfg.vehicle.baud,
                      link_id=cfg.vehicle.signing_link_id, timeout_s=a.timeout)
        )  # fmt: skip
    except ConfigError as e:
        print(f"aerograsp keys: {e}", file=sys.stderr)
        return 2
    except AerograspError as e:
        print(f"aerograsp keys: {e}", file=sys.stderr)
        return 1
    print(f"system {sysid}/{compid} on {url} signs with {Path(key_file)}")
    return 0
