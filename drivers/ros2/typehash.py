"""ROS 2 type hashes (RIHS01, REP 2011 "Type Description Distribution"), computed from the type
descriptions of the messages in :mod:`drivers.ros2.cdr`.

A type's hash is ``RIHS01_`` + the hex SHA-256 of one JSON text: the type's description (its name
and fields, each field's type as ``type_id``, ``capacity``, ``string_capacity`` and
``nested_type_name``; default values left out) and the descriptions of every type it refers to,
directly or not, sorted by name. The JSON separates items with ``", "`` and keys with ``": "``
(Python's ``json.dumps`` default) — the form ``rosidl_generator_type_description`` writes and
``rcl`` reproduces in C, so a hash computed
here matches the one a ROS 2 (Iron or newer) node puts into rmw_zenoh's key expressions. The
``type_id`` values are those of ``type_description_interfaces/msg/FieldType``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

# type_description_interfaces/msg/FieldType
NESTED_TYPE = 1
INT32 = 6
UINT32 = 7
DOUBLE = 11
STRING = 17
ARRAY = 48  # added to an element's type id: a fixed-size array (capacity = its length)
UNBOUNDED_SEQUENCE = 144  # added to an element's type id


@dataclass(frozen=True)
class Field:
    name: str
    type_id: int
    capacity: int = 0
    nested_type_name: str = ""


def _nested(name: str, type_name: str, plus: int = 0, capacity: int = 0) -> Field:
    return Field(name, NESTED_TYPE + plus, capacity, type_name)


_TIME = "builtin_interfaces/msg/Time"
_HEADER = "std_msgs/msg/Header"
_VECTOR3 = "geometry_msgs/msg/Vector3"
_POINT = "geometry_msgs/msg/Point"
_QUAT = "geometry_msgs/msg/Quaternion"
_POSE = "geometry_msgs/msg/Pose"
_TWIST = "geometry_msgs/msg/Twist"
_XYZ = (Field("x", DOUBLE), Field("y", DOUBLE), Field("z", DOUBLE))

# Each type's fields, as in its .msg file.
DESCRIPTIONS: dict[str, tuple[Field, ...]] = {
    _TIME: (Field("sec", INT32), Field("nanosec", UINT32)),
    _HEADER: (_nested("stamp", _TIME), Field("frame_id", STRING)),
    _VECTOR3: _XYZ,
    _POINT: _XYZ,
    _QUAT: (*_XYZ, Field("w", DOUBLE)),
    _POSE: (_nested("position", _POINT), _nested("orientation", _QUAT)),
    _TWIST: (_nested("linear", _VECTOR3), _nested("angular", _VECTOR3)),
    "geometry_msgs/msg/PoseStamped": (_nested("header", _HEADER), _nested("pose", _POSE)),
    "geometry_msgs/msg/PoseWithCovariance": (
        _nested("pose", _POSE),
        Field("covariance", DOUBLE + ARRAY, 36),
    ),
    "geometry_msgs/msg/TwistWithCovariance": (
        _nested("twist", _TWIST),
        Field("covariance", DOUBLE + ARRAY, 36),
    ),
    "nav_msgs/msg/Odometry": (
        _nested("header", _HEADER),
        Field("child_frame_id", STRING),
        _nested("pose", "geometry_msgs/msg/PoseWithCovariance"),
        _nested("twist", "geometry_msgs/msg/TwistWithCovariance"),
    ),
    "geometry_msgs/msg/Transform": (
        _nested("translation", _VECTOR3),
        _nested("rotation", _QUAT),
    ),
    "geometry_msgs/msg/TransformStamped": (
        _nested("header", _HEADER),
        Field("child_frame_id", STRING),
        _nested("transform", "geometry_msgs/msg/Transform"),
    ),
    "tf2_msgs/msg/TFMessage": (
        _nested("transforms", "geometry_msgs/msg/TransformStamped", UNBOUNDED_SEQUENCE),
    ),
    "std_msgs/msg/String": (Field("data", STRING),),
    "rosgraph_msgs/msg/Clock": (_nested("clock", _TIME),),
}


def _description(name: str) -> dict[str, Any]:
    return {
        "type_name": name,
        "fields": [
            {
                "name": f.name,
                "type": {
                    "type_id": f.type_id,
                    "capacity": f.capacity,
                    "string_capacity": 0,
                    "nested_type_name": f.nested_type_name,
                },
            }
            for f in DESCRIPTIONS[name]
        ],
    }


def referenced(name: str) -> list[str]:
    """Every type ``name`` refers to, directly or through others, sorted by name."""
    seen: set[str] = set()
    todo = [name]
    while todo:
        for f in DESCRIPTIONS[todo.pop()]:
            n = f.nested_type_name
            if n and n not in seen:
                seen.add(n)
                todo.append(n)
    seen.discard(name)
    return sorted(seen)


def hashable_json(name: str) -> str:
    """The JSON text whose SHA-256 is the type hash of ``name``."""
    if name not in DESCRIPTIONS:
        raise ValueError(f"no type description of {name!r}")
    doc = {
        "type_description": _description(name),
        "referenced_type_descriptions": [_description(n) for n in referenced(name)],
    }
    return json.dumps(doc, ensure_ascii=True, allow_nan=False, separators=(", ", ": "))


def rihs01(name: str) -> str:
    """``RIHS01_<64 hex>``: the ROS 2 type hash of the message type ``name`` (``pkg/msg/T``)."""
    return "RIHS01_" + hashlib.sha256(hashable_json(name).encode("utf-8")).hexdigest()
