"""SITL flight controller: mixer maths, and the MAVLink behaviour seen by a pymavlink client over
real UDP loopback (lockstep, faster than real time). A test's timeout is a liveness bound: a
lockstep flight takes as long as the CPU needs for it (20–60 s on a loaded 2-core machine)."""

from __future__ import annotations

import math
import os
import select
import struct
import time
from collections import defaultdict
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import mavutil

from bridge.core.attitude_control import max_torque_B
from bridge.core.frames import euler_zyx, quat_from_euler_zyx
from bridge.core.params import HexParams
from bridge.types import FlightMode, LandedState
from drivers.vehicle import px4_modes
from sim.fc import FcClock, HexMixer, command_to_thrust, thrust_to_command
from sim.fc.params import PX4_DEFAULT_GAINS, TUNED_GAINS
from sim.fc.rig import TAKE_IN_LIVENESS_S, FcRig, free_udp_port

M = mavutil.mavlink


# --------------------------------------------------------------------------- mixer


def test_mixer_reproduces_unsaturated_wrench() -> None:
    mx = HexMixer(HexParams())
    want = np.array([0.8, -0.5, 0.05, 35.0])
    t = mx.allocation(want[:3], float(want[3]))
    assert np.all((t > 0) & (t < 1))
    np.testing.assert_allclose(mx.wrench(t), want, atol=1e-9)


def test_mixer_saturation_keeps_roll_pitch_then_thrust_then_yaw() -> None:
    mx = HexMixer(HexParams())
    # Roll/pitch that need the whole range plus a big yaw at high thrust.
    M_rp = np.array([6.0, 4.0, 0.0])
    F = 0.95 * mx.n * mx.tmax
    t = mx.allocation(M_rp + np.array([0.0, 0.0, 0.6]), F)
    w = mx.wrench(t)
    assert np.all(t >= 0) and np.all(t <= 1)
    np.testing.assert_allclose(w[:2], M_rp[:2], rtol=1e-6)  # roll/pitch kept exactly
    assert w[3] < F  # thrust gave way to roll/pitch
    assert abs(w[2]) < 0.6  # yaw gave way last
    # Impossible roll/pitch: scaled down with the ratio kept.
    t2 = mx.allocation(np.array([60.0, 40.0, 0.0]), 0.5 * mx.n * mx.tmax)
    w2 = mx.wrench(t2)
    assert w2[0] / w2[1] == pytest.approx(1.5, rel=1e-6)
    assert float(t2.max() - t2.min()) == pytest.approx(1.0, abs=1e-9)


@given(st.floats(0.0, 1.0), st.floats(0.0, 1.0))
@settings(max_examples=200, deadline=None)
def test_thr_mdl_fac_inverse(t: float, fac: float) -> None:
    u = thrust_to_command(np.array([t]), fac)
    assert 0.0 <= u[0] <= 1.0
    assert command_to_thrust(u, fac)[0] == pytest.approx(t, abs=1e-9)


def test_thrust_linear_in_force_through_fac() -> None:
    # Doubling the normalised thrust doubles the rotor force although u is not doubled.
    hp = HexParams()
    u1 = thrust_to_command(np.array([0.25]), hp.thrust_model_factor)[0]
    u2 = thrust_to_command(np.array([0.5]), hp.thrust_model_factor)[0]
    assert u2 < 2 * u1
    f = command_to_thrust(np.array([u1, u2]), hp.thrust_model_factor)
    assert f[1] == pytest.approx(2 * f[0])


# --------------------------------------------------------------------------- MAVLink rig


class _CountingSocket:
    """The client's UDP socket, counting the datagrams that crossed it each way."""

    def __init__(self, sock: Any) -> None:
        self._sock = sock
        self.sent = 0
        self.received = 0

    def sendto(self, buf: bytes, addr: Any) -> int:
        n = int(self._sock.sendto(buf, addr))
        self.sent += 1
        return n

    def recvfrom(self, n: int) -> Any:
        r = self._sock.recvfrom(n)
        self.received += 1
        return r

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sock, name)


class Client:
    """A pymavlink GCS/companion on its own UDP port (the FC's configured peer).

    Data-causal with the rig it is attached to (the first ``_run``): the FC reads what the client
    sent before it steps on (``FcRig.expect_from``), and :meth:`pump` reads every datagram the FC
    sent it so far, however late the kernel hands them over on a busy machine."""

    def __init__(self, signing_key: bytes | None = None) -> None:
        self.port = free_udp_port()
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{self.port}",
            source_system=255,
            source_component=190,
            dialect="common",
        )
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True, link_id=3)
        self.sock = _CountingSocket(self.conn.port)
        self.conn.port = self.sock
        self.msgs: dict[str, list[Any]] = defaultdict(list)
        self.rig: FcRig | None = None

    def attach(self, rig: FcRig) -> None:
        """Step data-causally with ``rig`` (class doc)."""
        if self.rig is not rig:
            rig.expect_from(("127.0.0.1", self.port), lambda: self.sock.sent)
            self.rig = rig

    def _all_in(self) -> bool:
        if self.rig is None:
            return True
        return self.sock.received >= self.rig.fc.link.datagrams_to(("127.0.0.1", self.port))

    def pump(self) -> None:
        t_end = time.monotonic() + TAKE_IN_LIVENESS_S
        while True:
            m = self.conn.recv_match(blocking=False)
            if m is None:
                if self._all_in():
                    return
                if time.monotonic() > t_end:
                    raise TimeoutError("datagrams from the FC never arrived")
                select.select([self.sock.fileno()], [], [], 0.01)
                continue
            if m.get_type() != "BAD_DATA":
                self.msgs[m.get_type()].append(m)

    @property
    def mav(self) -> Any:
        return self.conn.mav

    def acks(self, cmd: int) -> list[int]:
        return [a.result for a in self.msgs["COMMAND_ACK"] if a.command == cmd]

    def texts(self) -> list[str]:
        return [m.text for m in self.msgs["STATUSTEXT"]]

    def close(self) -> None:
        self.conn.close()


@pytest.fixture
def rig_client(request: pytest.FixtureRequest) -> Any:
    kw = getattr(request, "param", {})
    cl = Client()
    rig = FcRig(client_port=cl.port, **kw)
    # Let the first HEARTBEAT reach the client so that its udpin socket learns the FC's address.
    _run(rig, cl, 0.05)
    yield rig, cl
    rig.close()
    cl.close()


def _run(rig: FcRig, cl: Client, T: float, until: Any = None) -> bool:
    cl.attach(rig)
    return rig.run(T, until=until, on_tick=cl.pump)


def _cmd(cl: Client, cmd: int, *p: float) -> None:
    prm = [*p, *[0.0] * (7 - len(p))]
    cl.mav.command_long_send(1, 1, cmd, 0, *prm)


def _set_mode(cl: Client, mode: FlightMode) -> None:
    main, sub = px4_modes.encode(mode)
    _cmd(cl, M.MAV_CMD_DO_SET_MODE, 1, main, sub)


def _takeoff(rig: FcRig, cl: Client) -> None:
    _run(rig, cl, 0.5)
    _cmd(cl, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _run(rig, cl, 0.2)
    _cmd(cl, M.MAV_CMD_NAV_TAKEOFF)
    assert _run(
        rig,
        cl,
        8.0,
        until=lambda: rig.fc.mode is FlightMode.AUTO_LOITER and rig.fc.landed is LandedState.IN_AIR,
    )
    assert rig.world.state().p_I[2] < -2.0


def _stream_attitude(
    cl: Client, thrust: float, euler: tuple[float, float, float] = (0, 0, 0)
) -> None:
    q = quat_from_euler_zyx(*euler)
    cl.mav.set_attitude_target_send(0, 1, 1, 0b111, [float(c) for c in q], 0, 0, 0, thrust)


@pytest.mark.timeout(300)
def test_heartbeat_identifies_px4_hexarotor_and_modes(rig_client: Any) -> None:
    rig, cl = rig_client
    _run(rig, cl, 2.0)
    hb = [h for h in cl.msgs["HEARTBEAT"] if h.get_srcSystem() == 1]
    assert 1 <= len(hb) <= 3  # 1 Hz over 2 s
    h = hb[-1]
    assert h.autopilot == M.MAV_AUTOPILOT_PX4 and h.type == M.MAV_TYPE_HEXAROTOR
    assert h.get_srcComponent() == 1
    assert h.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not h.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert px4_modes.decode(h.custom_mode) is FlightMode.AUTO_LOITER
    assert h.get_header().mlen == 9 and cl.conn.mavlink20()
    _cmd(cl, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _run(rig, cl, 1.2)
    assert cl.acks(400) == [M.MAV_RESULT_ACCEPTED]
    assert cl.msgs["HEARTBEAT"][-1].base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED


@pytest.mark.timeout(300)
def test_command_acks_and_offboard_needs_setpoints(rig_client: Any) -> None:
    rig, cl = rig_client
    _run(rig, cl, 0.5)
    _cmd(cl, M.MAV_CMD_NAV_TAKEOFF)  # disarmed → denied
    _cmd(cl, 31999)  # unknown → unsupported
    _cmd(cl, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _run(rig, cl, 0.2)
    assert cl.acks(M.MAV_CMD_NAV_TAKEOFF) == [M.MAV_RESULT_DENIED]
    assert cl.acks(31999) == [M.MAV_RESULT_UNSUPPORTED]
    assert cl.acks(400) == [M.MAV_RESULT_ACCEPTED]
    # No setpoints yet → OFFBOARD refused as PX4 does.
    _set_mode(cl, FlightMode.OFFBOARD)
    _run(rig, cl, 0.2)
    assert cl.acks(176) == [M.MAV_RESULT_TEMPORARILY_REJECTED]
    assert any("Offboard is currently not available" in t for t in cl.texts())
    assert rig.fc.mode is FlightMode.AUTO_LOITER
    # Setpoints older than 0.5 s do not count either.
    _stream_attitude(cl, 0.1)
    _run(rig, cl, 0.7)
    _set_mode(cl, FlightMode.OFFBOARD)
    _run(rig, cl, 0.1)
    assert cl.acks(176)[-1] == M.MAV_RESULT_TEMPORARILY_REJECTED
    # Fresh setpoints → accepted, heartbeat says OFFBOARD.
    for _ in range(5):
        _stream_attitude(cl, 0.1)
        _run(rig, cl, 0.05)
    _set_mode(cl, FlightMode.OFFBOARD)
    for _ in range(25):
        _stream_attitude(cl, 0.1)
        _run(rig, cl, 0.05)
    assert cl.acks(176)[-1] == M.MAV_RESULT_ACCEPTED
    assert px4_modes.decode(cl.msgs["HEARTBEAT"][-1].custom_mode) is FlightMode.OFFBOARD
    # Disarm (on ground) accepted; then a force-disarm is accepted too.
    _cmd(cl, M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    _run(rig, cl, 0.1)
    assert cl.acks(400)[-1] == M.MAV_RESULT_ACCEPTED and not rig.fc.armed


@pytest.mark.timeout(300)
def test_timesync_answers_in_fc_time_and_sends_requests(rig_client: Any) -> None:
    rig, cl = rig_client
    _run(rig, cl, 1.0)
    own = [m for m in cl.msgs["TIMESYNC"] if m.tc1 == 0]
    assert 8 <= len(own) <= 12  # FC's own requests at 10 Hz
    cl.mav.timesync_send(0, 123456789)
    _run(rig, cl, 0.01)
    replies = [m for m in cl.msgs["TIMESYNC"] if m.tc1 != 0]
    assert len(replies) == 1 and replies[0].ts1 == 123456789
    clk = FcClock()
    # tc1 is FC time (offset + drift against world time), not world time.
    assert replies[0].tc1 * 1e-9 == pytest.approx(clk.device_time(rig.t), abs=0.02)
    assert replies[0].tc1 * 1e-9 > rig.t + clk.offset_s - 0.01
    # time_boot_ms / time_usec are on the same clock.
    att = cl.msgs["ATTITUDE"][-1]
    imu = cl.msgs["HIGHRES_IMU"][-1]
    assert att.time_boot_ms * 1e-3 == pytest.approx(clk.device_time(rig.t), abs=0.05)
    assert imu.time_usec * 1e-6 == pytest.approx(clk.device_time(rig.t), abs=0.05)
    # Answering the FC's own request lets it estimate the offset (client clock = world time).
    req = own[-1]
    cl.mav.timesync_send(int(rig.t * 1e9), req.ts1)
    _run(rig, cl, 0.01)
    assert rig.fc.ts_offset_ns is not None
    assert rig.fc.ts_offset_ns * 1e-9 == pytest.approx(-clk.offset_s, abs=0.2)


@pytest.mark.timeout(300)
def test_vision_stamps_mapped_through_fc_timesync() -> None:
    """The companion stamps vision with its own clock (world + 100 s) at measurement time; the
    FC maps it through its TIMESYNC with the companion (PX4 sync_stamp) and so knows the age."""
    cl = Client()
    rig = FcRig(client_port=cl.port)
    rig.vision.enabled = False
    off = 100.0
    answered: set[int] = set()

    def companion() -> None:
        cl.pump()
        for m in cl.msgs["TIMESYNC"]:
            if m.tc1 == 0 and m.ts1 not in answered:
                answered.add(m.ts1)
                cl.mav.timesync_send(int((rig.t + off) * 1e9), m.ts1)

    cl.attach(rig)
    try:
        rig.run(1.0, on_tick=companion)
        assert rig.fc.ts_offset_ns is not None
        # remote − local = (t + 100) − (37.5 + t·(1 + 20e-6)) ≈ 62.5 s
        assert rig.fc.ts_offset_ns * 1e-9 == pytest.approx(off - FcClock().offset_s, abs=0.01)
        lags = []
        for _ in range(20):
            t_meas = rig.t - 0.05  # 50 ms old when it leaves
            cl.mav.vision_position_estimate_send(
                int((t_meas + off) * 1e6), 0.0, 0.0, -0.3, 0.0, 0.0, 0.0
            )
            rig.run(0.02, on_tick=companion)
            lags.append(rig.fc.ev_lag_s)
        assert np.median(lags) == pytest.approx(0.05, abs=0.01)
        assert rig.fc.position_valid()
    finally:
        rig.close()
        cl.close()


@pytest.mark.timeout(300)
def test_parameter_protocol(rig_client: Any) -> None:
    rig, cl = rig_client
    cl.mav.param_request_list_send(1, 1)
    _run(rig, cl, 0.05)
    vals = {m.param_id: m for m in cl.msgs["PARAM_VALUE"]}
    n = cl.msgs["PARAM_VALUE"][0].param_count
    assert len(vals) == n > 30
    for name in (
        "MC_ROLL_P",
        "MC_ROLLRATE_P",
        "MC_ROLLRATE_I",
        "MC_ROLLRATE_D",
        "COM_OF_LOSS_T",
        "THR_MDL_FAC",
        "MPC_THR_HOVER",
        "EKF2_EV_DELAY",
    ):
        assert name in vals
    # the SITL vehicle's tune (sim/fc/params.py TUNED_GAINS)
    assert vals["MC_ROLLRATE_P"].param_value == pytest.approx(TUNED_GAINS["MC_ROLLRATE_P"])
    assert vals["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    # Integers are encoded bytewise (PX4, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE).
    raw = struct.unpack("<i", struct.pack("<f", vals["COM_OBL_RC_ACT"].param_value))[0]
    assert vals["COM_OBL_RC_ACT"].param_type == M.MAV_PARAM_TYPE_INT32 and raw == 4
    cl.msgs.clear()
    cl.mav.param_set_send(1, 1, b"MC_ROLLRATE_P", 0.21, M.MAV_PARAM_TYPE_REAL32)
    as_float = struct.unpack("<f", struct.pack("<i", 5))[0]
    cl.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", as_float, M.MAV_PARAM_TYPE_INT32)
    cl.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32)
    cl.mav.param_set_send(1, 1, b"MC_ROLL_P", float("nan"), M.MAV_PARAM_TYPE_REAL32)
    cl.mav.param_request_read_send(1, 1, b"MC_PITCH_P", -1)
    _run(rig, cl, 0.05)
    got = {m.param_id: m.param_value for m in cl.msgs["PARAM_VALUE"]}
    assert got["MC_ROLLRATE_P"] == pytest.approx(0.21)
    assert rig.fc.rate_gains[0][0] == pytest.approx(0.21)
    assert rig.fc.inner.params.rate_p[0] == pytest.approx(0.21)
    assert rig.fc.p("COM_OBL_RC_ACT") == 5
    assert "NO_SUCH_PARAM" not in got
    assert got["MC_ROLL_P"] == pytest.approx(TUNED_GAINS["MC_ROLL_P"])  # NaN rejected
    assert got["MC_PITCH_P"] == pytest.approx(TUNED_GAINS["MC_PITCH_P"])


@pytest.mark.timeout(300)
def test_message_interval_and_request_message(rig_client: Any) -> None:
    rig, cl = rig_client
    _cmd(cl, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 1e5)  # 10 Hz
    _cmd(cl, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIGHRES_IMU, -1)  # off
    _cmd(cl, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    _cmd(cl, M.MAV_CMD_REQUEST_MESSAGE, 9999)
    _run(rig, cl, 0.05)
    cl.msgs["ATTITUDE"].clear()
    cl.msgs["HIGHRES_IMU"].clear()
    cl.msgs["ATTITUDE_QUATERNION"].clear()
    _run(rig, cl, 2.0)
    assert 18 <= len(cl.msgs["ATTITUDE"]) <= 22
    assert len(cl.msgs["HIGHRES_IMU"]) == 0
    assert 95 <= len(cl.msgs["ATTITUDE_QUATERNION"]) <= 105  # default 50 Hz untouched
    assert cl.acks(M.MAV_CMD_SET_MESSAGE_INTERVAL) == [0, 0]
    assert cl.acks(M.MAV_CMD_REQUEST_MESSAGE) == [M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_DENIED]
    av = cl.msgs["AUTOPILOT_VERSION"][0]
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    assert av.flight_sw_version >> 24 == 1
    for name in ("SYS_STATUS", "EXTENDED_SYS_STATE", "BATTERY_STATUS", "LOCAL_POSITION_NED"):
        assert cl.msgs[name], name


@pytest.mark.timeout(300)
def test_takeoff_hold_land_and_auto_disarm(rig_client: Any) -> None:
    rig, cl = rig_client
    _takeoff(rig, cl)
    _run(rig, cl, 0.5)
    assert rig.world.p[2] == pytest.approx(-2.8, abs=0.2)  # MIS_TAKEOFF_ALT above home
    assert cl.msgs["HOME_POSITION"]
    lp = cl.msgs["LOCAL_POSITION_NED"][-1]
    assert lp.z == pytest.approx(rig.world.p[2], abs=0.1)
    assert cl.msgs["EXTENDED_SYS_STATE"][-1].landed_state == M.MAV_LANDED_STATE_IN_AIR
    _run(rig, cl, 2.0)
    assert np.linalg.norm(rig.world.p[:2]) < 0.2
    _cmd(cl, M.MAV_CMD_NAV_LAND)
    assert _run(rig, cl, 15.0, until=lambda: not rig.fc.armed)
    assert cl.acks(M.MAV_CMD_NAV_LAND) == [M.MAV_RESULT_ACCEPTED]
    assert rig.world.p[2] == pytest.approx(-0.3, abs=0.01)
    states = [m.landed_state for m in cl.msgs["EXTENDED_SYS_STATE"]]
    assert M.MAV_LANDED_STATE_LANDING in states
    _run(rig, cl, 0.3)
    assert cl.msgs["EXTENDED_SYS_STATE"][-1].landed_state == M.MAV_LANDED_STATE_ON_GROUND
    assert any("Landing detected" in t for t in cl.texts())


def _enter_offboard_hover(rig: FcRig, cl: Client) -> float:
    _takeoff(rig, cl)
    thr = rig.fc.hover_thr
    for _ in range(4):
        _stream_attitude(cl, thr)
        _run(rig, cl, 0.02)
    _set_mode(cl, FlightMode.OFFBOARD)
    for _ in range(20):
        _stream_attitude(cl, thr)
        _run(rig, cl, 0.02)
    assert rig.fc.mode is FlightMode.OFFBOARD
    return float(thr)


@pytest.mark.timeout(300)
def test_offboard_position_and_body_rate_setpoints(rig_client: Any) -> None:
    rig, cl = rig_client
    thr = _enter_offboard_hover(rig, cl)
    # Body rates only (attitude ignored, bit 128): yaw at 0.5 rad/s.
    yaw_rates = []
    for _ in range(150):
        cl.mav.set_attitude_target_send(0, 1, 1, 128, [1, 0, 0, 0], 0.0, 0.0, 0.5, thr)
        _run(rig, cl, 0.02)
        yaw_rates.append(rig.world.w[2])
    assert np.mean(yaw_rates[-20:]) == pytest.approx(0.5, abs=0.05)
    # Position setpoint (SET_POSITION_TARGET_LOCAL_NED, velocity/accel ignored): go 1 m north.
    p0 = rig.world.p.copy()
    target = p0 + np.array([1.0, 0.0, 0.0])
    mask = 0b110111111000  # use x, y, z; ignore vel, acc, yaw, yaw rate
    for _ in range(300):
        cl.mav.set_position_target_local_ned_send(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, mask, *target, 0, 0, 0, 0, 0, 0, 0, 0
        )
        _run(rig, cl, 0.02)
    assert rig.fc.mode is FlightMode.OFFBOARD
    np.testing.assert_allclose(rig.world.p, target, atol=0.1)


@pytest.mark.timeout(300)
def test_rtl_returns_home_and_lands(rig_client: Any) -> None:
    rig, cl = rig_client
    _enter_offboard_hover(rig, cl)
    home = rig.world.p.copy()
    target = home + np.array([2.0, 1.0, 0.0])
    for _ in range(200):
        cl.mav.set_position_target_local_ned_send(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0b110111111000, *target, 0, 0, 0, 0, 0, 0, 0, 0
        )
        _run(rig, cl, 0.02)
    _cmd(cl, M.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    max_dev = 0.0

    def watch() -> None:
        nonlocal max_dev
        cl.pump()
        if rig.fc.rtl_phase == "land":
            max_dev = max(max_dev, float(np.hypot(*rig.world.p[:2])))

    assert rig.run(20.0, until=lambda: not rig.fc.armed, on_tick=watch)
    assert cl.acks(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == [M.MAV_RESULT_ACCEPTED]
    assert rig.fc.mode is FlightMode.AUTO_RTL
    assert float(np.hypot(*rig.world.p[:2])) < 0.2 and max_dev < 0.3  # home: takeoff point
    assert rig.world.p[2] == pytest.approx(-0.3, abs=0.01)


@pytest.mark.timeout(300)
def test_disarm_in_air_needs_force(rig_client: Any) -> None:
    rig, cl = rig_client
    _takeoff(rig, cl)
    _cmd(cl, M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    _run(rig, cl, 0.1)
    assert cl.acks(400)[-1] == M.MAV_RESULT_DENIED and rig.fc.armed
    _cmd(cl, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
    _run(rig, cl, 0.1)
    assert cl.acks(400)[-1] == M.MAV_RESULT_ACCEPTED and not rig.fc.armed
    assert np.all(rig.fc.u == 0.0)


@pytest.mark.timeout(300)
def test_offboard_loss_failsafe_after_com_of_loss_t(rig_client: Any) -> None:
    rig, cl = rig_client
    _enter_offboard_hover(rig, cl)
    t_last_setpoint = rig.t - 0.02
    assert _run(rig, cl, 3.0, until=lambda: rig.fc.mode is not FlightMode.OFFBOARD)
    dt = rig.t - t_last_setpoint
    assert 1.0 <= dt <= 1.1  # COM_OF_LOSS_T = 1 s
    assert rig.fc.mode is FlightMode.AUTO_LAND  # COM_OBL_RC_ACT = 4 (Land, deploy/)
    _run(rig, cl, 1.5)
    assert any("no offboard" in t for t in cl.texts())
    assert px4_modes.decode(cl.msgs["HEARTBEAT"][-1].custom_mode) is FlightMode.AUTO_LAND


@pytest.mark.timeout(300)
def test_offboard_loss_action_hold_when_configured(rig_client: Any) -> None:
    rig, cl = rig_client
    cl.mav.param_set_send(
        1,
        1,
        b"COM_OBL_RC_ACT",
        struct.unpack("<f", struct.pack("<i", 5))[0],
        M.MAV_PARAM_TYPE_INT32,
    )
    _enter_offboard_hover(rig, cl)
    assert _run(rig, cl, 3.0, until=lambda: rig.fc.mode is not FlightMode.OFFBOARD)
    assert rig.fc.mode is FlightMode.AUTO_LOITER  # COM_OBL_RC_ACT = 5 (Hold)
    _run(rig, cl, 1.5)
    assert rig.fc.armed and rig.world.p[2] < -1.5  # still flying, holding


@pytest.mark.timeout(300)
def test_low_battery_leaves_offboard(rig_client: Any) -> None:
    rig, cl = rig_client
    thr = _enter_offboard_hover(rig, cl)
    # PX4 SITL's SIM_BAT_DRAIN: full → empty in 8 s from now on.
    cl.mav.param_set_send(1, 1, b"SIM_BAT_DRAIN", 8.0, M.MAV_PARAM_TYPE_REAL32)
    # ... and stop at 6 %: critical (7 %) but not emergency (5 %).
    cl.mav.param_set_send(1, 1, b"SIM_BAT_MIN_PCT", 6.0, M.MAV_PARAM_TYPE_REAL32)
    left = False
    for _ in range(400):
        _stream_attitude(cl, thr)
        _run(rig, cl, 0.05)
        if rig.fc.mode is not FlightMode.OFFBOARD:
            left = True
            break
    assert left
    assert rig.fc.mode is FlightMode.AUTO_LAND  # COM_LOW_BAT_ACT = 2 (Land at critical)
    assert rig.fc.battery.remaining < 0.07
    texts = cl.texts()
    assert any("Low battery" in t for t in texts) and any("Critical battery" in t for t in texts)
    cl.msgs["BATTERY_STATUS"].clear()
    _cmd(cl, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_BATTERY_STATUS)
    _run(rig, cl, 0.05)
    bs = cl.msgs["BATTERY_STATUS"][-1]
    assert bs.battery_remaining <= 7
    assert bs.charge_state == M.MAV_BATTERY_CHARGE_STATE_CRITICAL
    # The FC left by itself and says so in HEARTBEAT.
    _run(rig, cl, 1.1)
    assert px4_modes.decode(cl.msgs["HEARTBEAT"][-1].custom_mode) is FlightMode.AUTO_LAND


@pytest.mark.timeout(300)
def test_rc_override_leaves_offboard_to_posctl(rig_client: Any) -> None:
    rig, cl = rig_client
    thr = _enter_offboard_hover(rig, cl)
    rig.fc.rc_override(True)
    for _ in range(10):
        _stream_attitude(cl, thr)
        _run(rig, cl, 0.05)
    assert rig.fc.mode is FlightMode.POSCTL
    _set_mode(cl, FlightMode.OFFBOARD)
    for _ in range(25):
        _stream_attitude(cl, thr)
        _run(rig, cl, 0.05)
    assert cl.acks(176)[-1] == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert rig.fc.mode is FlightMode.POSCTL
    assert any("RC override" in t for t in cl.texts())
    assert px4_modes.decode(cl.msgs["HEARTBEAT"][-1].custom_mode) is FlightMode.POSCTL


@pytest.mark.timeout(300)
def test_local_position_degrades_without_vision(rig_client: Any) -> None:
    rig, cl = rig_client
    _takeoff(rig, cl)
    rig.vision.enabled = False
    t0 = rig.t
    _run(rig, cl, 1.0)
    assert rig.fc.ekf.dead_reckoning(rig.fc.fc_time())  # still valid, flagged
    health = cl.msgs["SYS_STATUS"][-1].onboard_control_sensors_health
    assert not health & M.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    n_before = len(cl.msgs["LOCAL_POSITION_NED"])
    assert _run(rig, cl, 6.0, until=lambda: not rig.fc.position_valid())
    assert rig.t - t0 == pytest.approx(5.0, abs=0.1)  # EKF2_NOAID_TOUT
    n_at_loss = len(cl.msgs["LOCAL_POSITION_NED"])
    _run(rig, cl, 1.0)
    assert len(cl.msgs["LOCAL_POSITION_NED"]) == n_at_loss > n_before  # stream stopped
    assert rig.fc.mode is FlightMode.AUTO_LAND  # descend failsafe
    assert any("no local position" in t for t in cl.texts())


@pytest.mark.timeout(300)
def test_highres_imu_noise_and_bias(rig_client: Any) -> None:
    rig, cl = rig_client
    _run(rig, cl, 2.0)
    imu = cl.msgs["HIGHRES_IMU"]
    g = np.array([[m.xgyro, m.ygyro, m.zgyro] for m in imu])
    a = np.array([[m.xacc, m.yacc, m.zacc] for m in imu])
    assert 90 <= len(imu) <= 110  # 50 Hz
    # White noise of the BMI055 at the 250 Hz sample rate: σ = ND·√fs.
    sigma_g = math.radians(0.014) * math.sqrt(250.0)
    assert np.std(g, axis=0) == pytest.approx([sigma_g] * 3, rel=0.35)
    assert np.mean(a[:, 2]) == pytest.approx(-9.80665, abs=0.2)
    bias = rig.fc.imu.gyro_bias
    np.testing.assert_allclose(np.mean(g, axis=0), bias, atol=4 * sigma_g / math.sqrt(len(g)))


def _hover_with_com_offset(profile: str, send_com: bool) -> tuple[float, float, float]:
    """Offboard level hover; at t0 the CoM moves 5 cm forward (the world's truth). Returns the
    mean |pitch| [rad] over t0..t0+1 s and t0+4..t0+5 s, and the horizontal speed [m/s] at
    t0+5 s that the transient tilt left behind (attitude setpoints have no position loop).
    PX4's stock gains: their slow rate integrator is what the px4 profile is compared on."""
    cl = Client()
    rig = FcRig(client_port=cl.port, profile=profile, param_overrides=PX4_DEFAULT_GAINS)
    try:
        _run(rig, cl, 0.05)
        thr = _enter_offboard_hover(rig, cl)
        r_oc = np.array([0.05, 0.0, 0.0])
        rig.world.r_oc = r_oc
        early, late = [], []
        v0 = rig.world.v.copy()
        t0 = rig.t
        while rig.t - t0 < 5.0:
            _stream_attitude(cl, thr)
            if send_com:
                cl.mav.debug_vect_send(b"COM_OFS", 0, *r_oc)
            _run(rig, cl, 0.02)
            th = euler_zyx(rig.world.R)[1]
            if rig.t - t0 < 1.0:
                early.append(abs(th))
            elif rig.t - t0 > 4.0:
                late.append(abs(th))
        drift = float(np.linalg.norm((rig.world.v - v0)[:2]))
        return float(np.mean(early)), float(np.mean(late)), drift
    finally:
        rig.close()
        cl.close()


@pytest.mark.timeout(300)
def test_profiles_differ_under_static_com_offset() -> None:
    px4_early, px4_late, px4_drift = _hover_with_com_offset("px4", send_com=True)  # ignored
    com_early, com_late, com_drift = _hover_with_com_offset("px4-com", send_com=True)
    # px4: the rate integrator absorbs the 1.5 N m torque over ~1 s: an early pitch error that
    # shrinks, and the speed it built up stays.
    assert px4_early > 0.003
    assert px4_late < 0.3 * px4_early
    assert px4_drift > 0.3
    # px4-com: ΔM = r_OC × F_d e₃ (eq. 25) cancels it from the first sample.
    assert com_early < 0.2 * px4_early
    assert com_late < 0.002
    assert com_drift < 0.3 * px4_drift


@pytest.mark.timeout(300)
@pytest.mark.parametrize("profile", ["px4", "px4-com"])
def test_attitude_setpoint_step_response(profile: str) -> None:
    """SET_ATTITUDE_TARGET roll 10°, yaw 30° from hover: the inner loop tracks it."""
    cl = Client()
    rig = FcRig(client_port=cl.port, profile=profile)
    try:
        _run(rig, cl, 0.05)
        thr = _enter_offboard_hover(rig, cl)
        t0, trace = rig.t, []
        while rig.t - t0 < 3.0:
            _stream_attitude(cl, thr, (math.radians(10.0), 0.0, math.radians(30.0)))
            _run(rig, cl, 0.02)
            trace.append((rig.t - t0, *np.degrees(euler_zyx(rig.world.R))))
        tr = np.array(trace)
        assert np.all(np.abs(tr[tr[:, 0] >= 0.9][:, 1] - 10.0) < 1.0)  # roll settled
        assert tr[:, 1].max() < 12.0
        assert np.all(np.abs(tr[tr[:, 0] >= 2.0][:, 3] - 30.0) < 3.0)  # yaw (weighted, slower)
        assert tr[:, 3].max() < 30.0 * 1.25
    finally:
        rig.close()
        cl.close()


@pytest.mark.timeout(300)
def test_px4_com_without_com_ofs_keeps_pd_offset() -> None:
    # Rate PD has no integrator: without the CoM message the torque leaves a standing error
    # ≈ τ / (K_att · K_rate · M_fs) (pitch: MC_PITCH_P, MC_PITCHRATE_P).
    _, late, _ = _hover_with_com_offset("px4-com", send_com=False)
    g = PX4_DEFAULT_GAINS
    k = g["MC_PITCH_P"] * g["MC_PITCHRATE_P"] * float(max_torque_B()[1])
    assert 0.5 * 1.47 / k < late < 2.0 * 1.47 / k


def _jsbsim_com_hover(profile: str) -> tuple[float, float]:
    """On the JSBSim FDM: hover in offboard, then a 0.3 kg payload 0.5 m forward moves the CoM
    (r_OC ≈ 4.5 cm); the test plays the bridge and sends r_OC as COM_OFS and the thrust for
    the new mass. Mean |pitch| over the first 1 s and over 4–6 s. PX4's stock gains (a slow
    rate integrator, as the profiles are compared on)."""
    fdm_mod = pytest.importorskip("sim.fdm")
    fdm = fdm_mod.HexFDM(dt=0.002)
    cl = Client()
    rig = FcRig(client_port=cl.port, profile=profile, world=fdm, param_overrides=PX4_DEFAULT_GAINS)
    try:
        _run(rig, cl, 0.05)
        thr = _enter_offboard_hover(rig, cl)
        fdm.attach_payload(0.3, np.array([0.5, 0.0, 0.1]))
        r_oc = fdm.r_oc_B
        thr *= fdm.mass_kg / rig.hp.mass_kg
        t0 = rig.t
        early: list[float] = []
        late: list[float] = []
        while rig.t - t0 < 6.0:
            _stream_attitude(cl, thr)
            cl.mav.debug_vect_send(b"COM_OFS", 0, *r_oc)
            _run(rig, cl, 0.02)
            th = abs(euler_zyx(fdm.state().R_IB)[1])
            (early if rig.t - t0 < 1.0 else late if rig.t - t0 > 4.0 else []).append(th)
        return float(np.mean(early)), float(np.mean(late))
    finally:
        rig.close()
        cl.close()


@pytest.mark.timeout(300)
def test_profiles_on_jsbsim_fdm() -> None:
    px4_early, px4_late = _jsbsim_com_hover("px4")
    com_early, com_late = _jsbsim_com_hover("px4-com")
    assert px4_early > 0.01 and px4_late < 0.2 * px4_early
    assert com_early < 0.2 * px4_early
    assert com_late < 0.005


@pytest.mark.timeout(300)
def test_signing_rejects_unsigned_commands() -> None:
    key = bytes(range(32))
    signed = Client(signing_key=key)
    rig = FcRig(client_port=signed.port, signing_key=key, signing_link_id=1)
    unsigned = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{rig.fc.port}", source_system=254, source_component=190, dialect="common"
    )
    try:
        _run(rig, signed, 1.1)
        hb = signed.msgs["HEARTBEAT"]
        assert hb and hb[-1].get_signed()
        unsigned.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        _run(rig, signed, 0.2)
        assert not rig.fc.armed
        _cmd(signed, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        _run(rig, signed, 0.2)
        assert rig.fc.armed and signed.acks(400) == [M.MAV_RESULT_ACCEPTED]
    finally:
        unsigned.close()
        rig.close()
        signed.close()


@pytest.mark.timeout(300)
def test_odometry_mocap_type_is_not_fused() -> None:
    cl = Client()
    rig = FcRig(client_port=cl.port)
    rig.vision.enabled = False
    try:
        _odometry_checks(rig, cl)
    finally:
        rig.close()
        cl.close()


def _send_odometry(rig: FcRig, cl: Client, estimator_type: int, n: int = 20) -> None:
    """``n`` ODOMETRY poses at (1, 2, -0.3) m LOCAL_FRD, 50 Hz, from the given estimator type."""
    nan_cov = [float("nan")] + [0.0] * 20
    for _ in range(n):
        cl.mav.odometry_send(
            0,
            M.MAV_FRAME_LOCAL_FRD,
            M.MAV_FRAME_BODY_FRD,
            1.0,
            2.0,
            -0.3,
            [1, 0, 0, 0],
            0,
            0,
            0,
            0,
            0,
            0,
            nan_cov,
            nan_cov,
            0,
            estimator_type,
            100,
        )
        _run(rig, cl, 0.02)


def _odometry_checks(rig: FcRig, cl: Client) -> None:
    _run(rig, cl, 0.05)
    _send_odometry(rig, cl, M.MAV_ESTIMATOR_TYPE_MOCAP)
    assert not rig.fc.position_valid() and rig.fc.ev_rejected == 20
    _send_odometry(rig, cl, M.MAV_ESTIMATOR_TYPE_VISION)
    assert rig.fc.position_valid()
    np.testing.assert_allclose(rig.fc.ekf.p, [1.0, 2.0, -0.3], atol=0.05)


@pytest.mark.timeout(300)
def test_arming_in_hold_needs_a_position_unless_forced() -> None:
    cl = Client()
    rig = FcRig(client_port=cl.port)
    rig.vision.enabled = False
    try:
        _run(rig, cl, 0.1)
        _cmd(cl, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        _run(rig, cl, 0.1)
        assert cl.acks(400) == [M.MAV_RESULT_DENIED] and not rig.fc.armed
        assert any("no position" in t for t in cl.texts())
        _cmd(cl, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)
        _run(rig, cl, 0.1)
        assert cl.acks(400)[-1] == M.MAV_RESULT_ACCEPTED and rig.fc.armed
    finally:
        rig.close()
        cl.close()


@pytest.mark.timeout(300)
def test_ping_answered(rig_client: Any) -> None:
    rig, cl = rig_client
    cl.mav.ping_send(42, 7, 0, 0)
    _run(rig, cl, 0.02)
    p = cl.msgs["PING"][-1]
    assert (p.seq, p.target_system, p.target_component) == (7, 255, 190)
    assert p.time_usec * 1e-6 == pytest.approx(rig.fc.fc_time(), abs=0.02)


@pytest.mark.timeout(300)
def test_non_finite_setpoints_are_ignored(rig_client: Any) -> None:
    rig, cl = rig_client
    thr = _enter_offboard_hover(rig, cl)
    nan = float("nan")
    for _ in range(30):
        _stream_attitude(cl, thr)
        cl.mav.set_attitude_target_send(0, 1, 1, 7, [nan, 0, 0, 0], 0, 0, 0, thr)
        cl.mav.set_attitude_target_send(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, float("inf"))
        cl.mav.set_attitude_target_send(0, 1, 1, 7, [0, 0, 0, 0], 0, 0, 0, thr)
        cl.mav.debug_vect_send(b"COM_OFS", 0, nan, 0.0, 0.0)
        _run(rig, cl, 0.02)
    assert rig.fc.mode is FlightMode.OFFBOARD
    assert rig.fc.sp.thrust == pytest.approx(thr) and np.all(np.isfinite(rig.fc.u))
    assert np.all(rig.fc.r_oc_B == 0.0)
    assert abs(euler_zyx(rig.world.R)[0]) < 0.02


@pytest.mark.timeout(300)
def test_garbage_on_the_link_is_survived(rig_client: Any) -> None:
    rig, cl = rig_client
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = np.random.default_rng(5)
    for _ in range(50):
        s.sendto(rng.bytes(int(rng.integers(1, 300))), ("127.0.0.1", rig.fc.port))
    s.sendto(b"\xfd\x09" + b"\x00" * 5, ("127.0.0.1", rig.fc.port))
    s.close()
    _run(rig, cl, 0.1)
    _cmd(cl, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _run(rig, cl, 0.1)
    assert cl.acks(400) == [M.MAV_RESULT_ACCEPTED]


def test_rejects_non_loopback_and_bad_profile() -> None:
    from sim.fc import FlightController

    with pytest.raises(ValueError):
        FlightController(profile="ardupilot", mav_port=0)
    with pytest.raises(ValueError):
        FlightController(mav_port=0, peer=("10.0.0.1", 14540))
    fc = FlightController(mav_port=0, peer=None)
    try:
        with pytest.raises(OSError):
            FlightController(mav_port=fc.port, peer=None)
    finally:
        fc.close()
