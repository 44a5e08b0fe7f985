"""The run log as MCAP, beside the JSON Lines file: what Foxglove, PlotJuggler and the ROS 2
tooling open directly.

Every record :class:`~bridge.app.telemetry.RunLog` writes also goes here, in two forms:

* **as written** — ``/aerograsp/header``, ``/aerograsp/tick``, ``/aerograsp/event``: the record's
  JSON text, byte for byte the JSONL line (so ``aerograsp plot``/``replay`` read an MCAP file
  exactly as its JSONL twin). Plain JSON channels with a JSON schema of their fields: plot
  panels take paths such as ``/aerograsp/tick.thrust_N`` or ``/aerograsp/tick.p_b_I[2]``.
* **as Foxglove's well-known schemas** (JSON-encoded, ``jsonschema`` schemas named
  ``foxglove.*``) for the 3D and Log panels:
  ``/tf`` ``foxglove.FrameTransforms`` (``world`` → ``ned`` fixed, ``ned`` → ``base_link`` the
  vehicle's pose in Σ_I, ``ned`` → ``target``), ``/vehicle/pose``, ``/vehicle/setpoint``,
  ``/target/pose``, ``/end_effector/pose`` ``foxglove.PoseInFrame`` in frame ``ned``,
  ``/vehicle/error`` (``p_b − p_b,d`` per axis [m], NED) and ``/events`` ``foxglove.Log``.

Frames: ``ned`` is Σ_I (NED); ``world`` is the same origin with x east, y north, z up, the
z-up view the 3D panel's grid expects; ``base_link`` is Σ_B (FRD). Quaternions on the wire are
Foxglove's (x, y, z, w). Times: a message's log time is the record's ``t`` (seconds since the
run started, on the service clock) in nanoseconds, so a lockstep run's file depends on its seed
and options only.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from bridge.core.frames import quat_from_euler_zyx

FRAME_NED = "ned"
FRAME_WORLD = "world"
FRAME_BODY = "base_link"
FRAME_TARGET = "target"
# world (x east, y north, z up) ← ned: R = [[0,1,0],[1,0,0],[0,0,-1]], a half turn about
# (1, 1, 0)/√2; (x, y, z, w)
Q_WORLD_NED_XYZW = (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)

RAW_TOPICS = {"header": "/aerograsp/header", "tick": "/aerograsp/tick", "event": "/aerograsp/event"}


# --------------------------------------------------------------------------- JSON schemas
def _num(desc: str = "") -> dict[str, Any]:
    return {"type": "number", "description": desc} if desc else {"type": "number"}


def _obj(title: str, desc: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "description": desc, "type": "object", "properties": props}


def _time() -> dict[str, Any]:
    return _obj(
        "time",
        "Timestamp of the message",
        {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
        },
    )


def _vector3(desc: str) -> dict[str, Any]:
    return _obj("foxglove.Vector3", desc, {a: _num(f"{a}-axis component") for a in "xyz"})


def _quaternion(desc: str) -> dict[str, Any]:
    return _obj("foxglove.Quaternion", desc, {a: _num(f"{a} value") for a in "xyzw"})


def _pose() -> dict[str, Any]:
    return _obj(
        "foxglove.Pose",
        "A position and orientation for an object or reference frame in 3D space",
        {
            "position": _vector3("Point denoting position in 3D space"),
            "orientation": _quaternion("Quaternion denoting orientation in 3D space"),
        },
    )


def _frame_transform() -> dict[str, Any]:
    return _obj(
        "foxglove.FrameTransform",
        "A transform between two reference frames in 3D space",
        {
            "timestamp": _time(),
            "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
            "child_frame_id": {"type": "string", "description": "Name of the child frame"},
            "translation": _vector3("Translation component of the transform"),
            "rotation": _quaternion("Rotation component of the transform"),
        },
    )


SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.PoseInFrame": _obj(
        "foxglove.PoseInFrame",
        "A timestamped pose for an object or reference frame in 3D space",
        {
            "timestamp": _time(),
            "frame_id": {"type": "string", "description": "Frame of reference for pose"},
            "pose": _pose(),
        },
    ),
    "foxglove.FrameTransforms": _obj(
        "foxglove.FrameTransforms",
        "An array of FrameTransform messages",
        {"transforms": {"type": "array", "items": _frame_transform()}},
    ),
    "foxglove.Log": _obj(
        "foxglove.Log",
        "A log message",
        {
            "timestamp": _time(),
            "level": {
                "title": "foxglove.LogLevel",
                "description": "Log level",
                "oneOf": [
                    {"title": n, "const": i}
                    for i, n in enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))
                ],
            },
            "message": {"type": "string", "description": "Log message"},
            "name": {"type": "string", "description": "Process or node name"},
            "file": {"type": "string", "description": "Filename"},
            "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
        },
    ),
    "aerograsp.VehicleError": _obj(
        "aerograsp.VehicleError",
        "Vehicle position error p_b - p_b,d in Σ_I (NED) [m] (paper Fig. 10)",
        {
            "t": _num("time since the run started [s]"),
            "phase": {"type": ["string", "null"]},
            "e_x": _num("north error [m]"),
            "e_y": _num("east error [m]"),
            "e_z": _num("down error [m]"),
            "norm": _num("‖p_b − p_b,d‖ [m]"),
            "omega_dist_m": {
                "type": ["number", "null"],
                "description": "distance to Ω's boundary [m] (> 0 inside; null: unknown)",
            },
            "ee_err_m": {"type": ["number", "null"], "description": "‖p_e − p_t‖ [m]"},
        },
    ),
}

_VEC3 = {"type": ["array", "null"], "items": {"type": ["number", "null"]}}
# The tick fields the service writes (bridge.app.service Service._telemetry_body)
_TICK_FIELDS: dict[str, tuple[Any, str]] = {
    "t": ("number", "time since the run started [s]"),
    "phase": ("string", "mission phase"),
    "compensation": ("boolean", "CoM compensation on"),
    "p_b_I": (_VEC3, "vehicle position in Σ_I (NED) [m]"),
    "v_b_I": (_VEC3, "vehicle velocity in Σ_I (NED) [m/s]"),
    "euler": (_VEC3, "vehicle roll, pitch, yaw (Z-Y-X) [rad]"),
    "p_bd_I": (_VEC3, "desired vehicle position in Σ_I (NED) [m]"),
    "euler_d": (_VEC3, "desired roll, pitch, yaw [rad]"),
    "thrust_N": ("number", "thrust command F_d [N]"),
    "thrust_norm": ("number", "normalised thrust sent to the FC [0, 1]"),
    "r_oc_B": (_VEC3, "CoM offset r_OC in Σ_B (FRD) [m]"),
    "omega_dist_m": ("number", "distance to Ω's boundary [m] (> 0 inside)"),
    "in_omega": ("boolean", "vehicle inside Ω"),
    "hover_thrust": ("number", "estimated hover thrust [0, 1]"),
    "p_t_I": (_VEC3, "target position in Σ_I (NED) [m]"),
    "v_t_I": (_VEC3, "target velocity in Σ_I (NED) [m/s]"),
    "ee_err_m": ("number", "‖p_e − p_t‖ [m]"),
    "p_e_I": (_VEC3, "end-effector position in Σ_I (NED) [m]"),
    "q": ({"type": "array", "items": {"type": "number"}}, "arm joint angles [rad]"),
    "gripper_m": ("number", "gripper opening [m]"),
    "misses": ("object", "deadline misses per loop"),
}


def _typed(ty: Any, desc: str) -> dict[str, Any]:
    base = dict(ty) if isinstance(ty, dict) else {"type": [ty, "null"]}
    return {**base, "description": desc}


SCHEMAS["aerograsp.Tick"] = {
    "title": "aerograsp.Tick",
    "description": "One telemetry record of the run log (docs/reports.md)",
    "type": "object",
    "properties": {k: _typed(ty, d) for k, (ty, d) in _TICK_FIELDS.items()},
}
SCHEMAS["aerograsp.Event"] = {
    "title": "aerograsp.Event",
    "description": "A mission transition, failsafe, vehicle or service event",
    "type": "object",
    "properties": {"t": _num("[s] since the run started"), "what": {"type": "string"}},
}
SCHEMAS["aerograsp.Header"] = {
    "title": "aerograsp.Header",
    "description": "The run's config, version and scenario",
    "type": "object",
}

# topic → schema name
CHANNELS: dict[str, str] = {
    RAW_TOPICS["header"]: "aerograsp.Header",
    RAW_TOPICS["tick"]: "aerograsp.Tick",
    RAW_TOPICS["event"]: "aerograsp.Event",
    "/tf": "foxglove.FrameTransforms",
    "/vehicle/pose": "foxglove.PoseInFrame",
    "/vehicle/setpoint": "foxglove.PoseInFrame",
    "/target/pose": "foxglove.PoseInFrame",
    "/end_effector/pose": "foxglove.PoseInFrame",
    "/vehicle/error": "aerograsp.VehicleError",
    "/events": "foxglove.Log",
}


# --------------------------------------------------------------------------- records → messages
def _vec(v: Any) -> np.ndarray | None:
    if v is None:
        return None
    a = np.asarray([math.nan if c is None else c for c in v], dtype=float)
    return a if a.shape == (3,) and np.all(np.isfinite(a)) else None


def _stamp(t_s: float) -> dict[str, int]:
    ns = time_ns(t_s)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def time_ns(t_s: float) -> int:
    """Log time [ns] of a record's ``t`` [s] (negative or missing → 0)."""
    return max(0, round(t_s * 1e9)) if math.isfinite(t_s) else 0


def _q_xyzw(euler: np.ndarray | None) -> dict[str, float]:
    if euler is None:
        return {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    w, x, y, z = (float(c) for c in quat_from_euler_zyx(*(float(a) for a in euler)))
    return {"x": x, "y": y, "z": z, "w": w}


def _xyz(p: np.ndarray) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _pose_msg(t: float, p: np.ndarray, euler: np.ndarray | None) -> dict[str, Any]:
    return {
        "timestamp": _stamp(t),
        "frame_id": FRAME_NED,
        "pose": {"position": _xyz(p), "orientation": _q_xyzw(euler)},
    }


def _tf(t: float, parent: str, child: str, p: Any, q: dict[str, float]) -> dict[str, Any]:
    return {
        "timestamp": _stamp(t),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": _xyz(np.asarray(p, dtype=float)),
        "rotation": q,
    }


def tick_messages(rec: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """Foxglove messages (topic, JSON object) for one tick record (JSON-safe: NaN → None).

    The target's orientation is not in the tick (only its position): its pose carries the
    identity. Vectors that are missing or not finite leave their message out."""
    t = float(rec.get("t") or 0.0)
    out: list[tuple[str, dict[str, Any]]] = []
    p_b, eul = _vec(rec.get("p_b_I")), _vec(rec.get("euler"))
    p_bd, eul_d = _vec(rec.get("p_bd_I")), _vec(rec.get("euler_d"))
    p_t, p_e = _vec(rec.get("p_t_I")), _vec(rec.get("p_e_I"))
    ident = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    qw = dict(zip("xyzw", Q_WORLD_NED_XYZW, strict=True))
    tfs = [_tf(t, FRAME_WORLD, FRAME_NED, (0.0, 0.0, 0.0), qw)]
    if p_b is not None:
        tfs.append(_tf(t, FRAME_NED, FRAME_BODY, p_b, _q_xyzw(eul)))
        out.append(("/vehicle/pose", _pose_msg(t, p_b, eul)))
    if p_t is not None:
        tfs.append(_tf(t, FRAME_NED, FRAME_TARGET, p_t, ident))
        out.append(("/target/pose", _pose_msg(t, p_t, None)))
    out.insert(0, ("/tf", {"transforms": tfs}))
    if p_bd is not None:
        out.append(("/vehicle/setpoint", _pose_msg(t, p_bd, eul_d)))
    if p_e is not None:
        out.append(("/end_effector/pose", _pose_msg(t, p_e, None)))
    if p_b is not None and p_bd is not None:
        e = p_b - p_bd
        out.append(
            (
                "/vehicle/error",
                {
                    "t": t,
                    "phase": rec.get("phase"),
                    "e_x": float(e[0]),
                    "e_y": float(e[1]),
                    "e_z": float(e[2]),
                    "norm": float(np.linalg.norm(e)),
                    "omega_dist_m": rec.get("omega_dist_m"),
                    "ee_err_m": rec.get("ee_err_m"),
                },
            )
        )
    return out


_LEVEL_OF = {"failsafe": 3, "task_died": 4, "timeout": 3}


def event_log_message(rec: dict[str, Any]) -> dict[str, Any]:
    """``foxglove.Log`` of one event record: failsafes are warnings, a dead task an error."""
    what = str(rec.get("what", ""))
    rest = " ".join(f"{k}={v}" for k, v in rec.items() if k not in ("t", "what", "kind"))
    if what == "transition":
        text = f"{rec.get('src')} -> {rec.get('dst')} ({rec.get('reason', '')})"
    else:
        text = rest
    return {
        "timestamp": _stamp(float(rec.get("t") or 0.0)),
        "level": _LEVEL_OF.get(what, 2),
        "message": f"{what}: {text}".rstrip(": "),
        "name": "aerograsp",
        "file": "",
        "line": 0,
    }


def _dump(msg: dict[str, Any]) -> bytes:
    return json.dumps(msg, separators=(",", ":")).encode("utf-8")


def record_messages(rec: dict[str, Any], line: str) -> list[tuple[str, int, bytes]]:
    """(topic, log time [ns], JSON bytes) of every message one record becomes: the record as
    written, then its Foxglove messages. The header's log time is 0."""
    kind = rec.get("kind")
    if kind == "header":
        return [(RAW_TOPICS["header"], 0, line.encode("utf-8"))]
    t_ns = time_ns(float(rec.get("t") or 0.0))
    if kind == "tick":
        out = [(RAW_TOPICS["tick"], t_ns, line.encode("utf-8"))]
        return out + [(topic, t_ns, _dump(msg)) for topic, msg in tick_messages(rec)]
    if kind == "event":
        return [
            (RAW_TOPICS["event"], t_ns, line.encode("utf-8")),
            ("/events", t_ns, _dump(event_log_message(rec))),
        ]
    return []


# --------------------------------------------------------------------------- writer
class McapSink:
    """Writes records (as :class:`RunLog` hands them over) into an MCAP file.

    Chunks are small (``chunk_size``) and flushed every ``flush_every`` records, so a crash
    loses at most that much; :func:`read_lines` reads a file that never got its summary."""

    def __init__(self, path: str | Path, chunk_size: int = 64 * 1024) -> None:
        from mcap.well_known import MessageEncoding, SchemaEncoding
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[bytes] | None = self.path.open("wb")
        self._w = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="aerograsp")
        schema_ids = {
            name: self._w.register_schema(
                name=name,
                encoding=SchemaEncoding.JSONSchema,
                data=json.dumps(s, separators=(",", ":")).encode("utf-8"),
            )
            for name, s in SCHEMAS.items()
        }
        self._channels = {
            topic: self._w.register_channel(
                topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_ids[name]
            )
            for topic, name in CHANNELS.items()
        }
        self._seq = 0

    def _put(self, topic: str, t_ns: int, data: bytes) -> None:
        self._seq += 1
        self._w.add_message(self._channels[topic], t_ns, data, t_ns, self._seq)

    def write(self, rec: dict[str, Any], line: str) -> None:
        """``rec``: the JSON-safe record; ``line``: its JSON text (the JSONL line)."""
        if self._f is None:
            return
        if rec.get("kind") == "header":
            self._w.add_metadata("aerograsp", {"header": line})
        for topic, t_ns, data in record_messages(rec, line):
            self._put(topic, t_ns, data)

    def flush(self) -> None:
        if self._f is not None:
            self._w.flush()  # type: ignore[no-untyped-call]

    def close(self) -> None:
        if self._f is not None:
            self._w.finish()  # type: ignore[no-untyped-call]
            self._f.close()
            self._f = None


# --------------------------------------------------------------------------- reader
def read_lines(path: str | Path) -> Iterator[str]:
    """The JSON texts of the header, tick and event records of an MCAP run log, in file order
    (the JSONL lines of the same run). A file cut short (a crash: no summary, a partial chunk)
    yields what was complete."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    wanted = set(RAW_TOPICS.values())
    with Path(path).open("rb") as f:
        reader = NonSeekingReader(f)
        it = reader.iter_messages(topics=sorted(wanted), log_time_order=False)
        while True:
            try:
                _schema, _channel, msg = next(it)
            except StopIteration:
                return
            except (McapError, EOFError, ValueError, OSError, struct.error):
                return  # the truncated tail of a crashed run
            yield bytes(msg.data).decode("utf-8", "replace")


def is_mcap(path: str | Path) -> bool:
    """By content (MCAP magic), not by name."""
    try:
        with Path(path).open("rb") as f:
            return f.read(5) == b"\x89MCAP"
    except OSError:
        return False
