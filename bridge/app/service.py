"""The bridge service: supervised asyncio tasks around the control stack.

Tasks (all on one event loop, driven by the injected :class:`~bridge.clock.Clock`):

* **mocap** — every pose → vehicle/target estimators; vehicle poses forwarded to the FC as
  ``VISION_POSITION_ESTIMATE`` (the backend rate-limits to 30–50 Hz);
* **vehicle** (100 Hz default) — observation → failsafe checks → mission → path generator + outer
  loop → ``SET_ATTITUDE_TARGET`` and the CoM offset (``COM_OFS``);
* **arm** (100 Hz default) — IK / joint trajectories → one Dynamixel cycle (sync-write goal rates,
  sync-read state); gripper commands on change;
* **events** — vehicle events (link lost, FC left OFFBOARD…) into the log;
* **commands** — operator commands (start / pause / resume / abort) from Zenoh;
* **telemetry** (20 Hz) — one log record + Zenoh publication;
* **watchdog** — sd_notify ``WATCHDOG=1`` while the control loops make progress.

A loop that raises is logged; a task that dies ends the run with the mission in a safe state
(the FC's own offboard-loss failsafe takes over within COM_OF_LOSS_T). Every mission transition
and failsafe is logged with its reason.

Lifecycle (``bridge.app.lifecycle``, docs/lifecycle.md): before anything else the service reads
the FC's armed and landed state; a vehicle that is armed or not known to be on the ground is
adopted (never armed again). SIGTERM and SIGINT hand a vehicle the bridge flies back to the FC
(``lifecycle.stop_action``) and end the run; the exit code tells systemd whether to restart.

``aerograsp run --config FILE [--start] [--duration S]`` builds the drivers named in the config.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import logging
import math
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bridge import __version__
from bridge.app import config as cfgmod
from bridge.app.cli_types import positive_float
from bridge.app.config import Config
from bridge.app.control_stack import (
    ArmCommand,
    ControlStack,
    TargetView,
    VehicleCommand,
    VehicleView,
)
from bridge.app.failsafe import FailsafeThresholds, Health, check, phase_facts
from bridge.app.lifecycle import (
    LANDED_ALTITUDE_M,
    ExitCode,
    StartState,
    exit_code,
    start_phase,
)
from bridge.app.loops import LoopStats, run_periodic, run_triggered
from bridge.app.mission import (
    ArmIntent,
    Command,
    Intent,
    Mission,
    MissionParams,
    Observation,
    Phase,
    VehicleIntent,
)
from bridge.app.sdnotify import SdNotifier
from bridge.app.telemetry import RunLog
from bridge.clock import Clock, MonotonicClock
from bridge.clock import sleep as clock_sleep
from bridge.clock import wait_for as clock_wait_for
from bridge.core.arm_control import gripper_close, gripper_open
from bridge.core.estimator import VehicleEstimator
from bridge.core.frames import euler_zyx, quat_to_rot
from bridge.core.target_estimator import TargetEstimator
from bridge.errors import AerograspError, ConfigError, DeviceTimeout
from bridge.types import ArmState, FlightMode, LandedState, RigidBodyPose
from drivers.arm.base import Arm
from drivers.mocap.base import Mocap
from drivers.mocap.gate import GateConfig
from drivers.vehicle.base import Vehicle

log = logging.getLogger("aerograsp.service")

if TYPE_CHECKING:
    import zenoh


@dataclass
class ServiceState:
    """What the loops share (all on the event loop: no locks needed)."""

    intent: Intent | None = None
    vcmd: VehicleCommand | None = None
    acmd: ArmCommand | None = None
    arm_state: ArmState | None = None
    arm_state_t: float = math.nan
    vehicle_pose_t: float = math.nan
    target_pose_t: float = math.nan
    mocap_yaw: float = math.nan
    veh: VehicleView | None = None
    tgt: TargetView | None = None
    obs: Observation | None = None
    arming: bool = False
    disarming: bool = False
    taking_over: bool = False  # ADOPT: an OFFBOARD request is under way
    fc_land_sent: bool = False
    handing_over: bool = False  # a stop hands the vehicle to the FC: leaving OFFBOARD is expected
    gripper_closed: bool | None = None
    gripper_closed_since: float = math.nan
    seen_offboard: bool = False
    compensation: bool = True
    events: list[dict[str, Any]] = field(default_factory=list)


class Service:
    """One run of the bridge against a vehicle, an arm and a mocap (real or SITL)."""

    def __init__(
        self,
        cfg: Config,
        *,
        vehicle: Vehicle,
        arm: Arm,
        mocap: Mocap,
        stack: ControlStack | None = None,
        clock: Clock | None = None,
        run_log: RunLog | None = None,
        notifier: SdNotifier | None = None,
        zenoh_session: Any = None,
        mission_params: MissionParams | None = None,
        experiment: str | None = None,
        experiment_switch_s: float = math.inf,
    ) -> None:
        self.cfg = cfg
        self.vehicle = vehicle
        self.arm = arm
        self.mocap = mocap
        self.clock = clock or MonotonicClock()
        self.stack = stack or ControlStack(cfg)
        self.log = run_log
        self.notifier = notifier or SdNotifier()
        self.session = zenoh_session
        mp = mission_params or MissionParams.from_config(cfg.mission, cfg.lifecycle)
        self.mission = Mission(mp)
        self.experiment = experiment
        self.experiment_switch_s = experiment_switch_s
        self.thresholds = FailsafeThresholds.from_config(cfg.failsafe)
        self.est = VehicleEstimator()
        self.tgt_est = TargetEstimator()
        self.s = ServiceState(compensation=cfg.control.compensation)
        self.stats = {
            "vehicle": LoopStats("vehicle", cfg.vehicle.setpoint_rate_hz),
            "arm": LoopStats("arm", cfg.arm.rate_hz),
            "telemetry": LoopStats("telemetry", cfg.telemetry.rate_hz),
        }
        self._stop = asyncio.Event()
        self._fresh_pose = asyncio.Event()  # a vehicle pose was fused (vehicle.cycle_on_mocap)
        self._t0 = math.nan
        self._last_v_t = math.nan
        self._last_a_t = math.nan
        self._n_transitions = 0
        self._failsafes_seen: set[str] = set()
        self._bg: set[asyncio.Task[Any]] = set()
        self._v_prev: tuple[float, np.ndarray] | None = None
        self._acc_z_f = 0.0
        self._v_dr: np.ndarray | None = None
        self._impact = False
        self._n_refusals = 0
        self._stop_why: str | None = None  # a stop was requested (signal, --duration)
        self._handed_over = False
        self._arm_up = False
        self.start_state: StartState | None = None
        self.exit_status: ExitCode | None = None

    # ------------------------------------------------------------------ helpers
    def _event(self, what: str, **fields: Any) -> None:
        t = self.clock.now() - self._t0 if math.isfinite(self._t0) else 0.0
        rec = {"t": t, "what": what, **fields}
        self.s.events.append(rec)
        log.info("%s %s", what, " ".join(f"{k}={v}" for k, v in fields.items()))
        if self.log is not None:
            self.log.event(t, what, **fields)

    def _spawn(self, coro: Any, name: str) -> None:
        task = asyncio.get_running_loop().create_task(coro, name=name)
        self._bg.add(task)
        task.add_done_callback(self._bg.discard)

    def command(self, cmd: Command) -> None:
        """Operator command (CLI, Zenoh key, tests)."""
        self._event("command", command=cmd.value)
        self.mission.command(cmd)

    def stop(self) -> None:
        self._stop.set()

    def request_stop(self, why: str) -> None:
        """End the run (SIGTERM, SIGINT): a vehicle the bridge flies is handed to the FC first
        (``lifecycle.stop_action``). Safe to call from a signal handler on the loop."""
        if self._stop_why is None:
            self._stop_why = why
            self._event("stop_requested", reason=why, phase=self.mission.phase.value)

    # ------------------------------------------------------------------ mocap
    async def _mocap_task(self) -> None:
        veh_name = self.cfg.mocap.vehicle_body
        tgt_name = self.cfg.mocap.target_body
        while not self._stop.is_set():
            pose: RigidBodyPose = await self.mocap.next_pose()
            if pose.name == veh_name:
                res = self.est.update_rigid_body(pose)
                if res:
                    self.s.vehicle_pose_t = pose.stamp.t_local
                    self._fresh_pose.set()
                    self.s.mocap_yaw = euler_zyx(quat_to_rot(pose.q_IB))[2]
                    with contextlib.suppress(AerograspError):
                        self.vehicle.send_vision_pose(pose.stamp.t_local, pose.p_I, pose.q_IB)
            elif pose.name == tgt_name and self.tgt_est.update_rigid_body(pose):
                self.s.target_pose_t = pose.stamp.t_local

    # ------------------------------------------------------------------ views
    def _vehicle_view(self, t: float) -> VehicleView | None:
        if not self.est.initialised:
            return None
        att = self.vehicle.telemetry.attitude
        if att is not None and t - att.stamp.t_local < 0.1:
            with contextlib.suppress(AerograspError):
                self.est.update_attitude_sample(att)
        try:
            st = self.est.state_at(max(t, self.est.t_latest))
        except AerograspError:
            return None
        omega = st.omega_B
        if att is not None and t - att.stamp.t_local < 0.05:
            omega = np.asarray(att.omega_B, dtype=float)  # the FC's gyro: fresher than mocap
        return VehicleView(np.asarray(st.p_I), np.asarray(st.v_I), np.asarray(st.q_IB), omega)

    def _target_view(self, t: float) -> TargetView | None:
        if not self.tgt_est.initialised:
            return None
        try:
            ts = self.tgt_est.state_at(max(t, self.tgt_est.t_last))
        except AerograspError:
            return None
        return TargetView(np.asarray(ts.p_I), np.asarray(ts.v_I), np.asarray(ts.q_IT), ts.yaw_rate)

    def _newest(self, name: str, t_fallback: float) -> float:
        p = self.mocap.latest(name)
        if p is None or not p.tracking_valid:
            return t_fallback
        return max(p.stamp.t_local, t_fallback) if math.isfinite(t_fallback) else p.stamp.t_local

    def _age(self, t: float, t_sample: float) -> float:
        return t - t_sample if math.isfinite(t_sample) else math.nan

    def _observe(self, t: float, veh: VehicleView | None) -> Observation:
        tel = self.vehicle.telemetry
        st = tel.status
        fs = self.cfg.failsafe
        # The link is alive while anything arrives: HEARTBEAT is only 1 Hz, the attitude stream
        # 50–100 Hz, so a single late heartbeat does not look like a dead link.
        t_link = tel.last_heartbeat_local
        if tel.attitude is not None and math.isfinite(tel.attitude.stamp.t_local):
            t_link = (
                max(t_link, tel.attitude.stamp.t_local)
                if math.isfinite(t_link)
                else tel.attitude.stamp.t_local
            )
        link_ok = math.isfinite(t_link) and t - t_link < fs.fc_link_timeout_s
        armed = bool(st.armed) if st else False
        offboard = bool(st and st.mode is FlightMode.OFFBOARD)
        if offboard:
            self.s.seen_offboard = True
        landed_state = st.landed if st else LandedState.UNDEFINED
        alt = -float(veh.p_I[2]) if veh is not None else 0.0
        if landed_state in (LandedState.ON_GROUND,):
            landed = True
        elif landed_state in (LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING):
            landed = False
        else:
            landed = alt < LANDED_ALTITUDE_M  # no landed state from the FC
        landed = landed or self.stack.touchdown
        # ages from the backend's newest pose: the estimator may not have consumed it yet when
        # this loop wakes first after a stall of the event loop
        mocap_age = self._age(t, self._newest(self.cfg.mocap.vehicle_body, self.s.vehicle_pose_t))
        tgt_age = self._age(t, self._newest(self.cfg.mocap.target_body, self.s.target_pose_t))
        arm_age = self._age(t, self.s.arm_state_t)
        arm_err = bool(self.s.arm_state and any(self.s.arm_state.hardware_errors))
        arm_ok = math.isfinite(arm_age) and arm_age < fs.arm_silent_s and not arm_err
        yaw_ok = False
        if st is not None and tel.attitude is not None and math.isfinite(self.s.mocap_yaw):
            fc_yaw = euler_zyx(quat_to_rot(tel.attitude.q_IB))[2]
            d = math.atan2(math.sin(fc_yaw - self.s.mocap_yaw), math.cos(fc_yaw - self.s.mocap_yaw))
            yaw_ok = abs(d) < math.radians(self.cfg.mission.yaw_agreement_deg)
        batt = tel.battery.remaining if tel.battery is not None else math.nan
        batt = batt if math.isfinite(batt) else 1.0
        v = self.s.vcmd
        a = self.s.acmd
        phase = self.mission.phase
        pf = phase_facts(phase, landed, self.s.seen_offboard and not self.s.handing_over)
        tilt = 0.0
        if veh is not None:
            R = quat_to_rot(veh.q_IB)
            tilt = math.acos(max(-1.0, min(1.0, float(R[2, 2]))))
        track_err = v.tracking_error_m if v is not None else 0.0
        if not pf.tracking_checked:
            track_err = 0.0
        health = Health(
            airborne=pf.airborne,
            commanding=pf.commanding,
            fc_link_age_s=self._age(t, t_link),
            offboard=offboard,
            mocap_age_s=mocap_age,
            target_age_s=tgt_age,
            grasping=pf.grasping,
            arm_age_s=arm_age,
            arm_hw_error=arm_err,
            tilt_rad=tilt,
            tracking_error_m=track_err,
            p_b_I=veh.p_I if veh is not None else np.full(3, math.nan),
            battery_fraction=batt,
        )
        failsafes = check(health, self.thresholds)
        for f in failsafes:
            if f.kind.value not in self._failsafes_seen:
                self._failsafes_seen.add(f.kind.value)
                self._event("failsafe", failsafe=f.kind.value, detail=f.detail, phase=phase.value)
        closed_on_object = False
        grasp_fn = getattr(self.arm, "grasp_detected", None)
        if (
            self.s.gripper_closed
            and math.isfinite(self.s.gripper_closed_since)
            and t - self.s.gripper_closed_since > 0.3
        ):
            if callable(grasp_fn):
                closed_on_object = bool(grasp_fn())
            elif self.s.arm_state is not None:
                closed_on_object = self.s.arm_state.gripper_pos > 0.03
        return Observation(
            t=t,
            fc_link_ok=link_ok,
            armed=armed,
            offboard=offboard,
            landed=landed,
            mocap_ok=math.isfinite(mocap_age) and mocap_age < fs.mocap_stale_s,
            target_ok=math.isfinite(tgt_age) and tgt_age < fs.target_lost_s,
            arm_ok=arm_ok,
            yaw_agrees=yaw_ok,
            battery_fraction=batt,
            altitude_m=alt,
            at_takeoff_altitude=bool(v and v.at_takeoff_altitude),
            in_omega=bool(v and v.in_omega),
            tracking_error_m=track_err,
            arm_at_goal=bool(a and a.arm_at_goal),
            grasp_aligned=bool(a and a.grasp_aligned),
            gripper_closed_on_object=closed_on_object,
            failsafes=failsafes,
        )

    # ------------------------------------------------------------------ vehicle
    async def _arm_and_offboard(self) -> None:
        self.s.arming = True
        try:
            # PX4 refuses OFFBOARD unless setpoints stream: the vehicle loop is sending them.
            await clock_sleep(self.clock, 0.3)
            await self.vehicle.arm()
            await self.vehicle.set_mode(FlightMode.OFFBOARD)
            self._event("vehicle", detail="armed, offboard")
        except AerograspError as e:
            self._event("vehicle", detail=f"arming failed: {e}")
            await clock_sleep(self.clock, 1.0)
        finally:
            self.s.arming = False

    async def _disarm(self) -> None:
        self.s.disarming = True
        try:
            await self.vehicle.disarm()
            self._event("vehicle", detail="disarmed")
        except AerograspError as e:
            self._event("vehicle", detail=f"disarm failed: {e}")
            await clock_sleep(self.clock, 0.5)
        finally:
            self.s.disarming = False

    async def _take_offboard(self) -> None:
        """ADOPT: the vehicle is armed in the air; the vehicle loop streams the hold setpoints
        that PX4 needs before it accepts OFFBOARD. Never arms."""
        self.s.taking_over = True
        try:
            await clock_sleep(self.clock, 0.3)
            await self.vehicle.set_mode(FlightMode.OFFBOARD)
            self._event("vehicle", detail="adopted: offboard")
        except AerograspError as e:
            self._event("vehicle", detail=f"adopted: offboard refused: {e}")
            await clock_sleep(self.clock, 0.5)
        finally:
            self.s.taking_over = False

    async def _fc_land(self) -> None:
        self.s.fc_land_sent = True
        try:
            await self.vehicle.land()
            self._event("vehicle", detail="the FC lands the vehicle (auto.land)")
        except AerograspError as e:
            self._event("vehicle", detail=f"land request failed: {e}")
            await clock_sleep(self.clock, 1.0)
            self.s.fc_land_sent = False  # asked again while the mission still wants it

    async def _hand_over(self, why: str) -> None:
        """Give a vehicle the bridge flies (FC in OFFBOARD, armed) back to the FC before the run
        ends: on the ground disarm it, in the air switch to ``lifecycle.stop_action``'s mode
        while the vehicle loop still streams setpoints. Anything else is already the FC's."""
        if self._handed_over:
            return
        self._handed_over = True
        st = self.vehicle.telemetry.status
        if st is None or not st.armed:
            detail = "nothing to hand over: " + ("no FC state" if st is None else "disarmed")
            self._event("handover", reason=why, detail=detail)
            return
        if st.mode is not FlightMode.OFFBOARD:
            self._event("handover", reason=why, detail=f"the FC flies it ({st.mode.value})")
            return
        landed = self.s.obs.landed if self.s.obs is not None else False
        self.s.handing_over = True
        try:
            if landed:
                await clock_wait_for(self.clock, self.vehicle.disarm(), 5.0)
                detail = "on the ground: disarmed"
            else:
                land = self.cfg.lifecycle.stop_action == "land"
                mode = FlightMode.AUTO_LAND if land else FlightMode.AUTO_LOITER
                await clock_wait_for(self.clock, self.vehicle.set_mode(mode), 5.0)
                detail = f"handed to the FC in {mode.value}"
                self.mission.hand_over(self.clock.now(), f"{why}: {detail}")
        except (AerograspError, TimeoutError) as e:
            detail = f"failed ({e!r}): the FC's offboard-loss failsafe takes over"
        self._event("handover", reason=why, detail=detail)
        self._flush_transitions()

    def _flush_transitions(self) -> None:
        for tr in self.mission.transitions[self._n_transitions :]:
            self._event("transition", src=tr.src.value, dst=tr.dst.value, reason=tr.reason)
            self.notifier.status(f"phase {tr.dst.value}: {tr.reason}")
        self._n_transitions = len(self.mission.transitions)
        for rf in self.mission.refusals[self._n_refusals :]:
            self._event("command_refused", command=rf.command.value, reason=rf.reason)
        self._n_refusals = len(self.mission.refusals)

    def _vertical_acc(self, t: float, veh: VehicleView) -> float | None:
        """Kinematic a_z [m/s², NED] from the estimate's velocity, low-passed (hover-thrust EKF)."""
        prev, self._v_prev = self._v_prev, (t, veh.v_I.copy())
        if prev is None or t - prev[0] <= 1e-4:
            return None
        a = (float(veh.v_I[2]) - float(prev[1][2])) / (t - prev[0])
        self._acc_z_f += 0.1 * (a - self._acc_z_f)
        return self._acc_z_f

    def _blind_v(self, t: float, dt: float, veh: VehicleView) -> np.ndarray | None:
        """Velocity [m/s, NED] without mocap: the FC's own (dead-reckoned) estimate while it is
        fresh, else the IMU's specific force integrated from the last good velocity."""
        tel = self.vehicle.telemetry
        lp = tel.local_position
        if lp is not None and t - lp.stamp.t_local < 0.2 and np.all(np.isfinite(lp.v_I)):
            self._v_dr = np.asarray(lp.v_I, dtype=float).copy()
            return self._v_dr
        if self._v_dr is None:
            self._v_dr = np.asarray(veh.v_I, dtype=float).copy()  # last mocap-backed velocity
        imu, att = tel.imu, tel.attitude
        if imu is None or att is None or t - imu.stamp.t_local > 0.2:
            return None
        R = quat_to_rot(att.q_IB)
        a_I = R @ np.asarray(imu.acc_B, dtype=float) + np.array([0.0, 0.0, 9.80665])
        # touchdown shows as a hard upward deceleration (at ~0.5–1 m/s onto the gear)
        if float(a_I[2]) < -4.0:
            self._impact = True
        self._v_dr = self._v_dr + a_I * dt
        return self._v_dr

    async def _vehicle_loop(self) -> None:
        v = self.cfg.vehicle
        if v.cycle_on_mocap:
            await run_triggered(self.clock, v.setpoint_rate_hz, self._vehicle_body,
                                self.stats["vehicle"], self._stop, self._fresh_pose)
        else:
            await run_periodic(self.clock, v.setpoint_rate_hz, self._vehicle_body,
                               self.stats["vehicle"], self._stop)

    async def _vehicle_body(self, t: float) -> None:
        dt = (
            t - self._last_v_t
            if math.isfinite(self._last_v_t)
            else 1.0 / self.cfg.vehicle.setpoint_rate_hz
        )
        dt = min(max(dt, 1e-3), 0.1)
        self._last_v_t = t
        veh = self._vehicle_view(t)
        tgt = self._target_view(t)
        self.s.veh, self.s.tgt = veh, tgt
        obs = self._observe(t, veh)
        self.s.obs = obs
        intent = self.mission.update(obs)
        self.s.intent = intent
        self._flush_transitions()
        if (self.stack.payload_kg > 0.0) != intent.payload_attached:
            self.stack.set_payload(intent.payload_attached)
            self._event(
                "model",
                detail=f"payload {'attached' if intent.payload_attached else 'released'}",
                mass_kg=self.stack.mass(),
            )
        if intent.request_arm and not self.s.arming and self._stop_why is None:
            self._spawn(self._arm_and_offboard(), "arming")
        if intent.request_disarm and not self.s.disarming:
            self._spawn(self._disarm(), "disarm")
        if intent.request_offboard and not self.s.taking_over:
            self._spawn(self._take_offboard(), "takeover")
        if intent.request_fc_land and not self.s.fc_land_sent:
            self._spawn(self._fc_land(), "fc_land")
        # experiment A: compensation off for the first part, on after the switch time
        if self.experiment == "hover-swing" and self.mission.phase is Phase.EXPERIMENT:
            on = (t - self.mission.transitions[-1].t) >= self.experiment_switch_s
            if on != self.s.compensation:
                self.s.compensation = on
                self.stack.set_compensation(on)
                self._event("compensation", on=on)
        if veh is None:
            return  # no estimate: nothing sensible to send; the failsafes handle the rest
        acc_z = self._vertical_acc(t, veh)
        blind = intent.vehicle is VehicleIntent.BLIND_DESCENT
        v_blind = self._blind_v(t, dt, veh) if blind else None
        if not blind:
            self._v_dr = None
            self._impact = False
        cmd = self.stack.vehicle_step(
            t, dt, intent, veh, tgt, obs.landed, acc_z, v_blind, self._impact
        )
        self.s.vcmd = cmd
        if not cmd.send:
            return
        self.vehicle.send_attitude_target(cmd.q_d, cmd.F_d, cmd.yaw_rate_d)
        # ΔM: the px4-com FC applies r_OC × F_d e₃; with compensation off it gets zero
        self.vehicle.send_com_offset(cmd.r_oc_B if self.s.compensation else np.zeros(3))

    # ------------------------------------------------------------------ arm
    async def _no_arm(self, t: float) -> None:
        """The arm loop of a vehicle adopted without its arm: nothing to command."""

    async def _arm_body(self, t: float) -> None:
        dt = t - self._last_a_t if math.isfinite(self._last_a_t) else 1.0 / self.cfg.arm.rate_hz
        dt = min(max(dt, 1e-3), 0.1)
        self._last_a_t = t
        intent = self.s.intent
        st = self.s.arm_state
        if intent is None or st is None or self.s.veh is None:
            dq = np.zeros(7)
        else:
            acmd = self.stack.arm_step(t, dt, intent, st.q, self.s.veh, self.s.tgt)
            self.s.acmd = acmd
            dq = acmd.dq if intent.arm is not ArmIntent.LIMP else np.zeros(7)
            want_closed = intent.gripper_closed
            if want_closed != self.s.gripper_closed:
                mc = self.cfg.mission
                g = gripper_close() if want_closed else gripper_open(mc.gripper_open_m)
                await self.arm.set_gripper(g.opening_m, g.current_limit_A)
                self.s.gripper_closed = want_closed
                self.s.gripper_closed_since = t
                self._event("gripper", closed=want_closed)
        # The drivers bound their own transactions (Dynamixel: 20 ms × retries); this is only a
        # last resort against a hung driver, and long, because on timeout the I/O thread still
        # runs the old transaction and the next cycle would queue behind it. The arm-silent
        # failsafe (on the service clock) reacts long before.
        state = await clock_wait_for(self.clock, self.arm.cycle(dq), 1.0)
        self.s.arm_state = state
        self.s.arm_state_t = self.clock.now()

    # ------------------------------------------------------------------ events, commands
    async def _events_task(self) -> None:
        while not self._stop.is_set():
            ev = await self.vehicle.next_event()
            self._event("vehicle_event", event=ev.kind.value, detail=ev.detail)

    def _on_command_sample(self, loop: asyncio.AbstractEventLoop, payload: bytes) -> None:
        text = payload.decode("utf-8", "replace").strip().lower()
        try:
            cmd = Command(text)
        except ValueError:
            log.warning("ignored unknown operator command %r", text)
            return
        loop.call_soon_threadsafe(self.command, cmd)

    def listen_for_commands(self) -> Any:
        """Subscribe to ``telemetry.command_key`` on the Zenoh session (call on the running
        loop); each accepted command is logged as a ``command`` event, which the run log
        publishes on ``<key_prefix>/event``: that is the operator's acknowledgement."""
        loop = asyncio.get_running_loop()
        return self.session.declare_subscriber(
            self.cfg.telemetry.command_key,
            lambda sample: self._on_command_sample(loop, bytes(sample.payload.to_bytes())),
        )

    # ------------------------------------------------------------------ telemetry
    async def _telemetry_body(self, t: float) -> None:
        if self.log is None:
            return
        v, a, veh, tgt = self.s.vcmd, self.s.acmd, self.s.veh, self.s.tgt
        rec: dict[str, Any] = {
            "t": t - self._t0,
            "phase": self.mission.phase.value,
            "compensation": self.s.compensation,
            "misses": {k: s.misses for k, s in self.stats.items()},
        }
        if veh is not None:
            rec["p_b_I"] = veh.p_I
            rec["v_b_I"] = veh.v_I
            rec["euler"] = euler_zyx(quat_to_rot(veh.q_IB))
        if v is not None:
            rec.update(
                p_bd_I=v.p_bd_I,
                euler_d=v.euler_d,
                thrust_N=v.F_d,
                thrust_norm=v.thrust_norm,
                r_oc_B=v.r_oc_B,
                omega_dist_m=v.omega_dist_m,
                in_omega=v.in_omega,
                hover_thrust=self.stack.thrust.hover_thrust,
            )
        if tgt is not None:
            rec["p_t_I"] = tgt.p_I
            rec["v_t_I"] = tgt.v_I
        if a is not None:
            rec["ee_err_m"] = a.ee_err_m
            if veh is not None:
                rec["p_e_I"] = veh.p_I + quat_to_rot(veh.q_IB) @ a.p_e_B
        if self.s.arm_state is not None:
            rec["q"] = self.s.arm_state.q
            rec["gripper_m"] = self.s.arm_state.gripper_pos
        self.log.tick(**rec)

    async def _watchdog_task(self) -> None:
        interval = self.notifier.watchdog_interval_s()
        if interval is None:
            return
        last = -1
        while not self._stop.is_set():
            await asyncio.sleep(interval)
            n = self.stats["vehicle"].cycles
            if n != last:  # only while the control loop makes progress
                self.notifier.watchdog()
                last = n

    # ------------------------------------------------------------------ run
    async def _read_start_state(self) -> StartState:
        """The FC's armed flag and mode (HEARTBEAT), its landed state (EXTENDED_SYS_STATE) and
        the mocap height, waiting at most ``lifecycle.state_timeout_s`` for the landed state and
        the first vehicle pose (an adopted vehicle is flown on it); what has not arrived by then
        stays unknown (and counts as airborne)."""
        tel = self.vehicle.telemetry
        body = self.cfg.mocap.vehicle_body
        t_end = self.clock.now() + self.cfg.lifecycle.state_timeout_s

        def pose_ok() -> bool:
            p = self.mocap.latest(body)
            return p is not None and p.tracking_valid

        while (
            tel.status is None or tel.status.landed is LandedState.UNDEFINED or not pose_ok()
        ) and self.clock.now() < t_end:
            await clock_sleep(self.clock, 0.05)
        alt = math.nan
        pose = self.mocap.latest(body)
        if pose is not None and pose.tracking_valid:
            alt = -float(pose.p_I[2])
        st = tel.status
        if st is None:
            return StartState(armed=None, altitude_m=alt)
        return StartState(armed=st.armed, mode=st.mode, landed=st.landed, altitude_m=alt)

    async def _connect_arm(self, adopted: bool) -> None:
        """Connect the arm; with an adopted vehicle a failure is logged and the vehicle lands
        without the arm (it must not keep the vehicle in the air)."""
        try:
            await self.arm.connect()
            self.s.arm_state = await self.arm.cycle(np.zeros(7))
            self.s.arm_state_t = self.clock.now()
            self._arm_up = True
        except AerograspError as e:
            if not adopted:
                raise
            self._event("arm", detail=f"not taken over ({e}): landing without the arm")

    async def run(self, *, start: bool = True, max_duration_s: float = math.inf) -> str:
        """Connect, read the vehicle's state (adopt it if it is armed or not known to be on the
        ground), run the mission (``start``: without waiting for an operator command) until it
        is DONE, a stop is requested or ``max_duration_s`` passes; returns the outcome and sets
        :attr:`exit_status`."""
        self._t0 = self.clock.now()
        self._event("start", version=__version__)
        await self.vehicle.connect()
        await self.mocap.connect()
        self.start_state = await self._read_start_state()
        phase, why = start_phase(self.start_state)
        self._event("start_state", detail=self.start_state.describe(), phase=phase.value)
        adopted = phase is not Phase.IDLE
        if adopted:
            self.mission.adopt(self.clock.now(), phase, why)
            self.s.gripper_closed = False  # leave the gripper as found: it may hold a payload
        await self._connect_arm(adopted)
        # Everything built so far lives for the whole run: keep it out of the collector's scans
        # (a full collection over it cost ~25 ms in SITL, a quarter of the mocap-stale budget).
        gc.collect()
        gc.freeze()
        self.notifier.ready("links up")
        self._event("links_up")
        sub = self.listen_for_commands() if self.session is not None else None
        if start and self._stop_why is None:
            self.command(Command.START)
        tasks = [
            asyncio.create_task(self._mocap_task(), name="mocap"),
            asyncio.create_task(self._events_task(), name="events"),
            asyncio.create_task(self._vehicle_loop(), name="vehicle"),
            asyncio.create_task(
                run_periodic(
                    self.clock,
                    self.cfg.arm.rate_hz,
                    self._arm_body if self._arm_up else self._no_arm,
                    self.stats["arm"],
                    self._stop,
                    max_errors=1000,
                ),
                name="arm",
            ),
            asyncio.create_task(
                run_periodic(
                    self.clock,
                    self.cfg.telemetry.rate_hz,
                    self._telemetry_body,
                    self.stats["telemetry"],
                    self._stop,
                ),
                name="telemetry",
            ),
            asyncio.create_task(self._watchdog_task(), name="watchdog"),
        ]
        t_end = self._t0 + max_duration_s
        try:
            while not self._stop.is_set():
                await clock_sleep(self.clock, 0.05)
                if self._stop.is_set():
                    break  # stop() was called: tasks ending now are not failures
                if self._stop_why is not None:
                    await self._hand_over(self._stop_why)
                    break
                if self.mission.phase is Phase.DONE:
                    break
                if self.clock.now() > t_end:
                    self._event("timeout", detail=f"run exceeded {max_duration_s:.0f} s")
                    self._stop_why = "duration"
                    await self._hand_over(self._stop_why)
                    break
                dead = [tk for tk in tasks if tk.done()]
                for tk in dead:
                    exc = tk.exception() if not tk.cancelled() else None
                    if tk.get_name() == "watchdog" and exc is None:
                        tasks.remove(tk)
                        continue
                    self._event("task_died", task=tk.get_name(), error=repr(exc))
                    raise RuntimeError(f"task {tk.get_name()} died: {exc!r}")
        finally:
            self._stop.set()
            for tk in tasks:
                tk.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            for tk in list(self._bg):
                tk.cancel()
            await asyncio.gather(*self._bg, return_exceptions=True)
            if sub is not None:
                with contextlib.suppress(Exception):
                    sub.undeclare()
            self.notifier.stopping()
            if not self._handed_over and self.mission.phase is not Phase.DONE:
                # a crash or a cancelled run: the vehicle is not left in OFFBOARD without us
                with contextlib.suppress(Exception):
                    await self._hand_over(self._stop_why or "run ended")
            self._flush_transitions()
            outcome = self.mission.outcome or f"stopped in {self.mission.phase.value}"
            stopped = self._stop_why is not None or self.mission.phase is not Phase.DONE
            self.exit_status = exit_code(self.mission.phase, outcome, stopped)
            self._event(
                "outcome",
                outcome=outcome,
                exit_code=int(self.exit_status),
                loops={k: s.as_dict() for k, s in self.stats.items()},
            )
            for closer in (self.arm.close, self.mocap.close, self.vehicle.close):
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(closer(), timeout=2.0)
        return outcome


# ---------------------------------------------------------------------- construction from config
def build_drivers(
    cfg: Config, clock: Clock, stack: ControlStack, zenoh_session: Any = None
) -> tuple[Vehicle, Arm, Mocap]:
    """Drivers named in the config, through the registry (no backend imported until named)."""
    from drivers import registry

    v, a, m = cfg.vehicle, cfg.arm, cfg.mocap
    thrust = stack.thrust

    def thrust_map(F_N: float) -> float:
        return thrust.to_normalized(F_N).thrust_norm

    vkw: dict[str, Any] = dict(
        url=v.url,
        clock=clock,
        thrust_curve=thrust_map,
        setpoint_rate_hz=v.setpoint_rate_hz,
        vision_rate_hz=v.vision_rate_hz,
        heartbeat_timeout_s=v.heartbeat_timeout_s,
    )
    if v.backend == "pymavlink":
        vkw["baud"] = v.baud
        if v.signing:
            from drivers.vehicle.signing import read_key_file

            vkw["signing_key"] = read_key_file(v.signing_key_file)
            vkw["signing_link_id"] = v.signing_link_id
    vehicle = registry.create("vehicle", v.backend, **vkw)
    if a.backend == "dynamixel":
        arm = registry.create(
            "arm",
            "dynamixel",
            port=a.port,
            baudrate=a.baud,
            joint_ids=a.joint_ids,
            gripper_id=a.gripper_id,
            directions=a.directions,
            zero_offsets=a.zero_offsets_rad,
            watchdog_s=a.watchdog_ms / 1000.0,
            q_min=stack.arm.q_lower,
            q_max=stack.arm.q_upper,
            dq_max=stack.arm.dq_max,
            clock=clock,
        )
    else:
        arm = registry.create(
            "arm", "can", channel=a.can_channel, interface=a.can_interface, clock=clock
        )
    bodies = {
        m.vehicle_body: {"r_po_B": list(m.vehicle_pivot_B)},
        m.target_body: {"r_po_B": list(m.target_pivot_T)},
    }
    mocap = registry.create(
        "mocap",
        m.backend,
        bodies=bodies,
        mode=m.mode,
        connect=m.connect,
        listen=m.listen,
        session=zenoh_session,
        up_axis=m.up_axis,
        yaw_align=math.radians(m.yaw_offset_deg),
        clock=clock,
        stale_after_s=cfg.failsafe.mocap_stale_s,
        gate=GateConfig(
            workspace_min_I=m.workspace_min_I,
            workspace_max_I=m.workspace_max_I,
            max_latency_s=m.max_latency_s,
            max_speed_mps=m.max_speed_mps,
        ),
    )
    return vehicle, arm, mocap


def open_zenoh_session(cfg: Config, lockstep: bool = False) -> zenoh.Session:
    """The bridge's Zenoh session from ``[mocap]``: its mode and endpoints over the session
    file ``zenoh_config`` (mutual TLS in the lab), when one is named. ``lockstep``: the bridge
    follows a SITL world's clock (its links never close for slowness)."""
    from drivers.zenoh_session import LOCKSTEP_EXTRA, open_session

    m = cfg.mocap
    return open_session(m.mode, m.listen, m.connect, LOCKSTEP_EXTRA if lockstep else None,
                        config_file=m.zenoh_config or None)


def open_run_log(cfg: Config, tag: str, header: dict[str, Any], publish: Any = None) -> RunLog:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = Path(cfg.telemetry.log_dir) / f"{tag}-{stamp}.jsonl"
    return RunLog(
        path,
        {"config": cfgmod.to_dict(cfg), "version": __version__, **header},
        publish=publish,
        key_prefix=cfg.telemetry.key_prefix,
        mcap_path=path.with_suffix(".mcap") if cfg.telemetry.mcap else None,
        live=live_view(cfg),
    )


def live_view(cfg: Config) -> Any:
    """The live Foxglove view the config asks for (``telemetry.foxglove_ws``), or None."""
    if not cfg.telemetry.foxglove_ws:
        return None
    from bridge.app.foxglove_live import FoxgloveLive

    return FoxgloveLive(cfg.telemetry.foxglove_ws)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="aerograsp run", description="Run the bridge service with a config file."
    )
    ap.add_argument("--config", required=True, help="TOML config (see deploy/nuc.toml)")
    ap.add_argument("--check", action="store_true", help="validate the config and exit")
    ap.add_argument(
        "--start",
        action="store_true",
        help="start the mission without waiting for an operator command",
    )
    ap.add_argument(
        "--duration", type=positive_float, default=math.inf,
        help="stop after this many seconds (default: run until the mission ends)",
    )  # fmt: skip
    ap.add_argument(
        "--sim-clock",
        action="store_true",
        help="SITL only: run on the world's sim clock, followed over the mocap Zenoh session "
        "(start the world with `aerograsp world --lockstep`); never on hardware",
    )
    ap.add_argument("-v", "--verbose", action="store_true", help="log INFO (default WARNING)")
    a = ap.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if a.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    try:
        cfg = cfgmod.load(a.config)
        if cfg.vehicle.signing:
            from drivers.vehicle.signing import read_key_file

            read_key_file(cfg.vehicle.signing_key_file)
    except ConfigError as e:
        print(f"aerograsp run: {e}", file=sys.stderr)
        return int(ExitCode.USAGE)
    if a.check:
        print(f"{a.config}: valid")
        return 0
    try:
        return asyncio.run(_run(cfg, start=a.start, duration=a.duration, sim_clock=a.sim_clock))
    except ConfigError as e:
        print(f"aerograsp run: {e}", file=sys.stderr)
        return 2
    except AerograspError as e:
        # a device or link that is not there (yet): non-zero, so systemd restarts the service
        print(f"aerograsp run: {e}", file=sys.stderr)
        return 1


async def _run(cfg: Config, start: bool, duration: float, sim_clock: bool = False) -> int:
    from drivers.simclock import SimClockFollower, follow_sim_clock
    stack = ControlStack(cfg)
    session = open_zenoh_session(cfg, lockstep=sim_clock)
    follower: SimClockFollower | None = None
    try:
        clock: Clock = MonotonicClock()
        if sim_clock:
            try:
                follower = await follow_sim_clock(session)
            except DeviceTimeout as e:
                print(f"aerograsp run: --sim-clock: {e} (is the world running, on this Zenoh?)")
                return int(ExitCode.USAGE)
            clock = follower
        vehicle, arm, mocap = build_drivers(cfg, clock, stack, session)
        run_log = open_run_log(cfg, "run", {}, publish=lambda k, b: session.put(k, b))
        svc = Service(
            cfg,
            vehicle=vehicle,
            arm=arm,
            mocap=mocap,
            stack=stack,
            clock=clock,
            run_log=run_log,
            zenoh_session=session,
        )
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, svc.request_stop, sig.name)
        try:
            outcome = await svc.run(start=start, max_duration_s=duration)
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
            run_log.close()  # also when a link fails: the MCAP file gets its summary
        code = svc.exit_status if svc.exit_status is not None else ExitCode.CRASH
        print(f"outcome: {outcome}  exit: {int(code)} ({code.name.lower()})  log: {run_log.path}")
        return int(code)
    finally:
        if follower is not None:
            follower.close()
        session.close()  # type: ignore[no-untyped-call]
