"""Fault injection for the SITL world: what a lab does to a rig to test its failsafes.

Commands are small UTF-8 JSON objects, published on :data:`FAULT_KEY` (Zenoh) or scripted at a
sim time with ``aerograsp world --fault T:NAME[=ARG]``; the world applies them at its next step
and announces each applied one on :data:`FAULT_APPLIED_KEY` (``{"fault", "t", ...}``) and on
stdout (``world: fault NAME at t = ... s``).

| command | effect |
|---|---|
| ``{"fault": "mocap_off"}`` / ``"mocap_on"`` | the OptiTrack emulator stops / resumes sampling (no frames) |
| ``{"fault": "fc_link_off"}`` / ``"fc_link_on"`` | the FC neither reads nor sends MAVLink (datagrams to it are dropped); it keeps flying on its own failsafes |
| ``{"fault": "battery_low", "remaining": 0.06}`` | the FC's battery jumps to ``remaining`` (default: between BAT_EMERGEN_THR and BAT_CRIT_THR, so the FC's low-battery failsafe (COM_LOW_BAT_ACT) leaves OFFBOARD) |
| ``{"fault": "rc_override"}`` / ``"rc_release"`` | the pilot flips the RC mode switch (``FlightController.rc_override``) |
| ``{"fault": "servo_silent", "id": 4}`` (or ``{"servo_silent": 4}``) | that Dynamixel stops answering on the pty (it still obeys writes, like a broken TX line) |
| ``{"fault": "servo_ok"}`` (optional ``"id"``) | muted servos answer again (all, or that one) |

Script syntax: ``T:NAME`` or ``T:NAME=ARG`` with ``T`` in sim seconds, e.g. ``12.5:mocap_off``,
``8:servo_silent=4``, ``20:battery_low=0.1``.

The Zenoh callback runs on Zenoh's thread: :class:`FaultInbox` takes the bytes there (parse and
queue only) and the world loop drains it (:meth:`FaultInbox.due`). Nothing here touches the
world's devices; ``sim.world.World`` applies the faults.
"""

from __future__ import annotations

import json
import math
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

FAULT_KEY = "aerograsp/sim/fault"
FAULT_APPLIED_KEY = "aerograsp/sim/fault/applied"

# name → the argument it takes ("" = none)
FAULTS: dict[str, str] = {
    "mocap_off": "",
    "mocap_on": "",
    "fc_link_off": "",
    "fc_link_on": "",
    "battery_low": "remaining",
    "rc_override": "",
    "rc_release": "",
    "servo_silent": "id",
    "servo_ok": "id",
}
_NEEDS_ARG = {"servo_silent"}


class FaultError(ValueError):
    """A fault command that cannot be applied (unknown name, bad argument)."""


@dataclass(frozen=True)
class Fault:
    """One fault command. ``arg`` is the servo id (int) or the battery fraction (float)."""

    name: str
    arg: float | int | None = None

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"fault": self.name}
        if self.arg is not None:
            d[FAULTS[self.name]] = self.arg
        return d


def _check_arg(name: str, arg: Any) -> float | int | None:
    kind = FAULTS[name]
    if arg is None:
        if name in _NEEDS_ARG:
            raise FaultError(f"fault {name!r} needs {kind!r}")
        return None
    if not kind:
        raise FaultError(f"fault {name!r} takes no argument, got {arg!r}")
    if isinstance(arg, bool) or not isinstance(arg, (int, float, str)):
        raise FaultError(f"fault {name!r}: {kind} must be a number, got {arg!r}")
    if kind == "id":
        try:
            i = int(arg)
        except ValueError:
            raise FaultError(f"fault {name!r}: id must be an integer, got {arg!r}") from None
        if float(arg) != i or not 0 <= i <= 252:
            raise FaultError(f"fault {name!r}: id must be a Dynamixel id 0..252, got {arg!r}")
        return i
    try:
        x = float(arg)
    except ValueError:
        raise FaultError(f"fault {name!r}: {kind} must be a number, got {arg!r}") from None
    if not math.isfinite(x) or not 0.0 <= x <= 1.0:
        raise FaultError(f"fault {name!r}: {kind} must be a fraction in [0, 1], got {arg!r}")
    return x


def make_fault(name: str, arg: Any = None) -> Fault:
    name = name.strip().lower()
    if name not in FAULTS:
        raise FaultError(f"unknown fault {name!r} (known: {', '.join(FAULTS)})")
    return Fault(name, _check_arg(name, arg))


def parse_command(payload: bytes | str | dict[str, Any]) -> Fault:
    """``{"fault": NAME, [ARGNAME: value]}`` or the short ``{"servo_silent": 4}`` → :class:`Fault`."""
    if isinstance(payload, (bytes, bytearray)):
        try:
            payload = bytes(payload).decode("utf-8")
        except UnicodeDecodeError as e:
            raise FaultError(f"fault command is not UTF-8: {e}") from None
    if isinstance(payload, str):
        try:
            obj: Any = json.loads(payload)
        except json.JSONDecodeError as e:
            raise FaultError(f"fault command is not JSON: {e}") from None
    else:
        obj = payload
    if not isinstance(obj, dict):
        raise FaultError(f"fault command must be a JSON object, got {obj!r}")
    if "fault" in obj:
        name = obj["fault"]
        if not isinstance(name, str):
            raise FaultError(f"'fault' must be a string, got {name!r}")
        name = name.strip().lower()
        kind = FAULTS.get(name)
        if kind is None:
            raise FaultError(f"unknown fault {name!r} (known: {', '.join(FAULTS)})")
        extra = set(obj) - {"fault"} - ({kind} if kind else set())
        if extra:
            raise FaultError(f"fault {name!r}: unexpected keys {sorted(extra)}")
        return make_fault(name, obj.get(kind) if kind else None)
    if len(obj) == 1:  # short form {"servo_silent": 4}
        ((name, arg),) = obj.items()
        return make_fault(str(name), arg)
    raise FaultError(f"fault command needs a 'fault' key, got {sorted(obj)}")


def parse_scripted(spec: str) -> tuple[float, Fault]:
    """``"T:NAME"`` / ``"T:NAME=ARG"`` (T in sim seconds) → (T, fault)."""
    t_s, sep, rest = spec.partition(":")
    if not sep:
        raise FaultError(f"--fault {spec!r}: expected T:NAME[=ARG]")
    try:
        t = float(t_s)
    except ValueError:
        raise FaultError(f"--fault {spec!r}: {t_s!r} is not a time [s]") from None
    if not math.isfinite(t) or t < 0.0:
        raise FaultError(f"--fault {spec!r}: time must be finite and ≥ 0")
    name, eq, arg = rest.partition("=")
    return t, make_fault(name, arg.strip() if eq else None)


@dataclass
class FaultInbox:
    """Faults waiting for the world loop: scripted ones by sim time, live ones (any thread)."""

    scripted: list[tuple[float, Fault]] = field(default_factory=list)
    rejected: int = 0
    on_reject: Callable[[str], None] | None = None
    _live: queue.SimpleQueue[Fault] = field(default_factory=queue.SimpleQueue)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.scripted.sort(key=lambda tf: tf[0])

    def schedule(self, t: float, fault: Fault) -> None:
        with self._lock:
            self.scripted.append((t, fault))
            self.scripted.sort(key=lambda tf: tf[0])

    def put(self, fault: Fault) -> None:
        """Thread-safe: apply at the world's next step."""
        self._live.put(fault)

    def put_payload(self, payload: bytes) -> None:
        """The Zenoh callback: parse and queue; a bad command is counted and reported, never
        raised on Zenoh's thread."""
        try:
            self._live.put(parse_command(payload))
        except FaultError as e:
            self.rejected += 1
            if self.on_reject is not None:
                self.on_reject(str(e))

    def due(self, t: float) -> list[Fault]:
        """Every fault due at sim time ``t`` [s]: scripted ones (in time order) then live ones."""
        out: list[Fault] = []
        if self.scripted and self.scripted[0][0] <= t + 1e-9:  # (cheap test first: every step)
            with self._lock:
                while self.scripted and self.scripted[0][0] <= t + 1e-9:
                    out.append(self.scripted.pop(0)[1])
        while not self._live.empty():
            try:
                out.append(self._live.get_nowait())
            except queue.Empty:
                break
        return out
