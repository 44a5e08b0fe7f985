"""Helpers the arm backend tests share: sim time that the test advances.

The simulated actuators run in a caller-paced runner (``manual_time=True``): their thread only
answers the bus, and the physics, with the bus's own time (the servos' watchdogs), move only
when the test calls :meth:`SimTime.advance`, which moves the arm's injected clock by the same
amount. A test then sees the same run on an idle and on a loaded machine; nothing it asserts
depends on how fast the process is scheduled.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable, Iterator
from typing import Any, Generic, TypeVar

import numpy as np

from bridge.app.config import ArmConfig
from bridge.clock import ManualClock, PassThroughLockstep
from bridge.types import ArmState
from drivers.arm.base import Arm
from sim.servos.runner import RealtimeRunner

DRIVE_HZ = ArmConfig().rate_hz  # [Hz] arm cycles of drive(): the service's rate
# CAN reply timeout for tests that are not about timeouts: the CAN backend waits on the wall
# clock and stops waiting as soon as every actuator answered, so a long bound costs nothing.
CAN_REPLY_SLACK_S = 2.0
R = TypeVar("R", bound=RealtimeRunner)


class BusLockstep(PassThroughLockstep):
    """The lockstep hooks of a bus whose time stands still until the test advances it: the
    simulated DYNAMIXEL chain closes every answer with the end-of-replies marker (``active``),
    so the transport knows a silent servo when the marker comes, not from a wall-clock timeout.
    There is nothing to hold (time moves only in :meth:`SimTime.advance`) and nothing to count."""

    def __init__(self) -> None:
        super().__init__(active=True)


class SimTimeClock(ManualClock):
    """The arm's injected clock on sim time (:class:`ManualClock` with :class:`BusLockstep`)."""

    def __init__(self) -> None:
        super().__init__(0.0)
        self.lockstep = BusLockstep()


class SimTime(Generic[R]):
    """Sim time [s] shared by a caller-paced actuator runner and the arm's :attr:`clock`."""

    def __init__(self, runner: R) -> None:
        if not runner.manual_time:
            raise ValueError("SimTime needs a runner with manual_time=True")
        self.runner = runner
        self.clock = SimTimeClock()

    @property
    def t(self) -> float:
        return self.runner.t

    async def advance(self, dt_s: float) -> None:
        """Run the physics for ``dt_s`` [s] (whole steps), then move the arm's clock there."""
        await self.clock.advance_to(self.runner.advance(dt_s))

    def take_in(self) -> None:
        """Let the bus take in what the host sent without an answer (e.g. torque off on close)
        before the test looks at the actuators; time does not move."""
        self.runner.advance(0.0)


async def drive(
    arm: Arm, dq: np.ndarray, seconds: float, sim: SimTime[Any], rate: float = DRIVE_HZ
) -> ArmState:
    """Command the joint rates ``dq`` [rad/s] at ``rate`` [Hz] for ``seconds`` of sim time (one
    cycle now, then one after each ``1 / rate`` step of sim time); → the last state."""
    st = await arm.cycle(dq)
    for _ in range(round(seconds * rate)):
        await sim.advance(1.0 / rate)
        st = await arm.cycle(dq)
    return st


async def drive_wall_clock_until(
    arm: Arm,
    dq: np.ndarray,
    done: Callable[[ArmState], bool],
    timeout_s: float = 20.0,
    rate: float = DRIVE_HZ,
) -> ArmState:
    """Hardware pacing: cycles ``1 / rate`` [s] apart on the wall clock until ``done(state)`` or
    ``timeout_s`` [s] (a liveness bound: a real-time sim on a loaded machine moves slowly, but
    it moves); → the last state."""
    st = await arm.cycle(dq)
    t_end = time.monotonic() + timeout_s
    while not done(st) and time.monotonic() < t_end:
        await asyncio.sleep(1.0 / rate)
        st = await arm.cycle(dq)
    return st


def wait_until(pred: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    """Poll ``pred`` until it holds or ``timeout_s`` [s] of wall time passed (a liveness bound
    for a frame the sim's thread takes in on its own, never a measure of speed); → ``pred()``."""
    deadline = time.monotonic() + timeout_s
    while not pred() and time.monotonic() < deadline:
        time.sleep(0.001)
    return pred()


@contextlib.contextmanager
def running(runner: R) -> Iterator[R]:
    """Start ``runner``; stop it afterwards and surface an error that ended its thread."""
    runner.start()
    try:
        yield runner
    finally:
        runner.stop()
    assert runner.error is None, runner.error
