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
        rigid_body_id=1, frame_number=frame, t_transmit=50.0 + frame / 240, latency=0.005,
        latency_received=0.002, mean_marker_error=1e-4, position=(1.0, 2.0, 3.0),
        quaternion_wxyz=(1.0, 0.0, 0.0, 0.0), tracking_valid=True, z_up=False,
    )
    base.update(kw)
    return pl.encode(pl.MocapSample(**base))


def test_registry_and_config_errors() -> None:
    cls = registry.lookup("mocap", "zenoh")
    assert cls is ZenohMocap
    m = registry.create("mocap", "zenoh", bodies={"hex": {"r_po_B": [0, 0, 0.1]}}, connect=["tcp/127.0.0.1:1"])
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
            [EmulatedBody("hex", 1, mount), EmulatedBody("target", 2)], rate_hz=240, seed=4,
            natnet_port=None, zenoh_listen=[ep], alignment=align, clock_drift_ppm=100.0,
        )
        emu.start()
        mocap = ZenohMocap(
            {"hex": {"r_po_B": [0.05, 0.0, 0.1]}, "target": None}, connect=[ep], up_axis="y",
            yaw_align=0.4, origin_I=(0.5, -0.2, 0.0),
        )
        await mocap.connect()
        try:
            await _wait(lambda: all(p.matching_status.matching for p in emu._publishers.values()))
            t0 = time.monotonic()

            def truth(t: float) -> dict[str, Any]:
                return {
                    "hex": (np.array([math.cos(t), math.sin(t), -1.5]), quat_from_euler_zyx(0.1, -0.05, t)),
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
                await _wait(lambda: mocap.counters["received"] >= n)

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
            await put(_sample(2, z_up=True))  # configured Y-up stream says Z-up? (not configured here)
            await put(_sample(3, tracking_valid=False, quaternion_wxyz=(0.0, 0.0, 0.0, 0.0)))
            assert mocap.rejected == {"bad_length": 1, "bad_version": 1, "non_finite": 1, "out_of_order": 1}
            assert mocap.counters["invalid_tracking"] == 1
            lat = mocap.latest("hex")
            assert lat is not None and not lat.tracking_valid
            assert lat.frame_number == 2 and lat.stamp == (await mocap.next_pose()).stamp  # frame 2 (Z-up) valid
            assert mocap._queue.empty()  # type: ignore[union-attr]  # the invalid one never queued
            # Z-up sample: Motive (1, 2, 3) → NED (1, -2, -3)
            assert np.allclose(lat.p_I, [1.0, -2.0, -3.0], atol=1e-6)
            assert mocap.is_stale("hex", now=lat.stamp.t_local + 0.2)
            assert not mocap.is_stale("hex", now=lat.stamp.t_local + 0.05)
            assert mocap.is_stale("nobody")
            # newest wins: 10 samples into a 4-deep queue nobody reads
            for k in range(10, 20):
                await put(_sample(k))
            assert mocap.dropped == 6
            got = [(await mocap.next_pose()).frame_number for _ in range(4)]
            assert got == [16, 17, 18, 19]
            # Motive restarted: frame numbers far behind are a new stream, not a replay
            await put(_sample(5000))
            await put(_sample(3))
            assert mocap.counters["stream_restarts"] == 1
            assert (await mocap.next_pose()).frame_number == 5000
            assert (await mocap.next_pose()).frame_number == 3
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
