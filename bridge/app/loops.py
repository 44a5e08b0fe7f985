"""Periodic loops on an injected clock, with deadline accounting.

A loop that overruns its period does not try to catch up with a burst (that would hammer the FC
with stale setpoints): it counts a deadline miss and re-phases onto the next period boundary.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from bridge.clock import Clock
from bridge.clock import wait_for as clock_wait_for

log = logging.getLogger("aerograsp.loops")


@dataclass
class LoopStats:
    name: str
    rate_hz: float
    cycles: int = 0
    misses: int = 0  # a cycle started more than one period late, or ran longer than one period
    errors: int = 0
    max_late_s: float = 0.0
    max_run_s: float = 0.0
    last_error: str = ""

    def as_dict(self) -> dict[str, float | int | str]:
        return {
            "cycles": self.cycles,
            "misses": self.misses,
            "errors": self.errors,
            "max_late_ms": self.max_late_s * 1e3,
            "max_run_ms": self.max_run_s * 1e3,
        }


async def _cycle(
    clock: Clock,
    body: Callable[[float], Awaitable[None]],
    t0: float,
    period: float,
    stats: LoopStats,
    in_a_row: int,
    max_errors: int,
) -> int:
    """One cycle's body and its bookkeeping (errors, run time, misses); → errors in a row. A
    body that keeps failing past ``max_errors`` in a row ends the loop with its exception."""
    try:
        await body(t0)
        in_a_row = 0
    except asyncio.CancelledError:
        raise
    except Exception as e:
        stats.errors += 1
        in_a_row += 1
        stats.last_error = f"{type(e).__name__}: {e}"
        if in_a_row == 1 or stats.errors % 100 == 0:
            log.warning("%s loop: %s", stats.name, stats.last_error)
        if in_a_row > max_errors:
            raise
    run = clock.now() - t0
    stats.max_run_s = max(stats.max_run_s, run)
    if run > period:
        stats.misses += 1
    stats.cycles += 1
    return in_a_row


async def run_periodic(
    clock: Clock,
    rate_hz: float,
    body: Callable[[float], Awaitable[None]],
    stats: LoopStats,
    stop: asyncio.Event,
    max_errors: int = 50,
) -> None:
    """Call ``await body(t)`` every ``1/rate_hz`` s of ``clock`` until ``stop`` is set.

    Exceptions in ``body`` are logged and counted; more than ``max_errors`` in a row re-raise
    (the supervisor then decides), so a persistent fault is never silent."""
    period = 1.0 / rate_hz
    t_next = clock.now()
    in_a_row = 0
    while not stop.is_set():
        await clock.sleep_until(t_next)
        t0 = clock.now()
        late = t0 - t_next
        stats.max_late_s = max(stats.max_late_s, late)
        if late > period:
            stats.misses += 1
            t_next = t0  # re-phase: no burst of catch-up cycles
        in_a_row = await _cycle(clock, body, t0, period, stats, in_a_row, max_errors)
        t_next += period
        if not math.isfinite(t_next):
            raise RuntimeError("loop clock is not finite")


# A trigger may start a cycle this many periods after the previous one: a setpoint offered sooner
# than 0.9 periods after the last one sent waits for the backend's next slot anyway
# (drivers.vehicle.common: _offer_setpoint), so a cycle then would not reach the wire earlier.
TRIGGER_MIN_PERIODS = 0.9


async def run_triggered(
    clock: Clock,
    rate_hz: float,
    body: Callable[[float], Awaitable[None]],
    stats: LoopStats,
    stop: asyncio.Event,
    trigger: asyncio.Event,
    max_errors: int = 50,
) -> None:
    """:func:`run_periodic` driven by data: ``await body(t)`` when ``trigger`` is set (a fresh
    estimate) and at least ``TRIGGER_MIN_PERIODS`` periods have passed since the last cycle
    started; a trigger sooner than that is dropped. The period is the floor: with no trigger a
    cycle runs one period after the last. Every wait is on ``clock``, so in lockstep a run stays
    a function of its inputs (the trigger is set by a delivered sample, at its hand-over time).
    Deadline accounting as in :func:`run_periodic` (late: started more than one period after the
    floor's deadline)."""
    period = 1.0 / rate_hz
    t_floor = clock.now()
    t_last = -math.inf
    in_a_row = 0
    while not stop.is_set():
        while True:
            now = clock.now()
            if now >= t_floor:
                break
            if trigger.is_set() and now - t_last >= TRIGGER_MIN_PERIODS * period:
                break
            trigger.clear()
            with contextlib.suppress(TimeoutError):  # the floor: run without fresh data
                await clock_wait_for(clock, trigger.wait(), t_floor - now)
            if stop.is_set():
                return
        trigger.clear()
        t0 = clock.now()
        late = t0 - t_floor
        stats.max_late_s = max(stats.max_late_s, late)
        if late > period:
            stats.misses += 1
        t_last = t0
        in_a_row = await _cycle(clock, body, t0, period, stats, in_a_row, max_errors)
        t_floor = t0 + period
        if not math.isfinite(t_floor):
            raise RuntimeError("loop clock is not finite")
