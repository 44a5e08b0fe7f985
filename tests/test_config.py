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
        ({"safe_space": {"l_min_m": -1}}, "safe_space.l_min_m: must be in (0, 3], got -1"),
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


# ---------------------------------------------------------------------- refusing unsafe values


@pytest.mark.parametrize(
    ("table", "needle"),
    [
        ({"failsafe": {"descent_rate_mps": -5}}, "failsafe.descent_rate_mps: must be in (0, 2]"),
        ({"failsafe": {"descent_rate_mps": 0}}, "failsafe.descent_rate_mps"),
        ({"failsafe": {"fc_link_timeout_s": 0}}, "failsafe.fc_link_timeout_s: must be in (0"),
        ({"failsafe": {"low_battery_fraction": -3}}, "failsafe.low_battery_fraction"),
        ({"failsafe": {"low_battery_fraction": 1.0}}, "failsafe.low_battery_fraction"),
        (
            {"failsafe": {"geofence_min_I": [-1e9, -1e9, -1e9], "geofence_max_I": [1e9, 1e9, 1e9]}},
            "failsafe.geofence_min_I[0]: must be in [-500, 500]",
        ),
        (
            {"failsafe": {"geofence_min_I": [1, 1, 1], "geofence_max_I": [-1, -1, -1]}},
            "failsafe.geofence_max_I",
        ),
        ({"failsafe": {"mocap_stale_s": 30}}, "failsafe.mocap_stale_s"),
        ({"failsafe": {"max_tilt_deg": 20}}, "failsafe.max_tilt_deg: must exceed control"),
        ({"telemetry": {"rate_hz": 0}}, "telemetry.rate_hz: must be in [1, 100]"),
        ({"telemetry": {"command_key": "aerograsp/**"}}, "telemetry.command_key"),
        ({"arm": {"gripper_id": 999}}, "arm.gripper_id: must be in [0, 252], got 999"),
        ({"arm": {"gripper_id": 3}}, "arm.gripper_id: 3 is also a joint's id"),
        ({"arm": {"joint_ids": [1, 2, 3, 4, 5, 6, 6]}}, "arm.joint_ids: must be distinct"),
        ({"arm": {"joint_ids": [1, 2, 3, 4, 5, 6, 254]}}, "arm.joint_ids[6]"),
        ({"arm": {"baud": 12345}}, "arm.baud: must be one of"),
        ({"arm": {"watchdog_ms": 0}}, "arm.watchdog_ms"),
        ({"vehicle": {"url": "udpin:127.0.0.1:99999"}}, "vehicle.url"),
        ({"vehicle": {"heartbeat_timeout_s": 0.5}}, "vehicle.heartbeat_timeout_s"),
        ({"vehicle": {"backend": "mavsdk"}}, "vehicle.signing: the mavsdk backend cannot sign"),
        ({"mocap": {"connect": ["127.0.0.1:7447"]}}, "mocap.connect[0]"),
        ({"mocap": {"vehicle_body": "a/b"}}, "mocap.vehicle_body"),
        ({"mocap": {"max_latency_s": 5}}, "mocap.max_latency_s"),
        ({"mission": {"min_battery_fraction": 0.1}}, "mission.min_battery_fraction: must exceed"),
        ({"control": {"pos_kp": [1, -1, 1]}}, "control.pos_kp[1]: must be in (0, 10]"),
        ({"control": {"max_speed_mps": 1e6}}, "control.max_speed_mps"),
        ({"vehicle": {"baud": 10**400}}, "vehicle.baud: must be in [9600, 3000000], got <huge"),
        ({"vehicle": {"hover_thrust": 10**400}}, "vehicle.hover_thrust: must be finite"),
    ],
)
def test_unsafe_values_are_refused(table, needle):
    with pytest.raises(ConfigError) as e:
        C.from_dict(table)
    assert needle in str(e.value)
    assert "\n" not in str(e.value)


def test_mavsdk_without_signing_is_accepted():
    cfg = C.from_dict({"vehicle": {"backend": "mavsdk", "signing": False}})
    assert cfg.vehicle.backend == "mavsdk" and not cfg.vehicle.signing


def test_every_key_declares_unit_range_and_source():
    import dataclasses

    for name, cls in C.sections():
        for f in dataclasses.fields(cls):
            s = C.spec_of(f)
            assert s is not None, f"{name}.{f.name}"
            assert s.meaning, f"{name}.{f.name} has no meaning"
            if f.type not in ("bool",):  # a bool's type is its range
                assert s.describe(), f"{name}.{f.name} has no range check"
            assert s.problem(f.default) is None, f"{name}.{f.name}: default out of range"


def test_docs_key_reference_is_generated_from_the_schema():
    from pathlib import Path

    doc = (Path(__file__).resolve().parent.parent / "docs" / "config.md").read_text()
    assert C.reference_markdown() in doc, "regenerate: python -m bridge.app.config"


def test_only_config_errors_escape_the_loader_for_hostile_toml():
    for text in (
        "a = " + "[" * 5000 + "]" * 5000,  # RecursionError inside tomllib
        "[vehicle]\nbaud = " + "9" * 5000,  # past Python's int digit limit: ValueError
        "[control]\nmax_speed_mps = " + "9" * 400,  # OverflowError from math.isfinite
        '[mocap]\nvehicle_body = "' + "x" * 100_000 + '"',
        '["bad\\nkey"]\nx = 1',
    ):
        with pytest.raises(ConfigError) as e:
            C.from_bytes(text.encode())
        assert "\n" not in str(e.value) and len(str(e.value)) < 1000


def _fuzz_module():
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "bench" / "fuzz_config.py"
    spec = importlib.util.spec_from_file_location("fuzz_config", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_config"] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_fuzzed_configs_raise_only_config_errors():
    """3,000 cases of bench/fuzz_config.py (which runs 10⁶ the same way)."""
    t = _fuzz_module().run(seed=11, n=3000)
    assert not t.untyped and t.multiline == 0, (dict(t.untyped), t.first_untyped)
    assert t.config_errors > 2000 and t.accepted > 0  # both outcomes were exercised


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_toml_scalars = st.one_of(
    st.integers(), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=30),
    st.booleans(), st.integers(min_value=-(10**500), max_value=10**500),
)  # fmt: skip


def _toml(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return (
            "nan"
            if v != v
            else ("inf" if v == float("inf") else "-inf" if v == -float("inf") else repr(v))
        )
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        import json

        return json.dumps(v)
    return "[" + ", ".join(_toml(x) for x in v) + "]"


@settings(max_examples=300, deadline=None)
@given(
    section=st.sampled_from([n for n, _ in C.sections()]),
    key_index=st.integers(0, 20),
    value=st.one_of(_toml_scalars, st.lists(_toml_scalars, max_size=9)),
)
def test_any_value_for_any_key_is_a_config_or_a_config_error(section, key_index, value):
    import dataclasses

    cls = dict(C.sections())[section]
    names = [f.name for f in dataclasses.fields(cls)]
    text = f"[{section}]\n{names[key_index % len(names)]} = {_toml(value)}\n"
    try:
        C.from_bytes(text.encode())
    except ConfigError as e:
        assert "\n" not in str(e)
