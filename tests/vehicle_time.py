"""The time a vehicle-backend test runs on: sim time the test advances, or the wall clock.

:class:`SimPace` runs the pymavlink backend and its flight controller (the fake PX4 on the same
:class:`VehicleClock`, or the SITL FC's rig stepped here) on sim time, data-causally, as the SITL
lockstep does (:mod:`drivers.simclock`): at each step the FC reads everything the vehicle sent
for that time before it steps on (the rig counts it, :meth:`sim.fc.rig.FcRig.expect_from`), and
the vehicle's clock does not pass a time before its link has taken in every datagram the FC sent
for it and every task has gone back to sleep. Counts per sim second, time-sync errors and
timeouts are then the same on an idle and on a loaded machine.

:class:`WallPace` is the hardware path (the monotonic clock) for clients with their own threads
(MAVSDK) and for the tests that keep the real wall-clock path: its waits are generous liveness
bounds, never measures of speed.

Both offer one interface to a test body: ``now()``, ``run(aw, limit_s)`` (await ``aw`` while time
passes), ``sleep(dt_s)``, ``until(pred, limit_s)``, ``event(veh, kind, limit_s)``. Background
tasks of a test sleep on ``pace.clock`` (``bridge.clock.sleep``): on sim time only the test's main
flow moves time.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Awaitable, Callable
from typing import Any, Protocol, TypeVar

from bridge.clock import Clock, ManualClock, MonotonicClock, PassThroughLockstep
from bridge.errors import DeviceTimeout
from bridge.types import VehicleEvent, VehicleEventKind
from drivers.simclock import DEADLINE_EPS_S
from drivers.vehicle.mavlink_link import LOCKSTEP_CHANNEL

T = TypeVar("T")

NUC_T0_S = 1000.0  # [s] the vehicle's clock at sim time 0 (not 0: a mixed-up clock shows)
# [s] of wall time a datagram may take to reach the vehicle before the test gives up: a
# liveness bound (a lost datagram, a dead peer), never a measure of speed.
LIVENESS_S = 20.0
# Wall-clock waits: a limit meant in sim seconds becomes WALL_SLACK × it, at least WALL_MIN_S.
WALL_SLACK = 5.0
WALL_MIN_S = 10.0


class LinkLockstep(PassThroughLockstep):
    """The lockstep hooks a vehicle's MAVLink link reports to (:class:`bridge.clock.Lockstep`):
    it hands each datagram over at once and counts what was handed over and what was sent, so
    :class:`SimPace` knows when the vehicle has taken in what its FC sent."""

    def __init__(self) -> None:
        super().__init__(active=True)
        self.delivered = 0
        self.sent_count = 0

    def deliver(self, channel: str, fn: Callable[..., object], *args: object) -> None:
        if channel == LOCKSTEP_CHANNEL:
            self.delivered += 1
        fn(*args)

    def sent(self, channel: str, n: int = 1) -> None:
        if channel == LOCKSTEP_CHANNEL:
            self.sent_count += n


class VehicleClock(ManualClock):
    """The vehicle's injected clock on sim time: :class:`ManualClock` with :class:`LinkLockstep`.
    A sleeper due within :data:`DEADLINE_EPS_S` of the clock's time is woken by it (deadlines
    and step times are float sums, as in :mod:`drivers.simclock`)."""

    def __init__(self, t0: float = NUC_T0_S) -> None:
        super().__init__(t0)
        self.lockstep = LinkLockstep()

    async def sleep_until(self, t: float) -> None:
        cond = self._condition()
        async with cond:
            await cond.wait_for(lambda: self.now() + DEADLINE_EPS_S >= t)


class Pace(Protocol):
    """What a test body needs of its time (module doc)."""

    sim: bool

    @property
    def clock(self) -> Clock: ...

    def now(self) -> float: ...

    async def run(self, aw: Awaitable[T], limit_s: float) -> T: ...

    async def sleep(self, dt_s: float) -> None: ...

    async def until(self, pred: Callable[[], bool], limit_s: float, what: str = "") -> None: ...

    async def event(self, veh: Any, kind: VehicleEventKind, limit_s: float) -> VehicleEvent: ...


async def _next_of_kind(veh: Any, kind: VehicleEventKind) -> VehicleEvent:
    while True:
        ev: VehicleEvent = await veh.next_event()
        if ev.kind is kind:
            return ev


class Peer(Protocol):
    """The FC side of a :class:`SimPace`."""

    def sent_to_vehicle(self) -> int:
        """Datagrams sent to the vehicle so far."""
        ...

    def received_from_vehicle(self, sent: int) -> bool:
        """True when the FC has taken in the ``sent`` datagrams the vehicle sent, as far as it
        takes them in by itself (the fake on the event loop; the rig reads at its own poll)."""
        ...

    def step(self, dt_s: float) -> float:
        """Move the FC's world on by ``dt_s`` [s]; → its sim time [s]."""
        ...


class FakePeer:
    """The fake PX4 of the contract suite, on the vehicle's clock: it has no world to step; its
    timers wake when the clock moves."""

    def __init__(self, fake: Any) -> None:
        self.fake = fake
        self.steps = 0

    def sent_to_vehicle(self) -> int:
        return int(self.fake.tx_datagrams)

    def received_from_vehicle(self, sent: int) -> bool:
        return bool(self.fake.rx_datagrams >= sent or self.fake.deaf)

    def step(self, dt_s: float) -> float:
        self.steps += 1
        return self.steps * dt_s


class RigPeer:
    """The SITL FC's rig (``sim.fc.rig.FcRig``), stepped here, never in a thread. While
    :attr:`frozen` the FC is dead (no poll, no step: link loss) and only the vehicle's time
    moves."""

    def __init__(self, rig: Any, vehicle_addr: tuple[str, int]) -> None:
        self.rig = rig
        self.addr = (str(vehicle_addr[0]), int(vehicle_addr[1]))
        self.frozen = False
        self.t = float(rig.t)

    def sent_to_vehicle(self) -> int:
        return int(self.rig.fc.link.datagrams_to(self.addr))

    def received_from_vehicle(self, sent: int) -> bool:
        return True  # the rig's poll reads what the vehicle sent (FcRig.expect_from)

    def step(self, dt_s: float) -> float:
        n = max(1, round(dt_s / self.rig.dt))
        for _ in range(n):
            self.t += self.rig.dt
            if not self.frozen:
                self.rig.tick()
        return self.t


class SimPace:
    """Sim time shared by a vehicle (on :attr:`clock`) and its FC (``peer``), advanced by the test
    in steps of ``step_s`` [s] (module doc). ``peer=None``: no FC at all."""

    sim = True

    def __init__(self, clock: VehicleClock, peer: Peer | None, step_s: float = 1e-3) -> None:
        self.clock = clock
        self.peer = peer
        self.step_s = step_s
        self.t0 = clock.now()
        self.t = 0.0  # [s] sim time since the start
        self.steps = 0

    def now(self) -> float:
        """The vehicle's clock [s] (``NUC_T0_S`` + sim time)."""
        return self.clock.now()

    def _data_in(self) -> bool:
        if self.peer is None:
            return True
        ls = self.clock.lockstep
        return ls.delivered >= self.peer.sent_to_vehicle() and self.peer.received_from_vehicle(
            ls.sent_count
        )

    async def settle(self) -> None:
        """Return once both sides have taken in what the other sent and the event loop has
        nothing left to run at the present time (every task asleep on the clock or waiting)."""
        loop = asyncio.get_running_loop()
        t_end = math.inf
        while True:
            await asyncio.sleep(0)
            if self._data_in():
                if not loop._ready:  # type: ignore[attr-defined]
                    return
                continue
            # A datagram on its way through the kernel: let the selector wait for it.
            if t_end == math.inf:
                t_end = time.monotonic() + LIVENESS_S
            elif time.monotonic() > t_end:
                raise DeviceTimeout(f"sim time {self.t:.3f} s: datagrams never arrived")
            await asyncio.sleep(2e-4)

    async def step(self) -> None:
        """One step: the FC steps from t (reading what the vehicle sent for t), the vehicle takes
        in what the FC sent for t; then the vehicle's clock moves to t + step."""
        self.steps += 1
        if self.peer is not None:
            self.t = self.peer.step(self.step_s)
        else:
            self.t = self.steps * self.step_s
        await self.settle()
        await self.clock.advance_to(self.t0 + self.t)
        await self.settle()

    async def run(self, aw: Awaitable[T], limit_s: float) -> T:
        """Await ``aw`` while sim time moves on; :class:`TimeoutError` after ``limit_s`` [s] of
        sim time (``aw`` cancelled)."""
        task = asyncio.ensure_future(aw)
        await self.settle()
        t_end = self.t + limit_s
        while not task.done():
            if self.t >= t_end - 1e-9:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
                raise TimeoutError(f"not done within {limit_s} s of sim time")
            await self.step()
        return task.result()

    async def sleep(self, dt_s: float) -> None:
        """Let ``dt_s`` [s] of sim time pass (whole steps, at least the time asked)."""
        t_end = self.t + dt_s - 1e-9
        await self.settle()
        while self.t < t_end:
            await self.step()

    async def until(self, pred: Callable[[], bool], limit_s: float, what: str = "") -> None:
        t_end = self.t + limit_s
        await self.settle()
        while not pred():
            if self.t >= t_end:
                raise TimeoutError(f"no {what or 'condition'} within {limit_s} s of sim time")
            await self.step()

    async def event(self, veh: Any, kind: VehicleEventKind, limit_s: float) -> VehicleEvent:
        return await self.run(_next_of_kind(veh, kind), limit_s)


def wall_limit(limit_s: float) -> float:
    """A wait meant as ``limit_s`` [s] on an idle machine, as a generous wall-clock bound."""
    return max(WALL_SLACK * limit_s, WALL_MIN_S)


class WallPace:
    """The monotonic clock (hardware path): waits are generous liveness bounds
    (:func:`wall_limit`)."""

    sim = False

    def __init__(self) -> None:
        self.clock = MonotonicClock()

    def now(self) -> float:
        return self.clock.now()

    async def run(self, aw: Awaitable[T], limit_s: float) -> T:
        return await asyncio.wait_for(aw, wall_limit(limit_s))

    async def sleep(self, dt_s: float) -> None:
        await asyncio.sleep(dt_s)

    async def until(self, pred: Callable[[], bool], limit_s: float, what: str = "") -> None:
        t_end = time.monotonic() + wall_limit(limit_s)
        while not pred():
            if time.monotonic() > t_end:
                raise TimeoutError(f"timed out waiting for {what or 'condition'}")
            await asyncio.sleep(0.01)

    async def event(self, veh: Any, kind: VehicleEventKind, limit_s: float) -> VehicleEvent:
        return await self.run(_next_of_kind(veh, kind), limit_s)
