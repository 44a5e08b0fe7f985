"""``aerograsp tune``: identify the rate-loop plant from an excitation flight and derive gains.

The flight: the FC holds the vehicle in position hold while its autotune adds a known
excitation, axis by axis, to the rate controller's output (``MAV_CMD_DO_AUTOTUNE_ENABLE``,
:mod:`sim.fc.autotune`), and streams the torque command and the gyro of every cycle as
``DEBUG_FLOAT_ARRAY`` ``ATUNE`` (:mod:`drivers.vehicle.atune`). Those samples are logged
(``autotune.jsonl``: a header, then one ``{"kind": "sysid", ...}`` record per sample);
:func:`bridge.core.sysid.identify_rate_axis` fits G(s) = b e^{−sd}/(s(τ_m s + 1)) per axis and
:func:`bridge.core.tuning.tune` derives the rate PID and attitude P for a stated crossover and
margins. Printed: the model (b, inertia J = M_fs / b about the CoM, τ_m, delay, fit) and each
gain set's margins, for ``px4`` (rate PID) and ``px4-com`` (the same P, D without I), beside the
FC's gains at flight time. Written: ``tuned.params`` (QGroundControl's format).

Sources of the samples:

* ``--sitl`` (default): the SITL FC on the JSBSim vehicle, stepped in this process with the arm
  held in ``--pose``; this command is its ground station over loopback MAVLink (arm, take off,
  autotune, land). Lockstep by construction: each physics step is followed by reading whatever
  the FC sent, so a seed gives the same flight on any machine.
* ``--from-log FILE``: an ``autotune.jsonl`` recorded earlier (e.g. of a real flight; see
  docs/tuning.md for what a real PX4 must log and how to convert it).

``--apply --url URL``: set the gains over MAVLink (PARAM_SET, each read back and compared as
float32), after a confirmation prompt unless ``--yes``; refused while the vehicle is armed.
``--params FILE`` applies a ``.params`` file instead of a fresh tune.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import socket
import struct
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.core.sysid import RateAxisModel, identify_rate_axis
from bridge.core.tuning import (
    AXES,
    PX4_NAMES,
    AxisTune,
    PidGains,
    RateLoopSpec,
    Tune,
    default_specs,
    evaluate_axis,
    tune,
)
from bridge.errors import AerograspError, CommandRejected, ConfigError, IdentificationError
from bridge.types import F64

GAIN_NAMES = tuple(n for a in AXES for n in PX4_NAMES[a])
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


# ---------------------------------------------------------------------------- the samples


@dataclass
class AutotuneRecord:
    """An autotune flight's samples (FC time ``t_us`` [µs], sample counter ``seq``, torque
    command ``u`` (N, 3) normalised, gyro ``gyro_B`` (N, 3) [rad/s] FRD, excited ``axis`` (N,))
    and its header (``torque_full_scale_Nm``, ``fc_params`` at flight time, ...)."""

    header: dict[str, Any]
    t_us: NDArray[np.int64]
    seq: NDArray[np.int64]
    u: F64
    gyro_B: F64
    axis: NDArray[np.int64]

    @classmethod
    def from_records(cls, header: dict[str, Any], recs: Iterable[dict[str, Any]]) -> AutotuneRecord:
        rows = [r for r in recs if r.get("kind") == "sysid"]
        if not rows:
            raise IdentificationError("no autotune samples (records of kind 'sysid') in the log")
        return cls(
            header=header,
            t_us=np.array([int(r["t_us"]) for r in rows], dtype=np.int64),
            seq=np.array([int(r["seq"]) for r in rows], dtype=np.int64),
            u=np.array([r["u"] for r in rows], dtype=float),
            gyro_B=np.array([r["gyro"] for r in rows], dtype=float),
            axis=np.array([int(r["axis"]) for r in rows], dtype=np.int64),
        )

    def window(self, i: int) -> tuple[F64, F64, float]:
        """(u (N, 3), ω_i (N,), dt [s]) of the excitation of axis ``i``; a lost sample (a gap in
        ``seq`` or in time) is an :class:`IdentificationError` (the fit needs uniform samples)."""
        sel = np.nonzero(self.axis == i)[0]
        if sel.size == 0:
            raise IdentificationError(f"{AXES[i]}: no samples of its excitation in the log")
        gaps = np.nonzero((np.diff(self.seq[sel]) % 65536) != 1)[0]
        if gaps.size:
            raise IdentificationError(
                f"{AXES[i]}: {gaps.size} gap(s) in the sample counter (first after sample "
                f"{int(gaps[0])}): samples were lost on the link; record again"
            )
        dts = np.diff(self.t_us[sel]) * 1e-6
        dt = float(np.median(dts))
        if not dt > 0.0 or float(np.max(np.abs(dts - dt))) > 0.25 * dt:
            raise IdentificationError(f"{AXES[i]}: samples are not uniform in time (dt {dt} s)")
        return self.u[sel], self.gyro_B[sel, i], dt


def load_record(path: str | Path) -> AutotuneRecord:
    """An ``autotune.jsonl`` written by :func:`write_record` (or converted from a flight log)."""
    from bridge.app.telemetry import read_log

    recs = list(read_log(path))
    header = next((r for r in recs if r.get("kind") == "header"), {})
    return AutotuneRecord.from_records(header, recs)


def write_record(path: Path, header: dict[str, Any], samples: Iterable[Any]) -> Path:
    """Log ``samples`` (:class:`drivers.vehicle.atune.AtuneSample`) as ``sysid`` records."""
    from bridge.app.telemetry import RunLog

    log = RunLog(path, {"run_kind": "autotune", **header}, flush_every=1000)
    for s in samples:
        log._write(
            {"kind": "sysid", "t_us": s.t_us, "seq": s.seq, "u": list(s.u),
             "gyro": list(s.gyro_B), "axis": s.axis, "exc": s.exc}
        )  # fmt: skip
    log.close()
    return path


# ---------------------------------------------------------------------------- identification


def identify(rec: AutotuneRecord, axes: Iterable[str] = AXES) -> dict[str, RateAxisModel]:
    """One model per axis present in the record."""
    out: dict[str, RateAxisModel] = {}
    for a in axes:
        i = AXES.index(a)
        if not np.any(rec.axis == i):
            continue
        u, w, dt = rec.window(i)
        out[a] = identify_rate_axis(u[:, i], w, dt)
    if not out:
        raise IdentificationError("no axis was excited in this record")
    return out


def fc_gains(params: dict[str, float], axis: str) -> tuple[PidGains, float] | None:
    """(rate PID, attitude P) of ``axis`` in a parameter dict, None if any is missing."""
    kp, ki, kd, ka = PX4_NAMES[axis]
    if not all(n in params for n in (kp, ki, kd, ka)):
        return None
    return PidGains(params[kp], params[ki], params[kd]), params[ka]


@dataclass
class TuneResult:
    models: dict[str, RateAxisModel]
    tuned: Tune
    current: dict[str, AxisTune] = field(default_factory=dict)  # FC's gains at flight time
    specs: dict[str, RateLoopSpec] = field(default_factory=dict)


def design(rec: AutotuneRecord, models: dict[str, RateAxisModel]) -> TuneResult:
    """Gains by :func:`bridge.core.tuning.default_specs` at the record's sample period and
    D-term cutoff; the FC's gains at flight time evaluated on the same models."""
    fcp = {k: float(v) for k, v in rec.header.get("fc_params", {}).items()}
    T = next(iter(models.values())).sample_period_s
    specs = default_specs(sample_period_s=T, d_cutoff_hz=fcp.get("IMU_DGYRO_CUTOFF", 30.0))
    res = TuneResult(models, tune(models, specs), specs=specs)
    for a, m in models.items():
        g = fc_gains(fcp, a)
        if g is not None:
            res.current[a] = evaluate_axis(m, g[0], g[1], specs[a], a)
    return res


def _fmt_axis(label: str, t: AxisTune) -> str:
    r, pd, at = t.rate, t.rate_pd, t.attitude
    g = t.gains
    return (
        f"  {label:<8} P {g.P:.4f}  I {g.I:.3f}  D {g.D:.5f}  att P {t.attitude_p:.2f} | "
        f"px4 (PID): wc {r.crossover_rad_s:5.1f} rad/s PM {r.phase_margin_deg:4.1f} deg "
        f"GM {r.gain_margin_db:4.1f} dB bw {r.bandwidth_rad_s:5.1f} | px4-com (PD): "
        f"PM {pd.phase_margin_deg:4.1f} GM {pd.gain_margin_db:4.1f} | attitude: wc "
        f"{at.crossover_rad_s:4.1f} PM {at.phase_margin_deg:4.1f} GM {at.gain_margin_db:4.1f}"
    )


def report_text(rec: AutotuneRecord, res: TuneResult) -> str:
    m_fs = rec.header.get("torque_full_scale_Nm")
    lines = ["identified rate-loop plant  G(s) = b e^(-s d) / (s (tau_m s + 1)):"]
    for a, m in res.models.items():
        i = AXES.index(a)
        J = (
            f"J {m.inertia_kgm2(float(m_fs[i])):.4f} kg m^2 (M_fs {float(m_fs[i]):.2f} N m), "
            if m_fs
            else ""
        )
        lines.append(
            f"  {a:<5} b {m.b:8.2f} ± {m.b_std:.2f} rad/s^2  {J}tau_m {m.tau_m_s * 1e3:5.1f} ms"
            f"  d {m.delay_s * 1e3:4.2f} ms  fit (VAF) {m.vaf:.3f}  N {m.n_samples}"
            + (f"  AT BOUND: {', '.join(m.at_bound)}" if m.at_bound else "")
        )
    sp = next(iter(res.specs.values()))
    lines.append(
        f"gains: PM >= {sp.phase_margin_deg:.0f} deg, GM >= {sp.gain_margin_db:.0f} dB, fastest "
        f"crossover <= {sp.crossover_max_rad_s:.1f} rad/s (bridge.core.tuning.default_specs)"
    )
    for a, t in res.tuned.axes.items():
        lines.append(f" {a}:")
        lines.append(_fmt_axis("tuned", t))
        if a in res.current:
            lines.append(_fmt_axis("current", res.current[a]))
    return "\n".join(lines)


# ---------------------------------------------------------------------------- .params files


def write_qgc_params(
    path: str | Path, params: dict[str, float], *, sysid: int = 1, compid: int = 1,
    comment: str = "",
) -> Path:  # fmt: skip
    """QGroundControl's parameter file (:mod:`drivers.vehicle.params_file`), every gain REAL32."""
    from drivers.vehicle.params_file import REAL32, ParamEntry, format_qgc_params

    path = Path(path)
    head = ["Onboard parameters for Vehicle 1", ""]
    head += [*comment.splitlines(), ""] if comment else []
    entries = [
        ParamEntry(name, float(params[name]), REAL32, sysid, compid) for name in sorted(params)
    ]
    path.write_text(format_qgc_params(entries, head), encoding="utf-8")
    return path


def read_qgc_params(path: str | Path) -> dict[str, float | int]:
    """Parameters of a QGroundControl ``.params`` file (ints for INT types)."""
    from drivers.vehicle.params_file import parse_qgc_params

    try:
        entries = parse_qgc_params(Path(path).read_text(encoding="utf-8"))
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    return {e.name: e.value for e in entries}


# ---------------------------------------------------------------------------- applying


def _f32(v: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", float(v)))[0])


async def apply_params(
    url: str,
    params: dict[str, float | int],
    *,
    confirm: Callable[[str], bool],
    timeout_s: float = 10.0,
    out: Callable[[str], None] = print,
) -> dict[str, float | int]:
    """Set ``params`` on the vehicle at ``url`` and read each back; returns what it holds now.

    Shows old → new and asks ``confirm`` first; a refused confirmation changes nothing.
    Raises :class:`CommandRejected` when the vehicle is armed or a value reads back different."""
    from bridge.clock import MonotonicClock
    from drivers.vehicle.pymavlink_backend import PymavlinkVehicle

    v = PymavlinkVehicle(url=url, clock=MonotonicClock(), message_rates_hz={})
    await v.connect(timeout_s)
    try:
        st = v.telemetry.status
        if st is not None and st.armed:
            raise CommandRejected("the vehicle is armed: land and disarm before changing its gains")
        old = {n: await v.get_param(n) for n in params}
        lines = [f"  {n:<16} {old[n]:>10.5g} -> {params[n]:<10.5g}" for n in params]
        if not confirm("set these parameters?\n" + "\n".join(lines)):
            out("nothing changed")
            return old
        now: dict[str, float | int] = {}
        for n, val in params.items():
            await v.set_param(n, val)
            back = await v.get_param(n)
            if _f32(back) != _f32(val):
                raise CommandRejected(f"{n}: set {val}, vehicle reads back {back}")
            now[n] = back
            out(f"  {n} = {back:.6g} (verified)")
        return now
    finally:
        await v.close()


# ---------------------------------------------------------------------------- SITL flight


class _GroundStation:
    """A minimal MAVLink ground station on a loopback UDP socket, polled between steps."""

    def __init__(self) -> None:
        from pymavlink.dialects.v20 import common as M

        self.M = M
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = int(self.sock.getsockname()[1])
        self.fc_addr: tuple[str, int] | None = None
        gs = self

        class _Out:
            def write(self, buf: bytes) -> None:
                if gs.fc_addr is not None:
                    gs.sock.sendto(bytes(buf), gs.fc_addr)

        self.mav = M.MAVLink(_Out(), 255, 190)
        self.mav.robust_parsing = True
        self.heartbeat: Any = None
        self.acks: dict[int, int] = {}
        self.texts: list[str] = []
        self.params: dict[str, float] = {}
        self.samples: list[Any] = []
        self.local_position: Any = None

    def poll(self) -> None:
        from drivers.vehicle.atune import parse_atune

        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            self.fc_addr = addr
            for m in self.mav.parse_buffer(data) or []:
                t = m.get_type()
                if t == "DEBUG_FLOAT_ARRAY":
                    s = parse_atune(m)
                    if s is not None:
                        self.samples.append(s)
                elif t == "HEARTBEAT":
                    self.heartbeat = m
                elif t == "COMMAND_ACK":
                    self.acks[int(m.command)] = int(m.result)
                elif t == "STATUSTEXT":
                    self.texts.append(m.text if isinstance(m.text, str) else m.text.decode())
                elif t == "PARAM_VALUE":
                    pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
                    self.params[pid.rstrip("\x00")] = float(m.param_value)
                elif t == "LOCAL_POSITION_NED":
                    self.local_position = m

    def command(self, cmd: int, *prm: float) -> None:
        p = list(prm) + [0.0] * (7 - len(prm))
        self.acks.pop(cmd, None)
        self.mav.command_long_send(1, 1, cmd, 0, *p)

    def close(self) -> None:
        self.sock.close()


class SitlAutotune:
    """The SITL FC (``profile``) on the JSBSim vehicle with the arm held at ``q`` [rad], and
    a ground station flying the autotune (:meth:`fly`)."""

    def __init__(self, profile: str = "px4", pose: str = "stowed", seed: int = 0,
                 param_overrides: dict[str, float] | None = None) -> None:  # fmt: skip
        from bridge.core.arm_model import Q_READY, Q_STOW, ArmModel
        from bridge.core.attitude_control import max_torque_B
        from bridge.core.params import HexParams
        from sim.fc.mixer import hover_thrust
        from sim.fc.rig import FcRig
        from sim.fdm import HexFDM
        from sim.fdm.hexfdm import floor_start_I

        poses = {"stowed": Q_STOW, "reaching": Q_READY}
        if pose not in poses:
            raise ConfigError(f"pose {pose!r}: one of {sorted(poses)}")
        hp = HexParams()
        self.arm = ArmModel.load(hex_params=hp)
        self.q = np.asarray(poses[pose], dtype=float)
        self.fdm = HexFDM(params=hp, dt=0.001, seed=seed, p0_I=floor_start_I(hp), arm=self.arm)
        self.fdm.set_arm(self.q, np.zeros(7), np.zeros(7))
        self.gs = _GroundStation()
        # The all-up vehicle's hover thrust, as a lab sets MPC_THR_HOVER (deploy/px4-params.txt):
        # the FC's estimator runs only once it is in the air.
        over = {"MPC_THR_HOVER": round(hover_thrust(hp, self.fdm.mass_kg), 3)}
        over.update(param_overrides or {})
        self.rig = FcRig(client_port=self.gs.port, profile=profile, seed=seed, world=self.fdm,
                         param_overrides=over)  # fmt: skip
        self.header: dict[str, Any] = {
            "source": "sitl",
            "profile": profile,
            "pose": pose,
            "q_arm": self.q.tolist(),
            "seed": seed,
            "torque_full_scale_Nm": max_torque_B(hp).tolist(),
            "fc_rate_hz": 250.0,
        }
        self.log: list[str] = []

    def _run(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        n = round(seconds / self.rig.dt)
        for _ in range(n):
            self.rig.tick()
            self.gs.poll()
            if until is not None and until():
                return True
        return False

    def _command(self, cmd: int, *prm: float, what: str, timeout_s: float = 3.0) -> None:
        M = self.gs.M
        for _ in range(round(timeout_s / 0.5)):
            self.gs.command(cmd, *prm)
            if self._run(0.5, lambda: cmd in self.gs.acks):
                res = self.gs.acks[cmd]
                if res == M.MAV_RESULT_ACCEPTED:
                    return
                raise AerograspError(
                    f"SITL autotune: {what} refused (MAV_RESULT {res}); FC said: "
                    f"{self.gs.texts[-3:]}"
                )
        raise AerograspError(f"SITL autotune: no answer to {what}")

    def _custom_main_mode(self) -> int:
        hb = self.gs.heartbeat
        return -1 if hb is None else (int(hb.custom_mode) >> 16) & 0xFF

    def fly(self, axes_mask: int = 7) -> list[Any]:
        """Take off, hold, run the autotune on ``axes_mask`` (roll 1, pitch 2, yaw 4), land;
        the ``ATUNE`` samples received."""
        M = self.gs.M
        gs = self.gs
        if not self._run(5.0, lambda: gs.heartbeat is not None and gs.local_position is not None):
            raise AerograspError("SITL autotune: no heartbeat / local position from the FC")
        for n in (*GAIN_NAMES, "IMU_DGYRO_CUTOFF"):
            gs.mav.param_request_read_send(1, 1, n.encode(), -1)
        self._run(0.2)
        self.header["fc_params"] = {n: gs.params[n] for n in gs.params}
        self._command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, what="arming")
        nan = math.nan
        self._command(M.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan, what="takeoff")
        if not self._run(20.0, lambda: any("Takeoff done" in t for t in gs.texts)):
            raise AerograspError(f"SITL autotune: takeoff did not complete ({gs.texts[-3:]})")
        self._run(3.0)  # settle in position hold
        self._command(M.MAV_CMD_DO_AUTOTUNE_ENABLE, 1.0, float(axes_mask), what="autotune")
        done = ("Autotune: complete", "Autotune: aborted", "Autotune: stopped")
        if not self._run(120.0, lambda: any(t.startswith(done) for t in gs.texts)):
            raise AerograspError("SITL autotune: the excitation did not finish in 120 s")
        if not any(t.startswith("Autotune: complete") for t in gs.texts):
            raise AerograspError(f"SITL autotune failed: {gs.texts[-3:]}")
        self._command(M.MAV_CMD_NAV_LAND, nan, nan, nan, nan, nan, nan, nan, what="landing")
        self._run(30.0, lambda: not (int(gs.heartbeat.base_mode) & 128))
        self.log = list(gs.texts)
        return list(gs.samples)

    def close(self) -> None:
        self.rig.close()
        self.gs.close()
        self.fdm.close()


def sitl_record(out_dir: Path, profile: str, pose: str, seed: int,
                param_overrides: dict[str, float] | None = None) -> Path:  # fmt: skip
    """Fly the SITL autotune and log it as ``out_dir/autotune.jsonl``."""
    sim = SitlAutotune(profile, pose, seed, param_overrides)
    try:
        samples = sim.fly()
        header = {**sim.header, "statustexts": sim.log}
    finally:
        sim.close()
    out_dir.mkdir(parents=True, exist_ok=True)
    return write_record(out_dir / "autotune.jsonl", header, samples)


# ---------------------------------------------------------------------------- CLI


def _confirm_tty(prompt: str) -> bool:
    print(prompt)
    try:
        return input("type 'yes' to apply: ").strip().lower() in ("y", "yes")
    except EOFError:
        return False


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="aerograsp tune",
        description="Identify the roll/pitch/yaw rate-loop plant from an autotune flight (SITL or "
        "a recorded log), print the model and margins, write the gains as a QGroundControl "
        ".params file, optionally set them over MAVLink.",
    )
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--sitl", action="store_true", help="fly the SITL autotune (default)")
    src.add_argument("--from-log", metavar="FILE", help="an autotune.jsonl recorded earlier")
    src.add_argument("--params", metavar="FILE", help="apply this .params file (no tuning)")
    ap.add_argument("--profile", choices=("px4", "px4-com"), default="px4", help="SITL FC profile")
    ap.add_argument(
        "--pose", choices=("stowed", "reaching"), default="stowed", help="SITL arm pose"
    )
    ap.add_argument("--seed", type=int, default=0, help="SITL seed (default 0)")
    ap.add_argument("--out", default="tune", help="output folder (default ./tune)")
    ap.add_argument("--apply", action="store_true", help="set the gains over MAVLink")
    ap.add_argument("--url", default="udpin:127.0.0.1:14540", help="vehicle link for --apply")
    ap.add_argument("--yes", action="store_true", help="--apply without asking")
    a = ap.parse_args(argv)
    out = Path(a.out)
    try:
        if a.params:
            gains = read_qgc_params(a.params)
        else:
            if a.from_log:
                rec = load_record(a.from_log)
            else:
                print(f"SITL autotune flight: profile {a.profile}, arm {a.pose}, seed {a.seed}")
                rec = load_record(sitl_record(out, a.profile, a.pose, a.seed))
            res = design(rec, identify(rec))
            print(report_text(rec, res))
            gains = {k: float(v) for k, v in res.tuned.px4_params().items()}
            out.mkdir(parents=True, exist_ok=True)
            path = write_qgc_params(
                out / "tuned.params",
                gains,
                comment=f"aerograsp tune ({rec.header.get('source', 'log')}, "
                f"{rec.header.get('pose', '?')} arm)\n" + report_text(rec, res),
            )
            print(f"gains: {path}")
        if a.apply:
            confirm = (lambda _p: True) if a.yes else _confirm_tty
            asyncio.run(apply_params(a.url, gains, confirm=confirm))
        return 0
    except (AerograspError, OSError) as e:
        print(f"aerograsp tune: {e}", file=sys.stderr)
        return 2
