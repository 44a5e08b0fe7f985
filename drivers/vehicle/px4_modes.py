"""PX4 custom flight modes in MAVLink HEARTBEAT.custom_mode (sans-IO, shared with the SITL FC).

PX4 packs ``custom_mode = main_mode << 16 | sub_mode << 24`` (px4_custom_mode.h) and sets
``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`` in ``base_mode``. DO_SET_MODE carries the same numbers as
param1 = base mode flags (1 = custom), param2 = main mode, param3 = sub mode.
"""

from __future__ import annotations

from bridge.types import FlightMode

# main modes
MAIN_MANUAL = 1
MAIN_ALTCTL = 2
MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_ACRO = 5
MAIN_OFFBOARD = 6
MAIN_STABILIZED = 7
# AUTO sub modes
SUB_AUTO_READY = 1
SUB_AUTO_TAKEOFF = 2
SUB_AUTO_LOITER = 3
SUB_AUTO_MISSION = 4
SUB_AUTO_RTL = 5
SUB_AUTO_LAND = 6

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128

_TO_MODE: dict[tuple[int, int], FlightMode] = {
    (MAIN_MANUAL, 0): FlightMode.MANUAL,
    (MAIN_ALTCTL, 0): FlightMode.ALTCTL,
    (MAIN_POSCTL, 0): FlightMode.POSCTL,
    (MAIN_ACRO, 0): FlightMode.ACRO,
    (MAIN_OFFBOARD, 0): FlightMode.OFFBOARD,
    (MAIN_STABILIZED, 0): FlightMode.STABILIZED,
    (MAIN_AUTO, SUB_AUTO_TAKEOFF): FlightMode.AUTO_TAKEOFF,
    (MAIN_AUTO, SUB_AUTO_LOITER): FlightMode.AUTO_LOITER,
    (MAIN_AUTO, SUB_AUTO_MISSION): FlightMode.AUTO_MISSION,
    (MAIN_AUTO, SUB_AUTO_RTL): FlightMode.AUTO_RTL,
    (MAIN_AUTO, SUB_AUTO_LAND): FlightMode.AUTO_LAND,
}
_FROM_MODE: dict[FlightMode, tuple[int, int]] = {v: k for k, v in _TO_MODE.items()}


def encode(mode: FlightMode) -> tuple[int, int]:
    """(main, sub) of a mode; raises ValueError for UNKNOWN."""
    try:
        return _FROM_MODE[mode]
    except KeyError:
        raise ValueError(f"no PX4 custom mode for {mode}") from None


def custom_mode(mode: FlightMode) -> int:
    """HEARTBEAT.custom_mode value for ``mode``."""
    main, sub = encode(mode)
    return (main << 16) | (sub << 24)


def decode(custom: int) -> FlightMode:
    """FlightMode of a HEARTBEAT.custom_mode (UNKNOWN if PX4 has no such mode)."""
    main = (custom >> 16) & 0xFF
    sub = (custom >> 24) & 0xFF
    if main != MAIN_AUTO:
        sub = 0
    return _TO_MODE.get((main, sub), FlightMode.UNKNOWN)


def decode_set_mode(param2: float, param3: float) -> FlightMode:
    """FlightMode requested by a DO_SET_MODE's param2 (main) and param3 (sub)."""
    return decode((int(param2) << 16) | (int(param3) << 24))
