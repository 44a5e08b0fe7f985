"""MAVLink signing keys: the key file's rules, `aerograsp keys`, and a signed bridge config.

Provisioning runs over real loopback UDP against the fake autopilot of the contract suite,
which takes SETUP_SIGNING the way PX4 does (store the key, sign, refuse unsigned input).
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
from pathlib import Path

import pytest
from test_vehicle_contract import FakeAutopilot, free_udp_port, run_async, wait_until

from bridge.app import config as C
from bridge.app.keys import main as keys_main
from bridge.app.keys import provision
from bridge.errors import ConfigError, DeviceTimeout
from drivers.vehicle import signing
from drivers.vehicle.pymavlink_backend import PymavlinkVehicle

ROOT = Path(__file__).resolve().parent.parent


def test_new_key_file_is_0600_and_reads_back(tmp_path: Path) -> None:
    p = tmp_path / "k.key"
    assert keys_main(["new", "--out", str(p)]) == 0
    assert os.stat(p).st_mode & 0o777 == 0o600
    key = signing.read_key_file(p)
    assert len(key) == 32 and p.read_text().strip() == key.hex()
    assert keys_main(["new", "--out", str(p)]) == 2  # never over an existing key
    assert signing.read_key_file(p) == key
    os.chmod(p, 0o644)
    assert keys_main(["new", "--out", str(p), "--force"]) == 0
    assert os.stat(p).st_mode & 0o777 == 0o600 and signing.read_key_file(p) != key


@pytest.mark.parametrize("mode", [0o644, 0o604, 0o640, 0o660, 0o666])
def test_a_key_others_can_read_is_refused(tmp_path: Path, mode: int) -> None:
    p = tmp_path / "k.key"
    signing.write_key_file(p, bytes(range(32)))
    os.chmod(p, mode)
    with pytest.raises(ConfigError, match="group or others"):
        signing.read_key_file(p)


@pytest.mark.parametrize("text", ["", "00" * 31, "zz" * 32, "00" * 33, "\xff"])
def test_a_malformed_key_is_refused(tmp_path: Path, text: str) -> None:
    p = tmp_path / "k.key"
    p.write_bytes(text.encode("latin-1"))
    os.chmod(p, 0o600)
    with pytest.raises(ConfigError):
        signing.read_key_file(p)
    with pytest.raises(ConfigError, match="No such file"):
        signing.read_key_file(tmp_path / "missing.key")


def _run_check(cfg: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "bridge.cli", "run", "--config", str(cfg), "--check"],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip


def test_check_reports_config_and_key_errors_in_one_line(tmp_path: Path) -> None:
    key = tmp_path / "k.key"
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[vehicle]\nsigning_key_file = "{key}"\n[failsafe]\ndescent_rate_mps = -5\n')
    r = _run_check(cfg)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stdout + r.stderr
    assert "failsafe.descent_rate_mps: must be in (0, 2], got -5.0" in r.stderr
    cfg.write_text(f'[vehicle]\nsigning_key_file = "{key}"\n')
    r = _run_check(cfg)  # the key file does not exist yet
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "aerograsp keys new" in r.stderr
    signing.write_key_file(key, signing.new_key())
    os.chmod(key, 0o644)
    r = _run_check(cfg)
    assert r.returncode == 2 and "chmod 600" in r.stderr, r.stderr
    os.chmod(key, 0o600)
    r = _run_check(cfg)
    assert r.returncode == 0 and "valid" in r.stdout, r.stdout + r.stderr


def test_shipped_hardware_config_signs_with_a_key_file() -> None:
    nuc = C.load(ROOT / "deploy" / "nuc.toml")
    assert nuc.vehicle.signing and nuc.vehicle.signing_key_file.startswith("/etc/aerograsp/")
    assert C.from_dict({}).vehicle.signing  # on by default


def test_mavsdk_backend_refuses_a_signing_key() -> None:
    from drivers.vehicle.mavsdk_backend import MavsdkVehicle

    with pytest.raises(ConfigError, match="signing"):
        MavsdkVehicle(signing_key=bytes(32))


@pytest.mark.timeout(30)
@run_async
async def test_provision_then_fly_signed() -> None:
    """`keys provision` puts the key on an unsigned FC; afterwards a bridge without the key
    cannot arm it and the signed one can."""
    key = signing.new_key()
    port = free_udp_port()
    fake = FakeAutopilot()
    await fake.start_udp(("127.0.0.1", port))
    try:
        sysid, compid = await provision(f"udpin:127.0.0.1:{port}", key, timeout_s=3.0)
        assert (sysid, compid) == (1, 1)
        assert fake.mav.signing.secret_key == key and fake.count("SETUP_SIGNING") >= 1
        await asyncio.sleep(0.3)  # the provisioning link's port is free again
        # a bridge without the key hears the FC (it checks no signatures) but cannot command it
        unsigned = PymavlinkVehicle(url=f"udpin:127.0.0.1:{port}", command_retries=1)
        try:
            await unsigned.connect(timeout=3.0)
            with pytest.raises(DeviceTimeout):
                await unsigned.arm()
            assert not fake.armed
        finally:
            await unsigned.close()
        await asyncio.sleep(0.3)
        veh = PymavlinkVehicle(url=f"udpin:127.0.0.1:{port}", signing_key=key)
        try:
            await veh.connect(timeout=3.0)
            await veh.arm()
            assert fake.armed and veh.link.counters.rx_unsigned == 0
        finally:
            await veh.close()
        await asyncio.sleep(0.1)  # the socket closes on the next loop turns
        # a second provisioning needs the current key
        with pytest.raises(DeviceTimeout):
            await provision(f"udpin:127.0.0.1:{port}", signing.new_key(), timeout_s=0.7)
        await asyncio.sleep(0.1)
        new = signing.new_key()
        await provision(f"udpin:127.0.0.1:{port}", new, old_key=key, timeout_s=3.0)
        await wait_until(lambda: fake.mav.signing.secret_key == new, 1.0, "the new key")
    finally:
        await fake.stop()
