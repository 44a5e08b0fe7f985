"""Identification against the SITL physics: the JSBSim vehicle, driven through the project's
mixer with a PRBS torque excitation around hover (bench/sysid_fdm.py), must give back the FDM's
own inertia about the CoM and its rotor lag within 10 %, with the arm stowed and reaching."""

from __future__ import annotations

import importlib.util
import pathlib
import sys

import numpy as np
import pytest

from bridge.core.params import HexParams

_spec = importlib.util.spec_from_file_location(
    "sysid_fdm", pathlib.Path(__file__).parents[1] / "bench" / "sysid_fdm.py"
)
assert _spec is not None and _spec.loader is not None
sysid_fdm = importlib.util.module_from_spec(_spec)
sys.modules["sysid_fdm"] = sysid_fdm  # dataclasses look their module up there
_spec.loader.exec_module(sysid_fdm)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("pose", "symmetric_lag"), [("stowed", False), ("reaching", False), ("reaching", True)]
)
def test_identification_recovers_the_fdm_inertia_and_motor_lag(
    pose: str, symmetric_lag: bool
) -> None:
    """The SITL vehicle spins up with τ_up = 30 ms and down with τ_down = 45 ms: its torque lag
    is not first order, so the fitted τ_m must lie within [τ_up, τ_down] (± 10 %); with one
    symmetric lag the truth is exact and τ_m must match it within 10 %."""
    params = HexParams(motor_tau_down_s=0.03) if symmetric_lag else HexParams()
    models, truth, jsb = sysid_fdm.identify_pose(params, pose, seconds=15.0)
    # The truth formula is the FDM's mass model: JSBSim's own tensor agrees.
    J = truth.inertia_C_B
    assert jsb["ixx"] == pytest.approx(J[0, 0], rel=1e-3)
    assert jsb["izz"] == pytest.approx(J[2, 2], rel=1e-3)
    assert abs(jsb["ixz"]) == pytest.approx(abs(J[0, 2]), rel=1e-2, abs=1e-5)
    for i, axis in enumerate(sysid_fdm.AXES):
        m = models[axis]
        J_id = m.inertia_kgm2(float(truth.torque_full_scale_Nm[i]))
        assert J_id == pytest.approx(truth.effective_inertia(i), rel=0.10), axis
        if symmetric_lag:
            assert m.tau_m_s == pytest.approx(truth.tau_m_s, rel=0.10), axis
        else:
            assert 0.9 * params.motor_tau_up_s <= m.tau_m_s <= 1.1 * params.motor_tau_down_s
            if axis != "yaw":  # roll/pitch: the first-order equivalent (τ_up + τ_down)/2
                assert m.tau_m_s == pytest.approx(truth.tau_m_s, rel=0.10), axis
        assert 0.0 <= m.delay_s < 0.004, axis
        assert m.vaf > 0.9, axis
    assert np.all(truth.torque_full_scale_Nm > 0)
