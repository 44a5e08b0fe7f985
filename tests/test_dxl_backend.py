"""The bridge's DYNAMIXEL backend against the simulated chain on a real pty.

Most tests run on sim time (``sim`` fixture, :mod:`arm_helpers`): the chain's thread only
answers the bus and ends each answer with the lockstep end marker, the physics and the arm's
clock move only when the test advances them, so the same run happens on an idle or a loaded
machine. The ``runner`` fixture is the hardware path (real-time chain, monotonic clock, no end
marker, wall-clock reply timeouts); the tests on it assert outcomes (typed errors, counters,
orderings), never durations.
"""

from __future__ import annotations

import asyncio
import math
import struct
import time
from collections.abc import Awaitable, Callable, Iterator

import numpy as np
import pytest
from arm_helpers import SimTime, drive, drive_wall_clock_until, running, wait_until

from bridge.errors import ConfigError, DeviceTimeout, InvalidInputError, LinkError
from bridge.types import ArmState
from drivers.arm.dynamixel import control_table as ct
from drivers.arm.dynamixel import protocol as dxl
from drivers.arm.dynamixel.backend import DynamixelArm
from drivers.arm.dynamixel.transport import SerialTransport
from drivers.arm.limits import limit_rates
from drivers.registry import lookup
from sim.servos import ServoChain, ServoChainThread

pytestmark = pytest.mark.timeout(60)
# Hardware-path reply timeout: long enough that a present servo answers within it however busy
# the machine is (it is waited out only where a reply is really missing).
WALL_SLACK_S = 0.5

Sim = SimTime[ServoChainThread]


@pytest.fixture
def sim() -> Iterator[Sim]:
    chain = ServoChain()
    chain.end_marker = True
    with running(ServoChainThread(chain, manual_time=True)) as r:
        yield SimTime(r)


@pytest.fixture
def runner() -> Iterator[ServoChainThread]:
    with running(ServoChainThread(ServoChain())) as r:
        yield r


def run(arm: DynamixelArm, body: Callable[[DynamixelArm], Awaitable[None]]) -> None:
    async def main() -> None:
        await arm.connect()
        try:
            await body(arm)
        finally:
            await arm.close()

    asyncio.run(main())


def test_limit_rates() -> None:
    lo, hi = np.full(7, -1.0), np.full(7, 1.0)
    q = np.array([0.99, 0.99, -0.99, -0.99, 0.0, 1.2, 0.5])
    dq_m = np.array([0.5, 0.5, -0.5, -0.5, 0.0, 0.0, 0.0])
    cmd = np.array([0.5, -0.5, -0.5, 0.5, 3.0, 0.1, 0.1])
    out = limit_rates(q, dq_m, cmd, lo, hi, 0.01)
    assert list(out) == [0.0, -0.5, 0.0, 0.5, 3.0, 0.0, 0.1]


def test_registered() -> None:
    assert lookup("arm", "dynamixel") is DynamixelArm


def test_connect_configures_the_chain(sim: Sim) -> None:
    arm = DynamixelArm(sim.runner.port, watchdog_s=0.1, clock=sim.clock)
    c = sim.runner.chain

    async def body(arm: DynamixelArm) -> None:
        assert arm.transport.end_marker  # a silent servo is known from the marker, not a timeout
        with sim.runner.lock:
            for s in c.joints:
                assert s.mem[ct.RETURN_DELAY_TIME] == 0
                assert s.mode == ct.OperatingMode.VELOCITY
                assert s.mem[ct.BUS_WATCHDOG] == 5
                assert s.torque_enabled
            assert c.gripper.mode == ct.OperatingMode.CURRENT_BASED_POSITION
            assert c.gripper.torque_enabled
        assert arm.models[1].name == "XM540-W270" and arm.models[3].name == "XM430-W350"
        st = await arm.cycle(np.zeros(7))
        assert st.stamp.t_local == sim.clock.now()  # sim time stands still on the bus
        assert st.q.shape == (7,) and np.allclose(st.q, 0.0)
        assert st.gripper_pos == pytest.approx(0.12, abs=1e-3)
        assert st.hardware_errors == (0,) * 8
        await sim.advance(0.01)
        st = await arm.cycle(np.zeros(7))
        assert st.stamp.t_local == pytest.approx(0.01, abs=1e-12)  # on the arm's clock

    run(arm, body)
    sim.take_in()
    assert not any(c.torque_enabled())  # close() drops torque


def test_hardware_path_on_the_wall_clock(runner: ServoChainThread) -> None:
    """Real-time chain, the monotonic clock, no end marker: the path a vehicle runs. Asserted:
    what holds however late this process is scheduled (orderings, the direction the joints
    end up moving; no rates, no durations)."""
    arm = DynamixelArm(runner.port, timeout_s=WALL_SLACK_S)
    dq = np.array([0.3, -0.3, 0.5, -0.5, 0.2, -0.2, 0.4])

    async def body(arm: DynamixelArm) -> None:
        assert not arm.transport.end_marker
        a = time.monotonic()
        st0 = await arm.cycle(np.zeros(7))
        b = time.monotonic()
        assert a < st0.stamp.t_local < b  # mid round trip, on the monotonic clock

        def moved(st: ArmState) -> bool:  # every joint ≥ 3 counts in the commanded direction
            return bool(np.all(np.sign(dq) * (st.q - st0.q) >= 3 * ct.RAD_PER_COUNT))

        st = await drive_wall_clock_until(arm, dq, moved)
        assert moved(st)
        assert st.stamp.t_local > b

    run(arm, body)
    assert arm.errors == 0

    def torque_off() -> bool:
        with runner.lock:
            return not any(runner.chain.torque_enabled())

    assert wait_until(torque_off)  # close() drops torque


def test_cycle_moves_joints_in_commanded_direction(sim: Sim) -> None:
    arm = DynamixelArm(sim.runner.port, clock=sim.clock)
    dq = np.array([0.3, -0.3, 0.5, -0.5, 0.2, -0.2, 0.4])

    async def body(arm: DynamixelArm) -> None:
        st0 = await arm.cycle(np.zeros(7))
        st = await drive(arm, dq, 0.4, sim)
        moved = st.q - st0.q
        assert np.all(np.sign(moved) == np.sign(dq))
        assert np.allclose(st.dq, dq, atol=ct.RAD_S_PER_VEL_COUNT)
        with sim.runner.lock:
            q_true = sim.runner.chain.joint_positions()
        assert np.allclose(st.q, q_true, atol=ct.RAD_PER_COUNT)  # read at this sim time
        assert st.stamp.t_local == pytest.approx(st0.stamp.t_local + 0.4)
        st = await drive(arm, np.zeros(7), 0.1, sim)
        assert np.allclose(st.dq, 0.0, atol=1e-9)

    run(arm, body)
    assert arm.cycles > 10 and arm.errors == 0
    assert arm.counters.timeouts == 0


def test_directions_offsets_limits(sim: Sim) -> None:
    dirs = [1, -1, 1, -1, 1, -1, 1]
    offs = [0.1, 0.0, 0.2, 0.0, 0.0, 0.0, 0.3]
    arm = DynamixelArm(
        sim.runner.port, clock=sim.clock, directions=dirs, zero_offsets=offs, q_max=0.05, dq_max=0.5
    )

    async def body(arm: DynamixelArm) -> None:
        st = await arm.cycle(np.zeros(7))
        # q = direction · (servo angle − offset), servo angle 0 at start
        assert np.allclose(st.q, -np.array(dirs) * np.array(offs), atol=2e-3)
        st = await drive(arm, np.full(7, 0.3), 0.1, sim)
        assert np.allclose(st.dq, 0.3, atol=ct.RAD_S_PER_VEL_COUNT)  # directions applied
        st = await drive(arm, np.full(7, 2.0), 0.9, sim)  # clamped to 0.5 rad/s, stops at q_max
        with sim.runner.lock:
            servo_rates = sim.runner.chain.joint_velocities()
        assert np.all(np.abs(servo_rates) < 1e-6)
        # stopped at the limit: short of it by at most a cycle's travel, past it by the lag
        assert np.allclose(st.q, 0.05, atol=0.02)
        st = await drive(arm, np.full(7, -0.5), 0.1, sim)  # away from the limit is allowed
        assert np.all(st.dq < 0)

    run(arm, body)


def test_gripper_grasp_detection(sim: Sim) -> None:
    arm = DynamixelArm(sim.runner.port, clock=sim.clock)

    async def body(arm: DynamixelArm) -> None:
        await arm.set_gripper(0.09)
        st = await drive(arm, np.zeros(7), 0.6, sim)
        assert st.gripper_pos == pytest.approx(0.09, abs=1e-3)
        with sim.runner.lock:
            sim.runner.chain.set_obstacle_width(0.06)
        await arm.set_gripper(0.0, current_limit_A=0.4)
        st = await drive(arm, np.zeros(7), 0.8, sim)
        assert st.gripper_pos == pytest.approx(0.06, abs=1e-3)
        assert abs(st.gripper_current_A) == pytest.approx(0.4, abs=0.005)
        assert arm.gripper_opening_m == st.gripper_pos
        assert arm.grasp_detected()
        with pytest.raises(InvalidInputError):
            await arm.set_gripper(0.5)
        with pytest.raises(InvalidInputError):
            await arm.set_gripper(0.05, current_limit_A=50.0)
        with pytest.raises(InvalidInputError):
            await arm.set_gripper(math.nan)

    run(arm, body)


def test_hardware_error_and_reboot(sim: Sim) -> None:
    arm = DynamixelArm(sim.runner.port, clock=sim.clock)
    c = sim.runner.chain

    async def body(arm: DynamixelArm) -> None:
        await arm.cycle(np.zeros(7))
        with sim.runner.lock:
            c.inject_hardware_error(2, ct.HardwareError.OVERLOAD)
        st = await arm.cycle(np.zeros(7))
        assert st.hardware_errors[2] == ct.HardwareError.OVERLOAD
        assert sum(1 for e in st.hardware_errors if e) == 1
        await arm.reboot(2)
        with sim.runner.lock:
            assert c.torque_enabled()[2]  # re-armed after the reboot
        st = await arm.cycle(np.zeros(7))
        assert st.hardware_errors == (0,) * 8
        with sim.runner.lock:
            assert c.servo(3).mem[ct.BUS_WATCHDOG] == arm.watchdog_counts
        with pytest.raises(InvalidInputError):
            await arm.reboot(8)

    run(arm, body)


def test_watchdog_rearmed_after_a_pause(sim: Sim) -> None:
    arm = DynamixelArm(sim.runner.port, watchdog_s=0.06, clock=sim.clock)
    c = sim.runner.chain

    async def body(arm: DynamixelArm) -> None:
        await drive(arm, np.full(7, 0.3), 0.1, sim)
        assert arm.watchdog_rearms == 0  # cycles 10 ms apart: no pause
        await sim.advance(0.2)  # the bridge "hangs": the servos stop on their own
        with sim.runner.lock:
            assert np.allclose(c.joint_velocities(), 0.0, atol=1e-6)
            assert c.servo(1).watchdog_tripped
        st = await drive(arm, np.full(7, 0.3), 0.1, sim)
        assert arm.watchdog_rearms == 1  # once, on the first cycle after the pause
        assert np.allclose(st.dq, 0.3, atol=ct.RAD_S_PER_VEL_COUNT)  # moving again
        with sim.runner.lock:
            assert not c.servo(1).watchdog_tripped

    run(arm, body)


def test_a_restarted_bridge_takes_over_the_chain_a_killed_one_left(sim: Sim) -> None:
    """A bridge killed mid-motion (SIGKILL: no torque off, no close) leaves the joints with
    torque on and their watchdog fired, which refuses goal writes with a data range error; the
    next bridge's connect clears it first and takes the arm over (systemd restarts in 2 s)."""
    c = sim.runner.chain

    async def killed() -> None:
        arm = DynamixelArm(sim.runner.port, watchdog_s=0.1, clock=sim.clock)
        await arm.connect()
        await drive(arm, np.full(7, 0.3), 0.2, sim)
        assert arm._executor is not None
        arm._executor.shutdown(wait=True)  # the process is gone: nothing more on the bus
        arm.transport.close()

    async def restarted() -> ArmState:
        arm = DynamixelArm(sim.runner.port, watchdog_s=0.1, clock=sim.clock)
        await arm.connect()
        try:
            return await drive(arm, np.full(7, -0.2), 0.2, sim)
        finally:
            await arm.close()

    gripper_q = math.nan

    async def main() -> ArmState:
        nonlocal gripper_q
        await killed()
        await sim.advance(2.0)
        with sim.runner.lock:
            assert all(c.torque_enabled()) and all(s.watchdog_tripped for s in c.joints)
            assert np.allclose(c.joint_velocities(), 0.0, atol=1e-6)  # the watchdog stopped it
            gripper_q = c.gripper.angle
        return await restarted()

    st = asyncio.run(main())
    assert np.allclose(st.dq, -0.2, atol=ct.RAD_S_PER_VEL_COUNT)  # the new bridge moves it
    with sim.runner.lock:
        assert not any(s.watchdog_tripped for s in c.joints)
        assert c.gripper.angle == pytest.approx(gripper_q, abs=0.01)  # held where it was


def test_watchdog_fired_unseen_by_the_bridge_is_found_and_rearmed(sim: Sim) -> None:
    """A servo whose watchdog fired while the bridge saw no pause of its own (the bytes were held
    up between host and servo) refuses goals silently: the periodic read of item 98 finds it."""
    arm = DynamixelArm(sim.runner.port, clock=sim.clock)
    c = sim.runner.chain

    async def body(arm: DynamixelArm) -> None:
        await drive(arm, np.full(7, 0.3), 0.1, sim)
        with sim.runner.lock:
            c.servo(3).mem[ct.BUS_WATCHDOG] = ct.BUS_WATCHDOG_ERROR  # fired, as after a held-up bus
        st = await drive(arm, np.full(7, 0.3), 0.3, sim)  # ≥ WATCHDOG_CHECK_EVERY cycles
        assert arm.watchdog_trips == 1 and arm.watchdog_rearms == 0
        with sim.runner.lock:
            assert not c.servo(3).watchdog_tripped
        assert np.allclose(st.dq, 0.3, atol=ct.RAD_S_PER_VEL_COUNT)  # servo 3 moves again

    run(arm, body)


def test_bad_input_and_config() -> None:
    with pytest.raises(ConfigError):
        DynamixelArm("/dev/null", joint_ids=(1, 2, 3))
    with pytest.raises(ConfigError):
        DynamixelArm("/dev/null", joint_models=["XM430-W350"] * 6 + ["AX-12"])
    with pytest.raises(ConfigError):
        DynamixelArm("/dev/null", directions=[1, 1, 1, 1, 1, 1, 2])
    with pytest.raises(ConfigError):
        DynamixelArm("/dev/null", watchdog_s=10.0)
    with pytest.raises(ConfigError):
        DynamixelArm("/dev/null", q_min=[0.0] * 5)
    with pytest.raises(ConfigError):
        DynamixelArm("/dev/null", dq_max=math.nan)
    with pytest.raises(ConfigError):
        DynamixelArm("/dev/null", q_min=0.5, q_max=0.1)


def test_missing_servo_times_out(runner: ServoChainThread) -> None:
    """Hardware path: no end marker, the reply timeout on the wall clock. The missing servo is
    the first one pinged, so no late reply of a present servo can be what times out. At
    bring-up the retry waits 3× longer (10 ms, then 30 ms)."""
    arm = DynamixelArm(runner.port, joint_ids=(9, 2, 3, 4, 5, 6, 7), timeout_s=0.01, retries=1)

    async def main() -> None:
        with pytest.raises(DeviceTimeout, match=r"no status from id\(s\) \[9\] in 30\.0 ms"):
            await arm.connect()
        await arm.close()

    asyncio.run(main())
    assert arm.counters.timeouts == 2 and arm.counters.retries == 1


def test_missing_servo_known_from_the_end_marker(sim: Sim) -> None:
    """Lockstep: the chain's end marker says the answer is complete, so the missing servo is
    known without waiting out any timeout (the default 20 ms is never what decides)."""
    arm = DynamixelArm(sim.runner.port, joint_ids=(1, 2, 3, 4, 5, 6, 9), retries=1, clock=sim.clock)

    async def main() -> None:
        with pytest.raises(DeviceTimeout, match=r"\[9\] \(the simulated bus answered without"):
            await arm.connect()
        await arm.close()

    asyncio.run(main())
    assert arm.counters.timeouts == 2 and arm.counters.retries == 1


def test_wrong_model_rejected(sim: Sim) -> None:
    arm = DynamixelArm(sim.runner.port, clock=sim.clock, joint_models=["XM430-W350"] * 7)

    async def main() -> None:
        with pytest.raises(ConfigError, match="servo 1"):
            await arm.connect()
        await arm.close()

    asyncio.run(main())


def test_bad_goal_rejected_before_the_wire(sim: Sim) -> None:
    arm = DynamixelArm(sim.runner.port, clock=sim.clock)

    async def body(arm: DynamixelArm) -> None:
        n = arm.counters.transactions
        for bad in (np.full(7, np.nan), np.zeros(6), np.array([0, 0, 0, np.inf, 0, 0, 0])):
            with pytest.raises(InvalidInputError):
                await arm.cycle(bad)
        assert arm.counters.transactions == n

    run(arm, body)


def test_sync_write_goal_bytes_on_the_wire(sim: Sim) -> None:
    """The goal the backend writes is the rate over 0.229 rpm, signed, per servo."""
    arm = DynamixelArm(sim.runner.port, clock=sim.clock)

    async def body(arm: DynamixelArm) -> None:
        dq = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7])
        await arm.cycle(dq)
        with sim.runner.lock:
            raw = [struct.unpack("<i", bytes(s.mem[104:108]))[0] for s in sim.runner.chain.joints]
        assert raw == [round(v / ct.RAD_S_PER_VEL_COUNT) for v in dq]

    run(arm, body)


def lost_and_corrupted_replies(arm: DynamixelArm, chain: ServoChainThread | Sim) -> None:
    """One garbled reply is retried at once, one lost reply after a timeout; losing every
    attempt of a cycle is a :class:`DeviceTimeout`, and the next cycle works again."""
    r = chain.runner if isinstance(chain, SimTime) else chain

    async def body(arm: DynamixelArm) -> None:
        c = arm.counters
        await arm.cycle(np.zeros(7))
        r0, t0, b0 = c.retries, c.timeouts, c.bad_frames
        with r.lock:
            r.chain.inject_reply_faults(corrupt=1)
        await arm.cycle(np.zeros(7))  # garbled reply → immediate retry
        assert (c.retries, c.timeouts) == (r0 + 1, t0) and c.bad_frames > b0
        with r.lock:
            r.chain.inject_reply_faults(drop=1)
        await arm.cycle(np.zeros(7))  # lost reply → timeout, retry
        assert (c.retries, c.timeouts) == (r0 + 2, t0 + 1)
        with r.lock:
            r.chain.inject_reply_faults(drop=8 * 3)  # every attempt of one cycle
        with pytest.raises(DeviceTimeout):
            await arm.cycle(np.zeros(7))
        assert arm.errors == 1
        assert (c.retries, c.timeouts) == (r0 + 4, t0 + 4)
        st = await arm.cycle(np.full(7, 0.1))  # the bus recovers
        assert st.q.shape == (7,)

    run(arm, body)


def test_retries_on_lost_and_corrupted_replies(sim: Sim) -> None:
    """On sim time: the end marker makes a lost reply a timeout at once."""
    lost_and_corrupted_replies(DynamixelArm(sim.runner.port, retries=2, clock=sim.clock), sim)


def test_retries_on_lost_replies_on_the_wall_clock(runner: ServoChainThread) -> None:
    """Hardware path: the lost reply is waited out on the wall clock (``timeout_s``); the counts
    are the same however busy the machine is, as present servos answer well within it."""
    arm = DynamixelArm(runner.port, timeout_s=WALL_SLACK_S, retries=2)
    lost_and_corrupted_replies(arm, runner)


def test_old_firmware_rejected(sim: Sim) -> None:
    with sim.runner.lock:
        sim.runner.chain.servo(4).mem[ct.FIRMWARE_VERSION] = 37
    arm = DynamixelArm(sim.runner.port, clock=sim.clock)

    async def main() -> None:
        with pytest.raises(ConfigError, match="servo 4: firmware v37"):
            await arm.connect()
        await arm.close()

    asyncio.run(main())


def test_transport_write_times_out_only_while_bytes_wait() -> None:
    """A write whose bytes all left is done however late the writer runs (a write timeout that
    has passed by the time the call returns cannot fail it); a write whose bytes cannot leave
    (nobody reads the bus) times out."""
    chain = ServoChain()  # no thread: nothing reads the other end
    tr = SerialTransport(chain.port)
    tr.write_timeout_s = 1e-9  # over before the write returns, as for a descheduled process
    tr.open()
    try:
        tr.send(dxl.ping(1))
        assert tr.counters.bytes_tx == len(dxl.ping(1))
        tr.write_timeout_s = 0.05
        with pytest.raises(LinkError, match="write timed out"):
            tr.send(bytes(1 << 20))  # far more than the pty buffers
    finally:
        tr.close()
        chain.close()


def test_transport_refuses_a_len_1024_header_before_a_real_status() -> None:
    """On a real pty: the bus answers a read with a false header claiming LEN = 1024 and then
    the servo's status. The transport refuses the header at once (longer than any answer to
    that read) and returns the status, rather than waiting for a kilobyte until it times out."""
    import os
    import select
    import threading

    master, slave = os.openpty()
    tr = SerialTransport(os.ttyname(slave))
    tr.open()
    good = dxl.encode_status(1, 0, struct.pack("<i", 2048))

    def bus() -> None:  # answers the first request it sees
        select.select([master], [], [], 10.0)
        os.read(master, 4096)
        os.write(master, dxl.HEADER + bytes((1, 0x00, 0x04, dxl.STATUS)) + good)

    th = threading.Thread(target=bus, daemon=True)
    th.start()
    try:
        (pk,) = tr.transact(dxl.read(1, ct.PRESENT_POSITION, 4), [1], timeout_s=5.0)
        assert struct.unpack("<i", pk.params)[0] == 2048
        assert tr.counters.bad_frames >= 1
    finally:
        th.join(timeout=10)
        tr.close()
        os.close(master)
        os.close(slave)
