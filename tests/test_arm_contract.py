"""One contract, every arm backend: the same ``Arm`` calls against the Dynamixel chain on a pty
and against MIT-mode CAN actuators on a virtual bus, on sim time the test advances
(:mod:`arm_helpers`), so the run is the same on an idle or a loaded machine."""

from __future__ import annotations

import asyncio
import contextlib
import math
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from arm_helpers import CAN_REPLY_SLACK_S, SimTime, drive, running, wait_until

from bridge.errors import InvalidInputError, LinkError
from bridge.types import ArmState
from drivers.arm.base import Arm
from drivers.registry import create
from sim.servos import ServoChain, ServoChainThread
from sim.servos.can_actuators import CanActuatorThread

pytestmark = pytest.mark.timeout(60)


@dataclass
class Rig:
    name: str
    arm: Arm
    sim: Any  # ServoChain or CanActuatorSet (same world-facing API)
    lock: Any
    time: SimTime[Any]


BACKENDS = ("dynamixel", "can")


@contextlib.contextmanager
def make_rig(backend: str) -> Iterator[Rig]:
    if backend == "dynamixel":
        chain = ServoChain()
        chain.end_marker = True  # the transport waits for it: no wall-clock reply timeout
        with running(ServoChainThread(chain, manual_time=True)) as r:
            t = SimTime(r)
            arm = create("arm", "dynamixel", port=r.port, clock=t.clock)
            yield Rig("dynamixel", arm, r.chain, r.lock, t)
    else:
        ch = f"contract-{uuid.uuid4().hex}"
        with running(CanActuatorThread(ch, manual_time=True)) as c:
            tc = SimTime(c)
            arm = create(
                "arm",
                "can",
                channel=ch,
                interface="virtual",
                timeout_s=CAN_REPLY_SLACK_S,
                clock=tc.clock,
            )
            yield Rig("can", arm, c.set, c.lock, tc)


@pytest.fixture(params=BACKENDS)
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    with make_rig(request.param) as r:
        yield r


def test_contract(rig: Rig) -> None:
    arm = rig.arm
    sim = rig.time

    async def main() -> None:
        await arm.connect()
        try:
            with rig.lock:
                assert all(rig.sim.torque_enabled())
            st0 = await arm.cycle(np.zeros(7))
            assert isinstance(st0, ArmState)
            assert st0.q.shape == st0.dq.shape == st0.current_A.shape == (7,)
            assert len(st0.hardware_errors) == 8 and not any(st0.hardware_errors)
            # cycle moves every joint in the commanded direction
            dq = np.array([0.3, -0.3, 0.2, -0.2, 0.25, -0.25, 0.3])
            st = await drive(arm, dq, 0.4, sim)
            assert np.all(np.sign(st.q - st0.q) == np.sign(dq))
            with rig.lock:
                q_sim = rig.sim.joint_positions()
            assert np.allclose(q_sim, st.q, atol=0.03)
            # stop: rates go to zero and the arm holds
            await arm.stop()
            st = await drive(arm, np.zeros(7), 0.3, sim)
            assert np.allclose(st.dq, 0.0, atol=0.03)
            q_hold = st.q
            st = await drive(arm, np.zeros(7), 0.2, sim)
            assert np.allclose(st.q, q_hold, atol=0.01)
            # gripper: open to a width, then close on an object and stall there
            await arm.set_gripper(0.10)
            st = await drive(arm, np.zeros(7), 1.0, sim)
            assert st.gripper_pos == pytest.approx(0.10, abs=3e-3)
            assert not arm.grasp_detected()
            with rig.lock:
                rig.sim.set_obstacle_width(0.06)
            await arm.set_gripper(0.0, 0.4)
            st = await drive(arm, np.zeros(7), 1.5, sim)
            assert st.gripper_pos == pytest.approx(0.06, abs=3e-3)
            assert abs(st.gripper_current_A) == pytest.approx(0.4, abs=0.03)
            assert arm.grasp_detected()
            assert not arm.grasp_detected(still_rad_s=0.0)  # the hook gets the caller's bounds
            # bad input: clear errors, nothing sent
            n = arm.cycles
            for bad in (np.full(7, math.nan), np.zeros(3), np.array([0, 0, 0, math.inf, 0, 0, 0])):
                with pytest.raises(InvalidInputError):
                    await arm.cycle(bad)
            with pytest.raises(InvalidInputError):
                await arm.set_gripper(-0.01)
            for fraction, still in (
                (0.0, 0.05),
                (1.5, 0.05),
                (math.nan, 0.05),
                (0.8, -0.1),
                (0.8, math.inf),
            ):
                with pytest.raises(InvalidInputError):
                    arm.grasp_detected(fraction, still)
            with pytest.raises(InvalidInputError):
                await arm.set_gripper(0.5)
            with pytest.raises(InvalidInputError):
                await arm.reboot(99)
            assert arm.cycles == n
            await arm.cycle(np.zeros(7))  # still healthy
        finally:
            await arm.close()
        with pytest.raises(LinkError):
            await arm.cycle(np.zeros(7))

    asyncio.run(main())

    def torque_off() -> bool:  # torque off gets no answer: the bus takes it in on its own
        with rig.lock:
            return not any(rig.sim.torque_enabled())

    rig.time.take_in()
    assert wait_until(torque_off)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_run_on_sim_time_repeats_exactly(backend: str) -> None:
    """On sim time a run is a function of its commands only: two runs read back the same
    states, stamps included, bit for bit (no wall time leaks into the physics, the stamps or
    the backend's integration), however the machine scheduled them."""

    def one_run() -> list[tuple[float, ...]]:
        out: list[tuple[float, ...]] = []
        with make_rig(backend) as rig:
            arm, sim = rig.arm, rig.time

            def record(st: ArmState) -> None:
                out.append(
                    (
                        st.stamp.t_local,
                        *st.q,
                        *st.dq,
                        *st.current_A,
                        st.gripper_pos,
                        st.gripper_current_A,
                    )
                )

            async def main() -> None:
                await arm.connect()
                try:
                    dq = np.array([0.3, -0.3, 0.2, -0.2, 0.25, -0.25, 0.3])
                    for k in range(40):
                        record(await arm.cycle(dq * math.cos(0.1 * k)))
                        await sim.advance(0.01)
                    await arm.set_gripper(0.06, 0.3)
                    for _ in range(20):
                        record(await arm.cycle(np.zeros(7)))
                        await sim.advance(0.01)
                finally:
                    await arm.close()

            asyncio.run(main())
        return out

    first, second = one_run(), one_run()
    assert len(first) == 60
    assert first[20][1:8] != first[0][1:8] and first[-1][22] != first[0][22]  # it moved
    assert first == second
