"""The whole grasp mission end to end in SITL, over the real transports.

``aerograsp world`` runs as a child process (JSBSim vehicle, PX4-like FC on MAVLink/UDP, the
Dynamixel chain on a pty, the OptiTrack emulator on Zenoh, the target robot; default noise,
latency and dropouts, seeded gusts); the bridge runs here through ``bridge.app.sim_demo.fly`` with
the drivers it uses on hardware, in lockstep on the world's clock as ``aerograsp sim`` runs it.
One seed per path (``line``, ``circle``, ``figure8``) at 0.3 m/s, a circle at 0.7 m/s (the
default carrier's top speed), and one real-time run; every assertion reads the run log.

Each run takes ~20–40 s of wall time (``slow``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

NORMAL_PATH = [
    "preflight",
    "arming",
    "takeoff",
    "approach",
    "track",
    "reach",
    "grasp",
    "pull_out",
    "retreat",
    "stow",
    "land",
    "done",
]
SAFE = {"abort_land", "blind_descent", "hold", "fc_control"}
# Vehicle position error ‖p_b − p_b,d‖ while tracking the moving target (TRACK, REACH, GRASP)
# [m]. Measured on this rig: mean 0.02–0.04, max 0.07–0.12 m; the bound leaves room for
# a loaded runner while staying well inside the capture geometry (Ω shell 0.10 m thick).
MAX_TRACK_ERR_M = 0.25
MEAN_TRACK_ERR_M = 0.10


# In lockstep (the default of ``aerograsp sim``, as in PX4 SITL) the world waits for the bridge,
# so the default thresholds hold on a loaded runner. In real time a shared 2-core runner stalls
# the world now and then: with the default 100 ms mocap staleness a real-time mission ended in
# blind_descent in 3 of 3 runs here (poses 102–109 ms old, mocap frames 100+ ms apart on the
# wire), so the real-time run widens them; the mocap-loss failsafe itself is tested in
# test_failsafe_sitl with a real outage.
REALTIME_RIG_OVERRIDES = {"failsafe": {"mocap_stale_s": 0.3, "arm_silent_s": 0.5}}


class WireGaps:
    """Largest gap between the vehicle's mocap samples as they arrive over Zenoh [s]."""

    def __init__(self, ep: dict[str, Any]) -> None:
        from drivers.mocap.payload import key_for
        from drivers.zenoh_session import open_session

        self.max_gap_s = 0.0
        self.n = 0
        self._last = float("nan")
        self._ses = open_session("peer", connect=ep["zenoh_listen"])
        self._sub = self._ses.declare_subscriber(key_for("hex"), self._on)

    def _on(self, _sample: Any) -> None:
        now = time.monotonic()
        if self.n:
            self.max_gap_s = max(self.max_gap_s, now - self._last)
        self._last = now
        self.n += 1

    def close(self) -> None:
        self._sub.undeclare()  # type: ignore[no-untyped-call]
        self._ses.close()  # type: ignore[no-untyped-call]


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _load_log(path: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(ticks, events) of a run log; events are told by their ``what``."""
    from bridge.app.telemetry import read_log

    ticks: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    for i, rec in enumerate(read_log(path)):
        if i == 0:
            continue  # header
        if "what" in rec:
            events.append(rec)
        elif rec.get("kind") == "tick":
            ticks.append(rec)
    return ticks, events


def _fly(
    tmp_path: Path, scenario: str, seed: int = 0, speed: float = 0.3, lockstep: bool = True
) -> dict[str, Any]:
    from bridge.app.sim_demo import WorldProcess, fly, run_signing, sitl_config, world_args

    peer = _free_port(socket.SOCK_DGRAM)
    zep = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
    w0 = time.monotonic()
    # signed with a fresh key, seeded gusts: as aerograsp sim runs
    with run_signing() as sg, contextlib.ExitStack() as stack:
        extra = ["--wind", *["--lockstep"] * lockstep, *sg.world_args]
        args = world_args("px4-com", scenario, seed, speed, peer, zep, extra)
        world = stack.enter_context(WorldProcess(args))
        assert world.endpoints["lockstep"] is lockstep
        assert world.endpoints["mavlink"]["signing"]
        over = None if lockstep else REALTIME_RIG_OVERRIDES
        cfg = sitl_config(world.endpoints, tmp_path, over, sg.bridge_key_file)
        assert cfg.vehicle.signing
        header = {"scenario": scenario, "profile": "px4-com", "seed": seed, "run": "e2e"}
        gaps = WireGaps(world.endpoints)
        try:
            outcome, log_path = asyncio.run(
                fly(cfg, world.endpoints, tmp_path, header, max_duration_s=90.0, progress=False)
            )
        finally:
            gaps.close()
    wall = time.monotonic() - w0
    world.wait_for_stop_line()
    ticks, events = _load_log(log_path)
    return {
        "outcome": outcome,
        "wall_s": wall,
        "ticks": ticks,
        "events": events,
        "cfg": cfg,
        "world": [ln for ln in world.lines if ln.startswith("world:")],
        "world_tail": list(world.lines[-12:]),
        "mocap_max_gap_s": gaps.max_gap_s,
        "world_counters": next(
            (
                json.loads(ln.split("counters ", 1)[1])
                for ln in world.lines
                if ln.startswith("world: counters ")
            ),
            {},
        ),
    }


def _describe(r: dict[str, Any]) -> str:
    tr = "\n".join(
        f"  {e['t']:6.2f} s {e['src']} → {e['dst']}: {e['reason']}"
        for e in r["events"]
        if e["what"] == "transition"
    )
    fs = [
        (e.get("failsafe", e.get("kind")), round(e["t"], 2))
        for e in r["events"]
        if e["what"] == "failsafe"
    ]
    loops: Any = next((e.get("loops") for e in r["events"] if e["what"] == "outcome"), {})
    return (
        f"outcome {r['outcome']!r} ({r['wall_s']:.1f} s)\n{tr}\nfailsafes {fs}\n"
        f"largest mocap gap on the wire {r['mocap_max_gap_s'] * 1e3:.0f} ms; loops {loops}\n"
        + "".join(r["world"])
        + "world's last lines:\n"
        + "".join(r["world_tail"])
    )


def _collapse_retries(phases: list[str]) -> list[str]:
    """reach → grasp → reach (a missed closing, retried) counts as one reach → grasp."""
    out: list[str] = []
    for p in phases:
        if p == "reach" and out[-2:] == ["reach", "grasp"]:
            out.pop()  # drop the missed grasp; the reach continues
            continue
        out.append(p)
    return out


def _check_grasp_run(
    r: dict[str, Any], window_slack_m: float = 0.0, speed_mps: float = 0.3
) -> dict[str, float]:
    why = _describe(r)
    assert r["outcome"] == "grasped", why
    events, ticks = r["events"], r["ticks"]
    trans = [e for e in events if e["what"] == "transition"]
    phases = [e["dst"] for e in trans]
    assert not SAFE & set(phases), why
    assert _collapse_retries(phases) == NORMAL_PATH, why
    assert trans[-1]["reason"] == "landed and disarmed"
    assert [e for e in events if e["what"] == "failsafe"] == [], why

    # the end effector at the grasp: the last closing (the one that held) started within the
    # capture tolerance, after the dwell inside it
    tol = r["cfg"].mission.capture_tolerance_m
    dwell = r["cfg"].mission.capture_dwell_s
    t_close = [e["t"] for e in trans if e["dst"] == "grasp"][-1]
    t_pull = next(e["t"] for e in trans if e["dst"] == "pull_out")
    at = [x for x in ticks if x["t"] <= t_close and "ee_err_m" in x]
    ee_at_grasp = float(at[-1]["ee_err_m"])
    assert ee_at_grasp < tol, why
    window = [float(x["ee_err_m"]) for x in at if x["t"] >= t_close - dwell + 0.06]
    assert window and max(window) < tol + window_slack_m, (window, why)
    # the world agrees: its grasp check (true joint angles, true pose) captured the cylinder
    attempts = [ln for ln in r["world"] if "grasp attempt" in ln]
    assert attempts and "in the gap" in attempts[-1] and "not in" not in attempts[-1], why
    radial_mm = float(re.search(r"radial ([\d.]+) mm", attempts[-1])[1])  # type: ignore[index]
    assert radial_mm < 1e3 * tol

    # vehicle tracking error while following the moving target
    trk = [x for x in ticks if x["phase"] in ("track", "reach", "grasp") and "p_bd_I" in x]
    assert len(trk) > 40, why
    e = np.array([np.subtract(x["p_b_I"], x["p_bd_I"]) for x in trk])
    en = np.linalg.norm(e, axis=1)
    assert np.all(np.isfinite(en))
    assert float(np.max(en)) < MAX_TRACK_ERR_M, (float(np.max(en)), why)
    assert float(np.mean(en)) < MEAN_TRACK_ERR_M, (float(np.mean(en)), why)
    # the target was moving at about the commanded speed while we tracked it (the seeded speed
    # profile cruises at 0.7–1.15 × it, capped at the carrier's top speed, and stops now and then)
    v_t = np.array([x["v_t_I"] for x in trk if "v_t_I" in x])
    v_med = float(np.median(np.linalg.norm(v_t[:, :2], axis=1)))
    assert 0.6 * speed_mps < v_med < 1.2 * speed_mps, v_med

    # landed with the payload: the last poses on the floor, gripper closed on the cylinder
    last = [x for x in ticks if "p_b_I" in x][-5:]
    assert all(-0.4 < x["p_b_I"][2] < -0.2 for x in last), last[-1]["p_b_I"]
    assert t_pull > t_close
    return {
        "ee_at_grasp_m": ee_at_grasp,
        "track_err_max_m": float(np.max(en)),
        "track_err_mean_m": float(np.mean(en)),
        "t_grasp_s": t_pull,
        "attempts": float(len(attempts)),
    }


@pytest.mark.slow
@pytest.mark.timeout(1500)  # a liveness bound: a lockstep run only slows on a loaded machine
@pytest.mark.parametrize("scenario", ["line", "circle", "figure8"])
def test_grasps_a_moving_target(tmp_path: Path, scenario: str) -> None:
    r = _fly(tmp_path, scenario)
    m = _check_grasp_run(r)
    print(
        f"{scenario}: {m}, wall {r['wall_s']:.1f} s, "
        f"largest mocap gap {r['mocap_max_gap_s'] * 1e3:.0f} ms; "
        f"FC link {r['world_counters'].get('mavlink')}"
    )
    # signed both ways: the FC took every frame of the bridge as signed, and refused none
    mav = r["world_counters"]["mavlink"]
    assert mav["signing"] == 1 and mav["rx_signed_ok"] > 1000, mav
    assert mav["rx_unsigned"] == mav["rx_bad_signature"] == mav["rx_replayed"] == 0, mav
    assert mav["rx_foreign"] == 0, mav
    assert r["cfg"].vehicle.signing
    # lockstep: the bridge's loops woke on time on the sim clock, however busy the rig (the
    # world hands over at each deadline); the arm loop's runs include bus transactions
    loops = next(e["loops"] for e in r["events"] if e["what"] == "outcome")
    for name in ("vehicle", "arm", "telemetry"):
        assert loops[name]["max_late_ms"] < 1.0 + 1e-6, loops  # the world's 1 ms step grid
        assert loops[name]["misses"] == 0, loops


@pytest.mark.slow
@pytest.mark.timeout(1500)  # a liveness bound: a lockstep run only slows on a loaded machine
def test_grasps_a_target_at_the_carriers_top_speed(tmp_path: Path) -> None:
    """A circle at 0.7 m/s, the TurtleBot2's top speed (the default carrier): the feed-forward of
    the turn and of the speed changes, the station in Ω and the arm's lag-free view together."""
    r = _fly(tmp_path, "circle", seed=0, speed=0.7)
    m = _check_grasp_run(r, speed_mps=0.7)
    print(f"circle at 0.7 m/s: {m}, wall {r['wall_s']:.1f} s")


@pytest.mark.slow
@pytest.mark.timeout(1500)  # a liveness bound: a lockstep run only slows on a loaded machine
def test_grasps_a_moving_target_in_real_time(tmp_path: Path) -> None:
    """The same mission with the world on the wall clock, as on hardware: nothing waits, so a
    starved machine is a real fault. The run grasps, or — only when the machine measurably
    starved the world or the bridge — ends in a named failsafe and a safe landing."""
    r = _fly(tmp_path, "line", seed=1, lockstep=False)
    if r["outcome"] == "grasped":
        # on the wall clock the logged tick and the arm loop's grasp detector sample the error
        # at different instants: the dwell window is read with a 2 mm slack
        m = _check_grasp_run(r, window_slack_m=0.002)
        print(f"real time: {m}, wall {r['wall_s']:.1f} s")
        return
    why = _describe(r)
    stop = next((ln for ln in r["world"] if ln.startswith("world: stopped at t = ")), "")
    rtf = re.search(r"real-time factor ([\d.]+)", stop)
    loops: Any = next((e.get("loops") for e in r["events"] if e["what"] == "outcome"), {})
    misses = sum(v.get("misses", 0) for v in loops.values())
    cycles = max(1, sum(v.get("cycles", 0) for v in loops.values()))
    starved = (
        (rtf is not None and float(rtf[1]) < 0.97)
        or r["mocap_max_gap_s"] > 0.05
        or misses > 0.02 * cycles
    )
    assert starved, "a real-time run failed on a machine that kept up:\n" + why
    trans = [e for e in r["events"] if e["what"] == "transition"]
    phases = [e["dst"] for e in trans]
    assert r["outcome"].startswith(("failsafe", "aborted")), why
    assert SAFE & set(phases) or "land" in phases, why  # it went to a safe phase …
    last = [x for x in r["ticks"] if "p_b_I" in x][-5:]
    assert all(-0.4 < x["p_b_I"][2] < -0.2 for x in last), why  # … and is on the ground
    print(f"real time, starved machine: {r['outcome']} (rtf {rtf[1] if rtf else '?'})")
