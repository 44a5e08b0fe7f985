"""Benchmark of the SITL world: FDM steps per second and the lockstep real-time factor.

    python bench/bench_world.py [--seconds 5] [--no-follower]

Goals: FDM ≥ 20× real time at 1 kHz (≥ 20 000 steps/s); whole world in lockstep ≥ 3× real
time. The lockstep run has a clock follower in a separate process (drivers.simclock, over Zenoh on
loopback) that runs a 100 Hz task on the sim clock, as the bridge would. Numbers are printed, not
asserted: this machine may be shared.
"""

from __future__ import annotations

import argparse
import asyncio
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


def _follower(endpoint: str) -> None:
    """Child process: follow the sim clock, run a 100 Hz task on it, ack."""
    from drivers.simclock import SimClockFollower
    from drivers.zenoh_session import open_session

    session = open_session("peer", connect=[endpoint])

    async def run() -> None:
        fol = SimClockFollower(session)
        await fol.start()
        await fol.wait_started(timeout=30.0)
        k = 0
        while True:
            k += 1
            await fol.sleep_until(0.01 * k)

    try:
        asyncio.run(run())
    finally:
        session.close()  # type: ignore[no-untyped-call]


def bench_world(seconds: float, follower: bool, lead_s: float = 0.010) -> dict[str, float]:
    from drivers.zenoh_session import free_tcp_endpoint
    from sim.scenario import ClockConfig, WorldConfig
    from sim.world import World

    ep = free_tcp_endpoint()
    cfg = WorldConfig(
        clock=ClockConfig(lockstep=True, wait_for_follower=follower, lead_s=lead_s),
        mav_port=0,
        mav_peer=("127.0.0.1", 9),
        zenoh_listen=(ep,),
    )
    child = None
    if follower:
        child = subprocess.Popen([sys.executable, __file__, "--follower", ep])
    out: dict[str, float] = {}
    try:
        with World(cfg) as w:
            w.step()  # in lockstep with a follower: waits here for the first ack
            t0 = time.perf_counter()
            w.run_for(seconds)
            wall = time.perf_counter() - t0
            out["world_lockstep_rtf"] = seconds / wall
            out["world_step_us"] = wall / (seconds * 1000) * 1e6
            assert w.clock is not None
            out["clock_wait_s"] = w.clock.waited_s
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
        "--lead",
        type=float,
        action="append",
        default=None,
        help="lockstep lead [s] (repeatable; default 0.010 and 0.020)",
    )
    ap.add_argument("--follower", metavar="ENDPOINT", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.follower:
        _follower(a.follower)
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
        for lead in a.lead or [0.010, 0.020]:
            fw = bench_world(a.seconds, follower=True, lead_s=lead)
            print(
                f"world, lockstep, lead {lead * 1e3:.0f} ms, follower process (100 Hz task): "
                f"{fw['world_lockstep_rtf']:.2f}× real time (goal ≥ 3×), "
                f"waited {fw['clock_wait_s']:.2f} s for acks"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
