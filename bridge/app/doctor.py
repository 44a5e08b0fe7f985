"""``aerograsp doctor --config FILE``: the props-off bring-up checklist, as a pass/fail table.

Nothing moves: the servos are pinged (Dynamixel PING: id, model number, firmware), the FC is
listened to and read (HEARTBEAT, armed state, the parameter file against its parameters, signing),
the mocap stream is sampled (each configured body: seen, tracked, its rate). Run it with the
props off before the first flight of the day, on the hardware config, or against the SITL world.

Rows are ``PASS``, ``WARN`` (flyable, but look at it: parameters that differ from the file,
signing off) or ``FAIL`` (do not fly: a servo silent or of an unknown model, no FC, the FC armed,
a body missing or slower than ``--min-rate``). Exit 0 without a FAIL, 1 with one, 2 on a usage
or config error.
"""

from __future__ import annotations

import argparse
import asyncio
import enum
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.app.cli_types import positive_float
from bridge.errors import AerograspError, ConfigError

PROG = "aerograsp doctor"


class Verdict(enum.Enum):
    PASS = "PASS"
    WARN = "WARN"
    FAIL = "FAIL"


@dataclass(frozen=True)
class Check:
    item: str
    verdict: Verdict
    detail: str


def table(rows: list[Check]) -> str:
    w = max(len(r.item) for r in rows) if rows else 4
    lines = [f"{'check':<{w}}  result  detail"]
    lines += [f"{r.item:<{w}}  {r.verdict.value:<6}  {r.detail}" for r in rows]
    n_fail = sum(r.verdict is Verdict.FAIL for r in rows)
    n_warn = sum(r.verdict is Verdict.WARN for r in rows)
    lines.append(
        "ready for flight (props off checks)" if n_fail == 0 else f"NOT READY: {n_fail} FAIL"
    )
    if n_warn:
        lines[-1] += f", {n_warn} WARN"
    return "\n".join(lines)


# ------------------------------------------------------------------------------ servos
def check_servos(cfg: Any, timeout_s: float = 0.1) -> list[Check]:
    """PING every configured servo (blocking; nothing is written to the control table)."""
    from drivers.arm.dynamixel.control_table import MODELS_BY_NUMBER
    from drivers.arm.dynamixel.protocol import ping
    from drivers.arm.dynamixel.transport import SerialTransport

    a = cfg.arm
    if a.backend != "dynamixel":
        return [Check("servos", Verdict.WARN, f"arm backend {a.backend}: not pinged")]
    ids = [(f"servo {i} (joint {k + 1})", i) for k, i in enumerate(a.joint_ids)]
    ids.append((f"servo {a.gripper_id} (gripper)", a.gripper_id))
    tr = SerialTransport(a.port, a.baud)
    try:
        tr.open()
    except AerograspError as e:
        return [Check("servo bus", Verdict.FAIL, str(e))]
    rows = [Check("servo bus", Verdict.PASS, f"{a.port} at {a.baud} Bd")]
    try:
        for item, dxl_id in ids:
            pkt = None
            for _ in range(3):  # a reply lost to noise is retried, a silent servo stays silent
                try:
                    pkt = tr.transact(ping(dxl_id), [dxl_id], timeout_s)[0]
                    break
                except AerograspError:
                    continue
            if pkt is None:
                rows.append(Check(item, Verdict.FAIL, "no answer to PING"))
                continue
            if len(pkt.params) < 3:
                rows.append(Check(item, Verdict.FAIL, f"short PING reply {pkt.params.hex()}"))
                continue
            number = int.from_bytes(pkt.params[0:2], "little")
            fw = pkt.params[2]
            model = MODELS_BY_NUMBER.get(number)
            if model is None:
                rows.append(Check(item, Verdict.FAIL, f"unknown model number {number}, fw {fw}"))
            elif pkt.error:
                rows.append(
                    Check(
                        item, Verdict.FAIL, f"{model.name}, fw {fw}: {pkt.status_error.describe()}"
                    )
                )
            else:
                rows.append(Check(item, Verdict.PASS, f"{model.name} (model {number}), fw {fw}"))
    finally:
        tr.close()
    return rows


# ------------------------------------------------------------------------------ FC
async def check_fc(cfg: Any, params_file: str | None, timeout_s: float) -> list[Check]:
    from bridge.app import px4params

    try:
        veh = await px4params.connect_fc(cfg, timeout_s)
    except AerograspError as e:
        return [Check("FC link", Verdict.FAIL, f"{cfg.vehicle.url}: {e}")]
    rows: list[Check] = []
    try:
        st = veh.telemetry.status
        rows.append(Check("FC link", Verdict.PASS, f"HEARTBEAT on {cfg.vehicle.url}"))
        if st is not None and st.armed:
            rows.append(Check("FC disarmed", Verdict.FAIL, "the FC is ARMED"))
        else:
            mode = st.mode.value if st is not None and st.mode is not None else "?"
            rows.append(Check("FC disarmed", Verdict.PASS, f"disarmed, mode {mode}"))
        if cfg.vehicle.signing:
            rows.append(Check("FC signing", Verdict.PASS, "signed link (key accepted)"))
        else:
            rows.append(Check("FC signing", Verdict.WARN, "vehicle.signing = false"))
        try:
            values, types = await px4params.read_all(veh)
        except AerograspError as e:
            rows.append(Check("FC parameters", Verdict.FAIL, f"parameter list: {e}"))
            return rows
        ev = values.get("EKF2_EV_CTRL")
        if ev is None or int(ev) & 0b1011 != 0b1011:
            rows.append(
                Check("FC EV fusion", Verdict.FAIL, f"EKF2_EV_CTRL = {ev}: needs pos xy, z, yaw")
            )
        else:
            rows.append(Check("FC EV fusion", Verdict.PASS, f"EKF2_EV_CTRL = {int(ev)}"))
        if params_file is not None:
            try:
                entries = px4params.load_file(params_file)
            except ConfigError as e:
                rows.append(Check("FC parameters", Verdict.WARN, str(e)))
            else:
                cmp = px4params.compare(entries, values, types)
                bad = [r.entry.name for r in cmp if r.status is not px4params.Status.OK]
                if bad:
                    rows.append(
                        Check(
                            "FC parameters",
                            Verdict.WARN,
                            f"{len(bad)} of {len(cmp)} differ from {params_file}: "
                            f"{', '.join(bad[:6])}{' …' if len(bad) > 6 else ''} "
                            "(aerograsp px4-params check)",
                        )
                    )
                else:
                    rows.append(
                        Check("FC parameters", Verdict.PASS, f"{len(cmp)} agree with {params_file}")
                    )
    finally:
        await veh.close()
    return rows


# ------------------------------------------------------------------------------ mocap
async def check_mocap(cfg: Any, window_s: float, min_rate_hz: float) -> list[Check]:
    """Sample the mocap stream on the config's Zenoh session for ``window_s`` [s]."""
    from drivers.mocap.payload import PayloadError, decode, key_for
    from drivers.zenoh_session import open_session

    m = cfg.mocap
    try:
        session = open_session(m.mode, m.listen, m.connect)
    except AerograspError as e:
        return [Check("mocap link", Verdict.FAIL, str(e))]
    bodies = (m.vehicle_body, m.target_body)
    counts = dict.fromkeys(bodies, 0)
    tracked = dict.fromkeys(bodies, 0)

    def on_sample(name: str, payload: bytes) -> None:  # on Zenoh's thread: count only
        try:
            s = decode(payload)
        except PayloadError:
            return
        counts[name] += 1
        tracked[name] += bool(s.tracking_valid)

    def handler(name: str) -> Any:
        return lambda smp: on_sample(name, bytes(smp.payload.to_bytes()))

    subs = [session.declare_subscriber(key_for(b), handler(b)) for b in bodies]
    try:
        await asyncio.sleep(window_s)
    finally:
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
        session.close()  # type: ignore[no-untyped-call]
    rows = [Check("mocap link", Verdict.PASS, f"Zenoh {m.mode}, connect {list(m.connect)}")]
    for b in bodies:
        rate = counts[b] / window_s
        if counts[b] == 0:
            rows.append(Check(f"mocap body {b}", Verdict.FAIL, f"no frames in {window_s:g} s"))
        elif rate < min_rate_hz or tracked[b] < 0.95 * counts[b]:
            rows.append(
                Check(
                    f"mocap body {b}",
                    Verdict.FAIL,
                    f"{rate:.0f} Hz (need >= {min_rate_hz:g}), {tracked[b]}/{counts[b]} tracked",
                )
            )
        else:
            rows.append(
                Check(
                    f"mocap body {b}",
                    Verdict.PASS,
                    f"{rate:.0f} Hz, {tracked[b]}/{counts[b]} tracked",
                )
            )
    return rows


# ------------------------------------------------------------------------------ CLI
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=PROG,
        description="Props-off bring-up checklist: servos (PING), FC (link, armed, parameters, "
        "EV fusion, signing), mocap (bodies and rates); prints a pass/fail table.",
    )
    ap.add_argument("--config", required=True, metavar="FILE", help="the bridge config to check")
    ap.add_argument(
        "--params", default="deploy/px4-params.txt", metavar="FILE",
        help="PX4 parameter file to compare the FC with (QGroundControl .params)",
    )  # fmt: skip
    ap.add_argument(
        "--timeout", type=positive_float, default=10.0, metavar="S",
        help="seconds to wait for the FC's first HEARTBEAT (default 10)",
    )  # fmt: skip
    ap.add_argument(
        "--mocap-window", type=positive_float, default=2.0, metavar="S",
        help="seconds of mocap stream to sample (default 2)",
    )  # fmt: skip
    ap.add_argument(
        "--min-rate", type=positive_float, default=100.0, metavar="HZ",
        help="slowest acceptable mocap rate per body (default 100 Hz)",
    )  # fmt: skip
    return ap


async def _all(cfg: Any, a: argparse.Namespace) -> list[Check]:
    loop = asyncio.get_running_loop()
    servos = loop.run_in_executor(None, check_servos, cfg)
    params = a.params if Path(a.params).is_file() else None
    fc = await check_fc(cfg, params, a.timeout)
    mocap = await check_mocap(cfg, a.mocap_window, a.min_rate)
    rows = await servos
    if params is None:
        fc.append(Check("FC parameters", Verdict.WARN, f"{a.params}: no such file"))
    return rows + fc + mocap


def main(argv: list[str]) -> int:
    a = _parser().parse_args(argv)
    from bridge.app import config as cfgmod

    try:
        cfg = cfgmod.load(a.config)
        t0 = time.monotonic()
        rows = asyncio.run(_all(cfg, a))
    except AerograspError as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    print(table(rows))
    print(f"({time.monotonic() - t0:.1f} s)")
    return 1 if any(r.verdict is Verdict.FAIL for r in rows) else 0
