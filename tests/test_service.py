"""A real Service on in-process fake drivers and virtual time (tests/service_helpers.py): the
mission from preflight to done, and the failsafe paths end to end (mocap lost, with and without
the FC's velocity; FC link lost; the FC leaving OFFBOARD; arm fault). Each run is 5–20 s of
virtual time and about a second of CPU."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest
from service_helpers import Rig, fast_config, make_rig

from bridge.app.lifecycle import ExitCode
from bridge.app.mission import MissionParams
from bridge.app.phases import Phase
from bridge.types import FlightMode

NOMINAL = [
    "idle",
    "preflight",
    "arming",
    "takeoff",
    "approach",
    "track",
    "reach",
    "grasp",
    "pull_out",
    "retreat",
    "stow",
    "land",
    "done",
]


def _run(rig: Rig, body) -> None:
    async def main() -> None:
        try:
            await body(rig)
        finally:
            await rig.close()

    asyncio.run(main())


def _phase_is(rig: Rig, phase: Phase):
    return lambda: rig.service.mission.phase is phase


def _failsafes(rig: Rig) -> list[str]:
    return [e["failsafe"] for e in rig.events("failsafe")]


def _entered(rig: Rig, phase: Phase) -> float:
    """When the mission entered ``phase`` [s]."""
    return next(tr.t for tr in rig.service.mission.transitions if tr.dst is phase)


def _on_the_floor_disarmed(rig: Rig) -> bool:
    w = rig.world
    return w.on_ground and not w.armed


def test_the_mission_walks_every_phase_to_done():
    rig = make_rig()

    async def body(rig: Rig) -> None:
        rig.start()
        assert await rig.finish(60.0) == "grasped"

    _run(rig, body)
    svc = rig.service
    assert rig.phases() == NOMINAL
    assert svc.exit_status is ExitCode.COMPLETED
    assert _failsafes(rig) == []
    assert _on_the_floor_disarmed(rig)
    # it flew: up to the take-off altitude, then down onto the gear again
    alt = [-float(p[2]) for _, p, _ in rig.world.trace]
    assert max(alt) > rig.service.cfg.mission.takeoff_altitude_m - 0.1
    # the grasp went through the Arm interface: closed on the object, payload in the model
    assert [e["closed"] for e in rig.events("gripper")] == [False, True]
    assert rig.arm.opening_m == pytest.approx(0.06)
    assert any("payload attached" in e.get("detail", "") for e in rig.events("model"))
    assert svc.stats["vehicle"].misses == 0 and svc.stats["vehicle"].errors == 0


def test_mocap_lost_descends_blind_on_the_fcs_velocity_and_disarms():
    rig = make_rig()

    async def body(rig: Rig) -> None:
        rig.start()
        await rig.until(_phase_is(rig, Phase.TRACK), 30.0, "track")
        rig.world.mocap_vehicle_visible = False
        await rig.until(_phase_is(rig, Phase.BLIND_DESCENT), 1.0, "blind_descent")
        assert await rig.finish(30.0) == "failsafe: mocap_stale"

    _run(rig, body)
    assert rig.phases()[-2:] == ["blind_descent", "done"]
    assert _failsafes(rig) == ["mocap_stale"]
    t_lost = _entered(rig, Phase.BLIND_DESCENT)
    assert rig.service.exit_status is ExitCode.SAFE_LANDED
    assert _on_the_floor_disarmed(rig)
    # level and down: never a climb after the loss, and onto the gear slowly
    after = [(p, v) for t, p, v in rig.world.trace if t >= t_lost]
    assert max(float(v[2]) for _, v in after) < 1.0  # [m/s] down
    assert min(float(v[2]) for _, v in after) > -0.1  # never up
    xy0 = after[0][0][:2]
    assert max(float(np.linalg.norm(p[:2] - xy0)) for p, _ in after) < 0.3


def test_mocap_and_the_fcs_velocity_lost_integrate_the_imu_and_stop_on_the_impact():
    rig = make_rig()
    impacts: list[float] = []

    async def body(rig: Rig) -> None:
        rig.start()
        await rig.until(_phase_is(rig, Phase.TRACK), 30.0, "track")
        rig.world.mocap_vehicle_visible = False
        rig.world.local_position_stream = False
        await rig.until(_phase_is(rig, Phase.BLIND_DESCENT), 1.0, "blind_descent")
        await rig.until(lambda: rig.service._blind.impact, 30.0, "the impact")
        impacts.append(rig.clock.now())
        assert not rig.world.armed or rig.world.on_ground  # the impact is the touchdown
        assert await rig.finish(10.0) == "failsafe: mocap_stale"

    _run(rig, body)
    t_blind = _entered(rig, Phase.BLIND_DESCENT)
    floor = rig.world.params.floor_z_I
    t_floor = next(t for t, p, _ in rig.world.trace if t > t_blind and p[2] >= floor)
    assert impacts[0] - t_floor < 0.1  # seen within a cycle or two of touching the floor
    assert _on_the_floor_disarmed(rig) and rig.service.exit_status is ExitCode.SAFE_LANDED


def test_fc_link_lost_stops_commanding_and_ends_once_the_fc_has_landed():
    rig = make_rig()
    marks: dict[str, float] = {}

    async def body(rig: Rig) -> None:
        rig.start()
        await rig.until(_phase_is(rig, Phase.TRACK), 30.0, "track")
        rig.world.fc_link_up = False
        marks["lost"] = rig.clock.now()
        await rig.until(_phase_is(rig, Phase.FC_CONTROL), 5.0, "fc_control")
        marks["fc_control"] = rig.clock.now()
        n_sent = rig.vehicle.setpoints_sent
        # the FC's own offboard-loss failsafe lands it; the bridge keeps quiet meanwhile
        await rig.until(lambda: _on_the_floor_disarmed(rig), 20.0, "the FC's landing")
        assert rig.vehicle.setpoints_sent == n_sent
        assert rig.service.mission.phase is Phase.FC_CONTROL  # it cannot know yet
        rig.world.fc_link_up = True
        assert await rig.finish(5.0) == "failsafe: fc_link_lost"

    _run(rig, body)
    fs = rig.service.cfg.failsafe
    assert marks["fc_control"] - marks["lost"] == pytest.approx(fs.fc_link_timeout_s, abs=0.1)
    assert _failsafes(rig)[0] == "fc_link_lost"
    assert rig.phases()[-2:] == ["fc_control", "done"]
    assert rig.world.mode is FlightMode.AUTO_LAND  # PX4's offboard loss, not the bridge
    assert rig.service.exit_status is ExitCode.SAFE_LANDED


def test_the_fc_leaving_offboard_hands_the_vehicle_to_it():
    """A pilot or an FC failsafe switches to Hold: the bridge stops commanding; the run ends once
    the FC has landed and disarmed."""
    rig = make_rig()

    async def body(rig: Rig) -> None:
        rig.start()
        await rig.until(_phase_is(rig, Phase.TRACK), 30.0, "track")
        rig.world.mode = FlightMode.AUTO_LOITER
        await rig.until(_phase_is(rig, Phase.FC_CONTROL), 1.0, "fc_control")
        n_sent = rig.vehicle.setpoints_sent
        await rig.clock.run(rig.clock.sleep(2.0), 3.0)
        assert rig.vehicle.setpoints_sent == n_sent  # nothing sent to an FC that flies itself
        assert not rig.world.on_ground  # and nothing else done to it: it holds
        rig.world.mode = FlightMode.AUTO_LAND  # the pilot lands it
        assert await rig.finish(20.0) == "failsafe: left_offboard"

    _run(rig, body)
    assert _failsafes(rig)[0] == "left_offboard"
    assert rig.phases()[-2:] == ["fc_control", "done"]
    assert _on_the_floor_disarmed(rig) and rig.service.exit_status is ExitCode.SAFE_LANDED


def test_an_arm_fault_holds_then_lands_with_the_arm_limp():
    cfg = fast_config()
    mp = MissionParams.from_config(cfg.mission, cfg.lifecycle)
    mp.hold_timeout_s = 2.0
    rig = make_rig(cfg, mp)

    async def body(rig: Rig) -> None:
        rig.start()
        await rig.until(_phase_is(rig, Phase.REACH), 30.0, "reach")
        rig.arm.hardware_error = True
        await rig.until(_phase_is(rig, Phase.HOLD), 1.0, "hold")
        q_fault = rig.arm.q.copy()
        await rig.until(_phase_is(rig, Phase.ABORT_LAND), 5.0, "abort_land")
        assert np.allclose(rig.arm.q, q_fault)  # no motion commanded to a faulted arm
        assert await rig.finish(30.0) == "failsafe: arm_fault"

    _run(rig, body)
    assert rig.phases()[-3:] == ["hold", "abort_land", "done"]
    assert _failsafes(rig) == ["arm_fault"]
    assert _on_the_floor_disarmed(rig) and rig.service.exit_status is ExitCode.SAFE_LANDED


def test_virtual_time_is_the_services_only_clock():
    """Ages and timeouts read the injected clock: a run starts at its t0, not the wall clock."""
    rig = make_rig()

    async def body(rig: Rig) -> None:
        rig.start()
        await rig.until(_phase_is(rig, Phase.TAKEOFF), 5.0, "takeoff")

    _run(rig, body)
    t = rig.service.mission.transitions
    assert t[0].t == pytest.approx(1000.0) and math.isfinite(t[-1].t) and t[-1].t < 1005.0
