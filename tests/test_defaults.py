"""One set of defaults: the config schema is the source; the laws' parameter classes are built
from it and the drivers build themselves from their sections, so no second default can drift."""

import dataclasses
import inspect
import math

import pytest

from bridge.app.config import (
    ArmConfig,
    ControlConfig,
    FailsafeConfig,
    VehicleConfig,
    from_dict,
    to_dict,
)
from bridge.app.control_stack import ControlStack, path_generator_params, position_control_params
from bridge.app.failsafe import FailsafeThresholds, config_value
from bridge.app.lifecycle import LANDED_ALTITUDE_M, LANDED_MARGIN_M
from bridge.core.hover_thrust import HoverThrustParams
from bridge.core.params import HexParams
from bridge.core.pathgen import PathGeneratorParams
from bridge.core.position_control import PositionControlParams
from bridge.errors import ConfigError
from drivers import registry
from drivers.arm.settings import ARM_DEFAULTS
from drivers.mocap.base import MOCAP_STALE_S

#: PositionControlParams field ← [control] key (the tilt converted from degrees)
_OUTER_LOOP = {
    "k_p": "pos_kp",
    "k_pv": "vel_kp",
    "k_iv": "vel_ki",
    "k_dv": "vel_kd",
    "v_max_xy": "max_speed_mps",
    "tilt_max": "max_tilt_deg",
}


def _no_default(cls: type, name: str) -> bool:
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def _defaults(fn: object) -> dict[str, object]:
    sig = inspect.signature(fn)  # type: ignore[arg-type]
    return {n: p.default for n, p in sig.parameters.items() if p.default is not p.empty}


def test_the_outer_loop_has_no_defaults_of_its_own_for_what_the_config_sets():
    for name in _OUTER_LOOP:
        assert _no_default(PositionControlParams, name), name


def test_the_outer_loop_is_built_from_control_as_the_service_flies_it():
    c = ControlConfig()
    p = position_control_params(c)
    for name, key in _OUTER_LOOP.items():
        want = getattr(c, key)
        assert getattr(p, name) == (math.radians(want) if key == "max_tilt_deg" else want), name
    assert p.k_pv == (3.0, 3.0, 4.0) and p.tilt_max == math.radians(30.0)  # today's flying values
    assert p.compensation is c.compensation
    assert position_control_params(c, compensation=False).compensation is False


@pytest.fixture(scope="module")
def stack() -> ControlStack:
    return ControlStack(from_dict({}))


def test_the_yaw_limits_have_no_defaults_of_their_own_and_come_from_control(stack):
    assert _no_default(PathGeneratorParams, "yaw_rate_max")
    assert _no_default(PathGeneratorParams, "yaw_accel_max")
    c = ControlConfig()
    p = path_generator_params(c)
    assert p.yaw_rate_max == math.radians(c.yaw_rate_max_deg_s)
    assert p.yaw_accel_max == math.radians(c.yaw_accel_max_deg_s2)
    assert (c.yaw_rate_max_deg_s, c.yaw_accel_max_deg_s2) == (200.0, 45.0)  # today's values
    assert stack.path.params == p
    other = from_dict({"control": {"yaw_rate_max_deg_s": 90.0, "yaw_accel_max_deg_s2": 30.0}})
    assert ControlStack(other).path.params == path_generator_params(other.control)


def test_the_hover_thrust_seed_is_the_vehicle_sections(stack):
    assert _no_default(HoverThrustParams, "hover_thrust_init")
    v = VehicleConfig()
    assert stack.hover.params.hover_thrust_init == v.hover_thrust == 0.37
    assert stack.hover.estimate.hover_thrust == v.hover_thrust
    assert stack.thrust.hover_thrust == v.hover_thrust


def test_the_failsafe_thresholds_are_the_failsafe_section_field_by_field():
    names = {f.name for f in dataclasses.fields(FailsafeConfig)}
    for f in dataclasses.fields(FailsafeThresholds):
        key = f.name.removesuffix("_rad") + "_deg" if f.name.endswith("_rad") else f.name
        assert key in names, f"FailsafeThresholds.{f.name} has no [failsafe] key {key}"
    assert _no_default(FailsafeThresholds, "mocap_stale_s")
    # every threshold follows its key: a config with each of them changed
    d = to_dict(FailsafeConfig())
    changed = {
        "mocap_stale_s": 0.3, "fc_link_timeout_s": 2.0, "arm_silent_s": 0.5, "target_lost_s": 1.0,
        "geofence_min_I": [-5.0, -4.0, -3.0], "geofence_max_I": [4.0, 5.0, 0.25],
        "max_tilt_deg": 50.0, "max_tracking_error_m": 2.5, "low_battery_fraction": 0.1,
    }  # fmt: skip
    assert {f.name.removesuffix("_rad") + ("_deg" if f.name.endswith("_rad") else "")
            for f in dataclasses.fields(FailsafeThresholds)} == set(changed)  # fmt: skip
    d.update(changed)
    fs = from_dict({"failsafe": d, "mission": {"min_battery_fraction": 0.3}}).failsafe
    th = FailsafeThresholds.from_config(fs)
    for f in dataclasses.fields(FailsafeThresholds):
        assert getattr(th, f.name) == config_value(fs, f.name), f.name
    assert th.max_tilt_rad == math.radians(50.0) and th.geofence_min_I == (-5.0, -4.0, -3.0)
    assert FailsafeThresholds.from_config() == FailsafeThresholds.from_config(FailsafeConfig())


def test_the_landed_height_is_the_gear_height_plus_a_named_margin(stack):
    gear = max(c[2] for c in HexParams().gear_contacts_B)
    assert HexParams().gear_height_m == gear == 0.30
    assert gear + LANDED_MARGIN_M == LANDED_ALTITUDE_M
    assert pytest.approx(0.45) == LANDED_ALTITUDE_M
    assert stack._gear_height_m == gear


def test_the_mocap_stale_time_is_the_failsafe_sections():
    cls = registry.lookup("mocap", "zenoh")
    assert FailsafeConfig().mocap_stale_s == MOCAP_STALE_S == 0.1
    assert _defaults(cls.__init__)["stale_after_s"] == MOCAP_STALE_S
    assert _defaults(cls.from_config)["stale_after_s"] == MOCAP_STALE_S


def test_arm_defaults_are_one_table():
    a = ArmConfig()
    for key in ("joint_ids", "gripper_id", "baud", "watchdog_ms", "can_channel", "can_interface"):
        assert getattr(a, key) == getattr(ARM_DEFAULTS, key), key
    can = _defaults(registry.lookup("arm", "can").__init__)
    assert (can["channel"], can["interface"]) == (a.can_channel, a.can_interface)
    assert (can["channel"], can["interface"]) == ("can0", "socketcan")  # the vehicle's bus
    assert tuple(can["motor_ids"]) == a.joint_ids and can["gripper_id"] == a.gripper_id


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
def test_vehicle_backend_defaults_are_the_config_defaults(backend):
    cls = registry.lookup("vehicle", backend)
    d = _defaults(cls.__init__)
    v = VehicleConfig()
    shared = ["baud", "setpoint_rate_hz", "vision_rate_hz", "heartbeat_timeout_s", "hover_thrust"]
    if backend == "pymavlink":
        shared += ["url", "signing_link_id"]
    for key in shared:
        assert d[key] == getattr(v, key), key
    assert v.heartbeat_timeout_s == 2.5


def test_dynamixel_defaults_are_the_config_defaults():
    d = _defaults(registry.lookup("arm", "dynamixel").__init__)
    a = ArmConfig()
    assert d["baudrate"] == a.baud
    assert tuple(d["joint_ids"]) == a.joint_ids and d["gripper_id"] == a.gripper_id
    assert d["watchdog_s"] * 1000.0 == a.watchdog_ms


def test_each_backend_builds_itself_from_its_section():
    cfg = from_dict({"vehicle": {"signing": False, "heartbeat_timeout_s": 3.5}})
    veh = registry.from_config("vehicle", cfg.vehicle, clock=None, thrust_curve=None)
    assert type(veh).__name__ == "PymavlinkVehicle" and veh.heartbeat_timeout_s == 3.5
    mavsdk_cfg = from_dict(
        {"vehicle": {"backend": "mavsdk", "signing": False, "url": "/dev/ttyACM0", "baud": 57600}}
    )
    veh2 = registry.from_config("vehicle", mavsdk_cfg.vehicle, clock=None, thrust_curve=None)
    assert type(veh2).__name__ == "MavsdkVehicle"
    assert veh2.heartbeat_timeout_s == mavsdk_cfg.vehicle.heartbeat_timeout_s
    assert veh2.url == "serial:///dev/ttyACM0:57600"  # the section's baud reaches the link
    arm_cfg = from_dict({"arm": {"port": "/dev/null-arm", "watchdog_ms": 200}})
    arm = registry.from_config("arm", arm_cfg.arm, clock=None)
    assert type(arm).__name__ == "DynamixelArm" and arm.watchdog_counts == 10  # 200 ms / 20 ms
    can_cfg = from_dict({"arm": {
        "backend": "can", "can_channel": "arm-bus", "can_interface": "virtual",
        "joint_ids": [11, 12, 13, 14, 15, 16, 17], "gripper_id": 18,
        "directions": [1, -1, 1, 1, 1, 1, -1], "zero_offsets_rad": [0.1, 0, 0, 0, 0, 0, -0.2],
    }})  # fmt: skip
    lo, hi, dq = [-1.0] * 7, [1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6], [1.9] * 7
    can_arm = registry.from_config("arm", can_cfg.arm, clock=None, q_min=lo, q_max=hi, dq_max=dq)
    assert type(can_arm).__name__ == "CanArm"
    assert (can_arm.channel, can_arm.interface) == ("arm-bus", "virtual")
    assert can_arm.motor_ids == (11, 12, 13, 14, 15, 16, 17) and can_arm.gripper_id == 18
    assert list(can_arm.directions) == [1, -1, 1, 1, 1, 1, -1]
    assert list(can_arm.zero_offsets) == [0.1, 0, 0, 0, 0, 0, -0.2]
    assert list(can_arm.q_min) == lo and list(can_arm.q_max) == hi and list(can_arm.dq_max) == dq
    mocap_cfg = from_dict({"mocap": {"vehicle_body": "drone", "yaw_offset_deg": 90.0}})
    mocap = registry.from_config("mocap", mocap_cfg.mocap, clock=None, stale_after_s=0.1)
    assert set(mocap._mounts) == {"drone", "target"}


def test_a_backend_without_from_config_is_a_config_error():
    class Bare:
        pass

    registry.register("vehicle", "bare-test")(Bare)

    @dataclasses.dataclass(frozen=True)
    class Section:
        backend: str = "bare-test"

    try:
        with pytest.raises(ConfigError, match="no from_config"):
            registry.from_config("vehicle", Section())
        with pytest.raises(ConfigError, match="unknown"):
            registry.from_config("vehicle", dataclasses.replace(Section(), backend="nope"))
    finally:
        registry._REGISTRY["vehicle"].pop("bare-test", None)
