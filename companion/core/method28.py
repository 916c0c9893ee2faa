"""The comparison method [28] (Tognon, Alami, Siciliano, T-RO 2021): an admittance on the
*leader*, so that the tether force it feels slows it down and the tension stays bounded.

Re-implemented from its description (shared/reference/tether-ros-zenoh.md §1.1); the
published law, with the inner position loop taken as ideal (v̇_R = u_R):

    M_A v̇_R = −B_A v_R − f_c + u_A,   u_A = K_H e_R + f_c^r,   e_R = p_R^r − p_R

where −f_c is the cable's force on the robot (our F̂ on the quad), p_R^r the leader's mission
reference and f_c^r a constant desired cable force. What we assumed, each a field of
:class:`Method28Params`:

- only the horizontal plane is admitted (K_H = diag(k_H, k_H, 0) as in the public
  re-implementation); the altitude keeps the mission reference; f_c^r is vertical in [28]'s
  equilibrium, so it has no horizontal part here;
- K_H·e_R is saturated to ``guide_force_max_n`` — [28] bounds the guiding force by
  "maneuver regulation"; a norm saturation is the simplest form of that bound;
- M_A = 0.8 kg and B_A = 2.4 N·s/m are the 2021 paper's values, k_H = 15 N/m the public
  re-implementation's (its authors call their constants their own interpretation);
- e_R uses the admittance's own position state p_R (ideal inner tracking, as [28] assumes);
- the follower (rover) runs our admittance *without* velocity estimation, standing in for
  [28]'s passive human (a mass-damper pulled by the cable).

State per horizontal axis: [p_R, v_R]; the force and the saturated guide force are held over a
control period and the linear part is discretised exactly (ZOH).
"""

from __future__ import annotations

import dataclasses

import control
import numpy as np

from companion.core.model import F64
from companion.core.params import _check


@dataclasses.dataclass(frozen=True)
class Method28Params:
    """[28]'s leader admittance (module docstring for the source of each value)."""

    mass_kg: float = 0.8
    """M_A [kg]."""
    damping_n_s_m: float = 2.4
    """B_A [N·s/m]."""
    guide_gain_n_m: float = 15.0
    """k_H [N/m]."""
    guide_force_max_n: float = 3.0
    """Bound on |K_H e_R| [N]."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _check("Method28Params." + f.name, getattr(self, f.name), positive=True)


@dataclasses.dataclass(frozen=True)
class Method28Design:
    phi: F64
    """Φ (2×2) for [p, v]."""
    gamma: F64
    """Γ (2×1) for the total force input [N]."""
    params: Method28Params


def design(p: Method28Params, dt_s: float) -> Method28Design:
    """Exact ZOH discretisation of M_A v̇ = −B_A v + f at the control period [s]."""
    a = np.array([[0.0, 1.0], [0.0, -p.damping_n_s_m / p.mass_kg]])
    b = np.array([[0.0], [1.0 / p.mass_kg]])
    sysd = control.c2d(control.ss(a, b, np.eye(2), 0), dt_s, method="zoh")
    return Method28Design(phi=np.asarray(sysd.A), gamma=np.asarray(sysd.B), params=p)


def reset(pos_m: F64, vel_m_s: F64) -> F64:
    """State ``(batch, 2 axes, 2)`` starting at the vehicle's horizontal position and velocity."""
    return np.stack([pos_m, vel_m_s], axis=2)


def guide_force_n(state: F64, mission_pos_m: F64, p: Method28Params) -> F64:
    """K_H·e_R with |·| ≤ guide_force_max_n, ``(batch, 2)`` [N]."""
    f = p.guide_gain_n_m * (mission_pos_m - state[:, :, 0])
    mag = np.linalg.norm(f, axis=1, keepdims=True)
    out: F64 = f * np.minimum(1.0, p.guide_force_max_n / np.maximum(mag, 1e-12))
    return out


def step(state: F64, force_on_leader_n: F64, mission_pos_m: F64, d: Method28Design) -> F64:
    """Advance one period: ``state`` ``(b, 2, 2)``, the cable force on the leader ``(b, 2)`` [N],
    the mission reference ``(b, 2)`` [m]."""
    total = force_on_leader_n + guide_force_n(state, mission_pos_m, d.params)
    out: F64 = (np.einsum("ij,baj->bai", d.phi, state)
                + d.gamma[None, None, :, 0] * total[:, :, None])
    return out
