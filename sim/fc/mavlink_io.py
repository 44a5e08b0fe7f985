"""MAVLink I/O of the FC (PX4 mavlink module): one handler per incoming message type
(:attr:`MavlinkIO.handlers`), the stream scheduler over the table :data:`STREAMS` (message
name → id, default rate, builder), the mavlink module's own commands, TIMESYNC, SETUP_SIGNING
(:mod:`sim.fc.sign_control`) and the controller pin (:class:`ControllerPin`).

Builders and handlers read and drive the :class:`~sim.fc.fc.FlightController` they serve.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from pymavlink.dialects.v20 import common as M

from bridge.core.frames import euler_zyx, quat_to_rot
from drivers.vehicle import px4_modes
from sim.fc.battery import BatteryLevel
from sim.fc.link import Addr, UdpMavlink
from sim.fc.offboard import parse_attitude_target, parse_position_target
from sim.fc.params import PARAM_MESSAGES, handle_param_message

if TYPE_CHECKING:
    from sim.fc.fc import FlightController

# PX4 v1.15.0 release (major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE_OFFICIAL).
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255
CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)

# Local-frame origin reported in HOME_POSITION (PX4 SITL's default home; indoors it only
# anchors lat/lon for clients that want them).
ORIGIN_LAT_DEG, ORIGIN_LON_DEG, ORIGIN_ALT_M = 47.397742, 8.545594, 488.0
EARTH_RADIUS_M = 6378137.0

# Errors of a message with malformed fields: the message is dropped, the link kept.
MALFORMED = (ValueError, KeyError, TypeError, struct.error)

# Messages that command or steer the vehicle: the first one accepted pins its sender (system id
# and address) as the controller, and the same messages from anyone else are then ignored.
PINNING = frozenset(
    {"COMMAND_LONG", "COMMAND_INT", "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED",
     "DEBUG_VECT"}
)  # fmt: skip
# Taken only from the controller once there is one, but they do not pin it: a parameter or key
# tool is a client of its own before a flight (``aerograsp tune --apply``, ``keys provision``).
GUARDED = frozenset({"PARAM_SET", "SETUP_SIGNING"})
# [s] of FC time without a single message from the controller after which the pin falls, so a
# controller restarted on another port can take over; PX4's COM_DL_LOSS_T default (data link
# lost). The offboard-loss failsafe (COM_OF_LOSS_T, 1 s) has the vehicle long before.
PIN_RELEASE_S = 10.0


# ------------------------------------------------------------------------------ time stamps


def boot_ms(fc: FlightController) -> int:
    """time_boot_ms: FC time [ms], wrapping at 2³²."""
    return int(fc.fc_time() * 1000.0) & 0xFFFFFFFF


def usec(fc: FlightController) -> int:
    """time_usec: FC time [µs]."""
    return int(fc.fc_time() * 1e6)


# ------------------------------------------------------------------------------ builders


def _heartbeat(fc: FlightController) -> Any:
    mode = fc.mode
    main, _ = px4_modes.encode(mode)
    auto = main == px4_modes.MAIN_AUTO
    base = px4_modes.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if fc.armed:
        base |= px4_modes.MAV_MODE_FLAG_SAFETY_ARMED
    if main in (px4_modes.MAIN_POSCTL, px4_modes.MAIN_OFFBOARD) or auto:
        base |= M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
    if auto:
        base |= M.MAV_MODE_FLAG_AUTO_ENABLED
    state = M.MAV_STATE_ACTIVE if fc.armed else M.MAV_STATE_STANDBY
    if fc.bat_level >= BatteryLevel.CRITICAL and fc.armed:
        state = M.MAV_STATE_CRITICAL
    return M.MAVLink_heartbeat_message(
        M.MAV_TYPE_HEXAROTOR, M.MAV_AUTOPILOT_PX4, base, px4_modes.custom_mode(mode), state, 3
    )


def _attitude(fc: FlightController) -> Any:
    if fc.att is None:
        return None
    phi, th, psi = euler_zyx(fc.att.R)
    w = fc.gyro
    return M.MAVLink_attitude_message(boot_ms(fc), phi, th, psi, w[0], w[1], w[2])


def _attitude_quaternion(fc: FlightController) -> Any:
    if fc.att is None:
        return None
    q = fc.att.q_IB
    w = fc.gyro
    return M.MAVLink_attitude_quaternion_message(
        boot_ms(fc), q[0], q[1], q[2], q[3], w[0], w[1], w[2], [0.0, 0.0, 0.0, 0.0]
    )


def _attitude_target(fc: FlightController) -> Any:
    q, r = fc.q_sp, fc.rate_sp
    return M.MAVLink_attitude_target_message(
        boot_ms(fc), 0, [float(c) for c in q], r[0], r[1], r[2], fc.thrust_cmd
    )


def _highres_imu(fc: FlightController) -> Any:
    a, w = fc.accel, fc.gyro
    R = fc.att.R if fc.att is not None else np.eye(3)
    mag = R.T @ np.array([0.21, 0.01, 0.43])  # Earth field [gauss] (Zürich-like), body
    alt = ORIGIN_ALT_M + fc.baro_alt
    p_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
    return M.MAVLink_highres_imu_message(
        usec(fc), a[0], a[1], a[2], w[0], w[1], w[2], mag[0], mag[1], mag[2],
        p_hpa, 0.0, alt, 35.0, 0x1FFF, 0,
    )  # fmt: skip


def _local_position_ned(fc: FlightController) -> Any:
    if not fc.position_valid():
        return None  # EKF2 publishes no valid local position: PX4 stops the stream
    p, v = fc.ekf.p, fc.ekf.v
    return M.MAVLink_local_position_ned_message(boot_ms(fc), p[0], p[1], p[2], v[0], v[1], v[2])


SENSORS_PRESENT = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
)


def _sys_status(fc: FlightController) -> Any:
    health = SENSORS_PRESENT
    if not fc.position_valid() or fc.ekf.dead_reckoning(fc.fc_time()):
        health &= ~M.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    if fc.bat_level >= BatteryLevel.CRITICAL:
        health &= ~M.MAV_SYS_STATUS_SENSOR_BATTERY
    b = fc.battery
    return M.MAVLink_sys_status_message(
        SENSORS_PRESENT, SENSORS_PRESENT, health, 300, int(b.voltage_V * 1000),
        int(b.current_A * 100), round(b.remaining * 100), 0, 0, 0, 0, 0, 0, 0, 0, 0,
    )  # fmt: skip


def _extended_sys_state(fc: FlightController) -> Any:
    return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, fc.landed.value)


CHARGE_STATE = {
    BatteryLevel.OK: M.MAV_BATTERY_CHARGE_STATE_OK,
    BatteryLevel.LOW: M.MAV_BATTERY_CHARGE_STATE_LOW,
    BatteryLevel.CRITICAL: M.MAV_BATTERY_CHARGE_STATE_CRITICAL,
    BatteryLevel.EMERGENCY: M.MAV_BATTERY_CHARGE_STATE_EMERGENCY,
}


def _battery_status(fc: FlightController) -> Any:
    b = fc.battery
    cell_mv = int(b.voltage_V / b.cells * 1000)
    volts = [cell_mv] * b.cells + [65535] * (10 - b.cells)
    t_rem = int(b.remaining * b.capacity_Ah * 3600 / max(b.current_A, 0.1))
    return M.MAVLink_battery_status_message(
        0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 2500, volts,
        int(b.current_A * 100), int(b.consumed_mAh), -1, round(b.remaining * 100), t_rem,
        CHARGE_STATE[fc.bat_level], [0, 0, 0, 0], 0, 0,
    )  # fmt: skip


def _home_position(fc: FlightController) -> Any:
    h = fc.home_I
    if h is None:
        return None
    lat = ORIGIN_LAT_DEG + math.degrees(h[0] / EARTH_RADIUS_M)
    lon = ORIGIN_LON_DEG + math.degrees(
        h[1] / (EARTH_RADIUS_M * math.cos(math.radians(ORIGIN_LAT_DEG)))
    )
    return M.MAVLink_home_position_message(
        int(lat * 1e7), int(lon * 1e7), int((ORIGIN_ALT_M - h[2]) * 1000), h[0], h[1], h[2],
        [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, usec(fc),
    )  # fmt: skip


def _timesync(fc: FlightController) -> Any:
    # Our own request (PX4 sends them on every link): tc1 = 0, ts1 = now.
    return M.MAVLink_timesync_message(0, int(fc.fc_time() * 1e9))


def _autopilot_version(fc: FlightController) -> Any:
    return M.MAVLink_autopilot_version_message(
        CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0032,
        fc.uid, [0] * 18,
    )  # fmt: skip


@dataclass(frozen=True, slots=True)
class Stream:
    """A message the FC sends: its id, PX4's onboard-link default rate [Hz] (None: only on
    request) and the builder (None from the builder: nothing to send now)."""

    msg_id: int
    default_hz: float | None
    build: Callable[[FlightController], Any]


# PX4 "onboard" MAVLink mode default stream rates (mavlink_main.cpp, MAVLINK_MODE_ONBOARD).
STREAMS: dict[str, Stream] = {
    "HEARTBEAT": Stream(M.MAVLINK_MSG_ID_HEARTBEAT, 1.0, _heartbeat),
    "ATTITUDE": Stream(M.MAVLINK_MSG_ID_ATTITUDE, 100.0, _attitude),
    "ATTITUDE_QUATERNION": Stream(M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 50.0, _attitude_quaternion),
    "ATTITUDE_TARGET": Stream(M.MAVLINK_MSG_ID_ATTITUDE_TARGET, 10.0, _attitude_target),
    "HIGHRES_IMU": Stream(M.MAVLINK_MSG_ID_HIGHRES_IMU, 50.0, _highres_imu),
    "LOCAL_POSITION_NED": Stream(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 30.0, _local_position_ned),
    "SYS_STATUS": Stream(M.MAVLINK_MSG_ID_SYS_STATUS, 5.0, _sys_status),
    "EXTENDED_SYS_STATE": Stream(M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0, _extended_sys_state),
    "BATTERY_STATUS": Stream(M.MAVLINK_MSG_ID_BATTERY_STATUS, 0.5, _battery_status),
    "HOME_POSITION": Stream(M.MAVLINK_MSG_ID_HOME_POSITION, 0.5, _home_position),
    "TIMESYNC": Stream(M.MAVLINK_MSG_ID_TIMESYNC, 10.0, _timesync),
    "AUTOPILOT_VERSION": Stream(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, None, _autopilot_version),
}
DEFAULT_RATES_HZ: dict[str, float] = {
    name: s.default_hz for name, s in STREAMS.items() if s.default_hz is not None
}
_ID_TO_NAME = {s.msg_id: name for name, s in STREAMS.items()}


# ------------------------------------------------------------------------------ the module


class ControllerPin:
    """Who may command the vehicle: the sender of the first :data:`PINNING` message (system id,
    and address over UDP), held while it is heard from (any message refreshes it) and released
    after :data:`PIN_RELEASE_S` of silence. Pure: names, ids, addresses and times in."""

    def __init__(self, release_s: float = PIN_RELEASE_S) -> None:
        self.release_s = release_s
        self.system: int | None = None
        self.address: Addr | None = None
        self.t_heard = -math.inf
        self.foreign = 0  # PINNING/GUARDED messages ignored: another system or address
        self.pins = 0

    def admit(self, name: str, sysid: int, addr: Addr | None, t: float) -> bool:
        """Whether message ``name`` from (``sysid``, ``addr``) at FC time ``t`` [s] may act."""
        if self.system is not None and t - self.t_heard > self.release_s:
            self.system, self.address = None, None
        mine = self.system is not None and sysid == self.system and addr == self.address
        if mine:
            self.t_heard = t
        if name in PINNING:
            if self.system is None:
                self.system, self.address, self.t_heard = sysid, addr, t
                self.pins += 1
                return True
            if not mine:
                self.foreign += 1
                return False
        elif name in GUARDED and self.system is not None and not mine:
            self.foreign += 1
            return False
        return True


@dataclass(frozen=True, slots=True)
class Handler:
    """Handler of one incoming message type; ``targeted``: only when target_system is 0 or
    ours. A handler returns False when it drops the message (listeners do not see it)."""

    fn: Callable[[Any, float], bool | None]
    targeted: bool = False


class MavlinkIO:
    """Reads, dispatches and answers MAVLink for ``fc``; sends the due streams."""

    def __init__(
        self,
        fc: FlightController,
        link: UdpMavlink,
        stream_rates_hz: dict[str, float] | None = None,
    ) -> None:
        self._fc = fc
        self.link = link
        self.rates_hz = dict(DEFAULT_RATES_HZ)
        if stream_rates_hz:
            self.rates_hz.update(stream_rates_hz)
        self._next_send: dict[str, float] = {k: 0.0 for k in self.rates_hz}
        # TIMESYNC (PX4 semantics): remote − local offset [ns], from our own requests.
        self.ts_offset_ns: float | None = None
        self.ts_rtt_ns: float | None = None
        self.ts_answered = 0
        self.listeners: list[Callable[[Any], None]] = []
        self.pin = ControllerPin()
        self.handlers: dict[str, Handler] = {
            "COMMAND_LONG": Handler(self._on_command_long, targeted=True),
            "COMMAND_INT": Handler(self._on_command_int, targeted=True),
            "SET_ATTITUDE_TARGET": Handler(self._on_attitude_target, targeted=True),
            "SET_POSITION_TARGET_LOCAL_NED": Handler(self._on_position_target, targeted=True),
            "VISION_POSITION_ESTIMATE": Handler(self._on_vision_position_estimate),
            "ODOMETRY": Handler(self._on_odometry),
            "DEBUG_VECT": Handler(self._on_debug_vect),
            "PING": Handler(self._on_ping),
            "TIMESYNC": Handler(self._on_timesync),
            "SETUP_SIGNING": Handler(self._on_setup_signing, targeted=True),
            # (addressing checked inside: listeners see parameter traffic for any target)
            **{t: Handler(self._on_param) for t in PARAM_MESSAGES},
        }
        # The mavlink module's own commands; the autotune's, then the commander's.
        self.commands: dict[int, Callable[[Any, int, list[float]], None]] = {
            M.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            M.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
        }

    # ---------------------------------------------------------------- I/O
    def poll(self) -> None:
        """Handle every waiting datagram, then send the streams that are due. Never blocks."""
        for msg, addr in self.link.receive():
            try:
                self.dispatch(msg, addr)
            except MALFORMED:
                continue
        self.send_streams()

    def dispatch(self, msg: Any, addr: Addr | None = None) -> None:
        """Handle ``msg`` from ``addr``: addressing, then the controller pin, then its handler;
        listeners see what was not dropped."""
        name = msg.get_type()
        h = self.handlers.get(name)
        if h is not None and h.targeted and msg.target_system not in (0, self._fc.sysid):
            return
        if not self.pin.admit(name, msg.get_srcSystem(), addr, self._fc.fc_time()):
            return
        self.link.pinned = self.pin.address
        if h is not None and h.fn(msg, self._fc.fc_time()) is False:
            return
        for cb in self.listeners:
            cb(msg)

    def send(self, msg: Any) -> None:
        self.link.send(msg)

    def send_streams(self) -> None:
        t = self._fc.fc_time()
        for name, hz in self.rates_hz.items():
            if hz <= 0:
                continue
            nxt = self._next_send.get(name, 0.0)
            if t >= nxt:
                self.emit(name)
                per = 1.0 / hz
                self._next_send[name] = nxt + per if t - nxt < per else t + per

    def emit(self, name: str) -> None:
        """Build and send the message ``name`` now (nothing if it has nothing to say)."""
        s = STREAMS.get(name)
        if s is None:
            return
        m = s.build(self._fc)
        if m is not None:
            self.send(m)

    # ---------------------------------------------------------------- commands
    def _ack(self, cmd: int, result: int, msg: Any) -> None:
        self.send(
            M.MAVLink_command_ack_message(
                cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _command(self, msg: Any, cmd: int, prm: list[float]) -> None:
        own = self.commands.get(cmd)
        if own is not None:
            own(msg, cmd, prm)
            return
        at = self._fc.autotune.commands.get(cmd)
        result = at(prm) if at is not None else self._fc.commander.handle_command(cmd, prm)
        self._ack(cmd, int(M.MAV_RESULT_UNSUPPORTED) if result is None else result, msg)

    def _on_command_long(self, msg: Any, fct: float) -> None:
        prm = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._command(msg, msg.command, prm)

    def _on_command_int(self, msg: Any, fct: float) -> None:
        prm = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
        self._command(msg, msg.command, prm)

    def _cmd_set_message_interval(self, msg: Any, cmd: int, prm: list[float]) -> None:
        name = _ID_TO_NAME.get(int(prm[0]))
        if name is None or STREAMS[name].default_hz is None:
            self._ack(cmd, M.MAV_RESULT_DENIED, msg)
            return
        us = prm[1]
        if us < -0.5:
            self.rates_hz[name] = 0.0
        elif us < 0.5:
            self.rates_hz[name] = DEFAULT_RATES_HZ.get(name, 0.0)
        else:
            self.rates_hz[name] = 1e6 / us
        self._next_send[name] = 0.0
        self._ack(cmd, M.MAV_RESULT_ACCEPTED, msg)

    def _cmd_request_message(self, msg: Any, cmd: int, prm: list[float]) -> None:
        name = _ID_TO_NAME.get(int(prm[0]))
        if name is None:
            self._ack(cmd, M.MAV_RESULT_DENIED, msg)
            return
        self._ack(cmd, M.MAV_RESULT_ACCEPTED, msg)
        self.emit(name)

    def _cmd_request_capabilities(self, msg: Any, cmd: int, prm: list[float]) -> None:
        self._ack(cmd, M.MAV_RESULT_ACCEPTED, msg)
        self.emit("AUTOPILOT_VERSION")

    # ---------------------------------------------------------------- setpoints
    def _on_attitude_target(self, msg: Any, fct: float) -> None:
        sp = parse_attitude_target(msg, fct, self._fc.sp.thrust)
        if sp is not None:
            self._fc.sp = sp

    def _on_position_target(self, msg: Any, fct: float) -> None:
        sp = parse_position_target(msg, fct)
        if sp is not None:
            self._fc.sp = sp

    def _on_debug_vect(self, msg: Any, fct: float) -> None:
        name = msg.name.decode() if isinstance(msg.name, bytes) else str(msg.name)
        if name.rstrip("\x00") == "COM_OFS":
            self._fc.set_com_offset(np.array([msg.x, msg.y, msg.z], dtype=float), fct)

    # ---------------------------------------------------------------- vision
    def _on_vision_position_estimate(self, msg: Any, fct: float) -> None:
        p = np.array([msg.x, msg.y, msg.z])
        self._fc.fuse_vision(fct, self.sync_stamp(msg.usec, fct), p, msg.yaw, None)

    def _on_odometry(self, msg: Any, fct: float) -> bool:
        if msg.frame_id not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_FRD):
            self._fc.ev_rejected += 1
            return False
        if msg.estimator_type not in (M.MAV_ESTIMATOR_TYPE_VISION, M.MAV_ESTIMATOR_TYPE_VIO):
            self._fc.ev_rejected += 1  # EKF2 does not fuse MOCAP-typed odometry
            return False
        q = np.array(msg.q, dtype=float)
        yaw = euler_zyx(quat_to_rot(q))[2] if np.all(np.isfinite(q)) else math.nan
        v = np.array([msg.vx, msg.vy, msg.vz])
        p = np.array([msg.x, msg.y, msg.z])
        t_meas = self.sync_stamp(msg.time_usec, fct)
        self._fc.fuse_vision(fct, t_meas, p, yaw, v if np.all(np.isfinite(v)) else None)
        return True

    # ---------------------------------------------------------------- time
    def sync_stamp(self, usec_remote: int, fct: float) -> float:
        """Measurement time on the FC clock [s] of a sender's ``usec_remote``: mapped through
        TIMESYNC once it has an answer (PX4's sync_stamp), else the arrival time ``fct``."""
        if self.ts_offset_ns is not None and usec_remote > 0:
            cand = usec_remote * 1e-6 - self.ts_offset_ns * 1e-9
            if fct - 0.5 < cand <= fct + 1e-3:
                return cand
        return fct

    def _on_timesync(self, msg: Any, fct: float) -> None:
        now_ns = int(fct * 1e9)
        if msg.tc1 == 0:
            self.send(M.MAVLink_timesync_message(now_ns, msg.ts1))
            self.ts_answered += 1
        elif msg.ts1 > 0:
            # Answer to our request: ts1 is our send time, tc1 the peer's clock.
            rtt = now_ns - msg.ts1
            if 0 <= rtt < 1e9:
                off = msg.tc1 - (msg.ts1 + now_ns) / 2.0
                if self.ts_offset_ns is None or abs(off - self.ts_offset_ns) > 1e8:
                    self.ts_offset_ns = off
                else:
                    self.ts_offset_ns += 0.1 * (off - self.ts_offset_ns)
                self.ts_rtt_ns = float(rtt)

    def _on_ping(self, msg: Any, fct: float) -> None:
        # MAVLink ping protocol: answer requests (target 0) addressed back to the sender.
        if msg.target_system == 0 and msg.target_component == 0:
            self.send(
                M.MAVLink_ping_message(
                    usec(self._fc), msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                )
            )

    # ---------------------------------------------------------------- signing
    def _on_setup_signing(self, msg: Any, fct: float) -> None:
        # Reaching here, it passed the signing check: unsigned only while no key was set.
        sign = self.link.sign
        if sign.setup_signing(msg):
            self._fc.events.append(
                (self._fc.t_world, "signing key set" if sign.active else "signing off")
            )

    def link_counters(self) -> dict[str, int]:
        """The link's guard counters (signing, controller pin) for reports."""
        c = self.link.sign.counters
        return {
            "signing": int(self.link.sign.active),
            "rx_signed_ok": c.rx_signed_ok,
            "rx_unsigned": c.rx_unsigned,
            "rx_bad_signature": c.rx_bad_signature,
            "rx_replayed": c.rx_replayed,
            "rx_foreign": self.pin.foreign,
            "key_changes": c.key_changes,
        }

    # ---------------------------------------------------------------- parameters
    def _on_param(self, msg: Any, fct: float) -> None:
        if msg.target_system not in (0, self._fc.sysid):
            return
        for m in handle_param_message(self._fc.params, msg):
            self.send(m)


__all__ = [
    "CAPABILITIES",
    "DEFAULT_RATES_HZ",
    "FLIGHT_SW_VERSION",
    "GUARDED",
    "ORIGIN_ALT_M",
    "ORIGIN_LAT_DEG",
    "ORIGIN_LON_DEG",
    "PINNING",
    "PIN_RELEASE_S",
    "STREAMS",
    "ControllerPin",
    "Handler",
    "MavlinkIO",
    "Stream",
]
