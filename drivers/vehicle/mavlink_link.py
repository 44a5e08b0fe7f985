"""MAVLink 2 transport and message helpers shared by the vehicle backends.

Three pieces, each usable alone:

* :class:`MavlinkLink` — an asyncio transport (UDP in/out, or a serial port) around pymavlink's
  ``MAVLink`` codec. Reading is callback-driven (``loop.create_datagram_endpoint`` /
  ``loop.add_reader``), so the event loop never blocks; writes are non-blocking ``sendto`` /
  ``write``. Its own framer rescans from the byte after a refuted start byte (bad CRC/signature,
  unknown id), so line noise costs only itself. It counts everything (sent, received, bad CRC,
  bad signature, garbage, sequence gaps).
* Pure parsers ``*_from_msg`` from decoded messages (anything with the MAVLink field names as
  attributes) to the typed samples of :mod:`bridge.types`.

URL formats (``parse_url``):
``udpin:HOST:PORT`` (listen; replies go to the autopilot that pinned the link),
``udpout:HOST:PORT`` (send first),
``serial:/dev/ttyACM0[:BAUD]`` or a bare device path ``/dev/ttyACM0`` (``baud`` argument).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from bridge.clock import NO_LOCKSTEP, Clock, Lockstep
from bridge.errors import ConfigError, LinkError
from bridge.types import (
    F64,
    AttitudeSample,
    BatterySample,
    FlightMode,
    ImuSample,
    LandedState,
    LocalPositionSample,
    Stamp,
    VehicleEvent,
    VehicleEventKind,
    VehicleStatus,
)
from drivers.vehicle import px4_modes

log = logging.getLogger(__name__)

MAV = mavlink2  # the dialect: enums and message classes (MAVLink "common", v2 framing)

MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8

# SET_ATTITUDE_TARGET type_mask bits (MAVLink ATTITUDE_TARGET_TYPEMASK)
IGNORE_ROLL_RATE = 1
IGNORE_PITCH_RATE = 2
IGNORE_YAW_RATE = 4
IGNORE_THRUST = 64
IGNORE_ATTITUDE = 128

MAV_FRAME_LOCAL_FRD = 20
UINT16_MAX = 0xFFFF


# --- URLs -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class LinkUrl:
    kind: str  # "udpin" | "udpout" | "serial"
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 921600


def parse_url(url: str, baud: int = 921600) -> LinkUrl:
    """Parse a connection URL (see module doc). Raises ConfigError on anything else."""
    u = url.strip()
    if u.startswith("/dev/") or u.startswith("COM"):
        return LinkUrl("serial", device=u, baud=baud)
    scheme, _, rest = u.partition(":")
    rest = rest.lstrip("/")  # accept udpin://host:port as well
    if scheme in ("udpin", "udpout", "udp"):
        host, _, port_s = rest.rpartition(":")
        try:
            port = int(port_s)
        except ValueError:
            raise ConfigError(f"vehicle url {url!r}: port {port_s!r} is not a number") from None
        if not host or not 0 <= port <= 65535:
            raise ConfigError(f"vehicle url {url!r}: expected {scheme}:HOST:PORT")
        return LinkUrl("udpout" if scheme == "udpout" else "udpin", host=host, port=port)
    if scheme == "serial":
        dev, _, b = rest.partition(":")
        dev = "/" + dev if not dev.startswith("/") else dev
        try:
            b_val = int(b) if b else baud
        except ValueError:
            raise ConfigError(f"vehicle url {url!r}: baud {b!r} is not a number") from None
        return LinkUrl("serial", device=dev, baud=b_val)
    raise ConfigError(
        f"vehicle url {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, serial:DEV[:BAUD] or /dev/..."
    )


# --- counters -------------------------------------------------------------------------------


@dataclass
class LinkCounters:
    """Everything that crossed (or failed to cross) the link."""

    tx_msgs: int = 0
    tx_bytes: int = 0
    tx_dropped: int = 0  # no peer yet / transport full or closed
    rx_msgs: int = 0
    rx_bytes: int = 0
    rx_bad_crc: int = 0
    rx_bad_signature: int = 0  # signed with another key, or a replayed/old timestamp: dropped
    rx_unsigned: int = 0  # unsigned while signing is required: dropped
    rx_foreign: int = 0  # from another system id or address than the pinned autopilot: dropped
    rx_unpinned: int = 0  # before the autopilot's first HEARTBEAT pinned the peer: dropped
    rx_bad_data: int = 0  # garbage between frames, bad length/flags
    rx_seq_lost: int = 0  # frames missing according to the sender's sequence numbers
    rx_by_type: dict[str, int] = field(default_factory=dict)
    tx_by_type: dict[str, int] = field(default_factory=dict)


# --- transport ------------------------------------------------------------------------------


class _Writer:
    """File-like sink for pymavlink's ``MAVLink.send``."""

    def __init__(self, link: MavlinkLink) -> None:
        self._link = link

    def write(self, buf: bytes) -> None:
        self._link._write(bytes(buf))


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, link: MavlinkLink) -> None:
        self._link = link

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        # Framing, CRC and signature depend on the bytes alone: done on arrival (in lockstep
        # that overlaps the world's stepping); the messages are handed on at delivery time.
        link = self._link
        link.lockstep.deliver(LOCKSTEP_CHANNEL, link._deliver_all, link._parse(data, addr), addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable while the peer is not up yet: expected, not fatal.
        log.debug("udp error: %s", exc)


LOCKSTEP_CHANNEL = "mavlink"  # the UDP link's channel name in a lockstep SITL world


class MavlinkLink:
    """MAVLink 2 over UDP or serial, callback-driven on the running loop.

    ``on_message(msg, t_rx)`` is called on the loop for every good frame, with ``t_rx`` the NUC
    time of reception (``clock_now()``). Frames from our own (system, component) are ignored.
    ``lockstep`` (SITL, see :class:`bridge.clock.Lockstep`): received datagrams are handed over
    when the sim clock reaches the time they were sent for, and sent ones are counted.

    The peer is pinned by the first autopilot HEARTBEAT (from ``target_system`` when given): its
    system id and, over UDP, its address. From then on only that system, from that address, gets
    through; everything else is dropped and counted (``rx_foreign``) and never changes where the
    link sends. Before the pin nothing but that HEARTBEAT is delivered (``rx_unpinned``). With
    ``udpin`` the pinned address is also where replies go; the pin lasts as long as the link.
    """

    def __init__(
        self,
        url: str,
        on_message: Callable[[Any, float], None],
        clock_now: Callable[[], float],
        *,
        baud: int = 921600,
        source_system: int = 1,
        source_component: int = 191,  # MAV_COMP_ID_ONBOARD_COMPUTER
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
        allow_unsigned: bool = False,
        target_system: int | None = None,
        lockstep: Lockstep = NO_LOCKSTEP,
    ) -> None:
        self.url = parse_url(url, baud)
        self.lockstep = lockstep
        self._on_message = on_message
        self._now = clock_now
        self.counters = LinkCounters()
        self.mav = mavlink2.MAVLink(
            _Writer(self), srcSystem=source_system, srcComponent=source_component
        )
        if signing_key is not None:
            self._setup_signing(signing_key, signing_link_id, allow_unsigned)
        self._transport: asyncio.DatagramTransport | None = None
        self._serial: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._peer: tuple[str, int] | None = None
        self.target_system = target_system
        self.pinned_system: int | None = None  # the autopilot's system id, once pinned
        self.pinned_address: tuple[str, int] | None = None  # and the address it sends from
        self._last_seq: dict[tuple[int, int], int] = {}
        self._buf = bytearray()
        self.local_address: tuple[str, int] | None = None

    # -- signing ---------------------------------------------------------------------------
    def set_signing(
        self, key: bytes | None, link_id: int = 0, allow_unsigned: bool = False
    ) -> None:
        """Sign with ``key`` from the next frame on (None: stop signing, accept anything)."""
        if key is None:
            s = self.mav.signing
            s.secret_key, s.sign_outgoing, s.allow_unsigned_callback = None, False, None
            return
        self._setup_signing(key, link_id, allow_unsigned)

    def _setup_signing(self, key: bytes, link_id: int, allow_unsigned: bool) -> None:
        """MAVLink 2 signing, as pymavlink's ``mavfile.setup_signing`` does it."""
        if len(key) != 32:
            raise ConfigError(f"MAVLink signing key must be 32 bytes, got {len(key)}")
        s = self.mav.signing
        s.secret_key = key
        s.sign_outgoing = True
        s.link_id = link_id
        # 10 µs units since 2015-01-01 (MAVLink signing spec); must never go backward.
        import time

        s.timestamp = int(max(time.time() - 1420070400, 0) * 100_000)
        s.allow_unsigned_callback = (lambda _mav, _msgid: True) if allow_unsigned else None

    # -- lifecycle -------------------------------------------------------------------------
    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        self._loop = loop
        u = self.url
        try:
            if u.kind == "udpin":
                tr, _ = await loop.create_datagram_endpoint(
                    lambda: _Datagrams(self), local_addr=(u.host, u.port)
                )
                self._transport = tr
            elif u.kind == "udpout":
                self._peer = (u.host, u.port)
                tr, _ = await loop.create_datagram_endpoint(
                    lambda: _Datagrams(self), local_addr=(u.host, 0)
                )
                self._transport = tr
            else:
                self._open_serial(loop)
        except OSError as e:
            raise LinkError(f"cannot open MAVLink link {u}: {e}") from e
        if self._transport is not None:
            self.local_address = self._transport.get_extra_info("sockname")[:2]
            self.lockstep.open_channel(LOCKSTEP_CHANNEL)

    def _open_serial(self, loop: asyncio.AbstractEventLoop) -> None:
        import serial  # pyserial

        try:
            self._serial = serial.Serial(self.url.device, self.url.baud, timeout=0, write_timeout=0)
        except (serial.SerialException, ValueError) as e:
            raise LinkError(f"cannot open serial port {self.url.device}: {e}") from e
        loop.add_reader(self._serial.fileno(), self._on_serial_readable)

    def _on_serial_readable(self) -> None:
        try:
            data = os.read(self._serial.fileno(), 4096)
        except BlockingIOError:
            return
        except OSError as e:
            log.warning("serial read failed: %s", e)
            return
        if data:
            self._on_bytes(data, None)

    async def close(self) -> None:
        if self._transport is not None:
            self.lockstep.close_channel(LOCKSTEP_CHANNEL)
            self._transport.close()
            self._transport = None
        if self._serial is not None:
            if self._loop is not None:
                with contextlib.suppress(Exception):
                    self._loop.remove_reader(self._serial.fileno())
            with contextlib.suppress(Exception):
                self._serial.close()
            self._serial = None

    @property
    def is_open(self) -> bool:
        return self._transport is not None or self._serial is not None

    @property
    def peer(self) -> tuple[str, int] | None:
        return self._peer

    # -- tx ----------------------------------------------------------------------------------
    def send(self, msg: Any) -> bool:
        """Pack (sequence number, signature) and send. False when it could not go out."""
        before = self.counters.tx_dropped
        self.mav.send(msg)
        ok = self.counters.tx_dropped == before
        if ok:
            name = msg.get_type()
            self.counters.tx_by_type[name] = self.counters.tx_by_type.get(name, 0) + 1
        return ok

    def _write(self, buf: bytes) -> None:
        c = self.counters
        if self._transport is not None:
            if self._peer is None:
                c.tx_dropped += 1  # udpin: nobody has talked to us yet
                return
            self._transport.sendto(buf, self._peer)
            self.lockstep.sent(LOCKSTEP_CHANNEL)
        elif self._serial is not None:
            try:
                n = os.write(self._serial.fileno(), buf)
            except (BlockingIOError, OSError):
                c.tx_dropped += 1
                return
            if n < len(buf):  # never block the loop: a partial frame is resynced by the peer
                c.tx_dropped += 1
                return
        else:
            c.tx_dropped += 1
            return
        c.tx_msgs += 1
        c.tx_bytes += len(buf)

    # -- rx ----------------------------------------------------------------------------------
    def _on_bytes(self, data: bytes, addr: tuple[str | Any, int] | None) -> None:
        self._deliver_all(self._parse(data, addr), addr)

    def _parse(self, data: bytes, addr: tuple[str | Any, int] | None) -> list[Any]:
        """The frames in ``data`` (a datagram, or a serial read: ``addr`` None), decoded."""
        self.counters.rx_bytes += len(data)
        self._buf += data
        # A datagram holds whole frames: what is left at its end can never complete.
        return self._frames(final=addr is not None)

    def _deliver_all(self, msgs: list[Any], addr: tuple[str | Any, int] | None) -> None:
        t_rx = self._now()
        for m in msgs:
            self._deliver(m, addr, t_rx)

    def _frames(self, final: bool) -> list[Any]:
        """Cut frames out of the receive buffer. On a bad CRC or signature only the start byte is
        dropped and the rest rescanned, so a stray 0xFD/0xFE in line noise cannot swallow the good
        frames behind it (pymavlink's own parser skips the whole bogus length)."""
        c = self.counters
        out: list[Any] = []
        buf = self._buf
        garbage = False
        while buf:
            i = _next_magic(buf)
            if i < 0:
                garbage = True
                buf.clear()
                break
            if i > 0:
                garbage = True
                del buf[:i]
            v2 = buf[0] == _MAGIC_V2
            hlen = 10 if v2 else 6
            if len(buf) < 3:
                if final:
                    garbage = True
                    buf.clear()
                break
            total = hlen + buf[1] + 2
            if v2:
                if buf[2] & ~1:  # unknown incompat flags: not a frame start
                    garbage = True
                    del buf[:1]
                    continue
                if buf[2] & 1:
                    total += 13  # signature
            if len(buf) < total:
                if final:
                    garbage = True
                    del buf[:1]
                    continue
                break
            frame = bytes(buf[:total])
            stream = self._signed_stream(frame, v2)
            try:
                m = self.mav.decode(bytearray(frame))
            except mavlink2.MAVError as e:
                reason = str(e).lower()
                if "crc" in reason:
                    c.rx_bad_crc += 1
                elif "signature" in reason:
                    if stream is None:
                        c.rx_unsigned += 1
                    else:
                        c.rx_bad_signature += 1
                        self._restore_stream(stream)
                else:
                    c.rx_bad_data += 1  # e.g. a message id this dialect does not know
                del buf[:1]
                continue
            except Exception:  # a malformed payload pymavlink cannot unpack
                c.rx_bad_data += 1
                del buf[:1]
                continue
            if isinstance(m, mavlink2.MAVLink_unknown):
                # an id this dialect lacks has no CRC_EXTRA to verify it: as likely a stray
                # start byte as a real frame, and of no use to us either way
                c.rx_bad_data += 1
                del buf[:1]
                continue
            del buf[:total]
            out.append(m)
        if garbage:
            c.rx_bad_data += 1
        return out

    def _signed_stream(
        self, frame: bytes, v2: bool
    ) -> tuple[tuple[int, int, int], int | None] | None:
        """For a signed frame while signing is on: its signing stream (link id, system,
        component) and that stream's last accepted timestamp."""
        if self.mav.signing.secret_key is None or not v2 or not frame[2] & 1:
            return None
        key = (frame[-13], frame[5], frame[6])
        return key, self.mav.signing.stream_timestamps.get(key)

    def _restore_stream(self, stream: tuple[tuple[int, int, int], int | None]) -> None:
        # pymavlink records a frame's timestamp before it checks the signature: a forged frame
        # stamped far ahead would make every real frame of that stream "old" from then on.
        key, last = stream
        ts = self.mav.signing.stream_timestamps
        if last is None:
            ts.pop(key, None)
        else:
            ts[key] = last

    def _admit(self, m: Any, addr: tuple[str | Any, int] | None) -> bool:
        """Whether ``m`` comes from the pinned autopilot; pins it on its first HEARTBEAT."""
        sysid = int(m.get_srcSystem())
        a = None if addr is None else (str(addr[0]), int(addr[1]))
        if self.pinned_system is None:
            if (
                m.get_type() != "HEARTBEAT"
                or not heartbeat_is_autopilot(m)
                or (self.target_system is not None and sysid != self.target_system)
            ):
                self.counters.rx_unpinned += 1
                return False
            self.pinned_system, self.pinned_address = sysid, a
            if a is not None and self.url.kind == "udpin":
                self._peer = a
            log.info("MAVLink peer pinned: system %d at %s", sysid, a or self.url.device)
            return True
        if sysid != self.pinned_system or (a is not None and a != self.pinned_address):
            self.counters.rx_foreign += 1
            return False
        return True

    def _deliver(self, m: Any, addr: tuple[str | Any, int] | None, t_rx: float) -> None:
        c = self.counters
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src == (self.mav.srcSystem, self.mav.srcComponent):
            return  # our own echo (e.g. a router)
        if not self._admit(m, addr):
            return
        seq = m.get_seq()
        last = self._last_seq.get(src)
        if last is not None:
            gap = (seq - last - 1) & 0xFF
            if gap < 128:  # a large jump is a restarted sender, not 200 lost frames
                c.rx_seq_lost += gap
        self._last_seq[src] = seq
        c.rx_msgs += 1
        self.mav.total_packets_received += 1
        name = m.get_type()
        c.rx_by_type[name] = c.rx_by_type.get(name, 0) + 1
        try:
            self._on_message(m, t_rx)
        except Exception:  # a consumer bug must not kill the reader
            log.exception("handler failed on %s", name)


_MAGIC_V1 = 0xFE
_MAGIC_V2 = 0xFD


def _next_magic(buf: bytearray) -> int:
    a = buf.find(_MAGIC_V2)
    b = buf.find(_MAGIC_V1)
    if a < 0:
        return b
    if b < 0:
        return a
    return min(a, b)


class Throttle:
    """At most one send per ``period`` [s] of ``clock``; calls in between replace a pending item,
    flushed when the slot opens (newest wins). Runs on the loop; the slot is a sleep on the
    injected clock, so a lockstep world advances to it (never a wall-clock timer)."""

    def __init__(self, period: float, clock: Clock) -> None:
        self.period = period
        self._clock = clock
        self._last = -math.inf
        self._pending: Callable[[], None] | None = None
        self._waiter: asyncio.Task[None] | None = None
        self.superseded = 0

    def offer(self, send: Callable[[], None]) -> None:
        t = self._clock.now()
        if self._pending is None and t - self._last >= self.period:
            self._last = t
            send()
            return
        if self._pending is not None:
            self.superseded += 1
        self._pending = send
        if self._waiter is None:
            self._waiter = asyncio.get_running_loop().create_task(
                self._flush_at(self._last + self.period)
            )

    async def _flush_at(self, t: float) -> None:
        await self._clock.sleep_until(t)
        self._waiter = None
        send, self._pending = self._pending, None
        if send is not None:
            self._last = self._clock.now()
            send()

    def cancel(self) -> None:
        if self._waiter is not None:
            self._waiter.cancel()
            self._waiter = None
        self._pending = None


# --- parsers (sans-IO) ----------------------------------------------------------------------


def status_events(
    prev: VehicleStatus | None,
    st: VehicleStatus,
    t_rx: float,
    expected_mode: FlightMode | None,
    last_statustext: str,
) -> list[VehicleEvent]:
    """Events implied by a new HEARTBEAT status. LEFT_OFFBOARD when the FC left OFFBOARD while
    OFFBOARD is what we last asked for (failsafe, RC override, battery), with its last STATUSTEXT."""
    out: list[VehicleEvent] = []
    if prev is None:
        return out
    if st.armed != prev.armed:
        out.append(
            VehicleEvent(VehicleEventKind.ARMED if st.armed else VehicleEventKind.DISARMED, t_rx)
        )
    if st.mode is not prev.mode:
        out.append(
            VehicleEvent(VehicleEventKind.MODE_CHANGED, t_rx, f"{prev.mode.value}->{st.mode.value}")
        )
        if prev.mode is FlightMode.OFFBOARD and expected_mode is FlightMode.OFFBOARD:
            reason = last_statustext or "no STATUSTEXT"
            out.append(
                VehicleEvent(
                    VehicleEventKind.LEFT_OFFBOARD,
                    t_rx,
                    f"FC switched to {st.mode.value}: {reason}",
                )
            )
    return out


def heartbeat_is_autopilot(msg: Any) -> bool:
    return int(msg.type) != MAV_TYPE_GCS and int(msg.autopilot) != MAV_AUTOPILOT_INVALID


def status_from_heartbeat(msg: Any, stamp: Stamp, landed: LandedState) -> VehicleStatus:
    armed = bool(int(msg.base_mode) & px4_modes.MAV_MODE_FLAG_SAFETY_ARMED)
    return VehicleStatus(
        stamp=stamp,
        armed=armed,
        mode=px4_modes.decode(int(msg.custom_mode)),
        landed=landed,
        system_status=int(msg.system_status),
    )


def landed_state(value: Any) -> LandedState:
    """MAV_LANDED_STATE value (or an enum of it) → LandedState; unknown → UNDEFINED."""
    try:
        return LandedState(int(value))
    except ValueError:
        return LandedState.UNDEFINED


def landed_from_extended_sys_state(msg: Any) -> LandedState:
    return landed_state(msg.landed_state)


def attitude_sample(q: F64, omega_B: F64, stamp: Stamp) -> AttitudeSample | None:
    """(w, x, y, z) quaternion → AttitudeSample with q normalised; None if q is not finite or
    too far from unit to be a rotation (norm < 0.5)."""
    n = float(np.linalg.norm(q))
    if not np.all(np.isfinite(q)) or n < 0.5:
        return None
    return AttitudeSample(stamp=stamp, q_IB=q / n, omega_B=omega_B)


def attitude_from_msg(msg: Any, stamp: Stamp) -> AttitudeSample | None:
    """ATTITUDE_QUATERNION → AttitudeSample. q is (w, x, y, z) on the wire too (q1 = w)."""
    q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float)
    w = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float)
    if not np.all(np.isfinite(w)):
        return None
    return attitude_sample(q, w, stamp)


def imu_sample(acc_B: F64, gyro_B: F64, stamp: Stamp) -> ImuSample | None:
    """Specific force [m/s²] and rate [rad/s], both FRD → ImuSample; None if not finite."""
    if not (np.all(np.isfinite(acc_B)) and np.all(np.isfinite(gyro_B))):
        return None
    return ImuSample(stamp=stamp, acc_B=acc_B, gyro_B=gyro_B)


def imu_from_msg(msg: Any, stamp: Stamp) -> ImuSample | None:
    acc = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=float)
    gyro = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=float)
    return imu_sample(acc, gyro, stamp)


def local_position_from_msg(msg: Any, stamp: Stamp) -> LocalPositionSample | None:
    p = np.array([msg.x, msg.y, msg.z], dtype=float)
    v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
        return None
    return LocalPositionSample(stamp=stamp, p_I=p, v_I=v)


def battery_from_sys_status(msg: Any, stamp: Stamp) -> BatterySample:
    v = msg.voltage_battery / 1000.0 if msg.voltage_battery != UINT16_MAX else math.nan
    i = msg.current_battery / 100.0 if msg.current_battery >= 0 else math.nan
    r = msg.battery_remaining / 100.0 if msg.battery_remaining >= 0 else math.nan
    return BatterySample(stamp=stamp, voltage_V=v, current_A=i, remaining=r)


def battery_from_battery_status(msg: Any, stamp: Stamp) -> BatterySample:
    cells = [c for c in msg.voltages if c != UINT16_MAX]
    ext = [c for c in (getattr(msg, "voltages_ext", None) or []) if c not in (0, UINT16_MAX)]
    v = sum(cells + ext) / 1000.0 if cells else math.nan
    i = msg.current_battery / 100.0 if msg.current_battery >= 0 else math.nan
    r = msg.battery_remaining / 100.0 if msg.battery_remaining >= 0 else math.nan
    return BatterySample(stamp=stamp, voltage_V=v, current_A=i, remaining=r)


def statustext_str(msg: Any) -> str:
    t = msg.text
    if isinstance(t, bytes | bytearray):
        t = bytes(t).split(b"\0", 1)[0].decode("utf-8", "replace")
    return str(t).rstrip("\0")


def vision_covariance_ut21(pos_var: float, ang_var: float) -> list[float]:
    """Upper-triangular 6×6 (x, y, z, roll, pitch, yaw) row-major: diagonal at 0,6,11,15,18,20."""
    cov = [0.0] * 21
    for k, idx in enumerate((0, 6, 11, 15, 18, 20)):
        cov[idx] = pos_var if k < 3 else ang_var
    return cov


def quat_to_euler_zyx(q: Any) -> tuple[float, float, float]:
    """(roll, pitch, yaw) [rad] of a (w, x, y, z) quaternion, Z-Y-X convention (eq. 1)."""
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def command_name(cmd: int) -> str:
    e = mavlink2.enums.get("MAV_CMD", {}).get(cmd)
    return e.name if e is not None else str(cmd)


def result_name(res: int) -> str:
    e = mavlink2.enums.get("MAV_RESULT", {}).get(res)
    return e.name if e is not None else str(res)
