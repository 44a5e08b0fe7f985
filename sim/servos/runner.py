"""Background runner shared by the simulated actuator buses (standalone use, tests).

Two ways to pace the physics:

* real time (default): the thread steps the physics at ``step_hz`` on the monotonic clock, as
  hardware would move (``python -m sim.servos``, benchmarks, third-party tools);
* caller-paced (``manual_time=True``): the thread only answers the bus, with the state of the
  current sim time; the physics (and the bus's own time, which the servos' watchdogs read) move
  only in :meth:`RealtimeRunner.advance`, in whole steps of ``1 / step_hz``. A test that advances
  its arm's injected clock by the same amount runs on sim time: the result is the same on an
  idle or a loaded machine.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Self

from bridge.errors import InvalidInputError

MAX_CATCH_UP_STEPS = 50  # further behind than this (process suspended): skip ahead
STEP_EPS = 1e-9  # [steps] an advance() within this of a whole number of steps is that number


def run_due_steps(k: int, t0: float, dt: float, step: Callable[[float, float], None]) -> int:
    """Run the fixed steps ``step(t, dt)`` that are due by now on the monotonic clock since
    ``t0`` [s], after the ``k`` already run; returns the new count. A backlog of more than
    :data:`MAX_CATCH_UP_STEPS` is skipped (one step is run) instead of replayed in a burst."""
    n = int((time.monotonic() - t0) / dt) - k
    if n > MAX_CATCH_UP_STEPS:
        k += n - 1
        n = 1
    for _ in range(max(0, n)):
        k += 1
        step(k * dt, dt)
    return k


def whole_steps(dt_s: float, step_hz: float) -> int:
    """``dt_s`` [s] as a whole number of physics steps at ``step_hz`` [Hz]; anything else is an
    :class:`InvalidInputError` (a partial step would let the caller's clock and the physics
    drift apart)."""
    n = round(dt_s * step_hz)
    if n < 0 or abs(dt_s * step_hz - n) > STEP_EPS * max(1, n):
        raise InvalidInputError(
            f"advance by {dt_s!r} s is not a whole number of {1e3 / step_hz:g} ms steps"
        )
    return n


class RealtimeRunner:
    """Start/stop and context-manager plumbing around :meth:`_run` on a daemon thread.

    Use :attr:`lock` around several accessor calls that must see one consistent step. An
    exception that ends the thread is kept in :attr:`error` for the test that owns it.
    With ``manual_time`` the physics stand still until :meth:`advance` (see the module doc)."""

    thread_name = "sim-runner"

    def __init__(self, step_hz: float, *, manual_time: bool = False) -> None:
        if manual_time and not step_hz > 0:
            raise InvalidInputError(f"manual_time needs a step rate > 0 Hz, got {step_hz}")
        self.step_hz = step_hz
        self.manual_time = manual_time
        self.steps = 0  # physics steps run (manual time): sim time is steps / step_hz
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    @property
    def t(self) -> float:
        """Sim time [s] of a caller-paced runner (``steps / step_hz``, no rounding drift); 0 for
        a real-time one (its bus keeps its own time)."""
        return self.steps / self.step_hz if self.manual_time else 0.0

    def advance(self, dt_s: float) -> float:
        """Caller-paced only: take in what the host has sent so far, then run the physics for
        ``dt_s`` [s] (a whole number of steps) under :attr:`lock`; → the new sim time [s]."""
        if not self.manual_time:
            raise InvalidInputError("advance() needs a runner started with manual_time=True")
        n = whole_steps(dt_s, self.step_hz)
        dt = 1.0 / self.step_hz
        with self.lock:
            self._poll()
            for _ in range(n):
                self.steps += 1
                self._step(self.steps * dt, dt)
        return self.t

    def start(self) -> Self:
        self._thread = threading.Thread(target=self._main, name=self.thread_name, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self._shutdown()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _main(self) -> None:
        try:
            self._run()
        except BaseException as e:  # surfaced to the test that owns the thread
            self.error = e
            raise

    def _run(self) -> None:
        """The loop; returns once ``self._stop`` is set."""
        raise NotImplementedError

    def _poll(self) -> None:
        """Take in and answer what the host sent (caller holds :attr:`lock`)."""
        raise NotImplementedError

    def _step(self, t: float, dt: float) -> None:
        """One physics step to sim time ``t`` [s] (caller holds :attr:`lock`)."""
        raise NotImplementedError

    def _shutdown(self) -> None:
        """Release the bus after the thread stopped."""
