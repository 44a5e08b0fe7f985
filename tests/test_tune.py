"""``aerograsp tune``: the SITL FC's autotune flight, identification against the world's truth,
QGroundControl ``.params`` files, and ``--apply`` over real UDP."""

from __future__ import annotations

import asyncio
import importlib.util
import json
import math
import pathlib
import re
import struct
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from bridge.app import sim_demo
from bridge.app.tune import (
    GAIN_NAMES,
    AutotuneRecord,
    apply_params,
    design,
    identify,
    load_record,
    main,
    read_qgc_params,
    sitl_record,
    write_qgc_params,
)
from bridge.core.params import HexParams
from bridge.errors import ConfigError, IdentificationError
from drivers.vehicle.atune import AtuneSample, atune_message, parse_atune
from sim.fc.autotune import AutotuneState
from sim.fc.fc import FlightController
from sim.fc.params import GAIN_SETS, PX4_DEFAULT_GAINS, TUNED_GAINS
from sim.scenario import FC_GAIN_SETS

_spec = importlib.util.spec_from_file_location(
    "sysid_fdm", pathlib.Path(__file__).parents[1] / "bench" / "sysid_fdm.py"
)
assert _spec is not None and _spec.loader is not None
sysid_fdm = importlib.util.module_from_spec(_spec)
sys.modules["sysid_fdm"] = sysid_fdm
_spec.loader.exec_module(sysid_fdm)


# --------------------------------------------------------------------------- the wire format


def test_atune_sample_survives_the_wire() -> None:
    s = AtuneSample(123456789, 65535, (0.01, -0.02, 0.1), (0.5, -0.25, 1e-3), 2, 0.1, 6)
    mav = M.MAVLink(None, 1, 1)
    buf = atune_message(s).pack(mav)
    (msg,) = M.MAVLink(None, 255, 190).parse_buffer(buf)
    back = parse_atune(msg)
    assert back is not None
    assert (back.t_us, back.seq, back.axis, back.state) == (s.t_us, s.seq, s.axis, s.state)
    np.testing.assert_allclose(back.u, s.u, rtol=1e-6)
    np.testing.assert_allclose(back.gyro_B, s.gyro_B, rtol=1e-6)
    other = M.MAVLink_debug_float_array_message(1, b"OTHER", 0, [0.0] * 58)
    assert parse_atune(other) is None


def test_gain_set_names_agree_between_sim_and_bridge() -> None:
    assert set(GAIN_SETS) == set(FC_GAIN_SETS) == set(sim_demo.FC_GAIN_SETS)
    assert set(PX4_DEFAULT_GAINS) == set(TUNED_GAINS) == set(GAIN_NAMES)


# --------------------------------------------------------------------------- the flight


@pytest.fixture(scope="module")
def stowed_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return sitl_record(tmp_path_factory.mktemp("tune"), "px4", "stowed", seed=0)


@pytest.mark.slow
def test_sitl_autotune_recovers_the_worlds_inertia_and_motor_lag(stowed_flight: Path) -> None:
    """The FC excites each axis while holding position; the fit on what it streamed gives the
    FDM's inertia about the system CoM and its rotor lag (τ_up 30 ms, τ_down 45 ms: the roll and
    pitch torque lag's first-order equivalent is their mean) within 10 %."""
    rec = load_record(stowed_flight)
    assert rec.header["source"] == "sitl" and rec.header["pose"] == "stowed"
    models = identify(rec)
    hp = HexParams()
    arm = sysid_fdm.ArmModel.load(hex_params=hp)
    truth = sysid_fdm.fdm_truth(hp, arm, np.asarray(rec.header["q_arm"]))
    m_fs = rec.header["torque_full_scale_Nm"]
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        m = models[axis]
        j_id = m.inertia_kgm2(m_fs[i])
        assert j_id == pytest.approx(truth.effective_inertia(i), rel=0.10), axis
        if axis == "yaw":
            assert 0.9 * hp.motor_tau_up_s <= m.tau_m_s <= 1.1 * hp.motor_tau_down_s
        else:
            assert m.tau_m_s == pytest.approx(truth.tau_m_s, rel=0.10), axis
        assert m.vaf > 0.85 and "tau_m" not in m.at_bound, axis  # (a delay of 0 is true here)
    # the excitation windows are what the FC's parameters say: 15 s at 250 Hz per axis
    assert np.sum(rec.axis == 0) == 3750
    assert "Autotune: complete" in rec.header["statustexts"]


@pytest.mark.slow
def test_sitl_tune_gives_the_fc_defaults_and_meets_the_margins(stowed_flight: Path) -> None:
    """Flying its own defaults (sim/fc/params.py TUNED_GAINS, tuned on a flight with the
    previous, softer gains), the SITL vehicle's tune gives them back within 5 % (the stiffer loop
    takes a larger share of the excitation: J comes out 3–4 % higher), and the defaults meet
    the rule's margins on this flight's model, for both profiles."""
    rec = load_record(stowed_flight)
    res = design(rec, identify(rec))
    got = res.tuned.px4_params()
    for name, v in TUNED_GAINS.items():
        assert got[name] == pytest.approx(v, rel=0.05, abs=1e-9), name
    for a, t in [*res.tuned.axes.items(), *res.current.items()]:
        assert t.rate.phase_margin_deg >= 45.0 and t.rate.gain_margin_db >= 6.0, a
        assert t.rate_pd.phase_margin_deg >= 45.0 and t.rate_pd.gain_margin_db >= 6.0, a
        assert t.attitude.phase_margin_deg >= 45.0 and t.attitude.gain_margin_db >= 6.0, a
    # the gains at flight time were read from the FC over MAVLink
    p_flown = res.current["roll"].gains.P
    assert p_flown == pytest.approx(TUNED_GAINS["MC_ROLLRATE_P"], rel=1e-6)


def test_lost_samples_are_refused() -> None:
    n = 400
    recs = [
        {"kind": "sysid", "t_us": 4000 * k, "seq": k, "u": [0.01 * (-1) ** k, 0, 0],
         "gyro": [0.0, 0, 0], "axis": 0}
        for k in range(n) if k != 200
    ]  # fmt: skip
    rec = AutotuneRecord.from_records({}, recs)
    with pytest.raises(IdentificationError, match="gap"):
        identify(rec)
    with pytest.raises(IdentificationError, match="no autotune samples"):
        AutotuneRecord.from_records({}, [{"kind": "tick"}])


def test_autotune_is_refused_on_the_ground_and_when_disabled() -> None:
    fc = FlightController(mav_port=0, peer=None)
    try:
        texts: list[str] = []
        fc.autotune.statustext = texts.append
        cmd = fc.autotune.commands[M.MAV_CMD_DO_AUTOTUNE_ENABLE]
        assert cmd([1.0, 0.0] + [0.0] * 5) == M.MAV_RESULT_TEMPORARILY_REJECTED
        assert fc.autotune.state == AutotuneState.IDLE and "not flying" in texts[-1]
        fc.set_param("MC_AT_EN", 0)
        assert cmd([1.0, 0.0] + [0.0] * 5) == M.MAV_RESULT_DENIED
    finally:
        fc.close()


# --------------------------------------------------------------------------- .params files

_QGC_LINE = re.compile(r"^\d+\t\d+\t[A-Z0-9_]{1,16}\t-?[0-9.]+(e[-+]?\d+)?\t\d+$")


def test_params_file_round_trips_in_qgc_columns(tmp_path: Path) -> None:
    gains = {**TUNED_GAINS, "MC_ROLLRATE_D": 0.0193, "MC_YAWRATE_D": 0.0}
    p = write_qgc_params(tmp_path / "t.params", gains, comment="a tune\nsecond line")
    lines = p.read_text().splitlines()
    body = [ln for ln in lines if not ln.startswith("#")]
    assert "# Vehicle-Id Component-Id Name Value Type" in lines
    assert len(body) == len(gains)
    for ln in body:
        assert _QGC_LINE.match(ln), ln
        assert ln.split("\t")[4] == "9"  # MAV_PARAM_TYPE_REAL32
    back = read_qgc_params(p)
    assert set(back) == set(gains)
    for k, v in gains.items():  # float32 on the vehicle: equal after one round of float32
        assert struct.pack("<f", back[k]) == struct.pack("<f", v), k
    (tmp_path / "bad.params").write_text("1 1 MC_ROLL_P 4.0 9\n")  # spaces, not tabs
    with pytest.raises(ConfigError, match="5 tab-separated"):
        read_qgc_params(tmp_path / "bad.params")


# --------------------------------------------------------------------------- --apply


class _FcThread:
    """The SITL FC on the ground, polled on its own thread (wall clock) over loopback UDP."""

    def __init__(self) -> None:
        self.fc = FlightController(mav_port=0, peer=None)
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self.stop.is_set():
            self.fc.poll_io(time.monotonic() - t0)
            time.sleep(0.002)

    def close(self) -> None:
        self.stop.set()
        self.th.join(timeout=5)
        self.fc.close()


@pytest.fixture
def fc_thread() -> Any:
    f = _FcThread()
    yield f
    f.close()


def test_apply_sets_and_verifies_parameters_over_udp(fc_thread: _FcThread, tmp_path: Path) -> None:
    fc = fc_thread.fc
    url = f"udpout:127.0.0.1:{fc.port}"
    new = {"MC_ROLLRATE_P": 0.31, "MC_PITCH_P": 5.5, "MC_YAWRATE_I": 0.25}
    # a refused confirmation changes nothing, and saw the old values
    prompts: list[str] = []
    asyncio.run(apply_params(url, new, confirm=lambda p: prompts.append(p) is not None))
    assert fc.p("MC_ROLLRATE_P") == pytest.approx(TUNED_GAINS["MC_ROLLRATE_P"], rel=1e-6)
    assert "MC_ROLLRATE_P" in prompts[0] and "0.535" in prompts[0]
    # through the command line, without asking
    f = write_qgc_params(tmp_path / "g.params", new)
    assert main(["--params", str(f), "--apply", "--url", url, "--yes"]) == 0
    for k, v in new.items():
        assert fc.p(k) == pytest.approx(v, rel=1e-6), k
    assert fc.inner.params.rate_p[0] == pytest.approx(0.31, rel=1e-6)  # the loop uses it


def test_tune_from_log_writes_the_params_file(tmp_path: Path) -> None:
    """--from-log on a synthetic record of a known plant (driven open loop by a PRBS)."""
    from bridge.core.sysid import prbs

    T, b, tau = 0.004, 100.0, 0.035
    n = 3000
    recs = []
    k = 0
    for axis, bb in enumerate((b, b, 5.0)):
        u = prbs(9, n, hold=2, amplitude=0.03 if axis < 2 else 0.1, seed=1 + axis)
        x = w = 0.0
        for j in range(n):
            uu = [0.0, 0.0, 0.0]
            uu[axis] = float(u[j])
            recs.append({"kind": "sysid", "t_us": 4000 * k, "seq": k % 65536, "u": uu,
                         "gyro": [w if i == axis else 0.0 for i in range(3)], "axis": axis})  # fmt: skip
            for _ in range(20):  # fine Euler steps of the lag and the integrator
                x += (T / 20) * (u[j] - x) / tau
                w += (T / 20) * bb * x
            k += 1
    log = tmp_path / "autotune.jsonl"
    log.write_text(
        "\n".join(json.dumps(r) for r in [{"kind": "header", "source": "test"}, *recs]) + "\n"
    )
    assert main(["--from-log", str(log), "--out", str(tmp_path / "out")]) == 0
    got = read_qgc_params(tmp_path / "out" / "tuned.params")
    assert set(got) == set(GAIN_NAMES)
    assert all(math.isfinite(float(v)) for v in got.values())
    assert float(got["MC_ROLLRATE_D"]) / float(got["MC_ROLLRATE_P"]) == pytest.approx(tau, rel=0.1)
