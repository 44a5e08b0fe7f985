"""NatNet → Zenoh relay (``aerograsp natnet-relay``): runs next to Motive (or on the NUC).

It speaks NatNet to Motive over UDP — **unicast by default**: a command socket sends NAT_CONNECT
to the server's command port (1510), reads NAT_SERVERINFO (NatNet version, high-resolution clock
frequency), requests the model definitions (rigid-body names ↔ streaming ids), keeps the
connection alive with NAT_KEEPALIVE, and receives the frames of data that Motive unicasts back to
it. With ``--multicast GROUP`` it also joins the group on ``--data-port`` (1511). Each rigid body
of each frame goes out on Zenoh as payload v1 (:mod:`drivers.mocap.payload`) on
``aerograsp/mocap/v1/rigid_body/<name>`` — position and quaternion as Motive streams them (its up
axis is a streaming setting that NatNet does not carry: pass ``--up-axis``), ``t_transmit`` and the
latencies from the frame's high-resolution stamps.

Motive names may contain characters a Zenoh key chunk cannot (``Rigid Body 1``): they are
published under :func:`key_name` (disallowed characters → ``_``).

The relay re-requests model definitions when a frame says "tracked models changed" or when an
unknown streaming id shows up (rate-limited), and reconnects when the server falls silent.
Counters (``relay.counters``) are printed every ``--stats-interval`` seconds.

Example::

    aerograsp natnet-relay --server 192.168.1.10 --local 192.168.1.20 \\
        --zenoh-connect tcp/192.168.1.30:7447 --up-axis y

In the lab the relay runs inside the Zenoh router, with mutual TLS and access control::

    aerograsp natnet-relay --server 192.168.1.10 --zenoh-config /etc/aerograsp/zenoh-router.json5
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import re
import signal
import socket
import struct
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from bridge.errors import AerograspError, ProtocolError
from drivers.mocap import natnet as nn
from drivers.mocap import payload as pl

log = logging.getLogger(__name__)

_BAD_KEY_CHARS = re.compile(r"[/*$?#\s]")


def key_name(motive_name: str) -> str:
    """A Motive rigid-body name as a Zenoh key chunk."""
    s = _BAD_KEY_CHARS.sub("_", motive_name)
    return s or "_"


@dataclass
class RelayConfig:
    server: str = "127.0.0.1"
    command_port: int = 1510
    local_address: str = "127.0.0.1"  # interface the command socket binds (port: ephemeral)
    multicast_group: str | None = None  # off unless configured
    data_port: int = 1511  # multicast data port (only used with multicast_group)
    up_axis: str = "y"  # Motive's streaming up axis: "y" or "z"
    bodies: tuple[str, ...] = ()  # relay only these Motive names (empty = all)
    keepalive_s: float = 1.0
    retry_s: float = 1.0  # NAT_CONNECT / model definition retries
    silence_reconnect_s: float = 3.0  # no datagram for this long → reconnect
    modeldef_min_interval_s: float = 1.0


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, relay: NatNetRelay) -> None:
        self.relay = relay

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self.relay._on_datagram(data)

    def error_received(self, exc: Exception) -> None:  # ICMP unreachable while Motive is down
        self.relay.counters["socket_errors"] += 1


class NatNetRelay:
    """Asyncio NatNet client that republishes rigid bodies through ``publish(key_name, payload)``.

    ``publish`` defaults to a Zenoh session's publishers when ``zenoh_session`` is given."""

    def __init__(
        self,
        config: RelayConfig,
        *,
        zenoh_session: Any = None,
        publish: Callable[[str, bytes], None] | None = None,
    ) -> None:
        if config.up_axis not in ("y", "z"):
            raise ValueError("up_axis must be 'y' or 'z'")
        if publish is None and zenoh_session is None:
            raise ValueError("give a zenoh_session or a publish callable")
        self.cfg = config
        self._session = zenoh_session
        self._publish = publish or self._zenoh_put
        self._publishers: dict[str, Any] = {}
        self.counters: Counter[str] = Counter()
        self.server_info: nn.ServerInfo | None = None
        self.names: dict[int, str] | None = None
        self._version: nn.Version | None = None
        self._transport: asyncio.DatagramTransport | None = None
        self._mcast: asyncio.DatagramTransport | None = None
        self._last_rx = -math.inf
        self._last_modeldef_req = -math.inf
        self._connected = asyncio.Event()
        self._have_names = asyncio.Event()
        self.last_frame_number: int | None = None

    # --- public -----------------------------------------------------------------------------

    @property
    def local_address(self) -> tuple[str, int]:
        if self._transport is None:
            raise RuntimeError("relay not started")
        host, port = self._transport.get_extra_info("sockname")[:2]
        return str(host), int(port)

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        t, _ = await loop.create_datagram_endpoint(
            lambda: _Proto(self), local_addr=(self.cfg.local_address, 0), family=socket.AF_INET
        )
        self._transport = t
        if self.cfg.multicast_group:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("", self.cfg.data_port))
            mreq = struct.pack(
                "4s4s",
                socket.inet_aton(self.cfg.multicast_group),
                socket.inet_aton(self.cfg.local_address),
            )
            s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            m, _ = await loop.create_datagram_endpoint(lambda: _Proto(self), sock=s)
            self._mcast = m

    async def run(self, stop: asyncio.Event) -> None:
        """Connect, keep alive, reconnect, until ``stop`` is set."""
        if self._transport is None:
            await self.start()
        next_connect = next_keepalive = next_modeldef = 0.0
        try:
            while not stop.is_set():
                now = time.monotonic()
                if (
                    self.server_info is not None
                    and now - self._last_rx > self.cfg.silence_reconnect_s
                ):
                    log.warning(
                        "NatNet server silent for %.1f s: reconnecting", now - self._last_rx
                    )
                    self.counters["reconnects"] += 1
                    self.server_info = None
                    self._version = None
                    self._connected.clear()
                if self.server_info is None and now >= next_connect:
                    self._send(nn.encode_connect(nn.ConnectRequest("Ping", (4, 1, 0, 0))))
                    self.counters["connect_sent"] += 1
                    next_connect = now + self.cfg.retry_s
                    self._last_rx = now  # the silence timer starts at the request
                if self.server_info is not None and self.names is None and now >= next_modeldef:
                    self._request_modeldef(force=True)
                    next_modeldef = now + self.cfg.retry_s
                if self.server_info is not None and now >= next_keepalive:
                    self._send(nn.encode_empty(nn.MessageId.KEEPALIVE))
                    next_keepalive = now + self.cfg.keepalive_s
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), 0.05)
        finally:
            self.close()

    async def wait_ready(self, timeout: float = 5.0) -> None:
        """Until the server answered and the rigid-body names are known."""
        await asyncio.wait_for(self._have_names.wait(), timeout)

    def close(self) -> None:
        if self._transport is not None:
            if self.server_info is not None:
                with contextlib.suppress(OSError):
                    self._send(nn.encode_empty(nn.MessageId.DISCONNECT))
            self._transport.close()
            self._transport = None
        if self._mcast is not None:
            self._mcast.close()
            self._mcast = None
        for p in self._publishers.values():
            with contextlib.suppress(Exception):
                p.undeclare()
        self._publishers.clear()

    # --- internals --------------------------------------------------------------------------

    def _send(self, packet: bytes) -> None:
        if self._transport is not None:
            self._transport.sendto(packet, (self.cfg.server, self.cfg.command_port))

    def _request_modeldef(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_modeldef_req >= self.cfg.modeldef_min_interval_s:
            self._last_modeldef_req = now
            self._send(nn.encode_empty(nn.MessageId.REQUEST_MODELDEF))
            self.counters["modeldef_requests"] += 1

    def _zenoh_put(self, name: str, payload: bytes) -> None:
        pub = self._publishers.get(name)
        if pub is None:
            pub = self._session.declare_publisher(pl.key_for(name))
            self._publishers[name] = pub
        pub.put(payload)

    def _on_datagram(self, data: bytes) -> None:
        self._last_rx = time.monotonic()
        self.counters["datagrams"] += 1
        try:
            mid, payload = nn.decode_packet(data)
            if mid == nn.MessageId.FRAMEOFDATA:
                self._on_frame(payload)
            elif mid == nn.MessageId.SERVERINFO:
                self._on_server_info(nn.decode_server_info(payload))
            elif mid == nn.MessageId.MODELDEF:
                if self._version is None:
                    self.counters["modeldef_before_serverinfo"] += 1
                    return
                self._on_modeldef(nn.decode_model_def(payload, self._version))
            elif mid in (nn.MessageId.RESPONSE, nn.MessageId.MESSAGESTRING):
                log.info("NatNet server says: %s", nn.decode_string(payload))
            else:
                self.counters[f"ignored_message_{mid}"] += 1
        except ProtocolError as e:
            self.counters["decode_errors"] += 1
            log.debug("NatNet decode error: %s", e)

    def _on_server_info(self, si: nn.ServerInfo) -> None:
        first = self.server_info is None
        self.server_info = si
        self._version = si.version
        self._connected.set()
        if first:
            log.info(
                "NatNet server %s %s, NatNet %d.%d, clock %d Hz",
                si.app_name,
                ".".join(map(str, si.app_version)),
                *si.version,
                si.high_res_clock_frequency,
            )
            self._request_modeldef(force=True)

    def _on_modeldef(self, descs: list[nn.Description]) -> None:
        self.names = nn.rigid_body_names(descs)
        self.counters["modeldefs"] += 1
        log.info("NatNet rigid bodies: %s", self.names)
        self._have_names.set()

    def _on_frame(self, payload: bytes) -> None:
        if self._version is None or self.server_info is None:
            self.counters["frames_before_serverinfo"] += 1
            return
        f = nn.decode_frame(payload, self._version)
        self.counters["frames"] += 1
        if self.last_frame_number is not None and f.frame_number > self.last_frame_number + 1:
            self.counters["frames_missed"] += f.frame_number - self.last_frame_number - 1
        self.last_frame_number = f.frame_number
        if f.tracked_models_changed:
            self._request_modeldef()
        if self.names is None:
            self.counters["frames_before_modeldef"] += 1
            return
        freq = float(self.server_info.high_res_clock_frequency)
        if f.stamp_transmit == 0 or f.stamp_mid_exposure > f.stamp_transmit:
            self.counters["bad_timestamps"] += 1
            return
        t_tx = f.stamp_transmit / freq
        latency = (f.stamp_transmit - f.stamp_mid_exposure) / freq
        latency_rx = (
            max(0.0, (f.stamp_transmit - f.stamp_data_received) / freq)
            if f.stamp_data_received
            else 0.0
        )
        z_up = self.cfg.up_axis == "z"
        for rb in f.rigid_bodies:
            name = self.names.get(rb.id)
            if name is None:
                self.counters["unknown_ids"] += 1
                self._request_modeldef()
                continue
            if self.cfg.bodies and name not in self.cfg.bodies:
                continue
            qx, qy, qz, qw = rb.quaternion
            valid = rb.tracking_valid
            q = (qw, qx, qy, qz) if valid else (1.0, 0.0, 0.0, 0.0)
            if not valid:
                self.counters["invalid_tracking"] += 1
            try:
                raw = pl.encode(
                    pl.MocapSample(
                        rigid_body_id=rb.id,
                        frame_number=f.frame_number & 0xFFFFFFFF,
                        t_transmit=t_tx,
                        latency=latency,
                        latency_received=latency_rx,
                        mean_marker_error=max(0.0, rb.mean_error)
                        if math.isfinite(rb.mean_error)
                        else math.nan,
                        position=rb.position if valid else (0.0, 0.0, 0.0),
                        quaternion_wxyz=q,
                        tracking_valid=valid,
                        z_up=z_up,
                    )
                )
            except ValueError as e:  # NaN/Inf or a non-unit quaternion from the wire
                self.counters["rejected_samples"] += 1
                log.debug("rigid body %s rejected: %s", name, e)
                continue
            self._publish(key_name(name), raw)
            self.counters["published"] += 1


# --- command line ----------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="aerograsp natnet-relay", description=__doc__.split("\n\n")[0])
    p.add_argument("--server", default="127.0.0.1", help="Motive host (default 127.0.0.1)")
    p.add_argument("--command-port", type=int, default=1510)
    p.add_argument("--local", default="127.0.0.1", help="local interface address to bind")
    p.add_argument(
        "--multicast",
        metavar="GROUP",
        default=None,
        help="also join this multicast group (off by default)",
    )
    p.add_argument("--data-port", type=int, default=1511, help="multicast data port")
    p.add_argument("--up-axis", choices=("y", "z"), default="y", help="Motive's streaming up axis")
    p.add_argument(
        "--bodies", default="", help="comma-separated Motive names to relay (default all)"
    )
    p.add_argument(
        "--zenoh-config",
        metavar="FILE",
        default=None,
        help="Zenoh JSON5 config (TLS certificates, access control; deploy/zenoh-router.json5 "
        "runs the relay inside the lab's router); the flags below go over it",
    )
    p.add_argument(
        "--zenoh-mode",
        choices=("peer", "client", "router"),
        default=None,
        help="session mode (default: the config file's, else peer)",
    )
    p.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT")
    p.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT")
    p.add_argument(
        "--stats-interval",
        type=float,
        default=5.0,
        help="print counters every S seconds (0 = never)",
    )
    p.add_argument(
        "--duration", type=float, default=0.0, help="stop after S seconds (0 = run until signalled)"
    )
    p.add_argument("-v", "--verbose", action="store_true")
    return p


async def _amain(args: argparse.Namespace) -> int:
    from drivers.zenoh_session import open_session

    cfg = RelayConfig(
        server=args.server,
        command_port=args.command_port,
        local_address=args.local,
        multicast_group=args.multicast,
        data_port=args.data_port,
        up_axis=args.up_axis,
        bodies=tuple(b for b in args.bodies.split(",") if b),
    )
    if args.zenoh_config is None:
        session: Any = open_session(
            args.zenoh_mode or "peer", args.zenoh_listen or (), args.zenoh_connect or ()
        )
    else:
        session = open_session(
            args.zenoh_mode, args.zenoh_listen, args.zenoh_connect, config_file=args.zenoh_config
        )
    relay = NatNetRelay(cfg, zenoh_session=session)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError, RuntimeError, NotImplementedError):  # not main thread
            loop.add_signal_handler(sig, stop.set)
    if args.duration > 0:
        loop.call_later(args.duration, stop.set)

    async def stats() -> None:
        while args.stats_interval > 0 and not stop.is_set():
            await asyncio.sleep(args.stats_interval)
            print(f"natnet-relay: {dict(relay.counters)}", flush=True)

    st = asyncio.create_task(stats())
    try:
        await relay.run(stop)
    finally:
        st.cancel()
        session.close()
    print(f"natnet-relay: stopped; {dict(relay.counters)}", flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(list(argv) if argv is not None else None)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return asyncio.run(_amain(args))
    except KeyboardInterrupt:
        return 0
    except (OSError, ValueError, AerograspError) as e:
        print(f"natnet-relay: {e}")
        return 2
