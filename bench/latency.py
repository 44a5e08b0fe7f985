"""End-to-end latency: a mocap frame's arrival at the bridge → the setpoint computed from it on the wire.

    python bench/latency.py                        # lockstep world, 20 s of flight
    python bench/latency.py --realtime --seconds 30
    python bench/latency.py --json
    python bench/latency.py --set vehicle.cycle_on_mocap=true   # the event-driven vehicle loop

One SITL world (``aerograsp world``, a child process) and the bridge as ``aerograsp sim`` runs it
(this process, same service and drivers). Probes wrap, on the built service only, the points a
sample passes (nothing in the service changes):

* **arrival**: the mocap driver's Zenoh subscriber callback (Zenoh's thread, before the event
  loop), wall clock (``time.perf_counter``);
* **fused**: the vehicle estimator's ``update_rigid_body`` on the event loop;
* **cycle**: the start of the vehicle loop's body (``Service._vehicle_body``);
* **on the wire**: the return of ``send_attitude_target`` (its non-blocking ``sendto`` has then
  handed the SET_ATTITUDE_TARGET datagram to the kernel).

For every setpoint sent, the freshest vehicle pose fused before it is the one it was computed
from; its latencies are (wall clock) arrival → wire, split into arrival → fused, fused → cycle
start (the wait for the 100 Hz timer) and cycle start → wire (the cycle itself), and (bridge
clock: the sim clock in lockstep, the NUC's monotonic clock in real time) capture → wire, from the
pose's ``stamp.t_local``. In the same run, two bare transports are timed on loopback beside it: a
Zenoh put → subscriber callback between two sessions configured as the bridge's (peer, explicit
TCP endpoints, 56-byte payloads at 240 Hz), and a UDP ``sendto`` → ``recv`` (100 Hz). Medians and
p99 [ms] are printed with the load average. Numbers are printed, not asserted.

Run from the repository root (``bench/`` is not installed).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import socket
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bridge.app import sim_demo
from bridge.app.sim_demo import WorldProcess, sitl_config, world_args

_NS = 1e-6  # ns → ms


def _stats(ms: list[float]) -> dict[str, float]:
    if not ms:
        return {"n": 0, "median_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan}
    a = np.asarray(ms, dtype=float)
    return {
        "n": len(ms),
        "median_ms": float(np.median(a)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


class Probe:
    """Wall-clock and bridge-clock marks along the mocap → setpoint path of one service."""

    def __init__(self) -> None:
        self.arrival_ns: dict[bytes, int] = {}
        self.lock = threading.Lock()
        # freshest fused vehicle pose: (arrival ns, fused ns, capture t_local [s])
        self.fresh: tuple[int, int, float] | None = None
        self.cycle_ns = 0
        self.rows: list[tuple[float, float, float, float, float]] = []
        self.svc: Any = None

    def attach(self, svc: Any) -> None:
        self.svc = svc
        mocap, est, vehicle = svc.mocap, svc.est, svc.vehicle
        veh_name = svc.cfg.mocap.vehicle_body
        make_cb = mocap._callback
        arrivals = self.arrival_ns

        def callback(name: str) -> Any:
            cb = make_cb(name)
            if name != veh_name:
                return cb

            def timed(sample: Any) -> None:
                t = time.perf_counter_ns()
                with self.lock:
                    arrivals[sample.payload.to_bytes()] = t
                cb(sample)

            return timed

        mocap._callback = callback
        ingest = mocap._ingest
        by_stamp: dict[float, int] = {}

        def ingest_timed(name: str, raw: bytes, t_arrival: float, *parsed: Any) -> None:
            with self.lock:
                t_ns = arrivals.pop(raw, None)
                if len(arrivals) > 1000:  # never taken in (rejected before _ingest)
                    arrivals.clear()
            ingest(name, raw, t_arrival, *parsed)
            p = mocap.latest(name)
            if t_ns is not None and p is not None and name == veh_name:
                by_stamp[p.stamp.t_local] = t_ns
                if len(by_stamp) > 1000:
                    by_stamp.pop(next(iter(by_stamp)))

        mocap._ingest = ingest_timed
        update = est.update_rigid_body

        def update_timed(pose: Any) -> Any:
            res = update(pose)
            t_arr = by_stamp.pop(pose.stamp.t_local, None)
            if res and t_arr is not None:
                self.fresh = (t_arr, time.perf_counter_ns(), pose.stamp.t_local)
            return res

        est.update_rigid_body = update_timed
        body = svc._vehicle_body

        async def body_timed(t: float) -> None:
            self.cycle_ns = time.perf_counter_ns()
            await body(t)

        svc._vehicle_body = body_timed
        send = vehicle.send_attitude_target

        def send_timed(*a: Any, **k: Any) -> None:
            send(*a, **k)
            t_wire = time.perf_counter_ns()
            f = self.fresh
            if f is None:
                return
            t_arr, t_fused, t_cap = f
            self.rows.append(
                (
                    (t_wire - t_arr) * _NS,
                    (t_fused - t_arr) * _NS,
                    (self.cycle_ns - t_fused) * _NS,
                    (t_wire - self.cycle_ns) * _NS,
                    (svc.clock.now() - t_cap) * 1e3,
                )
            )

        vehicle.send_attitude_target = send_timed

    def table(self) -> dict[str, dict[str, float]]:
        cols = list(zip(*self.rows, strict=True)) if self.rows else [[]] * 5
        names = (
            "arrival_to_wire",
            "arrival_to_fused",
            "fused_to_cycle",
            "cycle_to_wire",
            "capture_to_wire",
        )
        out = {n: _stats(list(c)) for n, c in zip(names, cols, strict=True)}
        out["arrival_to_wire"]["distinct_poses"] = len({r[0] - r[1] for r in self.rows})
        return out


class BareTransports:
    """Zenoh put → callback and UDP sendto → recv on loopback, in threads beside the flight."""

    def __init__(self) -> None:
        self.zenoh_ms: list[float] = []
        self.udp_ms: list[float] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def start(self) -> None:
        from drivers.zenoh_session import open_session

        port = sim_demo._free_port(socket.SOCK_STREAM)
        ep = f"tcp/127.0.0.1:{port}"
        self._pub_s = open_session("peer", listen=[ep])
        self._sub_s = open_session("peer", connect=[ep])

        def on_sample(sample: Any) -> None:
            t = time.perf_counter_ns()
            (t0,) = struct.unpack_from("<q", sample.payload.to_bytes())
            self.zenoh_ms.append((t - t0) * _NS)

        self._sub = self._sub_s.declare_subscriber("bench/latency/hop", on_sample)
        self._pub = self._pub_s.declare_publisher("bench/latency/hop")
        time.sleep(0.5)  # sessions connected
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(0.2)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        dst = rx.getsockname()

        def zenoh_loop() -> None:
            pad = bytes(48)  # 56-byte samples, as the mocap's
            t_next = time.monotonic()
            while not self._stop.is_set():
                self._pub.put(struct.pack("<q", time.perf_counter_ns()) + pad)
                t_next += 1 / 240
                time.sleep(max(0.0, t_next - time.monotonic()))

        def udp_tx() -> None:
            t_next = time.monotonic()
            while not self._stop.is_set():
                tx.sendto(struct.pack("<q", time.perf_counter_ns()) + bytes(45), dst)
                t_next += 1 / 100
                time.sleep(max(0.0, t_next - time.monotonic()))

        def udp_rx() -> None:
            while not self._stop.is_set():
                try:
                    b = rx.recv(256)
                except TimeoutError:
                    continue
                t = time.perf_counter_ns()
                self.udp_ms.append((t - struct.unpack_from("<q", b)[0]) * _NS)

        self._socks = (rx, tx)
        for fn in (zenoh_loop, udp_tx, udp_rx):
            th = threading.Thread(target=fn, daemon=True, name=f"bare-{fn.__name__}")
            th.start()
            self._threads.append(th)

    def stop(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        self._sub.undeclare()
        self._pub.undeclare()
        self._pub_s.close()
        self._sub_s.close()
        for s in self._socks:
            s.close()


def run(a: argparse.Namespace) -> dict[str, Any]:
    probe = Probe()
    orig_build = sim_demo.build_service

    def build(*args: Any, **kw: Any) -> Any:
        svc, log = orig_build(*args, **kw)
        probe.attach(svc)
        return svc, log

    sim_demo.build_service = build  # fly() looks it up at call time
    bare = BareTransports()
    out_dir = Path(tempfile.mkdtemp(prefix="latency_"))
    peer = sim_demo._free_port(socket.SOCK_DGRAM)
    zep = f"tcp/127.0.0.1:{sim_demo._free_port(socket.SOCK_STREAM)}"
    extra = [] if a.realtime else ["--lockstep"]
    args = world_args("px4-com", "line", a.seed, 0.3, peer, zep, extra)
    load0 = os.getloadavg()
    with WorldProcess(args) as world:
        cfg = sitl_config(world.endpoints, out_dir, sim_demo.parse_overrides(a.set))
        bare.start()
        t0 = time.monotonic()
        try:
            outcome, _ = asyncio.run(
                sim_demo.fly(
                    cfg,
                    world.endpoints,
                    out_dir,
                    {"run_kind": "latency-bench", "seed": a.seed},
                    max_duration_s=a.seconds,
                    progress=False,
                )
            )
        finally:
            bare.stop()
        wall = time.monotonic() - t0
    load1 = os.getloadavg()
    return {
        "clock": "realtime" if a.realtime else "lockstep",
        "seconds_bridge_clock": a.seconds,
        "wall_s": wall,
        "outcome": outcome,
        "setpoints": len(probe.rows),
        "latency": probe.table(),
        "bare": {
            "zenoh_put_to_callback": _stats(bare.zenoh_ms),
            "udp_send_to_recv": _stats(bare.udp_ms),
        },
        "vehicle_rate_hz": cfg.vehicle.setpoint_rate_hz,
        "cycle_on_mocap": cfg.vehicle.cycle_on_mocap,
        "overrides": a.set,
        "loadavg_before": load0,
        "loadavg_after": load1,
        "out_dir": str(out_dir),
    }


def _print(r: dict[str, Any]) -> None:
    print(
        f"latency, {r['clock']} world, {r['seconds_bridge_clock']:g} s on the bridge clock "
        f"({r['wall_s']:.0f} s wall), {r['setpoints']} setpoints at "
        f"{r['vehicle_rate_hz']:g} Hz ({'on fused poses, the timer a floor' if r['cycle_on_mocap'] else 'timer'}), "
        f"outcome {r['outcome']}"
    )
    print(f"{'path':<34}{'n':>7}{'median ms':>11}{'p99 ms':>9}{'max ms':>9}")
    rows = [
        ("mocap arrival → wire (wall)", r["latency"]["arrival_to_wire"]),
        ("  arrival → fused", r["latency"]["arrival_to_fused"]),
        ("  fused → cycle start", r["latency"]["fused_to_cycle"]),
        ("  cycle start → wire", r["latency"]["cycle_to_wire"]),
        ("mocap capture → wire (bridge clk)", r["latency"]["capture_to_wire"]),
        ("bare Zenoh put → callback", r["bare"]["zenoh_put_to_callback"]),
        ("bare UDP sendto → recv", r["bare"]["udp_send_to_recv"]),
    ]
    for name, s in rows:
        print(f"{name:<34}{s['n']:>7}{s['median_ms']:>11.3f}{s['p99_ms']:>9.3f}{s['max_ms']:>9.2f}")
    lb, la = r["loadavg_before"], r["loadavg_after"]
    print(
        f"load average before {lb[0]:.2f} {lb[1]:.2f} {lb[2]:.2f}, after {la[0]:.2f} "
        f"{la[1]:.2f} {la[2]:.2f}; {os.cpu_count()} CPUs"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--seconds",
        type=float,
        default=20.0,
        help="flight length on the bridge's clock [s] (default 20)",
    )
    ap.add_argument("--realtime", action="store_true", help="world on the wall clock")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a bridge config value (TOML syntax), as `aerograsp sim --set`",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    r = run(a)
    if a.json:
        print(json.dumps(r))
    else:
        _print(r)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
