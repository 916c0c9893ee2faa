"""The semantic gate: what may be acted on, and whether its values are inside the envelope.

The MAVLink codec hands over NaN and ±Inf unchanged, and pymavlink delivers unknown message ids
without any CRC check (reliability.md §0 item 5, §4.5), so an application that acts on what it
decodes must whitelist message types and check every value after decoding. This module is that
check, pure (no I/O, no clock: ``now`` is an argument), used on both sides:

- the companion's output: every SET_POSITION_TARGET_LOCAL_NED (:func:`check_setpoint`, tether
  bound included) and every cmd_vel (:func:`check_twist`) before it leaves, and every outgoing
  MAVLink message type (:data:`COMPANION_TX`, :data:`COMPANION_COMMANDS`);
- the SITL's input: only :data:`SITL_RX` message types are acted on; setpoints go through
  :func:`check_target` after the autopilot emulation resolved their frame; the rover node checks
  each decoded Twist with :func:`check_twist`.

A refusal is a value (:class:`Refusal`: a :class:`Kind` and a human reason), never an exception;
:class:`GateCounters` counts them per kind and says when a log line is due (at most one per kind
per ``log_period_s`` of the caller's clock).

Frames: MAVLink NED (x north, y east, z down) relative to the autopilot's local origin (home),
as on the wire; the rover's Twist in FLU body axes (REP 103). Units in every name.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections import Counter
from collections.abc import Iterable, Sequence
from typing import Any

from protocols.mavlink.setpoints import MavFrame, UsedFields

OptVec3 = tuple[float | None, float | None, float | None]
Vec3 = tuple[float, float, float]


class Kind(enum.Enum):
    """Why a command was refused (the counters' keys)."""

    NON_FINITE = "non_finite"
    """A used field is NaN or ±Inf."""
    GEOFENCE = "geofence"
    """Position outside the horizontal fence or the altitude band."""
    SPEED = "speed"
    """Velocity beyond the horizontal / vertical limit, or rover linear speed beyond its limit."""
    ACCEL = "accel"
    """Acceleration beyond its limit."""
    YAW_RATE = "yaw_rate"
    """Yaw rate (quad) or angular.z (rover) beyond its limit."""
    TETHER = "tether"
    """Quad position setpoint farther from the rover than the tether allows."""
    BAD_MASK = "bad_mask"
    """type_mask / frame that leaves nothing to fly, asks for force, or a frame we do not check;
    or a Twist with motion a diff-drive robot cannot do (lateral, vertical, roll, pitch)."""
    NOT_WHITELISTED = "not_whitelisted"
    """A known message type (or command) that this direction never acts on."""
    UNKNOWN_ID = "unknown_id"
    """A MAVLink message id the dialect does not define (the codec's UNKNOWN_MSG_ID)."""


@dataclasses.dataclass(frozen=True)
class Refusal:
    kind: Kind
    reason: str

    def __str__(self) -> str:
        return f"{self.kind.value}: {self.reason}"


@dataclasses.dataclass(frozen=True)
class Envelope:
    """What a command may ask for. Every default must pass the shipped scenarios untouched
    (measured in docs/reliability.md §2); the justification is on each field.

    Geofence: a horizontal circle of ``geofence_radius_m`` around the local origin and, if
    ``geofence_box_ned_m`` is given, also that box; plus the altitude band. The radius is the
    SITL's existing ``SIM_ENV_R_M`` (100 m): the longest shipped mission, the 75 m obstacle
    course, fits with 25 m to spare, more than the stopping distance the PX4 geofence docs ask
    for as margin, v²/2a = 12²/(2·5) = 14.4 m at the speed and acceleration limits below
    (reliability.md §1.1, Geofence row).
    """

    geofence_radius_m: float = 100.0
    """Max horizontal distance of a position setpoint from the local origin [m]."""
    geofence_box_ned_m: tuple[float, float, float, float] | None = None
    """Optional box (north_min, north_max, east_min, east_max) in local NED [m], checked as
    well as the radius (``[gate] geofence_box_ned_m = [-10, 90, -20, 20]``)."""
    min_alt_m: float = -0.5
    """Lowest setpoint altitude above the origin [m]. Slightly below 0 so that a hold at the
    quad's measured position on the ground (position noise) is not a refusal; the SITL's
    existing bound."""
    max_alt_m: float = 50.0
    """Highest setpoint altitude above the origin [m] (SITL ``SIM_ENV_ALT_M``; the missions
    fly at 6.2 m, on a 6 m tether)."""
    max_horizontal_speed_m_s: float = 12.0
    """Max |(v_n, v_e)| of a velocity setpoint [m/s]: PX4 ``MPC_XY_VEL_MAX`` default 12 m/s
    (the autopilot never flies faster in position/offboard control; the missions' path
    feed-forward is ≤ 0.5 m/s)."""
    max_up_speed_m_s: float = 3.0
    """Max climb rate, −v_d [m/s]: PX4 ``MPC_Z_VEL_MAX_UP`` default 3 m/s."""
    max_down_speed_m_s: float = 1.5
    """Max descent rate, v_d [m/s]: PX4 ``MPC_Z_VEL_MAX_DN`` (1.5 m/s in PX4 1.12+, 1.0 m/s
    in older Firmware)."""
    max_accel_m_s2: float = 5.0
    """Max |a| of an acceleration setpoint [m/s²]: PX4 ``MPC_ACC_HOR_MAX`` default 5 m/s²
    (the companion sends none; checked for other senders on the SITL)."""
    max_yaw_rate_rad_s: float = math.radians(200.0)
    """Max |yaw_rate| [rad/s]: PX4 ``MC_YAWRATE_MAX`` default 200 °/s."""
    rover_max_linear_m_s: float = 2.0
    """Max |linear.x| of a cmd_vel [m/s]: the wheel limit ``RoverParams.max_wheel_speed_m_s``
    (a straight run at it; the rover node clamps further to ``max_speed_m_s`` 1.5 m/s, so a
    value between the two is clamped, a value beyond is refused)."""
    rover_max_angular_rad_s: float = 10.0
    """Max |angular.z| [rad/s]: a spin in place at the wheel limit, 2·2 m/s / (2·0.2 m) = 10
    rad/s (``RoverParams``: half track 0.2 m, Table 1); the node clamps to 2 rad/s."""
    rover_planar_tolerance: float = 1e-6
    """|linear.y|, |linear.z|, |angular.x|, |angular.y| above this [m/s, rad/s] is motion a
    diff-drive robot cannot make: refused (our own encoder writes exact zeros)."""
    max_tether_m: float = 9.0
    """Max distance from the rover's current position to the quad's position setpoint [m].
    The tether is l₀ = 6 m (§3.1) at k = 25.4 N/m; the quad's thrust beyond hover (2.6·m·g −
    m·g ≈ 15.8 N) stretches it by at most 0.6 m, so a setpoint much farther than 6.6 m
    can only be reached by dragging the rover or snapping the line. 9 m = l₀ · 1.5 leaves room
    for the follower's lag in every shipped scenario (max measured in docs/reliability.md §2)."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "geofence_box_ned_m":
                if v is None:
                    continue
                box = tuple(float(x) for x in v)
                if len(box) != 4 or not all(math.isfinite(x) for x in box) \
                        or box[0] >= box[1] or box[2] >= box[3]:
                    raise ValueError("Envelope.geofence_box_ned_m must be 4 finite numbers "
                                     f"(n_min < n_max, e_min < e_max), got {v!r}")
                object.__setattr__(self, f.name, box)
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"Envelope.{f.name} must be a finite number, got {v!r}")
            object.__setattr__(self, f.name, float(v))
            if f.name != "min_alt_m" and v <= 0:
                raise ValueError(f"Envelope.{f.name} must be > 0, got {v!r}")
        if self.min_alt_m >= self.max_alt_m:
            raise ValueError("Envelope.min_alt_m must be below max_alt_m")


# --- whitelists --------------------------------------------------------------------------

COMPANION_TX: frozenset[str] = frozenset({
    "HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG", "COMMAND_INT", "SET_MODE",
    "REQUEST_DATA_STREAM", "TIMESYNC", "PING", "PARAM_SET", "PARAM_REQUEST_READ",
})
"""Message types the companion may send to the autopilot (companion/mavlink_link.py: its
HEARTBEAT, the setpoint, commands, SET_MODE and PARAM_SET of ``send_message``, stream
requests; TIMESYNC / PING for link timing)."""

COMPANION_COMMANDS: frozenset[int] = frozenset({
    20,    # MAV_CMD_NAV_RETURN_TO_LAUNCH
    21,    # MAV_CMD_NAV_LAND
    22,    # MAV_CMD_NAV_TAKEOFF
    176,   # MAV_CMD_DO_SET_MODE
    400,   # MAV_CMD_COMPONENT_ARM_DISARM
    511,   # MAV_CMD_SET_MESSAGE_INTERVAL
    512,   # MAV_CMD_REQUEST_MESSAGE
})
"""COMMAND_LONG / COMMAND_INT commands the companion may send (its supervisor's intents, land
and return, the stream requests; no mission upload, no reboot, no failure injection)."""

SITL_RX: frozenset[str] = frozenset({
    "HEARTBEAT", "PING", "TIMESYNC", "REQUEST_DATA_STREAM", "SET_POSITION_TARGET_LOCAL_NED",
    "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ",
    "PARAM_SET",
})
"""Message types the SITL autopilot acts on: exactly the ``_on_<type>`` handlers of
sitl/mavlink_autopilot.py (a test keeps the two equal). Anything else is counted and dropped."""

LOCAL_FRAMES: frozenset[int] = frozenset({MavFrame.LOCAL_NED})
"""Frames whose position :func:`check_setpoint` can check as it stands (absolute local NED).
Other frames are resolved by the receiver (the SITL) and checked with :func:`check_target`."""


def check_message_type(name: str, allowed: frozenset[str]) -> Refusal | None:
    """``name`` (pymavlink ``get_type()``) in ``allowed``? ``UNKNOWN_<id>`` is an unknown id."""
    if name.startswith("UNKNOWN"):
        return Refusal(Kind.UNKNOWN_ID, f"unknown message {name}")
    if name not in allowed:
        return Refusal(Kind.NOT_WHITELISTED, f"{name} is not acted on here")
    return None


def check_outgoing(msg: Any) -> Refusal | None:
    """Whether the companion may send ``msg`` (a pymavlink message): type and command."""
    r = check_message_type(msg.get_type(), COMPANION_TX)
    if r is not None:
        return r
    if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT") \
            and int(msg.command) not in COMPANION_COMMANDS:
        return Refusal(Kind.NOT_WHITELISTED, f"command {int(msg.command)} is not one the "
                       "companion sends")
    return None


# --- value checks ------------------------------------------------------------------------

def _non_finite(names: Sequence[str], values: Iterable[float | None]) -> Refusal | None:
    for n, v in zip(names, values, strict=True):
        if v is not None and not math.isfinite(v):
            return Refusal(Kind.NON_FINITE, f"{n} = {v}")
    return None


def check_target(env: Envelope, pos_ned_m: OptVec3 = (None, None, None),
                 vel_ned_m_s: OptVec3 = (None, None, None),
                 acc_ned_m_s2: OptVec3 = (None, None, None), yaw_rad: float | None = None,
                 yaw_rate_rad_s: float | None = None,
                 rover_ned_m: Sequence[float] | None = None) -> Refusal | None:
    """Check a resolved position target in local NED (None = field not used).

    ``rover_ned_m``: the rover's current position (north, east[, down]) in the same frame, for
    the tether bound; None skips it (rover position unknown). A partly used position (PX4
    per-axis masks) is fenced on the axes it uses. Returns the first refusal, or None.
    """
    r = _non_finite(("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate"),
                    (*pos_ned_m, *vel_ned_m_s, *acc_ned_m_s2, yaw_rad, yaw_rate_rad_s))
    if r is not None:
        return r
    n, e, d = pos_ned_m
    if n is not None or e is not None:
        hn, he = n or 0.0, e or 0.0
        rad = math.hypot(hn, he)
        if rad > env.geofence_radius_m:
            return Refusal(Kind.GEOFENCE, f"position {rad:.1f} m from the origin, beyond the "
                           f"{env.geofence_radius_m:g} m fence")
        box = env.geofence_box_ned_m
        if box is not None and ((n is not None and not box[0] <= n <= box[1])
                                or (e is not None and not box[2] <= e <= box[3])):
            return Refusal(Kind.GEOFENCE, f"position ({hn:.1f}, {he:.1f}) m NE outside the "
                           f"box {box}")
    if d is not None and not env.min_alt_m <= -d <= env.max_alt_m:
        return Refusal(Kind.GEOFENCE, f"altitude {-d:.1f} m outside [{env.min_alt_m:g}, "
                       f"{env.max_alt_m:g}] m")
    vn, ve, vd = vel_ned_m_s
    if vn is not None or ve is not None:
        vh = math.hypot(vn or 0.0, ve or 0.0)
        if vh > env.max_horizontal_speed_m_s:
            return Refusal(Kind.SPEED, f"horizontal speed {vh:.2f} m/s beyond "
                           f"{env.max_horizontal_speed_m_s:g} m/s")
    if vd is not None and (-vd > env.max_up_speed_m_s or vd > env.max_down_speed_m_s):
        return Refusal(Kind.SPEED, f"vertical speed {-vd:.2f} m/s (up) outside "
                       f"[-{env.max_down_speed_m_s:g}, {env.max_up_speed_m_s:g}] m/s")
    if any(a is not None for a in acc_ned_m_s2):
        a = math.sqrt(sum((c or 0.0) ** 2 for c in acc_ned_m_s2))
        if a > env.max_accel_m_s2:
            return Refusal(Kind.ACCEL, f"acceleration {a:.2f} m/s² beyond "
                           f"{env.max_accel_m_s2:g} m/s²")
    if yaw_rate_rad_s is not None and abs(yaw_rate_rad_s) > env.max_yaw_rate_rad_s:
        return Refusal(Kind.YAW_RATE, f"yaw rate {yaw_rate_rad_s:.2f} rad/s beyond "
                       f"{env.max_yaw_rate_rad_s:.2f} rad/s")
    if rover_ned_m is not None and (n is not None or e is not None or d is not None):
        rv = [float(c) for c in rover_ned_m]
        if len(rv) == 2:
            rv.append(0.0)
        if all(math.isfinite(c) for c in rv):
            dist = math.sqrt(sum(((p if p is not None else q) - q) ** 2
                                 for p, q in zip(pos_ned_m, rv, strict=True)))
            if dist > env.max_tether_m:
                return Refusal(Kind.TETHER, f"setpoint {dist:.2f} m from the rover, beyond "
                               f"the {env.max_tether_m:g} m tether bound")
    return None


def check_setpoint(env: Envelope, *, type_mask: int, frame: int, pos_ned_m: Sequence[float],
                   vel_ned_m_s: Sequence[float], acc_ned_m_s2: Sequence[float],
                   yaw_rad: float, yaw_rate_rad_s: float,
                   rover_ned_m: Sequence[float] | None = None) -> Refusal | None:
    """Check a SET_POSITION_TARGET_LOCAL_NED as it would go on the wire.

    A field whose ignore bit is set in ``type_mask`` is not checked (anything may sit there);
    every used field must be finite and inside ``env``. "Used" is per axis (PX4's reading,
    the superset of ArduCopter's per-group reading), so nothing either autopilot would fly
    escapes the check. Refused as ``bad_mask``: a mask that uses no position, velocity or
    acceleration, FORCE_SET, bits above the 12 standard ones, or a frame other than
    :data:`LOCAL_FRAMES` (whose positions this function cannot place).
    """
    if not 0 <= type_mask <= 0xFFFF:
        return Refusal(Kind.BAD_MASK, f"type_mask {type_mask} does not fit uint16")
    if type_mask & ~0x0FFF:
        return Refusal(Kind.BAD_MASK, f"type_mask {type_mask}: non-standard bits "
                       f"0x{type_mask & ~0x0FFF:04x}")
    if frame not in LOCAL_FRAMES:
        return Refusal(Kind.BAD_MASK, f"coordinate frame {frame} is not LOCAL_NED")
    used = UsedFields.from_type_mask(type_mask)
    if used.force:
        return Refusal(Kind.BAD_MASK, "FORCE_SET (force setpoints) is not supported")
    if not (used.uses_position or used.uses_velocity or used.uses_acceleration):
        return Refusal(Kind.BAD_MASK, f"type_mask {type_mask} leaves no position, velocity "
                       "or acceleration")

    def pick(v: Sequence[float], axes: tuple[bool, bool, bool]) -> OptVec3:
        return (float(v[0]) if axes[0] else None, float(v[1]) if axes[1] else None,
                float(v[2]) if axes[2] else None)

    return check_target(env, pick(pos_ned_m, used.position), pick(vel_ned_m_s, used.velocity),
                        pick(acc_ned_m_s2, used.acceleration),
                        float(yaw_rad) if used.yaw else None,
                        float(yaw_rate_rad_s) if used.yaw_rate else None, rover_ned_m)


def check_setpoint_msg(env: Envelope, msg: Any,
                       rover_ned_m: Sequence[float] | None = None) -> Refusal | None:
    """:func:`check_setpoint` on a decoded pymavlink SET_POSITION_TARGET_LOCAL_NED."""
    return check_setpoint(env, type_mask=int(msg.type_mask), frame=int(msg.coordinate_frame),
                          pos_ned_m=(msg.x, msg.y, msg.z), vel_ned_m_s=(msg.vx, msg.vy, msg.vz),
                          acc_ned_m_s2=(msg.afx, msg.afy, msg.afz), yaw_rad=msg.yaw,
                          yaw_rate_rad_s=msg.yaw_rate, rover_ned_m=rover_ned_m)


def check_twist(env: Envelope, linear_flu_m_s: Sequence[float],
                angular_flu_rad_s: Sequence[float], *, planar: bool = True) -> Refusal | None:
    """Check a cmd_vel (geometry_msgs/Twist, FLU) for a diff-drive rover: all six components
    finite, |linear.x| and |angular.z| within the rover's limits and, with ``planar`` (the
    companion's output), the other four zero (within ``rover_planar_tolerance``). The SITL
    rover passes ``planar=False``: it ignores them, as ros2_control's diff_drive_controller
    does."""
    r = _non_finite(("linear.x", "linear.y", "linear.z", "angular.x", "angular.y",
                     "angular.z"), (*linear_flu_m_s, *angular_flu_rad_s))
    if r is not None:
        return r
    vx, vy, vz = (float(c) for c in linear_flu_m_s)
    wx, wy, wz = (float(c) for c in angular_flu_rad_s)
    tol = env.rover_planar_tolerance if planar else math.inf
    for name, c in (("linear.y", vy), ("linear.z", vz), ("angular.x", wx), ("angular.y", wy)):
        if abs(c) > tol:
            return Refusal(Kind.BAD_MASK, f"{name} = {c:g}: a diff-drive robot moves only "
                           "along linear.x and angular.z")
    if abs(vx) > env.rover_max_linear_m_s:
        return Refusal(Kind.SPEED, f"linear.x {vx:.2f} m/s beyond "
                       f"{env.rover_max_linear_m_s:g} m/s")
    if abs(wz) > env.rover_max_angular_rad_s:
        return Refusal(Kind.YAW_RATE, f"angular.z {wz:.2f} rad/s beyond "
                       f"{env.rover_max_angular_rad_s:g} rad/s")
    return None


# --- counting and the log limiter --------------------------------------------------------

@dataclasses.dataclass
class GateCounters:
    """Refusals per kind, and a log limiter: :meth:`refuse` returns how many refusals of that
    kind to report when a log line is due (the first one, then at most one per
    ``log_period_s`` of the caller's clock), else None."""

    log_period_s: float = 1.0
    counts: Counter[str] = dataclasses.field(default_factory=Counter)
    _last_log: dict[str, float] = dataclasses.field(default_factory=dict)
    _unlogged: Counter[str] = dataclasses.field(default_factory=Counter)

    def refuse(self, refusal: Refusal | Kind, now: float, n: int = 1) -> int | None:
        """Count ``n`` refusals of a kind at ``now`` [s]; the number to log now, or None."""
        kind = refusal.kind.value if isinstance(refusal, Refusal) else refusal.value
        self.counts[kind] += n
        self._unlogged[kind] += n
        last = self._last_log.get(kind)
        if last is not None and now - last < self.log_period_s - 1e-9:
            return None
        self._last_log[kind] = now
        return self._unlogged.pop(kind)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def summary(self) -> str:
        """``kind:n,kind:n`` sorted by kind, or ``0``."""
        if not self.total:
            return "0"
        return ",".join(f"{k}:{v}" for k, v in sorted(self.counts.items()) if v)


def envelope_from_overrides(overrides: Iterable[tuple[str, Any]],
                            base: Envelope | None = None) -> Envelope:
    """``base`` (default :class:`Envelope`) with ``gate.FIELD`` overrides applied; keys of
    other sections are skipped. Raises ValueError naming an unknown field or a bad value."""
    fields = {f.name for f in dataclasses.fields(Envelope)}
    changes: dict[str, Any] = {}
    for key, value in overrides:
        head, _, name = key.partition(".")
        if head != GATE_SECTION:
            continue
        if name not in fields:
            raise ValueError(f"unknown gate parameter {key!r} (known: {sorted(fields)})")
        if name != "geofence_box_ned_m" and (isinstance(value, bool)
                                             or not isinstance(value, int | float)):
            raise ValueError(f"{key} expects a number, got {value!r}")
        changes[name] = value
    return dataclasses.replace(base or Envelope(), **changes)


GATE_SECTION = "gate"
"""The parameter section (``[gate]`` table, ``gate.FIELD=VALUE``) of the envelope."""

__all__ = ["COMPANION_COMMANDS", "COMPANION_TX", "GATE_SECTION", "LOCAL_FRAMES", "SITL_RX",
           "Envelope", "GateCounters", "Kind", "Refusal", "check_message_type",
           "check_outgoing", "check_setpoint", "check_setpoint_msg", "check_target",
           "check_twist", "envelope_from_overrides"]
