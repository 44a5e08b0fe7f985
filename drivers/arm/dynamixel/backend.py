"""The bridge's DYNAMIXEL arm backend (registered as arm ``"dynamixel"``).

Bus layout (defaults): joints 1–7 in velocity control (operating mode 1), the gripper on ID 8 in
current-based position control (mode 5). Joint ``k`` of the model is servo ``joint_ids[k]``;
``q_k = direction_k · (servo angle − zero_offset_k)`` with servo angle 0 rad at count 2048.

``connect()``: ping every id and check its model number, set Return Delay Time 0 and the
operating modes (EEPROM: written only when different, with that servo's torque off), arm the bus
watchdog (``watchdog_s``, so the servos stop by themselves when the bridge dies), torque on.
``cycle(dq)``: ONE sync write of Goal Velocity (104) to the joints and ONE sync read of
Present Current/Velocity/Position (126–135, 10 bytes) from all eight servos, sent back to back
in one write. A status with the alert bit set triggers a read of Hardware Error Status (70).
After a pause longer than half the watchdog period, the watchdog is cleared and re-armed first.
All serial work runs in one dedicated I/O thread; the event loop never blocks. The state's stamp
is the middle of the sync read's round trip on ``clock``. Each transaction has a timeout
(``timeout_s``) and ``retries`` (garbled replies are retried at once); ``counters`` counts them.
Goal rates are clamped to ``dq_max`` and the servos' Velocity Limit, and zeroed when the next
cycle would carry a joint past ``q_min``/``q_max`` [rad, model convention].

Gripper: ``set_gripper(opening, current_limit_A)`` writes Goal Current then Goal Position (the
opening maps linearly onto the servo angle, :class:`GripperGeometry`); ``grasp_detected()`` is
true when it stalls at its current limit. ``reboot(k)`` (k = 0..6 joints, 7 gripper) reboots one
servo, waits until it answers again and, with ``torque_after_reboot``, re-arms its watchdog and
torque (its goal is 0 rad/s, so it holds).

Real hardware: the USB adapter (FTDI, U2D2) buffers replies for its ``latency_timer``, 16 ms by
default, which caps a cycle at ~30 Hz. Set it to 1 ms, e.g. with a udev rule::

    ACTION=="add", SUBSYSTEM=="usb-serial", DRIVERS=="ftdi_sio", ATTR{latency_timer}="1"

(or ``echo 1 > /sys/bus/usb-serial/devices/ttyUSB0/latency_timer``). ``connect`` logs a
warning when it reads a larger value.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import numpy as np

from bridge.clock import Clock, MonotonicClock, lockstep_of
from bridge.errors import ConfigError, DeviceTimeout, InvalidInputError, LinkError, ProtocolError
from bridge.types import F64, ArmState, Stamp
from drivers.arm.base import N_JOINTS, Arm, ArmSection
from drivers.arm.dynamixel import control_table as ct
from drivers.arm.dynamixel import protocol as dxl
from drivers.arm.dynamixel.protocol import DxlStatusError, Packet
from drivers.arm.dynamixel.transport import BusCounters, CorruptReply, SerialTransport
from drivers.arm.limits import joint_calibration, joint_vector, limit_rates
from drivers.arm.settings import ARM_DEFAULTS
from drivers.registry import register

log = logging.getLogger(__name__)
T = TypeVar("T")

DEFAULT_JOINT_MODELS = (
    "XM540-W270",
    "XM540-W270",
    "XM430-W350",
    "XM430-W350",
    "XM430-W350",
    "XM430-W350",
    "XM430-W350",
)
MIN_FIRMWARE = 38  # Bus Watchdog (98) exists from firmware v38 (e-Manual)


WATCHDOG_CHECK_EVERY = 10  # cycles between reads of the Bus Watchdog items (10 Hz at 100 Hz)


@register("arm", "dynamixel")
class DynamixelArm(Arm):
    def __init__(
        self,
        port: str,
        baudrate: int = ARM_DEFAULTS.baud,
        *,
        joint_ids: Sequence[int] = ARM_DEFAULTS.joint_ids,
        gripper_id: int | None = ARM_DEFAULTS.gripper_id,
        joint_models: Sequence[str] | None = DEFAULT_JOINT_MODELS,
        gripper_model: str | None = "XM430-W350",
        directions: Sequence[float] | None = None,
        zero_offsets: Sequence[float] | None = None,
        q_min: Sequence[float] | float | None = None,
        q_max: Sequence[float] | float | None = None,
        dq_max: Sequence[float] | float | None = None,
        watchdog_s: float = ARM_DEFAULTS.watchdog_ms / 1000.0,
        timeout_s: float = 0.02,
        retries: int = 2,
        gripper: ct.GripperGeometry | None = None,
        gripper_current_limit_A: float = 0.6,
        torque_after_reboot: bool = True,
        clock: Clock | None = None,
    ) -> None:
        super().__init__()
        if len(joint_ids) != N_JOINTS or len(set(joint_ids)) != N_JOINTS:
            raise ConfigError(f"joint_ids must be {N_JOINTS} distinct ids, got {joint_ids!r}")
        if gripper_id is not None and gripper_id in joint_ids:
            raise ConfigError("gripper_id collides with a joint id")
        if joint_models is not None:
            if len(joint_models) != N_JOINTS:
                raise ConfigError("joint_models needs one model per joint")
            for m in joint_models:
                if m not in ct.MODELS:
                    raise ConfigError(f"unknown servo model {m!r} (known: {sorted(ct.MODELS)})")
        if not 0.02 <= watchdog_s <= 127 * 0.02:
            raise ConfigError(f"watchdog_s must be in [0.02, 2.54] s, got {watchdog_s}")
        self.joint_ids = tuple(int(i) for i in joint_ids)
        self.gripper_id = gripper_id
        self.all_ids = self.joint_ids + ((gripper_id,) if gripper_id is not None else ())
        self.joint_models = tuple(joint_models) if joint_models is not None else None
        self.gripper_model = gripper_model
        self.directions, self.zero_offsets, self.q_min, self.q_max = joint_calibration(
            directions, zero_offsets, q_min, q_max
        )
        self.dq_max = joint_vector(
            dq_max, math.inf, "dq_max"
        )  # [rad/s]; the servos' limit applies too
        self.watchdog_counts = max(1, round(watchdog_s / ct.WATCHDOG_S_PER_COUNT))
        self.timeout_s = timeout_s
        self.retries = retries
        self._bringing_up = False
        self.gripper_geometry = gripper or ct.GripperGeometry()
        self.gripper_current_limit_A = gripper_current_limit_A
        self._gripper_rate = 0.0  # [rad/s] of the gripper servo, last cycle
        self.torque_after_reboot = torque_after_reboot
        self.clock: Clock = clock or MonotonicClock()
        self.transport = SerialTransport(port, baudrate, now=self.clock.now)
        self._lockstep = lockstep_of(self.clock)
        if self._lockstep.active:  # see drivers.simclock: the bus answers while time stands still
            self.transport.end_marker = True
            self.transport.write_timeout_s = self.transport.liveness_timeout_s
        self.models: dict[int, ct.ModelSpec] = {}
        self._vel_limit_raw = np.full(N_JOINTS, 1023, dtype=np.int64)
        self._hw_errors: dict[int, int] = dict.fromkeys(self.all_ids, 0)
        self._executor: ThreadPoolExecutor | None = None
        self._last_tx = -math.inf
        self.last_state: ArmState | None = None
        self.watchdog_rearms = 0
        self.watchdog_trips = 0  # servos found with a fired watchdog (and re-armed)
        self._cycles_since_wd_check = 0

    @classmethod
    def from_config(
        cls,
        section: ArmSection,
        *,
        clock: Clock | None = None,
        q_min: Any = None,
        q_max: Any = None,
        dq_max: Any = None,
    ) -> DynamixelArm:
        """The backend from its config section (``[arm]``) and the arm model's joint limits."""
        return cls(
            section.port, section.baud, joint_ids=section.joint_ids,
            gripper_id=section.gripper_id, directions=section.directions,
            zero_offsets=section.zero_offsets_rad, watchdog_s=section.watchdog_ms / 1000.0,
            q_min=q_min, q_max=q_max, dq_max=dq_max, clock=clock,
        )  # fmt: skip

    # --- plumbing -------------------------------------------------------------------------------
    @property
    def counters(self) -> BusCounters:
        return self.transport.counters

    async def _io(self, fn: Callable[..., T], *args: Any) -> T:
        if self._executor is None:
            raise LinkError("arm is not connected")
        loop = asyncio.get_running_loop()
        with self._lockstep.hold():  # sim time stands still while the bus works
            return await loop.run_in_executor(self._executor, fn, *args)

    def _txn(self, tx: bytes, ids: Sequence[int], what: str) -> list[Packet]:
        """One transaction with retries (I/O thread)."""
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            if attempt:
                self.transport.counters.retries += 1
            # bring-up (nothing moves yet) waits 3× longer on each retry: a servo on a bus
            # shared with a busy host answers late, not never; in flight the watchdog's
            # bound stays the fixed timeout
            t_out = self.timeout_s * (3**attempt if self._bringing_up else 1)
            try:
                pk = self.transport.transact(tx, ids, t_out)
                self._last_tx = self.clock.now()
                return pk
            except (DeviceTimeout, CorruptReply) as e:
                last = e
        raise DeviceTimeout(f"{what}: {last} (after {self.retries} retries)")

    def _check(self, pk: Packet, what: str) -> Packet:
        if pk.error & dxl.ALERT_BIT:
            self._hw_errors[pk.id] = -1  # to be read
        if pk.error & 0x7F:
            self.transport.counters.status_errors += 1
            raise DxlStatusError(pk.id, pk.error, what)
        return pk

    def _write(self, dxl_id: int, address: int, data: bytes, what: str) -> None:
        (pk,) = self._txn(dxl.write(dxl_id, address, data), [dxl_id], what)
        self._check(pk, what)

    def _read(self, dxl_id: int, address: int, length: int, what: str) -> bytes:
        (pk,) = self._txn(dxl.read(dxl_id, address, length), [dxl_id], what)
        self._check(pk, what)
        if len(pk.params) != length:
            raise ProtocolError(f"servo {dxl_id} {what}: {len(pk.params)} bytes, expected {length}")
        return pk.params

    # --- connect / close ------------------------------------------------------------------------
    async def _connect(self) -> None:
        if self._executor is None:
            self._executor = ThreadPoolExecutor(1, thread_name_prefix="dxl-io")
        await self._io(self._connect_sync)

    def _expected_model(self, dxl_id: int) -> str | None:
        if dxl_id == self.gripper_id:
            return self.gripper_model
        if self.joint_models is None:
            return None
        return self.joint_models[self.joint_ids.index(dxl_id)]

    def _connect_sync(self) -> None:
        self.transport.open()
        self._bringing_up = True
        try:
            for i in self.all_ids:
                (pk,) = self._txn(dxl.ping(i), [i], f"ping {i}")
                self._check(pk, "ping")
                number = struct.unpack_from("<H", pk.params)[0] if len(pk.params) >= 2 else -1
                model = ct.MODELS_BY_NUMBER.get(number)
                want = self._expected_model(i)
                if model is None or (want is not None and model.name != want):
                    raise ConfigError(
                        f"servo {i}: model number {number} "
                        f"({model.name if model else 'unknown'}), expected {want}"
                    )
                fw = pk.params[2] if len(pk.params) >= 3 else 0
                if fw < MIN_FIRMWARE:
                    raise ConfigError(
                        f"servo {i}: firmware v{fw} has no bus watchdog "
                        f"(needs v{MIN_FIRMWARE}+): update it with DYNAMIXEL Wizard"
                    )
                self.models[i] = model
            for i in self.all_ids:
                mode = (
                    ct.OperatingMode.CURRENT_BASED_POSITION
                    if i == self.gripper_id
                    else ct.OperatingMode.VELOCITY
                )
                self._configure(i, mode)
            for k, i in enumerate(self.joint_ids):
                self._vel_limit_raw[k] = struct.unpack(
                    "<I", self._read(i, ct.VELOCITY_LIMIT, 4, "velocity limit")
                )[0]
            self._arm_ram(self.all_ids)
            self._refresh_hw_errors()
            self.last_state = self._read_state()  # joint limits apply from the first cycle
        except BaseException:
            self.transport.close()
            raise
        finally:
            self._bringing_up = False

    def _configure(self, i: int, mode: int) -> None:
        """EEPROM items, written only when they differ (torque off costs holding torque)."""
        eeprom = self._read(i, ct.RETURN_DELAY_TIME, 3, "read config")  # 9 delay, 10 drive, 11 mode
        if eeprom[0] != 0 or eeprom[2] != mode:
            self._write(i, ct.TORQUE_ENABLE, b"\x00", "torque off")
            self._write(i, ct.RETURN_DELAY_TIME, b"\x00", "return delay")
            self._write(i, ct.OPERATING_MODE, bytes((mode,)), "operating mode")

    def _arm_ram(self, ids: Sequence[int]) -> None:
        """RAM settings (lost on reboot): goals, watchdog, torque on. The watchdog is cleared
        first: a bridge that died (SIGKILL, crash) leaves it fired (−1) on servos whose torque is
        still on, and such a servo refuses every goal write with a data range error."""
        for i in ids:
            self._write(i, ct.BUS_WATCHDOG, b"\x00", "clear watchdog")
            if i == self.gripper_id:
                model = self.models[i]
                cur = min(
                    ct.A_to_current(self.gripper_current_limit_A, model.current_unit_A),
                    model.current_limit,
                )
                self._write(i, ct.GOAL_CURRENT, struct.pack("<h", cur), "goal current")
                pos = struct.unpack("<i", self._read(i, ct.PRESENT_POSITION, 4, "position"))[0]
                self._write(i, ct.GOAL_POSITION, struct.pack("<i", pos), "goal position")
            else:
                self._write(i, ct.GOAL_VELOCITY, b"\x00\x00\x00\x00", "goal velocity")
                self._write(i, ct.BUS_WATCHDOG, bytes((self.watchdog_counts,)), "bus watchdog")
            self._write(i, ct.TORQUE_ENABLE, b"\x01", "torque on")

    def _refresh_hw_errors(self) -> None:
        """Read Hardware Error Status (70) of every servo that raised the alert bit."""
        for i in list(self._hw_errors):
            if self._hw_errors[i] == -1:
                bits = self._read(i, ct.HARDWARE_ERROR_STATUS, 1, "hardware error")[0]
                self._hw_errors[i] = bits
                if bits:
                    log.error("servo %d hardware error: %s", i, ct.describe_hardware_error(bits))

    async def _close(self) -> None:
        if self._executor is None:
            return
        try:
            await self._io(self._close_sync)
        finally:
            self._executor.shutdown(wait=True)
            self._executor = None

    def _close_sync(self) -> None:
        try:
            if self.transport.is_open:
                self.transport.send(
                    dxl.sync_write(ct.TORQUE_ENABLE, 1, dict.fromkeys(self.all_ids, b"\x00"))
                )
                time.sleep(0.002)  # let the bytes leave before the port closes
        finally:
            self.transport.close()

    # --- cycle ----------------------------------------------------------------------------------
    async def _cycle(self, dq_goal: F64) -> ArmState:
        return await self._io(self._cycle_sync, dq_goal)

    def _goal_raw(self, dq_goal: F64) -> list[int]:
        dq = np.clip(dq_goal, -self.dq_max, self.dq_max)
        st = self.last_state
        if st is not None:
            h = min(0.05, max(0.0, self.clock.now() - self._last_tx))
            dq = limit_rates(st.q, st.dq, dq, self.q_min, self.q_max, h)
        raw = np.rint(self.directions * dq / ct.RAD_S_PER_VEL_COUNT).astype(np.int64)
        return [int(v) for v in np.clip(raw, -self._vel_limit_raw, self._vel_limit_raw)]

    def _cycle_sync(self, dq_goal: F64) -> ArmState:
        if self.clock.now() - self._last_tx > 0.5 * self.watchdog_counts * ct.WATCHDOG_S_PER_COUNT:
            # the watchdog may have fired during the pause: clear it and re-arm
            self.watchdog_rearms += 1
            self._rearm_watchdogs(self.joint_ids)
        self._cycles_since_wd_check += 1
        if self._cycles_since_wd_check >= WATCHDOG_CHECK_EVERY:
            self._cycles_since_wd_check = 0
            self._check_watchdogs()
        goals = self._goal_raw(dq_goal)
        tx = dxl.sync_write(
            ct.GOAL_VELOCITY,
            4,
            {i: struct.pack("<i", g) for i, g in zip(self.joint_ids, goals, strict=True)},
        )
        st = self._read_state(tx)
        self.last_state = st
        return st

    def _check_watchdogs(self) -> None:
        """Read every joint's Bus Watchdog (98): a servo whose watchdog fired (value −1) refuses
        goals until it is cleared, and says so only there (sync writes get no status). A pause
        seen by the servo but not by us (a stalled USB adapter, a busy bus) trips it silently."""
        pks = self._txn(
            dxl.sync_read(ct.BUS_WATCHDOG, 1, self.joint_ids), self.joint_ids, "watchdog check"
        )
        tripped = [
            pk.id for pk in pks if len(pk.params) == 1 and pk.params[0] == ct.BUS_WATCHDOG_ERROR
        ]
        if tripped:
            self.watchdog_trips += len(tripped)
            log.warning("bus watchdog fired on servo(s) %s: clearing and re-arming", tripped)
            self._rearm_watchdogs(tripped)

    def _rearm_watchdogs(self, ids: Sequence[int]) -> None:
        """Clear the Bus Watchdog of ``ids`` (0: off, which also clears a fired −1) and arm it
        again, in one write (sync writes get no status)."""
        self.transport.send(
            dxl.sync_write(ct.BUS_WATCHDOG, 1, dict.fromkeys(ids, b"\x00"))
            + dxl.sync_write(ct.BUS_WATCHDOG, 1, dict.fromkeys(ids, bytes((self.watchdog_counts,))))
        )

    def _read_state(self, prefix: bytes = b"") -> ArmState:
        """``prefix`` (the goal sync write) + one sync read of 126..135 from every servo."""
        tx = prefix + dxl.sync_read(ct.STATE_BLOCK_ADDRESS, ct.STATE_BLOCK_LENGTH, self.all_ids)
        pks = self._txn(tx, self.all_ids, "cycle")
        # The servos sample while answering: take the middle of the round trip as the
        # measurement time (on hardware the USB latency timer dominates the trip).
        tr = self.transport
        t = self.clock.now() - 0.5 * (tr.t_done - tr.t_sent)
        raw = []
        for pk in pks:
            self._check(pk, "sync read")
            if len(pk.params) != ct.STATE_BLOCK_LENGTH:
                raise ProtocolError(f"servo {pk.id}: state block of {len(pk.params)} bytes")
            raw.append(ct.decode_state_block(pk.params))
            if not pk.error & dxl.ALERT_BIT:
                self._hw_errors[pk.id] = 0
        if any(v == -1 for v in self._hw_errors.values()):
            self._refresh_hw_errors()
        return self._state(raw, t)

    def _state(self, raw: list[tuple[int, int, int]], t: float) -> ArmState:
        n = N_JOINTS
        cur = np.array(
            [raw[k][0] * self.models[i].current_unit_A for k, i in enumerate(self.joint_ids)]
        )
        vel = np.array([r[1] for r in raw[:n]], dtype=float) * ct.RAD_S_PER_VEL_COUNT
        ang = (np.array([r[2] for r in raw[:n]], dtype=float) - ct.POS_ZERO) * ct.RAD_PER_COUNT
        q = self.directions * (ang - self.zero_offsets)
        dq = self.directions * vel
        i_a = self.directions * cur
        g_pos, g_cur = 0.0, 0.0
        if self.gripper_id is not None:
            gc, gv, gp = raw[n]
            self._gripper_rate = gv * ct.RAD_S_PER_VEL_COUNT
            g_pos = self.gripper_geometry.opening_m(ct.position_to_rad(gp))
            g_cur = gc * self.models[self.gripper_id].current_unit_A
        return ArmState(
            stamp=Stamp(t, t),
            q=q,
            dq=dq,
            current_A=i_a,
            gripper_pos=g_pos,
            gripper_current_A=g_cur,
            hardware_errors=tuple(self._hw_errors[i] for i in self.all_ids),
        )

    # --- gripper / reboot -----------------------------------------------------------------------
    async def _set_gripper(self, opening_m: float, current_limit_A: float | None) -> None:
        if self.gripper_id is None:
            raise ConfigError("this arm has no gripper servo")
        g = self.gripper_geometry
        if opening_m > g.max_opening_m * (1.0 + 1e-9):
            raise InvalidInputError(f"gripper opening {opening_m} m exceeds {g.max_opening_m} m")
        if current_limit_A is not None and (
            not math.isfinite(current_limit_A) or current_limit_A <= 0
        ):
            raise InvalidInputError(f"gripper current limit must be > 0, got {current_limit_A}")
        await self._io(self._set_gripper_sync, opening_m, current_limit_A)

    def _set_gripper_sync(self, opening_m: float, current_limit_A: float | None) -> None:
        assert self.gripper_id is not None
        i = self.gripper_id
        model = self.models[i]
        if current_limit_A is not None:
            cur = ct.A_to_current(current_limit_A, model.current_unit_A)
            if cur > model.current_limit:
                raise InvalidInputError(
                    f"gripper current {current_limit_A} A exceeds the {model.name} limit"
                )
            self._write(i, ct.GOAL_CURRENT, struct.pack("<h", cur), "gripper current")
            self.gripper_current_limit_A = current_limit_A
        pos = ct.rad_to_position(self.gripper_geometry.angle_rad(opening_m))
        self._write(i, ct.GOAL_POSITION, struct.pack("<i", pos), "gripper position")

    @property
    def gripper_opening_m(self) -> float:
        return self.last_state.gripper_pos if self.last_state else math.nan

    @property
    def gripper_current_A(self) -> float:
        return self.last_state.gripper_current_A if self.last_state else math.nan

    def _grasp_detected(self, fraction: float, still_rad_s: float) -> bool:
        """|current| ≥ fraction × the gripper's current limit and its servo still, in the last
        cycle's state."""
        st = self.last_state
        return (
            st is not None
            and abs(st.gripper_current_A) >= fraction * self.gripper_current_limit_A
            and abs(self._gripper_rate) < still_rad_s
        )

    async def _reboot(self, servo_index: int) -> None:
        if not 0 <= servo_index < len(self.all_ids):
            raise InvalidInputError(f"servo index {servo_index} out of 0..{len(self.all_ids) - 1}")
        await self._io(self._reboot_sync, self.all_ids[servo_index])

    def _reboot_sync(self, dxl_id: int) -> None:
        (pk,) = self._txn(dxl.reboot(dxl_id), [dxl_id], "reboot")
        self._check(pk, "reboot")
        deadline = time.monotonic() + 1.0
        while True:  # the servo needs a moment to boot
            try:
                (pk,) = self.transport.transact(dxl.ping(dxl_id), [dxl_id], self.timeout_s)
                break
            except DeviceTimeout:
                if time.monotonic() > deadline:
                    raise
        self._hw_errors[dxl_id] = 0
        if self.torque_after_reboot:
            self._arm_ram([dxl_id])
