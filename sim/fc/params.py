"""The FC's parameter table (PX4 names, defaults, units, ranges, sources) and the MAVLink
parameter protocol (PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET → PARAM_VALUE).

Sans-IO: :func:`handle_param_message` takes a parsed message and returns the PARAM_VALUE
messages to send. Ranges are metadata, as in PX4: a PARAM_SET outside them is stored (PX4's
parameter server does not clamp; ground stations warn).
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as M

from bridge.core.params import HexParams
from sim.fc.mixer import hover_thrust


class ParamType(enum.IntEnum):
    """MAV_PARAM_TYPE of a parameter on the wire."""

    INT32 = M.MAV_PARAM_TYPE_INT32
    REAL32 = M.MAV_PARAM_TYPE_REAL32


_I = ParamType.INT32
_R = ParamType.REAL32


@dataclass(frozen=True, slots=True)
class ParamDef:
    """One parameter: ``default`` in ``unit`` ("" = dimensionless, "enum", "bitmask"), the
    meaningful range [``min``, ``max``] and where the default comes from."""

    name: str
    default: float
    type: ParamType
    unit: str
    min: float
    max: float
    source: str


_PX4_ATT = "PX4 mc_att_control"
_PX4_RATE = "PX4 mc_rate_control"
_PX4_POS = "PX4 mc_pos_control"
_PX4_EKF = "PX4 ekf2 module.yaml"
_PX4_COM = "PX4 commander"
_PX4_BAT = "PX4 battery"
_PX4_SIM = "PX4 SITL simulator_mavlink"
# The rate and attitude gains come from the SITL vehicle's own tune (``aerograsp tune``: autotune
# flight, arm stowed, profile px4, seed 0; bridge.core.tuning.default_specs). Identified:
# J_roll 0.172, J_pitch 0.182, J_yaw 0.261 kg m², τ_m 36 ms, delay < 0.2 ms. Margins on that model:
# roll/pitch rate PID ω_c 62.8 rad/s (PM 58.6°, GM 16.5 dB; the px4-com PD, no I: PM 59.7°,
# GM 16.5 dB), attitude ω_c 8.9 rad/s (PM 79.7°, GM 17.5 dB); yaw rate PI ω_c 4.7 rad/s (PM 68.4°,
# GM 39.9 dB), attitude ω_c 1.7 rad/s (PM 72.6°, GM 22.8 dB). The stowed pose has the smallest
# inertia, so the highest crossover of any pose: reaching, the same gains keep more margin.
_TUNE = "aerograsp tune of the SITL vehicle (sim/fc/params.py TUNED_GAINS)"
TUNED_GAINS: dict[str, float] = {
    "MC_ROLL_P": 6.97,
    "MC_PITCH_P": 7.03,
    "MC_YAW_P": 1.46,
    "MC_ROLLRATE_P": 0.535,
    "MC_ROLLRATE_I": 6.72,
    "MC_ROLLRATE_D": 0.0193,
    "MC_PITCHRATE_P": 0.564,
    "MC_PITCHRATE_I": 7.09,
    "MC_PITCHRATE_D": 0.0201,
    "MC_YAWRATE_P": 0.996,
    "MC_YAWRATE_I": 0.942,
    "MC_YAWRATE_D": 0.0,
}
# Stock PX4 (PX4 mc_att_control, mc_rate_control; docs/parameters.md): the comparison row of the experiments.
PX4_DEFAULT_GAINS: dict[str, float] = {
    "MC_ROLL_P": 4.0,
    "MC_PITCH_P": 4.0,
    "MC_YAW_P": 2.8,
    "MC_ROLLRATE_P": 0.15,
    "MC_ROLLRATE_I": 0.2,
    "MC_ROLLRATE_D": 0.003,
    "MC_PITCHRATE_P": 0.15,
    "MC_PITCHRATE_I": 0.2,
    "MC_PITCHRATE_D": 0.003,
    "MC_YAWRATE_P": 0.2,
    "MC_YAWRATE_I": 0.1,
    "MC_YAWRATE_D": 0.0,
}
#: Named gain sets for ``FlightController(param_overrides=...)`` (``aerograsp world --fc-gains``).
GAIN_SETS: dict[str, dict[str, float]] = {"tuned": {}, "px4-default": PX4_DEFAULT_GAINS}
# PX4's metadata ranges (rate P ≤ 0.5/0.6, I ≤ 5, D ≤ 0.01) are a small quad's; the tune of this
# airframe lies above them. Ranges are metadata, not clamps (see the module docstring).
_WIDE = " (range wider than PX4's metadata for this airframe's tune)"
_DEPLOY = "deploy/px4-params.txt"
_AT = "PX4 mc_autotune_attitude_control"
# 15 s per axis: the identification test of bench/sysid_fdm.py recovers J and tau_m within 10 %
_AT_SIG = "identification window (bench/sysid_fdm.py: 15 s recovers J, tau_m within 10 %)"
# normalised torque: ≈ 0.6 N m roll/pitch, 0.12 N m yaw; no rotor clips in the reaching pose
_AT_AMP = "no rotor saturates with the arm reaching (bench/sysid_fdm.py AMPLITUDE)"


def param_table(hx: HexParams) -> tuple[ParamDef, ...]:
    """Every parameter the FC knows, in PARAM_VALUE index order; airframe-dependent defaults
    come from ``hx``."""
    ht = round(hover_thrust(hx, hx.mass_kg), 3)
    return (
        ParamDef("MC_ROLL_P", TUNED_GAINS["MC_ROLL_P"], _R, "1/s", 0.0, 12.0, _TUNE),
        ParamDef("MC_PITCH_P", TUNED_GAINS["MC_PITCH_P"], _R, "1/s", 0.0, 12.0, _TUNE),
        ParamDef("MC_YAW_P", TUNED_GAINS["MC_YAW_P"], _R, "1/s", 0.0, 5.0, _TUNE),
        ParamDef("MC_YAW_WEIGHT", 0.4, _R, "", 0.0, 1.0, _PX4_ATT),
        ParamDef(
            "MC_ROLLRATE_P", TUNED_GAINS["MC_ROLLRATE_P"], _R, "1/(rad/s)", 0.01, 2.0, _TUNE + _WIDE
        ),
        ParamDef(
            "MC_ROLLRATE_I", TUNED_GAINS["MC_ROLLRATE_I"], _R, "1/rad", 0.0, 20.0, _TUNE + _WIDE
        ),
        ParamDef(
            "MC_ROLLRATE_D", TUNED_GAINS["MC_ROLLRATE_D"], _R, "s/rad", 0.0, 0.05, _TUNE + _WIDE
        ),
        ParamDef("MC_RR_INT_LIM", 0.3, _R, "", 0.0, 1.0, _PX4_RATE),
        ParamDef(
            "MC_PITCHRATE_P",
            TUNED_GAINS["MC_PITCHRATE_P"],
            _R,
            "1/(rad/s)",
            0.01,
            2.0,
            _TUNE + _WIDE,
        ),
        ParamDef(
            "MC_PITCHRATE_I", TUNED_GAINS["MC_PITCHRATE_I"], _R, "1/rad", 0.0, 20.0, _TUNE + _WIDE
        ),
        ParamDef(
            "MC_PITCHRATE_D", TUNED_GAINS["MC_PITCHRATE_D"], _R, "s/rad", 0.0, 0.05, _TUNE + _WIDE
        ),
        ParamDef("MC_PR_INT_LIM", 0.3, _R, "", 0.0, 1.0, _PX4_RATE),
        ParamDef("MC_YAWRATE_P", TUNED_GAINS["MC_YAWRATE_P"], _R, "1/(rad/s)", 0.0, 2.0, _TUNE),
        ParamDef("MC_YAWRATE_I", TUNED_GAINS["MC_YAWRATE_I"], _R, "1/rad", 0.0, 10.0, _TUNE),
        ParamDef("MC_YAWRATE_D", TUNED_GAINS["MC_YAWRATE_D"], _R, "s/rad", 0.0, 0.01, _TUNE),
        ParamDef("MC_YR_INT_LIM", 0.3, _R, "", 0.0, 1.0, _PX4_RATE),
        # the rate loop's D-term low-pass; PX4's default for it differs between releases
        ParamDef("IMU_DGYRO_CUTOFF", 30.0, _R, "Hz", 0.0, 1000.0, "PX4 sensors (30 Hz: this FC)"),
        ParamDef("MC_ROLLRATE_MAX", 220.0, _R, "deg/s", 0.0, 1800.0, _PX4_ATT),
        ParamDef("MC_PITCHRATE_MAX", 220.0, _R, "deg/s", 0.0, 1800.0, _PX4_ATT),
        ParamDef("MC_YAWRATE_MAX", 200.0, _R, "deg/s", 0.0, 1800.0, _PX4_ATT),
        # Autotune excitation (sim.fc.autotune): PX4's switches and sweep, this FC's amplitudes
        ParamDef("MC_AT_EN", 1, _I, "bool", 0, 1, _AT + " (PX4 default 0: off)"),
        ParamDef("MC_AT_AXES", 7, _I, "bitmask", 1, 7, "roll 1, pitch 2, yaw 4 (PX4 default 3)"),
        ParamDef("MC_AT_SYSID_TYPE", 3, _I, "enum", 2, 3, "2 log sweep (PX4), 3 PRBS (SITL)"),
        ParamDef("MC_AT_SYSID_F0", 0.5, _R, "Hz", 0.1, 10.0, _AT_SIG),
        ParamDef("MC_AT_SYSID_F1", 30.0, _R, "Hz", 1.0, 100.0, _AT_SIG),
        ParamDef("MC_AT_SYSID_TIME", 15.0, _R, "s", 1.0, 60.0, _AT_SIG),
        ParamDef("SIM_AT_AMP_RP", 0.03, _R, "", 0.0, 0.3, _AT_AMP),
        ParamDef("SIM_AT_AMP_Y", 0.1, _R, "", 0.0, 0.5, _AT_AMP),
        ParamDef("MPC_XY_P", 0.95, _R, "1/s", 0.0, 2.0, _PX4_POS),
        ParamDef("MPC_Z_P", 1.0, _R, "1/s", 0.0, 1.5, _PX4_POS),
        ParamDef("MPC_XY_VEL_P_ACC", 1.8, _R, "1/s", 1.2, 5.0, _PX4_POS),
        ParamDef("MPC_XY_VEL_I_ACC", 0.4, _R, "1/s^2", 0.0, 60.0, _PX4_POS),
        ParamDef("MPC_XY_VEL_D_ACC", 0.2, _R, "", 0.1, 2.0, _PX4_POS),
        ParamDef("MPC_Z_VEL_P_ACC", 4.0, _R, "1/s", 2.0, 15.0, _PX4_POS),
        ParamDef("MPC_Z_VEL_I_ACC", 2.0, _R, "1/s^2", 0.2, 3.0, _PX4_POS),
        ParamDef("MPC_XY_VEL_MAX", 2.0, _R, "m/s", 0.0, 20.0, "indoor limit (PX4 default 12)"),
        ParamDef("MPC_Z_VEL_MAX_UP", 1.5, _R, "m/s", 0.5, 8.0, "indoor limit (PX4 default 3)"),
        ParamDef("MPC_Z_VEL_MAX_DN", 1.0, _R, "m/s", 0.5, 4.0, "indoor limit (PX4 default 1.5)"),
        ParamDef("MPC_TILTMAX_AIR", 35.0, _R, "deg", 20.0, 89.0, "indoor limit (PX4 default 45)"),
        ParamDef("MPC_THR_HOVER", ht, _R, "", 0.1, 0.8, "hover_thrust(HexParams, mass_kg)"),
        ParamDef("MPC_USE_HTE", 1, _I, "bool", 0, 1, "PX4 mc_hover_thrust_estimator"),
        ParamDef("MPC_LAND_SPEED", 0.7, _R, "m/s", 0.6, 4.0, _PX4_POS),
        ParamDef("MIS_TAKEOFF_ALT", 2.5, _R, "m", 0.0, 80.0, "PX4 navigator"),
        ParamDef("COM_OF_LOSS_T", 1.0, _R, "s", 0.0, 60.0, _PX4_COM),
        # 0 Position, 1 Altitude, 2 Manual, 3 RTL, 4 Land, 5 Hold. Land: indoors Hold needs the
        # mocap that may be what is gone.
        ParamDef("COM_OBL_RC_ACT", 4, _I, "enum", 0, 5, _DEPLOY + " (PX4 default 0)"),
        ParamDef("COM_DISARM_LAND", 2.0, _R, "s", -1.0, 20.0, _PX4_COM),
        ParamDef("COM_DISARM_PRFLT", 10.0, _R, "s", -1.0, 20.0, _PX4_COM),
        # 0 warn, 2 land, 3 RTL at critical / land at emergency. Land: the bridge relies on the FC
        # leaving OFFBOARD at critical battery and putting the vehicle down where it is; indoors
        # RTL would first climb to its return altitude.
        ParamDef("COM_LOW_BAT_ACT", 2, _I, "enum", 0, 3, _DEPLOY + " (PX4 default 0)"),
        ParamDef("BAT_LOW_THR", 0.15, _R, "", 0.12, 0.5, _PX4_BAT),
        ParamDef("BAT_CRIT_THR", 0.07, _R, "", 0.05, 0.5, _PX4_BAT),
        ParamDef("BAT_EMERGEN_THR", 0.05, _R, "", 0.03, 0.5, _PX4_BAT),
        ParamDef("BAT1_N_CELLS", hx.battery_cells, _I, "", 1, 16, "HexParams.battery_cells"),
        ParamDef(
            "BAT1_CAPACITY",
            hx.battery_capacity_Ah * 1000.0,
            _R,
            "mAh",
            -1.0,
            100000.0,
            "HexParams.battery_capacity_Ah",
        ),
        # >0: PX4 SITL linear drain time; 0: the current model
        ParamDef("SIM_BAT_DRAIN", 0.0, _R, "s", 0.0, 1e6, "0 = current model instead of PX4's"),
        ParamDef("SIM_BAT_MIN_PCT", 0.0, _R, "%", 0.0, 100.0, _PX4_SIM),
        ParamDef("EKF2_EV_DELAY", 10.0, _R, "ms", 0.0, 300.0, _DEPLOY + " (PX4 default 0)"),
        # PX4's default, not deploy/'s 0.02: this estimator has no EKF2 innovation-failure reset,
        # and with a 0.02 m floor the touchdown transient locks its 5σ gate.
        ParamDef("EKF2_EVP_NOISE", 0.1, _R, "m", 0.01, 10.0, _PX4_EKF),
        ParamDef("EKF2_EVV_NOISE", 0.1, _R, "m/s", 0.01, 10.0, _PX4_EKF),
        ParamDef("EKF2_NOAID_TOUT", 5000000, _I, "us", 500000, 10000000, _PX4_EKF),
        ParamDef("EKF2_EV_CTRL", 15, _I, "bitmask", 0, 15, "EV pos xy + z + vel + yaw"),
        ParamDef("EKF2_MAG_TYPE", 5, _I, "enum", 0, 6, "5 = none (indoors, mocap yaw)"),
        ParamDef("EKF2_ACC_NOISE", 0.35, _R, "m/s^2", 0.01, 1.0, _PX4_EKF),
        ParamDef("EKF2_GYR_NOISE", 0.015, _R, "rad/s", 0.0001, 0.1, _PX4_EKF),
        ParamDef("THR_MDL_FAC", hx.thrust_model_factor, _R, "", 0.0, 1.0, "HexParams (E800 fit)"),
        ParamDef("CA_ROTOR_COUNT", hx.n_rotors, _I, "", 1, 12, "HexParams.n_rotors"),
        ParamDef("MAV_SYS_ID", 1, _I, "", 1, 250, "PX4 mavlink"),
        ParamDef("SYS_AUTOSTART", 6001, _I, "", 0, 9999999, "generic hexa-X airframe"),
        # Stored so a ground station can load deploy/px4-params.txt as on PX4; this FC has no
        # GPS, baro, RC or TELEM2 port and always fuses vision height, so they change nothing.
        ParamDef("EKF2_HGT_REF", 3, _I, "enum", 0, 3, _DEPLOY + " (PX4 default 1: GPS)"),
        ParamDef("EKF2_GPS_CTRL", 0, _I, "bitmask", 0, 15, _DEPLOY + " (PX4 default 7)"),
        ParamDef("EKF2_BARO_CTRL", 0, _I, "bool", 0, 1, _DEPLOY + " (PX4 default 1)"),
        ParamDef("EKF2_EVA_NOISE", 0.05, _R, "rad", 0.05, 1.0, _PX4_EKF),
        ParamDef("EKF2_EV_NOISE_MD", 0, _I, "enum", 0, 1, _PX4_EKF),
        ParamDef("EKF2_EV_POS_X", 0.0, _R, "m", -10.0, 10.0, _PX4_EKF),
        ParamDef("EKF2_EV_POS_Y", 0.0, _R, "m", -10.0, 10.0, _PX4_EKF),
        ParamDef("EKF2_EV_POS_Z", 0.0, _R, "m", -10.0, 10.0, _PX4_EKF),
        ParamDef("COM_RCL_EXCEPT", 4, _I, "bitmask", 0, 31, _DEPLOY + " (PX4 default 0)"),
        ParamDef("COM_ARM_WO_GPS", 1, _I, "enum", 0, 2, _PX4_COM),
        ParamDef("MAV_1_CONFIG", 102, _I, "enum", 0, 1000, _DEPLOY + " (PX4 default 0)"),
        ParamDef("MAV_1_MODE", 2, _I, "enum", 0, 13, _DEPLOY + " (PX4 default 0)"),
        ParamDef("SER_TEL2_BAUD", 921600, _I, "enum", 0, 3000000, _DEPLOY + " (PX4 57600)"),
    )


def f2i_bytewise(v: float) -> int:
    """The int32 whose bytes are the float32 ``v`` (PX4's bytewise INT32 on the wire)."""
    return int(struct.unpack("<i", struct.pack("<f", float(v)))[0])


def i2f_bytewise(i: int) -> float:
    """The float32 whose bytes are the int32 ``i``."""
    return float(struct.unpack("<f", struct.pack("<i", int(i)))[0])


class ParamStore:
    """Current values of a :func:`param_table`, in table order. ``listeners`` are called (no
    arguments) after every successful :meth:`set`."""

    def __init__(
        self, table: tuple[ParamDef, ...], overrides: dict[str, float] | None = None
    ) -> None:
        self.defs: dict[str, ParamDef] = {d.name: d for d in table}
        self._values: dict[str, float] = {d.name: float(d.default) for d in table}
        self._names = list(self._values)
        self.listeners: list[Callable[[], None]] = []
        for k, v in (overrides or {}).items():
            if k not in self._values:
                raise KeyError(f"unknown FC parameter {k}")
            self._values[k] = float(v)

    def __contains__(self, name: object) -> bool:
        return name in self._values

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def get(self, name: str) -> float:
        return self._values[name]

    def index(self, name: str) -> int:
        return self._names.index(name)

    def name_at(self, index: int) -> str | None:
        return self._names[index] if 0 <= index < len(self._names) else None

    def set(self, name: str, value: float) -> None:
        """Store ``value`` (INT32 parameters rounded); KeyError if unknown, ValueError if not
        finite."""
        if name not in self._values:
            raise KeyError(name)
        if not math.isfinite(value):
            raise ValueError(f"{name}: not finite")
        kind = self.defs[name].type
        self._values[name] = float(round(value)) if kind == ParamType.INT32 else float(value)
        for cb in self.listeners:
            cb()


# ------------------------------------------------------------------------------ protocol


def param_value_msg(store: ParamStore, name: str) -> Any:
    """PARAM_VALUE for ``name`` (INT32 values encoded bytewise, as PX4 does)."""
    v = store.get(name)
    kind = store.defs[name].type
    wire = i2f_bytewise(int(v)) if kind == ParamType.INT32 else float(v)
    return M.MAVLink_param_value_message(
        name.encode(), wire, int(kind), len(store), store.index(name)
    )


def _param_id(msg: Any) -> str:
    pid = msg.param_id.decode() if isinstance(msg.param_id, bytes) else str(msg.param_id)
    return pid.rstrip("\x00")


def handle_param_message(store: ParamStore, msg: Any) -> list[Any]:
    """Answer a PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET (already addressed to this
    FC): the PARAM_VALUE messages to send. An unknown name gets no answer (PX4 ignores it, the
    client times out)."""
    t = msg.get_type()
    if t == "PARAM_REQUEST_LIST":
        return [param_value_msg(store, name) for name in store]
    pid = _param_id(msg)
    if t == "PARAM_REQUEST_READ":
        if msg.param_index >= 0:
            name = store.name_at(msg.param_index)
            return [] if name is None else [param_value_msg(store, name)]
        return [param_value_msg(store, pid)] if pid in store else []
    if t != "PARAM_SET" or pid not in store:
        return []
    if store.defs[pid].type == ParamType.INT32:
        # PX4 encodes integers bytewise; a REAL32-typed set is taken as a value.
        value = (
            float(f2i_bytewise(msg.param_value))
            if msg.param_type == ParamType.INT32
            else float(round(msg.param_value))
        )
    else:
        value = float(msg.param_value)
    if math.isfinite(value):
        store.set(pid, value)
    return [param_value_msg(store, pid)]


PARAM_MESSAGES = ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET")
