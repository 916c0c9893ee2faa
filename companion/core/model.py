"""The quadcopter's model as the paper writes it: state layout (eq. 7), the hover linearisation
(eqs. 9–17) and the extended model with the tether force as states (eqs. 26–34).

Frame: the paper's inertial frame, x and y horizontal, z up (we take x east, y north: ENU).
Both the emulated autopilot (``sitl``) and the tether-force observer (``companion.core.eso``)
build on these matrices, so the plant the autopilot is designed for and the model the observer
inverts are one and the same.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from companion.core.params import QuadParams

F64 = npt.NDArray[np.float64]

# eq. 7: x = [Φ Φ̇ Θ Θ̇ Ψ Ψ̇ x ẋ y ẏ z ż]
PHI, PHI_D, THETA, THETA_D, PSI, PSI_D, X, X_D, Y, Y_D, Z, Z_D = range(12)
N_STATE = 12
POS = np.array([X, Y, Z])
VEL = np.array([X_D, Y_D, Z_D])
ATT = np.array([PHI, THETA, PSI])
RATES = np.array([PHI_D, THETA_D, PSI_D])
N_INPUT_M = 4  # eq. 16: u_m = [U1 U2 U3 U4]
N_INPUT_D = 3  # eq. 17: u_D = [F_Dx F_Dy F_Dz]


def _scalar(v: object) -> float:
    arr = np.asarray(v, dtype=float)
    if arr.size != 1:
        raise ValueError("the linear model is built for one parameter set; unstack a batch first")
    return float(arr.reshape(-1)[0])


def hover_linearisation(p: QuadParams) -> tuple[F64, F64, F64]:
    """A (12×12), B_m (12×4), B_D (12×3) of eqs. 12–17, linearised at hover (eqs. 9–10).

    At the nominal point x_n = 0, u_n = [m g, 0, 0, 0, 0, 0, 0] (reading notes on eqs. 9–10),
    eqs. 4–6 give ẍ ≈ g·Θ, ÿ ≈ −g·Φ, z̈ ≈ δU1/m, and eqs. 1–3 give Φ̈ = U2/I_x, Θ̈ = U3/I_y,
    Ψ̈ = U4/I_z (the gyroscopic terms are products of rates, zero to first order).
    """
    m = _scalar(p.mass_kg)
    g = _scalar(p.gravity_m_s2)
    ix, iy, iz = (_scalar(p.inertia_x_kg_m2), _scalar(p.inertia_y_kg_m2),
                  _scalar(p.inertia_z_kg_m2))
    a = np.zeros((N_STATE, N_STATE))
    for pos, vel in ((PHI, PHI_D), (THETA, THETA_D), (PSI, PSI_D), (X, X_D), (Y, Y_D), (Z, Z_D)):
        a[pos, vel] = 1.0
    a[X_D, THETA] = g   # eq. 4 at hover: (cosΦ sinΘ cosΨ + sinΦ sinΨ)·U1/m ≈ Θ·g
    a[Y_D, PHI] = -g    # eq. 5 (corrected): (cosΦ sinΘ sinΨ − sinΦ cosΨ)·U1/m ≈ −Φ·g
    b_m = np.zeros((N_STATE, N_INPUT_M))
    b_m[Z_D, 0] = 1.0 / m
    b_m[PHI_D, 1] = 1.0 / ix
    b_m[THETA_D, 2] = 1.0 / iy
    b_m[PSI_D, 3] = 1.0 / iz
    b_d = np.zeros((N_STATE, N_INPUT_D))
    b_d[X_D, 0] = b_d[Y_D, 1] = b_d[Z_D, 2] = 1.0 / m
    return a, b_m, b_d


def position_output_matrix() -> F64:
    """C of eq. 23: picks X, Y, Z out of the 12-state vector (3×12)."""
    c = np.zeros((3, N_STATE))
    c[0, X] = c[1, Y] = c[2, Z] = 1.0
    return c


def extended_model(p: QuadParams) -> tuple[F64, F64, F64]:
    """A_o (15×15), B_o (15×4), C_o (12×15) of eqs. 26–33: the tether force as three states
    with zero rate of change (eq. 27), every one of the 12 rigid-body states measured (eq. 33)."""
    a, b_m, b_d = hover_linearisation(p)
    a_o = np.zeros((15, 15))
    a_o[:12, :12] = a
    a_o[:12, 12:] = b_d
    b_o = np.zeros((15, N_INPUT_M))
    b_o[:12] = b_m
    c_o = np.hstack([np.eye(12), np.zeros((12, 3))])
    return a_o, b_o, c_o


def rotation_zyx(phi: F64, theta: F64, psi: F64) -> F64:
    """Body-to-world rotation R = R_z(Ψ)·R_y(Θ)·R_x(Φ), shape ``(..., 3, 3)``; its third column
    is the thrust direction of eqs. 4–6 (with the eq. 5 correction)."""
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(theta), np.sin(theta)
    cp, sp = np.cos(psi), np.sin(psi)
    r = np.empty((*np.shape(phi), 3, 3))
    r[..., 0, 0] = ct * cp
    r[..., 0, 1] = sf * st * cp - cf * sp
    r[..., 0, 2] = cf * st * cp + sf * sp
    r[..., 1, 0] = ct * sp
    r[..., 1, 1] = sf * st * sp + cf * cp
    r[..., 1, 2] = cf * st * sp - sf * cp
    r[..., 2, 0] = -st
    r[..., 2, 1] = sf * ct
    r[..., 2, 2] = cf * ct
    return r


def thrust_direction(phi: F64, theta: F64, psi: F64) -> F64:
    """World-frame unit thrust direction (third column of R), shape ``(..., 3)`` (eqs. 4–6)."""
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(theta), np.sin(theta)
    cp, sp = np.cos(psi), np.sin(psi)
    out = np.empty((*np.shape(cf), 3))   # filled in place: np.stack costs more than the maths
    out[..., 0] = cf * st * cp + sf * sp     # eq. 4
    out[..., 1] = cf * st * sp - sf * cp     # eq. 5, corrected (reading notes)
    out[..., 2] = cf * ct                    # eq. 6
    return out
