"""The mocap interface the service talks to: newest pose per rigid body, plus counters."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Protocol, final

from bridge.types import RigidBodyPose

#: Age [s] past which a body's newest valid pose counts as stale: the config's
#: ``failsafe.mocap_stale_s`` takes its default from here (its range and source are there), and the
#: service hands that value to the backend.
MOCAP_STALE_S = 0.1


class MocapSection(Protocol):
    """What a mocap backend reads of its config section (``[mocap]``)."""

    @property
    def mode(self) -> str: ...
    @property
    def connect(self) -> tuple[str, ...]: ...
    @property
    def listen(self) -> tuple[str, ...]: ...
    @property
    def vehicle_body(self) -> str: ...
    @property
    def target_body(self) -> str: ...
    @property
    def up_axis(self) -> str: ...
    @property
    def yaw_offset_deg(self) -> float: ...
    @property
    def vehicle_pivot_B(self) -> tuple[float, float, float]: ...
    @property
    def target_pivot_T(self) -> tuple[float, float, float]: ...
    @property
    def workspace_min_I(self) -> tuple[float, float, float]: ...
    @property
    def workspace_max_I(self) -> tuple[float, float, float]: ...
    @property
    def max_latency_s(self) -> float: ...
    @property
    def max_speed_mps(self) -> float: ...


class Mocap(ABC):
    def __init__(self) -> None:
        self.rejected: dict[str, int] = {}  # reason -> count

    @final
    async def connect(self) -> None:
        await self._connect()

    @final
    async def close(self) -> None:
        await self._close()

    @final
    async def next_pose(self) -> RigidBodyPose:
        """Wait for the next valid pose of any subscribed body (already NED, pivot-corrected)."""
        return await self._next_pose()

    @final
    def latest(self, name: str) -> RigidBodyPose | None:
        """Newest pose of ``name`` (None before the first)."""
        return self._latest(name)

    @abstractmethod
    async def _connect(self) -> None: ...

    @abstractmethod
    async def _close(self) -> None: ...

    @abstractmethod
    async def _next_pose(self) -> RigidBodyPose: ...

    @abstractmethod
    def _latest(self, name: str) -> RigidBodyPose | None: ...
