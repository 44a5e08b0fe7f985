"""Attitude and rate control (PX4 mc_att_control + mc_rate_control) built from the MC_*
parameters: ``px4`` = attitude P → rate PID in normalised torque; ``px4-com`` = the paper's
rate PD + ΔM = r_OC × F_d e₃ in N m (eqs. 22–25). Both are :mod:`bridge.core.attitude_control`."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from bridge.core.attitude_control import (
    GeometricAttitudeController,
    GeometricAttitudeParams,
    Px4AttitudeController,
    Px4AttitudeParams,
)
from bridge.core.frames import E3
from bridge.types import F64

PROFILES = ("px4", "px4-com")


def _t3(v: Any) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


class _RateSetpointMixin:
    """Offboard body-rate setpoints bypass the attitude P; yaw-rate feed-forward is added in
    Σ_B as PX4's mc_att_control does (world z seen in the body)."""

    rate_override: F64 | None = None
    yaw_ff: float = 0.0
    _rmax: F64

    def _shape(self, R_IB: F64, w_d: F64) -> F64:
        if self.rate_override is not None:
            w_d = np.clip(self.rate_override, -self._rmax, self._rmax)
        elif self.yaw_ff != 0.0:
            w_d = np.clip(w_d + R_IB.T @ E3 * self.yaw_ff, -self._rmax, self._rmax)
        return np.asarray(w_d, dtype=float)


class Px4Inner(_RateSetpointMixin, Px4AttitudeController):
    """Stock PX4: attitude P → rate PID (normalised torque)."""

    def __init__(self, params: Px4AttitudeParams | None = None) -> None:
        super().__init__(params)
        self._rmax = np.array(self.params.rate_max, dtype=float)

    def rate_setpoint(self, R_IB: F64, R_d: F64) -> F64:
        return self._shape(R_IB, super().rate_setpoint(R_IB, R_d))


class ComInner(_RateSetpointMixin, GeometricAttitudeController):
    """The paper's attitude P → rate PD with the CoM-offset torque ΔM (N m)."""

    def __init__(self, params: GeometricAttitudeParams | None = None) -> None:
        super().__init__(params)
        self._rmax = np.array(self.params.rate_max, dtype=float)

    def rate_setpoint(self, R_IB: F64, R_d: F64) -> F64:
        return self._shape(R_IB, super().rate_setpoint(R_IB, R_d))


Inner = Px4Inner | ComInner


def rate_gains(p: Callable[[str], float]) -> tuple[tuple[float, float, float], ...]:
    """(P, I, D) rate gains (roll, pitch, yaw each) from MC_*RATE_* (normalised-torque units)."""
    return tuple(
        (p(f"MC_ROLLRATE_{k}"), p(f"MC_PITCHRATE_{k}"), p(f"MC_YAWRATE_{k}")) for k in "PID"
    )


def build_inner(
    profile: str, p: Callable[[str], float], torque_scale_B: F64, old: Inner | None = None
) -> Inner:
    """The inner loop for ``profile`` from the MC_* parameters read through ``p``;
    ``torque_scale_B`` [N m] maps PX4's normalised torque to N m. A px4 loop keeps ``old``'s
    rate integrator."""
    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {PROFILES}, got {profile!r}")
    att_p = (p("MC_ROLL_P"), p("MC_PITCH_P"), p("MC_YAW_P"))
    rate_max = tuple(
        math.radians(p(n)) for n in ("MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MC_YAWRATE_MAX")
    )
    kp = np.array([p("MC_ROLLRATE_P"), p("MC_PITCHRATE_P"), p("MC_YAWRATE_P")])
    ki = (p("MC_ROLLRATE_I"), p("MC_PITCHRATE_I"), p("MC_YAWRATE_I"))
    kd = np.array([p("MC_ROLLRATE_D"), p("MC_PITCHRATE_D"), p("MC_YAWRATE_D")])
    ilim = (p("MC_RR_INT_LIM"), p("MC_PR_INT_LIM"), p("MC_YR_INT_LIM"))
    cutoff = max(1.0, p("IMU_DGYRO_CUTOFF"))
    yw = p("MC_YAW_WEIGHT")
    sc = torque_scale_B
    if profile == "px4":
        px = Px4Inner(
            Px4AttitudeParams(
                att_p=att_p,
                yaw_weight=yw,
                rate_max=rate_max,  # type: ignore[arg-type]
                rate_p=_t3(kp),
                rate_i=ki,
                rate_d=_t3(kd),
                int_lim=ilim,
                d_cutoff_hz=cutoff,
                torque_scale_B=_t3(sc),
            )
        )
        if isinstance(old, Px4Inner):
            px.integrator = old.integrator.copy()
        return px
    # The paper's rate PD in N m: the same MC_*RATE_P/D, scaled like PX4's torque.
    return ComInner(
        GeometricAttitudeParams(
            k_R=att_p,
            k_p_omega=_t3(kp * sc),
            k_d_omega=_t3(kd * sc),
            rate_max=rate_max,  # type: ignore[arg-type]
            yaw_weight=yw,
            d_cutoff_hz=cutoff,
            compensation=True,
        )
    )
