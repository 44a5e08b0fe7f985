"""One simulated DYNAMIXEL X-series servo: a full control table plus a simple physical model.

Angles here are the servo's own (2048 counts = 0 rad, counter-clockwise positive, multi-turn).
The model, integrated by :meth:`SimServo.step`:

* velocity mode (1): the rate follows Goal Velocity (clamped to Velocity Limit, optionally to
  Profile Acceleration) through a first-order lag ``tau_s``;
* position modes (3, 4, 5): a proportional position loop produces the rate target (capped by
  Profile Velocity or Velocity Limit), then the same lag; mode 5 caps the current at Goal Current;
* current (0) and PWM (16) modes hold still (not modelled);
* current = (load torque + J·acceleration + b·rate) / K_t, clamped to Current Limit;
* an optional one-sided stop (the object between the gripper's fingers) where the servo stalls
  and its current rises to the current cap;
* the bus watchdog (98, 20 ms/count): after that long without an instruction the servo stops,
  98 reads 0xFF and goal writes are refused (data range error) until 98 is written 0;
* REBOOT: RAM back to defaults (torque off); FACTORY_RESET: EEPROM too (refused with torque on).
"""

from __future__ import annotations

import math
import struct

from drivers.arm.dynamixel import control_table as ct
from drivers.arm.dynamixel.protocol import ErrorCode

_GOALS = (ct.GOAL_CURRENT, ct.GOAL_VELOCITY, ct.GOAL_POSITION, 100)  # 100 = Goal PWM
_POSITION_MODES = (
    ct.OperatingMode.POSITION,
    ct.OperatingMode.EXTENDED_POSITION,
    ct.OperatingMode.CURRENT_BASED_POSITION,
)


class SimServo:
    """Control table + dynamics of one servo (no I/O: the chain hands it decoded requests)."""

    def __init__(
        self,
        dxl_id: int,
        model: ct.ModelSpec,
        *,
        inertia_kgm2: float = 0.01,
        damping_Nms: float = 0.05,
        tau_s: float = 0.01,
        kp_pos: float = 15.0,
        angle_min: float = -math.inf,
        angle_max: float = math.inf,
    ) -> None:
        self.model = model
        self.items = ct.items_for(model)
        self._owner: list[ct.Item | None] = [None] * ct.MEMORY_SIZE
        for it in self.items:
            for a in range(it.address, it.address + it.size):
                self._owner[a] = it
        self._by_name = {it.name: it for it in self.items}
        self.mem = bytearray(ct.MEMORY_SIZE)
        self.inertia = inertia_kgm2
        self.damping = damping_Nms
        self.tau = tau_s
        self.kp_pos = kp_pos
        self.angle_min = angle_min
        self.angle_max = angle_max
        # physical state (servo frame)
        self.angle = 0.0  # [rad]
        self.rate = 0.0  # [rad/s]
        self.accel = 0.0  # [rad/s²]
        self.current = 0.0  # [A]
        self.load_Nm = 0.0  # external torque on the output shaft (gravity...) from the world
        self.stop_angle: float | None = None  # one-sided stop (gripper object)
        self.stop_sign = -1.0  # the stop blocks motion in this direction of the angle
        self.hw_error = 0
        self.last_comm_t = 0.0
        self.t = 0.0
        self.reg_pending: tuple[int, bytes] | None = None
        self.stalled = False
        self._reset(keep_id=False, keep_baud=False, eeprom=True)
        self.set_u("id", dxl_id)

    # --- table access ---------------------------------------------------------------------------
    def _item(self, name: str) -> ct.Item:
        return self._by_name[name]

    def get(self, name: str) -> int:
        it = self._item(name)
        return it.unpack(self.mem[it.address : it.address + it.size])

    def set_u(self, name: str, value: int) -> None:
        """Internal write (no access checks)."""
        it = self._item(name)
        self.mem[it.address : it.address + it.size] = it.pack(value)

    @property
    def id(self) -> int:
        return self.mem[ct.ID]

    @property
    def torque_enabled(self) -> bool:
        return self.mem[ct.TORQUE_ENABLE] == 1

    @property
    def mode(self) -> int:
        return self.mem[ct.OPERATING_MODE]

    @property
    def watchdog_tripped(self) -> bool:
        return self.mem[ct.BUS_WATCHDOG] == ct.BUS_WATCHDOG_ERROR

    def _reset(self, *, keep_id: bool, keep_baud: bool, eeprom: bool) -> None:
        dxl_id, baud = self.mem[ct.ID], self.mem[ct.BAUD_RATE]
        for it in self.items:
            if it.eeprom and not eeprom:
                continue
            self.mem[it.address : it.address + it.size] = it.pack(it.default)
        if keep_id:
            self.mem[ct.ID] = dxl_id
        if keep_baud:
            self.mem[ct.BAUD_RATE] = baud
        self.reg_pending = None
        self.rate = 0.0
        self.accel = 0.0
        self.current = 0.0
        self.hw_error = 0

    def reboot(self) -> None:
        """RAM to defaults: torque drops; the shaft stays where it is."""
        self._reset(keep_id=True, keep_baud=True, eeprom=False)

    def factory_reset(self, option: int) -> int:
        if self.torque_enabled:
            return ErrorCode.RESULT_FAIL
        self._reset(keep_id=option in (0x01, 0x02), keep_baud=option == 0x02, eeprom=True)
        return ErrorCode.NONE

    def refresh_present(self) -> None:
        """Pack the physical state into the read-only RAM items before a read."""
        unit = self.model.current_unit_A
        raw_pos = round(self.angle / ct.RAD_PER_COUNT) + ct.POS_ZERO
        raw_vel = round(self.rate / ct.RAD_S_PER_VEL_COUNT)
        raw_cur = max(-32768, min(32767, round(self.current / unit)))
        struct.pack_into("<hii", self.mem, ct.PRESENT_CURRENT, raw_cur, raw_vel, raw_pos)
        self.mem[ct.MOVING] = 1 if abs(raw_vel) > self.get("moving_threshold") else 0
        self.mem[ct.HARDWARE_ERROR_STATUS] = self.hw_error
        struct.pack_into("<H", self.mem, ct.REALTIME_TICK, int(self.t * 1000.0) % 32768)
        struct.pack_into("<ii", self.mem, 136, raw_vel, raw_pos)

    def read(self, address: int, length: int) -> tuple[int, bytes]:
        """→ (error code, data)."""
        if length == 0 or address + length > ct.MEMORY_SIZE:
            return ErrorCode.ACCESS, b""
        self.refresh_present()
        return ErrorCode.NONE, bytes(self.mem[address : address + length])

    def write(self, address: int, data: bytes) -> int:
        """Checked write of a byte range; all or nothing. → error code."""
        n = len(data)
        if n == 0 or address + n > ct.MEMORY_SIZE:
            return ErrorCode.ACCESS
        seen: list[ct.Item] = []
        a = address
        while a < address + n:
            it = self._owner[a]
            if it is None:
                a += 1
                continue
            if it.address < address or it.address + it.size > address + n:
                return ErrorCode.DATA_LENGTH
            seen.append(it)
            a = it.address + it.size
        new_torque = self.mem[ct.TORQUE_ENABLE]
        for it in seen:
            if it.address == ct.TORQUE_ENABLE:
                new_torque = data[it.address - address]
        for it in seen:
            v = it.unpack(data[it.address - address : it.address - address + it.size])
            if not it.writable:
                return ErrorCode.ACCESS
            if it.eeprom and (self.torque_enabled or new_torque):
                return ErrorCode.ACCESS
            if it.address == ct.BUS_WATCHDOG and self.watchdog_tripped and v != 0:
                return ErrorCode.DATA_RANGE
            if not it.lo <= v <= it.hi:
                return ErrorCode.DATA_RANGE
            if it.address in _GOALS and self.watchdog_tripped:
                return ErrorCode.DATA_RANGE
            err = self._limit_check(it.address, v)
            if err:
                return err
            if it.address == ct.TORQUE_ENABLE and v == 1 and self.hw_error:
                return ErrorCode.RESULT_FAIL
        torque_was = self.torque_enabled
        for it in seen:
            off = it.address - address
            self.mem[it.address : it.address + it.size] = data[off : off + it.size]
        if (
            not torque_was
            and self.torque_enabled
            and self.mode in _POSITION_MODES
            and not any(it.address == ct.GOAL_POSITION for it in seen)
        ):
            # torque on holds the present position instead of jumping to a stale goal
            self.set_u("goal_position", round(self.angle / ct.RAD_PER_COUNT) + ct.POS_ZERO)
        return ErrorCode.NONE

    def _limit_check(self, address: int, v: int) -> int:
        if address == ct.GOAL_VELOCITY and abs(v) > self.get("velocity_limit"):
            return ErrorCode.DATA_LIMIT
        if address == ct.GOAL_CURRENT and abs(v) > self.get("current_limit"):
            return ErrorCode.DATA_LIMIT
        if (
            address == ct.GOAL_POSITION
            and self.mode in (ct.OperatingMode.POSITION, ct.OperatingMode.CURRENT_BASED_POSITION)
            and not self.get("min_position_limit") <= v <= self.get("max_position_limit")
        ):
            return ErrorCode.DATA_LIMIT
        return ErrorCode.NONE

    # --- dynamics -------------------------------------------------------------------------------
    def step(self, t: float, dt: float) -> None:
        self.t = t
        wd = self.mem[ct.BUS_WATCHDOG]
        if (
            0 < wd <= 127
            and self.torque_enabled
            and t - self.last_comm_t > wd * ct.WATCHDOG_S_PER_COUNT
        ):
            self.mem[ct.BUS_WATCHDOG] = ct.BUS_WATCHDOG_ERROR
        prev_rate = self.rate
        if not self.torque_enabled or self.hw_error:
            # No holding torque: where the shaft goes under gravity is the world's business.
            self.rate = 0.0
            self.accel = 0.0
            self.current = 0.0
            self.stalled = False
            return
        vmax = self.get("velocity_limit") * ct.RAD_S_PER_VEL_COUNT
        mode = self.mode
        cur_cap = self.get("current_limit") * self.model.current_unit_A
        if self.watchdog_tripped:
            target = 0.0
        elif mode == ct.OperatingMode.VELOCITY:
            target = max(-vmax, min(vmax, self.get("goal_velocity") * ct.RAD_S_PER_VEL_COUNT))
        elif mode in _POSITION_MODES:
            pv = self.get("profile_velocity")
            if pv:
                vmax = min(vmax, pv * ct.RAD_S_PER_VEL_COUNT)
            goal = (self.get("goal_position") - ct.POS_ZERO) * ct.RAD_PER_COUNT
            target = max(-vmax, min(vmax, self.kp_pos * (goal - self.angle)))
            if mode == ct.OperatingMode.CURRENT_BASED_POSITION:
                cur_cap = min(cur_cap, abs(self.get("goal_current")) * self.model.current_unit_A)
        else:
            target = 0.0
        pa = self.get("profile_acceleration")
        alpha = 1.0 - math.exp(-dt / self.tau) if self.tau > 0 else 1.0
        new_rate = self.rate + (target - self.rate) * alpha
        if pa:
            amax = pa * ct.RAD_S2_PER_ACCEL_COUNT
            new_rate = self.rate + max(-amax * dt, min(amax * dt, new_rate - self.rate))
        new_angle = self.angle + new_rate * dt
        self.stalled = False
        if new_angle < self.angle_min or new_angle > self.angle_max:
            new_angle = min(self.angle_max, max(self.angle_min, new_angle))
            new_rate = 0.0
            self.stalled = True
        if self.stop_angle is not None and (new_angle - self.stop_angle) * self.stop_sign > 0.0:
            new_angle = self.stop_angle
            new_rate = 0.0
            self.stalled = True
        self.accel = (new_rate - prev_rate) / dt if dt > 0 else 0.0
        self.angle = new_angle
        self.rate = new_rate
        if self.stalled and target != 0.0:
            # pushing against the object or a stop: the current loop saturates
            self.current = math.copysign(cur_cap, target)
        else:
            tau = self.load_Nm + self.inertia * self.accel + self.damping * self.rate
            i = tau / self.model.torque_constant_Nm_per_A
            self.current = max(-cur_cap, min(cur_cap, i))
