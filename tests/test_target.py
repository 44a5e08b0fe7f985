"""Ground target: unicycle paths at the configured speed, sane curvature, seeded determinism,
capture check, pull-out model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.core.frames import quat_to_rot, rot_zyx
from bridge.core.params import TargetParams
from bridge.errors import ConfigError
from sim.target import GroundTarget, PathKind, PullOutModel, TargetPath

DT = 0.01
P = TargetParams()


def _run(g: GroundTarget, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xs, psis, oms = [], [], []
    for i in range(round(T / DT)):
        g.step(i * DT, DT)
        p, _ = g.pose()
        xs.append(p[:2])
        psis.append(g.psi)
        oms.append(g.omega)
    return np.array(xs), np.array(psis), np.array(oms)


def _speeds(xs: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(xs, axis=0), axis=1) / DT


@pytest.mark.parametrize("kind", list(PathKind))
def test_speed_yaw_rate_and_unicycle_constraint(kind: PathKind) -> None:
    g = GroundTarget(TargetPath(kind, speed_mps=0.3, seed=1))
    xs, psis, oms = _run(g, 30.0)
    v = _speeds(xs)
    moving = v > 1e-6
    assert v.max() <= 0.3 * (1 + 1e-9)
    # from rest at the carrier's acceleration, then at the configured speed (the line brakes)
    assert np.abs(np.diff(v)).max() <= P.carrier_max_accel_mps2 * DT * (1 + 1e-6)
    cruise = v[round(1.0 / DT) :] if kind is not PathKind.LINE else v[moving]
    assert np.median(cruise) == pytest.approx(0.3, rel=1e-4)  # chords of arcs
    if kind is not PathKind.LINE:
        assert np.allclose(cruise, 0.3, rtol=0.01)
    assert np.all(np.abs(oms) <= P.carrier_max_yaw_rate + 1e-9)
    # velocity along the heading (no side slip): the chord direction lies between the headings
    d = np.diff(xs, axis=0)[moving]
    chord = np.arctan2(d[:, 1], d[:, 0])
    mid = psis[1:][moving] - 0.5 * oms[1:][moving] * DT
    err = np.abs((chord - mid + np.pi) % (2 * np.pi) - np.pi)
    assert err.max() < (1e-4 if kind is PathKind.FIGURE_EIGHT else 1e-6)  # fig-8: on-curve steps
    if kind is not PathKind.LINE:
        assert moving.all()


def test_circle_geometry_and_direction() -> None:
    for cw in (True, False):
        g = GroundTarget(
            TargetPath(
                PathKind.CIRCLE,
                speed_mps=0.3,
                radius_m=1.2,
                origin_I=(2.0, -1.0),
                heading=0.4,
                clockwise=cw,
            )
        )
        xs, _, oms = _run(g, 40.0)
        r = np.linalg.norm(xs - np.array([2.0, -1.0]), axis=1)
        assert np.allclose(r, 1.2, atol=1e-9)
        assert np.allclose(oms[100:], (1 if cw else -1) * 0.3 / 1.2)  # κ = 1/R, after the ramp


def test_figure_eight_curvature_and_extent() -> None:
    g = GroundTarget(TargetPath(PathKind.FIGURE_EIGHT, speed_mps=0.3, radius_m=1.5))
    xs, _, oms = _run(g, 60.0)
    kappa = np.abs(oms) / 0.3
    # Gerono (a sin u, a sin u cos u): κ = 1/a at the tips, max ≈ 4.79/a where the lobes turn
    # towards the crossing (closed form evaluated numerically), 0 at the crossing
    assert 4.6 / 1.5 < kappa.max() <= 4.8 / 1.5
    assert np.abs(oms).max() < P.carrier_max_yaw_rate  # so the speed never had to drop
    assert np.abs(xs[:, 0]).max() <= 1.5 + 1e-9 and np.abs(xs[:, 1]).max() <= 0.75 + 1e-9
    assert np.abs(xs[:, 0]).max() > 1.49  # it does reach both tips
    assert np.sum(np.diff(np.sign(oms)) != 0) >= 2  # turns both ways


def test_yaw_rate_limit_slows_tight_curves() -> None:
    p = TargetParams(carrier_max_yaw_rate=0.2)
    g = GroundTarget(TargetPath(PathKind.CIRCLE, speed_mps=0.5, radius_m=1.0), p)
    _, _, oms = _run(g, 5.0)
    assert np.allclose(oms[50:], 0.2) and math.isclose(g.v, 0.2)


def test_line_shuttles_and_turns_in_place() -> None:
    g = GroundTarget(TargetPath(PathKind.LINE, speed_mps=0.3, line_length_m=1.5, heading=0.5))
    xs, _, _ = _run(g, 20.0)
    u = np.array([math.cos(0.5), math.sin(0.5)])
    along = xs @ u
    lateral = xs @ np.array([-u[1], u[0]])
    assert along.min() > -1e-9 and along.max() < 1.5 + 1e-9 and along.max() > 1.49
    assert np.abs(lateral).max() < 1e-9


def test_random_walk_seeded_and_bounded() -> None:
    def mk(s: int) -> GroundTarget:
        return GroundTarget(
            TargetPath(PathKind.RANDOM_WALK, speed_mps=0.3, arena_radius_m=1.5, seed=s)
        )

    a, _, oa = _run(mk(3), 120.0)
    b, _, _ = _run(mk(3), 120.0)
    c, _, _ = _run(mk(4), 120.0)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.linalg.norm(a, axis=1).max() < 1.5 + 1.5  # leaves at most by a turning radius
    assert len(np.unique(np.round(oa, 6))) > 5  # curvature really varies


def test_pose_frame_and_velocity() -> None:
    g = GroundTarget(TargetPath(PathKind.CIRCLE, heading=0.3))
    p, q = g.pose()
    assert math.isclose(
        p[2], -(P.carrier_top_height_m + P.height_m / 2)
    )  # cylinder centre above floor
    R = quat_to_rot(q)
    assert np.allclose(R @ [0, 0, 1], [0, 0, 1])  # z_T along the axis, pointing down
    assert np.allclose(R, rot_zyx(0, 0, 0.3))
    for i in range(100):
        g.step(i * DT, DT)
    v, w = g.velocity()
    assert math.isclose(np.linalg.norm(v), 0.3) and v[2] == 0 and w[2] > 0


def test_bad_config() -> None:
    with pytest.raises(ConfigError):
        GroundTarget(TargetPath(speed_mps=1.3))  # > the default carrier limit (TurtleBot2, 0.7 m/s)
    with pytest.raises(ConfigError):
        GroundTarget(TargetPath(), TargetParams(carrier_max_accel_mps2=0.0))
    with pytest.raises(ConfigError):
        GroundTarget(TargetPath(kind="spiral"))


def test_gripper_encloses() -> None:
    g = GroundTarget(TargetPath(PathKind.LINE))
    p_T, _ = g.pose()
    level = rot_zyx(0, 0, 0.7)  # closing axis y_E horizontal
    assert g.gripper_encloses(p_T, level, 0.10)
    assert g.gripper_encloses(
        p_T + np.array([0.015, 0, 0.05]), level, 0.10
    )  # within the gap and the height
    assert not g.gripper_encloses(
        p_T + np.array([0.04, 0, 0]), level, 0.10
    )  # cylinder would hit a finger
    assert not g.gripper_encloses(
        p_T + np.array([0, 0, 0.11]), level, 0.10
    )  # below the cylinder's end
    assert not g.gripper_encloses(p_T, level, 0.05)  # opening smaller than the 6 cm diameter
    assert not g.gripper_encloses(p_T, rot_zyx(math.pi / 2, 0, 0), 0.10)  # closing along the axis


def test_pull_out_model() -> None:
    m = PullOutModel(
        static_N=4.0, kinetic_N=2.0, damping_Ns_per_m=8.0, stiffness_N_per_m=2000.0, depth_m=0.05
    )
    assert m.force(0.0, 0.0) == 0.0
    assert math.isclose(m.force(0.001, 0.0), 2.0) and not m.slipping  # elastic, stuck
    assert math.isclose(m.force(0.0025, 0.1), 2.0 + 0.8) and m.slipping  # broke away at 4 N
    assert m.force(0.01, 0.2) > m.force(0.01, 0.1)  # viscous part grows with the rate
    assert m.force(0.06, 0.1) == 0.0 and m.released
    assert m.force(0.01, 0.1) == 0.0  # stays released
    f = PullOutModel().force_I(0.001, 0.0)
    assert f[2] > 0 and f[0] == f[1] == 0  # resists pulling up: pushes down (+D)
