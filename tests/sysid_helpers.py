"""An independent simulated rate-loop plant for the identification and tuning tests.

Fine explicit integration (``sub`` steps per sample) of ω̇ = b x + c, τ ẋ = u(t − d) − x with the
command held per sample and the delay as a buffer of sub-steps: deliberately not the exact
recursion that :mod:`bridge.core.sysid` and :mod:`bridge.core.tuning` use, so that the tests
check them against a different computation.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np

from bridge.types import F64


def simulate_plant(
    T: float,
    n: int,
    b: float,
    tau: float,
    d: float,
    controller: Callable[[int, float], float],
    *,
    bias: float = 0.0,
    noise: float = 0.0,
    sub: int = 40,
    seed: int = 0,
) -> tuple[F64, F64]:
    """Run ``n`` samples of period T; ``controller(k, measured_rate) -> u_k`` closes the loop.
    Returns (u (n,), measured rate (n,)) — the rate is sampled before u_k is applied."""
    rng = np.random.default_rng(seed)
    h = T / sub
    n_del = round(d / h)
    buf: deque[float] = deque([0.0] * n_del)
    x = w = 0.0
    us, ws = np.empty(n), np.empty(n)
    for k in range(n):
        meas = w + noise * float(rng.standard_normal())
        u = controller(k, meas)
        us[k], ws[k] = u, meas
        for _ in range(sub):
            buf.append(u)
            ud = buf.popleft()
            # Midpoint step (second order; h is ≤ 0.1 ms, far below τ).
            xm = x + 0.5 * h * (ud - x) / tau
            w += h * (b * xm + bias)
            x += h * (ud - xm) / tau
        if not math.isfinite(w) or abs(w) > 1e6:
            us[k + 1 :] = math.nan
            ws[k + 1 :] = math.nan
            break
    return us, ws


class Pid:
    """PX4 mc_rate_control's PID as a difference equation (D on the measurement, low-passed;
    integrator updated after the output), written independently of the library."""

    def __init__(self, P: float, I: float, D: float, T: float, cutoff_hz: float) -> None:  # noqa: E741
        self.P, self.I, self.D, self.T = P, I, D, T
        self.a = T / (T + 1.0 / (2.0 * math.pi * cutoff_hz))
        self.i = 0.0
        self.df = 0.0
        self.prev: float | None = None

    def __call__(self, sp: float, meas: float) -> float:
        if self.prev is not None:
            self.df = (1.0 - self.a) * self.df + self.a * (meas - self.prev) / self.T
        self.prev = meas
        e = sp - meas
        u = self.P * e + self.i - self.D * self.df
        self.i += self.I * e * self.T
        return u
