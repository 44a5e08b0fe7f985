"""Sans-IO CDR codec of the ROS 2 messages the bridge publishes.

ROS 2 serialises messages as OMG CDR version 1 (XCDR1, "plain CDR"), little endian, behind the
4-byte encapsulation header ``00 01 00 00`` (representation identifier CDR_LE, options 0). Every
primitive is aligned to its own size (8 for float64), counted from the first byte after the
header; a string is a uint32 length that counts its terminating NUL, the UTF-8 bytes and the NUL;
a sequence is a uint32 element count and the elements; a fixed array only its elements.

Messages are frozen dataclasses named and laid out as their ``.msg`` files (a quaternion here is
ROS's ``(x, y, z, w)`` field order on the wire; the dataclass holds the four fields by name).
:func:`encode` and :func:`decode` never touch a port; :func:`decode` raises
:class:`~bridge.errors.ProtocolError` on bytes that are not a whole message of the named type.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from bridge.errors import ProtocolError

ENCAPSULATION_CDR_LE = b"\x00\x01\x00\x00"
# DDS rejects strings this long long before; a bound keeps a corrupt length from allocating GBs
MAX_STRING_BYTES = 1 << 20
MAX_SEQUENCE_LEN = 1 << 16

_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
_F64 = struct.Struct("<d")


class CdrWriter:
    """Appends aligned little-endian primitives after the encapsulation header."""

    def __init__(self) -> None:
        self._buf = bytearray(ENCAPSULATION_CDR_LE)

    def _align(self, n: int) -> None:
        pad = -(len(self._buf) - 4) % n
        self._buf += b"\x00" * pad

    def i32(self, v: int) -> None:
        if not -(2**31) <= v < 2**31:
            raise ValueError(f"{v} does not fit an int32")
        self._align(4)
        self._buf += _I32.pack(v)

    def u32(self, v: int) -> None:
        if not 0 <= v < 2**32:
            raise ValueError(f"{v} does not fit a uint32")
        self._align(4)
        self._buf += _U32.pack(v)

    def f64(self, v: float) -> None:
        self._align(8)
        self._buf += _F64.pack(v)

    def string(self, s: str) -> None:
        raw = s.encode("utf-8")
        if b"\x00" in raw:
            raise ValueError("a CDR string cannot hold NUL")
        self.u32(len(raw) + 1)
        self._buf += raw + b"\x00"

    def bytes(self) -> bytes:
        return bytes(self._buf)


class CdrReader:
    """Reads what :class:`CdrWriter` writes; every shortfall is a :class:`ProtocolError`."""

    def __init__(self, data: bytes | bytearray | memoryview) -> None:
        self._b = bytes(data)
        if len(self._b) < 4:
            raise ProtocolError(f"CDR: {len(self._b)} bytes, shorter than the 4-byte header")
        if self._b[:2] != ENCAPSULATION_CDR_LE[:2]:
            raise ProtocolError(
                f"CDR: encapsulation {self._b[:2].hex()} is not CDR_LE (0001): not plain "
                "little-endian CDR"
            )
        self._pos = 4

    def _take(self, n: int, align: int) -> bytes:
        self._pos += -(self._pos - 4) % align
        end = self._pos + n
        if end > len(self._b):
            raise ProtocolError(f"CDR: message ends at byte {len(self._b)}, needs {end}")
        out = self._b[self._pos : end]
        self._pos = end
        return out

    def i32(self) -> int:
        return int(_I32.unpack(self._take(4, 4))[0])

    def u32(self) -> int:
        return int(_U32.unpack(self._take(4, 4))[0])

    def f64(self) -> float:
        return float(_F64.unpack(self._take(8, 8))[0])

    def string(self) -> str:
        n = self.u32()
        if n == 0 or n > MAX_STRING_BYTES:
            raise ProtocolError(f"CDR: string length {n} (must count its NUL, ≤ 1 MiB)")
        raw = self._take(n, 1)
        if raw[-1] != 0:
            raise ProtocolError("CDR: string is not NUL-terminated")
        try:
            return raw[:-1].decode("utf-8")
        except UnicodeDecodeError as e:
            raise ProtocolError(f"CDR: string is not UTF-8 ({e.reason})") from None

    def count(self) -> int:
        n = self.u32()
        if n > MAX_SEQUENCE_LEN:
            raise ProtocolError(f"CDR: sequence of {n} elements (more than {MAX_SEQUENCE_LEN})")
        return n

    def end(self) -> None:
        """Trailing bytes beyond XCDR1's padding to a multiple of 4 mean a wrong type."""
        left = len(self._b) - self._pos
        if left >= 4:
            raise ProtocolError(f"CDR: {left} bytes after the end of the message")


# -- messages (field names and order as in the .msg files) ------------------------------------


@dataclass(frozen=True)
class Time:
    """builtin_interfaces/msg/Time: ``sec`` [s] and ``nanosec`` [ns] in [0, 1e9)."""

    sec: int = 0
    nanosec: int = 0

    @classmethod
    def from_seconds(cls, t: float) -> Time:
        """A time [s] (negative allowed: sec floors, nanosec stays in [0, 1e9))."""
        if not math.isfinite(t):
            raise ValueError(f"time {t!r} is not finite")
        ns = round(t * 1e9)
        sec, nanosec = divmod(ns, 1_000_000_000)
        return cls(int(sec), int(nanosec))

    def seconds(self) -> float:
        return self.sec + self.nanosec * 1e-9


@dataclass(frozen=True)
class Header:
    """std_msgs/msg/Header."""

    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass(frozen=True)
class Vector3:
    """geometry_msgs/msg/Vector3 (also the layout of geometry_msgs/msg/Point)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@dataclass(frozen=True)
class Quaternion:
    """geometry_msgs/msg/Quaternion: on the wire x, y, z, w (ROS order, not this project's)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    w: float = 1.0


@dataclass(frozen=True)
class Pose:
    """geometry_msgs/msg/Pose: ``position`` (a Point) and ``orientation``."""

    position: Vector3 = field(default_factory=Vector3)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass(frozen=True)
class PoseStamped:
    """geometry_msgs/msg/PoseStamped."""

    header: Header = field(default_factory=Header)
    pose: Pose = field(default_factory=Pose)


@dataclass(frozen=True)
class Twist:
    """geometry_msgs/msg/Twist."""

    linear: Vector3 = field(default_factory=Vector3)
    angular: Vector3 = field(default_factory=Vector3)


ZERO_COV = (0.0,) * 36


@dataclass(frozen=True)
class Odometry:
    """nav_msgs/msg/Odometry: the pose in ``header.frame_id``, the twist in ``child_frame_id``;
    covariances are row-major 6×6 (x, y, z, rot x, rot y, rot z)."""

    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    pose: Pose = field(default_factory=Pose)
    pose_covariance: tuple[float, ...] = ZERO_COV
    twist: Twist = field(default_factory=Twist)
    twist_covariance: tuple[float, ...] = ZERO_COV


@dataclass(frozen=True)
class TransformStamped:
    """geometry_msgs/msg/TransformStamped: ``child_frame_id`` expressed in ``header.frame_id``."""

    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    translation: Vector3 = field(default_factory=Vector3)
    rotation: Quaternion = field(default_factory=Quaternion)


@dataclass(frozen=True)
class TFMessage:
    """tf2_msgs/msg/TFMessage."""

    transforms: tuple[TransformStamped, ...] = ()


@dataclass(frozen=True)
class String:
    """std_msgs/msg/String."""

    data: str = ""


@dataclass(frozen=True)
class Clock:
    """rosgraph_msgs/msg/Clock: the time of ``/clock`` (what ``use_sim_time`` nodes follow)."""

    clock: Time = field(default_factory=Time)


# -- writers and readers ---------------------------------------------------------------------


def _w_time(w: CdrWriter, t: Time) -> None:
    w.i32(t.sec)
    w.u32(t.nanosec)


def _r_time(r: CdrReader) -> Time:
    return Time(r.i32(), r.u32())


def _w_header(w: CdrWriter, h: Header) -> None:
    _w_time(w, h.stamp)
    w.string(h.frame_id)


def _r_header(r: CdrReader) -> Header:
    return Header(_r_time(r), r.string())


def _w_vec(w: CdrWriter, v: Vector3) -> None:
    w.f64(v.x)
    w.f64(v.y)
    w.f64(v.z)


def _r_vec(r: CdrReader) -> Vector3:
    return Vector3(r.f64(), r.f64(), r.f64())


def _w_quat(w: CdrWriter, q: Quaternion) -> None:
    w.f64(q.x)
    w.f64(q.y)
    w.f64(q.z)
    w.f64(q.w)


def _r_quat(r: CdrReader) -> Quaternion:
    return Quaternion(r.f64(), r.f64(), r.f64(), r.f64())


def _w_pose(w: CdrWriter, p: Pose) -> None:
    _w_vec(w, p.position)
    _w_quat(w, p.orientation)


def _r_pose(r: CdrReader) -> Pose:
    return Pose(_r_vec(r), _r_quat(r))


def _w_cov(w: CdrWriter, c: tuple[float, ...]) -> None:
    if len(c) != 36:
        raise ValueError(f"a covariance has 36 elements, got {len(c)}")
    for x in c:
        w.f64(x)


def _r_cov(r: CdrReader) -> tuple[float, ...]:
    return tuple(r.f64() for _ in range(36))


def _w_pose_stamped(w: CdrWriter, m: PoseStamped) -> None:
    _w_header(w, m.header)
    _w_pose(w, m.pose)


def _r_pose_stamped(r: CdrReader) -> PoseStamped:
    return PoseStamped(_r_header(r), _r_pose(r))


def _w_odometry(w: CdrWriter, m: Odometry) -> None:
    _w_header(w, m.header)
    w.string(m.child_frame_id)
    _w_pose(w, m.pose)
    _w_cov(w, m.pose_covariance)
    _w_vec(w, m.twist.linear)
    _w_vec(w, m.twist.angular)
    _w_cov(w, m.twist_covariance)


def _r_odometry(r: CdrReader) -> Odometry:
    header, child = _r_header(r), r.string()
    pose, pose_cov = _r_pose(r), _r_cov(r)
    twist = Twist(_r_vec(r), _r_vec(r))
    return Odometry(header, child, pose, pose_cov, twist, _r_cov(r))


def _w_transform(w: CdrWriter, m: TransformStamped) -> None:
    _w_header(w, m.header)
    w.string(m.child_frame_id)
    _w_vec(w, m.translation)
    _w_quat(w, m.rotation)


def _r_transform(r: CdrReader) -> TransformStamped:
    return TransformStamped(_r_header(r), r.string(), _r_vec(r), _r_quat(r))


def _w_tf(w: CdrWriter, m: TFMessage) -> None:
    w.u32(len(m.transforms))
    for t in m.transforms:
        _w_transform(w, t)


def _r_tf(r: CdrReader) -> TFMessage:
    return TFMessage(tuple(_r_transform(r) for _ in range(r.count())))


def _w_string(w: CdrWriter, m: String) -> None:
    w.string(m.data)


def _r_string(r: CdrReader) -> String:
    return String(r.string())


def _w_clock(w: CdrWriter, m: Clock) -> None:
    _w_time(w, m.clock)


def _r_clock(r: CdrReader) -> Clock:
    return Clock(_r_time(r))


@dataclass(frozen=True)
class MessageType:
    """A ROS 2 message type: its ROS name (``pkg/msg/Name``), the class and the CDR functions."""

    name: str
    cls: type[Any]
    write: Callable[[CdrWriter, Any], None]
    read: Callable[[CdrReader], Any]

    @property
    def dds_name(self) -> str:
        """The DDS type name ROS 2 uses on the wire: ``pkg::msg::dds_::Name_``."""
        pkg, sub, name = self.name.split("/")
        return f"{pkg}::{sub}::dds_::{name}_"


TYPES: dict[type[Any], MessageType] = {
    t.cls: t
    for t in (
        MessageType("geometry_msgs/msg/PoseStamped", PoseStamped, _w_pose_stamped, _r_pose_stamped),
        MessageType("nav_msgs/msg/Odometry", Odometry, _w_odometry, _r_odometry),
        MessageType("tf2_msgs/msg/TFMessage", TFMessage, _w_tf, _r_tf),
        MessageType("std_msgs/msg/String", String, _w_string, _r_string),
        MessageType("rosgraph_msgs/msg/Clock", Clock, _w_clock, _r_clock),
    )
}

M = TypeVar("M")


def type_of(cls: type[Any]) -> MessageType:
    try:
        return TYPES[cls]
    except KeyError:
        raise ValueError(f"{cls.__name__} is not a ROS 2 message this codec knows") from None


def encode(msg: Any) -> bytes:
    """The CDR bytes of a message (header included), as ``rmw_serialize`` gives them."""
    if not dataclasses.is_dataclass(msg):
        raise ValueError(f"not a message: {type(msg).__name__}")
    w = CdrWriter()
    type_of(type(msg)).write(w, msg)
    return w.bytes()


def decode(cls: type[M], data: bytes | bytearray | memoryview) -> M:
    """The message of type ``cls`` in ``data``; :class:`ProtocolError` if it is not one."""
    r = CdrReader(data)
    msg = type_of(cls).read(r)
    r.end()
    return msg  # type: ignore[no-any-return]
