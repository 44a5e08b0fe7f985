"""A real :class:`~bridge.app.service.Service` on small in-process drivers and virtual time.

- :class:`AutoClock` — the service's injected clock. Time stands still while anything on the
  event loop can run; once every task sleeps on the clock (or waits for data), it jumps to the
  earliest deadline. A mission of tens of sim seconds then takes well under a second of wall
  time and is the same run on an idle and on a loaded machine.
- :class:`FakeWorld` — a point-mass vehicle whose flight controller follows attitude setpoints
  at once (thrust [N] along −z_B, gravity :data:`~bridge.core.params.G0`), standing on its gear
  on a flat floor; a PX4-like commander (arming on the ground only, OFFBOARD only while setpoints
  stream, offboard loss → Land, auto-disarm after landing); the FC's telemetry streams and the
  mocap poses of the vehicle and of a static target. Faults: :attr:`FakeWorld.fc_link_up`,
  :attr:`FakeWorld.mocap_vehicle_visible`.
- :class:`FakeVehicle`, :class:`FakeArm`, :class:`FakeMocap` — the driver interfaces
  (``drivers.vehicle.base.Vehicle``, ``drivers.arm.base.Arm``, ``drivers.mocap.base.Mocap``)
  implemented on that world: what a backend would put in its telemetry, state and poses, no
  protocol underneath. The arm integrates its goal rates exactly; its gripper closes at a finite
  speed and stalls on an object of :attr:`FakeArm.object_width_m` (None: nothing to grip).
"""

from __future__ import annotations

import asyncio
import gc
import heapq
import itertools
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from bridge.app.config import Config, from_dict
from bridge.app.control_stack import ControlStack
from bridge.app.mission import MissionParams
from bridge.app.sdnotify import SdNotifier
from bridge.app.service import Service
from bridge.core.arm_model import Q_STOW
from bridge.core.frames import euler_zyx, quat_from_euler_zyx, quat_to_rot
from bridge.core.params import G0, HexParams
from bridge.errors import CommandRejected, DeviceTimeout
from bridge.types import (
    F64,
    ArmState,
    AttitudeSample,
    BatterySample,
    FlightMode,
    ImuSample,
    LandedState,
    LocalPositionSample,
    RigidBodyPose,
    Stamp,
    VehicleStatus,
)
from drivers.arm.base import N_JOINTS, Arm
from drivers.mocap.base import Mocap
from drivers.vehicle.base import Vehicle

GEAR_HEIGHT_M = HexParams().gear_height_m  # [m] O above the floor, landed

T = TypeVar("T")

NUC_T0_S = 1000.0  # [s] the clock at the start (not 0: a time mixed up with an age shows)
DEADLINE_EPS_S = 1e-9  # [s] sleepers due this close to a deadline wake with it (float sums)
E3 = np.array([0.0, 0.0, 1.0])


# --------------------------------------------------------------------------- time
class AutoClock:
    """A :class:`bridge.clock.Clock` in virtual time, moved by :meth:`run` (module doc)."""

    def __init__(self, t0: float = NUC_T0_S) -> None:
        self._t = float(t0)
        self._seq = itertools.count()
        self._sleepers: list[tuple[float, int, asyncio.Future[None]]] = []

    def now(self) -> float:
        return self._t

    async def sleep_until(self, t: float) -> None:
        if t <= self._t + DEADLINE_EPS_S:
            await asyncio.sleep(0)
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._sleepers, (t, next(self._seq), fut))
        await fut

    @staticmethod
    async def _settle() -> None:
        """Return once nothing on the event loop can run at the present time."""
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(0)
            if not loop._ready:  # type: ignore[attr-defined]
                return

    async def run(self, aw: Awaitable[T], limit_s: float) -> T:
        """Await ``aw`` while virtual time moves on; :class:`TimeoutError` (``aw`` cancelled)
        when it is not done within ``limit_s`` [s] of virtual time."""
        task = asyncio.ensure_future(aw)
        t_end = self._t + limit_s
        try:
            while True:
                await self._settle()
                if task.done():
                    return task.result()
                while self._sleepers and self._sleepers[0][2].done():
                    heapq.heappop(self._sleepers)  # cancelled sleepers
                if not self._sleepers:
                    raise RuntimeError("nothing sleeps on the clock and the task is not done")
                t_next = self._sleepers[0][0]
                if t_next > t_end:
                    raise TimeoutError(f"not done within {limit_s} s of virtual time")
                self._t = max(self._t, t_next)
                while self._sleepers and self._sleepers[0][0] <= self._t + DEADLINE_EPS_S:
                    _, _, fut = heapq.heappop(self._sleepers)
                    if not fut.done():
                        fut.set_result(None)
        finally:
            if not task.done():
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)

    async def sleep(self, seconds: float) -> None:
        await self.sleep_until(self._t + seconds)


# --------------------------------------------------------------------------- the world
@dataclass
class WorldParams:
    """The fake world's constants (PX4 defaults where PX4 has the rule)."""

    rate_hz: float = 100.0  # physics, mocap and IMU rate
    mass_kg: float = 0.0  # 0: the bridge's own model mass (set by :func:`make_service`)
    floor_z_I: float = -GEAR_HEIGHT_M  # [m] O's height on the gear (NED z)
    target_p_I: tuple[float, float, float] = (0.6, 0.2, -0.52)  # [m] NED, static, near take-off
    target_yaw_rad: float = 0.0
    vehicle_body: str = "hex"  # mocap rigid-body names (set from the config by make_rig)
    target_body: str = "target"
    offboard_loss_s: float = 1.0  # PX4 COM_OF_LOSS_T
    offboard_needs_setpoints_s: float = 0.5  # OFFBOARD is refused without a setpoint this fresh
    land_speed_mps: float = 0.7  # PX4 MPC_LAND_SPEED (Land mode)
    disarm_after_land_s: float = 2.0  # PX4 COM_DISARM_LAND
    heartbeat_hz: float = 1.0
    status_hz: float = 5.0  # EXTENDED_SYS_STATE
    attitude_hz: float = 50.0
    imu_hz: float = 50.0  # HIGHRES_IMU
    local_position_hz: float = 25.0
    battery_remaining: float = 0.9


@dataclass
class Setpoint:
    q_IB: F64
    thrust_N: float
    t: float


@dataclass
class FakeWorld:
    """Vehicle, FC and target on an :class:`AutoClock` (module doc)."""

    clock: AutoClock
    params: WorldParams = field(default_factory=WorldParams)
    p_I: F64 = field(default_factory=lambda: np.zeros(3))
    v_I: F64 = field(default_factory=lambda: np.zeros(3))
    q_IB: F64 = field(default_factory=lambda: quat_from_euler_zyx(0.0, 0.0, 0.0))
    f_B: F64 = field(default_factory=lambda: np.array([0.0, 0.0, -G0]))
    armed: bool = False
    mode: FlightMode = FlightMode.POSCTL
    setpoint: Setpoint | None = None
    fc_link_up: bool = True
    mocap_vehicle_visible: bool = True
    local_position_stream: bool = True  # the FC's LOCAL_POSITION_NED (its own velocity)
    setpoints_received: int = 0
    on_ground: bool = True
    thrust_N: float = 0.0
    _t_on_ground: float = math.nan
    _dv_I: F64 = field(default_factory=lambda: np.zeros(3))  # Δv [m/s] since the last IMU sample
    _dv_t: float = 0.0
    vehicle: FakeVehicle | None = None
    mocap: FakeMocap | None = None
    steps: int = 0
    trace: list[tuple[float, F64, F64]] = field(default_factory=list)  # (t, p_I, v_I) per step

    def __post_init__(self) -> None:
        self.p_I = np.array([0.0, 0.0, self.params.floor_z_I])

    # -- the FC's commander ------------------------------------------------------------------
    def arm(self, arm: bool, force: bool) -> None:
        if arm == self.armed:
            return  # PX4 acknowledges a request for the state it is in
        if arm and not self.on_ground:
            raise CommandRejected("arming refused: not on the ground")
        if not arm and not (self.on_ground or force):
            raise CommandRejected("disarm refused: in the air")
        self.armed = arm
        self.publish_status()

    def set_mode(self, mode: FlightMode) -> None:
        if mode is FlightMode.OFFBOARD:
            sp = self.setpoint
            fresh = self.params.offboard_needs_setpoints_s
            if sp is None or self.clock.now() - sp.t > fresh:
                raise CommandRejected("OFFBOARD refused: no setpoint stream")
        self.mode = mode
        self.publish_status()

    def on_setpoint(self, q_IB: F64, thrust_N: float) -> None:
        if self.fc_link_up:
            self.setpoint = Setpoint(q_IB.copy(), thrust_N, self.clock.now())
            self.setpoints_received += 1

    # -- physics -------------------------------------------------------------------------------
    def _weight_N(self) -> float:
        return self.params.mass_kg * G0

    def _commanded(self, t: float) -> tuple[F64, float] | None:
        """(attitude, thrust) the FC flies, or None when it flies a kinematic auto mode."""
        if not self.armed:
            return self.q_IB, 0.0
        if self.mode is FlightMode.OFFBOARD:
            sp = self.setpoint
            if sp is not None and t - sp.t <= self.params.offboard_loss_s:
                return sp.q_IB, sp.thrust_N
            self.mode = FlightMode.AUTO_LAND  # offboard loss (PX4 COM_OBL_ACT: Land)
        if self.mode in (FlightMode.AUTO_LAND, FlightMode.AUTO_LOITER):
            return None
        return self.q_IB, 0.0  # armed on the ground in a manual mode: idle

    def step(self, dt: float) -> None:
        t = self.clock.now()
        m = self.params.mass_kg
        cmd = self._commanded(t)
        v0 = self.v_I.copy()
        if cmd is None:
            psi = euler_zyx(quat_to_rot(self.q_IB))[2]
            self.q_IB = quat_from_euler_zyx(0.0, 0.0, psi)
            vz = self.params.land_speed_mps if self.mode is FlightMode.AUTO_LAND else 0.0
            self.v_I = np.array([0.0, 0.0, vz])
            self.thrust_N = self._weight_N()
        else:
            q, F = cmd
            self.q_IB = np.asarray(q, dtype=float)
            self.thrust_N = F
            a_I = G0 * E3 - (F / m) * (quat_to_rot(self.q_IB) @ E3)
            self.v_I = self.v_I + a_I * dt
        self.p_I = self.p_I + self.v_I * dt
        floor = self.params.floor_z_I
        self.on_ground = bool(self.p_I[2] >= floor)
        if self.on_ground:  # the gear stops it; friction holds it in place
            self.p_I[2] = floor
            self.v_I = np.zeros(3)
        self.trace.append((t, self.p_I.copy(), self.v_I.copy()))
        self._dv_I += self.v_I - v0
        self._dv_t += dt
        # land detector and auto-disarm
        if self.on_ground and self.armed and self.mode is FlightMode.AUTO_LAND:
            if not math.isfinite(self._t_on_ground):
                self._t_on_ground = t
            elif t - self._t_on_ground >= self.params.disarm_after_land_s:
                self.armed = False
        else:
            self._t_on_ground = math.nan

    def landed_state(self) -> LandedState:
        low_thrust = self.thrust_N < 0.9 * self._weight_N()
        return LandedState.ON_GROUND if self.on_ground and low_thrust else LandedState.IN_AIR

    # -- publishing ----------------------------------------------------------------------------
    def _every(self, hz: float) -> bool:
        n = max(1, round(self.params.rate_hz / hz))
        return self.steps % n == 0

    def publish_status(self) -> None:
        """The FC's state at once (a backend updates it from the command's acknowledgement)."""
        veh = self.vehicle
        if veh is not None and self.fc_link_up:
            t = self.clock.now()
            veh.telemetry.status = VehicleStatus(
                Stamp(t, t), self.armed, self.mode, self.landed_state()
            )

    def publish(self) -> None:
        t = self.clock.now()
        stamp = Stamp(t, t)
        if self.mocap is not None:
            if self.mocap_vehicle_visible:
                pose = RigidBodyPose(
                    self.params.vehicle_body, stamp, self.p_I.copy(), self.q_IB.copy()
                )
                self.mocap.put(pose)
            tgt_q = quat_from_euler_zyx(0.0, 0.0, self.params.target_yaw_rad)
            self.mocap.put(
                RigidBodyPose(
                    self.params.target_body, stamp, np.array(self.params.target_p_I), tgt_q
                )
            )
        veh = self.vehicle
        if veh is None or not self.fc_link_up:
            return
        tel = veh.telemetry
        p = self.params
        if self._every(p.heartbeat_hz):
            tel.last_heartbeat_local = t
        if self._every(p.status_hz) or tel.status is None:
            self.publish_status()
        if self._every(p.attitude_hz):
            tel.attitude = AttitudeSample(stamp, self.q_IB.copy(), np.zeros(3))
        if self._every(p.imu_hz) and self._dv_t > 0.0:
            # PX4's integrated IMU: the mean specific force over the interval (Δv / Δt − g)
            a_I = self._dv_I / self._dv_t
            self.f_B = quat_to_rot(self.q_IB).T @ (a_I - G0 * E3)
            self._dv_I, self._dv_t = np.zeros(3), 0.0
            tel.imu = ImuSample(stamp, self.f_B.copy(), np.zeros(3))
        if self._every(p.local_position_hz) and self.local_position_stream:
            tel.local_position = LocalPositionSample(stamp, self.p_I.copy(), self.v_I.copy())
        if self._every(1.0):
            tel.battery = BatterySample(stamp, 24.0, 10.0, p.battery_remaining)

    async def run(self) -> None:
        """Step and publish at :attr:`WorldParams.rate_hz` on the clock until cancelled."""
        dt = 1.0 / self.params.rate_hz
        t0 = self.clock.now()
        while True:
            self.publish()
            self.steps += 1
            await self.clock.sleep_until(t0 + self.steps * dt)
            self.step(dt)


# --------------------------------------------------------------------------- the drivers
class FakeVehicle(Vehicle):
    """The FC of a :class:`FakeWorld` behind the :class:`Vehicle` interface."""

    def __init__(self, world: FakeWorld) -> None:
        super().__init__()
        self.world = world
        world.vehicle = self
        self.vision_poses = 0
        self.com_offsets = 0
        self.setpoints_sent = 0  # also those a dead link swallowed

    def _link(self) -> None:
        if not self.world.fc_link_up:
            raise DeviceTimeout("no answer from the FC")

    async def _connect(self, timeout: float) -> None:
        pass

    async def _close(self) -> None:
        pass

    async def _arm(self, arm: bool, force: bool = False) -> None:
        self._link()
        self.world.arm(arm, force)

    async def _set_mode(self, mode: FlightMode) -> None:
        self._link()
        self.world.set_mode(mode)

    async def _land(self) -> None:
        self._link()
        self.world.set_mode(FlightMode.AUTO_LAND)

    def _send_attitude_target(self, q: F64, thrust_N: float, yaw_rate: float | None) -> None:
        self.setpoints_sent += 1
        self.world.on_setpoint(q, thrust_N)

    def _send_com_offset(self, r_oc_B: F64) -> None:
        self.com_offsets += 1

    def _send_vision_pose(
        self, t_local: float, p_I: F64, q_IB: F64, pos_var: float, ang_var: float
    ) -> None:
        self.vision_poses += 1


class FakeMocap(Mocap):
    """Poses of a :class:`FakeWorld` behind the :class:`Mocap` interface."""

    def __init__(self, world: FakeWorld) -> None:
        super().__init__()
        world.mocap = self
        self._queue: asyncio.Queue[RigidBodyPose] = asyncio.Queue()
        self._newest: dict[str, RigidBodyPose] = {}

    def put(self, pose: RigidBodyPose) -> None:
        self._newest[pose.name] = pose
        self._queue.put_nowait(pose)

    async def _connect(self) -> None:
        pass

    async def _close(self) -> None:
        pass

    async def _next_pose(self) -> RigidBodyPose:
        return await self._queue.get()

    def _latest(self, name: str) -> RigidBodyPose | None:
        return self._newest.get(name)


class FakeArm(Arm):
    """Seven joints that follow their goal rates exactly and a gripper that closes at
    :attr:`gripper_speed_mps` and stalls on an object of :attr:`object_width_m`, drawing its
    current limit (module doc). :attr:`hardware_error` reports a servo fault."""

    gripper_speed_mps = 0.2  # [m/s] of the opening

    def __init__(self, clock: AutoClock, object_width_m: float | None = 0.06) -> None:
        super().__init__()
        self.clock = clock
        self.object_width_m = object_width_m
        self.q = Q_STOW.copy()
        self.dq = np.zeros(N_JOINTS)
        self.opening_m = 0.12
        self.goal_m = 0.12
        self.current_limit_A = 0.6
        self.hardware_error = False
        self._t_last = math.nan
        self._gripper_rate = 0.0

    async def _connect(self) -> None:
        self._t_last = self.clock.now()

    async def _close(self) -> None:
        pass

    def _stalled(self) -> bool:
        w = self.object_width_m
        return w is not None and self.goal_m < w and self.opening_m <= w + 1e-9

    async def _cycle(self, dq_goal: F64) -> ArmState:
        t = self.clock.now()
        dt = t - self._t_last if math.isfinite(self._t_last) else 0.0
        self._t_last = t
        self.q = self.q + self.dq * dt  # the rates of the last cycle held until now
        self.dq = np.asarray(dq_goal, dtype=float).copy()
        floor = self.object_width_m if self.object_width_m is not None else 0.0
        goal = max(self.goal_m, floor) if self.goal_m < self.opening_m else self.goal_m
        step = max(
            -self.gripper_speed_mps * dt, min(self.gripper_speed_mps * dt, goal - self.opening_m)
        )
        self.opening_m += step
        self._gripper_rate = step / dt if dt > 0 else 0.0
        current = self.current_limit_A if self._stalled() else 0.1 * self.current_limit_A
        errors = (0x20,) + (0,) * 7 if self.hardware_error else (0,) * 8
        return ArmState(
            Stamp(t, t),
            self.q.copy(),
            self.dq.copy(),
            np.zeros(N_JOINTS),
            gripper_pos=self.opening_m,
            gripper_current_A=current,
            hardware_errors=errors,
        )

    async def _set_gripper(self, opening_m: float, current_limit_A: float | None) -> None:
        self.goal_m = opening_m
        if current_limit_A is not None:
            self.current_limit_A = current_limit_A

    async def _reboot(self, servo_index: int) -> None:
        self.hardware_error = False

    def _grasp_detected(self, fraction: float, still_rad_s: float) -> bool:
        current = self.current_limit_A if self._stalled() else 0.1 * self.current_limit_A
        return current >= fraction * self.current_limit_A and abs(self._gripper_rate) < still_rad_s


# --------------------------------------------------------------------------- the rig
#: Mission timings shortened where they only wait (the logic is the same at any length).
FAST_MISSION: dict[str, Any] = {"takeoff_altitude_m": 1.0, "track_settle_s": 0.5, "pull_out_s": 0.5}
#: Loop rates [Hz] of the service under test: half the defaults, the same logic in fewer cycles.
FAST_RATES: dict[str, dict[str, Any]] = {
    "vehicle": {"setpoint_rate_hz": 50.0},
    "arm": {"rate_hz": 50.0},
}


@dataclass
class Rig:
    """A service on fakes (:func:`make_rig`). Inside one ``asyncio.run``: :meth:`start`, then
    :meth:`until` a condition (faults are injected between), :meth:`finish`, :meth:`close`."""

    clock: AutoClock
    world: FakeWorld
    vehicle: FakeVehicle
    arm: FakeArm
    mocap: FakeMocap
    service: Service
    _world_task: asyncio.Task[None] | None = None
    _task: asyncio.Task[str] | None = None

    def events(self, what: str) -> list[dict[str, Any]]:
        return [e for e in self.service.s.events if e["what"] == what]

    def phases(self) -> list[str]:
        """The phases the mission went through, in order (from its transitions)."""
        trs = self.service.mission.transitions
        return [trs[0].src.value, *(tr.dst.value for tr in trs)] if trs else []

    def start(self, *, start_mission: bool = True) -> None:
        loop = asyncio.get_running_loop()
        self._world_task = loop.create_task(self.world.run(), name="world")
        self._task = loop.create_task(self.service.run(start=start_mission), name="service")

    async def until(self, pred: Callable[[], bool], limit_s: float, what: str) -> None:
        """Let virtual time pass until ``pred()`` (checked every 10 ms); AssertionError if the
        service ends first, TimeoutError after ``limit_s`` [s]."""
        task = self._task
        assert task is not None, "start() first"

        async def watch() -> None:
            while not pred() and not task.done():
                await self.clock.sleep(0.01)

        await self.clock.run(watch(), limit_s)
        if not pred():
            outcome = task.result() if not task.cancelled() else "cancelled"
            raise AssertionError(
                f"the service ended ({outcome!r}) before {what}; phases {self.phases()}"
            )

    async def finish(self, limit_s: float) -> str:
        """Let the service run until it returns (TimeoutError after ``limit_s`` [s]); → outcome."""
        assert self._task is not None, "start() first"
        return await self.clock.run(self._task, limit_s)

    async def close(self) -> None:
        for task in (self._task, self._world_task):
            if task is not None and not task.done():
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)
        gc.unfreeze()  # the service freezes what it built for the run; later tests build more


def fast_config(**sections: dict[str, Any]) -> Config:
    """The default config with :data:`FAST_MISSION`, :data:`FAST_RATES` and ``sections``."""
    table: dict[str, dict[str, Any]] = {"mission": dict(FAST_MISSION)}
    for name, keys in FAST_RATES.items():
        table[name] = dict(keys)
    for name, keys in sections.items():
        table.setdefault(name, {}).update(keys)
    return from_dict(table)


def make_rig(
    cfg: Config | None = None,
    mission_params: MissionParams | None = None,
    object_width_m: float | None = 0.06,
) -> Rig:
    """A :class:`Rig`: the world, the three drivers on it and a real :class:`Service`."""
    cfg = cfg or fast_config()
    clock = AutoClock()
    stack = ControlStack(cfg)
    world = FakeWorld(
        clock,
        WorldParams(
            mass_kg=stack.mass(),
            vehicle_body=cfg.mocap.vehicle_body,
            target_body=cfg.mocap.target_body,
        ),
    )
    vehicle, mocap = FakeVehicle(world), FakeMocap(world)
    arm = FakeArm(clock, object_width_m)
    mp = mission_params or MissionParams.from_config(cfg.mission, cfg.lifecycle)
    svc = Service(
        cfg,
        vehicle=vehicle,
        arm=arm,
        mocap=mocap,
        stack=stack,
        clock=clock,
        notifier=SdNotifier(address=""),
        mission_params=mp,
    )
    return Rig(clock, world, vehicle, arm, mocap, svc)
