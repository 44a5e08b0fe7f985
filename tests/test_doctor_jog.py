"""``aerograsp doctor --jog``: each joint jogged by a few degrees and back over the SITL servo
chain on a real pty (the world's chain: the arm model's limits as mechanical stops, stowed), with
the config's calibration; a flipped ``directions`` entry on a joint resting off centre fails that
joint's row, and only that one. The pure pieces: the jog's direction and its verdicts."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from arm_helpers import running

from bridge.app import config as cfgmod
from bridge.app.doctor import (
    JOG_MARGIN_RAD,
    JointCal,
    Verdict,
    jog_servos,
    jog_step,
    jog_verdict,
    range_check,
)
from bridge.core.arm_model import Q_STOW, ArmModel
from drivers.arm.dynamixel import control_table as ct
from sim.servos import ServoChain, ServoChainThread

ROOT = Path(__file__).resolve().parents[1]
STEP = math.radians(3.0)
CAL = JointCal(1.0, 0.0, math.radians(-10.0), math.radians(150.0))


def test_the_jog_turns_away_from_the_nearer_limit() -> None:
    assert jog_step(0.0, CAL, STEP) == STEP
    near_top = CAL.q_max_rad - JOG_MARGIN_RAD - 0.5 * STEP
    assert jog_step(near_top, CAL, STEP) == -STEP
    tight = JointCal(1.0, 0.0, -0.01, 0.01)
    assert jog_step(0.0, tight, STEP) is None


def test_the_calibration_maps_both_ways() -> None:
    flipped = JointCal(-1.0, 0.2, -1.0, 1.0)
    assert flipped.q_of(flipped.servo_of(0.3)) == pytest.approx(0.3)
    assert flipped.servo_of(0.3) == pytest.approx(-0.1)


def test_jog_verdicts() -> None:
    ok = jog_verdict("j", 0.0, STEP, STEP + 0.001, 0.0005)
    assert ok.verdict is Verdict.PASS
    assert jog_verdict("j", 0.0, STEP, -STEP, 0.0).verdict is Verdict.FAIL  # the other way
    assert jog_verdict("j", 0.0, STEP, 0.0, 0.0).verdict is Verdict.FAIL  # did not move
    assert jog_verdict("j", 0.0, STEP, 0.5 * STEP, 0.0).verdict is Verdict.FAIL  # short
    assert jog_verdict("j", 0.0, STEP, STEP, 0.5 * STEP).verdict is Verdict.FAIL  # no return
    assert jog_verdict("j", 0.0, STEP, None, None).verdict is Verdict.FAIL
    assert range_check("j", 3, math.radians(146.0), CAL) is None
    bad = range_check("j", 3, math.radians(-146.0), CAL)
    assert bad is not None and bad.verdict is Verdict.FAIL and "directions[3]" in bad.detail


@pytest.fixture
def chain() -> Iterator[ServoChain]:
    """The SITL world's chain: the arm model's limits as the servos' stops, stowed."""
    arm = ArmModel.load()
    c = ServoChain(q_min=arm.q_lower, q_max=arm.q_upper, initial_q=Q_STOW)
    with running(ServoChainThread(c)):
        yield c


def _cfg(port: str, directions: list[int]) -> cfgmod.Config:
    return cfgmod.from_dict({"arm": {"port": port, "directions": directions}})


def _rows(cfg: cfgmod.Config) -> dict[int, tuple[Verdict, str]]:
    rows = jog_servos(cfg, 3.0)
    assert [r.item for r in rows] == [f"jog joint {k} (servo {k})" for k in range(1, 8)], rows
    return {k + 1: (r.verdict, r.detail) for k, r in enumerate(rows)}


@pytest.mark.timeout(180)
def test_jog_passes_on_the_chain_and_leaves_it_as_found(chain: ServoChain) -> None:
    before = np.asarray(chain.joint_positions(), dtype=float)
    modes = [s.mode for s in chain.joints]
    rows = _rows(_cfg(chain.port, [1] * 7))
    for k, (verdict, detail) in rows.items():
        assert verdict is Verdict.PASS, (k, detail)
    # joint 4 rests 4° below its 150° limit: it is jogged down, the others up
    assert "jog -3.0°" in rows[4][1] and all("jog +3.0°" in rows[k][1] for k in rows if k != 4)
    np.testing.assert_allclose(chain.joint_positions(), before, atol=math.radians(0.5))
    assert [s.mode for s in chain.joints] == modes
    assert not any(chain.torque_enabled()[:7])  # torque as found (off)
    assert all(s.get("profile_velocity") == 0 for s in chain.joints)


@pytest.mark.timeout(180)
def test_a_flipped_direction_fails_that_joint_only(chain: ServoChain) -> None:
    flipped = [1, 1, 1, -1, 1, 1, 1]  # joint 4 rests at 146° of [-10°, 150°]: reads -146°
    before = np.asarray(chain.joint_positions(), dtype=float)
    rows = _rows(_cfg(chain.port, flipped))
    verdict, detail = rows[4]
    assert verdict is Verdict.FAIL and "directions[3]" in detail and "not jogged" in detail
    assert all(rows[k][0] is Verdict.PASS for k in rows if k != 4), rows
    assert chain.joint_positions()[3] == pytest.approx(before[3], abs=1e-6)  # never moved


@pytest.mark.timeout(180)
def test_a_joint_that_does_not_move_fails(chain: ServoChain) -> None:
    # the servo's own position limits (EEPROM) exclude the jog's goal: it is not sent
    s = chain.joints[2]
    s.set_u("max_position_limit", ct.POS_ZERO + 5)
    rows = _rows(_cfg(chain.port, [1] * 7))
    assert rows[3][0] is Verdict.FAIL and "position limits" in rows[3][1], rows[3]
    assert rows[2][0] is Verdict.PASS


@pytest.mark.timeout(180)
def test_the_operator_saying_it_turned_the_other_way_fails_the_row(chain: ServoChain) -> None:
    asked: list[str] = []

    def no(prompt: str) -> bool:
        asked.append(prompt)
        return False

    rows = jog_servos(_cfg(chain.port, [1] * 7), 3.0, ask=no)
    # joint 4 rests near its +150° limit: it turns towards -10°
    assert len(asked) == 7 and "-10° limit" in asked[3] and "+90° limit" in asked[0], asked
    assert all(r.verdict is Verdict.FAIL and "flip arm.directions" in r.detail for r in rows)


def test_jog_not_confirmed_moves_nothing(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text('[arm]\nport = "/dev/null-no-such-bus"\n')
    r = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "doctor", "--config", str(cfg), "--jog"],
        input="n\n", capture_output=True, text=True, timeout=120, cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )  # fmt: skip
    assert r.returncode == 2, r.stdout + r.stderr
    assert "not confirmed, nothing moved" in r.stderr and "Traceback" not in r.stderr
