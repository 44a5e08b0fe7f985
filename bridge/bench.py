"""``aerograsp bench``: per-call cost of one full control cycle of the pure core.

One cycle, as the service runs it at 100 Hz: vehicle estimator (IMU predictions since the last
cycle, one delayed mocap pose, the state brought to 'now'), target estimator (one pose, predicted
to 'now'), the Ω path generator (eqs. 10–15), the outer loop (eqs. 16–21), the inner loop
(eqs. 22–25; on the flight controller in flight, benchmarked here because the SITL runs it) and
the arm (CoM offset r_OC for the outer loop, eq. (27) IK). Inputs are precomputed (a vehicle
hovering on a slow circle next to a target driving a line) so that only the core is timed.

Prints median / p99 / mean per stage and for the whole cycle (wall clock, and the cycle again on
this thread's CPU clock, which leaves out the time the process sat preempted on a loaded machine),
the share of one CPU core that the cycle takes at the control rate (mean cycle time × rate; also
from process CPU time), and the goal (median ≤ 200 µs, p99 ≤ 2 ms, p99 quoted over ≥ 10 000
cycles) with whether it is met. Cycles run back to back, so caches stay warmer than at a paced
100 Hz. ``--json`` prints one JSON object instead. Stages whose module is not available are
skipped and listed under ``missing``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from bridge.core import frames as fr
from bridge.core.estimator import VehicleEstimator
from bridge.core.params import G0
from bridge.core.target_estimator import TargetEstimator
from bridge.types import ImuSample, Stamp

STAGES = ("estimator", "target_estimator", "pathgen", "outer_loop", "inner_loop", "arm")
# The goal one cycle is held to (2 cores shared with the rest of the service) and the sample size
# its p99 is quoted over.
GOAL_MEDIAN_US = 200.0
GOAL_P99_US = 2000.0
MIN_CYCLES_FOR_P99 = 10_000


def _parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="aerograsp bench", description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=10_000, help="timed cycles (default 10000)")
    ap.add_argument("--warmup", type=int, default=200, help="untimed cycles first (default 200)")
    ap.add_argument("--rate", type=float, default=100.0, help="control rate [Hz] (default 100)")
    ap.add_argument(
        "--imu-per-cycle",
        type=int,
        default=2,
        help="IMU samples fused per cycle (0 = mocap-only estimator; default 2)",
    )
    ap.add_argument(
        "--mocap-delay-ms",
        type=float,
        default=10.0,
        help="age of the mocap pose when it is fused [ms] (default 10)",
    )
    ap.add_argument(
        "--inner",
        choices=("paper", "px4"),
        default="paper",
        help="inner loop: eqs. (22)-(25) or the stock-PX4 model (default paper)",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    if a.cycles < 1 or a.warmup < 0 or not (a.rate > 0) or a.imu_per_cycle < 0:
        ap.error("need --cycles >= 1, --warmup >= 0, --rate > 0, --imu-per-cycle >= 0")
    return a


class _Scenario:
    """Precomputed inputs for ``n`` cycles: vehicle on a 2 m circle at 0.3 m/s, 1.2 m above a
    target that drives a straight line at 0.3 m/s; mocap and IMU noise as in the estimator tests."""

    def __init__(self, n: int, rate: float, imu_per_cycle: int, delay_s: float) -> None:
        rng = np.random.default_rng(7)
        self.dt = 1.0 / rate
        self.n = n
        self.delay = delay_s
        self.k = imu_per_cycle
        t = np.arange(n) * self.dt
        w = 0.15
        self.t = t
        self.p_b = np.stack([2 * np.cos(w * t), 2 * np.sin(w * t), np.full(n, -1.6)], axis=1)
        self.p_b += rng.normal(0, 5e-4, self.p_b.shape)
        self.q_b = np.array([fr.quat_from_euler_zyx(0.02, -0.01, 0.1 * ti) for ti in t])
        self.p_t = np.stack([0.3 * t, np.zeros(n), np.full(n, -0.4)], axis=1)
        self.p_t += rng.normal(0, 5e-4, self.p_t.shape)
        self.q_t = np.array(
            [fr.quat_from_euler_zyx(0.0, 0.0, 0.0 + 1e-3 * rng.normal()) for _ in t]
        )
        m = max(imu_per_cycle, 1)
        acc = np.array([0.0, 0.0, -G0]) + rng.normal(0, 0.05, (n, m, 3))
        gyro = np.array([0.0, 0.0, 0.1]) + rng.normal(0, 0.003, (n, m, 3))
        self.imu = [
            [
                ImuSample(
                    Stamp(
                        t[i] - self.dt + (j + 1) * self.dt / m,
                        t[i] - self.dt + (j + 1) * self.dt / m,
                    ),
                    acc[i, j],
                    gyro[i, j],
                )
                for j in range(imu_per_cycle)
            ]
            for i in range(n)
        ]


def _load_optional(name: str) -> Any | None:
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def _make_pathgen(
    missing: list[str], dt: float
) -> Callable[[Any, Any, Any], tuple[Any, float]] | None:
    """``(vehicle_state, target_state, R_IB) -> (p_bd_I, psi_d)`` over ``PathGenerator``, with the
    service's default Ω and yaw limits (``bridge.app.config``)."""
    mod = _load_optional("bridge.core.pathgen")
    if mod is None or not hasattr(mod, "PathGenerator"):
        missing.append("pathgen")
        return None
    from bridge.app.config import ControlConfig, SafeSpaceConfig
    from bridge.app.control_stack import path_generator_params

    c = SafeSpaceConfig()
    space = mod.SafeSpace(
        c.l_min_m, c.l_max_m, math.radians(c.beta_min_deg), math.radians(c.beta_max_deg)
    )
    gen = mod.PathGenerator(space, path_generator_params(ControlConfig()))

    def step(xv: Any, xt: Any, R_IB: Any) -> tuple[Any, float]:
        psi = fr.euler_zyx(R_IB)[2]
        sp = gen.update(xv.p_I, xt.p_I, fr.quat_to_rot(xt.q_IT), psi, dt)
        return sp.p_bd_I, float(sp.psi_d)

    return step


def run(args: argparse.Namespace) -> dict[str, Any]:
    missing: list[str] = []
    kernels = _load_optional("bridge.core.kernels")
    if kernels is not None:
        kernels.warm_up()  # compile (or load) the optional kernels outside the timed cycles
    n_total = args.warmup + args.cycles
    sc = _Scenario(n_total + 1, args.rate, args.imu_per_cycle, args.mocap_delay_ms * 1e-3)
    est = VehicleEstimator()
    tgt = TargetEstimator()
    # Seed both estimators one cycle before the loop so every timed call is a steady-state call.
    for s in sc.imu[0]:
        est.predict(s)
    est.update_pose(sc.p_b[0], sc.q_b[0], sc.t[0])
    tgt.update_pose(sc.p_t[0], sc.q_t[0], sc.t[0])

    pathgen = _make_pathgen(missing, sc.dt)

    pc_mod = _load_optional("bridge.core.position_control")
    ac_mod = _load_optional("bridge.core.attitude_control")
    am_mod = _load_optional("bridge.core.arm_model")
    ik_mod = _load_optional("bridge.core.arm_ik")
    outer = None
    if pc_mod is not None:
        from bridge.app.config import ControlConfig
        from bridge.app.control_stack import position_control_params

        outer = pc_mod.PositionController(position_control_params(ControlConfig()))
    if outer is None:
        missing.append("outer_loop")
    inner: Any = None
    if ac_mod is not None:
        inner = (
            ac_mod.GeometricAttitudeController()
            if args.inner == "paper"
            else ac_mod.Px4AttitudeController()
        )
    else:
        missing.append("inner_loop")
    arm = ik = None
    if am_mod is not None and ik_mod is not None:
        arm = am_mod.ArmModel.load()
        ik = ik_mod.ArmIk(arm)
        q_arm = arm.clip_to_limits(np.array([0.0, 0.6, 0.0, 1.2, 0.0, 0.6, 0.0]))
    else:
        missing.append("arm")
        q_arm = np.zeros(7)
    mass = 3.0 + (arm.arm_mass_kg if arm is not None else 1.5)

    # One trial call per stage: a stage whose API moved under us is reported, not benchmarked.
    errors: dict[str, str] = {}
    xv0, xt0 = est.state_at(sc.t[0]), tgt.state_at(sc.t[0])
    R0 = fr.quat_to_rot(xv0.q_IB)

    def probe(name: str, fn: Callable[[], object]) -> bool:
        try:
            fn()
            return True
        except (TypeError, AttributeError, ValueError, KeyError, IndexError) as e:
            errors[name] = f"{type(e).__name__}: {e}"
            return False

    if pathgen is not None:
        pg = pathgen
        if not probe("pathgen", lambda: pg(xv0, xt0, R0)):
            pathgen = None
    if outer is not None and pc_mod is not None:
        oc, pcm = outer, pc_mod
        if probe(
            "outer_loop",
            lambda: oc.update(
                pcm.PositionControlInput(
                    p_b_I=xv0.p_I,
                    v_b_I=xv0.v_I,
                    R_IB=R0,
                    omega_B=xv0.omega_B,
                    p_bd_I=xt0.p_I + np.array([0.0, 0.0, -0.6]),
                    psi_d=0.0,
                    m=mass,
                ),
                sc.dt,
            ),
        ):
            oc.reset()
        else:
            outer = None
    if inner is not None:
        ic = inner
        if probe("inner_loop", lambda: ic.update(R0, R0, xv0.omega_B, sc.dt, np.zeros(3), 40.0)):
            ic.reset()
        else:
            inner = None
    if arm is not None and ik is not None:
        am, ikm = arm, ik
        if not probe("arm", lambda: (am.com_offset(q_arm), ikm.solve(q_arm, np.zeros(6)))):
            arm = ik = None

    ns = {k: np.zeros(args.cycles, dtype=np.int64) for k in STAGES}
    total = np.zeros(args.cycles, dtype=np.int64)
    total_cpu = np.zeros(args.cycles, dtype=np.int64)
    clock = time.perf_counter_ns
    # This thread's CPU time per cycle: what the cycle costs without the time it spent preempted
    # (wall-clock p99 on a loaded machine mostly measures the scheduler).
    cpu_clock = time.thread_time_ns
    r_oc = np.zeros(3)
    F_d = mass * G0
    R_d = np.eye(3)
    V_d = np.array([0.05, 0.0, 0.02, 0.0, 0.0, 0.0])
    cpu0 = 0.0
    for i in range(1, n_total + 1):
        timed = i > args.warmup
        if i == args.warmup + 1:
            cpu0 = time.process_time()
        t_now = sc.t[i]
        u0 = cpu_clock()
        c0 = clock()
        # 1. vehicle estimator: IMU since the last cycle, the pose captured `delay` ago, now.
        for s in sc.imu[i]:
            est.predict(s)
        t_cap = t_now - sc.delay
        est.update_pose(sc.p_b[i], sc.q_b[i], t_cap)
        xv = est.state_at(t_now)
        c1 = clock()
        # 2. target estimator
        tgt.update_pose(sc.p_t[i], sc.q_t[i], t_cap)
        xt = tgt.state_at(t_now)
        c2 = clock()
        # 3. Ω path generator (eqs. 10-15 and ψ_d)
        R_IB = fr.quat_to_rot(xv.q_IB)
        if pathgen is not None:
            p_bd, psi_d = pathgen(xv, xt, R_IB)
        else:
            p_bd, psi_d = xt.p_I + np.array([0.0, 0.0, -0.6]), 0.0
        c3 = clock()
        # 4. outer loop
        if outer is not None and pc_mod is not None:
            out = outer.update(
                pc_mod.PositionControlInput(
                    p_b_I=xv.p_I,
                    v_b_I=xv.v_I,
                    R_IB=R_IB,
                    omega_B=xv.omega_B,
                    p_bd_I=p_bd,
                    psi_d=psi_d,
                    m=mass,
                    r_oc_B=r_oc,
                    v_t_I=xt.v_I,
                ),
                sc.dt,
            )
            R_d, F_d = out.R_d, out.F_d
        c4 = clock()
        # 5. inner loop
        if inner is not None:
            inner.update(R_IB, R_d, xv.omega_B, sc.dt, r_oc, F_d)
        c5 = clock()
        # 6. arm: CoM offset for the next outer-loop call, and the IK step
        if arm is not None and ik is not None:
            r_oc = arm.com_offset(q_arm)
            res = ik.solve(q_arm, V_d)
            q_arm = arm.clip_to_limits(q_arm + res.dq * sc.dt)
            if not arm.within_limits(q_arm, 0.3):
                V_d = -V_d  # sweep back and forth inside the workspace
        c6 = clock()
        u1 = cpu_clock()
        if timed:
            j = i - args.warmup - 1
            ns["estimator"][j] = c1 - c0
            ns["target_estimator"][j] = c2 - c1
            ns["pathgen"][j] = c3 - c2
            ns["outer_loop"][j] = c4 - c3
            ns["inner_loop"][j] = c5 - c4
            ns["arm"][j] = c6 - c5
            total[j] = c6 - c0
            total_cpu[j] = u1 - u0
    cpu = time.process_time() - cpu0

    def stats(a: np.ndarray) -> dict[str, float]:
        us = a.astype(float) / 1e3
        return {
            "median_us": float(np.median(us)),
            "p99_us": float(np.percentile(us, 99)),
            "mean_us": float(us.mean()),
            "max_us": float(us.max()),
        }

    tot = stats(total)
    tot_cpu = stats(total_cpu)
    period_us = 1e6 / args.rate
    try:
        n_cpu = len(os.sched_getaffinity(0))
    except AttributeError:  # not on every platform
        n_cpu = os.cpu_count() or 0
    return {
        "cycles": args.cycles,
        "rate_hz": args.rate,
        "imu_per_cycle": args.imu_per_cycle,
        "mocap_delay_ms": args.mocap_delay_ms,
        "inner": args.inner,
        "stages": {k: stats(ns[k]) for k in STAGES if k not in missing and k not in errors},
        "total": tot,
        # Same cycles on this thread's CPU clock (µs): preemption by other processes excluded.
        "total_cpu": tot_cpu,
        "goal": {
            "median_us": GOAL_MEDIAN_US,
            "p99_us": GOAL_P99_US,
            "median_met": tot["median_us"] <= GOAL_MEDIAN_US,
            "p99_met": tot["p99_us"] <= GOAL_P99_US,
            # a p99 from fewer cycles than this is not the figure the goal is quoted over
            "enough_cycles": args.cycles >= MIN_CYCLES_FOR_P99,
        },
        "cpu_share_one_core": tot["mean_us"] / period_us,
        "cpu_share_one_core_p99": tot["p99_us"] / period_us,
        "cpu_share_process_time": (cpu / args.cycles) * 1e6 / period_us,
        "missing": missing,
        "jit_kernels": bool(kernels is not None and kernels.ENABLED),
        "errors": errors,  # stage → why its trial call failed (API mismatch)
        # Wall-clock p99 on a loaded machine measures the scheduler; process time does not.
        "loadavg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else -1.0,
        "cpus_available": n_cpu,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
    }


def _print_table(r: dict[str, Any]) -> None:
    print(
        f"aerograsp bench: {r['cycles']} cycles at {r['rate_hz']:g} Hz "
        f"(IMU {r['imu_per_cycle']}/cycle, mocap {r['mocap_delay_ms']:g} ms old, "
        f"inner loop {r['inner']}, compiled kernels "
        f"{'on' if r.get('jit_kernels') else 'off'})"
    )
    print(f"{'stage':<18}{'median µs':>11}{'p99 µs':>10}{'mean µs':>10}{'max µs':>10}")
    rows = [*r["stages"].items(), ("TOTAL", r["total"]), ("TOTAL (CPU time)", r["total_cpu"])]
    for name, s in rows:
        print(
            f"{name:<18}{s['median_us']:>11.1f}{s['p99_us']:>10.1f}{s['mean_us']:>10.1f}"
            f"{s['max_us']:>10.0f}"
        )
    print(
        f"CPU share of one core at {r['rate_hz']:g} Hz: {100 * r['cpu_share_one_core']:.1f} % "
        f"(p99 cycle: {100 * r['cpu_share_one_core_p99']:.1f} %, process time: "
        f"{100 * r['cpu_share_process_time']:.1f} %; load average {r['loadavg_1min']:.2f})"
    )
    g = r["goal"]
    print(
        f"goal: median <= {g['median_us']:g} µs ({'met' if g['median_met'] else 'NOT met'}), "
        f"p99 <= {g['p99_us']:g} µs ({'met' if g['p99_met'] else 'NOT met'})"
        + (
            ""
            if g["enough_cycles"]
            else f"; fewer than {MIN_CYCLES_FOR_P99} cycles: the p99 is not the goal's figure"
        )
    )
    if r["missing"]:
        print("not benchmarked (module not available): " + ", ".join(r["missing"]))
    for name, why in r["errors"].items():
        print(f"not benchmarked ({name}: trial call failed): {why}")


def main(argv: list[str] | None = None) -> int:
    args = _parse(sys.argv[1:] if argv is None else argv)
    r = run(args)
    if args.json:
        print(json.dumps(r, allow_nan=False))
    else:
        _print_table(r)
    return 0 if all(math.isfinite(r["total"][k]) for k in ("median_us", "p99_us")) else 1


if __name__ == "__main__":
    raise SystemExit(main())
