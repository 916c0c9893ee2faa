"""ROS 2 message codecs (CDR via rosbags) for what skyleash exchanges with the rover.

Typed, frozen value objects on our side; CDR bytes (4-byte encapsulation header + body, the
payload both zenoh-bridge-ros2dds and rmw_zenoh carry) on the wire.  Types and layouts are
those of ROS 2 **Jazzy** (``Stores.ROS2_JAZZY``); note that Jazzy's ``sensor_msgs/Range`` has a
``variance`` field that Humble's lacks, so a Humble Range is rejected as truncated.

Frames follow REP 103/105: Odometry's pose is in ``frame_id`` (``odom``, ENU world) and its
twist in ``child_frame_id`` (``base_link``, FLU body); ``cmd_vel`` is an FLU body twist.
Quaternions are (w, x, y, z) on our side, as in :mod:`protocols.frames`; the message order
(x, y, z, w) exists only inside this module.

Decoding is strict, because the payload comes from a peer: anything but a well-formed message
of the expected type raises :class:`~protocols.errors.RemoteProtocolError` with ``key`` set to
where it came from.  ``reason`` reads ``"<kind>: <detail>"``; the kind before the colon is one
of the ``REASON_*`` constants, stable enough to count by.  CDR carries no type tag, so a type
mix-up is caught by length and value checks only; two types whose payloads happen to have the
same length can decode as each other (the Zenoh key, which names the topic and for rmw_zenoh
the type hash, is what really says the type).

Encoding raises :class:`~protocols.errors.LocalProtocolError` for values the contract forbids
(non-finite floats, stamps that do not fit ``builtin_interfaces/Time``, NUL in a frame id).

The typestore is built on first use (about 0.1 s), not at import.
"""

from __future__ import annotations

import enum
import functools
import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from numpy.typing import ArrayLike
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore

from protocols.errors import LocalProtocolError, RemoteProtocolError

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore
    from rosbags.typesys.stores import ros2_jazzy as jazzy

TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
RANGE = "sensor_msgs/msg/Range"
ROS_STORE = Stores.ROS2_JAZZY
"""The ROS 2 distribution whose message definitions (and RIHS01 hashes) we speak."""

CDR_HEADER_LE = b"\x00\x01\x00\x00"
"""Encapsulation header of plain little-endian CDR, which is what we send."""
CDR_HEADER_BE = b"\x00\x00\x00\x00"
"""Encapsulation header of plain big-endian CDR, accepted on receive."""

TWIST_CDR_LEN = 52
"""A Twist is 4 header bytes + 6 float64; fixed, so checked before decoding."""

REASON_HEADER = "bad CDR header"
REASON_LENGTH = "wrong length"
REASON_MALFORMED = "malformed CDR"
REASON_NON_FINITE = "non-finite value"
REASON_BAD_FIELD = "bad field"

_INT32_MAX = 2**31 - 1
_NS_PER_S = 1_000_000_000
_MAX_STAMP_NS = (_INT32_MAX + 1) * _NS_PER_S - 1
_COV_LEN = 36

Vec3 = tuple[float, float, float]
QuatWxyz = tuple[float, float, float, float]
Cov6x6 = tuple[float, ...]

_ZERO3: Vec3 = (0.0, 0.0, 0.0)
_ZERO_COV: Cov6x6 = (0.0,) * _COV_LEN
_IDENTITY_WXYZ: QuatWxyz = (1.0, 0.0, 0.0, 0.0)


@functools.cache
def typestore() -> Typestore:
    """The Jazzy typestore, built once on first use (pure; cached for the process)."""
    return get_typestore(ROS_STORE)


def type_hash_rihs01(typename: str) -> str:
    """RIHS01 type hash of a ROS 2 message type, e.g. ``"RIHS01_9c45…8d2a"`` for Twist.

    Raises :class:`LocalProtocolError` for a type the Jazzy store does not define (rosbags
    raises a bare ``KeyError``; fuzzing found it escaping from ``rmw_zenoh_key``).
    """
    try:
        return typestore().hash_rihs01(typename)
    except KeyError as exc:
        raise LocalProtocolError(f"unknown ROS 2 message type {typename!r}") from exc


# --- our side: typed values ------------------------------------------------------------------


def _floats(values: Iterable[Any], n: int, name: str) -> tuple[float, ...]:
    try:
        out = tuple(map(float, values))
    except (TypeError, ValueError) as exc:
        raise LocalProtocolError(f"{name} must be {n} numbers: {exc}") from exc
    if len(out) != n:
        raise LocalProtocolError(f"{name} must have {n} elements, got {len(out)}")
    return out


def vec3(v: ArrayLike) -> Vec3:
    """A length-3 array or sequence as the tuple of floats the message classes store."""
    x, y, z = _floats(np.asarray(v, dtype=np.float64).reshape(-1), 3, "vector")
    return (x, y, z)


def quat_wxyz(q: ArrayLike) -> QuatWxyz:
    """A length-4 (w, x, y, z) array or sequence as a tuple of floats."""
    w, x, y, z = _floats(np.asarray(q, dtype=np.float64).reshape(-1), 4, "quaternion")
    return (w, x, y, z)


def _coerce(obj: object, name: str, n: int) -> None:
    # Frozen dataclasses: normalise sequences/arrays to tuples of float so that values are
    # immutable, hashable and compare with ==.
    object.__setattr__(obj, name, _floats(getattr(obj, name), n, name))


@dataclass(frozen=True, kw_only=True)
class TwistCmd:
    """``geometry_msgs/Twist``: a body velocity command (``cmd_vel``) in FLU.

    A differential-drive rover uses ``linear_flu_m_s[0]`` (forward) and
    ``angular_flu_rad_s[2]`` (yaw rate, counter-clockwise seen from above); see
    :meth:`planar`.
    """

    linear_flu_m_s: Vec3 = _ZERO3
    """Linear velocity (x forward, y left, z up) in m/s."""
    angular_flu_rad_s: Vec3 = _ZERO3
    """Angular velocity about (x forward, y left, z up) in rad/s."""

    def __post_init__(self) -> None:
        _coerce(self, "linear_flu_m_s", 3)
        _coerce(self, "angular_flu_rad_s", 3)

    @classmethod
    def planar(cls, forward_m_s: float, yaw_rate_rad_s: float) -> TwistCmd:
        """A ground-vehicle command: forward speed (m/s) and CCW yaw rate (rad/s)."""
        return cls(
            linear_flu_m_s=(forward_m_s, 0.0, 0.0), angular_flu_rad_s=(0.0, 0.0, yaw_rate_rad_s)
        )


@dataclass(frozen=True, kw_only=True)
class TwistStampedCmd:
    """``geometry_msgs/TwistStamped``: what a Jazzy ``diff_drive_controller`` expects.

    The controller compares the stamp's age with ``cmd_vel_timeout`` (0.5 s by default), so
    the stamp must be fresh in the rover's clock.
    """

    stamp_ns: int
    """Header stamp in ns since the epoch of the ROS clock; in [0, 2**31 s)."""
    frame_id: str = "base_link"
    """Frame of the twist (the FLU body frame)."""
    twist: TwistCmd = field(default_factory=TwistCmd)


@dataclass(frozen=True, kw_only=True)
class OdometryMsg:
    """``nav_msgs/Odometry``: the rover's pose in the ENU world and twist in its FLU body."""

    stamp_ns: int
    """Header stamp in ns since the epoch of the ROS clock; in [0, 2**31 s)."""
    position_enu_m: Vec3
    """Position of ``child_frame_id`` in ``frame_id`` (x east, y north, z up), m."""
    orientation_enu_flu_wxyz: QuatWxyz = _IDENTITY_WXYZ
    """Orientation of the FLU body in the ENU world, scalar first (w, x, y, z)."""
    linear_flu_m_s: Vec3 = _ZERO3
    """Linear velocity in ``child_frame_id`` (x forward, y left, z up), m/s."""
    angular_flu_rad_s: Vec3 = _ZERO3
    """Angular velocity in ``child_frame_id`` (x forward, y left, z up), rad/s."""
    frame_id: str = "odom"
    """World frame of the pose (REP 105 ``odom``)."""
    child_frame_id: str = "base_link"
    """Body frame of the twist."""
    pose_covariance: Cov6x6 = _ZERO_COV
    """Row-major 6×6 covariance of (x, y, z, rot x, rot y, rot z) in ``frame_id``; m², m·rad,
    rad².  36 values."""
    twist_covariance: Cov6x6 = _ZERO_COV
    """Row-major 6×6 covariance of (vx, vy, vz, wx, wy, wz) in ``child_frame_id``; (m/s)²,
    m/s·rad/s, (rad/s)².  36 values."""

    def __post_init__(self) -> None:
        _coerce(self, "position_enu_m", 3)
        _coerce(self, "orientation_enu_flu_wxyz", 4)
        _coerce(self, "linear_flu_m_s", 3)
        _coerce(self, "angular_flu_rad_s", 3)
        _coerce(self, "pose_covariance", _COV_LEN)
        _coerce(self, "twist_covariance", _COV_LEN)


class RadiationType(enum.IntEnum):
    """``sensor_msgs/Range.radiation_type``."""

    ULTRASOUND = 0
    INFRARED = 1


@dataclass(frozen=True, kw_only=True)
class RangeMsg:
    """``sensor_msgs/Range`` (Jazzy layout, with ``variance``): the rover's obstacle range.

    Following REP 117, ``range_m`` may be ``+inf`` (nothing detected within ``max_range_m``)
    or ``-inf`` (an object closer than ``min_range_m``); NaN is rejected like in every other
    field, and every other field must be finite.  The float fields are float32 on the wire, so
    a decoded value is the float32 nearest to what was sent.
    """

    stamp_ns: int
    """Header stamp in ns since the epoch of the ROS clock; in [0, 2**31 s)."""
    frame_id: str
    """Frame of the sensor (the cone's apex, x along the beam)."""
    radiation_type: RadiationType = RadiationType.ULTRASOUND
    field_of_view_rad: float
    """Full opening angle of the cone, rad."""
    min_range_m: float
    max_range_m: float
    range_m: float
    """Measured distance, m; ±inf as in REP 117."""
    variance_m2: float = 0.0
    """Variance of ``range_m``, m² (0 if unknown)."""

    def __post_init__(self) -> None:
        for name in ("field_of_view_rad", "min_range_m", "max_range_m", "range_m", "variance_m2"):
            object.__setattr__(self, name, float(getattr(self, name)))
        try:
            object.__setattr__(self, "radiation_type", RadiationType(self.radiation_type))
        except ValueError as exc:
            raise LocalProtocolError(f"unknown radiation_type {self.radiation_type!r}") from exc


# --- encoding --------------------------------------------------------------------------------


def _check_finite_local(values: Iterable[float], what: str) -> None:
    for v in values:
        if not math.isfinite(v):
            raise LocalProtocolError(f"refusing to encode non-finite {what}: {v!r}")


def _check_float32_local(value: float, what: str) -> None:
    try:
        struct.pack("<f", value)
    except OverflowError as exc:
        raise LocalProtocolError(f"{what} {value!r} does not fit in float32") from exc


def _check_frame_id_local(frame_id: str, what: str) -> None:
    if not isinstance(frame_id, str):
        raise LocalProtocolError(f"{what} must be str, got {type(frame_id).__name__}")
    if "\x00" in frame_id:
        raise LocalProtocolError(f"{what} must not contain NUL: {frame_id!r}")
    try:
        frame_id.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise LocalProtocolError(f"{what} is not encodable as UTF-8: {frame_id!r}") from exc


def _new(typename: str, **fields: Any) -> Any:
    # Built messages go straight to serialize_cdr, so their static type does not matter.
    return typestore().types[typename](**fields)


def _header(stamp_ns: int, frame_id: str) -> Any:
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, int):
        raise LocalProtocolError(f"stamp_ns must be int, got {type(stamp_ns).__name__}")
    if not 0 <= stamp_ns <= _MAX_STAMP_NS:
        raise LocalProtocolError(f"stamp_ns {stamp_ns} outside builtin_interfaces/Time range")
    _check_frame_id_local(frame_id, "frame_id")
    sec, nanosec = divmod(stamp_ns, _NS_PER_S)
    return _new(
        "std_msgs/msg/Header",
        stamp=_new("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec),
        frame_id=frame_id,
    )


def _twist_ros(cmd: TwistCmd) -> Any:
    _check_finite_local(cmd.linear_flu_m_s, "linear velocity")
    _check_finite_local(cmd.angular_flu_rad_s, "angular velocity")
    lx, ly, lz = cmd.linear_flu_m_s
    ax, ay, az = cmd.angular_flu_rad_s
    vec = "geometry_msgs/msg/Vector3"
    return _new(TWIST, linear=_new(vec, x=lx, y=ly, z=lz), angular=_new(vec, x=ax, y=ay, z=az))


def _serialize(msg: object, typename: str) -> bytes:
    return bytes(typestore().serialize_cdr(msg, typename, little_endian=True))


def encode_twist(cmd: TwistCmd) -> bytes:
    """Serialize a :class:`TwistCmd` as ``geometry_msgs/Twist`` CDR (52 bytes, little-endian).

    Raises :class:`LocalProtocolError` if any component is NaN or infinite.
    """
    if _fast_encodable(0, (), (cmd.linear_flu_m_s, cmd.angular_flu_rad_s)):
        try:   # the struct path (see above the Odometry codec): header, then 6 float64
            return CDR_HEADER_LE + _TWIST_DOUBLES.pack(*cmd.linear_flu_m_s,
                                                       *cmd.angular_flu_rad_s)
        except (struct.error, TypeError):
            pass   # not three numbers each: the checked path says why
    return _encode_twist_rosbags(cmd)


def _encode_twist_rosbags(cmd: TwistCmd) -> bytes:
    """:func:`encode_twist` through rosbags' serialiser, with every check."""
    return _serialize(_twist_ros(cmd), TWIST)


def encode_twist_stamped(cmd: TwistStampedCmd) -> bytes:
    """Serialize a :class:`TwistStampedCmd` as ``geometry_msgs/TwistStamped`` CDR.

    76 bytes with frame ``base_link``.  Raises :class:`LocalProtocolError` for non-finite
    components, a stamp outside [0, 2**31 s) or a frame id containing NUL.
    """
    t = cmd.twist
    if _fast_encodable(cmd.stamp_ns, (cmd.frame_id,), (t.linear_flu_m_s, t.angular_flu_rad_s)):
        sec, nanosec = divmod(cmd.stamp_ns, _NS_PER_S)
        try:   # the struct path (see above the Odometry codec)
            return _cdr_fast_le(sec, nanosec, (cmd.frame_id,), _TWIST_DOUBLES,
                                (*t.linear_flu_m_s, *t.angular_flu_rad_s))
        except UnicodeEncodeError:
            pass   # the checks below say which
    return _encode_twist_stamped_rosbags(cmd)


def _encode_twist_stamped_rosbags(cmd: TwistStampedCmd) -> bytes:
    """:func:`encode_twist_stamped` through rosbags' serialiser, with every check."""
    msg = _new(
        TWIST_STAMPED, header=_header(cmd.stamp_ns, cmd.frame_id), twist=_twist_ros(cmd.twist)
    )
    return _serialize(msg, TWIST_STAMPED)


# --- the per-tick messages: fixed layouts after their strings --------------------------------
#
# nav_msgs/Odometry and geometry_msgs/Twist(Stamped) go out every tick and are decoded every tick
# on the loop's critical path; rosbags' generated (de)serialisers build and walk a nested
# message object per field for them (4-6x the time of the struct paths below).  Their
# little-endian CDR is fixed but for the frame ids: header (sec int32, nanosec uint32,
# frame_id), [child_frame_id,] then float64s at an 8-aligned offset -- Odometry: pose
# (position 3, orientation x y z w, covariance 36), twist (linear 3, angular 3, covariance
# 36); TwistStamped: linear 3, angular 3.  These paths produce and accept exactly what rosbags
# does (tests/test_ros2_codecs.py compares the two on generated messages and on fuzzed
# bytes); anything else -- big-endian, a missing NUL, non-canonical lengths or padding, values
# the checks refuse -- goes the rosbags way, so its errors are unchanged.

_ODOM_DOUBLES = struct.Struct("<85d")
_TWIST_DOUBLES = struct.Struct("<6d")
_STAMP = struct.Struct("<iI")
_U32 = struct.Struct("<I")


def _cdr_pad(offset: int, align: int) -> int:
    """Padding [B] before a field aligned to ``align`` at absolute ``offset`` (alignment counts
    from the end of the 4-byte encapsulation header)."""
    return -(offset - 4) % align


def _cdr_string_le(out: bytearray, text: str) -> None:
    out += bytes(_cdr_pad(len(out), 4))
    raw = text.encode("utf-8") + b"\x00"
    out += _U32.pack(len(raw))
    out += raw


def _cdr_fast_le(sec: int, nanosec: int, strings: tuple[str, ...], doubles: struct.Struct,
                 values: Iterable[float]) -> bytes:
    out = bytearray(CDR_HEADER_LE)
    out += _STAMP.pack(sec, nanosec)
    for text in strings:
        _cdr_string_le(out, text)
    out += bytes(_cdr_pad(len(out), 8))
    out += doubles.pack(*values)
    return bytes(out)


def _cdr_fast_parse_le(raw: bytes, n_strings: int, doubles: struct.Struct
                       ) -> tuple[int, tuple[str, ...], tuple[float, ...]] | None:
    """(stamp [ns], strings, doubles) of a canonical little-endian message of this layout
    with a valid stamp, NUL-free UTF-8 strings and finite values, else None."""
    n = len(raw)
    if n < 12 or raw[:4] != CDR_HEADER_LE:
        return None
    sec, nanosec = _STAMP.unpack_from(raw, 4)
    o = 12
    texts = []
    for _ in range(n_strings):
        pad = _cdr_pad(o, 4)
        if o + pad + 4 > n or raw[o:o + pad] != bytes(pad):
            return None
        (k,) = _U32.unpack_from(raw, o + pad)
        o += pad + 4
        if k < 1 or o + k > n or raw[o + k - 1] != 0:
            return None
        try:
            text = raw[o:o + k - 1].decode("utf-8")
        except UnicodeDecodeError:
            return None
        if "\x00" in text:
            return None
        texts.append(text)
        o += k
    pad = _cdr_pad(o, 8)
    if raw[o:o + pad] != bytes(pad) or o + pad + doubles.size != n:
        return None
    d = doubles.unpack_from(raw, o + pad)
    if sec < 0 or nanosec >= _NS_PER_S or not all(map(math.isfinite, d)):
        return None
    return sec * _NS_PER_S + nanosec, tuple(texts), d


def _fast_encodable(stamp_ns: object, strings: tuple[object, ...],
                    vectors: tuple[Iterable[float], ...]) -> bool:
    """The checks of the rosbags path pass (so the struct path may encode)."""
    return (all(all(map(math.isfinite, v)) for v in vectors)
            and isinstance(stamp_ns, int) and not isinstance(stamp_ns, bool)
            and 0 <= stamp_ns <= _MAX_STAMP_NS
            and all(isinstance(t, str) and "\x00" not in t for t in strings))


def _decode_odometry_fast(raw: bytes) -> OdometryMsg | None:
    """The canonical little-endian message, or None (then the rosbags path decides)."""
    got = _cdr_fast_parse_le(raw, 2, _ODOM_DOUBLES)
    if got is None:
        return None
    stamp_ns, (frame_id, child_frame_id), d = got
    return OdometryMsg(stamp_ns=stamp_ns, frame_id=frame_id, child_frame_id=child_frame_id,
                       position_enu_m=(d[0], d[1], d[2]),
                       orientation_enu_flu_wxyz=(d[6], d[3], d[4], d[5]),
                       linear_flu_m_s=(d[43], d[44], d[45]),
                       angular_flu_rad_s=(d[46], d[47], d[48]),
                       pose_covariance=d[7:43], twist_covariance=d[49:85])


def encode_odometry(odom: OdometryMsg) -> bytes:
    """Serialize an :class:`OdometryMsg` as ``nav_msgs/Odometry`` CDR.

    724 bytes with frames ``odom``/``base_link``.  Raises :class:`LocalProtocolError` for any
    non-finite value (covariances included), a bad stamp or a frame id containing NUL.
    """
    if _fast_encodable(odom.stamp_ns, (odom.frame_id, odom.child_frame_id),
                       (odom.position_enu_m, odom.orientation_enu_flu_wxyz,
                        odom.pose_covariance, odom.twist_covariance, odom.linear_flu_m_s,
                        odom.angular_flu_rad_s)):
        sec, nanosec = divmod(odom.stamp_ns, _NS_PER_S)
        qw, qx, qy, qz = odom.orientation_enu_flu_wxyz
        try:
            return _cdr_fast_le(sec, nanosec, (odom.frame_id, odom.child_frame_id),
                                _ODOM_DOUBLES,
                                (*odom.position_enu_m, qx, qy, qz, qw, *odom.pose_covariance,
                                 *odom.linear_flu_m_s, *odom.angular_flu_rad_s,
                                 *odom.twist_covariance))
        except UnicodeEncodeError:
            pass   # the checks below say which
    return _encode_odometry_rosbags(odom)


def _encode_odometry_rosbags(odom: OdometryMsg) -> bytes:
    """:func:`encode_odometry` through rosbags' serialiser, with every check."""
    _check_finite_local(odom.position_enu_m, "position")
    _check_finite_local(odom.orientation_enu_flu_wxyz, "orientation")
    _check_finite_local(odom.pose_covariance, "pose covariance")
    _check_finite_local(odom.twist_covariance, "twist covariance")
    _check_frame_id_local(odom.child_frame_id, "child_frame_id")
    header = _header(odom.stamp_ns, odom.frame_id)
    twist = _twist_ros(
        TwistCmd(linear_flu_m_s=odom.linear_flu_m_s, angular_flu_rad_s=odom.angular_flu_rad_s)
    )
    px, py, pz = odom.position_enu_m
    qw, qx, qy, qz = odom.orientation_enu_flu_wxyz
    pose = _new(
        "geometry_msgs/msg/Pose",
        position=_new("geometry_msgs/msg/Point", x=px, y=py, z=pz),
        orientation=_new("geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=qw),
    )
    msg = _new(
        ODOMETRY,
        header=header,
        child_frame_id=odom.child_frame_id,
        pose=_new(
            "geometry_msgs/msg/PoseWithCovariance",
            pose=pose,
            covariance=np.array(odom.pose_covariance, dtype=np.float64),
        ),
        twist=_new(
            "geometry_msgs/msg/TwistWithCovariance",
            twist=twist,
            covariance=np.array(odom.twist_covariance, dtype=np.float64),
        ),
    )
    return _serialize(msg, ODOMETRY)


def encode_range(rng: RangeMsg) -> bytes:
    """Serialize a :class:`RangeMsg` as ``sensor_msgs/Range`` CDR (Jazzy layout).

    Raises :class:`LocalProtocolError` for NaN anywhere, infinity anywhere but ``range_m``, a
    value too large for float32, a bad stamp or a frame id containing NUL.
    """
    _check_finite_local(
        (rng.field_of_view_rad, rng.min_range_m, rng.max_range_m, rng.variance_m2), "range field"
    )
    if math.isnan(rng.range_m):
        raise LocalProtocolError("refusing to encode NaN range_m")
    for name in ("field_of_view_rad", "min_range_m", "max_range_m", "range_m", "variance_m2"):
        _check_float32_local(getattr(rng, name), name)
    msg = _new(
        RANGE,
        header=_header(rng.stamp_ns, rng.frame_id),
        radiation_type=int(rng.radiation_type),
        field_of_view=rng.field_of_view_rad,
        min_range=rng.min_range_m,
        max_range=rng.max_range_m,
        range=rng.range_m,
        variance=rng.variance_m2,
    )
    return _serialize(msg, RANGE)


# --- decoding --------------------------------------------------------------------------------


def _decode(data: bytes | bytearray | memoryview, typename: str, key: str) -> object:
    """Deserialize ``data`` as ``typename``; every failure is the peer's (RemoteProtocolError)."""
    raw = bytes(data)
    head = raw[:4]
    if head not in (CDR_HEADER_LE, CDR_HEADER_BE):
        raise RemoteProtocolError(
            f"{REASON_HEADER}: {head.hex(' ') or 'empty'} (want 00 01 00 00 or 00 00 00 00)",
            key=key,
        )
    if typename == TWIST and len(raw) != TWIST_CDR_LEN:
        raise RemoteProtocolError(
            f"{REASON_LENGTH}: {len(raw)} B, a {typename} is {TWIST_CDR_LEN} B", key=key
        )
    ts = typestore()
    msgdef = ts.get_msgdef(typename)
    # What Typestore.deserialize_cdr does, minus its tolerance of up to 3 trailing bytes: the
    # generated deserializer returns where the message ended.  Our types' bodies end 4-aligned,
    # so a conforming sender adds no padding and any byte left over is garbage (or a longer
    # message of another type).
    deserialize = msgdef.deserialize_cdr_le if head == CDR_HEADER_LE else msgdef.deserialize_cdr_be
    try:
        msg, end = deserialize(raw[4:], 0, msgdef.cls, ts)
    except (SerdeError, struct.error, ValueError, UnicodeDecodeError, IndexError) as exc:
        raise RemoteProtocolError(f"{REASON_MALFORMED}: {exc}", key=key) from exc
    if 4 + end != len(raw):
        raise RemoteProtocolError(
            f"{REASON_LENGTH}: {len(raw)} B, the {typename} in it is {4 + end} B", key=key
        )
    return msg


def _check_finite_remote(values: Iterable[float], what: str, key: str) -> None:
    for v in values:
        if not math.isfinite(v):
            raise RemoteProtocolError(f"{REASON_NON_FINITE}: {what} is {v!r}", key=key)


def _check_string_remote(s: str, what: str, key: str) -> None:
    if "\x00" in s:
        raise RemoteProtocolError(f"{REASON_BAD_FIELD}: {what} contains NUL", key=key)


def _stamp_ns(header: jazzy.std_msgs__msg__Header, key: str) -> int:
    sec, nanosec = header.stamp.sec, header.stamp.nanosec
    if sec < 0 or nanosec >= _NS_PER_S:
        raise RemoteProtocolError(f"{REASON_BAD_FIELD}: stamp {sec} s {nanosec} ns", key=key)
    _check_string_remote(header.frame_id, "frame_id", key)
    return sec * _NS_PER_S + nanosec


def _twist_ours(twist: jazzy.geometry_msgs__msg__Twist, key: str) -> TwistCmd:
    lin = (twist.linear.x, twist.linear.y, twist.linear.z)
    ang = (twist.angular.x, twist.angular.y, twist.angular.z)
    _check_finite_remote(lin, "linear velocity", key)
    _check_finite_remote(ang, "angular velocity", key)
    return TwistCmd(linear_flu_m_s=lin, angular_flu_rad_s=ang)


def decode_twist(data: bytes | bytearray | memoryview, key: str = "") -> TwistCmd:
    """Deserialize ``geometry_msgs/Twist`` CDR (exactly 52 bytes).

    Raises :class:`RemoteProtocolError` (with ``key``) for a bad header, any other length,
    or a non-finite component.
    """
    raw = bytes(data)
    if len(raw) == 4 + _TWIST_DOUBLES.size and raw[:4] == CDR_HEADER_LE:   # the struct path
        d = _TWIST_DOUBLES.unpack_from(raw, 4)
        if all(map(math.isfinite, d)):
            return TwistCmd(linear_flu_m_s=(d[0], d[1], d[2]), angular_flu_rad_s=(d[3], d[4], d[5]))
    return _decode_twist_rosbags(raw, key)


def _decode_twist_rosbags(raw: bytes, key: str) -> TwistCmd:
    """:func:`decode_twist` through rosbags' deserialiser, with every check."""
    return _twist_ours(cast("jazzy.geometry_msgs__msg__Twist", _decode(raw, TWIST, key)), key)


def decode_twist_stamped(data: bytes | bytearray | memoryview, key: str = "") -> TwistStampedCmd:
    """Deserialize ``geometry_msgs/TwistStamped`` CDR.

    Raises :class:`RemoteProtocolError` (with ``key``) for a bad header, truncated or
    malformed CDR, trailing bytes, a bad stamp or a non-finite component.
    """
    raw = bytes(data)
    got = _cdr_fast_parse_le(raw, 1, _TWIST_DOUBLES)   # the struct path (see Odometry's)
    if got is not None:
        stamp_ns, (frame_id,), d = got
        return TwistStampedCmd(stamp_ns=stamp_ns, frame_id=frame_id,
                               twist=TwistCmd(linear_flu_m_s=(d[0], d[1], d[2]),
                                              angular_flu_rad_s=(d[3], d[4], d[5])))
    return _decode_twist_stamped_rosbags(raw, key)


def _decode_twist_stamped_rosbags(raw: bytes, key: str) -> TwistStampedCmd:
    """:func:`decode_twist_stamped` through rosbags' deserialiser, with every check."""
    msg = cast("jazzy.geometry_msgs__msg__TwistStamped", _decode(raw, TWIST_STAMPED, key))
    stamp_ns = _stamp_ns(msg.header, key)
    return TwistStampedCmd(
        stamp_ns=stamp_ns, frame_id=msg.header.frame_id, twist=_twist_ours(msg.twist, key)
    )


def decode_odometry(data: bytes | bytearray | memoryview, key: str = "") -> OdometryMsg:
    """Deserialize ``nav_msgs/Odometry`` CDR.

    Raises :class:`RemoteProtocolError` (with ``key``) for a bad header, truncated or
    malformed CDR, trailing bytes, a bad stamp or any non-finite value (covariances included).
    """
    raw = bytes(data)
    fast = _decode_odometry_fast(raw)
    if fast is not None:
        return fast
    return _decode_odometry_rosbags(raw, key)


def _decode_odometry_rosbags(raw: bytes, key: str) -> OdometryMsg:
    """:func:`decode_odometry` through rosbags' deserialiser, with every check."""
    msg = cast("jazzy.nav_msgs__msg__Odometry", _decode(raw, ODOMETRY, key))
    stamp_ns = _stamp_ns(msg.header, key)
    _check_string_remote(msg.child_frame_id, "child_frame_id", key)
    p = msg.pose.pose.position
    q = msg.pose.pose.orientation
    position = (p.x, p.y, p.z)
    orientation = (q.w, q.x, q.y, q.z)
    _check_finite_remote(position, "position", key)
    _check_finite_remote(orientation, "orientation", key)
    pose_cov = msg.pose.covariance
    twist_cov = msg.twist.covariance
    if not (np.isfinite(pose_cov).all() and np.isfinite(twist_cov).all()):
        raise RemoteProtocolError(f"{REASON_NON_FINITE}: covariance", key=key)
    twist = _twist_ours(msg.twist.twist, key)
    return OdometryMsg(
        stamp_ns=stamp_ns,
        frame_id=msg.header.frame_id,
        child_frame_id=msg.child_frame_id,
        position_enu_m=position,
        orientation_enu_flu_wxyz=orientation,
        linear_flu_m_s=twist.linear_flu_m_s,
        angular_flu_rad_s=twist.angular_flu_rad_s,
        pose_covariance=tuple(pose_cov.tolist()),
        twist_covariance=tuple(twist_cov.tolist()),
    )


def decode_range(data: bytes | bytearray | memoryview, key: str = "") -> RangeMsg:
    """Deserialize ``sensor_msgs/Range`` CDR (Jazzy layout, with ``variance``).

    Raises :class:`RemoteProtocolError` (with ``key``) for a bad header, truncated or
    malformed CDR, trailing bytes, a bad stamp, an unknown radiation type, NaN in any field or
    infinity in any field but ``range`` (where REP 117 gives ±inf a meaning).
    """
    msg = cast("jazzy.sensor_msgs__msg__Range", _decode(data, RANGE, key))
    stamp_ns = _stamp_ns(msg.header, key)
    _check_finite_remote(
        (msg.field_of_view, msg.min_range, msg.max_range, msg.variance), "range field", key
    )
    if math.isnan(msg.range):
        raise RemoteProtocolError(f"{REASON_NON_FINITE}: range is nan", key=key)
    try:
        radiation = RadiationType(msg.radiation_type)
    except ValueError as exc:
        raise RemoteProtocolError(
            f"{REASON_BAD_FIELD}: radiation_type {msg.radiation_type}", key=key
        ) from exc
    return RangeMsg(
        stamp_ns=stamp_ns,
        frame_id=msg.header.frame_id,
        radiation_type=radiation,
        field_of_view_rad=msg.field_of_view,
        min_range_m=msg.min_range,
        max_range_m=msg.max_range,
        range_m=msg.range,
        variance_m2=msg.variance,
    )
