"""Motive (Y-up / Z-up) → NED with yaw alignment and pivot offsets."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from bridge.core.frames import quat_from_euler_zyx, quat_to_rot, rot_zyx
from drivers.mocap.frames import (
    MotiveAlignment,
    RigidBodyMount,
    UpAxis,
    motive_to_ned,
    ned_to_motive,
    r_canon,
)

ID = np.array([1.0, 0.0, 0.0, 0.0])


def test_known_points_y_up() -> None:
    a = MotiveAlignment(UpAxis.Y)
    # 1 m up in Motive (Y) is 1 m up in NED, i.e. D = -1.
    p, _ = motive_to_ned([0, 1, 0], ID, a)
    assert np.allclose(p, [0, 0, -1])
    p, _ = motive_to_ned([1, 0, 0], ID, a)
    assert np.allclose(p, [1, 0, 0])  # Motive +X = north
    p, _ = motive_to_ned([0, 0, 1], ID, a)
    assert np.allclose(p, [0, 1, 0])  # Motive +Z = east (right-handed: x × y = z)


def test_known_points_z_up() -> None:
    a = MotiveAlignment(UpAxis.Z)
    assert np.allclose(motive_to_ned([0, 0, 1], ID, a)[0], [0, 0, -1])
    assert np.allclose(motive_to_ned([0, 1, 0], ID, a)[0], [0, -1, 0])  # +Y = west
    assert np.allclose(motive_to_ned([1, 0, 0], ID, a)[0], [1, 0, 0])


def test_rotation_matrices_proper() -> None:
    for up in UpAxis:
        R = r_canon(up)
        assert np.allclose(R @ R.T, np.eye(3))
        assert math.isclose(np.linalg.det(R), 1.0)  # right-handed to right-handed
        assert np.allclose(
            MotiveAlignment(up, 0.7).R_IM @ MotiveAlignment(up, 0.7).R_IM.T, np.eye(3)
        )


def test_yaw_alignment() -> None:
    a = MotiveAlignment(UpAxis.Y, yaw_align=math.pi / 2)  # Motive +X points east
    assert np.allclose(motive_to_ned([1, 0, 0], ID, a)[0], [0, 1, 0])
    assert np.allclose(motive_to_ned([0, 0, 1], ID, a)[0], [-1, 0, 0])  # +Z now points west
    # A body still at its creation pose reads yaw = yaw_align, level.
    _, q = motive_to_ned([0, 0, 0], ID, a)
    assert np.allclose(quat_to_rot(q), rot_zyx(0, 0, math.pi / 2))


def test_rigid_body_rotation_y_up() -> None:
    # Rotating the rigid body by +90° about Motive's up axis (+Y, counter-clockwise seen from
    # above) turns it from north to west: NED yaw −90°.
    a = MotiveAlignment(UpAxis.Y)
    q_MR = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0])
    _, q = motive_to_ned([0, 0, 0], q_MR, a)
    assert np.allclose(quat_to_rot(q), rot_zyx(0, 0, -math.pi / 2))
    # +10° about Motive +Z (= east) lifts +X towards +Y (up): nose up, NED pitch +10°.
    q_MR = np.array([math.cos(0.1745 / 2), 0.0, 0.0, math.sin(0.1745 / 2)])
    _, q = motive_to_ned([0, 0, 0], q_MR, a)
    fwd_I = quat_to_rot(q) @ np.array([1.0, 0, 0])
    assert fwd_I[2] < -0.17  # forward axis points up (negative down)
    assert np.allclose(quat_to_rot(q), rot_zyx(0, 0.1745, 0))


def test_pivot_offset() -> None:
    # O is 0.1 m below the pivot in FRD (+z_B); vehicle yawed east, level.
    a = MotiveAlignment(UpAxis.Y)
    mount = RigidBodyMount(r_po_B=np.array([0.2, 0.0, 0.1]))
    p_M, q_MR = ned_to_motive([0, 0, -1.0], quat_from_euler_zyx(0, 0, math.pi / 2), a, mount)
    # pivot = O − R_IB r_po_B = (0,0,-1) − (0, 0.2, 0.1) = (0, -0.2, -1.1) NED
    assert np.allclose(a.R_IM @ p_M, [0, -0.2, -1.1])
    p_I, _q_IB = motive_to_ned(p_M, q_MR, a, mount)
    assert np.allclose(p_I, [0, 0, -1.0])


angles = st.floats(-3.0, 3.0)


@given(
    up=st.sampled_from(list(UpAxis)),
    yaw=angles,
    phi=st.floats(-1.4, 1.4),
    th=st.floats(-1.4, 1.4),
    psi=angles,
    off=st.tuples(*(st.floats(-1, 1),) * 3),
    org=st.tuples(*(st.floats(-5, 5),) * 3),
    mphi=angles,
    mth=st.floats(-1.4, 1.4),
    mpsi=angles,
)
def test_round_trip(up, yaw, phi, th, psi, off, org, mphi, mth, mpsi) -> None:  # type: ignore[no-untyped-def]
    a = MotiveAlignment(up, yaw, np.array(org))
    for mount in (
        RigidBodyMount(np.array(off)),
        RigidBodyMount(np.array(off), quat_from_euler_zyx(mphi, mth, mpsi)),
    ):
        p = np.array([1.0, -2.0, -0.5])
        q = quat_from_euler_zyx(phi, th, psi)
        p_M, q_MR = ned_to_motive(p, q, a, mount)
        p2, q2 = motive_to_ned(p_M, q_MR, a, mount)
        assert np.allclose(p2, p, atol=1e-9)
        assert np.allclose(quat_to_rot(q2), quat_to_rot(q), atol=1e-9)
        R = quat_to_rot(q_MR)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0


@given(
    bad=st.sampled_from(
        [
            ((math.nan, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
            ((0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
            ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)),
            ((0.0, 0.0, 0.0), (1.0, math.inf, 0.0, 0.0)),
            ((0.0, 0.0, 0.0), (0.9, 0.0, 0.0, 0.0)),
            (("a", 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
            (None, (1.0, 0.0, 0.0, 0.0)),
        ]
    ),
    as_array=st.booleans(),
)
def test_motive_to_ned_refuses_what_is_not_a_pose(bad, as_array) -> None:  # type: ignore[no-untyped-def]
    import pytest

    from bridge.errors import InvalidInputError

    p, q = bad
    if as_array and p is not None and all(isinstance(c, float) for c in p):
        p = np.array(p)
    with pytest.raises(InvalidInputError):
        motive_to_ned(p, q, MotiveAlignment(UpAxis.Z))
