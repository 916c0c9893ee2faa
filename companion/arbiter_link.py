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
  with ``try_recv()`` once per tick, so no callback of ours runs on Zenoh's threads (a full
  ring drops the oldest query, which the querier sees as a poll without a reply; a FIFO
  would block Zenoh's thread).  Each query gets exactly one reply (none when its payload is
  not a request) and is finalized at once.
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

import logging
from collections.abc import Callable
from typing import Any

import zenoh

from companion.core import roles
from companion.core.telemetry import RoverOdometry
from companion.mission import Mission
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


class ArbiterHost:
    """The arbiter and the quad's participant on one clock (module docstring).  The arbiter is
    created at the first :meth:`service` / :meth:`answer` (its quiet period starts then)."""

    def __init__(self, mission: Mission, params: ArbiterParams | None = None) -> None:
        self.mission = mission
        self.params = params if params is not None else ArbiterParams()
        self.arbiter: Arbiter | None = None
        self.quad = Participant(Side.QUAD, self.params)
        self.queries = 0
        self._now = float("-inf")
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

    def service(self, now: float, mission_t_s: float) -> None:
        """Once per tick: schedule → desire, deadlines, and the quad's poll/renew against the
        local arbiter."""
        t = self._clock(now)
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

    def __init__(self, host: ArbiterHost, key: str, *, capacity: int = 16) -> None:
        self.host = host
        self.key = key
        self._cap = capacity
        self._qbl: Any = None
        self.dropped = 0

    def open(self, session: zenoh.Session) -> ArbiterLink:
        self._qbl = session.declare_queryable(self.key, zenoh.handlers.RingChannel(self._cap))
        log.info("arbiter queryable on %s", self.key)
        return self

    def close(self) -> None:
        if self._qbl is not None:
            try:
                self._qbl.undeclare()
            except Exception as e:  # teardown goes on when the session is already gone
                log.debug("ignored during close: %s", e)
            self._qbl = None

    def poll(self, now: float | None) -> None:
        """Answer every query received so far (``now``: read after they arrived; None: no
        clock yet, drop them unanswered)."""
        if self._qbl is None:
            return
        while (q := self._qbl.try_recv()) is not None:
            try:
                payload = q.payload
                if payload is None or now is None:
                    self.dropped += 1
                    continue
                for b in self.host.answer(payload.to_bytes(), now):
                    q.reply(self.key, b)
            finally:
                q.drop()   # finalize: the querier's get completes now


class ArbiterRoles:
    """The runtime's RoleSource from the arbiter.  ``clock()`` is the autopilot's clock [s], or
    None before its first ATTITUDE (then nothing is granted and queries go unanswered)."""

    def __init__(self, host: ArbiterHost, link: ArbiterLink | None,
                 clock: Callable[[], float | None]) -> None:
        self.host, self.link, self.clock = host, link, clock

    def role(self, mission_t_s: float, rover: RoverOdometry | None) -> int | None:
        now = self.clock()
        if self.link is not None:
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
