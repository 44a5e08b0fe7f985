"""Zenoh mocap payload v1: layout, round trip, strict rejection."""

from __future__ import annotations

import contextlib
import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.errors import ProtocolError
from drivers.mocap import payload as pl


def _sample(**kw: object) -> pl.MocapSample:
    base: dict[str, object] = dict(
        rigid_body_id=3,
        frame_number=1234,
        t_transmit=100.25,
        latency=0.005,
        latency_received=0.002,
        mean_marker_error=0.0002,
        position=(1.0, 2.0, -3.0),
        quaternion_wxyz=(1.0, 0.0, 0.0, 0.0),
        tracking_valid=True,
        z_up=False,
    )
    base.update(kw)
    return pl.MocapSample(**base)  # type: ignore[arg-type]


def test_layout_is_documented_64_bytes() -> None:
    b = pl.encode(_sample())
    assert len(b) == pl.SIZE == 64
    assert b[0:2] == b"AG" and b[2] == 1 and b[3] == pl.FLAG_TRACKING_VALID
    assert struct.unpack_from("<i", b, 4)[0] == 3
    assert struct.unpack_from("<I", b, 8)[0] == 1234
    assert struct.unpack_from("<d", b, 12)[0] == 100.25
    assert struct.unpack_from("<3f", b, 32) == (1.0, 2.0, -3.0)
    assert struct.unpack_from("<4f", b, 44) == (1.0, 0.0, 0.0, 0.0)  # w first
    assert struct.unpack_from("<I", b, 60)[0] == 0


def test_z_up_and_invalid_flags() -> None:
    b = pl.encode(_sample(z_up=True, tracking_valid=False))
    assert b[3] == pl.FLAG_Z_UP
    s = pl.decode(b)
    assert s.z_up and not s.tracking_valid


f32 = st.floats(width=32, allow_nan=False, allow_infinity=False, min_value=-1e4, max_value=1e4)
pos32 = st.floats(width=32, min_value=0, max_value=1.0)


@given(
    rb=st.integers(-(2**31), 2**31 - 1),
    frame=st.integers(0, 2**32 - 1),
    t=st.floats(allow_nan=False, allow_infinity=False, min_value=-1e9, max_value=1e9),
    lat=pos32,
    lat_rx=pos32,
    err=pos32,
    p=st.tuples(f32, f32, f32),
    axis=st.tuples(f32, f32, f32).filter(lambda v: sum(c * c for c in v) > 1e-6),
    ang=st.floats(-math.pi, math.pi),
    valid=st.booleans(),
    zup=st.booleans(),
)
def test_round_trip(rb, frame, t, lat, lat_rx, err, p, axis, ang, valid, zup) -> None:  # type: ignore[no-untyped-def]
    n = math.sqrt(sum(c * c for c in axis))
    q = (math.cos(ang / 2), *(math.sin(ang / 2) * c / n for c in axis))
    s = _sample(
        rigid_body_id=rb,
        frame_number=frame,
        t_transmit=t,
        latency=lat,
        latency_received=lat_rx,
        mean_marker_error=err,
        position=p,
        quaternion_wxyz=q,
        tracking_valid=valid,
        z_up=zup,
    )
    d = pl.decode(pl.encode(s))
    assert d.rigid_body_id == rb and d.frame_number == frame and d.t_transmit == t
    assert d.position == p
    assert all(abs(a - b) < 1e-6 for a, b in zip(d.quaternion_wxyz, q, strict=True))
    assert d.tracking_valid == valid and d.z_up == zup
    assert abs(d.t_exposure - (t - d.latency)) < 1e-12


def _patch(b: bytes, off: int, fmt: str, *v: object) -> bytes:
    ba = bytearray(b)
    struct.pack_into(fmt, ba, off, *v)
    return bytes(ba)


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda b: b[:-1], "bad_length"),
        (lambda b: b + b"\0", "bad_length"),
        (lambda b: b"XX" + b[2:], "bad_magic"),
        (lambda b: _patch(b, 2, "<B", 2), "bad_version"),
        (lambda b: _patch(b, 3, "<B", 0x81), "reserved_bits"),
        (lambda b: _patch(b, 60, "<I", 1), "reserved_bits"),
        (lambda b: _patch(b, 32, "<f", float("nan")), "non_finite"),
        (lambda b: _patch(b, 12, "<d", float("inf")), "non_finite"),
        (lambda b: _patch(b, 20, "<f", -0.001), "negative_field"),
        (lambda b: _patch(b, 44, "<4f", 0.5, 0.0, 0.0, 0.0), "bad_quaternion"),
    ],
)
def test_strict_rejection(mutate, reason) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ProtocolError) as ei:
        pl.decode(mutate(pl.encode(_sample())))
    assert isinstance(ei.value, pl.PayloadError) and ei.value.reason == reason


@given(st.binary(max_size=80))
def test_garbage_only_protocol_error(b: bytes) -> None:
    with contextlib.suppress(ProtocolError):
        pl.decode(b)


def test_encode_refuses_nan_and_keys() -> None:
    with pytest.raises(ValueError):
        pl.encode(_sample(position=(float("nan"), 0.0, 0.0)))
    assert pl.key_for("hex") == "aerograsp/mocap/v1/rigid_body/hex"
    assert pl.name_from_key("aerograsp/mocap/v1/rigid_body/target") == "target"
    for bad in ["a/b", "x*", "", "with space"]:
        with pytest.raises(ValueError):
            pl.key_for(bad)
    with pytest.raises(ProtocolError):
        pl.name_from_key("aerograsp/mocap/v2/rigid_body/x")
