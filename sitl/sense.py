"""What the companion is told: telemetry-shaped values from the world state, as a real PX4 or
ArduPilot and a ROS 2 rover report them, with optional seeded sensor noise.

The quad's side is what ATTITUDE (Euler angles and body rates), LOCAL_POSITION_NED (position
and velocity) and ATTITUDE_TARGET (the commanded normalised collective thrust) carry, here still
in the paper's ENU/FLU frame; the MAVLink adapter converts to NED at the wire. The rover's side
is what nav_msgs/Odometry carries: planar pose, forward speed and turn rate. Ground truth (the
tether force, the other vehicle's true pose) is not part of it.
"""

from __future__ import annotations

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


__all__ = ["QuadTelemetry", "RoverOdometry", "max_collective_thrust_n", "quad_telemetry",
           "rover_telemetry"]
