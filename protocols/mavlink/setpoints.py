"""SET_POSITION_TARGET_LOCAL_NED (84): type_mask bits, acceptance rules, encoder, validator.

A set bit in ``type_mask`` means *ignore* that field (common.xml POSITION_TARGET_TYPEMASK,
reference §1.1). The two autopilots read the same mask differently (§0.7, §2.3, §3.3):

- **PX4** works per axis: each ignored axis becomes NaN, and a group (position, velocity,
  acceleration) is a setpoint if any of its axes is left. Frames LOCAL_NED (1) and
  BODY_NED (8); in BODY_NED position is forced unused. FORCE_SET with acceleration is
  rejected. Other frames are rejected with a STATUSTEXT.
- **ArduCopter** (GUIDED only) works per group: any set bit in a group ignores the whole
  group. Frames 1, 7, 8, 9; anything else stops and holds. Valid combinations are pos,
  vel, acc, pos+vel and pos+vel+acc (and vel+acc); anything else (pos+acc, yaw alone,
  nothing) "is not valid so stop". NaN or |value| > 1000 in used velocity/acceleration
  stops too.

Yaw is used unless YAW_IGNORE (1024), yaw_rate unless YAW_RATE_IGNORE (2048), for both.
Bits above 2048 are PX4 fixed-wing setpoint types (4096..16384) and are not decoded here.

Our own stricter contract: a *used* field must be finite. We never send one
(:class:`~protocols.errors.LocalProtocolError`) and reject one on receipt
(:class:`~protocols.errors.RemoteProtocolError`). Real PX4 instead treats a NaN in a
non-ignored field as "axis not set"; a SITL PX4 personality that wants that leniency
should set the corresponding ignore bit before decoding.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mav

from protocols.errors import LocalProtocolError, RemoteProtocolError

from .modes import AutopilotName


class TypeMask(enum.IntFlag):
    """POSITION_TARGET_TYPEMASK: a set bit means "ignore"."""

    X_IGNORE = 1
    Y_IGNORE = 2
    Z_IGNORE = 4
    VX_IGNORE = 8
    VY_IGNORE = 16
    VZ_IGNORE = 32
    AX_IGNORE = 64
    AY_IGNORE = 128
    AZ_IGNORE = 256
    FORCE_SET = 512
    YAW_IGNORE = 1024
    YAW_RATE_IGNORE = 2048


POSITION_IGNORE = TypeMask.X_IGNORE | TypeMask.Y_IGNORE | TypeMask.Z_IGNORE
VELOCITY_IGNORE = TypeMask.VX_IGNORE | TypeMask.VY_IGNORE | TypeMask.VZ_IGNORE
ACCELERATION_IGNORE = TypeMask.AX_IGNORE | TypeMask.AY_IGNORE | TypeMask.AZ_IGNORE
#: The 12 standard bits; higher bits are PX4 fixed-wing extensions.
STANDARD_BITS = 0x0FFF


class MavFrame(enum.IntEnum):
    """MAV_FRAME values that carry setpoints (common.xml)."""

    LOCAL_NED = 1
    GLOBAL_INT = 5
    GLOBAL_RELATIVE_ALT_INT = 6
    LOCAL_OFFSET_NED = 7
    BODY_NED = 8
    BODY_OFFSET_NED = 9
    GLOBAL_TERRAIN_ALT_INT = 11


PX4_LOCAL_FRAMES: frozenset[int] = frozenset({MavFrame.LOCAL_NED, MavFrame.BODY_NED})
ARDUPILOT_LOCAL_FRAMES: frozenset[int] = frozenset(
    {MavFrame.LOCAL_NED, MavFrame.LOCAL_OFFSET_NED, MavFrame.BODY_NED, MavFrame.BODY_OFFSET_NED}
)

Axes = tuple[bool, bool, bool]
_NONE3: Axes = (False, False, False)
_ALL3: Axes = (True, True, True)


@dataclass(frozen=True)
class UsedFields:
    """Which fields of a position target are used (the complement of the ignore bits)."""

    position: Axes = _NONE3
    velocity: Axes = _NONE3
    acceleration: Axes = _NONE3
    yaw: bool = False
    yaw_rate: bool = False
    force: bool = False
    """FORCE_SET: acceleration fields are forces (supported by neither autopilot)."""

    @classmethod
    def from_type_mask(cls, type_mask: int) -> UsedFields:
        """Decode the 12 standard bits; higher bits are ignored."""

        def axes(first_bit: int) -> Axes:
            return (
                not type_mask & first_bit,
                not type_mask & (first_bit << 1),
                not type_mask & (first_bit << 2),
            )

        return cls(
            position=axes(TypeMask.X_IGNORE),
            velocity=axes(TypeMask.VX_IGNORE),
            acceleration=axes(TypeMask.AX_IGNORE),
            yaw=not type_mask & TypeMask.YAW_IGNORE,
            yaw_rate=not type_mask & TypeMask.YAW_RATE_IGNORE,
            force=bool(type_mask & TypeMask.FORCE_SET),
        )

    def to_type_mask(self) -> int:
        """The type_mask that marks exactly the unused fields as ignored."""
        mask = 0
        for first_bit, used in (
            (TypeMask.X_IGNORE, self.position),
            (TypeMask.VX_IGNORE, self.velocity),
            (TypeMask.AX_IGNORE, self.acceleration),
        ):
            for i, axis_used in enumerate(used):
                if not axis_used:
                    mask |= first_bit << i
        if not self.yaw:
            mask |= TypeMask.YAW_IGNORE
        if not self.yaw_rate:
            mask |= TypeMask.YAW_RATE_IGNORE
        if self.force:
            mask |= TypeMask.FORCE_SET
        return mask

    @property
    def uses_position(self) -> bool:
        return any(self.position)

    @property
    def uses_velocity(self) -> bool:
        return any(self.velocity)

    @property
    def uses_acceleration(self) -> bool:
        return any(self.acceleration)


@functools.lru_cache(maxsize=64)
def type_mask(
    *,
    position: bool = False,
    velocity: bool = False,
    acceleration: bool = False,
    yaw: bool = False,
    yaw_rate: bool = False,
) -> int:
    """type_mask using whole groups: e.g. position+yaw = 2552 (MAVSDK ``set_position_ned``),
    position only = 3576 (ArduPilot's documented mask), velocity+yaw = 2503, pos+vel+yaw =
    2496, pos+vel = 3520."""
    return UsedFields(
        position=_ALL3 if position else _NONE3,
        velocity=_ALL3 if velocity else _NONE3,
        acceleration=_ALL3 if acceleration else _NONE3,
        yaw=yaw,
        yaw_rate=yaw_rate,
    ).to_type_mask()


def px4_accepted_fields(type_mask: int, frame: int) -> UsedFields:
    """What PX4 (``handle_message_set_position_target_local_ned``) will use, per axis.

    Raises RemoteProtocolError where PX4 rejects or ignores the message: unsupported frame,
    FORCE_SET with acceleration, or no position/velocity/acceleration axis left.
    """
    key = "SET_POSITION_TARGET_LOCAL_NED"
    if frame not in PX4_LOCAL_FRAMES:
        raise RemoteProtocolError(f"coordinate frame {frame} unsupported by PX4", key=key)
    used = UsedFields.from_type_mask(type_mask)
    if used.force and used.uses_acceleration:
        raise RemoteProtocolError("force setpoints not supported by PX4", key=key)
    if frame == MavFrame.BODY_NED:
        used = UsedFields(_NONE3, used.velocity, used.acceleration, used.yaw, used.yaw_rate)
    if not (used.uses_position or used.uses_velocity or used.uses_acceleration):
        raise RemoteProtocolError(
            f"type_mask {type_mask} leaves no position, velocity or acceleration", key=key
        )
    return used


def ardupilot_accepted_fields(type_mask: int, frame: int) -> UsedFields:
    """What ArduCopter GUIDED will use; a group with any ignore bit is ignored whole.

    Raises RemoteProtocolError where ArduCopter stops and holds: unsupported frame,
    FORCE_SET with acceleration, or an invalid combination (pos+acc, yaw alone, nothing).
    """
    key = "SET_POSITION_TARGET_LOCAL_NED"
    if frame not in ARDUPILOT_LOCAL_FRAMES:
        raise RemoteProtocolError(f"coordinate frame {frame} unsupported by ArduCopter", key=key)
    pos = not type_mask & POSITION_IGNORE
    vel = not type_mask & VELOCITY_IGNORE
    acc = not type_mask & ACCELERATION_IGNORE
    force = bool(type_mask & TypeMask.FORCE_SET)
    if force and acc:
        raise RemoteProtocolError("force setpoints not supported by ArduCopter", key=key)
    # GCS_MAVLink_Copter.cpp dispatch: pos+vel(+acc) -> set_destination_posvelaccel,
    # vel(+acc) -> set_velaccel, acc -> set_accel, pos -> set_destination, else stop.
    valid = (
        (pos and vel)
        or (vel and not pos)
        or (acc and not pos and not vel)
        or (pos and not vel and not acc)
    )
    if not valid:
        raise RemoteProtocolError(
            f"type_mask {type_mask}: no valid group combination (ArduCopter stops)", key=key
        )
    return UsedFields(
        position=_ALL3 if pos else _NONE3,
        velocity=_ALL3 if vel else _NONE3,
        acceleration=_ALL3 if acc else _NONE3,
        yaw=not type_mask & TypeMask.YAW_IGNORE,
        yaw_rate=not type_mask & TypeMask.YAW_RATE_IGNORE,
        force=force,
    )


@functools.lru_cache(maxsize=256)
def accepted_fields(autopilot: AutopilotName, type_mask: int, frame: int) -> UsedFields:
    """Dispatch to :func:`px4_accepted_fields` or :func:`ardupilot_accepted_fields` (a pure
    function of its arguments, cached: a setpoint stream repeats one combination; a refusal
    raises every time)."""
    if autopilot == "px4":
        return px4_accepted_fields(type_mask, frame)
    if autopilot == "ardupilot":
        return ardupilot_accepted_fields(type_mask, frame)
    raise LocalProtocolError(f"unknown autopilot {autopilot!r}")


# --- encoder --------------------------------------------------------------------------


@functools.lru_cache(maxsize=256)
def _refusal(autopilot: AutopilotName, mask: int, frame: int) -> str | None:
    """Why ``autopilot`` would refuse a target with this mask and frame, or None (a pure
    function of the three: computed once per combination, not per setpoint)."""
    try:
        accepted_fields(autopilot, mask, frame)
    except RemoteProtocolError as exc:
        return exc.reason
    return None

Vec3 = tuple[float, float, float]


def _vec3(value: Sequence[float] | None, name: str) -> Vec3 | None:
    if value is None:
        return None
    if len(value) != 3:
        raise LocalProtocolError(f"{name} needs 3 components, got {len(value)}")
    x, y, z = (float(v) for v in value)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise LocalProtocolError(f"{name} is not finite: {(x, y, z)}")
    return (x, y, z)


def _scalar(value: float | None, name: str) -> float | None:
    if value is None:
        return None
    v = float(value)
    if not math.isfinite(v):
        raise LocalProtocolError(f"{name} is not finite: {v}")
    return v


def _check_uint(value: int, bits: int, name: str) -> None:
    if not 0 <= value < (1 << bits):
        raise LocalProtocolError(f"{name} must fit uint{bits}, got {value}")


def position_target_local_ned(
    time_boot_ms: int,
    pos_ned_m: Sequence[float] | None,
    vel_ned_m_s: Sequence[float] | None = None,
    yaw_rad: float | None = None,
    yaw_rate_rad_s: float | None = None,
    *,
    acc_ned_m_s2: Sequence[float] | None = None,
    frame: int = MavFrame.LOCAL_NED,
    target_system: int = 1,
    target_component: int = 1,
    autopilot: AutopilotName | None = None,
) -> Any:
    """Build a SET_POSITION_TARGET_LOCAL_NED message (pymavlink object, for Codec.encode).

    Parameters
    ----------
    time_boot_ms : sender's ms since boot (uint32).
    pos_ned_m, vel_ned_m_s, acc_ned_m_s2 : (north, east, down) in m, m/s, m/s² in ``frame``
        (for BODY_* frames the axes are forward, right, down); None = ignored.
    yaw_rad, yaw_rate_rad_s : None = ignored.
    autopilot : if given, also check that this autopilot accepts the mask and frame.

    Ignored fields are sent as 0.0 (never NaN: ArduCopter stops on NaN velocity).
    Raises LocalProtocolError on non-finite values, nothing to send, out-of-range ids, or
    (with ``autopilot``) a combination that autopilot would refuse.
    """
    _check_uint(time_boot_ms, 32, "time_boot_ms")
    _check_uint(target_system, 8, "target_system")
    _check_uint(target_component, 8, "target_component")
    pos = _vec3(pos_ned_m, "pos_ned_m")
    vel = _vec3(vel_ned_m_s, "vel_ned_m_s")
    acc = _vec3(acc_ned_m_s2, "acc_ned_m_s2")
    yaw = _scalar(yaw_rad, "yaw_rad")
    yaw_rate = _scalar(yaw_rate_rad_s, "yaw_rate_rad_s")
    if pos is None and vel is None and acc is None:
        raise LocalProtocolError("a position target needs position, velocity or acceleration")
    mask = type_mask(
        position=pos is not None,
        velocity=vel is not None,
        acceleration=acc is not None,
        yaw=yaw is not None,
        yaw_rate=yaw_rate is not None,
    )
    if autopilot is not None:
        why = _refusal(autopilot, mask, int(frame))
        if why is not None:
            raise LocalProtocolError(f"{autopilot} would refuse this target: {why}")
    zero: Vec3 = (0.0, 0.0, 0.0)
    x, y, z = pos or zero
    vx, vy, vz = vel or zero
    ax, ay, az = acc or zero
    return mav.MAVLink_set_position_target_local_ned_message(
        time_boot_ms,
        target_system,
        target_component,
        int(frame),
        mask,
        x,
        y,
        z,
        vx,
        vy,
        vz,
        ax,
        ay,
        az,
        yaw or 0.0,
        yaw_rate or 0.0,
    )


# --- decoder / validator --------------------------------------------------------------

OptVec3 = tuple[float | None, float | None, float | None]


@dataclass(frozen=True)
class PositionTarget:
    """A validated position target: unused fields (per the autopilot's rules) are None."""

    time_boot_ms: int
    frame: int
    type_mask: int
    pos_ned_m: OptVec3
    vel_ned_m_s: OptVec3
    acc_ned_m_s2: OptVec3
    yaw_rad: float | None
    yaw_rate_rad_s: float | None
    target_system: int | None
    target_component: int | None
    """None for the POSITION_TARGET_LOCAL_NED echo (85), which has no target fields."""


#: ArduCopter stops when a used velocity/acceleration component exceeds this (§3.3).
ARDUPILOT_MAX_VEL_ACC = 1000.0


def decode_position_target_local_ned(msg: Any, autopilot: AutopilotName) -> PositionTarget:
    """Validate a (SET_)POSITION_TARGET_LOCAL_NED as ``autopilot`` would read it.

    Raises RemoteProtocolError (key = message name) for a refused mask/frame (see
    :func:`accepted_fields`), a non-finite used field, or (ArduPilot) a used velocity or
    acceleration beyond ±1000.
    """
    name = msg.get_type() if hasattr(msg, "get_type") else type(msg).__name__
    if name not in ("SET_POSITION_TARGET_LOCAL_NED", "POSITION_TARGET_LOCAL_NED"):
        raise RemoteProtocolError(f"not a local position target: {name}", key=name)
    used = accepted_fields(autopilot, int(msg.type_mask), int(msg.coordinate_frame))

    def pick(names: tuple[str, str, str], axes: Axes, limit: float | None) -> OptVec3:
        out: list[float | None] = []
        for field_name, axis_used in zip(names, axes, strict=True):
            if not axis_used:
                out.append(None)
                continue
            v = float(getattr(msg, field_name))
            if not math.isfinite(v):
                raise RemoteProtocolError(f"non-finite {field_name}: {v}", key=name)
            if limit is not None and abs(v) > limit:
                raise RemoteProtocolError(f"{field_name} {v} beyond ±{limit}", key=name)
            out.append(v)
        return (out[0], out[1], out[2])

    def pick1(field_name: str, field_used: bool) -> float | None:
        if not field_used:
            return None
        v = float(getattr(msg, field_name))
        if not math.isfinite(v):
            raise RemoteProtocolError(f"non-finite {field_name}: {v}", key=name)
        return v

    limit = ARDUPILOT_MAX_VEL_ACC if autopilot == "ardupilot" else None
    return PositionTarget(
        time_boot_ms=int(msg.time_boot_ms),
        frame=int(msg.coordinate_frame),
        type_mask=int(msg.type_mask),
        pos_ned_m=pick(("x", "y", "z"), used.position, None),
        vel_ned_m_s=pick(("vx", "vy", "vz"), used.velocity, limit),
        acc_ned_m_s2=pick(("afx", "afy", "afz"), used.acceleration, limit),
        yaw_rad=pick1("yaw", used.yaw),
        yaw_rate_rad_s=pick1("yaw_rate", used.yaw_rate),
        target_system=getattr(msg, "target_system", None),
        target_component=getattr(msg, "target_component", None),
    )
