"""Reference dynamics, eqs. (2)–(5): equilibria, conservation laws, RK4 order, CoM kinematics."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.core import dynamics as dyn
from bridge.core.frames import E3, exp_so3, rot_zyx
from bridge.core.params import G0
from bridge.errors import InvalidInputError

M = 4.5
I_B = np.array([[0.15, 0.01, 0.0], [0.01, 0.17, 0.02], [0.0, 0.02, 0.27]])
v3 = st.tuples(*[st.floats(-2.0, 2.0, allow_nan=False)] * 3).map(np.array)


def test_hover_is_an_equilibrium_and_tilted_hover_is_not():
    s = dyn.RigidBodyState.at_rest(np.array([1.0, 2.0, -3.0]))
    d = dyn.derivative(s, M * G0, np.zeros(3), np.zeros(3), M, I_B)
    for x in (d.p_dot_I, d.v_dot_I, d.R_dot_IB, d.omega_dot_B):
        assert np.allclose(x, 0.0, atol=1e-12)
    # tilted nose-down (negative pitch): thrust −F R e₃ accelerates north
    s = dyn.RigidBodyState.at_rest(R_IB=rot_zyx(0.0, -0.1, 0.0))
    assert dyn.derivative(s, M * G0, np.zeros(3), np.zeros(3), M, I_B).v_dot_I[0] > 0


def test_static_com_offset_torque_sign():
    # CoM 10 cm forward: eq. (5) torque r × F e₃ pitches the nose down (negative ω̇_y, FRD).
    s = dyn.RigidBodyState.at_rest()
    J = np.diag([0.15, 0.17, 0.27])
    d = dyn.derivative(s, M * G0, np.zeros(3), np.array([0.1, 0.0, 0.0]), M, J)
    assert d.omega_dot_B[1] == pytest.approx(-0.1 * M * G0 / 0.17)
    # eq. (3) uses that ω̇: as C swings down (+z), O moves up: v̇_z = −(ω̇ × r)_z < 0
    expected = -np.cross(d.omega_dot_B, [0.1, 0.0, 0.0])
    assert np.allclose(d.v_dot_I, expected)
    assert d.v_dot_I[2] < 0


@settings(max_examples=40)
@given(v3, v3, v3, v3, st.floats(0, 80))
def test_eq3_uses_the_omega_dot_of_eq5(w, Mb, r, ang, F):
    r = 0.1 * r
    R = exp_so3(ang)
    s = dyn.RigidBodyState(np.zeros(3), np.zeros(3), R, w)
    d = dyn.derivative(s, F, Mb, r, M, I_B)
    w_dot = np.linalg.solve(I_B, Mb - np.cross(w, I_B @ w) + np.cross(r, F * E3))
    assert np.allclose(d.omega_dot_B, w_dot)
    a = G0 * E3 - F / M * R @ E3 - R @ (np.cross(w_dot, r) + np.cross(w, np.cross(w, r)))
    assert np.allclose(d.v_dot_I, a)
    assert np.allclose(
        d.R_dot_IB, R @ np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    )


def test_torque_free_motion_conserves_energy_and_angular_momentum():
    s = dyn.RigidBodyState(np.zeros(3), np.zeros(3), np.eye(3), np.array([1.0, 3.0, 0.5]))
    E0 = dyn.rotational_energy(s, I_B)
    L0 = s.R_IB @ I_B @ s.omega_B
    for _ in range(2000):
        s = dyn.step(s, 0.0, np.zeros(3), np.zeros(3), M, I_B, 1e-3, g=0.0)
    assert dyn.rotational_energy(s, I_B) == pytest.approx(E0, rel=1e-8)
    assert np.allclose(s.R_IB @ I_B @ s.omega_B, L0, atol=1e-8)
    assert np.allclose(s.R_IB.T @ s.R_IB, np.eye(3), atol=1e-12)


def test_free_fall_closed_form():
    s = dyn.RigidBodyState.at_rest()
    for _ in range(100):
        s = dyn.step(s, 0.0, np.zeros(3), np.zeros(3), M, I_B, 0.01)
    assert np.allclose(s.p_I, [0, 0, 0.5 * G0], atol=1e-10)
    assert np.allclose(s.v_I, [0, 0, G0], atol=1e-10)


def test_unpowered_com_falls_freely_while_tumbling():
    """With F = 0 and M = 0, eqs. (3) and (5) make C = O + R r_OC fall at g whatever the spin."""
    r = np.array([0.04, -0.03, 0.15])
    s = dyn.RigidBodyState(np.zeros(3), np.zeros(3), np.eye(3), np.array([0.7, -1.2, 2.0]))
    dt = 1e-3
    pcs = []
    for _ in range(600):
        pcs.append(s.p_I + s.R_IB @ r)
        s = dyn.step(s, 0.0, np.zeros(3), r, M, I_B, dt)
    pcs = np.array(pcs)
    acc = (pcs[2:] - 2 * pcs[1:-1] + pcs[:-2]) / dt**2
    assert np.allclose(acc, G0 * E3, atol=1e-3)


def test_rk4_is_fourth_order():
    def run(dt, T=0.5):
        s = dyn.RigidBodyState(
            np.zeros(3), np.array([0.3, 0, 0]), rot_zyx(0.2, -0.1, 0.5), np.array([0.5, -0.8, 1.1])
        )
        for _ in range(round(T / dt)):
            s = dyn.step(
                s, 50.0, np.array([0.2, -0.1, 0.05]), np.array([0.05, 0.0, 0.1]), M, I_B, dt
            )
        return s

    ref = run(1e-3)
    e1 = np.linalg.norm(run(0.05).p_I - ref.p_I)
    e2 = np.linalg.norm(run(0.025).p_I - ref.p_I)
    assert 10.0 < e1 / e2 < 22.0  # ≈ 16 for a 4th-order method


def test_rejects_bad_input():
    s = dyn.RigidBodyState.at_rest()
    with pytest.raises(InvalidInputError):
        dyn.derivative(s, math.nan, np.zeros(3), np.zeros(3), M, I_B)
    with pytest.raises(InvalidInputError):
        dyn.derivative(s, 1.0, np.array([0, np.inf, 0]), np.zeros(3), M, I_B)
    with pytest.raises(InvalidInputError):
        dyn.derivative(s, 1.0, np.zeros(3), np.zeros(3), 0.0, I_B)
    with pytest.raises(InvalidInputError):
        dyn.step(s, 1.0, np.zeros(3), np.zeros(3), M, I_B, 0.0)
    bad = dyn.RigidBodyState(np.array([np.nan, 0, 0]), np.zeros(3), np.eye(3), np.zeros(3))
    with pytest.raises(InvalidInputError):
        dyn.step(bad, 1.0, np.zeros(3), np.zeros(3), M, I_B, 0.01)


def _free_flyer_aba(
    I_O: np.ndarray, r: np.ndarray, m: float, w: np.ndarray, F: float, Mb: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Independent: pinocchio's articulated-body algorithm on one free-flyer body with its
    reference point at O, CoM at r, inertia about O ``I_O``; thrust −F e₃ at O, couple Mb; no
    gravity; at rest in translation, spinning at ω. → (a_O in Σ_B, ω̇)."""
    import pinocchio as pin

    model = pin.Model()
    model.gravity.linear[:] = 0.0
    jid = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "body")
    I_C = I_O - m * (float(r @ r) * np.eye(3) - np.outer(r, r))
    model.appendBodyToJoint(jid, pin.Inertia(m, r, I_C), pin.SE3.Identity())
    data = model.createData()
    q = pin.neutral(model)
    v = np.concatenate([np.zeros(3), w])
    fext = [pin.Force.Zero() for _ in range(model.njoints)]
    fext[jid] = pin.Force(np.array([0.0, 0.0, -F]), Mb)
    a = pin.aba(model, data, q, v, np.zeros(model.nv), fext)
    # body-frame spatial acceleration; with zero linear velocity it is O's classical one
    return np.asarray(a[:3]), np.asarray(a[3:])


def test_eq5_is_euler_about_the_com_checked_by_pinocchio() -> None:
    """Eq. (5) with the inertia about C reproduces pinocchio's free-flyer dynamics of the whole
    vehicle + arm (a real pose, a spin, a thrust at O); with the inertia about O it does not."""
    from bridge.core.arm_model import Q_READY, ArmModel

    arm = ArmModel.load()
    q = Q_READY + np.array([0.2, -0.3, 0.4, 0.1, -0.2, 0.3, 0.1])
    m = arm.total_mass()
    r = arm.com_offset(q)
    I_O, I_C = arm.inertia_O(q), arm.inertia_C(q)
    w = np.array([0.7, -0.4, 1.1])
    F, Mb = 50.0, np.array([0.3, -0.2, 0.1])
    a_ref, wd_ref = _free_flyer_aba(I_O, r, m, w, F, Mb)
    s = dyn.RigidBodyState(np.zeros(3), np.zeros(3), np.eye(3), w)
    d = dyn.derivative(s, F, Mb, r, m, I_C, g=0.0)
    assert np.allclose(d.omega_dot_B, wd_ref, atol=1e-10)
    assert np.allclose(d.v_dot_I, a_ref, atol=1e-10)  # R = 1: Σ_B = Σ_I
    wrong = dyn.derivative(s, F, Mb, r, m, I_O, g=0.0)
    assert np.linalg.norm(wrong.omega_dot_B - wd_ref) > 0.05 * np.linalg.norm(wd_ref)


def test_inertia_about_c_is_the_parallel_axis_transport() -> None:
    from bridge.core.arm_model import Q_READY, ArmModel

    arm = ArmModel.load()
    I_O, I_C = arm.inertia_O(Q_READY, 0.09), arm.inertia_C(Q_READY, 0.09)
    r, m = arm.com_offset(Q_READY, 0.09), arm.total_mass(0.09)
    assert np.allclose(I_O - I_C, m * (r @ r * np.eye(3) - np.outer(r, r)), atol=1e-12)
    assert np.all(np.linalg.eigvalsh(I_C) > 0) and np.trace(I_C) < np.trace(I_O)
