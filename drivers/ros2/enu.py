"""This project's frames (Σ_I NED, Σ_B FRD) → ROS's (REP 103: world ENU, body FLU).

- world: ENU x = east = NED y, ENU y = north = NED x, ENU z = up = −NED z:
  ``p_ENU = T p_NED`` with ``T = [[0,1,0],[1,0,0],[0,0,−1]]`` (a reflection: T = Tᵀ = T⁻¹);
- body: FLU x = forward = FRD x, FLU y = left = −FRD y, FLU z = up = −FRD z:
  ``v_FLU = B v_FRD`` with ``B = diag(1, −1, −1)``;
- attitude: ``R_ENU_FLU = T R_NED_FRD B`` (a proper rotation: the two reflections cancel). A NED
  yaw ψ (from north towards east) is the ENU yaw π/2 − ψ (from east towards north).

Quaternions in and out are this project's (w, x, y, z); :mod:`drivers.ros2.cdr` puts them on
the wire in ROS's (x, y, z, w) field order.
"""

from __future__ import annotations

import numpy as np

from bridge.core.frames import quat_to_rot, rot_to_quat
from bridge.types import F64

T_ENU_NED: F64 = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
B_FLU_FRD: F64 = np.diag([1.0, -1.0, -1.0])


def p_enu(p_I: F64) -> F64:
    """A NED position or vector [m, m/s…] → ENU."""
    out: F64 = T_ENU_NED @ np.asarray(p_I, dtype=float)
    return out


def R_enu_flu(R_IB: F64) -> F64:
    """The body FRD → NED rotation → the body FLU → ENU rotation."""
    out: F64 = T_ENU_NED @ R_IB @ B_FLU_FRD
    return out


def q_enu_flu(q_IB: F64) -> F64:
    """(w, x, y, z) of body FRD → NED → (w, x, y, z) of body FLU → ENU."""
    return rot_to_quat(R_enu_flu(quat_to_rot(q_IB)))


def v_flu(v_I: F64, q_IB: F64) -> F64:
    """A NED velocity → the same velocity in the body's FLU axes (nav_msgs/Odometry's twist is
    in ``child_frame_id``): ``v_FLU = B R_IBᵀ v_NED``."""
    out: F64 = B_FLU_FRD @ quat_to_rot(q_IB).T @ np.asarray(v_I, dtype=float)
    return out
