"""The arm's servo chain behind a real serial port (a pty), speaking DYNAMIXEL Protocol 2.0.

Seven joint servos (IDs 1–7: XM540-W270 at the shoulder, IDs 1–2, XM430-W350 elsewhere) and the
gripper servo (ID 8, XM430-W350), each with a full X-series control table, so the ROBOTIS SDK
and tools work against it unchanged. Clients open :attr:`ServoChain.port` (the pty's slave
path) at any baud rate.

How the SITL world (``sim/world.py``) drives it, all non-blocking and from one thread:

* ``poll_io()`` — read the bytes the host sent, answer them (call it every world step or more);
* ``step(t, dt)`` — integrate the servo models to time ``t`` [s] (e.g. 1 kHz);
* ``joint_positions()``, ``joint_velocities()``, ``joint_accelerations()`` — (7,) arrays in the
  model convention: rad, rad/s, rad/s²; position count 2048 → 0 rad, same direction as the servo;
* ``joint_currents()`` [A], ``torque_enabled()`` (8,) bools (joints then gripper);
* ``gripper_opening_m()``, ``gripper_current_A()``;
* ``set_load_torques(tau)`` — (7,) external torques [N·m] on the joints (gravity, reaction),
  used for the present-current model;
* ``set_joint_state(i, q, dq)`` — the world moves a joint itself, e.g. a joint without torque
  (after REBOOT) sagging under gravity; it is the world's job to integrate that drift;
* ``set_obstacle_width(w)`` — the object between the fingers: the opening cannot go below
  ``w`` [m] (the gripper stalls and its current rises to Goal Current); ``None`` removes it.

:class:`ServoChainThread` runs ``poll_io``/``step`` in a thread for standalone use and tests, in
real time or on sim time that the caller advances (``manual_time``).
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import select
import termios
import time
import tty
from collections.abc import Sequence

import numpy as np

from bridge.errors import ProtocolError
from bridge.types import F64
from drivers.arm.dynamixel import control_table as ct
from drivers.arm.dynamixel import protocol as dxl
from drivers.arm.dynamixel.protocol import ErrorCode, FrameError, Instruction, Packet
from sim.servos.runner import RealtimeRunner, run_due_steps
from sim.servos.servo import SimServo

JOINT_IDS = (1, 2, 3, 4, 5, 6, 7)
GRIPPER_ID = 8
JOINT_MODELS = (
    "XM540-W270",
    "XM540-W270",
    "XM430-W350",
    "XM430-W350",
    "XM430-W350",
    "XM430-W350",
    "XM430-W350",
)
GRIPPER_MODEL = "XM430-W350"
DEFAULT_JOINT_LIMIT = math.pi - 0.05  # [rad] mechanical stops when no limits are given


class ServoChain:
    """Eight servos on one pty. Not thread-safe: one thread calls ``poll_io``/``step``."""

    def __init__(
        self,
        *,
        joint_models: Sequence[str] = JOINT_MODELS,
        gripper_model: str = GRIPPER_MODEL,
        joint_ids: Sequence[int] = JOINT_IDS,
        gripper_id: int = GRIPPER_ID,
        q_min: Sequence[float] | None = None,
        q_max: Sequence[float] | None = None,
        gripper: ct.GripperGeometry | None = None,
        reply_crc_error: bool = True,
        honour_return_delay: bool = True,
        initial_q: Sequence[float] | None = None,
    ) -> None:
        if len(joint_models) != len(joint_ids):
            raise ValueError("one model per joint id")
        n = len(joint_ids)
        lo = list(q_min) if q_min is not None else [-DEFAULT_JOINT_LIMIT] * n
        hi = list(q_max) if q_max is not None else [DEFAULT_JOINT_LIMIT] * n
        self.gripper_geometry = gripper or ct.GripperGeometry()
        self.joints: list[SimServo] = []
        for k, (i, m) in enumerate(zip(joint_ids, joint_models, strict=True)):
            big = m.startswith("XM540") or m.startswith("XH540")
            s = SimServo(
                i,
                ct.MODELS[m],
                inertia_kgm2=0.03 if big else 0.01,
                angle_min=lo[k],
                angle_max=hi[k],
            )
            if initial_q is not None:
                s.angle = float(initial_q[k])
            self.joints.append(s)
        g = self.gripper_geometry
        self.gripper = SimServo(
            gripper_id,
            ct.MODELS[gripper_model],
            inertia_kgm2=0.002,
            angle_min=min(g.closed_rad, g.open_rad),
            angle_max=max(g.closed_rad, g.open_rad),
        )
        self.gripper.stop_sign = -1.0 if g.closed_rad < g.open_rad else 1.0
        self.gripper.angle = g.open_rad
        self.servos: list[SimServo] = [*self.joints, self.gripper]
        self.reply_crc_error = reply_crc_error
        self.honour_return_delay = honour_return_delay
        # SITL lockstep: end each answer with dxl.end_marker (see drivers.arm.dynamixel.protocol)
        self.end_marker = False
        # a servo sees instruction packets only: no longer than a master can send
        self._parser = dxl.PacketParser(dxl.MAX_INSTRUCTION_LENGTH)
        self._out: list[tuple[float, bytes]] = []  # (due time.monotonic(), bytes)
        self.t = 0.0
        self.rx_packets = 0
        self.rx_errors = 0  # every dropped frame or garbage run
        self.rx_crc_errors = 0
        self.tx_dropped = 0
        self._drop_replies = 0  # fault injection: swallow the next n replies
        self._corrupt_replies = 0  # fault injection: flip a CRC byte of the next n replies
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        attrs = termios.tcgetattr(self._slave)
        attrs[3] &= ~termios.ECHO
        termios.tcsetattr(self._slave, termios.TCSANOW, attrs)
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)

    # --- I/O ------------------------------------------------------------------------------------
    def fileno(self) -> int:
        return self._master

    def close(self) -> None:
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def next_due(self) -> float | None:
        """time.monotonic() at which a delayed reply is due, if any."""
        return self._out[0][0] if self._out else None

    def poll_io(self) -> int:
        """Read and answer whatever the host sent; flush due replies. → bytes read."""
        total = 0
        while True:
            try:
                data = os.read(self._master, 4096)
            except BlockingIOError:
                break
            except OSError as e:  # EIO: no client has the slave open
                if e.errno == errno.EIO:
                    break
                raise
            if not data:
                break
            total += len(data)
            now = time.monotonic()
            for ev in self._parser.feed(data):
                if isinstance(ev, FrameError):
                    self.rx_errors += 1
                    self._on_bad_frame(ev, now)
                else:
                    self.rx_packets += 1
                    self._dispatch(ev, now)
                    if self.end_marker and not ev.is_status:
                        self._mark_end(ev, now)
        self._flush()
        return total

    def _mark_end(self, p: Packet, now: float) -> None:
        """Lockstep: close the answer to ``p`` (after its last reply) with the end marker."""
        due = max(now, self._out[-1][0]) if self._out else now
        self._out.append((due, dxl.end_marker(p.encode())))

    def _flush(self) -> None:
        now = time.monotonic()
        while self._out and self._out[0][0] <= now:
            _, b = self._out.pop(0)
            try:
                os.write(self._master, b)
            except (BlockingIOError, OSError):
                self.tx_dropped += 1

    def inject_reply_faults(self, drop: int = 0, corrupt: int = 0) -> None:
        """Fault injection: lose the next ``drop`` replies, garble the CRC of the next
        ``corrupt`` ones (noise on the bus)."""
        self._drop_replies += drop
        self._corrupt_replies += corrupt

    def _send(self, servo: SimServo, pkt: bytes, t_ready: float) -> float:
        """Queue a reply after the servo's return delay; → when the bus is free again."""
        if self._drop_replies:
            self._drop_replies -= 1
            return t_ready
        if self._corrupt_replies:
            self._corrupt_replies -= 1
            pkt = pkt[:-1] + bytes((pkt[-1] ^ 0xA5,))
        if self.honour_return_delay:
            t_ready += servo.mem[ct.RETURN_DELAY_TIME] * ct.RETURN_DELAY_S_PER_COUNT
        self._out.append((t_ready, pkt))
        return t_ready

    def _status(self, s: SimServo, err: int, params: bytes = b"") -> bytes:
        if s.hw_error:
            err |= dxl.ALERT_BIT
        return dxl.encode_status(s.id, err, params)

    def _by_id(self, dxl_id: int) -> SimServo | None:
        for s in self.servos:
            if s.id == dxl_id:
                return s
        return None

    def _on_bad_frame(self, ev: FrameError, now: float) -> None:
        if ev.reason == "CRC mismatch":
            self.rx_crc_errors += 1
        if self.reply_crc_error and ev.reason == "CRC mismatch" and ev.id is not None:
            s = self._by_id(ev.id)
            if s is not None and s.mem[ct.STATUS_RETURN_LEVEL] == 2:
                self._send(s, self._status(s, ErrorCode.CRC), now)

    def _dispatch(self, p: Packet, now: float) -> None:
        if p.is_status:
            return  # another servo's reply echoed on the bus
        bcast = p.id == dxl.BROADCAST_ID
        target = None if bcast else self._by_id(p.id)
        if not bcast and target is None:
            return  # for a device that is not on this chain
        for s in self.servos if bcast else [target]:
            if s is not None:
                s.last_comm_t = self.t
        inst = p.instruction
        try:
            if inst in (
                Instruction.SYNC_READ,
                Instruction.SYNC_WRITE,
                Instruction.BULK_READ,
                Instruction.BULK_WRITE,
            ):
                if bcast:
                    self._group(p, now)
                return
            if bcast:
                self._broadcast(p, now)
                return
            assert target is not None
            self._single(target, p, now)
        except ProtocolError:
            if target is not None:
                self._reply(target, inst, ErrorCode.DATA_LENGTH, b"", now)

    def _reply(self, s: SimServo, inst: int, err: int, params: bytes, now: float) -> float:
        srl = s.mem[ct.STATUS_RETURN_LEVEL]
        if inst == Instruction.PING or srl == 2 or (srl == 1 and inst == Instruction.READ):
            return self._send(s, self._status(s, err, params), now)
        return now

    def _single(self, s: SimServo, p: Packet, now: float) -> None:
        inst = p.instruction
        if inst == Instruction.PING:
            params = s.mem[0:2] + bytes((s.mem[ct.FIRMWARE_VERSION],))
            self._reply(s, inst, ErrorCode.NONE, bytes(params), now)
        elif inst == Instruction.READ:
            a, n = dxl.decode_read(p.params)
            err, data = s.read(a, n)
            self._reply(s, inst, err, data, now)
        elif inst == Instruction.WRITE:
            a, d = dxl.decode_write(p.params)
            self._reply(s, inst, s.write(a, d), b"", now)
        elif inst == Instruction.REG_WRITE:
            a, d = dxl.decode_write(p.params)
            s.reg_pending = (a, d)
            s.mem[ct.REGISTERED_INSTRUCTION] = 1
            self._reply(s, inst, ErrorCode.NONE, b"", now)
        elif inst == Instruction.ACTION:
            self._reply(s, inst, self._action(s), b"", now)
        elif inst == Instruction.REBOOT:
            self._reply(s, inst, ErrorCode.NONE, b"", now)
            s.reboot()
        elif inst == Instruction.FACTORY_RESET:
            if len(p.params) != 1 or p.params[0] not in (0x01, 0x02, 0xFF):
                self._reply(s, inst, ErrorCode.DATA_RANGE, b"", now)
                return
            err = ErrorCode.RESULT_FAIL if s.torque_enabled else ErrorCode.NONE
            self._reply(s, inst, err, b"", now)
            if not err:
                s.factory_reset(p.params[0])
        else:
            self._reply(s, Instruction.WRITE, ErrorCode.INSTRUCTION, b"", now)

    def _action(self, s: SimServo) -> int:
        if s.reg_pending is None:
            return ErrorCode.INSTRUCTION
        a, d = s.reg_pending
        s.reg_pending = None
        s.mem[ct.REGISTERED_INSTRUCTION] = 0
        return s.write(a, d)

    def _broadcast(self, p: Packet, now: float) -> None:
        inst = p.instruction
        if inst == Instruction.PING:
            t = now
            for s in sorted(self.servos, key=lambda s: s.id):
                params = bytes(s.mem[0:2]) + bytes((s.mem[ct.FIRMWARE_VERSION],))
                t = self._send(s, self._status(s, ErrorCode.NONE, params), t)
        elif inst in (Instruction.WRITE, Instruction.REG_WRITE):
            a, d = dxl.decode_write(p.params)
            for s in self.servos:
                if inst == Instruction.WRITE:
                    s.write(a, d)
                else:
                    s.reg_pending = (a, d)
                    s.mem[ct.REGISTERED_INSTRUCTION] = 1
        elif inst == Instruction.ACTION:
            for s in self.servos:
                if s.reg_pending is not None:
                    self._action(s)
        elif inst == Instruction.REBOOT:
            for s in self.servos:
                s.reboot()
        # broadcast READ / FACTORY_RESET / unknown: no servo answers

    def _group(self, p: Packet, now: float) -> None:
        inst = p.instruction
        if inst == Instruction.SYNC_READ:
            a, n, ids = dxl.decode_sync_read(p.params)
            t = now
            for i in ids:
                s = self._by_id(i)
                if s is not None and s.mem[ct.STATUS_RETURN_LEVEL] >= 1:
                    s.last_comm_t = self.t
                    err, data = s.read(a, n)
                    t = self._send(s, self._status(s, err, data), t)
        elif inst == Instruction.SYNC_WRITE:
            a, n, items = dxl.decode_sync_write(p.params)
            for i, d in items.items():
                s = self._by_id(i)
                if s is not None:
                    s.last_comm_t = self.t
                    s.write(a, d)
        elif inst == Instruction.BULK_READ:
            t = now
            for i, a, n in dxl.decode_bulk_read(p.params):
                s = self._by_id(i)
                if s is not None and s.mem[ct.STATUS_RETURN_LEVEL] >= 1:
                    s.last_comm_t = self.t
                    err, data = s.read(a, n)
                    t = self._send(s, self._status(s, err, data), t)
        elif inst == Instruction.BULK_WRITE:
            for i, a, d in dxl.decode_bulk_write(p.params):
                s = self._by_id(i)
                if s is not None:
                    s.last_comm_t = self.t
                    s.write(a, d)

    # --- physics --------------------------------------------------------------------------------
    def step(self, t: float, dt: float) -> None:
        """Integrate every servo to time ``t`` [s] over ``dt`` [s]."""
        self.t = t
        for s in self.servos:
            s.step(t, dt)

    # --- what the world reads and sets ----------------------------------------------------------
    def joint_positions(self) -> F64:
        return np.array([s.angle for s in self.joints])

    def joint_velocities(self) -> F64:
        return np.array([s.rate for s in self.joints])

    def joint_accelerations(self) -> F64:
        return np.array([s.accel for s in self.joints])

    def joint_currents(self) -> F64:
        return np.array([s.current for s in self.joints])

    def torque_enabled(self) -> np.ndarray:
        return np.array([s.torque_enabled for s in self.servos], dtype=bool)

    def gripper_opening_m(self) -> float:
        return self.gripper_geometry.opening_m(self.gripper.angle)

    def gripper_current_A(self) -> float:
        return self.gripper.current

    def set_load_torques(self, tau_Nm: Sequence[float]) -> None:
        for s, tau in zip(self.joints, tau_Nm, strict=True):
            s.load_Nm = float(tau)

    def set_joint_state(self, index: int, q: float, dq: float = 0.0) -> None:
        s = self.joints[index]
        s.angle = float(q)
        s.rate = float(dq)

    def set_obstacle_width(self, width_m: float | None) -> None:
        """The object of width ``width_m`` [m] is between the fingers (None: it is gone). If the
        fingers are already closer than that (they moved within the last step), they are put
        back on the object's surface."""
        g = self.gripper
        g.stop_angle = None if width_m is None else self.gripper_geometry.angle_rad(width_m)
        if g.stop_angle is not None and (g.angle - g.stop_angle) * g.stop_sign > 0.0:
            g.angle = g.stop_angle
            g.rate = 0.0

    def inject_hardware_error(self, index: int, bits: int) -> None:
        """Raise Hardware Error Status bits on servo ``index`` (0..7); torque drops."""
        s = self.servos[index]
        s.hw_error = bits
        s.mem[ct.TORQUE_ENABLE] = 0

    def servo(self, dxl_id: int) -> SimServo:
        s = self._by_id(dxl_id)
        if s is None:
            raise KeyError(dxl_id)
        return s


class ServoChainThread(RealtimeRunner):
    """Runs a :class:`ServoChain` in a background thread (standalone use, tests).

    Real time by default: the thread steps the physics at ``step_hz`` on the monotonic clock;
    ``step_hz`` = 0 freezes the physics (only the bus answers). With ``manual_time`` the thread
    only answers the bus and the physics, with the chain's own time ``chain.t`` (the servos' bus
    watchdogs), move only in :meth:`advance` (see :mod:`sim.servos.runner`). Use :attr:`lock`
    around several accessor calls that must see one consistent step.
    """

    thread_name = "servo-chain"

    def __init__(
        self, chain: ServoChain | None = None, step_hz: float = 1000.0, *, manual_time: bool = False
    ) -> None:
        super().__init__(step_hz, manual_time=manual_time)
        self.chain = chain if chain is not None else ServoChain()

    @property
    def port(self) -> str:
        return self.chain.port

    def _shutdown(self) -> None:
        self.chain.close()

    def _poll(self) -> None:
        self.chain.poll_io()

    def _step(self, t: float, dt: float) -> None:
        self.chain.step(t, dt)

    def _run(self) -> None:
        c = self.chain
        manual = self.manual_time
        dt = 1.0 / self.step_hz if self.step_hz > 0 and not manual else 0.0
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            now = time.monotonic()
            wait = (t0 + (k + 1) * dt - now) if dt else 0.05
            due = c.next_due()
            if due is not None:
                wait = min(wait, due - now)
            if wait > 0:
                select.select([c.fileno()], [], [], wait)
            with self.lock:
                c.poll_io()
                if manual:
                    continue  # time moves in advance() only
                if dt:
                    k = run_due_steps(k, t0, dt, c.step)
                else:
                    c.t = time.monotonic() - t0
