"""The role arbiter: which vehicle leads, with leases, epochs and fencing (sans-I/O).

Two kinds of object, one wire format:

- :class:`Arbiter` — the single **grant authority**.  It is hosted by the companion process
  (the one place where the schedule, the operator's commands and both vehicle links meet) and
  answers requests; it never sends unsolicited messages, so it maps onto one Zenoh queryable.
- :class:`Participant` — one per vehicle side (``Side.QUAD`` runs in the companion next to the
  arbiter, ``Side.ROVER`` on the rover).  It polls the arbiter every ``renew_period_s`` (a Zenoh
  ``get``), holds the lead or follow lease it was granted, answers :meth:`Participant.role`, and
  fences commands and force estimates by epoch and age (:meth:`Participant.accept_command`,
  :meth:`Participant.accept_force_estimate`).

Everything takes ``now`` [s] on the caller's own monotonic clock; clocks of different sides are
unrelated (offset) and may run at rates differing by up to ``clock_rate_bound`` (ρ).  This is
reliability.md §6.2's protocol; ``docs/arbiter.md`` gives the theory, the message formats and
the parameters with their reasons.

Safety argument in one paragraph (ρ = clock-rate bound, L = lease):
a participant anchors a lease at the time it *sent* the request the grant answers and counts it
as ``L·(1−2ρ)`` (less a one-tick guard) on its clock, so in true time it ends before
``T_send + L(1−2ρ)/(1−ρ)``; the
arbiter counts ``L`` from when it *received* that request, so in its view the lease ends no
earlier than ``T_recv + L/(1+ρ)`` ≥ ``T_send + L(1−ρ)`` > the holder's end.  The arbiter grants
a new epoch only after its own view has expired or after the holder released (and a holder
stops leading before it sends a release and never accepts a grant for an epoch it has closed).
Hence at every true instant at most one side holds an unexpired lead lease.
"""

from __future__ import annotations

import enum
import math
import struct
from collections import deque
from dataclasses import dataclass
from typing import Final, TypeVar

from protocols.errors import LocalProtocolError, RemoteProtocolError

KEY: Final = "arbiter"
"""``key`` of the :class:`RemoteProtocolError`\\ s raised here."""


class Side(enum.IntEnum):
    """A vehicle; the values equal ``companion.core.roles.QUAD_LEADS`` / ``ROVER_LEADS``."""

    QUAD = 0
    ROVER = 1

    @property
    def other(self) -> Side:
        return Side.ROVER if self is Side.QUAD else Side.QUAD


class Leader(enum.IntEnum):
    """Who leads in an epoch, as the arbiter says; ``NOBODY`` means both hold."""

    QUAD = 0
    ROVER = 1
    NOBODY = 255


_LEADER_OF: Final = {Side.QUAD: Leader.QUAD, Side.ROVER: Leader.ROVER}


class Role(enum.Enum):
    """What a side may do at an instant."""

    LEAD = "lead"
    """Drive its own path; holds an unexpired lead lease under its current epoch."""
    FOLLOW = "follow"
    """Obey only the admittance output; holds an unexpired follow assignment."""
    HOLD = "hold"
    """Stop: quad holds position, rover zero velocity.  The default when in doubt."""


_ROUNDING_S = 1e-9
"""An age this far below 0 [s] is round-off, not a stamp from the future: a command stamped at
the instant its bound allows maps to an age of exactly 0 in exact arithmetic (with ρ = 0)."""

# --------------------------------------------------------------------------------------------
# Parameters


@dataclass(frozen=True, kw_only=True)
class ArbiterParams:
    """Timing of the arbiter protocol; both sides must use the same values."""

    lease_s: float = 0.5
    """Lease length L [s] as the arbiter counts it (from receipt of the request).  Bounds how
    long both vehicles hold after a leader vanishes; must cover several renew periods so that
    a few lost messages do not drop the lead (0.5 s = 5 periods ≈ 0.36⁴ ≈ 2 % chance per renew
    that a 20 %-lossy link loses four in a row)."""
    renew_period_s: float = 0.1
    """Poll/renew period R [s] of each participant; a handover costs about R + 3 one-way delays."""
    clock_rate_bound: float = 0.01
    """ρ: the largest relative rate error of any clock against true time (±1 %)."""
    max_force_age_s: float = 0.1
    """A follower uses a tether-force estimate only if it is at most this old [s] (true time);
    at 50 Hz that is five samples, beyond it the admittance would act on a stale force."""
    max_command_age_s: float = 0.5
    """A command older than this [s] (true time) is dropped: the rover's own ``cmd_vel``
    deadline, so a command is never applied after the vehicle would have stopped for lack of
    one."""
    tick_guard_s: float = 0.02
    """Extra margin [s] by which a holder ends its lease early: a decision taken at a control
    tick lasts until the next one (one 50 Hz period), so "leader at the tick" must already
    imply "leader until the next tick"."""
    sync_samples: int = 8
    """How many request/reply pairs a participant keeps to bound the arbiter's clock."""
    authority_clock_step_s: float = 0.02
    """The arbiter's clock may advance in steps of up to this [s]: a reading A may be followed
    at once by A + step. The companion's arbiter reads the vehicle clock, which in lockstep
    advances once per control tick (20 ms at 50 Hz); bounding it as a continuous clock made a
    rover's cmd_vel, stamped at the tick the companion computed it, look up to a step *in
    the future* whenever a poll was answered before that tick's ATTITUDE was in -- and
    refused ('fenced') until that reply left the last :attr:`sync_samples`, 0.8 s (seen in
    lockstep circle runs: 41 commands refused at 55.3 s, RMS 0.129 m instead of 0.126 m). It
    only ever makes a mapped stamp earlier (an age larger), so no age is underestimated."""

    def __post_init__(self) -> None:
        for name in ("lease_s", "renew_period_s", "max_force_age_s", "max_command_age_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise LocalProtocolError(f"{name} must be finite and > 0, got {v!r}")
        if not 0 <= self.clock_rate_bound < 0.1:
            raise LocalProtocolError("clock_rate_bound must be in [0, 0.1)")
        if self.renew_period_s * 2 > self.holder_lease_s:
            raise LocalProtocolError("lease must cover at least two renew periods")
        if not (math.isfinite(self.tick_guard_s) and self.tick_guard_s >= 0):
            raise LocalProtocolError("tick_guard_s must be finite and >= 0")
        if self.sync_samples < 1:
            raise LocalProtocolError("sync_samples must be >= 1")
        if not (math.isfinite(self.authority_clock_step_s) and self.authority_clock_step_s >= 0):
            raise LocalProtocolError("authority_clock_step_s must be finite and >= 0")

    @property
    def holder_lease_s(self) -> float:
        """L·(1−2ρ) − guard [s]: how long a holder counts a lease on its own clock, from the
        time it sent the request the grant answers."""
        return self.lease_s * (1.0 - 2.0 * self.clock_rate_bound) - self.tick_guard_s

    @property
    def quiet_s(self) -> float:
        """L·(1+2ρ) [s] on the arbiter's clock (≥ L true): a (re)started arbiter grants nothing
        before any lease of a previous incarnation has surely expired."""
        return self.lease_s * (1.0 + 2.0 * self.clock_rate_bound)

    def local_age_limit(self, true_limit_s: float) -> float:
        """An age limit in true time as a limit on a local clock that may run 1−ρ slow."""
        return true_limit_s * (1.0 - self.clock_rate_bound)


# --------------------------------------------------------------------------------------------
# Messages and their bytes
#
# Every message: magic b"SA", version u8, kind u8, then the body, big-endian, fixed length.
#   REQUEST  (participant → arbiter): side u8, seq u64, epoch_seen u64, flags u8 (bit0 wants_lead)
#   RELEASE  (participant → arbiter): side u8, seq u64, epoch u64
#   REPLY    (arbiter → participant): to u8, seq u64, epoch u64, leader u8, lease_s f64,
#                                     authority_time_s f64
#   EPOCH_TAG (attached to a command / force estimate): epoch u64, stamp_s f64

MAGIC: Final = b"SA"
VERSION: Final = 1
_HEADER = struct.Struct(">2sBB")
_REQUEST = struct.Struct(">BQQB")
_RELEASE = struct.Struct(">BQQ")
_REPLY = struct.Struct(">BQQBdd")
_TAG = struct.Struct(">Qd")
_U64_MAX: Final = 2**64 - 1


class Kind(enum.IntEnum):
    REQUEST = 1
    RELEASE = 2
    REPLY = 3
    EPOCH_TAG = 4


def _check_u64(name: str, v: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= _U64_MAX:
        raise LocalProtocolError(f"{name} must be an int in [0, 2**64), got {v!r}")


@dataclass(frozen=True, slots=True)
class Request:
    """Poll / renew: "this is what I know; what may I do?"  Answered by one :class:`Reply`."""

    side: Side
    seq: int
    """Per-participant request number, strictly increasing; the reply echoes it."""
    epoch_seen: int
    """Highest epoch the sender has seen (lets a restarted arbiter continue above it)."""
    wants_lead: bool
    """The sender asks for the lead (the rover while it sees an obstacle)."""


@dataclass(frozen=True, slots=True)
class Release:
    """The holder gives up the lease of ``epoch``; it already stopped leading."""

    side: Side
    seq: int
    epoch: int


@dataclass(frozen=True, slots=True)
class Reply:
    """The arbiter's answer to the request ``(to, seq)``.

    ``leader == to``: a lead lease for ``epoch``; ``leader == to.other``: follow it;
    ``NOBODY``: hold, and if ``to`` held ``epoch`` it must release it.
    """

    to: Side
    seq: int
    epoch: int
    leader: Leader
    lease_s: float
    """L [s], counted by the arbiter from its receipt of the request."""
    authority_time_s: float
    """The arbiter's clock when it answered [s]; bounds its clock for age checks."""


@dataclass(frozen=True, slots=True)
class EpochTag:
    """What every command and force estimate carries: the epoch it was computed under and
    when it was computed, on the clock of its producer (the companion: the arbiter's clock)."""

    epoch: int
    stamp_s: float


Message = Request | Release | Reply


def encode(msg: Message | EpochTag) -> bytes:
    """The bytes of ``msg``; :class:`LocalProtocolError` if a field is out of range."""
    if isinstance(msg, Request):
        _check_u64("seq", msg.seq)
        _check_u64("epoch_seen", msg.epoch_seen)
        return _HEADER.pack(MAGIC, VERSION, Kind.REQUEST) + _REQUEST.pack(
            Side(msg.side), msg.seq, msg.epoch_seen, 1 if msg.wants_lead else 0)
    if isinstance(msg, Release):
        _check_u64("seq", msg.seq)
        _check_u64("epoch", msg.epoch)
        return _HEADER.pack(MAGIC, VERSION, Kind.RELEASE) + _RELEASE.pack(
            Side(msg.side), msg.seq, msg.epoch)
    if isinstance(msg, Reply):
        _check_u64("seq", msg.seq)
        _check_u64("epoch", msg.epoch)
        if not (math.isfinite(msg.lease_s) and msg.lease_s > 0):
            raise LocalProtocolError(f"lease_s must be finite and > 0, got {msg.lease_s!r}")
        if not math.isfinite(msg.authority_time_s):
            raise LocalProtocolError("authority_time_s must be finite")
        return _HEADER.pack(MAGIC, VERSION, Kind.REPLY) + _REPLY.pack(
            Side(msg.to), msg.seq, msg.epoch, Leader(msg.leader), msg.lease_s,
            msg.authority_time_s)
    if isinstance(msg, EpochTag):
        _check_u64("epoch", msg.epoch)
        if not math.isfinite(msg.stamp_s):
            raise LocalProtocolError("stamp_s must be finite")
        return _HEADER.pack(MAGIC, VERSION, Kind.EPOCH_TAG) + _TAG.pack(msg.epoch, msg.stamp_s)
    raise LocalProtocolError(f"not an arbiter message: {type(msg).__name__}")


def _side(v: int) -> Side:
    if v not in (0, 1):
        raise RemoteProtocolError(f"bad side {v}", key=KEY)
    return Side(v)


def decode(data: bytes) -> Message | EpochTag:
    """The message in ``data``; :class:`RemoteProtocolError` (and nothing else) if it is not
    exactly one well-formed message of this version."""
    data = bytes(data)
    if len(data) < _HEADER.size:
        raise RemoteProtocolError(f"short frame ({len(data)} B)", key=KEY)
    magic, version, kind = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise RemoteProtocolError("bad magic", key=KEY)
    if version != VERSION:
        raise RemoteProtocolError(f"unsupported version {version}", key=KEY)
    body = data[_HEADER.size:]
    sizes = {Kind.REQUEST: _REQUEST, Kind.RELEASE: _RELEASE, Kind.REPLY: _REPLY,
             Kind.EPOCH_TAG: _TAG}
    if kind not in sizes.keys():
        raise RemoteProtocolError(f"unknown kind {kind}", key=KEY)
    layout = sizes[Kind(kind)]
    if len(body) != layout.size:
        raise RemoteProtocolError(f"kind {kind}: {len(body)} B body, want {layout.size}",
                                  key=KEY)
    if kind == Kind.REQUEST:
        side, seq, epoch_seen, flags = _REQUEST.unpack(body)
        if flags & ~1:
            raise RemoteProtocolError(f"unknown request flags {flags:#x}", key=KEY)
        return Request(_side(side), seq, epoch_seen, bool(flags & 1))
    if kind == Kind.RELEASE:
        side, seq, epoch = _RELEASE.unpack(body)
        return Release(_side(side), seq, epoch)
    if kind == Kind.REPLY:
        to, seq, epoch, leader, lease_s, t_auth = _REPLY.unpack(body)
        if leader not in (0, 1, 255):
            raise RemoteProtocolError(f"bad leader {leader}", key=KEY)
        if not (math.isfinite(lease_s) and 0 < lease_s <= 60.0):
            raise RemoteProtocolError(f"bad lease {lease_s!r}", key=KEY)
        if not math.isfinite(t_auth):
            raise RemoteProtocolError("non-finite authority time", key=KEY)
        return Reply(_side(to), seq, epoch, Leader(leader), lease_s, t_auth)
    epoch, stamp = _TAG.unpack(body)
    if not math.isfinite(stamp):
        raise RemoteProtocolError("non-finite stamp", key=KEY)
    return EpochTag(epoch, stamp)


# --------------------------------------------------------------------------------------------
# State machines
#
# Participant (one per vehicle side).  The state says what the side was last granted; role(now)
# additionally checks the lease on the local clock, so an expired LEADING acts as HOLD even
# before handle_deadline() has run.  Received replies are classified into events only after
# validation: replies for an older epoch, for an epoch this side has closed (told to hold or
# released), or naming a different leader for the same epoch are counted and dropped, never
# events.  Every grant (lead or follow) is anchored at the send time of the request it answers.
#   GRANTED_LEAD    reply names us leader of an epoch ≥ ours      → LEADING
#   GRANTED_FOLLOW  reply names the other side                    → FOLLOWING
#   TOLD_HOLD       reply says NOBODY for an epoch ≥ ours: close that epoch, release it if we
#                   held it (or never heard of it: a grant to us may have been lost) → HOLDING
#   LEASE_EXPIRED   deadline: the lease/assignment ran out (only when LEADING/FOLLOWING)
#   EPOCH_ADVANCED  a newer epoch seen without a usable grant (a command, a force estimate or a
#                   reply we cannot anchor): we no longer know our role    → HOLDING
#   STOOD_DOWN      local stand_down(): the adapter's watchdog or shutdown; a leader releases
# Nothing leads from HOLDING except a fresh grant; every doubt leads to HOLDING.


class PState(enum.Enum):
    HOLDING = "holding"
    FOLLOWING = "following"
    LEADING = "leading"


class PEvent(enum.Enum):
    GRANTED_LEAD = "granted_lead"
    GRANTED_FOLLOW = "granted_follow"
    TOLD_HOLD = "told_hold"
    LEASE_EXPIRED = "lease_expired"
    EPOCH_ADVANCED = "epoch_advanced"
    STOOD_DOWN = "stood_down"


_H, _F, _L = PState.HOLDING, PState.FOLLOWING, PState.LEADING
PARTICIPANT_TRANSITIONS: Final[dict[tuple[PState, PEvent], PState]] = {
    (_H, PEvent.GRANTED_LEAD): _L,
    (_H, PEvent.GRANTED_FOLLOW): _F,
    (_H, PEvent.TOLD_HOLD): _H,
    (_H, PEvent.EPOCH_ADVANCED): _H,
    (_H, PEvent.STOOD_DOWN): _H,
    # (_H, LEASE_EXPIRED) is impossible: HOLDING has no lease, hence no such deadline.
    (_F, PEvent.GRANTED_LEAD): _L,
    (_F, PEvent.GRANTED_FOLLOW): _F,
    (_F, PEvent.TOLD_HOLD): _H,
    (_F, PEvent.LEASE_EXPIRED): _H,
    (_F, PEvent.EPOCH_ADVANCED): _H,
    (_F, PEvent.STOOD_DOWN): _H,
    (_L, PEvent.GRANTED_LEAD): _L,
    (_L, PEvent.GRANTED_FOLLOW): _F,
    (_L, PEvent.TOLD_HOLD): _H,
    (_L, PEvent.LEASE_EXPIRED): _H,
    (_L, PEvent.EPOCH_ADVANCED): _H,
    (_L, PEvent.STOOD_DOWN): _H,
}

# Arbiter (the grant authority, hosted by the companion).  It answers each request once and
# never sends on its own.  ``desired`` is who should lead now: the operator's command if one
# is set, else the one side that asks for the lead (the rover at an obstacle), else the
# schedule.  A request is classified by its sender: the current holder, the desired side (not
# holding), or another side.
#   STARTING  quiet for L(1+2ρ) after construction: a lease of a previous incarnation may
#             still run; answers "NOBODY" and learns the highest epoch the sides have seen.
#   VACANT    nobody holds a lease.  A request from the desired side gets epoch+1 and the lead
#             (→ HELD); anyone else is told to hold.
#   HELD      the desired side holds the lease; its requests renew it (L from receipt), the
#             other side is told to follow.  When ``desired`` changes → REVOKING.
#   REVOKING  no more renewals: the holder is told NOBODY (it must stop and release), the other
#             side keeps following the still-running leader.  Release by the holder or expiry
#             of the lease in the arbiter's own view → VACANT; only then a new epoch is granted.
# Revocation is one way (no REVOKING → HELD): a holder told NOBODY has closed its epoch.


class AState(enum.Enum):
    STARTING = "starting"
    VACANT = "vacant"
    HELD = "held"
    REVOKING = "revoking"


class AEvent(enum.Enum):
    QUIET_ELAPSED = "quiet_elapsed"
    REQ_HOLDER = "req_holder"
    REQ_DESIRED = "req_desired"
    REQ_OTHER = "req_other"
    RELEASED = "released"
    LEASE_EXPIRED = "lease_expired"
    DESIRE_CHANGED = "desire_changed"


_S, _V, _HD, _R = AState.STARTING, AState.VACANT, AState.HELD, AState.REVOKING
ARBITER_TRANSITIONS: Final[dict[tuple[AState, AEvent], AState]] = {
    (_S, AEvent.QUIET_ELAPSED): _V,
    (_S, AEvent.REQ_DESIRED): _S,
    (_S, AEvent.REQ_OTHER): _S,
    (_V, AEvent.REQ_DESIRED): _HD,
    (_V, AEvent.REQ_OTHER): _V,
    (_HD, AEvent.REQ_HOLDER): _HD,
    (_HD, AEvent.REQ_OTHER): _HD,
    (_HD, AEvent.RELEASED): _V,
    (_HD, AEvent.LEASE_EXPIRED): _V,
    (_HD, AEvent.DESIRE_CHANGED): _R,
    (_R, AEvent.REQ_HOLDER): _R,
    (_R, AEvent.REQ_DESIRED): _R,
    (_R, AEvent.REQ_OTHER): _R,
    (_R, AEvent.RELEASED): _V,
    (_R, AEvent.LEASE_EXPIRED): _V,
}
# Not in the table, because they cannot be generated (a LocalProtocolError if they were):
# STARTING/VACANT have no holder (no REQ_HOLDER, RELEASED, LEASE_EXPIRED, DESIRE_CHANGED);
# in HELD the holder is the desired side (no REQ_DESIRED); QUIET_ELAPSED only in STARTING;
# DESIRE_CHANGED only in HELD.

_St = TypeVar("_St", PState, AState)
_Ev = TypeVar("_Ev", PEvent, AEvent)


def next_state(table: dict[tuple[_St, _Ev], _St], state: _St, event: _Ev) -> _St:
    """``table[(state, event)]``; a pair not in the table is our bug: LocalProtocolError."""
    try:
        return table[(state, event)]
    except KeyError:
        raise LocalProtocolError(f"event {event.name} is impossible in state {state.name}")\
            from None


@dataclass
class Counters:
    """What each side dropped, and why (for the status line; never an exception)."""

    bad_bytes: int = 0
    """Frames that did not decode."""
    remote_errors: int = 0
    """Decoded messages that break the protocol (wrong kind/addressee, inconsistent grant)."""
    stale: int = 0
    """Messages for an older or closed epoch, or answering an unknown request."""
    fenced_commands: int = 0
    """Commands refused for their epoch."""
    refused_commands: int = 0
    """Commands refused for role or age."""
    refused_forces: int = 0
    """Force estimates refused for epoch, role or age."""


def _check_now(now: float, last: float) -> None:
    if not math.isfinite(now):
        raise LocalProtocolError(f"now must be finite, got {now!r}")
    if now < last:
        raise LocalProtocolError(f"the clock went backwards: {now!r} < {last!r}")


# --------------------------------------------------------------------------------------------
# Participant


class Participant:
    """One vehicle side of the arbiter protocol (see the module docstring and the table above).

    ``fencing=False`` turns off the epoch checks of :meth:`accept_command` and
    :meth:`accept_force_estimate`; it exists only for the test that shows fencing is needed.
    """

    def __init__(self, side: Side, params: ArbiterParams | None = None, *,
                 first_seq: int = 1, fencing: bool = True) -> None:
        self.side = Side(side)
        self._me = _LEADER_OF[self.side]
        self.params = params if params is not None else ArbiterParams()
        self.fencing = fencing
        self.counters = Counters()
        self.last_remote_error: RemoteProtocolError | None = None
        self.last_transition: tuple[PState, PEvent, PState] | None = None
        self._state = PState.HOLDING
        self._epoch = 0
        self._closed_epoch = 0
        self._leader_of_epoch: Leader | None = None
        self._expiry = -math.inf
        self._seq = first_seq - 1
        self._sent: dict[int, float] = {}
        # (t_auth, t_req − slow·t_auth, t_req − fast·t_auth) per reply: see local_time_of.
        self._sync: deque[tuple[float, float, float]] = deque(maxlen=self.params.sync_samples)
        rho = self.params.clock_rate_bound
        self._slow = (1 - rho) / (1 + rho)
        self._fast = (1 + rho) / (1 - rho)
        self._next_request = -math.inf
        self._wants_lead = False
        self._outbox: list[Message] = []
        self._now = -math.inf

    # -- observers ---------------------------------------------------------------------------

    @property
    def state(self) -> PState:
        return self._state

    @property
    def epoch(self) -> int:
        """The highest epoch this side has seen."""
        return self._epoch

    @property
    def lease_expiry(self) -> float:
        """Local time [s] the current lead/follow lease ends (−inf if none)."""
        return self._expiry

    @property
    def wants_lead(self) -> bool:
        return self._wants_lead

    def role(self, now: float) -> Role:
        """What this side may do at local time ``now`` [s]."""
        if now < self._expiry:
            if self._state is PState.LEADING:
                return Role.LEAD
            if self._state is PState.FOLLOWING:
                return Role.FOLLOW
        return Role.HOLD

    def deadline(self) -> float:
        """Local time [s] at which :meth:`handle_deadline` / :meth:`next_messages` are due."""
        if self._state is PState.HOLDING:
            return self._next_request
        return min(self._next_request, self._expiry)

    # -- inputs ------------------------------------------------------------------------------

    def set_wants_lead(self, wants: bool, now: float) -> None:
        """Ask for the lead (the rover seeing an obstacle) or hand it back (past it)."""
        self._advance(now)
        if wants != self._wants_lead:
            self._wants_lead = wants
            self._next_request = now  # tell the arbiter at once

    def stand_down(self, now: float) -> None:
        """Stop acting now (watchdog, shutdown).  A leader closes its epoch and releases it, so
        the arbiter may hand over without waiting for the lease; a follower just holds until
        its next reply."""
        self._advance(now)
        held = self._leader_of_epoch is self._me and self._epoch > self._closed_epoch
        if held:
            self._closed_epoch = self._epoch
            self._queue_release(self._epoch, now)
        self._expiry = -math.inf
        self._fire(PEvent.STOOD_DOWN)

    def handle_deadline(self, now: float) -> None:
        """Expire the lease if its time has come (safe to call early or often)."""
        self._advance(now)

    def receive(self, msg: Message | EpochTag, now: float) -> None:
        """Take one message from the arbiter.  A peer's mistake is counted in
        :attr:`counters` and kept in :attr:`last_remote_error`, never raised."""
        self._advance(now)
        if not isinstance(msg, Reply) or msg.to is not self.side:
            self._remote_error(f"{self.side.name} got {type(msg).__name__} "
                               f"{getattr(msg, 'to', '')}")
            return
        t_req = self._sent.get(msg.seq)
        if t_req is not None:  # the arbiter read t_auth after we sent the request
            t_auth = msg.authority_time_s
            self._sync.append((t_auth, t_req - self._slow * t_auth, t_req - self._fast * t_auth))
        if msg.epoch < self._epoch:
            self.counters.stale += 1
            return
        if msg.leader is Leader.NOBODY:
            self._told_hold(msg.epoch, now)
            return
        if msg.epoch <= self._closed_epoch:
            self.counters.stale += 1
            return
        if msg.epoch == self._epoch and self._leader_of_epoch not in (None, msg.leader):
            self._remote_error(f"epoch {msg.epoch} names {msg.leader.name}, "
                               f"was {self._leader_of_epoch}")
            return
        expiry = -math.inf if t_req is None else t_req + msg.lease_s * (
            1.0 - 2.0 * self.params.clock_rate_bound) - self.params.tick_guard_s
        if expiry <= now:  # cannot anchor it (unknown request) or already over
            if msg.epoch > self._epoch:
                self._new_epoch(msg.epoch, msg.leader)
                self._fire(PEvent.EPOCH_ADVANCED)
            else:
                self.counters.stale += 1
            return
        if msg.epoch > self._epoch:
            self._new_epoch(msg.epoch, msg.leader)
            self._expiry = expiry
        else:
            self._leader_of_epoch = msg.leader
            self._expiry = max(self._expiry, expiry)
        lead = msg.leader is self._me
        self._fire(PEvent.GRANTED_LEAD if lead else PEvent.GRANTED_FOLLOW)

    def receive_bytes(self, data: bytes, now: float) -> None:
        """:meth:`receive` of the decoded ``data``; undecodable bytes are counted."""
        try:
            msg = decode(data)
        except RemoteProtocolError as e:
            self.counters.bad_bytes += 1
            self.last_remote_error = e
            self._advance(now)
            return
        self.receive(msg, now)

    def next_messages(self, now: float) -> list[Message]:
        """Messages to send now (a request when one is due, releases).  Pass the time read
        *before* sending: leases are anchored at it."""
        self._advance(now)
        if now >= self._next_request:
            seq = self._new_seq(now)
            self._outbox.append(Request(self.side, seq, self._epoch, self._wants_lead))
            self._next_request = now + self.params.renew_period_s
        out, self._outbox = self._outbox, []
        return out

    def bytes_to_send(self, now: float) -> list[bytes]:
        return [encode(m) for m in self.next_messages(now)]

    # -- fencing -----------------------------------------------------------------------------

    def local_time_of(self, authority_time_s: float) -> float | None:
        """The earliest local time [s] at which the arbiter's clock can have read
        ``authority_time_s`` (None before the first reply).  Turns a stamp made by the
        companion into a local stamp whose age is never underestimated.

        Each reply bounds it: the arbiter read ``t_auth`` no earlier than the request went out
        (``t_req``), and its clock runs within ±ρ of ours, so it read x ≥ t_auth no earlier
        than t_req + slow·(x − t_auth), and x < t_auth no earlier than t_req − fast·(t_auth −
        x); the best bound of the last :attr:`ArbiterParams.sync_samples` replies counts. A
        clock that advances in steps (:attr:`ArbiterParams.authority_clock_step_s`) is bounded
        as the continuous one a step behind its readings."""
        if not self._sync:
            return None
        best = -math.inf
        step = self.params.authority_clock_step_s
        for t_auth, c_slow, c_fast in self._sync:
            # a stepped clock: when it read t_auth, its underlying value was anywhere in
            # [t_auth, t_auth + step), so any reading x stood for a value up to a step below
            # x: the continuous bounds of x - step (at step 0, of x itself)
            x = authority_time_s - step
            lb = x * self._slow + c_slow if x >= t_auth else x * self._fast + c_fast
            if lb > best:
                best = lb
        return best

    def accept_command(self, epoch: int, stamp: float, now: float) -> bool:
        """Whether to apply a command computed under ``epoch`` at local time ``stamp`` [s]
        (see :meth:`local_time_of`): only from the current epoch (fencing), only while this
        side leads or follows, and at most ``max_command_age_s`` old."""
        if not self._epoch_ok(epoch, now):
            self.counters.fenced_commands += 1
            return False
        if self.role(now) is Role.HOLD or not self._fresh(
                stamp, now, self.params.max_command_age_s):
            self.counters.refused_commands += 1
            return False
        return True

    def accept_force_estimate(self, epoch: int, stamp: float, now: float) -> bool:
        """Whether the follower may act on a tether-force estimate of ``epoch`` taken at local
        time ``stamp`` [s]: current epoch, this side FOLLOWs, at most ``max_force_age_s`` old
        in true time.  Otherwise the follower holds."""
        ok = self._epoch_ok(epoch, now)
        if not ok or self.role(now) is not Role.FOLLOW or not self._fresh(
                stamp, now, self.params.max_force_age_s):
            self.counters.refused_forces += 1
            return False
        return True

    # -- internals ---------------------------------------------------------------------------

    def _epoch_ok(self, epoch: int, now: float) -> bool:
        self._advance(now)
        if not self.fencing:
            return True
        if epoch > self._epoch:
            self._new_epoch(epoch, None)
            self._fire(PEvent.EPOCH_ADVANCED)
            return False
        return epoch == self._epoch

    def _fresh(self, stamp: float, now: float, limit_s: float) -> bool:
        age = now - stamp
        return -_ROUNDING_S <= age <= self.params.local_age_limit(limit_s)

    def _advance(self, now: float) -> None:
        if not now >= self._now:  # also catches NaN
            _check_now(now, self._now)
        self._now = now
        if self._state is not PState.HOLDING and now >= self._expiry:
            self._fire(PEvent.LEASE_EXPIRED)

    def _new_epoch(self, epoch: int, leader: Leader | None) -> None:
        self._epoch = epoch
        self._leader_of_epoch = leader
        self._expiry = -math.inf

    def _told_hold(self, epoch: int, now: float) -> None:
        held_or_unknown = epoch > self._epoch or self._leader_of_epoch is self._me
        if epoch > self._closed_epoch and held_or_unknown:
            self._queue_release(epoch, now)
        self._closed_epoch = max(self._closed_epoch, epoch)
        self._epoch = epoch
        self._leader_of_epoch = Leader.NOBODY
        self._expiry = -math.inf
        self._fire(PEvent.TOLD_HOLD)

    def _queue_release(self, epoch: int, now: float) -> None:
        self._outbox.append(Release(self.side, self._new_seq(now), epoch))

    def _new_seq(self, now: float) -> int:
        self._seq += 1
        self._sent[self._seq] = now
        horizon = now - self.params.lease_s
        while self._sent:
            oldest = next(iter(self._sent))
            if self._sent[oldest] >= horizon:
                break
            del self._sent[oldest]
        return self._seq

    def _remote_error(self, reason: str) -> None:
        self.counters.remote_errors += 1
        self.last_remote_error = RemoteProtocolError(reason, key=KEY)

    def _fire(self, event: PEvent) -> None:
        new = PARTICIPANT_TRANSITIONS.get((self._state, event))
        if new is None:
            new = next_state(PARTICIPANT_TRANSITIONS, self._state, event)  # raises
        self.last_transition = (self._state, event, new)
        self._state = new


# --------------------------------------------------------------------------------------------
# Arbiter


@dataclass
class _SideView:
    wants_lead: bool = False
    last_seq: int = -1


class Arbiter:
    """The grant authority (see the module docstring and the table above).

    ``now`` is the construction time on the arbiter's clock: it starts in STARTING and grants
    nothing for ``params.quiet_s``.  ``schedule`` is who leads by the time schedule until
    :meth:`set_schedule` says otherwise.
    """

    def __init__(self, now: float, params: ArbiterParams | None = None, *,
                 schedule: Side = Side.QUAD) -> None:
        _check_now(now, -math.inf)
        self.params = params if params is not None else ArbiterParams()
        self.counters = Counters()
        self.last_remote_error: RemoteProtocolError | None = None
        self.last_transition: tuple[AState, AEvent, AState] | None = None
        self._state = AState.STARTING
        self._now = now
        self._quiet_until = now + self.params.quiet_s
        self._epoch = 0
        self._holder: Side | None = None
        self._view_expiry = -math.inf
        self._schedule = Side(schedule)
        self._operator: Leader | None = None
        self._sides = {Side.QUAD: _SideView(), Side.ROVER: _SideView()}
        self._desired = self._compute_desired()
        self._outbox: list[Message] = []

    # -- observers ---------------------------------------------------------------------------

    @property
    def state(self) -> AState:
        return self._state

    @property
    def epoch(self) -> int:
        """The current (latest granted, or highest seen while STARTING) epoch: the tag the
        companion puts on commands and force estimates."""
        return self._epoch

    @property
    def holder(self) -> Side | None:
        """Who holds the lease of :attr:`epoch` in the arbiter's view (None: nobody)."""
        return self._holder

    @property
    def lease_expiry(self) -> float:
        """Arbiter-clock time [s] the holder's lease ends in the arbiter's view."""
        return self._view_expiry

    @property
    def operator(self) -> Leader | None:
        """The operator command in effect (:meth:`set_operator`; None: none)."""
        return self._operator

    def desired(self) -> Leader:
        """Who should lead: operator command > the one side asking for the lead > schedule."""
        return self._desired

    def _compute_desired(self) -> Leader:
        if self._operator is not None:
            return self._operator
        asking = [s for s, v in self._sides.items() if v.wants_lead]
        if len(asking) == 1:
            return _LEADER_OF[asking[0]]
        return _LEADER_OF[self._schedule]

    def deadline(self) -> float | None:
        """Arbiter-clock time [s] at which :meth:`handle_deadline` is due, or None."""
        if self._state is AState.STARTING:
            return self._quiet_until
        if self._state in (AState.HELD, AState.REVOKING):
            return self._view_expiry
        return None

    # -- inputs ------------------------------------------------------------------------------

    def set_schedule(self, side: Side, now: float) -> None:
        """The time schedule's choice now (e.g. from ``companion.core.roles.scheduled_role``)."""
        self._advance(now)
        self._schedule = Side(side)
        self._check_desire()

    def set_operator(self, leader: Leader | None, now: float) -> None:
        """An operator command: who leads (``NOBODY``: both hold) until cleared with None."""
        self._advance(now)
        self._operator = None if leader is None else Leader(leader)
        self._check_desire()

    def handle_deadline(self, now: float) -> None:
        """Leave STARTING, or let a lease lapse, if its time has come (safe to call early)."""
        self._advance(now)

    def receive(self, msg: Message | EpochTag, now: float) -> None:
        """Take one message from a participant and queue the one reply it gets.  Pass a time
        read *after* the message arrived: the lease is counted from it."""
        self._advance(now)
        if isinstance(msg, Request):
            self._on_request(msg, now)
        elif isinstance(msg, Release):
            self._on_release(msg, now)
        else:
            self.counters.remote_errors += 1
            self.last_remote_error = RemoteProtocolError(
                f"arbiter got {type(msg).__name__}", key=KEY)

    def receive_bytes(self, data: bytes, now: float) -> None:
        try:
            msg = decode(data)
        except RemoteProtocolError as e:
            self.counters.bad_bytes += 1
            self.last_remote_error = e
            self._advance(now)
            return
        self.receive(msg, now)

    def next_messages(self, now: float) -> list[Message]:
        """The replies to send, each addressed by ``(to, seq)`` to the query it answers."""
        self._advance(now)
        out, self._outbox = self._outbox, []
        return out

    def bytes_to_send(self, now: float) -> list[bytes]:
        return [encode(m) for m in self.next_messages(now)]

    # -- internals ---------------------------------------------------------------------------

    def _advance(self, now: float) -> None:
        if not now >= self._now:  # also catches NaN
            _check_now(now, self._now)
        self._now = now
        if self._state is AState.STARTING and now >= self._quiet_until:
            self._fire(AEvent.QUIET_ELAPSED)
        elif self._state in (AState.HELD, AState.REVOKING) and now >= self._view_expiry:
            self._holder = None
            self._fire(AEvent.LEASE_EXPIRED)

    def _check_desire(self) -> None:
        self._desired = self._compute_desired()
        if self._state is AState.HELD and (
                self._holder is None or self._desired is not _LEADER_OF[self._holder]):
            self._fire(AEvent.DESIRE_CHANGED)

    def _reply(self, to: Side, seq: int, epoch: int, leader: Leader, now: float) -> None:
        self._outbox.append(Reply(to, seq, epoch, leader, self.params.lease_s, now))

    def _on_request(self, msg: Request, now: float) -> None:
        view = self._sides[msg.side]
        if msg.seq > view.last_seq:
            view.last_seq = msg.seq
            if view.wants_lead is not msg.wants_lead:
                view.wants_lead = msg.wants_lead
                self._check_desire()
        if self._state in (AState.STARTING, AState.VACANT):
            self._epoch = max(self._epoch, msg.epoch_seen)
        if msg.side is self._holder:
            event = AEvent.REQ_HOLDER
        elif self._desired is _LEADER_OF[msg.side]:
            event = AEvent.REQ_DESIRED
        else:
            event = AEvent.REQ_OTHER
        before = self._state
        self._fire(event)
        if before is AState.STARTING:
            self._reply(msg.side, msg.seq, self._epoch, Leader.NOBODY, now)
        elif before is AState.VACANT:
            if event is AEvent.REQ_DESIRED:
                self._epoch += 1
                self._holder = msg.side
                self._view_expiry = now + self.params.lease_s
                self._reply(msg.side, msg.seq, self._epoch, _LEADER_OF[msg.side], now)
            else:
                self._reply(msg.side, msg.seq, self._epoch, Leader.NOBODY, now)
        else:
            assert self._holder is not None
            if before is AState.HELD and event is AEvent.REQ_HOLDER:
                self._view_expiry = max(self._view_expiry, now + self.params.lease_s)
                self._reply(msg.side, msg.seq, self._epoch, _LEADER_OF[msg.side], now)
            elif event is AEvent.REQ_HOLDER:  # REVOKING: no renewal, stop and release
                self._reply(msg.side, msg.seq, self._epoch, Leader.NOBODY, now)
            else:  # the other side follows the (still running) holder
                self._reply(msg.side, msg.seq, self._epoch, _LEADER_OF[self._holder], now)

    def _on_release(self, msg: Release, now: float) -> None:
        if (self._state in (AState.HELD, AState.REVOKING) and msg.side is self._holder
                and msg.epoch == self._epoch):
            self._holder = None
            self._fire(AEvent.RELEASED)
        else:
            self.counters.stale += 1
        # The ack names the released epoch and NOBODY: it can close nothing but that epoch,
        # and it is never a grant (a grant must extend the arbiter's view of the lease).
        self._reply(msg.side, msg.seq, msg.epoch, Leader.NOBODY, now)

    def _fire(self, event: AEvent) -> None:
        new = ARBITER_TRANSITIONS.get((self._state, event))
        if new is None:
            new = next_state(ARBITER_TRANSITIONS, self._state, event)  # raises
        self.last_transition = (self._state, event, new)
        self._state = new


__all__ = [
    "ARBITER_TRANSITIONS", "KEY", "MAGIC", "PARTICIPANT_TRANSITIONS", "VERSION", "AEvent",
    "AState", "Arbiter", "ArbiterParams", "Counters", "EpochTag", "Kind", "Leader", "Message",
    "PEvent", "PState", "Participant", "Release", "Reply", "Request", "Role", "Side", "decode",
    "encode", "next_state",
]
