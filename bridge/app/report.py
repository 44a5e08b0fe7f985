"""Reports from run logs: ``metrics.json`` and the paper's figures as PNG.

``aerograsp plot LOG [--out DIR]`` regenerates a report from any run log. Figures: trajectories of
vehicle and target (paper Fig. 8), tracking error ‖p_b − p_b,d‖ with the distance to Ω's boundary
(Fig. 10), end-effector–target error (Fig. 11), the mission phases on the time axis; for the
hover-swing experiment the position/attitude errors (Fig. 7) and Table III.

``metrics.json`` keys (documented in the README):
``outcome``, ``grasped``, ``grasp_time_s``, ``ee_error_at_grasp_m``, ``duration_s``,
``tracking_error_m`` (``{x,y,z,norm}: {mean, std, max}`` over the airborne phases),
``ee_error_m`` (same over REACH/GRASP), ``deadline_misses`` (``{vehicle, arm}``),
``phases`` (list of ``{t, phase, reason}``), ``failsafes``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from bridge.app.phases import PHASES, Phase
from bridge.app.telemetry import json_safe, read_log

# the phase names as they appear in a log's ticks
SCORED = frozenset(p.value for p, r in PHASES.items() if r.scored)
_GRASPING = frozenset(p.value for p, r in PHASES.items() if r.grasping)
PHASE_COLORS = {p.value: r.color for p, r in PHASES.items() if r.color is not None}


def _stats(x: np.ndarray) -> dict[str, float]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": math.nan, "std": math.nan, "max": math.nan, "var": math.nan}
    return {
        "mean": float(np.mean(x)),
        "std": float(np.std(x)),
        "max": float(np.max(x)),
        "var": float(np.var(x)),
    }


def _arr(ticks: list[dict[str, Any]], key: str, width: int | None = None) -> np.ndarray:
    out = []
    for r in ticks:
        v = r.get(key)
        if v is None:
            out.append([math.nan] * width if width else math.nan)
        else:
            out.append([math.nan if c is None else c for c in v] if width else v)
    return np.asarray(out, dtype=float)


def load(path: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]], list[dict[str, Any]]]:
    header: dict[str, Any] = {}
    ticks: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    for rec in read_log(path):
        kind = rec.get("kind")
        if kind == "header":
            header = rec
        elif kind == "tick":
            ticks.append(rec)
        elif kind == "event":
            events.append(rec)
    return header, ticks, events


def mission_metrics(
    header: dict[str, Any], ticks: list[dict[str, Any]], events: list[dict[str, Any]]
) -> dict[str, Any]:
    t = _arr(ticks, "t")
    phase = [r.get("phase", "") for r in ticks]
    p_b, p_bd = _arr(ticks, "p_b_I", 3), _arr(ticks, "p_bd_I", 3)
    ee = _arr(ticks, "ee_err_m")
    air = np.array([ph in SCORED for ph in phase], dtype=bool)
    reach = np.array([ph in _GRASPING for ph in phase], dtype=bool)
    err = p_b - p_bd
    trk: dict[str, Any] = {}
    for i, ax in enumerate("xyz"):
        trk[ax] = _stats(np.abs(err[air, i])) if air.any() else _stats(np.array([]))
    trk["norm"] = _stats(np.linalg.norm(err[air], axis=1)) if air.any() else _stats(np.array([]))
    transitions = [e for e in events if e.get("what") == "transition"]
    grasp_t = next((e["t"] for e in transitions if e.get("dst") == Phase.PULL_OUT.value), None)
    ee_at_grasp = None
    if grasp_t is not None and t.size:
        k = int(np.searchsorted(t, grasp_t))
        before = [j for j in range(max(0, k - 50), min(k + 1, len(ticks))) if phase[j] in _GRASPING]
        if before:
            ee_at_grasp = float(ee[before[-1]])
    outcome = next((e.get("outcome") for e in reversed(events) if e.get("what") == "outcome"), "")
    misses = ticks[-1].get("misses", {}) if ticks else {}
    return {
        "outcome": outcome or ("grasped" if grasp_t is not None else "incomplete"),
        "grasped": grasp_t is not None,
        "grasp_time_s": grasp_t,
        "ee_error_at_grasp_m": ee_at_grasp,
        "duration_s": float(t[-1] - t[0]) if t.size else 0.0,
        "tracking_error_m": trk,
        "ee_error_m": _stats(ee[reach]) if reach.any() else _stats(np.array([])),
        "deadline_misses": misses,
        "phases": [
            {"t": e["t"], "phase": e.get("dst"), "reason": e.get("reason")} for e in transitions
        ],
        "failsafes": [e for e in events if e.get("what") == "failsafe"],
        "scenario": header.get("scenario"),
        "profile": header.get("profile"),
        "seed": header.get("seed"),
        "target_speed_mps": header.get("target_speed_mps"),
        "carrier": header.get("carrier"),
    }


def _shade_phases(ax: Any, t: np.ndarray, phase: list[str]) -> list[str]:
    """Shade each phase's time span in its colour; returns the shaded phases in order."""
    shown: list[str] = []
    if not phase:
        return shown
    start = 0
    for k in range(1, len(phase) + 1):
        if k == len(phase) or phase[k] != phase[start]:
            c = PHASE_COLORS.get(phase[start])
            if c:
                ax.axvspan(t[start], t[min(k, len(t) - 1)], color=c, alpha=0.5, lw=0)
                if phase[start] not in shown:
                    shown.append(phase[start])
            start = k
    return shown


def _phase_legend(fig: Any, shown: list[str]) -> None:
    """A legend of the phase bands below the axes."""
    if not shown:
        return
    from matplotlib.patches import Patch

    handles = [Patch(color=PHASE_COLORS[p], alpha=0.5, label=p) for p in shown]
    fig.legend(
        handles=handles,
        loc="lower center",
        ncol=min(len(handles), 6),
        title="mission phase (shaded)",
        fontsize=8,
        title_fontsize=8,
        frameon=False,
    )


def plot_mission(ticks: list[dict[str, Any]], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    t = _arr(ticks, "t")
    phase = [r.get("phase", "") for r in ticks]
    p_b, p_t, p_bd = _arr(ticks, "p_b_I", 3), _arr(ticks, "p_t_I", 3), _arr(ticks, "p_bd_I", 3)
    # Fig. 8: trajectories (x north, y east; plotted east right, north up) and altitudes
    fig, (ax, ax_h) = plt.subplots(2, 1, figsize=(6.5, 8), gridspec_kw={"height_ratios": [3, 1.3]})
    traces = (("hex-rotor", p_b, "C0", "^"), ("target", p_t, "C1", "o"))
    for label, arr, color, marker in traces:
        ok = np.isfinite(arr[:, 0])
        every = max(1, int(ok.sum()) // 12)
        ax.plot(arr[:, 1], arr[:, 0], color=color, marker=marker, ms=5, markevery=every,
                label=label)  # fmt: skip
        if ok.any():
            first, last = np.argmax(ok), len(ok) - 1 - np.argmax(ok[::-1])
            ax.plot(arr[first, 1], arr[first, 0], "*", color=color, mec="k", ms=14)
            ax.plot(arr[last, 1], arr[last, 0], "X", color=color, mec="k", ms=10)
    ax.set_xlabel("east y [m]")
    ax.set_ylabel("north x [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(title="★ start, ✖ end")
    ax.set_title("Trajectories (Fig. 8)")
    ax_h.plot(t, -p_b[:, 2], color="C0", label="hex-rotor")
    ax_h.plot(t, -p_bd[:, 2], color="C0", ls=":", label="hex-rotor setpoint")
    ax_h.plot(t, -p_t[:, 2], color="C1", label="target")
    ax_h.set_xlabel("t [s]")
    ax_h.set_ylabel("altitude −z [m]")
    ax_h.legend(fontsize=8, loc="best")
    fig.tight_layout()
    files.append(out / "fig8_trajectories.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    # Fig. 10: per-axis tracking error, its norm and the distance to Ω's boundary
    e = p_b - p_bd
    fig, (ax_e, ax_n) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    shown = _shade_phases(ax_e, t, phase)
    _shade_phases(ax_n, t, phase)
    for i, axis in enumerate(("x (north)", "y (east)", "z (down)")):
        ax_e.plot(t, e[:, i], label=f"e_{axis[0]}  {axis[2:]}")
    ax_e.axhline(0, color="k", lw=0.5)
    ax_e.set_ylabel("p_b − p_b,d per axis [m]")
    ax_e.legend(loc="upper right", fontsize=8)
    ax_n.plot(t, np.linalg.norm(e, axis=1), label="‖p_b − p_b,d‖")
    ax_n.plot(t, _arr(ticks, "omega_dist_m"), label="distance to Ω boundary (> 0 inside)")
    ax_n.axhline(0, color="k", lw=0.5)
    ax_n.set_ylabel("distance [m]")
    ax_n.set_xlabel("t [s]")
    ax_n.legend(loc="upper right", fontsize=8)
    ax_e.set_title("Vehicle position error (Fig. 10)")
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    _phase_legend(fig, shown)
    files.append(out / "fig10_vehicle_error.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    # Fig. 11: end-effector – target error
    fig, ax = plt.subplots(figsize=(8, 4.2))
    shown = _shade_phases(ax, t, phase)
    ax.plot(t, _arr(ticks, "ee_err_m"), label="‖p_e − p_t‖")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("end effector to target ‖p_e − p_t‖ [m]")
    ax.legend(loc="upper right")
    ax.set_title("End effector to target (Fig. 11)")
    fig.tight_layout(rect=(0, 0.16, 1, 1))
    _phase_legend(fig, shown)
    files.append(out / "fig11_ee_error.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    # phases timeline
    names = list(dict.fromkeys(phase))
    fig, ax = plt.subplots(figsize=(9, 1.4 + 0.32 * max(len(names), 1)))
    idx = [names.index(p) for p in phase]
    ax.step(t, idx, where="post", lw=2)
    ax.set_yticks(range(len(names)), names, fontsize=10)
    ax.tick_params(axis="x", labelsize=10)
    ax.set_xlabel("t [s]", fontsize=10)
    ax.set_title("Mission phases", fontsize=11)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    files.append(out / "phases.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files


def hover_swing_metrics(
    ticks: list[dict[str, Any]], t_switch: float, settle_s: float = 3.0
) -> dict[str, Any]:
    """Table III: mean and variance of |error| in x, y, z, φ, θ, ψ before/after the switch.

    Each half leaves out its first ``settle_s`` [s]: the position loop's integrator, wound up
    against the uncompensated CoM torque, needs that long to unwind once ΔM takes the torque
    over (half a swing period); both halves are treated alike."""
    t = _arr(ticks, "t")
    e_p = _arr(ticks, "p_b_I", 3) - _arr(ticks, "p_bd_I", 3)
    eul, eul_d = _arr(ticks, "euler", 3), _arr(ticks, "euler_d", 3)
    e_a = np.arctan2(np.sin(eul - eul_d), np.cos(eul - eul_d))
    err = np.concatenate([e_p, e_a], axis=1)
    names = ["x", "y", "z", "phi", "theta", "psi"]
    t0 = float(t[0]) if t.size else 0.0
    halves = {
        "uncompensated": (t >= t0 + settle_s) & (t < t_switch),
        "compensated": t >= t_switch + settle_s,
    }
    out: dict[str, Any] = {}
    for h, m in halves.items():
        out[h] = (
            {
                n: {
                    "mean": float(np.mean(np.abs(err[m, i]))),
                    "var": float(np.var(np.abs(err[m, i]))),
                }
                for i, n in enumerate(names)
            }
            if m.any()
            else {}
        )
    if out.get("uncompensated") and out.get("compensated"):
        out["ratio_mean"] = {
            n: out["compensated"][n]["mean"] / max(out["uncompensated"][n]["mean"], 1e-12)
            for n in names
        }
    return out


def plot_hover_swing(ticks: list[dict[str, Any]], t_switch: float, out: Path, tag: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = _arr(ticks, "t")
    e_p = _arr(ticks, "p_b_I", 3) - _arr(ticks, "p_bd_I", 3)
    eul, eul_d = _arr(ticks, "euler", 3), _arr(ticks, "euler_d", 3)
    e_a = np.arctan2(np.sin(eul - eul_d), np.cos(eul - eul_d))
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i, n in enumerate("xyz"):
        axes[0].plot(t, e_p[:, i], label=n)
    for i, n in enumerate(("φ", "θ", "ψ")):
        axes[1].plot(t, e_a[:, i], label=n)
    for ax in axes:
        ax.axvline(t_switch, color="k", ls="--", lw=1)
        ax.legend(loc="upper right")
    axes[0].set_ylabel("position error [m]")
    axes[1].set_ylabel("attitude error [rad]")
    axes[1].set_xlabel("t [s]  (dashed: compensation on)")
    axes[0].set_title(f"Hover with a swinging arm (Fig. 7), profile {tag}")
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"fig7_hover_swing_{tag}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


PAPER_TABLE_III = {
    "uncompensated": {
        "x": 0.0431,
        "y": 0.0478,
        "z": 0.0272,
        "phi": 0.0123,
        "theta": 0.0126,
        "psi": 0.0109,
    },
    "compensated": {
        "x": 0.0233,
        "y": 0.0231,
        "z": 0.0137,
        "phi": 0.0070,
        "theta": 0.0062,
        "psi": 0.0055,
    },
}


def table_iii_markdown(results: dict[str, dict[str, Any]]) -> str:
    """Table III next to the paper's: rows x..ψ, columns per profile (uncomp / comp / ratio)."""
    names = ["x", "y", "z", "phi", "theta", "psi"]
    head = "| error | paper uncomp. | paper comp. | paper ratio |"
    sep = "|---|---|---|---|"
    for prof in results:
        head += f" {prof} uncomp. (var) | {prof} comp. (var) | {prof} ratio |"
        sep += "---|---|---|"
    lines = [head, sep]
    for n in names:
        pu, pc = PAPER_TABLE_III["uncompensated"][n], PAPER_TABLE_III["compensated"][n]
        row = f"| {n} | {pu:.4f} | {pc:.4f} | {pc / pu:.2f} |"
        for r in results.values():
            u, c = r.get("uncompensated", {}).get(n), r.get("compensated", {}).get(n)
            if u and c:
                row += (
                    f" {u['mean']:.4f} ({u['var'] * 1e3:.3f}e-3) | {c['mean']:.4f} ({c['var'] * 1e3:.3f}e-3)"
                    f" | {c['mean'] / max(u['mean'], 1e-12):.2f} |"
                )
            else:
                row += " – | – | – |"
        lines.append(row)
    return "\n".join(lines)


def metrics_table_markdown(m: dict[str, Any]) -> str:
    trk = m["tracking_error_m"]
    rows = [
        ("outcome", m["outcome"]),
        ("grasp time [s]", f"{m['grasp_time_s']:.2f}" if m["grasp_time_s"] is not None else "–"),
        (
            "EE error at grasp [m]",
            f"{m['ee_error_at_grasp_m']:.4f}" if m["ee_error_at_grasp_m"] is not None else "–",
        ),
        ("duration [s]", f"{m['duration_s']:.1f}"),
    ]
    for ax in ("x", "y", "z", "norm"):
        s = trk[ax]
        rows.append(
            (f"|e_{ax}| mean / std / max [m]", f"{s['mean']:.4f} / {s['std']:.4f} / {s['max']:.4f}")
        )
    rows.append(("deadline misses", json.dumps(m["deadline_misses"])))
    return "\n".join(["| metric | value |", "|---|---|"] + [f"| {a} | {b} |" for a, b in rows])


def make_report(log_path: str | Path, out_dir: str | Path) -> dict[str, Any]:
    header, ticks, events = load(log_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    m = mission_metrics(header, ticks, events)
    if ticks:
        plot_mission(ticks, out)
    (out / "metrics.json").write_text(json.dumps(json_safe(m), indent=2, default=str))  # NaN → null
    (out / "metrics.md").write_text(metrics_table_markdown(m) + "\n")
    return m


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="aerograsp plot", description="Plot a run log into a report folder."
    )
    ap.add_argument(
        "log",
        help="run log written by `aerograsp run` or `aerograsp sim` (run.jsonl or run.mcap)",
    )
    ap.add_argument("--out", default=None, help="report folder (default: next to the log)")
    a = ap.parse_args(argv)
    log = Path(a.log)
    if not log.is_file():
        print(f"aerograsp plot: {log}: no such file", file=sys.stderr)
        return 2
    out = Path(a.out) if a.out else log.with_suffix("")
    try:
        header, ticks, _events = load(log)
    except OSError as e:
        print(f"aerograsp plot: {log}: cannot read ({e.strerror or e})", file=sys.stderr)
        return 2
    if not header and not ticks:
        print(f"aerograsp plot: {log}: not a run log (no header or tick records)", file=sys.stderr)
        return 2
    m = make_report(log, out)
    print(metrics_table_markdown(m))
    print(f"report: {out}")
    return 0
