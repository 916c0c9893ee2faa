"""From a planar velocity reference to the rover's (V, ω) command: the heading P loop of §2.2.

The paper gives the rover a P controller (gain 2) on speed and heading but not how a 2-D
velocity reference becomes a speed and a heading (reading notes, §2.2). Our conversion, for a
reference v_ref = (v_x, v_y) in the world frame (ENU) and a rover at heading Θ:

- heading reference Θ_ref = atan2(v_y, v_x); with ``allow_reverse`` and the reference more than
  90° off the nose, the rover backs up instead (Θ_ref turned by π), as a follower that must give
  way a little should not make a U-turn;
- ω_cmd = k_Θ·wrap(Θ_ref − Θ);
- V_cmd = ±|v_ref|·cos(Θ_ref − Θ): the reference's projection on the current heading, so the
  rover does not drive off sideways while it turns, and reaches |v_ref| once aligned;
- below ``min_speed_m_s`` the heading is held (no turning on the spot for noise).
The speed loop itself (V̇ = 2·(V_cmd − V)) is the robot's, in :mod:`sitl.rover`.
"""

from __future__ import annotations

import numpy as np

from companion.core.model import F64
from companion.core.params import RoverParams, vec


def wrap_angle(a: F64) -> F64:
    """Angle wrapped to [−π, π) [rad]."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def twist_from_planar_velocity(vel_enu_m_s: F64, heading_rad: F64, p: RoverParams, *,
                               allow_reverse: bool = True, min_speed_m_s: float = 1e-3) -> F64:
    """[V_cmd, ω_cmd] ``(batch, 2)`` [m/s, rad/s] (FLU body: linear.x, angular.z) from the
    planar velocity reference ``(batch, 2)`` [m/s] (ENU) and the heading ``(batch,)`` [rad]."""
    speed = np.hypot(vel_enu_m_s[:, 0], vel_enu_m_s[:, 1])
    heading_ref = np.arctan2(vel_enu_m_s[:, 1], vel_enu_m_s[:, 0])
    err = wrap_angle(heading_ref - heading_rad)
    if allow_reverse:
        back = np.abs(err) > 0.5 * np.pi
        err = np.where(back, wrap_angle(err + np.pi), err)
        sign = np.where(back, -1.0, 1.0)
    else:
        sign = np.ones_like(err)
    moving = speed > min_speed_m_s
    out = np.empty((speed.shape[0], 2))
    out[:, 0] = np.where(moving, sign * speed * np.cos(err), 0.0)
    out[:, 1] = np.where(moving, vec(p.heading_gain_1_s) * err, 0.0)
    return out
