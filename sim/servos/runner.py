"""Real-time background runner shared by the simulated actuator buses (standalone use, tests)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Self

MAX_CATCH_UP_STEPS = 50  # further behind than this (process suspended): skip ahead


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


class RealtimeRunner:
    """Start/stop and context-manager plumbing around :meth:`_run` on a daemon thread.

    Use :attr:`lock` around several accessor calls that must see one consistent step. An
    exception that ends the thread is kept in :attr:`error` for the test that owns it."""

    thread_name = "sim-runner"

    def __init__(self, step_hz: float) -> None:
        self.step_hz = step_hz
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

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

    def _shutdown(self) -> None:
        """Release the bus after the thread stopped."""
