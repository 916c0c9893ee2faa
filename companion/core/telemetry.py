"""The core's inputs as telemetry shapes: what a real autopilot and a ROS 2 rover report, already
in the paper's frame (ENU world, FLU body, z up; the adapters convert from NED at the wire).

Nothing here is ground truth: no tether force, no leader pose. Arrays carry a leading batch axis.
"""

from __future__ import annotations

import dataclasses

from companion.core.model import F64


@dataclasses.dataclass(frozen=True)
class QuadTelemetry:
    """ATTITUDE + LOCAL_POSITION_NED + ATTITUDE_TARGET, converted to ENU/FLU."""

    att_rad: F64
    """Roll Φ, pitch Θ, yaw Ψ ``(batch, 3)`` [rad] (ZYX Euler, ENU/FLU: the paper's angles)."""
    rates_rad_s: F64
    """Body rates p, q, r ``(batch, 3)`` [rad/s] (FLU)."""
    pos_m: F64
    """Local position ``(batch, 3)`` [m] (ENU)."""
    vel_m_s: F64
    """Local velocity ``(batch, 3)`` [m/s] (ENU)."""
    thrust_norm: F64
    """ATTITUDE_TARGET.thrust: commanded collective thrust, normalised 0…1, ``(batch,)`` [-]."""


@dataclasses.dataclass(frozen=True)
class RoverOdometry:
    """nav_msgs/Odometry, planar part."""

    pos_m: F64
    """pose.position x, y ``(batch, 2)`` [m] (ENU odom frame)."""
    yaw_rad: F64
    """Heading from pose.orientation ``(batch,)`` [rad] (ENU, from +x counter-clockwise)."""
    speed_m_s: F64
    """twist.linear.x ``(batch,)`` [m/s] (FLU body)."""
