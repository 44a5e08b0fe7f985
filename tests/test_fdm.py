"""Physics tests of the JSBSim hex-rotor FDM (sim.fdm): closed forms and conservation laws."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from bridge.core.frames import quat_to_rot
from bridge.core.params import HexParams
from bridge.errors import InvalidInputError
from sim.fdm import HexFDM, RotorTable, WindConfig, WindModel, aircraft_xml
from sim.fdm.hexfdm import PACKAGE_ROOT

P = HexParams()


def _air(p0: tuple[float, float, float] = (0.0, 0.0, -20.0), **kw: Any) -> HexFDM:
    return HexFDM(p0_I=p0, **kw)


def _inertia_about_com(masses: list[tuple[float, np.ndarray]]) -> np.ndarray:
    """Hex inertia + point masses, about the system CoM (parallel-axis theorem)."""
    m_tot = P.mass_kg + sum(m for m, _ in masses)
    c = sum((m * p for m, p in masses), np.zeros(3)) / m_tot

    def pa(m: float, r: np.ndarray) -> np.ndarray:
        return m * (float(r @ r) * np.eye(3) - np.outer(r, r))

    J: np.ndarray = P.inertia_matrix() + pa(P.mass_kg, -c)
    for m, p in masses:
        J = J + pa(m, p - c)
    return J


def test_shipped_xml_is_the_render_of_nominal_params() -> None:
    shipped = (PACKAGE_ROOT / "aircraft/hexarm/hexarm.xml").read_text()
    assert shipped == aircraft_xml.render(HexParams())


def test_effective_gravity_is_plausible() -> None:
    f = _air()
    # 48° N: 9.809 (gravitation 9.824 minus the centrifugal part); not 9.80665 exactly.
    assert 9.80 < f.gravity_mps2 < 9.82


def test_initial_position_in_local_ned() -> None:
    f = _air((3.0, -2.0, -5.0), yaw0_rad=0.7)
    s = f.state()
    np.testing.assert_allclose(s.p_I, [3.0, -2.0, -5.0], atol=1e-6)
    R = quat_to_rot(s.q_IB)
    assert math.atan2(R[1, 0], R[0, 0]) == pytest.approx(0.7, abs=1e-9)


def test_rotors_off_falls_at_g() -> None:
    f = _air()
    f.run(500, np.zeros(6))
    s0 = f.state()
    f.run(1000, np.zeros(6))
    s1 = f.state()
    assert (s1.v_I[2] - s0.v_I[2]) / 1.0 == pytest.approx(f.gravity_mps2, abs=1e-4)
    # Coriolis: 2 Ω v cos(lat) deflects a 15 m/s fall east by ~1.4e-3 m/s².
    assert abs(s1.v_I[0]) < 1e-3 and 0.0 < s1.v_I[1] < 3e-3
    np.testing.assert_allclose(s1.acc_B, 0.0, atol=1e-6)  # free fall: zero specific force


def test_hover_thrust_equals_weight() -> None:
    f = _air()
    T = f.mass_kg * f.gravity_mps2 / 6.0
    u = f.hover_command()
    assert f.steady_thrust_N(u) == pytest.approx(T, rel=1e-12)
    f.prime_motors([u] * 6)
    f.run(1000, [u] * 6)
    s = f.state()
    np.testing.assert_allclose(s.v_I, 0.0, atol=2e-4)
    np.testing.assert_allclose(s.acc_B, [0.0, 0.0, -f.gravity_mps2], atol=1e-6)
    np.testing.assert_allclose(s.omega_B, 0.0, atol=1e-7)
    np.testing.assert_allclose(s.p_I, [0.0, 0.0, -20.0], atol=1e-4)


def test_thrust_curve_and_motor_lag() -> None:
    f = _air()
    f.battery_factor = 0.9
    T_max = 0.9 * P.max_thrust_per_rotor_N
    fm = P.thrust_model_factor
    assert f.steady_thrust_N(0.5) == pytest.approx(T_max * (fm * 0.25 + (1 - fm) * 0.5))
    n_tau = round(P.motor_tau_up_s / f.dt)
    f.run(n_tau, np.ones(6))
    np.testing.assert_allclose(f.thrusts_N, T_max * (1 - math.exp(-1)), rtol=1e-9)
    f.run(n_tau * 20, np.ones(6))
    n_dn = round(P.motor_tau_down_s / f.dt)
    T0 = f.thrusts_N[0]
    f.run(n_dn, np.zeros(6))
    assert f.thrusts_N[0] == pytest.approx(T0 * math.exp(-1), rel=1e-9)  # slower spin-down


def test_bad_motor_commands_rejected() -> None:
    f = _air()
    with pytest.raises(InvalidInputError):
        f.step([0.5, 0.5, math.nan, 0.5, 0.5, 0.5])
    with pytest.raises(InvalidInputError):
        f.step([0.5] * 5)
    f.step([2.0, -1.0, 0.5, 0.5, 0.5, 0.5])  # clipped, not rejected
    assert f.thrusts_N[1] == 0.0


def test_static_arm_offset_gives_torque_r_cross_mg() -> None:
    m, r = 0.8, np.array([0.25, -0.1, 0.15])
    f = _air()
    f.set_point_masses([(m, r)])
    np.testing.assert_allclose(f.r_oc_B, m * r / (P.mass_kg + m), rtol=1e-12)
    u = f.hover_command()
    f.prime_motors([u] * 6)
    f.run(2, [u] * 6)
    s = f.state()
    g = f.gravity_mps2
    tau = np.cross(r, [0.0, 0.0, m * g])  # weight of the offset mass about O (thrust through O)
    expected = np.linalg.solve(_inertia_about_com([(m, r)]), tau)
    np.testing.assert_allclose(s.omega_dot_B, expected, rtol=2e-3, atol=1e-6)
    assert s.mass_kg == pytest.approx(P.mass_kg + m, rel=1e-6)


def test_yaw_torque_sign_matches_spin_directions() -> None:
    table = RotorTable.from_params(P)
    f = _air()
    u = f.hover_command()
    du = 0.02
    cmd = np.array([u + du * d for d in table.spin_dirs])  # CCW (+1) rotors faster
    f.prime_motors(cmd)
    f.run(2, cmd)
    s = f.state()
    _, tau = table.wrench_B(f.thrusts_N)
    assert tau[2] > 0.0  # CCW-from-above rotors yaw the body positive (FRD: nose right)
    assert s.omega_dot_B[2] == pytest.approx(tau[2] / P.inertia_B[2], rel=1e-3)
    assert abs(s.omega_dot_B[0]) < 1e-6 and abs(s.omega_dot_B[1]) < 1e-6
    np.testing.assert_allclose(
        table.allocation_matrix() @ f.thrusts_N, [f.thrusts_N.sum(), *tau], atol=1e-12
    )


def test_roll_pitch_signs_of_the_rotor_table() -> None:
    table = RotorTable.from_params(P)
    f = _air()
    u = f.hover_command()
    # Right-hand rotors (y > 0) faster → roll left (negative p_dot in FRD).
    cmd = np.array([u + 0.02 * (1 if y > 0.01 else 0) for y in table.positions_B[:, 1]])
    f.prime_motors(cmd)
    f.run(2, cmd)
    assert f.state().omega_dot_B[0] < -0.1


def test_swinging_arm_keeps_system_com_ballistic() -> None:
    """Rotors off, free fall: an arm mass swinging about O with its recoil applied moves the
    system CoM by < 1 mm relative to the ballistic fall (linear momentum is conserved)."""
    m, L, w = 0.6, 0.3, 2 * math.pi * 1.5
    ref = _air((0.0, 0.0, -50.0))
    f = _air((0.0, 0.0, -50.0))
    mount = np.array(P.arm_mount_B)
    for k in range(1000):
        th = w * k * f.dt
        p = mount + L * np.array([math.cos(th), math.sin(th), 0.0])
        a = -(w**2) * L * np.array([math.cos(th), math.sin(th), 0.0])  # relative acceleration
        f_react = -m * a
        f.set_point_masses([(m, p)])
        f.set_recoil_wrench(f_react, np.cross(p, f_react))
        if k == 0:
            ref.set_point_masses([(m, p)])
        f.step(np.zeros(6))
        ref.step(np.zeros(6))
    assert np.linalg.norm(f.com_I() - ref.com_I()) < 1e-3
    # O itself moved: it sits at CoM − R r_OC.
    s = f.state()
    np.testing.assert_allclose(s.p_I, f.com_I() - s.R_IB @ f.r_oc_B, atol=1e-9)


def test_swinging_arm_recoil_yaws_the_hex_back() -> None:
    """A mass swung about the z axis through O: the hex counter-rotates so that the total
    angular momentum about the CoM stays ~0 (point-mass recoil moment about the CoM)."""
    m, L = 0.3, 0.3
    f = _air((0.0, 0.0, -50.0))
    mount = np.array([0.0, 0.0, 0.0])
    th, dth = 0.0, 0.0
    ddth = 4.0
    for _ in range(500):
        p = mount + L * np.array([math.cos(th), math.sin(th), 0.0])
        e_t = np.array([-math.sin(th), math.cos(th), 0.0])
        e_r = np.array([math.cos(th), math.sin(th), 0.0])
        a = L * ddth * e_t - L * dth**2 * e_r
        f_react = -m * a
        f.set_point_masses([(m, p)])
        f.set_recoil_wrench(f_react, np.cross(p, f_react))
        f.step(np.zeros(6))
        dth += ddth * f.dt
        th += dth * f.dt
    s = f.state()
    # Closed form (c stays on the rotation axis here? no: solve with the reduced mass):
    mu = m * P.mass_kg / (m + P.mass_kg)
    # H = (I_zz + mu L²) r + mu L² dth_rel = 0 ⇒ r = −mu L² dth / (I_zz + mu L²)
    r_expected = -mu * L**2 * dth / (P.inertia_B[2] + mu * L**2)
    assert s.omega_B[2] == pytest.approx(r_expected, rel=0.05)


def test_sits_on_the_ground_stably() -> None:
    f = HexFDM()
    s0 = f.state()
    f.run(3000, np.zeros(6))
    s = f.state()
    assert s.on_ground
    zpad = max(c[2] for c in P.gear_contacts_B)
    static = P.mass_kg * f.gravity_mps2 / (4 * aircraft_xml.GEAR_SPRING_N_PER_M)
    assert s.p_I[2] == pytest.approx(-(zpad - static), abs=5e-4)
    assert np.linalg.norm(s.p_I[:2] - s0.p_I[:2]) < 1e-3
    np.testing.assert_allclose(s.v_I, 0.0, atol=1e-4)
    np.testing.assert_allclose(s.omega_B, 0.0, atol=1e-4)
    np.testing.assert_allclose(s.acc_B, [0.0, 0.0, -f.gravity_mps2], atol=1e-3)


def test_takes_off_and_lands() -> None:
    """Vertical PD on thrust: climb to 1 m, hover, descend slowly through the floor."""
    f = HexFDM()
    g = f.gravity_mps2
    z_ref = -1.0
    airborne = False
    for k in range(9000):
        s = f.state()
        if k > 4000:
            z_ref = min(z_ref + 0.3 * f.dt, 0.2)  # 0.3 m/s descent, aiming below the floor
        a = 6.0 * (s.p_I[2] - z_ref) + 4.0 * s.v_I[2]
        f.step([f.command_for_thrust(f.mass_kg * (g + a) / 6.0)] * 6)
        if k == 4000:
            assert not s.on_ground and s.p_I[2] == pytest.approx(-1.0, abs=0.02)
            airborne = True
    f.run(1500, np.zeros(6))
    s = f.state()
    assert airborne and s.on_ground
    np.testing.assert_allclose(s.v_I, 0.0, atol=2e-3)
    assert abs(s.omega_B).max() < 1e-2


def test_applied_force_directions_in_ned() -> None:
    f = _air()
    u = f.hover_command()
    f.prime_motors([u] * 6)
    f.apply_force_I([3.0, -1.5, 0.0], [0.0, 0.0, 0.0])
    f.run(500, [u] * 6)
    s = f.state()
    a = np.array([3.0, -1.5]) / f.mass_kg
    np.testing.assert_allclose(s.p_I[:2], 0.5 * a * 0.5**2, rtol=2e-2)
    np.testing.assert_allclose(s.omega_B, 0.0, atol=1e-6)  # applied through O = CoM
    f.clear_applied_force()


def test_payload_adds_weight_and_shifts_com() -> None:
    f = _air()
    f.attach_payload(0.09, [0.0, 0.0, 0.6])
    assert f.mass_kg == pytest.approx(3.09)
    assert f.r_oc_B[2] == pytest.approx(0.09 * 0.6 / 3.09)
    f.run(2, np.zeros(6))
    assert f.state().mass_kg == pytest.approx(3.09, rel=1e-6)
    f.detach_payload()
    assert f.mass_kg == pytest.approx(3.0)


def test_non_nominal_params_render_their_own_model() -> None:
    p = HexParams(mass_kg=3.5)
    f = HexFDM(params=p, p0_I=(0, 0, -10))
    f.run(2, np.zeros(6))
    assert f.state().mass_kg == pytest.approx(3.5, rel=1e-6)
    f.close()


def test_wind_is_seeded_and_pushes_downwind() -> None:
    cfg = WindConfig(mean_I=(3.0, 0.0, 0.0), sigma_mps=(0.3, 0.3, 0.1))
    runs = []
    for _ in range(2):
        f = _air(wind=WindModel(cfg, seed=7))
        u = f.hover_command()
        f.prime_motors([u] * 6)
        f.run(1000, [u] * 6)
        runs.append(f.state().p_I)
    np.testing.assert_array_equal(runs[0], runs[1])
    assert runs[0][0] > 0.05


def test_set_arm_with_the_arm_model_counts_mass_and_com_once() -> None:
    from bridge.core.arm_model import Q_READY, ArmModel

    arm = ArmModel.load()
    f = _air(arm=arm)
    f.set_arm(Q_READY, np.zeros(7), np.zeros(7))
    np.testing.assert_allclose(f.r_oc_B, arm.com_offset(Q_READY), atol=1e-12)
    assert f.mass_kg == pytest.approx(arm.total_mass())
    f.run(2, np.zeros(6))
    assert f.state().mass_kg == pytest.approx(arm.total_mass(), rel=1e-6)
    np.testing.assert_allclose(f.state().p_I, [0.0, 0.0, -20.0], atol=1e-4)  # O, not C


def test_arm_model_swing_conserves_com_in_free_fall() -> None:
    from bridge.core.arm_model import Q_READY, ArmModel

    arm = ArmModel.load()
    f = _air((0.0, 0.0, -50.0), arm=arm)
    ref = _air((0.0, 0.0, -50.0), arm=arm)
    ref.set_arm(Q_READY, np.zeros(7), np.zeros(7))
    w = 2 * math.pi * 2.0
    amp = np.array([0.5, 0.4, 0.3, 0.6, 0.5, 0.4, 0.3])
    for k in range(600):
        t = k * f.dt
        q = Q_READY + amp * math.sin(w * t)
        dq = amp * w * math.cos(w * t)
        ddq = -amp * w * w * math.sin(w * t)
        f.set_arm(q, dq, ddq)
        f.step(np.zeros(6))
        ref.step(np.zeros(6))
    assert np.linalg.norm(f.com_I() - ref.com_I()) < 1e-3
    assert np.linalg.norm(f.state().omega_B) > 1e-2  # the recoil moment did act


def test_truth_derivatives_match_finite_differences() -> None:
    """acc_B (specific force at O) and omega_dot_B agree with finite differences of v_I and
    omega_B while the vehicle tumbles with a CoM offset (so O ≠ CG)."""
    f = _air()
    f.set_point_masses([(0.8, np.array([0.25, -0.1, 0.15]))])
    u = f.hover_command()
    cmd = np.array([u * (1.0 + 0.15 * math.sin(i)) for i in range(6)])
    f.prime_motors(cmd)
    f.run(300, cmd)
    g = f.gravity_mps2
    dt = f.dt
    errs_a, errs_w = [], []
    for _ in range(50):
        s0 = f.state()
        f.step(cmd)
        s1 = f.state()
        f.step(cmd)
        s2 = f.state()
        a_fd = (s2.v_I - s0.v_I) / (2 * dt)
        a_model = s1.R_IB @ s1.acc_B + np.array([0.0, 0.0, g])
        errs_a.append(float(np.linalg.norm(a_fd - a_model)) / max(1.0, float(np.linalg.norm(a_fd))))
        wd_fd = (s2.omega_B - s0.omega_B) / (2 * dt)
        errs_w.append(
            float(np.linalg.norm(wd_fd - s1.omega_dot_B)) / max(1.0, float(np.linalg.norm(wd_fd)))
        )
    assert np.linalg.norm(f.state().omega_B) > 0.5  # it really tumbles
    assert max(errs_a) < 3e-3
    assert max(errs_w) < 3e-3


def test_arm_model_swing_conserves_angular_momentum() -> None:
    """Free fall, real arm swinging: the system's angular momentum about its CoM,
    H = R_IB (J_C ω + Σ m_k (r_k − c) × (ṙ_k − ċ)) (point masses, relative motion in Σ_B), is
    conserved. A recoil moment of the wrong sign (or none) would not conserve it."""
    from bridge.core.arm_model import Q_READY, ArmModel

    arm = ArmModel.load()
    f = _air((0.0, 0.0, -50.0), arm=arm)
    w = 2 * math.pi * 1.5
    amp = np.array([0.6, 0.4, 0.5, 0.5, 0.4, 0.3, 0.3])

    def q_of(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s, c = math.sin(w * t), math.cos(w * t)
        return Q_READY + amp * s, amp * w * c, -amp * w * w * s

    def masses(t: float) -> list[tuple[float, np.ndarray]]:
        return [(P.mass_kg, np.zeros(3)), *arm.link_masses_and_positions(q_of(t)[0])]

    def h_rel(t: float, eps: float = 1e-5) -> np.ndarray:
        m0, m1 = masses(t - eps), masses(t + eps)
        M = sum(m for m, _ in m0)
        c0 = sum((m * p for m, p in m0), np.zeros(3)) / M
        c1 = sum((m * p for m, p in m1), np.zeros(3)) / M
        c, cd = (c0 + c1) / 2, (c1 - c0) / (2 * eps)
        h = np.zeros(3)
        for (m, p0), (_, p1) in zip(m0, m1, strict=True):
            h += m * np.cross((p0 + p1) / 2 - c, (p1 - p0) / (2 * eps) - cd)
        return h

    H0 = h_rel(0.0)  # the arm starts already moving, the hex at rest
    h_max, dH_max = 0.0, 0.0
    for k in range(800):
        t = k * f.dt
        f.set_arm(*q_of(t))
        f.step(np.zeros(6))
        if k % 20 == 19:
            t1 = (k + 1) * f.dt
            J = _inertia_about_com([(m, p) for m, p in masses(t1)[1:]])
            h = h_rel(t1)
            s = f.state()
            H_I = s.R_IB @ (J @ s.omega_B + h)  # conserved in Σ_I
            h_max = max(h_max, float(np.linalg.norm(h)))
            dH_max = max(dH_max, float(np.linalg.norm(H_I - H0)))
    assert h_max > 0.05  # the arm carried real angular momentum
    assert dH_max < 0.08 * h_max  # 4 % measured: link spin inertia is not in the point masses


def test_set_arm_with_a_vanishing_joint_rate_stays_finite():
    """A denormal joint rate (a servo coming to rest) must not blow up the link-velocity
    finite difference (it once overflowed eps = 1e-6/|q̇| to inf and crashed the world)."""
    from bridge.core.arm_model import Q_STOW, ArmModel
    from sim.fdm.hexfdm import HexFDM

    fdm = HexFDM(arm=ArmModel.load())
    dq = np.zeros(7)
    dq[2] = 5e-324  # the smallest denormal
    fdm.set_arm(Q_STOW, dq, np.zeros(7))
    fdm.step(np.full(6, 0.3))
    st = fdm.state()
    assert np.all(np.isfinite(st.p_I)) and np.all(np.isfinite(st.omega_B))


def test_fast_link_positions_match_the_arm_model() -> None:
    """The FDM's vectorised link-CoM positions are the arm model's, for random joint angles."""
    from bridge.core.arm_model import ArmModel
    from sim.fdm.hexfdm import _ArmKinematics

    arm = ArmModel.load()
    kin = _ArmKinematics.of(arm)
    assert kin is not None
    rng = np.random.default_rng(4)
    for _ in range(20):
        q = rng.uniform(arm.q_lower, arm.q_upper)
        ref = arm.link_masses_and_positions(q)
        m, p = kin.masses_positions(q)
        np.testing.assert_array_equal(m, [mi for mi, _ in ref])
        np.testing.assert_allclose(p, np.array([pi for _, pi in ref]), atol=1e-14)


def test_set_arm_after_set_point_masses_puts_the_arm_back() -> None:
    """set_arm skips a repeated joint state; a low-level change in between must not be kept."""
    from bridge.core.arm_model import Q_READY, ArmModel

    arm = ArmModel.load()
    f = _air(arm=arm)
    q, dq = Q_READY, np.full(7, 0.2)
    f.set_arm(q, dq, np.zeros(7))
    m_arm, c_arm = f.mass_kg, f.r_oc_B
    f.set_point_masses([])
    f.set_recoil_wrench(np.zeros(3), np.zeros(3))
    assert f.mass_kg == pytest.approx(P.mass_kg)
    f.set_arm(q, dq, np.zeros(7))
    assert f.mass_kg == pytest.approx(m_arm)
    np.testing.assert_allclose(f.r_oc_B, c_arm, atol=1e-15)
    with pytest.raises(InvalidInputError):
        f.set_arm(q, np.full(7, math.nan), np.zeros(7))


def test_fast_mount_wrench_matches_the_arm_model() -> None:
    from bridge.core.arm_model import ArmModel
    from sim.fdm.hexfdm import _ArmKinematics

    arm = ArmModel.load()
    kin = _ArmKinematics.of(arm)
    assert kin is not None
    rng = np.random.default_rng(5)
    for _ in range(20):
        q = rng.uniform(arm.q_lower, arm.q_upper)
        dq, ddq = rng.normal(0.0, 2.0, 7), rng.normal(0.0, 10.0, 7)
        f_ref, tau_ref = arm.rnea_mount_wrench(q, dq, ddq)
        f, tau = kin.mount_wrench(q, dq, ddq)
        assert float(np.linalg.norm(f_ref)) > 0.1
        np.testing.assert_allclose(f, f_ref, atol=1e-12)
        np.testing.assert_allclose(tau, tau_ref, atol=1e-12)
