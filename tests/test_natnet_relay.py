"""NatNet → Zenoh relay against the emulator's NatNet output over real loopback UDP, with a real
Zenoh session and the real mocap backend at the far end."""

from __future__ import annotations

import asyncio
import math
import socket
import threading
import time
from typing import Any

import numpy as np
import pytest

from bridge.core.frames import quat_from_euler_zyx
from drivers.mocap import payload as pl
from drivers.mocap.frames import RigidBodyMount
from drivers.mocap.relay import NatNetRelay, RelayConfig, key_name, main
from drivers.mocap.zenoh_backend import ZenohMocap
from drivers.zenoh_session import free_tcp_endpoint, open_session
from sim.mocap import EmulatedBody, OptiTrackEmulator

pytestmark = pytest.mark.timeout(40)

MOUNT = RigidBodyMount(r_po_B=np.array([0.0, 0.03, 0.09]))


def truth(t: float) -> dict[str, Any]:
    return {
        "hex": (np.array([0.5 * math.sin(t), 0.2, -1.2]), quat_from_euler_zyx(0.02, 0.03, 0.5 * t)),
        "Rigid Body 7": (np.array([0.3 * t, -1.0, -0.52]), quat_from_euler_zyx(0, 0, 1.0)),
    }


# Why the backend refuses a sample whose timing is off (clock mapper, gate): the only refusals a
# loaded machine may cause in a chain paced by the wall clock.
LATE_REASONS = {"clock_past", "clock_future", "latency", "too_old"}


def _emu(**kw: Any) -> OptiTrackEmulator:
    return OptiTrackEmulator(
        [EmulatedBody("hex", 1, MOUNT), EmulatedBody("Rigid_Body_7", 7)],
        rate_hz=kw.pop("rate_hz", 240),
        seed=11,
        **kw,
    )


class World:
    """The world's loop, paced at real time, stepping the emulator (sim time = wall time − t0)."""

    def __init__(self, emu: OptiTrackEmulator) -> None:
        self.emu = emu
        self.t0 = time.monotonic()
        self.paused = False
        self.frames = 0

    async def run(self, duration: float) -> None:
        while (t := time.monotonic() - self.t0) < duration:
            if not self.paused:
                tr = truth(t)
                self.frames += len(
                    self.emu.step(t, {"hex": tr["hex"], "Rigid_Body_7": tr["Rigid Body 7"]})
                )
            await asyncio.sleep(0.0005)


async def _until(cond: Any, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.005)


def test_key_name() -> None:
    assert key_name("Rigid Body 7") == "Rigid_Body_7"
    assert key_name("a/b*c") == "a_b_c"


@pytest.mark.parametrize("version", [(4, 1), (3, 1)])
def test_emulator_relay_zenoh_backend_chain(version: tuple[int, int]) -> None:
    async def main_() -> None:
        ep = free_tcp_endpoint()
        emu = _emu(natnet_version=version)
        emu.start()
        relay_session = open_session("peer", listen=[ep])
        host, port = emu.natnet_address
        relay = NatNetRelay(
            RelayConfig(server=host, command_port=port), zenoh_session=relay_session
        )
        mocap = ZenohMocap({"hex": MOUNT, "Rigid_Body_7": None}, connect=[ep], up_axis="y")
        await mocap.connect()
        stop = asyncio.Event()
        world = World(emu)
        wtask = asyncio.create_task(world.run(2.0))
        rtask = asyncio.create_task(relay.run(stop))
        try:
            await relay.wait_ready(5.0)
            assert relay.server_info is not None and relay.server_info.version == version
            assert relay.names == {1: "hex", 7: "Rigid_Body_7"}
            # garbage on the relay's socket is counted and ignored
            junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            junk.sendto(b"\x07\x00\x10\x00short", relay.local_address)
            junk.close()
            poses = []
            t_first = None
            while not wtask.done():
                try:
                    p = await asyncio.wait_for(mocap.next_pose(), 0.5)
                except TimeoutError:
                    continue
                t_first = t_first or p.stamp.t_local
                poses.append(p)
            await asyncio.sleep(0.1)
            c = relay.counters
            print(
                f"\nrelay counters {dict(c)}; emulator {emu.counters}; backend {dict(mocap.counters)}"
            )
            assert c["decode_errors"] == 1
            # every frame the emulator sent after the relay connected arrived and was published
            sent_to_relay = (
                emu.counters.natnet_datagrams_sent - 2
            )  # minus server info and model def
            assert c["frames"] == sent_to_relay
            # (a frame may overtake the model definitions right after the handshake)
            assert (
                c["published"]
                == 2 * (c["frames"] - c["frames_before_modeldef"])
                == mocap.counters["received"]
            )
            # This chain runs on the wall clock: a starved loop sends frames late, and the backend
            # rightly refuses what is too old (counted). Nothing else may be refused.
            late = sum(mocap.rejected.get(k, 0) for k in LATE_REASONS)
            assert set(mocap.rejected) <= LATE_REASONS, mocap.rejected
            assert mocap.counters["accepted"] + sum(mocap.rejected.values()) == c["published"]
            errs, ages = [], []
            for p in poses[50:]:
                t_sim = (p.stamp.t_source - emu.clock_offset_s) / (1 + emu.clock_drift)
                ref_p, _ = truth(t_sim)["hex" if p.name == "hex" else "Rigid Body 7"]
                assert np.allclose(p.p_I, ref_p, atol=1e-3)
                errs.append(abs(p.stamp.t_local - (world.t0 + t_sim)))
            ages = np.array(mocap.recent_age_s)
            print(
                f"chain NatNet→relay→Zenoh→backend: {len(poses)} poses, loss 0; capture-time error median "
                f"{np.median(errs) * 1e3:.3f} ms; capture→arrival median {np.median(ages) * 1e3:.2f} ms "
                f"p99 {np.percentile(ages, 99) * 1e3:.2f} ms"
            )
            # capture times mapped onto the NUC clock: within 3 ms, unless the machine starved
            # the loop (frames refused as late), where the mapping is still sound to 50 ms
            assert np.median(errs) < (0.003 if late == 0 else 0.05), (np.median(errs), late)
        finally:
            stop.set()
            await rtask
            await wtask
            await mocap.close()
            relay_session.close()
            emu.close()

    asyncio.run(main_())


def test_modeldef_refresh_and_reconnect() -> None:
    async def main_() -> None:
        emu = _emu()
        emu.start()
        host, port = emu.natnet_address
        got: list[tuple[str, bytes]] = []
        relay = NatNetRelay(
            RelayConfig(
                server=host,
                command_port=port,
                silence_reconnect_s=0.3,
                modeldef_min_interval_s=0.1,
                bodies=("hex",),
            ),
            publish=lambda k, b: got.append((k, b)),
        )
        stop = asyncio.Event()
        world = World(emu)
        wtask = asyncio.create_task(world.run(3.0))
        rtask = asyncio.create_task(relay.run(stop))
        try:
            await relay.wait_ready()
            await _until(lambda: relay.counters["published"] > 10)
            assert {k for k, _ in got} == {"hex"}  # only the configured body
            # forget a name: the next frame's unknown id triggers a model-definition request
            n_req = relay.counters["modeldef_requests"]
            relay.names = {7: "Rigid_Body_7"}
            await _until(lambda: relay.names is not None and 1 in relay.names)
            assert (
                relay.counters["unknown_ids"] >= 1 and relay.counters["modeldef_requests"] > n_req
            )
            # Motive falls silent: the relay reconnects, then data flows again
            world.paused = True
            await _until(lambda: relay.counters["reconnects"] >= 1, 3.0)
            world.paused = False
            n = relay.counters["frames"]
            await _until(lambda: relay.counters["frames"] > n + 10, 3.0)
            assert emu.counters.natnet_connects >= 2
            s = pl.decode(got[-1][1])
            # 5 ms at 240 Hz, more when a starved loop sends late (this chain is on the wall clock)
            assert s.tracking_valid and 0.004 < s.latency < 0.5
        finally:
            stop.set()
            await rtask
            await wtask
            emu.close()

    asyncio.run(main_())


def test_cli_main_against_emulator() -> None:
    """``aerograsp natnet-relay`` as a user runs it (in a thread; the world on this loop)."""

    async def main_() -> None:
        ep = free_tcp_endpoint()
        emu = _emu()
        emu.start()
        host, port = emu.natnet_address
        sub_s = open_session("peer", connect=[ep])
        got: list[bytes] = []
        lock = threading.Lock()

        def cb(sample: Any) -> None:
            with lock:
                got.append(sample.payload.to_bytes())

        sub = sub_s.declare_subscriber(pl.key_for("hex"), cb)
        rc: list[int] = []
        th = threading.Thread(
            target=lambda: rc.append(
                main(
                    [
                        "--server",
                        host,
                        "--command-port",
                        str(port),
                        "--zenoh-listen",
                        ep,
                        "--duration",
                        "2.0",
                        "--stats-interval",
                        "0",
                    ]
                )
            )
        )
        th.start()
        world = World(emu)
        try:
            await world.run(2.2)
        finally:
            th.join(5)
            sub.undeclare()
            sub_s.close()
            emu.close()
        assert rc == [0]
        # ~240 Hz once the Zenoh link and the NatNet handshake are up on an idle machine; the world
        # loop here is on the wall clock and captures at most one frame per step when starved
        assert len(got) > 10
        assert all(pl.decode(b).rigid_body_id == 1 for b in got)

    asyncio.run(main_())


def test_relay_counts_lost_datagrams() -> None:
    async def main_() -> None:
        emu = _emu(natnet_loss_prob=0.3)
        emu.start()
        host, port = emu.natnet_address
        relay = NatNetRelay(RelayConfig(server=host, command_port=port), publish=lambda k, b: None)
        stop = asyncio.Event()
        world = World(emu)
        wtask = asyncio.create_task(world.run(1.5))
        rtask = asyncio.create_task(relay.run(stop))
        try:
            await wtask
            await asyncio.sleep(0.05)
        finally:
            stop.set()
            await rtask
            emu.close()
        c = relay.counters
        lost = emu.counters.natnet_datagrams_lost
        total = c["frames"] + lost
        assert 0.2 < lost / total < 0.4
        # every lost datagram shows up as a gap in frame numbers (so do frames the world's loop
        # skipped; a loss before the relay's first frame cannot)
        assert lost - 2 <= c["frames_missed"] <= lost + emu.counters.frames_skipped

    asyncio.run(main_())
