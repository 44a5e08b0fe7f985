"""DYNAMIXEL Protocol 2.0 codec: CRC against the ROBOTIS SDK, framing, stuffing, parser."""

from __future__ import annotations

import struct

import dynamixel_sdk
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.errors import ProtocolError
from drivers.arm.dynamixel import protocol as dxl
from drivers.arm.dynamixel.protocol import ErrorCode, FrameError, Instruction, Packet, PacketParser

SDK = dynamixel_sdk.PacketHandler(2.0)


def packets(events: list[Packet | FrameError]) -> list[Packet]:
    return [e for e in events if isinstance(e, Packet)]


def test_crc_check_value() -> None:
    # CRC-16/BUYPASS (poly 0x8005, init 0, no reflection): catalogue check value
    assert dxl.crc16(b"123456789") == 0xFEE8


@given(st.binary(max_size=300))
def test_crc_matches_robotis_sdk(data: bytes) -> None:
    assert dxl.crc16(data) == SDK.updateCRC(0, list(data), len(data))


@given(st.binary(max_size=100), st.binary(max_size=100))
def test_crc_is_incremental(a: bytes, b: bytes) -> None:
    assert dxl.crc16(b, dxl.crc16(a)) == dxl.crc16(a + b)


def test_emanual_examples() -> None:
    # e-Manual, Protocol 2.0: PING to ID 1, READ of Present Position (132, 4 bytes) from ID 1
    assert dxl.ping(1) == bytes.fromhex("FFFFFD0001030001194E")
    assert dxl.read(1, 132, 4) == bytes.fromhex("FFFFFD00010700028400040 01D15".replace(" ", ""))


def _sdk_frame(dxl_id: int, inst: int, params: bytes) -> bytes:
    """What the SDK puts on the wire (its own stuffing and CRC)."""
    n = len(params) + 3
    pkt = [0xFF, 0xFF, 0xFD, 0x00, dxl_id, n & 0xFF, n >> 8, inst, *params, 0, 0]
    pkt = SDK.addStuffing(pkt)
    total = (pkt[5] | pkt[6] << 8) + 7
    crc = SDK.updateCRC(0, pkt, total - 2)
    pkt[total - 2], pkt[total - 1] = crc & 0xFF, crc >> 8
    return bytes(pkt[:total])


@given(
    st.integers(0, 252),
    st.sampled_from(list(Instruction)),
    st.lists(st.sampled_from([0x00, 0xFD, 0xFF, 0x01]), max_size=40).map(bytes),
)
def test_encoding_matches_sdk_including_stuffing(dxl_id: int, inst: int, params: bytes) -> None:
    assert dxl.encode_instruction(dxl_id, inst, params) == _sdk_frame(dxl_id, inst, params)


def test_stuffing_examples() -> None:
    assert dxl.stuff(b"\xff\xff\xfd") == b"\xff\xff\xfd\xfd"
    assert dxl.stuff(b"\xff\xff\xff\xfd\xff\xff\xfd") == b"\xff\xff\xff\xfd\xfd\xff\xff\xfd\xfd"
    assert dxl.stuff(b"\xff\xff\xfd\xfd") == b"\xff\xff\xfd\xfd\xfd"
    raw = dxl.write(1, 116, b"\xff\xff\xfd\x00")
    assert raw.count(dxl.HEADER) == 1  # the header cannot appear inside the body
    (p,) = packets(PacketParser().feed(raw))
    assert p.params == struct.pack("<H", 116) + b"\xff\xff\xfd\x00"


@given(st.binary(max_size=200))
def test_stuff_roundtrip(body: bytes) -> None:
    s = dxl.stuff(body)
    assert dxl.unstuff(s) == body
    assert b"\xff\xff\xfd" not in s.replace(b"\xff\xff\xfd\xfd", b"")


params_st = st.lists(
    st.sampled_from([0x00, 0xFD, 0xFF, 0x55, 0x7F]) | st.integers(0, 255), max_size=120
).map(bytes)


@given(
    st.integers(0, 0xFE).filter(lambda i: i != 0xFD),
    st.integers(0, 0xFF).filter(lambda i: i != dxl.STATUS),
    params_st,
    st.lists(st.integers(1, 30), max_size=8),
)
def test_instruction_roundtrip_in_chunks(
    dxl_id: int, inst: int, params: bytes, cuts: list[int]
) -> None:
    raw = dxl.encode_instruction(dxl_id, inst, params)
    parser = PacketParser()
    out: list[Packet | FrameError] = []
    k = 0
    for c in cuts:
        out += parser.feed(raw[k : k + c])
        k += c
    out += parser.feed(raw[k:])
    assert out == [Packet(dxl_id, inst, params)]


@given(st.integers(0, 0xFC), st.integers(0, 0xFF), params_st)
def test_status_roundtrip(dxl_id: int, err: int, params: bytes) -> None:
    (p,) = PacketParser().feed(dxl.encode_status(dxl_id, err, params))
    assert isinstance(p, Packet)
    assert (p.id, p.error, p.params, p.is_status) == (dxl_id, err, params, True)
    assert p.encode() == dxl.encode_status(dxl_id, err, params)


@settings(max_examples=300)
@given(st.binary(max_size=400))
def test_garbage_never_raises(data: bytes) -> None:
    parser = PacketParser()
    for k in range(0, len(data), 17):
        for ev in parser.feed(data[k : k + 17]):
            assert isinstance(ev, Packet | FrameError)
    assert parser.pending <= max(len(data), 3)


@given(
    st.binary(max_size=60).filter(lambda b: dxl.HEADER[:1] not in b),
    params_st,
    st.binary(max_size=60),
)
def test_resync_after_garbage(pre: bytes, params: bytes, post: bytes) -> None:
    good = dxl.encode_instruction(3, Instruction.WRITE, params)
    evs = PacketParser().feed(pre + good + good + post)
    assert packets(evs)[:2] == [Packet(3, Instruction.WRITE, params)] * 2


@given(params_st, st.integers(0, 200), st.integers(1, 255))
def test_corrupted_crc_is_reported_and_next_packet_found(
    params: bytes, pos: int, flip: int
) -> None:
    good = dxl.encode_instruction(5, Instruction.WRITE, params)
    bad = bytearray(good)
    i = 7 + pos % (len(bad) - 7)  # corrupt after the header (inst, params or CRC)
    bad[i] ^= flip
    evs = PacketParser().feed(bytes(bad) + good)
    assert Packet(5, Instruction.WRITE, params) in evs
    assert evs[-1] == Packet(5, Instruction.WRITE, params)
    assert any(isinstance(e, FrameError) for e in evs)


def test_crc_error_event_names_id() -> None:
    bad = bytearray(dxl.ping(7))
    bad[-1] ^= 0xFF
    (ev, *_rest) = PacketParser().feed(bytes(bad))
    assert isinstance(ev, FrameError) and ev.reason == "CRC mismatch"
    assert (ev.id, ev.instruction) == (7, Instruction.PING)


def test_absurd_length_and_truncation() -> None:
    p = PacketParser()
    absurd = dxl.HEADER + bytes((1, 0xFF, 0xFF)) + b"\x01" * 5
    evs = p.feed(absurd + dxl.ping(2))
    assert evs[-1] == Packet(2, Instruction.PING)
    assert any(isinstance(e, FrameError) and "length" in e.reason for e in evs)
    # too-short length (< inst + CRC)
    assert packets(p.feed(dxl.HEADER + bytes((1, 2, 0)) + dxl.ping(3))) == [
        Packet(3, Instruction.PING)
    ]
    # truncated: nothing yet, the rest completes it
    raw = dxl.read(4, 132, 4)
    assert p.feed(raw[:9]) == []
    assert p.pending == 9
    assert p.feed(raw[9:]) == [Packet(4, Instruction.READ, struct.pack("<HH", 132, 4))]


def test_group_builders_and_decoders() -> None:
    data = {1: b"\x01\x00\x00\x00", 2: b"\xff\xff\xfd\x00"}
    (p,) = packets(PacketParser().feed(dxl.sync_write(104, 4, data)))
    assert p.id == dxl.BROADCAST_ID and p.instruction == Instruction.SYNC_WRITE
    assert dxl.decode_sync_write(p.params) == (104, 4, data)
    (p,) = packets(PacketParser().feed(dxl.sync_read(126, 10, [1, 2, 8])))
    assert dxl.decode_sync_read(p.params) == (126, 10, [1, 2, 8])
    (p,) = packets(PacketParser().feed(dxl.bulk_read([(1, 132, 4), (8, 126, 2)])))
    assert dxl.decode_bulk_read(p.params) == [(1, 132, 4), (8, 126, 2)]
    items = [(1, 116, b"\x00\x08\x00\x00"), (2, 65, b"\x01")]
    (p,) = packets(PacketParser().feed(dxl.bulk_write(items)))
    assert dxl.decode_bulk_write(p.params) == items
    (p,) = packets(PacketParser().feed(dxl.factory_reset(1, 0x02)))
    assert p.params == b"\x02"
    for bad in (
        lambda: dxl.decode_sync_write(b"\x68\x00\x04\x00\x01\x00"),
        lambda: dxl.decode_bulk_read(b"\x01\x02"),
        lambda: dxl.decode_bulk_write(b"\x01\x74\x00\x04\x00\x00"),
        lambda: dxl.decode_read(b"\x00"),
        lambda: dxl.sync_write(104, 4, {1: b"\x00"}),
        lambda: dxl.ping(300),
        lambda: dxl.sync_read(126, 10, [254]),
        lambda: dxl.factory_reset(1, 7),
    ):
        with pytest.raises(ProtocolError):
            bad()


def test_status_error_decoding() -> None:
    e = dxl.StatusError(0x80 | ErrorCode.ACCESS)
    assert e.alert and e.code == ErrorCode.ACCESS and not e.ok
    assert "access" in e.describe() and "hardware" in e.describe()
    assert dxl.StatusError(0).ok
    assert dxl.StatusError(0x03).describe().startswith("CRC")
    err = dxl.DxlStatusError(4, 0x06, "goal velocity")
    assert err.dxl_id == 4 and "limit" in str(err)


# --- bounded work per byte --------------------------------------------------------------------


@given(st.binary(max_size=300), st.binary(max_size=300))
def test_crc_of_a_span_from_running_crcs(a: bytes, b: bytes) -> None:
    """crc(b) = R(a‖b) ⊕ R(a)·x^(8|b|): the identity the parser checks frames with."""
    assert dxl.crc16(b) == dxl.crc16(a + b) ^ dxl.crc16_shift(dxl.crc16(a), len(b))


def _bogus_header(n: int) -> bytes:
    return dxl.HEADER + bytes((1, n & 0xFF, n >> 8, dxl.STATUS))


def test_reply_parser_refuses_a_len_1024_header_at_once_and_keeps_the_next_frame() -> None:
    """A header claiming LEN = 1024 before a servo's real answer: with the length the request
    allows (as the transport sets it), the header is refused from its 7 bytes and the status
    behind it comes out in the same feed; nothing waits for the kilobyte."""
    good = dxl.encode_status(1, 0, bytes(range(10)))
    tx = dxl.sync_read(126, 10, [1, 2])
    p = PacketParser(dxl.status_length(dxl.reply_params(tx)))
    evs = p.feed(_bogus_header(1024) + b"\x01\x02" + good)
    assert packets(evs) == [Packet(1, dxl.STATUS, bytes(range(10)), 0)]
    assert any(isinstance(e, FrameError) and "length 1024" in e.reason for e in evs)
    assert p.pending == 0


def test_default_parser_finds_the_frame_inside_a_false_len_1024_span() -> None:
    """Without a use bound the false frame is refuted once its claimed bytes are in (bad CRC),
    and the real status inside that span is still found."""
    good = dxl.encode_status(3, 0, b"\x10\x20")
    p = PacketParser()
    evs = p.feed(_bogus_header(1024) + good)
    assert packets(evs) == []  # waiting for the claimed 1024 bytes
    evs = p.feed(bytes(1100))
    assert packets(evs) == [Packet(3, dxl.STATUS, b"\x10\x20", 0)]


@pytest.mark.parametrize("n", [1024, 1017, 300])
def test_false_headers_cost_one_crc_pass(n: int) -> None:
    """A stream of false headers each claiming LEN = n, 16 bytes apart: the running CRC takes
    in each byte at most once (a parser re-reading every claimed span would take in ~n/16
    times the input), and a valid frame after them is found."""
    unit = _bogus_header(n) + bytes(range(8))
    data = unit * 4096 + dxl.ping(5)
    p = PacketParser(dxl.MAX_INSTRUCTION_LENGTH if n <= dxl.MAX_INSTRUCTION_LENGTH else 1024)
    evs: list[Packet | FrameError] = []
    for k in range(0, len(data), 64):
        evs += p.feed(data[k : k + 64])
    evs += p.feed(bytes(1100))  # the tail lets the last false spans complete
    assert p.crc_bytes <= len(data) + 1100
    assert Packet(5, Instruction.PING) in evs


def test_reply_params_per_instruction() -> None:
    assert dxl.reply_params(dxl.ping(1)) == 3
    assert dxl.reply_params(dxl.read(1, 132, 4)) == 4
    assert dxl.reply_params(dxl.sync_read(126, 10, [1, 2, 3])) == 10
    assert dxl.reply_params(dxl.bulk_read([(1, 132, 4), (8, 126, 2), (2, 0, 12)])) == 12
    assert dxl.reply_params(dxl.write(1, 116, b"\x00\x00\x00\x00")) == 0
    goals = dxl.sync_write(104, 4, {1: bytes(4), 2: bytes(4)})
    assert dxl.reply_params(goals + dxl.sync_read(126, 10, [1, 2])) == 10  # as the cycle sends
    assert dxl.reply_params(b"\x00garbage") == dxl.DEFAULT_MAX_LENGTH
    # the longest legal status for the reply, stuffing included
    worst = dxl.encode_status(1, 0xFF, b"\xff\xfd" * 5)  # every FF FF FD gets an extra FD
    n = worst[5] | (worst[6] << 8)
    assert n <= dxl.status_length(10)
