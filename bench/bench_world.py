"""Benchmark of the SITL world: FDM steps per second and the lockstep real-time factor.

    python bench/bench_world.py [--seconds 5] [--no-follower]

Goals: FDM ≥ 20× real time at 1 kHz (≥ 20 000 steps/s); whole world in lockstep ≥ 3× real
time. The lockstep run has a clock follower in a separate process (drivers.simclock, over Zenoh on
loopback) that takes in the mocap samples and MAVLink datagrams through the bridge's own drivers
(the causal hand-over) and runs a 100 Hz task on the sim clock, as the bridge would. Numbers are printed, not
asserted: this machine may be shared.
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import subprocess
import sys
import time

import numpy as np


def bench_fdm(seconds: float) -> dict[str, float]:
    from bridge.core.arm_model import Q_READY, ArmModel
    from sim.fdm import HexFDM

    out: dict[str, float] = {}
    f = HexFDM(p0_I=(0.0, 0.0, -50.0))
    u = np.full(6, f.hover_command())
    f.prime_motors(u)
    n = int(seconds * 1000)
    t0 = time.perf_counter()
    for _ in range(n):
        f.step(u)
    out["fdm_steps_per_s"] = n / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for _ in range(n):
        f.step(u)
        f.state()
    out["fdm_steps_per_s_with_state"] = n / (time.perf_counter() - t0)
    arm = ArmModel.load()
    f = HexFDM(p0_I=(0.0, 0.0, -50.0), arm=arm)
    f.set_arm(Q_READY, np.zeros(7), np.zeros(7))
    u = np.full(6, f.hover_command())
    f.prime_motors(u)
    w = 2 * np.pi
    t0 = time.perf_counter()
    for k in range(n):
        if k % 4 == 0:  # arm update at 250 Hz, as the world does
            s = np.sin(w * k * 1e-3)
            f.set_arm(Q_READY + 0.2 * s, np.full(7, 0.2 * w), np.full(7, -0.2 * w * w * s))
        f.step(u)
        f.state()
    out["fdm_steps_per_s_with_arm_250Hz"] = n / (time.perf_counter() - t0)
    return out


def _follower(endpoint: str, mav_port: int) -> None:
    """Child process: follow the sim clock with the bridge's own data path (the Zenoh mocap
    backend for both bodies and a MAVLink link on the FC's peer port, both gated by the
    follower), run a 100 Hz task on the sim clock, ack."""
    from drivers.mocap.zenoh_backend import ZenohMocap
    from drivers.simclock import SimClockFollower
    from drivers.vehicle.mavlink_link import MavlinkLink
    from drivers.zenoh_session import open_session

    session = open_session("peer", connect=[endpoint])

    async def run() -> None:
        fol = SimClockFollower(session)
        await fol.start()
        await fol.wait_started(timeout=30.0)
        got = {"mav": 0}
        link = MavlinkLink(
            f"udpin:127.0.0.1:{mav_port}",
            lambda m, t: got.__setitem__("mav", got["mav"] + 1),
            fol.now,
            lockstep=fol,
        )
        await link.open()
        mocap = ZenohMocap(["hex", "target"], session=session, clock=fol)
        await mocap.connect()
        k = 0
        while True:
            k += 1
            await fol.sleep_until(0.01 * k)

    try:
        asyncio.run(run())
    finally:
        session.close()  # type: ignore[no-untyped-call]


def bench_world(seconds: float, follower: bool, max_gap_s: float = 0.020) -> dict[str, float]:
    from drivers.zenoh_session import free_tcp_endpoint
    from sim.scenario import ClockConfig, WorldConfig
    from sim.world import World

    ep = free_tcp_endpoint()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        mav_port = s.getsockname()[1]
    cfg = WorldConfig(
        clock=ClockConfig(lockstep=True, wait_for_follower=follower, max_gap_s=max_gap_s),
        mav_port=0,
        mav_peer=("127.0.0.1", mav_port),
        zenoh_listen=(ep,),
    )
    child = None
    if follower:
        child = subprocess.Popen([sys.executable, __file__, "--follower", ep, str(mav_port)])
    out: dict[str, float] = {}
    try:
        with World(cfg) as w:
            w.step()  # in lockstep with a follower: waits here for the first ack
            w.run_for(0.5)  # the follower opens its channels
            assert w.clock is not None
            h0, wait0 = w.clock.handshakes, w.clock.waited_s
            t0 = time.perf_counter()
            w.run_for(seconds)
            wall = time.perf_counter() - t0
            out["world_lockstep_rtf"] = seconds / wall
            out["world_step_us"] = wall / (seconds * 1000) * 1e6
            out["clock_wait_s"] = w.clock.waited_s - wait0
            out["handshakes_per_sim_s"] = (w.clock.handshakes - h0) / seconds
            out["parts"] = float(sum(w.parts.values()))
    finally:
        if child is not None:
            child.terminate()
            child.wait(timeout=10)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="sim seconds per measurement")
    ap.add_argument("--no-follower", action="store_true")
    ap.add_argument(
        "--max-gap",
        type=float,
        default=0.020,
        help="lockstep: longest free run between hand-overs [s] (default 0.020)",
    )
    ap.add_argument("--follower", nargs=2, metavar=("ENDPOINT", "PORT"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.follower:
        _follower(a.follower[0], int(a.follower[1]))
        return 0
    r = bench_fdm(a.seconds)
    print(
        f"FDM (JSBSim, 1 kHz): {r['fdm_steps_per_s']:,.0f} steps/s "
        f"= {r['fdm_steps_per_s'] / 1000:.1f}× real time (goal ≥ 20×)"
    )
    print(f"  with state() every step: {r['fdm_steps_per_s_with_state']:,.0f} steps/s")
    print(f"  + arm masses/recoil at 250 Hz: {r['fdm_steps_per_s_with_arm_250Hz']:,.0f} steps/s")
    free = bench_world(a.seconds, follower=False)
    print(
        f"world, lockstep, no follower: {free['world_lockstep_rtf']:.2f}× real time "
        f"({free['world_step_us']:.0f} µs per 1 ms step)"
    )
    if not a.no_follower:
        fw = bench_world(a.seconds, follower=True, max_gap_s=a.max_gap)
        print(
            f"world, lockstep (causal: mocap + MAVLink gated), follower process (100 Hz task): "
            f"{fw['world_lockstep_rtf']:.2f}× real time (goal ≥ 3×), "
            f"{fw['handshakes_per_sim_s']:.0f} hand-overs per sim second, "
            f"waited {fw['clock_wait_s']:.2f} s for acks"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
