"""The arm backends' defaults, one table: the config schema (``[arm]`` in
``bridge/app/config.py``, with units, ranges and sources) takes its defaults from here, and so do
the backends' keyword arguments, so a backend built directly (tests, tools, benchmarks) behaves as
the service's. Light on purpose (no serial or CAN import): the config schema imports it.

The CAN bus defaults are the vehicle's (SocketCAN, ``can0``): no SITL world has a CAN bus (it
speaks Dynamixel on a pty), and tests name their python-can ``virtual`` channel themselves."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ArmDefaults:
    joint_ids: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7)  # servo / actuator ids of joints 1…7
    gripper_id: int = 8
    baud: int = 4_000_000  # [Bd] Dynamixel bus
    watchdog_ms: int = 100  # Dynamixel Bus Watchdog: 5 × 20 ms
    can_channel: str = "can0"  # python-can channel
    can_interface: str = "socketcan"  # python-can interface


ARM_DEFAULTS = ArmDefaults()
