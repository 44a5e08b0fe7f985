"""Pivot calibration: the fit on synthetic rotations about a fixed O, and ``aerograsp calibrate
pivot`` as the console script recording a rigid body from a real Zenoh session in Motive's frame
(the mocap payload codec, Y-up), recovering the pivot offset it was generated with."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from bridge.core.frames import quat_from_euler_zyx, rot_zyx
from bridge.core.pivot import fit_pivot
from bridge.errors import IdentificationError, InvalidInputError

ROOT = Path(__file__).resolve().parents[1]
R_TRUE = np.array([0.02, -0.01, -0.12])  # pivot → O in Σ_B [m]
P_O = np.array([0.5, -0.3, -0.4])  # the fixed point, NED [m]


def _attitude(t: float, axes: str = "rp") -> tuple[float, float, float]:
    roll = 0.35 * math.sin(2 * math.pi * 0.4 * t) if "r" in axes else 0.0
    pitch = 0.35 * math.sin(2 * math.pi * 0.27 * t + 1.0) if "p" in axes else 0.0
    yaw = 0.6 * math.sin(2 * math.pi * 0.1 * t) if "y" in axes else 0.2
    return roll, pitch, yaw


def _poses(n: int, axes: str, noise_m: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    Rs = np.array([rot_zyx(*_attitude(0.05 * k, axes)) for k in range(n)])
    ps = np.array([P_O - R @ R_TRUE for R in Rs]) + rng.normal(0.0, noise_m, (n, 3))
    return ps, Rs


def test_fit_recovers_the_offset_and_the_fixed_point() -> None:
    ps, Rs = _poses(400, "rp", noise_m=0.0005)
    fit = fit_pivot(ps, Rs)
    np.testing.assert_allclose(fit.r_po_B, R_TRUE, atol=0.002)
    np.testing.assert_allclose(fit.p_O_I, P_O, atol=0.002)
    assert fit.rms_m < 0.002 and fit.n == 400


def test_a_rotation_about_one_axis_is_refused() -> None:
    ps, Rs = _poses(400, "y", noise_m=0.0)  # yaw only: the offset along z is unobservable
    with pytest.raises(IdentificationError, match="roll and in pitch"):
        fit_pivot(ps, Rs)
    with pytest.raises(IdentificationError):
        fit_pivot(*_poses(400, "", noise_m=0.0))  # no rotation at all


def test_bad_input_is_refused() -> None:
    with pytest.raises(InvalidInputError):
        fit_pivot(np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)))
    ps, Rs = _poses(10, "rp", 0.0)
    ps[3, 1] = math.nan
    with pytest.raises(InvalidInputError):
        fit_pivot(ps, Rs)


@pytest.mark.timeout(300)
def test_calibrate_pivot_over_zenoh_recovers_the_offset(tmp_path: Path) -> None:
    from drivers.mocap.frames import MotiveAlignment, RigidBodyMount, UpAxis, ned_to_motive
    from drivers.mocap.payload import MocapSample, encode, key_for
    from drivers.zenoh_session import free_tcp_endpoint, open_session

    ep = free_tcp_endpoint()
    session = open_session("peer", [ep], [])
    align, mount = MotiveAlignment(UpAxis.Y, 0.0), RigidBodyMount(r_po_B=R_TRUE)
    stop = threading.Event()

    def stream() -> None:  # 120 Hz, in Motive's frame, as the relay would publish
        pub = session.declare_publisher(key_for("hex"))
        t0, k = time.monotonic(), 0
        while not stop.is_set():
            t = time.monotonic() - t0
            q_IB = quat_from_euler_zyx(*_attitude(t))
            p_M, q_M = ned_to_motive(P_O, q_IB, align, mount)
            pub.put(encode(MocapSample(
                rigid_body_id=1, frame_number=k, t_transmit=t, latency=0.004,
                latency_received=0.001, mean_marker_error=0.0002,
                position=tuple(float(v) for v in p_M),
                quaternion_wxyz=tuple(float(v) for v in q_M),
            )))  # fmt: skip
            k += 1
            time.sleep(1 / 120)

    th = threading.Thread(target=stream, daemon=True)
    th.start()
    cfg = tmp_path / "cal.toml"
    cfg.write_text(f'[mocap]\nmode = "peer"\nconnect = ["{ep}"]\nup_axis = "y"\n')
    try:
        r = subprocess.run(
            [sys.executable, "-m", "bridge.cli", "calibrate", "pivot", "--config", str(cfg),
             "--duration", "6"],
            capture_output=True, text=True, timeout=240, cwd=ROOT,
            env=dict(os.environ, PYTHONPATH=str(ROOT)),
        )  # fmt: skip
    finally:
        stop.set()
        th.join(timeout=10)
        session.close()
    assert r.returncode == 0, r.stdout + r.stderr
    m = re.search(r"vehicle_pivot_B = \[([^\]]+)\]", r.stdout)
    assert m, r.stdout
    got = np.array([float(v) for v in m.group(1).split(",")])
    np.testing.assert_allclose(got, R_TRUE, atol=0.003)
