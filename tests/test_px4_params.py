"""The PX4 parameter file (QGroundControl .params) and ``aerograsp px4-params``: the codec, the
diff, and check/apply run as the console script against the SITL FC over real UDP loopback;
the MAVProxy export read by pymavlink's ``mavparm`` (what MAVProxy's ``param load`` uses)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from bridge.errors import ConfigError
from drivers.vehicle.params_file import (
    INT32,
    REAL32,
    ParamEntry,
    format_mavproxy,
    format_qgc_params,
    format_value,
    parse_qgc_params,
)

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy" / "px4-params.txt"


# --------------------------------------------------------------------------- codec
def test_qgc_params_round_trip_and_types() -> None:
    entries = [
        ParamEntry("MC_ROLL_P", 6.97, REAL32),
        ParamEntry("SER_TEL2_BAUD", 921600, INT32),
        ParamEntry("EKF2_EV_POS_Z", -0.12, REAL32),
    ]
    text = format_qgc_params(entries, ["a comment"])
    assert text.splitlines()[1] == "# Vehicle-Id Component-Id Name Value Type"
    assert "1\t1\tMC_ROLL_P\t6.97\t9" in text.splitlines()
    back = parse_qgc_params(text)
    assert [(e.name, e.type) for e in back] == [(e.name, e.type) for e in entries]
    assert isinstance(back[1].value, int) and back[1].value == 921600
    assert back[2].value == pytest.approx(-0.12)


def test_float32_values_are_written_as_the_shortest_text_that_reads_back() -> None:
    assert format_value(0.1, REAL32) == "0.1"
    assert format_value(0.0193, REAL32) == "0.0193"
    assert format_value(5, INT32) == "5"


@pytest.mark.parametrize(
    ("line", "why"),
    [
        ("MC_ROLL_P 6.97", "5 tab-separated columns"),
        ("1\t1\tMC_ROLL_P\tfast\t9", "not a number"),
        ("1\t1\tCOM_OBL_RC_ACT\t4.5\t6", "not an integer"),
        ("1\t1\tMC_ROLL_P\t1\t42", "unknown MAV_PARAM_TYPE"),
        ("1\t1\tA_NAME_LONGER_THAN_16\t1\t9", "1–16 ASCII"),
        ("1\t1\tMC_ROLL_P\tnan\t9", "not finite"),
    ],
)
def test_bad_lines_are_config_errors_with_their_line_number(line: str, why: str) -> None:
    with pytest.raises(ConfigError, match=f"line 2: .*{why}"):
        parse_qgc_params("# header\n" + line + "\n")


def test_a_name_twice_is_refused() -> None:
    with pytest.raises(ConfigError, match="twice"):
        parse_qgc_params("1\t1\tMC_ROLL_P\t1\t9\n1\t1\tMC_ROLL_P\t2\t9\n")


def test_the_deployed_file_is_qgc_format_and_its_mavproxy_export_loads_in_mavparm(
    tmp_path: Path,
) -> None:
    from pymavlink.mavparm import MAVParmDict

    entries = parse_qgc_params(DEPLOY.read_text())
    assert len(entries) >= 30
    # every non-comment line has QGroundControl's five tab-separated columns
    for line in DEPLOY.read_text().splitlines():
        if line and not line.startswith("#"):
            assert len(line.split("\t")) == 5, line
    out = tmp_path / "px4.parm"
    out.write_text(format_mavproxy(entries))
    d = MAVParmDict()
    assert d.load(str(out))
    assert {k: d[k] for k in d} == pytest.approx({e.name: float(e.value) for e in entries})
    # the QGC file itself is what MAVProxy cannot read (NAME VALUE lines only)
    d2 = MAVParmDict()
    d2.load(str(DEPLOY))
    assert len(d2) == 0


def test_compare_statuses() -> None:
    from bridge.app.px4params import Status, compare

    entries = [
        ParamEntry("A", 0.1, REAL32),
        ParamEntry("B", 4, INT32),
        ParamEntry("C", 1.0, REAL32),
        ParamEntry("D", 2, INT32),
    ]
    f32_of_0_1 = 0.10000000149011612  # what a PARAM_VALUE carries for 0.1
    rows = compare(entries, {"A": f32_of_0_1, "B": 5, "C": 1}, {"A": 9, "B": 6, "C": 6})
    assert [r.status for r in rows] == [Status.OK, Status.DIFFERS, Status.TYPE, Status.MISSING]


# --------------------------------------------------------------------------- against the SITL FC
@pytest.fixture
def sitl_fc(tmp_path: Path) -> Iterator[tuple[Any, Path]]:
    """The SITL FC (stand-in physics) on the wall clock in a thread, and a bridge config whose
    [vehicle] listens where the FC sends."""
    from sim.fc.rig import FcRig, free_udp_port

    port = free_udp_port()
    rig = FcRig(client_port=port)
    stop = threading.Event()
    th = threading.Thread(target=rig.run_realtime, args=(600.0, stop), daemon=True)
    th.start()
    cfg = tmp_path / "fc.toml"
    cfg.write_text(
        f'[vehicle]\nbackend = "pymavlink"\nurl = "udpin:127.0.0.1:{port}"\nsigning = false\n'
    )
    try:
        yield rig, cfg
    finally:
        stop.set()
        th.join(timeout=30)
        rig.close()


def _cli(*args: str, stdin: str = "") -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "bridge.cli", "px4-params", *args],
        input=stdin, capture_output=True, text=True, timeout=300, cwd=ROOT, env=env,
    )  # fmt: skip


def _row(out: str, name: str) -> str:
    return next(ln for ln in out.splitlines() if ln.startswith(name + " "))


@pytest.mark.timeout(600)  # liveness bound: four console-script runs on a loaded machine
def test_check_then_apply_against_the_sitl_fc(sitl_fc: tuple[Any, Path], tmp_path: Path) -> None:
    rig, cfg = sitl_fc
    params = rig.fc.params
    assert params.get("EKF2_EVP_NOISE") == pytest.approx(0.1)  # the FC's default, not the file's
    # a file that also names a parameter the FC lacks and one of the wrong type
    extra = tmp_path / "extra.params"
    extra.write_text(DEPLOY.read_text() + "1\t1\tNO_SUCH_PARAM\t1\t9\n" + "1\t1\tMC_AT_EN\t1\t9\n")
    r = _cli("check", "--config", str(cfg), "--params", str(extra))
    assert r.returncode == 1, r.stdout + r.stderr
    assert _row(r.stdout, "EKF2_EVP_NOISE").split()[1:4] == ["0.02", "0.1", "differs"]
    assert "not on FC" in _row(r.stdout, "NO_SUCH_PARAM")
    assert "type differs (file REAL32, FC INT32)" in _row(r.stdout, "MC_AT_EN")
    assert _row(r.stdout, "MC_ROLL_P").split()[3] == "ok"

    # no confirmation: nothing changes
    r = _cli("apply", "--config", str(cfg), "--params", str(DEPLOY), stdin="n\n")
    assert r.returncode == 1 and "not applied" in r.stdout, r.stdout + r.stderr
    assert params.get("EKF2_EVP_NOISE") == pytest.approx(0.1)

    r = _cli("apply", "--config", str(cfg), "--params", str(DEPLOY), "--yes")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "set EKF2_EVP_NOISE = 0.02" in r.stdout and "verified" in r.stdout
    assert params.get("EKF2_EVP_NOISE") == pytest.approx(0.02, rel=1e-6)
    assert params.get("MPC_THR_HOVER") == pytest.approx(0.37, rel=1e-6)

    r = _cli("check", "--config", str(cfg), "--params", str(DEPLOY))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "do not" in r.stdout.splitlines()[-1] and " 0 do not" in r.stdout


def test_user_errors_are_one_line(tmp_path: Path) -> None:
    r = _cli("check", "--config", str(tmp_path / "nope.toml"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    bad = tmp_path / "bad.params"
    bad.write_text("MC_ROLL_P 1\n")
    r = _cli("export", "--params", str(bad))
    assert r.returncode == 2 and "line 1" in r.stderr and "Traceback" not in r.stderr
    cfg = tmp_path / "fc.toml"
    cfg.write_text('[vehicle]\nurl = "udpin:127.0.0.1:9"\nsigning = false\n')
    r = _cli("check", "--config", str(cfg), "--timeout", "0.5")
    assert r.returncode == 2 and "FC link" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def _mavproxy() -> str | None:
    import shutil

    here = Path(sys.executable).parent / "mavproxy.py"
    return str(here) if here.exists() else shutil.which("mavproxy.py")


@pytest.mark.timeout(600)
def test_mavproxy_loads_the_exported_file_into_the_sitl_fc(
    sitl_fc: tuple[Any, Path], tmp_path: Path
) -> None:
    """MAVProxy as a second, independent client: it fetches the FC's parameters and its
    ``param load`` sets the export of the deployed file (the QGC file itself it refuses line by
    line)."""
    import queue
    import time

    exe = _mavproxy()
    if exe is None:
        pytest.skip("MAVProxy is not installed (pip install mavproxy)")
    rig, cfg = sitl_fc
    port = cfg.read_text().split("udpin:127.0.0.1:")[1].split('"')[0]
    parm = tmp_path / "px4.parm"
    r = _cli("export", "--format", "mavproxy", "--params", str(DEPLOY), "--out", str(parm))
    assert r.returncode == 0, r.stderr
    proc = subprocess.Popen(
        [exe, f"--master=udpin:127.0.0.1:{port}", "--nowait", f"--state-basedir={tmp_path}"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        cwd=tmp_path,
    )  # fmt: skip
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(
        target=lambda: [lines.put(ln) for ln in proc.stdout or []], daemon=True
    ).start()

    def wait_for(text: str, liveness_s: float = 120.0) -> str:
        t_end = time.monotonic() + liveness_s
        while time.monotonic() < t_end:
            try:
                ln = lines.get(timeout=0.5)
            except queue.Empty:
                continue
            if text in ln:
                return ln
        raise AssertionError(f"MAVProxy never printed {text!r}")

    try:
        assert proc.stdin is not None
        wait_for("Received")  # its parameter fetch: "Received N parameters"
        proc.stdin.write(f"param load {DEPLOY}\n")
        proc.stdin.flush()
        assert "Loaded 0 parameters" in wait_for("Loaded")  # the QGC columns: "Invalid line"
        proc.stdin.write(f"param load {parm}\n")
        proc.stdin.flush()
        n = len(parse_qgc_params(DEPLOY.read_text()))
        assert f"Loaded {n} parameters" in wait_for("Loaded")
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert rig.fc.params.get("EKF2_EVP_NOISE") == pytest.approx(0.02, rel=1e-6)
