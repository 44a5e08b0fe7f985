"""Outer loop, eqs. (16)–(21) (errata form): closed forms, signs, saturations, ΔF vs eq. (3)."""

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.app.config import ControlConfig
from bridge.app.control_stack import position_control_params
from bridge.core import dynamics as dyn
from bridge.core import position_control as pc
from bridge.core.frames import E3, euler_zyx, exp_so3, quat_to_rot, rot_zyx, wrap_pi
from bridge.core.params import G0
from bridge.errors import InvalidInputError

#: the outer loop as the service flies it: [control]'s defaults
PARAMS = position_control_params(ControlConfig())

M = 4.5
I_B = np.diag([0.15, 0.15, 0.27])
ang = st.floats(-math.pi, math.pi, allow_nan=False)
tilt = st.floats(-0.5, 0.5, allow_nan=False)
v3 = st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 3).map(np.array)


def _inp(**kw):
    base = dict(
        p_b_I=np.zeros(3),
        v_b_I=np.zeros(3),
        R_IB=np.eye(3),
        omega_B=np.zeros(3),
        p_bd_I=np.zeros(3),
        psi_d=0.0,
        m=M,
    )
    base.update(kw)
    return pc.PositionControlInput(**base)


@given(ang)
def test_hover_closed_form(psi):
    out = pc.PositionController(PARAMS).update(_inp(psi_d=psi, R_IB=rot_zyx(0, 0, psi)), 0.01)
    assert out.F_d == pytest.approx(M * G0)
    assert np.allclose(out.R_d, rot_zyx(0.0, 0.0, psi), atol=1e-12)
    assert np.allclose(quat_to_rot(out.q_d), out.R_d, atol=1e-12)
    assert not out.saturation.any


def test_below_setpoint_thrusts_up_above_setpoint_less():
    c = pc.PositionController(PARAMS)
    below = c.update(_inp(p_b_I=np.array([0.0, 0.0, 0.5])), 0.01)  # NED: z larger = lower
    assert below.v_d_I[2] < 0 and below.a_cmd_I[2] < 0
    assert below.F_d > M * G0
    above = pc.PositionController(PARAMS).update(_inp(p_b_I=np.array([0.0, 0.0, -0.5])), 0.01)
    assert above.F_d < M * G0


def test_north_error_pitches_nose_down_east_error_rolls_right():
    out = pc.PositionController(PARAMS).update(_inp(p_bd_I=np.array([0.3, 0.0, 0.0])), 0.01)
    phi, theta, psi = euler_zyx(out.R_d)
    assert theta < -0.01 and abs(phi) < 1e-12 and abs(psi) < 1e-12
    # thrust force −F R_d e₃ must point north-and-up
    thrust_I = -out.F_d * out.R_d[:, 2]
    assert thrust_I[0] > 0 and thrust_I[2] < 0
    out = pc.PositionController(PARAMS).update(_inp(p_bd_I=np.array([0.0, 0.3, 0.0])), 0.01)
    phi, theta, _ = euler_zyx(out.R_d)
    assert phi > 0.01 and abs(theta) < 1e-12


@settings(max_examples=80)
@given(ang, v3, v3)
def test_rd_is_a_rotation_with_yaw_psi_d(psi, dp, vv):
    out = pc.PositionController(PARAMS).update(_inp(p_bd_I=dp, v_b_I=vv, psi_d=psi), 0.01)
    R = out.R_d
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # eq. (20) as printed: b_y ⊥ [cψ_d, sψ_d, 0] (yaw = ψ_d exactly when level, ≈ under tilt)
    assert R[:, 1] @ np.array([math.cos(psi), math.sin(psi), 0.0]) == pytest.approx(0, abs=1e-12)
    # how far the Z-Y-X yaw may drift under the commanded tilt (bound checked numerically over
    # all azimuths up to 45°: max 0.198 rad at 35°, bound 0.240)
    tilt = math.acos(min(1.0, float(R[2, 2])))
    assert abs(wrap_pi(euler_zyx(R)[2] - psi)) <= math.atan(0.5 * math.tan(tilt) ** 2) + 1e-9
    # "euler" heading: the Z-Y-X yaw of R_d is ψ_d exactly (PX4's construction)
    pe = replace(PARAMS, heading="euler")
    Re = pc.PositionController(pe).update(_inp(p_bd_I=dp, v_b_I=vv, psi_d=psi), 0.01).R_d
    assert abs(wrap_pi(euler_zyx(Re)[2] - psi)) < 1e-9
    assert np.allclose(Re[:, 2], R[:, 2]) and np.linalg.det(Re) == pytest.approx(1.0)
    # thrust along −b_z reproduces m f (eq. (3) inverted)
    assert np.allclose(out.F_d * R[:, 2], M * out.f_I)


def _rd_reference(b_z, psi, heading):
    """Eqs. (20)–(21) written independently with numpy (the core has one implementation in
    floats, which the outer loop, ``desired_rotation`` and the SITL FC all call)."""
    if heading == "paper":
        b_y = np.cross(b_z, [math.cos(psi), math.sin(psi), 0.0])
        b_y = b_y / np.linalg.norm(b_y)
        b_x = np.cross(b_y, b_z)
    else:
        b_x = np.cross([-math.sin(psi), math.cos(psi), 0.0], b_z)
        b_x = b_x / np.linalg.norm(b_x)
        b_y = np.cross(b_z, b_x)
    return np.column_stack((b_x, b_y, b_z))


#: unit thrust axes pointing down (FRD b_z of a vehicle in flight), up to 80° of tilt
b_z_down = st.tuples(st.floats(0.0, math.radians(80.0)), ang).map(
    lambda a: np.array([math.sin(a[0]) * math.cos(a[1]), math.sin(a[0]) * math.sin(a[1]),
                        math.cos(a[0])]))  # fmt: skip


@settings(max_examples=300)
@given(b_z_down, ang, st.sampled_from(["paper", "euler"]))
def test_eqs_20_21_match_a_reference_form(b_z, psi, heading):
    R = pc.desired_rotation(b_z, psi, heading)
    assert np.abs(R - _rd_reference(b_z, psi, heading)).max() <= 1e-12
    assert np.array_equal(R, pc.desired_rotation_f(*b_z.tolist(), psi, heading))


@settings(max_examples=300)
@given(b_z_down, ang, st.floats(0.05, 1.0), st.booleans())
def test_the_sitl_fcs_attitude_setpoint_is_the_cores_euler_form(b_z, psi, mag, upside_down):
    """sim/fc's bodyzToAttitude calls eqs. (20)–(21) of the core; PX4's own addition is the flip
    of body x and y for a thrust that points down."""
    from sim.fc.control import attitude_from_thrust

    thr_I = -mag * b_z * (-1.0 if upside_down else 1.0)  # thrust points against b_z
    q, m = attitude_from_thrust(thr_I, psi)
    assert m == pytest.approx(mag, rel=1e-12)
    z = -thr_I / np.linalg.norm(thr_I)
    R_ref = _rd_reference(z, psi, "euler")
    if upside_down:
        R_ref[:, :2] *= -1.0
    assert np.abs(quat_to_rot(q) - R_ref).max() <= 1e-12
    if not upside_down:
        assert abs(wrap_pi(euler_zyx(quat_to_rot(q))[2] - psi)) < 1e-9


def test_com_term_matches_second_derivative_of_R_r():
    """Δ of eq. (3): d²/dt² (R r_OC) = R (ω̇ × r + ω × (ω × r)) for constant r (finite differences)."""
    r = np.array([0.05, -0.03, 0.12])

    def R_of(t):
        return rot_zyx(0.4 * math.sin(2.1 * t), 0.3 * math.cos(1.3 * t), 0.8 * t + 0.2 * t * t)

    def omega_of(t, h=1e-5):
        R = R_of(t)
        Rd = (R_of(t + h) - R_of(t - h)) / (2 * h)
        W = R.T @ Rd
        return np.array([W[2, 1], W[0, 2], W[1, 0]])

    h = 1e-3
    for t in (0.0, 0.37, 1.9):
        w = omega_of(t)
        w_dot = (omega_of(t + h) - omega_of(t - h)) / (2 * h)
        fd = (R_of(t + h) @ r - 2 * R_of(t) @ r + R_of(t - h) @ r) / (h * h)
        assert np.allclose(R_of(t) @ pc.com_acceleration_B(w, w_dot, r), fd, atol=2e-5)


@settings(max_examples=60)
@given(ang, v3, v3, v3, v3)
def test_eq3_with_the_commanded_thrust_gives_the_commanded_acceleration(psi, dp, w, wd, r):
    """If the vehicle sits at R_d and eq. (5) produces the ω̇ fed forward, eq. (3) with F = F_d
    yields exactly v̇ = a_cmd: the compensation inverts the model's CoM terms."""
    r = 0.1 * r
    R_IB = np.eye(3)
    for _ in range(40):  # R_d depends on R_IB through R_b Δ: iterate to the fixed point R_IB = R_d
        inp = _inp(p_bd_I=0.2 * dp, psi_d=psi, omega_B=w, omega_dot_B=wd, r_oc_B=r, R_IB=R_IB)
        out = pc.PositionController(PARAMS).update(inp, 0.01)
        R_IB = out.R_d
    inp = _inp(p_bd_I=0.2 * dp, psi_d=psi, omega_B=w, omega_dot_B=wd, r_oc_B=r, R_IB=R_IB)
    out = pc.PositionController(PARAMS).update(inp, 0.01)
    assert not (out.saturation.tilt or out.saturation.thrust_min or out.saturation.thrust_max)
    F = out.F_d
    Mt = I_B @ wd + np.cross(w, I_B @ w) - np.cross(r, F * E3)
    s = dyn.RigidBodyState(np.zeros(3), np.zeros(3), out.R_d, w)
    d = dyn.derivative(s, F, Mt, r, M, I_B)
    assert np.allclose(d.omega_dot_B, wd, atol=1e-9)
    assert np.allclose(d.v_dot_I, out.a_cmd_I, atol=1e-9)
    # ...and without compensation the mismatch is exactly the CoM term
    c0 = pc.PositionController(replace(PARAMS, compensation=False))
    o0 = c0.update(inp, 0.01)
    s0 = dyn.RigidBodyState(np.zeros(3), np.zeros(3), o0.R_d, w)
    Mt0 = I_B @ wd + np.cross(w, I_B @ w) - np.cross(r, o0.F_d * E3)
    d0 = dyn.derivative(s0, o0.F_d, Mt0, r, M, I_B)
    assert np.allclose(d0.v_dot_I - o0.a_cmd_I, -o0.R_d @ pc.com_acceleration_B(w, wd, r))


def test_tilt_limit_keeps_vertical_thrust():
    p = replace(PARAMS, tilt_max=math.radians(20.0))
    inp = _inp(p_bd_I=np.array([50.0, 0.0, 0.0]), v_b_I=np.array([-3.0, 0.0, 0.0]))
    out = pc.PositionController(p).update(inp, 0.01)
    assert out.saturation.tilt and out.saturation.velocity
    tilt_angle = math.acos(out.R_d[2, 2])
    assert tilt_angle == pytest.approx(math.radians(20.0))
    assert out.F_d * math.cos(tilt_angle) == pytest.approx(M * G0)  # altitude priority


def test_thrust_limits():
    p = replace(PARAMS, thrust_max_N=60.0, thrust_min_N=20.0, v_max_up=10.0, v_max_down=10.0)
    up = pc.PositionController(p).update(_inp(p_bd_I=np.array([0.0, 0.0, -20.0])), 0.01)
    assert up.F_d == pytest.approx(60.0) and up.saturation.thrust_max
    assert np.allclose(up.R_d, np.eye(3))
    # horizontal request at max thrust: vertical kept, horizontal shortened to fit
    both = pc.PositionController(p).update(_inp(p_bd_I=np.array([20.0, 0.0, -20.0])), 0.01)
    assert both.F_d == pytest.approx(60.0)
    assert both.f_I[2] == pytest.approx(up.f_I[2])
    down = pc.PositionController(p).update(_inp(p_bd_I=np.array([0.0, 0.0, 20.0])), 0.01)
    assert down.F_d == pytest.approx(20.0) and down.saturation.thrust_min
    assert down.R_d[2, 2] > 0.99  # still upright


def test_anti_windup_no_integration_into_saturation():
    p = replace(PARAMS, thrust_max_N=50.0)
    c = pc.PositionController(p)
    for _ in range(500):
        out = c.update(_inp(p_bd_I=np.array([0.0, 0.0, -5.0])), 0.01)
    assert out.saturation.thrust_max
    assert c.integrator_I[2] == 0.0
    # a free integrator grows and is clamped
    c = pc.PositionController(PARAMS)
    for _ in range(2000):
        c.update(_inp(v_b_I=np.array([-0.5, 0.0, 0.0])), 0.01)
    assert c.integrator_I[0] == pytest.approx(3.0)


def test_velocity_limits_and_feedforward():
    c = pc.PositionController(PARAMS)
    out = c.update(_inp(p_bd_I=np.array([10.0, 10.0, 0.0])), 0.01)
    assert np.hypot(*out.v_d_I[:2]) == pytest.approx(2.0) and out.saturation.velocity
    out = c.update(_inp(v_t_I=np.array([0.3, -0.2, 0.0])), 0.01)
    assert np.allclose(out.v_d_I, [0.3, -0.2, 0.0])
    nf = pc.PositionController(replace(PARAMS, velocity_feedforward=False))
    assert np.allclose(nf.update(_inp(v_t_I=np.array([0.3, -0.2, 0.0])), 0.01).v_d_I, 0.0)


def test_seeded_integrator():
    c = pc.PositionController(PARAMS)
    c.seed_integrator(np.array([0.0, 0.0, -0.5]))
    out = c.update(_inp(), 0.01)
    assert out.F_d == pytest.approx(M * (G0 + 0.5))
    c.reset()
    assert c.update(_inp(), 0.01).F_d == pytest.approx(M * G0)
    # a vehicle that really hovers at 0.44 while the thrust curve assumes 0.40 needs 10 % more
    # force than m g in the curve's units: the seeded controller asks for exactly that
    c.seed_hover(0.44, 0.40)
    assert c.update(_inp(), 0.01).F_d == pytest.approx(1.1 * M * G0)


def test_tilted_vehicle_still_commands_level_hover():
    R = exp_so3(np.array([0.2, -0.1, 0.3]))
    out = pc.PositionController(PARAMS).update(_inp(R_IB=R, psi_d=0.3), 0.01)
    assert np.allclose(out.R_d, rot_zyx(0, 0, 0.3))


def test_rejects_bad_input():
    c = pc.PositionController(PARAMS)
    for kw in (
        dict(p_b_I=np.array([np.nan, 0, 0])),
        dict(v_b_I=np.array([0, np.inf, 0])),
        dict(R_IB=np.zeros((3, 3))),
        dict(psi_d=float("nan")),
        dict(m=0.0),
        dict(r_oc_B=np.zeros(4)),
        dict(omega_dot_B=np.array([0, 0, np.nan])),
    ):
        with pytest.raises(InvalidInputError):
            c.update(_inp(**kw), 0.01)
    with pytest.raises(InvalidInputError):
        c.update(_inp(), 0.0)
    with pytest.raises(InvalidInputError):
        replace(PARAMS, tilt_max=2.0)


def _follow_circle(
    params: pc.PositionControlParams,
    a_ff: bool,
    t_end: float = 20.0,
    radius: float = 1.0,
    omega: float = 1.0,
    dt: float = 0.002,
):
    """Reference dynamics (p̈ = g e₃ − f_I, the attitude loop ideal) of O following a desired
    position that moves on a circle (a target at 1 m/s on a 1 m circle, fixed offset in Ω):
    v_t, a_t are the circle's. Returns the horizontal error ‖p_d − p‖ over the last period."""
    c = pc.PositionController(params)

    def ref(t):
        s, co = math.sin(omega * t), math.cos(omega * t)
        p = np.array([radius * co, radius * s, -1.5])
        v = np.array([-radius * omega * s, radius * omega * co, 0.0])
        return p, v, -omega * omega * np.array([p[0], p[1], 0.0])

    p, v, _ = ref(0.0)
    p, v = p.copy(), v.copy()
    errs = []
    for k in range(int(t_end / dt)):
        t = k * dt
        p_d, v_t, a_t = ref(t)
        out = c.update(
            _inp(p_b_I=p, v_b_I=v, p_bd_I=p_d, v_t_I=v_t, a_t_I=a_t if a_ff else np.zeros(3)), dt
        )
        if t > t_end - 2 * math.pi / omega:
            errs.append(float(np.linalg.norm((p_d - p)[:2])))
        a = G0 * E3 - out.f_I
        p = p + v * dt + 0.5 * a * dt * dt
        v = v + a * dt
    return np.array(errs)


def test_acceleration_feedforward_removes_the_steady_state_lag_on_a_circle():
    # P–P cascade without I and D: e = p_d − p obeys ë + k_v ė + k_v k_p e = a_t without the
    # feed-forward, and ë + k_v ė + k_v k_p e = 0 with it. On the circle a_t = −ω² r, so the
    # steady-state lag is ω² R / |k_v k_p − ω² + j k_v ω| without it, and zero with it.
    kp, kv, R, w = 1.0, 3.0, 1.0, 1.0
    prm = replace(
        PARAMS, k_p=(kp, kp, 1.2), k_pv=(kv, kv, 4.0), k_iv=(0.0, 0.0, 0.0), k_dv=(0.0, 0.0, 0.0)
    )
    lag = w * w * R / abs(complex(kv * kp - w * w, kv * w))
    no_ff = _follow_circle(prm, a_ff=False)
    assert np.mean(no_ff) == pytest.approx(lag, rel=0.03)  # ≈ 0.22 m
    assert np.max(_follow_circle(prm, a_ff=True)) < 0.005 * lag  # Euler steps only
    # the full law (I term, D on a_t − v̇): what remains is the 5 Hz low-pass of v̇ in the D term,
    # K_d ω τ_f a_t / (K_v K_p) ≈ 3 mm
    full = _follow_circle(PARAMS, a_ff=True)
    assert np.max(full) < 4e-3
    # turned off in the parameters: the lag is back
    off = replace(PARAMS, acceleration_feedforward=False)
    assert np.mean(_follow_circle(off, a_ff=True)) > 0.02


def test_acceleration_feedforward_enters_a_cmd_and_tilts_towards_it():
    a_t = np.array([1.0, 0.0, 0.0])  # target accelerating north
    out = pc.PositionController(PARAMS).update(_inp(a_t_I=a_t), 0.01)
    # at rest on the setpoint, nothing else acts on the first step: a_cmd = a_t (1 + K_d)
    assert out.a_cmd_I == pytest.approx(a_t * (1.0 + 0.2))
    _, theta, _ = euler_zyx(out.R_d)
    assert theta < -0.05  # nose down to accelerate north
    with pytest.raises(InvalidInputError):
        pc.PositionController(PARAMS).update(_inp(a_t_I=np.array([np.nan, 0.0, 0.0])), 0.01)
