"""The mocap interface the service talks to: newest pose per rigid body, plus counters."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import final

from bridge.types import RigidBodyPose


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
