"""Sans-IO codec of OptiTrack NatNet (Motive's streaming protocol), versions 3.0 – 4.1.

Bytes in, dataclasses out (and back): no sockets here. Layout as in the NatNet SDK
(``NatNetTypes.h`` and its Python sample client); everything is little-endian.

Every packet starts with a 4-byte header: ``int16 message id``, ``int16 payload size`` [bytes]. A
datagram may carry trailing bytes past the declared size (the SDK's sample appends a NUL to empty
requests): they are ignored. Messages handled here:

* ``NAT_CONNECT`` (0): client → server. ``"Ping"`` padded to 270 bytes; bytes 265–268 carry the
  NatNet version the client asks for (4.x).
* ``NAT_SERVERINFO`` (1): ``char[256]`` application name, ``uint8[4]`` application version,
  ``uint8[4]`` NatNet version, ``uint64`` high-resolution clock frequency [ticks/s], ``uint16`` data
  port, ``uint8`` is-multicast, ``uint8[4]`` multicast group.
* ``NAT_REQUEST`` (2) / ``NAT_RESPONSE`` (3) / ``NAT_MESSAGESTRING`` (8): NUL-terminated strings
  (a 4-byte response is an ``int32`` result code).
* ``NAT_REQUEST_MODELDEF`` (4), ``NAT_REQUEST_FRAMEOFDATA`` (6), ``NAT_KEEPALIVE`` (10),
  ``NAT_DISCONNECT`` (9): empty.
* ``NAT_MODELDEF`` (5): ``int32`` count, then per description ``int32`` type (0 marker set, 1 rigid
  body, 2 skeleton, 3 force plate, 4 device, 5 camera, 6 asset) and, from 4.1, ``int32`` size in
  bytes. Marker sets, rigid bodies and skeletons are decoded; other types are kept raw (4.1, where
  their size is known) — in 3.x/4.0 an unknown type stops decoding with a ProtocolError.
* ``NAT_FRAMEOFDATA`` (7): ``int32`` frame number; marker sets; legacy (unlabeled) markers; rigid
  bodies; skeletons; assets (4.1+); labeled markers; force plates; devices; suffix. From 4.1 each
  section's ``int32`` count is followed by an ``int32`` byte size of the section's items, checked
  here. Rigid body: ``int32`` id, ``float32[3]`` position [m], ``float32[4]`` quaternion
  **(qx, qy, qz, qw)**, ``float32`` mean marker error [m], ``int16`` params (bit 0 tracking valid).
  Suffix: ``uint32`` timecode, ``uint32`` subframe, ``float64`` timestamp [s], ``uint64``
  mid-exposure, camera-data-received and transmit stamps [ticks of the high-resolution clock],
  ``uint32`` precision timestamp seconds and fraction (4.0+, as the SDK's sample reads them),
  ``int16`` params (bit 0 recording, bit 1 tracked models changed).

Decoding never raises anything but :class:`~bridge.errors.ProtocolError` on bad bytes (truncation,
absurd counts, bad UTF-8, section-size mismatch). Encoding refuses unencodable values
(:class:`ValueError`). NatNet < 3.0 (markers inside rigid bodies) is not supported.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass, field
from typing import Any

from bridge.errors import ProtocolError

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # (qx, qy, qz, qw): NatNet's order
Version = tuple[int, int]

MAX_PACKET = 65503  # UDP payload limit on IPv4 minus nothing; header size field is int16 anyway
CONNECT_PAYLOAD_SIZE = 271


class MessageId(enum.IntEnum):
    CONNECT = 0
    SERVERINFO = 1
    REQUEST = 2
    RESPONSE = 3
    REQUEST_MODELDEF = 4
    MODELDEF = 5
    REQUEST_FRAMEOFDATA = 6
    FRAMEOFDATA = 7
    MESSAGESTRING = 8
    DISCONNECT = 9
    KEEPALIVE = 10
    UNRECOGNIZED_REQUEST = 100


class DescriptionType(enum.IntEnum):
    MARKER_SET = 0
    RIGID_BODY = 1
    SKELETON = 2
    FORCE_PLATE = 3
    DEVICE = 4
    CAMERA = 5
    ASSET = 6


def _has_sizes(v: Version) -> bool:
    return v >= (4, 1)


def _check_version(v: Version) -> None:
    if not (3, 0) <= v < (5, 0):
        raise ProtocolError(f"NatNet version {v[0]}.{v[1]} is not supported (3.0 – 4.x)")


# --- low level -------------------------------------------------------------------------------

_I16 = struct.Struct("<h")
_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")
_V3 = struct.Struct("<3f")
_V4 = struct.Struct("<4f")
_RB = struct.Struct("<i3f4ffh")  # rigid body in a frame (3.0+)
_LM = struct.Struct("<i3ffhf")  # labeled marker (3.0+), asset marker
_HDR = struct.Struct("<hh")


class _Reader:
    """Bounds-checked cursor: every failure is a ProtocolError."""

    __slots__ = ("buf", "end", "pos")

    def __init__(self, buf: bytes | memoryview, start: int = 0, end: int | None = None) -> None:
        self.buf = memoryview(buf)
        self.pos = start
        self.end = len(self.buf) if end is None else end

    def remaining(self) -> int:
        return self.end - self.pos

    def take(self, s: struct.Struct) -> tuple[Any, ...]:
        if self.pos + s.size > self.end:
            raise ProtocolError(
                f"truncated NatNet packet at byte {self.pos} (+{s.size} > {self.end})"
            )
        v = s.unpack_from(self.buf, self.pos)
        self.pos += s.size
        return v

    def i16(self) -> int:
        return int(self.take(_I16)[0])

    def i32(self) -> int:
        return int(self.take(_I32)[0])

    def u32(self) -> int:
        return int(self.take(_U32)[0])

    def u64(self) -> int:
        return int(self.take(_U64)[0])

    def f32(self) -> float:
        return float(self.take(_F32)[0])

    def f64(self) -> float:
        return float(self.take(_F64)[0])

    def v3(self) -> Vec3:
        x, y, z = self.take(_V3)
        return (float(x), float(y), float(z))

    def count(self, min_item_size: int, what: str) -> int:
        """An int32 count that the remaining bytes can actually hold (absurd counts rejected)."""
        n = self.i32()
        if n < 0 or n * min_item_size > self.remaining():
            raise ProtocolError(f"absurd {what} count {n} ({self.remaining()} bytes left)")
        return n

    def cstr(self, max_len: int | None = None) -> str:
        limit = self.end if max_len is None else min(self.end, self.pos + max_len)
        raw = bytes(self.buf[self.pos : limit])
        i = raw.find(b"\0")
        if i < 0:
            raise ProtocolError("unterminated string in NatNet packet")
        self.pos += i + 1
        try:
            return raw[:i].decode("utf-8")
        except UnicodeDecodeError as e:
            raise ProtocolError(f"bad UTF-8 in NatNet string: {e}") from None

    def raw(self, n: int) -> bytes:
        if n < 0 or self.pos + n > self.end:
            raise ProtocolError(f"truncated NatNet packet: need {n} bytes at {self.pos}")
        b = bytes(self.buf[self.pos : self.pos + n])
        self.pos += n
        return b


class _Writer:
    __slots__ = ("parts",)

    def __init__(self) -> None:
        self.parts: list[bytes] = []

    def put(self, s: struct.Struct, *v: object) -> None:
        try:
            self.parts.append(s.pack(*v))
        except struct.error as e:
            raise ValueError(f"value out of range for NatNet field: {e}") from None

    def cstr(self, s: str) -> None:
        b = s.encode("utf-8")
        if b"\0" in b:
            raise ValueError(f"NatNet string {s!r} contains NUL")
        self.parts.append(b + b"\0")

    def raw(self, b: bytes) -> None:
        self.parts.append(b)

    def bytes(self) -> bytes:
        return b"".join(self.parts)


def _section(w: _Writer, v: Version, count: int, body: bytes) -> None:
    w.put(_I32, count)
    if _has_sizes(v):
        w.put(_I32, len(body))
    w.raw(body)


# --- header ----------------------------------------------------------------------------------


def encode_packet(message_id: int, payload: bytes = b"") -> bytes:
    if len(payload) > 0x7FFF:
        raise ValueError(f"NatNet payload of {len(payload)} bytes does not fit an int16 size")
    return _HDR.pack(int(message_id), len(payload)) + payload


def decode_packet(data: bytes | memoryview) -> tuple[int, bytes]:
    """Split a datagram into (message id, payload). Trailing bytes past the size are ignored."""
    if len(data) < 4:
        raise ProtocolError(f"NatNet datagram of {len(data)} bytes has no header")
    mid, size = _HDR.unpack_from(data, 0)
    if size < 0 or 4 + size > len(data):
        raise ProtocolError(
            f"NatNet header says {size} payload bytes, datagram has {len(data) - 4}"
        )
    return int(mid), bytes(data[4 : 4 + size])


# --- connect / server info / strings ---------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ConnectRequest:
    client_name: str = "Ping"
    natnet_version: tuple[int, int, int, int] = (4, 1, 0, 0)


def encode_connect(req: ConnectRequest = ConnectRequest()) -> bytes:
    name = req.client_name.encode("utf-8")
    if len(name) > 255 or b"\0" in name:
        raise ValueError("client name must be < 256 bytes without NUL")
    body = bytearray(CONNECT_PAYLOAD_SIZE)
    body[: len(name)] = name
    body[265:269] = bytes(req.natnet_version)
    return encode_packet(MessageId.CONNECT, bytes(body))


def decode_connect(payload: bytes) -> ConnectRequest:
    """Tolerant: older clients send just a name; the version is then unknown (0.0.0.0)."""
    r = _Reader(payload)
    name = r.cstr(256) if payload else ""
    ver = tuple(payload[265:269]) if len(payload) >= 269 else (0, 0, 0, 0)
    return ConnectRequest(name, (ver[0], ver[1], ver[2], ver[3]))


@dataclass(frozen=True, slots=True)
class ServerInfo:
    app_name: str = "Motive"
    app_version: tuple[int, int, int, int] = (3, 1, 0, 0)
    natnet_version: tuple[int, int, int, int] = (4, 1, 0, 0)
    high_res_clock_frequency: int = 10_000_000  # [ticks/s]
    data_port: int = 1511
    is_multicast: bool = False
    multicast_group: tuple[int, int, int, int] = (239, 255, 42, 99)

    @property
    def version(self) -> Version:
        return (self.natnet_version[0], self.natnet_version[1])


_SI = struct.Struct("<4B4BQHB4B")


def encode_server_info(si: ServerInfo) -> bytes:
    name = si.app_name.encode("utf-8")
    if len(name) > 255 or b"\0" in name:
        raise ValueError("application name must be < 256 bytes without NUL")
    try:
        tail = _SI.pack(
            *si.app_version,
            *si.natnet_version,
            si.high_res_clock_frequency,
            si.data_port,
            1 if si.is_multicast else 0,
            *si.multicast_group,
        )
    except struct.error as e:
        raise ValueError(f"server info field out of range: {e}") from None
    return encode_packet(MessageId.SERVERINFO, name.ljust(256, b"\0") + tail)


def decode_server_info(payload: bytes) -> ServerInfo:
    if len(payload) < 256 + _SI.size:
        raise ProtocolError(f"NAT_SERVERINFO of {len(payload)} bytes is too short")
    name = _Reader(payload, 0, 256).cstr()
    v = _SI.unpack_from(payload, 256)
    if v[8] == 0:
        raise ProtocolError("NAT_SERVERINFO high-resolution clock frequency is 0")
    return ServerInfo(name, tuple(v[0:4]), tuple(v[4:8]), v[8], v[9], bool(v[10]), tuple(v[11:15]))


def encode_string_message(message_id: int, text: str) -> bytes:
    w = _Writer()
    w.cstr(text)
    return encode_packet(message_id, w.bytes())


def decode_string(payload: bytes) -> str:
    """A NUL-terminated string payload (a missing final NUL is tolerated)."""
    raw = payload.split(b"\0", 1)[0]
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ProtocolError(f"bad UTF-8 in NatNet string: {e}") from None


def encode_empty(message_id: int) -> bytes:
    return encode_packet(message_id)


# --- model definitions -----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class MarkerSetDescription:
    name: str
    marker_names: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class RigidBodyMarkerDescription:
    offset: Vec3  # [m] in the rigid body's frame
    active_label: int = 0
    name: str = ""  # 4.0+


@dataclass(frozen=True, slots=True)
class RigidBodyDescription:
    name: str
    id: int
    parent_id: int = -1
    offset: Vec3 = (0.0, 0.0, 0.0)  # [m] from the parent
    markers: tuple[RigidBodyMarkerDescription, ...] = ()


@dataclass(frozen=True, slots=True)
class SkeletonDescription:
    name: str
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...] = ()


@dataclass(frozen=True, slots=True)
class RawDescription:
    """A description type this codec does not decode (kept as bytes; 4.1+ only)."""

    type: int
    data: bytes


Description = MarkerSetDescription | RigidBodyDescription | SkeletonDescription | RawDescription


def _w_rb_desc(w: _Writer, d: RigidBodyDescription, v: Version) -> None:
    w.cstr(d.name)
    w.put(_I32, d.id)
    w.put(_I32, d.parent_id)
    w.put(_V3, *d.offset)
    w.put(_I32, len(d.markers))
    for m in d.markers:
        w.put(_V3, *m.offset)
    for m in d.markers:
        w.put(_I32, m.active_label)
    if v >= (4, 0):
        for m in d.markers:
            w.cstr(m.name)


def _r_rb_desc(r: _Reader, v: Version) -> RigidBodyDescription:
    name = r.cstr()
    rid = r.i32()
    parent = r.i32()
    off = r.v3()
    n = r.count(16, "rigid-body marker")
    offs = [r.v3() for _ in range(n)]
    labels = [r.i32() for _ in range(n)]
    names = [r.cstr() for _ in range(n)] if v >= (4, 0) else [""] * n
    markers = tuple(
        RigidBodyMarkerDescription(o, lab, nm)
        for o, lab, nm in zip(offs, labels, names, strict=True)
    )
    return RigidBodyDescription(name, rid, parent, off, markers)


def encode_model_def(
    descriptions: list[Description] | tuple[Description, ...], version: Version
) -> bytes:
    _check_version(version)
    w = _Writer()
    w.put(_I32, len(descriptions))
    for d in descriptions:
        body = _Writer()
        if isinstance(d, MarkerSetDescription):
            t = DescriptionType.MARKER_SET
            body.cstr(d.name)
            body.put(_I32, len(d.marker_names))
            for n in d.marker_names:
                body.cstr(n)
        elif isinstance(d, RigidBodyDescription):
            t = DescriptionType.RIGID_BODY
            _w_rb_desc(body, d, version)
        elif isinstance(d, SkeletonDescription):
            t = DescriptionType.SKELETON
            body.cstr(d.name)
            body.put(_I32, d.id)
            body.put(_I32, len(d.rigid_bodies))
            for rb in d.rigid_bodies:
                _w_rb_desc(body, rb, version)
        else:
            if not _has_sizes(version):
                raise ValueError("raw descriptions need NatNet 4.1+ (sized descriptions)")
            t = d.type  # type: ignore[assignment]
            body.raw(d.data)
        b = body.bytes()
        w.put(_I32, int(t))
        if _has_sizes(version):
            w.put(_I32, len(b))
        w.raw(b)
    return encode_packet(MessageId.MODELDEF, w.bytes())


def decode_model_def(payload: bytes, version: Version) -> list[Description]:
    _check_version(version)
    r = _Reader(payload)
    n = r.count(5 if not _has_sizes(version) else 9, "data description")
    out: list[Description] = []
    for _ in range(n):
        t = r.i32()
        size = r.i32() if _has_sizes(version) else None
        if size is not None and (size < 0 or size > r.remaining()):
            raise ProtocolError(f"description size {size} exceeds the packet")
        start = r.pos
        if t == DescriptionType.MARKER_SET:
            name = r.cstr()
            k = r.count(1, "marker name")
            out.append(MarkerSetDescription(name, tuple(r.cstr() for _ in range(k))))
        elif t == DescriptionType.RIGID_BODY:
            out.append(_r_rb_desc(r, version))
        elif t == DescriptionType.SKELETON:
            name = r.cstr()
            sid = r.i32()
            k = r.count(25, "skeleton bone")
            out.append(
                SkeletonDescription(name, sid, tuple(_r_rb_desc(r, version) for _ in range(k)))
            )
        elif size is not None:
            out.append(RawDescription(t, r.raw(size)))
        else:
            raise ProtocolError(f"cannot skip description type {t} before NatNet 4.1")
        if size is not None and r.pos - start != size:
            raise ProtocolError(f"description type {t}: size says {size}, decoded {r.pos - start}")
    return out


def rigid_body_names(descriptions: list[Description]) -> dict[int, str]:
    """Streaming id → name of every top-level rigid body."""
    return {d.id: d.name for d in descriptions if isinstance(d, RigidBodyDescription)}


# --- frame of data ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RigidBodyData:
    id: int
    position: Vec3  # [m] Motive frame
    quaternion: Quat  # (qx, qy, qz, qw) as on the wire
    mean_error: float = 0.0  # [m]
    params: int = 1  # bit 0: tracking valid

    @property
    def tracking_valid(self) -> bool:
        return bool(self.params & 0x01)


@dataclass(frozen=True, slots=True)
class MarkerSetData:
    name: str
    markers: tuple[Vec3, ...] = ()


@dataclass(frozen=True, slots=True)
class SkeletonData:
    id: int
    rigid_bodies: tuple[RigidBodyData, ...] = ()


@dataclass(frozen=True, slots=True)
class LabeledMarker:
    id: int  # model id << 16 | marker id
    position: Vec3
    size: float = 0.0
    params: int = 0  # bit 0 occluded, bit 1 point-cloud solved, bit 2 model solved
    residual: float = 0.0


@dataclass(frozen=True, slots=True)
class AssetData:
    id: int
    rigid_bodies: tuple[RigidBodyData, ...] = ()
    markers: tuple[LabeledMarker, ...] = ()


@dataclass(frozen=True, slots=True)
class AnalogData:
    """A force plate or a device: per channel, the sub-frame samples."""

    id: int
    channels: tuple[tuple[float, ...], ...] = ()


@dataclass(frozen=True, slots=True)
class FrameOfData:
    frame_number: int
    marker_sets: tuple[MarkerSetData, ...] = ()
    legacy_markers: tuple[Vec3, ...] = ()
    rigid_bodies: tuple[RigidBodyData, ...] = ()
    skeletons: tuple[SkeletonData, ...] = ()
    assets: tuple[AssetData, ...] = ()  # 4.1+
    labeled_markers: tuple[LabeledMarker, ...] = ()
    force_plates: tuple[AnalogData, ...] = ()
    devices: tuple[AnalogData, ...] = ()
    timecode: int = 0
    timecode_subframe: int = 0
    timestamp: float = 0.0  # [s] since Motive started
    stamp_mid_exposure: int = 0  # [ticks] high-resolution clock
    stamp_data_received: int = 0  # [ticks]
    stamp_transmit: int = 0  # [ticks]
    precision_timestamp_secs: int = 0  # 4.0+ (PTP), 0 if unavailable
    precision_timestamp_frac: int = 0
    params: int = 0  # bit 0 recording, bit 1 tracked models changed
    extra: dict[str, object] = field(default_factory=dict, compare=False)

    @property
    def tracked_models_changed(self) -> bool:
        return bool(self.params & 0x02)


def _w_rb(w: _Writer, rb: RigidBodyData) -> None:
    w.put(_RB, rb.id, *rb.position, *rb.quaternion, rb.mean_error, rb.params)


def _r_rb(r: _Reader) -> RigidBodyData:
    rid, px, py, pz, qx, qy, qz, qw, err, params = r.take(_RB)
    return RigidBodyData(rid, (px, py, pz), (qx, qy, qz, qw), err, params)


def _w_lm(w: _Writer, m: LabeledMarker) -> None:
    w.put(_LM, m.id, *m.position, m.size, m.params, m.residual)


def _r_lm(r: _Reader) -> LabeledMarker:
    mid, x, y, z, size, params, res = r.take(_LM)
    return LabeledMarker(mid, (x, y, z), size, params, res)


def _w_analog(items: tuple[AnalogData, ...]) -> bytes:
    b = _Writer()
    for a in items:
        b.put(_I32, a.id)
        b.put(_I32, len(a.channels))
        for ch in a.channels:
            b.put(_I32, len(ch))
            for x in ch:
                b.put(_F32, x)
    return b.bytes()


def encode_frame(f: FrameOfData, version: Version = (4, 1)) -> bytes:
    """A complete NAT_FRAMEOFDATA packet (header included)."""
    _check_version(version)
    w = _Writer()
    w.put(_I32, f.frame_number)

    b = _Writer()
    for ms in f.marker_sets:
        b.cstr(ms.name)
        b.put(_I32, len(ms.markers))
        for m in ms.markers:
            b.put(_V3, *m)
    _section(w, version, len(f.marker_sets), b.bytes())

    b = _Writer()
    for m in f.legacy_markers:
        b.put(_V3, *m)
    _section(w, version, len(f.legacy_markers), b.bytes())

    b = _Writer()
    for rb in f.rigid_bodies:
        _w_rb(b, rb)
    _section(w, version, len(f.rigid_bodies), b.bytes())

    b = _Writer()
    for sk in f.skeletons:
        b.put(_I32, sk.id)
        b.put(_I32, len(sk.rigid_bodies))
        for rb in sk.rigid_bodies:
            _w_rb(b, rb)
    _section(w, version, len(f.skeletons), b.bytes())

    if version >= (4, 1):
        b = _Writer()
        for a in f.assets:
            b.put(_I32, a.id)
            b.put(_I32, len(a.rigid_bodies))
            for rb in a.rigid_bodies:
                _w_rb(b, rb)
            b.put(_I32, len(a.markers))
            for am in a.markers:
                _w_lm(b, am)
        _section(w, version, len(f.assets), b.bytes())
    elif f.assets:
        raise ValueError("assets need NatNet 4.1+")

    b = _Writer()
    for lm in f.labeled_markers:
        _w_lm(b, lm)
    _section(w, version, len(f.labeled_markers), b.bytes())

    _section(w, version, len(f.force_plates), _w_analog(f.force_plates))
    _section(w, version, len(f.devices), _w_analog(f.devices))

    w.put(_U32, f.timecode)
    w.put(_U32, f.timecode_subframe)
    w.put(_F64, f.timestamp)
    w.put(_U64, f.stamp_mid_exposure)
    w.put(_U64, f.stamp_data_received)
    w.put(_U64, f.stamp_transmit)
    if version >= (4, 0):
        w.put(_U32, f.precision_timestamp_secs)
        w.put(_U32, f.precision_timestamp_frac)
    w.put(_I16, f.params)
    return encode_packet(MessageId.FRAMEOFDATA, w.bytes())


class _Sized:
    """Reads a section's count and (4.1+) byte size, then checks the size after the items."""

    def __init__(self, r: _Reader, version: Version, min_item: int, what: str) -> None:
        self.r = r
        self.what = what
        self.n = r.count(min_item, what)
        self.size = r.i32() if _has_sizes(version) else None
        if self.size is not None and (self.size < 0 or self.size > r.remaining()):
            raise ProtocolError(f"{what} section size {self.size} exceeds the packet")
        self.start = r.pos

    def done(self) -> None:
        if self.size is not None and self.r.pos - self.start != self.size:
            raise ProtocolError(
                f"{self.what} section: size says {self.size} bytes, items took {self.r.pos - self.start}"
            )


def _r_analog(r: _Reader, version: Version, what: str) -> tuple[AnalogData, ...]:
    s = _Sized(r, version, 8, what)
    items = []
    for _ in range(s.n):
        aid = r.i32()
        nch = r.count(4, f"{what} channel")
        chans = []
        for _ in range(nch):
            k = r.count(4, f"{what} sample")
            chans.append(tuple(r.f32() for _ in range(k)))
        items.append(AnalogData(aid, tuple(chans)))
    s.done()
    return tuple(items)


def decode_frame(payload: bytes | memoryview, version: Version = (4, 1)) -> FrameOfData:
    """Decode a NAT_FRAMEOFDATA payload (without the 4-byte header)."""
    _check_version(version)
    r = _Reader(payload)
    frame_number = r.i32()

    s = _Sized(r, version, 5, "marker set")
    msets = []
    for _ in range(s.n):
        name = r.cstr()
        k = r.count(12, "marker")
        msets.append(MarkerSetData(name, tuple(r.v3() for _ in range(k))))
    s.done()

    s = _Sized(r, version, 12, "legacy marker")
    legacy = tuple(r.v3() for _ in range(s.n))
    s.done()

    s = _Sized(r, version, _RB.size, "rigid body")
    rbs = tuple(_r_rb(r) for _ in range(s.n))
    s.done()

    s = _Sized(r, version, 8, "skeleton")
    sks = []
    for _ in range(s.n):
        sid = r.i32()
        k = r.count(_RB.size, "skeleton bone")
        sks.append(SkeletonData(sid, tuple(_r_rb(r) for _ in range(k))))
    s.done()

    assets: list[AssetData] = []
    if version >= (4, 1):
        s = _Sized(r, version, 12, "asset")
        for _ in range(s.n):
            aid = r.i32()
            k = r.count(_RB.size, "asset rigid body")
            arbs = tuple(_r_rb(r) for _ in range(k))
            k = r.count(_LM.size, "asset marker")
            assets.append(AssetData(aid, arbs, tuple(_r_lm(r) for _ in range(k))))
        s.done()

    s = _Sized(r, version, _LM.size, "labeled marker")
    lms = tuple(_r_lm(r) for _ in range(s.n))
    s.done()

    fps = _r_analog(r, version, "force plate")
    devs = _r_analog(r, version, "device")

    timecode = r.u32()
    sub = r.u32()
    ts = r.f64()
    t_mid = r.u64()
    t_rx = r.u64()
    t_tx = r.u64()
    psec = pfrac = 0
    if version >= (4, 0):
        psec = r.u32()
        pfrac = r.u32()
    params = r.i16()
    return FrameOfData(
        frame_number,
        tuple(msets),
        legacy,
        rbs,
        tuple(sks),
        tuple(assets),
        lms,
        fps,
        devs,
        timecode,
        sub,
        ts,
        t_mid,
        t_rx,
        t_tx,
        psec,
        pfrac,
        params,
    )
