"""One set of defaults: the config schema is the source; the laws' parameter classes are built
from it and the drivers build themselves from their sections, so no second default can drift."""

import dataclasses
import inspect
import math

import pytest

from bridge.app.config import ArmConfig, ControlConfig, VehicleConfig, from_dict
from bridge.app.control_stack import position_control_params
from bridge.core.position_control import PositionControlParams
from bridge.errors import ConfigError
from drivers import registry

#: PositionControlParams field ← [control] key (the tilt converted from degrees)
_OUTER_LOOP = {
    "k_p": "pos_kp",
    "k_pv": "vel_kp",
    "k_iv": "vel_ki",
    "k_dv": "vel_kd",
    "v_max_xy": "max_speed_mps",
    "tilt_max": "max_tilt_deg",
}


def _defaults(fn: object) -> dict[str, object]:
    sig = inspect.signature(fn)  # type: ignore[arg-type]
    return {n: p.default for n, p in sig.parameters.items() if p.default is not p.empty}


def test_the_outer_loop_has_no_defaults_of_its_own_for_what_the_config_sets():
    fields = {f.name: f for f in dataclasses.fields(PositionControlParams)}
    for name in _OUTER_LOOP:
        f = fields[name]
        assert f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING, name


def test_the_outer_loop_is_built_from_control_as_the_service_flies_it():
    c = ControlConfig()
    p = position_control_params(c)
    for name, key in _OUTER_LOOP.items():
        want = getattr(c, key)
        assert getattr(p, name) == (math.radians(want) if key == "max_tilt_deg" else want), name
    assert p.k_pv == (3.0, 3.0, 4.0) and p.tilt_max == math.radians(30.0)  # today's flying values
    assert p.compensation is c.compensation
    assert position_control_params(c, compensation=False).compensation is False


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
