"""PX4 through MAVSDK 4.x (the native ``libcmavsdk`` API, no gRPC server).

Same :class:`~drivers.vehicle.base.Vehicle` contract as the pymavlink backend. MAVSDK owns the
link (its own threads); its callbacks are handed to the event loop with
``call_soon_threadsafe``. Requests use MAVSDK's ``*_async(callback)`` forms (Action, Offboard,
MavlinkDirect.send_command), so no thread waits on them; Param, which only blocks, runs on
counted daemon threads that ``close()`` lets finish. Fire-and-forget sends go through one
single-thread executor so they keep their order and never block the loop.

Which MAVSDK part does what:

* ``Mavsdk(Configuration(COMPANION_COMPUTER))``, ``add_any_connection``, ``first_autopilot``.
* Action: arm / disarm / takeoff / land / hold (AUTO.LOITER) / RTL.
* Offboard plugin (``offboard_via="plugin"``): ``set_attitude`` + ``start``/``stop``.
* Telemetry: attitude quaternion (+ body rates), IMU, battery, landed state, STATUSTEXT.
* Mocap: VISION_POSITION_ESTIMATE / ODOMETRY (LOCAL_FRD, estimator VISION).
* Param: get/set float and int.
* MavlinkDirect for what the plugins lack: DEBUG_VECT ``COM_OFS``; SET_ATTITUDE_TARGET with the
  quaternion itself and the yaw-rate bit (``offboard_via="direct"``, the default); DO_SET_MODE
  for any PX4 mode (POSCTL, OFFBOARD...); SET_MESSAGE_INTERVAL; HEARTBEAT (exact PX4 custom
  mode, for link-loss and LEFT_OFFBOARD detection at our own timeout); TIMESYNC (MAVSDK keeps its
  offset private, so we run our own exchange to stamp samples); LOCAL_POSITION_NED (the
  Telemetry plugin's position_velocity_ned carries no timestamp).

What it cannot do that the pymavlink backend can:

* No MAVLink 2 signing (MAVSDK 4.1's Python API has no signing setup): ``signing_key`` is a
  ConfigError, and so is a bridge config with ``backend = "mavsdk"`` and ``signing = true``
  (the default). Unsigned input is not dropped, and the link's peer is MAVSDK's choice (no
  pinning to the first autopilot, no ``rx_foreign`` count): use it on a trusted link only.
* TIMESYNC precision is a little lower: replies cross MAVSDK's thread and a JSON decode before
  we see them (loopback, fake FC: 30–120 µs offset error vs 20–40 µs with pymavlink).
* Link counters (bad CRC, sequence gaps, bytes) are MAVSDK's and not exposed; ours count only
  what we send (``counters``), and sends are dropped (``counters.tx_dropped``) if MAVSDK's
  sender lags by more than ``tx_backlog_max`` messages.
* With ``offboard_via="plugin"``: attitude goes as Euler degrees (MAVSDK rebuilds the quaternion),
  the yaw rate is always masked (type_mask 7), and MAVSDK repeats the last setpoint at 20 Hz
  forever — a dead controller does not trigger PX4's offboard-loss failsafe. The default
  ``"direct"`` path has the pymavlink semantics (hold the last setpoint ``setpoint_hold_s``).
* Command retries/timeouts are MAVSDK's (not configurable here); TEMPORARILY_REJECTED and DENIED
  both surface as ``COMMAND_DENIED`` from Action.
* Parameter types are chosen by the caller (``get_param(name, integer=True)``); MAVSDK decides
  the encoding (bytewise for PX4).
* Timeouts of commands are on the wall clock (as in the pymavlink backend): with a lockstep
  clock running faster than real time they are longer in simulated time.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import json
import logging
import math
import threading
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import numpy as np

from bridge.clock import Clock
from bridge.clock import sleep as clock_sleep
from bridge.clock import wait_for as clock_wait_for
from bridge.errors import CommandRejected, ConfigError, DeviceTimeout, LinkError
from bridge.types import F64, BatterySample, FlightMode
from drivers.registry import register
from drivers.vehicle import mavlink_link as ml
from drivers.vehicle.common import Px4Vehicle
from drivers.vehicle.settings import LINK_DEFAULTS, VehicleSection

log = logging.getLogger(__name__)
M = ml.MAV

_MAV_RESULT_NAMES = {
    0: "accepted",
    1: "temporarily rejected",
    2: "denied",
    3: "unsupported",
    4: "failed",
    5: "in progress",
    6: "cancelled",
}


_logs_routed = False
_KEEP_ALIVE: list[Any] = []  # MAVSDK callback trampolines of closed vehicles (see _close)


def route_mavsdk_logs() -> None:
    """Send MAVSDK's own log lines to the ``mavsdk`` Python logger instead of stdout (global)."""
    global _logs_routed
    if _logs_routed:
        return
    from mavsdk import LogLevel, log_subscribe

    lg = logging.getLogger("mavsdk")
    levels = {
        LogLevel.DEBUG: logging.DEBUG,
        LogLevel.INFO: logging.INFO,
        LogLevel.WARN: logging.WARNING,
        LogLevel.ERROR: logging.ERROR,
    }

    def handler(level: Any, message: str, file: str | None, line: int) -> bool:
        lg.log(levels.get(level, logging.INFO), "%s (%s:%s)", message, file, line)
        return True  # suppress MAVSDK's default printing

    log_subscribe(handler)
    _logs_routed = True


def mavsdk_url(url: str, baud: int = 921600) -> str:
    """pymavlink-style URLs → MAVSDK's (``udpin:H:P`` → ``udpin://H:P``, ``/dev/x`` → serial)."""
    u = url.strip()
    if "://" in u:
        return u
    if u.startswith("/dev/"):
        return f"serial://{u}:{baud}"
    lu = ml.parse_url(u, baud)
    if lu.kind == "serial":
        return f"serial://{lu.device}:{lu.baud}"
    return f"{lu.kind}://{lu.host}:{lu.port}"


_NO_SIGNING = (
    "MAVLink signing is not available with the mavsdk backend (MAVSDK's Python API has no "
    "signing setup): use backend 'pymavlink', or vehicle.signing = false on a trusted link"
)


@register("vehicle", "mavsdk")
class MavsdkVehicle(Px4Vehicle):
    """PX4 via MAVSDK 4.x. ``url``: ``udpin://127.0.0.1:14540`` (or pymavlink-style
    ``udpin:127.0.0.1:14540``, ``udpout://HOST:PORT``, ``serial:///dev/ttyACM0:921600``)."""

    _interval_errors = (CommandRejected, DeviceTimeout, LinkError)

    def __init__(
        self,
        url: str = "udpin://127.0.0.1:14540",
        baud: int = LINK_DEFAULTS.baud,
        clock: Clock | None = None,
        thrust_curve: Any = None,
        hover_thrust: float = LINK_DEFAULTS.hover_thrust,
        setpoint_rate_hz: float = LINK_DEFAULTS.setpoint_rate_hz,
        setpoint_hold_s: float = 0.25,
        vision_rate_hz: float = LINK_DEFAULTS.vision_rate_hz,
        vision_message: str = "vision_position_estimate",
        vision_time_base: str = "local",
        heartbeat_timeout_s: float = LINK_DEFAULTS.heartbeat_timeout_s,
        timesync_rate_hz: float = 10.0,
        mode_confirm_timeout_s: float = 2.5,
        command_timeout_s: float = 5.0,
        offboard_via: str = "direct",
        message_rates_hz: dict[str, float] | None = None,
        signing_key: bytes | str | None = None,
        route_logs: bool = True,
        timesync: Any = None,
    ) -> None:
        if offboard_via not in ("direct", "plugin"):
            raise ConfigError("offboard_via must be 'direct' or 'plugin'")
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
        if signing_key:
            raise ConfigError(_NO_SIGNING)
        self.url = mavsdk_url(url, baud)
        self.route_logs = route_logs
        self.offboard_via = offboard_via
        self.target_system = 1
        self.target_component = 1

        self._mavsdk: Any = None
        self._system: Any = None
        self._plugins: dict[str, Any] = {}
        self._subs: list[tuple[Any, str, Any]] = []  # (plugin, unsubscribe name, handle)
        self._tx: concurrent.futures.ThreadPoolExecutor | None = None
        self._tx_backlog = 0
        self._tx_lock = threading.Lock()
        self._inflight = 0  # blocking MAVSDK calls running on our threads
        self.tx_backlog_max = 64
        self._loop: asyncio.AbstractEventLoop | None = None
        self._omega_B = np.zeros(3)
        self._sp: dict[str, Any] | None = None
        self._sp_plugin: tuple[float, float, float, float] | None = None
        self._closed = True

    @classmethod
    def from_config(
        cls, section: VehicleSection, *, clock: Clock | None = None, thrust_curve: Any = None
    ) -> MavsdkVehicle:
        """The backend from its config section (``[vehicle]``); it cannot sign."""
        if section.signing:
            raise ConfigError(_NO_SIGNING)
        return cls(
            url=section.url, baud=section.baud, clock=clock, thrust_curve=thrust_curve,
            setpoint_rate_hz=section.setpoint_rate_hz, vision_rate_hz=section.vision_rate_hz,
            heartbeat_timeout_s=section.heartbeat_timeout_s,
        )  # fmt: skip

    # ---------------------------------------------------------------------------- lifecycle --
    async def _connect(self, timeout: float) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        self._loop = asyncio.get_running_loop()
        self._closed = False
        if self.route_logs:
            route_mavsdk_logs()
        self._tx = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="mavsdk-tx")
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = Mavsdk(cfg)
        try:
            await self._mavsdk.add_any_connection(self.url)
        except Exception as e:
            await self._close()
            raise LinkError(f"MAVSDK cannot open {self.url}: {e}") from e
        system = await self._mavsdk.first_autopilot(timeout_s=timeout)
        if system is None:
            await self._close()
            raise DeviceTimeout(f"no autopilot on {self.url} within {timeout} s")
        self._system = system
        self._make_plugins()
        self._subscribe()
        # wait for the first HEARTBEAT through our own subscription (status known)
        try:
            await self._wait_status(
                lambda: self.telemetry.status is not None, timeout, "first HEARTBEAT"
            )
        except DeviceTimeout:
            await self._close()
            raise
        self._tasks = [
            asyncio.create_task(self._every(0.05, self._check_link), name="mavsdk-watchdog"),
            asyncio.create_task(
                self._every(self.timesync_period, self._send_timesync), name="mavsdk-timesync"
            ),
            asyncio.create_task(
                self._every(self.setpoint_period, self._setpoint_tick), name="mavsdk-setpoints"
            ),
        ]
        await self._await_timesync(timeout)
        self._tasks.append(asyncio.create_task(self._request_intervals(), name="mavsdk-intervals"))

    def _make_plugins(self) -> None:
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.mavlink_direct import MavlinkDirect
        from mavsdk.plugins.mocap import Mocap
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.param import Param
        from mavsdk.plugins.telemetry import Telemetry

        raw = self._system._system
        self._plugins = {
            "action": Action(raw),
            "offboard": Offboard(raw),
            "param": Param(raw),
            "direct": MavlinkDirect(raw),
            "mocap": Mocap(raw),
            "telemetry": Telemetry(raw),
        }

    def _subscribe(self) -> None:
        tel = self._plugins["telemetry"]
        direct = self._plugins["direct"]

        def sub(plugin: Any, name: str, handler: Callable[[Any, float], None], *args: Any) -> None:
            def cb(data: Any, _ud: Any) -> None:  # MAVSDK thread
                t_rx = self.clock.now()
                loop = self._loop
                if loop is None or self._closed:
                    return
                with contextlib.suppress(RuntimeError):  # loop closed during shutdown
                    loop.call_soon_threadsafe(handler, data, t_rx)

            handle = getattr(plugin, f"subscribe_{name}")(*args, cb)
            self._subs.append((plugin, f"unsubscribe_{name}", handle))

        sub(tel, "attitude_quaternion", self._on_attitude)
        sub(tel, "attitude_angular_velocity_body", self._on_rates)
        sub(tel, "imu", self._on_imu)
        sub(tel, "battery", self._on_battery)
        sub(tel, "landed_state", self._on_landed)
        sub(tel, "status_text", self._on_statustext)
        for name in ("HEARTBEAT", "TIMESYNC", "LOCAL_POSITION_NED"):
            sub(direct, "message", self._on_direct, name)

    async def _close(self) -> None:
        await self._cancel_tasks()
        for plugin, unsub, handle in self._subs:
            with contextlib.suppress(Exception):
                getattr(plugin, unsub)(handle)
        self._subs = []
        if self._tx is not None:
            self._tx.shutdown(wait=True)
            self._tx = None
        t_end = self.clock.now() + 3.0  # let blocking calls return before their instance goes
        while self._inflight > 0 and self.clock.now() < t_end:
            await clock_sleep(self.clock, 0.01)
        # A plugin's destroy() drops its request callbacks' ctypes trampolines, but a request
        # still in flight (a command awaiting its ACK) is answered later from a MAVSDK thread:
        # that call would jump into freed memory (a segfault, seen on a loaded machine). Keep
        # them for the life of the process (a few small objects per closed vehicle).
        for p in self._plugins.values():
            _KEEP_ALIVE.extend(list(getattr(p, "_callbacks", [])))
        for p in self._plugins.values():
            with contextlib.suppress(Exception):
                p.destroy()
        self._plugins = {}
        if self._mavsdk is not None:
            with contextlib.suppress(Exception):
                self._mavsdk.destroy()
            self._mavsdk = None
        self._system = None

    # ------------------------------------------------------------------------------ helpers --
    def _fire(self, fn: Callable[[], Any]) -> None:
        """Run a MAVSDK send off the loop, in order; errors are logged, never raised here."""
        if self._tx is None or self._closed:
            return
        if self._tx_backlog >= self.tx_backlog_max:
            # MAVSDK is not keeping up: drop rather than queue stale setpoints behind the loop
            self.counters.tx_dropped += 1
            return
        with self._tx_lock:
            self._tx_backlog += 1

        def run() -> None:
            try:
                fn()
            except Exception as e:
                log.debug("mavsdk send failed: %s", e)
            finally:
                with self._tx_lock:
                    self._tx_backlog -= 1

        self._tx.submit(run)

    def _send_direct(self, name: str, fields: dict[str, Any]) -> None:
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        direct = self._plugins.get("direct")
        if direct is None:
            return
        msg = MavlinkMessage(
            name, 0, 0, self.target_system, self.target_component, json.dumps(fields)
        )
        self._fire(lambda: direct.send_message(msg))

    # ------------------------------------------------------------------------------ receive --
    def _on_direct(self, data: Any, t_rx: float) -> None:
        try:
            f = json.loads(data.fields_json)
        except (ValueError, TypeError):
            return
        msg = SimpleNamespace(**f)
        name = data.message_name
        if name == "HEARTBEAT":
            self._on_heartbeat(msg, int(data.system_id), int(data.component_id), t_rx)
        elif name == "TIMESYNC":
            self._handle_timesync(int(msg.tc1), int(msg.ts1), t_rx)
        elif name == "LOCAL_POSITION_NED":
            lp = ml.local_position_from_msg(msg, self._stamp(msg.time_boot_ms * 1e-3, t_rx))
            if lp is not None:
                self.telemetry.local_position = lp

    def _on_heartbeat(self, msg: Any, sysid: int, compid: int, t_rx: float) -> None:
        if not ml.heartbeat_is_autopilot(msg):
            return
        self.target_system, self.target_component = sysid, compid
        self._on_autopilot_heartbeat(msg, t_rx)

    def _on_attitude(self, q: Any, t_rx: float) -> None:
        ts = getattr(q, "timestamp_us", 0)
        t_fc = ts * 1e-6 if ts else math.nan
        qa = np.array([q.w, q.x, q.y, q.z], dtype=float)
        a = ml.attitude_sample(qa, self._omega_B.copy(), self._stamp(t_fc, t_rx))
        if a is not None:
            self.telemetry.attitude = a

    def _on_rates(self, w: Any, t_rx: float) -> None:
        self._omega_B = np.array([w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s], dtype=float)

    def _on_imu(self, imu: Any, t_rx: float) -> None:
        a, g = imu.acceleration_frd, imu.angular_velocity_frd
        acc = np.array([a.forward_m_s2, a.right_m_s2, a.down_m_s2], dtype=float)
        gyro = np.array([g.forward_rad_s, g.right_rad_s, g.down_rad_s], dtype=float)
        ts = getattr(imu, "timestamp_us", 0)
        t_fc = ts * 1e-6 if ts else math.nan
        sample = ml.imu_sample(acc, gyro, self._stamp(t_fc, t_rx))
        if sample is not None:
            self.telemetry.imu = sample

    def _on_battery(self, b: Any, t_rx: float) -> None:
        rem = b.remaining_percent / 100.0 if math.isfinite(b.remaining_percent) else math.nan
        self.telemetry.battery = BatterySample(
            self._stamp_arrival(t_rx), float(b.voltage_v), float(b.current_battery_a), rem
        )

    def _on_landed(self, ls: Any, t_rx: float) -> None:
        self._set_landed(ml.landed_state(ls))

    def _on_statustext(self, s: Any, t_rx: float) -> None:
        self._note_statustext(str(s.text), str(getattr(s.type, "name", s.type)), t_rx)

    # ----------------------------------------------------------------------------- periodic --
    def _tx_timesync(self, tc1: int, ts1: int) -> None:
        self._send_direct("TIMESYNC", {"tc1": tc1, "ts1": ts1})

    def _has_setpoint(self) -> bool:
        return self._sp is not None or self._sp_plugin is not None

    def _tx_setpoint(self, now: float) -> None:
        self._sp_pending = False
        self._sp_last_tx = now
        self.counters.setpoints_sent += 1
        if self.offboard_via == "plugin" and self._sp_plugin is not None:
            from mavsdk.plugins.offboard import Attitude

            off = self._plugins.get("offboard")
            if off is not None:
                att = Attitude(*self._sp_plugin)
                self._fire(lambda: off.set_attitude(att))
            return
        if self._sp is not None:
            sp = dict(self._sp)
            sp["time_boot_ms"] = self._boot_ms(now)
            self._send_direct("SET_ATTITUDE_TARGET", sp)

    # ----------------------------------------------------------------------------- commands --
    async def command_long(self, command: int, *params: float) -> Any:
        """COMMAND_LONG through MavlinkDirect.send_command (MAVSDK retransmits and waits for the
        final ACK). Returns the ack fields; raises CommandRejected / DeviceTimeout."""
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        direct = self._plugins.get("direct")
        if direct is None:
            raise LinkError("vehicle not connected")
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        fields: dict[str, Any] = {
            "target_system": self.target_system,
            "target_component": self.target_component,
            "command": int(command),
            "confirmation": 0,
        }
        fields.update({f"param{i + 1}": (v if math.isfinite(v) else None) for i, v in enumerate(p)})
        # JSON has no NaN: MAVLink's "unset" NaN params are sent as null → libmav's default
        fields = {k: v for k, v in fields.items() if v is not None}
        msg = MavlinkMessage(
            "COMMAND_LONG", 0, 0, self.target_system, self.target_component, json.dumps(fields)
        )
        self.counters.commands_sent += 1
        try:
            result, ack = await self._callback_call(
                lambda cb: direct.send_command_async(msg, cb), self.command_timeout_s
            )
        except TimeoutError:
            self.counters.commands_timed_out += 1
            raise DeviceTimeout(f"{ml.command_name(command)}: no COMMAND_ACK") from None
        if getattr(result, "name", "") != "SUCCESS":  # no final ack (MAVSDK's retries ran out)
            self.counters.commands_timed_out += 1
            raise DeviceTimeout(f"{ml.command_name(command)}: {getattr(result, 'name', result)}")
        try:
            f = json.loads(ack.fields_json) if ack.fields_json else {}
        except ValueError:
            f = {}
        if "result" not in f:
            self.counters.commands_timed_out += 1
            raise DeviceTimeout(f"{ml.command_name(command)}: no COMMAND_ACK")
        res = int(f["result"])
        if res != 0:
            raise self._rejection(f"{ml.command_name(command)} {_MAV_RESULT_NAMES.get(res, res)}")
        return f

    async def _action(self, name: str) -> None:
        from mavsdk.plugins.action import ActionResult

        act = self._plugins.get("action")
        if act is None:
            raise LinkError("vehicle not connected")
        self.counters.commands_sent += 1
        try:
            (result,) = await self._callback_call(
                getattr(act, f"{name}_async"), self.command_timeout_s
            )
        except TimeoutError:
            self.counters.commands_timed_out += 1
            raise DeviceTimeout(
                f"action {name}: no answer within {self.command_timeout_s} s"
            ) from None
        self._check_result(f"action {name}", result, ActionResult)

    def _check_result(self, what: str, result: Any, kind: Any) -> None:
        """A MAVSDK plugin result (``kind``: ActionResult, OffboardResult): SUCCESS passes, no
        answer from the vehicle → DeviceTimeout, anything else → CommandRejected."""
        if result == kind.SUCCESS:
            return
        if result in (kind.TIMEOUT, kind.CONNECTION_ERROR, kind.NO_SYSTEM):
            self.counters.commands_timed_out += 1
            raise DeviceTimeout(f"{what}: {result.name}")
        raise self._rejection(f"{what}: {result.name}")

    async def _callback_call(
        self, start: Callable[[Callable[..., None]], None], timeout: float
    ) -> tuple[Any, ...]:
        """Run one of MAVSDK's ``*_async(callback)`` requests: no thread of ours blocks on it,
        and a request MAVSDK never answers (link gone, instance destroyed) just times out."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[tuple[Any, ...]] = loop.create_future()

        def done(f: asyncio.Future[tuple[Any, ...]], args: tuple[Any, ...]) -> None:
            if not f.done():
                f.set_result(args)

        def cb(*args: Any) -> None:  # MAVSDK thread; the last arg is MAVSDK's user_data
            with contextlib.suppress(RuntimeError):  # loop already closed
                loop.call_soon_threadsafe(done, fut, args[:-1])

        start(cb)
        return await clock_wait_for(self.clock, fut, timeout)

    async def _blocking(self, fn: Callable[[], Any], timeout: float) -> Any:
        """A MAVSDK call that only exists blocking (Param): on a daemon thread, counted so that
        close() lets it finish before destroying the instance it runs in."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()

        def settle(ok: bool, v: Any) -> None:
            if fut.done():
                return
            if ok:
                fut.set_result(v)
            else:
                fut.set_exception(v)

        def run() -> None:
            try:
                r, ok = fn(), True
            except Exception as e:
                r, ok = e, False
            finally:
                with self._tx_lock:
                    self._inflight -= 1
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(settle, ok, r)

        with self._tx_lock:
            self._inflight += 1
        threading.Thread(target=run, name="mavsdk-call", daemon=True).start()
        return await clock_wait_for(self.clock, fut, timeout)

    async def _arm(self, arm: bool, force: bool = False) -> None:
        if arm:
            await self._action("arm_force" if force else "arm")
        elif force:
            await self.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0)
        else:
            await self._action("disarm")
        await self._wait_armed(arm)

    async def _set_mode(self, mode: FlightMode) -> None:
        main, sub = self._encode_mode(mode)

        async def request() -> None:
            if mode is FlightMode.OFFBOARD and self.offboard_via == "plugin":
                await self._offboard_start()
            elif mode is FlightMode.AUTO_LOITER:
                await self._action("hold")
            elif mode is FlightMode.AUTO_RTL:
                await self._action("return_to_launch")
            elif mode is FlightMode.AUTO_LAND:
                await self._action("land")
            elif mode is FlightMode.AUTO_TAKEOFF:
                await self._action("takeoff")
            else:
                await self.command_long(M.MAV_CMD_DO_SET_MODE, *self._do_set_mode_params(main, sub))

        await self._change_mode(mode, request)

    async def _offboard_start(self) -> None:
        from mavsdk.plugins.offboard import OffboardResult

        off = self._plugins["offboard"]
        try:
            (result,) = await self._callback_call(off.start_async, self.command_timeout_s)
        except TimeoutError:
            self.counters.commands_timed_out += 1
            raise DeviceTimeout("offboard start: no answer") from None
        self._check_result("offboard start", result, OffboardResult)

    async def _land(self) -> None:
        await self._set_mode(FlightMode.AUTO_LAND)

    async def takeoff(self) -> None:
        await self._set_mode(FlightMode.AUTO_TAKEOFF)

    async def get_param(self, name: str, integer: bool = False) -> float | int:
        p = self._plugins["param"]
        fn = (
            (lambda: int(p.get_param_int(name)))
            if integer
            else (lambda: float(p.get_param_float(name)))
        )
        try:
            return await self._blocking(fn, self.command_timeout_s)  # type: ignore[no-any-return]
        except TimeoutError:
            raise DeviceTimeout(f"parameter {name}: no answer") from None
        except Exception as e:
            raise DeviceTimeout(f"parameter {name}: {e}") from e

    async def set_param(self, name: str, value: float | int) -> float | int:
        p = self._plugins["param"]
        if isinstance(value, int):
            fn: Callable[[], Any] = lambda: p.set_param_int(name, int(value))  # noqa: E731
        else:
            fn = lambda: p.set_param_float(name, float(value))  # noqa: E731
        try:
            await self._blocking(fn, self.command_timeout_s)
        except TimeoutError:
            raise DeviceTimeout(f"parameter {name}: no answer") from None
        except Exception as e:
            raise DeviceTimeout(f"parameter {name}: {e}") from e
        return value

    # ---------------------------------------------------------------------------- setpoints --
    def _send_attitude_target(self, q: F64, thrust_N: float, yaw_rate: float | None) -> None:
        u, mask, yr = self._attitude_setpoint(thrust_N, yaw_rate)
        now = self.clock.now()
        if self.offboard_via == "plugin":
            r, p, y = ml.quat_to_euler_zyx(q)
            self._sp_plugin = (math.degrees(r), math.degrees(p), math.degrees(y), u)
        self._sp = {
            "target_system": self.target_system,
            "target_component": self.target_component,
            "type_mask": mask,
            "q": [float(v) for v in q],
            "body_roll_rate": 0.0,
            "body_pitch_rate": 0.0,
            "body_yaw_rate": yr,
            "thrust": u,
        }
        self._offer_setpoint(now)

    def _send_com_offset(self, r_oc_B: F64) -> None:
        self._send_direct(
            "DEBUG_VECT",
            {
                "name": "COM_OFS",
                "time_usec": int(self.clock.now() * 1e6),
                "x": float(r_oc_B[0]),
                "y": float(r_oc_B[1]),
                "z": float(r_oc_B[2]),
            },
        )
        self.counters.com_sent += 1

    def _tx_vision(self, t_local: float, p: F64, q: F64, pos_var: float, ang_var: float) -> None:
        from mavsdk.plugins.mocap import (
            AngleBody,
            AngularVelocityBody,
            Covariance,
            Odometry,
            PositionBody,
            Quaternion,
            SpeedBody,
            VisionPositionEstimate,
        )

        mocap = self._plugins.get("mocap")
        if mocap is None:
            return
        t_us = self._vision_time_us(t_local)
        cov = Covariance(ml.vision_covariance_ut21(pos_var, ang_var))
        pos = PositionBody(float(p[0]), float(p[1]), float(p[2]))
        if self.vision_message == "odometry":
            nan = math.nan
            od = Odometry(
                t_us,
                Odometry.MavFrame.LOCAL_FRD,
                pos,
                Quaternion(*(float(v) for v in q)),
                SpeedBody(nan, nan, nan),
                AngularVelocityBody(nan, nan, nan),
                cov,
                Covariance([nan]),
                self._vision_reset_counter,
                Odometry.MavEstimatorType.VISION,
                0,
            )
            self._fire(lambda: mocap.set_odometry(od))
        else:
            r, pi, y = ml.quat_to_euler_zyx(q)
            vpe = VisionPositionEstimate(
                t_us, pos, AngleBody(r, pi, y), cov, self._vision_reset_counter
            )
            self._fire(lambda: mocap.set_vision_position_estimate(vpe))
        self.counters.vision_sent += 1
