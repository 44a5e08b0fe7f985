"""The bridge's clock in SITL lockstep: follows the world's sim time over Zenoh, data-causally.

The model is PX4 SITL's lockstep (the simulator sends sensor data for t and blocks until the
autopilot has answered), with the bridge in the autopilot's role and three channels between the
two processes: Zenoh mocap samples, MAVLink datagrams on UDP, and the servo bus on a pty. Time
alone is not enough; the handshake covers the data:

- **world → bridge.** The world steps freely up to the bridge's next deadline (the earliest
  ``sleep_until`` of any task, sent in the ack), then publishes a clock sample for that time
  ``t`` with, per channel the bridge takes in, how many datagrams/samples it has sent since the
  channel was opened. The follower does not move its clock to ``t`` before its drivers have
  received that many on every channel; then it hands them to the drivers (``deliver``), in a
  fixed channel order, at ``now() == t``, and wakes the tasks due at ``t``.
- **bridge → world.** When the bridge is idle again (no runnable callback, no I/O held in a
  thread, every task asleep on this clock or waiting for data), the follower acks ``t`` with what
  it has sent per channel and its next deadline. The world reads all of that (the FC's MAVLink
  socket) before it steps past ``t``.
- **servo bus.** A bus transaction runs in a thread under ``hold()``: sim time stands still, the
  world (blocked at ``t``) answers at once with its state at ``t``, and in lockstep it ends each
  answer with an end-of-reply marker so a silent servo is known at once, not after a wall-clock
  timeout (:mod:`drivers.arm.dynamixel.transport`).

A run is then a function of its options and seed only, however busy the machine is. Wall-clock
bounds remain only as liveness guards (a dead world), never on the control path.

Wire format (UTF-8 JSON objects, protocol ``"v": 2``), see :class:`ClockSample` and :class:`Ack`:

- ``aerograsp/sim/clock`` (world → bridge): ``{"v": 2, "t": s, "for": id, "sent": {ch: n}}``,
  at each handshake and re-sent while the world waits (a lost sample cannot deadlock).
- ``aerograsp/sim/clock/ack`` (bridge → world): ``{"v": 2, "id": id, "t": s, "next": s|null,
  "open": [ch…], "sent": {ch: n}}``.
- The follower holds a Zenoh liveliness token ``aerograsp/sim/follower/<id>``: the world knows a
  follower is gone when its session is, not after a wall-clock timeout.

:class:`SimClockFollower` implements :class:`bridge.clock.Clock` and :class:`bridge.clock.Lockstep`.
Zenoh callbacks run on a Zenoh-owned thread; they only decode and hand the sample to the event
loop (``loop.call_soon_threadsafe``). Time never goes backwards.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import itertools
import json
import logging
import math
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from bridge.errors import DeviceTimeout, ProtocolError

log = logging.getLogger(__name__)

CLOCK_KEY = "aerograsp/sim/clock"
ACK_KEY = "aerograsp/sim/clock/ack"
FOLLOWER_TOKEN_PREFIX = "aerograsp/sim/follower"
PROTOCOL = 2
MAX_MESSAGE = 4096  # [bytes] a sample or ack larger than this is refused
MAX_CHANNELS = 32
# Sleepers due within this of a sample's time are woken by it (deadlines are float sums).
DEADLINE_EPS_S = 1e-9


def _finite_time(v: Any, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ProtocolError(f"{what} must be a number, got {type(v).__name__}")
    f = float(v)
    if not math.isfinite(f):
        raise ProtocolError(f"{what} must be finite, got {v!r}")
    return f


def _counts(v: Any, what: str) -> dict[str, int]:
    if not isinstance(v, dict):
        raise ProtocolError(f"{what} must be an object")
    if len(v) > MAX_CHANNELS:
        raise ProtocolError(f"{what}: more than {MAX_CHANNELS} channels")
    out: dict[str, int] = {}
    for k, n in v.items():
        if not isinstance(k, str) or not k or len(k) > 200:
            raise ProtocolError(f"{what}: bad channel name {k!r}")
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n < 2**63:
            raise ProtocolError(f"{what}[{k!r}] must be a count >= 0, got {n!r}")
        out[k] = n
    return out


def _load(data: bytes, what: str) -> dict[str, Any]:
    if len(data) > MAX_MESSAGE:
        raise ProtocolError(f"{what}: {len(data)} bytes is more than {MAX_MESSAGE}")
    try:
        obj = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise ProtocolError(f"{what} is not UTF-8 JSON: {e}") from None
    if not isinstance(obj, dict):
        raise ProtocolError(f"{what} must be a JSON object")
    if obj.get("v") != PROTOCOL:
        raise ProtocolError(f"{what}: protocol {obj.get('v')!r}, expected {PROTOCOL}")
    return obj


@dataclass(frozen=True)
class ClockSample:
    """World → bridge: sim time ``t`` [s] and, for follower ``follower``, how many items the world
    has sent on each channel since that follower opened it."""

    t: float
    follower: str = ""
    sent: Mapping[str, int] = field(default_factory=dict)

    def encode(self) -> bytes:
        return json.dumps(
            {
                "v": PROTOCOL,
                "t": _finite_time(self.t, "t"),
                "for": self.follower,
                "sent": dict(self.sent),
            },
            separators=(",", ":"),
        ).encode()

    @classmethod
    def decode(cls, data: bytes) -> ClockSample:
        """Parse a sample; :class:`ProtocolError` on anything malformed (never another error)."""
        obj = _load(data, "clock sample")
        fol = obj.get("for", "")
        if not isinstance(fol, str) or len(fol) > 64:
            raise ProtocolError("clock sample: 'for' must be a short string")
        return cls(
            _finite_time(obj.get("t"), "clock sample t"),
            fol,
            _counts(obj.get("sent", {}), "clock sample sent"),
        )


@dataclass(frozen=True)
class Ack:
    """Bridge → world: follower ``follower`` finished its work for ``t`` [s]; it next needs the
    world at ``next_t`` [s] (inf: no deadline); it takes in ``channels``; it sent ``sent``."""

    follower: str
    t: float
    next_t: float = math.inf
    channels: tuple[str, ...] = ()
    sent: Mapping[str, int] = field(default_factory=dict)

    def encode(self) -> bytes:
        return json.dumps(
            {
                "v": PROTOCOL,
                "id": self.follower,
                "t": _finite_time(self.t, "t"),
                "next": self.next_t if math.isfinite(self.next_t) else None,
                "open": list(self.channels),
                "sent": dict(self.sent),
            },
            separators=(",", ":"),
        ).encode()

    @classmethod
    def decode(cls, data: bytes) -> Ack:
        """Parse an ack; :class:`ProtocolError` on anything malformed (never another error)."""
        obj = _load(data, "clock ack")
        fid = obj.get("id")
        if not isinstance(fid, str) or not fid or len(fid) > 64:
            raise ProtocolError("clock ack: 'id' must be a non-empty short string")
        nxt = obj.get("next")
        next_t = math.inf if nxt is None else _finite_time(nxt, "clock ack next")
        chans = obj.get("open", [])
        if not isinstance(chans, list) or len(chans) > MAX_CHANNELS:
            raise ProtocolError("clock ack: 'open' must be a short list")
        if not all(isinstance(c, str) and c and len(c) <= 200 for c in chans):
            raise ProtocolError("clock ack: channel names must be non-empty strings")
        return cls(
            fid,
            _finite_time(obj.get("t"), "clock ack t"),
            next_t,
            tuple(chans),
            _counts(obj.get("sent", {}), "clock ack sent"),
        )


@dataclass
class _Inbound:
    """One channel the bridge takes in: what arrived, not yet handed to its driver."""

    received: int = 0  # items that arrived since the channel was opened
    delivered: int = 0
    queue: deque[tuple[Callable[..., object], tuple[object, ...]]] = field(default_factory=deque)


@dataclass
class FollowerCounters:
    samples: int = 0
    bad_samples: int = 0
    acks: int = 0
    delivered: int = 0
    data_waits: int = 0  # samples that waited for their data to arrive
    data_timeouts: int = 0  # samples whose data never came (liveness guard): a lost sample
    handler_errors: int = 0


class SimClockFollower:
    """A :class:`bridge.clock.Clock` (and :class:`bridge.clock.Lockstep`) driven by the world's
    sim time.

    ``session`` is an open ``zenoh.Session`` (see :mod:`drivers.zenoh_session`). Call
    :meth:`start` from the event loop that will use the clock, then optionally
    :meth:`wait_started`. ``data_warn_s``/``data_timeout_s`` are wall-clock liveness guards for
    a sample whose data does not arrive (a lost datagram): a warning, then the clock moves on.
    """

    def __init__(
        self,
        session: Any,
        key: str = CLOCK_KEY,
        ack_key: str = ACK_KEY,
        *,
        data_warn_s: float = 2.0,
        data_timeout_s: float = 20.0,
    ) -> None:
        self._session = session
        self._key = key
        self._ack_key = ack_key
        self.id = secrets.token_hex(6)
        self.data_warn_s = data_warn_s
        self.data_timeout_s = data_timeout_s
        self._t = -math.inf  # no sample yet
        self._active = True
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sleepers: list[tuple[float, int, asyncio.Future[None]]] = []
        self._seq = itertools.count()
        self._sub: Any = None
        self._pub: Any = None
        self._token: Any = None
        self._started_evt: asyncio.Event | None = None
        self.counters = FollowerCounters()
        self._inbound: dict[str, _Inbound] = {}
        self._outbound: dict[str, int] = {}
        self._holds = 0
        self._pending: ClockSample | None = None
        self._pending_since = math.nan
        self._guard: asyncio.TimerHandle | None = None
        self._ack_scheduled = False
        self._acked = -math.inf
        self._rx_lock = threading.Lock()
        self._rx: ClockSample | None = None
        self._rx_scheduled = False

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._started_evt = asyncio.Event()
        # express: the world waits for this ack; Zenoh's batching would hold it back
        self._pub = self._session.declare_publisher(self._ack_key, express=True)
        with contextlib.suppress(Exception):  # a session without liveliness: the world times out
            self._token = self._session.liveliness().declare_token(
                f"{FOLLOWER_TOKEN_PREFIX}/{self.id}"
            )
        loop = self._loop

        def on_sample(sample: Any) -> None:  # Zenoh thread: decode and hand over, nothing else
            try:
                s = ClockSample.decode(bytes(sample.payload.to_bytes()))
            except ProtocolError:
                self.counters.bad_samples += 1
                return
            with self._rx_lock:
                # Keep the newest; one hand-over per burst (the loop may be busy).
                if self._rx is None or s.t >= self._rx.t:
                    self._rx = s
                if self._rx_scheduled:
                    return
                self._rx_scheduled = True
            with contextlib.suppress(RuntimeError):  # loop closed during shutdown
                loop.call_soon_threadsafe(self._on_rx)

        self._sub = self._session.declare_subscriber(self._key, on_sample)

    async def wait_started(self, timeout: float = 5.0) -> float:
        """Wait (wall clock: nothing else can tell time yet) for the first sim-time sample."""
        if self._started_evt is None:
            raise RuntimeError("SimClockFollower.start() was not called")
        try:
            await asyncio.wait_for(self._started_evt.wait(), timeout)
        except TimeoutError as e:
            raise DeviceTimeout(f"no sim time on {self._key!r} within {timeout} s") from e
        return self._t

    def close(self) -> None:
        self._active = False
        for _, _, fut in self._sleepers:
            if not fut.done():
                fut.cancel()
        self._sleepers.clear()
        if self._guard is not None:
            self._guard.cancel()
        for h in (self._sub, self._pub, self._token):
            if h is not None:
                with contextlib.suppress(Exception):  # the session may already be closed
                    h.undeclare()
        self._sub = self._pub = self._token = None

    # ------------------------------------------------------------------ Clock
    def now(self) -> float:
        t = self._t
        return t if t > -math.inf else 0.0

    async def sleep_until(self, t: float) -> None:
        if self._loop is None:
            raise RuntimeError("SimClockFollower.start() was not called")
        if self._t >= t:
            return
        fut: asyncio.Future[None] = self._loop.create_future()
        heapq.heappush(self._sleepers, (float(t), next(self._seq), fut))
        self._schedule_ack()  # this task is done with the present time
        await fut

    # ------------------------------------------------------------------ Lockstep
    @property
    def active(self) -> bool:
        return self._active

    @property
    def lockstep(self) -> SimClockFollower:
        return self

    def open_channel(self, name: str) -> None:
        self._inbound.setdefault(name, _Inbound())

    def close_channel(self, name: str) -> None:
        ch = self._inbound.pop(name, None)
        if ch is not None:
            self._run(ch.queue, len(ch.queue))

    def deliver(self, channel: str, fn: Callable[..., object], *args: object) -> None:
        ch = self._inbound.get(channel)
        if ch is None:
            fn(*args)  # a channel no one declared: nothing to wait for
            return
        ch.received += 1
        ch.queue.append((fn, args))
        if self._pending is not None:
            self._try_advance()

    def sent(self, channel: str, n: int = 1) -> None:
        self._outbound[channel] = self._outbound.get(channel, 0) + n

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        self._holds += 1
        try:
            yield
        finally:
            self._holds -= 1
            if not self._holds:
                self._schedule_ack()

    # ------------------------------------------------------------------ samples
    def _on_rx(self) -> None:
        with self._rx_lock:
            s, self._rx = self._rx, None
            self._rx_scheduled = False
        if s is None:
            return
        self.counters.samples += 1
        if self._started_evt is not None and not self._started_evt.is_set():
            self._started_evt.set()
        if s.t <= self._t:
            # a re-sent sample (the world waits): our ack may have been lost
            if s.t == self._t and math.isfinite(self._acked) and self._acked >= s.t:
                self._acked = -math.inf
                self._schedule_ack()
            return
        if self._pending is None or s.t >= self._pending.t:
            self._pending = s
            self._pending_since = time.monotonic()
        self._try_advance()

    def _counts_for_me(self, s: ClockSample) -> Mapping[str, int]:
        return s.sent if s.follower == self.id else {}

    def _try_advance(self) -> None:
        s = self._pending
        if s is None:
            return
        counts = self._counts_for_me(s)
        for name, n in counts.items():
            ch = self._inbound.get(name)
            if ch is not None and ch.received < n:
                self._arm_guard()
                return
        self._advance(s, counts)

    def _arm_guard(self) -> None:
        if self._guard is None and self._loop is not None:
            self.counters.data_waits += 1
            self._guard = self._loop.call_later(self.data_warn_s, self._data_overdue)

    def _data_overdue(self) -> None:
        self._guard = None
        s = self._pending
        if s is None:
            return
        waited = time.monotonic() - self._pending_since
        missing = {
            name: n - self._inbound[name].received
            for name, n in self._counts_for_me(s).items()
            if name in self._inbound and self._inbound[name].received < n
        }
        if waited < self.data_timeout_s:
            log.warning("lockstep: t = %.3f s waits %.1f s for %s", s.t, waited, missing)
            assert self._loop is not None
            self._guard = self._loop.call_later(self.data_warn_s, self._data_overdue)
            return
        # Lost on the way (a transport dropped it): move on rather than stall forever.
        self.counters.data_timeouts += 1
        log.error("lockstep: t = %.3f s: %s never arrived; moving on", s.t, missing)
        for name, k in missing.items():
            self._inbound[name].received += k  # count them as arrived (and lost) ...
            self._inbound[name].delivered += k  # ... and as handed over
        self._advance(s, self._counts_for_me(s))

    def _advance(self, s: ClockSample, counts: Mapping[str, int]) -> None:
        self._pending = None
        if self._guard is not None:
            self._guard.cancel()
            self._guard = None
        self._t = s.t
        # Hand over what the world sent up to t, channel by channel in a fixed order.
        for name in sorted(self._inbound):
            ch = self._inbound[name]
            upto = counts.get(name)
            n = len(ch.queue) if upto is None else min(len(ch.queue), max(0, upto - ch.delivered))
            ch.delivered += n
            self._run(ch.queue, n)
        t_wake = s.t + DEADLINE_EPS_S
        while self._sleepers and self._sleepers[0][0] <= t_wake:
            _, _, fut = heapq.heappop(self._sleepers)
            if not fut.done():
                fut.set_result(None)
        self._schedule_ack()

    def _run(self, queue: deque[tuple[Callable[..., object], tuple[object, ...]]], n: int) -> None:
        for _ in range(n):
            fn, args = queue.popleft()
            self.counters.delivered += 1
            try:
                fn(*args)
            except Exception:  # a driver's bug must not stop the clock
                self.counters.handler_errors += 1
                log.exception("lockstep: a receive handler failed")

    # ------------------------------------------------------------------ acks
    def _schedule_ack(self) -> None:
        if not self._ack_scheduled and self._loop is not None:
            self._ack_scheduled = True
            self._loop.call_soon(self._ack_when_idle)

    def _loop_busy(self) -> bool:
        """True while the loop has other callbacks to run (tasks woken for this time)."""
        ready = getattr(self._loop, "_ready", None)
        return bool(ready) if ready is not None else False

    def _ack_when_idle(self) -> None:
        self._ack_scheduled = False
        if self._pub is None or self._holds:
            return  # a thread holds time still (bus I/O); its release schedules the ack
        if self._loop_busy():
            self._schedule_ack()  # the woken tasks have not all gone back to sleep yet
            return
        if self._t <= self._acked:
            return
        self._acked = self._t
        while self._sleepers and self._sleepers[0][2].done():
            heapq.heappop(self._sleepers)  # cancelled timeouts
        nxt = self._sleepers[0][0] if self._sleepers else math.inf
        ack = Ack(self.id, self._t, nxt, tuple(sorted(self._inbound)), dict(self._outbound))
        self.counters.acks += 1
        self._pub.put(ack.encode())

    @property
    def acked(self) -> float:
        """The last sim time acknowledged to the world [s]."""
        return self._acked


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
