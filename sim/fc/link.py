"""MAVLink 2 over a plain non-blocking UDP socket (pymavlink's MAVLink class, no mavutil).

Like PX4 SITL's offboard link: bind one local port, send to a configured peer, and also answer
every address that talks to us (so a second client, e.g. ``mavutil`` on ``udpout:``, works).
With signing (:mod:`sim.fc.sign_control`) only addresses whose frames passed the check are
answered: a stranger's datagram never earns it telemetry, nor evicts a client from the list.
"""

from __future__ import annotations

import errno
import socket
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sim.fc.sign_control import SignControl

Addr = tuple[str, int]


class _Fanout:
    """File-like sink pymavlink writes packed frames into."""

    def __init__(self, link: UdpMavlink) -> None:
        self.link = link

    def write(self, buf: bytes) -> None:
        self.link._send_raw(bytes(buf))


class UdpMavlink:
    """One UDP endpoint speaking MAVLink 2 as (sysid, compid)."""

    def __init__(
        self,
        bind: Addr = ("127.0.0.1", 14580),
        peer: Addr | None = ("127.0.0.1", 14540),
        sysid: int = 1,
        compid: int = 1,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
        signing_key_file: str | None = None,
        max_peers: int = 4,
    ) -> None:
        if any(
            h not in ("127.0.0.1", "localhost") for h in [bind[0]] + ([peer[0]] if peer else [])
        ):
            # The SITL world stays on loopback (no traffic leaves the machine).
            raise ValueError(f"SITL MAVLink must use loopback addresses, got {bind} / {peer}")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError("MAVLink 2 signing key must be 32 bytes")
        self.sign = SignControl(signing_key, signing_key_file, signing_link_id)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # No SO_REUSEADDR: a second FC on a taken port must fail, not share its datagrams.
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.local_addr: Addr = self.sock.getsockname()
        self.peer = peer
        self.peers: list[Addr] = []
        self.max_peers = max_peers
        self.pinned: Addr | None = None  # the controller's address (MavlinkIO): never evicted
        # Encoder (signs when a key is set); the decoder has no key: sign_control checks.
        self.mav = mavlink2.MAVLink(_Fanout(self), srcSystem=sysid, srcComponent=compid)
        self._rx = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._rx.robust_parsing = True
        self.rx_count = 0
        self.tx_count = 0
        self.tx_errors = 0
        # Datagrams per address (lockstep counts what went to and came from the bridge).
        self.tx_datagrams: dict[Addr, int] = {}
        self.rx_datagrams: dict[Addr, int] = {}

    def _targets(self) -> list[Addr]:
        out = list(self.peers)
        if self.peer is not None and self.peer not in out:
            out.append(self.peer)
        return out

    def _send_raw(self, buf: bytes) -> None:
        for addr in self._targets():
            try:
                self.sock.sendto(buf, addr)
                self.tx_count += 1
                self.tx_datagrams[addr] = self.tx_datagrams.get(addr, 0) + 1
            except OSError as e:
                # ECONNREFUSED on loopback (nobody listening yet) and full buffers are normal.
                if e.errno not in (errno.ECONNREFUSED, errno.EAGAIN, errno.ENOBUFS):
                    raise
                self.tx_errors += 1

    def send(self, msg: Any) -> None:
        self.sign.apply_to(self.mav)
        self.mav.send(msg)
        self.sign.sent(self.mav)

    def receive(self, max_datagrams: int = 256) -> list[tuple[Any, Addr]]:
        """All messages waiting on the socket (non-blocking), with their sender address."""
        out: list[tuple[Any, Addr]] = []
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                continue
            self.rx_datagrams[addr] = self.rx_datagrams.get(addr, 0) + 1
            try:
                msgs = self._rx.parse_buffer(data) or []
            except mavlink2.MAVError:
                continue  # garbage: pymavlink resynchronises on the next frame
            took = False
            for m in msgs:
                if m.get_type() == "BAD_DATA" or not self.sign.accept(m):
                    continue
                self.rx_count += 1
                out.append((m, addr))
                took = True
            if took:
                self._answer(addr)
        return out

    def _answer(self, addr: Addr) -> None:
        """Send to ``addr`` from now on; the oldest client but the pinned controller makes room."""
        if addr in self.peers:
            return
        self.peers.append(addr)
        if len(self.peers) > self.max_peers:
            self.peers.remove(next(a for a in self.peers if a != self.pinned))

    def discard(self, max_datagrams: int = 1024) -> int:
        """Read and drop whatever waits on the socket (a link that is down); → datagrams."""
        n = 0
        for _ in range(max_datagrams):
            try:
                _, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
            self.rx_datagrams[addr] = self.rx_datagrams.get(addr, 0) + 1
            n += 1
        return n

    def datagrams_to(self, addr: Addr | None) -> int:
        """Datagrams sent to ``addr`` (all, if None)."""
        return sum(self.tx_datagrams.values()) if addr is None else self.tx_datagrams.get(addr, 0)

    def datagrams_from(self, addr: Addr | None) -> int:
        """Datagrams received from ``addr`` (all, if None)."""
        return sum(self.rx_datagrams.values()) if addr is None else self.rx_datagrams.get(addr, 0)

    def close(self) -> None:
        self.sock.close()
