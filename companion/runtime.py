"""The companion's loop: newest telemetry → supervisor → core → setpoint and cmd_vel.

One thread, tick-driven (STYLE rule 8). Each tick:

1. drain the MAVLink socket and the Zenoh rings (never blocking), service the link (our
   HEARTBEAT, stream requests, command retries), hand ACK outcomes to the supervisor;
2. build the supervisor's :class:`~companion.supervisor.Observation` (ages on the wall clock)
   and take its :class:`~companion.supervisor.Decision`; log a transition as one structured
   line; issue its one-shot commands;
3. outputs as the decision says: in ACTIVE the core steps on :class:`CoreInputs` built as
   ``sitl.loop`` builds them (the quad's telemetry, the rover's odometry, the role, the
   mission row at the mission time) and its quad setpoint goes out as
   SET_POSITION_TARGET_LOCAL_NED (NED, ``time_boot_ms`` echoing the newest ATTITUDE's), its
   ``cmd_vel`` goes to the rover when it follows (nothing when the rover leads: its own planner
   drives it); elsewhere the quad gets the takeoff target or the latched hold position and the
   rover zero velocity.

Clocks: link watchdogs run on the wall clock (``time.monotonic``); the core, the mission and
the supervisor's protocol timers (> 1 s of streaming before OFFBOARD, mode confirmation) run
on the autopilot's clock, the newest ATTITUDE ``time_boot_ms`` — the simulated clock in
lockstep, the autopilot's boot clock on a real vehicle.

Pacing: a fixed wall-clock rate (``--rate``, 50 Hz), or with ``lockstep`` one tick per new
ATTITUDE ``time_boot_ms``, answered as soon as it arrives (the SITL then advances as fast as
both sides compute), plus a wall-clock watchdog tick every period while no telemetry comes.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import selectors
import statistics
import time
from collections.abc import Callable
from typing import Literal, Protocol

import numpy as np

from companion import supervisor as sv
from companion.core import core as cc
from companion.core import eso, roles
from companion.core.telemetry import RoverOdometry
from companion.lockstep import WaitBudget, freeze_startup_heap, pin_other_threads, select_spinning
from companion.mavlink_link import MavlinkLink, control_mode_name, takeoff_steps
from companion.mavlink_state import (
    LANDED_STATE_IN_AIR,
    LANDED_STATE_ON_GROUND,
    enu_setpoint_to_ned,
    eso_samples,
    quad_telemetry,
    thrust_from_imu,
)
from companion.mission import Mission
from companion.rover_link import OdomSample, RoverLink
from protocols import frames, gate
from protocols.errors import LocalProtocolError
from protocols.mavlink.commands import CommandResult

log = logging.getLogger("skyleash.companion")
STOP_GRACE_S = 2.0
"""After STOPPED, keep ticking (rover zero, hold-mode ACK) at most this long [s]."""
THRUST_MAX_AGE_S = 0.5
LOCKSTEP_ODOM_WAIT_S = 0.010
"""Lockstep: longest wall-clock wait for the rover's odometry of the tick [s] (the SITL sends
it a tick ahead, else it trails the MAVLink burst by 0.1–0.5 ms on loopback; the bound keeps a
stalled rover link from stalling the loop)."""
LOCKSTEP_ODOM_MATCH_NS = 500_000
"""Lockstep: an odometry stamp within this of the tick's ATTITUDE time [ns] is the tick's
(ATTITUDE's time_boot_ms has 1 ms resolution; ticks are 20 ms apart at 50 Hz)."""


class RoleSource(Protocol):
    """Who leads: the role arbiter (:class:`companion.arbiter_link.ArbiterRoles`) or the
    scenario's trigger (:class:`companion.mission.ScenarioRoles`); ``None`` = not granted, so
    both vehicles hold.

    A source may also have ``rover_command_tag(zero: bool) -> bytes | None``: the epoch tag
    to attach to a cmd_vel now, None meaning "do not command the rover" (the arbiter: only
    while the rover follows under the current epoch).  Without it every cmd_vel goes out
    untagged."""

    def role(self, mission_t_s: float, rover: RoverOdometry | None) -> int | None: ...


@dataclasses.dataclass(frozen=True)
class RuntimeConfig:
    rate_hz: float = 50.0
    lockstep: bool = False
    lockstep_spin_s: float = 0.003
    """Lockstep: poll the MAVLink socket this long [s] for the next tick's telemetry before
    sleeping in ``select`` (``--lockstep-spin``; 0: sleep at once). Waking from a sleep costs
    a wake-up and a cold CPU every tick: the core step measures 95 µs back to back, 294 µs
    with a 2.5 ms sleep between steps, 130 µs with a 2.5 ms busy wait. The loop over sockets
    (SITL spinning too): 9.3-9.9x real time without, 12.8-14.8x with 3 ms
    (sitl/mavlink_serve.py LOCKSTEP_SPIN_S has the runs). Never at a fixed rate."""
    zenoh_cpus: frozenset[int] | None = None
    """The CPUs for the process's other threads -- Zenoh's -- from the loop's start
    (``--zenoh-cpus``, :func:`companion.lockstep.pin_other_threads`); None: left alone."""
    zenoh_thread_policy: str | None = None
    """Their scheduling policy from the loop's start (``--zenoh-thread-policy``: other, batch
    or idle; :func:`companion.lockstep.pin_other_threads`); None: left alone."""
    duration_s: float | None = None
    """Stop after this much of the autopilot's clock since start [s] (None: the mission's end
    or a signal)."""
    takeoff_alt_m: float | None = None
    origin_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """The autopilot's local origin in the scenario's/rover's ENU frame [m]."""
    status_period_s: float = 1.0
    mission_start_s: float | None = None
    """The autopilot's clock at which mission time 0 is [s] (a SITL run gives both sides the
    same); None: mission time starts, and runs, while the core drives (ACTIVE)."""
    role_gap_s: float = 0.5
    vehicle_clock: Literal["newest", "projected"] | None = None
    """How the autopilot's clock (the mission's, the core's, the supervisor's timers) is read:
    ``"newest"`` — the newest ATTITUDE ``time_boot_ms``; ``"projected"`` — that clock carried
    on by the wall clock from the recent sample that came fastest
    (:meth:`Runtime.vehicle_time`); None: newest in lockstep (the SITL's clock only moves
    with the ticks), projected at a fixed rate. Measured, 30 s circle under 20 % loss + 1–200
    ms jitter: the newest stamp lags the autopilot by 81 ± 41 ms, so the leader's mission
    setpoint stalled and jumped with each late or lost sample."""
    eso_on_samples: bool | None = None
    """Hand the core every stamped telemetry sample since its last step, so that its ESO runs
    in stamp order (:func:`companion.core.eso.resequence`); else the ESO steps once per tick
    on the newest sample. None: on at a fixed rate, off in lockstep — there each tick brings
    exactly one sample of each kind, in order (measured), so it only changes the arbiter's
    handover gap, where the tick ESO stands still: 1.1 % → 2.1 % off the in-process circle.
    Measured at a fixed rate under 20 % loss + 1–200 ms jitter: horizontal force error 0.054 →
    0.013 N RMS (clean link 0.005 N): the geometric leader estimate turns 1 N of it into
    ≈ 1.2 m."""
    vehicle_clock_window_s: float = 1.0
    """``"projected"``: the recent samples are those of the last this long [s, wall clock]:
    ≈ 40 ATTITUDE at 50 Hz with 20 % lost, the fastest of which comes ≈ 5 ms after its stamp
    on the 1–200 ms chaos link; a clock that slips (an overloaded SITL) is followed within it."""
    envelope: gate.Envelope = dataclasses.field(default_factory=gate.Envelope)
    """The semantic gate's envelope (``[gate]`` in ``--params``): every setpoint and cmd_vel
    is checked against it before it leaves (:meth:`Runtime._send_quad`,
    :meth:`Runtime._publish_rover`)."""
    """In ACTIVE, a role that goes from granted to None is a handover gap for this long [s,
    autopilot clock] (the arbiter's lease): the quad holds its last setpoint (zero velocity),
    the rover gets zero, the core pauses, and the next grant continues from that setpoint
    (bumpless).  Longer without a role: the supervisor's HOLD (``NO_ROLE``)."""


@dataclasses.dataclass
class TickStats:
    compute_s: list[float] = dataclasses.field(default_factory=list)
    """Per core tick: telemetry → CoreInputs → core step [s] (the companion's compute)."""
    output_s: list[float] = dataclasses.field(default_factory=list)
    """Per core tick: the above plus encoding and sending the setpoint and cmd_vel [s]."""
    ticks: int = 0
    core_ticks: int = 0
    late: int = 0
    odom_waits_missed: int = 0
    """Lockstep ticks whose rover odometry did not come within LOCKSTEP_ODOM_WAIT_S."""

    @staticmethod
    def _q(xs: list[float]) -> str:
        c = sorted(xs)
        p99 = c[min(len(c) - 1, int(0.99 * len(c)))]
        return (f"median {1e6 * statistics.median(c):.0f} us, p99 {1e6 * p99:.0f} us, max "
                f"{1e6 * c[-1]:.0f} us")

    def summary(self) -> str:
        if not self.compute_s:
            return f"{self.ticks} ticks, no core ticks"
        return (f"{self.ticks} ticks, {self.core_ticks} core ticks; compute "
                f"{self._q(self.compute_s)}; with output {self._q(self.output_s)}; "
                f"{self.late} late; {self.odom_waits_missed} odometry waits missed")


def _fmt(v: float) -> str:
    return "inf" if math.isinf(v) else f"{v:.3f}"


class Runtime:
    """The loop (module docstring). ``stop_requested`` is polled every tick (set it from a
    signal handler)."""

    def __init__(self, mav: MavlinkLink, rover: RoverLink, core: cc.CompanionCore,
                 mission: Mission, role_source: RoleSource,
                 sup: sv.Supervisor, cfg: RuntimeConfig,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.mav, self.rover, self.core = mav, rover, core
        self.mission, self.roles, self.sup, self.cfg = mission, role_source, sup, cfg
        self.clock = clock
        self.stop_requested = False
        self.stop_reason = "signal"
        self.stats = TickStats()
        self.mission_t_s = 0.0
        self._last_vehicle_t: float | None = None
        self._answered_ms: int | None = None
        self._hold_sp: np.ndarray | None = None
        self._takeoff_sp: np.ndarray | None = None
        self._last_status = -math.inf
        self._t0_vehicle: float | None = None
        self._stopped_at: float | None = None
        self._role: int | None = None
        self._last_out: cc.CoreOutputs | None = None
        self._warned_imu = False
        self._gap_since: float | None = None
        self._gap_sp: np.ndarray | None = None
        self.sp_refusals = gate.GateCounters()
        """Setpoints refused by the gate (a hold went out instead), per kind."""
        self.cmd_refusals = gate.GateCounters()
        """cmd_vel refused by the gate (zero went out instead), per kind."""
        self._accepted_sp: np.ndarray | None = None
        self._tagger: Callable[[bool], bytes | None] | None = getattr(
            role_source, "rover_command_tag", None)

    # -- observation ------------------------------------------------------------------------

    def vehicle_time(self, now: float) -> float:
        """The autopilot's clock at wall time ``now`` [s]: the newest ATTITUDE's
        ``time_boot_ms`` (lockstep, or ``vehicle_clock="newest"``), or with
        ``vehicle_clock="projected"`` (fixed-rate pacing's default) that clock carried on by
        the wall clock from the fastest recent sample (:meth:`TelemetryCache.projected_clock`),
        never behind the newest stamp nor running backwards."""
        att = self.mav.cache.attitude
        if att is None:
            return now
        newest = att.time_boot_ms / 1000.0
        if self._clock_mode() != "projected":
            return newest
        proj = self.mav.cache.projected_clock(now, self.cfg.vehicle_clock_window_s)
        vt = newest if proj is None else max(newest, proj)
        if self._vt_last is not None and self._vt_last - 1.0 < vt < self._vt_last:
            vt = self._vt_last   # a fast sample left the window: hold, do not step back
        self._vt_last = vt
        return vt

    _vt_last: float | None = None

    def _eso_samples(self) -> tuple[eso.Sample, ...] | None:
        """The quad's stamped samples since the last core step, for the ESO
        (``RuntimeConfig.eso_on_samples``), or None (the ESO steps on the tick's sample)."""
        c = self.mav.cache
        on = self.cfg.eso_on_samples
        if not (on if on is not None else not self.cfg.lockstep):
            return None
        out = eso_samples(c.samples, self.cfg.origin_enu_m)
        c.samples.clear()
        return out

    def _clock_mode(self) -> str:
        mode = self.cfg.vehicle_clock
        return mode if mode is not None else ("newest" if self.cfg.lockstep else "projected")

    def _enu_pose(self) -> np.ndarray | None:
        """The quad's current [x y z yaw] ENU (scenario frame), or None."""
        p = self._enu_position()
        if p is None:
            return None
        assert self.mav.cache.attitude is not None
        yaw = frames.yaw_ned_to_enu(self.mav.cache.attitude.rpy_ned_frd_rad[2])
        return np.array([p[0], p[1], p[2], yaw])

    def _hold_here(self) -> np.ndarray | None:
        """A setpoint row [x y z vx vy vz yaw] ENU holding the quad where it is now (zero
        velocity), or None while its pose is unknown."""
        pose = self._enu_pose()
        if pose is None:
            return None
        return np.array([pose[0], pose[1], pose[2], 0.0, 0.0, 0.0, pose[3]])

    def _enu_position(self) -> tuple[float, float, float] | None:
        """The quad's current position ENU (scenario frame) [m], or None."""
        c = self.mav.cache
        if c.local_position is None or c.attitude is None:
            return None
        e, n, u = frames.ned_to_enu_xyz(c.local_position.pos_ned_m)
        ox, oy, oz = self.cfg.origin_enu_m
        return (e + ox, n + oy, u + oz)

    def observe(self, now: float) -> sv.Observation:
        c = self.mav.cache
        hb = c.heartbeat
        ap = self.mav.autopilot
        alt = 0.0
        if c.local_position is not None:
            alt = -c.local_position.pos_ned_m[2]
        if c.landed_state is not None and c.age(c.landed_state, now) < 3.0:
            in_air = int(c.landed_state.value) == LANDED_STATE_IN_AIR or (
                int(c.landed_state.value) != LANDED_STATE_ON_GROUND and alt > 0.5)
        else:
            in_air = bool(hb and hb.armed) and alt > 0.5
        if c.landed_state is not None and c.age(c.landed_state, now) < 3.0:
            on_ground = int(c.landed_state.value) == LANDED_STATE_ON_GROUND
        else:
            on_ground = not (hb and hb.armed) and alt < 0.3
        sample = self._odom()
        odom = sample.odom if sample is not None else None
        self._role = self.roles.role(self.mission_t_s, odom)
        role_known = self._role is not None
        vt = self.vehicle_time(now)
        if self._role is None and self.sup.state is sv.State.ACTIVE \
                and self._last_out is not None:
            if self._gap_since is None:
                self._gap_since = vt
                sp = np.array(self._last_out.quad_setpoint[0], dtype=float)
                sp[3:6] = 0.0
                self._gap_sp = sp
                log.info("event=role_gap t_vehicle=%.3f mission_t=%.2f: holding the last "
                         "setpoint until the next grant", vt, self.mission_t_s)
            role_known = vt - self._gap_since < self.cfg.role_gap_s
        elif self._role is not None or self.sup.state is not sv.State.ACTIVE:
            self._gap_since, self._gap_sp = None, None
        return sv.Observation(
            autopilot_known=ap is not None and hb is not None,
            heartbeat_age_s=c.age(hb, now), telemetry_age_s=c.telemetry_age(now),
            in_air=in_air, altitude_m=alt, mode=hb.mode if hb else None,
            control_mode=control_mode_name(ap) if ap else "OFFBOARD",
            rover_odom_age_s=self.rover.odom_age(now), rover_alive=self.rover.alive,
            role_known=role_known, shutdown=self.stop_requested,
            mission_done=self._mission_done, on_ground=on_ground, armed=bool(hb and hb.armed),
            tether_fault=self._tether_watch(vt, odom), vehicle_time_s=self.vehicle_time(now))

    def _tether_watch(self, vt: float, odom: RoverOdometry | None) -> str | None:
        """The tether watchdog (``SupervisorConfig.max_tether_*``): why it trips, or None.
        Span = the quad's telemetry position to the rover's odometry (ground level); force =
        the core's last ESO estimate (while it drives). Either beyond its bound for
        ``tether_fault_s`` of vehicle time trips it; it clears as soon as both are back."""
        c = self.sup.config
        why = None
        pos = self._enu_position()
        if pos is not None and odom is not None:
            rx, ry = np.asarray(odom.pos_m, float).reshape(-1)[:2].tolist()
            span = math.dist(pos, (rx, ry, 0.0))
            if span > c.max_tether_span_m:
                why = f"tether span {span:.2f} m > {c.max_tether_span_m:g} m"
        if why is None and self._last_out is not None and self.sup.state is sv.State.ACTIVE:
            f = math.hypot(*self._last_out.force_on_quad_n[0].tolist())
            if f > c.max_tether_force_n:
                why = f"tether force {f:.1f} N > {c.max_tether_force_n:g} N"
        if why is None:
            self._tether_bad_since = None
            return None
        if self._tether_bad_since is None:
            self._tether_bad_since = vt
        return why if vt - self._tether_bad_since >= c.tether_fault_s - 1e-9 else None

    _tether_bad_since: float | None = None

    # -- one tick ---------------------------------------------------------------------------

    def tick(self, now: float, *, new_telemetry: bool) -> sv.Decision:
        """One tick at wall time ``now``; ``new_telemetry``: a new ATTITUDE arrived (in
        lockstep, only such ticks send setpoints or step the core)."""
        self.stats.ticks += 1
        self.mav.service(now)
        for intent, o in self.mav.outcomes():
            ok = o.result is CommandResult.ACCEPTED
            if not ok:
                log.warning("event=command_failed intent=%s command=%d result=%s attempts=%d",
                            intent.value, o.command, o.result.name, o.attempts)
            self.sup.command_result(intent, ok, o.result.name)
        vt = self.vehicle_time(now)
        if self._t0_vehicle is None and self.mav.cache.attitude is not None:
            self._t0_vehicle = vt
        ap = self.mav.autopilot
        if ap is not None and self.sup.state in (sv.State.CONNECTING, sv.State.WAIT_POSITION):
            steps = takeoff_steps(ap)   # known only once the HEARTBEAT has said which it is
            if self.sup.config.takeoff_steps != steps:
                self.sup.config = dataclasses.replace(self.sup.config, takeoff_steps=steps)
        obs = self.observe(now)
        prev_state = self.sup.state
        d = self.sup.update(now, obs)
        if d.transition is not None:
            self._on_transition(d.transition, obs, now)
        for intent in d.commands:
            try:
                self.mav.request(intent, now, takeoff_alt_m=self.cfg.takeoff_alt_m)
            except LocalProtocolError as e:
                log.error("event=command_not_sent intent=%s reason=%r", intent.value, str(e))
                self.sup.command_result(intent, False, str(e))
        # mission clock: the autopilot's clock from an agreed start, or advancing only while
        # the core drives
        if self.cfg.mission_start_s is not None:
            self.mission_t_s = max(0.0, vt - self.cfg.mission_start_s)
            self._pre_mission_t = vt - self.cfg.mission_start_s if vt < \
                self.cfg.mission_start_s else None
        elif self._last_vehicle_t is not None and prev_state is sv.State.ACTIVE \
                and d.state is sv.State.ACTIVE:
            self.mission_t_s += max(0.0, vt - self._last_vehicle_t)
        self._last_vehicle_t = vt
        send_quad = new_telemetry or not self.cfg.lockstep
        self._outputs(d, now, send_quad)
        if d.state is sv.State.ACTIVE and self.mission_t_s >= self.mission.duration_s \
                and self._reported_mission_end() and not self.stop_requested \
                and not self._mission_done:
            self.stop_reason = "mission complete"
            if self.sup.config.land_at_end:   # the supervisor lands, then stops
                self._mission_done = True
            else:
                self.stop_requested = True
        if (self.cfg.duration_s is not None and self._t0_vehicle is not None
                and vt - self._t0_vehicle >= self.cfg.duration_s and not self.stop_requested):
            self.stop_requested, self.stop_reason = True, "duration reached"
        if now - self._last_status >= self.cfg.status_period_s:
            self._last_status = now
            self._status(now, obs)
        return d

    def _reported_mission_end(self) -> bool:
        """The autopilot's own reports (the newest ATTITUDE stamp) have reached the mission's
        end too. The projected clock (fixed rate) runs ahead of the newest sample by the link's
        delay, up to 200 ms under jitter: the mission then ends when the vehicle says it has,
        not before its last samples are in (its setpoints carry the newest stamp)."""
        att = self.mav.cache.attitude
        if self.cfg.mission_start_s is None or att is None:
            return True
        return att.time_boot_ms / 1000.0 - self.cfg.mission_start_s >= \
            self.mission.duration_s - 1e-9

    def _on_transition(self, t: sv.Transition, obs: sv.Observation, now: float) -> None:
        level = logging.WARNING if t.dst in (sv.State.HOLD, sv.State.STOPPED) else logging.INFO
        log.log(level, "event=state_change from=%s to=%s cause=%s reason=%r t_wall=%.3f "
                "t_vehicle=%.3f mission_t=%.2f mode=%s", t.src.value, t.dst.value,
                t.event.value, t.reason, now, obs.vehicle_time_s, self.mission_t_s, obs.mode)
        pose = self._enu_pose()
        if t.dst is sv.State.TAKEOFF and pose is not None and self.cfg.takeoff_alt_m is not None:
            self._takeoff_sp = np.array([pose[0], pose[1],
                                         self.cfg.origin_enu_m[2] + self.cfg.takeoff_alt_m,
                                         0, 0, 0, pose[3]])
        if t.dst in (sv.State.STREAMING, sv.State.HOLD):
            here = self._hold_here()
            if here is not None and (t.dst is sv.State.STREAMING or self.sup.quad_ok(obs)):
                self._hold_sp = here
            # else: keep the last hold point (the link is down, nothing reaches it anyway)
        if t.dst is sv.State.ACTIVE:
            self.core.reset()   # the ESO and the admittance start from where the pair is
        if t.dst is sv.State.STOPPED:
            self._stopped_at = now

    def _thrust(self, now: float) -> float:
        c = self.mav.cache
        if c.thrust is not None and c.age(c.thrust, now) <= THRUST_MAX_AGE_S:
            return c.thrust.value   # every tick: the fallbacks' parameters only below
        ep = self.core.params.eso
        hover = float(np.asarray(ep.hover_thrust_norm).reshape(-1)[0])
        if c.imu_zacc is not None and c.age(c.imu_zacc, now) <= THRUST_MAX_AGE_S:
            if not self._warned_imu:
                self._warned_imu = True
                log.warning("no ATTITUDE_TARGET: thrust from HIGHRES_IMU (biases the tether "
                            "force estimate by its body-z component)")
            g = float(np.asarray(self.core.params.quad.gravity_m_s2).reshape(-1)[0])
            return thrust_from_imu(c.imu_zacc.value, hover, g)
        return hover

    def _outputs(self, d: sv.Decision, now: float, send_quad: bool) -> None:
        if d.quad is sv.QuadOut.CORE and send_quad:
            t0 = time.perf_counter()
            c = self.mav.cache
            odom = self._odom()
            if self._role is None and self._gap_sp is not None:   # handover gap: hold
                self._send_quad(self._gap_sp, now)
                self._publish_rover(0.0, 0.0, zero=True)
                return
            if c.attitude is None or c.local_position is None or odom is None \
                    or self._role is None:
                return
            tel = quad_telemetry(c.attitude, c.local_position, self._thrust(now),
                                 self.cfg.origin_enu_m)
            pre = self._pre_mission_t   # before --mission-start: the follower holds
            inp = cc.CoreInputs(quad=tel, rover=odom.odom,
                                role=np.array([self._role], dtype=np.int64),
                                quad_mission=self.mission.quad_row(
                                    self.mission_t_s if pre is None else pre)[None],
                                hold_follower=pre is not None,
                                quad_samples=self._eso_samples())
            out = self.core.step(inp, self.vehicle_time(now))
            t1 = time.perf_counter()
            self._last_out = out
            # the rover's command first: Zenoh is the slower path, and in lockstep the SITL
            # takes the tick's answer in once the setpoint and (for a follower) this are in
            if d.rover is sv.RoverOut.CORE and bool(out.rover_cmd_active[0]):
                self._publish_rover(float(out.rover_cmd[0, 0]), float(out.rover_cmd[0, 1]),
                                    zero=False)
            self._send_quad(out.quad_setpoint[0], now)
            self.stats.compute_s.append(t1 - t0)
            self.stats.output_s.append(time.perf_counter() - t0)
            self.stats.core_ticks += 1
            return
        if d.quad is sv.QuadOut.TAKEOFF_TARGET and send_quad and self._takeoff_sp is not None:
            self._send_quad(self._takeoff_sp, now)
        elif d.quad is sv.QuadOut.HOLD_POSITION and send_quad and self._hold_sp is not None:
            self._send_quad(self._hold_sp, now)
        elif self.cfg.lockstep and send_quad and d.state is sv.State.WAIT_POSITION:
            # lockstep: answer every tick from the first position on -- where the quad is,
            # which an autopilot outside its offboard/guided mode ignores -- so that the SITL
            # engages lockstep before the first command (the takeoff waits for it:
            # SupervisorConfig.takeoff_not_before_s); else a command sent in the real-time
            # start-up is taken in at the tick it was sent for or the next, by a race
            here = self._hold_here()
            if here is not None:
                self._send_quad(here, now)
        if d.rover is sv.RoverOut.ZERO:
            self._publish_rover(0.0, 0.0, zero=True)

    def _send_quad(self, sp_enu: np.ndarray, now: float) -> None:
        """The semantic gate in front of every setpoint (protocols/gate.py): a row ``[x y z vx
        vy vz yaw]`` ENU is checked as the NED target it becomes (finite, geofence, speed,
        yaw, and within ``max_tether_m`` of the rover's last odometry, if any). A refused one
        is not sent: the quad gets a hold instead -- the last accepted setpoint with zero
        velocity, else its current position -- and the refusal is counted and logged (once
        per kind per second). The hold itself is not gated (it is where the quad was last
        allowed to go, or is); none goes out if no finite hold is known."""
        origin = self.cfg.origin_enu_m
        sp = np.asarray(sp_enu, dtype=float).reshape(-1)
        rover_ned = None
        odom = self._odom()
        if odom is not None:
            rx, ry = odom.odom.pos_m.reshape(-1)[:2].tolist()
            rover_ned = (ry - origin[1], rx - origin[0], origin[2])
        r: gate.Refusal | None
        if sp.shape != (7,):
            r = gate.Refusal(gate.Kind.BAD_MASK, f"setpoint row of shape {sp.shape}")
        else:
            pos, vel, yaw = enu_setpoint_to_ned(sp, origin)
            r = gate.check_target(self.cfg.envelope, (pos[0], pos[1], pos[2]),
                                  (vel[0], vel[1], vel[2]), yaw_rad=yaw,
                                  rover_ned_m=rover_ned)
        if r is None:
            self._accepted_sp = sp.copy()
            self.mav.send_setpoint_ned(pos, vel, yaw, now)
            return
        if self._accepted_sp is not None:
            hold: np.ndarray | None = self._accepted_sp.copy()
            assert hold is not None
            hold[3:6] = 0.0
        else:
            hold = self._hold_here()
        if hold is not None and not np.all(np.isfinite(hold)):
            hold = None
        n = self.sp_refusals.refuse(r, now)
        if n is not None:
            log.warning("event=gate_refused output=setpoint kind=%s n=%d total=%d reason=%r "
                        "action=%s", r.kind.value, n, self.sp_refusals.counts[r.kind.value],
                        r.reason, "none" if hold is None else "hold " + ",".join(
                            f"{v:.2f}" for v in hold[:3]))
        if hold is not None:
            self.mav.send_setpoint(hold, now, origin)

    def _publish_rover(self, forward_m_s: float, yaw_rate_rad_s: float, *, zero: bool) -> None:
        """cmd_vel with the role source's epoch tag; not sent when the source refuses. The
        semantic gate first (protocols/gate.py ``check_twist``): a refused command becomes
        zero velocity, counted and logged once per kind per second."""
        r = gate.check_twist(self.cfg.envelope, (forward_m_s, 0.0, 0.0),
                             (0.0, 0.0, yaw_rate_rad_s))
        if r is not None:
            n = self.cmd_refusals.refuse(r, self.clock())
            if n is not None:
                log.warning("event=gate_refused output=cmd_vel kind=%s n=%d total=%d "
                            "reason=%r action=zero", r.kind.value, n,
                            self.cmd_refusals.counts[r.kind.value], r.reason)
            forward_m_s, yaw_rate_rad_s, zero = 0.0, 0.0, True
        if self._tagger is None:
            self.rover.publish(forward_m_s, yaw_rate_rad_s)
            return
        tag = self._tagger(zero)
        if tag is None:
            if zero:   # no epoch known yet: an untagged stop is still a stop
                self.rover.publish(0.0, 0.0)
            return
        self.rover.publish(forward_m_s, yaw_rate_rad_s, tag=tag)

    def _status(self, now: float, obs: sv.Observation) -> None:
        pose = self._enu_pose()
        odom = self.rover.odom.odom if self.rover.odom is not None else None
        role = {roles.QUAD_LEADS: "quad", roles.ROVER_LEADS: "rover", None: "none"}.get(
            self._role, "?")
        hb = self.mav.cache.heartbeat
        log.info(
            "event=status state=%s mode=%s armed=%s in_air=%s leader=%s mission_t=%.2f "
            "quad_enu=%s rover_enu=%s rover_cmd=%s ages_s=hb:%s,tel:%s,odom:%s alive=%s "
            "rx=%d tx=%d core_ticks=%d gate=setpoint:%s,cmd_vel:%s,tx:%s,unknown_id_rx:%d",
            self.sup.state.value, obs.mode,
            bool(hb and hb.armed), obs.in_air, role, self.mission_t_s,
            "-" if pose is None else ",".join(f"{v:.2f}" for v in pose[:3]),
            "-" if odom is None else ",".join(f"{v:.2f}" for v in odom.pos_m[0]),
            "-" if self.rover.last_cmd is None else ",".join(
                f"{v:.3f}" for v in self.rover.last_cmd),
            _fmt(obs.heartbeat_age_s), _fmt(obs.telemetry_age_s), _fmt(obs.rover_odom_age_s),
            obs.rover_alive, self.mav.rx, self.mav.tx, self.stats.core_ticks,
            self.sp_refusals.summary(), self.cmd_refusals.summary(),
            self.mav.refusals.summary(), self.mav.codec.stats.unknown_frames)

    # -- the loop ---------------------------------------------------------------------------

    def done(self, now: float) -> bool:
        if self.sup.state is not sv.State.STOPPED or self._stopped_at is None:
            return False
        if now - self._stopped_at >= STOP_GRACE_S:
            return True
        # the hold-mode command (if any) has been answered or given up
        return self.mav.commands.pending() == 0 and now - self._stopped_at >= 0.1

    def _await_odometry(self, time_boot_ms: int) -> None:
        """Lockstep: the tick's ATTITUDE (stamped ``time_boot_ms``) is here; take the rover's
        odometry of the same instant -- so the core sees the quad and the rover at one
        instant, as in-process. In lockstep both are stamped on the simulation's clock (the
        SITL's ``--rover-clock sim``, its default there), so it is the sample stamped at the
        ATTITUDE's time. The SITL publishes it a tick ahead (``RoverNode.early_odometry``), so
        it is normally here already; else it is waited for over Zenoh, the slower path (at
        most :data:`LOCKSTEP_ODOM_WAIT_S` of wall time that this process ran:
        :class:`companion.lockstep.WaitBudget`). Only while the pairing works: after
        one miss (a stalled link, a rover on another clock) the next ticks do not wait, until
        a stamp matches again. A missed tick takes the newest sample not after it (the next
        tick's may be in already), or on another clock the newest."""
        target = time_boot_ms * 1_000_000
        hit = self.rover.at_stamp(target, LOCKSTEP_ODOM_MATCH_NS)
        if hit is None and self._odom_each_tick and self.rover.odom is not None:
            budget = WaitBudget(LOCKSTEP_ODOM_WAIT_S)   # a pause of the machine not counted
            while hit is None and budget.left() > 0.0:
                os.sched_yield()   # Zenoh's receive thread delivers it on this core too
                self.rover.poll(self.clock())
                hit = self.rover.at_stamp(target, LOCKSTEP_ODOM_MATCH_NS)
            if hit is None:
                self.stats.odom_waits_missed += 1
                log.debug("event=odom_pairing_miss time_boot_ms=%d newest_stamp_ns=%d",
                          time_boot_ms, self.rover.odom.stamp_ns if self.rover.odom else -1)
        self._odom_each_tick = hit is not None
        # missed: the newest sample not after the tick (the SITL's next one may be in), if
        # the clocks agree at all; else the newest
        self._tick_odom = hit if hit is not None else self.rover.at_or_before(
            target + LOCKSTEP_ODOM_MATCH_NS)

    _odom_each_tick = True
    _tick_odom: OdomSample | None = None
    """Lockstep: the rover's odometry paired with the tick (:meth:`_await_odometry`)."""

    def _odom(self) -> OdomSample | None:
        """The rover's odometry for this tick: in lockstep the sample paired with the tick's
        ATTITUDE, if one was; else the newest."""
        return self._tick_odom if self._tick_odom is not None else self.rover.odom
    _mission_done = False
    """The mission reached its end and the supervisor is to land (``--land``)."""
    _pre_mission_t: float | None = None
    """Mission time [s] while it is still negative (``--mission-start`` not reached), else
    None."""

    def run(self) -> int:
        """Until STOPPED (signal, duration, mission end) and the grace period; returns 0."""
        period = 1.0 / self.cfg.rate_hz
        freeze_startup_heap()
        pin_other_threads(self.cfg.zenoh_cpus, self.cfg.zenoh_thread_policy)
        sel = selectors.DefaultSelector()
        registered: int | None = None
        next_tick = self.clock()
        # lockstep: the rover's arbiter queries are answered between ticks, as they come
        # (ArbiterRoles.defer_queries): the SITL holds the tick's burst until they are answered
        answer = getattr(self.roles, "answer_queries", None) if self.cfg.lockstep else None
        take: Callable[[], bool] | None = (getattr(self.roles, "take_queries", None)
                                           if answer is not None else None)
        if answer is not None:
            self.roles.defer_queries = True  # type: ignore[attr-defined]
        try:
            while True:
                fd = self.mav.fileno()
                if fd != registered:
                    if registered is not None:
                        try:
                            sel.unregister(registered)
                        except (KeyError, ValueError):
                            pass
                    if fd is not None:
                        sel.register(fd, selectors.EVENT_READ)
                    registered = fd
                now = self.clock()
                timeout = max(0.0, next_tick - now)
                if registered is not None:
                    select_spinning(sel, timeout,
                                    self.cfg.lockstep_spin_s if self.cfg.lockstep else 0.0,
                                    take)
                else:
                    time.sleep(timeout)
                now = self.clock()
                self.mav.poll(now, until_attitude=self.cfg.lockstep)
                self.rover.poll(now)
                att = self.mav.cache.attitude
                new = att is not None and att.time_boot_ms != self._answered_ms
                if self.cfg.lockstep:
                    due = new or now >= next_tick
                else:
                    due = now >= next_tick
                if not due:
                    if answer is not None:
                        answer()
                    continue
                if new:
                    assert att is not None
                    self._answered_ms = att.time_boot_ms
                    if self.cfg.lockstep:
                        self._await_odometry(att.time_boot_ms)
                        now = self.clock()
                self.tick(now, new_telemetry=new)
                if answer is not None:
                    answer()
                if self.done(now):
                    break
                if now >= next_tick + period:
                    self.stats.late += 1
                    next_tick = now + period   # re-anchor instead of bursting
                elif now >= next_tick:
                    next_tick += period
        finally:
            sel.close()
        log.info("event=exit reason=%r state=%s mission_t=%.2f %s", self.stop_reason,
                 self.sup.state.value, self.mission_t_s, self.stats.summary())
        return 0


__all__ = ["RoleSource", "Runtime", "RuntimeConfig", "TickStats"]
