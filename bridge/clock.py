"""Clocks: the one place the service reads time.

Every loop and every driver takes a :class:`Clock`. On hardware it is :class:`MonotonicClock`
(the NUC's monotonic clock); in tests it is :class:`ManualClock`; in SITL lockstep it is a clock
driven by the world's published time. The pure core never reads a clock: it is handed ``t``/``dt``.
"""

from __future__ import annotations

import asyncio
import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """Monotonic time in seconds on the NUC's clock."""

    def now(self) -> float:
        """Current time [s]."""
        ...

    async def sleep_until(self, t: float) -> None:
        """Return once ``now() >= t``."""
        ...


class MonotonicClock:
    """The NUC's monotonic clock (``time.monotonic``)."""

    def now(self) -> float:
        return time.monotonic()

    async def sleep_until(self, t: float) -> None:
        delay = t - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)


class ManualClock:
    """A clock advanced by hand (tests, lockstep). ``sleep_until`` waits until someone advances it."""

    def __init__(self, t0: float = 0.0) -> None:
        self._t = float(t0)
        self._cond: asyncio.Condition | None = None

    def now(self) -> float:
        return self._t

    def _condition(self) -> asyncio.Condition:
        if self._cond is None:
            self._cond = asyncio.Condition()
        return self._cond

    async def advance_to(self, t: float) -> None:
        """Move time forward (never backward) and wake sleepers whose deadline passed."""
        if t < self._t:
            raise ValueError(f"ManualClock cannot go backward ({t} < {self._t})")
        self._t = float(t)
        cond = self._condition()
        async with cond:
            cond.notify_all()

    async def sleep_until(self, t: float) -> None:
        cond = self._condition()
        async with cond:
            await cond.wait_for(lambda: self._t >= t)
