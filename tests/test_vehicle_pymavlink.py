"""pymavlink backend: behaviour the contract does not cover, over real UDP loopback and a real pty.

The backend and the fake PX4 (or the SITL FC's rig) run on sim time the test advances
(``vehicle_time.SimPace``), so rates, rate limits, time-sync errors and timeouts are asserted
exactly; the serial and udpout tests keep the wall-clock (hardware) path, outcomes only."""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import struct
import time
from collections.abc import AsyncIterator
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M
from test_vehicle_contract import (
    FakeAutopilot,
    bound,
    free_udp_port,
    level_q,
    run_async,
    stream_setpoints,
    wait_until,
)
from vehicle_helpers import fake_on_pty, fc_time_error, running, status_of, stream_vision
from vehicle_time import FakePeer, RigPeer, SimPace, VehicleClock, wall_limit

from bridge.core.thrust_curve import HoverThrustCurve
from bridge.errors import CommandRejected, ConfigError, DeviceTimeout, InvalidInputError
from bridge.types import FlightMode, VehicleEventKind
from drivers import registry
from drivers.vehicle import mavlink_link as ml
from drivers.vehicle.pymavlink_backend import PymavlinkVehicle
from drivers.vehicle.thrust import as_thrust_map, normalized


@contextlib.asynccontextmanager
async def connected(
    fake_kw: dict[str, Any] | None = None, timeout: float = 3.0, **kw: Any
) -> AsyncIterator[tuple[PymavlinkVehicle, FakeAutopilot, SimPace]]:
    """A pymavlink vehicle connected to a fake PX4 (``FakeAutopilot(**fake_kw)``), both on sim
    time (``vehicle_time.SimPace``): what they do is the same on an idle and a loaded machine."""
    clock = VehicleClock()
    fake = FakeAutopilot(clock=clock, **(fake_kw or {}))
    veh = PymavlinkVehicle(url="udpin:127.0.0.1:0", clock=clock, **kw)  # ephemeral port
    task = asyncio.create_task(veh.connect(timeout=timeout))
    await bound(veh, task)
    if veh.link.local_address is not None:
        await fake.start_udp(("127.0.0.1", veh.link.local_address[1]))
    pace = SimPace(clock, FakePeer(fake))
    async with running(veh, fake, pace.run(task, timeout + 1.0)):
        yield veh, fake, pace


def test_parse_url() -> None:
    assert ml.parse_url("udpin:127.0.0.1:14540") == ml.LinkUrl("udpin", "127.0.0.1", 14540)
    assert ml.parse_url("udpin://127.0.0.1:14540").port == 14540
    assert ml.parse_url("udpout:127.0.0.1:14580").kind == "udpout"
    u = ml.parse_url("/dev/ttyACM0", baud=57600)
    assert (u.kind, u.device, u.baud) == ("serial", "/dev/ttyACM0", 57600)
    assert ml.parse_url("serial:/dev/ttyUSB1:921600").device == "/dev/ttyUSB1"
    for bad in ("tcp:1.2.3.4:5", "udpin:127.0.0.1", "udpin:127.0.0.1:x", "serial:/dev/x:fast"):
        with pytest.raises(ConfigError):
            ml.parse_url(bad)


def test_registry_and_config_errors() -> None:
    assert registry.lookup("vehicle", "pymavlink") is PymavlinkVehicle
    with pytest.raises(ConfigError):
        PymavlinkVehicle(setpoint_rate_hz=0.1)
    with pytest.raises(ConfigError):
        PymavlinkVehicle(vision_message="mocap")
    with pytest.raises(ConfigError):
        PymavlinkVehicle(signing_key=b"short")


def test_euler_and_covariance() -> None:
    r, p, y = 0.1, -0.2, 2.5
    cr, sr, cp, sp, cy, sy = (
        math.cos(r / 2),
        math.sin(r / 2),
        math.cos(p / 2),
        math.sin(p / 2),
        math.cos(y / 2),
        math.sin(y / 2),
    )
    q = [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]
    assert ml.quat_to_euler_zyx(q) == pytest.approx((r, p, y), abs=1e-12)
    cov = ml.vision_covariance_ut21(1e-4, 4e-4)
    # upper triangle row-major: the diagonal of row i sits at sum_{k<i} (6-k)
    diag = [sum(6 - k for k in range(i)) for i in range(6)]
    assert [cov[i] for i in diag] == [1e-4] * 3 + [4e-4] * 3
    assert sum(cov) == pytest.approx(3 * 1e-4 + 3 * 4e-4)


def test_thrust_map_adapts_curves() -> None:
    c = HoverThrustCurve(mass_kg=5.0, hover_thrust=0.4, g=10.0)
    m = as_thrust_map(c)
    u, sat = normalized(m, 50.0)
    assert u == pytest.approx(0.4) and not sat
    assert normalized(m, 500.0) == (1.0, True)
    c.hover_thrust = 0.5  # the estimator's update reaches the backend (same object)
    assert normalized(m, 50.0)[0] == pytest.approx(0.5)
    assert normalized(lambda f: f / 100.0, 50.0) == (0.5, False)
    assert normalized(lambda f: -1.0, 0.0) == (0.0, True)
    with pytest.raises(ConfigError):
        normalized(lambda f: math.nan, 1.0)
    with pytest.raises(ConfigError):
        as_thrust_map(3.0)
    default = as_thrust_map(None, hover_thrust=0.37)
    assert normalized(default, (3.0 + 1.5) * 9.80665)[0] == pytest.approx(0.37)


# --------------------------------------------------------------------------------- timing --


@pytest.mark.timeout(60)
@run_async
async def test_timesync_maps_fc_stamps_onto_nuc_clock() -> None:
    fake_kw = {"fc_offset": 8123.25, "fc_drift": 80e-6, "telemetry_latency": 0.004}
    async with connected(fake_kw) as (veh, fake, pace):
        err = await fc_time_error(veh, fake, pace)
        print(
            f"\nTIMESYNC offset error vs fake FC clock (sim time): max |err| = {err * 1e6:.1f} us"
        )
        # The fake answers at once (round trip 0 on sim time): what is left is the filter's.
        assert err < 1e-4
        # A sample measured 4 ms before it was sent is stamped 4 ms before its arrival.
        att = veh.telemetry.attitude
        assert att is not None
        true_local = fake.fc_to_local(att.stamp.t_source)
        assert att.stamp.t_local == pytest.approx(true_local, abs=1e-4)
        assert veh.counters.timesync_sent == pytest.approx(10 * (pace.t - 0.0), abs=2)  # 10 Hz


@pytest.mark.timeout(60)
@run_async
async def test_setpoint_stream_rate_mask_thrust_and_hold() -> None:
    curve = HoverThrustCurve(mass_kg=5.0, hover_thrust=0.5, g=10.0)
    async with connected(thrust_curve=curve, setpoint_rate_hz=100.0, setpoint_hold_s=0.2) as (
        veh,
        fake,
        pace,
    ):
        # the controller calls at 250 Hz: the link carries 100 Hz, newest wins
        t0 = pace.now()
        await pace.run(stream_setpoints(veh, 1.0, rate=250.0, thrust_N=25.0), 2.0)
        t_stop = pace.now()
        n = fake.count("SET_ATTITUDE_TARGET", since=t0)
        print(f"\nsetpoints at the FC: {n} in 1 s of sim time (offered 250/s, configured 100/s)")
        assert 99 <= n <= 101
        assert veh.counters.setpoints_superseded >= 140  # 250 offered, 100 slots
        last = fake.received["SET_ATTITUDE_TARGET"][-1][1]
        assert last.type_mask == ml.IGNORE_ROLL_RATE | ml.IGNORE_PITCH_RATE | ml.IGNORE_YAW_RATE
        assert last.thrust == pytest.approx(0.25)
        assert list(last.q) == pytest.approx(list(level_q()))
        # stop calling: the last setpoint is repeated for hold_s, then silence (FC failsafe)
        await pace.sleep(0.5)
        t_last = fake.received["SET_ATTITUDE_TARGET"][-1][0]
        # repeats fill missed slots, one per 2 ticks (1.5 periods), within hold_s of the last call
        assert 0.2 - 0.03 < t_last - t_stop <= 0.2 + 1e-9
        assert veh.counters.setpoints_repeated > 5
        # yaw rate given → unmasked; thrust saturates at 1
        veh.send_attitude_target(level_q(), 500.0, yaw_rate=0.3)
        await pace.sleep(0.05)
        m = fake.received["SET_ATTITUDE_TARGET"][-1][1]
        assert m.type_mask == ml.IGNORE_ROLL_RATE | ml.IGNORE_PITCH_RATE
        assert m.body_yaw_rate == pytest.approx(0.3) and m.thrust == 1.0
        assert veh.counters.thrust_saturated == 1


@pytest.mark.timeout(60)
@run_async
async def test_setpoint_stream_250hz_capable() -> None:
    async with connected(setpoint_rate_hz=250.0) as (veh, fake, pace):
        t0 = pace.now()
        await pace.run(stream_setpoints(veh, 1.0, rate=250.0), 2.0)
        n = fake.count("SET_ATTITUDE_TARGET", since=t0)
        ts = np.diff([t for t, _ in fake.received["SET_ATTITUDE_TARGET"] if t >= t0])
        print(
            f"\nsetpoints at the FC with setpoint_rate_hz=250: {n} in 1 s of sim time; "
            f"inter-arrival median {np.median(ts) * 1e3:.2f} ms, max {ts.max() * 1e3:.2f} ms"
        )
        assert 249 <= n <= 251
        assert float(np.median(ts)) == pytest.approx(0.004, abs=1e-6)


@pytest.mark.timeout(60)
@run_async
async def test_setpoint_input_validation() -> None:
    async with connected() as (veh, fake, pace):
        with pytest.raises(InvalidInputError):
            veh.send_attitude_target(np.array([1.0, 0, 0, math.nan]), 10.0)
        with pytest.raises(InvalidInputError):
            veh.send_attitude_target(np.array([2.0, 0, 0, 0]), 10.0)
        with pytest.raises(InvalidInputError):
            veh.send_attitude_target(level_q(), -1.0)
        with pytest.raises(InvalidInputError):
            veh.send_com_offset(np.array([0.0, math.inf, 0.0]))
        await pace.sleep(0.05)
        assert fake.count("SET_ATTITUDE_TARGET") == 0


@pytest.mark.timeout(60)
@run_async
async def test_vision_rate_limited_fc_time_and_odometry_option() -> None:
    async with connected({"fc_offset": 321.0}, vision_rate_hz=30.0, vision_time_base="fc") as (
        veh,
        fake,
        pace,
    ):
        await pace.sleep(0.3)
        # mocap at 240 Hz, each pose measured 10 ms before it is sent
        t0, stamps = await stream_vision(
            veh,
            pace,
            np.array([1.0, -2.0, -1.5]),
            level_q(0.7),
            age_s=0.01,
            pos_var=1e-4,
            ang_var=4e-4,
        )
        vis = [m for t, m in fake.received.get("VISION_POSITION_ESTIMATE", []) if t >= t0]
        print(
            f"\nVISION_POSITION_ESTIMATE at the FC: {len(vis)} in 1 s of sim time from "
            f"{len(stamps)} poses"
        )
        assert 30 <= len(vis) <= 31  # the 1/30 s slots of 1 s, the last pending one flushed
        m = vis[-1]
        assert (m.x, m.y, m.z) == pytest.approx((1.0, -2.0, -1.5))
        assert m.yaw == pytest.approx(0.7) and m.roll == pytest.approx(0.0, abs=1e-9)
        assert m.covariance[0] == pytest.approx(1e-4) and m.covariance[20] == pytest.approx(4e-4)
        # usec is FC time of the pose's measurement (within TIMESYNC accuracy)
        t_fc = m.usec * 1e-6
        assert min(abs(t_fc - fake.fc_time(t)) for t in stamps) < 1e-4
        assert veh.counters.vision_superseded > 100

    async with connected(vision_message="odometry") as (veh, fake, pace):
        await pace.sleep(0.3)
        veh.vision_reset()
        veh.send_vision_pose(pace.now(), np.zeros(3), level_q(0.2))
        await pace.sleep(0.1)
        od = fake.received["ODOMETRY"][-1][1]
        assert od.frame_id == M.MAV_FRAME_LOCAL_FRD
        assert od.estimator_type == M.MAV_ESTIMATOR_TYPE_VISION
        assert list(od.q) == pytest.approx(list(level_q(0.2)))
        assert od.reset_counter == 1
        # default time base: the NUC clock (PX4 maps it through its own TIMESYNC)
        t = pace.now()
        await pace.sleep(0.05)
        veh.send_vision_pose(t, np.zeros(3), level_q())
        await pace.sleep(0.05)
        assert fake.received["ODOMETRY"][-1][1].time_usec == int(t * 1e6)


@pytest.mark.timeout(60)
@run_async
async def test_com_offset_debug_vect() -> None:
    async with connected() as (veh, fake, pace):
        t = pace.now()
        veh.send_com_offset(np.array([0.012, -0.003, 0.081]))
        await pace.sleep(0.05)
        m = fake.received["DEBUG_VECT"][-1][1]
        assert m.name == "COM_OFS"
        assert (m.x, m.y, m.z) == pytest.approx((0.012, -0.003, 0.081))
        assert m.time_usec == int(t * 1e6)  # NUC time of the call


# ------------------------------------------------------------------------------- commands --


@pytest.mark.timeout(60)
@run_async
async def test_command_retry_timeout_rejection_in_progress() -> None:
    async with connected(command_timeout_s=0.2, command_retries=2) as (veh, fake, pace):
        fake.drop_commands[M.MAV_CMD_COMPONENT_ARM_DISARM] = 2  # two lost, the third gets through
        t0 = pace.now()
        await pace.run(veh.arm(), 5.0)
        assert pace.now() - t0 == pytest.approx(0.4, abs=2e-3)  # two timeouts, then the ACK
        assert status_of(veh).armed
        assert veh.counters.command_retries == 2
        arms = [c for c in fake.commands if c.command == M.MAV_CMD_COMPONENT_ARM_DISARM]
        assert [c.confirmation for c in arms] == [0, 1, 2]

        fake.drop_commands[M.MAV_CMD_NAV_LAND] = 99
        t0 = pace.now()
        with pytest.raises(DeviceTimeout):
            await pace.run(veh.land(), 5.0)
        assert pace.now() - t0 == pytest.approx(0.6, abs=2e-3)  # 3 tries of 0.2 s

        # a DENIED addressed to another GCS (shared link) is not our answer
        fake.foreign_ack_first.add(M.MAV_CMD_DO_SET_MODE)
        await pace.run(veh.set_mode(FlightMode.AUTO_LOITER), 5.0)
        fake.reject_commands[M.MAV_CMD_COMPONENT_ARM_DISARM] = M.MAV_RESULT_DENIED
        with pytest.raises(CommandRejected, match="denied"):
            await pace.run(veh.disarm(), 5.0)
        assert status_of(veh).armed  # nothing changed

        del fake.reject_commands[M.MAV_CMD_COMPONENT_ARM_DISARM]
        fake.in_progress_commands.add(M.MAV_CMD_COMPONENT_ARM_DISARM)
        n0 = len(fake.commands)
        t0 = pace.now()
        await pace.run(veh.disarm(), 5.0)  # IN_PROGRESS, ACCEPTED 0.8 s later: no resend
        assert len(fake.commands) - n0 == 1
        assert pace.now() - t0 == pytest.approx(0.8, abs=2e-3)
        assert not status_of(veh).armed

        await pace.run(veh.takeoff(), 5.0)
        assert status_of(veh).mode is FlightMode.AUTO_TAKEOFF
        # message intervals were requested on connect
        await pace.until(
            lambda: M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION in fake.message_intervals,
            2.0,
            "SET_MESSAGE_INTERVAL",
        )
        assert fake.message_intervals[M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION] == pytest.approx(1e4)


@pytest.mark.timeout(60)
@run_async
async def test_left_offboard_only_when_not_asked() -> None:
    async with connected() as (veh, fake, pace):
        await pace.run(veh.arm(), 5.0)
        stream = asyncio.create_task(stream_setpoints(veh, 5.0))
        await pace.sleep(0.2)
        await pace.run(veh.set_mode(FlightMode.OFFBOARD), 5.0)
        await pace.run(veh.set_mode(FlightMode.POSCTL), 5.0)  # our own request: no LEFT_OFFBOARD
        await pace.run(veh.set_mode(FlightMode.OFFBOARD), 5.0)
        stream.cancel()  # the controller dies: the FC's offboard timeout takes over
        t_cut = pace.now()
        ev = await pace.event(veh, VehicleEventKind.LEFT_OFFBOARD, 3.0)
        assert "Offboard signal lost" in ev.detail and "auto.loiter" in ev.detail
        # the fake's offboard timeout after the last setpoint (the vehicle holds it 0.25 s)
        assert fake.offboard_timeout < ev.t_local - t_cut < fake.offboard_timeout + 0.25 + 0.05
        kinds = []
        while not veh._events.empty():
            kinds.append(veh._events.get_nowait().kind)
        assert VehicleEventKind.LEFT_OFFBOARD not in kinds  # exactly one
        assert status_of(veh).mode is FlightMode.AUTO_LOITER


@pytest.mark.timeout(60)
@run_async
async def test_params_get_set() -> None:
    async with connected() as (veh, fake, pace):
        assert await pace.run(veh.get_param("MPC_THR_HOVER"), 5.0) == pytest.approx(0.37)
        assert await pace.run(veh.get_param("COM_RC_IN_MODE"), 5.0) == 4
        assert await pace.run(veh.set_param("MPC_THR_HOVER", 0.42), 5.0) == pytest.approx(0.42)
        assert fake.params["MPC_THR_HOVER"][0] == pytest.approx(0.42)
        assert await pace.run(veh.set_param("COM_RC_IN_MODE", 1), 5.0) == 1
        t0 = pace.now()
        with pytest.raises(DeviceTimeout):
            await pace.run(veh.get_param("NO_SUCH_PARAM", timeout=0.1, retries=1), 5.0)
        assert pace.now() - t0 == pytest.approx(0.2, abs=2e-3)  # 2 tries of 0.1 s
        assert veh.counters.param_retries >= 1


@pytest.mark.timeout(60)
@run_async
async def test_telemetry_parsing() -> None:
    async with connected() as (veh, _fake, pace):
        await pace.sleep(0.6)
        tel = veh.telemetry
        assert tel.attitude is not None and tel.imu is not None and tel.local_position is not None
        assert tel.attitude.omega_B == pytest.approx([0.01, -0.02, 0.03])
        assert tel.imu.acc_B == pytest.approx([0.1, -0.2, -9.81])
        assert tel.local_position.p_I == pytest.approx([1.0, 2.0, -3.0])
        assert tel.local_position.v_I == pytest.approx([0.1, 0.2, -0.3])
        assert tel.battery is not None
        assert tel.battery.voltage_V == pytest.approx(6 * 4.03)  # BATTERY_STATUS cells summed
        assert tel.battery.current_A == pytest.approx(12.5)
        assert tel.battery.remaining == pytest.approx(0.86)
        assert tel.status is not None and tel.status.landed.name == "ON_GROUND"
        assert tel.status.mode is FlightMode.POSCTL


# ------------------------------------------------------------------------------ link layer --


@pytest.mark.timeout(60)
@run_async
async def test_bad_crc_garbage_and_seq_gaps_counted() -> None:
    async with connected() as (veh, fake, pace):
        await pace.sleep(0.2)
        port = veh.link.local_address[1]  # type: ignore[index]
        good = M.MAVLink_statustext_message(4, b"hello").pack(M.MAVLink(None, 1, 1))
        bad = bytearray(good)
        bad[-1] ^= 0xFF
        c = veh.link.counters
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b"\x00garbage\x13\x37" + bytes(bad), ("127.0.0.1", port))
            s.sendto(bytes(bad), ("127.0.0.1", port))
            # not the fake's: SimPace does not count them, so wait for them here
            await wait_until(lambda: c.rx_bad_crc >= 2, 10.0, "the garbage datagrams")
        fake.mav.seq = (fake.mav.seq + 5) % 256  # five frames "lost"
        await pace.sleep(0.2)
        assert c.rx_bad_crc >= 2 and c.rx_bad_data >= 1
        assert c.rx_seq_lost >= 5
        n = c.rx_msgs
        await pace.sleep(0.1)
        assert veh.link.counters.rx_msgs > n  # still parsing after the garbage


@pytest.mark.timeout(60)
@run_async
async def test_signing() -> None:
    key = bytes(range(32))
    async with connected({"signing_key": key}, signing_key=key.hex()) as (veh, fake, pace):
        await pace.run(veh.arm(), 5.0)
        assert fake.mav.signing.goodsig_count > 0
        assert veh.link.mav.signing.goodsig_count > 0
    # unsigned FC, signing vehicle: nothing gets in
    with pytest.raises(DeviceTimeout):
        async with connected(timeout=0.7, signing_key=key):
            pass


@pytest.mark.timeout(120)
@run_async
async def test_serial_over_pty() -> None:
    """The wall-clock (hardware) path on a serial port: outcomes, generous bounds."""
    async with fake_on_pty() as (fake, device):
        veh = PymavlinkVehicle(
            url=device,
            baud=921600,
            command_timeout_s=2.0,
            mode_confirm_timeout_s=10.0,
            heartbeat_timeout_s=5.0,
        )
        try:
            await veh.connect(timeout=wall_limit(3.0))
            await asyncio.wait_for(veh.arm(), wall_limit(10.0))
            veh.send_attitude_target(level_q(), 20.0)
            await wait_until(lambda: fake.count("SET_ATTITUDE_TARGET") >= 1, 5.0, "setpoint")
            await wait_until(lambda: veh.telemetry.attitude is not None, 5.0, "attitude")
        finally:
            await veh.close()


@pytest.mark.timeout(120)
@run_async
async def test_udpout_mode() -> None:
    """The wall-clock path with udpout (we talk first): outcomes, generous bounds."""
    fake = FakeAutopilot()
    addr = await fake.start_udp(None)  # answers whoever talks first
    veh = PymavlinkVehicle(url=f"udpout:{addr[0]}:{addr[1]}", heartbeat_timeout_s=5.0)
    try:
        await veh.connect(timeout=wall_limit(3.0))
        assert veh.telemetry.status is not None
    finally:
        await veh.close()
        await fake.stop()


@pytest.mark.timeout(60)
@run_async
async def test_answers_fc_timesync_requests() -> None:
    async with connected() as (veh, fake, pace):
        t = pace.now()
        fake.send(M.MAVLink_timesync_message(0, 777))
        await pace.sleep(0.01)
        replies = [m for _, m in fake.received.get("TIMESYNC", []) if m.ts1 == 777]
        assert len(replies) == 1 and replies[0].tc1 == int(t * 1e9)  # our time at its arrival
        assert veh.counters.timesync_answered == 1


def test_int_param_bytewise_roundtrip() -> None:
    class Msg:
        param_type = M.MAV_PARAM_TYPE_INT32
        param_value = struct.unpack("<f", struct.pack("<i", -12345))[0]

    assert PymavlinkVehicle._decode_param(Msg()) == -12345


@pytest.mark.slow
@pytest.mark.timeout(30)
@pytest.mark.slow
@pytest.mark.timeout(120)
@run_async
async def test_signing_against_sitl_fc() -> None:
    """Signed both ways with the SITL FC (its own MAVLink stack), on sim time; a wrong key gets
    nowhere."""
    rig_mod = pytest.importorskip("sim.fc.rig")
    key = bytes(range(100, 132))
    for veh_key, ok in ((key, True), (bytes(32), False)):
        port = free_udp_port()
        clock = VehicleClock()
        veh = PymavlinkVehicle(
            url=f"udpin:127.0.0.1:{port}", signing_key=veh_key, heartbeat_timeout_s=2.5, clock=clock
        )
        task = asyncio.create_task(veh.connect(timeout=2.0))
        await bound(veh, task)
        rig = rig_mod.FcRig(client_port=port, signing_key=key)
        rig.expect_from(("127.0.0.1", port), lambda c=clock: c.lockstep.sent_count)
        pace = SimPace(clock, RigPeer(rig, ("127.0.0.1", port)), step_s=rig.dt)
        try:
            if ok:
                await pace.run(task, 3.0)
                # (no arming: the rig's vision forwarder is unsigned, so the FC has no position)
                assert 0.0 < float(await pace.run(veh.get_param("MPC_THR_HOVER"), 5.0)) < 1.0
                await pace.run(veh.set_message_interval(M.MAVLINK_MSG_ID_HIGHRES_IMU, 20.0), 5.0)
                assert veh.link.mav.signing.goodsig_count > 10
                assert rig.fc.link.sign.counters.rx_signed_ok > 0
            else:
                t0 = pace.now()
                with pytest.raises(DeviceTimeout):
                    await pace.run(task, 3.0)
                assert pace.now() - t0 == pytest.approx(2.0, abs=0.01)
                assert veh.link.counters.rx_bad_signature > 0
        finally:
            await veh.close()
            rig.close()


@settings(max_examples=80, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=40), min_size=1, max_size=6), st.integers(1, 40))
def test_link_parser_resynchronises_after_garbage(garbage: list[bytes], chunk: int) -> None:
    """A byte stream (serial-like: arbitrary chunking) of garbage and good frames: never raises,
    counts the garbage, and every good frame comes through (late by at most one bogus length)."""
    got: list[Any] = []
    link = ml.MavlinkLink(
        "udpin:127.0.0.1:0",
        lambda m, t: got.append(m),
        time.monotonic,
        source_system=42,
        source_component=42,
    )
    fc = M.MAVLink(None, 1, 1)
    stream = bytearray()
    for g in garbage:
        stream += g
        stream += M.MAVLink_heartbeat_message(13, 12, 0, 0, 4, 3).pack(fc)
    tail = [M.MAVLink_statustext_message(6, f"ok {i}".encode()) for i in range(5)]
    for m in tail:
        stream += m.pack(fc)
    # Traffic goes on (a stray start byte's bogus length, ≤ 280 bytes, must arrive before its
    # CRC can be refuted): 15 more heartbeats.
    for _ in range(15):
        stream += M.MAVLink_heartbeat_message(13, 12, 0, 0, 4, 3).pack(fc)
    for i in range(0, len(stream), chunk):
        link._on_bytes(bytes(stream[i : i + chunk]), None)
    texts = [ml.statustext_str(m) for m in got if m.get_type() == "STATUSTEXT"]
    # a stray start byte in the garbage costs nothing but itself: every good frame survives
    # (up to a CRC-16 collision of a bogus frame, 2^-16 per stray start byte)
    assert texts == [f"ok {i}" for i in range(5)]
    assert sum(m.get_type() == "HEARTBEAT" for m in got) >= len(garbage)
    c = link.counters
    assert c.rx_msgs == len(got)
    if not any(garbage):
        assert c.rx_bad_crc == c.rx_bad_data == 0
    else:
        assert c.rx_bad_data + c.rx_bad_crc > 0


# ------------------------------------------------------------------- foreign senders, signing --


class _Foreign:
    """A second MAVLink sender on its own UDP socket (another GCS, or an attacker)."""

    def __init__(self, sysid: int, compid: int = 1, key: bytes | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if key is not None:
            s = self.mav.signing
            s.secret_key, s.sign_outgoing, s.link_id = key, True, 1
            s.timestamp = (1 << 48) - 2  # far in the future: pymavlink keeps it as the stream's

    def send(self, msg: Any, to: tuple[str, int]) -> None:
        self.sock.sendto(msg.pack(self.mav), to)

    def received(self) -> int:
        n = 0
        with contextlib.suppress(BlockingIOError):
            while True:
                self.sock.recv(4096)
                n += 1
        return n

    def close(self) -> None:
        self.sock.close()


def _autopilot_hb() -> Any:
    return M.MAVLink_heartbeat_message(
        M.MAV_TYPE_HEXAROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, M.MAV_STATE_STANDBY, 3
    )


@pytest.mark.timeout(20)
@run_async
async def test_a_foreign_datagram_never_takes_the_link_over() -> None:
    async with connected() as (veh, fake, pace):
        to = ("127.0.0.1", veh.link.local_address[1])
        fc_addr = veh.link.peer
        c = veh.link.counters

        def seen() -> int:  # foreign frames the link has processed (delivered or dropped)
            return c.rx_by_type.get("PING", 0) + getattr(c, "rx_foreign", 0)

        # ten PINGs from system 200, each answered at once by a bridge message
        intruder = _Foreign(200)
        hb0 = fake.count("HEARTBEAT")
        for k in range(10):
            intruder.send(M.MAVLink_ping_message(int(time.time() * 1e6), k, 0, 0), to)
            await wait_until(lambda k=k: seen() > k, 2.0, "the PING")
            veh._send_heartbeat()
        await pace.sleep(0.1)
        assert intruder.received() == 0, "bridge messages went to the foreign sender"
        assert fake.count("HEARTBEAT") - hb0 >= 10
        assert veh.link.peer == fc_addr
        # its autopilot HEARTBEAT, and one claiming to be system 1 from another address
        spoof = _Foreign(1)
        intruder.send(_autopilot_hb(), to)
        spoof.send(_autopilot_hb(), to)
        spoof.send(
            M.MAVLink_command_ack_message(
                M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_DENIED, 0, 0, 0, 0
            ),
            to,
        )
        await wait_until(lambda: c.rx_foreign >= 13, 2.0, "foreign frames")
        n0 = fake.count("SET_ATTITUDE_TARGET")
        for _ in range(10):
            veh.send_attitude_target(level_q(), 20.0)
            await pace.sleep(0.02)
        await pace.run(veh.arm(), 5.0)  # the forged DENIED ack was not taken for the FC's answer
        await pace.sleep(0.1)
        assert fake.count("SET_ATTITUDE_TARGET") - n0 >= 10
        assert [f.received() for f in (intruder, spoof)] == [0, 0]
        assert veh.link.peer == fc_addr and veh.link.pinned_system == 1
        intruder.close()
        spoof.close()


@pytest.mark.timeout(20)
@run_async
async def test_nothing_before_the_autopilot_heartbeat_picks_the_peer() -> None:
    veh = PymavlinkVehicle(url="udpin:127.0.0.1:0")
    task = asyncio.create_task(veh.connect(timeout=3.0))
    while veh.link.local_address is None:
        await asyncio.sleep(0.005)
    to = ("127.0.0.1", veh.link.local_address[1])
    early = _Foreign(200)
    early.send(M.MAVLink_ping_message(1, 0, 0, 0), to)  # first to talk, but no autopilot
    gcs = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    early.send(gcs, to)
    await wait_until(lambda: veh.link.counters.rx_unpinned >= 2, 2.0, "unpinned frames")
    assert veh.link.peer is None
    fake = FakeAutopilot()
    await fake.start_udp(to)
    async with running(veh, fake, task):
        assert veh.link.peer is not None and veh.link.peer != early.sock.getsockname()
        veh.send_attitude_target(level_q(), 20.0)
        await asyncio.sleep(0.1)
        assert early.received() == 0 and fake.count("SET_ATTITUDE_TARGET") >= 1
    early.close()


@pytest.mark.timeout(20)
@run_async
async def test_signed_link_drops_unsigned_and_forged_frames_and_stays_up() -> None:
    key = bytes(range(32))
    async with connected({"signing_key": key}, signing_key=key) as (veh, fake, pace):
        to = ("127.0.0.1", veh.link.local_address[1])
        c = veh.link.counters
        unsigned, forged = _Foreign(1), _Foreign(1, key=bytes(32))
        forged.mav.signing.link_id = fake.mav.signing.link_id  # the FC's own signing stream
        unsigned.send(_autopilot_hb(), to)
        forged.send(_autopilot_hb(), to)
        await wait_until(lambda: c.rx_unsigned >= 1 and c.rx_bad_signature >= 1, 2.0, "drops")
        # the forged frame's far-future timestamp did not lock the FC's real stream out
        st0 = status_of(veh).stamp.t_local
        await pace.sleep(0.3)
        assert status_of(veh).stamp.t_local > st0
        await pace.run(veh.arm(), 5.0)
        assert c.rx_foreign == 0  # both were dropped before any system-id check
        unsigned.close()
        forged.close()
