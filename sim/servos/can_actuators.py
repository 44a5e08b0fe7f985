"""Emulated MIT-mode CAN actuators (the arm built from CAN servos), on a python-can bus.

Each actuator answers ENTER/EXIT/ZERO and command frames addressed to its CAN id with a
feedback frame on ``master_id`` (``drivers.arm.can.protocol``), and integrates
``J·a = τ − b·v − load`` with ``τ = clamp(kp (p_des − p) + kd (v_des − v) + t_ff, ±t_max)``.
Outside motor mode it is limp (τ = 0; where it sags is the world's business).

Same world-facing API as :class:`sim.servos.chain.ServoChain`: ``poll_io()``, ``step(t, dt)``,
``joint_positions()``, ``joint_velocities()``, ``joint_accelerations()``, ``joint_currents()``,
``torque_enabled()``, ``gripper_opening_m()``, ``gripper_current_A()``, ``set_load_torques()``,
``set_joint_state()``, ``set_obstacle_width()``. Actuator angles are the model's joint angles.
:class:`CanActuatorThread` runs it in real time, or on sim time the caller advances, on its own
bus object (a python-can ``virtual`` channel is shared between bus objects of one process).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import can
import numpy as np

from bridge.errors import ProtocolError
from bridge.types import F64
from drivers.arm.can import protocol as mit
from drivers.arm.dynamixel.control_table import GripperGeometry
from sim.servos.runner import RealtimeRunner, run_due_steps

JOINT_IDS = (1, 2, 3, 4, 5, 6, 7)
GRIPPER_ID = 8


@dataclass
class MitActuator:
    can_id: int
    lim: mit.MitLimits
    inertia: float = 0.01  # [kg m²] at the output
    damping: float = 0.05  # [N m s/rad]
    kt: float = 1.0  # [N m/A]
    angle_min: float = -math.inf
    angle_max: float = math.inf
    p: float = 0.0
    v: float = 0.0
    a: float = 0.0
    tau: float = 0.0
    load: float = 0.0
    enabled: bool = False
    cmd: mit.MitCommand | None = None
    stop_angle: float | None = None
    stop_sign: float = -1.0
    offset: float = 0.0  # set by SET_ZERO: reported p = true p − offset

    def step(self, dt: float) -> None:
        if not self.enabled or self.cmd is None:
            self.tau = 0.0
            self.a = 0.0
            self.v = 0.0
            return
        c = self.cmd
        p_rep = self.p - self.offset
        tau = c.kp * (c.p - p_rep) + c.kd * (c.v - self.v) + c.t_ff
        tau = max(-self.lim.t_max, min(self.lim.t_max, tau))
        self.tau = tau
        a = (tau - self.damping * self.v - self.load) / self.inertia
        v = self.v + a * dt  # semi-implicit Euler
        p = self.p + v * dt
        if p < self.angle_min or p > self.angle_max:
            p, v = min(self.angle_max, max(self.angle_min, p)), 0.0
        if self.stop_angle is not None and (p - self.stop_angle) * self.stop_sign > 0.0:
            p, v = self.stop_angle, 0.0
        self.a = (v - self.v) / dt if dt > 0 else 0.0
        self.p, self.v = p, v

    def feedback(self) -> bytes:
        return mit.encode_feedback(
            mit.MitFeedback(self.can_id, self.p - self.offset, self.v, self.tau), self.lim
        )


class CanActuatorSet:
    def __init__(
        self,
        bus: can.BusABC,
        *,
        joint_ids: Sequence[int] = JOINT_IDS,
        gripper_id: int | None = GRIPPER_ID,
        master_id: int = 0,
        limits: mit.MitLimits | None = None,
        q_min: Sequence[float] | None = None,
        q_max: Sequence[float] | None = None,
        gripper: GripperGeometry | None = None,
    ) -> None:
        self.bus = bus
        self.master_id = master_id
        lim = limits or mit.MitLimits()
        lo = list(q_min) if q_min is not None else [-math.pi + 0.05] * len(joint_ids)
        hi = list(q_max) if q_max is not None else [math.pi - 0.05] * len(joint_ids)
        self.joints = [
            MitActuator(i, lim, angle_min=lo[k], angle_max=hi[k]) for k, i in enumerate(joint_ids)
        ]
        self.gripper_geometry = gripper or GripperGeometry()
        g = self.gripper_geometry
        self.gripper: MitActuator | None = None
        if gripper_id is not None:
            self.gripper = MitActuator(
                gripper_id,
                lim,
                inertia=0.002,
                angle_min=min(g.closed_rad, g.open_rad),
                angle_max=max(g.closed_rad, g.open_rad),
                p=g.open_rad,
                stop_sign=-1.0 if g.closed_rad < g.open_rad else 1.0,
            )
        self.actuators = self.joints + ([self.gripper] if self.gripper else [])
        self._by_id = {a.can_id: a for a in self.actuators}
        self.rx_frames = 0
        self.rx_bad = 0

    def handle(self, msg: can.Message) -> None:
        a = self._by_id.get(msg.arbitration_id)
        if a is None or msg.is_extended_id or msg.is_remote_frame:
            return
        data = bytes(msg.data)
        self.rx_frames += 1
        kind = mit.SPECIAL.get(data)
        if kind == "enter":
            a.enabled = True
            a.cmd = None  # limp until the first command, like the firmware's zero command
        elif kind == "exit":
            a.enabled = False
            a.cmd = None
        elif kind == "zero":
            a.offset = a.p
        else:
            try:
                a.cmd = mit.decode_command(data, a.lim)
            except ProtocolError:
                self.rx_bad += 1
                return
        self.bus.send(
            can.Message(arbitration_id=self.master_id, data=a.feedback(), is_extended_id=False)
        )

    def poll_io(self) -> int:
        n = 0
        while True:
            msg = self.bus.recv(0.0)
            if msg is None:
                return n
            self.handle(msg)
            n += 1

    def step(self, t: float, dt: float) -> None:
        for a in self.actuators:
            a.step(dt)

    # --- world API ------------------------------------------------------------------------------
    def joint_positions(self) -> F64:
        return np.array([a.p for a in self.joints])

    def joint_velocities(self) -> F64:
        return np.array([a.v for a in self.joints])

    def joint_accelerations(self) -> F64:
        return np.array([a.a for a in self.joints])

    def joint_currents(self) -> F64:
        return np.array([a.tau / a.kt for a in self.joints])

    def torque_enabled(self) -> np.ndarray:
        return np.array([a.enabled for a in self.actuators], dtype=bool)

    def gripper_opening_m(self) -> float:
        return self.gripper_geometry.opening_m(self.gripper.p) if self.gripper else math.nan

    def gripper_current_A(self) -> float:
        return self.gripper.tau / self.gripper.kt if self.gripper else math.nan

    def set_load_torques(self, tau_Nm: Sequence[float]) -> None:
        for a, t in zip(self.joints, tau_Nm, strict=True):
            a.load = float(t)

    def set_joint_state(self, index: int, q: float, dq: float = 0.0) -> None:
        self.joints[index].p = float(q)
        self.joints[index].v = float(dq)

    def set_obstacle_width(self, width_m: float | None) -> None:
        g = self.gripper
        if g is None:
            return
        g.stop_angle = None if width_m is None else self.gripper_geometry.angle_rad(width_m)
        if g.stop_angle is not None and (g.p - g.stop_angle) * g.stop_sign > 0.0:
            g.p, g.v = g.stop_angle, 0.0  # the object is between the fingers: they rest on it


class CanActuatorThread(RealtimeRunner):
    """Its own bus on ``channel`` (``interface``); steps at ``step_hz`` in real time, or, with
    ``manual_time``, only answers frames while the physics move in :meth:`advance` (see
    :mod:`sim.servos.runner`)."""

    thread_name = "can-actuators"

    def __init__(
        self,
        channel: str,
        interface: str = "virtual",
        step_hz: float = 1000.0,
        *,
        manual_time: bool = False,
        **kwargs: object,
    ) -> None:
        super().__init__(step_hz, manual_time=manual_time)
        self.bus = can.Bus(interface=interface, channel=channel, receive_own_messages=False)
        self.set = CanActuatorSet(self.bus, **kwargs)  # type: ignore[arg-type]

    def _shutdown(self) -> None:
        self.bus.shutdown()

    def _poll(self) -> None:
        self.set.poll_io()

    def _step(self, t: float, dt: float) -> None:
        self.set.step(t, dt)

    def _run(self) -> None:
        manual = self.manual_time
        dt = 1.0 / self.step_hz
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            wait = 0.05 if manual else t0 + (k + 1) * dt - time.monotonic()
            msg = self.bus.recv(max(0.0, wait))
            with self.lock:
                if msg is not None:
                    self.set.handle(msg)
                    self.set.poll_io()
                if not manual:
                    k = run_due_steps(k, t0, dt, self.set.step)
