"""The bridge's backend for arms built from MIT-mode CAN actuators (registered arm ``"can"``).

Joint ``k`` is the actuator with CAN id ``motor_ids[k]``; ``q_k = direction_k · (p − zero_offset_k)``.
Velocity control on an impedance-controlled actuator: each cycle integrates a position reference
``p_ref += dq·dt`` (kept within ``max_lead_rad`` of the measured angle so a blocked joint cannot
wind up) and sends ``(p_ref, dq, kp, kd, 0)``; ``kp = 0`` gives pure velocity damping. The
gripper actuator gets a position command whose lead is capped so that ``kp·lead`` never exceeds
the torque limit (the MIT protocol has no current limit of its own).

Bus: any python-can interface (``socketcan`` on the vehicle with ``can0`` at 1 Mbit/s, the
defaults of :mod:`drivers.arm.settings`; ``virtual`` in tests); received frames reach the event
loop through ``can.Notifier``.

Joint limits as the Dynamixel backend's: goal rates are clamped to ``dq_max`` and zeroed when the
next cycle would carry a joint past ``q_min``/``q_max`` [rad, model convention]
(:func:`drivers.arm.limits.limit_rates`). The actuators have no velocity limit of their own
(the MIT protocol's range is the encoding's, tens of rad/s), hence the default ``dq_max``
of :data:`DEFAULT_DQ_MAX_RAD_S` when none is given; the service gives the arm model's.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Sequence
from typing import Any

import can
import numpy as np

from bridge.clock import Clock, MonotonicClock
from bridge.errors import ConfigError, DeviceTimeout, InvalidInputError, LinkError, ProtocolError
from bridge.types import F64, ArmState, Stamp
from drivers.arm.base import N_JOINTS, Arm, ArmSection
from drivers.arm.can import protocol as mit
from drivers.arm.dynamixel.control_table import GripperGeometry
from drivers.arm.limits import joint_calibration, joint_vector, limit_rates
from drivers.arm.settings import ARM_DEFAULTS
from drivers.registry import register

#: [rad/s] joint rate limit when neither the caller nor the arm model gives one
DEFAULT_DQ_MAX_RAD_S = 3.0


@register("arm", "can")
class CanArm(Arm):
    def __init__(
        self,
        channel: str = ARM_DEFAULTS.can_channel,
        interface: str = ARM_DEFAULTS.can_interface,
        *,
        bitrate: int | None = None,
        motor_ids: Sequence[int] = ARM_DEFAULTS.joint_ids,
        gripper_id: int | None = ARM_DEFAULTS.gripper_id,
        master_id: int = 0,
        limits: mit.MitLimits | None = None,
        directions: Sequence[float] | None = None,
        zero_offsets: Sequence[float] | None = None,
        q_min: Sequence[float] | float | None = None,
        q_max: Sequence[float] | float | None = None,
        dq_max: Sequence[float] | float | None = None,
        kp: float = 20.0,
        kd: float = 1.0,
        max_lead_rad: float = 0.2,
        gripper: GripperGeometry | None = None,
        gripper_kp: float = 5.0,
        gripper_kd: float = 0.05,
        gripper_torque_limit_Nm: float = 0.6,
        torque_constant_Nm_per_A: float = 1.0,
        timeout_s: float = 0.02,
        retries: int = 1,
        clock: Clock | None = None,
    ) -> None:
        super().__init__()
        if len(motor_ids) != N_JOINTS or len(set(motor_ids)) != N_JOINTS:
            raise ConfigError(f"motor_ids must be {N_JOINTS} distinct ids, got {motor_ids!r}")
        if gripper_id is not None and gripper_id in motor_ids:
            raise ConfigError("gripper_id collides with a joint's motor id")
        if master_id in motor_ids or master_id == gripper_id:
            raise ConfigError(f"master_id {master_id} collides with an actuator id")
        self.channel, self.interface, self.bitrate = channel, interface, bitrate
        self.motor_ids = tuple(int(i) for i in motor_ids)
        self.gripper_id = gripper_id
        self.all_ids = self.motor_ids + ((gripper_id,) if gripper_id is not None else ())
        self.master_id = master_id
        self.lim = limits or mit.MitLimits()
        self.directions, self.zero_offsets, self.q_min, self.q_max = joint_calibration(
            directions, zero_offsets, q_min, q_max
        )
        self.dq_max = joint_vector(dq_max, DEFAULT_DQ_MAX_RAD_S, "dq_max")  # [rad/s]
        self.kp, self.kd = kp, kd
        self.max_lead = max_lead_rad
        self.gripper_geometry = gripper or GripperGeometry()
        self.gripper_kp, self.gripper_kd = gripper_kp, gripper_kd
        self.gripper_torque_limit = gripper_torque_limit_Nm
        self.kt = torque_constant_Nm_per_A
        self.timeout_s = timeout_s
        self.retries = retries
        self.clock: Clock = clock or MonotonicClock()
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._reader: can.AsyncBufferedReader | None = None
        self._lock = asyncio.Lock()
        self._p_ref = np.zeros(N_JOINTS)  # actuator angles
        self._t_last: float | None = None
        self._fb: dict[int, mit.MitFeedback] = {}
        self._gripper_goal: float | None = None  # actuator angle
        self.last_state: ArmState | None = None
        self.timeouts = 0
        self.retried = 0
        self.bad_frames = 0

    @classmethod
    def from_config(
        cls,
        section: ArmSection,
        *,
        clock: Clock | None = None,
        q_min: Any = None,
        q_max: Any = None,
        dq_max: Any = None,
    ) -> CanArm:
        """The backend from its config section (``[arm]``: channel, interface, the joints' and
        the gripper's actuator ids, directions and zero offsets) and the arm model's joint
        limits, enforced as the Dynamixel backend does."""
        return cls(
            section.can_channel, section.can_interface, motor_ids=section.joint_ids,
            gripper_id=section.gripper_id, directions=section.directions,
            zero_offsets=section.zero_offsets_rad, q_min=q_min, q_max=q_max, dq_max=dq_max,
            clock=clock,
        )  # fmt: skip

    # --- bus ------------------------------------------------------------------------------------

    def _send(self, can_id: int, data: bytes) -> None:
        assert self._bus is not None
        try:
            self._bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        except can.CanError as e:
            raise LinkError(f"CAN send to {can_id} failed: {e}") from e

    async def _exchange(self, frames: Sequence[tuple[int, bytes]], what: str) -> None:
        """Send frames, wait for one feedback per addressed actuator (retry on timeout)."""
        assert self._reader is not None
        want = {i for i, _ in frames}
        for attempt in range(self.retries + 1):
            if attempt:
                self.retried += 1
            while True:  # drop late replies of an earlier exchange
                try:
                    self._reader.buffer.get_nowait()
                except asyncio.QueueEmpty:
                    break
            for i, d in frames:
                self._send(i, d)
            got: set[int] = set()
            loop = asyncio.get_running_loop()
            deadline = loop.time() + self.timeout_s
            while got != want:
                remaining = deadline - loop.time()
                if remaining <= 0:
                    break
                try:
                    msg = await asyncio.wait_for(self._reader.get_message(), remaining)
                except TimeoutError:
                    break
                if msg.arbitration_id != self.master_id or len(msg.data) not in (6, 8):
                    continue
                try:
                    fb = mit.decode_feedback(bytes(msg.data), self.lim)
                except ProtocolError:
                    self.bad_frames += 1
                    continue
                if fb.motor_id in want:
                    self._fb[fb.motor_id] = fb
                    got.add(fb.motor_id)
            if got == want:
                return
            self.timeouts += 1
        raise DeviceTimeout(
            f"CAN {what}: no feedback from {sorted(want - got)} after {self.retries} retries"
        )

    async def _connect(self) -> None:
        kw: dict[str, Any] = {"interface": self.interface, "channel": self.channel}
        if self.bitrate is not None:
            kw["bitrate"] = self.bitrate
        try:
            self._bus = can.Bus(**kw)
        except (can.CanError, OSError, ValueError) as e:
            raise LinkError(f"cannot open CAN {self.interface}:{self.channel}: {e}") from e
        self._reader = can.AsyncBufferedReader()
        self._notifier = can.Notifier(self._bus, [self._reader], loop=asyncio.get_running_loop())
        try:
            async with self._lock:
                await self._exchange([(i, mit.ENTER_MOTOR_MODE) for i in self.all_ids], "enter")
                # hold where we are: first command is the present angle, zero rate
                self._p_ref = np.array([self._fb[i].p for i in self.motor_ids])
                await self._exchange(self._joint_frames(np.zeros(N_JOINTS)), "hold")
                if self.gripper_id is not None:
                    self._gripper_goal = self._fb[self.gripper_id].p
            self._t_last = self.clock.now()
        except BaseException:
            await self._close()
            raise

    async def _close(self) -> None:
        if self._bus is None:
            return
        with contextlib.suppress(Exception):
            for i in self.all_ids:
                self._send(i, mit.EXIT_MOTOR_MODE)
        if self._notifier is not None:
            self._notifier.stop()
        self._bus.shutdown()
        self._bus = None
        self._notifier = None

    # --- cycle ----------------------------------------------------------------------------------
    def _joint_frames(self, dq_act: F64) -> list[tuple[int, bytes]]:
        out = []
        for k, i in enumerate(self.motor_ids):
            cmd = mit.MitCommand(float(self._p_ref[k]), float(dq_act[k]), self.kp, self.kd, 0.0)
            out.append((i, mit.encode_command(cmd, self.lim)))
        if self.gripper_id is not None and self._gripper_goal is not None:
            out.append((self.gripper_id, self._gripper_frame()))
        return out

    def _gripper_frame(self) -> bytes:
        assert self.gripper_id is not None and self._gripper_goal is not None
        p = self._fb[self.gripper_id].p if self.gripper_id in self._fb else self._gripper_goal
        lead = self.gripper_torque_limit / self.gripper_kp if self.gripper_kp > 0 else math.inf
        target = p + max(-lead, min(lead, self._gripper_goal - p))
        return mit.encode_command(
            mit.MitCommand(target, 0.0, self.gripper_kp, self.gripper_kd, 0.0), self.lim
        )

    async def _cycle(self, dq_goal: F64) -> ArmState:
        if self._bus is None:
            raise LinkError("arm is not connected")
        async with self._lock:
            now = self.clock.now()
            dt = 0.0 if self._t_last is None else min(0.05, max(0.0, now - self._t_last))
            self._t_last = now
            dq = np.clip(dq_goal, -self.dq_max, self.dq_max)
            st = self.last_state
            if st is not None:
                dq = limit_rates(st.q, st.dq, dq, self.q_min, self.q_max, dt)
            dq_act = self.directions * dq
            if self.motor_ids[0] in self._fb:
                p_meas = np.array([self._fb[i].p for i in self.motor_ids])
                self._p_ref = np.clip(
                    self._p_ref + dq_act * dt, p_meas - self.max_lead, p_meas + self.max_lead
                )
            await self._exchange(self._joint_frames(dq_act), "cycle")
            st = self._state(self.clock.now())
            self.last_state = st
            return st

    def _state(self, t: float) -> ArmState:
        fb = [self._fb[i] for i in self.motor_ids]
        p = np.array([f.p for f in fb])
        q = self.directions * (p - self.zero_offsets)
        dq = self.directions * np.array([f.v for f in fb])
        cur = self.directions * np.array([f.t for f in fb]) / self.kt
        g_pos = g_cur = 0.0
        if self.gripper_id is not None and self.gripper_id in self._fb:
            g = self._fb[self.gripper_id]
            g_pos = self.gripper_geometry.opening_m(g.p)
            g_cur = g.t / self.kt
        errs = tuple(self._fb[i].error if i in self._fb else 0 for i in self.all_ids)
        return ArmState(Stamp(t, t), q, dq, cur, g_pos, g_cur, errs)

    async def _set_gripper(self, opening_m: float, current_limit_A: float | None) -> None:
        if self.gripper_id is None:
            raise ConfigError("this arm has no gripper actuator")
        if self._bus is None:
            raise LinkError("arm is not connected")
        if opening_m > self.gripper_geometry.max_opening_m * (1.0 + 1e-9):
            raise InvalidInputError(
                f"gripper opening {opening_m} m exceeds {self.gripper_geometry.max_opening_m} m"
            )
        if current_limit_A is not None:
            if not math.isfinite(current_limit_A) or current_limit_A <= 0:
                raise InvalidInputError(f"gripper current limit must be > 0, got {current_limit_A}")
            self.gripper_torque_limit = min(self.lim.t_max, current_limit_A * self.kt)
        async with self._lock:
            self._gripper_goal = self.gripper_geometry.angle_rad(opening_m)
            await self._exchange([(self.gripper_id, self._gripper_frame())], "gripper")

    @property
    def gripper_opening_m(self) -> float:
        return self.last_state.gripper_pos if self.last_state else math.nan

    @property
    def gripper_current_A(self) -> float:
        return self.last_state.gripper_current_A if self.last_state else math.nan

    def _grasp_detected(self, fraction: float, still_rad_s: float) -> bool:
        """|torque| ≥ fraction × the gripper's torque limit and its actuator still, in the last
        feedback."""
        if self.gripper_id is None or self.gripper_id not in self._fb:
            return False
        fb = self._fb[self.gripper_id]
        return abs(fb.t) >= fraction * self.gripper_torque_limit and abs(fb.v) < still_rad_s

    async def _reboot(self, servo_index: int) -> None:
        """Exit and re-enter motor mode (clears latched faults on MIT firmwares)."""
        if not 0 <= servo_index < len(self.all_ids):
            raise InvalidInputError(f"servo index {servo_index} out of 0..{len(self.all_ids) - 1}")
        if self._bus is None:
            raise LinkError("arm is not connected")
        i = self.all_ids[servo_index]
        async with self._lock:
            await self._exchange([(i, mit.EXIT_MOTOR_MODE)], "exit")
            await self._exchange([(i, mit.ENTER_MOTOR_MODE)], "enter")
            if i in self.motor_ids:
                self._p_ref[self.motor_ids.index(i)] = self._fb[i].p
            else:
                self._gripper_goal = self._fb[i].p
