"""Euler attitude between the MAVLink convention (FRD body in NED) and the paper's (FLU in ENU).

MAVLink ``ATTITUDE`` carries roll, pitch, yaw as ZYX Euler angles of the FRD body in the NED
world; the control core (``companion.core``) wants ZYX Euler angles Φ, Θ, Ψ of the FLU body in
the ENU world (REP 103, the paper's angles). With ``T`` the ENU→NED axis swap (x↔y, −z) and
``D`` the FLU→FRD flip (−y, −z), both symmetric and their own inverse:

    R_ned_frd = T · R_enu_flu · D,   so   R_enu_flu = T · R_ned_frd · D.

Worked out, this is exactly Φ = roll, Θ = −pitch, Ψ = π/2 − yaw (wrapped) for every attitude
(the body x axis is shared; FLU's y points the other way, so a nose-up pitch is a negative Θ);
the tests check the matrix form against that closed form. Pure numpy, scalars in and out; body
rates convert with :func:`protocols.frames.frd_to_flu`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

_T = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_D = np.diag([1.0, -1.0, -1.0])


def rotation_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> NDArray[np.float64]:
    """R = R_z(yaw)·R_y(pitch)·R_x(roll), body to world, ``(3, 3)``."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([
        [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
        [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
        [-sp, sr * cp, cr * cp],
    ])


def euler_zyx(r: NDArray[np.float64]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) [rad] of a body-to-world rotation matrix, ZYX; pitch in [−π/2, π/2]."""
    roll = math.atan2(float(r[2, 1]), float(r[2, 2]))
    pitch = -math.asin(max(-1.0, min(1.0, float(r[2, 0]))))
    yaw = math.atan2(float(r[1, 0]), float(r[0, 0]))
    return roll, pitch, yaw


def euler_ned_frd_to_enu_flu(roll_rad: float, pitch_rad: float,
                             yaw_rad: float) -> tuple[float, float, float]:
    """MAVLink ATTITUDE (roll, pitch, yaw of FRD in NED) → (Φ, Θ, Ψ) of FLU in ENU [rad]."""
    return euler_zyx(_T @ rotation_zyx(roll_rad, pitch_rad, yaw_rad) @ _D)


def euler_enu_flu_to_ned_frd(phi_rad: float, theta_rad: float,
                             psi_rad: float) -> tuple[float, float, float]:
    """(Φ, Θ, Ψ) of FLU in ENU → (roll, pitch, yaw) of FRD in NED [rad]; inverse of the above."""
    return euler_zyx(_T @ rotation_zyx(phi_rad, theta_rad, psi_rad) @ _D)


__all__ = ["euler_enu_flu_to_ned_frd", "euler_ned_frd_to_enu_flu", "euler_zyx", "rotation_zyx"]
