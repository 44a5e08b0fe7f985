"""Config: defaults load, bad values are rejected with the key named, files round-trip."""

import pytest

from bridge.app import config as C
from bridge.errors import ConfigError


def test_defaults_are_valid():
    cfg = C.from_dict({})
    assert cfg.failsafe.mocap_stale_s == 0.1
    assert cfg.vehicle.backend == "pymavlink"


@pytest.mark.parametrize(
    ("table", "needle"),
    [
        ({"vehicle": {"bakend": "x"}}, "vehicle: unknown key(s) bakend"),
        ({"vehicle": {"backend": "ardupilot"}}, "vehicle.backend"),
        ({"control": {"pos_kp": [1, 2]}}, "control.pos_kp: must have 3 elements"),
        ({"safe_space": {"l_min_m": -1}}, "safe_space.l_min_m: must be > 0"),
        ({"safe_space": {"l_min_m": 0.9, "l_max_m": 0.8}}, "safe_space.l_max_m"),
        ({"arm": {"directions": [1, 1, 1, 1, 1, 1, 2]}}, "arm.directions"),
        ({"vehicle": {"setpoint_rate_hz": "fast"}}, "vehicle.setpoint_rate_hz: must be a number"),
        ({"control": {"compensation": 1}}, "control.compensation: must be true or false"),
        ({"failsafe": {"geofence_min_I": [0, 0, 0], "geofence_max_I": [1, -1, 1]}}, "geofence"),
        ({"nonsense": {}}, "top level: unknown key(s) nonsense"),
    ],
)
def test_bad_values_name_the_key(table, needle):
    with pytest.raises(ConfigError) as e:
        C.from_dict(table)
    assert needle in str(e.value)


def test_load_file_and_errors(tmp_path):
    p = tmp_path / "a.toml"
    p.write_text('[vehicle]\nurl = "udpin:127.0.0.1:15000"\n[safe_space]\nl_min_m = 0.5\n')
    cfg = C.load(p)
    assert cfg.vehicle.url.endswith("15000") and cfg.safe_space.l_min_m == 0.5
    p.write_text("[vehicle\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        C.load(p)
    with pytest.raises(ConfigError, match="cannot read"):
        C.load(tmp_path / "missing.toml")


def test_to_dict_round_trip():
    cfg = C.from_dict({"mission": {"takeoff_altitude_m": 2.0}})
    assert C.from_dict(C.to_dict(cfg)) == cfg


def test_shipped_configs_are_valid():
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent / "deploy"
    nuc = C.load(root / "nuc.toml")
    assert nuc.vehicle.url == "/dev/pixhawk" and nuc.mocap.mode == "client"
    sitl = C.load(root / "sitl.toml")
    assert sitl.vehicle.url.startswith("udpin:127.0.0.1")
    assert all("127.0.0.1" in ep for ep in sitl.mocap.connect)
