"""Eq. (1), S(·), S⁻¹(·) and quaternions, checked against pinocchio and closed forms."""

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.core import frames as fr

ang = st.floats(-math.pi, math.pi, allow_nan=False)
pitch = st.floats(-1.5, 1.5, allow_nan=False)
vec = st.lists(st.floats(-10, 10, allow_nan=False), min_size=3, max_size=3).map(np.array)


@given(ang, pitch, ang)
def test_eq1_matches_pinocchio_rpy_and_is_orthonormal(phi, theta, psi):
    R = fr.rot_zyx(phi, theta, psi)
    assert np.allclose(R, pin.rpy.rpyToMatrix(phi, theta, psi))
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert math.isclose(np.linalg.det(R), 1.0, abs_tol=1e-12)
    assert np.allclose(fr.euler_zyx(R), (phi, theta, psi), atol=1e-9)


def test_eq1_yaw_turns_north_to_east():
    # NED: +90° yaw maps body forward (x) onto east (y).
    assert np.allclose(fr.rot_zyx(0, 0, math.pi / 2) @ fr.E1, fr.E2)
    # positive pitch (nose up) tilts body forward towards up (-z in NED)
    assert fr.rot_zyx(0, 0.1, 0)[2, 0] < 0


@given(vec, vec)
def test_skew_is_cross_and_vee_inverts(a, b):
    assert np.allclose(fr.skew(a) @ b, np.cross(a, b))
    assert np.allclose(fr.vee(fr.skew(a)), a)


@given(ang, pitch, ang)
def test_quaternion_roundtrip(phi, theta, psi):
    R = fr.rot_zyx(phi, theta, psi)
    q = fr.rot_to_quat(R)
    assert q[0] >= 0
    assert np.allclose(fr.quat_to_rot(q), R, atol=1e-9)
    qp = pin.Quaternion(R)  # pinocchio stores (x, y, z, w)
    c = np.array([qp.w, qp.x, qp.y, qp.z])
    assert np.allclose(q, c if c[0] >= 0 else -c, atol=1e-9)


@given(ang, pitch, ang, ang, pitch, ang)
def test_quat_mul_composes_rotations(a, b, c, d, e, f):
    qa, qb = fr.quat_from_euler_zyx(a, b, c), fr.quat_from_euler_zyx(d, e, f)
    assert np.allclose(
        fr.quat_to_rot(fr.quat_mul(qa, qb)), fr.rot_zyx(a, b, c) @ fr.rot_zyx(d, e, f), atol=1e-9
    )


@given(vec)
def test_exp_so3_matches_pinocchio(w):
    assert np.allclose(fr.exp_so3(w), pin.exp3(w), atol=1e-9)


@given(ang, st.floats(-math.pi / 2, math.pi / 2, allow_nan=False), ang)
def test_quat_from_euler_is_eq1_rotation_with_w_nonnegative(
    phi: float, theta: float, psi: float
) -> None:
    q = fr.quat_from_euler_zyx(phi, theta, psi)
    assert abs(float(np.linalg.norm(q)) - 1.0) < 1e-12
    assert q[0] >= 0.0
    np.testing.assert_allclose(fr.quat_to_rot(q), fr.rot_zyx(phi, theta, psi), atol=1e-12)


# --- bad input: a typed error, never NaN or garbage out -------------------------------------
_bad = st.sampled_from([math.nan, math.inf, -math.inf])


@given(_bad, st.integers(0, 2))
def test_euler_rotations_reject_non_finite_angles(bad: float, k: int) -> None:
    from bridge.core.frames import quat_from_euler_zyx
    from bridge.errors import InvalidInputError

    a = [0.1, -0.2, 0.3]
    a[k] = bad
    with pytest.raises(InvalidInputError):
        fr.rot_zyx(*a)
    with pytest.raises(InvalidInputError):
        quat_from_euler_zyx(*a)


@given(st.floats(0.1, 3.0).filter(lambda s: abs(s - 1.0) > 0.01), st.integers(0, 8))
def test_non_rotations_are_refused(scale: float, k: int) -> None:
    from bridge.core.attitude_control import attitude_error
    from bridge.errors import InvalidInputError

    R = fr.rot_zyx(0.2, -0.1, 0.4)
    for bad in (R * scale, np.where(np.arange(9).reshape(3, 3) == k, math.nan, R)):
        with pytest.raises(InvalidInputError):
            fr.rot_to_quat(bad)
        with pytest.raises(InvalidInputError):
            attitude_error(bad, R)
    with pytest.raises(InvalidInputError):
        fr.euler_zyx(R * scale)


def test_other_maps_reject_bad_input() -> None:
    from bridge.core.attitude_control import GeometricAttitudeController
    from bridge.core.frames import exp_so3
    from bridge.core.position_control import desired_rotation
    from bridge.errors import InvalidInputError

    with pytest.raises(InvalidInputError):
        fr.quat_to_rot(np.zeros(4))
    with pytest.raises(InvalidInputError):
        exp_so3(np.array([0.0, math.nan, 0.0]))
    with pytest.raises(InvalidInputError):
        desired_rotation(np.array([0.0, 0.0, 2.0]), 0.0)  # not a unit vector
    with pytest.raises(InvalidInputError):
        desired_rotation(np.array([0.0, 0.0, 1.0]), math.nan)
    with pytest.raises(InvalidInputError):
        GeometricAttitudeController().rate_setpoint(np.eye(3) * 2.0, np.eye(3))
