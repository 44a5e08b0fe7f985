"""Velocity without mocap, for the blind descent: dead reckoning and the touchdown impact.

Pure: the FC's newest samples and the time come in as :class:`BlindSamples`, the state goes in and
out as :class:`BlindState`; no clock is read. All vectors in Σ_I (NED) unless named ``_B`` (FRD).

Each cycle, in order of preference:

1. the FC's own velocity estimate (``LOCAL_POSITION_NED``) while it is younger than
   :data:`FC_VELOCITY_MAX_AGE_S` and finite: it becomes the state;
2. else the accelerometer's specific force f_B integrated from the last velocity (the FC's, or
   at the first cycle the last mocap-backed estimate), explicit Euler at the loop's dt::

       a_I = R_IB f_B + g e₃,   v_I ← v_I + a_I dt

   with g = :data:`bridge.core.params.G0` (f_B ≈ (0, 0, −g) at rest and level, so a_I = 0);
3. else (no IMU or attitude sample younger than :data:`IMU_MAX_AGE_S`, or a non-finite one) no
   velocity this cycle; the state keeps its last value.

Touchdown: landing on the gear at 0.5–1 m/s decelerates the descent hard, so an upward
acceleration a_I,z < −``touchdown_decel_mps2`` latches :attr:`BlindState.impact` (it stays set
until the descent ends and the caller starts from a fresh :class:`BlindState`). The descent's own
thrust is capped at hover (``bridge.app.control_stack``): flying alone never accelerates upward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.core.frames import quat_to_rot
from bridge.core.params import G0
from bridge.errors import InvalidInputError
from bridge.types import F64

#: [s] the FC's velocity (LOCAL_POSITION_NED, 30 Hz in PX4's onboard MAVLink mode) is used while
#: younger than this: a few lost samples, not a stopped stream.
FC_VELOCITY_MAX_AGE_S = 0.2
#: [s] no dead reckoning on an accelerometer sample (HIGHRES_IMU, 50 Hz in PX4's onboard mode)
#: older than this: integrating a stale specific force would only add drift.
IMU_MAX_AGE_S = 0.2

_G_E3_I = np.array([0.0, 0.0, G0])  # gravity in NED [m/s²]


@dataclass(frozen=True)
class BlindDescentParams:
    """``touchdown_decel_mps2`` [m/s²] > 0: upward acceleration that marks the touchdown
    (``failsafe.touchdown_decel_mps2`` in the config, the one source of its default)."""

    touchdown_decel_mps2: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.touchdown_decel_mps2) and self.touchdown_decel_mps2 > 0.0):
            raise InvalidInputError(
                f"touchdown_decel_mps2 must be finite and > 0, got {self.touchdown_decel_mps2!r}"
            )


@dataclass(frozen=True)
class BlindSamples:
    """One cycle's inputs. Times [s] on the NUC clock; NaN or None: the stream never arrived.

    ``v_mocap_I`` [m/s]: the last mocap-backed velocity estimate (the start of the integration);
    ``fc_v_I`` [m/s] the FC's velocity, measured at ``fc_v_t``; ``imu_f_B`` [m/s²] the
    accelerometer's specific force (FRD), measured at ``imu_t``; ``q_IB`` the FC's attitude
    (w, x, y, z), Σ_B → Σ_I; ``dt`` [s] since the last cycle."""

    t: float
    dt: float
    v_mocap_I: F64
    fc_v_I: F64 | None = None
    fc_v_t: float = math.nan
    imu_f_B: F64 | None = None
    imu_t: float = math.nan
    q_IB: F64 | None = None


@dataclass(frozen=True)
class BlindState:
    """``v_I`` [m/s]: the dead-reckoned velocity (None before the first cycle); ``impact``: a
    touchdown was seen. The arrays are shared with the caller: treat them as read-only."""

    v_I: F64 | None = None
    impact: bool = False


def _not_older(t: float, t_sample: float, max_age_s: float) -> bool:
    """A sample measured at ``t_sample`` is at most ``max_age_s`` old at ``t`` [s] (False for
    NaN times)."""
    return t - t_sample <= max_age_s


def specific_force_to_accel_I(f_B: F64, q_IB: F64) -> F64:
    """a_I = R_IB f_B + g e₃ [m/s², NED]: the kinematic acceleration from the accelerometer."""
    a_I: F64 = quat_to_rot(q_IB) @ np.asarray(f_B, dtype=float) + _G_E3_I
    return a_I


def blind_step(
    state: BlindState, x: BlindSamples, p: BlindDescentParams
) -> tuple[BlindState, F64 | None]:
    """One cycle of the blind-descent velocity (module doc) → (new state, velocity [m/s, NED] or
    None when there is none this cycle)."""
    if x.fc_v_I is not None and x.t - x.fc_v_t < FC_VELOCITY_MAX_AGE_S:
        v_fc = np.asarray(x.fc_v_I, dtype=float)
        if np.all(np.isfinite(v_fc)):
            v = v_fc.copy()
            return BlindState(v, state.impact), v
    v0 = state.v_I
    if v0 is None:
        v0 = np.asarray(x.v_mocap_I, dtype=float).copy()
    if x.imu_f_B is None or x.q_IB is None or not _not_older(x.t, x.imu_t, IMU_MAX_AGE_S):
        return BlindState(v0, state.impact), None
    f_B, q = np.asarray(x.imu_f_B, dtype=float), np.asarray(x.q_IB, dtype=float)
    if not (np.all(np.isfinite(f_B)) and np.all(np.isfinite(q))):
        return BlindState(v0, state.impact), None
    a_I = specific_force_to_accel_I(f_B, q)
    impact = state.impact or float(a_I[2]) < -p.touchdown_decel_mps2
    v = v0 + a_I * x.dt
    return BlindState(v, impact), v
