"""The simulated rover as a ROS 2 robot behind Zenoh: what a real diff-drive rover, reached
through zenoh-bridge-ros2dds or rmw_zenoh, would take and send, byte for byte.

Two layers, as STYLE rules 1 and 8 ask:

- :class:`RoverCore` is sans-I/O: payloads and the simulated time ``now_s`` in
  (:meth:`RoverCore.ingest_cmd_vel`), the wheel command written to the host and the samples to
  publish out (:meth:`RoverCore.tick` → ``list[Outgoing]``), the next deadline on request.  No
  Zenoh, no clock, no thread: tests drive it with a manual clock.
- :class:`RoverNode` is the thin Zenoh adapter around it: one session, a liveliness token,
  one subscriber (a ``RingChannel`` drained with ``try_recv()`` at each tick, so no callback of
  ours runs on Zenoh's threads), the publishers, and the optional rosbag2 recorder.

Behaviour (ros2_control ``diff_drive_controller`` where it has a convention):

- ``cmd_vel`` (``geometry_msgs/Twist``, or ``TwistStamped`` as a Jazzy diff_drive_controller
  wants) — only ``linear.x`` (forward) and ``angular.z`` (CCW yaw rate) are used, clamped to
  the rover's speed and turn-rate limits.  The newest accepted command holds until it is
  ``cmd_vel_timeout_s`` (0.5 s) old, then the wheels are commanded zero.  A command's time is
  the tick that took it in; for ``TwistStamped`` it is the header stamp if that is earlier (a
  command that arrives late is as old as its stamp says; a future stamp never extends its
  life; a zero stamp means "now", as diff_drive_controller does).  Stamps are in the rover's
  ROS clock: ``clock_origin_ns + now_s``.
- Rejected payloads (undecodable, wrong length or type, NaN/Inf, missing rmw_zenoh attachment)
  never touch the wheels; each is counted by kind and logged at most once per kind per second
  of simulated time.  Nothing a peer sends raises out of :meth:`RoverCore.ingest_cmd_vel`.
- ``odom`` (``nav_msgs/Odometry``) at ``odom_rate_hz`` (50 Hz): pose in ``odom`` (ENU), twist
  in ``base_link`` (FLU); the yaw rate is the heading change between samples, as wheel
  odometry computes it.  Covariances: see :func:`odom_covariances`.
- ``obstacle_range`` (``sensor_msgs/Range``) at ``range_rate_hz``: distance from the rover's
  centre to the nearest obstacle surface of the scenario, ``+inf`` if none within range.
- ``cmd_vel_out`` (``TwistStamped``): the command the wheels got after the deadline and the
  clamps, every tick — diff_drive_controller's ``publish_limited_velocity`` output, and how an
  outside observer sees the stop.
- Leader mode: the rover drives its scenario path with its own planner
  (:func:`sitl.loop.rover_leader_command`) and ignores ``cmd_vel`` (samples are counted as
  ``ignored_leader`` and dropped, so on return to follower it stays stopped until a fresh
  command).  :meth:`RoverCore.set_leader` switches it; ``set_leader(None)`` hands the choice
  to the scenario's role trigger (schedule or obstacles).
- Arbiter mode (:meth:`RoverCore.use_arbiter`, ``--rover-role arbiter``): the rover's side of
  the role arbiter (:class:`protocols.arbiter.Participant`, ``Side.ROVER``, on the simulated
  clock).  Its requests leave as Zenoh ``get`` on ``<ns>/arbiter`` (the companion's
  queryable); replies are queued by the Zenoh callback and fed to the participant at the next
  tick, never awaited.  The role decides: LEAD → drive the scenario path on mission time
  (cmd_vel ignored), FOLLOW → obey cmd_vel, HOLD → zero velocity.  It asks for the lead while
  its obstacle sensor (the scenario's obstacles within ``roles.detection_range_m`` of the
  true position) sees one.  A cmd_vel whose attachment is an arbiter ``EpochTag`` is fenced
  (:meth:`~protocols.arbiter.Participant.accept_command`: current epoch, FOLLOW, age); an
  untagged one is taken only while following.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import zenoh

from companion import scenario as scn
from companion.core import core as cc
from companion.core import roles
from companion.core.params import RoverParams
from companion.core.telemetry import RoverOdometry
from protocols import arbiter as arb
from protocols import frames, gate, ros2
from protocols.errors import RemoteProtocolError
from protocols.zenoh_keys import (
    KeyStyle,
    RmwAttachment,
    RoverKeys,
    RoverTopics,
    bridge_key,
    decode_rmw_attachment,
    encode_rmw_attachment,
    rmw_zenoh_key,
    rover_keys,
)
from sitl import rover as rover_plant
from sitl.loop import rover_leader_command

log = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000
UNMEASURED_VARIANCE = 1e6
"""Variance put on what odometry does not measure (z, roll, pitch, vz, wx, wy): the usual
diff_drive_controller ``*_covariance_diagonal`` convention."""
VARIANCE_FLOOR = 1e-6
"""Variance on what the SITL reports exactly (noise off): small but positive, so an EKF that
inverts the covariance does not divide by zero."""

REASON_STALE = "stale"
REASON_IGNORED_LEADER = "ignored_leader"
REASON_FENCED = "fenced"
REASON_NOT_FOLLOWING = "not_following"
_EPS_S = 1e-9


class HostLike(Protocol):
    """What the node needs of :class:`sitl.host.WorldHost`."""

    rover_cmd: Any

    def telemetry(self) -> tuple[Any, RoverOdometry]: ...

    def truth(self) -> Any: ...


@dataclasses.dataclass(frozen=True, kw_only=True)
class RoverNodeParams:
    """The rover node's configuration: wire, rates, deadline, frames."""

    style: KeyStyle = KeyStyle.BRIDGE
    """Key convention: zenoh-bridge-ros2dds (``bridge``) or ``rmw_zenoh``."""
    topics: RoverTopics = dataclasses.field(default_factory=RoverTopics)
    """Namespace, topic names and the cmd_vel type."""
    domain_id: int = 0
    """ROS_DOMAIN_ID (rmw_zenoh keys only)."""
    cmd_vel_timeout_s: float = 0.5
    """A command this old [s] is stale and the wheels stop (diff_drive_controller default)."""
    odom_rate_hz: float = 50.0
    """Odometry publication rate [Hz] (diff_drive_controller ``publish_rate`` default)."""
    range_rate_hz: float = 10.0
    """Obstacle range publication rate [Hz]."""
    publish_cmd_vel_out: bool = True
    """Publish the applied command on ``<cmd_vel>_out`` every tick."""
    clock_origin_ns: int = 0
    """ROS time [ns] at simulated time 0: 0 is Gazebo-style sim time; the standalone runner
    uses the wall clock's epoch time at start so stamps look like a real robot's."""
    odom_frame_id: str = "odom"
    base_frame_id: str = "base_link"
    position_sigma_m: float = 0.0
    """Standard deviation of the odometry position noise the host adds [m] (for the
    covariance; ``SensorNoiseParams.rover_position_m``)."""
    heading_sigma_rad: float = 0.0
    """Standard deviation of the odometry heading noise [rad]
    (``SensorNoiseParams.rover_heading_rad``)."""
    range_min_m: float = 0.05
    """``sensor_msgs/Range.min_range`` [m]."""
    range_max_m: float = 3.0
    """``max_range`` [m]: obstacles farther away read ``+inf``; the scenario's
    ``roles.detection_range_m`` when a scenario is given."""
    reject_log_period_s: float = 1.0
    """At most one log line per reject kind per this much simulated time [s]."""
    envelope: gate.Envelope = dataclasses.field(default_factory=gate.Envelope)
    """The semantic gate's envelope: a decoded cmd_vel beyond ``rover_max_linear_m_s`` /
    ``rover_max_angular_rad_s`` is refused (counted by its gate kind: ``speed``,
    ``yaw_rate``); non-finite ones the decoder refuses; non-planar components are ignored."""
    mission_start_s: float = 0.0
    """Simulated time at which the scenario's clock starts [s]: its role schedule and leader
    path run on ``now_s − mission_start_s`` and the rover only follows before it (a SITL run
    gives the companion the same start, so both sides agree on mission time)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "style", KeyStyle(self.style))
        for name in ("cmd_vel_timeout_s", "odom_rate_hz", "range_rate_hz", "range_min_m",
                     "range_max_m", "reject_log_period_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"RoverNodeParams.{name} must be finite and > 0, got {v!r}")
        for name in ("position_sigma_m", "heading_sigma_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"RoverNodeParams.{name} must be finite and >= 0, got {v!r}")
        if self.range_min_m >= self.range_max_m:
            raise ValueError("RoverNodeParams.range_min_m must be below range_max_m")

    @property
    def keys(self) -> RoverKeys:
        return rover_keys(self.style, self.topics, domain_id=self.domain_id)

    @property
    def cmd_vel_out_key(self) -> str:
        topic = f"{self.topics.cmd_vel}_out"
        if self.style is KeyStyle.BRIDGE:
            return bridge_key(self.topics.namespace, topic)
        return rmw_zenoh_key(self.domain_id, self.topics.namespace, topic, ros2.TWIST_STAMPED)

    def ros_topic(self, topic: str) -> str:
        """Fully qualified ROS name (``/ns/topic``), as ``ros2 bag`` lists it."""
        return "/" + "/".join(p for p in (self.topics.namespace, topic) if p)


@dataclasses.dataclass(frozen=True)
class Outgoing:
    """One sample to publish: which topic, its ROS name and type, the CDR bytes, the stamp."""

    topic: str
    """``odom``, ``obstacle_range``, ``cmd_vel_out`` or ``cmd_vel`` (the last only as a record
    of an accepted input; :class:`RoverNode` does not publish it)."""
    ros_name: str
    typename: str
    payload: bytes
    stamp_ns: int


def odom_covariances(p: RoverNodeParams, dt_s: float) -> tuple[tuple[float, ...],
                                                                tuple[float, ...]]:
    """(pose, twist) row-major 6×6 diagonal covariances of the SITL odometry.

    Pose (x, y, z, roll, pitch, yaw): σ_pos² on x, y and σ_yaw² on yaw (the host's telemetry
    noise, :data:`VARIANCE_FLOOR` when off); z, roll, pitch are not measured
    (:data:`UNMEASURED_VARIANCE`).  Twist (vx, vy, vz, wx, wy, wz): vx is the plant's speed
    (exact, floor); vy is zero by the non-holonomic constraint (floor); vz, wx, wy unmeasured;
    wz is a heading difference over ``dt_s`` so its variance is 2σ_yaw²/dt².
    """
    def diag(d: Sequence[float]) -> tuple[float, ...]:
        m = np.zeros((6, 6))
        m[np.diag_indices(6)] = d
        return tuple(float(v) for v in m.reshape(-1))

    var_pos = max(p.position_sigma_m ** 2, VARIANCE_FLOOR)
    var_yaw = max(p.heading_sigma_rad ** 2, VARIANCE_FLOOR)
    var_wz = odom_yaw_rate_variance(p, dt_s)
    u = UNMEASURED_VARIANCE
    pose = diag([var_pos, var_pos, u, u, u, var_yaw])
    twist = diag([VARIANCE_FLOOR, VARIANCE_FLOOR, u, u, u, var_wz])
    return pose, twist


def odom_yaw_rate_variance(p: RoverNodeParams, dt_s: float) -> float:
    """wz's variance [rad²/s²] in :func:`odom_covariances`: the one entry that depends on
    ``dt_s`` (so the covariances are the same bytes whenever it is the same float)."""
    return max(2.0 * p.heading_sigma_rad ** 2 / dt_s ** 2, VARIANCE_FLOOR)


def nearest_obstacle_range_m(xy_m: np.ndarray, obstacles: Sequence[scn.Obstacle]) -> float:
    """Distance [m] from ``xy_m`` (2,) ENU to the nearest obstacle's surface (≥ 0; inf if
    there is none)."""
    if not obstacles:
        return math.inf
    c = np.asarray([o.center_m for o in obstacles], dtype=float)
    r = np.asarray([o.radius_m for o in obstacles], dtype=float)
    d = np.linalg.norm(c - np.asarray(xy_m, float)[None, :2], axis=1) - r
    return float(max(d.min(), 0.0))


class CmdVelGate:
    """The newest accepted command and its deadline (diff_drive_controller's timeout).

    Pure: times are the caller's simulated seconds.  ``command(now)`` is the held (V, ω) while
    ``now − t_cmd < timeout`` and zero from ``t_cmd + timeout`` on.
    """

    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self._cmd = (0.0, 0.0)
        self._t_cmd: float | None = None

    def offer(self, forward_m_s: float, yaw_rate_rad_s: float, t_cmd_s: float,
              now_s: float) -> str | None:
        """Take a command timed ``t_cmd_s``; returns ``None`` if taken, else why not."""
        if now_s - t_cmd_s >= self.timeout_s - _EPS_S:
            return REASON_STALE
        if self._t_cmd is not None and t_cmd_s < self._t_cmd:
            return REASON_STALE   # older than the one held (reordered stamped commands)
        self._cmd = (forward_m_s, yaw_rate_rad_s)
        self._t_cmd = t_cmd_s
        return None

    def clear(self) -> None:
        self._cmd, self._t_cmd = (0.0, 0.0), None

    def deadline(self) -> float | None:
        """When the held command goes stale [s], or ``None`` if there is none."""
        return None if self._t_cmd is None else self._t_cmd + self.timeout_s

    def command(self, now_s: float) -> tuple[float, float]:
        dl = self.deadline()
        if dl is None or now_s >= dl - _EPS_S:
            return (0.0, 0.0)
        return self._cmd


class RoverCore:
    """The sans-I/O rover node (module docstring).

    ``host``: a :class:`sitl.host.WorldHost` or anything with a writable ``rover_cmd`` (2,)
    [V m/s, ω rad/s], ``telemetry() -> (_, RoverOdometry)`` and ``truth().rover_pose`` (3,).
    ``scenario`` gives the leader path, the obstacles and the role trigger (optional).
    """

    def __init__(self, host: HostLike, params: RoverNodeParams | None = None, *,
                 rover_params: RoverParams | None = None,
                 scenario: scn.Scenario | None = None) -> None:
        self.host = host
        self.params = params if params is not None else RoverNodeParams()
        self.rover_params = rover_params if rover_params is not None else RoverParams()
        self.scenario = scenario
        self.keys = self.params.keys
        self._core_params = cc.CoreParams(rover=self.rover_params)
        self._limits = rover_plant.command_limits(self.rover_params)
        self.gate = CmdVelGate(self.params.cmd_vel_timeout_s)
        self._leader_override: bool | None = False
        self.leader = False
        """Whether the rover led on the last tick."""
        self.accepted = 0
        """cmd_vel samples taken."""
        self.rejected: dict[str, int] = {}
        """Samples refused, per kind (the reason before its colon, or ``stale`` /
        ``ignored_leader``)."""
        self._log_at: dict[str, float] = {}
        self._unlogged: dict[str, int] = {}
        self._last_error: dict[str, str] = {}
        self._odom_due = 0.0
        self._range_due = 0.0
        self._prev_yaw: tuple[float, float] | None = None
        self._pending: list[Outgoing] = []
        self.ticks = 0
        self.participant: arb.Participant | None = None
        """The rover's arbiter side (arbiter mode), else None."""
        self.role: arb.Role | None = None
        """The participant's role at the last tick (arbiter mode)."""
        self.last_reply_s: float | None = None
        """Simulated time of the last arbiter reply taken in."""
        self.role_changes: list[tuple[float, arb.Role, int]] = []
        """(time, role, epoch) at every role change (arbiter mode)."""

    def use_arbiter(self, params: arb.ArbiterParams | None = None) -> arb.Participant:
        """Arbiter mode (module docstring); returns the participant."""
        if self.scenario is None:
            raise ValueError("arbiter mode needs a scenario (the path to drive when leading)")
        self.participant = arb.Participant(arb.Side.ROVER, params)
        self._leader_override = False
        return self.participant

    def arbiter_receive(self, payload: bytes, now_s: float) -> None:
        """One reply payload from the arbiter, taken in at tick ``now_s`` (never raises)."""
        if self.participant is not None:
            self.participant.receive_bytes(payload, now_s)
            self.last_reply_s = now_s

    def arbiter_step(self, now_s: float) -> None:
        """The participant's part of the tick at ``now_s`` [s] (obstacle → wants-lead, lease
        deadline, role), run ahead of :meth:`tick`, which then uses its result: lockstep's
        ``RoverNode.arbiter_ahead``. The same calls at the same time as within the tick, so
        the same decisions (a cmd_vel taken in between is fenced on ``role(now_s)``, which
        the deadline does not change)."""
        if self.participant is not None:
            self._role_ahead = (now_s, *self._arbiter_role(now_s))

    _role_ahead: tuple[float, bool, bool] | None = None

    @property
    def leads_ahead(self) -> bool:
        """:meth:`arbiter_step` ran for the coming tick and the rover leads in it."""
        return self._role_ahead is not None and self._role_ahead[1]

    def arbiter_outgoing(self, now_s: float) -> list[bytes]:
        """Request/release payloads to send as queries now (``now_s``: before sending)."""
        if self.participant is None:
            return []
        return self.participant.bytes_to_send(now_s)

    # --- inputs ------------------------------------------------------------------------------

    def set_leader(self, leader: bool | None) -> None:
        """``True``: drive the scenario path, ignore cmd_vel; ``False``: follow cmd_vel;
        ``None``: let the scenario's role trigger decide each tick (follower without one)."""
        self._leader_override = leader

    def ingest_cmd_vel(self, payload: bytes | bytearray | memoryview,
                       attachment: bytes | None, now_s: float) -> str | None:
        """Offer one cmd_vel sample received by tick ``now_s``.

        Returns ``None`` if accepted, else the reject kind.  Never raises for anything the peer
        sent: a bad payload is counted and (rate-limited) logged.
        """
        key = self.keys.cmd_vel
        try:
            if self.keys.needs_attachment:
                decode_rmw_attachment(attachment, key)
            if self.params.topics.cmd_vel_type == ros2.TWIST_STAMPED:
                stamped = ros2.decode_twist_stamped(payload, key)
                twist = stamped.twist
                t_cmd = now_s
                if stamped.stamp_ns != 0:
                    t_cmd = min(now_s, (stamped.stamp_ns - self.params.clock_origin_ns) / NS_PER_S)
            else:
                twist = ros2.decode_twist(payload, key)
                t_cmd = now_s
        except RemoteProtocolError as e:
            return self._reject(e.reason.split(":", 1)[0], str(e), now_s)
        refused = gate.check_twist(self.params.envelope, twist.linear_flu_m_s,
                                   twist.angular_flu_rad_s, planar=False)
        if refused is not None:
            return self._reject(refused.kind.value, f"{key}: {refused.reason}", now_s)
        if self.leader:
            return self._reject(REASON_IGNORED_LEADER, "cmd_vel while leading", now_s,
                                warn=False)
        if self.participant is not None:
            why = self._fence(attachment, now_s)
            if why is not None:
                return self._reject(why, f"{key}: refused by the arbiter's fencing "
                                    f"(epoch {self.participant.epoch}, role "
                                    f"{self.participant.role(now_s).value})", now_s,
                                    warn=False)
        v, w = twist.linear_flu_m_s[0], twist.angular_flu_rad_s[2]
        why = self.gate.offer(v, w, t_cmd, now_s)
        if why is not None:
            return self._reject(why, f"{key}: command {now_s - t_cmd:.3f} s old", now_s)
        self.accepted += 1
        self._pending.append(Outgoing("cmd_vel", self.params.ros_topic(self.params.topics.cmd_vel),
                                      self.params.topics.cmd_vel_type, bytes(payload),
                                      self.stamp_ns(now_s)))
        return None

    def _fence(self, attachment: bytes | None, now_s: float) -> str | None:
        p = self.participant
        assert p is not None
        tag = None
        if attachment is not None and not self.keys.needs_attachment:
            try:
                msg = arb.decode(attachment)
            except RemoteProtocolError:
                msg = None
            tag = msg if isinstance(msg, arb.EpochTag) else None
        if tag is None:
            return None if p.role(now_s) is arb.Role.FOLLOW else REASON_NOT_FOLLOWING
        stamp = p.local_time_of(tag.stamp_s)
        if stamp is None or not p.accept_command(tag.epoch, stamp, now_s):
            return REASON_FENCED
        return None

    def _reject(self, kind: str, detail: str, now_s: float, *, warn: bool = True) -> str:
        self.rejected[kind] = self.rejected.get(kind, 0) + 1
        self._unlogged[kind] = self._unlogged.get(kind, 0) + 1
        self._last_error[kind] = detail
        last = self._log_at.get(kind)
        if last is None or now_s - last >= self.params.reject_log_period_s - _EPS_S:
            n = self._unlogged.pop(kind)
            (log.warning if warn else log.info)(
                "cmd_vel rejected (%s) ×%d since last report, %d in all; latest: %s",
                kind, n, self.rejected[kind], detail)
            self._log_at[kind] = now_s
        return kind

    # --- the tick ----------------------------------------------------------------------------

    def stamp_ns(self, now_s: float) -> int:
        """The rover's ROS clock at simulated time ``now_s`` [ns]."""
        return self.params.clock_origin_ns + round(now_s * NS_PER_S)

    def _scenario_leads(self, now_s: float, xy_m: np.ndarray) -> bool:
        sc = self.scenario
        t_mission = now_s - self.params.mission_start_s
        if sc is None or t_mission < 0.0:
            return False
        if sc.roles.trigger == "schedule":
            role = roles.scheduled_role(t_mission, sc.roles.switch_times_s, sc.roles.initial_role,
                                        1)
        else:
            role = roles.obstacle_role(scn.obstacle_detected(xy_m[None], sc))
        return bool(np.asarray(role).reshape(-1)[0] == roles.ROVER_LEADS)

    def _arbiter_role(self, now_s: float) -> tuple[bool, bool]:
        """(leader, hold) from the participant, after telling it whether an obstacle is seen."""
        p, sc = self.participant, self.scenario
        assert p is not None and sc is not None
        wants = False
        if sc.obstacles:
            true_xy = np.asarray(self.host.truth().rover_pose, float)[:2]
            wants = bool(scn.obstacle_detected(true_xy[None], sc)[0])
        p.set_wants_lead(wants, now_s)
        p.handle_deadline(now_s)
        role = p.role(now_s)
        if role is not self.role:
            self.role_changes.append((now_s, role, p.epoch))
            log.info("event=role side=rover role=%s epoch=%d t_sim=%.3f mission_t=%.3f "
                     "last_reply_t_sim=%s wants_lead=%s accepted=%d ignored_leader=%d",
                     role.value, p.epoch, now_s, now_s - self.params.mission_start_s,
                     "-" if self.last_reply_s is None else f"{self.last_reply_s:.3f}", wants,
                     self.accepted, self.rejected.get(REASON_IGNORED_LEADER, 0))
            if role is arb.Role.HOLD:
                self.gate.clear()
            self.role = role
        return role is arb.Role.LEAD, role is arb.Role.HOLD

    def deadline(self) -> float | None:
        """When the held cmd_vel goes stale [s] (``None`` if there is none)."""
        return self.gate.deadline()

    def tick(self, now_s: float) -> list[Outgoing]:
        """One control tick at simulated time ``now_s`` [s]: choose and write the wheel
        command to ``host.rover_cmd``, and return what to publish (and record)."""
        odom, xy, yaw, speed = self._sensed()
        override = self._leader_override
        hold = False
        ahead, self._role_ahead = self._role_ahead, None
        if self.participant is not None and ahead is not None and ahead[0] == now_s:
            leader, hold = ahead[1], ahead[2]   # arbiter_step ran for this tick
        elif self.participant is not None:
            leader, hold = self._arbiter_role(now_s)
        else:
            leader = self._scenario_leads(now_s, xy) if override is None else override
        if leader and self.scenario is None:
            raise RuntimeError("leader mode needs a scenario (the path to drive)")
        if leader and not self.leader:
            self.gate.clear()
        self.leader = leader
        if leader:
            assert self.scenario is not None
            t_mission = now_s - self.params.mission_start_s
            p, v = self.scenario.rover_path.at(max(0.0, t_mission))
            if t_mission < 0.0:   # before the mission: wait at the path's start (sitl.loop too)
                v = np.zeros_like(v)
            lc = rover_leader_command(odom, p, v, self._core_params)
            cmd_v, cmd_w = float(lc[0, 0]), float(lc[0, 1])
        elif hold:
            cmd_v, cmd_w = 0.0, 0.0
        else:
            cmd_v, cmd_w = (float(c) for c in self.gate.command(now_s))
        cmd_v, cmd_w = rover_plant.clamp_command_1(cmd_v, cmd_w, self._limits)
        self.host.rover_cmd = np.array([cmd_v, cmd_w])

        out, self._pending = self._pending, []
        stamp = self.stamp_ns(now_s)
        if now_s >= self._odom_due - _EPS_S:
            prepared, self._prepared = self._prepared, None
            if prepared is not None and prepared[0] == now_s:
                if not prepared[3]:   # else the caller published it when it was prepared
                    out.append(prepared[1])
                self._prev_yaw = prepared[2]   # what building it would have left
            else:
                out.append(self._odometry(now_s, stamp, xy, yaw, speed))
            self._odom_due = _next_due(self._odom_due, now_s, 1.0 / self.params.odom_rate_hz)
        if now_s >= self._range_due - _EPS_S:
            out.append(self._range(stamp, xy))
            self._range_due = _next_due(self._range_due, now_s, 1.0 / self.params.range_rate_hz)
        if self.params.publish_cmd_vel_out:
            applied = ros2.TwistStampedCmd(
                stamp_ns=stamp, frame_id=self.params.base_frame_id,
                twist=ros2.TwistCmd.planar(cmd_v, cmd_w))
            out.append(Outgoing("cmd_vel_out",
                                self.params.ros_topic(f"{self.params.topics.cmd_vel}_out"),
                                ros2.TWIST_STAMPED, ros2.encode_twist_stamped(applied), stamp))
        self.ticks += 1
        return out

    def prepare(self, now_s: float, *, sent: bool = False) -> Outgoing | None:
        """Build (and encode) the odometry sample of the tick at ``now_s`` [s] ahead of its
        :meth:`tick`, from the world state the host holds now -- the state that tick reports
        (the serve loop calls this while the client computes, right after integrating), and
        return it. The tick publishes it unchanged -- or, with ``sent``, leaves it out of what
        it returns: the caller published it already (lockstep: ahead of its tick). Nothing
        happens (None) if it is not due; a sample prepared for another time is not used."""
        if now_s < self._odom_due - _EPS_S:
            return None
        _, xy, yaw, speed = self._sensed()
        before = self._prev_yaw
        sample = self._odometry(now_s, self.stamp_ns(now_s), xy, yaw, speed)
        self._prepared = (now_s, sample, self._prev_yaw, sent)
        self._prev_yaw = before   # the tick that publishes it moves the yaw-rate state on
        return sample

    _prepared: tuple[float, Outgoing, tuple[float, float] | None, bool] | None = None

    def _sensed(self) -> tuple[Any, np.ndarray, float, float]:
        """The host's rover odometry now: (sample, position xy [m], yaw [rad], speed [m/s])."""
        _, odom = self.host.telemetry()
        return (odom, np.asarray(odom.pos_m, float).reshape(-1)[:2],
                float(np.asarray(odom.yaw_rad).reshape(-1)[0]),
                float(np.asarray(odom.speed_m_s).reshape(-1)[0]))

    def _odometry(self, now_s: float, stamp: int, xy: np.ndarray, yaw: float,
                  speed: float) -> Outgoing:
        period = 1.0 / self.params.odom_rate_hz
        if self._prev_yaw is None or now_s <= self._prev_yaw[0]:
            wz, dt = 0.0, period
        else:
            dt = now_s - self._prev_yaw[0]
            wz = frames.wrap_pi(yaw - self._prev_yaw[1]) / dt
        self._prev_yaw = (now_s, yaw)
        # the covariances depend on dt only through wz's variance: rebuilt when that changes
        # (dt, a difference of stamps, changes in its last bits from tick to tick at 50 Hz;
        # the variance is the floor whatever dt with the heading noise off)
        var_wz = odom_yaw_rate_variance(self.params, dt)
        if self._cov is None or self._cov[0] != var_wz:
            self._cov = (var_wz, odom_covariances(self.params, dt))
        pose_cov, twist_cov = self._cov[1]
        half = 0.5 * yaw   # frames.yaw_enu_to_quat_enu_flu on a float (libm's cos/sin: numpy's)
        q = (math.cos(half), 0.0, 0.0, math.sin(half))
        msg = ros2.OdometryMsg(
            stamp_ns=stamp, frame_id=self.params.odom_frame_id,
            child_frame_id=self.params.base_frame_id,
            position_enu_m=(float(xy[0]), float(xy[1]), 0.0),
            orientation_enu_flu_wxyz=q,   # floats already (OdometryMsg coerces without numpy)
            linear_flu_m_s=(speed, 0.0, 0.0), angular_flu_rad_s=(0.0, 0.0, wz),
            pose_covariance=pose_cov, twist_covariance=twist_cov)
        return Outgoing("odom", self.params.ros_topic(self.params.topics.odom), ros2.ODOMETRY,
                        ros2.encode_odometry(msg), stamp)

    _cov: tuple[float, tuple[tuple[float, ...], tuple[float, ...]]] | None = None

    def _range(self, stamp: int, odom_xy: np.ndarray) -> Outgoing:
        obstacles = self.scenario.obstacles if self.scenario is not None else ()
        if obstacles:
            # The sensor sees the real obstacles from where the rover really is.
            xy = np.asarray(self.host.truth().rover_pose, float)[:2]
        else:
            xy = odom_xy
        d = nearest_obstacle_range_m(xy, obstacles)
        p = self.params
        reading = math.inf if d > p.range_max_m else (-math.inf if d < p.range_min_m else d)
        msg = ros2.RangeMsg(stamp_ns=stamp, frame_id=p.base_frame_id,
                            radiation_type=ros2.RadiationType.INFRARED,
                            field_of_view_rad=2.0 * math.pi, min_range_m=p.range_min_m,
                            max_range_m=p.range_max_m, range_m=reading)
        return Outgoing("obstacle_range", p.ros_topic(p.topics.obstacle_range), ros2.RANGE,
                        ros2.encode_range(msg), stamp)


def _next_due(due: float, now_s: float, period: float) -> float:
    nxt = due + period
    # Fell more than a period behind (a slow tick): restart the grid from now, no burst.
    return nxt if nxt > now_s + _EPS_S else now_s + period


# --- rosbag2 recording -----------------------------------------------------------------------


def offered_qos() -> Any:
    """The QoS the rover's publishers offer, as ``ros2 bag`` records it: reliable, volatile,
    keep-last 10 (rclcpp's default profile, what diff_drive_controller's odom uses), no
    deadline / lifespan (rmw's "infinite" duration)."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    infinite = QosTime(sec=9223372036, nsec=854775807)
    return Qos(history=QosHistory.KEEP_LAST, depth=10, reliability=QosReliability.RELIABLE,
               durability=QosDurability.VOLATILE, deadline=infinite, lifespan=infinite,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=infinite,
               avoid_ros_namespace_conventions=False)


class BagRecorder:
    """The rover's topics as a rosbag2 (MCAP, metadata version 9) via rosbags' Writer.

    ``path`` is the bag directory; it must not exist yet (as with ``ros2 bag record -o``).
    Connections are added on the first message of each topic.  Timestamps are the rover's
    ROS clock at the tick that sent (or, for ``cmd_vel``, took in) the message.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._writer: Any = None
        self._conns: dict[str, Any] = {}
        self.counts: dict[str, int] = {}

    def open(self) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()

    def write(self, o: Outgoing) -> None:
        if self._writer is None:
            return
        conn = self._conns.get(o.ros_name)
        if conn is None:
            conn = self._writer.add_connection(o.ros_name, o.typename,
                                               typestore=ros2.typestore(),
                                               offered_qos_profiles=[offered_qos()])
            self._conns[o.ros_name] = conn
        self._writer.write(conn, o.stamp_ns, o.payload)
        self.counts[o.ros_name] = self.counts.get(o.ros_name, 0) + 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


# --- the Zenoh adapter -----------------------------------------------------------------------


class RoverNode:
    """The SITL rover on a Zenoh session: :class:`RoverCore` plus sockets.

    Integration contract (for ``skyleash-sitl serve`` or any tick-driven loop):

    - Construct with the :class:`sitl.host.WorldHost` the loop owns, and either a
      :class:`zenoh.Config` (the node opens and closes its own session; build it with
      :func:`companion.zenoh_config.build_config`) or an open :class:`zenoh.Session` (shared;
      the node declares its entities on it and leaves it open).  Construction does no I/O.
    - ``open()`` (or ``with node:``) once before the first tick: opens the session, declares
      the liveliness token ``<namespace>/alive``, the cmd_vel subscriber and the publishers,
      and opens the rosbag2 if ``record_dir`` is set.
    - Call ``tick(now_s)`` once per control tick from the loop's single thread, with the
      **simulated** time [s] (monotonic, starting near 0), *before* ``host.advance(dt)``:
      it drains the cmd_vel samples received since the previous tick (never blocks), writes
      ``host.rover_cmd``, and publishes odom / range / cmd_vel_out when due.  The node never
      advances the world and never reads the wall clock; odom at 50 Hz needs ticks of at
      most 20 ms.  ``host.telemetry()`` is called once per tick.
    - ``set_leader(True | False | None)`` switches leader mode between ticks;
      ``use_arbiter()`` before ``open()`` hands it to the role arbiter (module docstring).
    - ``close()`` (or leaving the ``with``) undeclares everything — subscribers see the
      liveliness token's DELETE — and closes the bag.  Idempotent.
    - ``accepted`` / ``rejected`` / ``core`` expose the counters and the sans-I/O core.
    """

    def __init__(self, host: HostLike, link: zenoh.Config | zenoh.Session,
                 params: RoverNodeParams | None = None, *,
                 rover_params: RoverParams | None = None,
                 scenario: scn.Scenario | None = None,
                 record_dir: str | Path | None = None,
                 ring_capacity: int = 64, cmd_vel_out_on_wire: bool = True) -> None:
        self.core = RoverCore(host, params, rover_params=rover_params, scenario=scenario)
        if not cmd_vel_out_on_wire and record_dir is None:
            raise ValueError("cmd_vel_out off the wire needs a record_dir (it would go "
                             "nowhere)")
        self.cmd_vel_out_on_wire = cmd_vel_out_on_wire
        """Publish ``<cmd_vel>_out`` on Zenoh (with ``publish_cmd_vel_out``); False (serve
        ``--cmd-vel-out record``): into the bag only -- one Zenoh put a tick less for the
        serve loop (~25 µs), for a run whose only reader of it is the recording."""
        self._link = link
        self._ring_capacity = ring_capacity
        self._recorder = BagRecorder(record_dir) if record_dir is not None else None
        self._session: zenoh.Session | None = None
        self._own_session = False
        self._token: Any = None
        self._sub: Any = None
        self._pubs: dict[str, Any] = {}
        self._seq: dict[str, int] = {}
        self._gid: dict[str, bytes] = {}
        self._replies: collections.deque[bytes] = collections.deque(maxlen=64)
        self._gets: list[Any] = []
        """The FIFO channels of the arbiter polls in flight (:meth:`_drain_replies`)."""
        self._deferred = []
        self._unrecorded = []
        self._cmd_in: collections.deque[tuple[bytes, bytes | None]] = collections.deque(
            maxlen=256)
        self.query_timeout_s = 0.25
        """Wall-clock timeout of one arbiter ``get`` [s] (a lost reply is a lost poll)."""
        self.queries = 0
        self.query_errors = 0

    @property
    def params(self) -> RoverNodeParams:
        return self.core.params

    @property
    def accepted(self) -> int:
        return self.core.accepted

    @property
    def rejected(self) -> dict[str, int]:
        return dict(self.core.rejected)

    @property
    def session(self) -> zenoh.Session | None:
        return self._session

    def set_leader(self, leader: bool | None) -> None:
        self.core.set_leader(leader)

    def use_arbiter(self, params: arb.ArbiterParams | None = None) -> arb.Participant:
        """Arbiter mode (module docstring): the rover's participant polls ``<ns>/arbiter``."""
        return self.core.use_arbiter(params)

    def _drain_replies(self) -> None:
        """Take in what the polls in flight got so far: each poll's replies wait in its own
        FIFO channel until the loop's thread reads them here -- no Python callback on Zenoh's
        thread, which cost the poll 140 µs more on the caller (a ``get`` with a callback:
        ~230 µs a call, with a channel ~90 µs, two sessions on loopback) and the GIL on
        every reply. A channel closes when its query is done (replied, or timed out); what
        it holds stays readable after (a RingChannel drops it then: not usable here)."""
        if not self._gets:
            return
        live = []
        for rx in self._gets:
            try:
                while (reply := rx.try_recv()) is not None:
                    ok = reply.ok
                    if ok is None:
                        self.query_errors += 1
                    else:
                        self._replies.append(ok.payload.to_bytes())
                    self.replies_in += 1
            except zenoh.ZError:   # "empty and closed": this poll is done
                continue
            live.append(rx)
        self._gets = live

    replies_in = 0
    """Replies (or errors) received from the arbiter."""

    def prepare(self, now_s: float) -> None:
        """:meth:`RoverCore.prepare` (the serve loop's ``preparers``); with
        :attr:`early_odometry`, the sample is published now; with :attr:`arbiter_ahead`, the
        arbiter participant's part of the tick runs now and its polls go out."""
        sample = self.core.prepare(now_s, sent=self.early_odometry)
        if sample is not None and self.early_odometry:
            self._publish([sample], record=False)
            self._unrecorded.append(sample)   # recorded in flush(), in stamp order
        if self.arbiter_ahead and self.core.participant is not None:
            self._take_replies(now_s)
            self.core.arbiter_step(now_s)
            self._queries(now_s)

    arbiter_ahead = False
    """Run the arbiter participant's part of each tick (replies taken in, role, polls sent)
    in :meth:`prepare`, when the world has been integrated to the tick's time, instead of in
    the tick. Lockstep only (the serve loop sets it with ``--lockstep``): the polls then go
    out while the client still computes the tick before, and their answers -- which the
    serve loop awaits before the tick's burst -- are usually in by then, where a poll sent
    in the tick cost a Zenoh round trip on the loop's critical path (on ~1 tick in 5). The
    same calls at the same simulated time, so the same decisions; the client answers a poll
    only between ticks (``companion.arbiter_link.ArbiterRoles.defer_queries``), so it takes
    effect at the tick it was sent for."""

    def _take_replies(self, now_s: float) -> None:
        self._drain_replies()
        while self._replies:
            self.core.arbiter_receive(self._replies.popleft(), now_s)

    early_odometry = False
    """Publish each odometry sample as soon as it is built -- after the world is integrated to
    its time, a tick ahead of the tick that reports it -- instead of in that tick. Lockstep
    only (the serve loop sets it with ``--lockstep``): the sample, stamped with the simulated
    time of its state, is then already at the client when the tick's MAVLink burst comes,
    instead of trailing it by Zenoh's delivery (0.1-0.3 ms here, which the client waited
    out every tick). A lockstep client pairs it with the tick by its stamp
    (``companion.runtime``); in real time it would come one period early, so it stays off."""

    def _take_cmd_vel(self) -> None:
        if self._sub is not None:
            while (sample := self._sub.try_recv()) is not None:
                att = sample.attachment
                self._cmd_in.append((sample.payload.to_bytes(),
                                     None if att is None else att.to_bytes()))

    def awaiting_cmd_vel(self) -> int:
        """1 while the tick's cmd_vel has not come yet from a commander that sent one every
        tick so far (lockstep: the serve loop waits for it, bounded, as for the arbiter's
        replies -- so the wheels take each answer in at the same tick whatever the wall-clock
        speed), else 0. Samples taken here are handed to the core by the next :meth:`tick`."""
        if not self._cmd_each_tick:
            return 0
        self._take_cmd_vel()
        if self._cmd_in or self._lead_granted():
            return 0
        return 1

    _cmd_each_tick = False

    def _lead_granted(self) -> bool:
        """A reply not taken in yet grants the rover the lead: the companion has stopped
        commanding it (the tick's cmd_vel will not come; one taken now would be refused as
        the leader's anyway), so the serve loop does not wait for it in vain. With
        :attr:`arbiter_ahead` the reply has been taken in already: the participant's role for
        the tick says it."""
        if self.arbiter_ahead:   # replies still queued now are for the tick after
            return self.core.leads_ahead
        self._drain_replies()
        for payload in self._replies:
            try:
                msg = arb.decode(payload)
            except RemoteProtocolError:
                continue
            if isinstance(msg, arb.Reply) and msg.to is arb.Side.ROVER \
                    and msg.leader is arb.Leader.ROVER:
                return True
        return False

    def awaiting_replies(self) -> int:
        """Polls of the latest tick without their reply yet (one arbiter answers each; an
        older poll that never got one -- a lost query, a dead arbiter -- is not waited for)."""
        self._drain_replies()
        return max(0, self._tick_queries - (self.replies_in - self._replies_before))

    _tick_queries = 0
    _replies_before = 0

    def open(self) -> RoverNode:
        if self._session is not None:
            return self
        if isinstance(self._link, zenoh.Session):
            self._session, self._own_session = self._link, False
        else:
            self._session, self._own_session = zenoh.open(self._link), True
        try:
            s = self._session
            keys = self.core.keys
            self._token = s.liveliness().declare_token(keys.alive)
            self._sub = s.declare_subscriber(
                keys.cmd_vel, zenoh.handlers.RingChannel(self._ring_capacity))
            topic_keys = {"odom": keys.odom, "obstacle_range": keys.obstacle_range}
            if self.params.publish_cmd_vel_out and self.cmd_vel_out_on_wire:
                topic_keys["cmd_vel_out"] = self.params.cmd_vel_out_key
            zid = str(s.info.zid()).encode()
            for topic, key in topic_keys.items():
                # express: sent at once, not held for a batch (put ~15 µs instead of ~32
                # on the caller, delivery ~30 µs sooner: two sessions on loopback); the
                # companion pairs each tick with its odometry
                self._pubs[topic] = s.declare_publisher(
                    key, encoding=zenoh.Encoding.APPLICATION_CDR,
                    reliability=zenoh.Reliability.RELIABLE,
                    congestion_control=zenoh.CongestionControl.DROP,
                    priority=zenoh.Priority.DATA, express=True)
                self._seq[topic] = 0
                self._gid[topic] = hashlib.blake2b(zid + key.encode(), digest_size=16).digest()
            if self._recorder is not None:
                self._recorder.open()
        except BaseException:
            self.close()
            raise
        log.info("rover node up: alive=%s cmd_vel=%s odom=%s (%s)", keys.alive, keys.cmd_vel,
                 keys.odom, keys.style.value)
        return self

    def __enter__(self) -> RoverNode:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for pub in self._pubs.values():
            _quietly(pub.undeclare)
        self._pubs.clear()
        if self._sub is not None:
            _quietly(self._sub.undeclare)
            self._sub = None
        if self._token is not None:
            _quietly(self._token.undeclare)
            self._token = None
        if self._session is not None and self._own_session:
            _quietly(self._session.close)
        self._session = None
        if self._recorder is not None:
            for o in self._unrecorded:   # published by the last tick, not flushed
                self._recorder.write(o)
            self._unrecorded = []
            self._recorder.close()

    def take_inputs(self, now_s: float) -> None:
        """Take in the tick's cmd_vel samples, received so far, for the :meth:`tick` at
        ``now_s`` [s], which then takes no more: the lockstep serve loop calls this before
        the tick's MAVLink burst and the tick after it (:attr:`drive_after_burst`), so the
        tick's wheel command -- needed only when the world is next integrated -- is worked
        out while the client computes, and takes the same samples it did before the burst
        (after it, the client's answer to this very tick may be in already)."""
        self._take_cmd_vel()
        self._inputs_at = now_s

    _inputs_at: float | None = None

    drive_after_burst = False
    """Lockstep (the serve loop sets it with ``--lockstep``): :meth:`take_inputs` is the serve
    loop's ticker, before the burst, and :meth:`tick` its first late ticker, after it."""

    def tick(self, now_s: float) -> None:
        """One control tick at simulated time ``now_s`` (class docstring)."""
        if not self.arbiter_ahead:
            self._take_replies(now_s)
        if self._inputs_at != now_s:   # else take_inputs took them for this tick
            self._take_cmd_vel()
        self._inputs_at = None
        got = bool(self._cmd_in)
        while self._cmd_in:
            payload, att = self._cmd_in.popleft()
            self.core.ingest_cmd_vel(payload, att, now_s)
        outs = self.core.tick(now_s)
        # a follower's commander has answered every tick (the serve loop then waits for the
        # answer, as for the arbiter's replies: awaiting_cmd_vel); one tick without, or
        # leading from this tick on (nobody commands a leader), and it is not waited for
        # until one comes again
        self._cmd_each_tick = got and not self.core.leader
        if self.defer_extras:   # odometry now, the rest in flush() (after the MAVLink burst)
            self._deferred += [o for o in outs if o.topic != "odom"]
            outs = [o for o in outs if o.topic == "odom"]
            self._publish(outs, record=False)
            self._unrecorded += outs   # recorded in flush(), off the critical path
        else:
            self._publish(outs)
        # the arbiter's polls before the MAVLink burst (in lockstep a tick ahead, in
        # prepare: arbiter_ahead): the serve loop holds the burst until their replies are in
        # (awaiting_replies), so the companion has answered them before its tick, and a
        # handover lasts the same simulated time whatever the wall-clock speed
        if not self.arbiter_ahead:
            self._queries(now_s)

    defer_extras = False
    """Publish only the odometry in :meth:`tick`, the other samples in :meth:`flush` (the
    serve loop calls it after the tick's MAVLink burst, so that they overlap the companion's
    compute instead of delaying its inputs)."""
    _deferred: list[Outgoing]
    _unrecorded: list[Outgoing]

    def flush(self, now_s: float) -> None:
        """What :meth:`tick` deferred (see :attr:`defer_extras`): the other samples published,
        and the odometry it published recorded."""
        if self._recorder is not None:
            for o in self._unrecorded:
                self._recorder.write(o)
        self._unrecorded = []
        outs, self._deferred = self._deferred, []
        self._publish(outs)

    def _publish(self, outs: list[Outgoing], *, record: bool = True) -> None:
        for o in outs:
            pub = self._pubs.get(o.topic)
            if pub is not None:
                if self.core.keys.needs_attachment:
                    self._seq[o.topic] += 1
                    att = encode_rmw_attachment(RmwAttachment(
                        sequence_number=self._seq[o.topic], source_timestamp_ns=o.stamp_ns,
                        gid=self._gid[o.topic]))
                    pub.put(o.payload, attachment=att)
                else:
                    pub.put(o.payload)
            if record and self._recorder is not None:
                self._recorder.write(o)

    def _queries(self, now_s: float) -> None:
        self._tick_queries, self._replies_before = 0, self.replies_in
        if self._session is not None:
            for q in self.core.arbiter_outgoing(now_s):   # now_s was read before sending
                self.queries += 1
                try:
                    self._gets.append(self._session.get(
                        self.core.keys.arbiter, zenoh.handlers.FifoChannel(REPLY_CAPACITY),
                        payload=q, express=True,
                        timeout=self.query_timeout_s,
                        consolidation=zenoh.ConsolidationMode.NONE))
                    self._tick_queries += 1
                except Exception as e:   # a failed poll is a lost poll; the lease decides
                    self.query_errors += 1
                    log.debug("arbiter get failed: %s", e)


REPLY_CAPACITY = 16
"""Replies one arbiter poll's FIFO channel holds until the node's thread reads them (one
arbiter answers one; more repliers on the key -- a second arbiter, a rogue one -- fill it,
and Zenoh's receive then waits for the node's next tick to make room: the rover's cmd_vel
comes late, and its 0.5 s deadline stops it)."""


def _quietly(fn: Any) -> None:
    # Teardown must go on after one entity fails to undeclare (e.g. a session already closed).
    try:
        fn()
    except Exception as e:
        log.debug("ignored during close: %s", e)


__all__ = ["BagRecorder", "CmdVelGate", "HostLike", "Outgoing", "RoverCore", "RoverNode",
           "RoverNodeParams", "nearest_obstacle_range_m", "odom_covariances",
           "odom_yaw_rate_variance", "offered_qos"]
