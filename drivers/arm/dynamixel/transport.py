"""Half-duplex DYNAMIXEL transactions over a serial port (pyserial), blocking, for one I/O thread.

The bridge's backend runs every transaction in its own single worker thread, so these blocking
calls never run on the event loop. Reads wait in ``select`` (no busy polling).
"""

from __future__ import annotations

import logging
import os
import select
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import serial

from bridge.errors import DeviceTimeout, LinkError
from drivers.arm.dynamixel.protocol import (
    DEFAULT_MAX_LENGTH,
    FrameError,
    Packet,
    PacketParser,
    is_end_marker,
    reply_params,
    status_length,
)

log = logging.getLogger(__name__)


class CorruptReply(LinkError):
    """A reply arrived with a bad CRC (noise on the bus); the transaction may be retried."""


@dataclass
class BusCounters:
    transactions: int = 0
    retries: int = 0
    timeouts: int = 0
    bad_frames: int = 0  # CRC mismatches, garbage
    status_errors: int = 0
    bytes_tx: int = 0
    bytes_rx: int = 0


def usb_latency_timer_ms(port: str) -> int | None:
    """The FTDI ``latency_timer`` [ms] of a USB serial port, or None (not USB / not readable)."""
    name = os.path.basename(os.path.realpath(port))
    path = f"/sys/bus/usb-serial/devices/{name}/latency_timer"
    try:
        with open(path) as f:
            return int(f.read().strip())
    except (OSError, ValueError):
        return None


class SerialTransport:
    def __init__(
        self, port: str, baudrate: int = 4_000_000, *, now: Callable[[], float] = time.monotonic
    ) -> None:
        """``now``: the clock [s] that stamps :attr:`t_sent`/:attr:`t_done` (the owner's injected
        clock, so a sim clock's stamps carry no wall time); reply deadlines are on the wall
        clock, as the bus is."""
        self.port = port
        self.baudrate = baudrate
        self.counters = BusCounters()
        self._ser: serial.Serial | None = None
        self._fd = -1
        self._parser = PacketParser()
        self._now = now
        self.t_sent = 0.0  # now() at the last transaction's write ...
        self.t_done = 0.0  # ... and at its last reply
        # SITL lockstep (drivers.simclock): the simulated bus closes every answer with an end
        # marker, so a missing status is known when the marker comes, and the wall-clock bounds
        # below only guard against a world that died.
        self.end_marker = False
        self.liveness_timeout_s = 5.0
        self.write_timeout_s = 0.1

    def open(self) -> None:
        try:
            self._ser = serial.Serial(
                self.port,
                self.baudrate,
                timeout=0,
                write_timeout=self.write_timeout_s,
                exclusive=True,
            )
        except (serial.SerialException, OSError) as e:
            raise LinkError(f"cannot open DYNAMIXEL port {self.port}: {e}") from e
        self._fd = self._ser.fileno()
        os.set_blocking(self._fd, False)  # reads and writes wait in select, never in the call
        lat = usb_latency_timer_ms(self.port)
        if lat is not None and lat > 1:
            log.warning(
                "%s: USB latency_timer is %d ms (set 1 ms, see the udev rule)", self.port, lat
            )

    def close(self) -> None:
        if self._ser is not None:
            self._ser.close()
            self._ser = None

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def send(self, tx: bytes) -> None:
        if self._ser is None:
            raise LinkError("DYNAMIXEL port is not open")
        try:
            self._ser.reset_input_buffer()  # drop stale replies of a timed-out transaction
        except (serial.SerialException, OSError) as e:
            raise LinkError(f"{self.port}: flush failed: {e}") from e
        self._write_all(tx)
        self.counters.bytes_tx += len(tx)

    def _write_all(self, tx: bytes) -> None:
        """Write ``tx`` on the (non-blocking) port; time out only while bytes are still waiting
        to leave. pyserial's own write also raises once ``write_timeout`` has passed after every
        byte was written (a descheduled process), which would fail a transaction that worked."""
        left = memoryview(tx)
        deadline = time.monotonic() + self.write_timeout_s
        while left:
            try:
                left = left[os.write(self._fd, left) :]
                continue
            except BlockingIOError:
                pass
            except OSError as e:
                raise LinkError(f"{self.port}: write failed: {e}") from e
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise LinkError(
                    f"{self.port}: write timed out: {len(left)} of {len(tx)} bytes "
                    f"not sent in {self.write_timeout_s * 1e3:.0f} ms"
                )
            select.select([], [self._fd], [], remaining)

    def transact(self, tx: bytes, reply_ids: Sequence[int], timeout_s: float) -> list[Packet]:
        """Write ``tx`` and collect one status packet per id in ``reply_ids`` (in that order).

        Raises :class:`DeviceTimeout` (names the missing ids) when they are not all in by
        ``timeout_s``; packets from other ids or failed frames are skipped and counted.
        """
        self.counters.transactions += 1
        self._parser.reset()
        # Only a status as long as the one asked for is legal here: a longer LEN is refused
        # from its header (no waiting for bytes that never come; end markers carry 2 params).
        self._parser.max_length = min(
            status_length(max(reply_params(tx), 2 * self.end_marker)), DEFAULT_MAX_LENGTH
        )
        self.send(tx)
        self.t_sent = self._now()
        if not reply_ids:
            self.t_done = self.t_sent
            return []
        want = list(reply_ids)
        got: dict[int, Packet] = {}
        garbled: set[int] = set()
        marker = self.end_marker
        ended = False
        deadline = time.monotonic() + (self.liveness_timeout_s if marker else timeout_s)
        while not ended and (marker or len(got) + len(garbled) < len(want)):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            r, _, _ = select.select([self._fd], [], [], remaining)
            if not r:
                continue
            try:
                data = os.read(self._fd, 4096)
            except BlockingIOError:
                continue
            except OSError as e:
                raise LinkError(f"{self.port}: read failed: {e}") from e
            self.counters.bytes_rx += len(data)
            for ev in self._parser.feed(data):
                if isinstance(ev, FrameError):
                    self.counters.bad_frames += 1
                    if ev.reason == "CRC mismatch" and ev.id in want and ev.id not in got:
                        garbled.add(ev.id)
                elif ev.is_status and ev.id in want and ev.id not in got:
                    got[ev.id] = ev
                elif marker and is_end_marker(ev, tx):
                    ended = True
        if marker and not ended:
            raise DeviceTimeout(
                f"{self.port}: the simulated bus did not answer in "
                f"{self.liveness_timeout_s:.1f} s (lockstep world gone?)"
            )
        if garbled and len(got) + len(garbled) == len(want):
            raise CorruptReply(f"{self.port}: corrupted status from id(s) {sorted(garbled)}")
        if len(got) < len(want):
            self.counters.timeouts += 1
            missing = [i for i in want if i not in got]
            within = (
                "(the simulated bus answered without it)"
                if marker
                else (f"in {timeout_s * 1e3:.1f} ms")
            )
            raise DeviceTimeout(f"{self.port}: no status from id(s) {missing} {within}")
        self.t_done = self._now()
        return [got[i] for i in want]
