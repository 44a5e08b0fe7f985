"""JSBSim flight-dynamics model of the hex-rotor aerial manipulator (SI / NED / FRD facade).

Interface (what the flight controller, the mocap emulator and the world use)::

    fdm = HexFDM(params=HexParams(), dt=0.001, seed=0)      # sits on the ground at the origin
    fdm.step(u)              # u: (6,) motor commands in [0, 1], rotor order of rotors.RotorTable
    s = fdm.state()          # TruthState (below), SI units
    fdm.set_arm(q, dq, ddq)  # arm joint state → point masses + recoil (needs arm=ArmModel)
    fdm.set_point_masses([(m, p_B), ...], velocities_B=None)  # low level: masses without a model
    fdm.set_recoil_wrench(f_B, tau_B)                          #   … and their reaction about O
    fdm.attach_payload(m, p_B) / fdm.detach_payload()
    fdm.apply_force_I(f_I, at_B) / fdm.clear_applied_force()
    fdm.battery_factor = 0.95   # T_max scale for voltage sag (the world sets it)
    fdm.gravity_mps2, fdm.mass_kg, fdm.r_oc_B, fdm.thrusts_N, fdm.com_I(), fdm.t
    fdm.hover_command(), fdm.command_for_thrust(T), fdm.prime_motors(u)   # helpers

Frames and conventions: Σ_I is a local NED frame whose origin is the point on the WGS84 ellipsoid
at ``origin_lat_deg``/``origin_lon_deg`` (the floor, z_I = 0; the ground is flat to < 1e-5 m over
the arena); Σ_B is FRD with origin O = the hex-rotor's own CoM (not the system CoM, which moves
with the arm). ``q_IB`` is (w, x, y, z) and rotates Σ_B vectors into Σ_I.

Motors: command u_i ∈ [0, 1] (clipped; NaN/Inf rejected) → steady thrust
``T_ss = battery_factor · T_max · (f u² + (1 − f) u)``, f = ``HexParams.thrust_model_factor`` (PX4's
THR_MDL_FAC), then a first-order lag with τ_up when T_ss > T and τ_down otherwise (exact
discretisation). Rotor positions, spin directions and the yaw-moment sign: :mod:`sim.fdm.rotors`.

Arm and payload ("counted once"): each arm link is a JSBSim point mass at its CoM, so weight and
CG shift come from the mass model. JSBSim keeps the *system CG's* position and velocity when a
point mass moves in flight (measured; on the ground it holds the structure instead), which already
conserves linear momentum — so the arm's RNEA mount reaction (f_O, τ_O) is NOT applied as a force
(it would be counted twice); only its moment about the system CG, ``τ_O − r_OC × f_O`` (= −ḣ_rel,
the rate of the arm's relative angular momentum about the CoM), is applied, plus the coupling
with the body's rotation that JSBSim does not know of (it keeps ω when J changes):
``− J̇_C ω − ω × h_rel``, from the link velocities (directional derivative of the link positions
along q̇). Then d/dt (J_C ω + h_rel) = τ_ext: tests/test_fdm.py checks linear and angular
momentum conservation with the real arm. Neglected: the links' own rotational inertia in J_C
(point masses; RNEA does include it in the reaction) — a few % of the arm's angular momentum.

Gravity: JSBSim's WGS84 gravitation plus Earth rotation; ``gravity_mps2`` is the effective local
free-fall acceleration measured at start-up (≈ 9.809 at 48° N), use it instead of 9.80665.
"""

from __future__ import annotations

import math
import os
import pathlib
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from bridge.core.dynamics import cross3
from bridge.core.frames import quat_from_euler_zyx, quat_to_rot, rot_zyx
from bridge.core.params import HexParams
from bridge.errors import InvalidInputError

from . import aircraft_xml
from .rotors import RotorTable
from .wind import WindModel

os.environ.setdefault("JSBSIM_DEBUG", "0")
import jsbsim

from bridge.types import F64

VecLike = Sequence[float] | NDArray[np.float64]

FT = 0.3048  # [m/ft]
LBF = 4.4482216152605  # [N/lbf]
KG_PER_LB = 0.45359237
IN = 0.0254
SLUG = 14.59390294  # [kg]
# WGS84 as JSBSim defines it [ft]
_A_FT = 20925646.3255
_B_FT = 20855486.5951
_E2 = 1.0 - (_B_FT / _A_FT) ** 2

PACKAGE_ROOT = pathlib.Path(__file__).parent / "jsbsim_root"


class ArmMassModel(Protocol):
    """What the FDM needs from ``bridge.core.arm_model.ArmModel``."""

    def link_masses_and_positions(self, q: F64) -> list[tuple[float, F64]]:
        """Per link (mass [kg], CoM position [m] in Σ_B)."""
        ...

    def rnea_mount_wrench(self, q: F64, dq: F64, ddq: F64) -> tuple[F64, F64]:
        """Gravity-free fixed-base reaction on the hex (f_B [N], τ_B about O [N m])."""
        ...


@dataclass(frozen=True)
class TruthState:
    """True vehicle state at sim time ``t`` [s]. Point O (hex-rotor CoM) in Σ_I NED."""

    t: float
    p_I: F64  # [m] position of O
    v_I: F64  # [m/s] velocity of O
    q_IB: F64  # (w, x, y, z) Σ_B → Σ_I
    omega_B: F64  # [rad/s] body rates, FRD
    acc_B: F64  # [m/s²] specific force at O, FRD (≈ (0, 0, −g) at rest)
    omega_dot_B: F64  # [rad/s²]
    r_oc_B: F64 = field(default_factory=lambda: np.zeros(3))  # [m] O → system CoM, Σ_B
    mass_kg: float = 0.0  # total (hex + arm + payload)
    thrusts_N: F64 = field(default_factory=lambda: np.zeros(6))  # per-rotor actual thrust
    on_ground: bool = False

    @property
    def R_IB(self) -> F64:
        return quat_to_rot(self.q_IB)


def _geodetic_to_ecef_ft(lat: float, lon: float, h_ft: float) -> F64:
    sl, cl = math.sin(lat), math.cos(lat)
    n = _A_FT / math.sqrt(1.0 - _E2 * sl * sl)
    return np.array(
        [
            (n + h_ft) * cl * math.cos(lon),
            (n + h_ft) * cl * math.sin(lon),
            (n * (1.0 - _E2) + h_ft) * sl,
        ]
    )


def _ecef_to_geodetic(p_ft: F64) -> tuple[float, float, float]:
    x, y, z = (float(c) for c in p_ft)
    lon = math.atan2(y, x)
    r = math.hypot(x, y)
    lat = math.atan2(z, r * (1.0 - _E2))
    h = 0.0
    for _ in range(6):
        sl = math.sin(lat)
        n = _A_FT / math.sqrt(1.0 - _E2 * sl * sl)
        h = r / math.cos(lat) - n
        lat = math.atan2(z, r * (1.0 - _E2 * n / (n + h)))
    return lat, lon, h


def _R_NE(lat: float, lon: float) -> F64:
    """Rows: north, east, down unit vectors in ECEF."""
    sf, cf, sl, cl = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array([[-sf * cl, -sf * sl, cf], [-sl, cl, 0.0], [-cf * cl, -cf * sl, -sf]])


def _finite(name: str, x: Any, shape: tuple[int, ...]) -> F64:
    a = np.asarray(x, dtype=float)
    if a.shape != shape:
        raise InvalidInputError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise InvalidInputError(f"{name}: NaN/Inf rejected: {a!r}")
    return a


class _ArmKinematics:
    """Link CoM positions in Σ_B of a pinocchio arm (``bridge.core.arm_model.ArmModel``) in one
    vectorised pass: ``p_i = mount_B + R_BA (R_j c_i + t_j)`` with ``c_i`` the link's CoM in its
    parent joint's frame — the same as ``ArmModel.link_masses_and_positions`` (a test checks),
    without a Python loop over the links. Own pinocchio ``Data`` (the model's is left alone)."""

    def __init__(self, arm: Any) -> None:
        import pinocchio as pin

        model = arm.model
        self._pin = pin
        self._model = model
        self._data = model.createData()
        joints = []
        c = []
        for li in arm.links:
            fr = model.frames[li.frame_id]
            joints.append(int(fr.parentJoint))
            pl = fr.placement
            c.append([*(pl.translation + pl.rotation @ np.asarray(li.com_L, dtype=float)), 1.0])
        self._joints = sorted(set(joints))
        self._idx = np.array([self._joints.index(j) for j in joints])
        self._c = np.array(c)[:, :, None]  # (n, 4, 1) homogeneous points in the joint frames
        self._m = np.array([float(li.mass) for li in arm.links])
        self._R = np.asarray(arm.R_BA, dtype=float).copy()
        self._R_T = self._R.T.copy()
        self._mount = np.asarray(arm.mount_B, dtype=float).copy()
        # Fixed-base RNEA without gravity (the weight is in the point masses)
        self._model_rnea = model.copy()
        self._model_rnea.gravity = pin.Motion.Zero()
        self._data_rnea = self._model_rnea.createData()
        self._root_children = [j for j in range(1, model.njoints) if model.parents[j] == 0]

    @classmethod
    def of(cls, arm: Any) -> _ArmKinematics | None:
        """The fast path for an ArmModel; None (use its method) for anything else."""
        if arm is None or not all(hasattr(arm, a) for a in ("model", "links", "R_BA", "mount_B")):
            return None
        try:
            return cls(arm)
        except (AttributeError, TypeError, ValueError):
            return None

    def masses_positions(self, q: F64) -> tuple[F64, F64]:
        self._pin.forwardKinematics(self._model, self._data, q)
        oMi = self._data.oMi
        H = np.array([oMi[j].homogeneous for j in self._joints])
        p_A = (H[self._idx] @ self._c)[:, :3, 0]
        return self._m, p_A @ self._R_T + self._mount

    def mount_wrench(self, q: F64, dq: F64, ddq: F64) -> tuple[F64, F64]:
        """= ``ArmModel.rnea_mount_wrench`` (f_B [N], τ_B about O [N m], Σ_B): the reaction of
        the moving arm on the hex, base fixed, gravity excluded (a test checks the two agree)."""
        d = self._data_rnea
        self._pin.rnea(self._model_rnea, d, q, dq, ddq)
        f_A = np.zeros(3)
        tau_A = np.zeros(3)
        for j in self._root_children:
            fj = d.liMi[j].act(d.f[j])  # the parent's force on joint j's subtree, in arm_base
            f_A += fj.linear
            tau_A += fj.angular
        f_B = -(self._R @ f_A)
        return f_B, cross3(self._mount, f_B) - self._R @ tau_A


def floor_start_I(params: HexParams, north_m: float = 0.0, east_m: float = 0.0) -> F64:
    """O [m, NED] of the vehicle resting level on the floor at (north, east): its gear pads 1 mm
    into the floor, so the contacts are loaded from the first step."""
    zmax = max(c[2] for c in params.gear_contacts_B)
    return np.array([float(north_m), float(east_m), -(zmax - 0.001)])


class HexFDM:
    """The hex-rotor (plus arm point masses and payload) on JSBSim, stepped at ``dt``.

    ``p0_I`` is the initial position of O [m, NED]; ``None`` = resting on the floor at the origin.
    ``wind`` adds seeded gusts and drag (off by default).
    """

    def __init__(
        self,
        params: HexParams | None = None,
        dt: float = 0.001,
        seed: int = 0,
        *,
        p0_I: VecLike | None = None,
        yaw0_rad: float = 0.0,
        origin_lat_deg: float = 48.1351,
        origin_lon_deg: float = 11.5820,
        arm: ArmMassModel | None = None,
        wind: WindModel | None = None,
    ) -> None:
        self.params = params or HexParams()
        if not (0.0 < dt <= 0.01):
            raise InvalidInputError(f"dt must be in (0, 0.01] s, got {dt}")
        self.dt = float(dt)
        self.seed = seed
        self.rotors = RotorTable.from_params(self.params)
        self.arm = arm
        self.wind = wind
        self.battery_factor = 1.0
        self._lat0 = math.radians(origin_lat_deg)
        self._lon0 = math.radians(origin_lon_deg)
        self._ecef0_ft = _geodetic_to_ecef_ft(self._lat0, self._lon0, 0.0)
        self._R_NE = _R_NE(self._lat0, self._lon0)

        self._tmpdir: tempfile.TemporaryDirectory[str] | None = None
        if self.params == HexParams():
            root = PACKAGE_ROOT
        else:
            self._tmpdir = tempfile.TemporaryDirectory(prefix="hexarm_")
            root = pathlib.Path(self._tmpdir.name)
            (root / "aircraft/hexarm").mkdir(parents=True)
            (root / "aircraft/hexarm/hexarm.xml").write_text(aircraft_xml.render(self.params))
        self._fdm = jsbsim.FGFDMExec(root_dir=str(root))
        self._fdm.set_debug_level(0)
        if not self._fdm.load_model("hexarm"):
            raise RuntimeError(f"JSBSim could not load the hexarm model from {root}")
        self._fdm.set_dt(self.dt)
        pm = self._fdm.get_property_manager()

        def node(path: str) -> Any:
            n = pm.get_node(path)
            if n is None:
                raise RuntimeError(f"JSBSim property {path!r} missing from the hexarm model")
            return n

        self._n_rotor = [node(f"external_reactions/rotor_{i}/magnitude") for i in range(6)]
        self._n_yaw = node("external_reactions/rotor_yaw/magnitude-lbsft")
        self._n_ext = [node(f"external_reactions/ext/{a}") for a in ("x", "y", "z")]
        self._n_ext_m = [node(f"external_reactions/ext_m/{a}") for a in ("l", "m", "n")]
        self._n_pm_w = [
            node(f"inertia/pointmass-weight-lbs[{i}]") for i in range(aircraft_xml.N_POINT_MASSES)
        ]
        self._n_pm_xyz = [
            [node(f"inertia/pointmass-location-{a}-inches[{i}]") for a in ("X", "Y", "Z")]
            for i in range(aircraft_xml.N_POINT_MASSES)
        ]
        r = [
            "position/ecef-x-ft",
            "position/ecef-y-ft",
            "position/ecef-z-ft",
            "velocities/v-north-fps",
            "velocities/v-east-fps",
            "velocities/v-down-fps",
            "attitude/phi-rad",
            "attitude/theta-rad",
            "attitude/psi-rad",
            "velocities/p-rad_sec",
            "velocities/q-rad_sec",
            "velocities/r-rad_sec",
            "forces/fbx-total-lbs",
            "forces/fby-total-lbs",
            "forces/fbz-total-lbs",
            "accelerations/pdot-rad_sec2",
            "accelerations/qdot-rad_sec2",
            "accelerations/rdot-rad_sec2",
            "inertia/mass-slugs",
            "forces/fbz-gear-lbs",
        ]
        self._n_state = [node(k) for k in r]
        self._node_ext_mag = node("external_reactions/ext/magnitude")
        self._node_ext_m_mag = node("external_reactions/ext_m/magnitude-lbsft")

        # State of the wrapper's own models.
        self._thrust = np.zeros(6)
        self._u = np.zeros(6)
        self._pm_m = np.zeros(0)  # arm point masses [kg] …
        self._pm_p = np.zeros((0, 3))  # … at [m, Σ_B] …
        self._pm_v: F64 | None = None  # … moving at [m/s, relative to Σ_B]
        self._payload: tuple[float, F64] | None = None
        self._recoil_f_B = np.zeros(3)
        self._recoil_tau_B = np.zeros(3)
        self._recoil_f_l = [0.0, 0.0, 0.0]  # the same as floats (_apply_ext, every step)
        self._recoil_tau_l = [0.0, 0.0, 0.0]
        # set_arm: last (q, dq, ddq) as lists, and the link geometry for the fast path
        self._arm_key: tuple[list[float], list[float], list[float]] | None = None
        self._arm_kin = _ArmKinematics.of(arm)
        self._applied: tuple[F64, F64] | None = None  # (f_I, at_B)
        self._r_oc_B = np.zeros(3)
        self._r_oc_l = [0.0, 0.0, 0.0]  # the same, as floats (state())
        self._ext_last: tuple[float, ...] = (0.0,) * 6
        self._h_rel_B = np.zeros(3)
        self._J_dot_B = np.zeros((3, 3))
        self._h_rel_l = [0.0, 0.0, 0.0]
        self._J_dot_l = [0.0] * 9
        self._pm_last: list[tuple[float, ...] | None] = [None] * aircraft_xml.N_POINT_MASSES
        self._m_total = self.params.mass_kg
        self._steps = 0
        a_up = 1.0 - math.exp(-self.dt / self.params.motor_tau_up_s)
        a_dn = 1.0 - math.exp(-self.dt / self.params.motor_tau_down_s)
        self._alpha_up, self._alpha_dn = a_up, a_dn
        self._spin = [float(x) for x in self.rotors.spin_dirs]
        self._R_NE_l = self._R_NE.tolist()

        for nd in (*self._n_ext, *self._n_ext_m):
            nd.set_double_value(0.0)
        self._node_ext_mag.set_double_value(1.0)  # the direction vectors carry the components
        self._node_ext_m_mag.set_double_value(1.0)
        # The origin is where JSBSim puts (lat0, lon0, 0 ft): the floor is z_I = 0 exactly.
        self._run_ic_at(np.zeros(3), 0.0)
        self._ecef0_ft = np.array([n.get_double_value() for n in self._n_state[0:3]])
        self._ecef0 = self._ecef0_ft.tolist()
        self.gravity_mps2 = self._calibrate_gravity()
        p0 = floor_start_I(self.params) if p0_I is None else _finite("p0_I", p0_I, (3,))
        # The IC places the system CG; O is what the caller gave. Re-placed whenever the mass
        # model changes before the first step, and once more at the first step with its forces
        # set (JSBSim's multistep integrator remembers the derivatives of the IC).
        self._pending_ic: tuple[F64, float] | None = (p0, float(yaw0_rad))
        self._place_ic()

    def _place_ic(self) -> None:
        if self._pending_ic is None:
            return
        p0, yaw = self._pending_ic
        self._set_ic(p0 + rot_zyx(0.0, 0.0, yaw) @ self._r_oc_B, yaw)

    # ------------------------------------------------------------------ set-up
    def _set_ic(self, p_I: F64, yaw: float) -> None:
        """Place the system CG at ``p_I`` [m, NED], level, at rest, heading ``yaw``. One
        correction pass removes the (sub-mm) mismatch between our geodesy and JSBSim's."""
        target = np.asarray(p_I, dtype=float)
        aim = target.copy()
        for _ in range(2):
            self._run_ic_at(aim, yaw)
            aim = aim - (self.com_I() - target)

    def _run_ic_at(self, p_I: F64, yaw: float) -> None:
        ecef = self._ecef0_ft + self._R_NE.T @ (p_I / FT)
        lat, lon, h = _ecef_to_geodetic(ecef)
        f = self._fdm
        f["ic/lat-geod-rad"] = lat
        f["ic/long-gc-rad"] = lon
        f["ic/h-sl-ft"] = h
        f["ic/psi-true-rad"] = yaw
        f["ic/theta-rad"] = 0.0
        f["ic/phi-rad"] = 0.0
        for k in (
            "ic/u-fps",
            "ic/v-fps",
            "ic/w-fps",
            "ic/p-rad_sec",
            "ic/q-rad_sec",
            "ic/r-rad_sec",
        ):
            f[k] = 0.0
        f["ic/terrain-elevation-ft"] = 0.0
        if not f.run_ic():
            raise RuntimeError("JSBSim run_ic failed")

    def _calibrate_gravity(self) -> float:
        """Effective free-fall acceleration at the origin (gravitation + Earth rotation) [m/s²]."""
        self._set_ic(np.array([0.0, 0.0, -10.0]), 0.0)  # gravity falls 3e-6/m
        vd = self._n_state[5]
        for _ in range(10):
            self._fdm.run()
        v0 = vd.get_double_value()
        for _ in range(100):
            self._fdm.run()
        return float(vd.get_double_value() - v0) * FT / (100 * self.dt)

    # ------------------------------------------------------------------ inputs
    def step(self, u_motors: VecLike) -> None:
        """Advance one ``dt`` with motor commands ``u_motors`` (6,) in [0, 1]."""
        # Six rotors on plain floats: numpy's per-call overhead on (6,) arrays was most of the
        # step (JSBSim itself takes a few µs). Same arithmetic, element by element.
        if type(u_motors) is np.ndarray and u_motors.shape == (6,):
            ul = u_motors.tolist()
        else:
            ul = _finite("u_motors", u_motors, (6,)).tolist()
        if not math.isfinite(sum(ul)):
            _finite("u_motors", u_motors, (6,))  # raises on NaN/Inf (else: a huge finite sum)
        uc = [0.0 if x < 0.0 else 1.0 if x > 1.0 else x for x in ul]
        self._u = np.array(uc)
        f = self.params.thrust_model_factor
        k = self.battery_factor * self.params.max_thrust_per_rotor_N
        a_up, a_dn = self._alpha_up, self._alpha_dn
        T = []
        for x, t in zip(uc, self._thrust.tolist(), strict=True):
            t_ss = k * (f * x * x + (1 - f) * x)
            T.append(t + (a_up if t_ss > t else a_dn) * (t_ss - t))
        self._thrust = np.array(T)
        yaw = 0.0
        for nd, t, sd in zip(self._n_rotor, T, self._spin, strict=True):
            nd.set_double_value(t / LBF)
            yaw += sd * t
        self._n_yaw.set_double_value(self.rotors.k_yaw_m * yaw / (LBF * FT))
        self._apply_ext()
        if self._pending_ic is not None:
            self._place_ic()
            self._pending_ic = None
        self._fdm.run()
        self._steps += 1

    def steady_thrust_N(self, u: float) -> float:
        """Steady thrust of one rotor at command ``u`` [N] (thrust curve × battery factor)."""
        f = self.params.thrust_model_factor
        uc = min(max(float(u), 0.0), 1.0)
        return (
            self.battery_factor * self.params.max_thrust_per_rotor_N * (f * uc * uc + (1 - f) * uc)
        )

    def prime_motors(self, u_motors: VecLike) -> None:
        """Set the motor-lag states to their steady value for ``u_motors`` (initial conditions,
        tests); takes effect at the next :meth:`step`."""
        u = np.clip(_finite("u_motors", u_motors, (6,)), 0.0, 1.0)
        self._thrust = np.array([self.steady_thrust_N(x) for x in u])

    def run(self, n: int, u_motors: VecLike) -> None:
        """``n`` steps with the same motor command."""
        for _ in range(n):
            self.step(u_motors)

    def command_for_thrust(self, thrust_N: float) -> float:
        """Motor command u whose steady thrust is ``thrust_N`` for one rotor (inverse curve)."""
        t_max = self.battery_factor * self.params.max_thrust_per_rotor_N
        f = self.params.thrust_model_factor
        x = min(max(thrust_N / t_max, 0.0), 1.0)
        if f == 0.0:
            return x
        return (-(1 - f) + math.sqrt((1 - f) ** 2 + 4 * f * x)) / (2 * f)

    def hover_command(self) -> float:
        """Motor command u (same on all six) whose steady thrust carries the current total weight."""
        return self.command_for_thrust(self._m_total * self.gravity_mps2 / 6.0)

    def _apply_ext(self) -> None:
        # Plain floats on the common path (the arm's terms); numpy only with wind or a force.
        fx, fy, fz = self._recoil_f_l
        tx, ty, tz = self._recoil_tau_l
        ox, oy, oz = self._r_oc_l
        # Arm reaction about the system CoM: −ḣ_rel = τ_O − r_OC × f_O (RNEA, base fixed) …
        tx, ty, tz = tx - (oy * fz - oz * fy), ty - (oz * fx - ox * fz), tz - (ox * fy - oy * fx)
        if self._pm_v is not None:
            # … plus the coupling with the body's rotation JSBSim does not know of (it keeps ω
            # when J changes): − J̇ ω − ω × h_rel, so that d/dt (J ω + h_rel) = τ_ext.
            n = self._n_state
            p, q, r = n[9].get_double_value(), n[10].get_double_value(), n[11].get_double_value()
            j00, j01, j02, j10, j11, j12, j20, j21, j22 = self._J_dot_l
            hx, hy, hz = self._h_rel_l
            tx -= j00 * p + j01 * q + j02 * r + (q * hz - r * hy)
            ty -= j10 * p + j11 * q + j12 * r + (r * hx - p * hz)
            tz -= j20 * p + j21 * q + j22 * r + (p * hy - q * hx)
        key: tuple[float, ...]
        if self._applied is not None or self.wind is not None:
            f_B = np.zeros(3)
            tau_O = np.array([tx, ty, tz])
            R = self._R_IB()
            f_I = np.zeros(3)
            if self.wind is not None:
                self.wind.update(self.dt)
                f_I += self.wind.drag_force_I(self._v_O_I(R))
            f_B += R.T @ f_I
            if self._applied is not None:
                fa_B = R.T @ self._applied[0]
                f_B += fa_B
                tau_O = tau_O + cross3(self._applied[1], fa_B)
            key = (*f_B.tolist(), *tau_O.tolist())
        else:
            key = (0.0, 0.0, 0.0, tx, ty, tz)
        if key == self._ext_last:
            return  # unchanged: skip six property writes
        self._ext_last = key
        for i in range(3):
            self._n_ext[i].set_double_value(key[i] / LBF)
            self._n_ext_m[i].set_double_value(key[3 + i] / (LBF * FT))

    def set_point_masses(
        self,
        masses: Sequence[tuple[float, VecLike]],
        velocities_B: Sequence[VecLike] | None = None,
    ) -> None:
        """Arm link point masses: (mass [kg], CoM position [m] in Σ_B), at most ``N_ARM_SLOTS``;
        optionally their velocities relative to Σ_B [m/s] (for the ω-coupling terms)."""
        n = len(masses)
        if n > aircraft_xml.N_ARM_SLOTS:
            raise InvalidInputError(f"at most {aircraft_xml.N_ARM_SLOTS} arm point masses, got {n}")
        try:
            m_arr = np.array([float(m) for m, _ in masses], dtype=float)
            p_arr = np.array([p for _, p in masses], dtype=float).reshape(n, 3)
            v_arr = (
                None if velocities_B is None else np.array(velocities_B, dtype=float).reshape(n, 3)
            )
        except (TypeError, ValueError) as e:
            raise InvalidInputError(f"point masses: (m, p_B (3,)) and velocities (3,): {e}") from e
        if not (np.isfinite(m_arr).all() and np.isfinite(p_arr).all()) or (m_arr < 0).any():
            raise InvalidInputError(f"point masses must be finite with m >= 0: {masses!r}")
        if v_arr is not None and not np.isfinite(v_arr).all():
            raise InvalidInputError("point-mass velocities: NaN/Inf rejected")
        self._arm_key = None
        self._put_point_masses(m_arr, p_arr, v_arr)

    def _put_point_masses(self, m_arr: F64, p_arr: F64, v_arr: F64 | None) -> None:
        """:meth:`set_point_masses` after validation: (n,) masses, (n, 3) positions, velocities."""
        self._pm_m, self._pm_p, self._pm_v = m_arr, p_arr, v_arr
        ml, pl = m_arr.tolist(), p_arr.tolist()
        n = len(ml)
        mount = self.params.arm_mount_B
        for k in range(aircraft_xml.N_ARM_SLOTS):
            if k < n:
                self._write_pm(k, ml[k], pl[k])
            else:
                self._write_pm(k, 0.0, mount)
        self._update_com()

    def set_recoil_wrench(self, f_B: VecLike, tau_B: VecLike) -> None:
        """The arm's motion reaction on the hex: force [N] and moment about O [N m], Σ_B."""
        self._arm_key = None
        self._put_recoil(_finite("f_B", f_B, (3,)), _finite("tau_B", tau_B, (3,)))

    def _put_recoil(self, f_B: F64, tau_B: F64) -> None:
        self._recoil_f_B, self._recoil_tau_B = f_B, tau_B
        self._recoil_f_l, self._recoil_tau_l = f_B.tolist(), tau_B.tolist()

    def set_arm(self, q: VecLike, dq: VecLike, ddq: VecLike) -> None:
        """True arm joint angles/rates/accelerations [rad, rad/s, rad/s²] → masses and recoil."""
        if self.arm is None:
            raise InvalidInputError("HexFDM has no arm model (pass arm=ArmModel.load())")
        qa = np.asarray(q, dtype=float)
        n = qa.shape
        dqa = np.asarray(dq, dtype=float)
        ddqa = np.asarray(ddq, dtype=float)
        key = (qa.tolist(), dqa.tolist(), ddqa.tolist())
        # One float sum is finite iff every entry is (else, or on overflow: the exact checks).
        if not (
            len(n) == 1
            and dqa.shape == n
            and ddqa.shape == n
            and math.isfinite(sum(key[0]) + sum(key[1]) + sum(key[2]))
        ):
            qa = _finite("q", qa, n)
            dqa = _finite("dq", dqa, n)
            ddqa = _finite("ddq", ddqa, n)
        if key == self._arm_key:
            return  # the same joint state: the same masses, velocities and recoil
        kin = self._arm_kin
        m_arr, p_arr = kin.masses_positions(qa) if kin is not None else self._arm_links(qa)
        v_arr = None
        nd = max(abs(x) for x in key[1]) if key[1] else 0.0
        if nd > 1e-9:
            # Link CoM velocities in Σ_B: directional derivative of the positions along q̇.
            # (A threshold, not > 0: a denormal rate made eps = 1e-6 / nd overflow to inf and
            # crashed the world after a grasp, when the stalled gripper left rates of ~1e-300.)
            eps = 1e-6 / nd
            qe = qa + eps * dqa
            p1 = kin.masses_positions(qe)[1] if kin is not None else self._arm_links(qe)[1]
            v_arr = (p1 - p_arr) / eps
        n_links = len(m_arr)
        if n_links > aircraft_xml.N_ARM_SLOTS:
            raise InvalidInputError(
                f"at most {aircraft_xml.N_ARM_SLOTS} arm point masses, got {n_links}"
            )
        if not math.isfinite(float(p_arr.sum()) + (0.0 if v_arr is None else float(v_arr.sum()))):
            raise InvalidInputError("arm model gave non-finite link positions or velocities")
        self._put_point_masses(m_arr, p_arr, v_arr)
        if kin is not None:
            f_B, tau_B = kin.mount_wrench(qa, dqa, ddqa)
        else:
            f0, t0 = self.arm.rnea_mount_wrench(qa, dqa, ddqa)
            f_B, tau_B = _finite("f_B", f0, (3,)), _finite("tau_B", t0, (3,))
        self._put_recoil(f_B, tau_B)
        self._arm_key = key

    def _arm_links(self, q: F64) -> tuple[F64, F64]:
        """(masses (n,), CoM positions (n, 3) in Σ_B) from the arm model's own method."""
        links = self.arm.link_masses_and_positions(q)  # type: ignore[union-attr]
        m = np.array([float(m) for m, _ in links], dtype=float)
        p = np.array([np.asarray(p, dtype=float) for _, p in links], dtype=float).reshape(-1, 3)
        return m, p

    def attach_payload(self, mass_kg: float, p_B: VecLike) -> None:
        """The gripped target joins the vehicle: point mass [kg] at ``p_B`` [m, Σ_B]."""
        if not (math.isfinite(mass_kg) and mass_kg >= 0.0):
            raise InvalidInputError(f"payload mass {mass_kg!r}")
        p = _finite("payload p_B", p_B, (3,))
        self._payload = (float(mass_kg), p)
        self._write_pm(aircraft_xml.PAYLOAD_SLOT, float(mass_kg), p)
        self._update_com()

    def detach_payload(self) -> None:
        self._payload = None
        self._write_pm(aircraft_xml.PAYLOAD_SLOT, 0.0, np.zeros(3))
        self._update_com()

    def apply_force_I(self, f_I: VecLike, at_B: VecLike) -> None:
        """A force [N, NED] (fixed in Σ_I, e.g. the holder's pull-out) acting at ``at_B`` [m, Σ_B].
        Stays on until :meth:`clear_applied_force` or the next call."""
        self._applied = (_finite("f_I", f_I, (3,)), _finite("at_B", at_B, (3,)))

    def clear_applied_force(self) -> None:
        self._applied = None

    def _write_pm(self, i: int, m: float, p_B: Sequence[float] | F64) -> None:
        key = (m, float(p_B[0]), float(p_B[1]), float(p_B[2]))
        if self._pm_last[i] == key:
            return  # unchanged: skip four property writes
        self._pm_last[i] = key
        self._n_pm_w[i].set_double_value(m / KG_PER_LB)
        # Σ_B (FRD) → structural (X aft, Y right, Z up), inches
        self._n_pm_xyz[i][0].set_double_value(-key[1] / IN)
        self._n_pm_xyz[i][1].set_double_value(key[2] / IN)
        self._n_pm_xyz[i][2].set_double_value(-key[3] / IN)

    def _update_com(self) -> None:
        """System CoM; with link velocities also h_rel (relative angular momentum about the CoM)
        and J̇_C, all in Σ_B. The hex (at O) and the payload ride with Σ_B."""
        m = self._pm_m
        p = self._pm_p
        mh = self.params.mass_kg
        S = m @ p  # Σ m p (the hex sits at O: no term)
        m_tot = mh + float(m.sum())
        if self._payload is not None:
            m_tot += self._payload[0]
            S = S + self._payload[0] * self._payload[1]
        c = S / m_tot
        self._m_total = m_tot
        self._r_oc_B = c
        self._r_oc_l = c.tolist()
        if self._pm_v is None:
            self._h_rel_B = np.zeros(3)
            self._J_dot_B = np.zeros((3, 3))
            self._h_rel_l = [0.0, 0.0, 0.0]
            self._J_dot_l = [0.0] * 9
        else:
            v = self._pm_v
            c_dot = (m @ v) / m_tot  # the payload rides with Σ_B: no relative speed
            # A = Σ m ṙ rᵀ over every mass (hex at r = −c moving at −ċ, links, payload), with
            # r = p − c, ṙ = v − ċ; since Σ m r = 0 this is Σ_links m v pᵀ − m_tot ċ cᵀ.
            A = (v.T * m) @ p - m_tot * np.outer(c_dot, c)
            (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = A.tolist()
            h = [a21 - a12, a02 - a20, a10 - a01]  # Σ m r × ṙ
            tr2 = 2.0 * (a00 + a11 + a22)
            # J̇ = Σ m (2 rᵀṙ I − ṙ rᵀ − r ṙᵀ) = 2 tr(A) I − A − Aᵀ
            J = [
                tr2 - 2.0 * a00, -a01 - a10, -a02 - a20,
                -a10 - a01, tr2 - 2.0 * a11, -a12 - a21,
                -a20 - a02, -a21 - a12, tr2 - 2.0 * a22,
            ]  # fmt: skip
            self._h_rel_l = h
            self._J_dot_l = J
            self._h_rel_B = np.array(h)
            self._J_dot_B = np.array(J).reshape(3, 3)
        if getattr(self, "_pending_ic", None) is not None:
            self._place_ic()

    # ------------------------------------------------------------------ outputs
    @property
    def t(self) -> float:
        return self._steps * self.dt

    @property
    def mass_kg(self) -> float:
        return self._m_total

    @property
    def r_oc_B(self) -> F64:
        """O → system CoM [m, Σ_B] (hex + arm point masses + payload)."""
        return self._r_oc_B.copy()

    @property
    def thrusts_N(self) -> F64:
        return self._thrust.copy()

    def _R_IB(self) -> F64:
        n = self._n_state
        return rot_zyx(n[6].get_double_value(), n[7].get_double_value(), n[8].get_double_value())

    def _v_O_I(self, R: F64) -> F64:
        n = self._n_state
        v_c = (
            np.array([n[3].get_double_value(), n[4].get_double_value(), n[5].get_double_value()])
            * FT
        )
        w = np.array([n[9].get_double_value(), n[10].get_double_value(), n[11].get_double_value()])
        return v_c - R @ cross3(w, self._r_oc_B)

    def com_I(self) -> F64:
        """System CoM (JSBSim's CG) [m, NED]."""
        n = self._n_state
        ecef = np.array([n[0].get_double_value(), n[1].get_double_value(), n[2].get_double_value()])
        return self._R_NE @ (ecef - self._ecef0_ft) * FT

    def state(self) -> TruthState:
        """True state of O at the current sim time."""
        # Plain floats throughout (numpy's overhead on 3-vectors was ~30 µs per call).
        (x, y, z, vn, ve, vd, phi, theta, psi, p, q, r, fx, fy, fz, pd, qd, rd, m_sl, gear) = [
            n.get_double_value() for n in self._n_state
        ]
        cf, sf = math.cos(phi), math.sin(phi)
        ct, st = math.cos(theta), math.sin(theta)
        cp, sp = math.cos(psi), math.sin(psi)
        # R_IB = rot_zyx(φ, θ, ψ), eq. (1)
        r00, r01, r02 = ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp
        r10, r11, r12 = ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp
        r20, r21, r22 = -st, sf * ct, cf * ct
        (n00, n01, n02), (n10, n11, n12), (n20, n21, n22) = self._R_NE_l
        e0 = self._ecef0
        dx, dy, dz = x - e0[0], y - e0[1], z - e0[2]
        ox, oy, oz = self._r_oc_l  # r_OC [m, Σ_B]; r_CO = −r_OC
        # ω × r and ω × (ω × r), ω̇ × r
        wx, wy, wz = q * oz - r * oy, r * ox - p * oz, p * oy - q * ox
        wwx, wwy, wwz = q * wz - r * wy, r * wx - p * wz, p * wy - q * wx
        dwx, dwy, dwz = qd * oz - rd * oy, rd * ox - pd * oz, pd * oy - qd * ox
        m = m_sl * SLUG
        s_ = LBF / m  # specific force at the CG (no weight in 'total'), then CG → O
        p_I = np.array(
            [
                (n00 * dx + n01 * dy + n02 * dz) * FT - (r00 * ox + r01 * oy + r02 * oz),
                (n10 * dx + n11 * dy + n12 * dz) * FT - (r10 * ox + r11 * oy + r12 * oz),
                (n20 * dx + n21 * dy + n22 * dz) * FT - (r20 * ox + r21 * oy + r22 * oz),
            ]
        )
        v_I = np.array(
            [
                vn * FT - (r00 * wx + r01 * wy + r02 * wz),
                ve * FT - (r10 * wx + r11 * wy + r12 * wz),
                vd * FT - (r20 * wx + r21 * wy + r22 * wz),
            ]
        )
        acc_B = np.array([fx * s_ - dwx - wwx, fy * s_ - dwy - wwy, fz * s_ - dwz - wwz])
        return TruthState(
            t=self._steps * self.dt,
            p_I=p_I,
            v_I=v_I,
            q_IB=quat_from_euler_zyx(phi, theta, psi),
            omega_B=np.array([p, q, r]),
            acc_B=acc_B,
            omega_dot_B=np.array([pd, qd, rd]),
            r_oc_B=np.array([ox, oy, oz]),
            mass_kg=m,
            thrusts_N=self._thrust.copy(),
            on_ground=abs(gear) > 1e-6,  # any load on the pads
        )

    def close(self) -> None:
        if self._tmpdir is not None:
            self._tmpdir.cleanup()
            self._tmpdir = None
