"""``aerograsp replay LOG``: print a run log as a timeline, optionally re-publish it on Zenoh.

``LOG`` is the JSON Lines file or its MCAP twin (told by content): both hold the same records.

The timeline shows every phase transition (with its reason), failsafe, vehicle event and the other
service events, plus one compact status line per second of log time (``--status-period``):
phase, vehicle position p_b in Σ_I (NED, m), setpoint error ‖p_b − p_b,d‖ (m) and end-effector
error ‖p_e − p_t‖ (m).

With ``--publish`` the tick and event records are put on Zenoh under the keys the live service
uses (``<key_prefix>/tick``, ``<key_prefix>/event``; prefix from the log's config, default
``aerograsp/telemetry``), byte for byte as they are in the file (UTF-8 JSON), paced by their
``t`` at ``--speed`` × real time (``--speed 0``: as fast as possible).

Lines that are not JSON objects (a truncated last line after a crash, garbage) are skipped and
counted. Record classification tolerates logs where an event field named ``kind`` (failsafe kind,
vehicle event kind) replaced the record's ``"kind": "event"``: any record with ``what`` is an event.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Generator, Iterable, Iterator
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

DEFAULT_PREFIX = "aerograsp/telemetry"

Publish = Callable[[str, bytes], None]


@dataclass
class Record:
    """One parsed log line: ``kind`` is ``header``, ``tick`` or ``event``; ``raw`` the line."""

    kind: str
    rec: dict[str, Any]
    raw: str

    @property
    def t(self) -> float:
        v = self.rec.get("t")
        return float(v) if isinstance(v, int | float) and math.isfinite(v) else math.nan


@dataclass
class ReadStats:
    lines: int = 0
    bad: int = 0
    unknown: int = 0
    bad_lines: list[int] = field(default_factory=list)


def parse_lines(lines: Iterable[str], stats: ReadStats) -> Iterator[Record]:
    """Records from log lines; bad lines are counted in ``stats`` and skipped."""
    seen_header = False
    for n, line in enumerate(lines, start=1):
        stats.lines = n
        line = line.strip()
        if not line:
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            rec = None
        if not isinstance(rec, dict):
            stats.bad += 1
            stats.bad_lines.append(n)
            continue
        if "what" in rec:
            kind = "event"
        elif rec.get("kind") == "tick":
            kind = "tick"
        elif not seen_header and "t" not in rec:
            # the header is the first record; sim logs set its "kind" to the experiment kind
            kind = "header"
        else:
            stats.unknown += 1
            continue
        if kind != "header":
            t = rec.get("t")
            if not isinstance(t, int | float) or isinstance(t, bool) or not math.isfinite(t):
                stats.bad += 1
                stats.bad_lines.append(n)
                continue
        seen_header = True
        yield Record(kind, rec, line)


def _fmt_num(v: Any, fmt: str = "6.3f") -> str:
    if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
        return format(float(v), fmt)
    return "–".rjust(int(fmt.split(".")[0]) if fmt[0].isdigit() else 1)


def _vec(v: Any) -> list[float] | None:
    if not isinstance(v, list) or len(v) != 3:
        return None
    if not all(isinstance(c, int | float) and math.isfinite(c) for c in v):
        return None
    return [float(c) for c in v]


def status_line(rec: dict[str, Any]) -> str:
    """``t phase p_b_I |e_p| |p_e−p_t|`` of one tick record."""
    p_b = _vec(rec.get("p_b_I"))
    p_bd = _vec(rec.get("p_bd_I"))
    pos = (
        "(" + ", ".join(f"{c:6.2f}" for c in p_b) + ")"
        if p_b is not None
        else "(   –  ,    –  ,    –  )"
    )
    e_p = math.dist(p_b, p_bd) if p_b is not None and p_bd is not None else math.nan
    return (
        f"{_fmt_num(rec.get('t'), '8.2f')}  {rec.get('phase', '?')!s:<13} p_b_I={pos} m"
        f"  |e_p|={_fmt_num(e_p)} m  |p_e-p_t|={_fmt_num(rec.get('ee_err_m'))} m"
    )


_SKIP_FIELDS = {"t", "what"}


def _detail(rec: dict[str, Any]) -> str:
    d = rec.get("detail")
    return f": {d}" if d else ""


def event_line(rec: dict[str, Any]) -> str:
    """A readable line for one event record."""
    t = _fmt_num(rec.get("t"), "8.2f")
    what = str(rec.get("what"))
    sub = rec.get("failsafe") or rec.get("event") or rec.get("kind")  # old logs used "kind"
    sub = sub if isinstance(sub, str) and sub != "event" else None
    if what == "transition":
        body = f"PHASE     {rec.get('src')} -> {rec.get('dst')}  ({rec.get('reason', '')})"
    elif what == "failsafe":
        body = f"FAILSAFE  {sub or '?'}{_detail(rec)}  [in {rec.get('phase', '?')}]"
    elif what == "vehicle_event":
        body = f"VEHICLE   {sub or '?'}{_detail(rec)}"
    elif what == "vehicle":
        body = f"VEHICLE   {rec.get('detail', '')}"
    elif what == "outcome":
        body = f"OUTCOME   {rec.get('outcome', '')}"
    else:
        rest = " ".join(f"{k}={v}" for k, v in rec.items() if k not in _SKIP_FIELDS and k != "kind")
        body = f"{what.upper():<9} {rest}".rstrip()
    return f"{t}  {body}"


def header_lines(rec: dict[str, Any]) -> list[str]:
    keys = ("scenario", "profile", "seed", "version")
    parts = [f"{k}={rec[k]}" for k in keys if k in rec]
    kind = rec.get("run_kind") or rec.get("kind")
    if isinstance(kind, str) and kind != "header":
        parts.insert(0, f"experiment={kind}")
    return ["run log: " + (" ".join(parts) if parts else "(no run info)")]


def key_prefix_of(header: dict[str, Any] | None) -> str:
    if header:
        tel = (
            header.get("config", {}).get("telemetry", {})
            if isinstance(header.get("config"), dict)
            else {}
        )
        p = tel.get("key_prefix") if isinstance(tel, dict) else None
        if isinstance(p, str) and p:
            return p
    return DEFAULT_PREFIX


@dataclass
class Filter:
    t_from: float = -math.inf
    t_to: float = math.inf
    phase: str | None = None


@dataclass
class ReplayResult:
    ticks: int = 0
    events: int = 0
    published: int = 0
    stats: ReadStats = field(default_factory=ReadStats)


def replay(
    records: Iterable[Record],
    out: TextIO | None,
    flt: Filter,
    *,
    status_period_s: float = 1.0,
    speed: float = 0.0,
    publish: Publish | None = None,
    key_prefix: str | None = None,
    now: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> ReplayResult:
    """Print and/or publish ``records`` that pass ``flt``.

    The phase of a record is the phase of the latest tick or transition before it; a transition
    passes a ``phase`` filter when it enters or leaves that phase. Pacing (``speed`` > 0) maps log
    time ``t`` [s] to wall time from the first selected record.
    """
    res = ReplayResult()
    phase: str | None = None
    next_status = -math.inf
    t_first: float | None = None
    wall0 = 0.0
    prefix = key_prefix
    for r in records:
        if r.kind == "header":
            if prefix is None:
                prefix = key_prefix_of(r.rec)
            if out is not None:
                for line in header_lines(r.rec):
                    print(line, file=out)
            continue
        t = r.t
        rec = r.rec
        if r.kind == "tick":
            ph = rec.get("phase")
            phase = ph if isinstance(ph, str) else phase
            in_phase = flt.phase is None or phase == flt.phase
        else:
            in_phase = flt.phase is None or phase == flt.phase
            if rec.get("what") == "transition":
                in_phase = flt.phase is None or flt.phase in (rec.get("src"), rec.get("dst"))
                dst = rec.get("dst")
                phase = dst if isinstance(dst, str) else phase
        if not (flt.t_from <= t <= flt.t_to) or not in_phase:
            continue
        if speed > 0:
            if t_first is None:
                t_first, wall0 = t, now()
            delay = wall0 + (t - t_first) / speed - now()
            if delay > 0:
                sleep(delay)
        if r.kind == "tick":
            res.ticks += 1
            if out is not None and t >= next_status:
                print(status_line(rec), file=out)
                # align status lines to multiples of the period in log time
                next_status = (math.floor(t / status_period_s) + 1) * status_period_s
        else:
            res.events += 1
            if out is not None:
                print(event_line(rec), file=out)
        if publish is not None:
            publish(f"{prefix or DEFAULT_PREFIX}/{r.kind}", r.raw.encode("utf-8"))
            res.published += 1
    return res


def read_records(path: str | Path, stats: ReadStats) -> Generator[Record, None, None]:
    """Records of a JSONL or MCAP run log (an MCAP file's records are its JSONL lines)."""
    from bridge.app.telemetry import log_lines

    yield from parse_lines(log_lines(path), stats)


class ZenohPublisher:
    """Publishers for ``<prefix>/tick`` and ``<prefix>/event`` on one session (blocking puts)."""

    def __init__(self, session: Any) -> None:
        self._session = session
        self._pubs: dict[str, Any] = {}

    def _pub(self, key: str) -> Any:
        p = self._pubs.get(key)
        if p is None:
            import zenoh

            p = self._session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
            self._pubs[key] = p
        return p

    def declare(self, keys: Iterable[str]) -> None:
        for k in keys:
            self._pub(k)

    def wait_matching(self, timeout_s: float) -> bool:
        """Wait until every declared publisher has a matching subscriber (or ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while True:
            if all(p.matching_status.matching for p in self._pubs.values()):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)

    def __call__(self, key: str, payload: bytes) -> None:
        self._pub(key).put(payload)

    def close(self) -> None:
        for p in self._pubs.values():
            p.undeclare()
        self._pubs.clear()


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="aerograsp replay",
        description="Print a run log as a timeline; optionally re-publish its records on Zenoh.",
    )
    ap.add_argument(
        "log",
        help="run log written by `aerograsp run` or `aerograsp sim` (run.jsonl or run.mcap)",
    )
    ap.add_argument(
        "--speed",
        type=float,
        default=None,
        help="pace records at X times real time; 0 = as fast as possible "
        "(default: 1 with --publish, 0 otherwise)",
    )
    ap.add_argument(
        "--from",
        dest="t_from",
        type=float,
        default=-math.inf,
        metavar="T",
        help="first log time to show [s]",
    )
    ap.add_argument(
        "--to",
        dest="t_to",
        type=float,
        default=math.inf,
        metavar="T",
        help="last log time to show [s]",
    )
    ap.add_argument(
        "--phase",
        default=None,
        metavar="NAME",
        help="only records in this mission phase (e.g. track, reach)",
    )
    ap.add_argument(
        "--status-period",
        type=float,
        default=1.0,
        metavar="S",
        help="log-time period of the status lines [s] (default 1)",
    )
    ap.add_argument("--quiet", action="store_true", help="do not print the timeline")
    ap.add_argument("--publish", action="store_true", help="re-publish tick/event records on Zenoh")
    ap.add_argument(
        "--zenoh-mode", default="peer", choices=("peer", "client"), help="Zenoh session mode"
    )
    ap.add_argument(
        "--zenoh-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    ap.add_argument(
        "--zenoh-listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable)",
    )
    ap.add_argument(
        "--key-prefix",
        default=None,
        help=f"telemetry key prefix (default: the log's, else {DEFAULT_PREFIX})",
    )
    ap.add_argument(
        "--wait-subscriber",
        type=float,
        default=2.0,
        metavar="S",
        help="with --publish: wait up to S s for a subscriber before starting",
    )
    return ap


def main(argv: list[str]) -> int:
    a = _parser().parse_args(argv)
    path = Path(a.log)
    if not path.is_file():
        print(f"aerograsp replay: {path}: no such file", file=sys.stderr)
        return 2
    speed = a.speed if a.speed is not None else (1.0 if a.publish else 0.0)
    if not math.isfinite(speed) or speed < 0:
        print("aerograsp replay: --speed must be a finite number >= 0", file=sys.stderr)
        return 2
    if not (a.status_period > 0 and math.isfinite(a.status_period)):
        print("aerograsp replay: --status-period must be > 0", file=sys.stderr)
        return 2
    if a.t_from > a.t_to:
        print("aerograsp replay: --from is after --to", file=sys.stderr)
        return 2
    if a.phase is not None:
        from bridge.app.phases import PHASES

        names = [p.value for p in PHASES]
        if a.phase not in names:
            print(
                f"aerograsp replay: unknown phase {a.phase!r} (phases: {', '.join(names)})",
                file=sys.stderr,
            )
            return 2
    stats = ReadStats()
    # the key prefix comes from the header, which is needed before the publishers are declared
    prefix = a.key_prefix
    if prefix is None:
        with closing(read_records(path, ReadStats())) as recs:
            first = next((r for r in recs if r.kind == "header"), None)
        prefix = key_prefix_of(first.rec if first else None)
    session: Any = None
    pub: ZenohPublisher | None = None
    if a.publish:
        if not a.zenoh_connect and not a.zenoh_listen:
            print(
                "aerograsp replay: --publish needs --zenoh-connect or --zenoh-listen "
                "(multicast scouting is off)",
                file=sys.stderr,
            )
            return 2
        from bridge.errors import ConfigError
        from drivers.zenoh_session import open_session

        try:
            session = open_session(a.zenoh_mode, a.zenoh_listen, a.zenoh_connect)
        except ConfigError as e:
            print(f"aerograsp replay: {e}", file=sys.stderr)
            return 2
        pub = ZenohPublisher(session)
        pub.declare([f"{prefix}/tick", f"{prefix}/event"])
        if a.wait_subscriber > 0 and not pub.wait_matching(a.wait_subscriber):
            print(
                f"replay: no subscriber on {prefix}/* after {a.wait_subscriber:g} s; "
                "publishing anyway",
                file=sys.stderr,
            )
    out = None if a.quiet else sys.stdout
    try:
        res = replay(
            read_records(path, stats),
            out,
            Filter(a.t_from, a.t_to, a.phase),
            status_period_s=a.status_period,
            speed=speed,
            publish=pub,
            key_prefix=prefix,
        )
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `aerograsp replay LOG | head`: the reader is gone, not an error
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    finally:
        if pub is not None:
            pub.close()
        if session is not None:
            session.close()
    summary = f"replayed {res.ticks} ticks, {res.events} events"
    if pub is not None:
        summary += f", published {res.published} on {prefix}/{{tick,event}}"
    if stats.bad:
        lines = ", ".join(str(n) for n in stats.bad_lines[:5])
        more = " …" if len(stats.bad_lines) > 5 else ""
        summary += f"; skipped {stats.bad} bad line(s) (line {lines}{more})"
    if stats.unknown:
        summary += f"; ignored {stats.unknown} unknown record(s)"
    print(summary, file=sys.stderr if a.quiet else sys.stdout)
    return 0
