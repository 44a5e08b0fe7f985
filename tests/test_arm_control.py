"""Sec. IV-C end-effector law (P + relative-velocity feed-forward), grasp orientation, joint
trajectories for stow/unstow, the grasp decision and gripper commands."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.core.arm_control import (
    ArmTaskController,
    ArmTaskGains,
    GraspDetector,
    GripperCommand,
    JointTrajectory,
    grasp_orientation,
    grasp_orientation_rate,
    gripper_close,
    gripper_open,
    gripper_pregrasp,
    periodic_swing,
    stow_trajectory,
    track_trajectory,
    unstow_trajectory,
)
from bridge.core.arm_model import Q_READY, Q_STOW, ArmModel
from bridge.core.frames import rot_zyx
from bridge.core.params import HexParams
from bridge.errors import ConfigError, InvalidInputError

ARM = ArmModel.load()
HP = HexParams()
SHOULDER = ARM.mount_B

vec = st.tuples(*[st.floats(-1.0, 1.0)] * 3).map(np.array)


# ------------------------------------------------------------------------------ orientation
@settings(max_examples=100, deadline=None)
@given(vec, st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-3.0, 3.0), st.floats(0, 0.8))
def test_grasp_orientation_properties(
    p: np.ndarray, roll: float, pitch: float, yaw: float, tilt: float
) -> None:
    R_BT = rot_zyx(roll, pitch, yaw)
    z_t = R_BT[:, 2]
    R = grasp_orientation(p, R_BT, SHOULDER, tilt)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert math.isclose(np.linalg.det(R), 1.0, abs_tol=1e-12)
    # fingers close horizontally (⊥ cylinder axis); approach tilted by exactly τ from ⊥ z_T
    assert abs(R[:, 1] @ z_t) < 1e-12
    assert math.isclose(float(R[:, 2] @ z_t), math.sin(tilt), abs_tol=1e-12)
    # approach points away from the shoulder, toward the target (when not right below it)
    d = p - SHOULDER
    d_perp = d - (d @ z_t) * z_t
    if np.linalg.norm(d_perp) > 1e-2:
        assert float(R[:, 2] @ d_perp) > 0.0


def test_grasp_orientation_straight_ahead_is_the_ready_pose() -> None:
    p_e, R_e = ARM.fk(Q_READY)
    R = grasp_orientation(p_e, np.eye(3), SHOULDER)
    assert np.allclose(R, R_e, atol=1e-3)
    # x_E points up along the cylinder for τ = 0
    assert np.allclose(R[:, 0], [0, 0, -1], atol=1e-12)
    # below the shoulder: falls back to forward
    R2 = grasp_orientation(SHOULDER + np.array([0, 0, 0.4]), np.eye(3), SHOULDER)
    assert np.allclose(R2[:, 2], [1, 0, 0])


def test_grasp_orientation_picks_the_nearer_finger_symmetric_solution() -> None:
    p = np.array([0.3, 0.0, 0.45])
    R = grasp_orientation(p, np.eye(3), SHOULDER)
    R_half = R @ np.diag([-1.0, -1.0, 1.0])  # the same grasp, wrist rolled by π
    R_now = R_half @ pin.exp3(np.array([0.0, 0.0, 0.2]))
    R_pick = grasp_orientation(p, np.eye(3), SHOULDER, R_BE_now=R_now)
    assert np.allclose(R_pick, R_half)
    assert np.linalg.norm(pin.log3(R_pick @ R_now.T)) < 0.21


@settings(max_examples=50, deadline=None)
@given(vec, vec, st.floats(-3, 3))
def test_grasp_orientation_rate_vs_finite_differences(
    p: np.ndarray, v: np.ndarray, yaw: float
) -> None:
    p = SHOULDER + np.array([0.1, 0.0, 0.3]) + 0.2 * p
    R_BT = rot_zyx(0.0, 0.0, yaw)
    d = p - SHOULDER
    if np.hypot(d[0], d[1]) < 0.08:
        return
    h = 1e-6
    Rp = grasp_orientation(p + h * v, R_BT, SHOULDER)
    Rm = grasp_orientation(p - h * v, R_BT, SHOULDER)
    w_fd = pin.log3(Rp @ Rm.T) / (2 * h)
    assert np.allclose(grasp_orientation_rate(p, v, R_BT, SHOULDER), w_fd, atol=1e-6)


# ------------------------------------------------------------------------------ task control
def _run(
    ctrl: ArmTaskController, p_t: np.ndarray, v_t: np.ndarray, T: float, ff: bool = True
) -> tuple[np.ndarray, list[float], list[float], np.ndarray]:
    """Ideal joint-rate tracking (q integrated), target moving at v_t in Σ_B."""
    q = Q_READY.copy()
    dt = 0.01
    ep, eR = [], []
    for _ in range(round(T / dt)):
        out = ctrl.update(q, p_t, v_t if ff else np.zeros(3), np.eye(3), dt)
        assert np.all(np.isfinite(out.dq_d))
        assert np.all(np.abs(out.dq_d) <= ARM.dq_max + 1e-12)
        q = q + out.dq_d * dt
        p_t = p_t + v_t * dt
        ep.append(float(np.linalg.norm(out.e_p_B)))
        eR.append(float(np.linalg.norm(out.e_R)))
    return q, ep, eR, p_t


def test_tracks_moving_target_with_velocity_feedforward() -> None:
    ctrl = ArmTaskController(ARM)
    p0 = np.array([0.28, 0.06, 0.46])
    v = np.array([0.02, -0.08, 0.0])
    q, ep, eR, p_t = _run(ctrl, p0, v, 1.5)
    _, R_e = ARM.fk(q)
    # P + FF: the error decays like exp(−K_p t) despite the motion (0.06 m → < 4 mm after 1.5 s)
    assert ep[0] > 0.05
    assert ep[-1] < 0.004
    assert eR[-1] < 0.02
    # the gripper ends in the grasp orientation for the moved target
    R_d = grasp_orientation(p_t - v * 0.01, np.eye(3), SHOULDER, R_BE_now=R_e)
    assert np.linalg.norm(pin.log3(R_d @ R_e.T)) < 0.02
    # without the feed-forward the P law lags by ≈ ‖v‖ / K_p
    _, ep_noff, _, _ = _run(ctrl, p0, v, 1.5, ff=False)
    lag = np.linalg.norm(v) / ctrl.gains.kp_pos
    assert ep_noff[-1] > 0.6 * lag > 5 * ep[-1]


def test_grasp_sequence_with_standoff_ramp_and_detector() -> None:
    """Unstow → approach from a standoff behind the cylinder → ramp the standoff to 0 → the
    detector fires → close; the target drifts in Σ_B all along (imperfect vehicle tracking)."""
    ctrl = ArmTaskController(ARM)
    det = GraspDetector(capture_tol_m=0.01, dwell_s=0.2)
    dt = 0.01
    tr = unstow_trajectory(ARM, Q_STOW, t0=0.0)
    q = Q_STOW.copy()
    t = 0.0
    while not tr.done(t):
        q = q + track_trajectory(tr, q, t, dq_max=ARM.dq_max) * dt
        t += dt
    p_t = np.array([0.27, 0.04, 0.47])
    v_t = np.array([0.01, -0.03, 0.005])
    t_reach = t
    fired_at = None
    overshoot = -np.inf
    while t < t_reach + 6.0:
        standoff = max(0.0, 0.08 * (1.0 - (t - t_reach - 1.5) / 1.5)) if t > t_reach + 1.5 else 0.08
        out = ctrl.update(q, p_t, v_t, np.eye(3), dt, standoff_m=standoff)
        q = q + out.dq_d * dt
        p_t = p_t + v_t * dt
        t += dt
        p_e, _ = ARM.fk(q)
        # along the approach axis the gripper centre never passes the cylinder's axis
        overshoot = max(overshoot, float((p_e - p_t) @ out.R_d[:, 2]))
        err = float(np.linalg.norm(p_t - p_e)) if standoff == 0.0 else math.inf
        if det.update(err, dt) and fired_at is None:
            fired_at = t
            break
    assert fired_at is not None and fired_at < t_reach + 5.0
    assert overshoot < 0.005
    assert gripper_close().opening_m == 0.0


def test_static_target_converges_exponentially() -> None:
    ctrl = ArmTaskController(ARM, gains=ArmTaskGains(kp_pos=3.0, kp_rot=3.0))
    p_t = np.array([0.25, -0.05, 0.48])
    _, ep, eR, _ = _run(ctrl, p_t, np.zeros(3), 2.0)
    assert ep[-1] < 1e-3 and eR[-1] < 1e-3
    # first-order decay: e(0.5 s) ≈ e(0) exp(−1.5) while far from the speed cap
    assert ep[50] < ep[0] * math.exp(-3.0 * 0.5) * 1.3


def test_standoff_and_offset_reference() -> None:
    ctrl = ArmTaskController(ARM)
    p_t = np.array([0.3, 0.0, 0.45])
    R_BT = rot_zyx(0.0, 0.0, 0.7)
    p_ref, R_d = ctrl.reference(p_t, R_BT, grasp_offset_T=[0, 0, -0.05], standoff_m=0.1)
    p_g = p_t + R_BT @ np.array([0, 0, -0.05])
    assert np.allclose(p_ref, p_g - 0.1 * R_d[:, 2])
    assert math.isclose(float(np.linalg.norm(p_ref - p_g)), 0.1)


def test_speed_caps_and_bad_inputs() -> None:
    ctrl = ArmTaskController(ARM, gains=ArmTaskGains(v_max=0.1, w_max=0.2))
    out = ctrl.update(Q_READY, [0.0, 0.3, 0.5], [0.5, 0.0, 0.0], np.eye(3), 0.01)
    assert np.linalg.norm(out.V_d[:3]) <= 0.1 + 1e-12
    assert np.linalg.norm(out.V_d[3:]) <= 0.2 + 1e-12
    assert ARM.within_limits(out.q_next)
    with pytest.raises(InvalidInputError):
        ctrl.update(Q_READY, [0.0, math.nan, 0.5], np.zeros(3), np.eye(3), 0.01)
    with pytest.raises(InvalidInputError):
        ctrl.update(Q_READY, [0.3, 0.0, 0.5], np.zeros(3), np.eye(3), 0.0)
    with pytest.raises(InvalidInputError):
        ctrl.reference([0.3, 0.0, 0.5], np.eye(3), standoff_m=-1.0)
    with pytest.raises(InvalidInputError):
        ctrl.update(Q_READY, [0.3, 0.0, 0.5], np.zeros(3), np.zeros((3, 3)), 0.01)
    with pytest.raises(ConfigError):
        ArmTaskGains(kp_pos=-1.0)


@pytest.mark.parametrize(
    ("p_t", "ok"),
    [
        ((0.28, 0.0, 0.46), True),
        ((0.22, -0.12, 0.46), True),
        ((0.15, 0.10, 0.30), True),
        ((0.40, -0.15, 0.45), False),  # wrist centre beyond the stretched elbow
        ((0.30, 0.0, 0.75), False),
    ],
)
def test_reachable_predicts_convergence(p_t: tuple[float, float, float], ok: bool) -> None:
    ctrl = ArmTaskController(ARM)
    p = np.array(p_t)
    assert ctrl.reachable(p, np.eye(3)) is ok
    q, ep, eR, _ = _run(ctrl, p, np.zeros(3), 3.0)
    assert np.all(np.isfinite(q))
    if ok:
        assert ep[-1] < 2e-3 and eR[-1] < 5e-3
    else:
        assert ep[-1] > 5e-3  # cannot get there: ends stretched, flagged singular or limited
        r = ctrl.update(q, p, np.zeros(3), np.eye(3), 0.01).ik
        assert r.singular or r.saturated or r.sigma_min < 0.05


def test_periodic_swing_of_fig6() -> None:
    q_base = Q_READY.copy()
    T = 6.0
    h = 1e-6
    for t in np.linspace(0.0, 12.0, 97):
        q, dq, ddq = periodic_swing(float(t), q_base, period_s=T)
        assert q[0] == pytest.approx(math.pi / 4)
        assert abs(q[1]) <= math.pi / 2 + 1e-12
        assert np.allclose(np.delete(q, [0, 1]), np.delete(q_base, [0, 1]))
        qp, dqp, _ = periodic_swing(float(t) + h, q_base, period_s=T)
        qm, dqm, _ = periodic_swing(float(t) - h, q_base, period_s=T)
        assert np.allclose((qp - qm) / (2 * h), dq, atol=1e-6)
        assert np.allclose((dqp - dqm) / (2 * h), ddq, atol=1e-5)
        assert np.all(np.abs(dq) <= ARM.dq_max)
        assert ARM.within_limits(q)


# ------------------------------------------------------------------------------ trajectories
def _gear_ok(q: np.ndarray, margin: float = 0.0) -> bool:
    """Every link origin is either below the gear plane or inside the gear footprint."""
    gear = np.asarray(HP.gear_contacts_B)
    z = float(gear[:, 2].max())
    for p in ARM.link_origins_B(q).values():
        inside = (
            gear[:, 0].min() + margin <= p[0] <= gear[:, 0].max() - margin
            and gear[:, 1].min() + margin <= p[1] <= gear[:, 1].max() - margin
        )
        if not (inside or p[2] > z + margin):
            return False
    return True


@pytest.mark.parametrize("direction", ["stow", "unstow"])
def test_stow_unstow_trajectories(direction: str) -> None:
    if direction == "stow":
        tr = stow_trajectory(ARM, Q_READY, t0=10.0)
        q_end = Q_STOW
    else:
        tr = unstow_trajectory(ARM, Q_STOW, t0=10.0)
        q_end = Q_READY
    ts = np.linspace(9.0, tr.t_end + 1.0, 801)
    for t in ts:
        q, dq, ddq = tr.sample_full(float(t))
        assert ARM.within_limits(q)
        assert np.all(np.abs(dq) <= 0.5 * ARM.dq_max + 1e-9)
        assert np.all(np.abs(ddq) <= 2.0 + 1e-9)
        assert _gear_ok(q)
    assert np.allclose(tr.sample(9.0)[0], tr.q0) and np.allclose(tr.sample(9.0)[1], 0.0)
    assert np.allclose(tr.sample(tr.t_end + 1.0)[0], q_end)
    assert np.allclose(tr.sample(tr.t_end)[1], 0.0)
    assert tr.done(tr.t_end) and not tr.done(10.0)
    # the rate bound is reached by the binding joint (shortest duration)
    peak = max(np.max(np.abs(tr.sample(float(t))[1]) / (0.5 * ARM.dq_max)) for t in ts)
    assert peak > 0.98 or tr.duration == 0.5


@settings(max_examples=40, deadline=None)
@given(st.floats(0.0, 1.0))
def test_trajectory_derivatives_vs_finite_differences(x: float) -> None:
    tr = JointTrajectory.plan(Q_STOW, Q_READY + 0.1, 0.0, ARM.dq_max)
    t = x * tr.duration
    h = 1e-6
    t = min(max(t, h), tr.duration - h)
    q_p, dq_p, _ = tr.sample_full(t + h)
    q_m, dq_m, _ = tr.sample_full(t - h)
    _, dq, ddq = tr.sample_full(t)
    assert np.allclose((q_p - q_m) / (2 * h), dq, atol=1e-6)
    assert np.allclose((dq_p - dq_m) / (2 * h), ddq, atol=1e-5)


def test_tracking_a_trajectory_reaches_stow() -> None:
    tr = stow_trajectory(ARM, Q_READY + 0.05, t0=0.0)
    q = Q_READY + 0.08  # a little off the plan's start
    dt = 0.01
    t = 0.0
    while t < tr.t_end + 1.0:
        dq = track_trajectory(tr, q, t, dq_max=ARM.dq_max)
        assert np.all(np.abs(dq) <= ARM.dq_max + 1e-12)
        q = q + dq * dt
        t += dt
    assert np.allclose(q, Q_STOW, atol=1e-3)


# ------------------------------------------------------------------------------ grasp decision
def test_grasp_detector_dwell_and_hysteresis() -> None:
    g = GraspDetector(capture_tol_m=0.01, dwell_s=0.2, release_tol_m=0.02)
    dt = 0.01
    assert not any(g.update(0.05, dt) for _ in range(50))
    # inside for 0.15 s, then out beyond the release tolerance: restarts
    assert not any(g.update(0.005, dt) for _ in range(15))
    assert not g.update(0.03, dt)
    assert g.time_inside_s == 0.0
    # inside, wandering between capture and release tolerance keeps the dwell running
    fired = [g.update(0.005 if k % 2 else 0.015, dt) for k in range(25)]
    assert not any(fired[:20]) and fired[21]
    assert g.update(1.0, dt)  # latched
    g.reset()
    assert not g.update(0.005, dt)


def test_grasp_detector_rejects_lost_target() -> None:
    g = GraspDetector(capture_tol_m=0.01, dwell_s=0.05)
    for _ in range(3):
        g.update(0.0, 0.01)
    assert not g.update(math.nan, 0.01)
    assert g.time_inside_s == 0.0
    with pytest.raises(InvalidInputError):
        g.update(0.0, -1.0)
    with pytest.raises(ConfigError):
        GraspDetector(capture_tol_m=0.02, release_tol_m=0.01)


# ------------------------------------------------------------------------------ gripper
def test_gripper_commands() -> None:
    assert gripper_open().opening_m == pytest.approx(0.12)
    assert gripper_open(0.05).opening_m == pytest.approx(0.05)
    c = gripper_close()
    assert c.opening_m == 0.0 and c.current_limit_A is not None and c.current_limit_A > 0
    assert gripper_pregrasp(0.06).opening_m == pytest.approx(0.12)
    assert gripper_pregrasp(0.04, clearance_m=0.01).opening_m == pytest.approx(0.06)
    for bad in (0.13, -0.01, math.nan):
        with pytest.raises(InvalidInputError):
            GripperCommand(bad)
    with pytest.raises(InvalidInputError):
        GripperCommand(0.05, current_limit_A=0.0)
    with pytest.raises(InvalidInputError):
        gripper_pregrasp(0.2)


def test_target_view_is_lag_free_for_smooth_motion_and_filters_the_wobble() -> None:
    from bridge.core.arm_control import TargetViewFilter

    dt, fc = 0.01, 1.0
    # a target moving steadily in Σ_B (0.26 m/s, the figure-eight's): the view is the true
    # position lead_s ahead at every step; a plain 1 Hz low-pass lags by v/(2π f_c) ≈ 41 mm
    f = TargetViewFilter(fc, lead_s=0.02)
    p0, v = np.array([0.25, 0.0, 0.45]), np.array([0.0, 0.26, 0.0])
    lpf = p0.copy()
    a = 1.0 - math.exp(-2.0 * math.pi * fc * dt)
    for k in range(300):
        p = p0 + v * k * dt
        out = f.update(p, v, dt)
        assert np.allclose(out, p + 0.02 * v, atol=1e-9)
        lpf = lpf + a * (p - lpf)
    assert float(np.linalg.norm(p - lpf)) == pytest.approx(0.26 / (2 * math.pi * fc), rel=0.05)
    # the part of the motion not in v_smooth (attitude wobble at 1.3 Hz) is low-passed:
    # |H| = 1/√(1 + (1.3/1)²) ≈ 0.61 at the recoil loop's frequency
    f = TargetViewFilter(fc)
    w, amp = 2 * math.pi * 1.3, 0.016  # 2° of pitch at 0.45 m
    outs = []
    for k in range(1000):
        out = f.update(p0 + np.array([amp * math.sin(w * k * dt), 0.0, 0.0]), np.zeros(3), dt)
        if k > 500:
            outs.append(out[0] - p0[0])
    assert max(np.abs(outs)) == pytest.approx(amp / math.sqrt(1 + 1.3**2), rel=0.05)
    with pytest.raises(ConfigError):
        TargetViewFilter(0.0)
    with pytest.raises(InvalidInputError):
        f.update(p0, np.zeros(3), 0.0)


def test_no_cartesian_cap_the_joint_rate_limits_bound_the_speed() -> None:
    # v_max = inf: a far reference asks for more than the servos give; the IK scales q̇ to their
    # limits (URDF: 60 % of the XM540/XM430 no-load speed), keeping the direction
    ctrl = ArmTaskController(ARM, gains=ArmTaskGains(kp_pos=1.5, kp_rot=1.5, v_max=math.inf))
    out = ctrl.update(Q_READY, [0.28, 0.3, 0.46], [0.0, 1.5, 0.0], np.eye(3), 0.01)
    assert np.max(np.abs(out.dq_d) / ARM.dq_max) == pytest.approx(1.0, abs=1e-9)
    v_e = (ARM.jacobian(Q_READY) @ out.dq_d)[:3]
    assert float(np.linalg.norm(v_e)) > 0.25  # faster than the former 0.25 m/s cap
    assert float(v_e @ out.V_d[:3]) > 0.95 * np.linalg.norm(v_e) * np.linalg.norm(out.V_d[:3])
    with pytest.raises(ConfigError):
        ArmTaskGains(kp_pos=math.inf)


def test_standoff_rate_feedforward_removes_the_ramp_lag() -> None:
    """A standoff shrinking at ḋ: with ḋ fed forward the end effector is on p_ref when the ramp
    ends; without it trails by |ḋ|/K_p (the P law's ramp lag) — the closed form, both ways."""
    ctrl = ArmTaskController(ARM)
    dt, rate, d0 = 0.005, 0.04, 0.08
    p_t = np.array([0.27, 0.04, 0.47])
    lags = {}
    for ff in (True, False):
        out = ctrl.update(Q_READY, p_t, np.zeros(3), np.eye(3), dt, standoff_m=d0)
        q = Q_READY.copy()
        for _ in range(600):  # settle on the standoff point
            out = ctrl.update(q, p_t, np.zeros(3), np.eye(3), dt, standoff_m=d0)
            q = q + out.dq_d * dt
        t = 0.0
        while True:
            d = max(0.0, d0 - rate * t)
            out = ctrl.update(
                q,
                p_t,
                np.zeros(3),
                np.eye(3),
                dt,
                standoff_m=d,
                standoff_rate_mps=(-rate if d > 0.0 and ff else 0.0),
            )
            q = q + out.dq_d * dt
            t += dt
            if d == 0.0:
                break
        lags[ff] = float(np.linalg.norm(out.e_p_B))
    assert lags[False] == pytest.approx(rate / ctrl.gains.kp_pos, rel=0.15)
    assert lags[True] < 0.1 * lags[False]
    with pytest.raises(InvalidInputError):
        ctrl.update(Q_READY, p_t, np.zeros(3), np.eye(3), dt, standoff_rate_mps=math.nan)
