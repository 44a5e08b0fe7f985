"""Rate-loop identification against the SITL physics: the JSBSim vehicle driven directly.

    python bench/sysid_fdm.py [--seconds 20] [--symmetric-lag]

Hover at 5 m, arm held in a pose, a weak stabiliser (the FC's current default inner loop, stock
PX4 rate PID, plus a thrust loop on height) and a PRBS torque excitation on one axis at a time,
added to the stabiliser's normalised torque before the project's mixer (``sim.fc.mixer``, the FC's
own allocation). Recorded at the FC rate: the normalised torque into the mixer and the gyro rate
(truth + white noise). :func:`bridge.core.sysid.identify_rate_axis` then fits the plant, and the
result is compared with what the FDM integrates:

* inertia about the system CoM from the FDM's own mass model (hex inertia about O, arm links as
  point masses, parallel-axis terms about the CoM; the link's own rotational inertia is left out
  by the FDM, so the truth leaves it out too), as the free-body effective value 1/(J⁻¹)_ii that a
  one-axis excitation above the other loops' bandwidth sees;
* the motor lag: the FDM spins up with τ_up and down with τ_down; a torque command raises half
  the rotors and lowers the other half, so its step response is ½(1 − e^{−t/τ_up}) +
  ½(1 − e^{−t/τ_down}), whose first-order equivalent (same mean delay) is (τ_up + τ_down)/2.

Only imports ``sim`` (FDM, mixer); nothing in the FC is used or changed.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from bridge.core.arm_model import Q_READY, Q_STOW, ArmModel
from bridge.core.attitude_control import Px4AttitudeController, Px4AttitudeParams, max_torque_B
from bridge.core.frames import quat_to_rot
from bridge.core.params import HexParams
from bridge.core.sysid import RateAxisModel, identify_rate_axis, prbs
from bridge.types import F64
from sim.fc.mixer import HexMixer
from sim.fdm import HexFDM

AXES = ("roll", "pitch", "yaw")
POSES: dict[str, F64] = {"stowed": Q_STOW, "reaching": Q_READY}
# Normalised-torque excitation per axis: ≈ 0.6 N·m roll/pitch, 0.12 N·m yaw (the yaw authority
# is 1.24 N·m): small enough that no rotor reaches zero thrust, also with the reaching pose's
# pitch trim (at 0.2 the yaw excitation clipped rotors there and the fit lost 15 %).
AMPLITUDE = {"roll": 0.03, "pitch": 0.03, "yaw": 0.1}
FC_RATE_HZ = 250.0  # the SITL FC's loop rate (sim.scenario.WorldConfig.fc_rate_hz)
GYRO_NOISE_RAD_S = 0.004  # white, per sample: BMI055 0.014 °/s/√Hz at 250 Hz


@dataclass(frozen=True)
class Truth:
    inertia_C_B: F64  # [kg m²] about the system CoM, Σ_B, as the FDM integrates it
    torque_full_scale_Nm: F64  # (3,) one unit of normalised torque
    tau_m_s: float  # first-order equivalent of the asymmetric rotor lag
    mass_kg: float
    r_oc_B: F64

    def effective_inertia(self, i: int) -> float:
        """1/(J⁻¹)_ii: what one axis sees when the others are free."""
        return float(1.0 / np.linalg.inv(self.inertia_C_B)[i, i])


def fdm_truth(params: HexParams, arm: ArmModel, q: F64) -> Truth:
    """The FDM's mass model (see the module docstring) for the arm at ``q``."""
    links = arm.link_masses_and_positions(q)
    m = np.array([mi for mi, _ in links])
    p = np.array([pi for _, pi in links])
    m_tot = params.mass_kg + float(m.sum())
    c = (m @ p) / m_tot
    eye = np.eye(3)
    J = params.inertia_matrix() + params.mass_kg * (float(c @ c) * eye - np.outer(c, c))
    for mi, pi in zip(m, p, strict=True):
        r = pi - c
        J += mi * (float(r @ r) * eye - np.outer(r, r))
    return Truth(
        inertia_C_B=J,
        torque_full_scale_Nm=max_torque_B(params),
        tau_m_s=0.5 * (params.motor_tau_up_s + params.motor_tau_down_s),
        mass_kg=m_tot,
        r_oc_B=c,
    )


def excite(
    params: HexParams,
    arm: ArmModel,
    q: F64,
    axis: str,
    seconds: float = 20.0,
    seed: int = 0,
) -> tuple[F64, F64, float, HexFDM]:
    """Hover, excite ``axis``; (normalised torque into the mixer (N, 3), the axis's gyro rate
    (N,), dt, the FDM)."""
    i_ax = AXES.index(axis)
    fdm = HexFDM(params=params, dt=0.001, seed=seed, p0_I=(0.0, 0.0, -5.0), arm=arm)
    fdm.set_arm(q, np.zeros(7), np.zeros(7))
    mixer = HexMixer(params)
    m_fs = max_torque_B(params)
    # A soft stabiliser (the SITL FC's gains before its tune): it only keeps the vehicle level
    # while the excitation runs; the fit does not depend on it.
    inner = Px4AttitudeController(
        Px4AttitudeParams(
            att_p=(4.0, 4.0, 2.8),
            rate_p=(0.2, 0.2, 1.0),
            rate_i=(0.2, 0.2, 0.5),
            rate_d=(0.003, 0.003, 0.0),
            torque_scale_B=(float(m_fs[0]), float(m_fs[1]), float(m_fs[2])),
        )
    )
    g = fdm.gravity_mps2
    mass = fdm.mass_kg
    s = fdm.state()
    r_oc = s.r_oc_B
    # Hover trim: thrust = weight, torque cancels the CoM offset's moment r_OC × (F e₃) (eq. 25).
    F0 = mass * g
    t_hover = mixer.allocation(np.array([r_oc[1] * F0, -r_oc[0] * F0, 0.0]), F0)
    fdm.prime_motors(mixer.mix(np.array([r_oc[1] * F0, -r_oc[0] * F0, 0.0]), F0))
    del t_hover
    every = round(1.0 / (FC_RATE_HZ * fdm.dt))
    dt_fc = every * fdm.dt
    n_warm = round(2.0 / dt_fc)
    n_rec = round(seconds / dt_fc)
    exc = prbs(9, n_rec, hold=2, amplitude=AMPLITUDE[axis], seed=1 + seed)
    rng = np.random.default_rng(seed + 7)
    R_d = np.eye(3)
    z0 = s.p_I[2]
    us, ws = np.empty((n_rec, 3)), np.empty(n_rec)
    for k in range(n_warm + n_rec):
        s = fdm.state()
        R = quat_to_rot(s.q_IB)
        gyro = s.omega_B + GYRO_NOISE_RAD_S * rng.standard_normal(3)
        # Height: PD on z (NED, down positive), thrust along −z_B scaled for tilt.
        F = mass * (g + 3.0 * (s.p_I[2] - z0) + 2.5 * s.v_I[2]) / max(R[2, 2], 0.5)
        M_pid = inner.update(R, R_d, gyro, dt_fc, r_oc, F)
        u = M_pid / m_fs
        u[0] += r_oc[1] * F / m_fs[0]  # trim feed-forward (the integrator keeps the rest)
        u[1] += -r_oc[0] * F / m_fs[1]
        if k >= n_warm:
            u[i_ax] += exc[k - n_warm]
            us[k - n_warm] = u
            ws[k - n_warm] = gyro[i_ax]
        motors = mixer.mix(u * m_fs, F)
        for _ in range(every):
            fdm.step(motors)
    return us, ws, dt_fc, fdm


def identify_pose(
    params: HexParams, pose: str, seconds: float = 20.0
) -> tuple[dict[str, RateAxisModel], Truth, dict[str, float]]:
    """Identify all three axes with the arm in ``pose``; (models, truth, JSBSim's own Ixx…)."""
    arm = ArmModel.load(hex_params=params)
    q = POSES[pose]
    truth = fdm_truth(params, arm, q)
    models: dict[str, RateAxisModel] = {}
    jsb: dict[str, float] = {}
    for a in AXES:
        u, w, dt, fdm = excite(params, arm, q, a, seconds)
        # One input per axis: the other loops' commands stay small (< 0.01 here) and, as extra
        # inputs (``u_other``), are too weakly excited to be fitted reliably.
        models[a] = identify_rate_axis(u[:, AXES.index(a)], w, dt)
        slug_ft2 = 14.59390294 * 0.3048**2
        jsb = {
            k: float(fdm._fdm[f"inertia/{k}-slugs_ft2"]) * slug_ft2  # independent witness
            for k in ("ixx", "iyy", "izz", "ixz")
        }
        fdm.close()
    return models, truth, jsb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--symmetric-lag", action="store_true", help="τ_up = τ_down = 0.03 s")
    a = ap.parse_args()
    params = HexParams(motor_tau_down_s=0.03) if a.symmetric_lag else HexParams()
    for pose in POSES:
        models, truth, jsb = identify_pose(params, pose, a.seconds)
        print(f"\n== {pose}: m = {truth.mass_kg:.3f} kg, r_OC = {np.round(truth.r_oc_B, 4)} m")
        print(f"   JSBSim's own inertia [kg m²]: {jsb}")
        print(f"   truth J_C diag {np.round(np.diag(truth.inertia_C_B), 4)}, tau_m {truth.tau_m_s}")
        for i, ax in enumerate(AXES):
            m = models[ax]
            J = m.inertia_kgm2(float(truth.torque_full_scale_Nm[i]))
            Jt = truth.effective_inertia(i)
            print(
                f"   {ax:5s} J {J:.4f} vs {Jt:.4f} ({100 * (J / Jt - 1):+.1f} %; J_ii "
                f"{truth.inertia_C_B[i, i]:.4f})  tau_m {m.tau_m_s * 1e3:.1f} ms vs "
                f"{truth.tau_m_s * 1e3:.1f} ({100 * (m.tau_m_s / truth.tau_m_s - 1):+.1f} %)  "
                f"d {m.delay_s * 1e3:.2f} ms  vaf {m.vaf:.3f}"
            )


if __name__ == "__main__":
    main()
