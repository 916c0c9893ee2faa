"""The differential-drive ground robot (eqs. 36–38) with its speed loop (§2.2, §3.1).

State, shape ``(batch, 4)``: [x, y, Θ, V] — position [m] in the world frame (ENU), heading Θ
[rad] from +x counter-clockwise, and linear speed V [m/s]. Input ``(batch, 2)``: the commanded
[V_cmd, ω_cmd] [m/s, rad/s] as a ROS ``cmd_vel`` carries them (linear.x, angular.z, FLU body).

The speed loop is the paper's P control, V̇ = k_V·(V_cmd − V) with k_V = 2 1/s; the heading
loop (ω_cmd = k_Θ·wrap(Θ_ref − Θ)) lives with the command conversion in
:mod:`companion.core.rover`, on the commanding side as on a real robot. Wheel ground speeds
V_r,l = V ± L·ω_cmd are clipped to the wheel limit before eqs. 36–38.
"""

from __future__ import annotations

import numpy as np

from companion.core.model import F64
from companion.core.params import RoverParams, vec

RX, RY, RTHETA, RV = range(4)
N_ROVER = 4


def clamp_command(cmd: F64, p: RoverParams) -> F64:
    """[V_cmd, ω_cmd] clipped to the speed and turn-rate limits, ``(batch, 2)``."""
    vmax, wmax = vec(p.max_speed_m_s), vec(p.max_turn_rate_rad_s)
    out = np.empty((cmd.shape[0], 2))
    out[:, 0] = np.clip(cmd[:, 0], -vmax, vmax)
    out[:, 1] = np.clip(cmd[:, 1], -wmax, wmax)
    return out


def command_limits(p: RoverParams) -> tuple[float, float]:
    """(max speed [m/s], max turn rate [rad/s]) of one parameter set, as floats (batch 1)."""
    return (float(np.asarray(vec(p.max_speed_m_s)).reshape(-1)[0]),
            float(np.asarray(vec(p.max_turn_rate_rad_s)).reshape(-1)[0]))


def clamp_command_1(v_m_s: float, w_rad_s: float, limits: tuple[float, float]
                    ) -> tuple[float, float]:
    """:func:`clamp_command` of one command on floats (``limits`` from
    :func:`command_limits`): np.clip's min(max(a, lo), hi), NaN passing through as numpy's
    does, the same bits (tests/test_rover_node.py) at ~1/10 the cost of the arrays."""
    vmax, wmax = limits
    return _clip(v_m_s, -vmax, vmax), _clip(w_rad_s, -wmax, wmax)


def _clip(a: float, lo: float, hi: float) -> float:
    if a < lo:
        a = lo
    if a > hi:
        a = hi
    return a


def rhs(x: F64, cmd: F64, force_n: F64 | None, p: RoverParams) -> F64:
    """dx/dt ``(batch, 4)``. ``cmd`` ``(batch, 2)`` already clamped; ``force_n`` ``(batch, 3)``
    the tether's pull on the rover [N] or None when the rover is unaffected (the paper)."""
    half = vec(p.half_track_m)
    wmax = vec(p.max_wheel_speed_m_s)
    v, theta = x[:, RV], x[:, RTHETA]
    v_r = np.clip(v + half * cmd[:, 1], -wmax, wmax)
    v_l = np.clip(v - half * cmd[:, 1], -wmax, wmax)
    v_ground = 0.5 * (v_r + v_l)
    dx = np.empty_like(x)
    dx[:, RX] = v_ground * np.cos(theta)            # eq. 36
    dx[:, RY] = v_ground * np.sin(theta)            # eq. 37
    dx[:, RTHETA] = (v_r - v_l) / (2.0 * half)      # eq. 38
    dv = vec(p.speed_gain_1_s) * (cmd[:, 0] - v)
    if force_n is not None:
        along = force_n[:, 0] * np.cos(theta) + force_n[:, 1] * np.sin(theta)
        dv = dv + along / vec(p.mass_kg)
    dx[:, RV] = dv
    return dx
