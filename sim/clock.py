"""The SITL world's one clock, its pacing (real time or lockstep) and per-device clocks.

:class:`SimClock` owns sim time ``t`` (an integer count of physics steps × ``dt``, so it never
accumulates rounding). After each step the world calls :meth:`SimClock.tick`:

- ``realtime``: sim time tracks the wall clock × ``rate`` (sleeps); ``t`` is published on Zenoh
  every ``publish_period_s`` of sim time (a follower then sees a hardware-like clock).
- ``lockstep``: the world runs as fast as the CPU allows and hands over to the bridge, data-
  causally (the protocol is in :mod:`drivers.simclock`). It steps freely up to the bridge's next
  deadline (the ``next`` of its last ack; at most ``max_gap_s`` of sim time), then publishes a
  clock sample with what it sent on each channel the follower takes in, and blocks until the
  follower acks that time. While it waits it answers the servo bus (``on_wait``, or at once when
  ``wait_fd`` is readable): the bridge's bus transactions hold the ack, so time stands still
  while they run. On the ack it takes in everything the follower says it sent (``pump`` until
  ``rx_counts`` has it) before it steps on. With ``wait_for_follower`` it holds at t = 0 until a
  follower has acked; a follower is gone when its Zenoh liveliness token is (its process or
  session ended), or, as a last resort, after ``ack_timeout_s`` of wall time without an ack;
  then the world runs on at the wall clock's pace (a vehicle flies on when its companion computer
  dies), publishing every ``publish_period_s``, until a follower acks again.
  Acks are polled from a Zenoh ring buffer by the ticking thread, never taken in a callback: a
  Zenoh thread that needs the GIL thousands of times a second slows the physics thread.

The channel counts are the world's: ``tx_counts()`` (cumulative items sent per channel: MAVLink
datagrams to the bridge, mocap samples per key) and ``rx_counts()`` (cumulative items received:
MAVLink datagrams from the bridge); ``prepare(channel)`` says whether a channel the follower just
opened can be counted yet (a Zenoh publisher must match the new subscriber first, or samples
would be counted that never reach it). Counts are taken relative to the moment the follower's
channel was registered, so a restarted bridge starts from zero.

:class:`DeviceClock` maps sim time to a device's own clock with an offset and a drift, so a bug
that mixes clocks shows up in tests (the FC and the mocap PC each get one).
"""

from __future__ import annotations

import contextlib
import math
import select
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import zenoh

from bridge.errors import ConfigError, ProtocolError
from drivers.simclock import (
    ACK_KEY,
    CLOCK_KEY,
    DEADLINE_EPS_S,
    FOLLOWER_TOKEN_PREFIX,
    Ack,
    ClockSample,
)

Mode = Literal["realtime", "lockstep"]


@dataclass(frozen=True)
class DeviceClock:
    """A device's clock: ``t_dev = offset_s + (1 + drift_ppm·1e-6) · t_sim`` [s]."""

    offset_s: float = 0.0
    drift_ppm: float = 0.0

    def from_sim(self, t_sim: float) -> float:
        return self.offset_s + (1.0 + self.drift_ppm * 1e-6) * t_sim

    def to_sim(self, t_dev: float) -> float:
        return (t_dev - self.offset_s) / (1.0 + self.drift_ppm * 1e-6)

    # Aliases matching sim.fc.clock.FcClock.
    device_time = from_sim
    world_time = to_sim


class SimClock:
    """Sim time, its publication and its pacing. Not thread-safe: one thread ticks it."""

    def __init__(
        self,
        dt: float = 0.001,
        mode: Mode = "realtime",
        *,
        rate: float = 1.0,
        session: Any = None,
        key: str = CLOCK_KEY,
        ack_key: str = ACK_KEY,
        publish_period_s: float = 0.002,
        max_gap_s: float = 0.020,
        wait_for_follower: bool = False,
        ack_timeout_s: float | None = None,
        resend_s: float = 0.02,
        data_timeout_s: float = 20.0,
    ) -> None:
        if mode not in ("realtime", "lockstep"):
            raise ConfigError(f"clock mode {mode!r} is not 'realtime' or 'lockstep'")
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ConfigError(f"clock dt must be > 0, got {dt!r}")
        if not (rate > 0.0 and math.isfinite(rate)):
            raise ConfigError(f"clock rate must be > 0, got {rate!r}")
        if not (max_gap_s >= dt and math.isfinite(max_gap_s)):
            raise ConfigError(f"lockstep max gap {max_gap_s} s is shorter than one step {dt} s")
        if ack_timeout_s is not None and not ack_timeout_s > 0.0:
            raise ConfigError(f"ack timeout must be > 0 s or None, got {ack_timeout_s!r}")
        self.dt = float(dt)
        self.mode: Mode = mode
        self.rate = float(rate)
        self.max_gap_s = float(max_gap_s)
        self.wait_for_follower = wait_for_follower
        self.ack_timeout_s = ack_timeout_s
        self.resend_s = resend_s
        self.data_timeout_s = data_timeout_s
        self._steps = 0
        self._publish_every = max(1, round(publish_period_s / dt))
        self._wall0: float | None = None
        self._interrupted = False
        # The world's channel bookkeeping (set by the world; empty by default).
        self.tx_counts: Callable[[], Mapping[str, int]] = dict
        self.rx_counts: Callable[[], Mapping[str, int]] = dict
        self.prepare: Callable[[str], bool] = lambda channel: True
        self.pump: Callable[[str], None] = lambda channel: None
        self.pump_fd: Callable[[str], int | None] = lambda channel: None
        # Called while waiting for an ack (or as soon as ``wait_fd`` has input): devices the
        # bridge talks to request/response (the servo bus) must answer while time stands still.
        self.on_wait: Callable[[], Any] | None = None
        self.wait_poll_s = 0.0001
        self.wait_fd: int | None = None
        # the follower
        self._follower: str | None = None
        self._ack: Ack | None = None  # its newest ack
        self._ack_wall = -math.inf
        self._registered: set[str] = set()
        self._tx_base: dict[str, int] = {}
        self._rx_base: dict[str, int] = {}
        self._next_hs = math.inf
        self._alone_since: tuple[float, float] | None = None  # (t, wall) when the follower left
        self._lv_lock = threading.Lock()
        self._gone: set[str] = set()
        self.follower_gone = False
        self.followers = 0  # followers adopted so far
        self.handshakes = 0
        self.waited_s = 0.0  # wall time spent waiting for acks
        self.bad_acks = 0
        self.foreign_acks = 0  # acks of a second follower while one is active
        self.data_timeouts = 0
        self._pub: Any = None
        self._sub: Any = None
        self._lv_sub: Any = None
        if session is not None:
            # express: the follower waits for this sample; it must not sit in a batch
            self._pub = session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, express=True
            )
            # Acks go into a ring buffer that the ticking thread drains (see the module docstring).
            self._sub = session.declare_subscriber(ack_key, zenoh.handlers.RingChannel(256))
            with contextlib.suppress(Exception):
                self._lv_sub = session.liveliness().declare_subscriber(
                    f"{FOLLOWER_TOKEN_PREFIX}/*", self._on_liveliness, history=True
                )

    # -------------------------------------------------------------- time
    @property
    def t(self) -> float:
        return self._steps * self.dt

    @property
    def steps(self) -> int:
        return self._steps

    @property
    def ack_t(self) -> float:
        """The newest sim time the follower acknowledged [s] (-inf: none)."""
        return self._ack.t if self._ack is not None else -math.inf

    @property
    def follower(self) -> str | None:
        """The id of the follower the world is in lockstep with, if any."""
        return self._follower

    def _on_liveliness(self, sample: Any) -> None:  # Zenoh thread
        fid = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lv_lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._gone.add(fid)
            else:  # back (its session re-connected): its next ack re-attaches it
                self._gone.discard(fid)

    def _is_gone(self, fid: str) -> bool:
        with self._lv_lock:
            return fid in self._gone

    # -------------------------------------------------------------- publication
    def publish(self) -> None:
        if self._pub is None:
            return
        sent: dict[str, int] = {}
        if self._follower is not None and self._registered:
            now = self.tx_counts()
            sent = {c: now.get(c, 0) - self._tx_base.get(c, 0) for c in self._registered}
        self._pub.put(ClockSample(self.t, self._follower or "", sent).encode())

    def tick(self) -> float:
        """Advance one ``dt`` (after the world stepped its physics), publish, pace. Returns t."""
        if self._wall0 is None:
            self._wall0 = time.monotonic()
            if self.mode == "lockstep" and self.wait_for_follower and self._pub is not None:
                self._handshake(first=True)
        self._steps += 1
        if self.mode == "realtime":
            if self._steps % self._publish_every == 0:
                self.publish()
            ahead = self.t / self.rate - (time.monotonic() - self._wall0)
            if ahead > 0.001:  # sleep in ≥ 1 ms chunks; the OS cannot do finer reliably
                time.sleep(ahead)
        elif self._follower is not None:
            if self.t >= self._next_hs - DEADLINE_EPS_S:
                self._handshake()
        else:
            if self._steps % self._publish_every == 0:
                self.publish()  # no follower (yet, or any more): look for one
                if self._drain_acks(blocked=False) and self._follower is not None:
                    self._after_ack()
                    return self.t
            if self._alone_since is not None:
                # The follower is gone (its process died): physics goes on at the wall clock's
                # pace, as a real vehicle's would, until a follower (re)attaches.
                t0, w0 = self._alone_since
                ahead = (self.t - t0) - (time.monotonic() - w0)
                if ahead > 0.001:
                    time.sleep(ahead)
        return self.t

    def interrupt(self) -> None:
        """Stop waiting for the follower, now and from now on (the world is shutting down: a
        SIGINT must not wait for a bridge that is gone). Safe to call from a signal handler."""
        self._interrupted = True

    # -------------------------------------------------------------- the handshake
    def _acked_now(self) -> bool:
        return self._ack is not None and self._ack.t >= self.t - DEADLINE_EPS_S

    def _handshake(self, first: bool = False) -> None:
        """Publish t, wait until the follower has acked it (serving the bus meanwhile), then take
        in what it sent."""
        self.handshakes += 1
        self.publish()
        w0 = t_pub = time.monotonic()
        poll, fd = self.on_wait, self.wait_fd
        readable = False
        done = False
        while not self._interrupted:
            if self._drain_acks(blocked=True) and self._follower is not None and self._acked_now():
                done = True
                break
            fol = self._follower
            now = time.monotonic()
            if fol is not None and (
                self._is_gone(fol)
                or (self.ack_timeout_s is not None and now - self._ack_wall > self.ack_timeout_s)
            ):
                self._drop_follower()
                if not first:
                    break
            got = poll() if poll is not None else None
            if fd is not None and not (readable and not got):
                # Sleep until the bus has input (answered at once) or the next ack poll is due.
                readable = bool(select.select([fd], [], [], self.wait_poll_s)[0])
            else:  # no fd, or it was readable without input (a hang-up): do not spin
                time.sleep(self.wait_poll_s)
                readable = False
            if now - t_pub >= self.resend_s:
                t_pub = now
                self.publish()  # a lost sample must not deadlock the pair
        self.waited_s += time.monotonic() - w0
        if done:
            self._after_ack()

    def _drain_acks(self, blocked: bool) -> bool:
        """Take every ack that has arrived (never blocks); → whether one came from the follower."""
        sub = self._sub
        if sub is None:
            return False
        got = False
        while (sample := sub.try_recv()) is not None:
            try:
                ack = Ack.decode(bytes(sample.payload.to_bytes()))
            except ProtocolError:
                self.bad_acks += 1
                continue
            if self._is_gone(ack.follower):
                continue  # a late ack of a follower that is gone
            if ack.follower != self._follower:
                if self._follower is not None:
                    self.foreign_acks += 1
                    continue
                self._adopt(ack.follower)
            self._register(ack, blocked)
            if self._ack is None or ack.t >= self._ack.t:
                self._ack = ack
            self._ack_wall = time.monotonic()
            got = True
        return got

    def _adopt(self, fid: str) -> None:
        self._alone_since = None
        self._follower = fid
        self._ack = None
        self._registered.clear()
        self._tx_base.clear()
        self._rx_base.clear()
        self.follower_gone = False
        self.followers += 1

    def _drop_follower(self) -> None:
        self._alone_since = (self.t, time.monotonic())
        self._follower = None
        self._ack = None
        self._registered.clear()
        self.follower_gone = True
        self._next_hs = math.inf

    def _register(self, ack: Ack, blocked: bool) -> None:
        """Count the channels the follower opened from now on; forget the ones it closed."""
        listed = set(ack.channels)
        for ch in sorted(listed - self._registered):
            if not self.prepare(ch):
                continue  # not countable yet (a subscriber not matched): try at the next ack
            self._registered.add(ch)
            self._tx_base[ch] = self.tx_counts().get(ch, 0)
            rx = self.rx_counts().get(ch, 0)
            # Blocked since the follower opened the channel, the world has read none of what it
            # sent since; free-running, it may have read all of it already.
            self._rx_base[ch] = rx if blocked else rx - ack.sent.get(ch, 0)
        for ch in self._registered - listed:
            self._registered.discard(ch)

    def _after_ack(self) -> None:
        """Take in what the follower sent up to its ack, then schedule the next handshake."""
        ack = self._ack
        assert ack is not None
        for ch in sorted(self._registered):
            n = ack.sent.get(ch)
            if n is None or ch not in self._rx_base:
                continue
            want = self._rx_base[ch] + n
            w0 = time.monotonic()
            while self.rx_counts().get(ch, 0) < want and not self._interrupted:
                self.pump(ch)
                if self.rx_counts().get(ch, 0) >= want:
                    break
                if time.monotonic() - w0 > self.data_timeout_s:
                    self.data_timeouts += 1
                    print(
                        f"world: lockstep: {ch}: {want - self.rx_counts().get(ch, 0)} item(s) "
                        f"of the bridge never arrived; moving on",
                        flush=True,
                    )
                    self._rx_base[ch] -= want - self.rx_counts().get(ch, 0)
                    break
                fd = self.pump_fd(ch)
                if fd is not None:
                    select.select([fd], [], [], 0.005)
                else:
                    time.sleep(self.wait_poll_s)
        t = self.t
        self._next_hs = min(max(ack.next_t, t + self.dt), t + self.max_gap_s)

    def real_time_factor(self) -> float:
        """Sim seconds per wall second since the first tick."""
        if self._wall0 is None:
            return 0.0
        wall = time.monotonic() - self._wall0
        return self.t / wall if wall > 0 else math.inf

    def close(self) -> None:
        for h in (self._lv_sub, self._sub, self._pub):
            if h is not None:
                with contextlib.suppress(Exception):  # the session may be closed already
                    h.undeclare()
        self._lv_sub = self._sub = self._pub = None
