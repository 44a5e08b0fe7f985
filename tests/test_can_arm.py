"""MIT-mode CAN codec and the CAN arm backend on python-can's virtual bus.

The backend tests run on sim time (:mod:`arm_helpers`): the actuators' thread only answers
frames, the physics and the arm's clock move when the test advances them. The missing-actuator
test is the hardware path (real-time actuators, monotonic clock, wall-clock reply timeout) and
asserts the outcome only.
"""

from __future__ import annotations

import asyncio
import math
import uuid
from collections.abc import Iterator

import can
import numpy as np
import pytest
from arm_helpers import CAN_REPLY_SLACK_S, SimTime, drive, running, wait_until
from hypothesis import given
from hypothesis import strategies as st

from bridge.app.config import from_dict
from bridge.errors import DeviceTimeout, InvalidInputError, ProtocolError
from drivers import registry
from drivers.arm.can import protocol as mit
from drivers.arm.can.backend import CanArm
from drivers.registry import lookup
from sim.servos.can_actuators import CanActuatorSet, CanActuatorThread

pytestmark = pytest.mark.timeout(60)
LIM = mit.MitLimits()
RES = mit.resolution(LIM)


def fl(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@given(fl(-12.5, 12.5), fl(-65, 65), fl(0, 500), fl(0, 5), fl(-18, 18))
def test_command_roundtrip_within_one_count(
    p: float, v: float, kp: float, kd: float, t: float
) -> None:
    data = mit.encode_command(mit.MitCommand(p, v, kp, kd, t))
    assert len(data) == 8 and data not in mit.SPECIAL
    c = mit.decode_command(data)
    assert abs(c.p - p) <= RES.p / 2 + 1e-12
    assert abs(c.v - v) <= RES.v / 2 + 1e-12
    assert abs(c.kp - kp) <= RES.kp / 2 + 1e-12
    assert abs(c.kd - kd) <= RES.kd / 2 + 1e-12
    assert abs(c.t_ff - t) <= RES.t_ff * 3.5 + 1e-12  # a few counts when it dodges a special frame


@given(
    st.integers(0, 255),
    fl(-12.5, 12.5),
    fl(-65, 65),
    fl(-18, 18),
    st.none() | fl(-40, 120),
    st.integers(0, 255),
)
def test_feedback_roundtrip(
    i: int, p: float, v: float, t: float, temp: float | None, err: int
) -> None:
    data = mit.encode_feedback(mit.MitFeedback(i, p, v, t, temp, err))
    fb = mit.decode_feedback(data)
    assert fb.motor_id == i
    assert abs(fb.p - p) <= RES.p / 2 + 1e-12 and abs(fb.v - v) <= RES.v / 2 + 1e-12
    assert abs(fb.t - t) <= RES.t_ff / 2 + 1e-12
    if temp is None:
        assert len(data) == 6 and fb.temperature_C is None
    else:
        assert fb.temperature_C == round(temp) and fb.error == err


def test_bit_layout() -> None:
    # all-zero fields; then p at the top of its range and t at the bottom
    z = mit.encode_command(mit.MitCommand(-12.5, -65, 0, 0, -18))
    assert z == bytes(8)
    d = mit.encode_command(mit.MitCommand(12.5, -65, 0, 0, -18))
    assert d == b"\xff\xff" + bytes(6)
    mid = mit.encode_command(mit.MitCommand(0, 0, 0, 0, 0))
    assert mid[2] == 0x80 and mid[3] >> 4 == 0x0  # v = 2048 → 0x800 split over bytes 2–3
    assert mit.float_to_uint(0.0, -1, 1, 12) == 2048  # round half to even of 2047.5
    with pytest.raises(InvalidInputError):
        mit.encode_command(mit.MitCommand(math.nan, 0, 0, 0, 0))
    with pytest.raises(ProtocolError):
        mit.decode_command(mit.ENTER_MOTOR_MODE)
    with pytest.raises(ProtocolError):
        mit.decode_feedback(b"\x01\x02")
    # all-max command would alias EXIT/ZERO/ENTER: the codec nudges torque by a count
    t_exit = mit.uint_to_float(0xFFD, -18, 18, 12)
    top = mit.encode_command(mit.MitCommand(12.5, 65, 500, 5, t_exit))
    assert top not in mit.SPECIAL
    assert t_exit - 3.5 * RES.t_ff < mit.decode_command(top).t_ff < t_exit


def test_actuator_set_physics_on_virtual_bus() -> None:
    ch = f"unit-{uuid.uuid4().hex}"
    host = can.Bus(interface="virtual", channel=ch)
    dev = can.Bus(interface="virtual", channel=ch)
    try:
        acts = CanActuatorSet(dev, gripper_id=None)
        host.send(can.Message(arbitration_id=1, data=mit.ENTER_MOTOR_MODE, is_extended_id=False))
        acts.poll_io()
        fb = host.recv(1.0)
        assert fb is not None and mit.decode_feedback(bytes(fb.data)).motor_id == 1
        assert acts.torque_enabled()[0] and not acts.torque_enabled()[1]
        # a pure spring: kp (p_des − p) settles at p_des with a constant load offset
        host.send(
            can.Message(
                arbitration_id=1,
                data=mit.encode_command(mit.MitCommand(0.5, 0, 20, 1.0, 0)),
                is_extended_id=False,
            )
        )
        acts.poll_io()
        acts.set_load_torques([1.0, 0, 0, 0, 0, 0, 0])
        for k in range(3000):
            acts.step(k * 1e-3, 1e-3)
        # steady state: kp (0.5 − p) = load → p = 0.5 − 1/20
        assert acts.joint_positions()[0] == pytest.approx(0.5 - 1.0 / 20, abs=2e-3)
        assert acts.joint_currents()[0] == pytest.approx(1.0, abs=0.05)
    finally:
        host.shutdown()
        dev.shutdown()


Sim = SimTime[CanActuatorThread]


@pytest.fixture
def can_sim() -> Iterator[tuple[Sim, str]]:
    ch = f"arm-{uuid.uuid4().hex}"
    with running(CanActuatorThread(ch, manual_time=True)) as r:
        yield SimTime(r), ch


def test_registered() -> None:
    assert lookup("arm", "can") is CanArm


def test_backend_velocity_gripper_reboot(can_sim: tuple[Sim, str]) -> None:
    sim, ch = can_sim
    r = sim.runner
    arm = CanArm(
        ch,
        "virtual",
        directions=[1, -1, 1, 1, 1, 1, 1],
        timeout_s=CAN_REPLY_SLACK_S,
        clock=sim.clock,
    )

    async def main() -> None:
        await arm.connect()
        try:
            with r.lock:
                assert all(r.set.torque_enabled())
            dq = np.array([0.4, 0.4, -0.3, 0.2, 0.0, -0.2, 0.1])
            st0 = await arm.cycle(np.zeros(7))
            st = await drive(arm, dq, 0.5, sim)
            moved = st.q - st0.q
            assert np.all(np.sign(moved[dq != 0]) == np.sign(dq[dq != 0]))
            assert abs(moved[4]) < 0.01
            assert np.allclose(st.q, [0.2, 0.2, -0.15, 0.1, 0, -0.1, 0.05], atol=0.04)
            # joint 2 runs opposite on the actuator
            with r.lock:
                assert r.set.joint_positions()[1] < -0.1
                r.set.set_obstacle_width(0.05)
            await arm.set_gripper(0.0, current_limit_A=0.3)
            st = await drive(arm, np.zeros(7), 1.2, sim)
            assert st.gripper_pos == pytest.approx(0.05, abs=2e-3)
            assert abs(st.gripper_current_A) == pytest.approx(0.3, abs=0.02)
            assert arm.grasp_detected()
            await arm.reboot(3)
            st = await arm.cycle(np.zeros(7))
            with r.lock:
                assert r.set.torque_enabled()[3]
            with pytest.raises(InvalidInputError):
                await arm.reboot(9)
        finally:
            await arm.close()
        assert arm.timeouts == 0 and arm.retried == 0

    asyncio.run(main())

    def torque_off() -> bool:  # EXIT frames get no answer: the thread takes them in on its own
        with r.lock:
            return not any(r.set.torque_enabled())

    assert wait_until(torque_off)


def test_the_config_and_the_arm_models_limits_reach_the_backend(can_sim: tuple[Sim, str]) -> None:
    """As the service builds it (``from_config`` with the arm model's limits): directions and
    zero offsets from ``[arm]``, rates clamped to ``dq_max`` and stopped at ``q_max``, the same
    guard as the Dynamixel backend's (tests/test_dxl_backend.py)."""
    sim, ch = can_sim
    r = sim.runner
    dirs = [1, -1, 1, -1, 1, -1, 1]
    offs = [0.1, 0.0, 0.2, 0.0, 0.0, 0.0, 0.3]
    cfg = from_dict(
        {
            "arm": {
                "backend": "can",
                "can_channel": ch,
                "can_interface": "virtual",
                "directions": dirs,
                "zero_offsets_rad": offs,
            }
        }
    )
    arm = registry.from_config("arm", cfg.arm, clock=sim.clock, q_min=-1.0, q_max=0.05, dq_max=0.5)
    arm.timeout_s = CAN_REPLY_SLACK_S

    async def main() -> None:
        await arm.connect()
        try:
            st = await arm.cycle(np.zeros(7))
            # q = direction · (actuator angle − offset), actuator angle 0 at start
            assert np.allclose(st.q, -np.array(dirs) * np.array(offs), atol=2e-3)
            st = await drive(arm, np.full(7, 2.0), 0.1, sim)  # clamped to 0.5 rad/s
            assert np.all(np.abs(st.dq) <= 0.5 + 0.05) and np.all(st.dq > 0.2)
            st = await drive(arm, np.full(7, 2.0), 0.9, sim)  # stops at q_max
            assert np.allclose(st.q, 0.05, atol=0.02)
            with r.lock:
                assert np.all(np.abs(r.set.joint_velocities()) < 0.05)
            st = await drive(arm, np.full(7, -0.5), 0.1, sim)  # away from the limit is allowed
            assert np.all(st.dq < 0)
        finally:
            await arm.close()

    asyncio.run(main())


def test_backend_timeout_when_an_actuator_is_missing() -> None:
    """Hardware path: real-time actuators, the monotonic clock. Actuator 8 never answers, so it
    times out on every attempt whatever the load; the present ones answer well within the
    timeout, which is waited out only for the missing one."""
    ch = f"arm-{uuid.uuid4().hex}"
    with running(CanActuatorThread(ch, joint_ids=(1, 2, 3, 4, 5, 6, 7), gripper_id=None)):
        arm = CanArm(ch, "virtual", gripper_id=8, timeout_s=0.5, retries=1)

        async def main() -> None:
            with pytest.raises(DeviceTimeout, match=r"no feedback from \[8\] after 1 retries"):
                await arm.connect()

        asyncio.run(main())
        assert arm.timeouts == 2 and arm.retried == 1
