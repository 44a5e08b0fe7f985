"""NatNet codec: hand-built packets (independent of the encoder), round trips, garbage."""

from __future__ import annotations

import contextlib
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.errors import ProtocolError
from drivers.mocap import natnet as nn

VERSIONS = [(3, 0), (3, 1), (4, 0), (4, 1)]


def _hand_frame_41() -> bytes:
    """A NatNet 4.1 frame written field by field from the SDK's layout."""
    p = struct.pack("<i", 4242)  # frame number
    ms = b"hex\0" + struct.pack("<i3f", 1, 0.1, 0.2, 0.3)
    p += struct.pack("<ii", 1, len(ms)) + ms  # marker sets
    p += struct.pack("<ii", 0, 0)  # legacy markers
    rb = struct.pack("<i3f4ffh", 7, 1.0, 1.5, -2.0, 0.0, 0.0, 0.0, 1.0, 0.0003, 1)
    p += struct.pack("<ii", 1, len(rb)) + rb  # rigid bodies
    p += struct.pack("<ii", 0, 0)  # skeletons
    p += struct.pack("<ii", 0, 0)  # assets (4.1)
    lm = struct.pack("<i3ffhf", (7 << 16) | 2, 0.1, 0.2, 0.3, 0.014, 4, 0.0001)
    p += struct.pack("<ii", 1, len(lm)) + lm  # labeled markers
    fp = struct.pack("<ii", 3, 1) + struct.pack("<if", 1, 9.81)
    p += struct.pack("<ii", 1, len(fp)) + fp  # force plates
    p += struct.pack("<ii", 0, 0)  # devices
    p += struct.pack("<IIdQQQIIh", 11, 22, 12.5, 1000, 1500, 2000, 33, 44, 2)
    return struct.pack("<hh", 7, len(p)) + p


def test_decode_hand_built_41() -> None:
    mid, payload = nn.decode_packet(_hand_frame_41())
    assert mid == nn.MessageId.FRAMEOFDATA
    f = nn.decode_frame(payload, (4, 1))
    assert f.frame_number == 4242
    assert f.marker_sets[0].name == "hex" and len(f.marker_sets[0].markers) == 1
    rb = f.rigid_bodies[0]
    assert rb.id == 7 and rb.position == (1.0, 1.5, -2.0)
    assert rb.quaternion == (0.0, 0.0, 0.0, 1.0) and rb.tracking_valid
    assert abs(rb.mean_error - 0.0003) < 1e-9
    assert f.labeled_markers[0].id == (7 << 16) | 2 and f.labeled_markers[0].params == 4
    assert f.force_plates[0].id == 3 and abs(f.force_plates[0].channels[0][0] - 9.81) < 1e-6
    assert (f.timecode, f.timecode_subframe, f.timestamp) == (11, 22, 12.5)
    assert (f.stamp_mid_exposure, f.stamp_data_received, f.stamp_transmit) == (1000, 1500, 2000)
    assert (f.precision_timestamp_secs, f.precision_timestamp_frac) == (33, 44)
    assert f.tracked_models_changed
    # and the encoder writes exactly those bytes
    assert nn.encode_frame(f, (4, 1)) == _hand_frame_41()


def test_decode_hand_built_30_no_sizes() -> None:
    p = struct.pack("<i", 1) + struct.pack("<i", 0) + struct.pack("<i", 0)
    p += struct.pack("<i", 1) + struct.pack(
        "<i3f4ffh", 2, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0
    )
    p += struct.pack("<i", 0) + struct.pack("<i", 0) + struct.pack("<ii", 0, 0)
    p += struct.pack("<IIdQQQh", 0, 0, 1.0, 1, 2, 3, 0)
    f = nn.decode_frame(p, (3, 0))
    assert f.rigid_bodies[0].id == 2 and not f.rigid_bodies[0].tracking_valid
    assert f.stamp_transmit == 3
    assert nn.encode_frame(f, (3, 0))[4:] == p


def test_connect_layout_and_server_info() -> None:
    b = nn.encode_connect(nn.ConnectRequest("Ping", (4, 1, 0, 0)))
    mid, size = struct.unpack_from("<hh", b)
    assert mid == 0 and size == 271 and len(b) == 275
    assert b[4:8] == b"Ping" and b[4 + 265 : 4 + 269] == bytes([4, 1, 0, 0])
    req = nn.decode_connect(nn.decode_packet(b)[1])
    assert req.natnet_version == (4, 1, 0, 0) and req.client_name == "Ping"
    si = nn.ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0), 10_000_000, 1511, False)
    raw = nn.encode_server_info(si)
    assert len(raw) == 4 + 279
    assert struct.unpack_from("<Q", raw, 4 + 264)[0] == 10_000_000
    assert nn.decode_server_info(nn.decode_packet(raw)[1]) == si
    # the SDK appends a NUL after empty requests: trailing bytes are ignored
    assert nn.decode_packet(nn.encode_empty(nn.MessageId.REQUEST_MODELDEF) + b"\0") == (4, b"")


def test_model_def_hand_built_41() -> None:
    rb = b"target\0" + struct.pack("<ii3f", 2, -1, 0.0, 0.0, 0.0) + struct.pack("<i", 2)
    rb += (
        struct.pack("<3f3f", 0.01, 0.0, 0.0, 0.0, 0.02, 0.0)
        + struct.pack("<ii", 1, 2)
        + b"M1\0M2\0"
    )
    p = struct.pack("<i", 1) + struct.pack("<ii", 1, len(rb)) + rb
    d = nn.decode_model_def(p, (4, 1))
    assert nn.rigid_body_names(d) == {2: "target"}
    assert d[0].markers[1].name == "M2" and d[0].markers[1].active_label == 2  # type: ignore[union-attr]
    assert nn.encode_model_def(d, (4, 1))[4:] == p


f32 = st.floats(width=32, allow_nan=False, min_value=-1e3, max_value=1e3)
v3 = st.tuples(f32, f32, f32)
i32 = st.integers(-(2**31), 2**31 - 1)
i16 = st.integers(-(2**15), 2**15 - 1)
name = st.text(st.characters(blacklist_characters="\0", blacklist_categories=("Cs",)), max_size=12)
rbd = st.builds(nn.RigidBodyData, i32, v3, st.tuples(f32, f32, f32, f32), f32, i16)
lmd = st.builds(nn.LabeledMarker, i32, v3, f32, i16, f32)
ana = st.builds(
    nn.AnalogData, i32, st.lists(st.lists(f32, max_size=3).map(tuple), max_size=2).map(tuple)
)
small = {"max_size": 3}


@st.composite
def frames(draw: st.DrawFn, version: tuple[int, int]) -> nn.FrameOfData:
    return nn.FrameOfData(
        frame_number=draw(i32),
        marker_sets=tuple(
            draw(
                st.lists(
                    st.builds(nn.MarkerSetData, name, st.lists(v3, **small).map(tuple)), **small
                )
            )
        ),
        legacy_markers=tuple(draw(st.lists(v3, **small))),
        rigid_bodies=tuple(draw(st.lists(rbd, max_size=4))),
        skeletons=tuple(
            draw(
                st.lists(
                    st.builds(nn.SkeletonData, i32, st.lists(rbd, **small).map(tuple)), max_size=2
                )
            )
        ),
        assets=tuple(
            draw(
                st.lists(
                    st.builds(
                        nn.AssetData,
                        i32,
                        st.lists(rbd, max_size=2).map(tuple),
                        st.lists(lmd, max_size=2).map(tuple),
                    ),
                    max_size=2,
                )
            )
        )
        if version >= (4, 1)
        else (),
        labeled_markers=tuple(draw(st.lists(lmd, **small))),
        force_plates=tuple(draw(st.lists(ana, max_size=2))),
        devices=tuple(draw(st.lists(ana, max_size=2))),
        timecode=draw(st.integers(0, 2**32 - 1)),
        timecode_subframe=draw(st.integers(0, 2**32 - 1)),
        timestamp=draw(st.floats(allow_nan=False)),
        stamp_mid_exposure=draw(st.integers(0, 2**64 - 1)),
        stamp_data_received=draw(st.integers(0, 2**64 - 1)),
        stamp_transmit=draw(st.integers(0, 2**64 - 1)),
        precision_timestamp_secs=draw(st.integers(0, 2**32 - 1)) if version >= (4, 0) else 0,
        precision_timestamp_frac=draw(st.integers(0, 2**32 - 1)) if version >= (4, 0) else 0,
        params=draw(i16),
    )


@pytest.mark.parametrize("version", VERSIONS)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_frame_round_trip(version: tuple[int, int], data: st.DataObject) -> None:
    f = data.draw(frames(version))
    mid, payload = nn.decode_packet(nn.encode_frame(f, version))
    assert mid == nn.MessageId.FRAMEOFDATA
    assert nn.decode_frame(payload, version) == f


rbdesc = st.builds(
    nn.RigidBodyDescription,
    name,
    i32,
    i32,
    v3,
    st.lists(st.builds(nn.RigidBodyMarkerDescription, v3, i32, name), **small).map(tuple),
)
desc = st.one_of(
    st.builds(nn.MarkerSetDescription, name, st.lists(name, **small).map(tuple)),
    rbdesc,
    st.builds(nn.SkeletonDescription, name, i32, st.lists(rbdesc, max_size=2).map(tuple)),
)


@pytest.mark.parametrize("version", [(4, 0), (4, 1)])
@settings(max_examples=60, deadline=None)
@given(ds=st.lists(desc, max_size=4))
def test_model_def_round_trip(version: tuple[int, int], ds: list[nn.Description]) -> None:
    mid, payload = nn.decode_packet(nn.encode_model_def(ds, version))
    assert mid == nn.MessageId.MODELDEF
    assert nn.decode_model_def(payload, version) == ds


def test_raw_description_skipped_in_41() -> None:
    ds: list[nn.Description] = [
        nn.RawDescription(5, b"\x01\x02\x03"),
        nn.RigidBodyDescription("a", 1),
    ]
    out = nn.decode_model_def(nn.decode_packet(nn.encode_model_def(ds, (4, 1)))[1], (4, 1))
    assert out == ds
    with pytest.raises(ProtocolError):  # 3.x cannot skip an unknown type
        nn.decode_model_def(struct.pack("<ii", 1, 5) + b"\0" * 20, (3, 1))


def _only_protocol_errors(fn, b: bytes) -> None:  # type: ignore[no-untyped-def]
    with contextlib.suppress(ProtocolError):
        fn(b)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400), st.sampled_from(VERSIONS))
def test_garbage_raises_only_protocol_error(b: bytes, version: tuple[int, int]) -> None:
    _only_protocol_errors(nn.decode_packet, b)
    _only_protocol_errors(lambda x: nn.decode_frame(x, version), b)
    _only_protocol_errors(lambda x: nn.decode_model_def(x, version), b)
    _only_protocol_errors(nn.decode_server_info, b)
    _only_protocol_errors(nn.decode_connect, b)
    _only_protocol_errors(nn.decode_string, b)


def test_every_truncation_rejected() -> None:
    payload = nn.decode_packet(_hand_frame_41())[1]
    for n in range(len(payload)):
        with pytest.raises(ProtocolError):
            nn.decode_frame(payload[:n], (4, 1))
    with pytest.raises(ProtocolError):
        nn.decode_packet(_hand_frame_41()[:-1])  # size field promises more


def test_absurd_counts_and_size_mismatch() -> None:
    payload = bytearray(nn.decode_packet(_hand_frame_41())[1])
    rb_count_at = 4 + 8 + 4 + 12 + 4 + 8  # frame, ms hdr, "hex\0", count+marker, legacy hdr
    assert struct.unpack_from("<i", payload, rb_count_at)[0] == 1
    for bad in (10**9, -1):
        p = bytearray(payload)
        struct.pack_into("<i", p, rb_count_at, bad)
        with pytest.raises(ProtocolError, match="absurd"):
            nn.decode_frame(bytes(p), (4, 1))
    p = bytearray(payload)
    struct.pack_into("<i", p, rb_count_at + 4, 39)  # rigid-body section size off by one
    with pytest.raises(ProtocolError):
        nn.decode_frame(bytes(p), (4, 1))
    with pytest.raises(ProtocolError, match="not supported"):
        nn.decode_frame(bytes(payload), (2, 9))


def test_encoder_refuses_unencodable() -> None:
    with pytest.raises(ValueError):
        nn.encode_frame(nn.FrameOfData(frame_number=2**40))
    with pytest.raises(ValueError):
        nn.encode_model_def([nn.RigidBodyDescription("a\0b", 1)], (4, 1))
