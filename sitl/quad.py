"""The 6-DOF quadcopter plant: eqs. 1–6 of the paper with first-order rotor dynamics.

State, shape ``(batch, 16)``: the paper's 12 states (eq. 7, layout in
:mod:`companion.core.model`) followed by the four rotor speeds ω₁…ω₄ [rad/s]. Frame: x, y
horizontal, z up (ENU). Every function here is pure and vectorised over the leading batch axis;
parameters may be floats or ``(batch,)`` arrays.
"""

from __future__ import annotations

import numpy as np

from companion.core import model as m
from companion.core.model import F64
from companion.core.params import MotorParams, QuadParams, col, vec

N_MOTOR = 4
N_QUAD = m.N_STATE + N_MOTOR
OMEGA = slice(m.N_STATE, N_QUAD)


def mixer_matrix(p: QuadParams) -> F64:
    """M with [U1 U2 U3 U4] = M·[ω₁² ω₂² ω₃² ω₄²], shape ``(batch|1, 4, 4)``.

    '+' configuration (rotor numbering in :class:`QuadParams`): U1 = b Σω², U2 = b l (ω₄² − ω₂²)
    (roll, eq. 1), U3 = b l (ω₃² − ω₁²) (pitch, eq. 2), U4 = d (ω₂² + ω₄² − ω₁² − ω₃²) (yaw, eq. 3).
    """
    b = np.asarray(p.thrust_coeff_n_s2, dtype=float).reshape(-1)
    d = np.asarray(p.drag_coeff_n_m_s2, dtype=float).reshape(-1)
    arm = np.asarray(p.arm_length_m, dtype=float).reshape(-1)
    n = max(b.size, d.size, arm.size)
    b, d, arm = (np.broadcast_to(v, (n,)) for v in (b, d, arm))
    mm = np.zeros((n, 4, 4))
    mm[:, 0, :] = b[:, None]
    mm[:, 1, 1], mm[:, 1, 3] = -b * arm, b * arm
    mm[:, 2, 0], mm[:, 2, 2] = -b * arm, b * arm
    mm[:, 3, :] = d[:, None] * np.array([-1.0, 1.0, -1.0, 1.0])
    return mm


def hover_rotor_speed_rad_s(p: QuadParams) -> F64:
    """ω at hover, each rotor carrying m·g/4: sqrt(m g / (4 b)) [rad/s], shape ``(batch|1,)``."""
    return np.sqrt(np.asarray(p.hover_thrust_n, dtype=float).reshape(-1)
                   / (4.0 * np.asarray(p.thrust_coeff_n_s2, dtype=float).reshape(-1)))


def hover_state(p: QuadParams, batch: int, pos_m: F64 | None = None) -> F64:
    """Hover at ``pos_m`` (``(batch, 3)`` or ``(3,)``, default origin), level, rotors at the
    hover speed; an equilibrium of :func:`rhs` with no external force."""
    x = np.zeros((batch, N_QUAD))
    if pos_m is not None:
        x[:, m.POS] = pos_m
    x[:, OMEGA] = hover_rotor_speed_rad_s(p)[:, None]
    return x


def rotor_speed_command(u_cmd: F64, p: QuadParams, mp: MotorParams, mixer_inv: F64) -> F64:
    """Rotor speeds that produce the wrench ``u_cmd`` = [U1 U2 U3 U4] (``(batch, 4)``) within the
    motor limits [rad/s], ``(batch, 4)``. ``mixer_inv`` is ``inv(mixer_matrix(p))``.

    Saturation keeps the torques and gives up collective thrust first, as PX4's and ArduPilot's
    mixers do (attitude authority before altitude): the per-rotor deviations from the mean ω²
    are kept (scaled down only if even their spread exceeds the motor range) and the mean is
    clipped so every rotor stays inside [ω_min², ω_max²]. A plain per-rotor clip would turn a
    thrust ceiling into a loss of attitude control.
    """
    w2 = apply_rowwise(mixer_inv, u_cmd)
    lo = col(mp.min_speed_rad_s) ** 2
    hi = col(mp.max_speed_rad_s) ** 2
    mean = w2.mean(axis=1, keepdims=True)
    dev = w2 - mean
    spread = dev.max(axis=1, keepdims=True) - dev.min(axis=1, keepdims=True)
    scale = np.minimum(1.0, (hi - lo) / np.maximum(spread, 1e-12))
    dev = dev * scale
    mean = np.clip(mean, lo - dev.min(axis=1, keepdims=True), hi - dev.max(axis=1, keepdims=True))
    return np.sqrt(np.clip(mean + dev, lo, hi))


def apply_rowwise(mat: F64, v: F64) -> F64:
    """Row-wise ``mat @ v`` for ``mat`` ``(batch|1, n, k)``, ``v`` ``(batch, k)``.

    An explicit product-and-sum rather than BLAS or einsum, so that a row gives bit-for-bit the
    same result whether it is computed alone or inside a batch (BLAS kernels change their
    summation order with the shapes)."""
    return (mat * v[:, None, :]).sum(axis=2)


def rhs(x: F64, omega_cmd: F64, force_ext_n: F64, p: QuadParams, mp: MotorParams,
        mixer: F64) -> F64:
    """dx/dt of the quadcopter, shape ``(batch, 16)``.

    ``omega_cmd`` ``(batch, 4)`` commanded rotor speeds [rad/s]; ``force_ext_n`` ``(batch, 3)``
    world-frame external force (tether, drag) [N] (F_D of eqs. 4–6). ``mixer`` from
    :func:`mixer_matrix`.
    """
    omega = x[:, OMEGA]
    u = apply_rowwise(mixer, omega * omega)
    mass, g = vec(p.mass_kg), vec(p.gravity_m_s2)
    ix, iy, iz = vec(p.inertia_x_kg_m2), vec(p.inertia_y_kg_m2), vec(p.inertia_z_kg_m2)
    phi_d, theta_d, psi_d = x[:, m.PHI_D], x[:, m.THETA_D], x[:, m.PSI_D]
    dx = np.empty_like(x)
    dx[:, m.PHI] = phi_d
    dx[:, m.THETA] = theta_d
    dx[:, m.PSI] = psi_d
    dx[:, m.PHI_D] = theta_d * psi_d * (iy - iz) / ix + u[:, 1] / ix    # eq. 1
    dx[:, m.THETA_D] = phi_d * psi_d * (iz - ix) / iy + u[:, 2] / iy    # eq. 2
    dx[:, m.PSI_D] = phi_d * theta_d * (ix - iy) / iz + u[:, 3] / iz    # eq. 3
    dirn = m.thrust_direction(x[:, m.PHI], x[:, m.THETA], x[:, m.PSI])
    acc = dirn * (u[:, 0] / mass)[:, None] + force_ext_n / mass[:, None]
    acc[:, 2] -= g                                                     # eqs. 4–6
    dx[:, m.X], dx[:, m.Y], dx[:, m.Z] = x[:, m.X_D], x[:, m.Y_D], x[:, m.Z_D]
    dx[:, m.X_D], dx[:, m.Y_D], dx[:, m.Z_D] = acc[:, 0], acc[:, 1], acc[:, 2]
    dx[:, OMEGA] = (omega_cmd - omega) / col(mp.time_constant_s)       # motor dynamics
    return dx


def drag_force_n(vel_m_s: F64, wind_m_s: F64, p: QuadParams) -> F64:
    """Quadratic body drag −c·|v_air|·v_air with v_air = v − v_wind [N], ``(batch, 3)``."""
    v_air = vel_m_s - wind_m_s
    return -col(p.aero_drag_n_s2_m2) * np.linalg.norm(v_air, axis=1, keepdims=True) * v_air
