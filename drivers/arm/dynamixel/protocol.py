"""DYNAMIXEL Protocol 2.0: a sans-IO codec (bytes in, packets out; no ports, no clocks).

Frame (ROBOTIS e-Manual, "Protocol 2.0")::

    FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAM... | CRC_L CRC_H

``LEN`` counts INST + (stuffed) params + the two CRC bytes. Status packets use INST = 0x55 and
carry an ERROR byte before their params. Inside INST..PARAM every ``FF FF FD`` is sent as
``FF FF FD FD`` (byte stuffing) so that the header never appears in a body; LEN and the CRC are
computed over the stuffed bytes. All multi-byte fields are little-endian.

The CRC is CRC-16 with polynomial 0x8005, initial value 0, no reflection, no final XOR
(a.k.a. CRC-16/BUYPASS); the table below is derived from the polynomial at import time.

Encoding: :func:`encode_instruction`, :func:`encode_status` and the per-instruction builders
(:func:`ping`, :func:`read`, :func:`sync_read`…). Decoding: :class:`PacketParser` (streaming,
resynchronises after garbage, never raises on bad bytes: it yields :class:`FrameError` events)
and the ``decode_*`` helpers that split an instruction's params (raise :class:`ProtocolError`).
"""

from __future__ import annotations

import enum
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

from bridge.errors import CommandRejected, ProtocolError

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC  # 253 (0xFD) and 0xFF are reserved
STATUS = 0x55
# The ROBOTIS SDK takes a status with LEN up to 1024 and sends packets of at most 1024 bytes
# (LEN ≤ 1017, TXPACKET_MAX_LEN): longer LEN fields are garbage.
DEFAULT_MAX_LENGTH = 1024
MAX_INSTRUCTION_LENGTH = 1024 - 7


class Instruction(enum.IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    BULK_READ = 0x92
    BULK_WRITE = 0x93


class ErrorCode(enum.IntEnum):
    """The low 7 bits of a status packet's ERROR byte."""

    NONE = 0x00
    RESULT_FAIL = 0x01
    INSTRUCTION = 0x02
    CRC = 0x03
    DATA_RANGE = 0x04
    DATA_LENGTH = 0x05
    DATA_LIMIT = 0x06
    ACCESS = 0x07


ALERT_BIT = 0x80  # set in ERROR while the servo has a hardware error (read address 70)

_ERROR_TEXT = {
    ErrorCode.NONE: "no error",
    ErrorCode.RESULT_FAIL: "result fail (instruction could not be processed)",
    ErrorCode.INSTRUCTION: "instruction error (undefined instruction or ACTION without REG_WRITE)",
    ErrorCode.CRC: "CRC error",
    ErrorCode.DATA_RANGE: "data range error (value outside the item's range)",
    ErrorCode.DATA_LENGTH: "data length error (shorter than the item)",
    ErrorCode.DATA_LIMIT: "data limit error (value outside the configured limit)",
    ErrorCode.ACCESS: "access error (read-only item, or EEPROM with torque on, or unknown address)",
}


@dataclass(frozen=True, slots=True)
class StatusError:
    """A decoded ERROR byte."""

    raw: int

    @property
    def alert(self) -> bool:
        """The servo reports a hardware error (details in Hardware Error Status, address 70)."""
        return bool(self.raw & ALERT_BIT)

    @property
    def code(self) -> int:
        return self.raw & 0x7F

    @property
    def ok(self) -> bool:
        return self.code == ErrorCode.NONE

    def describe(self) -> str:
        try:
            text = _ERROR_TEXT[ErrorCode(self.code)]
        except ValueError:
            text = f"unknown error 0x{self.code:02x}"
        return text + (" + hardware alert" if self.alert else "")


class DxlStatusError(CommandRejected):
    """A servo answered with a non-zero error code."""

    def __init__(self, dxl_id: int, error: int, what: str = "") -> None:
        self.dxl_id = dxl_id
        self.error = StatusError(error)
        super().__init__(f"servo {dxl_id}{' ' + what if what else ''}: {self.error.describe()}")


# --- CRC ----------------------------------------------------------------------------------------

_POLY = 0x8005


def _make_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ _POLY) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


CRC_TABLE = _make_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16 (poly 0x8005, MSB first, init ``crc``) over ``data``."""
    t = CRC_TABLE
    for b in bytes(data):
        crc = ((crc << 8) ^ t[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


_POLY_X16 = 0x10000 | _POLY  # x^16 + x^15 + x^2 + 1


def crc16_shift(crc: int, n_bytes: int) -> int:
    """``crc`` carried over ``n_bytes`` zero bytes: crc · x^(8 n) mod P.

    The CRC (init 0, no final XOR) is linear, so for a stream with running CRC R_k after its
    first k bytes, the CRC of bytes [h, e) is R_e ⊕ crc16_shift(R_h, e − h): a frame anywhere in
    a buffer is checked in O(1) once the running CRC has passed its end."""
    x = _pow_x8(n_bytes)
    out = 0
    while x:  # carry-less product crc · x, reduced mod P as it goes
        if x & 1:
            out ^= crc
        x >>= 1
        crc <<= 1
        if crc & 0x10000:
            crc ^= _POLY_X16
    return out


_X8N: list[int] = [1]  # x^(8 n) mod P, grown on demand


def _pow_x8(n: int) -> int:
    t = CRC_TABLE
    while len(_X8N) <= n:
        r = _X8N[-1]
        _X8N.append(((r << 8) ^ t[(r >> 8) & 0xFF]) & 0xFFFF)
    return _X8N[n]


# --- stuffing -----------------------------------------------------------------------------------

_PAT = b"\xff\xff\xfd"
_PAT_STUFFED = b"\xff\xff\xfd\xfd"


def stuff(body: bytes) -> bytes:
    """FF FF FD → FF FF FD FD (a match always ends in FD, so matches cannot overlap)."""
    return body.replace(_PAT, _PAT_STUFFED)


def unstuff(body: bytes) -> bytes:
    """FF FF FD FD → FF FF FD (inverse of :func:`stuff`)."""
    return body.replace(_PAT_STUFFED, _PAT)


# --- packets ------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Packet:
    """A decoded packet. ``params`` are unstuffed; for STATUS they exclude the ERROR byte."""

    id: int
    instruction: int
    params: bytes = b""
    error: int = 0  # STATUS only

    @property
    def is_status(self) -> bool:
        return self.instruction == STATUS

    @property
    def status_error(self) -> StatusError:
        return StatusError(self.error)

    def encode(self) -> bytes:
        if self.is_status:
            return encode_status(self.id, self.error, self.params)
        return encode_instruction(self.id, self.instruction, self.params)


@dataclass(frozen=True, slots=True)
class FrameError:
    """An event from :class:`PacketParser`: bytes that were dropped, and why."""

    reason: str
    discarded: int  # bytes dropped from the stream
    id: int | None = None  # when the header was intact (e.g. a bad CRC)
    instruction: int | None = None


def _frame(dxl_id: int, body: bytes) -> bytes:
    if not 0 <= dxl_id <= 0xFE or dxl_id == 0xFD:
        raise ProtocolError(f"invalid DYNAMIXEL id {dxl_id}")
    sb = stuff(body)
    n = len(sb) + 2
    if n + 7 > 0xFFFF:
        raise ProtocolError(f"packet too long ({n} bytes)")
    head = HEADER + bytes((dxl_id, n & 0xFF, n >> 8))
    msg = head + sb
    c = crc16(msg)
    return msg + bytes((c & 0xFF, c >> 8))


def encode_instruction(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    if not 0 <= instruction <= 0xFF:
        raise ProtocolError(f"invalid instruction {instruction}")
    return _frame(dxl_id, bytes((instruction,)) + bytes(params))


def encode_status(dxl_id: int, error: int = 0, params: bytes = b"") -> bytes:
    if not 0 <= error <= 0xFF:
        raise ProtocolError(f"invalid error byte {error}")
    return _frame(dxl_id, bytes((STATUS, error)) + bytes(params))


def _u16(v: int) -> bytes:
    if not 0 <= v <= 0xFFFF:
        raise ProtocolError(f"value {v} does not fit 16 bits")
    return struct.pack("<H", v)


def _check_id(dxl_id: int) -> None:
    if not 0 <= dxl_id <= MAX_ID:
        raise ProtocolError(f"invalid DYNAMIXEL id {dxl_id} (0..{MAX_ID})")


def ping(dxl_id: int) -> bytes:
    return encode_instruction(dxl_id, Instruction.PING)


def read(dxl_id: int, address: int, length: int) -> bytes:
    return encode_instruction(dxl_id, Instruction.READ, _u16(address) + _u16(length))


def write(dxl_id: int, address: int, data: bytes) -> bytes:
    return encode_instruction(dxl_id, Instruction.WRITE, _u16(address) + bytes(data))


def reg_write(dxl_id: int, address: int, data: bytes) -> bytes:
    return encode_instruction(dxl_id, Instruction.REG_WRITE, _u16(address) + bytes(data))


def action(dxl_id: int = BROADCAST_ID) -> bytes:
    return encode_instruction(dxl_id, Instruction.ACTION)


def reboot(dxl_id: int) -> bytes:
    return encode_instruction(dxl_id, Instruction.REBOOT)


def factory_reset(dxl_id: int, option: int = 0xFF) -> bytes:
    """option 0xFF: reset all; 0x01: all but ID; 0x02: all but ID and baud rate."""
    if option not in (0x01, 0x02, 0xFF):
        raise ProtocolError(f"invalid factory-reset option 0x{option:02x}")
    return encode_instruction(dxl_id, Instruction.FACTORY_RESET, bytes((option,)))


def sync_read(address: int, length: int, ids: Sequence[int]) -> bytes:
    for i in ids:
        _check_id(i)
    return encode_instruction(
        BROADCAST_ID, Instruction.SYNC_READ, _u16(address) + _u16(length) + bytes(ids)
    )


def sync_write(address: int, length: int, data: Mapping[int, bytes]) -> bytes:
    """One packet writing ``length`` bytes at ``address`` to every id in ``data`` (no replies)."""
    body = bytearray(_u16(address) + _u16(length))
    for i, d in data.items():
        _check_id(i)
        if len(d) != length:
            raise ProtocolError(f"sync-write data for id {i} is {len(d)} bytes, expected {length}")
        body.append(i)
        body += d
    return encode_instruction(BROADCAST_ID, Instruction.SYNC_WRITE, bytes(body))


def bulk_read(items: Iterable[tuple[int, int, int]]) -> bytes:
    """items: (id, address, length) per servo."""
    body = bytearray()
    for i, a, n in items:
        _check_id(i)
        body.append(i)
        body += _u16(a) + _u16(n)
    return encode_instruction(BROADCAST_ID, Instruction.BULK_READ, bytes(body))


def bulk_write(items: Iterable[tuple[int, int, bytes]]) -> bytes:
    """items: (id, address, data) per servo."""
    body = bytearray()
    for i, a, d in items:
        _check_id(i)
        body.append(i)
        body += _u16(a) + _u16(len(d)) + bytes(d)
    return encode_instruction(BROADCAST_ID, Instruction.BULK_WRITE, bytes(body))


# --- param decoders (the servo side) ------------------------------------------------------------


def decode_read(params: bytes) -> tuple[int, int]:
    """READ / SYNC_READ head → (address, length)."""
    if len(params) != 4:
        raise ProtocolError(f"READ needs 4 param bytes, got {len(params)}")
    a, n = struct.unpack("<HH", params)
    return a, n


def decode_write(params: bytes) -> tuple[int, bytes]:
    """WRITE / REG_WRITE → (address, data)."""
    if len(params) < 3:
        raise ProtocolError(f"WRITE needs >= 3 param bytes, got {len(params)}")
    return struct.unpack_from("<H", params)[0], bytes(params[2:])


def decode_sync_read(params: bytes) -> tuple[int, int, list[int]]:
    if len(params) < 5:
        raise ProtocolError(f"SYNC_READ needs >= 5 param bytes, got {len(params)}")
    a, n = struct.unpack_from("<HH", params)
    return a, n, list(params[4:])


def decode_sync_write(params: bytes) -> tuple[int, int, dict[int, bytes]]:
    if len(params) < 4:
        raise ProtocolError(f"SYNC_WRITE needs >= 4 param bytes, got {len(params)}")
    a, n = struct.unpack_from("<HH", params)
    rest = params[4:]
    if n == 0 or len(rest) % (n + 1):
        raise ProtocolError(f"SYNC_WRITE body of {len(rest)} bytes is not a multiple of {n + 1}")
    out: dict[int, bytes] = {}
    for k in range(0, len(rest), n + 1):
        out[rest[k]] = bytes(rest[k + 1 : k + 1 + n])
    return a, n, out


def decode_bulk_read(params: bytes) -> list[tuple[int, int, int]]:
    if not params or len(params) % 5:
        raise ProtocolError(f"BULK_READ body of {len(params)} bytes is not a multiple of 5")
    return [struct.unpack_from("<BHH", params, k) for k in range(0, len(params), 5)]


def decode_bulk_write(params: bytes) -> list[tuple[int, int, bytes]]:
    out: list[tuple[int, int, bytes]] = []
    k = 0
    while k < len(params):
        if len(params) - k < 5:
            raise ProtocolError("BULK_WRITE entry truncated")
        i, a, n = struct.unpack_from("<BHH", params, k)
        k += 5
        if n == 0 or len(params) - k < n:
            raise ProtocolError(f"BULK_WRITE entry for id {i} has bad length {n}")
        out.append((i, a, bytes(params[k : k + n])))
        k += n
    if not out:
        raise ProtocolError("empty BULK_WRITE")
    return out


# --- streaming parser ---------------------------------------------------------------------------


def stuffed_length_bound(n: int) -> int:
    """The most bytes ``n`` body bytes can take once stuffed (one FD per FF FF FD)."""
    return n + n // 3


def status_length(n_params: int) -> int:
    """The largest LEN of a status packet carrying ``n_params`` parameter bytes."""
    return stuffed_length_bound(2 + n_params) + 2  # INST, ERROR, params stuffed; CRC


def reply_params(tx: bytes) -> int:
    """The parameter bytes of the largest status a servo sends back to ``tx`` (instruction
    packets, back to back): the read length for READ / SYNC_READ / BULK_READ, 3 for PING
    (model number, firmware), none for the rest. Bytes that are no instruction packet count as
    the largest status there is."""
    most = 0
    for ev in PacketParser().feed(tx):
        if isinstance(ev, FrameError) or ev.is_status:
            return DEFAULT_MAX_LENGTH
        p = ev.params
        if ev.instruction == Instruction.PING:
            most = max(most, 3)
        elif ev.instruction in (Instruction.READ, Instruction.SYNC_READ) and len(p) >= 4:
            most = max(most, p[2] | (p[3] << 8))
        elif ev.instruction == Instruction.BULK_READ:
            for k in range(0, len(p) - 4, 5):
                most = max(most, p[k + 3] | (p[k + 4] << 8))
    return most


class PacketParser:
    """Streaming decoder: ``feed(bytes) -> list[Packet | FrameError]``.

    Garbage before a header, absurd lengths and bad CRCs yield a :class:`FrameError` and the
    parser resumes scanning one byte after the rejected header, so a real packet hidden inside a
    false frame is still found. It never raises on input bytes.

    Work per input byte is bounded: a LEN above ``max_length`` is refused from the header
    alone (set it to the largest packet the use can see: :func:`status_length` of the expected
    reply, :data:`MAX_INSTRUCTION_LENGTH` on a servo's side), and a candidate frame's CRC is
    read off a running CRC of the buffer (:func:`crc16_shift`), so overlapping false headers do
    not each cost a pass over their claimed length. Each byte is scanned and CRC'd once.
    """

    def __init__(self, max_length: int = DEFAULT_MAX_LENGTH) -> None:
        self._buf = bytearray()
        # _crc[k]: running CRC up to _buf[k] (from an arbitrary origin; only differences count)
        self._crc: list[int] = [0]
        self.max_length = max_length
        self.packets = 0
        self.errors = 0
        self.crc_bytes = 0  # bytes the running CRC has taken in: at most one pass over the input

    def reset(self) -> None:
        self._buf.clear()
        self._crc = [0]

    @property
    def pending(self) -> int:
        """Bytes buffered waiting for the rest of a frame."""
        return len(self._buf)

    def _crc_of(self, h: int, e: int) -> int:
        """CRC-16 of ``_buf[h:e]`` (the running CRC extended to e as needed)."""
        R, buf, t = self._crc, self._buf, CRC_TABLE
        r = R[-1]
        self.crc_bytes += max(0, e - (len(R) - 1))
        for b in buf[len(R) - 1 : e]:
            r = ((r << 8) ^ t[((r >> 8) ^ b) & 0xFF]) & 0xFFFF
            R.append(r)
        return R[e] ^ crc16_shift(R[h], e - h)

    def _drop(self, k: int) -> None:
        del self._buf[:k]
        R = self._crc
        if k < len(R):
            del R[:k]
        else:
            self._crc = [0]

    def feed(self, data: bytes) -> list[Packet | FrameError]:
        buf = self._buf
        buf += data
        out: list[Packet | FrameError] = []
        i = 0  # scan position; everything before it is consumed
        while True:
            h = buf.find(HEADER, i)
            if h < 0:
                # keep a possible partial header at the end
                keep = 0
                for k in (3, 2, 1):
                    if len(buf) - i >= k and buf[-k:] == HEADER[:k]:
                        keep = k
                        break
                drop = len(buf) - keep - i
                if drop:
                    out.append(FrameError("no header", drop))
                    i += drop
                break
            if h > i:
                out.append(FrameError("garbage before header", h - i))
                i = h
            if len(buf) - i < 7:
                break
            dxl_id = buf[i + 4]
            n = buf[i + 5] | (buf[i + 6] << 8)
            if n < 3 or n > self.max_length or dxl_id == 0xFF or dxl_id == 0xFD:
                out.append(FrameError(f"bad id {dxl_id} or length {n}", 1))
                i += 1
                continue
            end = i + 7 + n
            if len(buf) < end:
                break
            inst = buf[i + 7]
            c = buf[end - 2] | (buf[end - 1] << 8)
            if self._crc_of(i, end - 2) != c:
                out.append(FrameError("CRC mismatch", 1, dxl_id, inst))
                i += 1
                continue
            body = unstuff(bytes(buf[i + 8 : end - 2]))
            if inst == STATUS:
                if not body:
                    out.append(FrameError("status without error byte", 1, dxl_id, inst))
                    i += 1
                    continue
                pkt = Packet(dxl_id, inst, body[1:], body[0])
            else:
                pkt = Packet(dxl_id, inst, body)
            i = end
            out.append(pkt)
        if i:
            self._drop(i)
        for ev in out:
            if isinstance(ev, FrameError):
                self.errors += 1
            else:
                self.packets += 1
        return out


# --- SITL lockstep: end of replies ------------------------------------------------------------
# In a lockstep SITL world the bus answers while sim time stands still, so "no status within
# 20 ms of wall time" says nothing about a servo. The simulated chain therefore closes its answer
# to each instruction packet with a status from the broadcast id (which no real servo sends),
# carrying that packet's CRC: what has not answered by then will not. Hardware never sends it.


def end_marker(instruction: bytes) -> bytes:
    """The end-of-replies marker for the instruction packet ``instruction`` (its full bytes)."""
    return encode_status(BROADCAST_ID, 0, bytes(instruction[-2:]))


def is_end_marker(p: Packet, instruction: bytes) -> bool:
    """Whether ``p`` is the end-of-replies marker of ``instruction``."""
    return p.is_status and p.id == BROADCAST_ID and bytes(p.params) == bytes(instruction[-2:])
