"""The emulated autopilot's flight modes, arming and failsafes, per personality (PX4 / ArduCopter).

Sans-I/O: no sockets, no clock. Every call takes ``now`` [s, simulated time since boot] and a
:class:`VehicleView` (what the estimator knows); :meth:`FlightModes.tick` returns the position
setpoint the world's LQR-I loop tracks (ENU, :mod:`sitl.autopilot` row layout) and whether the
rotors turn. The MAVLink side (:mod:`sitl.mavlink_autopilot`) turns wire messages into the
requests below and the answers into COMMAND_ACK / STATUSTEXT / HEARTBEAT.

Theory of operation
-------------------
A flight *mode* is the autopilot's own name (``"OFFBOARD"``, ``"AUTO.LOITER"``, ``"GUIDED"`` ...);
it selects a *behaviour* (hold, takeoff, land, return, external setpoints). Independently the
vehicle has a *phase* (on ground, taking off, airborne, landing, falling), which is physics:
the rotors are stopped exactly when the phase is ON_GROUND (or the vehicle is disarmed).

Mode changes are the table :data:`TRANSITIONS`: ``(personality, mode, event) -> next mode``.
A pair not in the table is refused (the command's ACK says so, with a STATUSTEXT reason).
Guards that depend on the moment (offboard needs a fresh setpoint stream, takeoff needs to be
armed and landed, ...) are checked in :meth:`FlightModes.request` before the table is read.

Timed rules run in :meth:`FlightModes.tick`, once per control tick:

- PX4 OFFBOARD is left once no setpoint arrived for ``COM_OF_LOSS_T`` (the check is
  ``now >= last + COM_OF_LOSS_T`` as in PX4's ``offboardCheck.cpp``, evaluated each tick, so the
  switch happens at most one tick after the deadline); the action is ``COM_OBL_RC_ACT``, and
  its RC-based choices (0 Position, 1 Altitude, 2 Stabilized) fall through to ``NAV_RCL_ACT``
  because the SITL has no RC (reference §0.6).
- ArduCopter GUIDED drops a velocity/acceleration target after ``GUID_TIMEOUT`` (holds where
  the carrot is); position targets are held for ever (reference §3.3).
- Auto-disarm: ``COM_DISARM_PRFLT`` / ``DISARM_DELAY`` after arming without a takeoff;
  ``COM_DISARM_LAND`` after touchdown (PX4); ArduCopter LAND disarms on touchdown.
- Takeoff climbs with a ramped setpoint to the commanded altitude; land descends at the land
  speed and detects touchdown at the ground plane.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from types import MappingProxyType
from typing import Literal

import numpy as np

from companion.core.model import F64

Personality = Literal["px4", "ardupilot"]


class Phase(enum.IntEnum):
    """Physical phase; values are MAV_LANDED_STATE (EXTENDED_SYS_STATE.landed_state)."""

    ON_GROUND = 1
    AIRBORNE = 2
    TAKEOFF = 3
    LANDING = 4
    FALLING = 5   # rotors stopped in the air (terminate / forced disarm); reported as IN_AIR


class Behaviour(enum.Enum):
    HOLD = "hold"
    TAKEOFF = "takeoff"
    LAND = "land"
    RETURN = "return"
    EXTERNAL = "external"   # OFFBOARD / GUIDED: SET_POSITION_TARGET_* drives the setpoint


class Result(enum.Enum):
    """What a request came to; the MAVLink side maps it to MAV_RESULT per personality."""

    ACCEPTED = "accepted"
    REFUSED = "refused"          # not now: PX4 TEMPORARILY_REJECTED, ArduPilot FAILED
    DENIED = "denied"            # malformed / not a mode we have: MAV_RESULT_DENIED
    UNSUPPORTED = "unsupported"  # MAV_RESULT_UNSUPPORTED


@dataclasses.dataclass(frozen=True)
class Outcome:
    result: Result
    reason: str = ""


# --- the tables -------------------------------------------------------------------------

MODE_BEHAVIOUR: Mapping[Personality, Mapping[str, Behaviour]] = MappingProxyType({
    "px4": MappingProxyType({
        "AUTO.LOITER": Behaviour.HOLD,
        "AUTO.TAKEOFF": Behaviour.TAKEOFF,
        "AUTO.LAND": Behaviour.LAND,
        "AUTO.RTL": Behaviour.RETURN,
        "OFFBOARD": Behaviour.EXTERNAL,
    }),
    "ardupilot": MappingProxyType({
        # No RC in the SITL: the pilot's sticks are centred, so the manual modes hold.
        "STABILIZE": Behaviour.HOLD,
        "ALT_HOLD": Behaviour.HOLD,
        "LOITER": Behaviour.HOLD,
        "POSHOLD": Behaviour.HOLD,
        "BRAKE": Behaviour.HOLD,
        "GUIDED": Behaviour.EXTERNAL,
        "LAND": Behaviour.LAND,
        "RTL": Behaviour.RETURN,
    }),
})
"""Modes each personality flies, and what they do."""

BOOT_MODE: Mapping[Personality, str] = MappingProxyType({"px4": "AUTO.LOITER",
                                                         "ardupilot": "STABILIZE"})

#: Modes in which arming is refused (PX4: "mode not suitable"; ArduCopter: "Mode not armable",
#: reference §3.4).
NOT_ARMABLE: Mapping[Personality, frozenset[str]] = MappingProxyType({
    "px4": frozenset({"AUTO.LAND", "AUTO.RTL"}),
    "ardupilot": frozenset({"LAND", "RTL", "AUTO"}),
})

#: ArduCopter modes that accept NAV_TAKEOFF (``takeoff.cpp``, reference §3.4).
ARDUPILOT_USER_TAKEOFF = frozenset({"GUIDED", "LOITER", "POSHOLD", "ALT_HOLD"})

#: Modes a personality knows but the SITL cannot fly, with the refusal reason.
KNOWN_UNFLYABLE: Mapping[Personality, Mapping[str, str]] = MappingProxyType({
    "px4": MappingProxyType({
        **{m: "no manual control input (the SITL has no RC)"
           for m in ("MANUAL", "ALTCTL", "POSCTL", "ACRO", "STABILIZED", "RATTITUDE",
                     "ALTITUDE_CRUISE")},
        "AUTO.MISSION": "no mission uploaded",
    }),
    "ardupilot": MappingProxyType({"AUTO": "no mission uploaded"}),
})

Event = tuple[str, ...]
"""("arm",), ("disarm",), ("takeoff",), ("land",), ("rtl",), ("mode", NAME),
("takeoff_done",), ("home_reached",), ("offboard_loss",)."""


def _build_transitions() -> Mapping[tuple[Personality, str, Event], str]:
    t: dict[tuple[Personality, str, Event], str] = {}
    for pers, modes in MODE_BEHAVIOUR.items():
        names = list(modes)
        takeoff = "AUTO.TAKEOFF" if pers == "px4" else None
        land = "AUTO.LAND" if pers == "px4" else "LAND"
        rtl = "AUTO.RTL" if pers == "px4" else "RTL"
        for mode in names:
            for target in names:
                t[(pers, mode, ("mode", target))] = target
            t[(pers, mode, ("land",))] = land
            t[(pers, mode, ("rtl",))] = rtl
            # ArduCopter's NAV_TAKEOFF keeps the mode (GUIDED climbs); PX4 switches.
            t[(pers, mode, ("takeoff",))] = takeoff if takeoff is not None else mode
        if pers == "px4":
            t[(pers, "AUTO.TAKEOFF", ("takeoff_done",))] = "AUTO.LOITER"
            # COM_OBL_RC_ACT is resolved to a mode by OFFBOARD_LOSS_MODE below.
            for target in ("AUTO.LOITER", "AUTO.RTL", "AUTO.LAND"):
                t[(pers, "OFFBOARD", ("offboard_loss", target))] = target
    return MappingProxyType(t)


TRANSITIONS = _build_transitions()
"""``(personality, mode, event) -> next mode``; a pair not here is refused."""

#: COM_OBL_RC_ACT -> what to do (reference §2.3). "rc" = the RC-based modes, which fall
#: through to NAV_RCL_ACT because the SITL has no RC.
COM_OBL_RC_ACT: Mapping[int, str] = MappingProxyType({
    0: "rc", 1: "rc", 2: "rc", 3: "AUTO.RTL", 4: "AUTO.LAND", 5: "AUTO.LOITER",
    6: "terminate", 7: "disarm"})
#: NAV_RCL_ACT -> what to do (0 "disabled" still has to leave offboard: hold).
NAV_RCL_ACT: Mapping[int, str] = MappingProxyType({
    0: "AUTO.LOITER", 1: "AUTO.LOITER", 2: "AUTO.RTL", 3: "AUTO.LAND", 5: "terminate",
    6: "disarm"})


# --- inputs -----------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class VehicleView:
    """What the autopilot's estimator knows, world frame ENU."""

    pos_m: F64
    """(3,) [m] ENU; z = 0 is the ground."""
    vel_m_s: F64
    """(3,) [m/s] ENU."""
    yaw_rad: float
    """ENU yaw [rad]."""


OptAxes = tuple[float | None, float | None, float | None]


@dataclasses.dataclass(frozen=True)
class ExternalTarget:
    """A validated SET_POSITION_TARGET_*, already in ENU (None = axis not used)."""

    pos_m: OptAxes
    vel_m_s: OptAxes
    acc_m_s2: OptAxes
    yaw_rad: float | None
    yaw_rate_rad_s: float | None

    @property
    def has_position(self) -> bool:
        return any(v is not None for v in self.pos_m)

    @property
    def is_position_only(self) -> bool:
        """Only position (and yaw) axes: ArduCopter never times these out."""
        return (self.has_position and all(v is None for v in self.vel_m_s)
                and all(v is None for v in self.acc_m_s2) and self.yaw_rate_rad_s is None)


@dataclasses.dataclass(frozen=True)
class TickResult:
    setpoint: F64
    """(7,) ENU [x y z vx vy vz yaw] for :attr:`sitl.host.WorldHost.setpoint`."""
    motors_on: bool
    notices: tuple[tuple[int, str], ...]
    """(MAV_SEVERITY, text) to publish as STATUSTEXT."""


SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 4, 5, 6
TOUCHDOWN_ALT_M = 0.05
LAND_TARGET_BELOW_GROUND_M = 0.3
"""The land ramp aims this far below z = 0 so that touchdown is reached, not approached."""


class FlightModes:
    """The flight-mode state machine of one personality; see the module docstring.

    ``params`` is a live mapping (the PARAM protocol edits it) with at least the parameters of
    :data:`sitl.mavlink_autopilot.PARAMS` for this personality.
    """

    def __init__(self, personality: Personality, params: Mapping[str, float],
                 home_m: F64 | None = None) -> None:
        if personality not in MODE_BEHAVIOUR:
            raise ValueError(f"unknown personality {personality!r}")
        self.personality: Personality = personality
        self.params = params
        self.mode = BOOT_MODE[personality]
        self.armed = False
        self.phase = Phase.ON_GROUND
        self.home_m = np.zeros(3) if home_m is None else np.asarray(home_m, float).copy()
        self.setpoint = np.zeros(7)
        self._sp_initialised = False
        self.last_setpoint_s: float | None = None
        """When the last valid external setpoint arrived (proof of life)."""
        self.target: ExternalTarget | None = None
        self.target_s: float | None = None
        self._armed_s = 0.0
        self._touchdown_s: float | None = None
        self._takeoff_alt_m = 0.0
        self._rtl_landing = False
        self._notices: list[tuple[int, str]] = []
        self.failsafe = False
        """A failsafe acted since the last user mode change (system_status CRITICAL)."""

    # -- parameters, in the personality's own names -------------------------------------

    def _p(self, name: str) -> float:
        return float(self.params[name])

    @property
    def _px4(self) -> bool:
        return self.personality == "px4"

    @property
    def behaviour(self) -> Behaviour:
        return MODE_BEHAVIOUR[self.personality][self.mode]

    @property
    def in_air(self) -> bool:
        return self.phase is not Phase.ON_GROUND

    def stream_fresh(self, now: float) -> bool:
        """PX4's offboard "signal present": a setpoint newer than COM_OF_LOSS_T."""
        return (self.last_setpoint_s is not None
                and now < self.last_setpoint_s + self._p("COM_OF_LOSS_T"))

    def armable(self, now: float) -> bool:
        """Pre-arm checks pass in the current mode (SYS_STATUS PREARM bit)."""
        return self._arm_refusal(now) is None

    # -- requests (commands) ------------------------------------------------------------

    def _arm_refusal(self, now: float) -> str | None:
        if self.in_air:
            return "vehicle is not landed"
        if self.mode in NOT_ARMABLE[self.personality]:
            return ("Arming denied: mode not suitable" if self._px4
                    else "Arm: Mode not armable")
        if self._px4 and self.mode == "OFFBOARD" and not self.stream_fresh(now):
            return "Arming denied: no offboard setpoint stream"
        return None

    def request(self, event: Event, now: float, vs: VehicleView, *, force: bool = False,
                altitude_m: float | None = None) -> Outcome:
        """A commanded event: ("arm",), ("disarm",), ("takeoff",), ("land",), ("rtl",),
        ("mode", NAME). ``force`` for arm/disarm (the magic param2), ``altitude_m`` for
        takeoff (above home; None = the personality's default parameter)."""
        self._ensure_setpoint(vs)
        kind = event[0]
        if kind == "arm":
            if self.armed:
                return Outcome(Result.ACCEPTED)
            reason = None if force else self._arm_refusal(now)
            if reason is not None:
                return Outcome(Result.REFUSED, reason if self._px4 or reason.startswith("Arm")
                               else f"PreArm: {reason}")
            self.armed, self._armed_s, self._touchdown_s = True, now, None
            self._hold_on_ground(vs)
            if not self._px4:   # ArduCopter's AP_Arming text, as the real log has it
                self._notice(SEV_INFO, "Arming motors")
            return Outcome(Result.ACCEPTED)
        if kind == "disarm":
            if not self.armed:
                return Outcome(Result.ACCEPTED)
            if self.in_air and not force:
                return Outcome(Result.REFUSED, "Disarming denied: not landed" if self._px4
                               else "Disarm: vehicle is flying")
            self._disarm(vs)
            return Outcome(Result.ACCEPTED)
        if kind == "mode":
            target = event[1]
            if target not in MODE_BEHAVIOUR[self.personality]:
                why = KNOWN_UNFLYABLE[self.personality].get(target)
                if why is None:
                    return Outcome(Result.DENIED, f"unsupported mode {target}")
                return Outcome(Result.REFUSED, f"Mode change to {target} failed: {why}")
            if target == self.mode:
                return Outcome(Result.ACCEPTED)
            if target == "OFFBOARD" and not self.stream_fresh(now):
                return Outcome(Result.REFUSED, "Switching to Offboard is currently not "
                               "possible: no setpoint stream")
            if self._px4 and target == "AUTO.TAKEOFF":
                return self.request(("takeoff",), now, vs)
            if self.personality == "ardupilot" and target == "LAND" and not self.in_air:
                pass  # allowed; it just stays down
        elif kind == "takeoff":
            if not self.armed:
                return Outcome(Result.REFUSED, "Takeoff denied: disarmed")
            if self.in_air:
                return Outcome(Result.REFUSED, "Takeoff denied: already flying")
            if not self._px4 and self.mode not in ARDUPILOT_USER_TAKEOFF:
                return Outcome(Result.REFUSED, f"Takeoff: mode {self.mode} does not support "
                               "user takeoff")
            alt = self._p("MIS_TAKEOFF_ALT") if altitude_m is None and self._px4 else altitude_m
            if alt is None or not math.isfinite(alt):
                return Outcome(Result.REFUSED, "Takeoff: no valid altitude")
            if alt <= vs.pos_m[2] + 0.1:
                return Outcome(Result.REFUSED, f"Takeoff: target altitude {alt:.1f} m is not "
                               "above the vehicle")
            if alt > self._p("SIM_ENV_ALT_M"):
                return Outcome(Result.REFUSED, f"Takeoff: altitude {alt:.1f} m beyond the "
                               "envelope")
        elif kind in ("land", "rtl"):
            pass
        else:
            return Outcome(Result.UNSUPPORTED, f"unknown request {event}")
        nxt = TRANSITIONS.get((self.personality, self.mode, event))
        if nxt is None:
            return Outcome(Result.REFUSED, f"{self.mode}: {kind} not possible")
        self._enter(nxt, vs)
        if kind == "takeoff":
            self._start_takeoff(vs, float(alt))  # type: ignore[arg-type]
        self.failsafe = False
        return Outcome(Result.ACCEPTED)

    # -- external setpoints -------------------------------------------------------------

    def external_setpoint(self, target: ExternalTarget, now: float, vs: VehicleView) -> str:
        """A validated setpoint arrived. Returns "applied", "stored" (PX4 proof of life
        outside OFFBOARD) or "ignored" (ArduCopter outside GUIDED or landed: silently
        dropped, as the real one does)."""
        self._ensure_setpoint(vs)
        if self._px4:
            self.last_setpoint_s = now
            self.target, self.target_s = target, now
            if self.mode != "OFFBOARD":
                return "stored"
            return "applied"
        if self.mode != "GUIDED" or not self.armed or self.phase is Phase.ON_GROUND:
            return "ignored"
        if self.phase is Phase.TAKEOFF:
            self.phase = Phase.AIRBORNE   # a new target ends the takeoff climb
        self.last_setpoint_s = now
        self.target, self.target_s = target, now
        return "applied"

    # -- the tick -----------------------------------------------------------------------

    def tick(self, now: float, dt: float, vs: VehicleView) -> TickResult:
        """Advance the timed rules by one control tick of ``dt`` [s] ending at ``now``."""
        self._ensure_setpoint(vs)
        self._timeouts(now, vs)
        b = self.behaviour
        if not self.armed:
            if self.phase is Phase.FALLING and vs.pos_m[2] <= TOUCHDOWN_ALT_M:
                self.phase = Phase.ON_GROUND
            if self.phase is Phase.ON_GROUND:
                self._hold_on_ground(vs)
        elif self.phase is Phase.ON_GROUND:
            self._hold_on_ground(vs)
            if b is Behaviour.EXTERNAL and self._px4 and self.target is not None:
                self._follow_external(dt, vs)
                if self.setpoint[2] > 0.3:   # offboard takeoff: the setpoint is above ground
                    self.phase = Phase.AIRBORNE
                else:
                    self._hold_on_ground(vs)
        elif b is Behaviour.TAKEOFF or self.phase is Phase.TAKEOFF:
            self._climb(dt, vs)
        elif b is Behaviour.LAND:
            self._descend(now, dt, vs)
        elif b is Behaviour.RETURN:
            self._return(now, dt, vs)
        elif b is Behaviour.EXTERNAL:
            self._follow_external(dt, vs)
        else:
            self.setpoint[3:6] = 0.0
            self.phase = Phase.AIRBORNE
        notices = tuple(self._notices)
        self._notices.clear()
        motors = self.armed and self.phase is not Phase.ON_GROUND
        return TickResult(self.setpoint.copy(), motors, notices)

    # -- internals ----------------------------------------------------------------------

    def _notice(self, severity: int, text: str) -> None:
        self._notices.append((severity, text))

    def _ensure_setpoint(self, vs: VehicleView) -> None:
        if not self._sp_initialised:
            self._hold_at(vs)
            self._sp_initialised = True

    def _hold_at(self, vs: VehicleView) -> None:
        self.setpoint[0:3] = vs.pos_m
        self.setpoint[3:6] = 0.0
        self.setpoint[6] = vs.yaw_rad

    def _hold_on_ground(self, vs: VehicleView) -> None:
        self._hold_at(vs)
        self.setpoint[2] = min(0.0, float(vs.pos_m[2]))

    def _enter(self, mode: str, vs: VehicleView) -> None:
        prev = self.mode
        self.mode = mode
        if mode == prev:
            return
        self._rtl_landing = False
        b = self.behaviour
        if self.in_air and b is not Behaviour.EXTERNAL:
            # A fresh hold/land/return starts from where the carrot is now, at rest.
            self.setpoint[3:6] = 0.0
        if b is Behaviour.EXTERNAL and not self._px4:
            self.target = None   # ArduCopter GUIDED starts by holding
        if b is Behaviour.LAND and self.in_air:
            self.phase = Phase.LANDING
        elif self.in_air and self.phase is Phase.LANDING:
            self.phase = Phase.AIRBORNE

    def _disarm(self, vs: VehicleView) -> None:
        self.armed = False
        if self.in_air:
            self.phase = Phase.FALLING
        self._touchdown_s = None

    def _start_takeoff(self, vs: VehicleView, alt_m: float) -> None:
        self._takeoff_alt_m = alt_m
        self.phase = Phase.TAKEOFF
        self._hold_on_ground(vs)

    def _climb(self, dt: float, vs: VehicleView) -> None:
        rate = (self._p("MPC_TKO_SPEED") if self._px4 else self._p("WPNAV_SPEED_UP") / 100.0)
        z = self.setpoint[2]
        if z < self._takeoff_alt_m:
            z = min(self._takeoff_alt_m, z + rate * dt)
            self.setpoint[5] = rate if z < self._takeoff_alt_m else 0.0
        else:
            self.setpoint[5] = 0.0
        self.setpoint[2] = z
        self.setpoint[3:5] = 0.0
        if abs(vs.pos_m[2] - self._takeoff_alt_m) < 0.1 and z >= self._takeoff_alt_m:
            self.phase = Phase.AIRBORNE
            nxt = TRANSITIONS.get((self.personality, self.mode, ("takeoff_done",)))
            if nxt is not None:
                self._enter(nxt, vs)

    def _land_speed(self) -> float:
        return self._p("MPC_LAND_SPEED") if self._px4 else self._p("LAND_SPEED") / 100.0

    def _descend(self, now: float, dt: float, vs: VehicleView) -> None:
        self.phase = Phase.LANDING
        v = self._land_speed()
        self.setpoint[2] = max(-LAND_TARGET_BELOW_GROUND_M, self.setpoint[2] - v * dt)
        self.setpoint[3:5] = 0.0
        self.setpoint[5] = -v if self.setpoint[2] > -LAND_TARGET_BELOW_GROUND_M else 0.0
        if vs.pos_m[2] <= TOUCHDOWN_ALT_M:
            self.phase = Phase.ON_GROUND
            self._touchdown_s = now
            self._hold_on_ground(vs)
            self._notice(SEV_INFO, "Landing detected")
            if not self._px4:
                self._disarm(vs)
                self._notice(SEV_INFO, "Disarming motors (landed)")

    def _return(self, now: float, dt: float, vs: VehicleView) -> None:
        if self._rtl_landing:
            self._descend(now, dt, vs)
            return
        rtl_alt = (self._p("RTL_RETURN_ALT") if self._px4 else self._p("RTL_ALT") / 100.0)
        goal = np.array([self.home_m[0], self.home_m[1], max(float(vs.pos_m[2]), rtl_alt)])
        sp = self.setpoint
        dz = goal[2] - sp[2]
        vz = self._p("MPC_TKO_SPEED") if self._px4 else self._p("WPNAV_SPEED_UP") / 100.0
        sp[2] += float(np.clip(dz, -vz * dt, vz * dt))
        d = goal[:2] - sp[:2]
        dist = float(np.hypot(*d))
        vxy = 3.0
        if abs(dz) < 0.2:   # climb first, then fly home
            step = min(dist, vxy * dt)
            if dist > 1e-9:
                sp[:2] += d / dist * step
            sp[3:5] = d / dist * vxy if dist > vxy * dt else 0.0
        else:
            sp[3:5] = 0.0
        sp[5] = 0.0
        if dist < 0.3 and abs(dz) < 0.2 and np.hypot(*(vs.pos_m[:2] - goal[:2])) < 0.5:
            self._rtl_landing = True

    def _follow_external(self, dt: float, vs: VehicleView) -> None:
        t = self.target
        sp = self.setpoint
        if t is None:
            sp[3:6] = 0.0
            return
        for i in range(3):
            p, v, a = t.pos_m[i], t.vel_m_s[i], t.acc_m_s2[i]
            if p is not None:
                sp[i] = p
                sp[3 + i] = v if v is not None else 0.0
            elif v is not None:
                sp[i] += v * dt
                sp[3 + i] = v
            elif a is not None:
                sp[3 + i] += a * dt
                sp[i] += sp[3 + i] * dt
            else:
                sp[3 + i] = 0.0
        if not self._p("SIM_YAW_CTRL"):
            return   # heading held: see SIM_YAW_CTRL in sitl.mavlink_autopilot
        if t.yaw_rad is not None:
            sp[6] = t.yaw_rad
        elif t.yaw_rate_rad_s is not None:
            sp[6] = math.remainder(sp[6] + t.yaw_rate_rad_s * dt, 2 * math.pi)

    def _timeouts(self, now: float, vs: VehicleView) -> None:
        if self._px4 and self.mode == "OFFBOARD" and not self.stream_fresh(now):
            self._offboard_lost(now, vs)
        if (not self._px4 and self.mode == "GUIDED" and self.target is not None
                and not self.target.is_position_only and self.target_s is not None
                and now >= self.target_s + self._p("GUID_TIMEOUT")):
            # Velocity/acceleration target too old: stop where the carrot is.
            self.target = None
            self.setpoint[3:6] = 0.0
            self._notice(SEV_WARNING, "Guided: velocity target timed out, stopping")
        if self.armed and self.phase is Phase.ON_GROUND:
            if self._touchdown_s is not None and self._px4:
                delay = self._p("COM_DISARM_LAND")
                if delay >= 0 and now >= self._touchdown_s + delay:
                    self._disarm(vs)
                    self._notice(SEV_INFO, "Disarmed by auto disarm on land")
            else:
                delay = (self._p("COM_DISARM_PRFLT") if self._px4
                         else self._p("DISARM_DELAY"))
                if delay > 0 and now >= self._armed_s + delay:
                    self._disarm(vs)
                    self._notice(SEV_INFO, "Disarmed by auto preflight disarming"
                                 if self._px4 else "Disarming motors")

    def _offboard_lost(self, now: float, vs: VehicleView) -> None:
        act = COM_OBL_RC_ACT.get(int(self._p("COM_OBL_RC_ACT")), "rc")
        if act == "rc":
            act = NAV_RCL_ACT.get(int(self._p("NAV_RCL_ACT")), "AUTO.LOITER")
        self._notice(SEV_CRITICAL, f"Failsafe activated: no offboard, action {act}")
        self.failsafe = True
        if act in ("terminate", "disarm"):
            self._enter("AUTO.LOITER", vs)
            self._disarm(vs)
            return
        if not self.in_air and act != "AUTO.LOITER":
            act = "AUTO.LOITER"
        self._enter(TRANSITIONS[(self.personality, "OFFBOARD", ("offboard_loss", act))], vs)


__all__ = [
    "BOOT_MODE",
    "MODE_BEHAVIOUR",
    "TRANSITIONS",
    "Behaviour",
    "ExternalTarget",
    "FlightModes",
    "Outcome",
    "Personality",
    "Phase",
    "Result",
    "TickResult",
    "VehicleView",
]
