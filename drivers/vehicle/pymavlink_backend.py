"""PX4 over MAVLink 2 with pymavlink's codec on the asyncio loop (the full-featured backend).

Transport and parsers: :mod:`drivers.vehicle.mavlink_link`. Everything runs on the event loop:
frames arrive through a datagram protocol (UDP) or ``add_reader`` (serial), writes never block.

What it does on the wire (MAVLink common, v2 framing):

* HEARTBEAT out at 1 Hz as ``MAV_TYPE_ONBOARD_CONTROLLER``; the autopilot's HEARTBEAT gives
  armed / PX4 custom mode; none for ``heartbeat_timeout_s`` → ``LINK_LOST``, next one → ``LINK_UP``.
* TIMESYNC requests at ``timesync_rate_hz`` (and answers to the FC's own requests); the fitted
  offset maps every FC timestamp (``time_boot_ms`` / ``time_usec``) onto the NUC clock. Until it
  has converged a sample is stamped with its arrival time. A mapped time is never later than the
  arrival time.
* Commands: COMMAND_LONG with retries (``confirmation`` counts up) until COMMAND_ACK;
  ``IN_PROGRESS`` extends the wait; any other non-ACCEPTED result → :class:`CommandRejected`
  (with the FC's last STATUSTEXT), no answer → :class:`DeviceTimeout`. Mode changes are
  DO_SET_MODE (PX4 custom modes) and are confirmed by the next HEARTBEAT.
* The FC leaving OFFBOARD while we expect OFFBOARD → ``LEFT_OFFBOARD`` with the last STATUSTEXT.
* SET_ATTITUDE_TARGET: q (w, x, y, z — MAVLink's order too), thrust in [0, 1] through the thrust
  curve, roll/pitch rates masked (yaw rate too unless given). At most ``setpoint_rate_hz``: a new
  setpoint goes out at once if its slot is free, else at the next tick (newest wins); when the
  controller misses slots the latest one is repeated, for at most ``setpoint_hold_s`` (then the
  FC's offboard-loss failsafe must see silence).
* CoM offset → ``DEBUG_VECT`` "COM_OFS" (x, y, z = r_OC^B [m] FRD, time_usec = NUC time [µs]).
* Mocap → VISION_POSITION_ESTIMATE (or ODOMETRY, LOCAL_FRD / estimator VISION), at most
  ``vision_rate_hz``: calls in between only replace the pending pose (newest wins).
  ``usec`` is the pose's measurement time. ``vision_time_base="local"`` (default) sends it on
  the NUC clock: PX4 (``mavlink_receiver``: ``_mavlink_timesync.sync_stamp(usec)``) and the SITL
  FC map it through *their* TIMESYNC with us, which is why we answer the FC's TIMESYNC requests.
  ``"fc"`` sends it already mapped to FC time through our own offset (for firmware that does not
  convert; stock PX4 would then reject the stamp as off and fall back to arrival time).
* Parameters: PARAM_REQUEST_READ / PARAM_SET → PARAM_VALUE with retries (PX4 bytewise int32).
* SET_MESSAGE_INTERVAL for the streams in ``message_rates_hz`` right after connecting.
* MAVLink 2 signing with ``signing_key`` (32 bytes, hex string accepted; the bridge config turns
  it on by default, key from a 0600 file): unsigned and badly signed frames are dropped and
  counted (``link.counters.rx_unsigned`` / ``rx_bad_signature``).
* The link pins the autopilot on its first HEARTBEAT (``target_system`` if given): frames from
  another system id or address are dropped (``link.counters.rx_foreign``) and never redirect
  what we send.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct
from collections.abc import Callable
from typing import Any

from bridge.clock import Clock, lockstep_of
from bridge.clock import wait_for as clock_wait_for
from bridge.errors import ConfigError, DeviceTimeout, LinkError
from bridge.types import F64, FlightMode
from drivers.registry import register
from drivers.vehicle import mavlink_link as ml
from drivers.vehicle.common import DEFAULT_MESSAGE_RATES_HZ as DEFAULT_MESSAGE_RATES_HZ
from drivers.vehicle.common import Px4Vehicle
from drivers.vehicle.common import VehicleCounters as VehicleCounters
from drivers.vehicle.settings import LINK_DEFAULTS, VehicleSection

log = logging.getLogger(__name__)

M = ml.MAV

_REJECT_RESULTS = {
    M.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily rejected",
    M.MAV_RESULT_DENIED: "denied",
    M.MAV_RESULT_UNSUPPORTED: "unsupported",
    M.MAV_RESULT_FAILED: "failed",
}


@register("vehicle", "pymavlink")
class PymavlinkVehicle(Px4Vehicle):
    """PX4 over MAVLink 2 (UDP or serial) with pymavlink.

    ``url``: ``udpin:HOST:PORT`` (listen, answer the last sender; the FC/SITL sends to us),
    ``udpout:HOST:PORT`` (we talk first), ``serial:/dev/ttyACM0[:BAUD]`` or ``/dev/ttyACM0``.
    ``thrust_curve``: callable N → normalised thrust, or a curve object (see
    :func:`drivers.vehicle.thrust.as_thrust_map`); None → linear through ``hover_thrust``.
    """

    def __init__(
        self,
        url: str = LINK_DEFAULTS.url,
        baud: int = LINK_DEFAULTS.baud,
        clock: Clock | None = None,
        thrust_curve: Any = None,
        source_system: int = 1,
        source_component: int = 191,
        target_system: int | None = None,
        target_component: int = 1,
        signing_key: bytes | str | None = None,
        signing_link_id: int = LINK_DEFAULTS.signing_link_id,
        setpoint_rate_hz: float = LINK_DEFAULTS.setpoint_rate_hz,
        setpoint_hold_s: float = 0.25,
        vision_rate_hz: float = LINK_DEFAULTS.vision_rate_hz,
        vision_message: str = "vision_position_estimate",
        vision_time_base: str = "local",
        heartbeat_timeout_s: float = LINK_DEFAULTS.heartbeat_timeout_s,
        heartbeat_rate_hz: float = 1.0,
        timesync_rate_hz: float = 10.0,
        command_timeout_s: float = 0.5,
        command_retries: int = 3,
        mode_confirm_timeout_s: float = 2.5,
        message_rates_hz: dict[str, float] | None = None,
        hover_thrust: float = LINK_DEFAULTS.hover_thrust,
        timesync: Any = None,
    ) -> None:
        super().__init__(
            clock=clock,
            thrust_curve=thrust_curve,
            hover_thrust=hover_thrust,
            setpoint_rate_hz=setpoint_rate_hz,
            setpoint_hold_s=setpoint_hold_s,
            vision_rate_hz=vision_rate_hz,
            vision_message=vision_message,
            vision_time_base=vision_time_base,
            heartbeat_timeout_s=heartbeat_timeout_s,
            timesync_rate_hz=timesync_rate_hz,
            mode_confirm_timeout_s=mode_confirm_timeout_s,
            command_timeout_s=command_timeout_s,
            message_rates_hz=message_rates_hz,
            timesync=timesync,
        )
        if heartbeat_timeout_s <= 0 or command_timeout_s <= 0 or command_retries < 0:
            raise ConfigError("timeouts must be > 0 and retries >= 0")
        key: bytes | None
        if isinstance(signing_key, str):
            key = bytes.fromhex(signing_key) if signing_key else None
        else:
            key = signing_key
        self.link = ml.MavlinkLink(
            url,
            self._on_message,
            self.clock.now,
            baud=baud,
            source_system=source_system,
            source_component=source_component,
            signing_key=key,
            signing_link_id=signing_link_id,
            target_system=target_system,
            lockstep=lockstep_of(self.clock),
        )
        self.target_system = target_system
        self.target_component = target_component
        self.heartbeat_period = 1.0 / heartbeat_rate_hz
        self.command_retries = command_retries

        self._first_hb: asyncio.Event | None = None
        self._cmd_waiters: dict[int, asyncio.Future[Any]] = {}
        self._cmd_in_progress: set[int] = set()
        self._cmd_locks: dict[int, asyncio.Lock] = {}
        self._param_waiters: dict[str, list[asyncio.Future[Any]]] = {}
        self._param_list: dict[int, Any] | None = None  # index → PARAM_VALUE while listing
        self._param_types: dict[str, int] = {}  # name → MAV_PARAM_TYPE, as the FC reports it
        self._param_list_seen: asyncio.Event | None = None
        self._sp_msg: Any = None  # the newest SET_ATTITUDE_TARGET

    @classmethod
    def from_config(
        cls, section: VehicleSection, *, clock: Clock | None = None, thrust_curve: Any = None
    ) -> PymavlinkVehicle:
        """The backend from its config section (``[vehicle]``); with ``signing``, the key is read
        from ``signing_key_file``."""
        key: bytes | None = None
        if section.signing:
            from drivers.vehicle.signing import read_key_file

            key = read_key_file(section.signing_key_file)
        return cls(
            url=section.url, baud=section.baud, clock=clock, thrust_curve=thrust_curve,
            setpoint_rate_hz=section.setpoint_rate_hz, vision_rate_hz=section.vision_rate_hz,
            heartbeat_timeout_s=section.heartbeat_timeout_s, signing_key=key,
            signing_link_id=section.signing_link_id,
        )  # fmt: skip

    # ---------------------------------------------------------------------------- lifecycle --
    async def _connect(self, timeout: float) -> None:
        self._first_hb = asyncio.Event()
        await self.link.open()
        self._closed = False
        self._tasks = [
            asyncio.create_task(self._heartbeat_loop(), name="mav-heartbeat"),
            asyncio.create_task(self._watchdog_loop(), name="mav-watchdog"),
            asyncio.create_task(self._timesync_loop(), name="mav-timesync"),
            asyncio.create_task(self._setpoint_loop(), name="mav-setpoints"),
        ]
        try:
            await clock_wait_for(self.clock, self._first_hb.wait(), timeout)
        except TimeoutError:
            await self._close()
            raise DeviceTimeout(
                f"no autopilot HEARTBEAT on {self.link.url} within {timeout} s"
            ) from None
        await self._await_timesync(timeout)
        self._tasks.append(asyncio.create_task(self._request_intervals(), name="mav-intervals"))

    async def _close(self) -> None:
        await self._cancel_tasks()
        for fut in self._cmd_waiters.values():
            if not fut.done():
                fut.set_exception(LinkError("vehicle link closed"))
        self._cmd_waiters.clear()
        await self.link.close()

    # ------------------------------------------------------------------------- periodic loops --
    async def _heartbeat_loop(self) -> None:
        await self._every(self.heartbeat_period, self._send_heartbeat)

    def _send_heartbeat(self) -> None:
        self.link.send(
            M.MAVLink_heartbeat_message(
                ml.MAV_TYPE_ONBOARD_CONTROLLER,
                ml.MAV_AUTOPILOT_INVALID,
                0,
                0,
                M.MAV_STATE_ACTIVE,
                3,
            )
        )

    async def _watchdog_loop(self) -> None:
        await self._every(0.05, self._check_link)

    async def _timesync_loop(self) -> None:
        await self._every(self.timesync_period, self._send_timesync)

    def _timesync_ready(self) -> bool:
        return self.link.peer is not None

    def _tx_timesync(self, tc1: int, ts1: int) -> None:
        self.link.send(M.MAVLink_timesync_message(tc1, ts1))

    async def _setpoint_loop(self) -> None:
        await self._every(self.setpoint_period, self._setpoint_tick)

    def _has_setpoint(self) -> bool:
        return self._sp_msg is not None

    def _tx_setpoint(self, now: float) -> None:
        self._sp_msg.time_boot_ms = self._boot_ms(now)
        if self.link.send(self._sp_msg):
            self.counters.setpoints_sent += 1
        self._sp_pending = False
        self._sp_last_tx = now

    # ------------------------------------------------------------------------------- receive --
    def _from_target(self, msg: Any) -> bool:
        return self.target_system is None or msg.get_srcSystem() == self.target_system

    def _on_message(self, msg: Any, t_rx: float) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg, t_rx)
            return
        if not self._from_target(msg):
            return
        tel = self.telemetry
        if kind == "TIMESYNC":
            self._handle_timesync(int(msg.tc1), int(msg.ts1), t_rx)
        elif kind == "ATTITUDE_QUATERNION":
            a = ml.attitude_from_msg(msg, self._stamp(msg.time_boot_ms * 1e-3, t_rx))
            if a is not None:
                tel.attitude = a
        elif kind == "HIGHRES_IMU":
            imu = ml.imu_from_msg(msg, self._stamp(msg.time_usec * 1e-6, t_rx))
            if imu is not None:
                tel.imu = imu
        elif kind == "LOCAL_POSITION_NED":
            lp = ml.local_position_from_msg(msg, self._stamp(msg.time_boot_ms * 1e-3, t_rx))
            if lp is not None:
                tel.local_position = lp
        elif kind == "BATTERY_STATUS":
            tel.battery = ml.battery_from_battery_status(msg, self._stamp_arrival(t_rx))
        elif kind == "SYS_STATUS":
            # BATTERY_STATUS is richer; SYS_STATUS only until one arrived
            if tel.battery is None or self.link.counters.rx_by_type.get("BATTERY_STATUS", 0) == 0:
                tel.battery = ml.battery_from_sys_status(msg, self._stamp_arrival(t_rx))
        elif kind == "EXTENDED_SYS_STATE":
            self._set_landed(ml.landed_from_extended_sys_state(msg))
        elif kind == "STATUSTEXT":
            self._note_statustext(ml.statustext_str(msg), str(int(msg.severity)), t_rx)
        elif kind == "COMMAND_ACK":
            self._on_command_ack(msg)
        elif kind == "PARAM_VALUE":
            self._on_param_value(msg)

    def _on_heartbeat(self, msg: Any, t_rx: float) -> None:
        if not ml.heartbeat_is_autopilot(msg):
            return
        if self.target_system is None:
            self.target_system = msg.get_srcSystem()
            self.target_component = msg.get_srcComponent()
        elif (msg.get_srcSystem(), msg.get_srcComponent()) != (
            self.target_system,
            self.target_component,
        ):
            return
        self._on_autopilot_heartbeat(msg, t_rx)

    def _heartbeat_seen(self) -> None:
        if self._first_hb is not None:
            self._first_hb.set()

    # ------------------------------------------------------------------------------ commands --
    def _on_command_ack(self, msg: Any) -> None:
        # MAVLink 2 acks name their requester; skip those meant for another GCS on a shared link
        tgt = int(getattr(msg, "target_system", 0) or 0)
        if tgt not in (0, self.link.mav.srcSystem):
            return
        tgt_c = int(getattr(msg, "target_component", 0) or 0)
        if tgt_c not in (0, self.link.mav.srcComponent):
            return
        fut = self._cmd_waiters.get(int(msg.command))
        if fut is None or fut.done():
            return
        if int(msg.result) == M.MAV_RESULT_IN_PROGRESS:
            # keep waiting; the sender loop sees the flag and stops retransmitting
            self._cmd_in_progress.add(int(msg.command))
            return
        fut.set_result(msg)

    async def command_long(
        self, command: int, *params: float, timeout: float | None = None, retries: int | None = None
    ) -> Any:
        """Send COMMAND_LONG and await its final COMMAND_ACK (returns it when ACCEPTED).

        Raises CommandRejected (any other result) or DeviceTimeout (no ack after retries).
        Two calls with the same command id run one after the other (acks carry no request id)."""
        lock = self._cmd_locks.setdefault(command, asyncio.Lock())
        async with lock:
            return await self._command_long_once(command, *params, timeout=timeout, retries=retries)

    async def _command_long_once(
        self, command: int, *params: float, timeout: float | None = None, retries: int | None = None
    ) -> Any:
        if not self.link.is_open:
            raise LinkError("vehicle link is not open")
        if len(params) > 7:
            raise ValueError("COMMAND_LONG takes 7 params")
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        timeout = self.command_timeout_s if timeout is None else timeout
        retries = self.command_retries if retries is None else retries
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()
        self._cmd_waiters[command] = fut
        tgt_s = self.target_system if self.target_system is not None else 1
        try:
            for attempt in range(retries + 1):
                if attempt:
                    self.counters.command_retries += 1
                self.link.send(
                    M.MAVLink_command_long_message(
                        tgt_s, self.target_component, command, min(attempt, 255), *p
                    )
                )
                self.counters.commands_sent += 1
                try:
                    ack = await clock_wait_for(self.clock, asyncio.shield(fut), timeout)
                    break
                except TimeoutError:
                    if command in self._cmd_in_progress:
                        # FC is working on it: wait (longer) without resending
                        try:
                            ack = await clock_wait_for(
                                self.clock, asyncio.shield(fut), 10 * timeout
                            )
                            break
                        except TimeoutError:
                            pass
                    continue
            else:
                self.counters.commands_timed_out += 1
                raise DeviceTimeout(
                    f"{ml.command_name(command)}: no COMMAND_ACK after "
                    f"{retries + 1} tries of {timeout} s"
                )
        finally:
            if self._cmd_waiters.get(command) is fut:
                del self._cmd_waiters[command]
            self._cmd_in_progress.discard(command)
            if not fut.done():
                fut.cancel()
        res = int(ack.result)
        if res != M.MAV_RESULT_ACCEPTED:
            why = _REJECT_RESULTS.get(res, ml.result_name(res))
            raise self._rejection(f"{ml.command_name(command)} {why}")
        return ack

    async def _arm(self, arm: bool, force: bool = False) -> None:
        await self.command_long(
            M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0, 21196.0 if force else 0.0
        )
        await self._wait_armed(arm)

    async def _set_mode(self, mode: FlightMode) -> None:
        main, sub = self._encode_mode(mode)
        await self._mode_command(mode, M.MAV_CMD_DO_SET_MODE, *self._do_set_mode_params(main, sub))

    async def _mode_command(self, mode: FlightMode, command: int, *params: float) -> None:
        """Send a command that changes the mode and await its HEARTBEAT confirmation."""
        await self._change_mode(mode, lambda: self.command_long(command, *params))

    async def _land(self) -> None:
        nan = math.nan
        await self._mode_command(
            FlightMode.AUTO_LAND, M.MAV_CMD_NAV_LAND, nan, nan, nan, nan, nan, nan, nan
        )

    async def takeoff(self, altitude_amsl_m: float = math.nan) -> None:
        """MAV_CMD_NAV_TAKEOFF (PX4: AUTO.TAKEOFF to MIS_TAKEOFF_ALT if altitude is NaN)."""
        nan = math.nan
        await self._mode_command(
            FlightMode.AUTO_TAKEOFF,
            M.MAV_CMD_NAV_TAKEOFF,
            nan,
            nan,
            nan,
            nan,
            nan,
            nan,
            altitude_amsl_m,
        )

    # ---------------------------------------------------------------------------- parameters --
    def _on_param_value(self, msg: Any) -> None:
        pid = msg.param_id
        if isinstance(pid, bytes | bytearray):
            pid = bytes(pid).split(b"\0", 1)[0].decode("ascii", "replace")
        self._param_types[str(pid).rstrip("\0")] = int(msg.param_type)
        for fut in self._param_waiters.pop(str(pid).rstrip("\0"), []):
            if not fut.done():
                fut.set_result(msg)
        if self._param_list is not None and 0 <= int(msg.param_index) < 0xFFFF:
            self._param_list[int(msg.param_index)] = msg
            if self._param_list_seen is not None:
                self._param_list_seen.set()

    async def _param_exchange(
        self,
        name: str,
        send: Callable[[], None],
        accept: Callable[[Any], bool],
        timeout: float | None,
        retries: int | None,
    ) -> Any:
        if len(name) > 16:
            raise ConfigError(f"parameter name {name!r} longer than 16 characters")
        timeout = 4 * self.command_timeout_s if timeout is None else timeout
        retries = self.command_retries if retries is None else retries
        loop = asyncio.get_running_loop()
        for attempt in range(retries + 1):
            if attempt:
                self.counters.param_retries += 1
            fut: asyncio.Future[Any] = loop.create_future()
            self._param_waiters.setdefault(name, []).append(fut)
            send()
            try:
                msg = await clock_wait_for(self.clock, fut, timeout)
            except TimeoutError:
                continue
            finally:
                waiters = self._param_waiters.get(name, [])
                if fut in waiters:
                    waiters.remove(fut)
            if accept(msg):
                return msg
        raise DeviceTimeout(
            f"parameter {name}: no (matching) PARAM_VALUE after {retries + 1} tries"
        )

    @staticmethod
    def _decode_param(msg: Any) -> float | int:
        t = int(msg.param_type)
        if t in (M.MAV_PARAM_TYPE_REAL32, M.MAV_PARAM_TYPE_REAL64):
            return float(msg.param_value)
        # PX4 sends integers bytewise in the float's four bytes
        raw = struct.pack("<f", msg.param_value)
        fmt = {
            M.MAV_PARAM_TYPE_UINT8: "<Bxxx",
            M.MAV_PARAM_TYPE_INT8: "<bxxx",
            M.MAV_PARAM_TYPE_UINT16: "<Hxx",
            M.MAV_PARAM_TYPE_INT16: "<hxx",
            M.MAV_PARAM_TYPE_UINT32: "<I",
        }.get(t, "<i")
        return int(struct.unpack(fmt, raw)[0])

    async def get_param(
        self, name: str, timeout: float | None = None, retries: int | None = None
    ) -> float | int:
        """PARAM_REQUEST_READ → value (float, or int for integer parameters)."""
        tgt = self.target_system if self.target_system is not None else 1

        def send() -> None:
            self.link.send(
                M.MAVLink_param_request_read_message(
                    tgt, self.target_component, name.encode("ascii"), -1
                )
            )

        msg = await self._param_exchange(name, send, lambda _m: True, timeout, retries)
        return self._decode_param(msg)

    async def list_params(
        self, idle_timeout: float = 1.0, retries: int = 3
    ) -> dict[str, float | int]:
        """Every parameter of the autopilot: PARAM_REQUEST_LIST, then PARAM_REQUEST_READ by
        index for those the stream missed (``retries`` rounds, each ending after
        ``idle_timeout`` [s] without a new PARAM_VALUE); DeviceTimeout if none answers or
        indices stay missing."""
        tgt = self.target_system if self.target_system is not None else 1
        got: dict[int, Any] = {}
        self._param_list = got
        self._param_list_seen = seen = asyncio.Event()
        try:
            self.link.send(M.MAVLink_param_request_list_message(tgt, self.target_component))
            for attempt in range(retries + 1):
                while True:
                    seen.clear()
                    try:
                        await clock_wait_for(self.clock, seen.wait(), idle_timeout)
                    except TimeoutError:
                        break
                    count = int(next(iter(got.values())).param_count) if got else 0
                    if got and len(got) >= count:
                        break
                count = int(next(iter(got.values())).param_count) if got else 0
                missing = [i for i in range(count) if i not in got]
                if got and not missing:
                    break
                if attempt == retries:
                    what = f"{len(missing)} of {count} missing" if got else "no answer"
                    raise DeviceTimeout(f"parameter list: {what} after {retries + 1} rounds")
                self.counters.param_retries += 1
                if not got:
                    self.link.send(M.MAVLink_param_request_list_message(tgt, self.target_component))
                for i in missing:
                    self.link.send(
                        M.MAVLink_param_request_read_message(tgt, self.target_component, b"", i)
                    )
            out: dict[str, float | int] = {}
            for msg in got.values():
                pid = msg.param_id
                if isinstance(pid, bytes | bytearray):
                    pid = bytes(pid).split(b"\0", 1)[0].decode("ascii", "replace")
                out[str(pid).rstrip("\0")] = self._decode_param(msg)
            return out
        finally:
            self._param_list = None
            self._param_list_seen = None

    def param_type_of(self, name: str) -> int | None:
        """The MAV_PARAM_TYPE the autopilot reported for ``name`` (after a read or a list)."""
        return self._param_types.get(name)

    async def set_param(
        self,
        name: str,
        value: float | int,
        timeout: float | None = None,
        retries: int | None = None,
    ) -> float | int:
        """PARAM_SET until a PARAM_VALUE echoes the new value; ints go as INT32 (bytewise)."""
        tgt = self.target_system if self.target_system is not None else 1
        if isinstance(value, int):  # bool too
            ptype = M.MAV_PARAM_TYPE_INT32
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        else:
            if not math.isfinite(value):
                raise ConfigError(f"parameter {name}: value {value} not finite")
            ptype = M.MAV_PARAM_TYPE_REAL32
            wire = float(value)
        want = struct.pack("<f", wire)

        def send() -> None:
            self.link.send(
                M.MAVLink_param_set_message(
                    tgt, self.target_component, name.encode("ascii"), wire, ptype
                )
            )

        def accept(m: Any) -> bool:
            return struct.pack("<f", m.param_value) == want

        msg = await self._param_exchange(name, send, accept, timeout, retries)
        return self._decode_param(msg)

    # ----------------------------------------------------------------------------- setpoints --
    def _send_attitude_target(self, q: F64, thrust_N: float, yaw_rate: float | None) -> None:
        u, mask, yr = self._attitude_setpoint(thrust_N, yaw_rate)
        tgt = self.target_system if self.target_system is not None else 1
        now = self.clock.now()
        msg = M.MAVLink_set_attitude_target_message(
            self._boot_ms(now),
            tgt,
            self.target_component,
            mask,
            [float(q[0]), float(q[1]), float(q[2]), float(q[3])],
            0.0,
            0.0,
            yr,
            u,
        )
        self._sp_msg = msg
        self._offer_setpoint(now)

    def _send_com_offset(self, r_oc_B: F64) -> None:
        t_us = int(self.clock.now() * 1e6)
        self.link.send(
            M.MAVLink_debug_vect_message(
                b"COM_OFS", t_us, float(r_oc_B[0]), float(r_oc_B[1]), float(r_oc_B[2])
            )
        )
        self.counters.com_sent += 1

    def _tx_vision(self, t_local: float, p: F64, q: F64, pos_var: float, ang_var: float) -> None:
        t_us = self._vision_time_us(t_local)
        cov = ml.vision_covariance_ut21(pos_var, ang_var)
        if self.vision_message == "odometry":
            nan21 = [math.nan] + [0.0] * 20
            msg = M.MAVLink_odometry_message(
                t_us,
                ml.MAV_FRAME_LOCAL_FRD,
                M.MAV_FRAME_BODY_FRD,
                float(p[0]),
                float(p[1]),
                float(p[2]),
                [float(v) for v in q],
                math.nan,
                math.nan,
                math.nan,
                math.nan,
                math.nan,
                math.nan,
                cov,
                nan21,
                self._vision_reset_counter,
                M.MAV_ESTIMATOR_TYPE_VISION,
                0,
            )
        else:
            roll, pitch, yaw = ml.quat_to_euler_zyx(q)
            msg = M.MAVLink_vision_position_estimate_message(
                t_us,
                float(p[0]),
                float(p[1]),
                float(p[2]),
                roll,
                pitch,
                yaw,
                cov,
                self._vision_reset_counter,
            )
        if self.link.send(msg):
            self.counters.vision_sent += 1
