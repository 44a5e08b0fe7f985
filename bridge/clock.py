"""Clocks: the one place the service reads time.

Every loop and every driver takes a :class:`Clock`. On hardware it is :class:`MonotonicClock`
(the NUC's monotonic clock); in tests it is :class:`ManualClock`; in SITL lockstep it is a clock
driven by the world's published time. The pure core never reads a clock: it is handed ``t``/``dt``.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Awaitable, Callable
from contextlib import AbstractContextManager
from typing import Protocol, TypeVar, runtime_checkable

T = TypeVar("T")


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


# --------------------------------------------------------------------------- lockstep hooks
class Lockstep(Protocol):
    """What a driver asks of a lockstep clock (SITL, :mod:`drivers.simclock`).

    A sample the world sent for sim time t must be taken in before the bridge's clock passes t,
    and what the bridge sent for t must be counted so the world reads all of it before it steps
    past t. Drivers therefore route three things through this object:

    - their receive path: ``deliver(channel, fn, *args)`` calls ``fn(*args)`` when the clock
      reaches the sim time the sample was sent for (at once on hardware);
    - what they send: ``sent(channel)`` counts one datagram/sample on ``channel``;
    - blocking I/O handed to a thread: ``with hold():`` keeps sim time still until it returns.

    ``open_channel``/``close_channel`` say which inbound channels the driver takes in (the world
    counts only those). On hardware and in a real-time world the clock has no lockstep and
    drivers get :data:`NO_LOCKSTEP`, which passes everything straight through.
    """

    @property
    def active(self) -> bool: ...

    def open_channel(self, name: str) -> None: ...

    def close_channel(self, name: str) -> None: ...

    def deliver(self, channel: str, fn: Callable[..., object], *args: object) -> None: ...

    def sent(self, channel: str, n: int = 1) -> None: ...

    def hold(self) -> AbstractContextManager[None]: ...


class PassThroughLockstep:
    """Deliver at once, count nothing, hold nothing. ``active`` says whether the devices behind
    it close their answers with the lockstep end markers (a test bus on sim time) or not
    (hardware, wall-clock runs: :data:`NO_LOCKSTEP`)."""

    def __init__(self, active: bool = False) -> None:
        self._active = active

    @property
    def active(self) -> bool:
        return self._active

    def open_channel(self, name: str) -> None:
        pass

    def close_channel(self, name: str) -> None:
        pass

    def deliver(self, channel: str, fn: Callable[..., object], *args: object) -> None:
        fn(*args)

    def sent(self, channel: str, n: int = 1) -> None:
        pass

    def hold(self) -> AbstractContextManager[None]:
        return contextlib.nullcontext()


NO_LOCKSTEP: Lockstep = PassThroughLockstep()


def lockstep_of(clock: object) -> Lockstep:
    """The clock's lockstep hooks (its ``lockstep`` attribute), or :data:`NO_LOCKSTEP`."""
    ls = getattr(clock, "lockstep", None)
    return ls if ls is not None else NO_LOCKSTEP


async def wait_for(clock: Clock, aw: Awaitable[T], timeout: float | None) -> T:
    """``asyncio.wait_for`` with the timeout measured on ``clock`` [s].

    On the NUC's monotonic clock this is ``asyncio.wait_for``; on a sim clock the timeout is a
    sleeper like any other, so a lockstep world advances to it instead of the wall clock
    deciding. Raises :class:`TimeoutError` (``aw`` cancelled) when ``timeout`` passes first."""
    if timeout is None:
        return await aw
    if isinstance(clock, MonotonicClock):
        return await asyncio.wait_for(aw, timeout)
    fut = asyncio.ensure_future(aw)
    timer = asyncio.ensure_future(clock.sleep_until(clock.now() + timeout))
    try:
        await asyncio.wait({fut, timer}, return_when=asyncio.FIRST_COMPLETED)
    except asyncio.CancelledError:
        fut.cancel()
        timer.cancel()
        raise
    if fut.done():
        timer.cancel()
        return fut.result()
    fut.cancel()
    with contextlib.suppress(asyncio.CancelledError, Exception):
        await fut
    raise TimeoutError(f"not done within {timeout} s on the injected clock")


async def sleep(clock: Clock, seconds: float) -> None:
    """Sleep ``seconds`` [s] on ``clock`` (never the wall clock behind a sim clock's back)."""
    await clock.sleep_until(clock.now() + seconds)
