"""Failsafes of the whole system in SITL, with faults injected into the world.

The world runs as its own process (``aerograsp world``); the bridge service runs here with the
same drivers it uses on hardware. Faults go to the world the way a lab sends them: a JSON command
on the Zenoh key ``aerograsp/sim/fault`` (sim.faults), published from a separate Zenoh session
when the mission reaches the phase under test. Each test asserts, from the run log, that the
mission ends in the safe state documented in ``bridge.app.failsafe`` / ``bridge.app.mission``.

The world runs in lockstep (the default of ``aerograsp sim``): the bridge's clock is the world's
sim time (``drivers.simclock.SimClockFollower``) and the world never runs more than 10 ms ahead of
the bridge's acknowledged work, so a busy runner slows a run down instead of making its streams
look stale. Every failsafe is therefore tested at its documented default threshold
(``bridge.app.failsafe``), and every time below (fault triggers, the instants faults were applied,
detection latencies) is sim time, on the one clock both processes share.

The first tests check the fault channel itself on an in-process world (fast); the SITL tests are
``slow`` (~20–35 s each on 2 cores; the silent-servo one ~85 s, see there).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import socket
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.arm.dynamixel import protocol as dxl
from drivers.mocap.payload import decode as decode_mocap
from drivers.mocap.payload import key_for
from drivers.zenoh_session import free_tcp_endpoint, open_session
from sim.faults import (
    FAULT_APPLIED_KEY,
    FAULT_KEY,
    Fault,
    FaultError,
    FaultInbox,
    parse_command,
    parse_scripted,
)
from sim.scenario import ClockConfig, WorldConfig
from sim.world import World

# ---------------------------------------------------------------------- the command format


def test_fault_commands_parse_and_reject() -> None:
    assert parse_command(b'{"fault": "mocap_off"}') == Fault("mocap_off")
    assert parse_command('{"fault": "servo_silent", "id": 4}') == Fault("servo_silent", 4)
    assert parse_command({"servo_silent": 4}) == Fault("servo_silent", 4)  # short form
    assert parse_command('{"fault": "battery_low", "remaining": 0.1}') == Fault("battery_low", 0.1)
    assert parse_command('{"fault": "SERVO_OK"}') == Fault("servo_ok")
    for bad in (
        b"\xff\xfe",
        b"mocap_off",
        b"[1]",
        b'{"fault": "explode"}',
        b'{"fault": "servo_silent"}',  # which one?
        b'{"fault": "servo_silent", "id": 4.5}',
        b'{"fault": "servo_silent", "id": true}',
        b'{"fault": "battery_low", "remaining": NaN}',
        b'{"fault": "battery_low", "remaining": 1.5}',
        b'{"fault": "mocap_off", "id": 3}',
        b'{"a": 1, "b": 2}',
    ):
        with pytest.raises(FaultError):
            parse_command(bad)
    assert parse_scripted("12.5:mocap_off") == (12.5, Fault("mocap_off"))
    assert parse_scripted("8:servo_silent=4") == (8.0, Fault("servo_silent", 4))
    assert parse_scripted("3:battery_low=0.1") == (3.0, Fault("battery_low", 0.1))
    for bad_s in ("mocap_off", "x:mocap_off", "-1:mocap_off", "inf:mocap_off", "1:nope", "1:"):
        with pytest.raises(FaultError):
            parse_scripted(bad_s)


def test_inbox_orders_scripted_and_takes_live_from_any_thread() -> None:
    rejected: list[str] = []
    box = FaultInbox(
        [(2.0, Fault("mocap_on")), (1.0, Fault("mocap_off"))], on_reject=rejected.append
    )
    threads = [
        threading.Thread(target=box.put_payload, args=(b'{"fault": "rc_override"}',))
        for _ in range(8)
    ]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    box.put_payload(b"garbage")
    assert box.rejected == 1 and len(rejected) == 1
    first = box.due(0.5)
    assert first == [Fault("rc_override")] * 8  # live ones at once, scripted ones not yet
    assert box.due(1.0) == [Fault("mocap_off")]
    assert box.due(5.0) == [Fault("mocap_on")]
    assert box.due(9.0) == []


# ---------------------------------------------------------------------- the channel, in process


def _world_cfg(peer_port: int) -> WorldConfig:
    return WorldConfig(
        clock=ClockConfig(lockstep=True, wait_for_follower=False),
        mav_port=0,
        mav_peer=("127.0.0.1", peer_port),
        natnet_port=None,
        zenoh_listen=(free_tcp_endpoint(),),
    )


def _step_until(w: World, cond: Callable[[], bool], max_s: float = 2.0) -> None:
    t_end = w.t + max_s
    while w.t < t_end:
        w.step()
        if cond():
            return
        time.sleep(0)  # let Zenoh's threads run
    raise AssertionError(f"condition not met within {max_s} s of sim time")


def _count_udp(sock: socket.socket) -> int:
    n = 0
    while True:
        try:
            sock.recvfrom(65535)
            n += 1
        except BlockingIOError:
            return n


@pytest.mark.timeout(1200)  # liveness bound (lockstep slows under load, never fails)
def test_fault_channel_over_zenoh_in_process() -> None:
    """Every fault arrives over a real Zenoh session, is applied at the next step, is announced
    on the applied key, and has the effect it documents on the device's own wire."""
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.setblocking(False)
    w = World(_world_cfg(peer.getsockname()[1]))
    w.start()
    applied: list[dict[str, Any]] = []
    mocap_rx: list[float] = []
    ses = None
    try:
        ep = w.endpoints()
        assert ep["fault_key"] == FAULT_KEY and ep["fault_applied_key"] == FAULT_APPLIED_KEY
        assert "servo_silent" in ep["faults"]
        ses = open_session("peer", connect=ep["zenoh_listen"])
        ses.declare_subscriber(
            FAULT_APPLIED_KEY, lambda s: applied.append(json.loads(bytes(s.payload.to_bytes())))
        )
        ses.declare_subscriber(key_for("hex"), lambda s: mocap_rx.append(time.monotonic()))
        time.sleep(0.3)  # the sessions meet

        def send(cmd: dict[str, Any]) -> None:
            n = len(w.faults_applied)
            ses.put(FAULT_KEY, json.dumps(cmd).encode())
            _step_until(w, lambda: len(w.faults_applied) > n)

        # mocap: frames stop while off, come back when on
        _step_until(w, lambda: len(mocap_rx) > 5)
        send({"fault": "mocap_off"})
        assert w.mocap_off
        time.sleep(0.1)
        n0 = len(mocap_rx)
        w.run_for(0.2)
        time.sleep(0.2)
        assert len(mocap_rx) == n0
        send({"fault": "mocap_on"})
        _step_until(w, lambda: len(mocap_rx) > n0 + 5)

        # FC link: the FC streams (HEARTBEAT…) to its peer; nothing while off, datagrams to it lost
        w.run_for(1.2)
        assert _count_udp(peer) > 0
        send({"fault": "fc_link_off"})
        _count_udp(peer)
        peer.sendto(b"\xfd\x09garbage-while-off", ("127.0.0.1", w.fc.port))
        rx0 = w.fc.link.rx_count
        w.run_for(1.2)
        assert _count_udp(peer) == 0
        assert w.fc.link.rx_count == rx0
        send({"fault": "fc_link_on"})
        w.run_for(1.2)
        assert _count_udp(peer) > 0

        # battery: below the FC's critical threshold, above its emergency one
        send({"fault": "battery_low"})
        rem = w.fc.battery.remaining
        assert w.fc.p("BAT_EMERGEN_THR") < rem < w.fc.p("BAT_CRIT_THR")
        w.run_for(0.1)
        assert w.fc.bat_level == 2  # the FC's own level logic saw it (disarmed: it only warns)

        # RC switch
        send({"fault": "rc_override"})
        w.run_for(0.05)
        assert w.fc.rc_active
        send({"fault": "rc_release"})
        w.run_for(0.05)
        assert not w.fc.rc_active

        # servo: id 4 stops answering on the pty, id 3 still answers
        fd = os.open(ep["arm_pty"], os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:

            def ping_reply(dxl_id: int) -> bytes:
                tx = dxl.ping(dxl_id)
                os.write(fd, tx)
                buf = b""
                for _ in range(40):
                    w.run_for(0.002)
                    with contextlib.suppress(BlockingIOError):
                        buf += os.read(fd, 4096)
                # a lockstep world closes each answer with its end-of-replies marker
                marker = dxl.end_marker(tx)
                assert buf.endswith(marker), buf
                return buf[: -len(marker)]

            assert ping_reply(4)
            send({"servo_silent": 4})
            assert w.muted_servos == {4}
            assert ping_reply(4) == b""
            assert ping_reply(3)
            send({"fault": "servo_ok"})
            assert ping_reply(4)
        finally:
            os.close(fd)

        # a bad command is rejected, counted, and the world keeps stepping
        ses.put(FAULT_KEY, b'{"fault": "explode"}')
        _step_until(w, lambda: w.faults.rejected == 1)
        time.sleep(0.2)
        names = [a["fault"] for a in applied]
        assert names[:3] == ["mocap_off", "mocap_on", "fc_link_off"]
        assert "servo_silent" in names and all(math.isfinite(a["t"]) for a in applied)
    finally:
        if ses is not None:
            ses.close()  # type: ignore[no-untyped-call]
        w.stop()
        peer.close()


@pytest.mark.timeout(1200)  # liveness bound (lockstep slows under load, never fails)
def test_scripted_faults_apply_at_their_sim_time() -> None:
    cfg = _world_cfg(9)
    with World(
        cfg, faults=[parse_scripted("0.5:mocap_off"), parse_scripted("0.25:rc_override")]
    ) as w:
        w.run_for(0.2)
        assert not w.mocap_off and not w.fc.rc_active
        w.run_for(0.1)
        assert w.fc.rc_active and not w.mocap_off
        w.run_for(0.3)
        assert w.mocap_off
        assert [(round(t, 3), f.name) for t, f in w.faults_applied] == [
            (0.25, "rc_override"),
            (0.5, "mocap_off"),
        ]
    # an unknown device is refused without stopping the world
    with World(_world_cfg(9), faults=[(0.0, Fault("servo_silent", 42))]) as w2:
        w2.run_for(0.01)
        assert w2.faults_applied == [] and w2.muted_servos == set()


# ---------------------------------------------------------------------- the whole system
# (imports of the service are local: they pull in the drivers and the control stack)


@dataclass
class Trigger:
    """Publish ``command`` once ``when(ctx)`` holds; ``sent_t`` = run time [s] it went out,
    ``applied_t`` = run time [s] the world applied it (its announcement on the applied key)."""

    name: str
    when: Callable[[Ctx], bool]
    command: dict[str, Any]
    sent_t: float | None = None
    applied_t: float | None = None


@dataclass
class Ctx:
    svc: Any
    t: float = 0.0  # run time [s]: sim time since the service started
    entered: dict[str, float] = field(default_factory=dict)  # phase → first entry [run s]
    mocap_h: float = math.nan  # the vehicle's pivot height [m] straight off the mocap wire
    mocap_rx_t: float = math.nan  # sim time [s] (svc.clock) the last vehicle sample arrived
    notes: dict[str, Any] = field(default_factory=dict)

    @property
    def phase(self) -> str:
        return str(self.svc.mission.phase.value)

    def in_phase_for(self, phase: str) -> float:
        if self.phase != phase or phase not in self.entered:
            return -math.inf
        return self.t - self.entered[phase]

    def armed(self) -> bool | None:
        st = self.svc.vehicle.telemetry.status
        return None if st is None else bool(st.armed)


@dataclass
class Result:
    outcome: str
    wall_s: float  # diagnostics only
    ticks: list[dict[str, Any]]
    events: list[dict[str, Any]]
    triggers: list[Trigger]
    ctx: Ctx
    world_lines: list[str]
    cfg: Any  # the bridge's Config of the run

    def applied(self, tg: Trigger) -> float:
        """Run time [s] the world applied ``tg``'s fault."""
        assert tg.sent_t is not None and tg.applied_t is not None, self.describe()
        assert 0.0 <= tg.applied_t - tg.sent_t < 0.05, self.describe()  # one Zenoh hop
        return tg.applied_t

    def transitions(self) -> list[tuple[str, str, str]]:
        return [(e["src"], e["dst"], e["reason"]) for e in self.events if e["what"] == "transition"]

    def phases(self) -> list[str]:
        return [d for _, d, _ in self.transitions()]

    def failsafes(self) -> list[dict[str, Any]]:
        """Failsafe events, each with its kind under ``"failsafe"``."""
        out = []
        for e in self.events:
            if e["what"] == "failsafe":
                # older logs carried the kind in "kind" (where RunLog's own "kind" also lives)
                kind = e.get("failsafe", e.get("kind"))
                out.append({**e, "failsafe": kind})
        return out

    def vehicle_texts(self) -> list[str]:
        return [str(e.get("detail", "")) for e in self.events if e["what"] == "vehicle_event"]

    def entered_from(self, phase: str) -> tuple[str, str]:
        """(source phase, reason) of the first transition into ``phase``."""
        for s, d, r in self.transitions():
            if d == phase:
                return s, r
        raise AssertionError(f"never entered {phase}:\n{self.describe()}")

    def t_entered(self, phase: str) -> float:
        return float(
            next(e["t"] for e in self.events if e["what"] == "transition" and e["dst"] == phase)
        )

    def loops(self) -> dict[str, Any]:
        """Per-loop statistics of the run (the outcome event's ``loops``)."""
        return dict(next((e.get("loops") or {} for e in self.events if e["what"] == "outcome"), {}))

    def describe(self) -> str:
        tr = "\n".join(
            f"  {e['t']:7.3f} s {e['src']} → {e['dst']}: {e['reason']}"
            for e in self.events
            if e["what"] == "transition"
        )
        fs = ", ".join(f"{f['failsafe']}@{f['t']:.3f}s in {f['phase']}" for f in self.failsafes())
        wl = "".join(ln for ln in self.world_lines if ln.startswith("world:") or "Traceback" in ln)
        trig = [(tg.name, tg.sent_t, tg.applied_t) for tg in self.triggers]
        loops = {
            k: {m: round(x, 1) if isinstance(x, float) else x for m, x in v.items()}
            for k, v in self.loops().items()
            if isinstance(v, dict)
        }
        return (
            f"outcome {self.outcome!r} after {self.ctx.t:.1f} s of sim time "
            f"({self.wall_s:.1f} s wall)\n{tr}\nfailsafes: {fs}\n"
            f"triggers (name, sent, applied) [run s]: {trig}\nloops: {loops}\n"
            f"world:\n{wl}"
        )


# One vehicle-loop period (100 Hz) and one mission/failsafe evaluation after a threshold is
# crossed, plus the mocap frame period (240 Hz) and the Zenoh hop: the bound on how late a
# failsafe may fire after its threshold on the sim clock [s].
DETECT_SLACK_S = 0.05
# The FC announces its mode in its 1 Hz HEARTBEAT (PX4's rate too): a mode change it makes is
# seen by the bridge within one heartbeat period, + the slack above [s].
FC_MODE_SEEN_S = 1.0 + DETECT_SLACK_S


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _fly_with_faults(
    cfg: Any,
    ep: dict[str, Any],
    out_dir: Path,
    mission_params: Any,
    triggers: list[Trigger],
    until: Callable[[Ctx], bool] | None,
    max_duration_s: float,
) -> tuple[str, Path, Ctx]:
    """``bridge.app.sim_demo.fly`` (lockstep: the bridge follows the world's sim clock) with the
    Service in reach: a watcher on the sim clock publishes the faults."""
    from bridge.app.sim_demo import build_service
    from drivers.simclock import follow_sim_clock

    assert ep["lockstep"] is True, ep.get("lockstep")
    m = cfg.mocap
    session = open_session(m.mode, m.listen, m.connect)
    # the lab's fault tool: its own session, connected to the world's listen endpoint
    lab = open_session("peer", connect=ep["zenoh_listen"])
    follower = None
    try:
        follower = await follow_sim_clock(session)
        svc, run_log = build_service(
            cfg, ep, out_dir, {"run": "failsafe"}, session, mission_params, clock=follower
        )
        clock = svc.clock
        ctx = Ctx(svc)
        applied: list[tuple[str, float]] = []  # (fault, sim time [s]) as the world announced

        def on_mocap(sample: Any) -> None:  # Zenoh thread: plain stores only
            with_frame = decode_mocap(bytes(sample.payload.to_bytes()))
            p = with_frame.position
            ctx.mocap_h = float(p[2] if with_frame.z_up else p[1])
            ctx.mocap_rx_t = clock.now()

        def on_applied(sample: Any) -> None:  # Zenoh thread
            a = json.loads(bytes(sample.payload.to_bytes()))
            applied.append((str(a["fault"]), float(a["t"])))

        mocap_sub = lab.declare_subscriber(key_for(cfg.mocap.vehicle_body), on_mocap)
        applied_sub = lab.declare_subscriber(FAULT_APPLIED_KEY, on_applied)

        async def watch() -> None:
            # run time is the service's own (its log's "t"): sim time since Service.run started
            while not math.isfinite(svc._t0):
                await asyncio.sleep(0)
            t0 = svc._t0
            while True:
                # 50 Hz of sim time: the trigger instants do not depend on the runner's load
                await clock.sleep_until(clock.now() + 0.02)
                ctx.t = clock.now() - t0
                while applied:
                    name, t_sim = applied.pop(0)  # atomic against the Zenoh thread's append
                    tg_a = next(
                        (
                            tg
                            for tg in triggers
                            if tg.applied_t is None
                            and tg.sent_t is not None
                            and tg.command.get("fault") == name
                        ),
                        None,
                    )
                    if tg_a is not None:
                        tg_a.applied_t = t_sim - t0
                ctx.entered.setdefault(ctx.phase, ctx.t)
                for tg in triggers:
                    if tg.sent_t is None and tg.when(ctx):
                        lab.put(FAULT_KEY, json.dumps(tg.command).encode())
                        tg.sent_t = ctx.t
                if until is not None and until(ctx):
                    ctx.notes["stopped_by_test_t"] = ctx.t
                    # Not svc.stop(): Service.run's supervisor then takes the mocap task's
                    # normal return for a death and raises "task mocap died: None". Cancelling
                    # the run goes through the same clean-up (outcome event, drivers closed).
                    run.cancel()
                    return

        run = asyncio.create_task(svc.run(start=True, max_duration_s=max_duration_s))
        watcher = asyncio.create_task(watch())
        try:
            try:
                outcome = await run
            except asyncio.CancelledError:
                if "stopped_by_test_t" not in ctx.notes:
                    raise
                outcome = svc.mission.outcome or f"stopped in {svc.mission.phase.value}"
        finally:
            watcher.cancel()
            run_log.close()
            mocap_sub.undeclare()  # type: ignore[no-untyped-call]
            applied_sub.undeclare()  # type: ignore[no-untyped-call]
        return outcome, run_log.path, ctx
    finally:
        if follower is not None:
            follower.close()
        lab.close()  # type: ignore[no-untyped-call]
        session.close()  # type: ignore[no-untyped-call]


def _run(
    tmp_path: Path,
    triggers: list[Trigger],
    *,
    mission: dict[str, Any] | None = None,
    overrides: dict[str, Any] | None = None,
    until: Callable[[Ctx], bool] | None = None,
    max_duration_s: float = 60.0,
    scenario: str = "line",
    speed: float = 0.3,
    seed: int = 0,
    profile: str = "px4-com",
) -> Result:
    from bridge.app.mission import MissionParams
    from bridge.app.sim_demo import WorldProcess, sitl_config, world_args

    peer = _free_port(socket.SOCK_DGRAM)
    zep = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
    args = world_args(profile, scenario, seed, speed, peer, zep, ["--lockstep"])
    # Long settle: the fault lands while the mission is still in TRACK.
    mp = MissionParams(**{"track_settle_s": 60.0, **(mission or {})})
    # Lockstep: the failsafe thresholds are the documented defaults; only the overrides a test
    # needs for its scenario.
    w0 = time.monotonic()
    with WorldProcess(args) as world:
        cfg = sitl_config(world.endpoints, tmp_path, overrides)
        outcome, log_path, ctx = asyncio.run(
            _fly_with_faults(cfg, world.endpoints, tmp_path, mp, triggers, until, max_duration_s)
        )
    wall = time.monotonic() - w0
    world.wait_for_stop_line()
    lines = list(world.lines)
    ticks, events = _load_log(log_path)
    res = Result(outcome, wall, ticks, events, triggers, ctx, lines, cfg)
    print(res.describe())
    # Lockstep held for the whole run, however busy the rig: the vehicle loop (where the
    # failsafes are evaluated) and the telemetry loop never woke later on the sim clock than the
    # world may run ahead of the bridge's last ack (10 ms lead + one 1 ms step + one 2 ms clock
    # sample); a world that stopped waiting for the bridge (its ack timeout) would show here as
    # loops hundreds of ms late. Not the miss count: a wake exactly one lead = one 10 ms period
    # late counts as a miss. Not the arm loop: its first cycle (the gripper set-up) starts at
    # once, not woken by the clock, so it does not hold the ack and the world runs on (seen:
    # 24 ms late, 34 ms long, at start-up only).
    loops = res.loops()
    for name in ("vehicle", "telemetry"):
        assert loops[name]["max_late_ms"] < 20.0, res.describe()
    return res


def _default(name: str) -> float:
    """A failsafe threshold's documented default (``bridge.app.failsafe``) [s]."""
    from bridge.app.failsafe import FailsafeThresholds

    return float(getattr(FailsafeThresholds.from_config(), name))


def _assert_default(res: Result, name: str) -> float:
    """The run used the documented default of failsafe threshold ``name``; returns it."""
    v = float(getattr(res.cfg.failsafe, name))
    assert v == _default(name), (name, v)
    return v


def _load_log(path: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(ticks, events) of a run log. Events are told by their ``what``: RunLog.event writes the
    event's own fields after ``"kind": "event"``, so a failsafe's or a vehicle event's ``kind``
    field replaces it and ``bridge.app.report.load`` drops those records."""
    from bridge.app.telemetry import read_log

    ticks: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    for i, rec in enumerate(read_log(path)):
        if i == 0:
            continue  # the header
        if "what" in rec:
            events.append(rec)
        elif rec.get("kind") == "tick":
            ticks.append(rec)
    return ticks, events


def _in_track(after_s: float = 1.0) -> Callable[[Ctx], bool]:
    return lambda c: c.in_phase_for("track") >= after_s


def _assert_fault_applied(res: Result, name: str) -> None:
    assert any(f"world: fault {name}" in ln for ln in res.world_lines), res.describe()


def _on_ground(c: Ctx, max_h: float = 0.5) -> bool:
    """The vehicle's pivot (0.12 m above O, O 0.30 m above the floor at rest) seen on the mocap
    wire within the last 0.2 s of sim time, below ``max_h``."""
    return c.svc.clock.now() - c.mocap_rx_t < 0.2 and c.mocap_h < max_h


def _world_end(res: Result) -> tuple[float, float, float, str]:
    """The world's truth when it stopped: (N, E, D) [m] and the FC's state text."""
    import re

    for ln in reversed(res.world_lines):
        m = re.search(r"at the end, vehicle at N (\S+) E (\S+) D (\S+) m(.*)", ln)
        if m:
            return float(m[1]), float(m[2]), float(m[3]), m[4]
    raise AssertionError("the world did not report its end state:\n" + "".join(res.world_lines))


def _ticks_between(res: Result, t0: float, t1: float) -> list[dict[str, Any]]:
    return [r for r in res.ticks if t0 <= r["t"] <= t1 and "p_b_I" in r]


@pytest.mark.slow
@pytest.mark.timeout(1200)  # liveness bound (lockstep slows under load, never fails)
def test_mocap_lost_mid_track_descends_blind_lands_and_disarms(tmp_path: Path) -> None:
    trig = Trigger("mocap_off", _in_track(0.5), {"fault": "mocap_off"})
    res = _run(tmp_path, [trig], max_duration_s=30.0)
    _assert_fault_applied(res, "mocap_off")
    stale_s = _assert_default(res, "mocap_stale_s")
    t_off = res.applied(trig)
    tr = res.transitions()
    src, why = res.entered_from("blind_descent")
    assert src == "track" and "mocap_stale" in why, res.describe()
    fs = [f for f in res.failsafes() if f["failsafe"] == "mocap_stale"]
    assert fs and fs[0]["phase"] == "track", res.describe()
    # the staleness threshold after the last frame's capture (one 240 Hz frame period and its
    # ~5 ms latency before the outage; the world may run up to its 10 ms lockstep lead ahead of
    # the bridge's clock), then a loop period: not before, not much later
    lat = res.t_entered("blind_descent") - t_off
    print(f"mocap_stale ({stale_s * 1e3:.0f} ms) detected {lat * 1e3:.1f} ms after the outage")
    assert stale_s - 0.03 < lat < stale_s + DETECT_SLACK_S, res.describe()
    assert fs[0]["t"] > t_off + stale_s - 0.03
    assert res.phases()[-1] == "done", res.describe()
    assert tr[-1][2] == "landed and disarmed"
    assert res.outcome == "failsafe: mocap_stale"
    # disarm is accepted by the FC only once its land detector says on the ground
    assert [e for e in res.events if e["what"] == "vehicle" and e["detail"] == "disarmed"]
    assert res.ctx.armed() is False
    # truth (the bridge's own estimate is blind by now): on the floor, disarmed
    n, e, d, fc_state = _world_end(res)
    assert -0.35 < d < -0.25 and "on the ground" in fc_state and "disarmed" in fc_state
    # it came down near where it lost the mocap, not tens of metres away (the flight area is
    # the ±6 m geofence box; the target drives within ±2 m)
    assert math.hypot(n, e) < 6.0, res.describe()
    # the blind descent takes a while: it did not fall (and the log is honest about not knowing)
    t_bd, t_done = res.t_entered("blind_descent"), res.t_entered("done")
    assert t_done - t_bd > 1.5
    # no further failsafe escalated past blind_descent
    assert "fc_control" not in res.phases() and "abort_land" not in res.phases()


def _fc_landed_then_link_back(c: Ctx) -> bool:
    if c.phase != "fc_control":
        return False
    if _on_ground(c):
        c.notes.setdefault("ground_t", c.t)
    else:
        c.notes.pop("ground_t", None)
    return bool(c.t - c.notes.get("ground_t", math.inf) > 1.0)


@pytest.mark.slow
@pytest.mark.timeout(1200)  # liveness bound (lockstep slows under load, never fails)
def test_fc_link_lost_goes_fc_control_and_the_fc_lands_on_its_own(tmp_path: Path) -> None:
    off = Trigger("fc_link_off", _in_track(0.5), {"fault": "fc_link_off"})
    on = Trigger("fc_link_on", _fc_landed_then_link_back, {"fault": "fc_link_on"})

    def until(c: Ctx) -> bool:
        # link back: the bridge hears the FC again (fresh heartbeat and status)
        if on.sent_t is None or c.t - on.sent_t < 1.0:
            return False
        tel = c.svc.vehicle.telemetry
        hb_age = c.svc.clock.now() - tel.last_heartbeat_local
        c.notes["hb_age_s"] = hb_age
        c.notes["armed_after_link_back"] = c.armed()
        c.notes["landed_after_link_back"] = tel.status.landed.name.lower() if tel.status else None
        return bool(hb_age < 0.5 or c.t - on.sent_t > 5.0)

    res = _run(tmp_path, [off, on], until=until, max_duration_s=75.0)
    _assert_fault_applied(res, "fc_link_off")
    link_s = _assert_default(res, "fc_link_timeout_s")
    t_off = res.applied(off)
    res.applied(on)
    src, why = res.entered_from("fc_control")
    assert src == "track" and "fc_link_lost" in why, res.describe()
    # the link timeout after the last message that got through (the attitude stream counts:
    # 50–100 Hz, so at most a few tens of ms before the outage), + a loop period
    lat = res.t_entered("fc_control") - t_off
    print(f"fc_link_lost ({link_s:.1f} s) detected {lat:.3f} s after the outage")
    assert link_s - 0.05 < lat < link_s + DETECT_SLACK_S, res.describe()
    assert res.outcome == "failsafe: fc_link_lost"
    _assert_ends_in_fc_control(res)
    # While the link was down the FC's own failsafe (offboard loss → Land, COM_OBL_RC_ACT 4;
    # without vision, Land without position) put it down: the world's truth when the link came
    # back, and mocap.
    back = next(ln for ln in res.world_lines if "world: fault fc_link_on" in ln)
    assert "on the ground" in back and "auto.land" in back, back
    last = [r for r in res.ticks if "p_b_I" in r][-5:]
    assert all(-0.4 < r["p_b_I"][2] < -0.2 for r in last), last[-1]["p_b_I"]
    # and the bridge hears it again (its landed state: see below)
    assert res.ctx.notes["hb_age_s"] < 0.5, res.ctx.notes
    assert res.ctx.notes["landed_after_link_back"] in ("on_ground", "landing"), res.ctx.notes
    if res.ctx.notes["armed_after_link_back"]:
        # PX4 detects the landing and disarms COM_DISARM_LAND (2 s) later; the SITL FC's land
        # detector never fires after a descent without position (its 0.85·hover descent
        # thrust is above the 0.8·hover the detector needs: sim.fc, reported)
        warnings.warn(
            "SITL FC still armed (landed state "
            f"{res.ctx.notes['landed_after_link_back']}) on the ground after its no-position "
            "landing",
            stacklevel=1,
        )


def _fc_disarmed(c: Ctx) -> bool:
    return c.phase == "fc_control" and c.armed() is False and _on_ground(c)


def _assert_ends_in_fc_control(res: Result) -> None:
    """FC_CONTROL ends only when the FC reports landed and disarmed (or on the operator's
    release): the run either stopped in it or went on to DONE for that reason."""
    tr = res.transitions()
    if tr[-1][1] == "done":
        assert tr[-1][0] == "fc_control", res.describe()
        assert tr[-1][2] == "the FC reports landed and disarmed", res.describe()
    else:
        assert tr[-1][1] == "fc_control", res.describe()


@pytest.mark.slow
@pytest.mark.timeout(1200)  # liveness bound (lockstep slows under load, never fails)
def test_low_battery_fc_leaves_offboard_goes_fc_control_and_the_fc_lands(tmp_path: Path) -> None:
    trig = Trigger("battery_low", _in_track(0.5), {"fault": "battery_low"})
    # The FC's critical level (7 %) is below our own low-battery check (20 %): which one the
    # bridge sees first is a race (BATTERY_STATUS vs the mode change; both end in fc_control).
    # With ours at 5 % only the FC's failsafe acts, which is what this test is about.
    res = _run(
        tmp_path,
        [trig],
        until=_fc_disarmed,
        max_duration_s=60.0,
        overrides={"failsafe": {"low_battery_fraction": 0.05}},
    )
    _assert_fault_applied(res, "battery_low")
    t_bat = res.applied(trig)
    src, why = res.entered_from("fc_control")
    assert src == "track" and "left_offboard" in why, res.describe()
    # the FC's battery check, its mode change, and the bridge seeing the new mode
    lat = res.t_entered("fc_control") - t_bat
    print(f"left_offboard {lat:.3f} s after the battery dropped")
    assert 0.0 < lat < FC_MODE_SEEN_S, res.describe()
    assert res.outcome == "failsafe: left_offboard"
    _assert_ends_in_fc_control(res)
    texts = res.vehicle_texts()
    assert any("battery" in t.lower() for t in texts), texts
    kinds = [f["failsafe"] for f in res.failsafes()]
    assert kinds == ["left_offboard"], res.describe()
    assert "abort_land" not in res.phases()
    # the FC's own failsafe: critical battery → Land (COM_LOW_BAT_ACT = 2)
    assert any("Critical battery" in t for t in texts), texts
    # the FC's RTL/land put it down and disarmed it (the bridge hears it: link is up)
    assert res.ctx.armed() is False
    last = [r for r in res.ticks if "p_b_I" in r][-5:]
    assert all(-0.4 < r["p_b_I"][2] < -0.2 for r in last), last[-1]["p_b_I"]


# ~85 s on 2 cores: every arm cycle against the silent servo waits out its reply timeouts on the
# wall clock (3 × 20 ms) while holding the lockstep ack, so the world runs at ~0.25× real time.
@pytest.mark.slow
@pytest.mark.timeout(1200)  # liveness bound (lockstep slows under load, never fails)
def test_servo_silent_holds_position_then_lands_after_hold_timeout(tmp_path: Path) -> None:
    hold_s = 3.0
    trig = Trigger("servo_silent", _in_track(0.5), {"fault": "servo_silent", "id": 4})
    res = _run(tmp_path, [trig], mission={"hold_timeout_s": hold_s}, max_duration_s=75.0)
    _assert_fault_applied(res, "servo_silent=4")
    silent_s = _assert_default(res, "arm_silent_s")
    t_mute = res.applied(trig)
    tr = res.transitions()
    src, why = res.entered_from("hold")
    assert src == "track" and "arm_fault" in why, res.describe()
    t_hold = res.t_entered("hold")
    # the silence threshold after the last good cycle (≤ one 100 Hz arm period before the
    # fault), + a loop period
    lat = t_hold - t_mute
    print(f"arm_fault ({silent_s * 1e3:.0f} ms) detected {lat * 1e3:.1f} ms after the mute")
    assert silent_s - 0.02 < lat < silent_s + DETECT_SLACK_S, res.describe()
    # then hold → abort_land on the timeout → done, landed and disarmed
    i = res.phases().index("hold")
    assert res.phases()[i:] == ["hold", "abort_land", "done"], res.describe()
    assert tr[i + 1][2] == "hold timeout"
    t_abort = res.t_entered("abort_land")
    assert t_abort - t_hold == pytest.approx(hold_s, abs=DETECT_SLACK_S), res.describe()
    assert tr[-1][2] == "landed and disarmed"
    assert res.outcome == "failsafe: arm_fault"
    # the vehicle kept its position while holding (mocap is fine: the log knows)
    held = _ticks_between(res, t_hold + 0.5, t_abort)
    assert len(held) > 20
    p = np.array([r["p_b_I"] for r in held])
    assert float(np.max(np.linalg.norm(p - p[0], axis=1))) < 0.25
    assert float(np.max(p[:, 2])) < -0.6  # still up there (tracking height ≈ 0.95 m)
    last = [r for r in res.ticks if "p_b_I" in r][-5:]
    assert all(-0.4 < r["p_b_I"][2] < -0.2 for r in last)


@pytest.mark.slow
@pytest.mark.timeout(1200)  # liveness bound (lockstep slows under load, never fails)
def test_rc_override_goes_fc_control_and_the_pilot_holds_it(tmp_path: Path) -> None:
    trig = Trigger("rc_override", _in_track(0.5), {"fault": "rc_override"})

    def until(c: Ctx) -> bool:
        return c.in_phase_for("fc_control") > 3.0

    res = _run(tmp_path, [trig], until=until, max_duration_s=60.0)
    _assert_fault_applied(res, "rc_override")
    t_rc = res.applied(trig)
    src, why = res.entered_from("fc_control")
    assert src == "track" and "left_offboard" in why, res.describe()
    lat = res.t_entered("fc_control") - t_rc
    print(f"left_offboard {lat:.3f} s after the RC switch")
    assert 0.0 < lat < FC_MODE_SEEN_S, res.describe()
    assert res.outcome == "failsafe: left_offboard"
    assert res.phases()[-1] == "fc_control"
    texts = res.vehicle_texts()
    assert any("RC override" in t for t in texts), texts
    # in POSCTL with centred sticks the FC holds where the pilot took over
    t_fc = res.t_entered("fc_control")
    held = _ticks_between(res, t_fc + 1.0, t_fc + 3.0)
    assert len(held) > 20
    p = np.array([r["p_b_I"] for r in held])
    assert float(np.max(np.linalg.norm(p - p[0], axis=1))) < 0.3
    assert float(np.max(p[:, 2])) < -0.6
    assert res.ctx.armed() is True
