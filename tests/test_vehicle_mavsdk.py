"""MAVSDK 4.x backend: what the contract does not cover, against the fake PX4 over real UDP.

MAVSDK runs its own threads on the wall clock, so these tests run there too (the fake on the
monotonic clock): they assert outcomes with generous bounds (``vehicle_time.wall_limit``), a rate
only as a limit it never exceeds and a lower bound a starved process meets, and time-sync only
against gross errors. The exact timing of the shared logic is checked on sim time with the
pymavlink backend."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncIterator
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M
from test_vehicle_contract import (
    FakeAutopilot,
    free_udp_port,
    level_q,
    run_async,
    stream_setpoints,
    wait_event,
    wait_until,
)
from vehicle_helpers import fake_on_pty, fc_time_error, running, status_of, stream_vision
from vehicle_time import WallPace, wall_limit

from bridge.errors import CommandRejected, ConfigError
from bridge.types import FlightMode, VehicleEventKind
from drivers import registry

mavsdk_backend = pytest.importorskip("drivers.vehicle.mavsdk_backend")
MavsdkVehicle = mavsdk_backend.MavsdkVehicle


@contextlib.asynccontextmanager
async def connected(
    fake: FakeAutopilot | None = None, **kw: Any
) -> AsyncIterator[tuple[Any, FakeAutopilot]]:
    fake = fake or FakeAutopilot()
    port = free_udp_port()
    kw.setdefault("mode_confirm_timeout_s", 10.0)
    kw.setdefault("heartbeat_timeout_s", 5.0)
    veh = MavsdkVehicle(url=f"udpin://127.0.0.1:{port}", **kw)
    task = asyncio.create_task(veh.connect(timeout=wall_limit(5.0)))
    await asyncio.sleep(0.05)
    await fake.start_udp(("127.0.0.1", port))
    async with running(veh, fake, task):
        yield veh, fake


def test_url_and_config() -> None:
    assert mavsdk_backend.mavsdk_url("udpin:127.0.0.1:14540") == "udpin://127.0.0.1:14540"
    assert mavsdk_backend.mavsdk_url("udpout:127.0.0.1:14580") == "udpout://127.0.0.1:14580"
    assert mavsdk_backend.mavsdk_url("/dev/ttyACM0", 57600) == "serial:///dev/ttyACM0:57600"
    assert mavsdk_backend.mavsdk_url("udpin://0.0.0.0:1") == "udpin://0.0.0.0:1"
    assert registry.lookup("vehicle", "mavsdk") is MavsdkVehicle
    with pytest.raises(ConfigError):
        MavsdkVehicle(signing_key=bytes(32))
    with pytest.raises(ConfigError):
        MavsdkVehicle(offboard_via="grpc")


@pytest.mark.timeout(90)
@run_async
async def test_timesync_and_stamps() -> None:
    fake = FakeAutopilot(fc_offset=4321.0, fc_drift=30e-6)
    async with connected(fake) as (veh, _):
        err = await fc_time_error(veh, fake, WallPace())
        print(f"\nmavsdk TIMESYNC offset error vs fake FC clock: max |err| = {err * 1e6:.0f} us")
        assert err < 0.05  # no gross error (the offset is 4321 s); accuracy: pymavlink, sim time
        await wait_until(
            lambda: (
                None
                not in (veh.telemetry.attitude, veh.telemetry.imu, veh.telemetry.local_position)
            ),
            5.0,
            "telemetry",
        )
        att, imu, lp = veh.telemetry.attitude, veh.telemetry.imu, veh.telemetry.local_position
        assert att is not None and imu is not None and lp is not None
        for s in (att.stamp, imu.stamp, lp.stamp):
            assert s.t_local == pytest.approx(fake.fc_to_local(s.t_source), abs=0.05)
        assert att.omega_B == pytest.approx([0.01, -0.02, 0.03], abs=1e-6)
        assert lp.p_I == pytest.approx([1.0, 2.0, -3.0])
        assert veh.telemetry.battery is not None
        assert veh.telemetry.battery.remaining == pytest.approx(0.86)


@pytest.mark.timeout(90)
@run_async
async def test_direct_setpoints_rate_yawrate_and_hold() -> None:
    async with connected(setpoint_rate_hz=100.0, setpoint_hold_s=0.2) as (veh, fake):
        t0 = time.monotonic()
        await stream_setpoints(veh, 1.0, rate=250.0)
        await asyncio.sleep(0.05)
        n = fake.count("SET_ATTITUDE_TARGET", since=t0)
        span = time.monotonic() - t0
        print(
            f"\nmavsdk direct setpoints at the FC: {n} in {span:.2f} s (offered 250/s, "
            f"configured 100/s)"
        )
        # Never faster than the limiter allows (a free slot after 0.9 periods), on any machine.
        assert 1 <= n <= 1 + span / (0.9 * 0.01)
        veh.send_attitude_target(level_q(0.5), 30.0, yaw_rate=-0.2)

        def yaw_rate_setpoint() -> bool:
            m = fake.received["SET_ATTITUDE_TARGET"][-1][1]
            return bool(m.type_mask == 3)

        await wait_until(yaw_rate_setpoint, 5.0, "the yaw-rate setpoint")
        m = fake.received["SET_ATTITUDE_TARGET"][-1][1]
        assert m.body_yaw_rate == pytest.approx(-0.2)
        assert list(m.q) == pytest.approx(list(level_q(0.5)), abs=1e-6)
        # The hold (0.2 s) expires: then silence, however late the repeats came.
        await asyncio.sleep(2.0)
        n1 = fake.count("SET_ATTITUDE_TARGET")
        await asyncio.sleep(1.0)
        assert fake.count("SET_ATTITUDE_TARGET") == n1


@pytest.mark.timeout(90)
@run_async
async def test_offboard_plugin_path() -> None:
    async with connected(offboard_via="plugin") as (veh, fake):
        await veh.arm()
        q = np.array([math.cos(0.1), math.sin(0.1), 0.0, 0.0])  # 0.2 rad roll
        stream = asyncio.create_task(stream_setpoints(veh, 0.1))
        await stream
        veh.send_attitude_target(q, 30.0)
        await veh.set_mode(FlightMode.OFFBOARD)
        assert fake.mode is FlightMode.OFFBOARD

        def rolled() -> bool:
            m = fake.received["SET_ATTITUDE_TARGET"][-1][1]
            return bool(np.allclose(list(m.q), q, atol=1e-4))

        await wait_until(rolled, 5.0, "the rolled setpoint")  # MAVSDK repeats it at 20 Hz
        m = fake.received["SET_ATTITUDE_TARGET"][-1][1]
        assert m.type_mask == 7  # MAVSDK always masks the yaw rate
        await veh.set_mode(FlightMode.AUTO_LOITER)


@pytest.mark.timeout(90)
@run_async
async def test_actions_modes_rejections_params() -> None:
    async with connected() as (veh, fake):
        await veh.arm()
        assert status_of(veh).armed
        await veh.set_mode(FlightMode.POSCTL)
        await veh.takeoff()
        assert status_of(veh).mode is FlightMode.AUTO_TAKEOFF
        await veh.land()
        assert status_of(veh).mode is FlightMode.AUTO_LAND
        fake.reject_commands[M.MAV_CMD_DO_SET_MODE] = M.MAV_RESULT_DENIED
        with pytest.raises(CommandRejected, match="denied"):
            await veh.set_mode(FlightMode.ALTCTL)
        del fake.reject_commands[M.MAV_CMD_DO_SET_MODE]
        fake.reject_commands[M.MAV_CMD_COMPONENT_ARM_DISARM] = M.MAV_RESULT_DENIED
        with pytest.raises(CommandRejected):
            await veh.disarm()
        del fake.reject_commands[M.MAV_CMD_COMPONENT_ARM_DISARM]
        await veh.disarm(force=True)
        assert not status_of(veh).armed
        assert await veh.get_param("MPC_THR_HOVER") == pytest.approx(0.37)
        assert await veh.get_param("COM_RC_IN_MODE", integer=True) == 4
        await veh.set_param("MPC_THR_HOVER", 0.45)
        assert fake.params["MPC_THR_HOVER"][0] == pytest.approx(0.45)
        assert M.MAVLINK_MSG_ID_HIGHRES_IMU in fake.message_intervals


@pytest.mark.timeout(90)
@run_async
async def test_vision_through_mocap_plugin() -> None:
    async with connected(vision_rate_hz=30.0, vision_time_base="fc") as (veh, fake):
        await wait_until(lambda: veh.timesync.synced, 5.0, "TIMESYNC")
        t0, stamps = await stream_vision(
            veh, WallPace(), np.array([0.5, 0.25, -1.0]), level_q(-1.0)
        )
        await wait_until(
            lambda: fake.count("VISION_POSITION_ESTIMATE", since=t0) >= 1, 5.0, "a vision pose"
        )
        await asyncio.sleep(0.5)
        vis = [m for t, m in fake.received.get("VISION_POSITION_ESTIMATE", []) if t >= t0]
        print(f"\nmavsdk VISION_POSITION_ESTIMATE at the FC: {len(vis)} from 1 s of poses")
        # 30 Hz over the 1 s of poses, the last pending one flushed: never more, on any machine
        assert 1 <= len(vis) <= 32
        m = vis[-1]
        assert (m.x, m.y, m.z, m.yaw) == pytest.approx((0.5, 0.25, -1.0, -1.0), abs=1e-6)
        # usec is the pose's time on the FC clock (through our TIMESYNC): no gross error
        assert min(abs(m.usec * 1e-6 - fake.fc_time(t)) for t in stamps) < 0.05


@pytest.mark.timeout(90)
@run_async
async def test_left_offboard_on_fc_timeout() -> None:
    async with connected() as (veh, _fake):
        await veh.arm()
        stream = asyncio.create_task(stream_setpoints(veh, 1.0))
        await asyncio.sleep(0.2)
        await veh.set_mode(FlightMode.OFFBOARD)
        await stream  # the controller stops; the FC's offboard timeout fires
        ev = await wait_event(veh, VehicleEventKind.LEFT_OFFBOARD, 3.0)
        assert "Offboard signal lost" in ev.detail


@pytest.mark.timeout(90)
@run_async
async def test_serial_over_pty() -> None:
    async with fake_on_pty() as (fake, device):
        veh = MavsdkVehicle(url=device, baud=921600, mode_confirm_timeout_s=10.0)
        assert veh.url.startswith("serial:///dev/")
        try:
            await veh.connect(timeout=wall_limit(4.0))
            await asyncio.wait_for(veh.arm(), wall_limit(10.0))
            assert status_of(veh).armed
            veh.send_com_offset(np.array([0.0, 0.0, 0.01]))
            await wait_until(lambda: fake.count("DEBUG_VECT") >= 1, 5.0, "DEBUG_VECT")
        finally:
            await veh.close()


@pytest.mark.timeout(90)
@run_async
async def test_odometry_through_mocap_plugin() -> None:
    async with connected(vision_message="odometry") as (veh, fake):
        await asyncio.sleep(0.3)
        t = time.monotonic()
        veh.send_vision_pose(t, np.array([1.0, 2.0, -0.5]), level_q(0.3), 2e-4, 3e-4)
        await wait_until(lambda: fake.count("ODOMETRY") >= 1, 5.0, "ODOMETRY")
        od = fake.received["ODOMETRY"][-1][1]
        assert od.frame_id == M.MAV_FRAME_LOCAL_FRD
        assert od.estimator_type == M.MAV_ESTIMATOR_TYPE_VISION
        assert (od.x, od.y, od.z) == pytest.approx((1.0, 2.0, -0.5))
        assert list(od.q) == pytest.approx(list(level_q(0.3)), abs=1e-6)
        assert od.pose_covariance[0] == pytest.approx(2e-4)
        assert od.pose_covariance[15] == pytest.approx(3e-4)
        assert od.time_usec == int(t * 1e6)  # default time base: NUC clock
