"""Helpers the two vehicle backends' own tests share (the contract suite has the fake FC)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import tty
from collections.abc import AsyncIterator, Awaitable
from typing import Any

import numpy as np
from test_vehicle_contract import FakeAutopilot
from vehicle_time import Pace

from bridge.types import VehicleStatus


def status_of(veh: Any) -> VehicleStatus:
    """The vehicle's last HEARTBEAT status (there must be one)."""
    st: VehicleStatus | None = veh.telemetry.status
    assert st is not None
    return st


@contextlib.asynccontextmanager
async def running(
    veh: Any, fake: FakeAutopilot, connecting: Awaitable[None]
) -> AsyncIterator[None]:
    """Await the vehicle's connect task; close the vehicle, then the fake, on the way out."""
    try:
        await connecting
        yield
    finally:
        await veh.close()
        await fake.stop()


@contextlib.asynccontextmanager
async def fake_on_pty(
    fake: FakeAutopilot | None = None,
) -> AsyncIterator[tuple[FakeAutopilot, str]]:
    """A fake FC on the master side of a raw pty; yields it and the slave's device path."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    fake = fake or FakeAutopilot()
    loop = asyncio.get_running_loop()

    def on_master() -> None:
        with contextlib.suppress(BlockingIOError):
            fake.feed(os.read(master, 4096))

    loop.add_reader(master, on_master)
    fake.start_pipe(lambda b: os.write(master, b))
    try:
        yield fake, os.ttyname(slave)
    finally:
        await fake.stop()
        loop.remove_reader(master)
        os.close(master)
        os.close(slave)


async def fc_time_error(
    veh: Any, fake: FakeAutopilot, pace: Pace, settle_s: float = 1.5, n: int = 20
) -> float:
    """max |veh.fc_time(t) − true FC time| [s] over ``n`` instants 10 ms apart, after TIMESYNC
    had ``settle_s`` to converge (on ``pace``'s time)."""
    await pace.sleep(settle_s)
    errs: list[float] = []
    for _ in range(n):
        t = pace.now()
        errs.append(float(veh.fc_time(t)) - fake.fc_time(t))
        await pace.sleep(0.01)
    return max(abs(e) for e in errs)


async def stream_vision(
    veh: Any,
    pace: Pace,
    p_I: Any,
    q_IB: Any,
    duration_s: float = 1.0,
    rate_hz: float = 240.0,
    age_s: float = 0.0,
    pos_var: float = 1e-4,
    ang_var: float = 1e-4,
) -> tuple[float, list[float]]:
    """Mocap poses at ``rate_hz`` for ``duration_s``, each measured ``age_s`` before it is
    sent; then 0.1 s for the last to arrive. Returns (start time, the poses' times) [s]."""
    t0 = pace.now()
    stamps: list[float] = []
    while pace.now() - t0 < duration_s - 1e-9:
        stamps.append(pace.now() - age_s)
        veh.send_vision_pose(stamps[-1], np.asarray(p_I, dtype=float), q_IB, pos_var, ang_var)
        await pace.sleep(1 / rate_hz)
    await pace.sleep(0.1)
    return t0, stamps
