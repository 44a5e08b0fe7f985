"""``aerograsp px4-params check|apply|export``: the PX4 parameter file against the flight
controller, over the MAVLink parameter protocol.

* ``check --config FILE`` — PARAM_REQUEST_LIST (then PARAM_REQUEST_READ by index for what the
  stream missed), one row per parameter of the file: the file's value, the FC's, and whether they
  agree (REAL32 compared as the float32 the FC stores), differ, have different types (QGroundControl
  would skip such a line) or the FC lacks the parameter. Exit 0 when all agree, 1 otherwise.
* ``apply --config FILE`` — the same table, then, after a confirmation (``--yes`` skips it),
  PARAM_SET for each differing parameter until its PARAM_VALUE echo carries the new value, and a
  fresh read of every parameter to verify. Exit 0 when the FC then agrees with the file.
* ``export --format mavproxy|qgc`` — the file as MAVProxy's ``param load`` reads it (NAME VALUE),
  or normalised QGroundControl ``.params``; no FC needed.

The FC link is the config's ``[vehicle]`` (url, baud, signing), always through the pymavlink
backend. The file is QGroundControl's ``.params`` (:mod:`drivers.vehicle.params_file`), by default
``deploy/px4-params.txt``.
"""

from __future__ import annotations

import argparse
import asyncio
import enum
import struct
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.errors import AerograspError, ConfigError, LinkError
from drivers.vehicle.params_file import (
    PARAM_TYPES,
    ParamEntry,
    format_mavproxy,
    format_qgc_params,
    format_value,
    parse_qgc_params,
)

DEFAULT_FILE = "deploy/px4-params.txt"
PROG = "aerograsp px4-params"


class Status(enum.Enum):
    OK = "ok"
    DIFFERS = "differs"
    TYPE = "type differs"
    MISSING = "not on FC"


@dataclass(frozen=True)
class Row:
    entry: ParamEntry
    fc_value: float | int | None
    fc_type: int | None
    status: Status


def _f32(v: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", float(v)))[0])


def same_value(entry: ParamEntry, fc_value: float | int) -> bool:
    """Equal as the FC stores them: integers exactly, REAL32 as float32."""
    if entry.is_integer:
        return float(fc_value).is_integer() and int(fc_value) == int(entry.value)
    return _f32(float(entry.value)) == _f32(float(fc_value))


def compare(
    entries: list[ParamEntry], fc_values: dict[str, float | int], fc_types: dict[str, int]
) -> list[Row]:
    """One row per file entry (pure)."""
    rows = []
    for e in entries:
        if e.name not in fc_values:
            rows.append(Row(e, None, None, Status.MISSING))
            continue
        v, ty = fc_values[e.name], fc_types.get(e.name)
        if ty is not None and ty != e.type:
            st = Status.TYPE
        elif same_value(e, v):
            st = Status.OK
        else:
            st = Status.DIFFERS
        rows.append(Row(e, v, ty, st))
    return rows


def table(rows: list[Row]) -> str:
    """The diff as an aligned text table."""
    head = ("parameter", "file", "FC", "status")
    body = []
    for r in rows:
        fc = "–" if r.fc_value is None else format_value(r.fc_value, r.fc_type or r.entry.type)
        status = r.status.value
        if r.status is Status.TYPE and r.fc_type is not None:
            status += f" (file {PARAM_TYPES.get(r.entry.type)}, FC {PARAM_TYPES.get(r.fc_type, r.fc_type)})"
        body.append((r.entry.name, format_value(r.entry.value, r.entry.type), fc, status))
    w = [max(len(x[i]) for x in [head, *body]) for i in range(3)]
    lines = [f"{a:<{w[0]}}  {b:>{w[1]}}  {c:>{w[2]}}  {d}" for a, b, c, d in [head, *body]]
    n_bad = sum(r.status is not Status.OK for r in rows)
    lines.append(f"{len(rows)} parameters: {len(rows) - n_bad} agree, {n_bad} do not")
    return "\n".join(lines)


def load_file(path: str | Path) -> list[ParamEntry]:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(
            f"{p}: no such parameter file (give --params FILE; the repository's is {DEFAULT_FILE})"
        ) from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{p}: cannot read ({e})") from None
    try:
        entries = parse_qgc_params(text)
    except ConfigError as e:
        raise ConfigError(f"{p}: {e} (expected QGroundControl's .params format)") from None
    if not entries:
        raise ConfigError(f"{p}: no parameters (expected QGroundControl's .params format)")
    return entries


# ------------------------------------------------------------------------------ FC side
async def connect_fc(cfg: Any, timeout_s: float) -> Any:
    from drivers.vehicle.pymavlink_backend import PymavlinkVehicle

    veh = PymavlinkVehicle.from_config(cfg.vehicle)
    try:
        await veh.connect(timeout=timeout_s)
    except BaseException:
        await veh.close()
        raise
    return veh


async def read_all(veh: Any) -> tuple[dict[str, float | int], dict[str, int]]:
    values = await veh.list_params()
    return values, {n: t for n in values if (t := veh.param_type_of(n)) is not None}


def _confirm(prompt: str) -> bool:
    try:
        return input(prompt).strip().lower() in ("y", "yes")
    except EOFError:
        return False


async def _check(cfg: Any, entries: list[ParamEntry], timeout_s: float) -> int:
    veh = await connect_fc(cfg, timeout_s)
    try:
        values, types = await read_all(veh)
    finally:
        await veh.close()
    rows = compare(entries, values, types)
    print(table(rows))
    return 0 if all(r.status is Status.OK for r in rows) else 1


async def _apply(cfg: Any, entries: list[ParamEntry], timeout_s: float, yes: bool) -> int:
    veh = await connect_fc(cfg, timeout_s)
    try:
        values, types = await read_all(veh)
        rows = compare(entries, values, types)
        print(table(rows))
        todo = [r for r in rows if r.status is Status.DIFFERS]
        skipped = [r for r in rows if r.status in (Status.MISSING, Status.TYPE)]
        if skipped:
            names = ", ".join(r.entry.name for r in skipped)
            print(f"not applied (not on this FC or of another type): {names}")
        if not todo:
            print("nothing to apply")
            return 0 if not skipped else 1
        if not yes and not _confirm(
            f"set {len(todo)} parameter(s) on the FC at {cfg.vehicle.url}? [y/N] "
        ):
            print("not applied")
            return 1
        for r in todo:
            e = r.entry
            value: float | int = int(e.value) if e.is_integer else float(e.value)
            await veh.set_param(e.name, value)
            print(f"set {e.name} = {format_value(e.value, e.type)}")
        values, types = await read_all(veh)
    finally:
        await veh.close()
    after = compare(entries, values, types)
    wrong = [r for r in after if r.status is Status.DIFFERS]
    if wrong:
        print(table(after))
        print(f"verify FAILED: {', '.join(r.entry.name for r in wrong)} still differ")
        return 1
    print(f"verified: the FC holds the {len(todo)} new value(s)")
    return 0 if not skipped else 1


# ------------------------------------------------------------------------------ CLI
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=PROG,
        description="Check or apply the PX4 parameter file (QGroundControl .params) against the "
        "flight controller named in a bridge config, over the MAVLink parameter protocol.",
    )
    sub = ap.add_subparsers(dest="action", required=True, metavar="ACTION")

    def common(p: argparse.ArgumentParser, fc: bool) -> None:
        p.add_argument(
            "--params",
            default=DEFAULT_FILE,
            metavar="FILE",
            help=f"parameter file in QGroundControl's .params format (default {DEFAULT_FILE})",
        )
        if fc:
            p.add_argument(
                "--config", required=True, metavar="FILE",
                help="bridge config whose [vehicle] names the FC link (url, baud, signing)",
            )  # fmt: skip
            p.add_argument(
                "--timeout", type=float, default=10.0, metavar="S",
                help="seconds to wait for the FC's first HEARTBEAT (default 10)",
            )  # fmt: skip

    common(sub.add_parser("check", help="print the file's values next to the FC's"), fc=True)
    p_apply = sub.add_parser("apply", help="set the differing parameters, then verify them")
    common(p_apply, fc=True)
    p_apply.add_argument("--yes", action="store_true", help="do not ask for confirmation")
    p_exp = sub.add_parser("export", help="write the file in another tool's format")
    common(p_exp, fc=False)
    p_exp.add_argument(
        "--format",
        choices=("mavproxy", "qgc"),
        default="mavproxy",
        help="mavproxy: NAME VALUE lines for `param load`; qgc: normalised .params",
    )
    p_exp.add_argument("--out", default="-", metavar="FILE", help="output file (default stdout)")
    return ap


def main(argv: list[str]) -> int:
    a = _parser().parse_args(argv)
    try:
        entries = load_file(a.params)
        if a.action == "export":
            text = (
                format_mavproxy(entries)
                if a.format == "mavproxy"
                else format_qgc_params(entries, [f"from {a.params}"])
            )
            if a.out == "-":
                sys.stdout.write(text)
            else:
                Path(a.out).write_text(text, encoding="utf-8")
            return 0
        if not a.timeout > 0:
            raise ConfigError("--timeout must be > 0")
        from bridge.app import config as cfgmod

        cfg = cfgmod.load(a.config)
        if a.action == "check":
            return asyncio.run(_check(cfg, entries, a.timeout))
        return asyncio.run(_apply(cfg, entries, a.timeout, a.yes))
    except LinkError as e:
        print(f"{PROG}: FC link: {e}", file=sys.stderr)
        return 2
    except AerograspError as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
