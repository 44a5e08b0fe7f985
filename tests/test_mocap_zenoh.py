"""Zenoh mocap backend over real Zenoh sessions (explicit tcp/127.0.0.1 endpoints)."""

from __future__ import annotations

import asyncio
import math
import struct
import time
from typing import Any

import numpy as np
import pytest

from bridge.core.frames import quat_from_euler_zyx, quat_to_rot
from bridge.errors import ConfigError
from drivers import registry
from drivers.mocap import payload as pl
from drivers.mocap.frames import MotiveAlignment, RigidBodyMount, UpAxis
from drivers.mocap.zenoh_backend import ZenohMocap
from drivers.zenoh_session import free_tcp_endpoint, open_session
from sim.mocap import EmulatedBody, OptiTrackEmulator

pytestmark = pytest.mark.timeout(30)


async def _wait(cond: Any, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.005)


async def _matched(pub: Any) -> None:
    await _wait(lambda: pub.matching_status.matching)


def _sample(frame: int, **kw: Any) -> bytes:
    base: dict[str, Any] = dict(
        rigid_body_id=1,
        frame_number=frame,
        t_transmit=50.0 + frame / 240,
        latency=0.005,
        latency_received=0.002,
        mean_marker_error=1e-4,
        position=(1.0, 2.0, 3.0),
        quaternion_wxyz=(1.0, 0.0, 0.0, 0.0),
        tracking_valid=True,
        z_up=False,
    )
    base.update(kw)
    return pl.encode(pl.MocapSample(**base))


def test_registry_and_config_errors() -> None:
    cls = registry.lookup("mocap", "zenoh")
    assert cls is ZenohMocap
    m = registry.create(
        "mocap", "zenoh", bodies={"hex": {"r_po_B": [0, 0, 0.1]}}, connect=["tcp/127.0.0.1:1"]
    )
    assert isinstance(m, ZenohMocap)
    with pytest.raises(ConfigError):
        ZenohMocap({"bad/name": None})
    with pytest.raises(ConfigError):
        ZenohMocap({"hex": {"r_po_B": [0, 0]}})
    with pytest.raises(ConfigError):
        ZenohMocap([])


def test_emulator_to_backend_end_to_end() -> None:
    """World loop (emulator at 240 Hz, Y-up, yawed, offset pivots) → Zenoh → backend → NED."""

    async def main() -> None:
        ep = free_tcp_endpoint()
        align = MotiveAlignment(UpAxis.Y, yaw_align=0.4, origin_I=np.array([0.5, -0.2, 0.0]))
        mount = RigidBodyMount(r_po_B=np.array([0.05, 0.0, 0.1]))
        emu = OptiTrackEmulator(
            [EmulatedBody("hex", 1, mount), EmulatedBody("target", 2)],
            rate_hz=240,
            seed=4,
            natnet_port=None,
            zenoh_listen=[ep],
            alignment=align,
            clock_drift_ppm=100.0,
        )
        emu.start()
        mocap = ZenohMocap(
            {"hex": {"r_po_B": [0.05, 0.0, 0.1]}, "target": None},
            connect=[ep],
            up_axis="y",
            yaw_align=0.4,
            origin_I=(0.5, -0.2, 0.0),
        )
        await mocap.connect()
        try:
            await _wait(lambda: all(p.matching_status.matching for p in emu._publishers.values()))
            t0 = time.monotonic()

            def truth(t: float) -> dict[str, Any]:
                return {
                    "hex": (
                        np.array([math.cos(t), math.sin(t), -1.5]),
                        quat_from_euler_zyx(0.1, -0.05, t),
                    ),
                    "target": (np.array([0.3 * t, 0.0, -0.52]), quat_from_euler_zyx(0, 0, 0.2)),
                }

            async def world() -> None:
                while (t := time.monotonic() - t0) < 1.5:
                    emu.step(t, truth(t))
                    await asyncio.sleep(0.0005)

            task = asyncio.create_task(world())
            poses = []
            while not task.done() or not mocap._queue.empty():  # type: ignore[union-attr]
                try:
                    poses.append(await asyncio.wait_for(mocap.next_pose(), 0.5))
                except TimeoutError:
                    break
            await task
            n_sent = emu.counters.zenoh_samples_published
            await _wait(lambda: mocap.counters["received"] >= n_sent, 2.0)
            assert mocap.rejected == {}
            assert mocap.counters["received"] == n_sent  # no loss on loopback
            map_err, ages = [], []
            for p in poses[100:]:  # let the clock mapper see a few bins
                t_sim = (p.stamp.t_source - emu.clock_offset_s) / (1 + emu.clock_drift)
                ref_p, ref_q = truth(t_sim)[p.name]
                assert np.allclose(p.p_I, ref_p, atol=1e-3), (p.name, p.p_I, ref_p)
                R_err = quat_to_rot(p.q_IB).T @ quat_to_rot(ref_q)
                assert math.acos(min(1.0, (np.trace(R_err) - 1) / 2)) < math.radians(0.5)
                map_err.append(p.stamp.t_local - (t0 + t_sim))
            ages = list(mocap.recent_age_s)
            e = np.abs(np.array(map_err))
            print(
                f"\n{len(poses)} poses; capture-time mapping error median {np.median(e) * 1e3:.3f} ms, "
                f"p99 {np.percentile(e, 99) * 1e3:.3f} ms; capture→arrival median "
                f"{np.median(ages) * 1e3:.2f} ms, p99 {np.percentile(ages, 99) * 1e3:.2f} ms; "
                f"queue drops {mocap.dropped}"
            )
            assert np.median(e) < 0.003
            assert 0.004 < np.median(ages) < 0.05  # ≈ 5 ms Motive latency + transport
            assert mocap.is_stale("hex")  # the world stopped a while ago
        finally:
            await mocap.close()
            emu.close()

    asyncio.run(main())


def test_rejections_invalid_tracking_stale_and_newest_wins() -> None:
    async def main() -> None:
        ep = free_tcp_endpoint()
        pub_s = open_session("peer", listen=[ep])
        pub = pub_s.declare_publisher(pl.key_for("hex"))
        mocap = ZenohMocap(["hex"], connect=[ep], queue_size=4, stale_after_s=0.1)
        await mocap.connect()
        try:
            await _matched(pub)
            n = 0

            async def put(b: bytes) -> None:
                nonlocal n
                pub.put(b)
                n += 1
                await _wait(lambda n=n: mocap.counters["received"] >= n)

            await put(_sample(1))
            p1 = await mocap.next_pose()
            assert p1.frame_number == 1 and p1.tracking_valid
            # Y-up, zero yaw: Motive (1, 2, 3) → NED (1, 3, -2)
            assert np.allclose(p1.p_I, [1.0, 3.0, -2.0], atol=1e-6)
            assert abs(p1.stamp.t_source - (50.0 + 1 / 240 - 0.005)) < 1e-9
            bad = bytearray(_sample(2))
            await put(b"junk")
            await put(bytes(bad[:2] + b"\x02" + bad[3:]))  # version 2
            struct.pack_into("<f", bad, 36, math.nan)
            await put(bytes(bad))
            await put(_sample(1))  # replayed frame
            # configured Y-up stream says Z-up? (not configured here); NED (1, 3, -2) again
            await put(_sample(2, z_up=True, position=(1.0, -3.0, 2.0)))
            await put(_sample(3, tracking_valid=False, quaternion_wxyz=(0.0, 0.0, 0.0, 0.0)))
            assert mocap.rejected == {
                "bad_length": 1,
                "bad_version": 1,
                "non_finite": 1,
                "out_of_order": 1,
            }
            assert mocap.counters["invalid_tracking"] == 1
            lat = mocap.latest("hex")
            assert lat is not None and not lat.tracking_valid
            assert (
                lat.frame_number == 2 and lat.stamp == (await mocap.next_pose()).stamp
            )  # frame 2 (Z-up) valid
            assert mocap._queue.empty()  # type: ignore[union-attr]  # the invalid one never queued
            # Z-up sample: Motive (1, -3, 2) → NED (1, 3, -2)
            assert np.allclose(lat.p_I, [1.0, 3.0, -2.0], atol=1e-6)
            assert mocap.is_stale("hex", now=lat.stamp.t_local + 0.2)
            assert not mocap.is_stale("hex", now=lat.stamp.t_local + 0.05)
            assert mocap.is_stale("nobody")
            # newest wins: 10 samples into a 4-deep queue nobody reads
            for k in range(10, 20):
                await put(_sample(k))
            assert mocap.dropped == 6
            got = [(await mocap.next_pose()).frame_number for _ in range(4)]
            assert got == [16, 17, 18, 19]
            # Motive restarted: frame numbers start again from 1 on the same clock. Believed
            # only once the old stream has been silent and the new one showed a run of frames.
            t0, tx0 = time.monotonic(), 50.0 + 19 / 240
            await asyncio.sleep(0.3)
            for k in range(1, 11):
                await put(_sample(k, t_transmit=tx0 + time.monotonic() - t0))
            assert mocap.rejected["out_of_order"] == 1 + 9
            assert mocap.counters["stream_restarts"] == 1
            assert (await mocap.next_pose()).frame_number == 10
            await put(_sample(11, t_transmit=tx0 + time.monotonic() - t0))
            assert (await mocap.next_pose()).frame_number == 11
        finally:
            await mocap.close()
            pub.undeclare()
            pub_s.close()

    asyncio.run(main())


def test_up_axis_mismatch_rejected() -> None:
    async def main() -> None:
        ep = free_tcp_endpoint()
        pub_s = open_session("peer", listen=[ep])
        pub = pub_s.declare_publisher(pl.key_for("target"))
        mocap = ZenohMocap(["target"], connect=[ep], up_axis="y")
        await mocap.connect()
        try:
            await _matched(pub)
            pub.put(_sample(5, z_up=True))
            await _wait(lambda: mocap.counters["received"] >= 1)
            assert mocap.rejected == {"up_axis_mismatch": 1} and mocap.latest("target") is None
        finally:
            await mocap.close()
            pub.undeclare()
            pub_s.close()

    asyncio.run(main())


# ------------------------------------------------------------------- hostile streams


class _Live:
    """Publishes samples of one body stamped on a mocap clock that runs with this process's
    monotonic clock (offset ``offset_s``), as Motive would, from its own Zenoh session."""

    def __init__(self, name: str = "hex", offset_s: float = 1000.0) -> None:
        self.ep = free_tcp_endpoint()
        self.session = open_session("peer", listen=[self.ep])
        self.pub = self.session.declare_publisher(pl.key_for(name))
        self.offset_s = offset_s

    def put(self, frame: int, age_s: float = 0.0, **kw: Any) -> None:
        t_tx = time.monotonic() + self.offset_s - age_s
        self.pub.put(_sample(frame, t_transmit=t_tx, **kw))

    def close(self) -> None:
        self.pub.undeclare()
        self.session.close()


async def _hostile_setup(n: int) -> tuple[list[_Live], ZenohMocap]:
    pubs = [_Live() for _ in range(n)]
    mocap = ZenohMocap(["hex"], connect=[p.ep for p in pubs], stale_after_s=0.1)
    await mocap.connect()
    for p in pubs:
        await _matched(p.pub)
    return pubs, mocap


async def _teardown(pubs: list[_Live], mocap: ZenohMocap) -> None:
    await mocap.close()
    for p in pubs:
        p.close()


def test_a_foreign_stream_ahead_never_takes_over() -> None:
    """Another publisher on the same key, frame numbers 500 ahead, twice the rate, 1 m off."""

    async def main() -> None:
        pubs, mocap = await _hostile_setup(2)
        real, foreign = pubs
        try:
            real.put(1)  # the live stream is being followed when the foreign one starts
            n = 1
            await _wait(lambda: mocap.counters["accepted"] == 1)
            for k in range(2, 121):
                real.put(k)
                n += 1
                for j in range(2):
                    foreign.put(k + 500 + j, position=(2.0, 2.0, 3.0))
                    n += 1
                await _wait(lambda n=n: mocap.counters["received"] >= n)
                await asyncio.sleep(0.004)
            assert mocap.counters["accepted"] == 120, mocap.rejected  # every real sample
            assert mocap.rejected.get("out_of_order", 0) == 0
            assert mocap.rejected["frame_jump"] == 238 and mocap.counters["stream_restarts"] == 0
            lat = mocap.latest("hex")
            assert lat is not None and lat.frame_number == 120
            assert np.allclose(lat.p_I, [1.0, 3.0, -2.0], atol=1e-6)
        finally:
            await _teardown(pubs, mocap)

    asyncio.run(main())


def test_replayed_old_frames_are_not_a_restart() -> None:
    """Frames recorded 4.5 s earlier (old numbers, old stamps) replayed beside the live stream."""

    async def main() -> None:
        pubs, mocap = await _hostile_setup(2)
        real, replay = pubs
        try:
            real.put(1999)  # the live stream is being followed when the replay starts
            n = 1
            await _wait(lambda: mocap.counters["accepted"] == 1)
            for k in range(2000, 2100):
                real.put(k)
                replay.put(k - 1080, age_s=4.5, position=(1.5, 2.0, 3.0))
                n += 2
                await _wait(lambda n=n: mocap.counters["received"] >= n)
                await asyncio.sleep(0.004)
            assert mocap.counters["accepted"] == 101, mocap.rejected
            assert mocap.rejected["out_of_order"] == 100
            assert mocap.counters["stream_restarts"] == 0
            lat = mocap.latest("hex")
            assert lat is not None and lat.frame_number == 2099
            assert mocap.recent_age_s[-1] < 0.5  # capture → arrival of the newest: not 4.5 s
            # the replay alone, once the live stream stops: still too old to fly on
            for k in range(10):
                replay.put(1020 + k, age_s=4.5)
                n += 1
                await _wait(lambda n=n: mocap.counters["received"] >= n)
                await asyncio.sleep(0.03)
            assert mocap.counters["accepted"] == 101
            assert mocap.is_stale("hex")
        finally:
            await _teardown(pubs, mocap)

    asyncio.run(main())


def test_one_future_stamp_does_not_reset_the_clock_model() -> None:
    async def main() -> None:
        pubs, mocap = await _hostile_setup(1)
        (real,) = pubs
        try:
            n = 0

            async def put(frame: int, **kw: Any) -> None:
                nonlocal n
                real.put(frame, **kw)
                n += 1
                await _wait(lambda n=n: mocap.counters["received"] >= n)
                await asyncio.sleep(0.004)

            k, t0 = 1, time.monotonic()
            while time.monotonic() - t0 < 2.2:  # past the mapper's start-up (startup_s)
                await put(k)
                k += 1
            resets = mocap.mapper.resets
            await put(k, age_s=-10.0)  # stamped 10 s in the future
            assert mocap.rejected == {"clock_future": 1} and mocap.mapper.resets == resets
            ages = []
            for j in range(k + 1, k + 100):
                await put(j)
                lat = mocap.latest("hex")
                assert lat is not None and lat.frame_number == j
                ages.append(mocap.recent_age_s[-1])  # capture → arrival
            assert (
                max(ages) < 0.5
            )  # real poses keep their true age (ms; a loaded VM: tens), not 10 s
            assert not mocap.is_stale("hex")
        finally:
            await _teardown(pubs, mocap)

    asyncio.run(main())


def test_implausible_samples_are_rejected() -> None:
    async def main() -> None:
        pubs, mocap = await _hostile_setup(1)
        (real,) = pubs
        try:
            n = 0

            async def put(frame: int, **kw: Any) -> None:
                nonlocal n
                real.put(frame, **kw)
                n += 1
                await _wait(lambda n=n: mocap.counters["received"] >= n)
                await asyncio.sleep(0.004)

            await put(1)
            await put(2, position=(1500.0, 2.0, 3.0))  # 1.5 km away
            await put(3, latency=2.0)
            await put(4, age_s=1.5)  # captured 1.5 s before it arrived
            await put(5, position=(6.0, 2.0, 3.0))  # 5 m in one frame
            assert mocap.rejected == {
                "outside_workspace": 1, "latency": 1, "clock_past": 1, "too_fast": 1,
            }  # fmt: skip
            await put(6)
            assert mocap.counters["accepted"] == 2
        finally:
            await _teardown(pubs, mocap)

    asyncio.run(main())
