"""The real MAVSDK 4.x client against the SITL FC over UDP loopback (real time).

The FC and its stand-in world run in a thread paced to the wall clock; MAVSDK's synchronous
API is driven from the test thread. What is checked here is what a stock MAVSDK application
needs from PX4: discovery, telemetry, arming, the offboard handshake, parameters. MAVSDK runs
its own threads on the wall clock, so the checks are outcomes (eventually armed, eventually in
offboard, a value read back) with generous bounds (``vehicle_time.wall_limit``): a loaded
machine slows the paced rig and MAVSDK down, it must not fail the test. A request MAVSDK gave up
on after its own short timeout is asked again.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import numpy as np
import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk import Autopilot, ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import (  # noqa: E402
    Action,
    ActionError,
    ActionResult,
)
from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkMessage  # noqa: E402
from mavsdk.plugins.offboard import Attitude, Offboard, OffboardError, OffboardResult  # noqa: E402
from mavsdk.plugins.param import (  # noqa: E402
    Param,
    ParamError,
    ParamResult,
)
from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry  # noqa: E402
from vehicle_time import wall_limit  # noqa: E402

from bridge.core.frames import quat_to_rot, rot_to_quat  # noqa: E402
from bridge.types import FlightMode as FcMode  # noqa: E402
from sim.fc.params import TUNED_GAINS  # noqa: E402
from sim.fc.rig import FcRig, free_udp_port  # noqa: E402

T = TypeVar("T")


def _wait(pred: Callable[[], bool], timeout: float, poll: float = 0.05) -> bool:
    """Poll ``pred`` for ``wall_limit(timeout)`` [s] of wall time (a liveness bound)."""
    end = time.monotonic() + wall_limit(timeout)
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(poll)
    return pred()


def _retry(call: Callable[[], T], tries: int = 5) -> T:
    """``call()``, asked again when MAVSDK gave up waiting for the answer (its own wall-clock
    timeout, short for a starved rig); any other error is the test's."""
    for k in range(tries):
        try:
            return call()
        except ActionError as e:
            if e.result != ActionResult.TIMEOUT or k == tries - 1:
                raise
        except OffboardError as e:
            if e.result != OffboardResult.TIMEOUT or k == tries - 1:
                raise
        except ParamError as e:
            if e.result != ParamResult.TIMEOUT or k == tries - 1:
                raise
    raise AssertionError("unreachable")


@pytest.fixture
def world() -> Iterator[tuple[FcRig, Any, Mavsdk]]:
    port = free_udp_port()
    rig = FcRig(client_port=port)
    stop = threading.Event()
    th = threading.Thread(target=rig.run_realtime, args=(120.0, stop), daemon=True)
    th.start()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = sdk.first_autopilot(wall_limit(10.0))
        assert system is not None, "no HEARTBEAT from the FC"
        yield rig, system, sdk
    finally:
        stop.set()
        th.join(timeout=5.0)
        sdk.destroy()
        rig.close()


def _command_long(direct: MavlinkDirect, command: int, *params: float) -> int:
    p = [*params, *[0.0] * (7 - len(params))]
    fields: dict[str, float] = {"target_system": 1, "target_component": 1, "command": command}
    fields["confirmation"] = 0
    fields.update({f"param{i + 1}": float(v) for i, v in enumerate(p)})
    ack = direct.send_command(MavlinkMessage("COMMAND_LONG", 245, 190, 1, 1, json.dumps(fields)))
    return int(json.loads(ack.fields_json)["result"])


@pytest.mark.timeout(300)
def test_mavsdk_connects_arms_and_flies_offboard(world: Any) -> None:
    rig, system, _sdk = world
    assert system.autopilot_type() == Autopilot.PX4
    tel, act, off = Telemetry(system), Action(system), Offboard(system)
    direct = MavlinkDirect(system)

    # Telemetry streams arrive unprompted: attitude (ATTITUDE_QUATERNION) and NED position
    # (LOCAL_POSITION_NED, the FC's vision-fused estimate), compared with the world's truth.
    assert _wait(lambda: not math.isnan(tel.attitude_quaternion().w), 5.0)
    assert _wait(lambda: not math.isnan(tel.position_velocity_ned().position.down_m), 5.0)
    q = tel.attitude_quaternion()
    with rig.lock:
        R_true = rig.world.R.copy()
        p_true = rig.world.p.copy()
    R_sdk = quat_to_rot(np.array([q.w, q.x, q.y, q.z]))
    assert float(np.linalg.norm(R_sdk - R_true)) < 0.02
    pos = tel.position_velocity_ned().position
    np.testing.assert_allclose([pos.north_m, pos.east_m, pos.down_m], p_true, atol=0.05)
    assert _wait(lambda: tel.landed_state() == LandedState.ON_GROUND, 3.0)
    assert tel.flight_mode() == FlightMode.HOLD

    # Parameters through MAVSDK's param plugin (PX4 bytewise integers).
    prm = Param(system)
    assert _retry(lambda: prm.get_param_float("MC_ROLLRATE_P")) == pytest.approx(
        TUNED_GAINS["MC_ROLLRATE_P"]
    )
    assert _retry(lambda: prm.get_param_int("COM_OBL_RC_ACT")) == 4
    _retry(lambda: prm.set_param_float("MPC_XY_P", 0.9))
    assert rig.fc.p("MPC_XY_P") == pytest.approx(0.9)

    _retry(act.arm)
    assert _wait(lambda: tel.armed(), 3.0)

    # Offboard without setpoints: MAVSDK refuses locally; the FC refuses the raw mode switch.
    with pytest.raises(OffboardError) as ei:
        off.start()
    assert ei.value.result == OffboardResult.NO_SETPOINT_SET
    result = _command_long(direct, 176, 1, 6, 0)  # DO_SET_MODE custom, main = OFFBOARD
    assert result == 1  # MAV_RESULT_TEMPORARILY_REJECTED
    assert rig.fc.mode is FcMode.AUTO_LOITER

    # With setpoints streaming (MAVSDK repeats SET_ATTITUDE_TARGET at 20 Hz) it is accepted.
    thrust = 1.3 * rig.fc.hover_thr
    off.set_attitude(Attitude(0.0, 0.0, 0.0, thrust))
    time.sleep(0.2)
    _retry(off.start)
    assert _wait(lambda: tel.flight_mode() == FlightMode.OFFBOARD, 3.0)
    assert off.is_active()
    assert _wait(lambda: tel.position_velocity_ned().position.down_m < -1.0, 6.0)
    assert _wait(lambda: tel.landed_state() == LandedState.IN_AIR, 2.0)
    # Attitude setpoint followed: roll 10° right.
    off.set_attitude(Attitude(10.0, 0.0, 0.0, rig.fc.hover_thr))
    assert _wait(lambda: abs(tel.attitude_euler().roll_deg - 10.0) < 1.5, 3.0)
    with rig.lock:
        q_true = rot_to_quat(rig.world.R)
    e = tel.attitude_quaternion()
    assert abs(abs(float(np.dot(q_true, [e.w, e.x, e.y, e.z]))) - 1.0) < 1e-3
    off.set_attitude(Attitude(0.0, 0.0, 0.0, rig.fc.hover_thr))

    # Stop → PX4 Hold (AUTO.LOITER), and the FC holds on its own estimate.
    _retry(off.stop)
    assert _wait(lambda: tel.flight_mode() == FlightMode.HOLD, 3.0)
    assert rig.fc.mode is FcMode.AUTO_LOITER and rig.fc.armed


@pytest.mark.timeout(300)
def test_mavsdk_takeoff_and_land(world: Any) -> None:
    _rig, system, _sdk = world
    tel, act = Telemetry(system), Action(system)
    assert _wait(lambda: not math.isnan(tel.position_velocity_ned().position.down_m), 5.0)
    _retry(lambda: act.set_takeoff_altitude(1.5))  # MIS_TAKEOFF_ALT via the param protocol
    _retry(act.arm)
    _retry(act.takeoff)
    assert _wait(lambda: tel.flight_mode() == FlightMode.TAKEOFF, 3.0)
    assert _wait(lambda: tel.flight_mode() == FlightMode.HOLD, 8.0)
    assert tel.position_velocity_ned().position.down_m == pytest.approx(-1.8, abs=0.25)
    _retry(act.land)
    assert _wait(lambda: not tel.armed(), 12.0)
    assert tel.landed_state() == LandedState.ON_GROUND
