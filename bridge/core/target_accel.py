"""The target's along-track acceleration, for the outer loop's acceleration feed-forward.

The target estimator's motion model is the coordinated turn (``bridge.core.target_estimator``):
its velocity turns at the yaw rate r, which the mocap's yaw observes directly, so the turn's
acceleration ``a_turn = r J v`` is known without differentiating anything. What that model leaves
out is the change of speed: a carrier that starts, stops, or changes its cruise speed accelerates
along its track (0.4–0.5 m/s² for the SITL carriers, docs/parameters.md), and without that term the outer
loop can only produce the acceleration from a tracking error: e_p = a_s / (K_p K_p,v) in the ramp's
steady state (0.13 m at 0.4 m/s² with K_p = 1 /s, K_p,v = 3 /s, more than Ω's 0.10 m shell).

:class:`AlongTrackAcceleration` estimates it from the estimator's velocity at the control rate:
the finite difference of the horizontal speed s = ‖v_xy‖, low-passed (first order, time constant
τ), along the current direction of travel: a_along = ṡ v̂. The speed, not the velocity vector, is
filtered: a filtered dv/dt lags the turning velocity by the angle r τ, and its projection on v̂
would read the turn as a deceleration of s r² τ (0.9 m/s² at 1 m/s, r = 3 rad/s, τ = 0.1 s);
the speed does not turn. At rest v̂ is the noise's direction, but ṡ is then the noise's as well.

A finite difference of a filtered velocity differentiates what is left of the mocap noise: τ
trades that noise against the lag with which a step of the carrier's acceleration is followed.

Pure: time steps come in as arguments; frames Σ_I NED, only the horizontal part is used (the
carrier drives on a floor).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from bridge.errors import InvalidInputError
from bridge.types import F64


@dataclass(frozen=True)
class AlongTrackParams:
    tau_s: float = 0.03  # [s] low-pass time constant of the speed's derivative

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tau_s) and self.tau_s >= 0.0):
            raise InvalidInputError(f"tau_s must be finite and >= 0, got {self.tau_s!r}")


class AlongTrackAcceleration:
    """``update(v_I, dt) -> a_along_I`` [m/s², Σ_I, horizontal]; ``reset()`` forgets the past
    (the first call after it returns zero: no derivative from one sample)."""

    def __init__(self, params: AlongTrackParams | None = None) -> None:
        self.params = params or AlongTrackParams()
        self.reset()

    def reset(self) -> None:
        self._s_prev = math.nan
        self.a_s = 0.0  # filtered ṡ [m/s²]

    def update(self, v_I: ArrayLike, dt: float) -> F64:
        v = np.asarray(v_I, dtype=float)
        if v.shape != (3,) or not np.isfinite(v).all():
            raise InvalidInputError(f"v_I must be a finite 3-vector, got {v_I!r}")
        if not (math.isfinite(dt) and dt > 0.0):
            raise InvalidInputError(f"dt must be finite and > 0, got {dt!r}")
        vx, vy = float(v[0]), float(v[1])
        s = math.hypot(vx, vy)
        if math.isfinite(self._s_prev):
            k = dt / (self.params.tau_s + dt)  # τ = 0: the raw difference
            self.a_s += k * ((s - self._s_prev) / dt - self.a_s)
        self._s_prev = s
        if s < 1e-9:
            return np.zeros(3)
        return np.array([self.a_s * vx / s, self.a_s * vy / s, 0.0])
