"""What the companion is told: telemetry-shaped values from the world state, as a real PX4 or
ArduPilot and a ROS 2 rover report them, with optional seeded sensor noise.

The quad's side is what ATTITUDE (Euler angles and body rates), LOCAL_POSITION_NED (position
and velocity) and ATTITUDE_TARGET (the commanded normalised collective thrust) carry, here still
in the paper's ENU/FLU frame; the MAVLink adapter converts to NED at the wire. The rover's side
is what nav_msgs/Odometry carries: planar pose, forward speed and turn rate. Ground truth (the
tether force, the other vehicle's true pose) is not part of it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from companion.core import model as m
from companion.core.model import F64
from companion.core.params import col, vec
from companion.core.telemetry import QuadTelemetry, RoverOdometry
from sitl import autopilot, rover, world


def body_rates(x12: F64) -> F64:
    """Body rates (p, q, r) ``(batch, 3)`` from the Euler angles and their rates (ZYX)."""
    phi, theta = x12[:, m.PHI], x12[:, m.THETA]
    dphi, dtheta, dpsi = x12[:, m.PHI_D], x12[:, m.THETA_D], x12[:, m.PSI_D]
    p = dphi - dpsi * np.sin(theta)
    q = dtheta * np.cos(phi) + dpsi * np.sin(phi) * np.cos(theta)
    r = -dtheta * np.sin(phi) + dpsi * np.cos(phi) * np.cos(theta)
    return np.stack([p, q, r], axis=1)


def max_collective_thrust_n(wm: world.WorldModel) -> F64:
    """4·b·ω_max² [N] ``(batch|1,)``: what thrust_norm = 1 means."""
    return 4.0 * vec(wm.params.quad.thrust_coeff_n_s2) * vec(wm.params.motor.max_speed_rad_s) ** 2


def quad_telemetry(x: F64, setpoint: F64, wm: world.WorldModel,
                   normals: F64 | None = None) -> QuadTelemetry:
    """The quad's telemetry in world state ``x`` under ``setpoint``. With SensorNoiseParams on,
    ``normals`` ``(batch, 13)`` are standard normal draws (attitude 3, rates 3, position 3,
    velocity 3, thrust 1) scaled by the configured standard deviations."""
    xq = x[:, world.QUAD]
    x12 = xq[:, :m.N_STATE]
    wrench = autopilot.wrench_command(x12, x[:, world.INTEG], setpoint, wm.gains, wm.params.quad)
    u1_max = max_collective_thrust_n(wm)
    thrust = np.clip(wrench[:, 0], 0.0, u1_max) / u1_max
    att = x12[:, m.ATT].copy()
    rates = body_rates(x12)
    pos = x12[:, m.POS].copy()
    vel = x12[:, m.VEL].copy()
    nz = wm.params.noise
    if nz.enabled:
        if normals is None:
            raise ValueError("sensor noise is on: pass standard normal draws (batch, 13)")
        att += col(nz.attitude_rad) * normals[:, 0:3]
        rates += col(nz.rate_rad_s) * normals[:, 3:6]
        pos += col(nz.position_m) * normals[:, 6:9]
        vel += col(nz.velocity_m_s) * normals[:, 9:12]
        thrust = thrust * (1.0 + vec(nz.thrust_frac) * normals[:, 12])
    return QuadTelemetry(att_rad=att, rates_rad_s=rates, pos_m=pos, vel_m_s=vel,
                         thrust_norm=thrust)


def rover_telemetry(x: F64, wm: world.WorldModel,
                    normals: F64 | None = None) -> RoverOdometry:
    """The rover's odometry in world state ``x``; with noise on, ``normals`` ``(batch, 3)``
    (position 2, heading 1)."""
    r = x[:, world.ROVER]
    pos = r[:, [rover.RX, rover.RY]].copy()
    yaw = r[:, rover.RTHETA].copy()
    nz = wm.params.noise
    if nz.enabled:
        if normals is None:
            raise ValueError("sensor noise is on: pass standard normal draws (batch, 3)")
        pos += col(nz.rover_position_m) * normals[:, 0:2]
        yaw += vec(nz.rover_heading_rad) * normals[:, 2]
    return RoverOdometry(pos_m=pos, yaw_rad=yaw, speed_m_s=r[:, rover.RV].copy())


# --- batch 1 on Python floats ------------------------------------------------------------
#
# The SITL process (sitl/host.py) samples one pair per tick, where the numpy functions above
# spend ~130 µs in per-call overhead on a handful of numbers. The functions below compute the
# same values on Python floats, every operation in numpy's order and on the same libm (numpy's
# float64 sin / cos are the C library's here; tests/test_sense_fast.py checks the bits), so
# their results are the reference's bit for bit. The one piece numpy computes differently from
# the C library, the yaw wrap's arctan2 (see sitl/fastworld.py), is still done by numpy.


@dataclasses.dataclass(frozen=True)
class Batch1:
    """What :func:`quad_telemetry_1` / :func:`rover_telemetry_1` need of a world model, as
    Python floats (:func:`batch1`: derived once per model, not per sample)."""

    gain_u1: tuple[float, ...]
    """The thrust row of the LQR-I gain [K  K_I] (15,) (the only row the reported thrust
    needs)."""
    hover_thrust_n: float
    u1_max_n: float
    """:func:`max_collective_thrust_n` [N]."""
    noise: tuple[float, ...] | None
    """Standard deviations (attitude [rad], rate [rad/s], position [m], velocity [m/s],
    thrust [-], rover position [m], rover heading [rad]); None: noise off."""


def batch1(wm: world.WorldModel) -> Batch1 | None:
    """:class:`Batch1` of ``wm``, or None if ``wm`` is batched (a parameter or gain with more
    than one value): then only the numpy functions apply."""
    p = wm.params
    nz = p.noise
    scalars = [p.quad.hover_thrust_n, p.quad.thrust_coeff_n_s2, p.motor.max_speed_rad_s]
    sds = [nz.attitude_rad, nz.rate_rad_s, nz.position_m, nz.velocity_m_s, nz.thrust_frac,
           nz.rover_position_m, nz.rover_heading_rad]
    if wm.gains.k.shape[0] != 1 or any(np.size(v) != 1 for v in scalars + sds):
        return None
    return Batch1(gain_u1=tuple(wm.gains.k[0, 0].tolist()),
                  hover_thrust_n=float(vec(p.quad.hover_thrust_n)[0]),
                  u1_max_n=float(max_collective_thrust_n(wm)[0]),
                  noise=tuple(float(vec(v)[0]) for v in sds) if nz.enabled else None)


_ERR_ROWS = (*range(m.N_STATE), *range(world.INTEG.start, world.INTEG.stop))
"""The world-state rows of x̄ = (x12, ξ)."""
_SP_OF_ERR = tuple((int(i), j) for i, j in zip((*m.POS, *m.VEL), range(6), strict=True))
"""(x̄ row, setpoint column) of the position and velocity errors."""


def _wrap_yaw_error(e: float) -> float:
    """autopilot.wrench_command's yaw wrap, ``angle(exp(1j·e))``, by numpy itself (its
    arctan2 is not the C library's: sitl/fastworld.py)."""
    return float(np.angle(np.exp(1j * np.array([e])))[0])


def _clip(v: float, lo: float, hi: float) -> float:
    """``np.clip`` on one float: numpy's max-then-min, NaN kept, ``clip(-0.0, 0.0, …)`` = +0.0."""
    v = v if (v != v or v > lo) else lo
    return v if (v != v or v < hi) else hi


def thrust_norm_1(x: Sequence[float], setpoint: Sequence[float], c: Batch1) -> float:
    """The reported thrust of :func:`quad_telemetry` (noise-free) for one world state row
    ``x`` (23,) and setpoint (7,): :func:`collective_thrust_n_1` clipped and normalised."""
    return _clip(collective_thrust_n_1(x, setpoint, c), 0.0, c.u1_max_n) / c.u1_max_n


def collective_thrust_n_1(x: Sequence[float], setpoint: Sequence[float], c: Batch1) -> float:
    """U1 [N] of :func:`sitl.autopilot.wrench_command` (its thrust row) for one world state
    row ``x`` (23,) and setpoint (7,)."""
    # wrench_command: err = x12 − x_ref (x_ref is 0 but for position, velocity, yaw: x − 0.0
    # is x), yaw error wrapped, then heading_frame on (err, ξ), then −K·x̄ + hover
    psi = x[m.PSI]
    e = [x[i] for i in _ERR_ROWS]
    for i, j in _SP_OF_ERR:
        e[i] = x[i] - setpoint[j]
    e[m.PSI] = _wrap_yaw_error(psi - setpoint[6])
    cy, sy = math.cos(psi), math.sin(psi)
    for ix, iy in ((m.X, m.Y), (m.X_D, m.Y_D), (12, 13)):
        ex, ey = e[ix], e[iy]
        e[ix] = cy * ex + sy * ey
        e[iy] = -sy * ex + cy * ey
    k = c.gain_u1
    prod = [k[j] * e[j] for j in range(15)]
    # numpy's pairwise sum of 15 terms (quad.apply_rowwise): an 8-way block, then the rest
    acc = (((prod[0] + prod[1]) + (prod[2] + prod[3]))
           + ((prod[4] + prod[5]) + (prod[6] + prod[7])))
    for j in range(8, 15):
        acc += prod[j]
    return float(-acc + c.hover_thrust_n)


def quad_telemetry_1(x: Sequence[float], setpoint: Sequence[float], c: Batch1,
                     normals: Sequence[float] | None = None) -> QuadTelemetry:
    """:func:`quad_telemetry` at batch 1 on floats: world state row ``x`` (23,), setpoint
    (7,), ``normals`` (13,) when noise is on; the same bits."""
    thrust = thrust_norm_1(x, setpoint, c)
    phi, theta, psi = x[m.PHI], x[m.THETA], x[m.PSI]
    dphi, dtheta, dpsi = x[m.PHI_D], x[m.THETA_D], x[m.PSI_D]
    sf, cf, st, ct = math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta)
    # body_rates
    rates = [dphi - dpsi * st, dtheta * cf + dpsi * sf * ct, -dtheta * sf + dpsi * cf * ct]
    att = [phi, theta, psi]
    pos = [x[m.X], x[m.Y], x[m.Z]]
    vel = [x[m.X_D], x[m.Y_D], x[m.Z_D]]
    if c.noise is not None:
        if normals is None:
            raise ValueError("sensor noise is on: pass standard normal draws (13,)")
        s_att, s_rate, s_pos, s_vel, s_thrust = c.noise[:5]
        for i in range(3):
            att[i] += s_att * normals[i]
            rates[i] += s_rate * normals[3 + i]
            pos[i] += s_pos * normals[6 + i]
            vel[i] += s_vel * normals[9 + i]
        thrust = thrust * (1.0 + s_thrust * normals[12])
    return QuadTelemetry(att_rad=np.array([att]), rates_rad_s=np.array([rates]),
                         pos_m=np.array([pos]), vel_m_s=np.array([vel]),
                         thrust_norm=np.array([thrust]))


def rover_telemetry_1(x: Sequence[float], c: Batch1,
                      normals: Sequence[float] | None = None) -> RoverOdometry:
    """:func:`rover_telemetry` at batch 1 on floats (``normals`` (3,) when noise is on)."""
    r0 = world.ROVER.start
    px, py = x[r0 + rover.RX], x[r0 + rover.RY]
    yaw = x[r0 + rover.RTHETA]
    if c.noise is not None:
        if normals is None:
            raise ValueError("sensor noise is on: pass standard normal draws (3,)")
        s_pos, s_head = c.noise[5:]
        px += s_pos * normals[0]
        py += s_pos * normals[1]
        yaw += s_head * normals[2]
    return RoverOdometry(pos_m=np.array([[px, py]]), yaw_rad=np.array([yaw]),
                         speed_m_s=np.array([x[r0 + rover.RV]]))


__all__ = ["Batch1", "QuadTelemetry", "RoverOdometry", "batch1", "collective_thrust_n_1",
           "max_collective_thrust_n", "quad_telemetry", "quad_telemetry_1", "rover_telemetry",
           "rover_telemetry_1", "thrust_norm_1"]
