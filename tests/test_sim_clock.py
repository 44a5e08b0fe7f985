"""Sim clock: device clocks, the lockstep codec, real-time pacing, and the data-causal lockstep
between the world's SimClock and the bridge's SimClockFollower over real Zenoh."""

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

from bridge.clock import Clock, Lockstep, lockstep_of
from bridge.errors import ProtocolError
from drivers.simclock import Ack, ClockSample, SimClockFollower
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


_names = st.text("abcdefghijklmnopqrstuvwxyz/_", min_size=1, max_size=30)
_counts = st.dictionaries(_names, st.integers(0, 2**62), max_size=5)
_times = st.floats(allow_nan=False, allow_infinity=False)


@given(_times, st.text("0123456789abcdef", max_size=12), _counts)
def test_clock_sample_round_trip(t: float, fid: str, sent: dict[str, int]) -> None:
    s = ClockSample(t, fid, sent)
    assert ClockSample.decode(s.encode()) == s


@given(_times, st.one_of(_times, st.just(math.inf)), st.lists(_names, max_size=5), _counts)
def test_ack_round_trip(t: float, nxt: float, chans: list[str], sent: dict[str, int]) -> None:
    a = Ack("abc123", t, nxt, tuple(chans), sent)
    assert Ack.decode(a.encode()) == a


@given(st.binary(max_size=300))
def test_lockstep_codec_rejects_garbage_with_protocol_errors_only(data: bytes) -> None:
    for cls in (ClockSample, Ack):
        with contextlib.suppress(ProtocolError):
            cls.decode(data)


@pytest.mark.parametrize(
    "payload",
    [
        b"\x00" * 8,  # the old 8-byte float protocol
        b'{"v": 2, "t": NaN}',
        b'{"v": 2, "t": 1.0, "sent": {"mavlink": -1}}',
        b'{"v": 2, "t": 1.0, "sent": {"mavlink": true}}',
        b'{"v": 1, "t": 1.0}',
        b"[" * 5000,
    ],
)
def test_lockstep_codec_rejects(payload: bytes) -> None:
    for cls in (ClockSample, Ack):
        with pytest.raises(ProtocolError):
            cls.decode(payload)


def test_ack_needs_a_follower_id() -> None:
    assert ClockSample.decode(b'{"v": 2, "t": 0}') == ClockSample(0.0)
    with pytest.raises(ProtocolError):
        Ack.decode(b'{"v": 2, "id": "", "t": 0}')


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


def test_wall_clock_has_no_lockstep() -> None:
    from bridge.clock import MonotonicClock

    ls: Lockstep = lockstep_of(MonotonicClock())
    got: list[int] = []
    ls.deliver("mavlink", got.append, 1)  # straight through
    with ls.hold():
        pass
    assert got == [1] and not ls.active


@pytest.fixture
def zenoh_pair() -> Iterator[tuple[Any, Any]]:
    ep = free_tcp_endpoint()
    a = open_session(listen=[ep])
    b = open_session(connect=[ep])
    yield a, b
    b.close()  # type: ignore[no-untyped-call]
    a.close()  # type: ignore[no-untyped-call]


def _run_world(clock: SimClock, n: int, trace: list[float]) -> None:
    for _ in range(n):
        clock.tick()
        trace.append(clock.t)


@pytest.mark.timeout(60)
def test_lockstep_world_hands_over_exactly_at_each_deadline(zenoh_pair: tuple[Any, Any]) -> None:
    """The world steps freely only up to the bridge's next deadline; the bridge wakes at the first
    step at or after each deadline (never later), and work held in a thread keeps time still."""
    world_s, bridge_s = zenoh_pair
    clock = SimClock(dt=0.001, mode="lockstep", session=world_s, wait_for_follower=True)
    wakes: list[tuple[float, float, float]] = []  # (deadline, bridge now, world t)

    async def bridge() -> None:
        follower = SimClockFollower(bridge_s)
        assert isinstance(follower, Clock)
        await follower.start()
        await follower.wait_started(timeout=10.0)

        async def cycle() -> None:
            for k in range(1, 126):  # the world stops at 0.5 s
                deadline = 0.0037 * k  # not on the 1 ms grid
                await follower.sleep_until(deadline)
                wakes.append((deadline, follower.now(), clock.t))
                if k % 10 == 0:
                    with follower.hold():  # slow work in a thread: the world must wait
                        await asyncio.sleep(0.02)
                    wakes.append((deadline, follower.now(), clock.t))

        await asyncio.create_task(cycle())
        while th.is_alive():
            await asyncio.sleep(0.01)
        follower.close()

    th = threading.Thread(target=_run_world, args=(clock, 500, []), daemon=True)
    th.start()
    asyncio.run(bridge())
    th.join(timeout=30)
    assert not th.is_alive()
    clock.close()
    assert len(wakes) == 125 + 12
    for deadline, now, world_t in wakes:
        # woken at the first 1 ms step at or after the deadline, with the world standing there
        assert deadline - 1e-9 <= now < deadline + 0.001 + 1e-9
        assert world_t == pytest.approx(now, abs=1e-12)
    assert clock.handshakes >= 125
    assert clock.waited_s > 0.0


@pytest.mark.timeout(60)
def test_lockstep_follower_gone_with_its_session() -> None:
    """A follower is gone when its Zenoh liveliness token is (its session closed), not when the
    machine is slow: the world then free-runs."""
    ep = free_tcp_endpoint()
    world_s2 = open_session(listen=[ep])
    clock = SimClock(dt=0.001, mode="lockstep", session=world_s2, wait_for_follower=True)
    bridge_s = open_session(connect=[ep])

    async def bridge() -> None:
        follower = SimClockFollower(bridge_s)
        await follower.start()
        await follower.wait_started(timeout=10.0)
        await follower.sleep_until(0.010)  # then its loop ends: no more acks, session still up

    # 100 steps: more than the bridge's last ack lets the world run ahead (its 10 ms deadline plus
    # at most the 20 ms lead of an ack with nothing due), so the world must be waiting when checked
    th = threading.Thread(target=_run_world, args=(clock, 100, []), daemon=True)
    th.start()
    asyncio.run(bridge())
    time.sleep(0.5)  # a slow follower is waited for, however long
    assert th.is_alive() and not clock.follower_gone
    assert 0.010 - 1e-9 <= clock.t <= 0.030 + 1e-9
    bridge_s.close()  # type: ignore[no-untyped-call]
    th.join(timeout=20)
    assert not th.is_alive()
    assert clock.follower_gone and clock.t == pytest.approx(0.100)
    clock.close()
    world_s2.close()  # type: ignore[no-untyped-call]


@pytest.mark.timeout(60)
def test_lockstep_last_resort_ack_timeout(zenoh_pair: tuple[Any, Any]) -> None:
    world_s, bridge_s = zenoh_pair
    clock = SimClock(
        dt=0.001, mode="lockstep", session=world_s, wait_for_follower=True, ack_timeout_s=0.2
    )
    # A bare ack publisher (no liveliness token) standing in for a bridge that answers the
    # samples of t = 0 only (and then hangs): every ack it sends is for the first hand-over.
    pub = bridge_s.declare_publisher("aerograsp/sim/clock/ack")

    def answer(sample: Any) -> None:
        if ClockSample.decode(bytes(sample.payload.to_bytes())).t == 0.0:
            pub.put(Ack("bare", 0.0, 0.005).encode())

    sub = bridge_s.declare_subscriber("aerograsp/sim/clock", answer)
    clock.tick()  # first hand-over at t = 0
    w0 = time.monotonic()  # the last ack came before this: the timeout runs from here at most
    for _ in range(100):
        clock.tick()  # blocks ~0.2 s at 5 ms, then runs on at the wall clock's pace
    assert time.monotonic() - w0 >= 0.15
    assert clock.follower_gone and clock.t == pytest.approx(0.101)
    sub.undeclare()
    pub.undeclare()
    clock.close()


@pytest.mark.timeout(60)
def test_lockstep_servo_bus_answers_while_time_stands_still(zenoh_pair: tuple[Any, Any]) -> None:
    """A bus transaction under ``hold()`` runs while the world waits at the same sim time; the
    world's chain ends each answer with the end marker, so a silent servo is known at once
    (deterministically) instead of after a wall-clock timeout."""
    from bridge.errors import DeviceTimeout
    from drivers.arm.dynamixel import protocol as dxl
    from drivers.arm.dynamixel.transport import SerialTransport
    from sim.servos import ServoChain

    world_s, bridge_s = zenoh_pair
    chain = ServoChain()
    chain.end_marker = True
    clock = SimClock(dt=0.001, mode="lockstep", session=world_s, wait_for_follower=True)
    clock.on_wait = chain.poll_io
    clock.wait_fd = chain.fileno()
    done = threading.Event()

    def world() -> None:
        while not done.is_set() and clock.t < 2.0:
            chain.poll_io()
            chain.step(clock.t, 0.001)
            clock.tick()

    bus = SerialTransport(chain.port)
    bus.end_marker = True
    bus.open()
    seen: list[tuple[float, float, float]] = []  # (bridge now, world t before, world t after)
    muted: list[str] = []

    async def bridge() -> None:
        follower = SimClockFollower(bridge_s)
        await follower.start()
        await follower.wait_started(timeout=10.0)
        loop = asyncio.get_running_loop()
        for k in range(1, 11):
            await follower.sleep_until(0.01 * k)
            before = clock.t
            with follower.hold():
                await loop.run_in_executor(None, bus.transact, dxl.ping(1), [1], 0.02)
                if k == 5:
                    try:  # nobody answers to id 99: the marker says so at once
                        await loop.run_in_executor(None, bus.transact, dxl.ping(99), [99], 0.02)
                    except DeviceTimeout as e:
                        muted.append(str(e))
                await asyncio.sleep(0.05)  # slow, in wall time: the world still waits
            seen.append((follower.now(), before, clock.t))
        done.set()
        while th.is_alive():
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
    assert len(seen) == 10
    for now, before, after in seen:
        assert before == pytest.approx(now) and after == pytest.approx(now)  # time stood still
    assert len(muted) == 1 and "answered without it" in muted[0]
    assert not clock.follower_gone


@pytest.mark.timeout(60)
def test_lockstep_delayed_sample_is_taken_in_at_its_time(zenoh_pair: tuple[Any, Any]) -> None:
    """A sample the world sent for t but that is held back on its way (here: 0.3 s of wall time)
    is still handed to the driver at now() == t, never after the bridge's clock passed t; what
    the bridge sends is counted in its ack."""
    world_s, bridge_s = zenoh_pair
    clock_pub = world_s.declare_publisher("aerograsp/sim/clock")
    data_pub = world_s.declare_publisher("test/data")
    acks = world_s.declare_subscriber("aerograsp/sim/clock/ack", lambda s: got_acks.append(s))
    got_acks: list[Any] = []

    def last_ack() -> Ack | None:
        return Ack.decode(bytes(got_acks[-1].payload.to_bytes())) if got_acks else None

    async def bridge(fol: SimClockFollower) -> None:
        loop = asyncio.get_running_loop()
        fol.open_channel("test/data")

        def cb(sample: Any) -> None:  # a driver's receive path, as the mocap backend does it
            raw = bytes(sample.payload.to_bytes())
            loop.call_soon_threadsafe(
                fol.deliver, "test/data", lambda b: events.append((b, fol.now())), raw
            )

        sub = bridge_s.declare_subscriber("test/data", cb)
        fol.sent("mavlink", 3)  # three datagrams sent for t = 0
        await fol.sleep_until(0.010)
        events.append((b"woke", fol.now()))
        sub.undeclare()

    async def main() -> None:
        fol = SimClockFollower(bridge_s)
        await fol.start()
        task = asyncio.create_task(bridge(fol))

        def world() -> None:
            t_end = time.monotonic() + 5
            while (a := last_ack()) is None and time.monotonic() < t_end:
                clock_pub.put(ClockSample(0.0).encode())  # re-sent, as the world does
                time.sleep(0.02)
            assert a is not None
            first.append(a)
            # t = 0.010: one sample sent, but it reaches the bridge 0.3 s after the clock does
            s10 = ClockSample(0.010, a.follower, {"test/data": 1}).encode()
            for _ in range(15):
                clock_pub.put(s10)
                time.sleep(0.02)
            data_pub.put(b"pose@0.008")

        th = threading.Thread(target=world, daemon=True)
        th.start()
        await asyncio.wait_for(task, 10)
        th.join(5)
        fol.close()

    first: list[Ack] = []
    events: list[tuple[bytes, float]] = []
    asyncio.run(main())
    acks.undeclare()
    a = first[0]
    assert a.t == 0.0 and a.next_t == pytest.approx(0.010)
    assert a.channels == ("test/data",) and a.sent == {"mavlink": 3}
    # handed over at its time, and before the task due at that time woke
    assert events == [(b"pose@0.008", 0.010), (b"woke", 0.010)]
