"""The companion's supervisor: connect, take off, hand control to the core, hold when in doubt.

Pure: :meth:`Supervisor.update` takes ``now`` [s] (the caller's monotonic wall clock — link
watchdogs must run on the wall clock even in lockstep, where simulated time stops when a link
dies) and an :class:`Observation` of the links, and returns a :class:`Decision`: what the quad
and the rover should be sent this tick, which one-shot autopilot commands to issue, and the
transition taken, if any. No sockets, no clock, no threads; tests drive it on a manual clock.

Theory of operation (the table below is the whole state machine; a pair not in it is a bug):

- **CONNECTING** — no autopilot yet (no HEARTBEAT from an autopilot, or no fresh telemetry).
  Nothing goes to the quad; the rover is told to stand still.
- **WAIT_POSITION** — the autopilot is known; wait for a valid local position *and* a live
  rover (odometry fresh, liveliness token present). Then ``READY_ON_GROUND`` (landed, and a
  ``--takeoff`` altitude was given) or ``READY_IN_AIR`` (already flying: a pilot took off).
- **TAKEOFF** — the per-autopilot sequence (PX4: arm, NAV_TAKEOFF; ArduPilot: GUIDED, arm,
  NAV_TAKEOFF — ArduCopter takes off only from GUIDED), one command at a time, each waiting
  for its ACK; the setpoint streamed meanwhile is the takeoff target, so an autopilot that
  already flies setpoints (ArduPilot GUIDED) climbs to the same place. Done at the altitude.
- **STREAMING** — setpoints at the hold position for ``stream_before_mode_s`` (> 1 s at the
  control rate: PX4 accepts OFFBOARD only after a > 2 Hz stream for more than a second), then
  request the control mode (OFFBOARD / GUIDED), and wait for a HEARTBEAT showing it.
- **ACTIVE** — the core drives: the quad's setpoint and the rover's cmd_vel per the roles.
- **HOLD** — a link is lost, the roles are unknown, a command failed, a step timed out, the
  tether watchdog tripped (the pair farther apart than the tether allows, or the estimated
  tension far beyond the mission's, for 0.2 s), or the autopilot left the control mode: the
  quad is commanded into its hold mode (PX4 AUTO.LOITER, ArduPilot LOITER or BRAKE) with the
  hold position still streamed, and the rover is sent zero velocity. Resume (back through
  STREAMING, so PX4's > 1 s rule holds again) only after the
  links have been healthy for ``recover_s`` without a break. A hold caused by the autopilot
  leaving the control mode (a pilot or a failsafe took over) does not resume by itself unless
  ``resume_after_mode_loss``: the companion does not fight a pilot.
- **LANDING** — the mission is done and ``--land`` was given: the autopilot's own landing
  (NAV_LAND: PX4 AUTO.LAND, ArduCopter LAND; both disarm on touchdown), the rover at zero, no
  setpoints. Link losses do not interrupt it (the autopilot lands without us); it ends when
  the quad is on the ground (EXTENDED_SYS_STATE ON_GROUND) and disarmed (PX4 after
  COM_DISARM_LAND, ArduCopter at touchdown), after ``land_timeout_s``, or on SIGINT/SIGTERM —
  which leave the landing running.
- **STOPPED** — SIGINT/SIGTERM, the end of ``--duration`` or of the mission (without
  ``--land``), or landed: hold mode once more if in the air and not landing, rover zero, then
  the process exits. Terminal.

Watchdogs (``SupervisorConfig``): quad telemetry (ATTITUDE and LOCAL_POSITION_NED) older than
0.5 s, or the autopilot's 1 Hz HEARTBEAT older than 5 s; rover odometry older than 1 s or its
liveliness token gone. Neither autopilot stops a position-setpoint stream reliably (PX4 falls
back to Return after 1 s; ArduPilot holds a position target for ever), hence these.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from types import MappingProxyType


class State(enum.Enum):
    CONNECTING = "CONNECTING"
    WAIT_POSITION = "WAIT_POSITION"
    TAKEOFF = "TAKEOFF"
    STREAMING = "STREAMING"
    ACTIVE = "ACTIVE"
    HOLD = "HOLD"
    LANDING = "LANDING"
    STOPPED = "STOPPED"


class Event(enum.Enum):
    TICK = "TICK"
    """Nothing new."""
    AUTOPILOT_FOUND = "AUTOPILOT_FOUND"
    READY_ON_GROUND = "READY_ON_GROUND"
    READY_IN_AIR = "READY_IN_AIR"
    TAKEOFF_DONE = "TAKEOFF_DONE"
    MODE_CONFIRMED = "MODE_CONFIRMED"
    MODE_LOST = "MODE_LOST"
    QUAD_LINK_LOST = "QUAD_LINK_LOST"
    ROVER_LINK_LOST = "ROVER_LINK_LOST"
    NO_ROLE = "NO_ROLE"
    LINKS_OK = "LINKS_OK"
    COMMAND_FAILED = "COMMAND_FAILED"
    TIMEOUT = "TIMEOUT"
    SHUTDOWN = "SHUTDOWN"
    MISSION_DONE = "MISSION_DONE"
    """The mission's end with ``land_at_end``."""
    TETHER_FAULT = "TETHER_FAULT"
    """The pair is farther apart than a taut tether allows, or the estimated tether force is
    beyond any the mission produces, for ``tether_fault_s``."""
    LANDED = "LANDED"


S, E = State, Event
_ALL_EVENTS = tuple(Event)

# (state, event) -> next state. Every pair is listed: the first block says where each state
# goes; the loop after it fills the rest of the row with "stay" explicitly, and
# ``test_companion_supervisor`` walks every pair.
_MOVES: dict[State, dict[Event, State]] = {
    S.CONNECTING: {E.AUTOPILOT_FOUND: S.WAIT_POSITION, E.SHUTDOWN: S.STOPPED},
    S.WAIT_POSITION: {E.READY_ON_GROUND: S.TAKEOFF, E.READY_IN_AIR: S.STREAMING,
                      E.QUAD_LINK_LOST: S.CONNECTING, E.SHUTDOWN: S.STOPPED},
    S.TAKEOFF: {E.TAKEOFF_DONE: S.STREAMING, E.QUAD_LINK_LOST: S.HOLD,
                E.ROVER_LINK_LOST: S.HOLD, E.COMMAND_FAILED: S.HOLD, E.TIMEOUT: S.HOLD,
                E.SHUTDOWN: S.STOPPED},
    S.STREAMING: {E.MODE_CONFIRMED: S.ACTIVE, E.QUAD_LINK_LOST: S.HOLD,
                  E.ROVER_LINK_LOST: S.HOLD, E.NO_ROLE: S.HOLD, E.COMMAND_FAILED: S.HOLD,
                  E.TIMEOUT: S.HOLD, E.SHUTDOWN: S.STOPPED, E.TETHER_FAULT: S.HOLD},
    S.ACTIVE: {E.MODE_LOST: S.HOLD, E.QUAD_LINK_LOST: S.HOLD, E.ROVER_LINK_LOST: S.HOLD,
               E.NO_ROLE: S.HOLD, E.COMMAND_FAILED: S.HOLD, E.SHUTDOWN: S.STOPPED,
               E.MISSION_DONE: S.LANDING, E.TETHER_FAULT: S.HOLD},
    S.HOLD: {E.LINKS_OK: S.STREAMING, E.SHUTDOWN: S.STOPPED},
    S.LANDING: {E.LANDED: S.STOPPED, E.TIMEOUT: S.STOPPED, E.COMMAND_FAILED: S.STOPPED,
                E.SHUTDOWN: S.STOPPED},
    S.STOPPED: {},
}
TRANSITIONS: Mapping[tuple[State, Event], State] = MappingProxyType({
    (s, e): _MOVES[s].get(e, s) for s in State for e in _ALL_EVENTS})


def next_state(state: State, event: Event) -> State:
    """The table lookup; a missing pair is a programming error (KeyError)."""
    return TRANSITIONS[(state, event)]


class QuadOut(enum.Enum):
    """What the quad is sent this tick."""

    NOTHING = "nothing"
    TAKEOFF_TARGET = "takeoff_target"
    """Position setpoint at the takeoff point and altitude."""
    HOLD_POSITION = "hold_position"
    """Position setpoint at the position latched when the state was entered."""
    CORE = "core"


class RoverOut(enum.Enum):
    ZERO = "zero"
    """cmd_vel (0, 0)."""
    CORE = "core"
    """The core's cmd_vel when it commands the rover (it follows); nothing when the rover leads."""


OUTPUTS: Mapping[State, tuple[QuadOut, RoverOut]] = MappingProxyType({
    S.CONNECTING: (QuadOut.NOTHING, RoverOut.ZERO),
    S.WAIT_POSITION: (QuadOut.NOTHING, RoverOut.ZERO),
    S.TAKEOFF: (QuadOut.TAKEOFF_TARGET, RoverOut.ZERO),
    S.STREAMING: (QuadOut.HOLD_POSITION, RoverOut.ZERO),
    S.ACTIVE: (QuadOut.CORE, RoverOut.CORE),
    S.HOLD: (QuadOut.HOLD_POSITION, RoverOut.ZERO),
    S.LANDING: (QuadOut.NOTHING, RoverOut.ZERO),
    S.STOPPED: (QuadOut.NOTHING, RoverOut.ZERO),
})


class Intent(enum.Enum):
    """One-shot autopilot commands the supervisor asks for (the link maps them per autopilot)."""

    ARM = "arm"
    TAKEOFF = "takeoff"
    CONTROL_MODE = "control_mode"
    """PX4 OFFBOARD / ArduPilot GUIDED."""
    HOLD_MODE = "hold_mode"
    """PX4 AUTO.LOITER / ArduPilot LOITER (or BRAKE)."""
    LAND = "land"
    """MAV_CMD_NAV_LAND here (PX4 AUTO.LAND, ArduCopter LAND)."""


@dataclasses.dataclass(frozen=True)
class SupervisorConfig:
    takeoff_steps: tuple[Intent, ...] = (Intent.ARM, Intent.TAKEOFF)
    """The takeoff sequence (ArduPilot: CONTROL_MODE, ARM, TAKEOFF)."""
    takeoff_alt_m: float | None = None
    """Take off to this altitude above home [m] when landed; None: only join a flying quad."""
    takeoff_reached_m: float = 0.3
    """TAKEOFF is done within this of the altitude [m]."""
    takeoff_not_before_s: float | None = None
    """WAIT_POSITION → TAKEOFF not before this time of the autopilot's clock [s]
    (``--takeoff-not-before``); None: as soon as ready. ``skyleash-sitl run`` sets it so that
    the first command goes out once lockstep is engaged (``sitl.run.TAKEOFF_NOT_BEFORE_S``)."""
    takeoff_timeout_s: float = 40.0
    quad_telemetry_timeout_s: float = 0.5
    """ATTITUDE / LOCAL_POSITION_NED older than this: quad link lost [s]."""
    heartbeat_timeout_s: float = 5.5
    """The autopilot's HEARTBEAT (1 Hz) older than this: quad link lost [s]. Five missed in a
    row, as ArduPilot's FS_GCS_TIMEOUT (5 s): at 1.5 s one lost heartbeat was a hold (under
    20 % loss, a hold every few seconds). Five periods *and a half*: at exactly 5 s, four
    missed in a row and the fifth later on the wire than the last one received (1–200 ms
    jitter: half the time) tripped it -- 0.2⁴/2 ≈ 8·10⁻⁴ per heartbeat, a hold in about 4 %
    of the 55 s lossy circles (CI, 2026-12-15: "5.01 s > 5.0 s"); with the half period a
    fifth must be lost too (0.2⁵ = 3·10⁻⁴), for jitter up to 0.5 s. A dead autopilot is
    still caught in 0.5 s by the 50 Hz telemetry's age."""
    rover_timeout_s: float = 1.0
    """Rover odometry older than this (or its liveliness token gone): rover link lost [s]."""
    stream_before_mode_s: float = 1.2
    """Stream setpoints this long before asking for the control mode [s] (PX4: > 1 s)."""
    mode_confirm_timeout_s: float = 3.0
    """After the mode command was sent, a HEARTBEAT must show the mode within this [s]."""
    recover_s: float = 1.0
    """Links healthy this long without a break before HOLD resumes [s]."""
    resume_after_mode_loss: bool = False
    max_tether_span_m: float = 9.0
    """Tether watchdog: the quad farther than this from the rover [m] (their telemetry) —
    the gate's ``max_tether_m``: the rest length 6 m plus 3 m, where a taut tether pulls
    76 N; the shipped scenarios reach 6.23 m."""
    max_tether_force_n: float = 60.0
    """Tether watchdog: the ESO's force estimate above this [N]; the shipped scenarios reach
    6.6 N, an injected 4× snag 43 N (flown through); a quad flung 10 m off pulled 97 N."""
    tether_fault_s: float = 0.2
    """...for this long [s] (ten ticks: one wild sample is not a fault)."""
    land_at_end: bool = False
    """At the mission's end land (LANDING) instead of stopping in the hold mode (``--land``)."""
    land_timeout_s: float = 90.0
    """LANDING gives up (STOPPED) after this long [s, autopilot clock]: 6 m at PX4's
    MPC_LAND_SPEED 0.7 m/s is ~10 s; a landing this late is the autopilot's business."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not (math.isfinite(v) and v > 0):
                raise ValueError(f"SupervisorConfig.{f.name} must be finite and > 0, got {v}")


@dataclasses.dataclass(frozen=True)
class Observation:
    """What the links say at ``now`` (ages on the same clock as ``now``)."""

    autopilot_known: bool = False
    heartbeat_age_s: float = math.inf
    telemetry_age_s: float = math.inf
    in_air: bool = False
    """EXTENDED_SYS_STATE says IN_AIR (or, without it, armed and above 0.5 m)."""
    altitude_m: float = 0.0
    """Height above the local origin [m] (up)."""
    mode: str | None = None
    control_mode: str = "OFFBOARD"
    """The mode name in which setpoints are flown (for MODE_CONFIRMED / MODE_LOST)."""
    rover_odom_age_s: float = math.inf
    rover_alive: bool = False
    role_known: bool = True
    shutdown: bool = False
    mission_done: bool = False
    """The mission has reached its end (with ``land_at_end``: land)."""
    tether_fault: str | None = None
    """Why the tether watchdog trips (span or force beyond its bound for ``tether_fault_s``,
    judged by the runtime), or None."""
    on_ground: bool = False
    """EXTENDED_SYS_STATE says ON_GROUND (without it: below 0.3 m and disarmed)."""
    armed: bool = False
    vehicle_time_s: float | None = None
    """The autopilot's clock [s] (ATTITUDE ``time_boot_ms``; simulated in lockstep): the
    protocol timers (streaming before the mode request, mode confirmation, takeoff) run on it,
    because PX4's "> 1 s of setpoints" is counted on its clock. None: use ``now``."""


@dataclasses.dataclass(frozen=True)
class Transition:
    t_s: float
    src: State
    dst: State
    event: Event
    reason: str


@dataclasses.dataclass(frozen=True)
class Decision:
    state: State
    quad: QuadOut
    rover: RoverOut
    commands: tuple[Intent, ...] = ()
    transition: Transition | None = None


class HoldCause(enum.Enum):
    LINK = "link"
    MODE_LOST = "mode_lost"
    OTHER = "other"


class Supervisor:
    """The table above with its timers (module docstring)."""

    def __init__(self, config: SupervisorConfig | None = None, now: float = 0.0) -> None:
        self.config = config or SupervisorConfig()
        self.state = State.CONNECTING
        self.entered_s = now
        self.entered_vehicle_s = now
        self.hold_cause = HoldCause.OTHER
        self._healthy_since: float | None = None
        self._steps: list[Intent] = []
        self._awaiting: Intent | None = None
        self._failed: str | None = None
        self._mode_requested_s: float | None = None
        self.history: list[Transition] = []

    # -- link health ------------------------------------------------------------------------

    def quad_ok(self, o: Observation) -> bool:
        c = self.config
        return (o.autopilot_known and o.heartbeat_age_s <= c.heartbeat_timeout_s
                and o.telemetry_age_s <= c.quad_telemetry_timeout_s)

    def rover_ok(self, o: Observation) -> bool:
        return o.rover_alive and o.rover_odom_age_s <= self.config.rover_timeout_s

    def _quad_reason(self, o: Observation) -> str:
        c = self.config
        if not o.autopilot_known or o.heartbeat_age_s > c.heartbeat_timeout_s:
            return f"autopilot HEARTBEAT lost ({o.heartbeat_age_s:.2f} s > " \
                   f"{c.heartbeat_timeout_s} s)"
        return f"quad telemetry lost ({o.telemetry_age_s:.2f} s > {c.quad_telemetry_timeout_s} s)"

    def _rover_reason(self, o: Observation) -> str:
        if not o.rover_alive:
            return "rover liveliness token gone"
        return f"rover odometry lost ({o.rover_odom_age_s:.2f} s > {self.config.rover_timeout_s} s)"

    # -- command results --------------------------------------------------------------------

    def command_result(self, intent: Intent, ok: bool, detail: str = "") -> None:
        """The outcome of a command this supervisor asked for (the ACK, or a timeout)."""
        if self._awaiting is not intent:
            return   # a late answer to a step of an earlier state
        self._awaiting = None
        if not ok:
            self._failed = f"{intent.value} failed: {detail}" if detail else \
                f"{intent.value} failed"

    # -- the tick ---------------------------------------------------------------------------

    def _event(self, now: float, o: Observation) -> tuple[Event, str]:
        """The one event of this tick, by priority (losses first)."""
        c = self.config
        st = self.state
        if o.shutdown:
            return E.SHUTDOWN, "shutdown requested"
        vt = now if o.vehicle_time_s is None else o.vehicle_time_s
        if st is S.LANDING:   # the autopilot lands by itself: link losses do not matter
            if self._failed is not None:
                reason, self._failed = self._failed, None
                return E.COMMAND_FAILED, reason
            if o.autopilot_known and o.on_ground and not o.armed:
                return E.LANDED, f"on the ground at {o.altitude_m:.2f} m, disarmed"
            if vt - self.entered_vehicle_s > c.land_timeout_s:
                return E.TIMEOUT, f"not landed in {c.land_timeout_s} s"
            return E.TICK, ""
        quad_ok, rover_ok = self.quad_ok(o), self.rover_ok(o)
        if quad_ok and rover_ok and o.tether_fault is None:
            if self._healthy_since is None:
                self._healthy_since = now
        else:
            self._healthy_since = None
        if st in (S.WAIT_POSITION, S.TAKEOFF, S.STREAMING, S.ACTIVE) and not quad_ok:
            return E.QUAD_LINK_LOST, self._quad_reason(o)
        if st in (S.TAKEOFF, S.STREAMING, S.ACTIVE) and not rover_ok:
            return E.ROVER_LINK_LOST, self._rover_reason(o)
        if st is S.ACTIVE and o.mode != o.control_mode:
            return E.MODE_LOST, f"autopilot left {o.control_mode} (now {o.mode})"
        if st in (S.STREAMING, S.ACTIVE) and not o.role_known:
            return E.NO_ROLE, "roles not granted"
        if st in (S.STREAMING, S.ACTIVE) and o.tether_fault is not None:
            return E.TETHER_FAULT, o.tether_fault
        if st is S.ACTIVE and o.mission_done and c.land_at_end:
            return E.MISSION_DONE, "mission complete: landing"
        if self._failed is not None and st in (S.TAKEOFF, S.STREAMING, S.ACTIVE):
            reason, self._failed = self._failed, None
            return E.COMMAND_FAILED, reason
        age = vt - self.entered_vehicle_s
        if st is S.CONNECTING and quad_ok:
            return E.AUTOPILOT_FOUND, "autopilot HEARTBEAT and telemetry"
        if st is S.WAIT_POSITION and quad_ok and rover_ok:
            if o.in_air:
                return E.READY_IN_AIR, "position valid, rover alive, quad in the air"
            if c.takeoff_alt_m is not None and (c.takeoff_not_before_s is None
                                                or vt >= c.takeoff_not_before_s - 1e-9):
                return E.READY_ON_GROUND, "position valid, rover alive, quad on the ground"
        if st is S.TAKEOFF:
            if age > c.takeoff_timeout_s:
                return E.TIMEOUT, f"takeoff not done in {c.takeoff_timeout_s} s"
            alt = c.takeoff_alt_m
            if (not self._steps and self._awaiting is None and alt is not None
                    and o.altitude_m >= alt - c.takeoff_reached_m):
                return E.TAKEOFF_DONE, f"at {o.altitude_m:.2f} m"
        if st is S.STREAMING:
            if o.mode == o.control_mode and self._mode_requested_s is not None:
                return E.MODE_CONFIRMED, f"HEARTBEAT shows {o.mode}"
            if (self._mode_requested_s is not None
                    and vt - self._mode_requested_s > c.mode_confirm_timeout_s):
                return E.TIMEOUT, f"{o.control_mode} not shown in HEARTBEAT within " \
                                  f"{c.mode_confirm_timeout_s} s (mode {o.mode})"
        if st is S.HOLD and self._healthy_since is not None \
                and now - self._healthy_since >= c.recover_s \
                and (self.hold_cause is not HoldCause.MODE_LOST or c.resume_after_mode_loss):
            return E.LINKS_OK, f"links healthy for {now - self._healthy_since:.2f} s"
        return E.TICK, ""

    def _enter(self, state: State, event: Event, now: float, o: Observation) -> list[Intent]:
        landing = self.state is S.LANDING
        self.state, self.entered_s = state, now
        self.entered_vehicle_s = now if o.vehicle_time_s is None else o.vehicle_time_s
        self._awaiting, self._failed, self._mode_requested_s = None, None, None
        self._steps = []
        out: list[Intent] = []
        if state is S.TAKEOFF:
            self._steps = list(self.config.takeoff_steps)
        elif state is S.HOLD:
            self.hold_cause = (HoldCause.MODE_LOST if event is E.MODE_LOST else
                               HoldCause.LINK if event in (E.QUAD_LINK_LOST, E.ROVER_LINK_LOST)
                               else HoldCause.OTHER)
            # Out of our control mode already (a pilot or a failsafe chose another): leave it.
            if event is not E.MODE_LOST:
                out.append(Intent.HOLD_MODE)
        elif state is S.LANDING:
            self._awaiting = Intent.LAND
            out.append(Intent.LAND)
        elif state is S.STOPPED and not (landing and event is not E.COMMAND_FAILED) \
                and (o.in_air or o.mode == o.control_mode):
            out.append(Intent.HOLD_MODE)
        return out

    def update(self, now: float, o: Observation) -> Decision:
        """One supervisor tick at ``now`` [s]."""
        event, reason = self._event(now, o)
        nxt = next_state(self.state, event)
        transition = None
        commands: list[Intent] = []
        if nxt is not self.state:
            transition = Transition(now, self.state, nxt, event, reason)
            self.history.append(transition)
            commands += self._enter(nxt, event, now, o)
        # one-shot steps within a state
        if self.state is S.TAKEOFF and self._awaiting is None and self._steps:
            self._awaiting = self._steps.pop(0)
            commands.append(self._awaiting)
        vt = now if o.vehicle_time_s is None else o.vehicle_time_s
        if (self.state is S.STREAMING and self._mode_requested_s is None
                and vt - self.entered_vehicle_s >= self.config.stream_before_mode_s):
            self._mode_requested_s = vt
            self._awaiting = Intent.CONTROL_MODE
            commands.append(Intent.CONTROL_MODE)
        quad, rover = OUTPUTS[self.state]
        return Decision(self.state, quad, rover, tuple(commands), transition)


__all__ = ["OUTPUTS", "TRANSITIONS", "Decision", "Event", "HoldCause", "Intent", "Observation",
           "QuadOut", "RoverOut", "State", "Supervisor", "SupervisorConfig", "Transition",
           "next_state"]
