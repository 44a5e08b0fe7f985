"""One contract for every vehicle backend, run over real UDP loopback.

The pymavlink backend runs on sim time with its target (``vehicle_time.SimPace``): rates, the
rate limits, time-sync errors and timeouts are checked exactly, whatever the machine's load.
MAVSDK keeps its own threads on the wall clock: its tests assert outcomes with generous bounds,
a rate only as a limit it never exceeds or a lower bound a starved process meets. One test keeps
the pymavlink backend's wall-clock (hardware) path.

Targets: ``FakeAutopilot`` below (a small PX4-like MAVLink peer written with pymavlink: heartbeat,
COMMAND_ACK, TIMESYNC with a known clock offset and drift, telemetry streams, params, an offboard
setpoint timeout) and, when ``sim.fc`` is importable, the SITL flight controller.
``test_vehicle_pymavlink.py`` imports ``FakeAutopilot`` for its backend-specific tests.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
import os
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M
from vehicle_time import (
    NUC_T0_S,
    FakePeer,
    Pace,
    RigPeer,
    SimPace,
    VehicleClock,
    WallPace,
    wall_limit,
)

from bridge.clock import Clock, MonotonicClock
from bridge.clock import sleep as clock_sleep
from bridge.errors import CommandRejected, DeviceTimeout
from bridge.types import FlightMode, VehicleEvent, VehicleEventKind
from drivers.vehicle import px4_modes
from drivers.vehicle.thrust import normalized

# ----------------------------------------------------------------------------- fake autopilot --


class _Sink:
    def __init__(self, write: Callable[[bytes], None]) -> None:
        self.write = write


class FakeAutopilot:
    """A PX4-like autopilot on UDP (or any byte pipe) for driver tests.

    FC clock: ``t_fc = fc_offset + (1 + fc_drift) (t − t0)`` with ``t`` the NUC clock ``clock``
    (the monotonic clock unless given: a test on sim time shares its clock with the vehicle) —
    known, so TIMESYNC accuracy can be measured. Telemetry is stamped ``telemetry_latency``
    before it is sent. Every timer (streams, the offboard timeout, IN_PROGRESS answers) runs on
    ``clock``. ``tx_datagrams`` / ``rx_datagrams`` count what crossed its UDP socket (a test on
    sim time waits for them, as the SITL lockstep does).
    """

    def __init__(
        self,
        *,
        hb_rate: float = 10.0,
        telem_rate: float = 50.0,
        fc_offset: float = 500.0,
        fc_drift: float = 50e-6,
        sysid: int = 1,
        compid: int = 1,
        telemetry_latency: float = 0.003,
        offboard_timeout: float = 0.5,
        signing_key: bytes | None = None,
        clock: Clock | None = None,
    ) -> None:
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.mav = M.MAVLink(_Sink(self._write), srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        if signing_key is not None:
            s = self.mav.signing
            s.secret_key = signing_key
            s.sign_outgoing = True
            s.link_id = 1
            s.timestamp = int((time.time() - 1420070400) * 100_000)
        self.hb_rate = hb_rate
        self.telem_rate = telem_rate
        self.fc_offset = fc_offset
        self.fc_drift = fc_drift
        self.t0 = self.clock.now()
        self.telemetry_latency = telemetry_latency
        self.offboard_timeout = offboard_timeout
        self.armed = False
        self.mode = FlightMode.POSCTL
        self.silent = False  # stop sending anything (link loss)
        self.deaf = False  # ignore everything received
        self.drop_commands: dict[int, int] = {}  # command → how many to ignore first
        self.reject_commands: dict[int, int] = {}  # command → MAV_RESULT to answer
        self.in_progress_commands: set[int] = set()
        self.foreign_ack_first: set[int] = set()  # answer another GCS (255/190) first, DENIED
        self.params: dict[str, tuple[float, int]] = {
            "MPC_THR_HOVER": (0.37, M.MAV_PARAM_TYPE_REAL32),
            "COM_RC_IN_MODE": (
                struct.unpack("<f", struct.pack("<i", 4))[0],
                M.MAV_PARAM_TYPE_INT32,
            ),
        }
        self.received: dict[str, list[tuple[float, Any]]] = {}
        self.commands: list[Any] = []
        self.message_intervals: dict[int, float] = {}
        self.last_setpoint_t = -math.inf
        self._peer: tuple[str, int] | None = None
        self._transport: asyncio.DatagramTransport | None = None
        self._write_fn: Callable[[bytes], object] | None = None
        self._task: asyncio.Task[None] | None = None
        self._later: set[asyncio.Task[None]] = set()
        self.tx_datagrams = 0
        self.rx_datagrams = 0
        self.yaw = 0.3

    # -- clock ----------------------------------------------------------------------------
    def fc_time(self, t_local: float | None = None) -> float:
        t = self.clock.now() if t_local is None else t_local
        return self.fc_offset + (1.0 + self.fc_drift) * (t - self.t0)

    def fc_to_local(self, t_fc: float) -> float:
        return (t_fc - self.fc_offset) / (1.0 + self.fc_drift) + self.t0

    # -- transport ------------------------------------------------------------------------
    async def start_udp(
        self, vehicle_addr: tuple[str, int] | None = None, bind: tuple[str, int] = ("127.0.0.1", 0)
    ) -> tuple[str, int]:
        """Bind; send to ``vehicle_addr`` (udpin vehicle) or to whoever talks first."""
        loop = asyncio.get_running_loop()
        fake = self

        class P(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: Any) -> None:
                fake.rx_datagrams += 1
                if fake._peer is None or vehicle_addr is None:
                    fake._peer = (addr[0], addr[1])
                fake.feed(data)

            def error_received(self, exc: Exception) -> None:
                pass

        tr, _ = await loop.create_datagram_endpoint(P, local_addr=bind)
        self._transport = tr
        self._peer = vehicle_addr
        self._task = asyncio.create_task(self._run())
        return tr.get_extra_info("sockname")[:2]  # type: ignore[no-any-return]

    def start_pipe(self, write: Callable[[bytes], object]) -> None:
        self._write_fn = write
        self._task = asyncio.create_task(self._run())

    async def stop(self) -> None:
        for t in list(self._later):
            t.cancel()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._transport is not None:
            self._transport.close()

    def _write(self, buf: bytes) -> None:
        if self.silent:
            return
        if self._write_fn is not None:
            self._write_fn(bytes(buf))
        elif self._transport is not None and self._peer is not None:
            self._transport.sendto(bytes(buf), self._peer)
            self.tx_datagrams += 1

    def send(self, msg: Any) -> None:
        self.mav.send(msg)

    # -- rx ---------------------------------------------------------------------------------
    def feed(self, data: bytes) -> None:
        if self.deaf:
            return
        t = self.clock.now()
        for m in self.mav.parse_buffer(data) or []:
            if isinstance(m, M.MAVLink_bad_data):
                continue
            name = m.get_type()
            self.received.setdefault(name, []).append((t, m))
            h = getattr(self, f"_on_{name.lower()}", None)
            if h is not None:
                h(m, t)

    def count(self, name: str, since: float = -math.inf) -> int:
        return sum(1 for t, _ in self.received.get(name, []) if t >= since)

    def _ack(self, cmd: int, result: int) -> None:
        self.send(M.MAVLink_command_ack_message(cmd, result, 0, 0, 0, 0))

    def statustext(self, text: str, severity: int = M.MAV_SEVERITY_WARNING) -> None:
        self.send(M.MAVLink_statustext_message(severity, text.encode()))

    def _on_command_long(self, m: Any, t: float) -> None:
        self.commands.append(m)
        self._handle_command(m, t)

    def _handle_command(self, m: Any, t: float) -> None:
        cmd = int(m.command)
        if cmd in self.foreign_ack_first:
            self.send(M.MAVLink_command_ack_message(cmd, M.MAV_RESULT_DENIED, 0, 0, 255, 190))
        if self.drop_commands.get(cmd, 0) > 0:
            self.drop_commands[cmd] -= 1
            return
        if cmd in self.reject_commands:
            self.statustext(f"command {cmd} denied by test")
            self._ack(cmd, self.reject_commands[cmd])
            return
        if cmd in self.in_progress_commands:
            self.in_progress_commands.discard(cmd)
            self._ack(cmd, M.MAV_RESULT_IN_PROGRESS)
            self._after(0.8, lambda: self._handle_command(m, self.clock.now()))
            return
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = m.param1 > 0.5
            self._ack(cmd, M.MAV_RESULT_ACCEPTED)
            self._heartbeat()
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            mode = px4_modes.decode_set_mode(m.param2, m.param3)
            if mode is FlightMode.UNKNOWN:
                self._ack(cmd, M.MAV_RESULT_DENIED)
            elif mode is FlightMode.OFFBOARD and t - self.last_setpoint_t > self.offboard_timeout:
                self.statustext("Switching to Offboard is currently not available")
                self._ack(cmd, M.MAV_RESULT_TEMPORARILY_REJECTED)
            else:
                self.mode = mode
                self._ack(cmd, M.MAV_RESULT_ACCEPTED)
                self._heartbeat()
        elif cmd == M.MAV_CMD_NAV_LAND:
            self.mode = FlightMode.AUTO_LAND
            self._ack(cmd, M.MAV_RESULT_ACCEPTED)
            self._heartbeat()
        elif cmd == M.MAV_CMD_NAV_TAKEOFF:
            self.mode = FlightMode.AUTO_TAKEOFF
            self._ack(cmd, M.MAV_RESULT_ACCEPTED)
            self._heartbeat()
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.message_intervals[int(m.param1)] = float(m.param2)
            self._ack(cmd, M.MAV_RESULT_ACCEPTED)
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            self._ack(cmd, M.MAV_RESULT_ACCEPTED)
            if int(m.param1) == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self.send(
                    M.MAVLink_autopilot_version_message(
                        M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                        | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                        | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                        | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                        0x010E0000,
                        0,
                        0,
                        0,
                        [0] * 8,
                        [0] * 8,
                        [0] * 8,
                        0,
                        0,
                        1,
                    )
                )
        else:
            self._ack(cmd, M.MAV_RESULT_UNSUPPORTED)

    def _on_setup_signing(self, m: Any, t: float) -> None:
        # as PX4: store the key, sign from its initial timestamp on, and drop unsigned input
        # (a FC that already signs only decodes this message when it was signed with its key)
        s = self.mav.signing
        s.secret_key, s.sign_outgoing, s.link_id = bytes(m.secret_key), True, 1
        s.timestamp, s.allow_unsigned_callback = int(m.initial_timestamp), None

    def _after(self, delay_s: float, fn: Callable[[], None]) -> None:
        """Call ``fn`` ``delay_s`` [s] from now on the fake's clock."""

        async def later() -> None:
            await clock_sleep(self.clock, delay_s)
            fn()

        task = asyncio.get_running_loop().create_task(later())
        self._later.add(task)
        task.add_done_callback(self._later.discard)

    def _on_command_int(self, m: Any, t: float) -> None:
        self._on_command_long(m, t)

    def _on_set_attitude_target(self, m: Any, t: float) -> None:
        self.last_setpoint_t = t

    def _on_timesync(self, m: Any, t: float) -> None:
        if m.tc1 == 0:
            self.send(M.MAVLink_timesync_message(int(self.fc_time(t) * 1e9), m.ts1))

    def _on_param_request_read(self, m: Any, t: float) -> None:
        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
        if name in self.params:
            self._param_value(name)

    def _on_param_set(self, m: Any, t: float) -> None:
        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
        self.params[name] = (m.param_value, int(m.param_type))
        self._param_value(name)

    def _param_value(self, name: str) -> None:
        v, ty = self.params[name]
        idx = sorted(self.params).index(name)
        self.send(M.MAVLink_param_value_message(name.encode(), v, ty, len(self.params), idx))

    # -- tx loop ----------------------------------------------------------------------------
    def _heartbeat(self) -> None:
        base = px4_modes.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            px4_modes.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
        )
        self.send(
            M.MAVLink_heartbeat_message(
                M.MAV_TYPE_HEXAROTOR,
                M.MAV_AUTOPILOT_PX4,
                base,
                px4_modes.custom_mode(self.mode),
                M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY,
                3,
            )
        )

    def force_mode(self, mode: FlightMode, reason: str) -> None:
        """The FC changes mode on its own (failsafe), announcing why."""
        self.statustext(reason, M.MAV_SEVERITY_CRITICAL)
        self.mode = mode
        self._heartbeat()

    def _telemetry(self, t: float) -> None:
        t_meas = self.fc_time(t - self.telemetry_latency)
        ms = int(t_meas * 1e3)
        cy, sy = math.cos(self.yaw / 2), math.sin(self.yaw / 2)
        self.send(
            M.MAVLink_attitude_quaternion_message(
                ms, cy, 0.0, 0.0, sy, 0.01, -0.02, 0.03, [0.0] * 4
            )
        )
        self.send(
            M.MAVLink_highres_imu_message(
                int(t_meas * 1e6),
                0.1,
                -0.2,
                -9.81,
                0.01,
                -0.02,
                0.03,
                0.2,
                0.0,
                0.4,
                1013.0,
                0.0,
                10.0,
                25.0,
                0x1FFF,
                0,
            )
        )
        self.send(M.MAVLink_local_position_ned_message(ms, 1.0, 2.0, -3.0, 0.1, 0.2, -0.3))

    async def _run(self) -> None:
        period = 1.0 / self.telem_rate
        t_hb = 0.0
        t_slow = 0.0
        while True:
            t = self.clock.now()
            if t - t_hb >= 1.0 / self.hb_rate:
                t_hb = t
                self._heartbeat()
            if t - t_slow >= 0.2:
                t_slow = t
                self.send(M.MAVLink_extended_sys_state_message(0, M.MAV_LANDED_STATE_ON_GROUND))
                self.send(
                    M.MAVLink_sys_status_message(0, 0, 0, 500, 24200, 1250, 87, 0, 0, 0, 0, 0, 0)
                )
                cells = [4030] * 6 + [0xFFFF] * 4
                self.send(
                    M.MAVLink_battery_status_message(0, 0, 0, 2500, cells, 1250, 100, 0, 86, 0, 0)
                )
            self._telemetry(t)
            if (
                self.mode is FlightMode.OFFBOARD
                and t - self.last_setpoint_t > self.offboard_timeout
            ):
                self.force_mode(FlightMode.AUTO_LOITER, "Offboard signal lost, switching to hold")
            await clock_sleep(self.clock, period)


# ------------------------------------------------------------------------------ helpers --


def run_async(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Run an async test body in a fresh event loop (no asyncio pytest plugin needed)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        return asyncio.run(fn(*args, **kwargs))

    return wrapper


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def wait_event(veh: Any, kind: VehicleEventKind, timeout: float) -> VehicleEvent:
    """The next event of ``kind`` within ``timeout`` [s] of wall time (wall-clock tests)."""
    return await WallPace().event(veh, kind, timeout)


async def wait_until(pred: Callable[[], bool], timeout: float, what: str = "") -> None:
    """Poll ``pred`` for ``timeout`` [s] of wall time (wall-clock tests; a liveness bound)."""
    await WallPace().until(pred, timeout, what)


def level_q(yaw: float = 0.0) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


async def stream_setpoints(
    veh: Any,
    duration: float,
    rate: float = 100.0,
    thrust_N: float = 30.0,
    clock: Clock | None = None,
) -> None:
    """Level setpoints at ``rate`` [Hz] for ``duration`` [s] on ``clock`` (the vehicle's)."""
    clk = clock or veh.clock
    t_end = clk.now() + duration
    while clk.now() < t_end:
        veh.send_attitude_target(level_q(), thrust_N)
        await clock_sleep(clk, 1.0 / rate)


async def bound(veh: Any, connecting: asyncio.Task[None]) -> None:
    """Return once the connecting pymavlink vehicle's link has its socket (or connect ended)."""
    t_end = time.monotonic() + 10.0  # liveness bound: binding a loopback socket
    while veh.link.local_address is None and not connecting.done():
        if time.monotonic() > t_end:
            raise TimeoutError("the vehicle's link did not open")
        await asyncio.sleep(0.001)


def drain_events(veh: Any) -> list[VehicleEventKind]:
    kinds = []
    while not veh._events.empty():
        kinds.append(veh._events.get_nowait().kind)
    return kinds


# ----------------------------------------------------------------------------- targets --


class Target:
    """A flight controller to test against: the fake PX4 on UDP, on the test's clock."""

    name = "fake"
    heartbeat_timeout_s = 1.0  # the fake beats at 10 Hz
    failsafe_reason = "test-induced"
    # On sim time the round trip to the fake is 0: the offset is exact but for the drift fit.
    timesync_tolerance_s = 2e-3
    # On the wall clock: no gross error (a sign or a unit; the FC's offset is 777 s). The fake's
    # clock is the monotonic clock itself, so only the path's delays count.
    wall_timesync_bound_s = 0.1

    def __init__(self) -> None:
        self.fake: FakeAutopilot | None = None

    async def start(self, vehicle_port: int, clock: Clock) -> None:
        self.fake = FakeAutopilot(fc_offset=777.0, fc_drift=60e-6, clock=clock)
        await self.fake.start_udp(("127.0.0.1", vehicle_port))

    def pace(self, clock: VehicleClock, vehicle_addr: tuple[str, int]) -> SimPace:
        """Sim time for this target and a vehicle on ``clock``."""
        assert self.fake is not None
        return SimPace(clock, FakePeer(self.fake), step_s=1e-3)

    async def stop(self) -> None:
        if self.fake is not None:
            await self.fake.stop()

    def go_silent(self) -> None:
        assert self.fake is not None
        self.fake.silent = True

    def resume(self) -> None:
        assert self.fake is not None
        self.fake.silent = False

    def received(self, name: str, since: float = -math.inf) -> list[Any]:
        assert self.fake is not None
        return [m for t, m in self.fake.received.get(name, []) if t >= since]

    def force_failsafe(self) -> None:
        assert self.fake is not None
        self.fake.force_mode(FlightMode.AUTO_LOITER, "Failsafe: test-induced hold")

    def fc_time(self, t_local: float) -> float:
        assert self.fake is not None
        return self.fake.fc_time(t_local)

    def fc_to_local(self, t_fc: float) -> float:
        assert self.fake is not None
        return self.fake.fc_to_local(t_fc)

    def fc_offset_to_us(self) -> float | None:
        return None  # the fake does not run its own TIMESYNC

    def clock_jitter(self, since: float) -> float:
        """Std of (FC − NUC) over the truth pairs since ``since`` [s]: how smooth the FC's clock
        is against ours (0 for the fake and on sim time; the SITL rig paced to the wall clock
        wobbles under CPU load)."""
        pairs = np.asarray(self.clock_pairs(since))
        if len(pairs) < 2:
            return 0.0
        return float(np.std(pairs[:, 1] - pairs[:, 0]))

    def clock_pairs(self, since: float, now: float | None = None) -> list[tuple[float, float]]:
        """(NUC time, FC time) truth pairs since ``since`` [s]."""
        t = now if now is not None else (self.fake.clock.now() if self.fake else since)
        return [(x, self.fc_time(x)) for x in np.linspace(since, t, 50)]


class SimTarget(Target):
    """The SITL flight controller (``sim.fc``) with its stand-in airframe, its clock offset and
    drift known (``FcClock``). On sim time the test steps its rig (:class:`RigPeer`); on the
    wall clock (MAVSDK) the rig runs in a thread paced to the wall clock."""

    name = "sim"
    heartbeat_timeout_s = 2.5  # PX4 beats at 1 Hz
    failsafe_reason = "RC override"
    # The FC answers at its 250 Hz tick: a request that waits up to 4 ms for the FC's poll is
    # answered with the FC's time at the poll, and the midpoint rule is off by up to half that.
    timesync_tolerance_s = 2.5e-3
    # The rig paced to the wall clock falls behind it when the machine cannot run its physics in
    # real time (its clock then runs slow, then catches up): no gross error (the offset is
    # 1234.5 s), nothing finer.
    wall_timesync_bound_s = 10.0

    def __init__(self) -> None:
        super().__init__()
        self.rig: Any = None
        self._stop: threading.Event | None = None
        self._thread: threading.Thread | None = None
        self._rx: list[tuple[float, Any]] = []
        self._pairs: deque[tuple[float, float]] = deque(maxlen=20000)
        self._clock: Clock | None = None
        self.peer: RigPeer | None = None

    async def start(self, vehicle_port: int, clock: Clock) -> None:
        from sim.fc.clock import FcClock
        from sim.fc.rig import FcRig

        self._clock = clock
        self.rig = FcRig(client_port=vehicle_port, clock=FcClock(offset_s=1234.5, drift_ppm=40.0))
        self.rig.fc._listeners.append(self._record)  # test-side tap on what the FC parsed
        if isinstance(clock, MonotonicClock):
            self._run()

    def pace(self, clock: VehicleClock, vehicle_addr: tuple[str, int]) -> SimPace:
        self.rig.expect_from(vehicle_addr, lambda: clock.lockstep.sent_count)
        self.peer = RigPeer(self.rig, vehicle_addr)
        return SimPace(clock, self.peer, step_s=self.rig.dt)

    def _record(self, msg: Any) -> None:  # inside poll_io of the current tick
        assert self._clock is not None
        t = self._clock.now()
        self._rx.append((t, msg))
        if self.peer is None:
            # The paced rig lags the wall clock by a varying amount: keep (wall, FC) pairs taken
            # right here as the truth to compare with.
            self._pairs.append((t, float(self.rig.fc.fc_time())))

    def _run(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self.rig.run_realtime, args=(600.0, self._stop), daemon=True
        )
        self._thread.start()

    def _halt(self) -> None:
        if self._stop is not None and self._thread is not None:
            self._stop.set()
            self._thread.join(5.0)
            self._thread = None

    async def stop(self) -> None:
        self._halt()
        if self.rig is not None:
            self.rig.close()

    def go_silent(self) -> None:
        if self.peer is not None:
            self.peer.frozen = True  # the FC stops: no heartbeat, no streams
        else:
            self._halt()

    def resume(self) -> None:
        if self.peer is not None:
            self.peer.frozen = False
        else:
            self._run()

    def received(self, name: str, since: float = -math.inf) -> list[Any]:
        return [m for t, m in list(self._rx) if t >= since and m.get_type() == name]

    def force_failsafe(self) -> None:
        self.rig.fc.rc_override(True)  # the pilot takes over: PX4 leaves OFFBOARD

    def clock_pairs(self, since: float, now: float | None = None) -> list[tuple[float, float]]:
        if self.peer is not None:
            return super().clock_pairs(since, now if now is not None else self._clock_now())
        return [(t, f) for t, f in list(self._pairs) if t >= since]

    def _clock_now(self) -> float:
        assert self._clock is not None
        return self._clock.now()

    def fc_offset_to_us(self) -> float | None:
        """The FC's own TIMESYNC estimate of (our clock − its clock) [s] (it maps vision usec)."""
        off = self.rig.fc.ts_offset_ns
        return None if off is None else float(off) * 1e-9

    def fc_time(self, t_local: float) -> float:
        if self.peer is not None:  # sim time: the NUC clock is NUC_T0_S + world time, exactly
            return float(self.rig.fc.clock.device_time(t_local - NUC_T0_S))
        t, f = min(list(self._pairs), key=lambda pr: abs(pr[0] - t_local))
        return f + (t_local - t)

    def fc_to_local(self, t_fc: float) -> float:
        if self.peer is not None:
            return float(self.rig.fc.clock.world_time(t_fc)) + NUC_T0_S
        t, f = min(list(self._pairs), key=lambda pr: abs(pr[1] - t_fc))
        return t + (t_fc - f)


TARGETS: dict[str, Callable[[], Target]] = {"fake": Target}
try:
    import sim.fc.rig  # noqa: F401

    TARGETS["sim"] = SimTarget
except ImportError:  # the SITL FC is optional for this suite
    pass


def make_vehicle(
    backend: str, port: int, heartbeat_timeout_s: float = 1.0, clock: Clock | None = None, **kw: Any
) -> Any:
    if backend == "pymavlink":
        from drivers.vehicle.pymavlink_backend import PymavlinkVehicle

        return PymavlinkVehicle(
            url=f"udpin:127.0.0.1:{port}",
            heartbeat_timeout_s=heartbeat_timeout_s,
            clock=clock,
            **kw,
        )
    if backend == "mavsdk":
        from drivers.vehicle.mavsdk_backend import MavsdkVehicle

        return MavsdkVehicle(
            url=f"udpin://127.0.0.1:{port}",
            heartbeat_timeout_s=heartbeat_timeout_s,
            clock=clock,
            **kw,
        )
    raise ValueError(backend)


BACKENDS = ["pymavlink"]
if os.environ.get("AEROGRASP_SKIP_MAVSDK") != "1":
    try:
        import drivers.vehicle.mavsdk_backend  # noqa: F401

        BACKENDS.append("mavsdk")
    except ImportError:
        pass

# Backends the test can run on sim time: pymavlink's link is on the event loop, all its timers on
# the injected clock. MAVSDK runs its own threads on the wall clock: it gets the wall clock.
SIM_TIME_BACKENDS = {"pymavlink"}


@contextlib.asynccontextmanager
async def session(
    backend: str, target_name: str, wall: bool = False, **kw: Any
) -> AsyncIterator[tuple[Any, Target, Pace]]:
    """A connected vehicle, its target FC and the time they share: sim time for a backend in
    :data:`SIM_TIME_BACKENDS` (unless ``wall``), else the wall clock."""
    port = free_udp_port()
    target = TARGETS[target_name]()
    sim = backend in SIM_TIME_BACKENDS and not wall
    clock: Clock = VehicleClock() if sim else MonotonicClock()
    if not sim:  # the backend's own waits, generous on a loaded machine
        kw.setdefault("mode_confirm_timeout_s", wall_limit(2.5))
        kw.setdefault("command_timeout_s", wall_limit(2.0))
    veh = make_vehicle(backend, port, target.heartbeat_timeout_s, clock=clock, **kw)
    pace: Pace
    if sim:
        assert isinstance(clock, VehicleClock)
        task = asyncio.create_task(veh.connect(timeout=8.0))
        await bound(veh, task)  # the FC's first datagrams must find the socket: they are counted
        await target.start(port, clock)
        pace = target.pace(clock, ("127.0.0.1", port))
        connect: Awaitable[None] = pace.run(task, 10.0)
    else:
        pace = WallPace()
        # The vehicle listens first (udpin), then the FC starts sending to it.
        task = asyncio.create_task(veh.connect(timeout=wall_limit(8.0)))
        await asyncio.sleep(0.05)
        await target.start(port, clock)
        connect = task
    try:
        await connect
        yield veh, target, pace
    finally:
        with contextlib.suppress(Exception):
            await veh.close()
        await target.stop()


# The SITL FC runs its physics in Python beside the vehicle: a few s per test.
params = pytest.mark.parametrize(
    ("backend", "target"),
    [
        pytest.param(b, t, marks=[pytest.mark.slow] if t == "sim" else [])
        for b in BACKENDS
        for t in TARGETS
    ],
)


# ------------------------------------------------------------------------------- suite --


@params
@pytest.mark.timeout(120)
@run_async
async def test_connect_and_telemetry(backend: str, target: str) -> None:
    async with session(backend, target) as (veh, tgt, pace):
        t_start = pace.now()
        ev = await pace.event(veh, VehicleEventKind.LINK_UP, 3.0)
        assert ev.kind is VehicleEventKind.LINK_UP
        await pace.until(
            lambda: (
                veh.telemetry.attitude is not None
                and veh.telemetry.local_position is not None
                and veh.telemetry.imu is not None
            ),
            5.0,
            "telemetry",
        )
        await pace.sleep(1.0)  # let the clock offset converge
        now = pace.now()
        st = veh.telemetry.status
        assert st is not None and st.armed is False
        att = veh.telemetry.attitude
        assert np.isclose(np.linalg.norm(att.q_IB), 1.0)
        lp = veh.telemetry.local_position
        assert lp.p_I.shape == (3,) and np.all(np.isfinite(lp.p_I))
        stamps = (att.stamp, lp.stamp, veh.telemetry.imu.stamp)
        for s in stamps:  # measured in the past, on the FC clock mapped onto ours
            assert s.t_local <= now + 1e-6
        if not pace.sim:  # a loaded machine delays the wall path: only the sign and magnitude
            for s in stamps:
                assert s.t_local == pytest.approx(
                    tgt.fc_to_local(s.t_source), abs=tgt.wall_timesync_bound_s
                )
            return
        tol = 2 * tgt.timesync_tolerance_s
        for s in stamps:
            assert now - 0.1 < s.t_local  # recent: the streams run at ≥ 10 Hz of sim time
            assert s.t_local == pytest.approx(tgt.fc_to_local(s.t_source), abs=tol)
        assert tgt.clock_jitter(t_start) == pytest.approx(0.0, abs=1e-4)  # exact truth


@params
@pytest.mark.timeout(120)
@run_async
async def test_timesync_offset_error(backend: str, target: str) -> None:
    async with session(backend, target) as (veh, tgt, pace):
        await pace.sleep(1.0)
        t0 = pace.now()
        await pace.sleep(1.0)
        errs = [veh.fc_time(t) - f for t, f in tgt.clock_pairs(t0, pace.now())]
        assert len(errs) >= (20 if pace.sim else 1)  # a starved paced rig parses few messages
        e = np.abs(np.asarray(errs))
        print(
            f"\n[{backend}/{target}] TIMESYNC offset error vs the FC's known clock: "
            f"mean {np.mean(errs) * 1e6:+.0f} us, median |err| {np.median(e) * 1e6:.0f} us, "
            f"max {e.max() * 1e6:.0f} us ({'sim time' if pace.sim else 'wall clock'})"
        )
        if pace.sim:
            assert float(np.max(e)) < tgt.timesync_tolerance_s
        else:  # the wall path under load: no gross error
            assert float(np.median(e)) < tgt.wall_timesync_bound_s


@params
@pytest.mark.timeout(120)
@run_async
async def test_arm_and_offboard_needs_setpoints(backend: str, target: str) -> None:
    async with session(backend, target) as (veh, _tgt, pace):
        await pace.run(veh.arm(), 5.0)
        await pace.until(lambda: veh.telemetry.status.armed, 3.0, "armed")
        with pytest.raises(CommandRejected):
            await pace.run(veh.set_mode(FlightMode.OFFBOARD), 5.0)
        stream = asyncio.create_task(stream_setpoints(veh, 30.0, thrust_N=10.0))
        await pace.sleep(0.3)
        await pace.run(veh.set_mode(FlightMode.OFFBOARD), 5.0)
        assert veh.telemetry.status.mode is FlightMode.OFFBOARD
        stream.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await stream
        await pace.run(veh.disarm(force=True), 5.0)
        assert not veh.telemetry.status.armed


@params
@pytest.mark.timeout(120)
@run_async
async def test_attitude_setpoints_and_com_offset_reach_fc(backend: str, target: str) -> None:
    async with session(backend, target) as (veh, tgt, pace):
        q = np.array([math.cos(0.2), 0.0, math.sin(0.2), 0.0])  # 0.4 rad pitch
        t0 = pace.now()
        n_offered = 0
        while pace.now() - t0 < 1.0:
            veh.send_attitude_target(q, 40.0)
            veh.send_com_offset(np.array([0.01, -0.02, 0.05]))
            n_offered += 1
            await pace.sleep(0.01)
        await pace.sleep(0.1)
        sps = tgt.received("SET_ATTITUDE_TARGET", since=t0)
        print(
            f"\n[{backend}/{target}] setpoints at the FC: {len(sps)} in 1 s "
            f"({n_offered} offered, 100 Hz configured)"
        )
        if pace.sim:  # one per offer (each slot free), then hold-last repeats for 0.25 s
            assert n_offered <= len(sps) <= n_offered + 26
        else:
            assert len(sps) >= 1  # a starved process still gets one through
        last = sps[-1]
        assert np.allclose(list(last.q), q, atol=1e-4)
        assert last.type_mask & 0b111 == 0b111  # roll/pitch (and, not given, yaw) rates masked
        assert last.thrust == pytest.approx(normalized(veh.thrust_map, 40.0)[0], abs=1e-6)
        coms = [
            m for m in tgt.received("DEBUG_VECT", since=t0) if str(m.name).rstrip("\0") == "COM_OFS"
        ]
        assert coms, "no DEBUG_VECT COM_OFS"
        c = coms[-1]
        assert (c.x, c.y, c.z) == pytest.approx((0.01, -0.02, 0.05), abs=1e-6)
        if pace.sim:  # every CoM offset reaches the FC (one per call, not rate limited)
            assert len(coms) == n_offered


@params
@pytest.mark.timeout(120)
@run_async
async def test_mode_change_detection(backend: str, target: str) -> None:
    async with session(backend, target) as (veh, tgt, pace):
        await pace.run(veh.arm(), 5.0)
        stream = asyncio.create_task(stream_setpoints(veh, 60.0, thrust_N=10.0))
        await pace.sleep(0.3)
        await pace.run(veh.set_mode(FlightMode.OFFBOARD), 5.0)
        # we leave OFFBOARD ourselves: not a failsafe
        await pace.run(veh.set_mode(FlightMode.AUTO_LOITER), 5.0)
        await pace.run(veh.set_mode(FlightMode.OFFBOARD), 5.0)
        kinds = drain_events(veh)
        assert VehicleEventKind.MODE_CHANGED in kinds
        assert VehicleEventKind.LEFT_OFFBOARD not in kinds
        tgt.force_failsafe()
        ev = await pace.event(veh, VehicleEventKind.LEFT_OFFBOARD, 4.0)
        assert veh.telemetry.status.mode is not FlightMode.OFFBOARD
        if pace.sim:
            assert tgt.failsafe_reason in ev.detail
        else:
            # MAVSDK hands STATUSTEXT and HEARTBEAT over on different plugin callbacks: on a
            # loaded machine the reason may come after the mode change, but it comes.
            assert "FC switched to" in ev.detail
            await pace.until(
                lambda: tgt.failsafe_reason in veh._last_statustext,
                5.0,
                "the failsafe's STATUSTEXT",
            )
        stream.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await stream


@params
@pytest.mark.timeout(120)
@run_async
async def test_vision_pose_reaches_fc_rate_limited(backend: str, target: str) -> None:
    async with session(backend, target) as (veh, tgt, pace):
        await pace.sleep(0.5)  # TIMESYNC both ways
        t0 = pace.now()
        while pace.now() - t0 < 1.0 - 1e-9:  # mocap at 200 Hz
            veh.send_vision_pose(pace.now(), np.array([0.1, -0.2, -0.3]), level_q(0.25))
            await pace.sleep(0.005)
        await pace.sleep(0.1)
        ours = [
            m
            for m in tgt.received("VISION_POSITION_ESTIMATE", since=t0)
            if m.get_srcComponent() != 197
        ]  # the SITL rig's own forwarder is comp 197
        print(
            f"\n[{backend}/{target}] VISION_POSITION_ESTIMATE at the FC: {len(ours)} in 1 s "
            f"(30 Hz configured, 200 Hz offered)"
        )
        # 30 Hz: one per 1/30 s slot over the 1 s of offers, the last pending one flushed after
        # it. Never more on any machine (the limiter counts on the vehicle's clock); on sim time
        # exactly the slots.
        assert len(ours) <= 32
        if pace.sim:
            assert 30 <= len(ours) <= 31
        else:
            assert len(ours) >= 1
        m = ours[-1]
        assert (m.x, m.y, m.z) == pytest.approx((0.1, -0.2, -0.3), abs=1e-6)
        assert m.yaw == pytest.approx(0.25, abs=1e-6)
        off = tgt.fc_offset_to_us()
        if off is not None and pace.sim:
            # the FC synced to us (we answer its TIMESYNC): usec maps to its clock
            t = m.usec * 1e-6
            assert tgt.fc_to_local(t - off) == pytest.approx(t, abs=2 * tgt.timesync_tolerance_s)


@params
@pytest.mark.timeout(120)
@run_async
async def test_link_loss_and_recovery(backend: str, target: str) -> None:
    async with session(backend, target) as (veh, tgt, pace):
        await pace.event(veh, VehicleEventKind.LINK_UP, 3.0)
        t_hb = veh.telemetry.last_heartbeat_local
        tgt.go_silent()
        await pace.event(veh, VehicleEventKind.LINK_LOST, tgt.heartbeat_timeout_s + 3.0)
        if pace.sim:  # the watchdog (20 Hz) fires once the timeout has passed since the last beat
            dt = pace.now() - t_hb
            assert tgt.heartbeat_timeout_s < dt <= tgt.heartbeat_timeout_s + 0.05 + 1e-6
        tgt.resume()
        await pace.event(veh, VehicleEventKind.LINK_UP, 5.0)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.timeout(60)
@run_async
async def test_connect_times_out_without_fc(backend: str) -> None:
    if backend in SIM_TIME_BACKENDS:
        clock = VehicleClock()
        veh = make_vehicle(backend, free_udp_port(), clock=clock)
        pace: Pace = SimPace(clock, None)
        t0 = pace.now()
        with pytest.raises(DeviceTimeout):
            await pace.run(veh.connect(timeout=0.5), 5.0)
        assert pace.now() - t0 == pytest.approx(0.5, abs=2e-3)  # the timeout, on sim time
    else:
        veh = make_vehicle(backend, free_udp_port())
        with pytest.raises(DeviceTimeout):
            await asyncio.wait_for(veh.connect(timeout=0.5), wall_limit(0.5))
    await veh.close()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.timeout(60)
@run_async
async def test_setpoint_latency_to_fc(backend: str) -> None:
    """Call → arrival of SET_ATTITUDE_TARGET at the fake FC: on sim time a setpoint whose slot is
    free leaves at once (latency 0); on the wall clock the latency is printed, not asserted."""
    async with session(backend, "fake") as (veh, tgt, pace):
        assert tgt.fake is not None
        sent: dict[int, float] = {}
        for k in range(200):
            yaw = 1e-3 * (k + 1)  # tag each setpoint by its yaw
            sent[k] = pace.now()
            veh.send_attitude_target(level_q(yaw), 30.0)
            await pace.sleep(0.01)
        await pace.sleep(0.1)
        lat = []
        for t_rx, m in tgt.fake.received.get("SET_ATTITUDE_TARGET", []):
            yaw = 2.0 * math.atan2(m.q[3], m.q[0])
            k = round(yaw / 1e-3) - 1
            if k in sent and abs(yaw - 1e-3 * (k + 1)) < 2e-4:
                lat.append(t_rx - sent.pop(k))  # first arrival of each
        a = np.asarray(lat) * 1e3
        print(
            f"\n[{backend}] setpoint call→FC latency ({'sim' if pace.sim else 'wall'}): "
            f"median {np.median(a):.2f} ms, p99 {np.percentile(a, 99):.2f} ms over {len(a)}"
        )
        if pace.sim:
            assert len(lat) == 200 and float(np.max(a)) == 0.0
        else:
            assert len(lat) >= 100  # they arrive (MAVSDK may drop behind a starved sender)


@params
@pytest.mark.timeout(120)
@run_async
async def test_params_roundtrip(backend: str, target: str) -> None:
    async with session(backend, target) as (veh, _tgt, pace):
        u0 = float(await pace.run(veh.get_param("MPC_THR_HOVER"), 10.0))
        assert 0.05 < u0 < 0.9
        await pace.run(veh.set_param("MPC_THR_HOVER", 0.41), 10.0)
        v = await pace.run(veh.get_param("MPC_THR_HOVER"), 10.0)
        assert float(v) == pytest.approx(0.41, abs=1e-6)


@pytest.mark.parametrize("target", list(TARGETS))
@pytest.mark.timeout(120)
@run_async
async def test_wall_clock_path_outcomes(target: str) -> None:
    """The pymavlink backend on the NUC's monotonic clock (the hardware path), against the fake
    and the SITL FC paced to the wall clock: connect, telemetry, arm, offboard with setpoints,
    a parameter — outcomes only, with generous bounds (the timing is the sim-time tests')."""
    async with session(
        "pymavlink", target, wall=True, command_timeout_s=2.0, mode_confirm_timeout_s=10.0
    ) as (veh, tgt, pace):
        assert isinstance(veh.clock, MonotonicClock)
        await pace.until(lambda: veh.telemetry.attitude is not None, 5.0, "telemetry")
        assert float(await pace.run(veh.get_param("MPC_THR_HOVER"), 10.0)) > 0.0
        await pace.run(veh.arm(), 10.0)
        stream = asyncio.create_task(stream_setpoints(veh, 600.0, thrust_N=10.0))
        await pace.sleep(0.3)
        await pace.run(veh.set_mode(FlightMode.OFFBOARD), 10.0)
        assert veh.telemetry.status.mode is FlightMode.OFFBOARD
        assert tgt.received("SET_ATTITUDE_TARGET")
        stream.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await stream
        await pace.run(veh.disarm(force=True), 10.0)
        assert not veh.telemetry.status.armed
