"""Frame conversions between the ROS side (ENU world, FLU body) and the MAVLink side (NED, FRD).

Conventions (REP 103 for ROS, the PX4/ArduPilot convention for MAVLink):

- **ENU** world: x east, y north, z up.  **NED** world: x north, y east, z down.
- **FLU** body: x forward, y left, z up.  **FRD** body: x forward, y right, z down.
- **yaw ENU**: heading measured from +x (east), counter-clockwise seen from above.
  **yaw NED**: heading measured from north, clockwise seen from above.  Both are returned
  wrapped to [-π, π).
- **Quaternions are scalar-first, (w, x, y, z)**, Hamilton convention, shaped (..., 4).
  ``q_enu_flu`` is the orientation of the FLU body in the ENU world, i.e. it rotates a vector
  expressed in FLU into ENU (``v_enu = q ⊗ v_flu ⊗ q*``); likewise ``q_ned_frd`` rotates FRD
  into NED.  ROS messages carry (x, y, z, w) on the wire; :mod:`protocols.ros2` reorders.

Every function is a pure numpy function, vectorised over leading axes, and returns a new array.
Quaternions are not normalised and their sign is not canonicalised (q and -q are the same
rotation); the conversions preserve the norm, and each inverse returns the input exactly up to
rounding.
"""

from __future__ import annotations

import math
from typing import overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

_HALF_SQRT2 = float(np.sqrt(0.5))

# q_ned_enu: rotation taking ENU coordinates to NED ones, π about the axis (1, 1, 0)/√2;
# its matrix swaps x and y and negates z.
_Q_NED_ENU = np.array([0.0, _HALF_SQRT2, _HALF_SQRT2, 0.0])
# q_flu_frd: rotation taking FRD coordinates to FLU ones, π about body x (diag(1, -1, -1)).
_Q_FLU_FRD = np.array([0.0, 1.0, 0.0, 0.0])


# The axis maps as an index and a sign (one gather and one multiply: the same values as
# stacking the negated components, a few times faster on the small vectors of a tick).
_SWAP_XY = np.array([1, 0, 2])
_FLIP_Z = np.array([1.0, 1.0, -1.0])
_FLIP_YZ = np.array([1.0, -1.0, -1.0])
for _a in (_SWAP_XY, _FLIP_Z, _FLIP_YZ):
    _a.setflags(write=False)


def _vec3(v: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(v, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"{name} must be shaped (..., 3), got {arr.shape}")
    return arr


def _quat(q: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(q, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 4:
        raise ValueError(f"{name} must be shaped (..., 4) as (w, x, y, z), got {arr.shape}")
    return arr


def enu_to_ned(v_enu: ArrayLike) -> FloatArray:
    """Convert a world-frame vector (position, velocity, force) from ENU to NED.

    Parameters
    ----------
    v_enu : array_like, shape (..., 3)
        Vector in ENU (x east, y north, z up), any unit.

    Returns
    -------
    ndarray, shape (..., 3)
        The same vector in NED (x north, y east, z down), same unit:
        ``(north, east, down) = (y_enu, x_enu, -z_enu)``.
    """
    v = _vec3(v_enu, "v_enu")
    out: FloatArray = v[..., _SWAP_XY] * _FLIP_Z
    return out


def ned_to_enu(v_ned: ArrayLike) -> FloatArray:
    """Convert a world-frame vector (position, velocity, force) from NED to ENU.

    Parameters
    ----------
    v_ned : array_like, shape (..., 3)
        Vector in NED (x north, y east, z down), any unit.

    Returns
    -------
    ndarray, shape (..., 3)
        The same vector in ENU (x east, y north, z up), same unit:
        ``(east, north, up) = (y_ned, x_ned, -z_ned)``.
    """
    v = _vec3(v_ned, "v_ned")
    out: FloatArray = v[..., _SWAP_XY] * _FLIP_Z
    return out


def flu_to_frd(v_flu: ArrayLike) -> FloatArray:
    """Convert a body-frame vector (velocity, angular rate, force) from FLU to FRD.

    Parameters
    ----------
    v_flu : array_like, shape (..., 3)
        Vector in FLU (x forward, y left, z up), any unit.

    Returns
    -------
    ndarray, shape (..., 3)
        The same vector in FRD (x forward, y right, z down): ``(x, -y, -z)``.
        For angular rates this maps the FLU yaw rate (CCW positive) to the FRD one (CW
        positive) by the sign change of z.
    """
    v = _vec3(v_flu, "v_flu")
    out: FloatArray = v * _FLIP_YZ
    return out


def frd_to_flu(v_frd: ArrayLike) -> FloatArray:
    """Convert a body-frame vector (velocity, angular rate, force) from FRD to FLU.

    Parameters
    ----------
    v_frd : array_like, shape (..., 3)
        Vector in FRD (x forward, y right, z down), any unit.

    Returns
    -------
    ndarray, shape (..., 3)
        The same vector in FLU (x forward, y left, z up): ``(x, -y, -z)``.
    """
    v = _vec3(v_frd, "v_frd")
    out: FloatArray = v * _FLIP_YZ
    return out


Vec3 = tuple[float, float, float]


def ned_to_enu_xyz(v_ned: Vec3) -> Vec3:
    """:func:`ned_to_enu` on one vector of Python floats (the per-tick conversions at the
    MAVLink boundary, without numpy): ``(n, e, d) -> (e, n, -d)``."""
    n, e, d = v_ned
    return (e, n, -d)


def enu_to_ned_xyz(v_enu: Vec3) -> Vec3:
    """:func:`enu_to_ned` on one vector of Python floats: ``(e, n, u) -> (n, e, -u)``."""
    e, n, u = v_enu
    return (n, e, -u)


def frd_to_flu_xyz(v_frd: Vec3) -> Vec3:
    """:func:`frd_to_flu` on one vector of Python floats: ``(x, y, z) -> (x, -y, -z)``."""
    x, y, z = v_frd
    return (x, -y, -z)


@overload
def wrap_pi(angle_rad: float) -> float: ...
@overload
def wrap_pi(angle_rad: ArrayLike) -> FloatArray: ...
def wrap_pi(angle_rad: ArrayLike) -> float | FloatArray:
    """Wrap an angle to [-π, π).

    Parameters
    ----------
    angle_rad : float or array_like
        Angle(s) in radians, any shape.

    Returns
    -------
    float or ndarray
        A Python float for a scalar input, otherwise an array of the input's shape.
    """
    if isinstance(angle_rad, float):   # a scalar: the same operations on a Python float
        # (Python's float % and numpy's mod are both fmod, moved into the divisor's sign)
        w = (angle_rad + math.pi) % (2.0 * math.pi) - math.pi
        return w - 2.0 * math.pi if w >= math.pi else w
    a = np.asarray(angle_rad, dtype=np.float64)
    wrapped = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    # np.mod can round up to exactly 2π for inputs a hair below an odd multiple of π.
    wrapped = np.where(wrapped >= np.pi, wrapped - 2.0 * np.pi, wrapped)
    if wrapped.ndim == 0:
        return float(wrapped)
    return np.asarray(wrapped, dtype=np.float64)


@overload
def yaw_enu_to_ned(yaw_enu_rad: float) -> float: ...
@overload
def yaw_enu_to_ned(yaw_enu_rad: ArrayLike) -> FloatArray: ...
def yaw_enu_to_ned(yaw_enu_rad: ArrayLike) -> float | FloatArray:
    """Convert a heading from the ENU convention to the NED one.

    Parameters
    ----------
    yaw_enu_rad : float or array_like
        Heading in radians from +x (east), counter-clockwise seen from above (ROS, REP 103).

    Returns
    -------
    float or ndarray
        Heading in radians from north, clockwise seen from above (MAVLink), wrapped to
        [-π, π): ``π/2 - yaw_enu``.  East is 0 in ENU and π/2 in NED.
    """
    if isinstance(yaw_enu_rad, float):   # a scalar stays a Python float (the same operations)
        return wrap_pi(0.5 * math.pi - yaw_enu_rad)
    return wrap_pi(0.5 * np.pi - np.asarray(yaw_enu_rad, dtype=np.float64))


@overload
def yaw_ned_to_enu(yaw_ned_rad: float) -> float: ...
@overload
def yaw_ned_to_enu(yaw_ned_rad: ArrayLike) -> FloatArray: ...
def yaw_ned_to_enu(yaw_ned_rad: ArrayLike) -> float | FloatArray:
    """Convert a heading from the NED convention to the ENU one.

    Parameters
    ----------
    yaw_ned_rad : float or array_like
        Heading in radians from north, clockwise seen from above (MAVLink).

    Returns
    -------
    float or ndarray
        Heading in radians from +x (east), counter-clockwise seen from above (ROS), wrapped
        to [-π, π): ``π/2 - yaw_ned``.  North is 0 in NED and π/2 in ENU.
    """
    if isinstance(yaw_ned_rad, float):   # a scalar stays a Python float (the same operations)
        return wrap_pi(0.5 * math.pi - yaw_ned_rad)
    return wrap_pi(0.5 * np.pi - np.asarray(yaw_ned_rad, dtype=np.float64))


def quat_multiply(p_wxyz: ArrayLike, q_wxyz: ArrayLike) -> FloatArray:
    """Hamilton product ``p ⊗ q`` of quaternions in (w, x, y, z) order.

    Parameters
    ----------
    p_wxyz, q_wxyz : array_like, shape (..., 4)
        Quaternions, scalar first; leading axes broadcast.

    Returns
    -------
    ndarray, shape (..., 4)
        ``p ⊗ q`` (w, x, y, z): the rotation q followed by p.
    """
    p = _quat(p_wxyz, "p_wxyz")
    q = _quat(q_wxyz, "q_wxyz")
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def _conj(q: FloatArray) -> FloatArray:
    return np.multiply(q, [1.0, -1.0, -1.0, -1.0])


def quat_enu_flu_to_ned_frd(q_enu_flu_wxyz: ArrayLike) -> FloatArray:
    """Convert an orientation from ROS (FLU body in ENU world) to MAVLink (FRD body in NED).

    Parameters
    ----------
    q_enu_flu_wxyz : array_like, shape (..., 4)
        Orientation (w, x, y, z) of the FLU body (x forward, y left, z up) in the ENU world
        (x east, y north, z up), e.g. ``nav_msgs/Odometry.pose.pose.orientation`` reordered.

    Returns
    -------
    ndarray, shape (..., 4)
        Orientation (w, x, y, z) of the FRD body (x forward, y right, z down) in the NED
        world (x north, y east, z down), as in MAVLink ``ATTITUDE_QUATERNION``:
        ``q_ned_frd = q_ned_enu ⊗ q_enu_flu ⊗ q_flu_frd``.
    """
    q = _quat(q_enu_flu_wxyz, "q_enu_flu_wxyz")
    return quat_multiply(quat_multiply(_Q_NED_ENU, q), _Q_FLU_FRD)


def quat_ned_frd_to_enu_flu(q_ned_frd_wxyz: ArrayLike) -> FloatArray:
    """Convert an orientation from MAVLink (FRD body in NED world) to ROS (FLU body in ENU).

    Parameters
    ----------
    q_ned_frd_wxyz : array_like, shape (..., 4)
        Orientation (w, x, y, z) of the FRD body (x forward, y right, z down) in the NED
        world (x north, y east, z down), as in MAVLink ``ATTITUDE_QUATERNION``.

    Returns
    -------
    ndarray, shape (..., 4)
        Orientation (w, x, y, z) of the FLU body (x forward, y left, z up) in the ENU world
        (x east, y north, z up): ``q_enu_flu = q_ned_enu* ⊗ q_ned_frd ⊗ q_flu_frd*``.
        The exact inverse of :func:`quat_enu_flu_to_ned_frd` (same sign, not negated).
    """
    q = _quat(q_ned_frd_wxyz, "q_ned_frd_wxyz")
    return quat_multiply(quat_multiply(_conj(_Q_NED_ENU), q), _conj(_Q_FLU_FRD))


def yaw_enu_to_quat_enu_flu(yaw_enu_rad: ArrayLike) -> FloatArray:
    """Orientation of a level FLU body with the given ENU heading (e.g. a rover's Odometry).

    Parameters
    ----------
    yaw_enu_rad : float or array_like, shape (...)
        Heading in radians from +x (east), counter-clockwise seen from above.

    Returns
    -------
    ndarray, shape (..., 4)
        ``q_enu_flu`` in (w, x, y, z) order: ``(cos(ψ/2), 0, 0, sin(ψ/2))``, a rotation by ψ
        about the ENU z (up) axis.
    """
    half: FloatArray = 0.5 * np.asarray(yaw_enu_rad, dtype=np.float64)
    q = np.zeros((*half.shape, 4))
    q[..., 0] = np.cos(half)
    q[..., 3] = np.sin(half)
    return q


@overload
def quat_enu_flu_to_yaw_enu(q_enu_flu_wxyz: tuple[float, float, float, float]) -> float: ...
@overload
def quat_enu_flu_to_yaw_enu(q_enu_flu_wxyz: ArrayLike) -> float | FloatArray: ...
def quat_enu_flu_to_yaw_enu(q_enu_flu_wxyz: ArrayLike) -> float | FloatArray:
    """Heading of a FLU body in the ENU world (the ZYX Euler yaw of ``q_enu_flu``).

    Parameters
    ----------
    q_enu_flu_wxyz : array_like, shape (..., 4)
        Orientation (w, x, y, z) of the FLU body in the ENU world; need not be unit.

    Returns
    -------
    float or ndarray, shape (...)
        Heading in radians from +x (east), counter-clockwise seen from above, wrapped to
        [-π, π): the direction of the body x axis projected on the horizontal plane.
        A Python float for a single quaternion.
    """
    if isinstance(q_enu_flu_wxyz, tuple) and len(q_enu_flu_wxyz) == 4 \
            and all(type(c) is float for c in q_enu_flu_wxyz):
        # one quaternion of Python floats (a decoded Odometry's): the same operations on
        # floats, numpy's arctan2 (libm's differs in the last bit), ~5x faster than the
        # array path (the same bits: tests/test_frames.py)
        w, x, y, z = q_enu_flu_wxyz
        return wrap_pi(float(np.arctan2(2.0 * (w * z + x * y),
                                        w * w + x * x - y * y - z * z)))
    q = _quat(q_enu_flu_wxyz, "q_enu_flu_wxyz")
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # The w²+x²-y²-z² form (not 1-2(y²+z²)) keeps this right for non-unit quaternions.
    return wrap_pi(np.arctan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z))
