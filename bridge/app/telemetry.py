"""Run logs (JSON Lines, and MCAP beside them) and live telemetry.

One log file per run: a header line (``{"kind": "header", ...}`` with config and versions), then
``{"kind": "tick", ...}`` records at the telemetry rate and ``{"kind": "event", ...}`` records
for every phase transition, failsafe and vehicle event. The file replays and plots
(``aerograsp plot``/``replay``) and is what the report is computed from. With ``mcap_path`` the
same writer also writes every record into an MCAP file (:mod:`bridge.app.mcap_log`: the records
as written plus Foxglove's well-known schemas), which Foxglove and PlotJuggler open directly;
:func:`read_log` reads either file. ``live`` (a :class:`~bridge.app.foxglove_live.FoxgloveLive`)
shows the same messages on a Foxglove WebSocket while the run goes on.

Live telemetry publishes the same records on Zenoh under ``<key_prefix>/<kind>`` as UTF-8 JSON
(keys: ``aerograsp/telemetry/tick``, ``aerograsp/telemetry/event``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

Publisher = Callable[[str, bytes], None]


def json_safe(v: Any) -> Any:
    """JSON-safe copy: arrays to lists, non-finite floats to None (JSON has no NaN)."""
    if isinstance(v, np.ndarray):
        return [json_safe(x) for x in v.tolist()]
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_safe(x) for x in v]
    if isinstance(v, np.floating | float):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


class RunLog:
    """Append-only JSONL writer (and MCAP, given ``mcap_path``); flushes every ``flush_every``
    records so a crash loses little."""

    def __init__(
        self,
        path: str | Path,
        header: dict[str, Any],
        flush_every: int = 20,
        publish: Publisher | None = None,
        key_prefix: str = "aerograsp/telemetry",
        mcap_path: str | Path | None = None,
        live: Any = None,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[str] | None = self.path.open("w", encoding="utf-8")
        self._mcap: Any = None
        if mcap_path is not None:
            from bridge.app.mcap_log import McapSink

            self._mcap = McapSink(mcap_path)
        self.mcap_path = Path(mcap_path) if mcap_path is not None else None
        self._live = live  # e.g. a FoxgloveLive: write(rec, line), close()
        self.live_errors = 0
        self._n = 0
        self._flush_every = flush_every
        self._publish = publish
        self._prefix = key_prefix
        self.publish_errors = 0
        self._write({**header, "kind": "header"})

    def _write(self, rec: dict[str, Any]) -> None:
        if self._f is None:
            return
        safe = json_safe(rec)
        line = json.dumps(safe, separators=(",", ":"))
        self._f.write(line + "\n")
        if self._mcap is not None:
            self._mcap.write(safe, line)
        if self._live is not None:
            try:
                self._live.write(safe, line)
            except Exception:  # a live view must never take the control loops down
                self.live_errors += 1
        self._n += 1
        if self._n % self._flush_every == 0:
            self._f.flush()
            if self._mcap is not None:
                self._mcap.flush()
        if self._publish is not None and rec.get("kind") in ("tick", "event"):
            try:
                self._publish(f"{self._prefix}/{rec['kind']}", line.encode("utf-8"))
            except Exception:  # telemetry must never take the control loops down
                self.publish_errors += 1

    def tick(self, **fields: Any) -> None:
        self._write({**fields, "kind": "tick"})  # "kind" is the record type: never a field's

    def event(self, t: float, what: str, **fields: Any) -> None:
        self._write({**fields, "kind": "event", "t": t, "what": what})

    def close(self) -> None:
        if self._f is not None:
            self._f.flush()
            self._f.close()
            self._f = None
        if self._mcap is not None:
            self._mcap.close()
            self._mcap = None
        if self._live is not None:
            self._live.close()
            self._live = None


class LiveFanout:
    """Several live views (Foxglove, ROS 2) behind :class:`RunLog`'s one ``live``: each gets
    every record, even when another one fails (the first failure is raised after all ran)."""

    def __init__(self, *sinks: Any) -> None:
        self.sinks = [s for s in sinks if s is not None]

    def write(self, rec: dict[str, Any], line: str) -> None:
        err: Exception | None = None
        for s in self.sinks:
            try:
                s.write(rec, line)
            except Exception as e:  # each sink on its own
                err = err or e
        if err is not None:
            raise err

    def close(self) -> None:
        for s in self.sinks:
            s.close()


def log_lines(path: str | Path) -> Iterator[str]:
    """The record texts of a run log, JSON Lines or MCAP (told by content)."""
    from bridge.app.mcap_log import is_mcap, read_lines

    if is_mcap(path):
        yield from read_lines(path)
        return
    with Path(path).open(encoding="utf-8", errors="replace") as f:
        yield from f


def read_log(path: str | Path) -> Iterator[dict[str, Any]]:
    """Records of a run log (JSONL or MCAP); a truncated last line (crash) is skipped, not
    fatal."""
    for line in log_lines(path):
        line = line.strip()
        if not line:
            continue
        try:
            yield json.loads(line)
        except json.JSONDecodeError:
            continue
