"""Tuned rate/attitude gains for the SITL vehicle, from its identified plant, beside the margins
of the FC's current defaults on the same model.

    python bench/tune_sitl.py [--seconds 20]

Identification: bench/sysid_fdm.py (JSBSim vehicle through the mixer). Rule:
bridge.core.tuning.default_specs (PM >= 45°, GM >= 6 dB, see bridge/core/tuning.py).
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import sys

from bridge.core.params import HexParams
from bridge.core.tuning import (
    AXES,
    PX4_NAMES,
    AxisTune,
    PidGains,
    default_specs,
    design_axis,
    evaluate_axis,
)
from sim.fc.params import param_table

_here = pathlib.Path(__file__).parent
_spec = importlib.util.spec_from_file_location("sysid_fdm", _here / "sysid_fdm.py")
assert _spec is not None and _spec.loader is not None
sysid_fdm = importlib.util.module_from_spec(_spec)
sys.modules["sysid_fdm"] = sysid_fdm
_spec.loader.exec_module(sysid_fdm)

# The FC's defaults (sim/fc/params.py), per axis: (P, I, D, attitude P)
_D = {d.name: d.default for d in param_table(HexParams())}
DEFAULTS = {a: tuple(_D[n] for n in PX4_NAMES[a]) for a in AXES}


def _row(label: str, a: AxisTune) -> str:
    r, pd, at = a.rate, a.rate_pd, a.attitude
    return (
        f"  {label:8s} P {a.gains.P:7.4f} I {a.gains.I:7.3f} D {a.gains.D:7.5f} att {a.attitude_p:5.2f}"
        f" | rate PID wc {r.crossover_rad_s:6.1f} PM {r.phase_margin_deg:5.1f} GM {r.gain_margin_db:5.1f}"
        f" bw {r.bandwidth_rad_s:5.1f} | PD PM {pd.phase_margin_deg:5.1f} GM {pd.gain_margin_db:5.1f}"
        f" | att wc {at.crossover_rad_s:5.1f} PM {at.phase_margin_deg:5.1f} GM {at.gain_margin_db:5.1f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    a = ap.parse_args()
    params = HexParams()
    for pose in sysid_fdm.POSES:
        models, truth, _ = sysid_fdm.identify_pose(params, pose, a.seconds)
        print(f"== {pose}")
        specs = default_specs(sample_period_s=1.0 / sysid_fdm.FC_RATE_HZ)
        for i, ax in enumerate(AXES):
            m = models[ax]
            J = m.inertia_kgm2(float(truth.torque_full_scale_Nm[i]))
            print(
                f" {ax}: J {J:.4f} kg m², tau_m {m.tau_m_s * 1e3:.1f} ms, d {m.delay_s * 1e3:.2f} ms,"
                f" b {m.b:.2f}, vaf {m.vaf:.3f}"
            )
            print(_row("tuned", design_axis(m, specs[ax], ax)))
            kp, ki, kd, ka = DEFAULTS[ax]
            print(_row("default", evaluate_axis(m, PidGains(kp, ki, kd), ka, specs[ax], ax)))


if __name__ == "__main__":
    main()
