"""The SITL world's one clock, its pacing (real time or lockstep) and per-device clocks.

:class:`SimClock` owns sim time ``t`` (an integer count of physics steps × ``dt``, so it never
accumulates rounding). After each step the world calls :meth:`SimClock.tick`, which

- publishes ``t`` on Zenoh (``aerograsp/sim/clock``, 8-byte LE float64 seconds, see
  :mod:`drivers.simclock`) every ``publish_period_s`` of sim time, if a session was given;
- in ``realtime`` mode sleeps so that sim time tracks the wall clock × ``rate``;
- in ``lockstep`` mode runs as fast as the CPU allows but blocks while ``t`` is more than
  ``lead_s`` ahead of the bridge's last acknowledgement (``aerograsp/sim/clock/ack``), re-sending
  the current time every ``resend_s`` of wall time while it waits (a lost sample cannot deadlock)
  and calling ``on_wait`` every ``wait_poll_s`` or as soon as ``wait_fd`` has input (the servo bus
  keeps answering: the bridge's arm loop holds its ack while it waits for a reply, so a bus that
  fell silent would deadlock the pair). Acks are polled from a Zenoh ring buffer by the ticking
  thread, never taken in a callback: a Zenoh thread that needs the GIL ~2000 times a second made
  the physics thread ~20 % slower (GIL hand-overs).
  With ``wait_for_follower`` the world holds at its first step until a follower has acked; a
  follower silent for ``ack_timeout_s`` of wall time is considered gone (the world free-runs until
  it acks again). This is PX4 SITL's lockstep, with the bridge in the autopilot's role.

:class:`DeviceClock` maps sim time to a device's own clock with an offset and a drift, so a bug
that mixes clocks shows up in tests (the FC and the mocap PC each get one).
"""

from __future__ import annotations

import contextlib
import math
import select
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import zenoh

from bridge.errors import ConfigError, ProtocolError
from drivers.simclock import ACK_KEY, CLOCK_KEY, decode_time, encode_time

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

    # Aliases matching sim.fc.clock.DeviceClock.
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
        lead_s: float = 0.010,
        wait_for_follower: bool = False,
        ack_timeout_s: float | None = 5.0,
        resend_s: float = 0.02,
    ) -> None:
        if mode not in ("realtime", "lockstep"):
            raise ConfigError(f"clock mode {mode!r} is not 'realtime' or 'lockstep'")
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ConfigError(f"clock dt must be > 0, got {dt!r}")
        if rate <= 0.0:
            raise ConfigError(f"clock rate must be > 0, got {rate!r}")
        if lead_s < dt:
            raise ConfigError(f"lockstep lead {lead_s} s is shorter than one step {dt} s")
        self.dt = float(dt)
        self.mode: Mode = mode
        self.rate = float(rate)
        self.lead_s = float(lead_s)
        self.wait_for_follower = wait_for_follower
        self.ack_timeout_s = ack_timeout_s
        self.resend_s = resend_s
        self._steps = 0
        self._publish_every = max(1, round(publish_period_s / dt))
        self._wall0: float | None = None
        self._ack_t = -math.inf
        self._ack_wall = -math.inf
        self._follower_seen = False
        self.follower_gone = False
        self._interrupted = False
        self.waited_s = 0.0  # wall time spent waiting for acks
        # Called every ``wait_poll_s`` while waiting for an ack (which is polled as often):
        # devices the bridge talks to request/response (the servo bus) must answer while time
        # stands still, or the bridge waits for the world while the world waits for the bridge.
        self.on_wait: Callable[[], Any] | None = None
        self.wait_poll_s = 0.0001
        # Optional file descriptor of that device (the servo pty): the wait then sleeps in
        # select() on it and answers a request as soon as it arrives.
        self.wait_fd: int | None = None
        self.bad_acks = 0
        self._pub: Any = None
        self._sub: Any = None
        if session is not None:
            self._pub = session.declare_publisher(key)
            # Acks go into a ring buffer that the ticking thread drains (see the module
            # docstring). They are monotone: only the newest matters, a full ring drops the oldest.
            self._sub = session.declare_subscriber(ack_key, zenoh.handlers.RingChannel(64))

    # -------------------------------------------------------------- time
    @property
    def t(self) -> float:
        return self._steps * self.dt

    @property
    def steps(self) -> int:
        return self._steps

    @property
    def ack_t(self) -> float:
        """The newest acknowledged sim time [s] (as of the last tick or wait)."""
        return self._ack_t

    def _drain_acks(self) -> None:
        """Take every ack that has arrived (never blocks)."""
        sub = self._sub
        if sub is None:
            return
        got = False
        while (sample := sub.try_recv()) is not None:
            try:
                t = decode_time(bytes(sample.payload.to_bytes()))
            except ProtocolError:
                self.bad_acks += 1
                continue
            if t > self._ack_t:
                self._ack_t = t
            got = True
        if got:
            self._ack_wall = time.monotonic()
            self._follower_seen = True
            self.follower_gone = False

    def publish(self) -> None:
        if self._pub is not None:
            self._pub.put(encode_time(self.t))

    def tick(self) -> float:
        """Advance one ``dt`` (after the world stepped its physics), publish, pace. Returns t."""
        if self._wall0 is None:
            self._wall0 = time.monotonic()
            if self.mode == "lockstep" and self.wait_for_follower:
                self.publish()
                self._wait(lambda: self._follower_seen, forever=True)
        self._steps += 1
        if self._steps % self._publish_every == 0:
            self.publish()
        if self.mode == "realtime":
            ahead = self.t / self.rate - (time.monotonic() - self._wall0)
            if ahead > 0.001:  # sleep in ≥ 1 ms chunks; the OS cannot do finer reliably
                time.sleep(ahead)
        elif self._follower_seen and self.t - self._ack_t > self.lead_s:
            self._drain_acks()
            if self.t - self._ack_t > self.lead_s:
                self._wait(lambda: self.t - self._ack_t <= self.lead_s, forever=False)
        elif not self._follower_seen and self._steps % self._publish_every == 0:
            self._drain_acks()  # a follower (back) after the start: lockstep from its first ack
        return self.t

    def interrupt(self) -> None:
        """Stop waiting for the follower, now and from now on (the world is shutting down: a
        SIGINT must not sit out the ack timeout). Safe to call from a signal handler."""
        self._interrupted = True

    def _wait(self, ready: Any, forever: bool) -> None:
        w0 = t_pub = time.monotonic()
        poll = self.on_wait
        fd = self.wait_fd
        readable = False
        while not self._interrupted:
            self._drain_acks()
            if ready():
                break
            got = poll() if poll is not None else None
            if fd is not None and not (readable and not got):
                # Sleep until the bus has input (answered at once) or the next ack poll is due.
                readable = bool(select.select([fd], [], [], self.wait_poll_s)[0])
            else:  # no fd, or it was readable without input (a hang-up): do not spin
                time.sleep(self.wait_poll_s)
                readable = False
            now = time.monotonic()
            if now - t_pub < self.resend_s:
                continue
            t_pub = now
            self.publish()  # a lost sample must not deadlock the pair
            if (
                not forever
                and self.ack_timeout_s is not None
                and now - self._ack_wall > self.ack_timeout_s
            ):
                self._follower_seen = False
                self.follower_gone = True
                break
        self.waited_s += time.monotonic() - w0

    def real_time_factor(self) -> float:
        """Sim seconds per wall second since the first tick."""
        if self._wall0 is None:
            return 0.0
        wall = time.monotonic() - self._wall0
        return self.t / wall if wall > 0 else math.inf

    def close(self) -> None:
        for h in (self._sub, self._pub):
            if h is not None:
                with contextlib.suppress(Exception):  # the session may be closed already
                    h.undeclare()
        self._sub = self._pub = None
