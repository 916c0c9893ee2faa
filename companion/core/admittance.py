"""The follower's admittance: a virtual mass-spring-damper driven by the tether force
(eqs. 40–41), per horizontal axis, discretised exactly.

    m_v R̈ + b_v Ṙ + k_v R = b_v Ẋ_D + k_v X_D + F̂          (eq. 40, x; eq. 41, y)

R is the follower's reference position, F̂ the estimated tether force on the follower, Ẋ_D the
desired velocity: zero "without velocity estimation", the estimated leader velocity "with" it
(§2.4). The paper does not say what X_D is; we take X_D = ∫Ẋ_D dt from where the vehicle
became the follower, so that with no force R follows the desired motion exactly and the weak
spring k_v pulls only towards that motion (with Ẋ_D = 0 it is the anchor where following
started).

State per axis: [R, Ṙ, X_D] [m, m/s, m]; inputs held over a control period: [F̂, Ẋ_D]
[N, m/s]. A = [[0, 1, 0], [−k/m, −b/m, k/m], [0, 0, 0]], B = [[0, 0], [1/m, b/m], [0, 1]],
discretised by zero-order hold (matrix exponential), so the discrete response equals the
continuous one at the sample instants for held inputs.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg

from companion.core.model import F64
from companion.core.params import AdmittanceParams, unstack

REF, REF_D, DES = 0, 1, 2
N_ADM = 3


@dataclasses.dataclass(frozen=True)
class AdmittanceDesign:
    """Discrete admittance, per batch element: Φ ``(b|1, 3, 3)``, Γ ``(b|1, 3, 2)``."""

    phi: F64
    gamma: F64
    dt_s: float


def continuous(p: AdmittanceParams) -> tuple[F64, F64]:
    """(A, B) of eq. 40 for a scalar parameter set (module docstring)."""
    mv, bv, kv = float(p.mass_kg), float(p.damping_n_s_m), float(p.stiffness_n_m)
    a = np.array([[0.0, 1.0, 0.0], [-kv / mv, -bv / mv, kv / mv], [0.0, 0.0, 0.0]])
    b = np.array([[0.0, 0.0], [1.0 / mv, bv / mv], [0.0, 1.0]])
    return a, b


def discretise(p: AdmittanceParams, dt_s: float) -> tuple[F64, F64]:
    """(Φ, Γ) of the exact ZOH discretisation for a scalar set: expm([[A, B], [0, 0]]·T)
    (equal to ``control.c2d(..., 'zoh')``, tests/test_core.py)."""
    a, b = continuous(p)
    m = np.zeros((5, 5))
    m[:3, :3] = a * dt_s
    m[:3, 3:] = b * dt_s
    e = scipy.linalg.expm(m)
    return e[:3, :3], e[:3, 3:]


def design(p: AdmittanceParams, dt_s: float) -> AdmittanceDesign:
    """Exact ZOH discretisation at the control period ``dt_s`` [s] for each set in ``p``
    (each distinct set computed once: a sweep's repeats share it)."""
    n = max(np.asarray(getattr(p, f.name)).size for f in dataclasses.fields(p))
    cache: dict[tuple[float, float, float], tuple[F64, F64]] = {}
    phis, gammas = [], []
    for i in range(n):
        pi = unstack(p, i)
        key = (float(pi.mass_kg), float(pi.damping_n_s_m), float(pi.stiffness_n_m))
        if key not in cache:
            cache[key] = discretise(pi, dt_s)
        phis.append(cache[key][0])
        gammas.append(cache[key][1])
    return AdmittanceDesign(phi=np.stack(phis), gamma=np.stack(gammas), dt_s=dt_s)


def reset(pos_m: F64, vel_m_s: F64) -> F64:
    """Bumpless start ``(batch, 2, 3)``: R = the vehicle's position, Ṙ = its velocity,
    X_D = its position, per horizontal axis (``pos_m``, ``vel_m_s`` ``(batch, 2)``)."""
    s = np.empty((pos_m.shape[0], 2, N_ADM))
    s[:, :, REF] = pos_m
    s[:, :, REF_D] = vel_m_s
    s[:, :, DES] = pos_m
    return s


def step(state: F64, force_n: F64, desired_vel_m_s: F64, d: AdmittanceDesign) -> F64:
    """Advance ``state`` ``(batch, 2, 3)`` one period with the force on the follower
    ``(batch, 2)`` [N] and the desired velocity ``(batch, 2)`` [m/s] held (eqs. 40–41)."""
    u = np.empty((*force_n.shape, 2))                          # (b, 2 axes, 2 inputs)
    u[:, :, 0] = force_n
    u[:, :, 1] = desired_vel_m_s
    phi = d.phi[:, None]                                        # same for both axes
    gamma = d.gamma[:, None]
    out: F64 = ((phi * state[:, :, None, :]).sum(axis=3)
                + (gamma * u[:, :, None, :]).sum(axis=3))
    return out


def reference(state: F64) -> tuple[F64, F64]:
    """(R ``(batch, 2)`` [m], Ṙ ``(batch, 2)`` [m/s]) of the admittance state."""
    return state[:, :, REF], state[:, :, REF_D]
