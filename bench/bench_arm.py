"""Arm cycle rate: one sync write (7 goal velocities) + one sync read (8 × 10 bytes) per cycle.

Runs the bridge's DYNAMIXEL backend against the simulated chain on a pty (the chain at 1 kHz
physics in a child process, as the SITL world would be, or with ``--same-process`` in a thread
sharing the GIL), back to back and paced at 500 Hz, and prints cycles/s and latency percentiles.
Optionally the CAN backend on a virtual bus (in-process only). Goal: ≥ 500 Hz on the pty.

    python bench/bench_arm.py [--seconds 3] [--same-process] [--can]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import statistics
import time
import uuid

import numpy as np

from drivers.arm.base import Arm
from drivers.registry import create
from sim.servos import ServoChain, ServoChainThread
from sim.servos.can_actuators import CanActuatorThread


async def measure(arm: Arm, seconds: float, period_s: float = 0.0) -> dict[str, float]:
    await arm.connect()
    try:
        dq = np.full(7, 0.05)
        for _ in range(20):
            await arm.cycle(dq)
        lat: list[float] = []
        t0 = time.perf_counter()
        t_next = t0
        while time.perf_counter() - t0 < seconds:
            a = time.perf_counter()
            await arm.cycle(dq)
            lat.append(time.perf_counter() - a)
            dq = -dq if len(lat) % 200 == 0 else dq
            if period_s:
                t_next += period_s
                await asyncio.sleep(max(0.0, t_next - time.perf_counter()))
        wall = time.perf_counter() - t0
    finally:
        await arm.close()
    lat.sort()
    return {
        "cycles": len(lat),
        "hz": len(lat) / wall,
        "p50_ms": 1e3 * statistics.median(lat),
        "p99_ms": 1e3 * lat[int(0.99 * len(lat))],
        "max_ms": 1e3 * lat[-1],
        "errors": float(arm.errors),
    }


def show(name: str, r: dict[str, float]) -> None:
    print(
        f"{name:38s} {r['hz']:8.0f} cycles/s   p50 {r['p50_ms']:.3f} ms   "
        f"p99 {r['p99_ms']:.3f} ms   max {r['max_ms']:.2f} ms   "
        f"({int(r['cycles'])} cycles, {int(r['errors'])} errors)"
    )


def _chain_process(conn: object, stop: object) -> None:
    with ServoChainThread(ServoChain()) as r:
        conn.send(r.port)  # type: ignore[attr-defined]
        stop.wait()  # type: ignore[attr-defined]
        c = r.chain
        conn.send((c.rx_packets, c.rx_errors, c.tx_dropped))  # type: ignore[attr-defined]


def bench_dynamixel(port: str, seconds: float) -> None:
    show(
        "dynamixel/pty, back to back",
        asyncio.run(measure(create("arm", "dynamixel", port=port), seconds)),
    )
    show(
        "dynamixel/pty, paced at 500 Hz",
        asyncio.run(measure(create("arm", "dynamixel", port=port), seconds, 0.002)),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--can", action="store_true", help="also the CAN backend (virtual bus)")
    ap.add_argument("--same-process", action="store_true", help="chain in a thread, not a process")
    args = ap.parse_args()
    if args.same_process:
        with ServoChainThread(ServoChain()) as r:
            print("chain in a thread of this process")
            bench_dynamixel(r.port, args.seconds)
            stats = (r.chain.rx_packets, r.chain.rx_errors, r.chain.tx_dropped)
    else:
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        stop = ctx.Event()
        proc = ctx.Process(target=_chain_process, args=(child, stop), daemon=True)
        proc.start()
        try:
            port = parent.recv()
            print(f"chain in child process {proc.pid} on {port}")
            bench_dynamixel(port, args.seconds)
            stop.set()
            stats = parent.recv()
        finally:
            proc.join(5)
            if proc.is_alive():
                proc.terminate()
    print(f"  chain: {stats[0]} packets in, {stats[1]} bad frames, {stats[2]} replies dropped")
    if args.can:
        ch = f"bench-{uuid.uuid4().hex}"
        with CanActuatorThread(ch):
            arm = create("arm", "can", channel=ch, interface="virtual")
            show("can/virtual, back to back", asyncio.run(measure(arm, args.seconds)))


if __name__ == "__main__":
    main()
