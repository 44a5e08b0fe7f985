"""The control stack wires the core laws per mission intent: closed forms and sign checks."""

import math

import numpy as np
import pytest

from bridge.app.config import from_dict
from bridge.app.control_stack import ControlStack, TargetView, VehicleView, omega_signed_distance
from bridge.app.mission import ArmIntent, Intent, Phase, VehicleIntent
from bridge.core.arm_model import Q_STOW
from bridge.core.frames import quat_from_euler_zyx, quat_to_rot
from bridge.core.params import G0


@pytest.fixture(scope="module")
def stack() -> ControlStack:
    return ControlStack(from_dict({}))


def _intent(v: VehicleIntent, a: ArmIntent = ArmIntent.STOW) -> Intent:
    return Intent(phase=Phase.TRACK, vehicle=v, arm=a)


def _veh(p=(0.0, 0.0, -1.5), v=(0.0, 0.0, 0.0), yaw=0.0) -> VehicleView:
    return VehicleView(np.array(p), np.array(v), quat_from_euler_zyx(0.0, 0.0, yaw), np.zeros(3))


def test_hold_at_setpoint_asks_for_weight_and_level(stack):
    s = ControlStack(from_dict({}))
    veh = _veh()
    cmd = None
    for k in range(5):
        cmd = s.vehicle_step(0.01 * k, 0.01, _intent(VehicleIntent.HOLD), veh, None, landed=False)
    assert cmd is not None and cmd.send
    assert cmd.F_d == pytest.approx(s.mass() * G0, rel=0.02)  # hover: F_d = m g (eqs. 17–19)
    assert np.allclose(quat_to_rot(cmd.q_d)[:, 2], [0, 0, 1], atol=1e-2)  # level
    assert 0.0 < cmd.thrust_norm < 1.0


def test_follow_puts_the_setpoint_in_omega_and_yaws_at_the_target(stack):
    s = ControlStack(from_dict({}))
    tgt = TargetView(
        np.array([2.0, 1.0, -0.52]),
        np.array([0.3, 0.0, 0.0]),
        quat_from_euler_zyx(0.0, 0.0, 0.0),
        0.0,
    )
    veh = _veh(p=(0.0, 0.0, -1.5))
    cmd = None
    for k in range(400):  # ψ_d slews at 60 °/s
        cmd = s.vehicle_step(0.01 * k, 0.01, _intent(VehicleIntent.FOLLOW), veh, tgt, landed=False)
    assert cmd is not None
    R_IT = quat_to_rot(tgt.q_IT)
    assert s.space.contains(cmd.p_bd_I, tgt.p_I, R_IT, tol=1e-6)
    assert omega_signed_distance(s.space, cmd.p_bd_I, tgt.p_I, R_IT) >= -1e-6
    assert not cmd.in_omega and cmd.omega_dist_m < 0  # the vehicle itself is still outside
    assert cmd.psi_d == pytest.approx(math.atan2(1.0, 2.0), abs=0.05)


def test_omega_distance_sign():
    s = ControlStack(from_dict({}))
    R_IT = np.eye(3)
    p_t = np.zeros(3)
    beta = math.radians(26.0)
    inside = p_t + 0.47 * np.array([math.sin(beta), 0.0, -math.cos(beta)])  # above the target
    assert omega_signed_distance(s.space, inside, p_t, R_IT) > 0
    below = p_t + 0.47 * np.array([math.sin(beta), 0.0, math.cos(beta)])
    assert omega_signed_distance(s.space, below, p_t, R_IT) < 0


def test_blind_descent_descends_level_and_cuts_thrust_on_touchdown():
    s = ControlStack(from_dict({}))
    veh = _veh()  # 1.5 m up
    i = _intent(VehicleIntent.BLIND_DESCENT)
    hover = s.mass() * G0
    # falling too slowly (at rest): less than hover thrust; level attitude
    cmd = s.vehicle_step(0.0, 0.01, i, veh, None, landed=False, v_blind=np.zeros(3))
    assert cmd.F_d < hover and np.allclose(quat_to_rot(cmd.q_d)[:, 2], [0, 0, 1], atol=1e-6)
    # descending too fast: more thrust, but never above hover (a wrong velocity cannot climb)
    cmd2 = s.vehicle_step(0.01, 0.01, i, veh, None, landed=False, v_blind=np.array([0, 0, 2.0]))
    assert cmd.F_d < cmd2.F_d <= hover * (1 + 1e-9)
    cmd = s.vehicle_step(0.02, 0.01, i, veh, None, landed=False, v_blind=np.array([0, 0, -3.0]))
    assert cmd.F_d <= hover * 0.9 + 1e-9  # "climbing fast": the loop cuts down to 0.90 hover
    # drifting north: tilts to brake (the down axis b_z leans north ⇒ thrust points south)
    cmd = s.vehicle_step(0.03, 0.01, i, veh, None, landed=False, v_blind=np.array([1.0, 0, 0.4]))
    assert quat_to_rot(cmd.q_d)[0, 2] > 0.0
    # after the trust window: level and 2 % below hover, whatever the dead-reckoning says
    cmd = s.vehicle_step(2.5, 0.01, i, veh, None, landed=False, v_blind=np.array([3.0, 0, -3.0]))
    assert cmd.F_d == pytest.approx(0.98 * hover, rel=1e-6)
    assert np.allclose(quat_to_rot(cmd.q_d)[:, 2], [0, 0, 1], atol=1e-9)
    assert not s.touchdown
    # the fall time from 1.5 m at 0.02 g has run out: touchdown assumed, thrust cut
    cmd = s.vehicle_step(30.0, 0.01, i, veh, None, landed=False)
    assert s.touchdown and cmd.F_d == 0.0


def test_blind_descent_touchdown_on_impact_or_standstill():
    s = ControlStack(from_dict({}))
    i = _intent(VehicleIntent.BLIND_DESCENT)
    s.vehicle_step(0.0, 0.01, i, _veh(), None, landed=False)
    cmd = s.vehicle_step(0.5, 0.01, i, _veh(), None, landed=False, impact=True)
    assert s.touchdown and cmd.F_d == 0.0
    s2 = ControlStack(from_dict({}))
    for k in range(190):  # commanded down, not moving for > 1 s within the trust window
        cmd = s2.vehicle_step(0.01 * k, 0.01, i, _veh(), None, landed=False, v_blind=np.zeros(3))
    assert s2.touchdown and cmd.F_d == 0.0


def test_stow_trajectory_ends_at_q_stow():
    s = ControlStack(from_dict({}))
    q = Q_STOW + np.array([0.3, -0.2, 0.1, -0.4, 0.2, 0.1, -0.1])
    veh = _veh()
    i = _intent(VehicleIntent.HOLD, ArmIntent.STOW)
    t, dt = 0.0, 0.01
    cmd = s.arm_step(t, dt, i, q, veh, None)
    for _ in range(2000):
        q = q + cmd.dq * dt
        t += dt
        cmd = s.arm_step(t, dt, i, q, veh, None)
        if cmd.arm_at_goal:
            break
    assert cmd.arm_at_goal
    assert np.max(np.abs(q - Q_STOW)) < 0.08


def test_yaw_accel_limit_default_is_half_the_yaw_torque_authority():
    from bridge.app.config import ControlConfig
    from bridge.core.arm_model import Q_READY
    from bridge.core.params import HexParams

    s = ControlStack(from_dict({}))
    h = HexParams()
    t_h = s.mass() * G0 / h.n_rotors  # hover thrust per rotor
    torque = h.yaw_moment_per_thrust_m * h.n_rotors * min(t_h, h.max_thrust_per_rotor_N - t_h)
    i_zz = float(s.arm.inertia_O(Q_READY)[2, 2])
    assert math.radians(ControlConfig().yaw_accel_max_deg_s2) == pytest.approx(
        0.5 * torque / i_zz, rel=0.03
    )


def test_accel_lead_default_is_the_transport_plus_the_fcs_attitude_response():
    from bridge.app.config import ControlConfig, VehicleConfig
    from sim.fc.params import TUNED_GAINS

    c = ControlConfig()
    transport = 0.5 / VehicleConfig().setpoint_rate_hz  # half the setpoint period
    assert c.accel_ff_lead_s == pytest.approx(transport + 1.0 / TUNED_GAINS["MC_ROLL_P"], abs=0.005)


def test_follow_sends_the_bearing_rate_as_yaw_feed_forward():
    # the yaw after the bearing (approach, or eq. (15) without the station, as here: O is in Ω)
    s = ControlStack(
        from_dict({"control": {"yaw_accel_max_deg_s2": 360.0, "follow_station": False}})
    )
    # the target 0.25 m north of O (Ω's band), driving east at 0.1 m/s; O hovering
    p0, v = np.array([0.25, 0.0, -1.5 + 0.42]), np.array([0.0, 0.1, 0.0])
    cmd = None
    for k in range(101):
        tgt = TargetView(p0 + v * 0.01 * k, v, quat_from_euler_zyx(0.0, 0.0, 0.0), 0.0)
        cmd = s.vehicle_step(0.01 * k, 0.01, _intent(VehicleIntent.FOLLOW), _veh(), tgt, False)
    assert cmd is not None
    # after 1 s, r = (0.25, 0.1): ψ_bt = atan2(0.1, 0.25), ψ̇_bt = (r_x ṙ_y − r_y ṙ_x)/|r|² =
    # 0.025/0.0725 rad/s, clockwise seen from above (NED +z): > 0
    assert cmd.yaw_rate_d == pytest.approx(0.025 / 0.0725, rel=0.03)
    assert cmd.psi_d == pytest.approx(math.atan2(0.1, 0.25), abs=math.radians(1.0))
    # other intents send no yaw rate (masked)
    cmd = s.vehicle_step(3.0, 0.01, _intent(VehicleIntent.HOLD), _veh(), tgt, False)
    assert math.isnan(cmd.yaw_rate_d)


def test_yaw_reference_respects_the_rate_and_acceleration_limits():
    s = ControlStack(from_dict({"control": {"yaw_accel_max_deg_s2": 45.0}}))
    tgt = TargetView(np.array([0.0, 2.0, -0.52]), np.zeros(3), quat_from_euler_zyx(0, 0, 0), 0.0)
    rates = []
    for k in range(400):  # a 90° turn towards a target east of O
        cmd = s.vehicle_step(0.01 * k, 0.01, _intent(VehicleIntent.FOLLOW), _veh(), tgt, False)
        rates.append(cmd.yaw_rate_d)
    r = np.array(rates)
    assert np.all(np.abs(np.diff(r)) <= math.radians(45.0) * 0.01 + 1e-12)
    assert cmd.psi_d == pytest.approx(math.pi / 2, abs=0.02) and abs(r[-1]) < 0.05  # stopped on it


def test_omega_membership_has_hysteresis():
    s = ControlStack(
        from_dict({"safe_space": {"enter_tolerance_m": 0.0, "exit_tolerance_m": 0.05}})
    )
    R_IT = np.eye(3)
    beta = math.radians(26.0)
    p_t = np.array([0.0, 0.0, -0.52])
    u = np.array([math.sin(beta), 0.0, -math.cos(beta)])
    tgt = TargetView(p_t, np.zeros(3), quat_from_euler_zyx(0, 0, 0), 0.0)

    def step(length: float) -> bool:
        veh = _veh(p=tuple(p_t + length * u))
        cmd = s.vehicle_step(0.0, 0.01, _intent(VehicleIntent.FOLLOW), veh, tgt, False)
        assert cmd.omega_dist_m == pytest.approx(omega_signed_distance(s.space, veh.p_I, p_t, R_IT))
        return cmd.in_omega

    assert not step(0.55)  # 3 cm outside l_max, never entered
    assert step(0.50)  # inside
    assert step(0.55)  # 3 cm outside: still in (exit tolerance 5 cm)
    assert not step(0.58)  # 6 cm outside: out
    assert not step(0.53)  # 1 cm outside: not back in before it is really inside
    assert step(0.51)


def test_inside_omega_the_setpoint_is_the_station_behind_the_target():
    from bridge.core.pathgen import station_point

    p_t = np.array([0.25, 0.0, -1.5 + 0.42])  # Ω's band as seen from O at (0, 0, −1.5)
    tgt = TargetView(p_t, np.zeros(3), quat_from_euler_zyx(0.0, 0.0, 0.0), 0.0)
    for station in (True, False):
        s = ControlStack(from_dict({"control": {"follow_station": station}}))
        for k in range(3):
            cmd = s.vehicle_step(0.01 * k, 0.01, _intent(VehicleIntent.FOLLOW), _veh(), tgt, False)
        assert cmd.in_omega
        if station:
            # latched on the bearing from the vehicle (north here), the yaw held on it
            assert np.allclose(cmd.p_bd_I, station_point(s.space, p_t, np.eye(3), 0.0))
            # the target moved 0.1 m east (and the vehicle not): the bearing turned by 22°, but
            # the station keeps its heading and ψ_d stays on it
            tgt2 = TargetView(p_t + np.array([0.0, 0.1, 0.0]), np.zeros(3), tgt.q_IT, 0.0)
            for k in range(3, 50):
                cmd = s.vehicle_step(
                    0.01 * k, 0.01, _intent(VehicleIntent.FOLLOW), _veh(), tgt2, False
                )
            assert abs(cmd.psi_d) < 1e-9 and cmd.yaw_rate_d == 0.0
            assert np.allclose(cmd.p_bd_I, station_point(s.space, tgt2.p_I, np.eye(3), 0.0))
            # far outside Ω (the target jumped 1 m east) the station is still the setpoint:
            # no re-latch that could put it on the far side of the target
            tgt3 = TargetView(p_t + np.array([0.0, 1.0, 0.0]), np.zeros(3), tgt.q_IT, 0.0)
            cmd = s.vehicle_step(0.5, 0.01, _intent(VehicleIntent.FOLLOW), _veh(), tgt3, False)
            assert not cmd.in_omega
            assert np.allclose(cmd.p_bd_I, station_point(s.space, tgt3.p_I, np.eye(3), 0.0))
            cmd = s.vehicle_step(0.51, 0.01, _intent(VehicleIntent.FOLLOW), _veh(), tgt, False)
            assert cmd.in_omega and abs(cmd.psi_d) < 1e-9
            # a new FOLLOW (after another intent) latches afresh
            s.vehicle_step(0.6, 0.01, _intent(VehicleIntent.HOLD), _veh(), tgt, False)
            tgt4 = TargetView(np.array([0.0, 0.25, -1.5 + 0.42]), np.zeros(3), tgt.q_IT, 0.0)
            for k in range(3):
                cmd = s.vehicle_step(
                    0.7 + 0.01 * k, 0.01, _intent(VehicleIntent.FOLLOW), _veh(), tgt4, False
                )
            assert cmd.in_omega
            assert np.allclose(cmd.p_bd_I, station_point(s.space, tgt4.p_I, np.eye(3), math.pi / 2))
        else:  # eq. (15) as printed: inside Ω the desired position is the current one
            assert np.allclose(cmd.p_bd_I, _veh().p_I)


def test_every_vehicle_intent_has_a_step_and_none_sends_nothing():
    from bridge.app.control_stack import _VEHICLE_STEPS

    assert set(_VEHICLE_STEPS) == set(VehicleIntent)
    s = ControlStack(from_dict({}))
    cmd = s.vehicle_step(0.0, 0.01, _intent(VehicleIntent.NONE), _veh(), None, landed=False)
    assert not cmd.send and cmd.F_d == 0.0


@pytest.mark.parametrize(
    ("intent", "key", "rate"),
    [
        (VehicleIntent.TAKEOFF, "takeoff_climb_rate_mps", 0.8),
        (VehicleIntent.RETREAT, "retreat_climb_rate_mps", 0.25),
    ],
)
def test_climb_ramps_run_at_the_configured_rate(intent, key, rate):
    s = ControlStack(from_dict({"mission": {key: rate}}))
    z0 = -0.3 if intent is VehicleIntent.TAKEOFF else -1.5
    veh = _veh(p=(0.0, 0.0, z0))
    s.vehicle_step(0.0, 0.01, _intent(intent), veh, None, landed=False)
    cmd = s.vehicle_step(0.5, 0.01, _intent(intent), veh, None, landed=False)
    assert cmd.p_bd_I[2] == pytest.approx(z0 - rate * 0.5)  # NED: climbing is −z


def test_land_setpoint_stops_at_its_configured_depth():
    s = ControlStack(from_dict({"failsafe": {"land_setpoint_max_z_m": 0.2}}))
    veh = _veh(p=(0.0, 0.0, -0.3), v=(0.0, 0.0, 0.3))  # still moving: no touchdown
    s.vehicle_step(0.0, 0.01, _intent(VehicleIntent.LAND), veh, None, landed=False)
    cmd = s.vehicle_step(10.0, 0.01, _intent(VehicleIntent.LAND), veh, None, landed=False)
    assert cmd.p_bd_I[2] == pytest.approx(0.2)


def test_blind_descent_fall_time_uses_the_gear_height_of_hex_params():
    s = ControlStack(from_dict({}))
    gear = s.aircraft.hex.gear_contacts_B[0][2]
    fs = s.cfg.failsafe
    veh = _veh(p=(0.0, 0.0, -(gear + 1.0)))  # 1 m of fall left
    s.vehicle_step(0.0, 0.01, _intent(VehicleIntent.BLIND_DESCENT), veh, None, landed=False)
    fall = math.sqrt(2.0 / (fs.blind_thrust_deficit * G0))
    expected = fs.blind_trust_s + fs.blind_fall_time_factor * fall + fs.blind_fall_margin_s
    before = s.vehicle_step(
        expected - 0.01, 0.01, _intent(VehicleIntent.BLIND_DESCENT), veh, None, landed=False
    )
    assert not s.touchdown and before.F_d > 0.0
    after = s.vehicle_step(
        expected + 0.01, 0.01, _intent(VehicleIntent.BLIND_DESCENT), veh, None, landed=False
    )
    assert s.touchdown and after.F_d == 0.0
