"""The emulated autopilot's position loop: LQR with integral action (eqs. 18–25).

Designed on the hover linearisation of :mod:`companion.core.model` with ``control.lqr`` on the
augmented model (eqs. 24–25): x̄ = [x; ∫(r − y)], Ā = [[A, 0], [−C, 0]], B̄ = [B_m; 0],
Q = q·I₁₅, R = r·I₄ (reading of §3.1 in :class:`companion.core.params.LqrParams`).

The law is eq. 21 written in error coordinates, u_m = u_n − K·(x − x_ref) − K_I·ξ with
ξ̇ = r − y: the integral state is the paper's, and the proportional part acts on the error to the
reference state x_ref (reference position, velocity and yaw, zero attitude and rates). At a
constant reference this is the paper's law up to a constant the integrator would otherwise have to
build up, so it has the same closed-loop poles and a much smaller transient.

The law is evaluated continuously inside the physics right-hand side (a real autopilot's
inner loops run at 250 Hz–1 kHz, far above the physics of interest); actuator saturation is the
rotor-speed clip of :func:`sitl.quad.rotor_speed_command`.
"""

from __future__ import annotations

import dataclasses

import control
import numpy as np

from companion.core import model as m
from companion.core.model import F64
from companion.core.params import LqrParams, QuadParams, unstack, vec
from sitl.quad import apply_rowwise

N_INTEGRATOR = 3
# A setpoint row, world frame ENU (z up): [x, y, z, vx, vy, vz, yaw] [m, m, m, m/s, m/s, m/s, rad].
SP_POS = slice(0, 3)
SP_VEL = slice(3, 6)
SP_YAW = 6
N_SETPOINT = 7


@dataclasses.dataclass(frozen=True)
class LqrDesign:
    """Gains of one or a batch of LQR-I designs: ``k`` ``(batch|1, 4, 15)`` = [K  K_I]."""

    k: F64
    closed_loop_poles: F64
    """Eigenvalues of Ā − B̄K, ``(batch|1, 15)`` [1/s]."""


def _batch_size(*params: object) -> int:
    sizes = {np.asarray(getattr(p, f.name)).size for p in params
             for f in dataclasses.fields(p)  # type: ignore[arg-type]
             if isinstance(getattr(p, f.name), np.ndarray)}
    return max(sizes) if sizes else 1


def augmented_model(p: QuadParams) -> tuple[F64, F64]:
    """Ā (15×15) and B̄ (15×4) of eqs. 24–25 for a scalar parameter set."""
    a, b_m, _ = m.hover_linearisation(p)
    c = m.position_output_matrix()
    a_bar = np.zeros((15, 15))
    a_bar[:12, :12] = a
    a_bar[12:, :12] = -c
    b_bar = np.vstack([b_m, np.zeros((3, 4))])
    return a_bar, b_bar


def design(p: QuadParams, w: LqrParams) -> LqrDesign:
    """LQR-I gains for every parameter set in a (possibly batched) ``p``, ``w``."""
    n = _batch_size(p, w)
    ks, poles = [], []
    for i in range(n):
        pi, wi = unstack(p, i), unstack(w, i)
        a_bar, b_bar = augmented_model(pi)
        q = float(wi.q_scale) * np.eye(15)
        r = float(wi.r_scale) * np.eye(4)
        k, _, e = control.lqr(a_bar, b_bar, q, r)
        ks.append(np.asarray(k))
        poles.append(np.asarray(e))
    return LqrDesign(k=np.stack(ks), closed_loop_poles=np.stack(poles))


def reference_state(setpoint: F64) -> F64:
    """x_ref ``(batch, 12)`` from setpoint rows ``(batch, 7)``: position, velocity, yaw."""
    xr = np.zeros((setpoint.shape[0], m.N_STATE))
    xr[:, m.POS] = setpoint[:, SP_POS]
    xr[:, m.VEL] = setpoint[:, SP_VEL]
    xr[:, m.PSI] = setpoint[:, SP_YAW]
    return xr


def heading_frame(xbar: F64, yaw_rad: F64) -> F64:
    """x̄ with its horizontal position, velocity and integral errors turned into the heading
    frame (rotated by −Ψ), ``(batch, 15)``.

    The gains are designed at Ψ = 0, where ẍ ≈ gΘ and ÿ ≈ −gΦ; at another heading the same
    relations hold in the frame turned by Ψ, so the errors are expressed there — what every
    multicopter position controller does. At Ψ = 0 this is the identity, bit for bit.
    """
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    out = xbar.copy()
    for ix, iy in ((m.X, m.Y), (m.X_D, m.Y_D), (12, 13)):
        ex, ey = xbar[:, ix], xbar[:, iy]
        out[:, ix] = c * ex + s * ey
        out[:, iy] = -s * ex + c * ey
    return out


def wrench_command(x12: F64, integ: F64, setpoint: F64, gains: LqrDesign, p: QuadParams) -> F64:
    """u_m = [U1 U2 U3 U4] ``(batch, 4)`` [N, N·m] from the rigid-body state ``(batch, 12)``,
    the integral state ξ ``(batch, 3)`` [m·s] and the setpoint ``(batch, 7)`` (eq. 21)."""
    err = x12 - reference_state(setpoint)
    err[:, m.PSI] = np.angle(np.exp(1j * err[:, m.PSI]))   # yaw error wrapped to (−π, π]
    xbar = heading_frame(np.concatenate([err, integ], axis=1), x12[:, m.PSI])
    u = -apply_rowwise(gains.k, xbar)
    u[:, 0] += vec(p.hover_thrust_n)
    return u


def integrator_rate(x12: F64, setpoint: F64) -> F64:
    """ξ̇ = e = r − y, ``(batch, 3)`` [m] (eq. 20)."""
    return setpoint[:, SP_POS] - x12[:, m.POS]
