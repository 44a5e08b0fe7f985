"""Scenarios that differ per seed: the target's path, its speed profile and the vehicle's start,
inside the carrier's limits and the arena the mission flies in."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.app.config import FailsafeConfig, MissionConfig
from bridge.core.params import CARRIER_SPEED_CEILING_MPS, CARRIERS, TargetParams
from bridge.errors import ConfigError
from sim.scenario import (
    ARENA_RADIUS_M,
    SCENARIOS,
    TAKEOFF_KEEPOUT_M,
    VEHICLE_START_OFFSET_M,
    WorldConfig,
    scenario_path,
    vehicle_start_offset,
)
from sim.target import GroundTarget

DT = 0.01
# The outer radius of Ω about the target (the vehicle's largest horizontal distance from it while
# it follows) and a generous tracking error [m].
OMEGA_OUTER_M = 0.52
TRACKING_MARGIN_M = 0.5


def _drive(
    name: str, seed: int, speed: float, carrier: TargetParams, T: float
) -> dict[str, np.ndarray]:
    g = GroundTarget(scenario_path(name, seed, speed, carrier), carrier)
    xy, v, om = [], [], []
    for i in range(round(T / DT)):
        g.step(i * DT, DT)
        p, _ = g.pose()
        xy.append(p[:2])
        v.append(g.v)
        om.append(g.omega)
    return {"xy": np.array(xy), "v": np.array(v), "omega": np.array(om)}


@pytest.mark.parametrize("name", SCENARIOS)
def test_two_seeds_give_different_paths_and_one_seed_the_same(name: str) -> None:
    a = _drive(name, 3, 0.3, TargetParams(), 40.0)["xy"]
    b = _drive(name, 3, 0.3, TargetParams(), 40.0)["xy"]
    c = _drive(name, 4, 0.3, TargetParams(), 40.0)["xy"]
    assert np.array_equal(a, b)
    # not a shifted copy either: the paths differ by metres, not by noise
    assert np.abs(a - c).max() > 0.5
    assert np.linalg.norm(a[0] - c[0]) > 0.05  # different start points


def test_the_seed_varies_every_aspect() -> None:
    paths = {s: scenario_path("figure8", s, 0.3) for s in range(20)}
    assert len({p.origin_I for p in paths.values()}) == 20
    assert len({round(p.radius_m, 6) for p in paths.values()}) > 10
    assert {p.reverse for p in paths.values()} == {True, False}
    circles = [scenario_path("circle", s, 0.3) for s in range(20)]
    assert {c.clockwise for c in circles} == {True, False}
    assert len({round(c.heading, 6) for c in circles}) == 20
    starts = {vehicle_start_offset(s) for s in range(20)}
    assert len(starts) == 20
    assert all(
        abs(n) <= VEHICLE_START_OFFSET_M and abs(e) <= VEHICLE_START_OFFSET_M for n, e in starts
    )


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    name=st.sampled_from(SCENARIOS),
    seed=st.integers(0, 10_000),
    carrier=st.sampled_from(sorted(CARRIERS)),
    speed_frac=st.floats(0.0, 1.0),
)
def test_paths_respect_the_carrier_limits_and_the_arena(
    name: str, seed: int, carrier: str, speed_frac: float
) -> None:
    P = CARRIERS[carrier]
    speed = speed_frac * P.carrier_max_speed_mps
    d = _drive(name, seed, speed, P, 60.0)
    xy, v, om = d["xy"], d["v"], d["omega"]
    # speed from the positions (chords of arcs: never longer than the arc)
    v_pos = np.linalg.norm(np.diff(xy, axis=0), axis=1) / DT
    assert v_pos.max() <= P.carrier_max_speed_mps * (1 + 1e-9)
    assert v.max() <= P.carrier_max_speed_mps * (1 + 1e-9)
    assert np.abs(np.diff(v)).max() / DT <= P.carrier_max_accel_mps2 * (1 + 1e-6)
    assert v[0] <= P.carrier_max_accel_mps2 * DT * (1 + 1e-6)  # starts from rest
    assert np.abs(om).max() <= P.carrier_max_yaw_rate * (1 + 1e-9)
    r = np.linalg.norm(xy, axis=1)
    assert r.max() <= ARENA_RADIUS_M
    assert r.min() >= TAKEOFF_KEEPOUT_M - 0.02  # the random walk turns away at its tightest turn
    if speed > 0.05:
        # the nominal speed is the profile's centre: it cruises near it, and it does stop (a
        # line also brakes to a stop at both ends, so it reaches at most √(a L) on length L;
        # at a Husky's 0.4 m/s² the ramps take a good part of the time)
        moving = v_pos[v_pos > 1e-6]
        reach = speed
        if name == "line":
            L = scenario_path(name, seed, speed, P).line_length_m
            reach = min(speed, math.sqrt(P.carrier_max_accel_mps2 * L))
        assert 0.4 * reach < np.median(moving) < 1.15 * speed + 1e-9


def test_speed_profile_stops_and_restarts() -> None:
    stopped = 0
    for seed in range(6):
        v = _drive("circle", seed, 0.5, TargetParams(), 90.0)["v"]
        t_stop = np.flatnonzero(v[100:] < 1e-9)
        if t_stop.size:
            stopped += 1
            assert v[100 + t_stop[-1] :].max() > 0.2 or t_stop[-1] > len(v) - 300  # drives on
    assert stopped >= 2


def test_arena_fits_the_default_geofence_and_the_vehicle_start() -> None:
    fs = FailsafeConfig()
    reach = ARENA_RADIUS_M + OMEGA_OUTER_M + TRACKING_MARGIN_M
    assert reach <= min(
        -fs.geofence_min_I[0], -fs.geofence_min_I[1], fs.geofence_max_I[0], fs.geofence_max_I[1]
    )
    # the take-off point (within the start offset of the origin) is outside every path
    assert VEHICLE_START_OFFSET_M * math.sqrt(2) < TAKEOFF_KEEPOUT_M
    assert MissionConfig().takeoff_altitude_m > 0


def test_carrier_limits_are_a_world_option() -> None:
    husky = CARRIERS["husky"]
    assert husky.carrier_max_speed_mps == 1.0
    GroundTarget(scenario_path("figure8", 1, 1.0, husky), husky)
    fast = TargetParams(carrier_max_speed_mps=CARRIER_SPEED_CEILING_MPS)
    GroundTarget(scenario_path("circle", 1, 1.2, fast), fast)
    WorldConfig(target=fast, target_speed_mps=1.2).validate()
    with pytest.raises(ConfigError, match="carrier limit"):
        WorldConfig(target_speed_mps=0.8).validate()  # a TurtleBot2 stops at 0.7 m/s
    with pytest.raises(ConfigError, match="carrier_max_speed_mps"):
        WorldConfig(target=TargetParams(carrier_max_speed_mps=1.5)).validate()
    with pytest.raises(ConfigError):
        GroundTarget(scenario_path("line", 0, 0.3), TargetParams(carrier_max_speed_mps=1.5))


def test_world_cli_takes_the_carrier() -> None:
    from sim.world import _parse, config_from_args

    c = config_from_args(_parse(["--carrier", "husky", "--target-speed", "1.0"]))
    assert c.target.carrier_max_speed_mps == 1.0
    c = config_from_args(_parse(["--carrier-max-speed", "1.2", "--carrier-max-accel", "0.8"]))
    assert c.target.carrier_max_speed_mps == 1.2 and c.target.carrier_max_accel_mps2 == 0.8
    assert c.target.carrier_max_yaw_rate == TargetParams().carrier_max_yaw_rate
