"""PX4-like flight controller behind real MAVLink 2 over UDP (see the package docstring).

:class:`FlightController` wires PX4's modules, one file each:

==========================  =======================================================
``params``                  parameter table and the MAVLink parameter protocol
``mavlink_io``              message handlers, streams, TIMESYNC
``commander``               arming, modes, failsafes, auto-disarm
``navigator``               takeoff / hold / land / return setpoints
``offboard``                offboard setpoints
``land_detector``           landed state
``battery``                 pack model and warning level
``hover_thrust_estimator``  MPC_THR_HOVER in flight
``att_control``             attitude + rate control (px4 / px4-com)
``autotune``                autotune excitation (MAV_CMD_DO_AUTOTUNE_ENABLE)
``control``                 position control
``estimator``               attitude filter, vision-aided position (EKF2 stand-in)
``mixer``                   control allocation
==========================  =======================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as M

from bridge.core.attitude_control import max_torque_B
from bridge.core.frames import E3, euler_zyx, quat_to_rot
from bridge.core.params import G0, HexParams
from bridge.types import F64, FlightMode, LandedState
from drivers.vehicle.atune import atune_message
from sim.fc.att_control import PROFILES, Inner, Px4Inner, build_inner, rate_gains
from sim.fc.autotune import Autotune
from sim.fc.battery import Battery, BatteryLevel
from sim.fc.clock import ClockLike, FcClock
from sim.fc.commander import Commander
from sim.fc.control import FcPositionController, PosGains, attitude_from_thrust
from sim.fc.estimator import AttitudeFilter, ImuModel, VisionPositionEstimator
from sim.fc.hover_thrust_estimator import update_hover_thrust
from sim.fc.land_detector import LandDetector, LandDetectorInput
from sim.fc.link import Addr, UdpMavlink
from sim.fc.mavlink_io import (
    DEFAULT_RATES_HZ,
    ORIGIN_ALT_M,
    ORIGIN_LAT_DEG,
    ORIGIN_LON_DEG,
    MavlinkIO,
)
from sim.fc.mixer import HexMixer, thrust_to_command
from sim.fc.navigator import LevelSetpoint, Navigator, RtlPhase, Setpoint
from sim.fc.offboard import OffboardSetpoint, SetpointKind
from sim.fc.params import ParamStore, param_table

COM_OFS_TIMEOUT_S = 0.2  # px4-com: a CoM offset older than this is dropped (ΔM → 0)
COM_OFS_MAX_M = 1.0  # a CoM offset this far from O is not an offset but garbage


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
        signing_key_file: str | None = None,
        stream_rates_hz: dict[str, float] | None = None,
        param_overrides: dict[str, float] | None = None,
        g: float = G0,
    ) -> None:
        if profile not in PROFILES:
            raise ValueError(f"profile must be one of {PROFILES}, got {profile!r}")
        self.profile = profile
        self.hex = params or HexParams()
        self.clock: ClockLike = clock or FcClock()
        self.g = g
        self.rng = np.random.default_rng(seed)
        self.params = ParamStore(param_table(self.hex), param_overrides)
        self.link = UdpMavlink(
            (bind_host, mav_port),
            peer,
            sysid,
            compid,
            signing_key=signing_key,
            signing_link_id=signing_link_id,
            signing_key_file=signing_key_file,
        )
        self.port = self.link.local_addr[1]
        self.sysid, self.compid = sysid, compid
        self.uid = int(self.rng.integers(1, 2**62))
        self.t_world = 0.0
        self._t_prev: float | None = None
        self.statustexts: list[str] = []
        self.events: list[tuple[float, str]] = []

        # Control
        self.mixer = HexMixer(self.hex, self.p("THR_MDL_FAC"))
        # PX4 normalised torque → N m, as PX4's allocator normalises its effectiveness matrix.
        self.torque_scale_B = max_torque_B(self.hex)
        self.pos = FcPositionController(PosGains())
        self.inner: Inner = build_inner(self.profile, self.p, self.torque_scale_B)

        # Sensors / estimate (the IMU draws its turn-on biases from rng after the uid)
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
        self.ev_count = 0
        self.ev_lag_s = 0.0  # age of the last vision sample at arrival (via TIMESYNC) [s]
        self.ev_rejected = 0

        # Vehicle state: PX4's modules
        self.battery = Battery(int(self.p("BAT1_N_CELLS")), self.p("BAT1_CAPACITY") / 1000.0)
        self.land_detector = LandDetector()
        self.commander = Commander(self, self.p, self.land_detector)
        self.navigator = Navigator()
        self.sp = OffboardSetpoint()
        self.autotune = Autotune(self.p)
        self.autotune.flying = lambda: self.armed and self.landed == LandedState.IN_AIR
        self.autotune.statustext = lambda text: self.statustext(text, M.MAV_SEVERITY_INFO)
        self.r_oc_B = np.zeros(3)
        self.t_com_ofs = -math.inf

        # Outputs (for telemetry and tests)
        self.q_sp = np.array([1.0, 0.0, 0.0, 0.0])
        self.rate_sp = np.zeros(3)
        self.thrust_cmd = 0.0
        self.M_B = np.zeros(3)
        self.t_rotor = np.zeros(self.hex.n_rotors)
        self.u = np.zeros(self.hex.n_rotors)

        self.io = MavlinkIO(self, self.link, stream_rates_hz)
        self._listeners: list[Callable[[Any], None]] = self.io.listeners
        # Every module exists now: a parameter change reaches all of them.
        self.params.listeners.append(self._apply_params)
        self._apply_params()

    # ---------------------------------------------------------------- parameters
    def p(self, name: str) -> float:
        """Current value of parameter ``name``."""
        return self.params.get(name)

    def set_param(self, name: str, value: float) -> None:
        """Set a parameter (as PARAM_SET does) and apply it."""
        self.params.set(name, value)

    def _apply_params(self) -> None:
        p = self.p
        self.inner = build_inner(self.profile, p, self.torque_scale_B, self.inner)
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
        self.ekf.ev_delay_s = p("EKF2_EV_DELAY") * 1e-3
        self.ekf.noaid_timeout_s = p("EKF2_NOAID_TOUT") * 1e-6
        if not p("MPC_USE_HTE"):
            self.hover_thr = p("MPC_THR_HOVER")

    @property
    def rate_gains(self) -> tuple[tuple[float, float, float], ...]:
        """(P, I, D) rate gains in use (normalised-torque units)."""
        return rate_gains(self.p)

    # ---------------------------------------------------------------- state of the modules
    @property
    def armed(self) -> bool:
        return self.commander.armed

    @property
    def mode(self) -> FlightMode:
        return self.commander.mode

    @property
    def rc_active(self) -> bool:
        return self.commander.rc_active

    @property
    def bat_level(self) -> BatteryLevel:
        return self.commander.bat_level

    @property
    def home_I(self) -> F64 | None:
        return self.commander.home_I

    @property
    def landed(self) -> LandedState:
        return self.land_detector.landed

    @property
    def rtl_phase(self) -> RtlPhase:
        return self.navigator.rtl_phase

    @property
    def ts_offset_ns(self) -> float | None:
        return self.io.ts_offset_ns

    @property
    def ts_rtt_ns(self) -> float | None:
        return self.io.ts_rtt_ns

    @property
    def rates_hz(self) -> dict[str, float]:
        return self.io.rates_hz

    # ---------------------------------------------------------------- time
    def fc_time(self, t_world: float | None = None) -> float:
        """FC time since boot [s]."""
        return self.clock.device_time(self.t_world if t_world is None else t_world)

    # ---------------------------------------------------------------- public API
    def rc_override(self, active: bool = True) -> None:
        """The pilot takes over with the RC mode switch (applied at the next step): leaves
        OFFBOARD to POSCTL, and OFFBOARD requests are refused while it is active."""
        self.commander.rc_override(active)

    def close(self) -> None:
        self.link.close()

    def position_valid(self) -> bool:
        return self.ekf.valid(self.fc_time())

    def poll_io(self, t_world: float | None = None) -> None:
        """Read every waiting datagram, answer it, and send the streams that are due (FC time,
        at the last ``step``'s world time unless ``t_world`` is given). Never blocks."""
        if t_world is not None and t_world > self.t_world:
            self.t_world = t_world
        self.io.poll()

    def statustext(self, text: str, severity: int = M.MAV_SEVERITY_WARNING) -> None:
        self.statustexts.append(text)
        self.events.append((self.t_world, text))
        self.io.send(M.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0))

    # ---------------------------------------------------------------- for the commander
    def local_position(self) -> F64 | None:
        """A copy of the estimated position [m] NED, None without a valid one."""
        return self.ekf.p.copy() if self.position_valid() else None

    def yaw(self) -> float:
        """Estimated yaw [rad]."""
        return 0.0 if self.att is None else euler_zyx(self.att.R)[2]

    def on_armed(self) -> None:
        self.inner.reset()
        self.pos.reset()

    def publish_home(self) -> None:
        self.io.emit("HOME_POSITION")

    def on_mode_entered(self, prev: FlightMode) -> None:
        p = self.local_position()
        mode = self.mode
        self.navigator.on_mode_entered(
            mode,
            p if p is not None else np.full(3, math.nan),
            self.yaw(),
            self.home_I,
            self.p("MIS_TAKEOFF_ALT"),
        )
        if prev != FlightMode.OFFBOARD and mode == FlightMode.OFFBOARD:
            self.pos.reset()

    # ---------------------------------------------------------------- for MAVLink input
    def fuse_vision(self, fct: float, t_meas: float, p_I: F64, yaw: float, v_I: F64 | None) -> None:
        """A vision sample measured at FC time ``t_meas`` [s] arrived at ``fct`` [s]: position
        ``p_I`` [m] NED, ``yaw`` [rad] (NaN: none), velocity ``v_I`` [m/s] NED or None."""
        if not np.all(np.isfinite(p_I)):
            self.ev_rejected += 1
            return
        self.ev_count += 1
        sigma = max(0.01, self.p("EKF2_EVP_NOISE"))
        # Fuse as of t_meas: the estimator looks its state up EKF2_EV_DELAY earlier still.
        lag = fct - t_meas
        self.ev_lag_s = lag
        self.ekf.ev_delay_s = self.p("EKF2_EV_DELAY") * 1e-3 + lag
        self.ekf.fuse_position(fct, p_I, sigma, v_I, self.p("EKF2_EVV_NOISE"))
        if self.att is not None and math.isfinite(yaw):
            if self.ev_count == 1:
                self.att.reset_yaw(yaw)
            else:
                self.att.correct_yaw(yaw, 0.05)

    def set_com_offset(self, r_oc_B: F64, fct: float) -> None:
        """The bridge's CoM offset r_OC^B [m] FRD (DEBUG_VECT "COM_OFS") at FC time ``fct``."""
        if np.all(np.isfinite(r_oc_B)) and float(np.linalg.norm(r_oc_B)) < COM_OFS_MAX_M:
            self.r_oc_B = r_oc_B
            self.t_com_ofs = fct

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

        self._sensors(truth, dt)
        assert self.att is not None
        a_I = self.att.R @ self.accel + self.g * E3
        self.ekf.predict(fct, a_I, dt)

        self.commander.update(self.battery.remaining)
        self._control(fct, dt)
        self._detect_land()
        self.battery.update(
            self.t_rotor, dt, self.p("SIM_BAT_DRAIN"), self.p("SIM_BAT_MIN_PCT") / 100.0
        )
        return self.u

    def _sensors(self, truth: Any, dt: float) -> None:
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

    def _offboard_attitude(
        self, q: F64, valid: bool, dt: float
    ) -> tuple[F64, float, F64 | None, float]:
        """OFFBOARD: (q_sp, thrust, direct body-rate setpoint or None, yaw-rate feed-forward)."""
        sp = self.sp
        if sp.kind == SetpointKind.ATTITUDE and sp.q_IB is not None:
            return sp.q_IB, sp.thrust, None, sp.yaw_rate
        if sp.kind == SetpointKind.RATES and sp.rates_B is not None:
            return q, sp.thrust, sp.rates_B, 0.0
        if sp.kind == SetpointKind.POSITION and valid:
            yaw = sp.yaw if math.isfinite(sp.yaw) else self.navigator.hold_yaw
            v_ff = sp.v_I if sp.v_I is not None else np.zeros(3)
            q_sp, thr = self.pos.update(
                self.ekf.p, self.ekf.v, sp.p_I, v_ff, yaw, self.hover_thr, dt, self.g
            )
            return q_sp, thr, None, sp.yaw_rate
        q_sp, thr = self._level(LevelSetpoint(self.hover_thr, self.yaw()))
        return q_sp, thr, None, 0.0

    @staticmethod
    def _level(sp: LevelSetpoint) -> tuple[F64, float]:
        q_sp, thr = attitude_from_thrust(np.array([0.0, 0.0, -sp.thrust]), sp.yaw)
        return q_sp, 0.0 if sp.zero_thrust else thr

    def _track(self, sp: Setpoint, dt: float) -> tuple[F64, float]:
        if isinstance(sp, LevelSetpoint):
            return self._level(sp)
        return self.pos.update(
            self.ekf.p, self.ekf.v, sp.p_I, sp.v_I, sp.yaw, self.hover_thr, dt, self.g
        )

    def _control(self, fct: float, dt: float) -> None:
        assert self.att is not None
        if not self.armed:
            self.autotune.update()  # (aborts a running autotune)
            self.u = np.zeros(self.hex.n_rotors)
            self.t_rotor = np.zeros(self.hex.n_rotors)
            self.thrust_cmd = 0.0
            self.inner.reset()
            self.pos.reset()
            return
        valid = self.ekf.valid(fct)
        com = self.commander
        rate_direct: F64 | None = None
        yaw_ff = 0.0
        if com.mode == FlightMode.OFFBOARD:
            q_sp, thr, rate_direct, yaw_ff = self._offboard_attitude(self.att.q_IB, valid, dt)
        else:
            nav = self.navigator
            sp = nav.setpoint(
                com.mode,
                com.descend,
                valid,
                self.ekf.p,
                self.ekf.v,
                self.hover_thr,
                self.thrust_cmd,
                self.landed,
                com.home_I,
                self.p("MPC_LAND_SPEED"),
            )
            q_sp, thr = self._track(sp, dt)
            if nav.takeoff_reached:
                self.statustext("Takeoff done, holding", M.MAV_SEVERITY_INFO)
                com.set_mode(FlightMode.AUTO_LOITER, "takeoff complete")
                nav.on_takeoff_done()

        self.q_sp = q_sp
        self.thrust_cmd = float(thr)
        F_d = self.thrust_cmd * self.hex.n_rotors * self.hex.max_thrust_per_rotor_N
        if self.landed == LandedState.ON_GROUND:
            self.inner.reset()  # PX4 resets the rate integrator while landed
        elif self.land_detector.ground_contact and isinstance(self.inner, Px4Inner):
            # ... and while maybe landed: the ground holds the attitude, an integrator would wind
            # up against the residual attitude error and tip the vehicle on its gear
            self.inner.integrator = np.zeros(3)
        self.inner.rate_override = rate_direct
        self.inner.yaw_ff = yaw_ff
        if self.profile == "px4-com" and fct - self.t_com_ofs < COM_OFS_TIMEOUT_S:
            r_oc = self.r_oc_B
        else:
            r_oc = np.zeros(3)  # px4 ignores it; px4-com drops a stale offset
        M_B = self.inner.update(self.att.R, quat_to_rot(q_sp), self.gyro, dt, r_oc, F_d)
        exc = self.autotune.update()
        if self.autotune.exciting:
            # added to the rate controller's output, as normalised torque (sim.fc.autotune)
            M_B = M_B + exc * self.torque_scale_B
            s = self.autotune.sample(int(fct * 1e6), M_B / self.torque_scale_B, self.gyro)
            if s is not None:
                self.io.send(atune_message(s))
        self.rate_sp = self.inner.omega_d_B
        self.M_B = M_B
        self.t_rotor = self.mixer.allocation(M_B, F_d)
        self.u = thrust_to_command(self.t_rotor, self.mixer.fac)
        if self.p("MPC_USE_HTE") and self.landed == LandedState.IN_AIR:
            self.hover_thr = update_hover_thrust(
                self.hover_thr, self.thrust_cmd, self.att.R, self.accel, self.g, dt
            )

    def _detect_land(self) -> None:
        com, nav = self.commander, self.navigator
        vz = self.ekf.v[2] if self.ekf.valid(self.fc_time()) else 0.0
        landing = (
            com.mode == FlightMode.AUTO_LAND
            or com.descend
            or (com.mode == FlightMode.AUTO_RTL and nav.rtl_phase == RtlPhase.LAND)
        )
        res = self.land_detector.update(
            self.t_world,
            LandDetectorInput(
                armed=com.armed,
                thrust=self.thrust_cmd,
                hover_thrust=self.hover_thr,
                vz_mps=float(vz),
                gyro_radps=float(np.linalg.norm(self.gyro)),
                landing=landing,
                takeoff=com.mode == FlightMode.AUTO_TAKEOFF,
            ),
        )
        com.auto_disarm(self.t_world, res)
        if res.just_landed:
            self.statustext("Landing detected", M.MAV_SEVERITY_INFO)
            com.on_landed()


__all__ = [
    "DEFAULT_RATES_HZ",
    "ORIGIN_ALT_M",
    "ORIGIN_LAT_DEG",
    "ORIGIN_LON_DEG",
    "PROFILES",
    "Battery",
    "FlightController",
]
