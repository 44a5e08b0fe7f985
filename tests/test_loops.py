"""The service's loops on a clock the test advances: ``run_triggered`` (vehicle.cycle_on_mocap)."""

from __future__ import annotations

import asyncio
import contextlib

from bridge.app.loops import LoopStats, run_periodic, run_triggered
from bridge.clock import ManualClock

U = 1.0 / 2048  # time step [s]: every time here is an exact multiple, so no rounding decides
RATE_HZ = 1.0 / (20 * U)  # period 20 U (102.4 Hz); a trigger may start a cycle 18 U after the last


async def _drive(triggered: bool, triggers: list[int], until: int) -> tuple[list[int], LoopStats]:
    clock = ManualClock(0.0)
    stop, fresh = asyncio.Event(), asyncio.Event()
    cycles: list[int] = []
    stats = LoopStats("vehicle", RATE_HZ)

    async def body(t: float) -> None:
        cycles.append(round(t / U))

    loop = (
        run_triggered(clock, RATE_HZ, body, stats, stop, fresh)
        if triggered
        else run_periodic(clock, RATE_HZ, body, stats, stop)
    )
    task = asyncio.create_task(loop)
    for k in range(until + 1):
        await clock.advance_to(k * U)
        if k in triggers:
            fresh.set()
        for _ in range(10):  # let every woken task run at this time
            await asyncio.sleep(0)
    stop.set()
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    return cycles, stats


def test_triggered_loop_runs_on_fresh_data_with_the_period_as_floor() -> None:
    # 6: too soon after the cycle at 0 (dropped); 19: slot free, runs at once; 28: too soon, so
    # the floor runs at 39 and 59; 45: too soon; 78: slot free, before the floor at 79; then 98.
    cycles, stats = asyncio.run(_drive(True, [6, 19, 28, 45, 78], 100))
    assert cycles == [0, 19, 39, 59, 78, 98]
    assert stats.cycles == 6 and stats.misses == 0 and stats.errors == 0


def test_triggered_loop_without_data_is_the_periodic_loop() -> None:
    assert (
        asyncio.run(_drive(True, [], 100))[0]
        == asyncio.run(_drive(False, [], 100))[0]
        == [0, 20, 40, 60, 80, 100]
    )


def test_triggered_loop_never_runs_faster_than_its_slots() -> None:
    cycles, _ = asyncio.run(_drive(True, list(range(1, 101)), 100))  # data at every step
    assert cycles == [0, 18, 36, 54, 72, 90]
