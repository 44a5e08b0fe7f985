"""PX4-like flight controller behind real MAVLink 2 over UDP (see the package docstring)."""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink2

from bridge.core.attitude_control import (
    GeometricAttitudeController,
    GeometricAttitudeParams,
    Px4AttitudeController,
    Px4AttitudeParams,
    max_torque_B,
)
from bridge.core.frames import E3, euler_zyx, quat_to_rot
from bridge.core.params import G0, HexParams
from bridge.types import FlightMode, LandedState
from drivers.vehicle import px4_modes
from sim.fc.clock import ClockLike, DeviceClock
from sim.fc.control import (
    PosGains,
    PositionController,
    attitude_from_thrust,
)
from sim.fc.estimator import AttitudeFilter, ImuModel, VisionPositionEstimator
from sim.fc.link import Addr, UdpMavlink
from sim.fc.mixer import HexMixer, hover_thrust, thrust_to_command

F64 = NDArray[np.float64]
M = mavlink2

PROFILES = ("px4", "px4-com")

# PX4 "onboard" MAVLink mode default stream rates [Hz] (mavlink_main.cpp, MAVLINK_MODE_ONBOARD).
DEFAULT_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "ATTITUDE_TARGET": 10.0,
    "HIGHRES_IMU": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "BATTERY_STATUS": 0.5,
    "HOME_POSITION": 0.5,
    "TIMESYNC": 10.0,
}

_MSG_IDS: dict[str, int] = {
    "HEARTBEAT": M.MAVLINK_MSG_ID_HEARTBEAT,
    "ATTITUDE": M.MAVLINK_MSG_ID_ATTITUDE,
    "ATTITUDE_QUATERNION": M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "ATTITUDE_TARGET": M.MAVLINK_MSG_ID_ATTITUDE_TARGET,
    "HIGHRES_IMU": M.MAVLINK_MSG_ID_HIGHRES_IMU,
    "LOCAL_POSITION_NED": M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "SYS_STATUS": M.MAVLINK_MSG_ID_SYS_STATUS,
    "EXTENDED_SYS_STATE": M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "BATTERY_STATUS": M.MAVLINK_MSG_ID_BATTERY_STATUS,
    "HOME_POSITION": M.MAVLINK_MSG_ID_HOME_POSITION,
    "TIMESYNC": M.MAVLINK_MSG_ID_TIMESYNC,
    "AUTOPILOT_VERSION": M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
}
_ID_TO_NAME = {v: k for k, v in _MSG_IDS.items()}

_INT = M.MAV_PARAM_TYPE_INT32
_REAL = M.MAV_PARAM_TYPE_REAL32

# PX4 v1.15.0 release (major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE_OFFICIAL).
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255
CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)

# Local-frame origin reported in HOME_POSITION (PX4 SITL's default home; indoors it only
# anchors lat/lon for clients that want them).
ORIGIN_LAT_DEG, ORIGIN_LON_DEG, ORIGIN_ALT_M = 47.397742, 8.545594, 488.0

OFFBOARD_SETPOINT_FRESH_S = 0.5  # PX4 offboard_control_mode timeout for entering OFFBOARD


def _default_params(p: HexParams) -> dict[str, tuple[float, int]]:
    ht = round(hover_thrust(p, p.mass_kg), 3)
    return {
        # Roll/pitch: PX4's current attitude P (4.0; older releases 6.5) and a rate P raised from
        # 0.15 to 0.2 — the airframe tuning this aerial manipulator needs: with the arm unstowed
        # the roll/pitch inertia is ~0.35 kg m² (about 3× the bare hex), and at 6.5 / 0.15 the
        # attitude loop is nearly as fast as the rate loop: the SITL rolled at ~3 Hz.
        "MC_ROLL_P": (4.0, _REAL),
        "MC_PITCH_P": (4.0, _REAL),
        "MC_YAW_P": (2.8, _REAL),
        "MC_YAW_WEIGHT": (0.4, _REAL),
        "MC_ROLLRATE_P": (0.2, _REAL),
        "MC_ROLLRATE_I": (0.2, _REAL),
        "MC_ROLLRATE_D": (0.003, _REAL),
        "MC_RR_INT_LIM": (0.3, _REAL),
        "MC_PITCHRATE_P": (0.2, _REAL),
        "MC_PITCHRATE_I": (0.2, _REAL),
        "MC_PITCHRATE_D": (0.003, _REAL),
        "MC_PR_INT_LIM": (0.3, _REAL),
        # Yaw: PX4's 0.2/0.1 assume a prop with k_m ≈ 0.05 m; the E800's 0.01 m needs the
        # airframe tuning any integrator would apply (5× the gain for the same bandwidth).
        "MC_YAWRATE_P": (1.0, _REAL),
        "MC_YAWRATE_I": (0.5, _REAL),
        "MC_YAWRATE_D": (0.0, _REAL),
        "MC_YR_INT_LIM": (0.3, _REAL),
        "MC_DTERM_CUTOFF": (30.0, _REAL),
        "MC_ROLLRATE_MAX": (220.0, _REAL),
        "MC_PITCHRATE_MAX": (220.0, _REAL),
        "MC_YAWRATE_MAX": (200.0, _REAL),
        "MPC_XY_P": (0.95, _REAL),
        "MPC_Z_P": (1.0, _REAL),
        "MPC_XY_VEL_P_ACC": (1.8, _REAL),
        "MPC_XY_VEL_I_ACC": (0.4, _REAL),
        "MPC_XY_VEL_D_ACC": (0.2, _REAL),
        "MPC_Z_VEL_P_ACC": (4.0, _REAL),
        "MPC_Z_VEL_I_ACC": (2.0, _REAL),
        "MPC_XY_VEL_MAX": (2.0, _REAL),
        "MPC_Z_VEL_MAX_UP": (1.5, _REAL),
        "MPC_Z_VEL_MAX_DN": (1.0, _REAL),
        "MPC_TILTMAX_AIR": (35.0, _REAL),
        "MPC_THR_HOVER": (ht, _REAL),
        "MPC_USE_HTE": (1, _INT),
        "MPC_LAND_SPEED": (0.7, _REAL),
        "MIS_TAKEOFF_ALT": (2.5, _REAL),
        "COM_OF_LOSS_T": (1.0, _REAL),
        "COM_OBL_RC_ACT": (5, _INT),  # 0 Position, 1 Altitude, 2 Manual, 3 RTL, 4 Land, 5 Hold
        "COM_DISARM_LAND": (2.0, _REAL),
        "COM_DISARM_PRFLT": (10.0, _REAL),
        "COM_LOW_BAT_ACT": (3, _INT),  # 0 warn, 2 land, 3 RTL at critical / land at emergency
        "BAT_LOW_THR": (0.15, _REAL),
        "BAT_CRIT_THR": (0.07, _REAL),
        "BAT_EMERGEN_THR": (0.05, _REAL),
        "BAT1_N_CELLS": (p.battery_cells, _INT),
        "BAT1_CAPACITY": (p.battery_capacity_Ah * 1000.0, _REAL),
        "SIM_BAT_DRAIN": (0.0, _REAL),  # >0: PX4 SITL linear drain time [s]; 0: current model
        "SIM_BAT_MIN_PCT": (0.0, _REAL),
        "EKF2_EV_DELAY": (0.0, _REAL),  # [ms]
        "EKF2_EVP_NOISE": (0.1, _REAL),
        "EKF2_EVV_NOISE": (0.1, _REAL),
        "EKF2_NOAID_TOUT": (5000000, _INT),  # [µs]
        "EKF2_EV_CTRL": (15, _INT),
        "EKF2_MAG_TYPE": (5, _INT),  # none
        "EKF2_ACC_NOISE": (0.35, _REAL),
        "EKF2_GYR_NOISE": (0.015, _REAL),
        "THR_MDL_FAC": (p.thrust_model_factor, _REAL),
        "CA_ROTOR_COUNT": (p.n_rotors, _INT),
        "MAV_SYS_ID": (1, _INT),
        "SYS_AUTOSTART": (6001, _INT),  # generic hexa-X
    }


def _f2i_bytewise(v: float) -> int:
    return int(struct.unpack("<i", struct.pack("<f", float(v)))[0])


def _i2f_bytewise(i: int) -> float:
    return float(struct.unpack("<f", struct.pack("<i", int(i)))[0])


@dataclass
class _Setpoint:
    """The last offboard setpoint (FC time of arrival)."""

    t: float = -math.inf
    kind: str = "none"  # "attitude" | "rates" | "position"
    q_IB: F64 | None = None
    rates_B: F64 | None = None
    thrust: float = 0.0
    p_I: F64 | None = None
    v_I: F64 | None = None
    yaw: float = math.nan
    yaw_rate: float = 0.0
    type_mask: int = 0


COM_OFS_TIMEOUT_S = 0.2  # px4-com: a CoM offset older than this is dropped (ΔM → 0)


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


class _Px4Inner(_RateSetpointMixin, Px4AttitudeController):
    def __init__(self, params: Px4AttitudeParams | None = None) -> None:
        super().__init__(params)
        self._rmax = np.array(self.params.rate_max, dtype=float)

    def rate_setpoint(self, R_IB: F64, R_d: F64) -> F64:
        return self._shape(R_IB, super().rate_setpoint(R_IB, R_d))


class _ComInner(_RateSetpointMixin, GeometricAttitudeController):
    def __init__(self, params: GeometricAttitudeParams | None = None) -> None:
        super().__init__(params)
        self._rmax = np.array(self.params.rate_max, dtype=float)

    def rate_setpoint(self, R_IB: F64, R_d: F64) -> F64:
        return self._shape(R_IB, super().rate_setpoint(R_IB, R_d))


class Battery:
    """6S LiPo: coulomb counting, open-circuit voltage linear in charge, internal resistance."""

    def __init__(self, cells: int, capacity_Ah: float, r_int_ohm: float = 0.015) -> None:
        self.cells = cells
        self.capacity_Ah = capacity_Ah
        self.r_int = r_int_ohm
        self.remaining = 1.0
        self.consumed_mAh = 0.0
        self.current_A = 0.0
        self.voltage_V = self.ocv()

    def ocv(self) -> float:
        return self.cells * (3.5 + 0.7 * max(0.0, self.remaining))

    def update(self, t_rotor: F64, dt: float, drain_s: float, min_frac: float) -> None:
        # ≈ 5 A per E800 rotor at hover (7.4 N ≈ 0.36 of max), current ∝ thrust^1.5 (estimate).
        # (plain floats over the six rotors)
        self.current_A = 0.6 + sum(
            23.0 * min(max(x, 0.0), 1.0) ** 1.5 for x in np.asarray(t_rotor, dtype=float).tolist()
        )
        if drain_s > 0:
            self.remaining = max(min_frac, self.remaining - dt / drain_s)
            self.consumed_mAh = (1.0 - self.remaining) * self.capacity_Ah * 1000.0
        else:
            self.consumed_mAh += self.current_A * dt / 3.6
            self.remaining = max(min_frac, 1.0 - self.consumed_mAh / (self.capacity_Ah * 1000.0))
        self.voltage_V = self.ocv() - self.r_int * self.current_A


class FlightController:
    """PX4-like FC: call :meth:`poll_io` and :meth:`step` from the world loop (≥ 250 Hz)."""

    def __init__(
        self,
        profile: str = "px4",
        params: HexParams | None = None,
        mav_port: int = 14580,
        peer: Addr | None = ("127.0.0.1", 14540),
        clock: ClockLike | None = None,
        seed: int = 0,
        *,
        bind_host: str = "127.0.0.1",
        sysid: int = 1,
        compid: int = 1,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
        stream_rates_hz: dict[str, float] | None = None,
        param_overrides: dict[str, float] | None = None,
        g: float = G0,
    ) -> None:
        if profile not in PROFILES:
            raise ValueError(f"profile must be one of {PROFILES}, got {profile!r}")
        self.profile = profile
        self.hex = params or HexParams()
        self.clock: ClockLike = clock or DeviceClock()
        self.g = g
        self.rng = np.random.default_rng(seed)
        self.link = UdpMavlink(
            (bind_host, mav_port),
            peer,
            sysid,
            compid,
            signing_key=signing_key,
            signing_link_id=signing_link_id,
            # MAVLink 2 signing counts 10 µs since 2015-01-01 (PX4 takes it from its RTC).
            signing_timestamp=int((time.time() - 1420070400.0) * 1e5),
        )
        self.port = self.link.local_addr[1]
        self.sysid, self.compid = sysid, compid
        self.uid = int(self.rng.integers(1, 2**62))

        self.params: dict[str, tuple[float, int]] = _default_params(self.hex)
        for k, v in (param_overrides or {}).items():
            if k not in self.params:
                raise KeyError(f"unknown FC parameter {k}")
            self.params[k] = (float(v), self.params[k][1])
        self.mixer = HexMixer(self.hex, self.p("THR_MDL_FAC"))
        # PX4 normalised torque → N m, as PX4's allocator normalises its effectiveness matrix.
        self.torque_scale_B = max_torque_B(self.hex)
        self.pos = PositionController(PosGains())
        self.inner: _Px4Inner | _ComInner = _ComInner()
        self._apply_params()

        # Sensors / estimate
        self.imu = ImuModel(self.rng)
        self.att: AttitudeFilter | None = None
        self.ekf = VisionPositionEstimator(
            acc_noise=self.p("EKF2_ACC_NOISE"),
            ev_delay_s=self.p("EKF2_EV_DELAY") * 1e-3,
            noaid_timeout_s=self.p("EKF2_NOAID_TOUT") * 1e-6,
        )
        self.gyro = np.zeros(3)
        self.accel = np.array([0.0, 0.0, -g])
        self.baro_alt = 0.0
        self.hover_thr = self.p("MPC_THR_HOVER")

        # Vehicle state
        self.armed = False
        self.mode = FlightMode.AUTO_LOITER  # PX4 boots in Hold when no RC
        self.landed = LandedState.ON_GROUND
        self.battery = Battery(int(self.p("BAT1_N_CELLS")), self.p("BAT1_CAPACITY") / 1000.0)
        self.bat_level = 0  # 0 ok, 1 low, 2 critical, 3 emergency
        self.home_I: F64 | None = None
        self.home_yaw = 0.0
        self.sp = _Setpoint()
        self.r_oc_B = np.zeros(3)
        self.t_com_ofs = -math.inf
        self.rc_active = False
        self._rc_request: bool | None = None
        self.hold_sp: F64 | None = None
        self.hold_yaw = 0.0
        self.takeoff_sp: F64 | None = None
        self.rtl_phase = "return"
        self._t_landed_since = -math.inf
        self._t_armed = -math.inf
        self._t_thrust_high = -math.inf
        self._was_in_air = False
        self._descend_no_pos = False

        # Outputs (for telemetry and tests)
        self.q_sp = np.array([1.0, 0.0, 0.0, 0.0])
        self.rate_sp = np.zeros(3)
        self.thrust_cmd = 0.0
        self.M_B = np.zeros(3)
        self.t_rotor = np.zeros(self.hex.n_rotors)
        self.u = np.zeros(self.hex.n_rotors)

        # Time
        self.t_world = 0.0
        self._t_prev: float | None = None
        self.rates_hz = dict(DEFAULT_RATES_HZ)
        if stream_rates_hz:
            self.rates_hz.update(stream_rates_hz)
        self._next_send: dict[str, float] = {k: 0.0 for k in self.rates_hz}
        self.statustexts: list[str] = []
        self.events: list[tuple[float, str]] = []
        # TIMESYNC (PX4 semantics): remote − local offset [ns], from our own requests.
        self.ts_offset_ns: float | None = None
        self.ts_rtt_ns: float | None = None
        self.ts_answered = 0
        self.ev_count = 0
        self.ev_lag_s = 0.0  # age of the last vision sample at arrival (via TIMESYNC) [s]
        self.ev_rejected = 0
        self._listeners: list[Callable[[Any], None]] = []

    # ---------------------------------------------------------------- parameters
    def p(self, name: str) -> float:
        return float(self.params[name][0])

    def set_param(self, name: str, value: float) -> None:
        if name not in self.params:
            raise KeyError(name)
        if not math.isfinite(value):
            raise ValueError(f"{name}: not finite")
        kind = self.params[name][1]
        self.params[name] = (float(round(value)) if kind == _INT else float(value), kind)
        self._apply_params()

    def _apply_params(self) -> None:
        p = self.p
        self._build_inner()
        g = self.pos.g
        g.xy_p, g.z_p = p("MPC_XY_P"), p("MPC_Z_P")
        g.xy_vel_p, g.xy_vel_i, g.xy_vel_d = (
            p("MPC_XY_VEL_P_ACC"),
            p("MPC_XY_VEL_I_ACC"),
            p("MPC_XY_VEL_D_ACC"),
        )
        g.z_vel_p, g.z_vel_i = p("MPC_Z_VEL_P_ACC"), p("MPC_Z_VEL_I_ACC")
        g.xy_vel_max, g.z_vel_max_up, g.z_vel_max_dn = (
            p("MPC_XY_VEL_MAX"),
            p("MPC_Z_VEL_MAX_UP"),
            p("MPC_Z_VEL_MAX_DN"),
        )
        g.tilt_max = math.radians(p("MPC_TILTMAX_AIR"))
        self.mixer.fac = p("THR_MDL_FAC")
        if hasattr(self, "ekf"):
            self.ekf.ev_delay_s = p("EKF2_EV_DELAY") * 1e-3
            self.ekf.noaid_timeout_s = p("EKF2_NOAID_TOUT") * 1e-6
        if not p("MPC_USE_HTE") and hasattr(self, "hover_thr"):
            self.hover_thr = p("MPC_THR_HOVER")

    def _build_inner(self) -> None:
        """(Re)build the inner loop from the MC_* parameters (keeps the rate integrator)."""
        p = self.p
        att_p = (p("MC_ROLL_P"), p("MC_PITCH_P"), p("MC_YAW_P"))
        rate_max = tuple(
            math.radians(p(n)) for n in ("MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MC_YAWRATE_MAX")
        )
        kp = np.array([p("MC_ROLLRATE_P"), p("MC_PITCHRATE_P"), p("MC_YAWRATE_P")])
        ki = (p("MC_ROLLRATE_I"), p("MC_PITCHRATE_I"), p("MC_YAWRATE_I"))
        kd = np.array([p("MC_ROLLRATE_D"), p("MC_PITCHRATE_D"), p("MC_YAWRATE_D")])
        ilim = (p("MC_RR_INT_LIM"), p("MC_PR_INT_LIM"), p("MC_YR_INT_LIM"))
        cutoff = max(1.0, p("MC_DTERM_CUTOFF"))
        yw = p("MC_YAW_WEIGHT")
        sc = self.torque_scale_B
        old = getattr(self, "inner", None)
        if self.profile == "px4":
            px = _Px4Inner(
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
            if isinstance(old, _Px4Inner):
                px.integrator = old.integrator.copy()
            inner: _Px4Inner | _ComInner = px
        else:
            # The paper's rate PD in N m: the same MC_*RATE_P/D, scaled like PX4's torque.
            inner = _ComInner(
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
        self.inner = inner

    @property
    def rate_gains(self) -> tuple[tuple[float, float, float], ...]:
        """(P, I, D) rate gains in use (normalised-torque units)."""
        p = self.p
        return tuple(
            (p(f"MC_ROLLRATE_{k}"), p(f"MC_PITCHRATE_{k}"), p(f"MC_YAWRATE_{k}")) for k in "PID"
        )

    # ---------------------------------------------------------------- time
    def fc_time(self, t_world: float | None = None) -> float:
        """FC time since boot [s]."""
        return self.clock.device_time(self.t_world if t_world is None else t_world)

    def _boot_ms(self) -> int:
        return int(self.fc_time() * 1000.0) & 0xFFFFFFFF

    def _usec(self) -> int:
        return int(self.fc_time() * 1e6)

    # ---------------------------------------------------------------- public API
    def rc_override(self, active: bool = True) -> None:
        """The pilot takes over with the RC mode switch (applied at the next step): leaves
        OFFBOARD to POSCTL, and OFFBOARD requests are refused while it is active."""
        self._rc_request = bool(active)

    def close(self) -> None:
        self.link.close()

    @property
    def mode_name(self) -> str:
        return self.mode.value

    def position_valid(self) -> bool:
        return self.ekf.valid(self.fc_time())

    # ---------------------------------------------------------------- IO
    def poll_io(self, t_world: float | None = None) -> None:
        """Read every waiting datagram, answer it, and send the streams that are due (FC time,
        at the last ``step``'s world time unless ``t_world`` is given). Never blocks."""
        if t_world is not None and t_world > self.t_world:
            self.t_world = t_world
        for msg, addr in self.link.receive():
            try:
                self._handle(msg, addr)
            except (ValueError, KeyError, TypeError, struct.error):
                continue  # malformed fields: drop the message, keep the link
        self._send_streams()

    def _send(self, msg: Any) -> None:
        self.link.send(msg)

    def statustext(self, text: str, severity: int = M.MAV_SEVERITY_WARNING) -> None:
        self.statustexts.append(text)
        self.events.append((self.t_world, text))
        self._send(M.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0))

    def _ack(self, cmd: int, result: int, addr_msg: Any) -> None:
        self._send(
            M.MAVLink_command_ack_message(
                cmd, result, 0, 0, addr_msg.get_srcSystem(), addr_msg.get_srcComponent()
            )
        )

    def _handle(self, msg: Any, addr: Addr) -> None:
        t = msg.get_type()
        fct = self.fc_time()
        if t == "COMMAND_LONG":
            if msg.target_system not in (0, self.sysid):
                return
            self._command(
                msg,
                msg.command,
                [
                    msg.param1,
                    msg.param2,
                    msg.param3,
                    msg.param4,
                    msg.param5,
                    msg.param6,
                    msg.param7,
                ],
            )
        elif t == "COMMAND_INT":
            if msg.target_system not in (0, self.sysid):
                return
            self._command(
                msg,
                msg.command,
                [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z],
            )
        elif t == "SET_ATTITUDE_TARGET":
            if msg.target_system not in (0, self.sysid):
                return
            self._on_attitude_target(msg, fct)
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.target_system not in (0, self.sysid):
                return
            self._on_position_target(msg, fct)
        elif t == "VISION_POSITION_ESTIMATE":
            self._on_vision(fct, msg.usec, np.array([msg.x, msg.y, msg.z]), msg.yaw, None)
        elif t == "ODOMETRY":
            if msg.frame_id not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_FRD):
                self.ev_rejected += 1
                return
            if msg.estimator_type not in (M.MAV_ESTIMATOR_TYPE_VISION, M.MAV_ESTIMATOR_TYPE_VIO):
                self.ev_rejected += 1  # EKF2 does not fuse MOCAP-typed odometry
                return
            q = np.array(msg.q, dtype=float)
            yaw = euler_zyx(quat_to_rot(q))[2] if np.all(np.isfinite(q)) else math.nan
            v = np.array([msg.vx, msg.vy, msg.vz])
            self._on_vision(
                fct,
                msg.time_usec,
                np.array([msg.x, msg.y, msg.z]),
                yaw,
                v if np.all(np.isfinite(v)) else None,
            )
        elif t == "DEBUG_VECT":
            name = msg.name.decode() if isinstance(msg.name, bytes) else str(msg.name)
            if name.rstrip("\x00") == "COM_OFS":
                r = np.array([msg.x, msg.y, msg.z], dtype=float)
                if np.all(np.isfinite(r)) and float(np.linalg.norm(r)) < 1.0:
                    self.r_oc_B = r
                    self.t_com_ofs = fct
        elif t == "PING":
            # MAVLink ping protocol: answer requests (target 0) addressed back to the sender.
            if msg.target_system == 0 and msg.target_component == 0:
                self._send(
                    M.MAVLink_ping_message(
                        self._usec(), msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                    )
                )
        elif t == "TIMESYNC":
            self._on_timesync(msg)
        elif t in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            self._on_param(msg)
        for cb in self._listeners:
            cb(msg)

    def _on_timesync(self, msg: Any) -> None:
        now_ns = int(self.fc_time() * 1e9)
        if msg.tc1 == 0:
            self._send(M.MAVLink_timesync_message(now_ns, msg.ts1))
            self.ts_answered += 1
        elif msg.ts1 > 0:
            # Answer to our request: ts1 is our send time, tc1 the peer's clock.
            rtt = now_ns - msg.ts1
            if 0 <= rtt < 1e9:
                off = msg.tc1 - (msg.ts1 + now_ns) / 2.0
                if self.ts_offset_ns is None or abs(off - self.ts_offset_ns) > 1e8:
                    self.ts_offset_ns = off
                else:
                    self.ts_offset_ns += 0.1 * (off - self.ts_offset_ns)
                self.ts_rtt_ns = float(rtt)

    def _on_vision(self, fct: float, usec: int, p: F64, yaw: float, v: F64 | None) -> None:
        if not np.all(np.isfinite(p)):
            self.ev_rejected += 1
            return
        # Measurement time on the FC clock: PX4 maps the companion's stamp through TIMESYNC
        # when it has converged, else uses the arrival time.
        t_meas = fct
        if self.ts_offset_ns is not None and usec > 0:
            cand = usec * 1e-6 - self.ts_offset_ns * 1e-9
            if fct - 0.5 < cand <= fct + 1e-3:
                t_meas = cand
        self.ev_count += 1
        sigma = max(0.01, self.p("EKF2_EVP_NOISE"))
        # Fuse as of t_meas: the estimator looks its state up EKF2_EV_DELAY earlier still.
        lag = fct - t_meas
        self.ev_lag_s = lag
        self.ekf.ev_delay_s = self.p("EKF2_EV_DELAY") * 1e-3 + lag
        self.ekf.fuse_position(fct, p, sigma, v, self.p("EKF2_EVV_NOISE"))
        if self.att is not None and math.isfinite(yaw):
            if self.ev_count == 1:
                self.att.reset_yaw(yaw)
            else:
                self.att.correct_yaw(yaw, 0.05)

    # ---------------------------------------------------------------- setpoints
    def _on_attitude_target(self, msg: Any, fct: float) -> None:
        tm = int(msg.type_mask)
        ign_att = bool(tm & 128)
        ign_thr = bool(tm & 64)
        sp = _Setpoint(t=fct, type_mask=tm, thrust=self.sp.thrust)
        if not ign_thr:
            thr = float(msg.thrust)
            if not math.isfinite(thr):
                return
            sp.thrust = min(max(thr, 0.0), 1.0)
        rates = np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate], float)
        rates = np.where([tm & 1, tm & 2, tm & 4], 0.0, rates)
        if not np.all(np.isfinite(rates)):
            return
        if not ign_att:
            q = np.array(msg.q, dtype=float)
            n = float(np.linalg.norm(q))
            if not np.all(np.isfinite(q)) or n < 0.5:
                return
            sp.kind = "attitude"
            sp.q_IB = q / n
            sp.yaw_rate = 0.0 if tm & 4 else float(rates[2])
        elif (tm & 7) != 7:
            sp.kind = "rates"
            sp.rates_B = rates
        else:
            sp.kind = "thrust"
        self.sp = sp

    def _on_position_target(self, msg: Any, fct: float) -> None:
        if msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED:
            return
        tm = int(msg.type_mask)
        p = None if (tm & 7) == 7 else np.array([msg.x, msg.y, msg.z], float)
        v = None if (tm & 56) == 56 else np.array([msg.vx, msg.vy, msg.vz], float)
        if (p is not None and not np.all(np.isfinite(p))) or (
            v is not None and not np.all(np.isfinite(v))
        ):
            return
        if p is None and v is None:
            return
        sp = _Setpoint(t=fct, kind="position", p_I=p, v_I=v, type_mask=tm)
        sp.yaw = math.nan if tm & 1024 else float(msg.yaw)
        sp.yaw_rate = 0.0 if tm & 2048 else float(msg.yaw_rate)
        self.sp = sp

    def _setpoint_fresh(self, window: float) -> bool:
        return self.fc_time() - self.sp.t <= window and self.sp.kind != "none"

    # ---------------------------------------------------------------- commands
    def _command(self, msg: Any, cmd: int, prm: list[float]) -> None:
        A = M
        R_OK, R_TMP, R_DEN, R_UNS = (
            A.MAV_RESULT_ACCEPTED,
            A.MAV_RESULT_TEMPORARILY_REJECTED,
            A.MAV_RESULT_DENIED,
            A.MAV_RESULT_UNSUPPORTED,
        )
        if cmd == A.MAV_CMD_COMPONENT_ARM_DISARM:
            force = abs(prm[1] - 21196.0) < 0.5
            if prm[0] >= 0.5:
                self._ack(cmd, self._arm(force), msg)
            else:
                on_ground = self.landed == LandedState.ON_GROUND
                if on_ground or force:
                    self._disarm("commanded")
                    self._ack(cmd, R_OK, msg)
                else:
                    self.statustext("Disarming denied: not landed")
                    self._ack(cmd, R_DEN, msg)
        elif cmd == A.MAV_CMD_DO_SET_MODE:
            if not (int(prm[0]) & px4_modes.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                self._ack(cmd, R_UNS, msg)
                return
            mode = px4_modes.decode_set_mode(prm[1], prm[2])
            self._ack(cmd, R_OK if self._set_mode(mode, "commanded") else R_TMP, msg)
        elif cmd == A.MAV_CMD_NAV_TAKEOFF:
            if not self.armed or not self.position_valid():
                self.statustext(
                    "Takeoff denied: " + ("disarmed" if not self.armed else "no position")
                )
                self._ack(cmd, R_DEN, msg)
                return
            self._ack(
                cmd, R_OK if self._set_mode(FlightMode.AUTO_TAKEOFF, "commanded") else R_TMP, msg
            )
        elif cmd == A.MAV_CMD_NAV_LAND:
            self._ack(
                cmd, R_OK if self._set_mode(FlightMode.AUTO_LAND, "commanded") else R_TMP, msg
            )
        elif cmd == A.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._ack(cmd, R_OK if self._set_mode(FlightMode.AUTO_RTL, "commanded") else R_TMP, msg)
        elif cmd == A.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = _ID_TO_NAME.get(int(prm[0]))
            if name is None or name == "AUTOPILOT_VERSION":
                self._ack(cmd, R_DEN, msg)
                return
            us = prm[1]
            if us < -0.5:
                self.rates_hz[name] = 0.0
            elif us < 0.5:
                self.rates_hz[name] = DEFAULT_RATES_HZ.get(name, 0.0)
            else:
                self.rates_hz[name] = 1e6 / us
            self._next_send[name] = 0.0
            self._ack(cmd, R_OK, msg)
        elif cmd == A.MAV_CMD_REQUEST_MESSAGE:
            name = _ID_TO_NAME.get(int(prm[0]))
            if name is None:
                self._ack(cmd, R_DEN, msg)
                return
            self._ack(cmd, R_OK, msg)
            self._emit(name)
        elif cmd == A.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(cmd, R_OK, msg)
            self._emit("AUTOPILOT_VERSION")
        else:
            self._ack(cmd, R_UNS, msg)

    def _arm(self, force: bool) -> int:
        if self.armed:
            return int(M.MAV_RESULT_ACCEPTED)
        if not force:
            if self.landed != LandedState.ON_GROUND:
                self.statustext("Arming denied: not landed")
                return int(M.MAV_RESULT_DENIED)
            if self.bat_level >= 2:
                self.statustext("Arming denied: battery critical")
                return int(M.MAV_RESULT_DENIED)
            needs_pos = self.mode in (
                FlightMode.POSCTL,
                FlightMode.AUTO_LOITER,
                FlightMode.AUTO_TAKEOFF,
                FlightMode.AUTO_RTL,
            )
            if needs_pos and not self.position_valid():
                self.statustext("Arming denied: no position estimate")
                return int(M.MAV_RESULT_DENIED)
        self.armed = True
        self._t_armed = self.t_world
        self._t_landed_since = self.t_world
        self._was_in_air = False
        self.inner.reset()
        self.pos.reset()
        if self.position_valid():
            self.home_I = self.ekf.p.copy()
            self.home_yaw = self._yaw()
            self._emit("HOME_POSITION")
        self.statustext("Armed by external command", M.MAV_SEVERITY_INFO)
        return int(M.MAV_RESULT_ACCEPTED)

    def _disarm(self, why: str) -> None:
        if self.armed:
            self.armed = False
            self.statustext(f"Disarmed ({why})", M.MAV_SEVERITY_INFO)

    def _yaw(self) -> float:
        return 0.0 if self.att is None else euler_zyx(self.att.R)[2]

    def _set_mode(self, mode: FlightMode, why: str) -> bool:
        """Mode transition with PX4's checks; returns False (and says why) when refused."""
        if mode == FlightMode.UNKNOWN:
            return False
        pos_ok = self.position_valid()
        if mode == FlightMode.OFFBOARD:
            if self.rc_active:
                self.statustext("Offboard denied: RC override active")
                return False
            if not self._setpoint_fresh(OFFBOARD_SETPOINT_FRESH_S):
                self.statustext("Switching to Offboard is currently not available")
                return False
            if self.sp.kind == "position" and not pos_ok:
                self.statustext("Offboard denied: no position estimate")
                return False
        elif mode in (
            FlightMode.POSCTL,
            FlightMode.AUTO_LOITER,
            FlightMode.AUTO_TAKEOFF,
            FlightMode.AUTO_RTL,
        ):
            if not pos_ok:
                self.statustext(f"Switching to {mode.value} denied: no position")
                return False
        elif mode in (FlightMode.MANUAL, FlightMode.STABILIZED, FlightMode.ALTCTL, FlightMode.ACRO):
            if not self.rc_active:
                self.statustext(f"Switching to {mode.value} denied: no RC")
                return False
        elif mode == FlightMode.AUTO_MISSION:
            self.statustext("Mission denied: no mission")
            return False
        prev = self.mode
        self.mode = mode
        self._descend_no_pos = False
        self._enter_mode(prev)
        if prev != mode:
            self.events.append((self.t_world, f"mode {prev.value} -> {mode.value} ({why})"))
        return True

    def _enter_mode(self, prev: FlightMode) -> None:
        p = self.ekf.p.copy() if self.ekf.valid(self.fc_time()) else np.full(3, math.nan)
        if self.mode in (FlightMode.AUTO_LOITER, FlightMode.POSCTL):
            self.hold_sp = p
            self.hold_yaw = self._yaw()
        elif self.mode == FlightMode.AUTO_TAKEOFF:
            home_z = self.home_I[2] if self.home_I is not None else p[2]
            self.takeoff_sp = np.array([p[0], p[1], home_z - self.p("MIS_TAKEOFF_ALT")])
            self.hold_yaw = self._yaw()
        elif self.mode == FlightMode.AUTO_LAND:
            self.hold_sp = p
            self.hold_yaw = self._yaw()
        elif self.mode == FlightMode.AUTO_RTL:
            self.rtl_phase = "return"
            self.hold_yaw = self._yaw()
        if prev != FlightMode.OFFBOARD and self.mode == FlightMode.OFFBOARD:
            self.pos.reset()

    def _failsafe(self, mode: FlightMode, text: str) -> None:
        self.statustext(text, M.MAV_SEVERITY_CRITICAL)
        if not self._set_mode(mode, "failsafe"):
            # Without position, PX4 degrades to Land (descend) on attitude + thrust only.
            self.mode = FlightMode.AUTO_LAND
            self._descend_no_pos = True
            self.events.append((self.t_world, "descend (no position)"))

    # ---------------------------------------------------------------- parameters protocol
    def _param_msg(self, name: str) -> Any:
        names = list(self.params)
        v, kind = self.params[name]
        wire = _i2f_bytewise(int(v)) if kind == _INT else float(v)
        return M.MAVLink_param_value_message(
            name.encode(), wire, kind, len(names), names.index(name)
        )

    def _on_param(self, msg: Any) -> None:
        t = msg.get_type()
        if msg.target_system not in (0, self.sysid):
            return
        if t == "PARAM_REQUEST_LIST":
            for name in self.params:
                self._send(self._param_msg(name))
            return
        pid = msg.param_id.decode() if isinstance(msg.param_id, bytes) else str(msg.param_id)
        pid = pid.rstrip("\x00")
        if t == "PARAM_REQUEST_READ":
            names = list(self.params)
            if msg.param_index >= 0:
                if msg.param_index < len(names):
                    self._send(self._param_msg(names[msg.param_index]))
            elif pid in self.params:
                self._send(self._param_msg(pid))
            return
        # PARAM_SET
        if pid not in self.params:
            return  # PX4 ignores unknown names (the client times out)
        kind = self.params[pid][1]
        if kind == _INT:
            # PX4 encodes integers bytewise; a REAL32-typed set is taken as a value.
            value = (
                float(_f2i_bytewise(msg.param_value))
                if msg.param_type == _INT
                else float(round(msg.param_value))
            )
        else:
            value = float(msg.param_value)
        if math.isfinite(value):
            self.set_param(pid, value)
        self._send(self._param_msg(pid))

    # ---------------------------------------------------------------- streams
    def _send_streams(self) -> None:
        t = self.fc_time()
        for name, hz in self.rates_hz.items():
            if hz <= 0:
                continue
            nxt = self._next_send.get(name, 0.0)
            if t >= nxt:
                self._emit(name)
                per = 1.0 / hz
                self._next_send[name] = nxt + per if t - nxt < per else t + per

    def _emit(self, name: str) -> None:
        fn = getattr(self, "_msg_" + name.lower(), None)
        if fn is None:
            return
        m = fn()
        if m is not None:
            self._send(m)

    def _msg_heartbeat(self) -> Any:
        base = px4_modes.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= px4_modes.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode in (FlightMode.POSCTL, FlightMode.OFFBOARD) or self.mode.value.startswith(
            "auto"
        ):
            base |= M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.mode.value.startswith("auto"):
            base |= M.MAV_MODE_FLAG_AUTO_ENABLED
        state = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        if self.bat_level >= 2 and self.armed:
            state = M.MAV_STATE_CRITICAL
        return M.MAVLink_heartbeat_message(
            M.MAV_TYPE_HEXAROTOR,
            M.MAV_AUTOPILOT_PX4,
            base,
            px4_modes.custom_mode(self.mode),
            state,
            3,
        )

    def _q_est(self) -> F64:
        return self.att.q_IB if self.att is not None else np.array([1.0, 0.0, 0.0, 0.0])

    def _msg_attitude(self) -> Any:
        if self.att is None:
            return None
        phi, th, psi = euler_zyx(self.att.R)
        w = self.gyro
        return M.MAVLink_attitude_message(self._boot_ms(), phi, th, psi, w[0], w[1], w[2])

    def _msg_attitude_quaternion(self) -> Any:
        if self.att is None:
            return None
        q = self._q_est()
        w = self.gyro
        return M.MAVLink_attitude_quaternion_message(
            self._boot_ms(), q[0], q[1], q[2], q[3], w[0], w[1], w[2], [0.0, 0.0, 0.0, 0.0]
        )

    def _msg_attitude_target(self) -> Any:
        q = self.q_sp
        r = self.rate_sp
        return M.MAVLink_attitude_target_message(
            self._boot_ms(), 0, [float(c) for c in q], r[0], r[1], r[2], self.thrust_cmd
        )

    def _msg_highres_imu(self) -> Any:
        a, w = self.accel, self.gyro
        R = self.att.R if self.att is not None else np.eye(3)
        mag = R.T @ np.array([0.21, 0.01, 0.43])  # Earth field [gauss] (Zürich-like), body
        p_hpa = 1013.25 * (1.0 - 2.25577e-5 * (ORIGIN_ALT_M + self.baro_alt)) ** 5.25588
        return M.MAVLink_highres_imu_message(
            self._usec(),
            a[0],
            a[1],
            a[2],
            w[0],
            w[1],
            w[2],
            mag[0],
            mag[1],
            mag[2],
            p_hpa,
            0.0,
            ORIGIN_ALT_M + self.baro_alt,
            35.0,
            0x1FFF,
            0,
        )

    def _msg_local_position_ned(self) -> Any:
        if not self.position_valid():
            return None  # EKF2 publishes no valid local position: PX4 stops the stream
        p, v = self.ekf.p, self.ekf.v
        return M.MAVLink_local_position_ned_message(
            self._boot_ms(), p[0], p[1], p[2], v[0], v[1], v[2]
        )

    def _sensor_bits(self) -> tuple[int, int, int]:
        S = M
        present = (
            S.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | S.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            | S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | S.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | S.MAV_SYS_STATUS_SENSOR_BATTERY
        )
        health = present
        if not self.position_valid() or self.ekf.dead_reckoning(self.fc_time()):
            health &= ~S.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        if self.bat_level >= 2:
            health &= ~S.MAV_SYS_STATUS_SENSOR_BATTERY
        return present, present, health

    def _msg_sys_status(self) -> Any:
        pr, en, he = self._sensor_bits()
        b = self.battery
        return M.MAVLink_sys_status_message(
            pr,
            en,
            he,
            300,
            int(b.voltage_V * 1000),
            int(b.current_A * 100),
            round(b.remaining * 100),
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def _msg_extended_sys_state(self) -> Any:
        return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, self.landed.value)

    def _msg_battery_status(self) -> Any:
        b = self.battery
        cell_mv = int(b.voltage_V / b.cells * 1000)
        volts = [cell_mv] * b.cells + [65535] * (10 - b.cells)
        charge = [
            M.MAV_BATTERY_CHARGE_STATE_OK,
            M.MAV_BATTERY_CHARGE_STATE_LOW,
            M.MAV_BATTERY_CHARGE_STATE_CRITICAL,
            M.MAV_BATTERY_CHARGE_STATE_EMERGENCY,
        ][self.bat_level]
        t_rem = int(b.remaining * b.capacity_Ah * 3600 / max(b.current_A, 0.1))
        return M.MAVLink_battery_status_message(
            0,
            M.MAV_BATTERY_FUNCTION_ALL,
            M.MAV_BATTERY_TYPE_LIPO,
            2500,
            volts,
            int(b.current_A * 100),
            int(b.consumed_mAh),
            -1,
            round(b.remaining * 100),
            t_rem,
            charge,
            [0, 0, 0, 0],
            0,
            0,
        )

    def _msg_home_position(self) -> Any:
        if self.home_I is None:
            return None
        h = self.home_I
        lat = ORIGIN_LAT_DEG + math.degrees(h[0] / 6378137.0)
        lon = ORIGIN_LON_DEG + math.degrees(
            h[1] / (6378137.0 * math.cos(math.radians(ORIGIN_LAT_DEG)))
        )
        return M.MAVLink_home_position_message(
            int(lat * 1e7),
            int(lon * 1e7),
            int((ORIGIN_ALT_M - h[2]) * 1000),
            h[0],
            h[1],
            h[2],
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            self._usec(),
        )

    def _msg_timesync(self) -> Any:
        # Our own request (PX4 sends them on every link): tc1 = 0, ts1 = now.
        return M.MAVLink_timesync_message(0, int(self.fc_time() * 1e9))

    def _msg_autopilot_version(self) -> Any:
        return M.MAVLink_autopilot_version_message(
            CAPABILITIES,
            FLIGHT_SW_VERSION,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0x26AC,
            0x0032,
            self.uid,
            [0] * 18,
        )

    # ---------------------------------------------------------------- control step
    def step(self, t_world: float, truth: Any) -> F64:
        """One FC cycle at world time ``t_world`` [s] given the world's truth (attributes
        ``omega_B`` [rad/s], ``acc_B`` [m/s², specific force], ``q_IB`` (w, x, y, z), ``p_I``
        [m] NED). Only the barometer reads ``p_I``; ``q_IB`` aligns the attitude filter at boot
        and stands in for the vision-aided tilt observation (never the yaw, never position).
        Returns motor commands u (6,) in [0, 1]."""
        dt = 0.004 if self._t_prev is None else t_world - self._t_prev
        if dt <= 0:
            return self.u
        dt = min(dt, 0.05)
        self._t_prev = t_world
        self.t_world = t_world
        fct = self.fc_time()

        omega = np.asarray(truth.omega_B, dtype=float)
        acc = np.asarray(truth.acc_B, dtype=float)
        self.gyro, self.accel = self.imu.sample(omega, acc, dt)
        self.baro_alt = -float(np.asarray(truth.p_I)[2]) + float(self.rng.normal(0.0, 0.05))
        if self.att is None:
            self.att = AttitudeFilter(np.asarray(truth.q_IB, dtype=float))
            self.att.gyro_bias = self.imu.gyro_bias.copy()  # gyro calibration at boot
        # Tilt reference: what the vision-aided EKF2 would converge to (see AttitudeFilter).
        # (= R_IBᵀ (−e3), the last row of R_IB negated, from the quaternion directly)
        qw, qx, qy, qz = (float(c) for c in truth.q_IB)
        n2 = qw * qw + qx * qx + qy * qy + qz * qz
        up_ref = np.array(
            [
                -2.0 * (qx * qz - qw * qy) / n2,
                -2.0 * (qy * qz + qw * qx) / n2,
                -(1.0 - 2.0 * (qx * qx + qy * qy) / n2),
            ]
        )
        self.att.update(self.gyro, self.accel, dt, self.g, up_ref_B=up_ref)
        a_I = self.att.R @ self.accel + self.g * E3
        self.ekf.predict(fct, a_I, dt)

        self._rc_and_failsafes(fct)
        self._control(fct, dt)
        self._land_detector(dt)
        self.battery.update(
            self.t_rotor, dt, self.p("SIM_BAT_DRAIN"), self.p("SIM_BAT_MIN_PCT") / 100.0
        )
        return self.u

    def _rc_and_failsafes(self, fct: float) -> None:
        if self._rc_request is not None:
            active, self._rc_request = self._rc_request, None
            if active and not self.rc_active:
                self.rc_active = True
                if self.mode == FlightMode.OFFBOARD:
                    self.statustext("RC override: leaving Offboard", M.MAV_SEVERITY_WARNING)
                    if not self._set_mode(FlightMode.POSCTL, "rc"):
                        self._failsafe(FlightMode.AUTO_LAND, "RC override without position")
                self.events.append((self.t_world, "rc override on"))
            elif not active:
                self.rc_active = False
                self.events.append((self.t_world, "rc override off"))
        # Offboard loss (COM_OF_LOSS_T) → COM_OBL_RC_ACT.
        if self.mode == FlightMode.OFFBOARD and not self._setpoint_fresh(self.p("COM_OF_LOSS_T")):
            act = int(self.p("COM_OBL_RC_ACT"))
            target = {
                0: FlightMode.POSCTL if self.rc_active else FlightMode.AUTO_LOITER,
                1: FlightMode.AUTO_LOITER,
                2: FlightMode.AUTO_LOITER,
                3: FlightMode.AUTO_RTL,
                4: FlightMode.AUTO_LAND,
                5: FlightMode.AUTO_LOITER,
            }.get(act, FlightMode.AUTO_LOITER)
            if not self.armed or self.landed == LandedState.ON_GROUND:
                target = FlightMode.AUTO_LOITER
            self._failsafe(target, "Failsafe activated: no offboard")
        # Battery levels.
        rem = self.battery.remaining
        lvl = 0
        if rem < self.p("BAT_EMERGEN_THR"):
            lvl = 3
        elif rem < self.p("BAT_CRIT_THR"):
            lvl = 2
        elif rem < self.p("BAT_LOW_THR"):
            lvl = 1
        if lvl > self.bat_level:
            self.bat_level = lvl
            act = int(self.p("COM_LOW_BAT_ACT"))
            texts = {
                1: "Low battery level",
                2: "Critical battery level",
                3: "Emergency battery level",
            }
            flying = self.armed and self.landed != LandedState.ON_GROUND
            if lvl == 1 or act == 0 or not flying:
                self.statustext(texts[lvl] + ", land soon", M.MAV_SEVERITY_WARNING)
            elif lvl == 2:
                tgt = FlightMode.AUTO_RTL if act == 3 else FlightMode.AUTO_LAND
                self._failsafe(tgt, texts[lvl] + f": failsafe {tgt.value}")
            else:
                self._failsafe(FlightMode.AUTO_LAND, texts[lvl] + ": landing")
        # Position lost in a mode that needs it → descend.
        needs_pos = self.mode in (
            FlightMode.POSCTL,
            FlightMode.AUTO_LOITER,
            FlightMode.AUTO_TAKEOFF,
            FlightMode.AUTO_RTL,
        )
        needs_pos |= self.mode == FlightMode.OFFBOARD and self.sp.kind == "position"
        if self.armed and needs_pos and not self.ekf.valid(fct):
            self._failsafe(FlightMode.AUTO_LAND, "Failsafe: no local position, descending")
            self._descend_no_pos = True
        if self.mode == FlightMode.AUTO_LAND and not self.ekf.valid(fct):
            self._descend_no_pos = True

    def _control(self, fct: float, dt: float) -> None:
        assert self.att is not None
        q = self.att.q_IB
        valid = self.ekf.valid(fct)
        p_est, v_est = self.ekf.p, self.ekf.v
        yaw_ff = 0.0
        rate_direct: F64 | None = None
        ht = self.hover_thr
        mode = self.mode
        if not self.armed:
            self.u = np.zeros(self.hex.n_rotors)
            self.t_rotor = np.zeros(self.hex.n_rotors)
            self.thrust_cmd = 0.0
            self.inner.reset()
            self.pos.reset()
            return
        if mode == FlightMode.OFFBOARD:
            sp = self.sp
            if sp.kind == "attitude" and sp.q_IB is not None:
                q_sp, thr = sp.q_IB, sp.thrust
                yaw_ff = sp.yaw_rate
            elif sp.kind == "rates" and sp.rates_B is not None:
                q_sp, thr = q, sp.thrust
                rate_direct = sp.rates_B
            elif sp.kind == "position" and valid:
                yaw = sp.yaw if math.isfinite(sp.yaw) else self.hold_yaw
                v_ff = sp.v_I if sp.v_I is not None else np.zeros(3)
                q_sp, thr = self.pos.update(p_est, v_est, sp.p_I, v_ff, yaw, ht, dt, self.g)
                yaw_ff = sp.yaw_rate
            else:
                q_sp, thr = attitude_from_thrust(np.array([0.0, 0.0, -ht]), self._yaw())
        elif mode == FlightMode.AUTO_LAND or self._descend_no_pos:
            if valid and not self._descend_no_pos:
                hs = self.hold_sp if self.hold_sp is not None else p_est
                p_sp = np.array([hs[0], hs[1], math.nan])
                q_sp, thr = self.pos.update(
                    p_est,
                    v_est,
                    p_sp,
                    np.array([0.0, 0.0, self.p("MPC_LAND_SPEED")]),
                    self.hold_yaw,
                    ht,
                    dt,
                    self.g,
                )
            else:
                # Descend: level, slightly less than hover thrust.
                q_sp, thr = attitude_from_thrust(np.array([0.0, 0.0, -0.85 * ht]), self.hold_yaw)
        elif mode == FlightMode.AUTO_TAKEOFF and valid and self.takeoff_sp is not None:
            q_sp, thr = self.pos.update(
                p_est, v_est, self.takeoff_sp, np.zeros(3), self.hold_yaw, ht, dt, self.g
            )
            if abs(p_est[2] - self.takeoff_sp[2]) < 0.15:
                self.statustext("Takeoff done, holding", M.MAV_SEVERITY_INFO)
                self._set_mode(FlightMode.AUTO_LOITER, "takeoff complete")
                self.hold_sp = self.takeoff_sp.copy()
        elif mode == FlightMode.AUTO_RTL and valid:
            home = self.home_I if self.home_I is not None else p_est
            if self.rtl_phase == "return":
                p_sp = np.array(
                    [
                        home[0],
                        home[1],
                        p_est[2] if self.landed != LandedState.ON_GROUND else home[2],
                    ]
                )
                q_sp, thr = self.pos.update(
                    p_est, v_est, p_sp, np.zeros(3), self.hold_yaw, ht, dt, self.g
                )
                # Descend once over home and (nearly) stopped, as PX4's RTL does.
                near = float(np.hypot(*(p_est[:2] - home[:2]))) < 0.2
                if near and float(np.linalg.norm(v_est[:2])) < 0.2:
                    self.rtl_phase = "land"
            else:
                p_sp = np.array([home[0], home[1], math.nan])
                q_sp, thr = self.pos.update(
                    p_est,
                    v_est,
                    p_sp,
                    np.array([0.0, 0.0, self.p("MPC_LAND_SPEED")]),
                    self.hold_yaw,
                    ht,
                    dt,
                    self.g,
                )
        elif valid and self.hold_sp is not None and np.all(np.isfinite(self.hold_sp)):
            # AUTO.LOITER / POSCTL with centred sticks.
            if self.landed == LandedState.ON_GROUND and self.thrust_cmd < 0.5 * ht:
                # Armed on the ground in hold: idle (PX4 spools up only on takeoff).
                q_sp, thr = attitude_from_thrust(np.array([0.0, 0.0, -1e-3]), self.hold_yaw)
                thr = 0.0
                self.hold_sp = p_est.copy()
            else:
                q_sp, thr = self.pos.update(
                    p_est, v_est, self.hold_sp, np.zeros(3), self.hold_yaw, ht, dt, self.g
                )
        else:
            if valid and self.hold_sp is not None:
                self.hold_sp = p_est.copy()
            q_sp, thr = attitude_from_thrust(np.array([0.0, 0.0, -0.85 * ht]), self.hold_yaw)
            if self.landed == LandedState.ON_GROUND:
                thr = 0.0

        self.q_sp = q_sp
        self.thrust_cmd = float(thr)
        F_d = self.thrust_cmd * self.hex.n_rotors * self.hex.max_thrust_per_rotor_N
        if self.landed == LandedState.ON_GROUND:
            self.inner.reset()  # PX4 resets the rate integrator while landed
        self.inner.rate_override = rate_direct
        self.inner.yaw_ff = yaw_ff
        R = self.att.R
        if self.profile == "px4-com" and fct - self.t_com_ofs < COM_OFS_TIMEOUT_S:
            r_oc = self.r_oc_B
        else:
            r_oc = np.zeros(3)  # px4 ignores it; px4-com drops a stale offset
        M_B = self.inner.update(R, quat_to_rot(q_sp), self.gyro, dt, r_oc, F_d)
        self.rate_sp = self.inner.omega_d_B
        self.M_B = M_B
        self.t_rotor = self.mixer.allocation(M_B, F_d)
        self.u = thrust_to_command(self.t_rotor, self.mixer.fac)
        self._hover_thrust_update(dt)

    def _hover_thrust_update(self, dt: float) -> None:
        """PX4 mc_hover_thrust_estimator, reduced to a gated low-pass: in air, level-ish, slow,
        the vertical thrust share that balances the measured vertical acceleration."""
        if not self.p("MPC_USE_HTE") or self.landed != LandedState.IN_AIR or self.att is None:
            return
        R = self.att.R
        if R[2, 2] < 0.9:
            return
        a_up = -(R @ self.accel + self.g * E3)[2]
        if abs(a_up) > 2.0:
            return
        meas = self.thrust_cmd * R[2, 2] * self.g / (a_up + self.g)
        self.hover_thr += (dt / 2.0) * (meas - self.hover_thr)
        self.hover_thr = min(max(self.hover_thr, 0.1), 0.8)

    def _land_detector(self, dt: float) -> None:
        t = self.t_world
        ht = self.hover_thr
        fct = self.fc_time()
        vz = self.ekf.v[2] if self.ekf.valid(fct) else 0.0
        if not self.armed:
            self.landed = LandedState.ON_GROUND
            self._t_thrust_high = -math.inf
            return
        if self.landed == LandedState.ON_GROUND:
            if self.thrust_cmd > 0.75 * ht:
                if not math.isfinite(self._t_thrust_high):
                    self._t_thrust_high = t
                if t - self._t_thrust_high > 0.3:
                    self.landed = LandedState.IN_AIR
                    self._was_in_air = True
            else:
                self._t_thrust_high = -math.inf
                if not self._was_in_air and t - self._t_armed > self.p("COM_DISARM_PRFLT") > 0:
                    self._disarm("auto preflight")
            if self.landed == LandedState.ON_GROUND:
                if self._was_in_air and t - self._t_landed_since > self.p("COM_DISARM_LAND") > 0:
                    self._disarm("landed")
                return
        # In air: landed when thrust is low and nothing moves for 1 s.
        landing = (
            self.mode == FlightMode.AUTO_LAND
            or self._descend_no_pos
            or (self.mode == FlightMode.AUTO_RTL and self.rtl_phase == "land")
        )
        # Landing modes command a descent: ground contact shows as less than ~hover thrust with
        # no vertical motion; elsewhere only a nearly idle thrust counts.
        low = 0.8 if landing else 0.3
        quiet = (
            self.thrust_cmd < low * ht and abs(vz) < 0.25 and float(np.linalg.norm(self.gyro)) < 0.5
        )
        if landing:
            self.landed = LandedState.LANDING
        elif self.mode == FlightMode.AUTO_TAKEOFF:
            self.landed = LandedState.TAKEOFF
        else:
            self.landed = LandedState.IN_AIR
        if quiet:
            if not math.isfinite(self._t_landed_since) or self._t_landed_since < self._t_armed:
                self._t_landed_since = t
            if t - self._t_landed_since > 1.0:
                self.landed = LandedState.ON_GROUND
                self._t_landed_since = t
                self.statustext("Landing detected", M.MAV_SEVERITY_INFO)
                if self.mode in (FlightMode.AUTO_LAND, FlightMode.AUTO_RTL):
                    self._descend_no_pos = False
        else:
            self._t_landed_since = math.inf
