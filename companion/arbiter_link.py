"""The role arbiter in the companion: the grant authority on Zenoh, the quad's side in-process.

docs/arbiter.md ("On the wire") is the description; the protocol is
:mod:`protocols.arbiter`.  Two layers (STYLE rules 1 and 8):

- :class:`ArbiterHost` is sans-I/O: it owns the :class:`~protocols.arbiter.Arbiter` and the
  quad's :class:`~protocols.arbiter.Participant`, takes query payloads and returns reply
  payloads (:meth:`ArbiterHost.answer`), feeds the scenario's schedule to the arbiter and runs
  the quad's participant against the arbiter directly, without Zenoh (same messages, same
  clock) in :meth:`ArbiterHost.service`.  Time is an argument: the **autopilot's clock** (the
  newest ATTITUDE ``time_boot_ms``), which is the simulated clock in lockstep and the same
  clock the SITL rover's participant runs on; on a real pair it is the autopilot's boot clock,
  which runs at true rate like the rover's monotonic clock (the protocol needs the rates, not
  the offsets, to agree).
- :class:`ArbiterLink` is the thin Zenoh adapter: one queryable on ``<ns>/arbiter`` (on the
  shared :class:`~companion.rover_link.RoverLink` session) into a ``RingChannel`` drained
  with ``try_recv()`` once per tick (in lockstep also between ticks:
  :meth:`ArbiterRoles.answer_queries`), so no callback of ours runs on Zenoh's threads (a full
  ring drops the oldest query, which the querier sees as a poll without a reply; a FIFO
  would block Zenoh's thread).  Each query gets exactly one reply (none when its payload is
  not a request) and is finalized at once.  With ``operator_key`` it declares a second
  queryable, ``<ns>/operator/role``, for the operator's role command
  (:mod:`protocols.operator`, :meth:`ArbiterHost.operator`; ``skyleash-companion role``),
  drained in the same poll: every operator query gets one reply, garbage a MALFORMED one.
- :class:`ArbiterRoles` is the runtime's :class:`~companion.runtime.RoleSource`: the quad
  participant's role (LEAD → QUAD_LEADS, FOLLOW → ROVER_LEADS, HOLD → None), and the
  :class:`~protocols.arbiter.EpochTag` that goes on ``cmd_vel`` only while the rover follows
  the quad under the current epoch.

Desire: a ``schedule`` scenario feeds ``set_schedule`` from
:func:`companion.core.roles.scheduled_role` at the mission time each tick; an ``obstacles``
scenario leaves the schedule at its initial side, and the rover asks for the lead itself
(``wants_lead`` in its requests) while its sensor sees an obstacle.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from typing import Any

import zenoh

from companion.core import roles
from companion.core.telemetry import RoverOdometry
from companion.mission import Mission
from protocols import operator as op
from protocols.arbiter import (
    Arbiter,
    ArbiterParams,
    EpochTag,
    Participant,
    Role,
    Side,
    encode,
)

log = logging.getLogger("skyleash.companion.arbiter")

ROLE_OF: dict[Role, int | None] = {Role.LEAD: roles.QUAD_LEADS, Role.FOLLOW: roles.ROVER_LEADS,
                                   Role.HOLD: None}
"""The quad participant's role as the runtime's role code (None: not granted, hold)."""


QUAD_POLL_PERIOD_S = 0.02
"""The in-process quad participant's poll period [s]: the control period (its polls cost no
message on a network). The lease logic does not depend on it (``ArbiterParams``)."""


class ArbiterHost:
    """The arbiter and the quad's participant on one clock (module docstring).  The arbiter is
    created at the first :meth:`service` / :meth:`answer` (its quiet period starts then)."""

    def __init__(self, mission: Mission, params: ArbiterParams | None = None) -> None:
        self.mission = mission
        self.params = params if params is not None else ArbiterParams()
        self.arbiter: Arbiter | None = None
        # the quad's participant talks to the arbiter in this process, for free: it polls
        # every control tick rather than every renew period, so a revocation reaches it in
        # one tick (a handover costs the rover's poll phase, not both sides')
        self.quad = Participant(Side.QUAD, dataclasses.replace(
            self.params, renew_period_s=QUAD_POLL_PERIOD_S))
        self.queries = 0
        self.operator_requests = 0
        self._now = float("-inf")
        self._serviced_at = float("-inf")
        self._last_role: tuple[Role, int] | None = None

    def _clock(self, now: float) -> float:
        # the autopilot's clock can step back (a reboot): never pass the protocol an earlier
        # time; holding the clock only lengthens the arbiter's view of a lease (the safe side)
        self._now = max(self._now, now)
        if self.arbiter is None:
            sc = self.mission.scenario
            first = Side(int(sc.roles.initial_role))
            self.arbiter = Arbiter(self._now, self.params, schedule=first)
        return self._now

    def answer(self, payload: bytes, now: float) -> list[bytes]:
        """The replies to one query payload received by ``now`` [s, autopilot clock]."""
        t = self._clock(now)
        assert self.arbiter is not None
        self.queries += 1
        self.arbiter.receive_bytes(payload, t)
        return self.arbiter.bytes_to_send(t)

    def operator(self, payload: bytes, now: float | None) -> bytes:
        """The reply to one operator request (:mod:`protocols.operator`) received by ``now``
        [s, autopilot clock; None: no clock yet, refused].  Logs ``event=operator``; never
        raises on the payload."""
        if now is None:
            rep = op.answer(payload, None, math.nan,
                            refuse="the arbiter is not running yet (no autopilot time)")
        else:
            t = self._clock(now)
            rep = op.answer(payload, self.arbiter, t)
        self.operator_requests += 1
        arb = self.arbiter
        level = logging.INFO if rep.status is not op.Status.MALFORMED else logging.WARNING
        log.log(level, "event=operator command=%s status=%s request_id=%d operator=%s "
                "desired=%s holder=%s epoch=%d arbiter=%s t_vehicle=%.3f reason=%r",
                "-" if rep.command is None else rep.command.label, rep.status.name.lower(),
                rep.request_id, "-" if rep.operator is None else rep.operator.name.lower(),
                rep.desired.name.lower(), "-" if rep.holder is None else rep.holder.name.lower(),
                rep.epoch, "-" if arb is None else arb.state.value, rep.authority_time_s,
                rep.reason)
        return op.encode_reply(rep)

    def service(self, now: float, mission_t_s: float) -> None:
        """Once per tick: schedule → desire, deadlines, and the quad's poll/renew against the
        local arbiter. Again at the same clock reading it does nothing: the exchange steps
        with the autopilot's clock, and in lockstep that clock stands still between ticks,
        while the runtime may tick in between on the wall clock (its watchdogs' ticks). Such
        a tick used to send the quad's release of a revoked lead a tick early whenever it fell
        between a tick and the rover's poll (a wall-clock race): the rover was then granted
        the lead one poll sooner (0.12 s), about one lockstep circle in 30-60, RMS 0.1267
        instead of 0.1259 m (tests/test_arbiter_link.py)."""
        t = self._clock(now)
        if t == self._serviced_at:
            return
        self._serviced_at = t
        arb = self.arbiter
        assert arb is not None
        sc = self.mission.scenario
        if sc.roles.trigger == "schedule":
            side = roles.scheduled_role(max(0.0, mission_t_s), sc.roles.switch_times_s,
                                        sc.roles.initial_role, 1)
            arb.set_schedule(Side(int(side[0])), t)
        arb.handle_deadline(t)
        for msg in self.quad.next_messages(t):
            arb.receive(msg, t)
            for reply in arb.next_messages(t):
                self.quad.receive(reply, t)
        self.quad.handle_deadline(t)
        role = self.quad.role(t)
        key = (role, self.quad.epoch)
        if key != self._last_role:
            self._last_role = key
            log.info("event=role side=quad role=%s epoch=%d t_vehicle=%.3f mission_t=%.2f "
                     "arbiter=%s holder=%s arbiter_epoch=%d", role.value, self.quad.epoch, t,
                     mission_t_s, arb.state.value,
                     "-" if arb.holder is None else arb.holder.name.lower(), arb.epoch)

    def role(self, now: float) -> Role:
        return self.quad.role(max(self._now, now))

    def rover_tag(self, now: float) -> EpochTag | None:
        """The tag for a command to the rover at ``now``, or None when the rover must not be
        commanded: only while the quad leads under the epoch the arbiter says it holds (then
        the arbiter tells the rover to follow that epoch)."""
        t = max(self._now, now)
        arb = self.arbiter
        if arb is None or self.quad.role(t) is not Role.LEAD or arb.holder is not Side.QUAD \
                or arb.epoch != self.quad.epoch:
            return None
        return EpochTag(self.quad.epoch, t)

    def hold_tag(self, now: float) -> EpochTag | None:
        """The tag for a *zero* command (hold) under the newest epoch the quad knows."""
        if self.arbiter is None:
            return None
        return EpochTag(self.quad.epoch, max(self._now, now))


class ArbiterLink:
    """The arbiter's queryable on a Zenoh session (module docstring)."""

    def __init__(self, host: ArbiterHost, key: str, *, capacity: int = 16,
                 operator_key: str | None = None) -> None:
        self.host = host
        self.key = key
        self.operator_key = operator_key
        """The operator's role-command queryable (``<ns>/operator/role``), or None: none."""
        self._cap = capacity
        self._qbl: Any = None
        self._op_qbl: Any = None
        self._taken: list[Any] = []
        self._op_taken: list[Any] = []
        self.dropped = 0

    def open(self, session: zenoh.Session) -> ArbiterLink:
        self._qbl = session.declare_queryable(self.key, zenoh.handlers.RingChannel(self._cap))
        log.info("arbiter queryable on %s", self.key)
        if self.operator_key is not None:
            self._op_qbl = session.declare_queryable(self.operator_key,
                                                     zenoh.handlers.RingChannel(self._cap))
            log.info("operator queryable on %s", self.operator_key)
        return self

    def close(self) -> None:
        for name in ("_qbl", "_op_qbl"):
            qbl = getattr(self, name)
            if qbl is not None:
                try:
                    qbl.undeclare()
                except Exception as e:  # teardown goes on when the session is already gone
                    log.debug("ignored during close: %s", e)
                setattr(self, name, None)

    def take(self) -> bool:
        """Take in (unanswered) the queries received so far; True if any taken in waits."""
        for qbl, taken in ((self._qbl, self._taken), (self._op_qbl, self._op_taken)):
            if qbl is not None:
                while (q := qbl.try_recv()) is not None:
                    taken.append(q)
        return bool(self._taken or self._op_taken)

    def poll(self, now: float | None) -> None:
        """Answer every query received so far (``now``: read after they arrived; None: no
        clock yet, drop them unanswered)."""
        self.take()
        self.answer_taken(now)

    def answer_taken(self, now: float | None) -> None:
        """Answer the queries :meth:`take` took in (``now`` as for :meth:`poll`)."""
        taken, self._taken = self._taken, []
        for q in taken:
            try:
                payload = q.payload
                if payload is None or now is None:
                    self.dropped += 1
                    continue
                for b in self.host.answer(payload.to_bytes(), now):
                    q.reply(self.key, b, express=True)   # not held for a batch
            finally:
                q.drop()   # finalize: the querier's get completes now
        # operator requests: each gets one reply, also before the clock starts (refused) and
        # for garbage (malformed, with the reason), so the operator's client never guesses
        taken, self._op_taken = self._op_taken, []
        for q in taken:
            try:
                payload = q.payload
                reply = self.host.operator(b"" if payload is None else payload.to_bytes(), now)
                q.reply(self.operator_key, reply)
            except Exception as e:   # a reply to a vanished querier must not stop the tick
                log.warning("event=operator_reply_failed error=%r", e)
            finally:
                q.drop()


class ArbiterRoles:
    """The runtime's RoleSource from the arbiter.  ``clock()`` is the autopilot's clock [s], or
    None before its first ATTITUDE (then nothing is granted and queries go unanswered)."""

    def __init__(self, host: ArbiterHost, link: ArbiterLink | None,
                 clock: Callable[[], float | None]) -> None:
        self.host, self.link, self.clock = host, link, clock

    defer_queries = False
    """Lockstep (the runtime sets it): :meth:`role` answers no query; the runtime answers them
    between ticks (:meth:`answer_queries`: after each tick and while it waits for the next
    burst). The SITL sends a tick's polls after the burst before it and holds its own burst
    until they are answered, so a poll always takes effect at the tick it was sent for;
    answered within a tick, one that came while the tick began took effect a tick early or
    not, by a wall-clock race (``sitl.rover_node.RoverNode.arbiter_ahead``)."""

    def take_queries(self) -> bool:
        """Take in the queries received so far, unanswered; True if any waits (the lockstep
        runtime's spin asks this: it answers them at once, see :meth:`answer_queries`)."""
        return self.link is not None and self.link.take()

    def answer_queries(self) -> None:
        """Answer every query received so far, between ticks (:attr:`defer_queries`)."""
        if self.link is not None:
            self.link.poll(self.clock())

    def role(self, mission_t_s: float, rover: RoverOdometry | None) -> int | None:
        now = self.clock()
        if self.link is not None and not self.defer_queries:
            self.link.poll(now)
        if now is None:
            return None
        self.host.service(now, mission_t_s)
        return ROLE_OF[self.host.role(now)]

    def rover_command_tag(self, zero: bool) -> bytes | None:
        """Attachment for a cmd_vel now (``zero``: a hold command), or None: do not send."""
        now = self.clock()
        if now is None:
            return None
        tag = self.host.hold_tag(now) if zero else self.host.rover_tag(now)
        return None if tag is None else encode(tag)


__all__ = ["ROLE_OF", "ArbiterHost", "ArbiterLink", "ArbiterRoles"]
