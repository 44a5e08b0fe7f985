"""Online hover-thrust estimator (normalised), modelled on PX4's mc_hover_thrust_estimator.

A one-state Kalman filter on the hover thrust T_h ∈ (0, 1) (the normalised collective thrust that
holds the vehicle in hover). Measurement model, with up-positive vertical acceleration:

    a_up = g · T / T_h − g,       a_up = −a_z,I  (Σ_I is NED: a_z > 0 is accelerating DOWN)

where T is the normalised thrust being commanded. The filter is a random walk (process noise
HT_NOISE = 0.0036 /√s), starts with σ = HT_ERR_INIT = 0.1, gates innovations at 3σ (rejected
samples do not move the estimate), and adapts the measurement-noise variance from the accepted
residuals (PX4 does too: vibration and drag vary). It only runs while airborne — on the ground the
thrust does not lift the vehicle and the model is false. Values: docs/parameters.md.

After ``max_consecutive_rejections`` rejected samples in a row (a real change, e.g. a grasped
payload, not an outlier) the state variance is re-opened to HT_ERR_INIT² so the filter can follow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bridge.core.params import G0
from bridge.errors import InvalidInputError


@dataclass(frozen=True)
class HoverThrustParams:
    """The filter's tuning (PX4's defaults). The seed has no default here: the config's
    ``vehicle.hover_thrust`` (PX4 MPC_THR_HOVER, the vehicle's own value) is the one source."""

    hover_thrust_init: float  # normalised seed of T_h: config vehicle.hover_thrust
    ht_noise: float = 0.0036  # HTE_HT_NOISE [1/√s] process noise
    ht_err_init: float = 0.1  # HTE_HT_ERR_INIT, initial σ
    acc_noise_var_init: float = 5.0  # [(m/s²)²] initial measurement variance (PX4 starts at 5)
    acc_noise_var_min: float = 0.01
    acc_noise_var_max: float = 100.0
    noise_adapt_tau_s: float = 2.0  # time constant of the measurement-variance adaptation
    adapt_noise: bool = True
    gate_sigma: float = 3.0  # HTE_ACC_GATE
    hover_thrust_min: float = 0.1
    hover_thrust_max: float = 0.9
    max_consecutive_rejections: int = 50  # ≈ 1 s at 50 Hz
    valid_std: float = 0.03  # σ below which the estimate is reported valid
    g: float = G0


@dataclass(frozen=True, slots=True)
class HoverThrustEstimate:
    hover_thrust: float  # normalised, (0, 1)
    std: float  # 1σ of the estimate
    innovation: float  # [m/s²] last innovation (up-positive)
    test_ratio: float  # innovation² / (gate² · S); > 1 means rejected
    accepted: bool  # the last sample was fused
    valid: bool  # std < valid_std and at least one sample fused
    acc_noise_var: float  # [(m/s²)²] current measurement-variance estimate


class HoverThrustEstimator:
    """``update(acc_z_I, thrust_norm, dt, airborne) -> HoverThrustEstimate``."""

    def __init__(self, params: HoverThrustParams) -> None:
        self.params = params
        self.reset()

    def reset(self, hover_thrust: float | None = None) -> None:
        p = self.params
        x = p.hover_thrust_init if hover_thrust is None else float(hover_thrust)
        if not (math.isfinite(x) and 0.0 < x < 1.0):
            raise InvalidInputError(f"hover_thrust must lie in (0, 1), got {hover_thrust!r}")
        self.x = x
        self.P = p.ht_err_init**2
        self.R = p.acc_noise_var_init
        self.rejections = 0  # consecutive
        self.n_fused = 0
        self._last = HoverThrustEstimate(x, math.sqrt(self.P), 0.0, 0.0, False, False, self.R)

    @property
    def estimate(self) -> HoverThrustEstimate:
        return self._last

    def update(
        self, acc_z_I: float, thrust_norm: float, dt: float, airborne: bool
    ) -> HoverThrustEstimate:
        """One sample: vertical acceleration a_z [m/s², NED, kinematic — not the accelerometer's
        specific force], the normalised thrust T commanded over that sample, ``dt`` [s]."""
        p = self.params
        a_z = float(acc_z_I)
        T = float(thrust_norm)
        dt = float(dt)
        if not (math.isfinite(a_z) and math.isfinite(T) and math.isfinite(dt)):
            raise InvalidInputError(
                f"non-finite input: a_z={acc_z_I!r} T={thrust_norm!r} dt={dt!r}"
            )
        if dt <= 0.0:
            raise InvalidInputError(f"dt must be > 0, got {dt}")
        if not 0.0 <= T <= 1.0:
            raise InvalidInputError(f"thrust_norm must lie in [0, 1], got {T}")
        if not airborne or T <= 0.0:
            self._last = HoverThrustEstimate(
                self.x, math.sqrt(self.P), 0.0, 0.0, False, self._valid(), self.R
            )
            return self._last

        self.P += p.ht_noise**2 * dt  # predict: random walk
        g = p.g
        y = -a_z  # up-positive
        H = -g * T / (self.x * self.x)
        S = H * H * self.P + self.R
        innov = y - (g * T / self.x - g)
        ratio = innov * innov / (p.gate_sigma**2 * S)
        accepted = ratio <= 1.0
        if accepted:
            K = self.P * H / S
            self.x = min(p.hover_thrust_max, max(p.hover_thrust_min, self.x + K * innov))
            self.P = max((1.0 - K * H) * self.P, 1e-10)
            self.rejections = 0
            self.n_fused += 1
            if p.adapt_noise:
                resid = y - (g * T / self.x - g)
                H2 = -g * T / (self.x * self.x)
                a = dt / (p.noise_adapt_tau_s + dt)
                target = resid * resid + H2 * H2 * self.P
                self.R = min(
                    p.acc_noise_var_max, max(p.acc_noise_var_min, (1 - a) * self.R + a * target)
                )
        else:
            self.rejections += 1
            if self.rejections >= p.max_consecutive_rejections:
                self.P = max(self.P, p.ht_err_init**2)  # re-open: the vehicle has changed
                self.R = max(self.R, p.acc_noise_var_init)
                self.rejections = 0
        self._last = HoverThrustEstimate(
            self.x, math.sqrt(self.P), innov, ratio, accepted, self._valid(), self.R
        )
        return self._last

    def _valid(self) -> bool:
        return self.n_fused > 0 and math.sqrt(self.P) < self.params.valid_std
