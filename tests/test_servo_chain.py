"""The simulated servo chain, driven deterministically through its real pty with our codec."""

from __future__ import annotations

import math
import os
import select
import struct
import termios
import tty
from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.errors import InvalidInputError
from drivers.arm.dynamixel import control_table as ct
from drivers.arm.dynamixel import protocol as dxl
from drivers.arm.dynamixel.protocol import ErrorCode, Packet, PacketParser
from sim.servos import ServoChain, ServoChainThread

pytestmark = pytest.mark.timeout(30)


class Host:
    """The client end of the pty; the chain is polled by hand (no thread, no wall clock)."""

    def __init__(self, chain: ServoChain) -> None:
        self.chain = chain
        self.fd = os.open(chain.port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        a = termios.tcgetattr(self.fd)
        a[3] &= ~termios.ECHO
        termios.tcsetattr(self.fd, termios.TCSANOW, a)
        self.parser = PacketParser()

    def xfer(self, raw: bytes) -> list[Packet]:
        os.write(self.fd, raw)
        self.chain.poll_io()
        data = b""
        while True:
            try:
                chunk = os.read(self.fd, 4096)
            except BlockingIOError:
                break
            if not chunk:
                break
            data += chunk
        return [e for e in self.parser.feed(data) if isinstance(e, Packet)]

    def write(self, dxl_id: int, addr: int, data: bytes) -> int:
        (p,) = self.xfer(dxl.write(dxl_id, addr, data))
        return p.error

    def read(self, dxl_id: int, addr: int, n: int) -> bytes:
        (p,) = self.xfer(dxl.read(dxl_id, addr, n))
        assert p.error & 0x7F == 0
        return p.params

    def read_i32(self, dxl_id: int, addr: int) -> int:
        return int(struct.unpack("<i", self.read(dxl_id, addr, 4))[0])

    def close(self) -> None:
        os.close(self.fd)


@pytest.fixture
def host() -> Iterator[Host]:
    chain = ServoChain(honour_return_delay=False)
    h = Host(chain)
    yield h
    h.close()
    chain.close()


def run(chain: ServoChain, seconds: float, dt: float = 1e-3) -> None:
    for _ in range(round(seconds / dt)):
        chain.step(chain.t + dt, dt)


def test_ping_models_and_broadcast_ping(host: Host) -> None:
    want = {1: 1120, 2: 1120, 3: 1020, 4: 1020, 5: 1020, 6: 1020, 7: 1020, 8: 1020}
    for i, num in want.items():
        (p,) = host.xfer(dxl.ping(i))
        assert p.id == i and p.error == 0
        assert struct.unpack("<HB", p.params)[0] == num
    assert host.xfer(dxl.ping(9)) == []  # nobody there
    ps = host.xfer(dxl.ping(dxl.BROADCAST_ID))
    assert [p.id for p in ps] == list(range(1, 9))


def test_defaults_in_the_table(host: Host) -> None:
    assert host.read(1, ct.RETURN_DELAY_TIME, 1) == b"\xfa"  # 250 × 2 µs
    assert host.read(1, ct.OPERATING_MODE, 1) == b"\x03"
    assert host.read(1, ct.CURRENT_LIMIT, 2) == struct.pack("<H", 2047)  # XM540
    assert host.read(3, ct.CURRENT_LIMIT, 2) == struct.pack("<H", 1193)  # XM430
    assert host.read_i32(1, ct.PRESENT_POSITION) == 2048  # 0 rad
    assert host.read(1, ct.TORQUE_ENABLE, 1) == b"\x00"


def test_access_range_limit_length_errors(host: Host) -> None:
    assert host.write(1, ct.TORQUE_ENABLE, b"\x01") == 0
    # EEPROM with torque on
    assert host.write(1, ct.OPERATING_MODE, b"\x01") == ErrorCode.ACCESS
    assert host.write(1, ct.RETURN_DELAY_TIME, b"\x00") == ErrorCode.ACCESS
    # read-only
    assert host.write(1, ct.PRESENT_POSITION, b"\x00\x00\x00\x00") == ErrorCode.ACCESS
    assert host.write(1, ct.MODEL_NUMBER, b"\x00\x00") == ErrorCode.ACCESS
    # range: torque enable is 0/1
    assert host.write(1, ct.TORQUE_ENABLE, b"\x02") == ErrorCode.DATA_RANGE
    # limit: goal velocity beyond Velocity Limit (128 on the XM540)
    assert host.write(1, ct.GOAL_VELOCITY, struct.pack("<i", 129)) == ErrorCode.DATA_LIMIT
    assert host.write(1, ct.GOAL_VELOCITY, struct.pack("<i", -128)) == 0
    # length: 2 bytes of a 4-byte item
    assert host.write(1, ct.GOAL_VELOCITY, b"\x01\x00") == ErrorCode.DATA_LENGTH
    # beyond the table
    (p,) = host.xfer(dxl.read(1, 700, 4))
    assert p.error == ErrorCode.ACCESS
    # unknown instruction
    (p,) = host.xfer(dxl.encode_instruction(1, 0x42))
    assert p.error == ErrorCode.INSTRUCTION
    # with torque off the EEPROM write goes through
    assert host.write(1, ct.TORQUE_ENABLE, b"\x00") == 0
    assert host.write(1, ct.OPERATING_MODE, b"\x01") == 0
    assert host.read(1, ct.OPERATING_MODE, 1) == b"\x01"


def test_bad_crc_gets_crc_error_status(host: Host) -> None:
    bad = bytearray(dxl.read(2, 132, 4))
    bad[-2] ^= 0x5A
    (p,) = host.xfer(bytes(bad))
    assert p.id == 2 and p.error == ErrorCode.CRC and p.params == b""
    host.chain.reply_crc_error = False
    assert host.xfer(bytes(bad)) == []
    assert host.chain.rx_crc_errors == 2


def _velocity_mode(host: Host, ids: list[int]) -> None:
    for i in ids:
        assert host.write(i, ct.OPERATING_MODE, b"\x01") == 0
        assert host.write(i, ct.TORQUE_ENABLE, b"\x01") == 0


def test_velocity_mode_moves_at_goal_rate(host: Host) -> None:
    _velocity_mode(host, [3])
    raw = 50
    assert host.write(3, ct.GOAL_VELOCITY, struct.pack("<i", raw)) == 0
    run(host.chain, 1.0)
    w = raw * ct.RAD_S_PER_VEL_COUNT
    q = host.chain.joint_positions()[2]
    # first-order lag τ = 10 ms: q(t) = w (t − τ (1 − e^(−t/τ)))
    assert q == pytest.approx(w * (1.0 - 0.01), rel=2e-3)
    assert host.chain.joint_velocities()[2] == pytest.approx(w, rel=1e-6)
    _c, v, p = ct.decode_state_block(host.read(3, ct.STATE_BLOCK_ADDRESS, 10))
    assert v == raw and p == ct.rad_to_position(q)
    # the other joints stayed put (torque off)
    assert host.chain.joint_positions()[0] == 0.0


def test_current_from_load(host: Host) -> None:
    _velocity_mode(host, [4])
    host.chain.set_load_torques([0, 0, 0, 1.5, 0, 0, 0])
    run(host.chain, 0.05)
    kt = ct.MODELS["XM430-W350"].torque_constant_Nm_per_A
    assert host.chain.joint_currents()[3] == pytest.approx(1.5 / kt)
    raw_c, _, _ = ct.decode_state_block(host.read(4, 126, 10))
    assert raw_c == round(1.5 / kt / 2.69e-3)


def test_bus_watchdog_stops_servo(host: Host) -> None:
    _velocity_mode(host, [5])
    assert host.write(5, ct.BUS_WATCHDOG, b"\x05") == 0  # 100 ms
    assert host.write(5, ct.GOAL_VELOCITY, struct.pack("<i", 100)) == 0
    t_last = host.chain.t
    run(host.chain, 0.09)
    assert host.chain.joint_velocities()[4] > 2.0  # still running within 100 ms
    run(host.chain, 0.05)
    assert host.chain.t - t_last > 0.1
    run(host.chain, 0.1)
    assert host.chain.joint_velocities()[4] == pytest.approx(0.0, abs=1e-3)
    assert host.read(5, ct.BUS_WATCHDOG, 1) == b"\xff"
    # goals refused until the watchdog is cleared
    assert host.write(5, ct.GOAL_VELOCITY, struct.pack("<i", 10)) == ErrorCode.DATA_RANGE
    assert host.write(5, ct.BUS_WATCHDOG, b"\x05") == ErrorCode.DATA_RANGE
    assert host.write(5, ct.BUS_WATCHDOG, b"\x00") == 0
    assert host.write(5, ct.GOAL_VELOCITY, struct.pack("<i", 10)) == 0


def test_traffic_keeps_watchdog_fed(host: Host) -> None:
    _velocity_mode(host, [5])
    host.write(5, ct.BUS_WATCHDOG, b"\x05")
    host.write(5, ct.GOAL_VELOCITY, struct.pack("<i", 100))
    for _ in range(10):
        run(host.chain, 0.05)
        host.xfer(dxl.sync_read(126, 10, [5]))
    assert host.read(5, ct.BUS_WATCHDOG, 1) == b"\x05"
    assert host.chain.joint_velocities()[4] > 2.0


def test_reboot_drops_torque_keeps_eeprom(host: Host) -> None:
    _velocity_mode(host, [2])
    host.write(2, ct.GOAL_VELOCITY, struct.pack("<i", 60))
    run(host.chain, 0.2)
    q = host.chain.joint_positions()[1]
    (p,) = host.xfer(dxl.reboot(2))
    assert p.error == 0
    assert not host.chain.torque_enabled()[1]
    assert host.read(2, ct.TORQUE_ENABLE, 1) == b"\x00"
    assert host.read(2, ct.OPERATING_MODE, 1) == b"\x01"  # EEPROM survives
    assert host.read_i32(2, ct.GOAL_VELOCITY) == 0
    run(host.chain, 0.1)
    assert host.chain.joint_positions()[1] == q  # no holding torque: the world moves it
    host.chain.set_joint_state(1, q - 0.1)
    assert host.read_i32(2, ct.PRESENT_POSITION) == ct.rad_to_position(q - 0.1)


def test_factory_reset(host: Host) -> None:
    host.write(6, ct.RETURN_DELAY_TIME, b"\x00")
    host.write(6, ct.TORQUE_ENABLE, b"\x01")
    (p,) = host.xfer(dxl.factory_reset(6, 0x02))
    assert p.error == ErrorCode.RESULT_FAIL  # refused with torque on
    host.write(6, ct.TORQUE_ENABLE, b"\x00")
    (p,) = host.xfer(dxl.factory_reset(6, 0x02))
    assert p.error == 0
    assert host.read(6, ct.RETURN_DELAY_TIME, 1) == b"\xfa"
    assert host.read(6, ct.ID, 1) == b"\x06"  # kept by option 0x02


def test_reg_write_action(host: Host) -> None:
    (p,) = host.xfer(dxl.reg_write(7, ct.LED, b"\x01"))
    assert p.error == 0 and host.read(7, ct.REGISTERED_INSTRUCTION, 1) == b"\x01"
    assert host.read(7, ct.LED, 1) == b"\x00"
    assert host.xfer(dxl.action()) == []  # broadcast: no reply
    assert host.read(7, ct.LED, 1) == b"\x01"
    (p,) = host.xfer(dxl.action(7))
    assert p.error == ErrorCode.INSTRUCTION  # nothing registered


def test_sync_and_bulk(host: Host) -> None:
    ids = [1, 2, 3, 4, 5, 6, 7]
    for i in ids:
        host.write(i, ct.OPERATING_MODE, b"\x01")
    assert host.xfer(dxl.sync_write(ct.TORQUE_ENABLE, 1, dict.fromkeys(ids, b"\x01"))) == []
    goals = {i: struct.pack("<i", 10 * i) for i in ids}
    replies = host.xfer(dxl.sync_write(104, 4, goals) + dxl.sync_read(126, 10, [*ids, 8]))
    assert [p.id for p in replies] == [*ids, 8]
    assert all(len(p.params) == 10 for p in replies)
    run(host.chain, 0.2)
    replies = host.xfer(dxl.sync_read(126, 10, ids))
    assert [ct.decode_state_block(p.params)[1] for p in replies] == [10 * i for i in ids]
    assert (
        host.xfer(
            dxl.bulk_write([(1, ct.LED, b"\x01"), (8, ct.GOAL_CURRENT, struct.pack("<h", 100))])
        )
        == []
    )
    replies = host.xfer(
        dxl.bulk_read([(8, ct.GOAL_CURRENT, 2), (1, ct.LED, 1), (3, ct.MODEL_NUMBER, 2)])
    )
    assert [(p.id, p.params) for p in replies] == [
        (8, struct.pack("<h", 100)),
        (1, b"\x01"),
        (3, struct.pack("<H", 1020)),
    ]


def test_status_return_level(host: Host) -> None:
    host.xfer(dxl.write(4, ct.STATUS_RETURN_LEVEL, b"\x01"))
    assert host.read(4, ct.STATUS_RETURN_LEVEL, 1) == b"\x01"
    assert host.xfer(dxl.write(4, ct.LED, b"\x01")) == []  # write not acknowledged
    assert len(host.xfer(dxl.read(4, ct.LED, 1))) == 1
    host.xfer(dxl.write(4, ct.STATUS_RETURN_LEVEL, b"\x00"))
    assert host.xfer(dxl.read(4, ct.LED, 1)) == []
    assert len(host.xfer(dxl.ping(4))) == 1  # PING always answers


def _gripper_on(host: Host, current: int) -> None:
    assert host.write(8, ct.OPERATING_MODE, b"\x05") == 0
    assert host.write(8, ct.GOAL_CURRENT, struct.pack("<h", current)) == 0
    assert host.write(8, ct.TORQUE_ENABLE, b"\x01") == 0


def test_gripper_closes_and_stalls_on_the_object(host: Host) -> None:
    chain = host.chain
    assert chain.gripper_opening_m() == pytest.approx(0.12)
    _gripper_on(host, 200)
    # open → half
    g = chain.gripper_geometry
    host.write(8, ct.GOAL_POSITION, struct.pack("<i", ct.rad_to_position(g.angle_rad(0.06))))
    run(chain, 1.0)
    assert chain.gripper_opening_m() == pytest.approx(0.06, abs=1e-3)
    # the cylinder is between the fingers: closing stalls at its width
    host.write(8, ct.GOAL_POSITION, struct.pack("<i", ct.rad_to_position(g.angle_rad(0.08))))
    run(chain, 1.0)
    chain.set_obstacle_width(0.07)
    host.write(8, ct.GOAL_POSITION, struct.pack("<i", ct.rad_to_position(g.angle_rad(0.0))))
    run(chain, 1.0)
    assert chain.gripper_opening_m() == pytest.approx(0.07, abs=1e-9)
    assert abs(chain.gripper_current_A()) == pytest.approx(200 * 2.69e-3)
    raw_c, raw_v, _ = ct.decode_state_block(host.read(8, 126, 10))
    assert abs(raw_c) == 200 and raw_v == 0
    # declared while the fingers already passed its width (within a step): back on its surface
    chain.set_obstacle_width(0.075)
    assert chain.gripper_opening_m() == pytest.approx(0.075)
    run(chain, 0.2)
    assert chain.gripper_opening_m() == pytest.approx(0.075)
    # object gone: it closes
    chain.set_obstacle_width(None)
    run(chain, 1.0)
    assert chain.gripper_opening_m() == pytest.approx(0.0, abs=1e-3)


def test_position_limit_on_goal(host: Host) -> None:
    _gripper_on(host, 100)
    assert host.write(8, ct.GOAL_POSITION, struct.pack("<i", 5000)) == ErrorCode.DATA_LIMIT


def test_joint_stops() -> None:
    chain = ServoChain(honour_return_delay=False, q_min=[-0.1] * 7, q_max=[0.1] * 7)
    h = Host(chain)
    try:
        _velocity_mode(h, [1])
        h.write(1, ct.GOAL_VELOCITY, struct.pack("<i", 100))
        run(chain, 0.5)
        assert chain.joint_positions()[0] == pytest.approx(0.1)
        assert chain.joint_velocities()[0] == 0.0
        assert chain.joint_currents()[0] == pytest.approx(2047 * 2.69e-3)  # stalled
    finally:
        h.close()
        chain.close()


def test_return_delay_is_honoured() -> None:
    chain = ServoChain(honour_return_delay=True)
    h = Host(chain)
    try:
        os.write(h.fd, dxl.ping(1))
        chain.poll_io()
        due = chain.next_due()
        assert due is not None
        with pytest.raises(BlockingIOError):  # 500 µs not yet over
            os.read(h.fd, 100)
        while chain.next_due() is not None:
            chain.poll_io()
        (p,) = h.parser.feed(os.read(h.fd, 100))
        assert isinstance(p, Packet) and p.id == 1
    finally:
        h.close()
        chain.close()


def test_units() -> None:
    assert ct.position_to_rad(2048) == 0.0
    assert ct.position_to_rad(3072) == pytest.approx(math.pi / 2)
    assert ct.rad_to_position(-math.pi) == 0
    assert ct.velocity_to_rad_s(1) == pytest.approx(0.229 * 2 * math.pi / 60)
    assert ct.rad_s_to_velocity(ct.velocity_to_rad_s(-77)) == -77
    assert ct.current_to_A(1000) == pytest.approx(2.69)
    assert ct.describe_hardware_error(0x24) == "overheating|overload"
    ee = {it.name for it in ct.ITEMS if it.eeprom}
    assert {"id", "baud_rate", "return_delay_time", "operating_mode", "velocity_limit"} <= ee
    assert not ct.ITEMS_BY_NAME["bus_watchdog"].eeprom
    addr = {it.name: (it.address, it.size) for it in ct.ITEMS}
    assert addr["goal_position"] == (116, 4) and addr["present_current"] == (126, 2)
    assert addr["hardware_error_status"] == (70, 1) and addr["present_temperature"] == (146, 1)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    st.lists(
        st.binary(max_size=40)
        | st.builds(
            dxl.encode_instruction,
            st.sampled_from([1, 2, 8, 9, dxl.BROADCAST_ID]),
            st.sampled_from([*list(dxl.Instruction), 0x00, 0x42]),
            st.binary(max_size=30),
        ),
        max_size=8,
    )
)
def test_chain_survives_fuzz(host: Host, chunks: list[bytes]) -> None:
    """Random bytes and random (well-framed) instructions: the chain never raises and keeps
    answering afterwards."""
    for c in chunks:
        if len(c) > 7 and c[7] == dxl.Instruction.FACTORY_RESET:
            continue  # a reset may renumber servos (ID 1), which is legal but breaks the ping
        host.xfer(c)
        host.chain.step(host.chain.t + 1e-3, 1e-3)
    host.xfer(b"\x00" * 1100)  # flush any frame a false header left half-open
    # (a fuzzed WRITE may legally renumber a servo: ask everyone)
    assert len(host.xfer(dxl.ping(dxl.BROADCAST_ID))) >= 1
    assert host.chain.rx_packets > 0


def test_caller_paced_runner_moves_only_when_advanced() -> None:
    """``manual_time``: the thread answers the bus at the current sim time; the physics and the
    chain's time (the bus watchdog's) move only in whole steps of ``advance``."""
    r = ServoChainThread(ServoChain(honour_return_delay=False), manual_time=True).start()
    h = Host(r.chain)
    try:
        with r.lock:
            assert h.write(1, ct.BUS_WATCHDOG, b"\x05") == 0  # 100 ms
            assert h.write(1, ct.OPERATING_MODE, b"\x01") == 0
            assert h.write(1, ct.TORQUE_ENABLE, b"\x01") == 0
            assert h.write(1, ct.GOAL_VELOCITY, struct.pack("<i", 20)) == 0
        os.write(h.fd, dxl.ping(1))  # answered by the thread, not by a step
        assert wait_for_reply(h) and r.chain.t == 0.0 and r.chain.servo(1).angle == 0.0
        assert r.advance(0.05) == 0.05 and r.chain.t == 0.05
        rate = r.chain.servo(1).rate
        assert rate == pytest.approx(20 * ct.RAD_S_PER_VEL_COUNT, rel=0.01)
        assert not r.chain.servo(1).watchdog_tripped  # 50 ms of the 100 ms since the last write
        r.advance(0.06)
        assert r.chain.servo(1).watchdog_tripped and r.t == pytest.approx(0.11, abs=1e-12)
        with pytest.raises(InvalidInputError, match="whole number"):
            r.advance(0.0005)
        with pytest.raises(InvalidInputError):
            r.advance(-0.001)
    finally:
        h.close()
        r.stop()
    assert r.error is None
    rt = ServoChainThread(ServoChain())
    with pytest.raises(InvalidInputError, match="manual_time"):
        rt.advance(0.001)
    rt.chain.close()


def wait_for_reply(h: Host, timeout_s: float = 10.0) -> bool:
    """Wait (a liveness bound, not a speed test) for one status packet on the host's end."""
    r, _, _ = select.select([h.fd], [], [], timeout_s)
    return bool(r) and any(isinstance(e, Packet) for e in h.parser.feed(os.read(h.fd, 4096)))
