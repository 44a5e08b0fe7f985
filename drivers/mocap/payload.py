"""Zenoh mocap payload, version 1: one rigid-body sample per Zenoh sample.

Key expression: ``aerograsp/mocap/v1/rigid_body/<name>`` where ``<name>`` is the Motive rigid-body
name (a single key chunk: no ``/``, ``*``, ``$``, ``?``, ``#`` or whitespace).

The payload is a fixed 64-byte little-endian struct. Position and orientation are in **Motive's
frame, exactly as streamed** (Y-up by default, or Z-up: see the flags); the subscriber converts to
NED with its configured alignment (:mod:`drivers.mocap.frames`). The quaternion is written
**(w, x, y, z)** — NatNet's own order on its wire is (x, y, z, w): the relay reorders it.

====== ====== ======= ===================================================================
offset size   type    field
====== ====== ======= ===================================================================
0      2      char[2] magic ``b"AG"``
2      1      uint8   version = 1
3      1      uint8   flags: bit0 tracking valid, bit1 Z-up (0 = Y-up); bits 2–7 zero
4      4      int32   NatNet rigid-body (streaming) id
8      4      uint32  frame number (NatNet, wraps)
12     8      float64 ``t_transmit`` [s]: the frame's transmit time on the mocap clock
20     4      float32 ``latency`` [s]: mid-exposure → transmit (≥ 0)
24     4      float32 ``latency_received`` [s]: camera data received → transmit (≥ 0)
28     4      float32 mean marker error [m] (≥ 0)
32     12     float32 position x, y, z [m] of the rigid-body pivot, Motive frame
44     16     float32 quaternion w, x, y, z (unit): rigid-body frame → Motive frame
60     4      uint32  reserved, 0
====== ====== ======= ===================================================================

The measurement time on the mocap clock is ``t_transmit − latency`` (mid-exposure). A subscriber
maps it onto its own clock with an offset estimated from arrival times of ``t_transmit`` (both
ends of the latency are on the same clock, so the latency itself needs no sync).

Decoding is strict: wrong magic, version, length, reserved bits, NaN/Inf, a negative latency or
error, or a non-unit quaternion raise :class:`~bridge.errors.ProtocolError` (with ``reason`` set).
A later version will use a new magic/version and a new key prefix (``…/v2/…``).
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass

from bridge.errors import ProtocolError

MAGIC = b"AG"
VERSION = 1
KEY_PREFIX = "aerograsp/mocap/v1/rigid_body/"
FLAG_TRACKING_VALID = 0x01
FLAG_Z_UP = 0x02
_KNOWN_FLAGS = FLAG_TRACKING_VALID | FLAG_Z_UP

_STRUCT = struct.Struct("<2sBBiIdfff3f4fI")
SIZE = _STRUCT.size  # 64
assert SIZE == 64

_NAME_RE = re.compile(r"^[^/*$?#\s]+$")
_QUAT_NORM_TOL = 1e-3  # float32 round-off of a unit quaternion is ~1e-7; Motive's is unit


class PayloadError(ProtocolError):
    """A mocap payload was rejected; ``reason`` is a short stable tag for counters."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True, slots=True)
class MocapSample:
    """One rigid-body sample in Motive's frame (see the module table)."""

    rigid_body_id: int
    frame_number: int
    t_transmit: float  # [s] mocap clock
    latency: float  # [s] mid-exposure → transmit
    latency_received: float  # [s] camera data received → transmit
    mean_marker_error: float  # [m]
    position: tuple[float, float, float]  # [m] Motive frame
    quaternion_wxyz: tuple[float, float, float, float]  # rigid body → Motive
    tracking_valid: bool = True
    z_up: bool = False

    @property
    def t_exposure(self) -> float:
        """Mid-exposure time on the mocap clock [s]."""
        return self.t_transmit - self.latency


def key_for(name: str) -> str:
    """Zenoh key expression of rigid body ``name``."""
    if not _NAME_RE.match(name):
        raise ValueError(f"rigid-body name {name!r} cannot be a Zenoh key chunk")
    return KEY_PREFIX + name


def name_from_key(key: str) -> str:
    """Inverse of :func:`key_for` (raises ProtocolError on a foreign key)."""
    if not key.startswith(KEY_PREFIX) or not _NAME_RE.match(key[len(KEY_PREFIX) :]):
        raise PayloadError("bad_key", key)
    return key[len(KEY_PREFIX) :]


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def encode(s: MocapSample) -> bytes:
    """Pack a sample (raises ValueError on values that the decoder would reject)."""
    vals = (
        s.t_transmit,
        s.latency,
        s.latency_received,
        s.mean_marker_error,
        *s.position,
        *s.quaternion_wxyz,
    )
    if not _finite(*vals):
        raise ValueError("mocap sample holds NaN/Inf")
    if s.latency < 0 or s.latency_received < 0 or s.mean_marker_error < 0:
        raise ValueError("latency and marker error must be >= 0")
    n = math.sqrt(sum(q * q for q in s.quaternion_wxyz))
    if s.tracking_valid and abs(n - 1.0) > _QUAT_NORM_TOL:
        raise ValueError(f"quaternion norm {n} is not 1")
    flags = (FLAG_TRACKING_VALID if s.tracking_valid else 0) | (FLAG_Z_UP if s.z_up else 0)
    return _STRUCT.pack(
        MAGIC,
        VERSION,
        flags,
        s.rigid_body_id,
        s.frame_number & 0xFFFFFFFF,
        s.t_transmit,
        s.latency,
        s.latency_received,
        s.mean_marker_error,
        *s.position,
        *s.quaternion_wxyz,
        0,
    )


def decode(data: bytes | bytearray | memoryview) -> MocapSample:
    """Unpack and validate one payload (raises :class:`PayloadError`)."""
    if len(data) != SIZE:
        raise PayloadError("bad_length", f"{len(data)} bytes, expected {SIZE}")
    (
        magic,
        version,
        flags,
        rb_id,
        frame,
        t_tx,
        lat,
        lat_rx,
        err,
        px,
        py,
        pz,
        qw,
        qx,
        qy,
        qz,
        rsv,
    ) = _STRUCT.unpack(bytes(data))
    if magic != MAGIC:
        raise PayloadError("bad_magic", repr(magic))
    if version != VERSION:
        raise PayloadError("bad_version", str(version))
    if flags & ~_KNOWN_FLAGS or rsv != 0:
        raise PayloadError("reserved_bits", f"flags=0x{flags:02x} reserved={rsv}")
    if not _finite(t_tx, lat, lat_rx, err, px, py, pz, qw, qx, qy, qz):
        raise PayloadError("non_finite")
    if lat < 0 or lat_rx < 0 or err < 0:
        raise PayloadError("negative_field", f"latency={lat} received={lat_rx} error={err}")
    tracking = bool(flags & FLAG_TRACKING_VALID)
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if tracking and abs(n - 1.0) > _QUAT_NORM_TOL:
        raise PayloadError("bad_quaternion", f"norm {n}")
    return MocapSample(
        rigid_body_id=rb_id,
        frame_number=frame,
        t_transmit=t_tx,
        latency=lat,
        latency_received=lat_rx,
        mean_marker_error=err,
        position=(px, py, pz),
        quaternion_wxyz=(qw, qx, qy, qz),
        tracking_valid=tracking,
        z_up=bool(flags & FLAG_Z_UP),
    )
