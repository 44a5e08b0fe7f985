"""Control table of the DYNAMIXEL X series (XM430-W350, XH430-W350, XM540-W270, XH540-W270).

Addresses, sizes, access and defaults from the ROBOTIS e-Manual ("Control Table of EEPROM Area"
and "... of RAM Area", firmware ≥ v38). EEPROM items (addresses < 64) are writable only with
Torque Enable (64) = 0; writing them with torque on is answered with an access error.

Units (``UNITS``): position 4096 counts/rev with 2048 = 0 rad; velocity 0.229 rev/min per count;
current 2.69 mA per count; bus watchdog 20 ms per count; return delay 2 µs per count;
voltage 0.1 V; temperature 1 °C; profile acceleration 214.577 rev/min² per count.

This module is pure data plus unit conversions: the servo chain in ``sim.servos`` and the bridge's
backend both use it.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

from bridge.errors import InvalidInputError


@dataclass(frozen=True, slots=True)
class Item:
    name: str
    address: int
    size: int  # bytes: 1, 2 or 4
    writable: bool
    eeprom: bool
    default: int = 0
    lo: int = 0  # allowed raw range (inclusive) for writes
    hi: int = 0
    signed: bool = False

    def pack(self, value: int) -> bytes:
        fmt = (
            {1: "b", 2: "h", 4: "i"}[self.size]
            if self.signed
            else {1: "B", 2: "H", 4: "I"}[self.size]
        )
        return struct.pack("<" + fmt, value)

    def unpack(self, data: bytes | bytearray) -> int:
        fmt = (
            {1: "b", 2: "h", 4: "i"}[self.size]
            if self.signed
            else {1: "B", 2: "H", 4: "I"}[self.size]
        )
        return int(struct.unpack("<" + fmt, bytes(data[: self.size]))[0])


def _i(
    name: str,
    addr: int,
    size: int,
    rw: bool,
    default: int = 0,
    lo: int = 0,
    hi: int | None = None,
    signed: bool = False,
) -> Item:
    if hi is None:
        hi = (1 << (8 * size - (1 if signed else 0))) - 1
    return Item(name, addr, size, rw, addr < 64, default, lo, hi, signed)


_BIG = 2**31 - 1

# The common X-series table. Model-specific defaults are patched in by MODELS below.
_COMMON: tuple[Item, ...] = (
    _i("model_number", 0, 2, False),
    _i("model_information", 2, 4, False),
    _i("firmware_version", 6, 1, False, 45),
    _i("id", 7, 1, True, 1, 0, 252),
    _i("baud_rate", 8, 1, True, 1, 0, 7),
    _i("return_delay_time", 9, 1, True, 250, 0, 254),
    _i("drive_mode", 10, 1, True, 0, 0, 13),
    _i("operating_mode", 11, 1, True, 3, 0, 16),
    _i("secondary_id", 12, 1, True, 255, 0, 255),
    _i("protocol_type", 13, 1, True, 2, 1, 2),
    _i("homing_offset", 20, 4, True, 0, -1044479, 1044479, True),
    _i("moving_threshold", 24, 4, True, 10, 0, 1023),
    _i("temperature_limit", 31, 1, True, 80, 0, 100),
    _i("max_voltage_limit", 32, 2, True, 160, 95, 160),
    _i("min_voltage_limit", 34, 2, True, 95, 95, 160),
    _i("pwm_limit", 36, 2, True, 885, 0, 885),
    _i("current_limit", 38, 2, True, 1193, 0, 1193),
    _i("velocity_limit", 44, 4, True, 200, 0, 1023),
    _i("max_position_limit", 48, 4, True, 4095, 0, 4095),
    _i("min_position_limit", 52, 4, True, 0, 0, 4095),
    _i("startup_configuration", 60, 1, True, 0, 0, 3),
    _i("shutdown", 63, 1, True, 52, 0, 255),
    _i("torque_enable", 64, 1, True, 0, 0, 1),
    _i("led", 65, 1, True, 0, 0, 1),
    _i("status_return_level", 68, 1, True, 2, 0, 2),
    _i("registered_instruction", 69, 1, False),
    _i("hardware_error_status", 70, 1, False),
    _i("velocity_i_gain", 76, 2, True, 1920, 0, 16383),
    _i("velocity_p_gain", 78, 2, True, 100, 0, 16383),
    _i("position_d_gain", 80, 2, True, 0, 0, 16383),
    _i("position_i_gain", 82, 2, True, 0, 0, 16383),
    _i("position_p_gain", 84, 2, True, 800, 0, 16383),
    _i("feedforward_2nd_gain", 88, 2, True, 0, 0, 16383),
    _i("feedforward_1st_gain", 90, 2, True, 0, 0, 16383),
    _i("bus_watchdog", 98, 1, True, 0, 0, 127),
    _i("goal_pwm", 100, 2, True, 0, -885, 885, True),
    _i("goal_current", 102, 2, True, 0, -1193, 1193, True),
    _i("goal_velocity", 104, 4, True, 0, -1023, 1023, True),
    _i("profile_acceleration", 108, 4, True, 0, 0, 32767),
    _i("profile_velocity", 112, 4, True, 0, 0, 32767),
    _i("goal_position", 116, 4, True, 0, -1048575, 1048575, True),
    _i("realtime_tick", 120, 2, False, 0, 0, 32767),
    _i("moving", 122, 1, False),
    _i("moving_status", 123, 1, False),
    _i("present_pwm", 124, 2, False, signed=True),
    _i("present_current", 126, 2, False, signed=True),
    _i("present_velocity", 128, 4, False, signed=True),
    _i("present_position", 132, 4, False, signed=True),
    _i("velocity_trajectory", 136, 4, False, signed=True),
    _i("position_trajectory", 140, 4, False, signed=True),
    _i("present_input_voltage", 144, 2, False, 120),
    _i("present_temperature", 146, 1, False, 30),
    _i("backup_ready", 147, 1, False),
    *(_i(f"indirect_address_{k + 1}", 168 + 2 * k, 2, True, 224 + k, 64, 661) for k in range(20)),
    *(_i(f"indirect_data_{k + 1}", 224 + k, 1, True, 0, 0, 255) for k in range(20)),
)

MEMORY_SIZE = 662  # addresses 0..661 exist on X-series firmware ≥ v38

# Addresses the bridge uses by name.
MODEL_NUMBER = 0
FIRMWARE_VERSION = 6
ID = 7
BAUD_RATE = 8
RETURN_DELAY_TIME = 9
DRIVE_MODE = 10
OPERATING_MODE = 11
CURRENT_LIMIT = 38
VELOCITY_LIMIT = 44
MAX_POSITION_LIMIT = 48
MIN_POSITION_LIMIT = 52
TORQUE_ENABLE = 64
LED = 65
STATUS_RETURN_LEVEL = 68
REGISTERED_INSTRUCTION = 69
HARDWARE_ERROR_STATUS = 70
BUS_WATCHDOG = 98
GOAL_CURRENT = 102
GOAL_VELOCITY = 104
PROFILE_ACCELERATION = 108
PROFILE_VELOCITY = 112
GOAL_POSITION = 116
REALTIME_TICK = 120
MOVING = 122
MOVING_STATUS = 123
PRESENT_CURRENT = 126
PRESENT_VELOCITY = 128
PRESENT_POSITION = 132
PRESENT_INPUT_VOLTAGE = 144
PRESENT_TEMPERATURE = 146

# One sync read of 126..135 returns current (2), velocity (4), position (4).
STATE_BLOCK_ADDRESS = PRESENT_CURRENT
STATE_BLOCK_LENGTH = 10

BUS_WATCHDOG_ERROR = 0xFF  # value read back at 98 after the watchdog fired


class OperatingMode(enum.IntEnum):
    CURRENT = 0
    VELOCITY = 1
    POSITION = 3
    EXTENDED_POSITION = 4
    CURRENT_BASED_POSITION = 5
    PWM = 16


class HardwareError(enum.IntFlag):
    """Bits of Hardware Error Status (70)."""

    INPUT_VOLTAGE = 0x01
    OVERHEATING = 0x04
    MOTOR_ENCODER = 0x08
    ELECTRICAL_SHOCK = 0x10
    OVERLOAD = 0x20


def describe_hardware_error(bits: int) -> str:
    if not bits:
        return "none"
    names = [f.name or "?" for f in HardwareError if bits & f.value]
    unknown = bits & ~sum(f.value for f in HardwareError)
    if unknown:
        names.append(f"0x{unknown:02x}")
    return "|".join(n.lower() for n in names)


@dataclass(frozen=True, slots=True)
class ModelSpec:
    """Per-model numbers (e-Manual; stall torque/current at 12 V give the torque constant)."""

    name: str
    model_number: int
    current_limit: int  # default and max of Current Limit (38) [counts]
    velocity_limit: int  # default of Velocity Limit (44) [counts]
    current_unit_A: float
    stall_torque_Nm: float  # at 12 V
    stall_current_A: float  # at 12 V

    @property
    def torque_constant_Nm_per_A(self) -> float:
        return self.stall_torque_Nm / self.stall_current_A


MODELS: dict[str, ModelSpec] = {
    "XM430-W350": ModelSpec("XM430-W350", 1020, 1193, 200, 2.69e-3, 4.1, 2.3),
    "XH430-W350": ModelSpec("XH430-W350", 1000, 648, 130, 2.69e-3, 3.4, 1.3),
    "XM540-W270": ModelSpec("XM540-W270", 1120, 2047, 128, 2.69e-3, 10.6, 4.4),
    "XH540-W270": ModelSpec("XH540-W270", 1100, 2047, 167, 2.69e-3, 9.9, 4.4),
}
MODELS_BY_NUMBER: dict[int, ModelSpec] = {m.model_number: m for m in MODELS.values()}


def items_for(model: ModelSpec) -> tuple[Item, ...]:
    """The table with this model's defaults and ranges."""
    out = []
    for it in _COMMON:
        if it.name == "model_number":
            it = Item(it.name, it.address, it.size, False, True, model.model_number, 0, 0xFFFF)
        elif it.name == "current_limit":
            it = Item(
                it.name, it.address, 2, True, True, model.current_limit, 0, model.current_limit
            )
        elif it.name == "goal_current":
            it = Item(
                it.name,
                it.address,
                2,
                True,
                False,
                model.current_limit,
                -model.current_limit,
                model.current_limit,
                True,
            )
        elif it.name == "velocity_limit":
            it = Item(it.name, it.address, 4, True, True, model.velocity_limit, 0, 1023)
        out.append(it)
    return tuple(out)


ITEMS: tuple[Item, ...] = _COMMON
ITEMS_BY_NAME: dict[str, Item] = {it.name: it for it in _COMMON}
ITEMS_BY_ADDRESS: dict[int, Item] = {it.address: it for it in _COMMON}

# --- units --------------------------------------------------------------------------------------

POS_COUNTS_PER_REV = 4096
POS_ZERO = 2048
RAD_PER_COUNT = 2.0 * math.pi / POS_COUNTS_PER_REV
VEL_RPM_PER_COUNT = 0.229
RAD_S_PER_VEL_COUNT = VEL_RPM_PER_COUNT * 2.0 * math.pi / 60.0
CURRENT_A_PER_COUNT = 2.69e-3
WATCHDOG_S_PER_COUNT = 0.020
RETURN_DELAY_S_PER_COUNT = 2e-6
ACCEL_RPM2_PER_COUNT = 214.577
RAD_S2_PER_ACCEL_COUNT = ACCEL_RPM2_PER_COUNT * 2.0 * math.pi / 3600.0

UNITS = {
    "position": "4096 counts/rev, 2048 = 0 rad",
    "velocity": "0.229 rev/min",
    "current": "2.69 mA",
    "bus_watchdog": "20 ms",
    "return_delay_time": "2 us",
}


def position_to_rad(raw: int) -> float:
    """Present/Goal Position counts → servo angle [rad] (2048 = 0 rad)."""
    return (raw - POS_ZERO) * RAD_PER_COUNT


def rad_to_position(angle: float) -> int:
    if not math.isfinite(angle):
        raise InvalidInputError(f"angle must be finite, got {angle}")
    return round(angle / RAD_PER_COUNT) + POS_ZERO


def velocity_to_rad_s(raw: int) -> float:
    return raw * RAD_S_PER_VEL_COUNT


def rad_s_to_velocity(omega: float) -> int:
    if not math.isfinite(omega):
        raise InvalidInputError(f"angular rate must be finite, got {omega}")
    return round(omega / RAD_S_PER_VEL_COUNT)


def current_to_A(raw: int, unit_A: float = CURRENT_A_PER_COUNT) -> float:
    return raw * unit_A


def A_to_current(amps: float, unit_A: float = CURRENT_A_PER_COUNT) -> int:
    if not math.isfinite(amps):
        raise InvalidInputError(f"current must be finite, got {amps}")
    return round(amps / unit_A)


def decode_state_block(data: bytes) -> tuple[int, int, int]:
    """126..135 → (present current, present velocity, present position) raw counts."""
    if len(data) != STATE_BLOCK_LENGTH:
        raise InvalidInputError(f"state block must be 10 bytes, got {len(data)}")
    c, v, p = struct.unpack("<hii", data)
    return int(c), int(v), int(p)


@dataclass(frozen=True, slots=True)
class GripperGeometry:
    """Linear map between the gripper servo's angle and the finger opening [m].

    ``closed_rad`` is the servo angle (2048 = 0 rad) with the fingers touching, ``open_rad`` the
    angle at ``max_opening_m`` (AircraftParams.gripper_max_opening_m = 0.12 m).
    """

    closed_rad: float = 0.0
    open_rad: float = math.pi / 2.0
    max_opening_m: float = 0.12

    def opening_m(self, angle_rad: float) -> float:
        return (
            self.max_opening_m * (angle_rad - self.closed_rad) / (self.open_rad - self.closed_rad)
        )

    def angle_rad(self, opening_m: float) -> float:
        if not math.isfinite(opening_m):
            raise InvalidInputError(f"opening must be finite, got {opening_m}")
        return self.closed_rad + (self.open_rad - self.closed_rad) * opening_m / self.max_opening_m
