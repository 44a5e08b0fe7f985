"""What the PX4 vehicle backends (pymavlink, MAVSDK) share, whatever carries their messages.

:class:`Px4Vehicle` holds the logic that does not depend on the transport: link-loss watchdog,
HEARTBEAT → status / events (``LINK_UP``, ``LEFT_OFFBOARD``...), mode-change intent and
confirmation, TIMESYNC bookkeeping and FC → NUC time stamps, the setpoint stream's rate limit and
hold-last repeats, the thrust mapping, and the rate-limited vision forwarding with its time
base. A backend implements only the sends (``_tx_*``) and its commands.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from bridge.clock import Clock, MonotonicClock
from bridge.clock import sleep as clock_sleep
from bridge.clock import wait_for as clock_wait_for
from bridge.core.clock_sync import TimesyncEstimator
from bridge.errors import CommandRejected, ConfigError, DeviceTimeout
from bridge.types import (
    F64,
    FlightMode,
    LandedState,
    Stamp,
    VehicleEvent,
    VehicleEventKind,
    VehicleStatus,
)
from drivers.vehicle import mavlink_link as ml
from drivers.vehicle import px4_modes
from drivers.vehicle.base import Vehicle
from drivers.vehicle.thrust import as_thrust_map, normalized

log = logging.getLogger(__name__)

M = ml.MAV

DEFAULT_MESSAGE_RATES_HZ: dict[str, float] = {
    "ATTITUDE_QUATERNION": 100.0,
    "HIGHRES_IMU": 100.0,
    "LOCAL_POSITION_NED": 50.0,
    "EXTENDED_SYS_STATE": 5.0,
    "SYS_STATUS": 2.0,
    "BATTERY_STATUS": 2.0,
}


@dataclass
class VehicleCounters:
    """Backend-level counters (the link's own are in ``link.counters``)."""

    setpoints_sent: int = 0
    setpoints_repeated: int = 0  # hold-last re-sends
    setpoints_superseded: int = 0  # replaced before their slot came
    thrust_saturated: int = 0
    com_sent: int = 0
    vision_sent: int = 0
    vision_superseded: int = 0  # rate-limited away (newest wins)
    vision_unsynced: int = 0  # sent before TIMESYNC converged
    commands_sent: int = 0
    command_retries: int = 0
    commands_rejected: int = 0
    commands_timed_out: int = 0
    timesync_sent: int = 0
    timesync_answered: int = 0  # FC's requests we answered
    heartbeats_rx: int = 0
    link_losses: int = 0
    param_retries: int = 0
    tx_dropped: int = 0  # mavsdk backend: sends dropped while its sender thread lagged


class Px4Vehicle(Vehicle):
    """Transport-independent part of a PX4 backend (see the module docstring).

    A subclass sends: ``_tx_timesync``, ``_tx_setpoint``, ``_tx_vision``, ``command_long``;
    it says whether a setpoint exists (``_has_setpoint``), and its receive path hands over
    HEARTBEAT (``_on_autopilot_heartbeat``), TIMESYNC (``_handle_timesync``), the landed state
    (``_set_landed``) and STATUSTEXT (``_note_statustext``)."""

    # Errors of SET_MESSAGE_INTERVAL that only log (the rest end the request task).
    _interval_errors: tuple[type[Exception], ...] = (CommandRejected, DeviceTimeout)

    def __init__(
        self,
        *,
        clock: Clock | None,
        thrust_curve: Any,
        hover_thrust: float,
        setpoint_rate_hz: float,
        setpoint_hold_s: float,
        vision_rate_hz: float,
        vision_message: str,
        vision_time_base: str,
        heartbeat_timeout_s: float,
        timesync_rate_hz: float,
        mode_confirm_timeout_s: float,
        command_timeout_s: float,
        message_rates_hz: dict[str, float] | None,
        timesync: Any,
    ) -> None:
        super().__init__()
        if not 1.0 <= setpoint_rate_hz <= 1000.0:
            raise ConfigError(f"setpoint_rate_hz {setpoint_rate_hz} must be in [1, 1000]")
        if not 1.0 <= vision_rate_hz <= 100.0:
            raise ConfigError(f"vision_rate_hz {vision_rate_hz} must be in [1, 100]")
        if vision_message not in ("vision_position_estimate", "odometry"):
            raise ConfigError("vision_message must be 'vision_position_estimate' or 'odometry'")
        if vision_time_base not in ("fc", "local"):
            raise ConfigError("vision_time_base must be 'fc' or 'local'")
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.thrust_map = as_thrust_map(thrust_curve, hover_thrust)
        self.setpoint_period = 1.0 / setpoint_rate_hz
        self.setpoint_hold_s = setpoint_hold_s
        self.vision_message = vision_message
        self.vision_time_base = vision_time_base
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.timesync_period = 1.0 / timesync_rate_hz
        self.mode_confirm_timeout_s = mode_confirm_timeout_s
        self.command_timeout_s = command_timeout_s
        self.message_rates_hz = (
            dict(DEFAULT_MESSAGE_RATES_HZ) if message_rates_hz is None else dict(message_rates_hz)
        )
        self.timesync = timesync if timesync is not None else TimesyncEstimator()
        self.counters = VehicleCounters()
        self.target_system: int | None = None
        self.target_component = 1

        self._vision_throttle = ml.Throttle(1.0 / vision_rate_hz, self.clock)
        self._vision_reset_counter = 0
        self._tasks: list[asyncio.Task[None]] = []
        self._link_up = False
        self._landed = LandedState.UNDEFINED
        self._expected_mode: FlightMode | None = None  # what we asked for last (None: not ours)
        self._last_statustext = ""
        self._last_statustext_t = -math.inf
        self._status_waiters: list[tuple[Callable[[], bool], asyncio.Future[None]]] = []
        self._ts_outstanding: dict[int, float] = {}  # our ts1 [ns] → send time [s]
        # setpoint streaming state
        self._sp_t = -math.inf  # when the newest setpoint was given
        self._sp_pending = False
        self._sp_last_tx = -math.inf
        self._t_boot = self.clock.now()
        self._closed = False

    # ------------------------------------------------------------------------ backend hooks --
    def _tx_timesync(self, tc1: int, ts1: int) -> None:
        raise NotImplementedError

    def _timesync_ready(self) -> bool:
        """False while a request could not reach the FC yet (no peer known)."""
        return True

    def _has_setpoint(self) -> bool:
        raise NotImplementedError

    def _tx_setpoint(self, now: float) -> None:
        raise NotImplementedError

    def _tx_vision(self, t_local: float, p: F64, q: F64, pos_var: float, ang_var: float) -> None:
        raise NotImplementedError

    def _heartbeat_seen(self) -> None:
        """Called on every accepted autopilot HEARTBEAT, right after the link-up check."""

    async def command_long(self, command: int, *params: float) -> Any:
        raise NotImplementedError

    # ---------------------------------------------------------------------------- lifecycle --
    async def _await_timesync(self, timeout: float) -> None:
        """Give TIMESYNC a moment so the first samples are already mapped (not required)."""
        t_end = self.clock.now() + min(0.5, timeout)
        while not self.timesync.synced and self.clock.now() < t_end:
            await clock_sleep(self.clock, 0.02)

    async def _cancel_tasks(self) -> None:
        self._closed = True
        self._vision_throttle.cancel()
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._tasks = []

    # ------------------------------------------------------------------------- periodic loops --
    async def _every(self, period: float, fn: Callable[[], None]) -> None:
        t_next = self.clock.now()
        while True:
            try:
                fn()
            except Exception:
                log.exception("periodic %s failed", getattr(fn, "__name__", fn))
            t_next += period
            now = self.clock.now()
            if t_next < now - period:  # fell behind (loop stalled): don't burst
                t_next = now
            await self.clock.sleep_until(t_next)

    def _check_link(self) -> None:
        t_hb = self.telemetry.last_heartbeat_local
        if self._link_up and self.clock.now() - t_hb > self.heartbeat_timeout_s:
            self._link_up = False
            self.counters.link_losses += 1
            self._emit(
                VehicleEvent(
                    VehicleEventKind.LINK_LOST,
                    self.clock.now(),
                    f"no HEARTBEAT for {self.heartbeat_timeout_s} s",
                )
            )

    async def _request_intervals(self) -> None:
        for name, hz in self.message_rates_hz.items():
            msg_id = getattr(M, f"MAVLINK_MSG_ID_{name}", None)
            if msg_id is None:
                log.warning("unknown message %s in message_rates_hz", name)
                continue
            try:
                await self.set_message_interval(int(msg_id), hz)
            except self._interval_errors as e:
                log.info("SET_MESSAGE_INTERVAL %s: %s", name, e)

    async def set_message_interval(self, msg_id: int, rate_hz: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL (rate 0 → stop the stream)."""
        interval = -1.0 if rate_hz <= 0 else 1e6 / rate_hz
        await self.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), interval)

    # -------------------------------------------------------------------------------- time --
    def _send_timesync(self) -> None:
        if not self._timesync_ready():
            return
        t = self.clock.now()
        ts1 = int(t * 1e9)
        self._ts_outstanding[ts1] = t
        if len(self._ts_outstanding) > 32:  # unanswered ones
            for k in sorted(self._ts_outstanding)[:-16]:
                del self._ts_outstanding[k]
        self._tx_timesync(0, ts1)
        self.counters.timesync_sent += 1

    def _handle_timesync(self, tc1: int, ts1: int, t_rx: float) -> None:
        """A received TIMESYNC (tc1, ts1 [ns])."""
        if tc1 == 0:  # the FC asks: answer with our time, echo its ts1
            self._tx_timesync(int(t_rx * 1e9), ts1)
            self.counters.timesync_answered += 1
            return
        t_tx = self._ts_outstanding.pop(ts1, None)
        if t_tx is None:
            return  # not ours (another client's exchange on a shared link) or too old
        self.timesync.update(t_tx, tc1 * 1e-9, t_rx)

    def _boot_ms(self, t: float) -> int:
        return int((t - self._t_boot) * 1000.0) & 0xFFFFFFFF

    def _stamp(self, t_fc: float, t_rx: float) -> Stamp:
        """FC time [s] → Stamp on the NUC clock; arrival time until TIMESYNC converged."""
        if self.timesync.synced and math.isfinite(t_fc):
            return Stamp(t_fc, min(self.timesync.to_local(t_fc), t_rx))
        return Stamp(t_fc, t_rx)

    def _stamp_arrival(self, t_rx: float) -> Stamp:
        """For messages without a timestamp: FC time estimated at arrival."""
        t_fc = self.timesync.to_remote(t_rx) if self.timesync.synced else math.nan
        return Stamp(t_fc, t_rx)

    def fc_time(self, t_local: float) -> float:
        """NUC time → FC time [s] (NaN until TIMESYNC converged)."""
        return self.timesync.to_remote(t_local) if self.timesync.synced else math.nan

    # ------------------------------------------------------------------------------ receive --
    def _on_autopilot_heartbeat(self, msg: Any, t_rx: float) -> None:
        """A HEARTBEAT from our autopilot (already matched to ``target_system/component``):
        status, LINK_UP, ARMED / MODE_CHANGED / LEFT_OFFBOARD events, status waiters."""
        self.counters.heartbeats_rx += 1
        prev = self.telemetry.status
        st = ml.status_from_heartbeat(msg, self._stamp_arrival(t_rx), self._landed)
        self.telemetry.status = st
        self.telemetry.last_heartbeat_local = t_rx
        if not self._link_up:
            self._link_up = True
            self._emit(
                VehicleEvent(
                    VehicleEventKind.LINK_UP,
                    t_rx,
                    f"sys {self.target_system} comp {self.target_component}",
                )
            )
        self._heartbeat_seen()
        for ev in ml.status_events(prev, st, t_rx, self._expected_mode, self._recent_text()):
            if ev.kind is VehicleEventKind.LEFT_OFFBOARD:
                self._expected_mode = None
            self._emit(ev)
        for pred, fut in list(self._status_waiters):
            if not fut.done() and pred():
                fut.set_result(None)

    def _set_landed(self, landed: LandedState) -> None:
        self._landed = landed
        st = self.telemetry.status
        if st is not None and st.landed is not landed:
            self.telemetry.status = VehicleStatus(
                st.stamp, st.armed, st.mode, landed, st.system_status
            )

    def _note_statustext(self, text: str, severity: str, t_rx: float) -> None:
        self._last_statustext = text
        self._last_statustext_t = t_rx
        self._emit(VehicleEvent(VehicleEventKind.STATUSTEXT, t_rx, f"[{severity}] {text}"))

    def _recent_text(self, window_s: float = 3.0) -> str:
        """The FC's last STATUSTEXT if recent enough to explain what just happened."""
        if self.clock.now() - self._last_statustext_t <= window_s:
            return self._last_statustext
        return ""

    # ----------------------------------------------------------------------------- commands --
    def _rejection(self, what: str) -> CommandRejected:
        """Count a rejected command; the error carries the FC's recent STATUSTEXT if any."""
        self.counters.commands_rejected += 1
        return CommandRejected(what + (f" ({txt})" if (txt := self._recent_text()) else ""))

    async def _wait_status(self, pred: Callable[[], bool], timeout: float, what: str) -> None:
        if pred():
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        entry = (pred, fut)
        self._status_waiters.append(entry)
        try:
            await clock_wait_for(self.clock, fut, timeout)
        except TimeoutError:
            raise DeviceTimeout(f"{what} not confirmed by HEARTBEAT within {timeout} s") from None
        finally:
            self._status_waiters.remove(entry)

    async def _wait_armed(self, arm: bool) -> None:
        await self._wait_status(
            lambda: self.telemetry.status is not None and self.telemetry.status.armed == arm,
            self.mode_confirm_timeout_s,
            "armed" if arm else "disarmed",
        )

    @staticmethod
    def _encode_mode(mode: FlightMode) -> tuple[int, int]:
        """PX4 (main, sub) custom mode; ConfigError for a mode PX4 has no custom mode for."""
        try:
            return px4_modes.encode(mode)
        except ValueError as e:
            raise ConfigError(str(e)) from None

    def _do_set_mode_params(self, main: int, sub: int) -> tuple[float, float, float]:
        """DO_SET_MODE params 1–3 (the armed flag kept as it is)."""
        st = self.telemetry.status
        base = px4_modes.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if st is not None and st.armed:
            base |= px4_modes.MAV_MODE_FLAG_SAFETY_ARMED
        return float(base), float(main), float(sub)

    async def _change_mode(self, mode: FlightMode, request: Callable[[], Awaitable[Any]]) -> None:
        """Await a request that changes the mode, then its HEARTBEAT confirmation. The intent is
        recorded first so the heartbeat that may beat the ACK is not taken for the FC acting on
        its own (restored if the request fails)."""
        prev_expected = self._expected_mode
        self._expected_mode = mode
        try:
            await request()
        except BaseException:
            self._expected_mode = prev_expected
            raise
        await self._wait_status(
            lambda: self.telemetry.status is not None and self.telemetry.status.mode is mode,
            self.mode_confirm_timeout_s,
            f"mode {mode.value}",
        )

    # ---------------------------------------------------------------------------- setpoints --
    def _attitude_setpoint(
        self, thrust_N: float, yaw_rate: float | None
    ) -> tuple[float, int, float]:
        """(normalised thrust u, SET_ATTITUDE_TARGET type_mask, yaw rate [rad/s]): roll/pitch
        rates masked, the yaw rate too unless given and finite."""
        u, saturated = normalized(self.thrust_map, thrust_N)
        if saturated:
            self.counters.thrust_saturated += 1
        mask = ml.IGNORE_ROLL_RATE | ml.IGNORE_PITCH_RATE
        yr = 0.0
        if yaw_rate is None or not math.isfinite(yaw_rate):
            mask |= ml.IGNORE_YAW_RATE
        else:
            yr = float(yaw_rate)
        return u, mask, yr

    def _offer_setpoint(self, now: float) -> None:
        """A new setpoint (already stored by the backend) was given at ``now``: out at once if
        its slot is free, else at the next tick (newest wins)."""
        if self._sp_pending:
            self.counters.setpoints_superseded += 1
        self._sp_t = now
        self._sp_pending = True
        if now - self._sp_last_tx >= 0.9 * self.setpoint_period:
            self._tx_setpoint(now)  # slot free: no added latency

    def _setpoint_tick(self) -> None:
        if not self._has_setpoint():
            return
        now = self.clock.now()
        if self._sp_pending:
            self._tx_setpoint(now)
        elif (
            now - self._sp_t <= self.setpoint_hold_s
            and now - self._sp_last_tx >= 1.5 * self.setpoint_period
        ):
            # the controller missed a slot: repeat the last setpoint (only to fill gaps, so a
            # controller slightly slower than the stream rate does not get doubled)
            self._tx_setpoint(now)
            self.counters.setpoints_repeated += 1

    # ------------------------------------------------------------------------------- vision --
    def vision_reset(self) -> None:
        """Tell the FC's estimator the vision frame jumped (bumps reset_counter)."""
        self._vision_reset_counter = (self._vision_reset_counter + 1) & 0xFF

    def _send_vision_pose(
        self, t_local: float, p_I: F64, q_IB: F64, pos_var: float, ang_var: float
    ) -> None:
        p = p_I.copy()
        q = q_IB / float(np.linalg.norm(q_IB))
        self._vision_throttle.offer(lambda: self._tx_vision(t_local, p, q, pos_var, ang_var))
        self.counters.vision_superseded = self._vision_throttle.superseded

    def _vision_time_us(self, t_local: float) -> int:
        """The pose's ``usec``: NUC time, or FC time with ``vision_time_base="fc"``."""
        if self.vision_time_base == "fc":
            if self.timesync.synced:
                return int(max(self.timesync.to_remote(t_local), 0.0) * 1e6)
            self.counters.vision_unsynced += 1
            return 0  # "unknown": PX4 then stamps it on arrival
        return int(t_local * 1e6)
