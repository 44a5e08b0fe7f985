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
from dataclasses import dataclass, field, replace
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
from bridge.app.lifecycle import (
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
from bridge.app.observation import (
    ControlFacts,
    FcSamples,
    GripperFacts,
    ObservationInputs,
    ObservationParams,
    gripper_settled,
    newest,
    observe,
)
from bridge.app.sdnotify import SdNotifier
from bridge.app.telemetry import RunLog
from bridge.clock import Clock, MonotonicClock
from bridge.clock import sleep as clock_sleep
from bridge.clock import wait_for as clock_wait_for
from bridge.core.arm_control import gripper_close, gripper_open
from bridge.core.blind_descent import BlindDescentParams, BlindSamples, BlindState, blind_step
from bridge.core.estimator import VehicleEstimator
from bridge.core.frames import euler_zyx, quat_to_rot
from bridge.core.target_estimator import TargetEstimator
from bridge.errors import AerograspError, ConfigError, DeviceTimeout
from bridge.types import ArmState, FlightMode, LandedState, RigidBodyPose
from drivers.arm.base import Arm
from drivers.mocap.base import Mocap
from drivers.vehicle.base import Vehicle

log = logging.getLogger("aerograsp.service")
IMU_FRESH_S = 0.05  # [s] an accelerometer sample older than this does not extrapolate the estimate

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
        self.obs_params = ObservationParams.from_config(cfg)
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
        self._blind = BlindState()
        self.blind_params = BlindDescentParams(cfg.failsafe.touchdown_decel_mps2)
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
        imu = self.vehicle.telemetry.imu
        f_B = None
        fresh = imu is not None and 0.0 <= t - imu.stamp.t_local < IMU_FRESH_S
        if self.cfg.vehicle.imu_extrapolation and fresh and imu is not None:
            f_B = imu.acc_B
        try:
            st = self.est.state_at(max(t, self.est.t_latest), specific_force_B=f_B)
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

    def _newest(self, name: str, t_estimator: float) -> float:
        """The newest valid pose time of ``name``: the backend's or the estimator's [s]."""
        p = self.mocap.latest(name)
        return newest(
            p.stamp.t_local if p is not None and p.tracking_valid else math.nan, t_estimator
        )

    def _observation_inputs(self, t: float, veh: VehicleView | None) -> ObservationInputs:
        """This cycle's samples for :func:`~bridge.app.observation.observe`."""
        tel = self.vehicle.telemetry
        att = tel.attitude
        v, a = self.s.vcmd, self.s.acmd
        gripper = GripperFacts(self.s.gripper_closed, self.s.gripper_closed_since)
        if gripper_settled(t, gripper, self.obs_params.grasp_settle_s):
            gripper = replace(gripper, grasp_detected=self.arm.grasp_detected())
        return ObservationInputs(
            t=t,
            phase=self.mission.phase,
            fc=FcSamples(
                heartbeat_t=tel.last_heartbeat_local,
                attitude_t=att.stamp.t_local if att is not None else math.nan,
                q_IB=att.q_IB if att is not None else None,
                status=tel.status,
                battery_remaining=tel.battery.remaining if tel.battery is not None else math.nan,
            ),
            p_b_I=veh.p_I if veh is not None else None,
            q_IB=veh.q_IB if veh is not None else None,
            vehicle_pose_t=self._newest(self.cfg.mocap.vehicle_body, self.s.vehicle_pose_t),
            target_pose_t=self._newest(self.cfg.mocap.target_body, self.s.target_pose_t),
            mocap_yaw_rad=self.s.mocap_yaw,
            arm_state=self.s.arm_state,
            arm_state_t=self.s.arm_state_t,
            gripper=gripper,
            control=ControlFacts(
                tracking_error_m=v.tracking_error_m if v is not None else 0.0,
                at_takeoff_altitude=bool(v and v.at_takeoff_altitude),
                in_omega=bool(v and v.in_omega),
                arm_at_goal=bool(a and a.arm_at_goal),
                grasp_aligned=bool(a and a.grasp_aligned),
                touchdown=self.stack.touchdown,
            ),
            seen_offboard=self.s.seen_offboard,
            handing_over=self.s.handing_over,
        )

    def _observe(self, t: float, veh: VehicleView | None) -> Observation:
        obs = observe(self._observation_inputs(t, veh), self.obs_params)
        self.s.seen_offboard = self.s.seen_offboard or obs.offboard
        for f in obs.failsafes:
            if f.kind.value not in self._failsafes_seen:
                self._failsafes_seen.add(f.kind.value)
                phase = self.mission.phase.value
                self._event("failsafe", failsafe=f.kind.value, detail=f.detail, phase=phase)
        return obs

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
        """Velocity [m/s, NED] without mocap (:func:`bridge.core.blind_descent.blind_step`)."""
        tel = self.vehicle.telemetry
        lp, imu, att = tel.local_position, tel.imu, tel.attitude
        samples = BlindSamples(
            t=t,
            dt=dt,
            v_mocap_I=veh.v_I,
            fc_v_I=lp.v_I if lp is not None else None,
            fc_v_t=lp.stamp.t_local if lp is not None else math.nan,
            imu_f_B=imu.acc_B if imu is not None else None,
            imu_t=imu.stamp.t_local if imu is not None else math.nan,
            q_IB=att.q_IB if att is not None else None,
        )
        self._blind, v = blind_step(self._blind, samples, self.blind_params)
        return v

    async def _vehicle_loop(self) -> None:
        v = self.cfg.vehicle
        if v.cycle_on_mocap:
            await run_triggered(
                self.clock,
                v.setpoint_rate_hz,
                self._vehicle_body,
                self.stats["vehicle"],
                self._stop,
                self._fresh_pose,
            )
        else:
            await run_periodic(
                self.clock,
                v.setpoint_rate_hz,
                self._vehicle_body,
                self.stats["vehicle"],
                self._stop,
            )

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
            self._blind = BlindState()
        cmd = self.stack.vehicle_step(
            t, dt, intent, veh, tgt, obs.landed, acc_z, v_blind, self._blind.impact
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
    """Drivers named in the config, through the registry (no backend imported until named): each
    backend builds itself from its section; what is not in the section comes as context."""
    from drivers import registry

    thrust = stack.thrust

    def thrust_map(F_N: float) -> float:
        return thrust.to_normalized(F_N).thrust_norm

    vehicle = registry.from_config("vehicle", cfg.vehicle, clock=clock, thrust_curve=thrust_map)
    arm = registry.from_config(
        "arm", cfg.arm, clock=clock,
        q_min=stack.arm.q_lower, q_max=stack.arm.q_upper, dq_max=stack.arm.dq_max,
    )  # fmt: skip
    mocap = registry.from_config(
        "mocap", cfg.mocap, clock=clock, session=zenoh_session,
        stale_after_s=cfg.failsafe.mocap_stale_s,
    )  # fmt: skip
    return vehicle, arm, mocap


def open_zenoh_session(cfg: Config, lockstep: bool = False) -> zenoh.Session:
    """The bridge's Zenoh session from ``[mocap]``: its mode and endpoints over the session
    file ``zenoh_config`` (mutual TLS in the lab), when one is named. ``lockstep``: the bridge
    follows a SITL world's clock (its links never close for slowness)."""
    from drivers.zenoh_session import LOCKSTEP_EXTRA, open_session

    m = cfg.mocap
    return open_session(
        m.mode,
        m.listen,
        m.connect,
        LOCKSTEP_EXTRA if lockstep else None,
        config_file=m.zenoh_config or None,
    )


def open_run_log(
    cfg: Config,
    tag: str,
    header: dict[str, Any],
    publish: Any = None,
    clock: Clock | None = None,
    mocap: Any = None,
) -> RunLog:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = Path(cfg.telemetry.log_dir) / f"{tag}-{stamp}.jsonl"
    return RunLog(
        path,
        {"config": cfgmod.to_dict(cfg), "version": __version__, **header},
        publish=publish,
        key_prefix=cfg.telemetry.key_prefix,
        mcap_path=path.with_suffix(".mcap") if cfg.telemetry.mcap else None,
        live=live_view(cfg, clock, mocap),
    )


def live_view(cfg: Config, clock: Clock | None = None, mocap: Any = None) -> Any:
    """The live views the config asks for, or None: Foxglove (``telemetry.foxglove_ws``) and
    ROS 2 (``[ros2]``, stamped on ``clock``, mocap poses from ``mocap``)."""
    fox: Any = None
    if cfg.telemetry.foxglove_ws:
        from bridge.app.foxglove_live import FoxgloveLive

        fox = FoxgloveLive(cfg.telemetry.foxglove_ws)
    ros: Any = None
    if cfg.ros2.enable:
        from bridge.app.ros2_live import open_ros2_live

        try:
            ros = open_ros2_live(cfg, clock or MonotonicClock(), mocap)
        except BaseException:
            if fox is not None:
                fox.close()
            raise
    if fox is None or ros is None:
        return fox if ros is None else ros
    from bridge.app.telemetry import LiveFanout

    return LiveFanout(fox, ros)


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
        run_log = open_run_log(
            cfg, "run", {}, publish=lambda k, b: session.put(k, b), clock=clock, mocap=mocap
        )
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
