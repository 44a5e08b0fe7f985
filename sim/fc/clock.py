"""The flight controller's own clock: an offset and a drift against the world's time.

``t_fc = offset_s + (1 + drift_ppm·1e-6) · t_world``: time since the FC booted [s], which is
what PX4 puts into ``time_boot_ms`` / ``time_usec`` / TIMESYNC ``tc1`` (hrt_absolute_time).
A positive offset means the FC booted before the world's t = 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol


class ClockLike(Protocol):
    """Anything mapping world time to device time (also ``sim.clock.DeviceClock``)."""

    def device_time(self, t_world: float) -> float: ...


@dataclass(frozen=True)
class FcClock:
    offset_s: float = 37.5
    drift_ppm: float = 20.0

    def device_time(self, t_world: float) -> float:
        """FC time [s] at world time ``t_world`` [s]."""
        return self.offset_s + (1.0 + self.drift_ppm * 1e-6) * t_world

    def world_time(self, t_device: float) -> float:
        """Inverse of :meth:`device_time`."""
        return (t_device - self.offset_s) / (1.0 + self.drift_ppm * 1e-6)
