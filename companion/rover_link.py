"""The companion's Zenoh adapter to the rover: odometry and liveliness in, cmd_vel out.

Thin (STYLE rule 8): Zenoh callbacks never run our code — the odometry subscriber and the
liveliness subscriber hand samples to ``RingChannel``\\ s that :meth:`RoverLink.poll` drains with
``try_recv()`` once per tick. Payloads are decoded by :mod:`protocols.ros2`; a bad sample is
counted by kind (``RemoteProtocolError.reason``), never raised.

Keys come from :func:`protocols.zenoh_keys.rover_keys` (zenoh-bridge-ros2dds style by default;
rmw_zenoh with its 33-byte attachment on every cmd_vel as an option), so the same process talks
to ``skyleash-sitl rover`` and to a real ROS 2 rover (docs/companion.md).

Odometry → :class:`companion.core.telemetry.RoverOdometry`: pose in the ENU ``odom`` frame,
heading from the quaternion (:func:`protocols.frames.quat_enu_flu_to_yaw_enu`), forward speed
``twist.linear.x`` (FLU). The liveliness token ``<ns>/alive`` is watched with ``history=True``,
so a token that existed before we subscribed counts as present.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import logging
import time
from typing import Any

import numpy as np
import zenoh

from companion.core.telemetry import RoverOdometry
from protocols import frames, ros2
from protocols.errors import RemoteProtocolError
from protocols.zenoh_keys import RmwAttachment, RoverKeys, encode_rmw_attachment

log = logging.getLogger("skyleash.companion.rover")


@dataclasses.dataclass(frozen=True)
class OdomSample:
    odom: RoverOdometry
    stamp_ns: int
    t_s: float
    """Receive time on the caller's clock [s]."""


class RoverLink:
    """One Zenoh session to one rover (module docstring)."""

    def __init__(self, conf: zenoh.Config, keys: RoverKeys, *,
                 cmd_vel_type: str = ros2.TWIST, ring_capacity: int = 16) -> None:
        if cmd_vel_type not in (ros2.TWIST, ros2.TWIST_STAMPED):
            raise ValueError(f"cmd_vel_type must be Twist or TwistStamped, got {cmd_vel_type!r}")
        self._conf = conf
        self.keys = keys
        self.cmd_vel_type = cmd_vel_type
        self._cap = ring_capacity
        self._session: zenoh.Session | None = None
        self._odom_sub: Any = None
        self._alive_sub: Any = None
        self._pub: Any = None
        self._seq = 0
        self._gid = b"\0" * 16
        self.odom: OdomSample | None = None
        self.recent: collections.deque[OdomSample] = collections.deque(maxlen=ring_capacity)
        """The last decoded odometry samples, oldest first (:meth:`at_stamp`)."""
        self.alive = False
        self.alive_changed_s: float | None = None
        self.rejected: dict[str, int] = {}
        self.published = 0
        self.last_cmd: tuple[float, float] | None = None

    def open(self) -> RoverLink:
        s = zenoh.open(self._conf)
        self._session = s
        try:
            self._odom_sub = s.declare_subscriber(self.keys.odom,
                                                  zenoh.handlers.RingChannel(self._cap))
            self._alive_sub = s.liveliness().declare_subscriber(
                self.keys.alive, zenoh.handlers.RingChannel(self._cap), history=True)
            # cmd_vel is latency-critical and superseded by the next one: express, real-time
            # priority, drop rather than block the control tick (docs/rover-zenoh.md, QoS).
            self._pub = s.declare_publisher(
                self.keys.cmd_vel, encoding=zenoh.Encoding.APPLICATION_CDR,
                reliability=zenoh.Reliability.RELIABLE,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.REAL_TIME, express=True)
            self._gid = hashlib.blake2b(str(s.info.zid()).encode() + self.keys.cmd_vel.encode(),
                                        digest_size=16).digest()
        except BaseException:
            self.close()
            raise
        log.info("rover link: odom=%s alive=%s cmd_vel=%s (%s)", self.keys.odom, self.keys.alive,
                 self.keys.cmd_vel, self.keys.style.value)
        return self

    def close(self) -> None:
        for ent in (self._pub, self._odom_sub, self._alive_sub):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception as e:   # teardown goes on when one entity is already gone
                    log.debug("ignored during close: %s", e)
        self._pub = self._odom_sub = self._alive_sub = None
        if self._session is not None:
            try:
                self._session.close()  # type: ignore[no-untyped-call]
            except Exception as e:
                log.debug("ignored during close: %s", e)
            self._session = None

    def __enter__(self) -> RoverLink:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _reject(self, e: RemoteProtocolError) -> None:
        kind = e.reason.split(":", 1)[0]
        self.rejected[kind] = self.rejected.get(kind, 0) + 1

    def poll(self, now: float) -> None:
        """Drain the rings: newest odometry, liveliness PUT/DELETE."""
        if self._alive_sub is not None:
            while (sample := self._alive_sub.try_recv()) is not None:
                alive = sample.kind == zenoh.SampleKind.PUT
                if alive != self.alive:
                    self.alive, self.alive_changed_s = alive, now
                    log.info("rover liveliness %s: %s", "PUT" if alive else "DELETE",
                             sample.key_expr)
        if self._odom_sub is not None:
            while (sample := self._odom_sub.try_recv()) is not None:
                try:
                    msg = ros2.decode_odometry(sample.payload.to_bytes(), self.keys.odom)
                except RemoteProtocolError as e:
                    self._reject(e)
                    continue
                yaw = float(frames.quat_enu_flu_to_yaw_enu(msg.orientation_enu_flu_wxyz))
                self.odom = OdomSample(
                    RoverOdometry(pos_m=np.array([msg.position_enu_m[:2]]),
                                  yaw_rad=np.array([yaw]),
                                  speed_m_s=np.array([msg.linear_flu_m_s[0]])),
                    msg.stamp_ns, now)
                self.recent.append(self.odom)

    def at_or_before(self, stamp_ns: int) -> OdomSample | None:
        """The newest recent sample stamped at or before ``stamp_ns`` [ns], or None."""
        return next((o for o in reversed(self.recent) if o.stamp_ns <= stamp_ns), None)

    def at_stamp(self, stamp_ns: int, tolerance_ns: int) -> OdomSample | None:
        """The newest recent sample stamped within ``tolerance_ns`` of ``stamp_ns`` (the
        rover's clock) [ns], or None."""
        return next((o for o in reversed(self.recent)
                     if abs(o.stamp_ns - stamp_ns) <= tolerance_ns), None)

    @property
    def session(self) -> zenoh.Session | None:
        """The open session (shared with the arbiter's queryable), or None."""
        return self._session

    def odom_age(self, now: float) -> float:
        return float("inf") if self.odom is None else now - self.odom.t_s

    def publish(self, forward_m_s: float, yaw_rate_rad_s: float, *,
                tag: bytes | None = None) -> None:
        """One cmd_vel (FLU: forward speed, CCW yaw rate). TwistStamped is stamped with the
        wall clock (a real rover's ROS clock; synchronise the clocks: docs/rover-zenoh.md).
        ``tag``: the arbiter's encoded ``EpochTag``, sent as the attachment in bridge style
        (rmw_zenoh's attachment is its own 33 bytes, so there the tag is not sent)."""
        if self._pub is None:
            return
        twist = ros2.TwistCmd.planar(float(forward_m_s), float(yaw_rate_rad_s))
        stamp = time.time_ns()
        if self.cmd_vel_type == ros2.TWIST_STAMPED:
            payload = ros2.encode_twist_stamped(ros2.TwistStampedCmd(stamp_ns=stamp, twist=twist))
        else:
            payload = ros2.encode_twist(twist)
        if self.keys.needs_attachment:
            self._seq += 1
            att = encode_rmw_attachment(RmwAttachment(sequence_number=self._seq,
                                                      source_timestamp_ns=stamp, gid=self._gid))
            self._pub.put(payload, attachment=att)
        elif tag is not None:
            self._pub.put(payload, attachment=tag)
        else:
            self._pub.put(payload)
        self.published += 1
        self.last_cmd = (float(forward_m_s), float(yaw_rate_rad_s))


__all__ = ["OdomSample", "RoverLink"]
