"""The bridge's clock in SITL lockstep: follows the world's published sim time over Zenoh.

Wire format (both keys): 8 bytes, little-endian IEEE-754 float64, sim time in seconds.

- ``aerograsp/sim/clock`` (world → bridge): the world's sim time, every 1–4 ms of sim time, and
  re-sent while the world waits.
- ``aerograsp/sim/clock/ack`` (bridge → world): the latest sim time whose work the bridge has
  finished: every task woken by this clock is back asleep on it (``sleep_until``) or done. A task
  woken for a deadline that then waits on something else (I/O, a wall-clock sleep) holds the ack. In lockstep the
  world never runs more than its configured lead (e.g. 10 ms) ahead of the last ack — the model is
  PX4 SITL's lockstep, where the simulator waits for the autopilot.

:class:`SimClockFollower` implements :class:`bridge.clock.Clock`. Zenoh callbacks run on a
Zenoh-owned thread; they only hand the decoded time to the event loop
(``loop.call_soon_threadsafe``). Time never goes backwards: stale or duplicate samples are ignored.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import itertools
import math
import struct
import threading
from typing import Any

from bridge.errors import DeviceTimeout, ProtocolError

CLOCK_KEY = "aerograsp/sim/clock"
ACK_KEY = "aerograsp/sim/clock/ack"
_FMT = struct.Struct("<d")


def encode_time(t: float) -> bytes:
    """Sim time [s] → 8 bytes LE float64."""
    if not math.isfinite(t):
        raise ProtocolError(f"sim time must be finite, got {t!r}")
    return _FMT.pack(float(t))


def decode_time(data: bytes) -> float:
    """8 bytes LE float64 → sim time [s]; rejects wrong lengths and NaN/Inf."""
    if len(data) != 8:
        raise ProtocolError(f"sim clock sample must be 8 bytes, got {len(data)}")
    (t,) = _FMT.unpack(data)
    if not math.isfinite(t):
        raise ProtocolError(f"sim clock sample is not finite: {t!r}")
    return float(t)


class SimClockFollower:
    """A :class:`bridge.clock.Clock` driven by the world's sim time (lockstep or real-time world).

    ``session`` is an open ``zenoh.Session`` (see :mod:`drivers.zenoh_session`). Call
    :meth:`start` from the event loop that will use the clock, then optionally
    :meth:`wait_started`. ``ack_hops`` is how many loop iterations the follower lets woken tasks
    run before it acknowledges a time.
    """

    def __init__(
        self,
        session: Any,
        key: str = CLOCK_KEY,
        ack_key: str = ACK_KEY,
        ack_hops: int = 3,
    ) -> None:
        self._session = session
        self._key = key
        self._ack_key = ack_key
        self._ack_hops = max(1, int(ack_hops))
        self._t = 0.0
        self._started = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sleepers: list[tuple[float, int, asyncio.Future[None], asyncio.Task[Any] | None]] = []
        self._seq = itertools.count()
        self._sub: Any = None
        self._pub: Any = None
        self._started_evt: asyncio.Event | None = None
        self.bad_samples = 0
        self._busy: dict[asyncio.Task[Any], float] = {}
        self._watched: set[asyncio.Task[Any]] = set()
        self._ack_scheduled = False
        self._acked = -math.inf
        self._rx_lock = threading.Lock()
        self._rx_t = -math.inf
        self._rx_pending = False

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._started_evt = asyncio.Event()
        self._pub = self._session.declare_publisher(self._ack_key)
        loop = self._loop

        def on_sample(sample: Any) -> None:  # Zenoh thread: decode and hand over, nothing else
            try:
                t = decode_time(bytes(sample.payload.to_bytes()))
            except ProtocolError:
                self.bad_samples += 1
                return
            # Coalesce: while a hand-over is pending, a newer time only replaces the pending one
            # (one loop wake-up, not one per sample, when the loop is busy).
            with self._rx_lock:
                if t > self._rx_t:
                    self._rx_t = t
                if self._rx_pending:
                    return
                self._rx_pending = True
            loop.call_soon_threadsafe(self._on_rx)

        self._sub = self._session.declare_subscriber(self._key, on_sample)

    def _on_rx(self) -> None:
        with self._rx_lock:
            t = self._rx_t
            self._rx_pending = False
        self._on_time(t)

    async def wait_started(self, timeout: float = 5.0) -> float:
        """Wait (wall clock) for the first sim-time sample; returns it."""
        if self._started_evt is None:
            raise RuntimeError("SimClockFollower.start() was not called")
        try:
            await asyncio.wait_for(self._started_evt.wait(), timeout)
        except TimeoutError as e:
            raise DeviceTimeout(f"no sim time on {self._key!r} within {timeout} s") from e
        return self._t

    def now(self) -> float:
        return self._t

    async def sleep_until(self, t: float) -> None:
        if self._loop is None:
            raise RuntimeError("SimClockFollower.start() was not called")
        task = asyncio.current_task()
        if self._t >= t:
            # due already: the task works for this time now. A task this clock never woke (a
            # loop's first cycle) must hold the ack too, or the world runs on under it.
            if task is not None and task not in self._busy:
                self._busy[task] = float(t)
                if task not in self._watched:
                    self._watched.add(task)
                    task.add_done_callback(self._task_done)
            return
        if task is not None and self._busy.pop(task, None) is not None:
            self._schedule_ack()  # this task has finished its work for the times so far
        fut: asyncio.Future[None] = self._loop.create_future()
        heapq.heappush(self._sleepers, (float(t), next(self._seq), fut, task))
        await fut

    def _on_time(self, t: float) -> None:
        if self._started_evt is not None and not self._started_evt.is_set():
            self._started_evt.set()
        if t > self._t:
            self._t = t
            while self._sleepers and self._sleepers[0][0] <= t:
                deadline, _, fut, task = heapq.heappop(self._sleepers)
                if fut.done():
                    continue
                fut.set_result(None)
                if task is not None:
                    # Busy until it sleeps on this clock again (or ends).
                    self._busy[task] = deadline
                    if task not in self._watched:
                        self._watched.add(task)
                        task.add_done_callback(self._task_done)
        self._schedule_ack()

    def _task_done(self, task: asyncio.Task[Any]) -> None:
        self._watched.discard(task)
        if self._busy.pop(task, None) is not None:
            self._schedule_ack()

    def _schedule_ack(self) -> None:
        # Ack after the woken tasks had their turn (a few loop iterations); coalesce bursts.
        if not self._ack_scheduled and self._loop is not None:
            self._ack_scheduled = True
            self._loop.call_soon(self._ack_step, self._ack_hops)

    def _ack_step(self, hops: int) -> None:
        if hops > 1 and self._loop is not None:
            self._loop.call_soon(self._ack_step, hops - 1)
            return
        self._ack_scheduled = False
        if self._busy or self._pub is None:
            return  # a task woken for an earlier time is still working: hold the ack
        if self._t > self._acked:
            self._acked = self._t
            self._pub.put(encode_time(self._t))

    @property
    def acked(self) -> float:
        """The last sim time acknowledged to the world [s]."""
        return self._acked

    def close(self) -> None:
        for _, _, fut, _ in self._sleepers:
            if not fut.done():
                fut.cancel()
        self._sleepers.clear()
        for h in (self._sub, self._pub):
            if h is not None:
                with contextlib.suppress(Exception):  # the session may already be closed
                    h.undeclare()
        self._sub = self._pub = None


async def follow_sim_clock(session: Any, timeout_s: float = 30.0) -> SimClockFollower:
    """A started :class:`SimClockFollower` on ``session`` that has seen the world's first sim
    time; raises :class:`DeviceTimeout` (follower closed) if none comes within ``timeout_s``
    of wall time. Call from the event loop that will use the clock."""
    follower = SimClockFollower(session)
    await follower.start()
    try:
        await follower.wait_started(timeout=timeout_s)
    except DeviceTimeout:
        follower.close()
        raise
    return follower
