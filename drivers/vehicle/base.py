"""The vehicle interface the service talks to.

Like python-can's ``BusABC``: public methods here are final (validate, count, log) and call a small
``_hook`` that a backend implements. Setpoints are fire-and-forget and never block the event loop;
commands (arm, mode) are awaited and raise :class:`bridge.errors.CommandRejected` /
:class:`bridge.errors.DeviceTimeout`. Latest telemetry is held in :attr:`telemetry`; discrete
happenings (link lost, FC left OFFBOARD on its own...) come from :meth:`events`.
"""

from __future__ import annotations

import asyncio
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import final

import numpy as np

from bridge.errors import InvalidInputError
from bridge.types import (
    F64,
    AttitudeSample,
    BatterySample,
    FlightMode,
    ImuSample,
    LocalPositionSample,
    VehicleEvent,
    VehicleStatus,
)


@dataclass
class VehicleTelemetry:
    """Newest sample of each stream (None until the first one arrived)."""

    status: VehicleStatus | None = None
    attitude: AttitudeSample | None = None
    imu: ImuSample | None = None
    local_position: LocalPositionSample | None = None
    battery: BatterySample | None = None
    last_heartbeat_local: float = math.nan  # [s] NUC clock


class Vehicle(ABC):
    """A flight controller. Construct with backend-specific keyword args from config."""

    def __init__(self) -> None:
        self.telemetry = VehicleTelemetry()
        self._events: asyncio.Queue[VehicleEvent] = asyncio.Queue(maxsize=256)
        self.events_dropped = 0

    # -- lifecycle --------------------------------------------------------------------------
    @final
    async def connect(self, timeout: float = 10.0) -> None:
        """Open the link and wait for the first HEARTBEAT (raises DeviceTimeout)."""
        await self._connect(timeout)

    @final
    async def close(self) -> None:
        await self._close()

    # -- commands (awaited, acknowledged) -----------------------------------------------------
    @final
    async def arm(self) -> None:
        await self._arm(True)

    @final
    async def disarm(self, force: bool = False) -> None:
        await self._arm(False, force=force)

    @final
    async def set_mode(self, mode: FlightMode) -> None:
        await self._set_mode(mode)

    @final
    async def land(self) -> None:
        await self._land()

    # -- setpoints (fire and forget) -----------------------------------------------------------
    @final
    def send_attitude_target(
        self, q_IB_d: F64, thrust_N: float, yaw_rate: float | None = None
    ) -> None:
        """Attitude + total thrust [N] setpoint (SET_ATTITUDE_TARGET). The backend maps newtons to
        MAVLink's normalised thrust through its configured thrust curve."""
        q = np.asarray(q_IB_d, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or not math.isfinite(thrust_N):
            raise InvalidInputError(f"attitude setpoint not finite: q={q!r} thrust={thrust_N!r}")
        if thrust_N < 0.0:
            raise InvalidInputError(f"thrust must be >= 0 N, got {thrust_N}")
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > 1e-3:
            raise InvalidInputError(f"attitude setpoint quaternion not unit (norm {n})")
        self._send_attitude_target(q / n, float(thrust_N), yaw_rate)

    @final
    def send_com_offset(self, r_oc_B: F64) -> None:
        """CoM offset r_OC^B [m] for the FC's ΔM (px4-com profile; stock PX4 ignores it)."""
        r = np.asarray(r_oc_B, dtype=float)
        if r.shape != (3,) or not np.all(np.isfinite(r)):
            raise InvalidInputError(f"CoM offset not finite: {r!r}")
        self._send_com_offset(r)

    @final
    def send_vision_pose(
        self, t_local: float, p_I: F64, q_IB: F64, pos_var: float = 1e-4, ang_var: float = 1e-4
    ) -> None:
        """Forward a mocap pose to the FC's estimator (VISION_POSITION_ESTIMATE/ODOMETRY)."""
        p = np.asarray(p_I, dtype=float)
        q = np.asarray(q_IB, dtype=float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise InvalidInputError("vision pose not finite")
        self._send_vision_pose(t_local, p, q, pos_var, ang_var)

    # -- events ----------------------------------------------------------------------------------
    @final
    def _emit(self, ev: VehicleEvent) -> None:
        """Backends call this; newest-wins when the consumer is slow."""
        if self._events.full():
            self._events.get_nowait()
            self.events_dropped += 1
        self._events.put_nowait(ev)

    @final
    async def next_event(self) -> VehicleEvent:
        return await self._events.get()

    # -- backend hooks ---------------------------------------------------------------------------
    @abstractmethod
    async def _connect(self, timeout: float) -> None: ...

    @abstractmethod
    async def _close(self) -> None: ...

    @abstractmethod
    async def _arm(self, arm: bool, force: bool = False) -> None: ...

    @abstractmethod
    async def _set_mode(self, mode: FlightMode) -> None: ...

    @abstractmethod
    async def _land(self) -> None: ...

    @abstractmethod
    def _send_attitude_target(self, q: F64, thrust_N: float, yaw_rate: float | None) -> None: ...

    @abstractmethod
    def _send_com_offset(self, r_oc_B: F64) -> None: ...

    @abstractmethod
    def _send_vision_pose(
        self, t_local: float, p_I: F64, q_IB: F64, pos_var: float, ang_var: float
    ) -> None: ...
