"""The service's lifecycle against a lockstep SITL world, as systemd would run it.

The bridge is the console script (``aerograsp run --sim-clock``) in its own process, with a TOML
config for the world's endpoints; the test kills it (SIGKILL, as a crash or an OOM kill would),
restarts it, or stops it (SIGTERM, as ``systemctl stop`` does). What the FC did is observed
independently of the bridge, over MAVLink: a separate client on the FC's UDP port (the SITL FC
answers every address that talks to it, as PX4's SITL link does) records every HEARTBEAT, the
way a ground station would. Heights come from the world's mocap stream on Zenoh.

While no bridge runs, the world runs alone at the wall clock's pace (a real vehicle does not
wait for a restarting companion computer either); everything else is lockstep.
"""

from __future__ import annotations

import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from sitl_helpers import bridge_config, free_port

from bridge.app.lifecycle import ExitCode
from bridge.app.telemetry import read_log
from bridge.types import FlightMode

LIVENESS_S = 900.0  # wall-clock liveness bound per wait: lockstep only slows under load


_SETTLE = "[mission]\ntrack_settle_s = 60.0\n"


def _config(ep: dict[str, Any], log_dir: Path, extra: str = "") -> str:
    return bridge_config(ep, log_dir, _SETTLE + extra)


_free_port = free_port


@dataclass
class Beat:
    wall: float
    armed: bool
    mode: FlightMode
    h: float = math.nan  # the vehicle's mocap height when the beat arrived [m]


@dataclass
class FcObserver:
    """A ground station on the FC's UDP port: every HEARTBEAT it hears, and PARAM_SET."""

    fc_udp: str
    height: Callable[[], float] = lambda: math.nan
    beats: list[Beat] = field(default_factory=list)
    params: dict[str, float] = field(default_factory=dict)  # PARAM_VALUE echoes (raw floats)
    _stop: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self) -> None:
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(
            f"udpout:{self.fc_udp}", source_system=250, source_component=190
        )
        self._beat()
        self._thread = threading.Thread(target=self._run, daemon=True, name="fc-observer")
        self._thread.start()

    def _beat(self) -> None:
        from pymavlink.dialects.v20 import common as M

        self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def _run(self) -> None:
        from drivers.vehicle import px4_modes

        last_beat = 0.0
        while not self._stop.is_set():
            if time.monotonic() - last_beat > 1.0:
                self._beat()  # stay one of the FC's peers
                last_beat = time.monotonic()
            msg = self.conn.recv_match(
                type=["HEARTBEAT", "PARAM_VALUE"], blocking=True, timeout=0.2
            )
            if msg is None or msg.get_srcSystem() != 1:
                continue
            if msg.get_type() == "PARAM_VALUE":
                self.params[str(msg.param_id).rstrip("\0")] = float(msg.param_value)
                continue
            armed = bool(msg.base_mode & 128)
            mode = px4_modes.decode(msg.custom_mode)
            self.beats.append(Beat(time.monotonic(), armed, mode, self.height()))

    def set_param(self, name: str, value: float, integer: bool) -> None:
        import struct

        from pymavlink.dialects.v20 import common as M

        if integer:  # PX4 sends INT32 parameters bytewise in the float
            raw = struct.unpack("<f", struct.pack("<i", int(value)))[0]
            ptype = M.MAV_PARAM_TYPE_INT32
        else:
            raw, ptype = float(value), M.MAV_PARAM_TYPE_REAL32
        self.conn.mav.param_set_send(1, 1, name.encode(), raw, ptype)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.conn.close()


class Heights:
    """The vehicle's pivot height [m] straight off the world's mocap stream (Zenoh)."""

    def __init__(self, ep: dict[str, Any], body: str = "hex") -> None:
        from drivers.mocap.payload import decode, key_for
        from drivers.zenoh_session import open_session

        self.h = math.nan
        self.session = open_session("peer", connect=ep["zenoh_listen"])

        def on_sample(sample: Any) -> None:  # Zenoh thread: a plain store
            s = decode(bytes(sample.payload.to_bytes()))
            if s.tracking_valid:  # an untracked frame carries no position
                self.h = float(s.position[2] if s.z_up else s.position[1])

        self.sub = self.session.declare_subscriber(key_for(body), on_sample)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def _records(log_dir: Path) -> list[dict[str, Any]]:
    logs = sorted(log_dir.glob("run-*.jsonl"))
    return list(read_log(logs[-1])) if logs else []


def _events(recs: list[dict[str, Any]], what: str) -> list[dict[str, Any]]:
    return [r for r in recs if r.get("what") == what]


def _transitions(recs: list[dict[str, Any]]) -> list[tuple[str, str, str]]:
    return [(r["src"], r["dst"], r["reason"]) for r in _events(recs, "transition")]


def _wait(cond: Callable[[], bool], what: str, proc: subprocess.Popen[str] | None = None) -> None:
    t_end = time.monotonic() + LIVENESS_S
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the bridge exited ({proc.returncode}) while waiting: {what}")
        if time.monotonic() > t_end:
            raise AssertionError(f"liveness bound passed waiting for {what}")
        time.sleep(0.1)


def _in_track_for(log_dir: Path, s: float) -> Callable[[], bool]:
    """The bridge has been in TRACK for ``s`` of sim time (its log's ticks)."""

    def cond() -> bool:
        recs = _records(log_dir)
        t_track = next((r["t"] for r in _events(recs, "transition") if r["dst"] == "track"), None)
        if t_track is None:
            return False
        ticks = [r for r in recs if r.get("kind") == "tick"]
        return bool(ticks and ticks[-1]["phase"] == "track" and ticks[-1]["t"] > t_track + s)

    return cond


def _bridge(cfg: Path, out: Path, *args: str) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "bridge.cli", "run", "--config", str(cfg), "--sim-clock", *args]
    with out.open("w") as f:  # the child keeps its own descriptor
        return subprocess.Popen(
            cmd, stdout=f, stderr=subprocess.STDOUT, text=True, env=dict(os.environ)
        )


def _world_end(lines: list[str]) -> str:
    return next((ln for ln in reversed(lines) if "world: at the end," in ln), "")


def _world(tmp_path: Path) -> tuple[list[str], int]:
    from bridge.app.sim_demo import world_args

    peer = _free_port(socket.SOCK_DGRAM)
    zep = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
    return world_args("px4-com", "line", 0, 0.3, peer, zep, ["--lockstep"]), peer


@pytest.mark.slow
@pytest.mark.timeout(3600)  # liveness bound: two lockstep flights on a loaded machine
def test_killed_in_track_and_restarted_the_bridge_adopts_and_lands_never_rearms(
    tmp_path: Path,
) -> None:
    """SIGKILL in TRACK, restart 2 s later (systemd's RestartSec). The FC is set to Hold on
    offboard loss (COM_OBL_RC_ACT 5, the issue's trial) and to trust its dead reckoning for
    EKF2_NOAID_TOUT = 10 s, so the vehicle is still in the air, armed, when the new bridge has
    come up: it must adopt it (OFFBOARD, hold, land, disarm), refuse the `start` it is given,
    never enter ARMING, and the FC must never be armed again after it disarmed."""
    from bridge.app.sim_demo import WorldProcess

    args, _ = _world(tmp_path)
    with WorldProcess(args) as world:
        ep = world.endpoints
        obs = FcObserver(ep["mavlink"]["fc_udp"])
        heights = Heights(ep)
        try:
            obs.set_param("COM_OBL_RC_ACT", 5, integer=True)
            obs.set_param("EKF2_NOAID_TOUT", 10_000_000, integer=True)
            run1, run2 = tmp_path / "run1", tmp_path / "run2"
            cfg1, cfg2 = tmp_path / "one.toml", tmp_path / "two.toml"
            cfg1.write_text(_config(ep, run1))
            cfg2.write_text(_config(ep, run2))
            b1 = _bridge(cfg1, tmp_path / "one.out", "--start")
            try:
                _wait(_in_track_for(run1, 1.0), "TRACK", b1)
                assert {"COM_OBL_RC_ACT", "EKF2_NOAID_TOUT"} <= set(obs.params), obs.params
            finally:
                h_kill = heights.h
                b1.send_signal(signal.SIGKILL)
                b1.wait(timeout=30)
            t_kill = time.monotonic()
            assert b1.returncode == -signal.SIGKILL
            time.sleep(2.0)  # RestartSec=2s
            b2 = _bridge(cfg2, tmp_path / "two.out", "--start")
            try:
                b2.wait(timeout=LIVENESS_S)
            finally:
                if b2.poll() is None:
                    b2.kill()
            t_end = time.monotonic()
        finally:
            heights.close()
            obs.close()
    world.wait_for_stop_line()
    out2 = (tmp_path / "two.out").read_text()
    recs = _records(run2)
    tr = _transitions(recs)
    start = _events(recs, "start_state")
    print(out2[-2000:])
    print("start state:", start, "\ntransitions:", *tr, sep="\n  ")
    assert b2.returncode == ExitCode.SAFE_LANDED, out2[-3000:]
    # it read the vehicle as armed in the air in the FC's Hold, and adopted it
    assert start and "armed, in the air" in start[0]["detail"], start
    assert "auto.loiter" in start[0]["detail"], start
    assert tr[0][:2] == ("idle", "adopt"), tr
    phases = [d for _, d, _ in tr]
    assert not {"preflight", "arming", "takeoff"} & set(phases), tr
    assert phases[-2:] == ["abort_land", "done"], tr
    refused = _events(recs, "command_refused")
    assert refused and refused[0]["command"] == "start", refused
    details = [str(e.get("detail", "")) for e in _events(recs, "vehicle")]
    assert "adopted: offboard" in details and not any("armed, offboard" in d for d in details)
    # the FC, heard by the ground station: armed all along until the adopted landing
    # disarmed it, never armed again, and OFFBOARD again only after the restart
    after = [b for b in obs.beats if b.wall > t_kill]
    i_dis = next(i for i, b in enumerate(after) if not b.armed)
    assert i_dis > 0 and not any(b.armed for b in after[i_dis:]), "re-armed after the landing"
    i_hold = next(i for i, b in enumerate(after) if b.mode is FlightMode.AUTO_LOITER)
    i_back = next(i for i, b in enumerate(after) if i > i_hold and b.mode is FlightMode.OFFBOARD)
    assert i_back < i_dis, "disarmed before the takeover"
    end = _world_end(world.lines)
    assert "on the ground" in end and "disarmed" in end, end
    print(
        f"killed at {h_kill:.2f} m (mocap pivot); FC in Hold "
        f"{after[i_hold].wall - t_kill:.1f} s after the kill, back in OFFBOARD (adopted) "
        f"{after[i_back].wall - t_kill:.1f} s, disarmed {after[i_dis].wall - t_kill:.1f} s "
        f"(wall); the restarted bridge read the FC's state {start[0]['t']:.2f} s after its start "
        f"(sim), ran {t_end - t_kill:.1f} s (wall)"
    )


@pytest.mark.slow
@pytest.mark.timeout(2400)  # liveness bound
@pytest.mark.parametrize(
    ("action", "mode"), [("land", FlightMode.AUTO_LAND), ("hold", FlightMode.AUTO_LOITER)]
)
def test_sigterm_in_the_air_hands_the_vehicle_to_the_fc_and_exits_stopped(
    tmp_path: Path, action: str, mode: FlightMode
) -> None:
    """``systemctl stop`` in TRACK: the bridge switches the FC to ``lifecycle.stop_action``'s
    mode while it still streams, logs it, exits 4 (stopped). With "land" the FC puts the vehicle
    down; with "hold" it holds in the air until its estimate times out without the vision the
    bridge forwarded (EKF2_NOAID_TOUT), then its position-loss failsafe lands it."""
    from bridge.app.sim_demo import WorldProcess

    args, _ = _world(tmp_path)
    with WorldProcess(args) as world:
        ep = world.endpoints
        heights = Heights(ep)
        obs = FcObserver(ep["mavlink"]["fc_udp"], height=lambda: heights.h)
        try:
            run = tmp_path / "run"
            cfg = tmp_path / "b.toml"
            cfg.write_text(_config(ep, run, f'[lifecycle]\nstop_action = "{action}"\n'))
            b = _bridge(cfg, tmp_path / "b.out", "--start")
            try:
                _wait(_in_track_for(run, 1.0), "TRACK", b)
                h_stop = heights.h
                b.send_signal(signal.SIGTERM)
                b.wait(timeout=LIVENESS_S)
            finally:
                if b.poll() is None:
                    b.kill()
            t_exit = time.monotonic()

            # the FC lands it on its own (the world runs on at the wall clock's pace)
            def down() -> bool:
                return heights.h < 0.5  # the pivot: 0.42 m above the floor at rest

            _wait(down, "the vehicle on the ground")
            t_down = time.monotonic()
            # and at rest there (a starved world's descent is slow in wall time): the pivot's
            # height steady within 1 cm over one second
            hist: list[tuple[float, float]] = []

            def at_rest() -> bool:
                now = time.monotonic()
                hist.append((now, heights.h))
                old = [h for t, h in hist if t <= now - 1.0]
                return bool(old) and abs(old[-1] - heights.h) < 0.01

            _wait(at_rest, "the vehicle at rest on the ground")

            def heard() -> bool:  # the FC's mode after the exit, from its 1 Hz HEARTBEAT
                modes = [bt.mode for bt in obs.beats if bt.wall > t_exit]
                return len(modes) >= 2 and (action != "hold" or FlightMode.AUTO_LAND in modes)

            _wait(heard, "heartbeats after the exit")
        finally:
            obs.close()
            heights.close()
    world.wait_for_stop_line()
    out = (tmp_path / "b.out").read_text()
    recs = _records(run)
    tr = _transitions(recs)
    print(out[-2000:], "\ntransitions:", *tr, sep="\n  ")
    assert b.returncode == ExitCode.STOPPED, out[-3000:]
    assert "exit: 4 (stopped)" in out
    stop = _events(recs, "stop_requested")
    assert stop and stop[0]["reason"] == "SIGTERM" and stop[0]["phase"] == "track", stop
    hand = _events(recs, "handover")
    assert hand and hand[0]["detail"] == f"handed to the FC in {mode.value}", hand
    assert tr[-1][:2] == ("track", "fc_control") and "SIGTERM" in tr[-1][2], tr
    oc = _events(recs, "outcome")
    assert oc and oc[0]["outcome"] == f"stopped: SIGTERM: handed to the FC in {mode.value}", oc
    assert oc[0]["exit_code"] == ExitCode.STOPPED
    # no failsafe mistook the hand-over for the FC leaving OFFBOARD on its own
    assert not _events(recs, "failsafe"), _events(recs, "failsafe")
    assert h_stop > 0.6, h_stop  # it was flying when stopped
    after = [bt for bt in obs.beats if bt.wall > t_exit]
    assert after and after[0].mode is mode, after[:3]
    held = [bt for bt in after if bt.mode is FlightMode.AUTO_LOITER]
    if action == "hold":
        assert len(held) >= 2 and all(bt.h > 0.6 for bt in held), held  # held in the air
        assert any(bt.mode is FlightMode.AUTO_LAND for bt in after), after[-3:]  # then landed
    else:
        assert not held, held
    end = _world_end(world.lines)
    assert "auto.land" in end, end
    d = float(re.search(r" D (\S+) m", end)[1])  # type: ignore[index]
    assert -0.4 < d < -0.25, end  # O at the gear height (0.30 m) over the floor
    if action == "land":
        # (after Hold the FC's position-loss descent ends light on its gear, not flagged as
        # ground contact: the SITL FC's no-position landing, see test_failsafe_sitl)
        assert "on the ground" in end, end
    t_stop, t_hand = stop[0]["t"], hand[0]["t"]
    print(
        f"SIGTERM at {h_stop:.2f} m (mocap pivot) in track, stop_action {action}: handed over "
        f"{t_hand - t_stop:.3f} s later (sim), exit {b.returncode}; {len(held)} heartbeats in "
        f"hold; on the ground {t_down - t_exit:.1f} s after the exit (wall); {end.strip()}"
    )


@pytest.mark.slow
@pytest.mark.timeout(900)  # liveness bound
def test_sigint_on_the_ground_ends_the_run_at_once(tmp_path: Path) -> None:
    """Ctrl-C is taken like SIGTERM: on the ground and disarmed there is nothing to hand over,
    the run ends with exit 4 (stopped) instead of the signal being swallowed."""
    from bridge.app.sim_demo import WorldProcess

    args, _ = _world(tmp_path)
    with WorldProcess(args) as world:
        run = tmp_path / "run"
        cfg = tmp_path / "b.toml"
        cfg.write_text(_config(world.endpoints, run))
        b = _bridge(cfg, tmp_path / "b.out")  # no --start: it idles

        def idle() -> bool:
            return bool(_events(_records(run), "links_up"))

        try:
            _wait(idle, "links up", b)
            t_sig = time.monotonic()
            b.send_signal(signal.SIGINT)
            b.wait(timeout=LIVENESS_S)
            t_exit = time.monotonic()
        finally:
            if b.poll() is None:
                b.kill()
    out = (tmp_path / "b.out").read_text()
    recs = _records(run)
    assert b.returncode == ExitCode.STOPPED, out[-3000:]
    assert "Traceback" not in out, out[-3000:]
    stop = _events(recs, "stop_requested")
    assert stop and stop[0]["reason"] == "SIGINT" and stop[0]["phase"] == "idle", stop
    hand = _events(recs, "handover")
    assert hand and hand[0]["detail"] == "nothing to hand over: disarmed", hand
    print(f"SIGINT in idle: exit {b.returncode} {t_exit - t_sig:.2f} s later (wall)")
