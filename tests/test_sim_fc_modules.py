"""SITL FC modules alone: parameter table and protocol, MAVLink handler and stream tables,
commander rules, navigator setpoints, land detector, battery."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from bridge.core.params import AircraftParams, HexParams
from bridge.types import FlightMode, LandedState
from drivers.vehicle.params_file import ParamEntry, parse_qgc_params
from sim.fc.battery import Battery, BatteryLevel, battery_level
from sim.fc.commander import (
    POSITION_MODES,
    RC_MODES,
    Commander,
    arming_denial,
    battery_failsafe_mode,
    mode_denial,
    offboard_loss_mode,
)
from sim.fc.fc import FlightController
from sim.fc.land_detector import LandDetector, LandDetectorInput
from sim.fc.mavlink_io import DEFAULT_RATES_HZ, GUARDED, PINNING, STREAMS
from sim.fc.mixer import hover_thrust
from sim.fc.navigator import LevelSetpoint, Navigator, PositionSetpoint, RtlPhase, land_setpoint
from sim.fc.offboard import OffboardSetpoint, SetpointKind
from sim.fc.params import (
    ParamStore,
    ParamType,
    f2i_bytewise,
    handle_param_message,
    i2f_bytewise,
    param_table,
)

DEPLOY_PARAMS = Path(__file__).resolve().parents[1] / "deploy" / "px4-params.txt"
# Where the FC's default differs from the deploy file, and why (each checked to still differ).
NOT_DEPLOYED = {
    # derived from the airframe the FC flies (the rig's stand-in is not the all-up vehicle);
    # checked against the file's all-up value below
    "MPC_THR_HOVER",
    # the FC's estimator lacks EKF2's innovation-failure reset: a 0.02 m floor locks its gate
    # at touchdown (landing never detected)
    "EKF2_EVP_NOISE",
}

UNITS = {
    "", "1/s", "1/s^2", "1/(rad/s)", "1/rad", "s/rad", "Hz", "deg", "deg/s", "m", "m/s",
    "m/s^2", "rad", "rad/s", "s", "ms", "us", "%", "mAh", "bool", "enum", "bitmask",
}  # fmt: skip


@pytest.fixture
def fc() -> Any:
    f = FlightController(mav_port=0, peer=None)
    yield f
    f.close()


# --------------------------------------------------------------------------- parameters


def test_param_table_has_default_unit_range_and_source_for_every_parameter() -> None:
    table = param_table(HexParams())
    names = [d.name for d in table]
    assert len(names) == len(set(names))
    for d in table:
        assert d.unit in UNITS, d.name
        assert d.source.strip(), d.name
        assert d.min <= d.default <= d.max, d.name
        assert isinstance(d.type, ParamType)
        if d.type == ParamType.INT32:
            assert float(d.default).is_integer(), d.name


def _deploy_entries() -> list[ParamEntry]:
    """The file through the QGroundControl ``.params`` parser (which refuses a name twice)."""
    return parse_qgc_params(DEPLOY_PARAMS.read_text())


def _deploy_params() -> dict[str, float]:
    return {e.name: float(e.value) for e in _deploy_entries()}


def test_deployed_parameters_are_for_vehicle_1_with_the_fcs_types() -> None:
    """QGroundControl loads a .params file only for its system id, and skips a parameter whose
    type differs from the vehicle's."""
    table = {d.name: d for d in param_table(HexParams())}
    for e in _deploy_entries():
        assert (e.vehicle_id, e.component_id) == (1, 1), e
        if e.name in table:
            assert e.type == int(table[e.name].type), e.name


def test_fc_defaults_equal_the_deployed_px4_parameters() -> None:
    deployed = _deploy_params()
    table = {d.name: d for d in param_table(HexParams())}
    shared = sorted(set(table) & set(deployed))
    assert {
        "COM_OBL_RC_ACT",
        "COM_DISARM_LAND",
        "COM_DISARM_PRFLT",
        "EKF2_EV_DELAY",
        "MC_ROLL_P",
        "MC_YAWRATE_P",
    } <= set(shared)
    wrong = {
        n: (table[n].default, deployed[n])
        for n in shared
        if (table[n].default != deployed[n]) != (n in NOT_DEPLOYED)
    }
    assert not wrong, f"FC default vs {DEPLOY_PARAMS.name} (FC, file): {wrong}"
    for n in shared:
        assert table[n].min <= deployed[n] <= table[n].max, n


def test_deployed_hover_thrust_is_the_all_up_vehicles() -> None:
    ac = AircraftParams()
    all_up = hover_thrust(ac.hex, ac.hex.mass_kg + ac.arm_mass_kg)
    assert _deploy_params()["MPC_THR_HOVER"] == pytest.approx(all_up, abs=0.02)


def test_param_table_follows_the_airframe() -> None:
    hp = HexParams()
    big = HexParams(mass_kg=4.5, battery_cells=12)
    a = {d.name: d.default for d in param_table(hp)}
    b = {d.name: d.default for d in param_table(big)}
    assert b["MPC_THR_HOVER"] > a["MPC_THR_HOVER"]
    assert (a["BAT1_N_CELLS"], b["BAT1_N_CELLS"]) == (hp.battery_cells, 12)
    assert a["CA_ROTOR_COUNT"] == hp.n_rotors


def _store() -> ParamStore:
    return ParamStore(param_table(HexParams()))


def test_param_store_rounds_integers_and_refuses_bad_input() -> None:
    s = _store()
    calls: list[int] = []
    s.listeners.append(lambda: calls.append(1))
    s.set("COM_OBL_RC_ACT", 3.6)
    assert s.get("COM_OBL_RC_ACT") == 4.0 and calls == [1]
    s.set("MPC_XY_P", 0.33)
    assert s.get("MPC_XY_P") == pytest.approx(0.33)
    with pytest.raises(KeyError):
        s.set("NO_SUCH_PARAM", 1.0)
    with pytest.raises(ValueError, match="not finite"):
        s.set("MPC_XY_P", math.nan)
    assert calls == [1, 1]
    with pytest.raises(KeyError, match="unknown FC parameter"):
        ParamStore(param_table(HexParams()), {"NO_SUCH_PARAM": 1.0})


def test_param_protocol_list_read_set() -> None:
    s = _store()
    out = handle_param_message(s, M.MAVLink_param_request_list_message(1, 1))
    assert [m.param_id for m in out] == list(s)
    assert {m.param_count for m in out} == {len(s)}
    assert [m.param_index for m in out] == list(range(len(s)))
    # INT32 travel bytewise: the float on the wire has the int's bytes.
    i = s.index("EKF2_EV_CTRL")
    assert out[i].param_type == M.MAV_PARAM_TYPE_INT32
    assert f2i_bytewise(out[i].param_value) == 15
    # read by index, by name; out of range and unknown names get no answer
    r = handle_param_message(s, M.MAVLink_param_request_read_message(1, 1, b"", 2))
    assert [m.param_id for m in r] == [s.name_at(2)]
    r = handle_param_message(s, M.MAVLink_param_request_read_message(1, 1, b"MPC_Z_P", -1))
    assert r[0].param_value == pytest.approx(1.0)
    assert handle_param_message(s, M.MAVLink_param_request_read_message(1, 1, b"", 999)) == []
    assert handle_param_message(s, M.MAVLink_param_request_read_message(1, 1, b"XX", -1)) == []
    # set: INT32 bytewise, INT32 sent as REAL32 value, REAL32
    handle_param_message(
        s, M.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", i2f_bytewise(2), 6)
    )
    assert s.get("COM_OBL_RC_ACT") == 2.0
    handle_param_message(s, M.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", 3.0, 9))
    assert s.get("COM_OBL_RC_ACT") == 3.0
    r = handle_param_message(s, M.MAVLink_param_set_message(1, 1, b"MPC_Z_P", 0.8, 9))
    assert s.get("MPC_Z_P") == pytest.approx(0.8) and r[0].param_value == pytest.approx(0.8)
    assert handle_param_message(s, M.MAVLink_param_set_message(1, 1, b"XX", 1.0, 9)) == []


def test_parameters_reach_every_module_whatever_the_order(fc: Any) -> None:
    f = FlightController(
        mav_port=0,
        peer=None,
        param_overrides={"EKF2_EV_DELAY": 20.0, "MPC_USE_HTE": 0, "MPC_THR_HOVER": 0.3},
    )
    try:
        assert f.ekf.ev_delay_s == pytest.approx(0.02)
        assert f.hover_thr == pytest.approx(0.3)
    finally:
        f.close()
    fc.set_param("EKF2_NOAID_TOUT", 1e6)
    fc.set_param("THR_MDL_FAC", 0.2)
    fc.set_param("MPC_XY_P", 0.5)
    fc.set_param("MC_ROLL_P", 5.0)
    assert fc.ekf.noaid_timeout_s == pytest.approx(1.0)
    assert fc.mixer.fac == pytest.approx(0.2)
    assert fc.pos.g.xy_p == pytest.approx(0.5)
    assert fc.inner.params.att_p[0] == pytest.approx(5.0)


# --------------------------------------------------------------------------- MAVLink tables


def test_handler_table_covers_every_message_type_the_fc_handles(fc: Any) -> None:
    handled = {
        "COMMAND_LONG", "COMMAND_INT", "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED",
        "VISION_POSITION_ESTIMATE", "ODOMETRY", "DEBUG_VECT", "PING", "TIMESYNC",
        "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET", "SETUP_SIGNING",
    }  # fmt: skip
    assert set(fc.io.handlers) == handled
    # every message the controller pin guards is one the FC acts on
    assert handled >= PINNING | GUARDED
    dialect = {cls.msgname for cls in M.mavlink_map.values()}
    assert set(fc.io.handlers) <= dialect
    # Commands: the mavlink module's own, the autotune's and the commander's, as documented.
    own, at, com = set(fc.io.commands), set(fc.autotune.commands), set(fc.commander.commands)
    assert own | at | com == {400, 176, 22, 21, 20, 212, 511, 512, 520}
    assert not (own & at or own & com or at & com)


def test_stream_table_ids_and_defaults() -> None:
    for name, s in STREAMS.items():
        assert M.mavlink_map[s.msg_id].msgname == name
    assert DEFAULT_RATES_HZ["HEARTBEAT"] == 1.0 and DEFAULT_RATES_HZ["ATTITUDE"] == 100.0
    assert "AUTOPILOT_VERSION" not in DEFAULT_RATES_HZ  # on request only


def test_every_stream_builds_a_message_that_packs(fc: Any) -> None:
    # Before the first step the attitude streams and LOCAL_POSITION_NED have nothing to say.
    assert STREAMS["ATTITUDE"].build(fc) is None
    assert STREAMS["LOCAL_POSITION_NED"].build(fc) is None
    assert STREAMS["HOME_POSITION"].build(fc) is None
    mav = M.MAVLink(None, 1, 1)
    for name in ("HEARTBEAT", "SYS_STATUS", "BATTERY_STATUS", "TIMESYNC", "AUTOPILOT_VERSION"):
        m = STREAMS[name].build(fc)
        assert m.get_type() == name
        assert len(m.pack(mav)) > 0


# --------------------------------------------------------------------------- commander rules


def test_arming_checks() -> None:
    ok = (LandedState.ON_GROUND, BatteryLevel.OK, FlightMode.AUTO_LOITER, True)
    assert arming_denial(*ok) is None
    assert arming_denial(LandedState.IN_AIR, *ok[1:]) == "Arming denied: not landed"
    assert arming_denial(ok[0], BatteryLevel.LOW, *ok[2:]) is None
    assert arming_denial(ok[0], BatteryLevel.CRITICAL, *ok[2:]) == (
        "Arming denied: battery critical"
    )
    for m in POSITION_MODES:
        assert arming_denial(*ok[:2], m, False) == "Arming denied: no position estimate"
    assert arming_denial(*ok[:2], FlightMode.AUTO_LAND, False) is None
    assert arming_denial(*ok[:2], FlightMode.OFFBOARD, False) is None


def test_mode_switch_checks() -> None:
    fresh = OffboardSetpoint(t=10.0, kind=SetpointKind.ATTITUDE)
    stale = OffboardSetpoint(t=9.0, kind=SetpointKind.ATTITUDE)
    pos_sp = OffboardSetpoint(t=10.0, kind=SetpointKind.POSITION)
    off = FlightMode.OFFBOARD
    assert mode_denial(off, False, False, fresh, 10.4) is None
    assert "currently not available" in str(mode_denial(off, True, False, stale, 10.0))
    assert "currently not available" in str(mode_denial(off, True, False, OffboardSetpoint(), 0))
    assert "RC override" in str(mode_denial(off, True, True, fresh, 10.0))
    assert "no position" in str(mode_denial(off, False, False, pos_sp, 10.0))
    for m in POSITION_MODES:
        assert mode_denial(m, True, False, stale, 0.0) is None
        assert (
            mode_denial(m, False, False, stale, 0.0)
            == f"Switching to {m.value} denied: no position"
        )
    for m in RC_MODES:
        assert mode_denial(m, True, True, stale, 0.0) is None
        assert "no RC" in str(mode_denial(m, True, False, stale, 0.0))
    assert mode_denial(FlightMode.AUTO_MISSION, True, True, fresh, 10.0) is not None
    assert mode_denial(FlightMode.AUTO_LAND, False, False, stale, 0.0) is None


def test_offboard_loss_action() -> None:
    air = LandedState.IN_AIR
    assert offboard_loss_mode(4, False, True, air) is FlightMode.AUTO_LAND
    assert offboard_loss_mode(3, False, True, air) is FlightMode.AUTO_RTL
    assert offboard_loss_mode(5, False, True, air) is FlightMode.AUTO_LOITER
    assert offboard_loss_mode(0, True, True, air) is FlightMode.POSCTL
    assert offboard_loss_mode(0, False, True, air) is FlightMode.AUTO_LOITER
    assert offboard_loss_mode(99, False, True, air) is FlightMode.AUTO_LOITER
    # on the ground or disarmed: always Hold
    assert offboard_loss_mode(4, False, True, LandedState.ON_GROUND) is FlightMode.AUTO_LOITER
    assert offboard_loss_mode(4, False, False, air) is FlightMode.AUTO_LOITER


def test_battery_failsafe_action() -> None:
    C, E = BatteryLevel.CRITICAL, BatteryLevel.EMERGENCY
    assert battery_failsafe_mode(BatteryLevel.LOW, 3, True) is None
    assert battery_failsafe_mode(C, 3, True) is FlightMode.AUTO_RTL
    assert battery_failsafe_mode(C, 2, True) is FlightMode.AUTO_LAND
    assert battery_failsafe_mode(E, 3, True) is FlightMode.AUTO_LAND
    assert battery_failsafe_mode(E, 0, True) is None  # warn only
    assert battery_failsafe_mode(E, 3, False) is None  # on the ground: warn


class _Host:
    """The rest of an FC, as the commander sees it (position known or not)."""

    def __init__(self, valid: bool) -> None:
        self.t_world = 5.0
        self.events: list[tuple[float, str]] = []
        self.sp = OffboardSetpoint()
        self.valid = valid
        self.texts: list[str] = []
        self.calls: list[str] = []

    def fc_time(self, t_world: float | None = None) -> float:
        return self.t_world

    def position_valid(self) -> bool:
        return self.valid

    def local_position(self) -> Any:
        return np.array([1.0, 2.0, -0.1]) if self.valid else None

    def yaw(self) -> float:
        return 0.5

    def statustext(self, text: str, severity: int = 4) -> None:
        self.texts.append(text)
        self.calls.append("text")

    def on_armed(self) -> None:
        self.calls.append("armed")

    def on_mode_entered(self, prev: FlightMode) -> None:
        self.calls.append("mode")

    def publish_home(self) -> None:
        self.calls.append("home")


def _params(**kw: float) -> Any:
    s = _store()
    for k, v in kw.items():
        s.set(k, v)
    return s.get


def test_commander_arms_sets_home_and_fails_safe_without_position() -> None:
    h = _Host(valid=True)
    det = LandDetector()
    com = Commander(h, _params(), det)
    assert com.handle_command(400, [1, 0, 0, 0, 0, 0, 0]) == M.MAV_RESULT_ACCEPTED
    assert com.armed and h.calls == ["armed", "home", "text"]
    assert det.t_armed == 5.0 and com.home_I is not None and com.home_yaw == 0.5
    assert com.handle_command(31999, [0.0] * 7) is None
    # Position lost in Hold → Land, descending on attitude only.
    h.valid = False
    com.update(1.0)
    assert com.mode is FlightMode.AUTO_LAND and com.descend
    assert "Failsafe: no local position, descending" in h.texts
    # Disarm in the air needs force.
    det.landed = LandedState.IN_AIR
    assert com.handle_command(400, [0, 0, 0, 0, 0, 0, 0]) == M.MAV_RESULT_DENIED
    assert com.handle_command(400, [0, 21196, 0, 0, 0, 0, 0]) == M.MAV_RESULT_ACCEPTED
    assert not com.armed


def test_commander_battery_failsafe_latches_worst_level() -> None:
    h = _Host(valid=True)
    det = LandDetector()
    com = Commander(h, _params(), det)
    com.arm(force=False)
    det.landed = LandedState.IN_AIR
    com.update(0.10)
    assert com.bat_level is BatteryLevel.LOW and com.mode is FlightMode.AUTO_LOITER
    com.update(0.06)
    # COM_LOW_BAT_ACT 2 (the deployed value): Land at critical
    assert (com.bat_level, com.mode) == (BatteryLevel.CRITICAL, FlightMode.AUTO_LAND)
    com.update(0.5)  # a recovering voltage does not undo the level
    assert (com.bat_level,) == (BatteryLevel.CRITICAL,)
    assert h.texts[-1] == "Critical battery level: failsafe auto.land"


def test_commander_rc_override_leaves_offboard() -> None:
    h = _Host(valid=True)
    com = Commander(h, _params(), LandDetector())
    h.sp = OffboardSetpoint(t=5.0, kind=SetpointKind.ATTITUDE)
    assert com.set_mode(FlightMode.OFFBOARD, "test")
    com.rc_override(True)
    com.update(1.0)
    assert com.rc_active and com.mode is FlightMode.POSCTL
    assert not com.set_mode(FlightMode.OFFBOARD, "test")


def test_auto_disarm_preflight_and_after_landing() -> None:
    h = _Host(valid=True)
    det = LandDetector()
    com = Commander(h, _params(COM_DISARM_PRFLT=2.0, COM_DISARM_LAND=1.0), det)
    com.arm(force=False)
    idle = LandDetectorInput(armed=True, thrust=0.0, hover_thrust=0.4, vz_mps=0.0, gyro_radps=0.0)
    for t in np.arange(5.0, 7.0, 0.1):
        com.auto_disarm(float(t), det.update(float(t), idle))
    assert com.armed  # 2 s not yet over
    com.auto_disarm(7.05, det.update(7.05, idle))
    assert not com.armed and h.texts[-1] == "Disarmed (auto preflight)"
    # Never after landing while COM_DISARM_LAND ≤ 0.
    com2 = Commander(_Host(valid=True), _params(COM_DISARM_LAND=0.0), det2 := LandDetector())
    com2.arm(force=False)
    det2.was_in_air = True
    for t in np.arange(5.0, 20.0, 0.5):
        com2.auto_disarm(float(t), det2.update(float(t), idle))
    assert com2.armed


# --------------------------------------------------------------------------- land detector


def _inp(thrust: float, **kw: Any) -> LandDetectorInput:
    base: dict[str, Any] = dict(armed=True, hover_thrust=0.4, vz_mps=0.0, gyro_radps=0.0)
    base.update(kw)
    return LandDetectorInput(thrust=thrust, **base)


def test_land_detector_takeoff_needs_thrust_for_0_3_s() -> None:
    d = LandDetector()
    d.on_arm(0.0)
    for t in np.arange(0.0, 0.3, 0.004):
        d.update(float(t), _inp(0.35))  # 0.875 of hover
    assert d.landed is LandedState.ON_GROUND
    d.update(0.31, _inp(0.35, takeoff=True))
    assert (d.landed, d.was_in_air) == (LandedState.TAKEOFF, True)
    # 0.7 of hover never lifts off
    d2 = LandDetector()
    d2.on_arm(0.0)
    for t in np.arange(0.0, 2.0, 0.004):
        d2.update(float(t), _inp(0.28))
    assert d2.landed is LandedState.ON_GROUND and not d2.was_in_air


def test_land_or_descend_engaged_on_the_ground_stays_landed_and_auto_disarms() -> None:
    """Armed on the ground, then Land (or the position-loss Descend at DESCEND_FRAC of hover,
    above the take-off fraction): still on the ground, so the preflight auto-disarm applies."""
    from sim.fc.navigator import DESCEND_FRAC

    h = _Host(valid=True)
    det = LandDetector()
    com = Commander(h, _params(COM_DISARM_PRFLT=10.0), det)
    com.arm(force=False)
    assert com.armed
    det.on_arm(0.0)
    descend = _inp(DESCEND_FRAC * 0.4, landing=True)
    for t in np.arange(0.0, 9.5, 0.01):
        com.auto_disarm(float(t), det.update(float(t), descend))
    assert det.landed is LandedState.ON_GROUND and not det.was_in_air and com.armed
    for t in np.arange(9.5, 10.2, 0.01):
        com.auto_disarm(float(t), det.update(float(t), descend))
    assert not com.armed and h.texts[-1] == "Disarmed (auto preflight)"
    # the same thrust outside a landing mode is a take-off
    d2 = LandDetector()
    d2.on_arm(0.0)
    for t in np.arange(0.0, 0.5, 0.01):
        d2.update(float(t), _inp(DESCEND_FRAC * 0.4))
    assert d2.was_in_air


def _airborne() -> LandDetector:
    d = LandDetector()
    d.on_arm(0.0)
    d.update(0.0, _inp(0.4))
    d.update(0.5, _inp(0.4))
    assert d.landed is LandedState.IN_AIR
    return d


def test_land_detector_landing_needs_one_quiet_second() -> None:
    d = _airborne()
    ts = np.arange(1.0, 2.5, 0.004)
    seen = [d.update(float(t), _inp(0.3, landing=True)).just_landed for t in ts]  # 0.75 hover
    assert d.landed is LandedState.ON_GROUND
    assert sum(seen) == 1
    assert 2.0 < ts[seen.index(True)] <= 2.01  # quiet since 1.0 s, landed after 1 s of it


def test_land_detector_outside_landing_modes_needs_idle_thrust() -> None:
    d = _airborne()
    for t in np.arange(1.0, 4.0, 0.004):
        d.update(float(t), _inp(0.3))  # 0.75 of hover is flying in hold
    assert d.landed is LandedState.IN_AIR
    for t in np.arange(4.0, 6.0, 0.004):
        d.update(float(t), _inp(0.1))
    assert (d.landed,) == (LandedState.ON_GROUND,)


@pytest.mark.parametrize("kw", [{"vz_mps": 0.3}, {"gyro_radps": 0.6}])
def test_land_detector_motion_is_not_landed(kw: dict[str, float]) -> None:
    d = _airborne()
    for t in np.arange(1.0, 4.0, 0.004):
        d.update(float(t), _inp(0.1, landing=True, **kw))
    assert d.landed is LandedState.LANDING


def test_land_detector_disarmed_is_on_ground() -> None:
    d = _airborne()
    d.update(1.0, _inp(0.4, armed=False))
    assert d.landed is LandedState.ON_GROUND


# --------------------------------------------------------------------------- navigator


def test_one_land_setpoint_for_land_and_return() -> None:
    sp = land_setpoint(np.array([1.0, -2.0, -3.0]), 0.3, 0.7)
    assert sp.p_I[:2].tolist() == [1.0, -2.0] and math.isnan(sp.p_I[2])
    assert sp.v_I.tolist() == [0.0, 0.0, 0.7] and sp.yaw == 0.3
    nav = Navigator()
    home = np.array([0.5, 0.5, 0.0])
    p = np.array([4.0, 4.0, -2.0])
    nav.on_mode_entered(FlightMode.AUTO_LAND, p, 0.1, home, 2.5)
    a = nav.setpoint(
        FlightMode.AUTO_LAND, False, True, p, np.zeros(3), 0.4, 0.4, LandedState.IN_AIR, home, 0.7
    )
    nav.rtl_phase = RtlPhase.LAND
    b = nav.setpoint(
        FlightMode.AUTO_RTL, False, True, p, np.zeros(3), 0.4, 0.4, LandedState.IN_AIR, home, 0.7
    )
    assert isinstance(a, PositionSetpoint) and isinstance(b, PositionSetpoint)
    assert a.p_I[:2].tolist() == [4.0, 4.0] and b.p_I[:2].tolist() == [0.5, 0.5]
    assert a.v_I.tolist() == b.v_I.tolist() == [0.0, 0.0, 0.7]


def test_navigator_takeoff_rtl_and_descend() -> None:
    nav = Navigator()
    home = np.array([0.0, 0.0, -0.1])
    p = np.array([1.0, 0.0, -0.1])
    nav.on_mode_entered(FlightMode.AUTO_TAKEOFF, p, 0.0, home, 2.5)
    assert nav.takeoff_sp is not None and nav.takeoff_sp[2] == pytest.approx(-2.6)
    args = (np.zeros(3), 0.4, 0.4, LandedState.IN_AIR, home, 0.7)
    nav.setpoint(FlightMode.AUTO_TAKEOFF, False, True, p, *args)
    assert not nav.takeoff_reached
    nav.setpoint(FlightMode.AUTO_TAKEOFF, False, True, np.array([1.0, 0.0, -2.5]), *args)
    assert nav.takeoff_reached
    # RTL: return at the current altitude, descend once over home and stopped
    nav.on_mode_entered(FlightMode.AUTO_RTL, p, 0.0, home, 2.5)
    sp = nav.setpoint(FlightMode.AUTO_RTL, False, True, np.array([3.0, 0.0, -2.0]), *args)
    assert isinstance(sp, PositionSetpoint) and sp.p_I.tolist() == [0.0, 0.0, -2.0]
    assert nav.rtl_phase is RtlPhase.RETURN
    nav.setpoint(FlightMode.AUTO_RTL, False, True, np.array([0.1, 0.0, -2.0]), *args)
    assert nav.rtl_phase is RtlPhase.LAND
    # Without position: level descent below hover thrust
    sp = nav.setpoint(FlightMode.AUTO_LAND, True, False, p, *args)
    assert isinstance(sp, LevelSetpoint) and sp.thrust == pytest.approx(0.85 * 0.4)


# --------------------------------------------------------------------------- battery


def test_battery_levels() -> None:
    th = (0.15, 0.07, 0.05)
    assert battery_level(0.5, *th) is BatteryLevel.OK
    assert battery_level(0.149, *th) is BatteryLevel.LOW
    assert battery_level(0.069, *th) is BatteryLevel.CRITICAL
    assert battery_level(0.049, *th) is BatteryLevel.EMERGENCY
    assert battery_level(0.15, *th) is BatteryLevel.OK  # thresholds are strict


def test_battery_current_model_and_linear_drain() -> None:
    b = Battery(6, 10.0)
    assert b.voltage_V == pytest.approx(25.2)  # 4.2 V per cell full
    hover = np.full(6, 0.36)
    b.update(hover, 360.0, 0.0, 0.0)  # six minutes at hover
    i_hover = 0.6 + 6 * 23.0 * 0.36**1.5
    assert b.current_A == pytest.approx(i_hover)
    assert b.consumed_mAh == pytest.approx(i_hover * 100.0)
    assert b.remaining == pytest.approx(1.0 - i_hover / 100.0)
    assert b.voltage_V == pytest.approx(b.ocv() - 0.015 * i_hover)
    d = Battery(6, 10.0)
    d.update(hover, 30.0, 60.0, 0.2)  # SIM_BAT_DRAIN 60 s: half empty after 30 s
    assert d.remaining == pytest.approx(0.5)
    d.update(hover, 60.0, 60.0, 0.2)
    assert d.remaining == pytest.approx(0.2)  # SIM_BAT_MIN_PCT floor


@pytest.mark.parametrize("profile", ["px4", "px4-com"])
def test_inner_loop_takes_the_yaw_rate_feedforward_and_the_rate_override(profile: str) -> None:
    """SET_ATTITUDE_TARGET's body yaw rate is fed forward (world z seen in Σ_B) and a body-rate
    setpoint bypasses the attitude P, on both profiles (the px4-com loop's compiled and float
    paths included)."""
    from bridge.core.frames import rot_zyx
    from sim.fc.att_control import build_inner
    from sim.fc.params import ParamStore, param_table

    ps = ParamStore(param_table(HexParams()))
    inner = build_inner(profile, ps.get, np.array([1.0, 1.0, 1.0]))
    R = rot_zyx(0.1, -0.05, 0.3)
    R_d = R.copy()  # no attitude error: the P term is zero
    w = np.zeros(3)

    def step() -> np.ndarray:
        inner.update(R, R_d, w, 0.004, np.zeros(3), 40.0)
        return np.asarray(inner.omega_d_B)

    assert np.allclose(step(), 0.0, atol=1e-12)
    inner.yaw_ff = 0.5
    assert np.allclose(step(), R.T @ np.array([0.0, 0.0, 1.0]) * 0.5, atol=1e-9)
    inner.yaw_ff = 0.0
    inner.rate_override = np.array([0.1, -0.2, 0.3])
    assert np.allclose(step(), [0.1, -0.2, 0.3], atol=1e-12)
