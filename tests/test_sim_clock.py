"""Sim clock: device clocks, the clock codec, real-time pacing and lockstep over real Zenoh."""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.clock import Clock
from bridge.errors import ProtocolError
from drivers.simclock import SimClockFollower, decode_time, encode_time
from drivers.zenoh_session import free_tcp_endpoint, open_session
from sim.clock import DeviceClock, SimClock


@given(
    st.floats(-1e4, 1e4),
    st.floats(-200.0, 200.0),
    st.floats(0.0, 1e5),
)
def test_device_clock_round_trip(offset: float, ppm: float, t: float) -> None:
    c = DeviceClock(offset, ppm)
    assert c.to_sim(c.from_sim(t)) == pytest.approx(t, abs=1e-9 * (1 + abs(offset)))
    assert c.device_time(t) == c.from_sim(t)


def test_device_clock_drift() -> None:
    c = DeviceClock(offset_s=37.5, drift_ppm=20.0)
    assert c.from_sim(0.0) == 37.5
    assert c.from_sim(1000.0) - c.from_sim(0.0) == pytest.approx(1000.02, abs=1e-9)


@given(st.floats(allow_nan=False, allow_infinity=False))
def test_time_codec_round_trip(t: float) -> None:
    b = encode_time(t)
    assert len(b) == 8 and decode_time(b) == t


def test_time_codec_rejects_garbage() -> None:
    with pytest.raises(ProtocolError):
        decode_time(b"1234567")
    with pytest.raises(ProtocolError):
        decode_time(b"\x00\x00\x00\x00\x00\x00\xf8\x7f")  # NaN
    with pytest.raises(ProtocolError):
        encode_time(math.inf)
    assert encode_time(1.0) == b"\x00\x00\x00\x00\x00\x00\xf0\x3f"  # little-endian


def test_sim_time_is_exact_step_count() -> None:
    c = SimClock(dt=0.001, mode="lockstep")
    for _ in range(10_000):
        c.tick()
    assert c.t == 10.0 and c.steps == 10_000


def test_realtime_mode_never_runs_ahead_of_the_wall_clock() -> None:
    c = SimClock(dt=0.001, mode="realtime", rate=2.0)
    w0 = time.monotonic()
    for _ in range(100):
        c.tick()
    # 0.1 s of sim time at 2× takes at least 0.05 s of wall time (lower bound only).
    assert time.monotonic() - w0 >= 0.05 - 0.0015


@pytest.fixture
def zenoh_pair() -> Iterator[tuple[Any, Any]]:
    ep = free_tcp_endpoint()
    a = open_session(listen=[ep])
    b = open_session(connect=[ep])
    yield a, b
    b.close()  # type: ignore[no-untyped-call]
    a.close()  # type: ignore[no-untyped-call]


def _run_world(clock: SimClock, n: int, lags: list[float]) -> None:
    for _ in range(n):
        clock.tick()
        lags.append(clock.t - clock.ack_t)


@pytest.mark.timeout(30)
def test_lockstep_world_waits_for_the_bridge(zenoh_pair: tuple[Any, Any]) -> None:
    world_s, bridge_s = zenoh_pair
    clock = SimClock(
        dt=0.001, mode="lockstep", session=world_s, lead_s=0.010, wait_for_follower=True
    )
    lags: list[float] = []
    wakes: list[tuple[float, float]] = []

    async def bridge() -> None:
        follower = SimClockFollower(bridge_s)
        assert isinstance(follower, Clock)
        await follower.start()
        await follower.wait_started(timeout=10.0)

        async def cycle() -> None:
            for k in range(1, 126):  # the world stops at 0.5 s
                deadline = 0.004 * k
                await follower.sleep_until(deadline)
                wakes.append((deadline, follower.now()))
                if len(wakes) % 10 == 0:
                    await asyncio.sleep(0.02)  # a slow cycle (wall time): the world must wait

        await asyncio.create_task(cycle())
        while th.is_alive():  # the finished task released its ack; let the world end
            await asyncio.sleep(0.01)
        follower.close()

    th = threading.Thread(target=_run_world, args=(clock, 500, lags), daemon=True)
    th.start()
    asyncio.run(bridge())
    th.join(timeout=20)
    assert not th.is_alive()
    clock.close()
    # The world never ran more than the lead ahead of the bridge's acknowledged time …
    assert max(lags) <= 0.010 + 1e-9
    # … and the bridge woke at every deadline, in order, with now() >= deadline, never late by
    # more than the lead.
    assert len(wakes) == 125
    for d, now in wakes:
        assert d <= now <= d + 0.010 + 1e-9
    assert clock.waited_s > 0.0


@pytest.mark.timeout(30)
def test_lockstep_free_runs_when_the_follower_goes_silent(zenoh_pair: tuple[Any, Any]) -> None:
    world_s, bridge_s = zenoh_pair
    clock = SimClock(
        dt=0.001, mode="lockstep", session=world_s, wait_for_follower=True, ack_timeout_s=0.2
    )
    # A bare ack publisher standing in for a bridge that acks once and then hangs.
    pub = bridge_s.declare_publisher("aerograsp/sim/clock/ack")
    stop = threading.Event()

    def ack_until_stopped() -> None:
        while not stop.is_set():
            pub.put(encode_time(0.0))
            time.sleep(0.01)

    th = threading.Thread(target=ack_until_stopped, daemon=True)
    th.start()
    for _ in range(5):
        clock.tick()
    stop.set()
    th.join()
    for _ in range(100):
        clock.tick()  # blocks ~0.2 s, then free-runs
    assert clock.follower_gone and clock.t == pytest.approx(0.105)
    pub.undeclare()
    clock.close()


@pytest.mark.timeout(30)
def test_lockstep_servo_bus_answers_while_the_world_waits(zenoh_pair: tuple[Any, Any]) -> None:
    """The bridge's arm loop holds its ack while it waits for the bus; the world, waiting for that
    ack, must still answer the bus (``on_wait``) or the pair deadlocks until the ack timeout."""
    from drivers.arm.dynamixel import protocol as dxl
    from drivers.arm.dynamixel.transport import SerialTransport
    from sim.servos import ServoChain

    world_s, bridge_s = zenoh_pair
    chain = ServoChain()
    clock = SimClock(
        dt=0.001, mode="lockstep", session=world_s, lead_s=0.010, wait_for_follower=True
    )
    clock.on_wait = chain.poll_io
    lags: list[float] = []
    done = threading.Event()

    def world() -> None:
        while not done.is_set() and clock.t < 2.0:
            chain.poll_io()
            chain.step(clock.t, 0.001)
            clock.tick()
            lags.append(clock.t - clock.ack_t)

    bus = SerialTransport(chain.port)
    bus.open()
    replies: list[float] = []

    async def bridge() -> None:
        follower = SimClockFollower(bridge_s)
        await follower.start()
        await follower.wait_started(timeout=10.0)
        loop = asyncio.get_running_loop()

        async def arm_loop() -> None:
            for k in range(1, 11):
                await follower.sleep_until(0.01 * k)
                # work for the woken deadline: the world reaches its lead and waits for us …
                await asyncio.sleep(0.02)
                w0 = time.monotonic()
                # … then a bus transaction, still holding the ack
                await loop.run_in_executor(None, bus.transact, dxl.ping(1), [1], 0.5)
                replies.append(time.monotonic() - w0)

        await asyncio.create_task(arm_loop())
        done.set()
        while th.is_alive():  # the finished task released its ack; let the world end
            await asyncio.sleep(0.01)
        follower.close()

    th = threading.Thread(target=world, daemon=True)
    th.start()
    try:
        asyncio.run(bridge())
    finally:
        done.set()
        th.join(timeout=10)
        bus.close()
        chain.close()
        clock.close()
    assert len(replies) == 10
    assert not clock.follower_gone  # no 5 s ack timeout was needed to break a deadlock
    assert max(replies) < 0.25  # each answered while the world stood still
    assert max(lags) <= 0.010 + 1e-9


@pytest.mark.timeout(30)
def test_lockstep_first_cycle_holds_the_ack(zenoh_pair: tuple[Any, Any]) -> None:
    """A loop's first ``sleep_until`` is due at once (``t_next = now()``): the clock never woke
    that task, but its first cycle's work must still hold the world back."""
    world_s, bridge_s = zenoh_pair
    clock = SimClock(
        dt=0.001, mode="lockstep", session=world_s, lead_s=0.010, wait_for_follower=True
    )
    th = threading.Thread(target=_run_world, args=(clock, 300, []), daemon=True)
    seen: list[float] = []

    async def bridge() -> None:
        follower = SimClockFollower(bridge_s)
        await follower.start()
        th.start()
        await follower.wait_started(timeout=10.0)

        async def loop_task() -> None:
            t0 = follower.now()
            await follower.sleep_until(t0)  # due: returns at once, the task is now busy
            await asyncio.sleep(0.15)  # the first cycle's work (wall time)
            seen.append(clock.t - t0)  # how far the world ran meanwhile
            await follower.sleep_until(t0 + 0.5)  # never reached: the world stops at 0.3 s

        task = asyncio.create_task(loop_task())
        while th.is_alive():
            await asyncio.sleep(0.01)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        follower.close()

    asyncio.run(bridge())
    th.join(timeout=10)
    clock.close()
    assert seen and seen[0] <= 0.010 + 0.004 + 1e-9, seen  # lead + one publish period


@pytest.mark.timeout(30)
def test_lockstep_wait_is_interruptible(zenoh_pair: tuple[Any, Any]) -> None:
    """SIGINT to a world waiting for a follower must not sit out the ack timeout."""
    world_s, _ = zenoh_pair
    clock = SimClock(dt=0.001, mode="lockstep", session=world_s, wait_for_follower=True)
    threading.Timer(0.1, clock.interrupt).start()
    w0 = time.monotonic()
    clock.tick()  # would wait forever for the first ack
    for _ in range(20):
        clock.tick()
    assert time.monotonic() - w0 < 2.0
    assert clock.t == pytest.approx(0.021)
    clock.close()
