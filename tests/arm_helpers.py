"""Helpers the arm backend tests share."""

from __future__ import annotations

import asyncio
import time

import numpy as np

from bridge.types import ArmState
from drivers.arm.base import Arm


async def drive(arm: Arm, dq: np.ndarray, seconds: float, rate: float = 200.0) -> ArmState:
    """Command the joint rates ``dq`` [rad/s] at ``rate`` [Hz] for ``seconds``; the last state."""
    st = await arm.cycle(dq)
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        await asyncio.sleep(1.0 / rate)
        st = await arm.cycle(dq)
    return st
