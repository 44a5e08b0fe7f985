"""Attitude autotune excitation (PX4 mc_autotune_attitude_control's role in the SITL FC).

Triggered by ``MAV_CMD_DO_AUTOTUNE_ENABLE`` (212; param1 = 1 start, 0 stop; param2 = axes
bitmask roll 1 / pitch 2 / yaw 4, 0 = ``MC_AT_AXES``) while the vehicle is armed and in the air,
in whatever mode holds it (position hold, offboard). One axis after the other, the FC adds a
known excitation to its rate controller's output — the normalised torque it hands the mixer
(PX4 ``vehicle_torque_setpoint``) — while the attitude and rate loops keep holding the vehicle.
Each FC cycle of an excitation window is streamed as ``DEBUG_FLOAT_ARRAY`` named ``ATUNE``
(:func:`drivers.vehicle.atune.atune_message`): what a rate-loop identification needs, the torque command and the gyro
at the same instant.

Where it differs from PX4: PX4's module injects its signal into the *rate setpoint*
(``autotune_attitude_control_status.rate_sp``) and fits an ARX model onboard; here the signal
is added to the torque command, so its size does not depend on the gains being replaced, and
the model is fitted on the ground (``aerograsp tune``, :mod:`bridge.core.sysid`). PX4 streams
nothing of this over MAVLink: on a real vehicle the same two signals come from the flight log
(``vehicle_torque_setpoint``, ``vehicle_angular_velocity``; see docs/tuning.md).

Parameters: ``MC_AT_EN``, ``MC_AT_AXES``, ``MC_AT_SYSID_TYPE`` (2 log sine sweep as PX4; 3 a
maximum-length PRBS, this FC's addition), ``MC_AT_SYSID_F0/F1/TIME`` (sweep band [Hz] and
seconds per axis, also the PRBS window), ``SIM_AT_AMP_RP`` / ``SIM_AT_AMP_Y`` (amplitude in
normalised torque).
"""

from __future__ import annotations

import enum
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as M

from bridge.core.sysid import log_chirp, prbs
from bridge.types import F64
from drivers.vehicle.atune import AtuneSample

AXIS_BITS = {"roll": 1, "pitch": 2, "yaw": 4}
AXES = ("roll", "pitch", "yaw")
SIG_LOG_SWEEP = 2  # PX4 MC_AT_SYSID_TYPE
SIG_PRBS = 3  # this FC's addition
INIT_S = 1.0  # settle before the first axis [s]
PAUSE_S = 1.0  # between axes [s]


class AutotuneState(enum.IntEnum):
    """The procedure's state (PX4 autotune_attitude_control_status.state names)."""

    IDLE = 0
    INIT = 1
    ROLL = 2
    ROLL_PAUSE = 3
    PITCH = 4
    PITCH_PAUSE = 5
    YAW = 6
    YAW_PAUSE = 7
    COMPLETE = 11
    FAIL = 12


_EXCITE = {0: AutotuneState.ROLL, 1: AutotuneState.PITCH, 2: AutotuneState.YAW}
_PAUSE = {0: AutotuneState.ROLL_PAUSE, 1: AutotuneState.PITCH_PAUSE, 2: AutotuneState.YAW_PAUSE}


class Autotune:
    """The excitation sequencer. ``p`` reads a parameter; ``dt`` [s] is the FC's cycle (the
    signals are laid out on it, so they do not depend on the clock's drift)."""

    def __init__(self, p: Callable[[str], float], dt: float = 0.004) -> None:
        self._p = p
        self.dt = dt
        self.state = AutotuneState.IDLE
        self._axes: list[int] = []
        self._i_axis = 0
        self._k = 0  # cycles in the current state
        self._signal: F64 = np.zeros(0)
        self._seq = 0
        self.exc = np.zeros(3)
        self.commands: dict[int, Callable[[list[float]], int]] = {
            M.MAV_CMD_DO_AUTOTUNE_ENABLE: self._cmd_enable,
        }
        self.flying: Callable[[], bool] = lambda: False
        self.statustext: Callable[[str], None] = lambda _t: None

    @property
    def active(self) -> bool:
        return self.state not in (AutotuneState.IDLE, AutotuneState.COMPLETE, AutotuneState.FAIL)

    @property
    def exciting(self) -> bool:
        return self.state in _EXCITE.values()

    # ---------------------------------------------------------------- command
    def _cmd_enable(self, prm: list[float]) -> int:
        if prm[0] < 0.5:
            if self.active:
                self._finish(AutotuneState.FAIL, "Autotune: stopped")
            return int(M.MAV_RESULT_ACCEPTED)
        if not self._p("MC_AT_EN"):
            self.statustext("Autotune denied: MC_AT_EN is 0")
            return int(M.MAV_RESULT_DENIED)
        if not self.flying():
            self.statustext("Autotune denied: not flying")
            return int(M.MAV_RESULT_TEMPORARILY_REJECTED)
        mask = int(prm[1]) if int(prm[1]) else int(self._p("MC_AT_AXES"))
        axes = [i for i, a in enumerate(AXES) if mask & AXIS_BITS[a]]
        if not axes:
            return int(M.MAV_RESULT_DENIED)
        if self.active:
            return int(M.MAV_RESULT_ACCEPTED)
        self._axes = axes
        self._i_axis = 0
        self._enter(AutotuneState.INIT)
        self.statustext("Autotune: started")
        return int(M.MAV_RESULT_ACCEPTED)

    # ---------------------------------------------------------------- sequencing
    def _enter(self, state: AutotuneState) -> None:
        self.state = state
        self._k = 0

    def _finish(self, state: AutotuneState, text: str) -> None:
        self._enter(state)
        self.exc = np.zeros(3)
        self.statustext(text)

    def signal(self, axis: int) -> F64:
        """The excitation of ``axis`` per FC cycle, from the MC_AT_* / SIM_AT_* parameters."""
        p = self._p
        amp = p("SIM_AT_AMP_Y") if axis == 2 else p("SIM_AT_AMP_RP")
        T = p("MC_AT_SYSID_TIME")
        n = max(1, round(T / self.dt))
        if int(p("MC_AT_SYSID_TYPE")) == SIG_PRBS:
            # bit hold of 2 cycles: flat power up to ≈ 0.44 / (2 dt) = 55 Hz at 250 Hz
            return prbs(9, n, hold=2, amplitude=amp, seed=1 + axis)
        return log_chirp(p("MC_AT_SYSID_F0"), p("MC_AT_SYSID_F1"), n * self.dt, self.dt, amp)

    def update(self) -> F64:
        """One FC cycle: the excitation to add to the normalised torque (3,)."""
        self.exc = np.zeros(3)
        if not self.active:
            return self.exc
        if not self.flying():
            self._finish(AutotuneState.FAIL, "Autotune: aborted (not flying)")
            return self.exc
        self._k += 1
        st = self.state
        if st == AutotuneState.INIT or st in _PAUSE.values():
            wait = INIT_S if st == AutotuneState.INIT else PAUSE_S
            if self._k * self.dt >= wait:
                if st != AutotuneState.INIT:
                    self._i_axis += 1
                if self._i_axis >= len(self._axes):
                    self._finish(AutotuneState.COMPLETE, "Autotune: complete")
                    return self.exc
                axis = self._axes[self._i_axis]
                self._signal = self.signal(axis)
                self._enter(_EXCITE[axis])
                self.statustext(f"Autotune: {AXES[axis]}")
                self._k = 1  # this cycle carries the signal's first sample
                self.exc[axis] = float(self._signal[0])
            return self.exc
        axis = self._axes[self._i_axis]
        i = self._k - 1
        if i >= self._signal.shape[0]:
            self._enter(_PAUSE[axis])
            return self.exc
        self.exc[axis] = float(self._signal[i])
        return self.exc

    def sample(self, t_us: int, u: F64, gyro_B: F64) -> AtuneSample | None:
        """The sample of this cycle (None outside an excitation window)."""
        if not self.exciting:
            return None
        axis = self._axes[self._i_axis]
        s = AtuneSample(
            t_us,
            self._seq,
            (float(u[0]), float(u[1]), float(u[2])),
            (float(gyro_B[0]), float(gyro_B[1]), float(gyro_B[2])),
            axis,
            float(self.exc[axis]),
            int(self.state),
        )
        self._seq = (self._seq + 1) & 0xFFFF
        return s


__all__ = ["AXIS_BITS", "Autotune", "AutotuneState"]
