"""The cascade on the reference dynamics: eqs. (2)–(5) integrated at 1 kHz, inner loop (22)–(25) at
250 Hz, outer loop (16)–(21) at 100 Hz. Convergence, feed-forward, CoM compensation."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from bridge.app.config import ControlConfig
from bridge.app.control_stack import position_control_params
from bridge.core import attitude_control as ac
from bridge.core import dynamics as dyn
from bridge.core import position_control as pc
from bridge.core.frames import E3, euler_zyx, rot_zyx, wrap_pi

#: the outer loop as the service flies it: [control]'s defaults
PARAMS = position_control_params(ControlConfig())

M = 4.5  # hex 3 kg + arm 1.5 kg (Tables I–II)
I_B = np.diag([0.15, 0.15, 0.27])
DT = 1e-3
INNER_EVERY = 4  # 250 Hz
OUTER_EVERY = 10  # 100 Hz

Vec = np.ndarray


def _fly(
    T: float,
    s0: dyn.RigidBodyState,
    p_d: Callable[[float], Vec],
    v_t: Callable[[float], Vec] = lambda t: np.zeros(3),
    psi_d: float = 0.0,
    r_oc: Callable[[float], Vec] = lambda t: np.zeros(3),
    outer: pc.PositionController | None = None,
    inner: ac.GeometricAttitudeController | ac.Px4AttitudeController | None = None,
) -> dict[str, np.ndarray]:
    outer = outer or pc.PositionController(PARAMS)
    inner = inner or ac.GeometricAttitudeController()
    s = s0
    n = round(T / DT)
    F = M * 9.80665
    Mb = np.zeros(3)
    R_d = np.eye(3)
    F_d = F
    w_dot = np.zeros(3)
    t_log, p_log, e_log, tilt_log, yaw_log = [], [], [], [], []
    for k in range(n):
        t = k * DT
        r = r_oc(t)
        if k % OUTER_EVERY == 0:
            out = outer.update(
                pc.PositionControlInput(
                    p_b_I=s.p_I,
                    v_b_I=s.v_I,
                    R_IB=s.R_IB,
                    omega_B=s.omega_B,
                    p_bd_I=p_d(t),
                    psi_d=psi_d,
                    m=M,
                    r_oc_B=r,
                    v_t_I=v_t(t),
                    omega_dot_B=w_dot,
                ),
                OUTER_EVERY * DT,
            )
            R_d, F_d = out.R_d, out.F_d
            e = p_d(t) - s.p_I
            t_log.append(t)
            p_log.append(s.p_I.copy())
            e_log.append(e)
            tilt_log.append(math.acos(min(1.0, float(s.R_IB[2, 2]))))
            yaw_log.append(euler_zyx(s.R_IB)[2])
        if k % INNER_EVERY == 0:
            Mb = inner.update(s.R_IB, R_d, s.omega_B, INNER_EVERY * DT, r, F_d)
            F = F_d
        w_prev = s.omega_B
        s = dyn.step(s, F, Mb, r, M, I_B, DT)
        w_dot = (s.omega_B - w_prev) / DT  # what a gyro-derivative estimate would give
    return {
        "t": np.array(t_log),
        "p": np.array(p_log),
        "e": np.array(e_log),
        "tilt": np.array(tilt_log),
        "yaw": np.array(yaw_log),
        "state": s,  # type: ignore[dict-item]
    }


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(x * x, axis=1))))


@pytest.mark.parametrize("profile", ["px4-com", "px4"])
def test_converges_from_position_and_yaw_offsets(profile):
    s0 = dyn.RigidBodyState.at_rest(np.array([1.0, -0.8, 0.6]), rot_zyx(0.0, 0.0, 1.2))
    inner = ac.GeometricAttitudeController() if profile == "px4-com" else ac.Px4AttitudeController()
    log = _fly(8.0, s0, lambda t: np.zeros(3), psi_d=-0.3, inner=inner)
    assert np.linalg.norm(log["e"][-1]) < 0.03
    yaw_err = np.abs([wrap_pi(y + 0.3) for y in log["yaw"]])
    if profile == "px4-com":
        assert yaw_err[-1] < 0.01
    else:
        # Stock yaw gains on this airframe's small yaw authority (max_torque_B()[2] ≈ 1.24 N·m per
        # unit, I_zz 0.27 kg m²): rate-loop pole ≈ 0.9 rad/s under a 2.8 1/s attitude P — a
        # lightly damped ≈ 0.15 Hz yaw oscillation that decays. Pin that it decays.
        t = log["t"]
        assert yaw_err[(t > 6.0)].max() < 0.5 * yaw_err[(t > 1.0) & (t < 3.0)].max()
    assert log["tilt"].max() < math.radians(35.0) + 0.05  # tilt limit respected (plus transient)
    s = log["state"]
    assert np.linalg.norm(s.v_I) < 0.05 and np.linalg.norm(s.omega_B[:2]) < 0.05


def test_target_velocity_feedforward_reduces_tracking_error():
    """A target driving a 1 m circle at 0.5 m/s, vehicle 0.6 m above it (eq. (16) with v_t)."""
    w = 0.5

    def p_t(t):
        return np.array([math.cos(w * t), math.sin(w * t), -0.6])

    def v_t(t):
        return np.array([-w * math.sin(w * t), w * math.cos(w * t), 0.0])

    s0 = dyn.RigidBodyState.at_rest(p_t(0.0))
    ff = _fly(12.0, s0, p_t, v_t)
    nf = _fly(
        12.0, s0, p_t, v_t, outer=pc.PositionController(replace(PARAMS, velocity_feedforward=False))
    )
    late = ff["t"] > 6.0
    e_ff, e_nf = _rms(ff["e"][late]), _rms(nf["e"][late])
    assert e_ff < 0.5 * e_nf, (e_ff, e_nf)  # measured: 0.14 m vs 0.36 m RMS
    assert e_ff < 0.2


def _swinging_arm(t: float) -> np.ndarray:
    """CoM offset of a 1.5 kg point mass on a 0.30 m pendulum below the arm mount, swinging ±0.8 rad
    at 0.4 Hz about the body y axis (fore-aft) — an arm reaching forward and back."""
    phi = 0.8 * math.sin(2 * math.pi * 0.4 * t)
    mount = np.array([0.0, 0.0, 0.12])
    r_mass = mount + 0.30 * np.array([math.sin(phi), 0.2 * math.sin(phi), math.cos(phi)])
    return (1.5 / M) * r_mass


def test_com_compensation_reduces_error_with_a_swinging_arm():
    s0 = dyn.RigidBodyState.at_rest(np.zeros(3))
    on = _fly(10.0, s0, lambda t: np.zeros(3), r_oc=_swinging_arm)
    off = _fly(
        10.0,
        s0,
        lambda t: np.zeros(3),
        r_oc=_swinging_arm,
        outer=pc.PositionController(replace(PARAMS, compensation=False)),
        inner=ac.GeometricAttitudeController(ac.GeometricAttitudeParams(compensation=False)),
    )
    late = on["t"] > 2.0
    e_on, e_off = _rms(on["e"][late]), _rms(off["e"][late])
    tilt_on, tilt_off = on["tilt"][late].max(), off["tilt"][late].max()
    assert e_on < 0.2 * e_off, (e_on, e_off)
    assert tilt_on < 0.3 * tilt_off, (tilt_on, tilt_off)
    assert e_on < 0.02


def test_static_offset_at_rest_stays_exactly_level_with_delta_m():
    """Closed form: ΔM = r_OC × F_d e₃ cancels eq. (5)'s r_OC × F e₃, so nothing moves."""
    r = np.array([0.06, -0.04, 0.12])
    s0 = dyn.RigidBodyState.at_rest(np.zeros(3))
    log = _fly(2.0, s0, lambda t: np.zeros(3), r_oc=lambda t: r)
    assert log["tilt"].max() < 1e-9
    assert np.abs(log["e"]).max() < 1e-9
    # uncompensated PD: the static torque tilts the vehicle by ≈ |r × F e₃| / (K_p,ω K_R)
    off = _fly(
        2.0,
        s0,
        lambda t: np.zeros(3),
        r_oc=lambda t: r,
        inner=ac.GeometricAttitudeController(ac.GeometricAttitudeParams(compensation=False)),
    )
    assert off["tilt"].max() > 0.05


def test_stock_px4_rate_integrator_absorbs_a_static_com_torque():
    r = np.array([0.05, 0.0, 0.12])
    s0 = dyn.RigidBodyState.at_rest(np.zeros(3))
    inner = ac.Px4AttitudeController()
    log = _fly(10.0, s0, lambda t: np.zeros(3), r_oc=lambda t: r, inner=inner)
    assert log["tilt"][:100].max() > 0.02  # it does tilt at first ...
    assert log["tilt"][-1] < 0.005  # ... and the integrator removes it
    assert np.linalg.norm(log["e"][-1]) < 0.03
    # the integrator ends up holding the static torque (normalised), opposite to eq. (5)'s term
    static = np.cross(r, M * 9.80665 * E3) / ac.max_torque_B()
    assert inner.integrator[1] == pytest.approx(-static[1], rel=0.05)


def test_unfiltered_omega_dot_in_delta_f_oscillates_filtered_does_not():
    """Why ``omega_dot_cutoff_hz`` exists: with the arm's CoM 0.14 m below O the ω̇ × r_OC term
    closes an acceleration loop of gain ≈ ω_att² r_z / g > 1; sampled raw at 100 Hz it rings."""
    s0 = dyn.RigidBodyState.at_rest(np.zeros(3))
    raw = _fly(
        5.0,
        s0,
        lambda t: np.zeros(3),
        r_oc=_swinging_arm,
        outer=pc.PositionController(replace(PARAMS, omega_dot_cutoff_hz=0.0)),
    )
    filt = _fly(5.0, s0, lambda t: np.zeros(3), r_oc=_swinging_arm)
    late = raw["t"] > 2.0
    assert _rms(raw["e"][late]) > 20 * _rms(filt["e"][late])
