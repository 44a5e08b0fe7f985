"""Kinematic and inertial model of the 7-DoF arm on the hex-rotor (eq. 26; r_OC^B and I of eqs. 3, 5).

The arm is ``data/arm7.urdf`` (Table II: 1.5 kg with the gripper, reach 0.534 m), loaded into
pinocchio with a fixed base. Its root ``arm_base`` is bolted at ``HexParams.arm_mount_B`` in Σ_B
(FRD, origin O at the hex-rotor CoM) with orientation ``R_mount`` (arm_base → Σ_B, default the
identity: arm_base axes parallel to FRD, so at q = 0 the arm hangs straight down along +z_B).

Σ_E (frame ``ee``) sits at the gripper centre between the fingers: z_E is the approach axis
(palm → fingertips), y_E the fingers' closing direction, x_E = y_E × z_E.

Everything returned is in Σ_B about O unless the name says otherwise. pinocchio's fixed-base
centre of mass leaves out the root link, so the masses used here are read from the URDF itself
(every link, root included) and placed with pinocchio's frame placements.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import pinocchio as pin

from bridge.core.params import HexParams
from bridge.errors import ConfigError, InvalidInputError
from bridge.types import F64

N_JOINTS = 7
EE_FRAME = "ee"

# Stowed pose [rad]: upper arm swung back-down, elbow folded forward so the forearm and the
# gripper lie under the frame, every link origin at least 3 cm above the landing-gear plane and
# inside the gear footprint (tests/test_arm_model.py pins it). The gripper points forward.
Q_STOW: F64 = np.array([0.0, -1.0, 0.0, 2.55, 0.0, 0.0, 0.0])
# "Ready to reach" [rad]: elbow bent, Σ_E at (0.28, 0, 0.46) m in Σ_B (16 cm below the gear plane,
# in front of it) with the approach axis z_E horizontal forward (= x_B), fingers closing along
# y_B (R_BE = Ry(+90°)): the pose the side grasp of a vertical cylinder starts from.
Q_READY: F64 = np.array([0.0, 0.0402, 0.0, 0.8458, 0.0, 0.6848, 0.0])


def default_urdf_path() -> Path:
    """Path of the packaged ``arm7.urdf``."""
    return Path(str(resources.files("bridge.core").joinpath("data/arm7.urdf")))


@dataclass(frozen=True)
class LinkInertial:
    """One URDF link's inertial block: mass [kg], CoM and inertia about the CoM in the link frame."""

    name: str
    frame_id: int
    mass: float
    com_L: F64
    inertia_L: F64  # 3×3 [kg m²] about the link CoM, link-frame axes


def _floats(text: str | None, n: int, what: str) -> F64:
    vals = [float(t) for t in (text or "").split()] if text else [0.0] * n
    if len(vals) != n:
        raise ConfigError(f"URDF {what}: expected {n} numbers, got {text!r}")
    return np.asarray(vals, dtype=float)


def _parse_inertials(urdf_path: Path) -> dict[str, tuple[float, F64, F64]]:
    """URDF ``<inertial>`` of every link: name → (mass, com_L, inertia about com in link axes)."""
    root = ET.parse(urdf_path).getroot()
    out: dict[str, tuple[float, F64, F64]] = {}
    for link in root.findall("link"):
        inert = link.find("inertial")
        if inert is None:
            continue
        mass_el = inert.find("mass")
        if mass_el is None:
            raise ConfigError(f"URDF link {link.get('name')!r}: <inertial> without <mass>")
        m = float(mass_el.get("value", "0"))
        org = inert.find("origin")
        xyz = _floats(org.get("xyz") if org is not None else None, 3, "inertial origin xyz")
        rpy = _floats(org.get("rpy") if org is not None else None, 3, "inertial origin rpy")
        ie = inert.find("inertia")
        if ie is None:
            raise ConfigError(f"URDF link {link.get('name')!r}: <inertial> without <inertia>")
        g = {k: float(ie.get(k, "0")) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
        I_c = np.array(
            [
                [g["ixx"], g["ixy"], g["ixz"]],
                [g["ixy"], g["iyy"], g["iyz"]],
                [g["ixz"], g["iyz"], g["izz"]],
            ]
        )
        R = pin.rpy.rpyToMatrix(float(rpy[0]), float(rpy[1]), float(rpy[2]))
        out[str(link.get("name"))] = (m, xyz, R @ I_c @ R.T)
    return out


def _as_q(q: object, n: int = N_JOINTS, what: str = "q") -> F64:
    a = np.asarray(q, dtype=float)
    if a.shape != (n,):
        raise InvalidInputError(f"{what} must have shape ({n},), got {a.shape}")
    # One float sum is finite iff every entry is (overflow aside: then checked exactly).
    if not math.isfinite(sum(a.tolist())) and not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{what} contains NaN/Inf: {a!r}")
    return a


def _as_vec3(v: object, what: str) -> F64:
    a = np.asarray(v, dtype=float)
    if a.shape != (3,):
        raise InvalidInputError(f"{what} must have shape (3,), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{what} contains NaN/Inf: {a!r}")
    return a


class ArmModel:
    """The arm on the hex-rotor: FK, Jacobian (eq. 26), CoM offset r_OC^B, inertia about O, RNEA.

    Use :meth:`load`. Not thread-safe (one pinocchio ``Data`` is reused by every call).
    """

    def __init__(
        self,
        model: pin.Model,
        urdf_path: Path,
        mount_B: F64,
        R_mount: F64,
        hex_params: HexParams,
    ) -> None:
        self.model = model
        self.urdf_path = urdf_path
        self.mount_B = mount_B.copy()
        self.R_BA = R_mount.copy()  # arm_base → Σ_B
        # The default mount is axis-aligned: then the arm_base → Σ_B rotations are skipped.
        self._R_is_identity = bool(np.array_equal(self.R_BA, np.eye(3)))
        self.hex = hex_params
        self._data = model.createData()
        # q (bytes) whose joint placements and joint Jacobians self._data holds (one pinocchio
        # pass serves the CoM, the Jacobian and FK of one control cycle); b"" = none.
        self._kin_q = b""
        if not model.existFrame(EE_FRAME):
            raise ConfigError(f"URDF {urdf_path} has no frame {EE_FRAME!r}")
        self.ee_id: int = int(model.getFrameId(EE_FRAME))
        self.joint_names: tuple[str, ...] = tuple(str(n) for n in model.names[1:])
        self.q_lower: F64 = np.array(model.lowerPositionLimit, dtype=float)
        self.q_upper: F64 = np.array(model.upperPositionLimit, dtype=float)
        self.dq_max: F64 = np.array(model.velocityLimit, dtype=float)
        self.effort_max: F64 = np.array(model.effortLimit, dtype=float)
        links: list[LinkInertial] = []
        for name, (m, com, I_c) in _parse_inertials(urdf_path).items():
            if m <= 0.0:
                continue
            if not model.existFrame(name):
                raise ConfigError(f"URDF link {name!r} not found as a pinocchio frame")
            links.append(LinkInertial(name, int(model.getFrameId(name)), m, com, I_c))
        self.links: tuple[LinkInertial, ...] = tuple(links)
        self.arm_mass_kg: float = float(sum(li.mass for li in links))
        # Fixed-base RNEA: the recoil wrench must not contain the arm's weight (the SITL puts the
        # weight in as point masses), so this model's gravity is zero.
        self._model_rnea = model.copy()
        self._model_rnea.gravity = pin.Motion.Zero()
        self._data_rnea = self._model_rnea.createData()
        self._root_children = [j for j in range(1, model.njoints) if model.parents[j] == 0]
        # Fast CoM: links on the root are a constant moment; the rest is pinocchio's fixed-base
        # CoM (which covers exactly the moving joints' inertias) — checked here, else loop.
        fixed = [li for li in links if model.frames[li.frame_id].parentJoint == 0]
        self._m_fixed = float(sum(li.mass for li in fixed))
        self._mc_fixed_A = np.zeros(3)  # Σ m (placement · com) in arm_base, constant
        for li in fixed:
            M0 = model.frames[li.frame_id].placement
            self._mc_fixed_A += li.mass * (M0.translation + M0.rotation @ li.com_L)
        self._m_moving = self.arm_mass_kg - self._m_fixed
        m_pin = float(sum(model.inertias[j].mass for j in range(1, model.njoints)))
        self._fast_com = abs(m_pin - self._m_moving) < 1e-9
        self._I_hex = hex_params.inertia_matrix()

    # ----------------------------------------------------------------------------- loading
    @classmethod
    def load(
        cls,
        urdf_path: str | Path | None = None,
        mount_B: object = None,
        R_mount: object = None,
        hex_params: HexParams | None = None,
    ) -> ArmModel:
        """Load the URDF (default: the packaged ``arm7.urdf``), bolted at ``mount_B`` [m, Σ_B]
        (default ``HexParams.arm_mount_B``) with orientation ``R_mount`` (arm_base → Σ_B,
        default identity)."""
        hp = hex_params if hex_params is not None else HexParams()
        path = Path(urdf_path) if urdf_path is not None else default_urdf_path()
        if not path.is_file():
            raise ConfigError(f"arm URDF not found: {path}")
        model = pin.buildModelFromUrdf(str(path))
        if model.nq != N_JOINTS or model.nv != N_JOINTS:
            raise ConfigError(
                f"arm URDF {path} must have {N_JOINTS} revolute joints, got {model.nq}"
            )
        m_B = _as_vec3(hp.arm_mount_B if mount_B is None else mount_B, "mount_B")
        R = np.eye(3) if R_mount is None else np.asarray(R_mount, dtype=float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ConfigError(f"R_mount must be a finite 3×3 matrix, got {R!r}")
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0.0:
            raise ConfigError("R_mount is not a rotation matrix")
        return cls(model, path, m_B, R, hp)

    # ----------------------------------------------------------------------------- limits
    def clip_to_limits(self, q: object) -> F64:
        """q clipped into the URDF position limits [rad]."""
        # = np.clip (q is finite), without its call overhead
        return np.minimum(np.maximum(_as_q(q), self.q_lower), self.q_upper)

    def within_limits(self, q: object, margin: float = 0.0) -> bool:
        """Every joint within its URDF limits shrunk by ``margin`` [rad] (NaN margin: False)."""
        a = _as_q(q).tolist()
        m = float(margin)
        # a loop, not all() over a generator: this runs every arm cycle
        for x, lo, hi in zip(a, self.q_lower.tolist(), self.q_upper.tolist(), strict=True):
            if not lo + m <= x <= hi - m:
                return False
        return True

    # ----------------------------------------------------------------------------- kinematics
    def _kinematics(self, q: F64) -> None:
        """Joint placements and joint Jacobians of q in ``self._data`` (``computeJointJacobians``
        runs the forward kinematics too), unless it holds them already."""
        key = q.tobytes()
        if key != self._kin_q:
            pin.computeJointJacobians(self.model, self._data, q)
            self._kin_q = key

    def _fk_frames(self, q: F64) -> None:
        self._kinematics(q)
        pin.updateFramePlacements(self.model, self._data)

    def _frame_B(self, fid: int) -> tuple[F64, F64]:
        M = self._data.oMf[fid]
        return self.mount_B + self.R_BA @ M.translation, self.R_BA @ M.rotation

    def fk(self, q: object) -> tuple[F64, F64]:
        """(p_e_B [m], R_BE): Σ_E's origin in Σ_B (relative to O) and its rotation Σ_E → Σ_B."""
        a = _as_q(q)
        self._kinematics(a)
        M = pin.updateFramePlacement(self.model, self._data, self.ee_id)
        return self.mount_B + self.R_BA @ M.translation, self.R_BA @ M.rotation

    def jacobian(self, q: object) -> F64:
        """Eq. (26): J_e^B (6×7) with [v_e^B; ω_e^B] = J q̇ — the velocity of Σ_E's origin and
        Σ_E's angular velocity relative to the hex-rotor, both expressed in Σ_B."""
        a = _as_q(q)
        self._kinematics(a)
        J_A = pin.getFrameJacobian(
            self.model, self._data, self.ee_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        # LOCAL_WORLD_ALIGNED = axes of the root (arm_base), origin at ee: only rotate into Σ_B.
        if self._R_is_identity:
            return np.asarray(J_A, dtype=float)  # a fresh array per call (pinocchio copies out)
        J = np.empty((6, N_JOINTS))
        J[:3] = self.R_BA @ J_A[:3]
        J[3:] = self.R_BA @ J_A[3:]
        return J

    def fk_and_jacobian(self, q: object) -> tuple[F64, F64, F64]:
        """(p_e_B, R_BE, J_e^B) from one kinematics pass."""
        J = self.jacobian(q)  # runs the joint placements for q
        M = pin.updateFramePlacement(self.model, self._data, self.ee_id)
        return self.mount_B + self.R_BA @ M.translation, self.R_BA @ M.rotation, J

    def link_origins_B(self, q: object) -> dict[str, F64]:
        """Origin of every URDF link frame (and of ``ee``) in Σ_B [m]."""
        a = _as_q(q)
        self._fk_frames(a)
        out: dict[str, F64] = {}
        for f in self.model.frames:
            if f.type == pin.FrameType.BODY:
                out[str(f.name)] = (
                    self.mount_B
                    + self.R_BA @ self._data.oMf[self.model.getFrameId(f.name)].translation
                )
        return out

    def segment_lengths(self) -> tuple[float, float, float]:
        """(shoulder→elbow, elbow→wrist centre, wrist centre→ee) [m] of the S-R-S chain, from the
        placements of the elbow-pitch and wrist-pitch joints at q = 0; sum = reach (0.534 m)."""
        d = self.model.createData()
        q0 = np.zeros(N_JOINTS)
        pin.forwardKinematics(self.model, d, q0)
        pin.updateFramePlacements(self.model, d)
        names = self.joint_names
        p_s = d.oMi[1].translation
        p_el = d.oMi[names.index("elbow_pitch") + 1].translation
        p_wr = d.oMi[names.index("wrist_pitch") + 1].translation
        p_ee = d.oMf[self.ee_id].translation
        return (
            float(np.linalg.norm(p_el - p_s)),
            float(np.linalg.norm(p_wr - p_el)),
            float(np.linalg.norm(p_ee - p_wr)),
        )

    # ----------------------------------------------------------------------------- inertia
    def link_masses_and_positions(self, q: object) -> list[tuple[float, F64]]:
        """(mass [kg], CoM p_B [m]) of every massive link, root included; Σ m = 1.5 kg."""
        a = _as_q(q)
        self._fk_frames(a)
        out: list[tuple[float, F64]] = []
        for li in self.links:
            M = self._data.oMf[li.frame_id]
            out.append(
                (li.mass, self.mount_B + self.R_BA @ (M.translation + M.rotation @ li.com_L))
            )
        return out

    def total_mass(self, payload_kg: float = 0.0) -> float:
        """m of eqs. (3)–(5): hex-rotor + arm + gripped payload [kg]."""
        return self.hex.mass_kg + self.arm_mass_kg + self._payload_mass(payload_kg)

    @staticmethod
    def _payload_mass(payload_kg: float) -> float:
        m = float(payload_kg)
        if not math.isfinite(m) or m < 0.0:
            raise InvalidInputError(f"payload_kg must be finite and >= 0, got {payload_kg!r}")
        return m

    def _payload_point_B(self, payload_r_E: object) -> F64:
        """Payload CoM in Σ_B; assumes ``self._data`` holds the current frame placements."""
        r_E = np.zeros(3) if payload_r_E is None else _as_vec3(payload_r_E, "payload_r_E")
        p_e, R_BE = self._frame_B(self.ee_id)
        return p_e + R_BE @ r_E

    def _arm_first_moment_B(self, q: F64) -> F64:
        """Σ m_i p_i over the arm's links [kg m, Σ_B]; leaves ``self._data`` with the joint
        placements for q (frame placements only on the slow path)."""
        if self._fast_com:
            self._kinematics(q)
            c_A = pin.centerOfMass(self.model, self._data, pin.KinematicLevel.POSITION, False)
            mc_A = self._mc_fixed_A + self._m_moving * c_A
            if self._R_is_identity:
                out: F64 = mc_A + self.arm_mass_kg * self.mount_B
                return out
            return np.asarray(self.R_BA @ mc_A + self.arm_mass_kg * self.mount_B, dtype=float)
        s = np.zeros(3)
        for m, p in self.link_masses_and_positions(q):
            s += m * p
        return s

    def arm_com_B(self, q: object) -> F64:
        """CoM of the arm alone (with gripper) in Σ_B [m]."""
        return self._arm_first_moment_B(_as_q(q)) / self.arm_mass_kg

    def com_offset(self, q: object, payload_kg: float = 0.0, payload_r_E: object = None) -> F64:
        """r_OC^B of eqs. (3), (5) [m]: system CoM C (hex-rotor at O + arm links + an optional
        payload of ``payload_kg`` whose CoM is ``payload_r_E`` in Σ_E, default Σ_E's origin)."""
        a = _as_q(q)
        mp = self._payload_mass(payload_kg)
        if mp == 0.0 and self._fast_com and self._R_is_identity:
            # _arm_first_moment_B's fast path in plain floats, the same sums (every arm cycle)
            self._kinematics(a)
            c0, c1, c2 = pin.centerOfMass(
                self.model, self._data, pin.KinematicLevel.POSITION, False
            ).tolist()
            f0, f1, f2 = self._mc_fixed_A.tolist()
            b0, b1, b2 = (self.arm_mass_kg * self.mount_B).tolist()
            mm, mt = self._m_moving, self.hex.mass_kg + self.arm_mass_kg + mp
            return np.array(
                ((f0 + mm * c0 + b0) / mt, (f1 + mm * c1 + b1) / mt, (f2 + mm * c2 + b2) / mt)
            )
        s = self._arm_first_moment_B(a)
        if mp > 0.0:
            pin.updateFramePlacement(self.model, self._data, self.ee_id)
            s = s + mp * self._payload_point_B(payload_r_E)
        return s / (self.hex.mass_kg + self.arm_mass_kg + mp)

    def com_offset_jacobian(
        self, q: object, payload_kg: float = 0.0, payload_r_E: object = None
    ) -> F64:
        """∂r_OC^B/∂q (3×7) [m/rad]: ṙ_OC^B = this @ q̇ (hex-rotor held fixed)."""
        a = _as_q(q)
        mp = self._payload_mass(payload_kg)
        self._kin_q = b""  # the algorithm below rewrites the joint data
        Jc_A = pin.jacobianCenterOfMass(self.model, self._data, a, False)
        m_pin = float(self._data.mass[0])
        Jm = m_pin * (self.R_BA @ Jc_A)
        if mp > 0.0:
            J = self.jacobian(a)
            pin.updateFramePlacement(self.model, self._data, self.ee_id)
            r_E = np.zeros(3) if payload_r_E is None else _as_vec3(payload_r_E, "payload_r_E")
            r_B = self.R_BA @ self._data.oMf[self.ee_id].rotation @ r_E
            # point fixed in Σ_E: v = v_e + ω × r
            Jm = Jm + mp * (J[:3] - np.cross(r_B[:, None], J[3:], axis=0))
        return np.asarray(Jm / (self.hex.mass_kg + self.arm_mass_kg + mp), dtype=float)

    def inertia_O(self, q: object, payload_kg: float = 0.0, payload_r_E: object = None) -> F64:
        """System inertia about O in Σ_B [kg m²] — hex-rotor inertia plus every arm link (own
        inertia rotated into Σ_B + parallel-axis term) plus the payload as a point mass. Eq. (5)
        takes the inertia about C: :meth:`inertia_C`."""
        a = _as_q(q)
        mp = self._payload_mass(payload_kg)
        self._fk_frames(a)
        I_O = self._I_hex.copy()
        eye = np.eye(3)
        for li in self.links:
            M = self._data.oMf[li.frame_id]
            R = self.R_BA @ M.rotation
            p = self.mount_B + self.R_BA @ (M.translation + M.rotation @ li.com_L)
            I_O += R @ li.inertia_L @ R.T + li.mass * (float(p @ p) * eye - np.outer(p, p))
        if mp > 0.0:
            p = self._payload_point_B(payload_r_E)
            I_O += mp * (float(p @ p) * eye - np.outer(p, p))
        return I_O

    def inertia_C(self, q: object, payload_kg: float = 0.0, payload_r_E: object = None) -> F64:
        """I of eq. (5): system inertia about the system CoM C in Σ_B [kg m²], from
        :meth:`inertia_O` by the parallel-axis theorem, I_C = I_O − m (|r|² 1 − r rᵀ) with
        r = r_OC (:meth:`com_offset`) and m the total mass."""
        I_O = self.inertia_O(q, payload_kg, payload_r_E)
        r = self.com_offset(q, payload_kg, payload_r_E)
        m = self.total_mass(payload_kg)
        return np.asarray(I_O - m * (float(r @ r) * np.eye(3) - np.outer(r, r)), dtype=float)

    # ----------------------------------------------------------------------------- dynamics
    def rnea_mount_wrench(self, q: object, dq: object, ddq: object) -> tuple[F64, F64]:
        """(f_B [N], tau_B [N m] about O): the wrench the moving arm exerts on the hex-rotor at
        the mount, gravity excluded, for a base held fixed (fixed-base RNEA). It is the negative
        rate of the arm's momentum: f_B = −m_arm a_c, tau_B = −dh_O/dt.

        Meant to be added to a rigid-body FDM that already carries the arm's links as point
        masses (weight, CoM shift, inertia): this is the part caused by the joint motion itself.
        The cross terms between the hex-rotor's own rotation and the joint rates (Coriolis of the
        base motion) are not in it."""
        a = _as_q(q)
        v = _as_q(dq, what="dq")
        acc = _as_q(ddq, what="ddq")
        pin.rnea(self._model_rnea, self._data_rnea, a, v, acc)
        # data.f[j]: spatial force the parent exerts on joint j's subtree, in joint j's frame.
        f_A = np.zeros(3)
        tau_A = np.zeros(3)
        for j in self._root_children:
            # liMi (not oMi, which rnea leaves stale) = placement in arm_base for a root child
            fj = self._data_rnea.liMi[j].act(self._data_rnea.f[j])
            f_A += fj.linear
            tau_A += fj.angular
        f_B = -(self.R_BA @ f_A)
        tau_B = -(self.R_BA @ tau_A) + np.cross(self.mount_B, f_B)
        return f_B, tau_B

    def joint_torques(self, q: object, dq: object, ddq: object, g_B: object = None) -> F64:
        """Fixed-base inverse dynamics τ [N m] with gravity ``g_B`` [m/s², Σ_B] (default none)."""
        a = _as_q(q)
        v = _as_q(dq, what="dq")
        acc = _as_q(ddq, what="ddq")
        if g_B is None:
            return np.array(pin.rnea(self._model_rnea, self._data_rnea, a, v, acc), dtype=float)
        g_A = self.R_BA.T @ _as_vec3(g_B, "g_B")
        self.model.gravity = pin.Motion(g_A, np.zeros(3))
        self._kin_q = b""  # rnea rewrites the joint data
        return np.array(pin.rnea(self.model, self._data, a, v, acc), dtype=float)
