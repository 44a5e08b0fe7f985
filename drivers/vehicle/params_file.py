"""QGroundControl's parameter file (``.params``): parse and write, no I/O.

The format (QGroundControl ``ParameterManager::writeParametersToStream`` /
``readParametersFromStream``): lines starting with ``#`` are comments; every other line is five
tab-separated columns ``vehicle-id  component-id  name  value  type`` where ``type`` is the
MAVLink ``MAV_PARAM_TYPE`` (6 INT32, 9 REAL32 for PX4). QGroundControl skips a parameter whose
type differs from the vehicle's and refuses a file saved from another system id, so both matter.

MAVProxy's ``param load`` (pymavlink ``mavparm``) reads ``NAME VALUE`` lines only:
:func:`format_mavproxy` writes the same parameters that way.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from bridge.errors import ConfigError

# MAV_PARAM_TYPE values (MAVLink common.xml)
PARAM_TYPES: dict[int, str] = {
    1: "UINT8",
    2: "INT8",
    3: "UINT16",
    4: "INT16",
    5: "UINT32",
    6: "INT32",
    7: "UINT64",
    8: "INT64",
    9: "REAL32",
    10: "REAL64",
}
INT32 = 6
REAL32 = 9


@dataclass(frozen=True, slots=True)
class ParamEntry:
    """One parameter of a file: ``value`` is an int for integer types, else a float."""

    name: str
    value: float | int
    type: int
    vehicle_id: int = 1
    component_id: int = 1

    @property
    def is_integer(self) -> bool:
        return self.type not in (9, 10)


def _bad(n: int, line: str, why: str) -> ConfigError:
    return ConfigError(f"line {n}: {why}: {line.strip()[:80]!r}")


def parse_qgc_params(text: str) -> list[ParamEntry]:
    """The parameters of a ``.params`` text, in file order; ConfigError (with the line number) on
    a malformed line, an unknown type, a non-integer value for an integer type, a name longer
    than MAVLink's 16 characters or a name given twice."""
    out: list[ParamEntry] = []
    seen: set[tuple[int, str]] = set()
    for n, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cols = line.rstrip("\r\n").split("\t")
        if len(cols) != 5:
            raise _bad(n, line, f"expected 5 tab-separated columns, got {len(cols)}")
        try:
            vid, cid, ptype = int(cols[0]), int(cols[1]), int(cols[4])
        except ValueError:
            raise _bad(n, line, "vehicle id, component id and type must be integers") from None
        name = cols[2].strip()
        if not name or len(name) > 16 or not name.isascii() or " " in name:
            raise _bad(n, line, "a parameter name is 1–16 ASCII characters")
        if ptype not in PARAM_TYPES:
            raise _bad(n, line, f"unknown MAV_PARAM_TYPE {ptype}")
        try:
            f = float(cols[3])
        except ValueError:
            raise _bad(n, line, "value is not a number") from None
        if not math.isfinite(f):
            raise _bad(n, line, "value is not finite")
        value: float | int
        if ptype in (9, 10):
            value = f
        else:
            if not f.is_integer():
                raise _bad(n, line, f"{PARAM_TYPES[ptype]} value is not an integer")
            value = int(f)
        if (cid, name) in seen:
            raise _bad(n, line, f"{name} given twice")
        seen.add((cid, name))
        out.append(ParamEntry(name, value, ptype, vid, cid))
    return out


def format_value(value: float | int, ptype: int) -> str:
    """The shortest text that reads back as the same value the autopilot stores (float32 for
    REAL32)."""
    if ptype not in (9, 10):
        return str(int(value))
    v = float(value)
    if ptype == 9:
        stored = struct.unpack("<f", struct.pack("<f", v))[0]
        for digits in range(1, 10):
            text = f"{stored:.{digits}g}"
            if struct.unpack("<f", struct.pack("<f", float(text)))[0] == stored:
                return text
    return repr(v)


def format_qgc_params(entries: list[ParamEntry], comments: list[str] | None = None) -> str:
    """A ``.params`` text: ``comments`` as ``#`` lines, the column header, one line each."""
    lines = [f"# {c}".rstrip() for c in (comments or [])]
    lines.append("# Vehicle-Id Component-Id Name Value Type")
    for e in entries:
        lines.append(
            f"{e.vehicle_id}\t{e.component_id}\t{e.name}\t{format_value(e.value, e.type)}\t{e.type}"
        )
    return "\n".join(lines) + "\n"


def format_mavproxy(entries: list[ParamEntry]) -> str:
    """``NAME VALUE`` lines, as MAVProxy's ``param load`` reads them."""
    return "".join(f"{e.name:<16} {format_value(e.value, e.type)}\n" for e in entries)
