"""Flight-mode encodings of PX4 and ArduCopter, as tables.

Sources (see /work/shared/reference/mavlink-facts.md): PX4 §2.1 (``px4_custom_mode.h``:
``custom_mode = (main_mode << 16) | (sub_mode << 24)``, the low 16 bits reserved), §2.2
(HEARTBEAT ``base_mode``), §2.4 (DO_SET_MODE); ArduCopter §3.1 (mode numbers, the number
*is* ``custom_mode``), §3.2 (``base_mode``), §3.4 (DO_SET_MODE). Mode names follow the
autopilots' own spelling; PX4 AUTO sub-modes are ``"AUTO.<SUB>"``.

``custom_mode`` is the only authoritative mode field for both autopilots; ``base_mode``
is a bit set that must contain CUSTOM_MODE_ENABLED (MAVSDK will not decode the mode
otherwise, §0.2) and SAFETY_ARMED when armed.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from types import MappingProxyType
from typing import Any, Literal

from protocols.errors import LocalProtocolError, RemoteProtocolError

AutopilotName = Literal["px4", "ardupilot"]

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12
MAV_CMD_DO_SET_MODE = 176


class BaseMode(enum.IntFlag):
    """MAV_MODE_FLAG bits of HEARTBEAT.base_mode (common.xml)."""

    CUSTOM_MODE_ENABLED = 1
    TEST_ENABLED = 2
    AUTO_ENABLED = 4
    GUIDED_ENABLED = 8
    STABILIZE_ENABLED = 16
    HIL_ENABLED = 32
    MANUAL_INPUT_ENABLED = 64
    SAFETY_ARMED = 128


def is_armed(base_mode: int) -> bool:
    """True if SAFETY_ARMED (128) is set."""
    return bool(base_mode & BaseMode.SAFETY_ARMED)


def custom_mode_enabled(base_mode: int) -> bool:
    """True if CUSTOM_MODE_ENABLED (1) is set, i.e. ``custom_mode`` is meaningful."""
    return bool(base_mode & BaseMode.CUSTOM_MODE_ENABLED)


# --- PX4 ------------------------------------------------------------------------------


class Px4MainMode(enum.IntEnum):
    """``px4_custom_mode.h`` main modes (reference §2.1)."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8  # legacy
    SIMPLE = 9  # reserved
    TERMINATION = 10
    ALTITUDE_CRUISE = 11  # newest firmware only


class Px4AutoSubMode(enum.IntEnum):
    """AUTO sub-modes (reference §2.1). 7 is reserved (was RTGS)."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6
    FOLLOW_TARGET = 8
    PRECLAND = 9
    VTOL_TAKEOFF = 10
    EXTERNAL1 = 11
    EXTERNAL2 = 12
    EXTERNAL3 = 13
    EXTERNAL4 = 14
    EXTERNAL5 = 15
    EXTERNAL6 = 16
    EXTERNAL7 = 17
    EXTERNAL8 = 18


def _px4_table() -> dict[str, tuple[int, int]]:
    table: dict[str, tuple[int, int]] = {
        m.name: (int(m), 0) for m in Px4MainMode if m is not Px4MainMode.AUTO
    }
    for sub in Px4AutoSubMode:
        table[f"AUTO.{sub.name}"] = (int(Px4MainMode.AUTO), int(sub))
    return table


#: Mode name -> (main_mode, sub_mode). Non-AUTO modes have sub_mode 0 here; PX4 also uses
#: POSCTL sub-modes (POSCTL_POSCTL, POSCTL_SLOW), which decode as plain "POSCTL".
PX4_MODES: Mapping[str, tuple[int, int]] = MappingProxyType(_px4_table())
_PX4_NAMES: Mapping[tuple[int, int], str] = MappingProxyType({v: k for k, v in PX4_MODES.items()})


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """Pack PX4 main/sub mode into HEARTBEAT.custom_mode: ``(main << 16) | (sub << 24)``."""
    for name, value in (("main_mode", main_mode), ("sub_mode", sub_mode)):
        if not 0 <= value <= 255:
            raise LocalProtocolError(f"PX4 {name} must be 0..255, got {value}")
    return (main_mode << 16) | (sub_mode << 24)


def px4_split_custom_mode(custom_mode: int) -> tuple[int, int]:
    """Unpack (main_mode, sub_mode) from a PX4 custom_mode; the low 16 bits are ignored."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


# --- ArduCopter -----------------------------------------------------------------------

#: ArduCopter mode name -> number (= HEARTBEAT.custom_mode), reference §3.1.
ARDUCOPTER_MODES: Mapping[str, int] = MappingProxyType(
    {
        "STABILIZE": 0,
        "ACRO": 1,
        "ALT_HOLD": 2,
        "AUTO": 3,
        "GUIDED": 4,
        "LOITER": 5,
        "RTL": 6,
        "CIRCLE": 7,
        "LAND": 9,
        "DRIFT": 11,
        "SPORT": 13,
        "FLIP": 14,
        "AUTOTUNE": 15,
        "POSHOLD": 16,
        "BRAKE": 17,
        "THROW": 18,
        "AVOID_ADSB": 19,
        "GUIDED_NOGPS": 20,
        "SMART_RTL": 21,
        "FLOWHOLD": 22,
        "FOLLOW": 23,
        "ZIGZAG": 24,
        "SYSTEMID": 25,
        "AUTOROTATE": 26,
        "AUTO_RTL": 27,
        "TURTLE": 28,
    }
)
_ARDUCOPTER_NAMES: Mapping[int, str] = MappingProxyType({v: k for k, v in ARDUCOPTER_MODES.items()})

#: Modes whose NE position controller is normally active, so ArduCopter adds GUIDED_ENABLED
#: (8) to base_mode (§3.2: "plus GUIDED(8) while the NE position controller is active").
#: The reference gives the rule, not the list; this list is inferred. STABILIZE and
#: ALT_HOLD (81) versus GUIDED, LOITER and AUTO (89 / 217 armed) are confirmed by the real
#: logs in shared/traces/real.
ARDUCOPTER_POSITION_CONTROLLED: frozenset[str] = frozenset(
    {
        "AUTO",
        "GUIDED",
        "LOITER",
        "RTL",
        "CIRCLE",
        "LAND",
        "POSHOLD",
        "BRAKE",
        "SMART_RTL",
        "FOLLOW",
        "ZIGZAG",
        "AUTO_RTL",
        "AVOID_ADSB",
    }
)


# --- per-autopilot encode / decode ----------------------------------------------------


def encode_custom_mode(autopilot: AutopilotName, mode: str) -> int:
    """HEARTBEAT.custom_mode for a mode name (``"OFFBOARD"``, ``"AUTO.LAND"``, ``"GUIDED"``).

    Raises LocalProtocolError for a name the autopilot does not have.
    """
    if autopilot == "px4":
        if mode not in PX4_MODES:
            raise LocalProtocolError(f"PX4 has no mode {mode!r}")
        return px4_custom_mode(*PX4_MODES[mode])
    if autopilot == "ardupilot":
        if mode not in ARDUCOPTER_MODES:
            raise LocalProtocolError(f"ArduCopter has no mode {mode!r}")
        return ARDUCOPTER_MODES[mode]
    raise LocalProtocolError(f"unknown autopilot {autopilot!r}")


def decode_custom_mode(autopilot: AutopilotName, custom_mode: int) -> str | None:
    """Mode name for a HEARTBEAT.custom_mode, or None if the value names no known mode.

    PX4: sub_mode is significant only for AUTO (like pymavlink's ``interpret_px4_mode``).
    """
    if autopilot == "px4":
        main, sub = px4_split_custom_mode(custom_mode)
        if main != Px4MainMode.AUTO:
            sub = 0
        return _PX4_NAMES.get((main, sub))
    if autopilot == "ardupilot":
        return _ARDUCOPTER_NAMES.get(custom_mode)
    return None


#: PX4 per main mode, for a multicopter: (manual input enabled, attitude control enabled),
#: feeding the MANUAL_INPUT(64) and STABILIZE(16) flags of §2.2. The reference gives the
#: flag rules, not this table; it is inferred from PX4's vehicle_control_mode (ACRO
#: controls rates only; OFFBOARD/AUTO take no sticks). MANUAL = 81 when disarmed is
#: confirmed by the 2014 PX4 log.
PX4_CONTROL_FLAGS: Mapping[int, tuple[bool, bool]] = MappingProxyType(
    {
        Px4MainMode.MANUAL: (True, True),
        Px4MainMode.ALTCTL: (True, True),
        Px4MainMode.POSCTL: (True, True),
        Px4MainMode.AUTO: (False, True),
        Px4MainMode.ACRO: (True, False),
        Px4MainMode.OFFBOARD: (False, True),
        Px4MainMode.STABILIZED: (True, True),
        Px4MainMode.RATTITUDE: (True, True),
        Px4MainMode.TERMINATION: (False, False),
        Px4MainMode.ALTITUDE_CRUISE: (True, True),
    }
)


def px4_base_mode(
    custom_mode: int,
    *,
    armed: bool,
    hil: bool = False,
    manual_input: bool | None = None,
    attitude_control: bool | None = None,
) -> int:
    """HEARTBEAT.base_mode as PX4 fills it (§2.2, ``streams/HEARTBEAT.hpp``).

    CUSTOM_MODE_ENABLED always; +SAFETY_ARMED when armed; +HIL_ENABLED in HIL;
    +MANUAL_INPUT_ENABLED / +STABILIZE_ENABLED per :data:`PX4_CONTROL_FLAGS` unless given
    (OFFBOARD with body-rate setpoints has no attitude control, for instance);
    +AUTO|GUIDED|STABILIZE in AUTO modes.
    """
    main, _ = px4_split_custom_mode(custom_mode)
    default_manual, default_att = PX4_CONTROL_FLAGS.get(main, (False, False))
    manual = default_manual if manual_input is None else manual_input
    att = default_att if attitude_control is None else attitude_control
    flags = BaseMode.CUSTOM_MODE_ENABLED
    if armed:
        flags |= BaseMode.SAFETY_ARMED
    if hil:
        flags |= BaseMode.HIL_ENABLED
    if manual:
        flags |= BaseMode.MANUAL_INPUT_ENABLED
    if att:
        flags |= BaseMode.STABILIZE_ENABLED
    if main == Px4MainMode.AUTO:
        flags |= BaseMode.AUTO_ENABLED | BaseMode.STABILIZE_ENABLED | BaseMode.GUIDED_ENABLED
    return int(flags)


def ardupilot_base_mode(
    custom_mode: int, *, armed: bool, position_control: bool | None = None
) -> int:
    """HEARTBEAT.base_mode as ArduCopter fills it (§3.2).

    STABILIZE|MANUAL_INPUT|CUSTOM_MODE_ENABLED (81) always; +GUIDED_ENABLED while the NE
    position controller runs (default: per :data:`ARDUCOPTER_POSITION_CONTROLLED`);
    +SAFETY_ARMED when armed.
    """
    flags = (
        BaseMode.STABILIZE_ENABLED | BaseMode.MANUAL_INPUT_ENABLED | BaseMode.CUSTOM_MODE_ENABLED
    )
    if position_control is None:
        position_control = _ARDUCOPTER_NAMES.get(custom_mode) in ARDUCOPTER_POSITION_CONTROLLED
    if position_control:
        flags |= BaseMode.GUIDED_ENABLED
    if armed:
        flags |= BaseMode.SAFETY_ARMED
    return int(flags)


def heartbeat_base_mode(autopilot: AutopilotName, custom_mode: int, *, armed: bool) -> int:
    """base_mode each autopilot would put beside ``custom_mode`` (defaults of the two
    functions above)."""
    if autopilot == "px4":
        return px4_base_mode(custom_mode, armed=armed)
    if autopilot == "ardupilot":
        return ardupilot_base_mode(custom_mode, armed=armed)
    raise LocalProtocolError(f"unknown autopilot {autopilot!r}")


# --- detection ------------------------------------------------------------------------

#: MAV_TYPE values that are components, not vehicles: a HEARTBEAT with one of these is not
#: an autopilot even if its autopilot field says PX4/ArduPilot (GCS 6, antenna tracker 5,
#: onboard controller 18, gimbal 26, ADSB 27, camera 30, ... gripper 48).
NON_VEHICLE_TYPES: frozenset[int] = frozenset(
    {5, 6, 18, 26, 27, 30, 31, 32, 33, 34, 36, 37, 38, 39, 40, 41, 42, 44, 48}
)

_AUTOPILOTS: Mapping[int, AutopilotName] = MappingProxyType(
    {MAV_AUTOPILOT_PX4: "px4", MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot"}
)


def detect_autopilot(heartbeat: Any) -> AutopilotName | None:
    """ "px4" or "ardupilot" from a HEARTBEAT's ``autopilot`` field (12 / 3), else None.

    None also for non-vehicle ``type`` values (a GCS heartbeat says autopilot 8 anyway, but
    peripherals may copy the flight stack's value) and for anything that is not a
    HEARTBEAT. The component id is not checked: the 2014 PX4 log sends from compid 241,
    which MAVSDK 4 would not treat as an autopilot (it needs compid 1).
    """
    autopilot = getattr(heartbeat, "autopilot", None)
    mav_type = getattr(heartbeat, "type", None)
    if not isinstance(autopilot, int) or not isinstance(mav_type, int):
        return None
    if mav_type in NON_VEHICLE_TYPES:
        return None
    return _AUTOPILOTS.get(autopilot)


# --- MAV_CMD_DO_SET_MODE (176) --------------------------------------------------------

_NAN = math.nan


def do_set_mode_params(
    autopilot: AutopilotName, mode: str, *, armed: bool = False
) -> tuple[float, float, float, float, float, float, float]:
    """COMMAND_LONG param1..7 of DO_SET_MODE for ``mode``.

    PX4 (§2.4, as MAVSDK sends it): param1 = CUSTOM_MODE_ENABLED (| SAFETY_ARMED if armed,
    which is not an arm request), param2 = main_mode, param3 = sub_mode, param4..7 = NaN.
    ArduPilot (§3.4, wiki / MAVProxy): param1 = 1, param2 = mode number, rest 0 (MAVSDK
    sends 0, not NaN, to ArduPilot).
    """
    base = float(BaseMode.CUSTOM_MODE_ENABLED | (BaseMode.SAFETY_ARMED if armed else 0))
    if autopilot == "px4":
        if mode not in PX4_MODES:
            raise LocalProtocolError(f"PX4 has no mode {mode!r}")
        main, sub = PX4_MODES[mode]
        return (base, float(main), float(sub), _NAN, _NAN, _NAN, _NAN)
    if autopilot == "ardupilot":
        number = encode_custom_mode("ardupilot", mode)
        return (base, float(number), 0.0, 0.0, 0.0, 0.0, 0.0)
    raise LocalProtocolError(f"unknown autopilot {autopilot!r}")


def _as_uint(value: float, bits: int, what: str) -> int:
    if not math.isfinite(value) or value != int(value) or not 0 <= value < (1 << bits):
        raise RemoteProtocolError(f"{what} is not a uint{bits}: {value!r}", key="DO_SET_MODE")
    return int(value)


def custom_mode_from_do_set_mode(autopilot: AutopilotName, params: Sequence[float]) -> int:
    """The custom_mode a DO_SET_MODE (param1..7) asks for; RemoteProtocolError if malformed.

    param1 must carry CUSTOM_MODE_ENABLED; other bits (MAVSDK's SAFETY_ARMED) are ignored,
    as PX4 does. PX4: param2 = main, param3 = sub (a NaN param3 counts as 0, which is what
    PX4's float-to-uint8 cast yields). ArduPilot: param2 = mode number. Whether the mode
    exists is a separate question (:func:`decode_custom_mode`).
    """
    if len(params) != 7:
        raise RemoteProtocolError(f"expected 7 params, got {len(params)}", key="DO_SET_MODE")
    base = _as_uint(params[0], 8, "param1 (base_mode)")
    if not base & BaseMode.CUSTOM_MODE_ENABLED:
        raise RemoteProtocolError(f"param1 {base} lacks CUSTOM_MODE_ENABLED", key="DO_SET_MODE")
    if autopilot == "px4":
        main = _as_uint(params[1], 8, "param2 (main_mode)")
        sub = 0 if math.isnan(params[2]) else _as_uint(params[2], 8, "param3 (sub_mode)")
        return px4_custom_mode(main, sub)
    if autopilot == "ardupilot":
        return _as_uint(params[1], 32, "param2 (mode number)")
    raise LocalProtocolError(f"unknown autopilot {autopilot!r}")
