"""``aerograsp doctor --config FILE``: the props-off bring-up checklist, as a pass/fail table.

Nothing moves: the servos are pinged (Dynamixel PING: id, model number, firmware), the FC is
listened to and read (HEARTBEAT, armed state, the parameter file against its parameters, signing),
the mocap stream is sampled (each configured body: seen, tracked, its rate). Two rows compare
the sources: the clocks (the FC's TIMESYNC converged, its round trip; the mocap latency fields
and how steadily the mocap clock maps onto the NUC's) and the headings (the FC's attitude yaw
against the vehicle body's yaw in NED, with the config's ``up_axis`` and ``yaw_offset_deg``: EV
yaw fusion needs them to agree). Run it with the props off and the vehicle still, before the
first flight of the day, on the hardware config, or against the SITL world.

``--jog`` (props off, arm clear, after a confirmation; ``--yes`` skips it) also moves each joint
by a small angle (``--jog-deg``, 3° by default) away from its nearer limit, one at a time, slowly,
and back, through the config's ``directions`` and ``zero_offsets_rad``: its row fails when the
joint reads outside the arm's range before the jog (a flipped direction or a wrong zero offset on
a joint resting off centre), when the jog's goal is outside the servo's own position limits, or
when it does not arrive or return. The bus alone cannot tell a flipped direction on a joint
resting mid-range (the reading and the goal flip together): interactively, the operator is asked
after each jog whether the joint turned towards the limit it was announced to turn to.

Rows are ``PASS``, ``WARN`` (flyable, but look at it: parameters that differ from the file,
signing off, a slow TIMESYNC round trip) or ``FAIL`` (do not fly: a servo silent or of an unknown
model, no FC, the FC armed, a body missing or slower than ``--min-rate``, TIMESYNC unanswered,
mocap latency above ``mocap.max_latency_s``, FC and mocap yaw further apart than preflight
allows, ``mission.yaw_agreement_deg``). Exit 0 without a FAIL, 1 with one, 2 on a usage
or config error.
"""

from __future__ import annotations

import argparse
import asyncio
import enum
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.app.cli_types import positive_float
from bridge.errors import AerograspError, ConfigError

PROG = "aerograsp doctor"


class Verdict(enum.Enum):
    PASS = "PASS"
    WARN = "WARN"
    FAIL = "FAIL"


@dataclass(frozen=True)
class Check:
    item: str
    verdict: Verdict
    detail: str


def table(rows: list[Check]) -> str:
    w = max(len(r.item) for r in rows) if rows else 4
    lines = [f"{'check':<{w}}  result  detail"]
    lines += [f"{r.item:<{w}}  {r.verdict.value:<6}  {r.detail}" for r in rows]
    n_fail = sum(r.verdict is Verdict.FAIL for r in rows)
    n_warn = sum(r.verdict is Verdict.WARN for r in rows)
    lines.append(
        "ready for flight (props off checks)" if n_fail == 0 else f"NOT READY: {n_fail} FAIL"
    )
    if n_warn:
        lines[-1] += f", {n_warn} WARN"
    return "\n".join(lines)


# ------------------------------------------------------------------------------ verdicts
MAX_TIMESYNC_RTT_S = 0.02  # a USB/UART link answers in a few ms; more means a loaded link


def timesync_check(synced: bool, rtt_s: float, offset_s: float, sent: int) -> Check:
    """The FC clock row: TIMESYNC must have converged (else every FC stamp is unmapped)."""
    if not synced:
        return Check(
            "FC clock", Verdict.FAIL, f"TIMESYNC not synchronised ({sent} requests sent): FC "
            "stamps cannot be mapped, vision would reach EKF2 without a valid time",
        )  # fmt: skip
    detail = f"TIMESYNC offset {offset_s:+.3f} s, round trip {rtt_s * 1e3:.1f} ms"
    if not rtt_s <= MAX_TIMESYNC_RTT_S:
        return Check("FC clock", Verdict.WARN, f"{detail} (> {MAX_TIMESYNC_RTT_S * 1e3:g} ms)")
    return Check("FC clock", Verdict.PASS, detail)


def mocap_clock_check(latency_s: list[float], delay_s: list[float], max_latency_s: float) -> Check:
    """The mocap clock row: the reported latencies (mid-exposure → transmit) within the gate's
    bound ``mocap.max_latency_s`` (else the backend refuses every sample: FAIL), and
    ``t_arrival_NUC − t_transmit_mocap`` steady: its 5–95 % spread is transport jitter plus
    clock drift; above the latency bound the gate would refuse some samples (WARN)."""
    if not latency_s or not delay_s:
        return Check("mocap clock", Verdict.FAIL, "no vehicle frames to read latencies from")
    worst = max(latency_s)
    d = sorted(delay_s)
    spread = d[min(len(d) - 1, (len(d) * 95) // 100)] - d[(len(d) * 5) // 100]
    detail = (
        f"latency ≤ {worst * 1e3:.1f} ms, clock offset {d[len(d) // 2]:+.3f} s (spread "
        f"{spread * 1e3:.1f} ms)"
    )
    if worst > max_latency_s:
        return Check(
            "mocap clock", Verdict.FAIL, f"{detail}: latency above mocap.max_latency_s "
            f"({max_latency_s * 1e3:g} ms)",
        )  # fmt: skip
    if spread > max_latency_s:
        return Check("mocap clock", Verdict.WARN, f"{detail}: spread above the latency bound")
    return Check("mocap clock", Verdict.PASS, detail)


def wrap_pi(a: float) -> float:
    """An angle [rad] in [−π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def yaw_check(psi_fc: float | None, psi_mocap: float | None, max_err_deg: float) -> Check:
    """FC yaw against mocap yaw (both NED, from north towards east)."""
    if psi_fc is None or psi_mocap is None:
        missing = "FC attitude" if psi_fc is None else "mocap vehicle pose"
        return Check("yaw agreement", Verdict.FAIL, f"no {missing} to compare")
    err = math.degrees(wrap_pi(psi_fc - psi_mocap))
    detail = (
        f"FC {math.degrees(psi_fc):.1f}°, mocap {math.degrees(psi_mocap):.1f}°, "
        f"differ by {err:+.1f}°"
    )
    if abs(err) > max_err_deg:
        return Check(
            "yaw agreement", Verdict.FAIL, f"{detail} (> {max_err_deg:g}°): check "
            "mocap.yaw_offset_deg and the FC's heading source",
        )  # fmt: skip
    return Check("yaw agreement", Verdict.PASS, detail)


@dataclass
class Readings:
    """What the FC and mocap checks read, for the rows that compare the two."""

    psi_fc: float | None = None  # [rad] NED yaw of the FC's attitude
    psi_mocap: float | None = None  # [rad] NED yaw of the vehicle body
    latency_s: list[float] = field(default_factory=list)
    delay_s: list[float] = field(default_factory=list)


def _yaw_of(q_IB: Any) -> float:
    from bridge.core.frames import euler_zyx, quat_to_rot

    return euler_zyx(quat_to_rot(q_IB))[2]


# ------------------------------------------------------------------------------ servos
def check_servos(cfg: Any, timeout_s: float = 0.1) -> list[Check]:
    """PING every configured servo (blocking; nothing is written to the control table), up to
    three times, waiting ``timeout_s`` [s] for the first reply and 3× longer for each retry."""
    from drivers.arm.dynamixel.control_table import MODELS_BY_NUMBER
    from drivers.arm.dynamixel.protocol import ping
    from drivers.arm.dynamixel.transport import SerialTransport

    a = cfg.arm
    if a.backend != "dynamixel":
        return [Check("servos", Verdict.WARN, f"arm backend {a.backend}: not pinged")]
    ids = [(f"servo {i} (joint {k + 1})", i) for k, i in enumerate(a.joint_ids)]
    ids.append((f"servo {a.gripper_id} (gripper)", a.gripper_id))
    tr = SerialTransport(a.port, a.baud)
    try:
        tr.open()
    except AerograspError as e:
        return [Check("servo bus", Verdict.FAIL, str(e))]
    rows = [Check("servo bus", Verdict.PASS, f"{a.port} at {a.baud} Bd")]
    try:
        for item, dxl_id in ids:
            pkt = None
            # a reply lost to noise is retried, with more patience each time (a bus shared with
            # a busy host answers late, not never); a silent servo stays silent
            for k in range(3):
                try:
                    pkt = tr.transact(ping(dxl_id), [dxl_id], timeout_s * 3**k)[0]
                    break
                except AerograspError:
                    continue
            if pkt is None:
                rows.append(Check(item, Verdict.FAIL, "no answer to PING"))
                continue
            if len(pkt.params) < 3:
                rows.append(Check(item, Verdict.FAIL, f"short PING reply {pkt.params.hex()}"))
                continue
            number = int.from_bytes(pkt.params[0:2], "little")
            fw = pkt.params[2]
            model = MODELS_BY_NUMBER.get(number)
            if model is None:
                rows.append(Check(item, Verdict.FAIL, f"unknown model number {number}, fw {fw}"))
            elif pkt.error:
                rows.append(
                    Check(
                        item, Verdict.FAIL, f"{model.name}, fw {fw}: {pkt.status_error.describe()}"
                    )
                )
            else:
                rows.append(Check(item, Verdict.PASS, f"{model.name} (model {number}), fw {fw}"))
    finally:
        tr.close()
    return rows


# ------------------------------------------------------------------------------ servo jog
JOG_TOL_RAD = math.radians(0.5)  # arrival and return tolerance (a few counts of 0.088°)
JOG_MARGIN_RAD = math.radians(2.0)  # the jog keeps this far inside the arm's joint limits
JOG_SPEED_RAD_S = math.radians(5.0)  # Profile Velocity of the jog: slow enough to watch
JOG_SETTLE_S = 10.0  # [s] beyond the move's time, a liveness bound on the arrival


@dataclass(frozen=True)
class JointCal:
    """One joint's calibration: ``q = direction · (servo angle − zero_offset)`` [rad]."""

    direction: float
    zero_offset_rad: float
    q_min_rad: float
    q_max_rad: float

    def q_of(self, servo_rad: float) -> float:
        return self.direction * (servo_rad - self.zero_offset_rad)

    def servo_of(self, q_rad: float) -> float:
        return self.zero_offset_rad + self.direction * q_rad


def jog_step(q_rad: float, cal: JointCal, step_rad: float) -> float | None:
    """The signed jog [rad] from ``q_rad``: ``+step`` unless that comes within
    :data:`JOG_MARGIN_RAD` of ``q_max``, then ``−step``; None when neither fits."""
    if q_rad + step_rad <= cal.q_max_rad - JOG_MARGIN_RAD:
        return step_rad
    if q_rad - step_rad >= cal.q_min_rad + JOG_MARGIN_RAD:
        return -step_rad
    return None


def range_check(item: str, k: int, q_rad: float, cal: JointCal) -> Check | None:
    """A FAIL when joint ``k`` (0-based) reads outside the arm's range before the jog: the
    config's direction or zero offset disagrees with the servo's mounting."""
    if cal.q_min_rad <= q_rad <= cal.q_max_rad:
        return None
    return Check(
        item, Verdict.FAIL, f"reads {math.degrees(q_rad):.1f}°, outside the arm's range "
        f"[{math.degrees(cal.q_min_rad):.1f}°, {math.degrees(cal.q_max_rad):.1f}°]: "
        f"arm.directions[{k}] or arm.zero_offsets_rad[{k}] is wrong; not jogged",
    )  # fmt: skip


def jog_verdict(
    item: str, q0_rad: float, step_rad: float, q1_rad: float | None, q2_rad: float | None
) -> Check:
    """The jog row from the readings: ``q1`` after the jog (None: never arrived), ``q2`` after
    the return (None: never returned), all joint angles [rad]."""
    want = f"{math.degrees(step_rad):+.1f}°"
    if q1_rad is None:
        return Check(item, Verdict.FAIL, f"jog {want} from {math.degrees(q0_rad):.1f}°: no reading")
    moved = q1_rad - q0_rad
    got = f"moved {math.degrees(moved):+.2f}°"
    if moved * step_rad <= 0.0:
        return Check(item, Verdict.FAIL, f"jog {want}: {got}, not the commanded way")
    if abs(moved - step_rad) > JOG_TOL_RAD:
        return Check(item, Verdict.FAIL, f"jog {want}: {got} (did not arrive)")
    if q2_rad is None or abs(q2_rad - q0_rad) > JOG_TOL_RAD:
        back = "no reading" if q2_rad is None else f"{math.degrees(q2_rad - q0_rad):+.2f}° off"
        return Check(item, Verdict.FAIL, f"jog {want}: {got}, return {back}")
    return Check(
        item, Verdict.PASS, f"jog {want} from {math.degrees(q0_rad):.1f}°: {got}, returned "
        f"within {math.degrees(abs(q2_rad - q0_rad)):.2f}°",
    )  # fmt: skip


class _Bus:
    """Register reads and writes of one servo bus (blocking), errors as typed exceptions."""

    def __init__(self, tr: Any, timeout_s: float) -> None:
        self.tr = tr
        self.timeout_s = timeout_s

    def _txn(self, tx: bytes, dxl_id: int) -> Any:
        from drivers.arm.dynamixel.protocol import DxlStatusError

        last: AerograspError | None = None
        for _ in range(3):  # a reply lost to noise is retried
            try:
                pkt = self.tr.transact(tx, [dxl_id], self.timeout_s)[0]
            except AerograspError as e:
                last = e
                continue
            if pkt.error & 0x7F:
                raise DxlStatusError(dxl_id, pkt.error)
            return pkt
        assert last is not None
        raise last

    def read_u(self, dxl_id: int, address: int, size: int, signed: bool = False) -> int:
        from drivers.arm.dynamixel.protocol import read

        pkt = self._txn(read(dxl_id, address, size), dxl_id)
        return int.from_bytes(pkt.params[:size], "little", signed=signed)

    def write_u(self, dxl_id: int, address: int, size: int, value: int) -> None:
        from drivers.arm.dynamixel.protocol import write

        self._txn(write(dxl_id, address, value.to_bytes(size, "little", signed=value < 0)), dxl_id)


def _settle(bus: _Bus, dxl_id: int, goal: int, timeout_s: float) -> int | None:
    """Poll Present Position until it is within the jog tolerance of ``goal`` [counts] and
    still; the last reading, or None when there is none. Wall clock: the servo's time."""
    from drivers.arm.dynamixel import control_table as ct

    tol = max(1, int(JOG_TOL_RAD / ct.RAD_PER_COUNT) // 2)
    pos: int | None = None
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        prev, pos = pos, bus.read_u(dxl_id, ct.PRESENT_POSITION, 4, signed=True)
        if abs(pos - goal) <= tol and prev is not None and abs(pos - prev) <= 1:
            break
        time.sleep(0.05)
    return pos


def jog_joint(bus: _Bus, k: int, dxl_id: int, cal: JointCal, step_rad: float,
              ask: Any = None) -> Check:  # fmt: skip
    """Jog joint ``k`` (0-based, servo ``dxl_id``) by ``±step_rad`` in position mode and back,
    then restore its torque, operating mode and profile. ``ask(text) -> bool``: the operator's
    answer whether it turned the announced way (None: not asked)."""
    from drivers.arm.dynamixel import control_table as ct

    item = f"jog joint {k + 1} (servo {dxl_id})"
    pos0 = bus.read_u(dxl_id, ct.PRESENT_POSITION, 4, signed=True)
    q0 = cal.q_of(ct.position_to_rad(pos0))
    bad = range_check(item, k, q0, cal)
    if bad is not None:
        return bad
    step = jog_step(q0, cal, step_rad)
    if step is None:
        return Check(item, Verdict.FAIL, f"at {math.degrees(q0):.1f}°: no room for a jog")
    goal = ct.rad_to_position(cal.servo_of(q0 + step))
    lo = bus.read_u(dxl_id, ct.MIN_POSITION_LIMIT, 4, signed=True)
    hi = bus.read_u(dxl_id, ct.MAX_POSITION_LIMIT, 4, signed=True)
    if not lo <= goal <= hi:
        return Check(
            item, Verdict.FAIL, f"jog goal {goal} outside the servo's position limits "
            f"[{lo}, {hi}] (counts): arm.directions[{k}] or the servo's limits are wrong",
        )  # fmt: skip
    torque = bus.read_u(dxl_id, ct.TORQUE_ENABLE, 1)
    mode = bus.read_u(dxl_id, ct.OPERATING_MODE, 1)
    p_vel = bus.read_u(dxl_id, ct.PROFILE_VELOCITY, 4)
    p_acc = bus.read_u(dxl_id, ct.PROFILE_ACCELERATION, 4)
    move_s = abs(step) / JOG_SPEED_RAD_S
    q1 = q2 = None
    try:
        bus.write_u(dxl_id, ct.BUS_WATCHDOG, 1, 0)  # a fired watchdog refuses every goal
        if mode != ct.OperatingMode.POSITION:
            bus.write_u(dxl_id, ct.TORQUE_ENABLE, 1, 0)  # EEPROM: torque off to write the mode
            bus.write_u(dxl_id, ct.OPERATING_MODE, 1, int(ct.OperatingMode.POSITION))
        bus.write_u(
            dxl_id, ct.PROFILE_VELOCITY, 4, max(1, round(JOG_SPEED_RAD_S / ct.RAD_S_PER_VEL_COUNT))
        )
        bus.write_u(dxl_id, ct.PROFILE_ACCELERATION, 4, 0)
        bus.write_u(dxl_id, ct.GOAL_POSITION, 4, pos0)  # torque on holds where it is
        bus.write_u(dxl_id, ct.TORQUE_ENABLE, 1, 1)
        bus.write_u(dxl_id, ct.GOAL_POSITION, 4, goal)
        p1 = _settle(bus, dxl_id, goal, 3.0 * move_s + JOG_SETTLE_S)
        q1 = None if p1 is None else cal.q_of(ct.position_to_rad(p1))
        bus.write_u(dxl_id, ct.GOAL_POSITION, 4, pos0)
        p2 = _settle(bus, dxl_id, pos0, 3.0 * move_s + JOG_SETTLE_S)
        q2 = None if p2 is None else cal.q_of(ct.position_to_rad(p2))
    finally:  # leave the servo as it was found
        bus.write_u(dxl_id, ct.TORQUE_ENABLE, 1, 0)
        if mode != ct.OperatingMode.POSITION:
            bus.write_u(dxl_id, ct.OPERATING_MODE, 1, mode)
        bus.write_u(dxl_id, ct.PROFILE_VELOCITY, 4, p_vel)
        bus.write_u(dxl_id, ct.PROFILE_ACCELERATION, 4, p_acc)
        if torque:
            bus.write_u(dxl_id, ct.TORQUE_ENABLE, 1, 1)
    row = jog_verdict(item, q0, step, q1, q2)
    if row.verdict is Verdict.PASS and ask is not None:
        limit = cal.q_max_rad if step > 0 else cal.q_min_rad
        if not ask(f"joint {k + 1} turned towards its {math.degrees(limit):+.0f}° limit and "
                   "back? [y/N] "):  # fmt: skip
            return Check(
                item, Verdict.FAIL, f"{row.detail}; the operator saw it turn the other way: "
                f"flip arm.directions[{k}]",
            )  # fmt: skip
    return row


def jog_servos(cfg: Any, step_deg: float, ask: Any = None, timeout_s: float = 0.5) -> list[Check]:
    """Jog every joint in turn (blocking). ``ask``: see :func:`jog_joint`. ``timeout_s``: per
    reply; a bus answers in a millisecond, the bound only costs time on a silent servo."""
    from bridge.core.arm_model import ArmModel
    from drivers.arm.dynamixel.transport import SerialTransport
    from drivers.arm.limits import joint_calibration

    a = cfg.arm
    if a.backend != "dynamixel":
        return [Check("servo jog", Verdict.WARN, f"arm backend {a.backend}: not jogged")]
    model = ArmModel.load()
    d, z, lo, hi = joint_calibration(
        a.directions, a.zero_offsets_rad, model.q_lower.tolist(), model.q_upper.tolist()
    )
    tr = SerialTransport(a.port, a.baud)
    try:
        tr.open()
    except AerograspError as e:
        return [Check("servo jog", Verdict.FAIL, str(e))]
    bus = _Bus(tr, timeout_s)
    rows: list[Check] = []
    try:
        for k, dxl_id in enumerate(a.joint_ids):
            cal = JointCal(float(d[k]), float(z[k]), float(lo[k]), float(hi[k]))
            try:
                rows.append(jog_joint(bus, k, dxl_id, cal, math.radians(step_deg), ask))
            except AerograspError as e:
                rows.append(Check(f"jog joint {k + 1} (servo {dxl_id})", Verdict.FAIL, str(e)))
    finally:
        tr.close()
    return rows


def _ask_tty(prompt: str) -> bool:
    """A yes/no answer on stdin (no answer: no)."""
    try:
        return input(prompt).strip().lower() in ("y", "yes")
    except EOFError:
        return False


# ------------------------------------------------------------------------------ FC
async def check_fc(
    cfg: Any, params_file: str | None, timeout_s: float, got: Readings | None = None
) -> list[Check]:
    from bridge.app import px4params

    try:
        veh = await px4params.connect_fc(cfg, timeout_s)
    except AerograspError as e:
        return [Check("FC link", Verdict.FAIL, f"{cfg.vehicle.url}: {e}")]
    rows: list[Check] = []
    try:
        st = veh.telemetry.status
        rows.append(Check("FC link", Verdict.PASS, f"HEARTBEAT on {cfg.vehicle.url}"))
        if st is not None and st.armed:
            rows.append(Check("FC disarmed", Verdict.FAIL, "the FC is ARMED"))
        else:
            mode = st.mode.value if st is not None and st.mode is not None else "?"
            rows.append(Check("FC disarmed", Verdict.PASS, f"disarmed, mode {mode}"))
        if cfg.vehicle.signing:
            rows.append(Check("FC signing", Verdict.PASS, "signed link (key accepted)"))
        else:
            rows.append(Check("FC signing", Verdict.WARN, "vehicle.signing = false"))
        try:
            values, types = await px4params.read_all(veh)
        except AerograspError as e:
            rows.append(Check("FC parameters", Verdict.FAIL, f"parameter list: {e}"))
            return rows
        # read after the parameter list: TIMESYNC has run for as long as that took
        ts = veh.timesync
        rows.append(timesync_check(ts.synced, ts.rtt_s, ts.offset_s, veh.counters.timesync_sent))
        att = veh.telemetry.attitude
        if got is not None and att is not None:
            got.psi_fc = _yaw_of(att.q_IB)
        ev = values.get("EKF2_EV_CTRL")
        if ev is None or int(ev) & 0b1011 != 0b1011:
            rows.append(
                Check("FC EV fusion", Verdict.FAIL, f"EKF2_EV_CTRL = {ev}: needs pos xy, z, yaw")
            )
        else:
            rows.append(Check("FC EV fusion", Verdict.PASS, f"EKF2_EV_CTRL = {int(ev)}"))
        if params_file is not None:
            try:
                entries = px4params.load_file(params_file)
            except ConfigError as e:
                rows.append(Check("FC parameters", Verdict.WARN, str(e)))
            else:
                cmp = px4params.compare(entries, values, types)
                bad = [r.entry.name for r in cmp if r.status is not px4params.Status.OK]
                if bad:
                    rows.append(
                        Check(
                            "FC parameters",
                            Verdict.WARN,
                            f"{len(bad)} of {len(cmp)} differ from {params_file}: "
                            f"{', '.join(bad[:6])}{' …' if len(bad) > 6 else ''} "
                            "(aerograsp px4-params check)",
                        )
                    )
                else:
                    rows.append(
                        Check("FC parameters", Verdict.PASS, f"{len(cmp)} agree with {params_file}")
                    )
    finally:
        await veh.close()
    return rows


# ------------------------------------------------------------------------------ mocap
async def check_mocap(
    cfg: Any, window_s: float, min_rate_hz: float, got: Readings | None = None
) -> list[Check]:
    """Sample the mocap stream on the config's Zenoh session for ``window_s`` [s]; ``got``
    receives the vehicle body's latencies, transport delays and NED yaw."""
    from drivers.mocap.frames import MotiveAlignment, UpAxis, motive_to_ned
    from drivers.mocap.payload import MocapSample, PayloadError, decode, key_for
    from drivers.zenoh_session import open_session

    m = cfg.mocap
    try:
        session = open_session(m.mode, m.listen, m.connect, config_file=m.zenoh_config or None)
    except AerograspError as e:
        return [Check("mocap link", Verdict.FAIL, str(e))]
    bodies = (m.vehicle_body, m.target_body)
    counts = dict.fromkeys(bodies, 0)
    tracked = dict.fromkeys(bodies, 0)
    last: list[MocapSample] = []

    def on_sample(name: str, payload: bytes) -> None:  # on Zenoh's thread: count and keep
        t_arrival = time.monotonic()
        try:
            s = decode(payload)
        except PayloadError:
            return
        counts[name] += 1
        tracked[name] += bool(s.tracking_valid)
        if name == m.vehicle_body and s.tracking_valid and got is not None:
            got.latency_s.append(s.latency)
            got.delay_s.append(t_arrival - s.t_transmit)
            last[:] = [s]

    def handler(name: str) -> Any:
        return lambda smp: on_sample(name, bytes(smp.payload.to_bytes()))

    subs = [session.declare_subscriber(key_for(b), handler(b)) for b in bodies]
    try:
        await asyncio.sleep(window_s)
    finally:
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
        session.close()  # type: ignore[no-untyped-call]
    if last and got is not None:
        s = last[0]
        align = MotiveAlignment(UpAxis.Z if s.z_up else UpAxis.Y, math.radians(m.yaw_offset_deg))
        got.psi_mocap = _yaw_of(motive_to_ned(s.position, s.quaternion_wxyz, align)[1])
    rows = [Check("mocap link", Verdict.PASS, f"Zenoh {m.mode}, connect {list(m.connect)}")]
    for b in bodies:
        rate = counts[b] / window_s
        if counts[b] == 0:
            rows.append(Check(f"mocap body {b}", Verdict.FAIL, f"no frames in {window_s:g} s"))
        elif rate < min_rate_hz or tracked[b] < 0.95 * counts[b]:
            rows.append(
                Check(
                    f"mocap body {b}",
                    Verdict.FAIL,
                    f"{rate:.0f} Hz (need >= {min_rate_hz:g}), {tracked[b]}/{counts[b]} tracked",
                )
            )
        else:
            rows.append(
                Check(
                    f"mocap body {b}",
                    Verdict.PASS,
                    f"{rate:.0f} Hz, {tracked[b]}/{counts[b]} tracked",
                )
            )
    return rows


# ------------------------------------------------------------------------------ CLI
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=PROG,
        description="Props-off bring-up checklist: servos (PING), FC (link, armed, parameters, "
        "EV fusion, signing, TIMESYNC), mocap (bodies, rates, latency), FC vs mocap yaw; "
        "prints a pass/fail table.",
    )
    ap.add_argument("--config", required=True, metavar="FILE", help="the bridge config to check")
    ap.add_argument(
        "--params", default="deploy/px4-params.txt", metavar="FILE",
        help="PX4 parameter file to compare the FC with (QGroundControl .params)",
    )  # fmt: skip
    ap.add_argument(
        "--timeout", type=positive_float, default=10.0, metavar="S",
        help="seconds to wait for the FC's first HEARTBEAT (default 10)",
    )  # fmt: skip
    ap.add_argument(
        "--mocap-window", type=positive_float, default=2.0, metavar="S",
        help="seconds of mocap stream to sample (default 2)",
    )  # fmt: skip
    ap.add_argument(
        "--min-rate", type=positive_float, default=100.0, metavar="HZ",
        help="slowest acceptable mocap rate per body (default 100 Hz)",
    )  # fmt: skip
    ap.add_argument(
        "--max-yaw-error", type=positive_float, default=None, metavar="DEG",
        help="largest acceptable difference of FC and mocap yaw (default: the config's "
        "mission.yaw_agreement_deg, which preflight uses)",
    )  # fmt: skip
    ap.add_argument(
        "--jog", action="store_true",
        help="also move each joint by --jog-deg away from its nearer limit and back, one at a "
        "time, slowly (props off, arm clear; asks first)",
    )  # fmt: skip
    ap.add_argument(
        "--jog-deg", type=positive_float, default=3.0, metavar="DEG",
        help="jog amplitude (default 3°)",
    )  # fmt: skip
    ap.add_argument(
        "--yes", action="store_true",
        help="with --jog: do not ask before moving, nor after each jog which way it turned",
    )  # fmt: skip
    return ap


async def _all(cfg: Any, a: argparse.Namespace) -> list[Check]:
    loop = asyncio.get_running_loop()

    def servo_rows() -> list[Check]:
        rows = check_servos(cfg)
        if a.jog and all(r.verdict is Verdict.PASS for r in rows):
            rows += jog_servos(cfg, a.jog_deg, None if a.yes else _ask_tty)
        elif a.jog:
            rows.append(Check("servo jog", Verdict.FAIL, "not jogged: a servo row failed"))
        return rows

    servos = loop.run_in_executor(None, servo_rows)
    params = a.params if Path(a.params).is_file() else None
    got = Readings()
    fc = await check_fc(cfg, params, a.timeout, got)
    mocap = await check_mocap(cfg, a.mocap_window, a.min_rate, got)
    rows = await servos
    if params is None:
        fc.append(Check("FC parameters", Verdict.WARN, f"{a.params}: no such file"))
    both = [mocap_clock_check(got.latency_s, got.delay_s, cfg.mocap.max_latency_s)]
    if any(r.item == "FC link" and r.verdict is Verdict.PASS for r in fc):
        tol = a.max_yaw_error if a.max_yaw_error is not None else cfg.mission.yaw_agreement_deg
        both.append(yaw_check(got.psi_fc, got.psi_mocap, tol))
    return rows + fc + mocap + both


def main(argv: list[str]) -> int:
    a = _parser().parse_args(argv)
    from bridge.app import config as cfgmod

    try:
        cfg = cfgmod.load(a.config)
        if (
            a.jog
            and not a.yes
            and not _ask_tty(
                f"--jog moves each of the arm's joints by {a.jog_deg:g}° and back, one at a time. "
                "Props off, arm clear of people and the frame? [y/N] "
            )
        ):
            print(f"{PROG}: not confirmed, nothing moved", file=sys.stderr)
            return 2
        t0 = time.monotonic()
        rows = asyncio.run(_all(cfg, a))
    except AerograspError as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    print(table(rows))
    print(f"({time.monotonic() - t0:.1f} s)")
    return 1 if any(r.verdict is Verdict.FAIL for r in rows) else 0
