"""``aerograsp calibrate pivot --config FILE``: measure ``mocap.vehicle_pivot_B``, the offset from
the Motive rigid body's pivot to the vehicle's O, in Σ_B (FRD) [m].

Props off, O resting on a fixed point (a stand or ball joint under the CoM): start the command,
then tilt the vehicle by hand about that point in roll and in pitch (±20° or more) for the
recording time. The command records the pivot's pose from the config's mocap stream (converted
to NED with the config's ``up_axis``/``yaw_offset_deg``, with no pivot offset applied), fits the
fixed point (:mod:`bridge.core.pivot`) and prints the TOML line for ``[mocap]``. It refuses a
recording with too little rotation (exit 1). ``--body target`` measures ``target_pivot_T``
the same way.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
import time
from typing import Any

import numpy as np

from bridge.app.cli_types import positive_float
from bridge.core.frames import quat_to_rot
from bridge.core.pivot import fit_pivot
from bridge.errors import AerograspError, IdentificationError

PROG = "aerograsp calibrate"


async def record(cfg: Any, body: str, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Pivot poses (p_P_I (N, 3) [m], R_IB (N, 3, 3)) of ``body`` for ``duration_s`` [s]."""
    from drivers.mocap.gate import GateConfig
    from drivers.mocap.zenoh_backend import ZenohMocap
    from drivers.zenoh_session import open_session

    m = cfg.mocap
    # the session file (mutual TLS in the lab) as the service opens it
    session = open_session(m.mode, m.listen, m.connect, config_file=m.zenoh_config or None)
    mocap = ZenohMocap(
        {body: {"r_po_B": [0.0, 0.0, 0.0]}},
        session=session,
        up_axis=m.up_axis,
        yaw_align=math.radians(m.yaw_offset_deg),
        gate=GateConfig(max_latency_s=m.max_latency_s, max_speed_mps=m.max_speed_mps),
    )
    try:
        await mocap.connect()
    except BaseException:
        session.close()  # type: ignore[no-untyped-call]
        raise
    ps: list[np.ndarray] = []
    Rs: list[np.ndarray] = []
    t_end = time.monotonic() + duration_s
    try:
        while (left := t_end - time.monotonic()) > 0:
            try:
                pose = await asyncio.wait_for(mocap.next_pose(), left)
            except TimeoutError:
                break
            if pose.name == body and pose.tracking_valid:
                ps.append(np.asarray(pose.p_I, dtype=float))
                Rs.append(quat_to_rot(np.asarray(pose.q_IB, dtype=float)))
    finally:
        await mocap.close()
        session.close()  # type: ignore[no-untyped-call]
    return np.asarray(ps).reshape(-1, 3), np.asarray(Rs).reshape(-1, 3, 3)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=PROG,
        description="Calibrate the mocap pivot offset: record the rigid body while the vehicle "
        "is rotated by hand about O, fit the fixed point, print mocap.vehicle_pivot_B.",
    )
    sub = ap.add_subparsers(dest="what", required=True, metavar="WHAT")
    p = sub.add_parser("pivot", help="the pivot → O offset of a rigid body, in its body frame")
    p.add_argument("--config", required=True, metavar="FILE", help="the bridge config ([mocap])")
    p.add_argument(
        "--body", choices=("vehicle", "target"), default="vehicle",
        help="which rigid body (default vehicle: mocap.vehicle_body)",
    )  # fmt: skip
    p.add_argument(
        "--duration", type=positive_float, default=20.0, metavar="S",
        help="recording time [s] (default 20): tilt in roll and pitch meanwhile",
    )  # fmt: skip
    return ap


def main(argv: list[str]) -> int:
    a = _parser().parse_args(argv)
    from bridge.app import config as cfgmod

    try:
        cfg = cfgmod.load(a.config)
        name = cfg.mocap.vehicle_body if a.body == "vehicle" else cfg.mocap.target_body
        print(f"recording {name} for {a.duration:g} s: rotate it about O in roll and pitch now")
        p, R = asyncio.run(record(cfg, name, a.duration))
        if len(p) < 3:
            print(f"{PROG}: {len(p)} poses of {name} in {a.duration:g} s (is the mocap streaming?)",
                  file=sys.stderr)  # fmt: skip
            return 1
        fit = fit_pivot(p, R)
    except IdentificationError as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 1
    except AerograspError as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    key = "vehicle_pivot_B" if a.body == "vehicle" else "target_pivot_T"
    r = ", ".join(f"{v:.4f}" for v in fit.r_po_B)
    print(f"{fit.n} poses, residual {fit.rms_m * 1000:.1f} mm RMS, excitation {fit.excitation:.2f}")
    print(f"O at ({', '.join(f'{v:.3f}' for v in fit.p_O_I)}) m in NED")
    print(f"[mocap]\n{key} = [{r}]")
    return 0
