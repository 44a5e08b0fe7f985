"""Arm model: URDF numbers (Table II), FK/Jacobian (eq. 26) vs finite differences, r_OC^B and I
about O vs closed forms, the stowed pose vs the landing gear, the mount wrench vs momentum rates."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.core.arm_model import Q_READY, Q_STOW, ArmModel
from bridge.core.frames import rot_zyx
from bridge.core.params import AircraftParams, HexParams
from bridge.errors import ConfigError, InvalidInputError

ARM = ArmModel.load()
AC = AircraftParams()
HP = HexParams()


def q_strategy(margin: float = 0.05) -> st.SearchStrategy[np.ndarray]:
    lo, hi = ARM.q_lower + margin, ARM.q_upper - margin
    return st.tuples(*[st.floats(float(a), float(b)) for a, b in zip(lo, hi, strict=True)]).map(
        np.array
    )


def test_urdf_matches_table2_and_servo_limits() -> None:
    assert ARM.joint_names == (
        "shoulder_roll",
        "shoulder_pitch",
        "upper_arm_roll",
        "elbow_pitch",
        "forearm_roll",
        "wrist_pitch",
        "wrist_roll",
    )
    assert math.isclose(ARM.arm_mass_kg, AC.arm_mass_kg, abs_tol=1e-9)
    # straight arm (q = 0) hangs down: reach measured from the shoulder centre (= mount)
    p, R = ARM.fk(np.zeros(7))
    assert np.allclose(
        p, np.asarray(HP.arm_mount_B) + np.array([0.0, 0.0, AC.arm_reach_m]), atol=1e-12
    )
    assert np.allclose(R, np.eye(3))
    # rates below the no-load speeds at 12 V (XM540 30 rpm, XM430 46 rpm), efforts = stall at 12 V
    assert np.all(ARM.dq_max[:2] < 30 * 2 * math.pi / 60)
    assert np.all(ARM.dq_max[2:] < 46 * 2 * math.pi / 60)
    assert np.all(ARM.dq_max > 1.0)
    assert np.allclose(ARM.effort_max, [10.6, 10.6, 4.1, 4.1, 4.1, 4.1, 4.1])
    assert np.all(ARM.q_lower < 0) and np.all(ARM.q_upper > 0)
    # paper Fig. 6: shoulder roll at π/4 and shoulder pitch swept over ±π/2 must be allowed
    assert ARM.within_limits([math.pi / 4, math.pi / 2, 0, 0, 0, 0, 0])
    assert ARM.within_limits([math.pi / 4, -math.pi / 2, 0, 0, 0, 0, 0])


def test_segment_lengths_sum_to_the_reach() -> None:
    l1, l2, l3 = ARM.segment_lengths()
    assert math.isclose(l1 + l2 + l3, AC.arm_reach_m, abs_tol=1e-12)
    assert (l1, l2, l3) == pytest.approx((0.22, 0.19, 0.124))


def test_axis_sign_conventions() -> None:
    # positive shoulder pitch swings the hanging arm forward (+x_B), positive roll to the left
    p0, _ = ARM.fk(np.zeros(7))
    p_pitch, _ = ARM.fk([0, 0.1, 0, 0, 0, 0, 0])
    p_roll, _ = ARM.fk([0.1, 0, 0, 0, 0, 0, 0])
    assert p_pitch[0] > p0[0] + 0.05
    assert p_roll[1] < p0[1] - 0.05


def test_stowed_pose_clears_landing_gear() -> None:
    gear = np.asarray(HP.gear_contacts_B)
    z_gear = float(gear[:, 2].min())
    x_lo, x_hi = gear[:, 0].min(), gear[:, 0].max()
    y_lo, y_hi = gear[:, 1].min(), gear[:, 1].max()
    margin = 0.03
    assert ARM.within_limits(Q_STOW)
    pts = list(ARM.link_origins_B(Q_STOW).values()) + [
        p for _, p in ARM.link_masses_and_positions(Q_STOW)
    ]
    for p in pts:
        assert p[2] < z_gear - margin, p  # above the gear plane (FRD: smaller z is higher)
        assert x_lo <= p[0] <= x_hi and y_lo <= p[1] <= y_hi, p  # inside the footprint
    # and the zero pose (hanging) really does go below the gear, so the test can fail
    assert ARM.fk(np.zeros(7))[0][2] > z_gear


def test_ready_pose() -> None:
    p, R = ARM.fk(Q_READY)
    assert np.allclose(p, [0.28, 0.0, 0.46], atol=2e-4)
    # approach axis z_E forward, closing direction y_E along y_B
    assert np.allclose(R[:, 2], [1, 0, 0], atol=1e-3)
    assert np.allclose(R[:, 1], [0, 1, 0], atol=1e-3)
    assert ARM.within_limits(Q_READY, margin=0.3)
    s = np.linalg.svd(ARM.jacobian(Q_READY), compute_uv=False)
    assert s[-1] > 0.05
    gear_z = max(c[2] for c in HP.gear_contacts_B)
    assert p[2] > gear_z + 0.1


@settings(max_examples=60, deadline=None)
@given(q_strategy(), st.integers(0, 6))
def test_jacobian_vs_fk_finite_differences(q: np.ndarray, k: int) -> None:
    J = ARM.jacobian(q)
    h = 1e-6
    dq = np.zeros(7)
    dq[k] = h
    p_p, R_p = ARM.fk(q + dq)
    p_m, R_m = ARM.fk(q - dq)
    assert np.allclose((p_p - p_m) / (2 * h), J[:3, k], atol=1e-7)
    # angular part: ω^B = log3(R_p R_mᵀ) / 2h (spatial, i.e. in Σ_B)
    w = pin.log3(R_p @ R_m.T) / (2 * h)
    assert np.allclose(w, J[3:, k], atol=1e-7)


def test_jacobian_with_rotated_mount() -> None:
    R_m = rot_zyx(0.3, -0.2, 1.1)
    arm = ArmModel.load(mount_B=[0.05, -0.02, 0.1], R_mount=R_m)
    q = Q_READY + 0.1
    J = arm.jacobian(q)
    h = 1e-6
    for k in range(7):
        dq = np.zeros(7)
        dq[k] = h
        p_p, R_p = arm.fk(q + dq)
        p_m, R_m2 = arm.fk(q - dq)
        assert np.allclose((p_p - p_m) / (2 * h), J[:3, k], atol=1e-7)
        assert np.allclose(pin.log3(R_p @ R_m2.T) / (2 * h), J[3:, k], atol=1e-7)
    p, _ = arm.fk(np.zeros(7))
    assert np.allclose(p, np.array([0.05, -0.02, 0.1]) + R_m @ [0, 0, 0.534])
    # fast CoM path agrees with the per-link sum for a tilted, offset mount
    s = sum(m * p for m, p in arm.link_masses_and_positions(q))
    assert np.allclose(arm.com_offset(q), s / arm.total_mass(), atol=1e-14)
    p2, R2, J2 = arm.fk_and_jacobian(q)
    assert np.allclose(J2, J) and np.allclose((p2, R2)[0], arm.fk(q)[0])


@settings(max_examples=30, deadline=None)
@given(q_strategy(0.0), st.floats(0.0, 0.5), st.tuples(*[st.floats(-0.05, 0.05)] * 3))
def test_com_offset_closed_form(q: np.ndarray, mp: float, r_t: tuple[float, ...]) -> None:
    r_E = np.array(r_t)
    links = ARM.link_masses_and_positions(q)
    assert math.isclose(sum(m for m, _ in links), 1.5, abs_tol=1e-9)
    p_e, R_BE = ARM.fk(q)
    num = sum(m * p for m, p in links) + mp * (p_e + R_BE @ r_E)
    mt = HP.mass_kg + 1.5 + mp
    assert math.isclose(ARM.total_mass(mp), mt)
    assert np.allclose(ARM.com_offset(q, mp, r_E), num / mt, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(q_strategy(0.0), st.floats(0.0, 0.5))
def test_com_offset_jacobian_vs_finite_differences(q: np.ndarray, mp: float) -> None:
    r_E = np.array([0.01, -0.02, 0.03])
    Jc = ARM.com_offset_jacobian(q, mp, r_E)
    h = 1e-6
    for k in range(7):
        e = np.zeros(7)
        e[k] = h
        fd = (ARM.com_offset(q + e, mp, r_E) - ARM.com_offset(q - e, mp, r_E)) / (2 * h)
        assert np.allclose(Jc[:, k], fd, atol=1e-8)


def test_com_offset_against_pinocchio_and_known_value() -> None:
    # straight down: every CoM on the z_B axis; pinocchio's fixed-base CoM omits the root link
    q = np.zeros(7)
    r = ARM.com_offset(q)
    assert abs(r[0]) < 1e-12 and abs(r[1]) < 1e-12
    d = ARM.model.createData()
    c_moving = pin.centerOfMass(ARM.model, d, q)
    m_moving = d.mass[0]
    m_root = 1.5 - m_moving
    p_root = np.asarray(HP.arm_mount_B) + np.array([0, 0, -0.03])  # URDF arm_base inertial origin
    expect = (m_moving * (np.asarray(HP.arm_mount_B) + c_moving) + m_root * p_root) / 4.5
    assert np.allclose(r, expect, atol=1e-12)
    # swinging the arm forward moves C forward
    assert ARM.com_offset([0, 1.0, 0, 0, 0, 0, 0])[0] > 0.05


def test_inertia_about_O_vs_pinocchio() -> None:
    q = Q_READY + np.array([0.3, -0.2, 0.5, 0.1, -0.4, 0.2, 0.7])
    I_O = ARM.inertia_O(q)
    assert np.allclose(I_O, I_O.T)
    assert np.all(np.linalg.eigvalsh(I_O) > 0)
    # independent: pinocchio's composite inertia of the moving links, moved to O, + root + hex
    d = ARM.model.createData()
    pin.forwardKinematics(ARM.model, d, q)
    Y = pin.Inertia.Zero()
    for j in range(1, ARM.model.njoints):
        Y += d.oMi[j].act(ARM.model.inertias[j])
    Y += ARM.model.inertias[0]  # pinocchio appended the root link (arm_base) here
    Y_O = pin.SE3(np.eye(3), np.asarray(HP.arm_mount_B)).act(Y)
    I_expect = HP.inertia_matrix() + Y_O.matrix()[3:, 3:]  # rotational block: about O
    assert math.isclose(Y.mass, 1.5, abs_tol=1e-9)
    assert np.allclose(I_O, I_expect, atol=1e-12)
    # point-mass payload adds m (|p|² 1 − p pᵀ)
    p_e, _ = ARM.fk(q)
    I_p = ARM.inertia_O(q, 0.09)
    assert np.allclose(I_p - I_O, 0.09 * (p_e @ p_e * np.eye(3) - np.outer(p_e, p_e)))


def _momentum_O(arm: ArmModel, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arm linear and angular momentum about O in Σ_B (base fixed), from pinocchio's centroidal."""
    d = arm.model.createData()
    pin.ccrba(arm.model, d, q, v)
    hg = d.hg
    c_B = arm.mount_B + arm.R_BA @ d.com[0]
    L = arm.R_BA @ hg.linear
    H = arm.R_BA @ hg.angular + np.cross(c_B, L)
    return L, H


ARM_TILTED = ArmModel.load(mount_B=[0.02, 0.01, 0.12], R_mount=rot_zyx(0.1, 0.2, -0.4))


@settings(max_examples=25, deadline=None)
@given(
    q_strategy(0.2),
    st.tuples(*[st.floats(-2.0, 2.0)] * 7).map(np.array),
    st.tuples(*[st.floats(-5.0, 5.0)] * 7).map(np.array),
)
def test_mount_wrench_is_minus_momentum_rate(
    q: np.ndarray, dq: np.ndarray, ddq: np.ndarray
) -> None:
    arm = ARM_TILTED
    f_B, tau_B = arm.rnea_mount_wrench(q, dq, ddq)
    h = 1e-5
    # q(t) = q + dq t + ddq t²/2, momentum differentiated at t = 0 by central differences
    Lp, Hp = _momentum_O(arm, q + dq * h + 0.5 * ddq * h * h, dq + ddq * h)
    Lm, Hm = _momentum_O(arm, q - dq * h + 0.5 * ddq * h * h, dq - ddq * h)
    assert np.allclose(f_B, -(Lp - Lm) / (2 * h), atol=1e-5)
    assert np.allclose(tau_B, -(Hp - Hm) / (2 * h), atol=1e-5)


def test_mount_wrench_static_is_zero_and_linear_part_matches_com_accel() -> None:
    f, t = ARM.rnea_mount_wrench(Q_READY, np.zeros(7), np.zeros(7))
    assert np.allclose(f, 0) and np.allclose(t, 0)
    # pure joint acceleration at rest: f = −m_moving a_c with a_c = J_com ddq
    ddq = np.array([0.5, -1.0, 0.3, 2.0, -0.2, 0.1, 0.4])
    d = ARM.model.createData()
    Jc = pin.jacobianCenterOfMass(ARM.model, d, Q_READY)
    f, _ = ARM.rnea_mount_wrench(Q_READY, np.zeros(7), ddq)
    assert np.allclose(f, -d.mass[0] * (Jc @ ddq), atol=1e-12)


def test_gravity_joint_torques_hold_the_arm() -> None:
    # arm horizontal forward: shoulder-pitch torque = weight of the moving links × CoM lever
    q = np.array([0, math.pi / 2, 0, 0, 0, 0, 0])
    tau = ARM.joint_torques(q, np.zeros(7), np.zeros(7), g_B=[0, 0, 9.81])
    d = ARM.model.createData()
    pin.centerOfMass(ARM.model, d, q)
    # moving subtree of joint 2 = everything but the root and the shoulder-roll link's mass
    m2 = sum(ARM.model.inertias[j].mass for j in range(2, 8))
    c2 = (
        sum(
            ARM.model.inertias[j].mass * d.oMi[j].act(ARM.model.inertias[j].lever)
            for j in range(2, 8)
        )
        / m2
    )
    # gravity +z pulls the forward-pointing arm down: torque about +y needed = -m g x (sign below)
    assert math.isclose(abs(tau[1]), m2 * 9.81 * c2[0], rel_tol=1e-9)
    assert np.all(np.abs(tau) <= ARM.effort_max)
    assert np.allclose(ARM.joint_torques(q, np.zeros(7), np.zeros(7)), 0.0)


def test_bad_inputs_rejected() -> None:
    with pytest.raises(InvalidInputError):
        ARM.fk(np.zeros(6))
    with pytest.raises(InvalidInputError):
        ARM.jacobian([0, 0, 0, math.nan, 0, 0, 0])
    with pytest.raises(InvalidInputError):
        ARM.com_offset(np.zeros(7), payload_kg=-1.0)
    with pytest.raises(InvalidInputError):
        ARM.com_offset(np.zeros(7), payload_kg=0.1, payload_r_E=[0, math.inf, 0])
    with pytest.raises(ConfigError):
        ArmModel.load(urdf_path="/nonexistent/arm.urdf")
    with pytest.raises(ConfigError):
        ArmModel.load(R_mount=np.diag([1.0, 1.0, -1.0]))


def test_benchmark_print() -> None:
    import time

    q = Q_READY.copy()
    for name, fn in (
        ("fk", lambda: ARM.fk(q)),
        ("jacobian", lambda: ARM.jacobian(q)),
        ("com_offset", lambda: ARM.com_offset(q)),
        ("link_masses_and_positions", lambda: ARM.link_masses_and_positions(q)),
        ("rnea_mount_wrench", lambda: ARM.rnea_mount_wrench(q, q, q)),
    ):
        n = 2000
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        print(f"{name}: {(time.perf_counter() - t0) / n * 1e6:.1f} us/call")
