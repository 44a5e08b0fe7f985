"""The official ROBOTIS SDK (dynamixel-sdk) against the simulated chain on a real pty.

The SDK busy-polls the port while it waits for a reply (≈ one core per transaction), so these
tests stay few and short. The chain's thread answers the bus; its physics move only when the
test advances them (``manual_time``), so what the tests read does not depend on how the
machine scheduled the thread.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator

import dynamixel_sdk as sdk
import pytest

from drivers.arm.dynamixel import control_table as ct
from sim.servos import ServoChain, ServoChainThread

pytestmark = pytest.mark.timeout(60)


Bus = tuple[ServoChainThread, sdk.PortHandler, sdk.Protocol2PacketHandler]
REPLY_LATENCY_MS = 500


@pytest.fixture
def bus(monkeypatch: pytest.MonkeyPatch) -> Iterator[Bus]:
    # The SDK's reply timeout is 2 × LATENCY_TIMER + 2 ms (34 ms) on the wall clock; a present
    # servo must answer within it however busy the machine is, so give it a second (it is
    # waited out only where nobody answers, and a broadcast ping always waits it out).
    monkeypatch.setattr(sdk.port_handler, "LATENCY_TIMER", REPLY_LATENCY_MS)
    runner = ServoChainThread(ServoChain(), manual_time=True).start()
    port = sdk.PortHandler(runner.port)
    assert port.openPort()
    assert port.setBaudRate(4_000_000)
    yield runner, port, sdk.PacketHandler(2.0)
    port.closePort()
    runner.stop()
    assert runner.error is None


def test_ping_read_write_errors(bus: Bus, monkeypatch: pytest.MonkeyPatch) -> None:
    _runner, port, ph = bus
    for i in range(1, 9):
        model, res, err = ph.ping(port, i)
        assert res == sdk.COMM_SUCCESS and err == 0
        assert model == (1120 if i <= 2 else 1020)
    monkeypatch.setattr(sdk.port_handler, "LATENCY_TIMER", 16)  # nobody there: any load
    _, res, _ = ph.ping(port, 20)
    assert res == sdk.COMM_RX_TIMEOUT
    monkeypatch.setattr(sdk.port_handler, "LATENCY_TIMER", REPLY_LATENCY_MS)
    pos, res, err = ph.read4ByteTxRx(port, 3, ct.PRESENT_POSITION)
    assert (pos, res, err) == (2048, sdk.COMM_SUCCESS, 0)
    res, err = ph.write1ByteTxRx(port, 3, ct.TORQUE_ENABLE, 1)
    assert (res, err) == (sdk.COMM_SUCCESS, 0)
    res, err = ph.write1ByteTxRx(port, 3, ct.OPERATING_MODE, 1)  # EEPROM, torque on
    assert res == sdk.COMM_SUCCESS and err == 7  # access error
    assert "not available" in ph.getRxPacketError(err)
    data, res = ph.broadcastPing(port)
    assert res == sdk.COMM_SUCCESS and sorted(data) == list(range(1, 9))
    assert data[1][0] == 1120


def test_group_sync_write_read_and_bulk_read(bus: Bus) -> None:
    runner, port, ph = bus
    ids = list(range(1, 8))
    for i in ids:
        assert ph.write1ByteTxRx(port, i, ct.OPERATING_MODE, 1) == (sdk.COMM_SUCCESS, 0)
        assert ph.write1ByteTxRx(port, i, ct.TORQUE_ENABLE, 1) == (sdk.COMM_SUCCESS, 0)
    gw = sdk.GroupSyncWrite(port, ph, ct.GOAL_VELOCITY, 4)
    for i in ids:
        assert gw.addParam(i, list(struct.pack("<i", 10 * i)))
    assert gw.txPacket() == sdk.COMM_SUCCESS
    runner.advance(0.15)  # 15 velocity-loop time constants
    gr = sdk.GroupSyncRead(port, ph, ct.PRESENT_CURRENT, 10)
    for i in [*ids, 8]:
        assert gr.addParam(i)
    assert gr.txRxPacket() == sdk.COMM_SUCCESS
    for i in ids:
        assert gr.isAvailable(i, ct.PRESENT_VELOCITY, 4)
        assert gr.getData(i, ct.PRESENT_VELOCITY, 4) == 10 * i
    pos = gr.getData(7, ct.PRESENT_POSITION, 4)
    with runner.lock:
        q7 = runner.chain.joint_positions()[6]
    assert pos == ct.rad_to_position(q7)  # read at this sim time
    assert pos > 2048
    br = sdk.GroupBulkRead(port, ph)
    assert br.addParam(1, ct.MODEL_NUMBER, 2)
    assert br.addParam(8, ct.OPERATING_MODE, 1)
    assert br.addParam(5, ct.GOAL_VELOCITY, 4)
    assert br.txRxPacket() == sdk.COMM_SUCCESS
    assert br.getData(1, ct.MODEL_NUMBER, 2) == 1120
    assert br.getData(8, ct.OPERATING_MODE, 1) == 3
    assert br.getData(5, ct.GOAL_VELOCITY, 4) == 50


def test_reboot_and_stuffed_values(bus: Bus) -> None:
    runner, port, ph = bus
    assert ph.write1ByteTxRx(port, 2, ct.TORQUE_ENABLE, 1) == (sdk.COMM_SUCCESS, 0)
    assert ph.reboot(port, 2) == (sdk.COMM_SUCCESS, 0)
    assert ph.read1ByteTxRx(port, 2, ct.TORQUE_ENABLE) == (0, sdk.COMM_SUCCESS, 0)
    # a value whose bytes contain FF FF FD both ways (SDK stuffs, we unstuff, and back)
    v = int.from_bytes(b"\xff\xff\xfd\x00", "little")
    assert ph.write4ByteTxRx(port, 2, ct.PROFILE_ACCELERATION, 100) == (sdk.COMM_SUCCESS, 0)
    with runner.lock:
        s = runner.chain.servo(2)
        s.mem[224:228] = b"\xff\xff\xfd\x00"  # indirect data 1..4
    assert ph.read4ByteTxRx(port, 2, 224) == (v, sdk.COMM_SUCCESS, 0)
    assert ph.write4ByteTxRx(port, 2, 228, 0x00FDFFFF) == (sdk.COMM_SUCCESS, 0)
    assert bytes(runner.chain.servo(2).mem[228:232]) == b"\xff\xff\xfd\x00"
