"""The arm interface (7 joints + gripper) the service talks to.

Public methods are final (validate, enforce limits, count) and call a small backend hook.
Joint values are in the model's convention (radians, zero and direction from config). A cycle is
one write of goal joint velocities and one read of the state; the backend runs blocking serial
work off the event loop.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Protocol, final

import numpy as np

from bridge.errors import InvalidInputError
from bridge.types import F64, ArmState

N_JOINTS = 7
#: Grasp detection defaults: a gripper closed on an object stalls at its current (or torque) limit
#: and stops, while fingers still travelling draw less and move. Fraction of the limit [1] and the
#: actuator speed [rad/s] below which it counts as still.
GRASP_LOAD_FRACTION = 0.8
GRASP_STILL_RAD_S = 0.05


class ArmSection(Protocol):
    """What the arm backends read of their config section (``[arm]``)."""

    @property
    def port(self) -> str: ...
    @property
    def baud(self) -> int: ...
    @property
    def joint_ids(self) -> tuple[int, ...]: ...
    @property
    def gripper_id(self) -> int: ...
    @property
    def directions(self) -> tuple[float, ...]: ...
    @property
    def zero_offsets_rad(self) -> tuple[float, ...]: ...
    @property
    def watchdog_ms(self) -> int: ...
    @property
    def can_channel(self) -> str: ...
    @property
    def can_interface(self) -> str: ...


class Arm(ABC):
    def __init__(self) -> None:
        self.cycles = 0
        self.errors = 0

    @final
    async def connect(self) -> None:
        """Open the bus, ping and check every servo, configure modes/watchdog, torque on."""
        await self._connect()

    @final
    async def close(self) -> None:
        """Torque off (joints hold by brake/gear only) and close the bus."""
        await self._close()

    @final
    async def cycle(self, dq_goal: F64) -> ArmState:
        """Send goal joint rates [rad/s] (7,) and return the freshly read state."""
        dq = np.asarray(dq_goal, dtype=float)
        if dq.shape != (N_JOINTS,) or not np.all(np.isfinite(dq)):
            raise InvalidInputError(f"goal joint rates must be 7 finite values, got {dq!r}")
        try:
            st = await self._cycle(dq)
        except Exception:
            self.errors += 1
            raise
        self.cycles += 1
        return st

    @final
    async def set_gripper(self, opening_m: float, current_limit_A: float | None = None) -> None:
        """Gripper goal opening [m] (current-based position mode: stalls on the object)."""
        if not math.isfinite(opening_m) or opening_m < 0.0:
            raise InvalidInputError(f"gripper opening must be finite and >= 0, got {opening_m}")
        await self._set_gripper(opening_m, current_limit_A)

    @final
    def grasp_detected(
        self, fraction: float = GRASP_LOAD_FRACTION, still_rad_s: float = GRASP_STILL_RAD_S
    ) -> bool:
        """The gripper stalled on something in the last cycle's state: its load (the servo's
        current, an actuator's torque) at least ``fraction`` (0, 1] of the limit it was closed
        with and its actuator slower than ``still_rad_s`` [rad/s]. False before any state."""
        if not (math.isfinite(fraction) and 0.0 < fraction <= 1.0):
            raise InvalidInputError(f"grasp load fraction must be in (0, 1], got {fraction!r}")
        if not (math.isfinite(still_rad_s) and still_rad_s >= 0.0):
            raise InvalidInputError(f"still speed must be finite and >= 0, got {still_rad_s!r}")
        return bool(self._grasp_detected(fraction, still_rad_s))

    @final
    async def stop(self) -> None:
        """Zero joint rates now (servos hold position)."""
        await self._cycle(np.zeros(N_JOINTS))

    @final
    async def reboot(self, servo_index: int) -> None:
        """Reboot one servo (torque drops: the service allows this only on the ground)."""
        await self._reboot(servo_index)

    @abstractmethod
    async def _connect(self) -> None: ...

    @abstractmethod
    async def _close(self) -> None: ...

    @abstractmethod
    async def _cycle(self, dq_goal: F64) -> ArmState: ...

    @abstractmethod
    async def _set_gripper(self, opening_m: float, current_limit_A: float | None) -> None: ...

    @abstractmethod
    async def _reboot(self, servo_index: int) -> None: ...

    @abstractmethod
    def _grasp_detected(self, fraction: float, still_rad_s: float) -> bool: ...
