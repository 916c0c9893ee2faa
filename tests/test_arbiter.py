"""protocols.arbiter: codec, both state tables pair by pair, a back-to-back pair on a manual
clock, a randomized discrete-event test of ≥ 10⁵ handovers, and hypothesis properties.

Oracles: the byte layout written down in docs/arbiter.md (exact fixtures); the transition
tables themselves (every (state, event) pair is either driven through the real object and
its listed next state asserted, or shown to raise the documented LocalProtocolError); and
for the randomized tests an independent checker that sees only true time, what the network
delivered and what each side answered (invariants I1–I3 of reliability.md §6.3).
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
import struct
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
)

from companion.core import roles
from protocols.arbiter import (
    ARBITER_TRANSITIONS,
    PARTICIPANT_TRANSITIONS,
    AEvent,
    Arbiter,
    ArbiterParams,
    AState,
    EpochTag,
    Leader,
    Participant,
    PEvent,
    PState,
    Release,
    Reply,
    Request,
    Role,
    Side,
    decode,
    encode,
    next_state,
)
from protocols.errors import LocalProtocolError, RemoteProtocolError

P = ArbiterParams()
QUIET = P.quiet_s  # 0.51 s
HOLDER_L = P.holder_lease_s  # 0.47 s


# ============================================================================================
# Codec


def test_params_defaults_and_derived_margins():
    assert (P.lease_s, P.renew_period_s, P.clock_rate_bound) == (0.5, 0.1, 0.01)
    assert (P.max_force_age_s, P.max_command_age_s) == (0.1, 0.5)
    assert HOLDER_L == pytest.approx(0.5 * 0.98 - 0.02)  # 0.47 s
    assert QUIET == pytest.approx(0.51)
    # The safety margin: the holder's lease ends in true time before the arbiter's view,
    # for the worst pair of clock rates (holder slow, arbiter fast) even at zero delay.
    rho = P.clock_rate_bound
    assert HOLDER_L / (1 - rho) < P.lease_s / (1 + rho)
    with pytest.raises(LocalProtocolError):
        ArbiterParams(lease_s=0.15)  # less than two renew periods
    with pytest.raises(LocalProtocolError):
        ArbiterParams(max_force_age_s=math.nan)


def test_sides_match_companion_roles():
    assert Side.QUAD == roles.QUAD_LEADS and Side.ROVER == roles.ROVER_LEADS


FIXTURES = [
    (Request(Side.ROVER, 7, 3, True),
     b"SA\x01\x01" + b"\x01" + (7).to_bytes(8, "big") + (3).to_bytes(8, "big") + b"\x01"),
    (Release(Side.QUAD, 9, 4),
     b"SA\x01\x02" + b"\x00" + (9).to_bytes(8, "big") + (4).to_bytes(8, "big")),
    (Reply(Side.QUAD, 9, 5, Leader.NOBODY, 0.5, 12.25),
     b"SA\x01\x03" + b"\x00" + (9).to_bytes(8, "big") + (5).to_bytes(8, "big") + b"\xff"
     + struct.pack(">d", 0.5) + struct.pack(">d", 12.25)),
    (EpochTag(5, 1.5), b"SA\x01\x04" + (5).to_bytes(8, "big") + struct.pack(">d", 1.5)),
]


@pytest.mark.parametrize(("msg", "wire"), FIXTURES, ids=lambda x: type(x).__name__)
def test_codec_exact_bytes(msg, wire):
    assert encode(msg) == wire
    assert decode(wire) == msg
    assert len(wire) == {Request: 22, Release: 21, Reply: 38, EpochTag: 20}[type(msg)]


@pytest.mark.parametrize(("wire", "reason"), [
    (b"", "short frame"),
    (b"SB\x01\x01" + bytes(18), "bad magic"),
    (b"SA\x02\x01" + bytes(18), "unsupported version 2"),
    (b"SA\x01\x09", "unknown kind 9"),
    (b"SA\x01\x01" + bytes(17), "want 18"),
    (b"SA\x01\x01\x02" + bytes(17), "bad side 2"),
    (b"SA\x01\x01\x00" + bytes(16) + b"\x02", "unknown request flags"),
    (FIXTURES[2][1][:21] + b"\x07" + FIXTURES[2][1][22:], "bad leader 7"),
    (FIXTURES[2][1][:22] + struct.pack(">d", -1.0) + FIXTURES[2][1][30:], "bad lease"),
    (FIXTURES[2][1][:30] + struct.pack(">d", math.inf), "non-finite"),
])
def test_decode_rejects_garbage_as_remote_error(wire, reason):
    with pytest.raises(RemoteProtocolError, match=reason) as e:
        decode(wire)
    assert e.value.key == "arbiter"


@pytest.mark.parametrize("msg", [
    Request(Side.QUAD, -1, 0, False), Request(Side.QUAD, 2**64, 0, False),
    Release(Side.QUAD, 1, True),
    Reply(Side.QUAD, 1, 1, Leader.QUAD, 0.0, 0.0),
    Reply(Side.QUAD, 1, 1, Leader.QUAD, 0.5, math.nan),
    EpochTag(1, math.inf),
])
def test_encode_rejects_our_bad_fields_as_local_error(msg):
    with pytest.raises(LocalProtocolError):
        encode(msg)


@settings(max_examples=3000, deadline=None)
@given(st.one_of(st.binary(max_size=64),
                 st.builds(lambda k, b: b"SA\x01" + bytes([k]) + b,
                           st.integers(0, 255), st.binary(max_size=40))))
def test_decode_random_bytes_raises_only_remote_error(data):
    try:
        msg = decode(data)
    except RemoteProtocolError:
        return
    assert encode(msg) == data  # whatever decodes is exactly one canonical frame


_u64 = st.integers(0, 2**64 - 1)
_sides = st.sampled_from(Side)
_messages = st.one_of(
    st.builds(Request, _sides, _u64, _u64, st.booleans()),
    st.builds(Release, _sides, _u64, _u64),
    st.builds(Reply, _sides, _u64, _u64, st.sampled_from(Leader),
              st.floats(1e-6, 60.0), st.floats(allow_nan=False, allow_infinity=False)),
    st.builds(EpochTag, _u64, st.floats(allow_nan=False, allow_infinity=False)),
)


@settings(max_examples=1000, deadline=None)
@given(_messages)
def test_codec_round_trip(msg):
    assert decode(encode(msg)) == msg


# ============================================================================================
# Participant table, pair by pair, on a manual clock


def _request(p: Participant, now: float) -> Request:
    """Force a request out of ``p`` at ``now`` (its next poll time or later)."""
    msgs = p.next_messages(max(now, p.deadline()))
    reqs = [m for m in msgs if isinstance(m, Request)]
    assert reqs, msgs
    return reqs[-1]


def _reply(p: Participant, req: Request, epoch: int, leader: Leader, t_auth: float = 0.0) -> Reply:
    return Reply(p.side, req.seq, epoch, leader, P.lease_s, t_auth)


def _participant_in(state: PState) -> tuple[Participant, float]:
    """The rover's side in ``state`` at local time 0 (epoch 1 if not HOLDING)."""
    p = Participant(Side.ROVER)
    req = _request(p, 0.0)
    if state is PState.FOLLOWING:
        p.receive(_reply(p, req, 1, Leader.QUAD), 0.0)
    elif state is PState.LEADING:
        p.receive(_reply(p, req, 1, Leader.ROVER), 0.0)
    assert p.state is state
    return p, 0.0


def _fire_participant(p: Participant, now: float, event: PEvent) -> float:
    """Make ``event`` happen to ``p`` through its public API; returns the time it happened."""
    state = p.state
    if event is PEvent.GRANTED_LEAD:
        now += 0.1
        req = _request(p, now)
        epoch = 1 if state in (PState.HOLDING, PState.LEADING) else 2
        p.receive(_reply(p, req, epoch, Leader.ROVER), now + 0.01)
        assert p.lease_expiry == pytest.approx(now + HOLDER_L)
        return now + 0.01
    if event is PEvent.GRANTED_FOLLOW:
        now += 0.1
        req = _request(p, now)
        epoch = 2 if state is PState.LEADING else 1
        p.receive(_reply(p, req, epoch, Leader.QUAD), now + 0.01)
        return now + 0.01
    if event is PEvent.TOLD_HOLD:
        now += 0.1
        req = _request(p, now)
        p.receive(_reply(p, req, max(p.epoch, 1), Leader.NOBODY), now + 0.01)
        releases = [m for m in p.next_messages(now + 0.01) if isinstance(m, Release)]
        # the holder releases the epoch; so does a side that never heard of it (a grant to
        # it may have been lost); a follower does not
        assert [r.epoch for r in releases] == ([] if state is PState.FOLLOWING else [1])
        return now + 0.01
    if event is PEvent.LEASE_EXPIRED:
        expiry = p.lease_expiry
        while now < expiry:  # polls go unanswered
            now = min(p.deadline(), expiry)
            p.handle_deadline(now)
            p.next_messages(now)
        assert now == expiry and p.role(now) is Role.HOLD
        return now
    if event is PEvent.EPOCH_ADVANCED:
        assert not p.accept_command(p.epoch + 1, now, now)
        return now
    if event is PEvent.STOOD_DOWN:
        p.stand_down(now)
        out = p.next_messages(now)
        assert any(isinstance(m, Release) for m in out) == (state is PState.LEADING)
        return now
    raise AssertionError(event)


@pytest.mark.parametrize(("state", "event"), list(itertools.product(PState, PEvent)),
                         ids=lambda x: x.name)
def test_participant_every_state_event_pair(state, event):
    if (state, event) not in PARTICIPANT_TRANSITIONS:
        # The documented impossible pair: HOLDING has no lease to expire.
        assert (state, event) == (PState.HOLDING, PEvent.LEASE_EXPIRED)
        with pytest.raises(LocalProtocolError, match="impossible in state HOLDING"):
            next_state(PARTICIPANT_TRANSITIONS, state, event)
        p, now = _participant_in(state)
        p.handle_deadline(now + 10.0)  # a deadline in HOLDING expires nothing
        assert p.state is PState.HOLDING and p.last_transition is None
        return
    p, now = _participant_in(state)
    now = _fire_participant(p, now, event)
    expected = PARTICIPANT_TRANSITIONS[(state, event)]
    assert p.last_transition == (state, event, expected)
    assert p.state is expected
    want_role = {PState.HOLDING: Role.HOLD, PState.FOLLOWING: Role.FOLLOW,
                 PState.LEADING: Role.LEAD}[expected]
    assert p.role(now) is want_role


def test_participant_table_covers_all_but_the_documented_pair():
    missing = set(itertools.product(PState, PEvent)) - set(PARTICIPANT_TRANSITIONS)
    assert missing == {(PState.HOLDING, PEvent.LEASE_EXPIRED)}
    # every doubt ends in HOLDING; only a grant leaves it
    for (s, e), n in PARTICIPANT_TRANSITIONS.items():
        if e not in (PEvent.GRANTED_LEAD, PEvent.GRANTED_FOLLOW):
            assert n is PState.HOLDING, (s, e)


def test_participant_lease_is_anchored_at_send_and_shortened_by_margin():
    p = Participant(Side.QUAD)
    req = _request(p, 10.0)
    p.receive(_reply(p, req, 1, Leader.QUAD), 10.3)  # slow reply: 300 ms
    assert p.lease_expiry == pytest.approx(10.0 + HOLDER_L)
    assert p.role(10.0 + HOLDER_L - 1e-6) is Role.LEAD and p.role(10.0 + HOLDER_L) is Role.HOLD
    assert p.deadline() == pytest.approx(10.1)  # next renew before the expiry


def test_participant_drops_stale_closed_and_inconsistent_replies():
    p, _ = _participant_in(PState.LEADING)  # rover leads epoch 1
    req = _request(p, 0.1)
    p.receive(_reply(p, req, 0, Leader.QUAD), 0.1)  # older epoch
    assert p.counters.stale == 1 and p.state is PState.LEADING
    p.receive(_reply(p, req, 1, Leader.QUAD), 0.1)  # same epoch, other leader: peer's fault
    assert p.counters.remote_errors == 1 and p.state is PState.LEADING
    assert "names QUAD" in str(p.last_remote_error)
    p.receive(_reply(p, req, 1, Leader.NOBODY), 0.1)  # revoked: closes epoch 1
    assert [type(m) for m in p.next_messages(0.1)] == [Release]
    p.receive(_reply(p, req, 1, Leader.ROVER), 0.11)  # a late renewal of the closed epoch
    assert p.state is PState.HOLDING and p.counters.stale == 2
    p.receive(Request(Side.QUAD, 1, 0, False), 0.12)  # wrong kind: counted, not raised
    assert p.counters.remote_errors == 2
    p.receive_bytes(b"\x00garbage", 0.12)
    assert p.counters.bad_bytes == 1
    with pytest.raises(LocalProtocolError, match="backwards"):
        p.handle_deadline(0.0)


def test_participant_reply_to_unknown_request_cannot_grant():
    p = Participant(Side.ROVER)
    _request(p, 0.0)
    p.receive(Reply(Side.ROVER, 999, 3, Leader.ROVER, 0.5, 0.0), 0.01)
    assert p.state is PState.HOLDING and p.epoch == 3
    assert p.last_transition == (PState.HOLDING, PEvent.EPOCH_ADVANCED, PState.HOLDING)


# ============================================================================================
# Fencing and ages


def test_accept_command_fences_by_epoch_role_and_age():
    p, now = _participant_in(PState.FOLLOWING)  # epoch 1
    assert p.accept_command(1, now, now)
    assert not p.accept_command(0, now, now)  # older epoch: fenced
    assert p.counters.fenced_commands == 1
    age = P.max_command_age_s * (1 - P.clock_rate_bound)  # 0.495 s local
    assert p.accept_command(1, 0.4 - age, 0.4)
    assert not p.accept_command(1, 0.4 - age - 1e-6, 0.4)
    assert not p.accept_command(1, 0.5, 0.4)  # from the future: age unknown
    assert not p.accept_command(2, 0.4, 0.4)  # newer epoch: we no longer know our role
    assert p.state is PState.HOLDING and p.epoch == 2
    assert not p.accept_command(1, 0.4, 0.4)
    u = Participant(Side.ROVER, fencing=False)  # the test-only mutation
    req = _request(u, 0.0)
    u.receive(_reply(u, req, 2, Leader.QUAD), 0.0)
    assert u.accept_command(1, 0.0, 0.0)  # an older epoch gets through


def test_accept_force_estimate_only_fresh_current_epoch_follower():
    p, _ = _participant_in(PState.FOLLOWING)
    limit = P.max_force_age_s * (1 - P.clock_rate_bound)  # 99 ms on a clock up to 1 % slow
    assert p.accept_force_estimate(1, 0.2 - limit, 0.2)
    assert not p.accept_force_estimate(1, 0.2 - limit - 1e-6, 0.2)
    assert not p.accept_force_estimate(0, 0.2, 0.2)
    leader, _ = _participant_in(PState.LEADING)
    assert not leader.accept_force_estimate(1, 0.0, 0.0)  # a leader never uses the force
    holding, _ = _participant_in(PState.HOLDING)
    assert not holding.accept_force_estimate(0, 0.0, 0.0)


def test_local_time_of_bounds_the_arbiters_clock_under_drift():
    """Arbiter clock a(T) = 100 + 1.01·T, participant l(T) = −5 + 0.99·T; one-way delay 30 ms.
    The mapped stamp is never later than the true local time of the stamp (age never
    underestimated), and within the delay + drift terms of it."""
    rho = P.clock_rate_bound
    a = lambda t: 100 + (1 + rho) * t  # noqa: E731
    l = lambda t: -5 + (1 - rho) * t  # noqa: E731
    p = Participant(Side.ROVER)
    assert p.local_time_of(0.0) is None
    t = 0.0
    for _ in range(8):
        req = _request(p, l(t))
        p.receive(Reply(Side.ROVER, req.seq, 0, Leader.NOBODY, 0.5, a(t + 0.03)), l(t + 0.06))
        t += 0.1
    for true_s in (0.5, 0.75, 0.9, 1.2):
        bound = p.local_time_of(a(true_s))
        assert bound is not None
        assert bound <= l(true_s) + 1e-12
        # delay + the clock's step + 2ρ·(time since the sample)
        assert l(true_s) - bound < 0.03 + P.authority_clock_step_s + 0.02


@pytest.mark.parametrize("step_s", [0.02, 0.0])
def test_local_time_of_bounds_a_stepped_arbiter_clock(step_s):
    """The companion's arbiter reads the vehicle clock, which in lockstep moves once per 20 ms
    tick: a(T) = 20 ms·floor(T / 20 ms). Polls every 0.1 s off that grid, each answered at a
    random instant up to 30 ms after it was sent. With ``authority_clock_step_s`` = 0.02 (the
    default) the mapped stamp of any reading is never later than the earliest true local time
    of that reading (its step's start): no age is underestimated, none is seen in the future.
    With 0,
    as before the option, some reading maps later than that: a fresh command looked up to a
    step in the future, and was refused."""
    rng = random.Random(4)
    tick = 0.02
    a = lambda t: tick * math.floor(t / tick + 1e-9)  # noqa: E731
    p = Participant(Side.ROVER, ArbiterParams(authority_clock_step_s=step_s))
    late = 0
    t = 0.013   # the polls off the clock's 20 ms grid, as the rover's are off the companion's
    for _ in range(200):
        req = _request(p, t)
        t_req = p.deadline() - P.renew_period_s   # the request went out at its poll time
        answered = t_req + rng.uniform(0.0, 0.03)
        p.receive(Reply(Side.ROVER, req.seq, 0, Leader.NOBODY, 0.5, a(answered)),
                  answered + 0.001)
        for k in range(-3, 8):   # readings around the answer's, before and after it
            reading = a(answered) + k * tick
            bound = p.local_time_of(reading)
            assert bound is not None
            if bound > reading + 1e-12:   # read no earlier than its step's start
                late += 1
        t = t_req + P.renew_period_s
    if step_s > 0:
        assert late == 0
    else:
        assert late > 0


def test_a_command_from_the_companions_tick_is_fresh_in_lockstep():
    """The lockstep case the step is for: the rover polls at its tick t = 1.02 s (ahead, while
    the companion computes the tick 1.00); the companion answers before the ATTITUDE of 1.00
    is in, its clock still at 0.98. The cmd_vel it then computes for 1.00 arrives at the
    rover's tick 1.02: its mapped stamp is 1.02 (age 0), accepted; with a continuous-clock
    bound (step 0) it mapped to 1.0398, 'in the future', and was refused."""
    for step_s, accepted in ((0.02, True), (0.0, False)):
        p = Participant(Side.ROVER, ArbiterParams(authority_clock_step_s=step_s))
        req = _request(p, 1.02)
        p.receive(_reply(p, req, 1, Leader.QUAD, t_auth=0.98), 1.02)
        assert p.role(1.02) is Role.FOLLOW
        stamp = p.local_time_of(1.00)
        assert stamp is not None
        assert p.accept_command(1, stamp, 1.02) is accepted, (step_s, stamp)


# ============================================================================================
# Arbiter table, pair by pair


def _arbiter_in(state: AState, *, revoke_to_nobody: bool = False) -> tuple[Arbiter, float]:
    a = Arbiter(0.0, schedule=Side.QUAD)
    now = 0.0
    if state is AState.STARTING:
        return a, now
    now = QUIET
    a.handle_deadline(now)
    if state is AState.VACANT:
        return a, now
    a.receive(Request(Side.QUAD, 1, 0, False), now)
    (grant,) = a.next_messages(now)
    assert grant == Reply(Side.QUAD, 1, 1, Leader.QUAD, 0.5, now)
    if state is AState.HELD:
        return a, now
    if revoke_to_nobody:
        a.set_operator(Leader.NOBODY, now)
    else:
        a.set_schedule(Side.ROVER, now)
    assert a.state is AState.REVOKING
    return a, now


def _fire_arbiter(a: Arbiter, now: float, event: AEvent) -> list[Reply]:
    state = a.state
    if event is AEvent.QUIET_ELAPSED:
        assert a.deadline() == pytest.approx(QUIET)
        a.handle_deadline(QUIET)
    elif event is AEvent.REQ_HOLDER:
        a.receive(Request(Side.QUAD, 2, 1, False), now + 0.1)
    elif event is AEvent.REQ_DESIRED:
        side = Side.ROVER if state is AState.REVOKING else Side.QUAD
        a.receive(Request(side, 2, 0, False), now + 0.1)
    elif event is AEvent.REQ_OTHER:
        a.receive(Request(Side.ROVER, 2, 0, False), now + 0.1)
    elif event is AEvent.RELEASED:
        a.receive(Release(Side.QUAD, 2, 1), now + 0.1)
    elif event is AEvent.LEASE_EXPIRED:
        d = a.deadline()
        assert d == pytest.approx(now + P.lease_s)
        a.handle_deadline(d - 1e-9)
        assert a.state is state  # not a moment early
        a.handle_deadline(d)
    elif event is AEvent.DESIRE_CHANGED:
        a.set_schedule(Side.ROVER, now)
    else:
        raise AssertionError(event)
    return [m for m in a.next_messages(a._now) if isinstance(m, Reply)]


_EXPECTED_REPLY = {  # (state, event) -> (epoch, leader) of the one reply, None: no reply
    (AState.STARTING, AEvent.REQ_DESIRED): (0, Leader.NOBODY),
    (AState.STARTING, AEvent.REQ_OTHER): (0, Leader.NOBODY),
    (AState.VACANT, AEvent.REQ_DESIRED): (1, Leader.QUAD),  # the grant of a new epoch
    (AState.VACANT, AEvent.REQ_OTHER): (0, Leader.NOBODY),
    (AState.HELD, AEvent.REQ_HOLDER): (1, Leader.QUAD),  # renewal
    (AState.HELD, AEvent.REQ_OTHER): (1, Leader.QUAD),  # follow the holder
    (AState.HELD, AEvent.RELEASED): (1, Leader.NOBODY),  # release ack
    (AState.REVOKING, AEvent.REQ_HOLDER): (1, Leader.NOBODY),  # revoke: stop and release
    (AState.REVOKING, AEvent.REQ_DESIRED): (1, Leader.QUAD),  # keep following for now
    (AState.REVOKING, AEvent.REQ_OTHER): (1, Leader.QUAD),
    (AState.REVOKING, AEvent.RELEASED): (1, Leader.NOBODY),
}


@pytest.mark.parametrize(("state", "event"), list(itertools.product(AState, AEvent)),
                         ids=lambda x: x.name)
def test_arbiter_every_state_event_pair(state, event):
    if (state, event) not in ARBITER_TRANSITIONS:
        with pytest.raises(LocalProtocolError, match=f"{event.name} is impossible"):
            next_state(ARBITER_TRANSITIONS, state, event)
        return
    a, now = _arbiter_in(state, revoke_to_nobody=(state, event) == (AState.REVOKING,
                                                                     AEvent.REQ_OTHER))
    replies = _fire_arbiter(a, now, event)
    expected = ARBITER_TRANSITIONS[(state, event)]
    assert a.last_transition == (state, event, expected)
    assert a.state is expected
    want = _EXPECTED_REPLY.get((state, event))
    assert [(r.epoch, r.leader) for r in replies] == ([want] if want else [])
    assert (a.holder is not None) == (expected in (AState.HELD, AState.REVOKING))


def test_arbiter_missing_pairs_are_exactly_the_documented_ones():
    missing = set(itertools.product(AState, AEvent)) - set(ARBITER_TRANSITIONS)
    no_holder = {AEvent.REQ_HOLDER, AEvent.RELEASED, AEvent.LEASE_EXPIRED,
                 AEvent.DESIRE_CHANGED}
    assert missing == (
        {(AState.STARTING, e) for e in no_holder}
        | {(AState.VACANT, e) for e in no_holder | {AEvent.QUIET_ELAPSED}}
        | {(AState.HELD, AEvent.QUIET_ELAPSED), (AState.HELD, AEvent.REQ_DESIRED)}
        | {(AState.REVOKING, AEvent.QUIET_ELAPSED), (AState.REVOKING, AEvent.DESIRE_CHANGED)})
    # only VACANT grants, and nothing goes from REVOKING back to HELD
    assert [k for k, v in ARBITER_TRANSITIONS.items() if v is AState.HELD and k[0] is not
            AState.HELD] == [(AState.VACANT, AEvent.REQ_DESIRED)]


def test_arbiter_stale_messages_and_priorities():
    a, now = _arbiter_in(AState.HELD)
    a.receive(Release(Side.QUAD, 5, 0), now)  # older epoch: counted, acked, no state change
    assert a.state is AState.HELD and a.counters.stale == 1
    assert a.next_messages(now) == [Reply(Side.QUAD, 5, 0, Leader.NOBODY, 0.5, now)]
    a.receive(Reply(Side.QUAD, 1, 1, Leader.QUAD, 0.5, 0.0), now)
    assert a.counters.remote_errors == 1
    a.receive_bytes(b"SA\x01", now)
    assert a.counters.bad_bytes == 1
    # priorities: operator > the one side asking > schedule
    assert a.desired() is Leader.QUAD
    a.receive(Request(Side.ROVER, 3, 1, True), now)  # obstacle ahead
    assert a.desired() is Leader.ROVER and a.state is AState.REVOKING
    a.receive(Request(Side.ROVER, 2, 1, False), now)  # an older request does not undo it
    assert a.desired() is Leader.ROVER
    a.set_operator(Leader.QUAD, now)
    assert a.desired() is Leader.QUAD
    a.set_operator(None, now)
    a.set_schedule(Side.ROVER, now)
    assert a.desired() is Leader.ROVER


def test_restarted_arbiter_waits_and_continues_above_seen_epochs():
    a = Arbiter(100.0)
    a.receive(Request(Side.QUAD, 50, 41, False), 100.2)
    assert a.next_messages(100.2)[0].leader is Leader.NOBODY
    a.receive(Request(Side.QUAD, 51, 41, False), 100.0 + QUIET)
    grant = a.next_messages(100.0 + QUIET)[0]
    assert (grant.epoch, grant.leader) == (42, Leader.QUAD)


# ============================================================================================
# A pair helper (h11 ConnectionPair style): arbiter and both sides back to back


class ArbiterPair:
    """The arbiter and both participants wired back to back on one manual clock.

    True time ``t`` advances in integer milliseconds; each agent reads its own clock
    ``offset + rate·t``.  Messages are delivered at once and in order, except on cut links.
    Every :meth:`step` checks that there are never two leaders.
    """

    def __init__(self, *, rates: tuple[float, float, float] = (1.0, 1.0, 1.0),
                 offsets: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 schedule: Side = Side.QUAD, wire: bool = False) -> None:
        self.rates, self.offsets = rates, offsets
        self.ms = 0
        self.wire = wire
        self.arbiter = Arbiter(self.local(0), schedule=schedule)
        self.sides = {Side.QUAD: Participant(Side.QUAD), Side.ROVER: Participant(Side.ROVER)}
        self.cut: set[Side] = set()
        self.history: list[tuple[int, Role, Role]] = []

    @property
    def t(self) -> float:
        return self.ms / 1000

    def local(self, i: int) -> float:
        return self.offsets[i] + self.rates[i] * self.t

    def roles(self) -> tuple[Role, Role]:
        return (self.sides[Side.QUAD].role(self.local(1)),
                self.sides[Side.ROVER].role(self.local(2)))

    def _out(self, obj: Participant | Arbiter, now: float) -> list[object]:
        return list(obj.bytes_to_send(now)) if self.wire else list(obj.next_messages(now))

    def exchange(self) -> None:
        a_now = self.local(0)
        self.arbiter.handle_deadline(a_now)
        pending = True
        while pending:
            pending = False
            for side, p in self.sides.items():
                now = self.local(1 + side)
                p.handle_deadline(now)
                for m in self._out(p, now):
                    if side in self.cut:
                        continue
                    pending = True
                    if self.wire:
                        self.arbiter.receive_bytes(m, a_now)
                    else:
                        self.arbiter.receive(m, a_now)
            for r in self._out(self.arbiter, a_now):
                to = decode(r).to if self.wire else r.to
                if to in self.cut:
                    continue
                pending = True
                p = self.sides[to]
                if self.wire:
                    p.receive_bytes(r, self.local(1 + to))
                else:
                    p.receive(r, self.local(1 + to))

    def step(self, ms: int = 1) -> None:
        for _ in range(ms):
            self.ms += 1
            self.exchange()
            q, r = self.roles()
            assert not (q is Role.LEAD and r is Role.LEAD), f"two leaders at {self.t}"
            if not self.history or self.history[-1][1:] != (q, r):
                self.history.append((self.ms, q, r))

    def run_until(self, want: tuple[Role, Role], limit_ms: int = 5000) -> int:
        start = self.ms
        while self.roles() != want:
            assert self.ms - start < limit_ms, (want, self.history[-5:])
            self.step()
        return self.ms


LEAD, FOLLOW, HOLD = Role.LEAD, Role.FOLLOW, Role.HOLD


@pytest.mark.parametrize("wire", [False, True], ids=["objects", "bytes"])
def test_pair_startup_then_obstacle_handover_and_back(wire):
    pair = ArbiterPair(wire=wire)
    pair.step(0)
    pair.exchange()
    assert pair.roles() == (HOLD, HOLD)
    # quiet 510 ms; the next polls, 100 ms apart, come just after: the quad (by schedule)
    # leads, epoch 1
    assert 600 <= pair.run_until((LEAD, FOLLOW)) <= 610
    assert pair.arbiter.epoch == 1
    rover = pair.sides[Side.ROVER]
    rover.set_wants_lead(True, pair.local(2))  # obstacle ahead
    t_ask = pair.ms
    pair.step()  # the request goes out at once; the quad is told to release at its renew
    ms = pair.run_until((FOLLOW, LEAD))
    assert pair.arbiter.epoch == 2
    assert ms - t_ask <= 2 * P.renew_period_s * 1000 + 2
    # on the way the quad held while the rover still followed (step() checks every ms
    # that there are never two leaders)
    assert (HOLD, FOLLOW) in [h[1:] for h in pair.history]
    rover.set_wants_lead(False, pair.local(2))  # past it: hand back
    pair.run_until((LEAD, FOLLOW))
    assert pair.arbiter.epoch == 3
    assert rover.counters.remote_errors == rover.counters.bad_bytes == 0


def test_pair_operator_hold_all_and_schedule_swap():
    pair = ArbiterPair()
    pair.run_until((LEAD, FOLLOW))
    pair.arbiter.set_operator(Leader.NOBODY, pair.local(0))
    pair.run_until((HOLD, HOLD), limit_ms=300)
    pair.step(2000)
    assert pair.roles() == (HOLD, HOLD) and pair.arbiter.state is AState.VACANT
    pair.arbiter.set_operator(None, pair.local(0))
    pair.arbiter.set_schedule(Side.ROVER, pair.local(0))  # the §4.1 swap
    pair.run_until((FOLLOW, LEAD), limit_ms=300)


def test_pair_silent_leader_everyone_holds_then_regrant():
    """The quad's link dies: it stops leading by itself within L(1−2ρ) of its last request;
    the arbiter waits out L from its last receipt; the rover, not desired, holds meanwhile;
    nothing is granted until the quad is back (it is still the scheduled leader)."""
    pair = ArbiterPair(rates=(1.01, 0.99, 1.0))  # arbiter fast, quad slow: the worst case
    pair.run_until((LEAD, FOLLOW))
    pair.step(50)
    quad = pair.sides[Side.QUAD]
    last_req_local = quad.lease_expiry - HOLDER_L
    pair.cut = {Side.QUAD}
    t_quad_stop = pair.run_until((HOLD, FOLLOW))
    while pair.arbiter.state is not AState.VACANT:
        pair.step()
    t_arb_vacant = pair.ms
    # the holder stops first, by the tick guard plus the drift margin
    assert t_arb_vacant - t_quad_stop >= 19
    assert (t_quad_stop / 1000) * 0.99 == pytest.approx(last_req_local + HOLDER_L, abs=0.002)
    pair.run_until((HOLD, HOLD), limit_ms=200)
    pair.step(1000)
    assert pair.roles() == (HOLD, HOLD)
    pair.cut = set()
    pair.run_until((LEAD, FOLLOW), limit_ms=300)
    assert pair.arbiter.epoch == 2


def test_pair_stand_down_releases_without_waiting_for_the_lease():
    pair = ArbiterPair()
    pair.run_until((LEAD, FOLLOW))
    pair.arbiter.set_schedule(Side.ROVER, pair.local(0))
    pair.sides[Side.QUAD].stand_down(pair.local(1))
    t0 = pair.ms
    assert pair.roles()[0] is HOLD
    while pair.roles()[1] is not LEAD:
        pair.step()
    assert pair.ms - t0 <= 101  # the rover's next poll, not the 0.5 s lease
    pair.run_until((FOLLOW, LEAD), limit_ms=101)  # and the quad's next poll


# ============================================================================================
# Randomized discrete-event test (reliability.md §6.3)

_MSG, _CMD, _FORCE = 0, 1, 2


@dataclass
class SimResult:
    """What one seed of :func:`simulate` did and found."""

    seed: int
    fencing: bool
    handovers: int = 0
    """Changes of the leading vehicle (a new epoch taken up by the other side)."""
    grants: int = 0
    """New epochs taken up (handovers + re-grants to the same side)."""
    triggers: int = 0
    sim_time_s: float = 0.0
    sent: int = 0
    lost: int = 0
    duplicated: int = 0
    delivered: int = 0
    two_leader_instants: int = 0
    """I1 violations: a side became leader while the other was one."""
    stale_epoch_applied: int = 0
    """I2 violations: a command applied whose epoch is below one the side had received."""
    commands_applied: int = 0
    commands_refused: int = 0
    stale_force_used: int = 0
    """I3 violations: a force estimate used more than 100 ms (true time) after it was made."""
    forces_used: int = 0
    wall_s: float = 0.0
    cpu_s: float = 0.0


def simulate(seed: int, min_handovers: int, *, fencing: bool = True, loss: float = 0.2,
             dup: float = 0.05, delay_s: tuple[float, float] = (0.001, 0.2),
             drift: float = 0.01, cmd_period_s: float = 0.1,
             trigger_s: tuple[float, float] = (0.05, 1.5),
             participant: type[Participant] = Participant) -> SimResult:
    """Run the arbiter and both sides over a lossy, duplicating, reordering network until
    ``min_handovers`` handovers have happened, checking I1–I3 in true time.

    Agents: 0 the arbiter (with the companion's commander on the same clock), 1 the quad's
    side, 2 the rover's side; each clock is ``offset + rate·T`` with ``rate`` uniform in
    ``1 ± drift``.  Every message (requests, replies, releases, commands, force estimates)
    is lost with probability ``loss``, else delivered after U(delay) and, with probability
    ``dup``, delivered a second time after an independent delay.  Every ``cmd_period_s`` the
    commander sends each side a command tagged with the arbiter's epoch and clock, and the
    follower a force estimate; each side maps the stamp with ``local_time_of`` and asks
    ``accept_command`` / ``accept_force_estimate``.  Every U(trigger) s who should lead flips,
    through one of the three real inputs (operator 15 %, rover obstacle flag, schedule).

    The checker uses only true time and the deliveries: I1 after every delivery to a side
    (the only moments a leader can appear); I2 against the highest epoch the network has
    delivered to that side in any message; I3 against the true creation time of the estimate.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    rng = random.Random(seed)
    rnd, uni = rng.random, rng.uniform
    res = SimResult(seed, fencing)
    rate = [1.0 + uni(-drift, drift) for _ in range(3)]
    off = [uni(-100.0, 100.0) for _ in range(3)]
    last = [-math.inf] * 3
    inf = math.inf

    def local(i: int, t: float) -> float:
        v = off[i] + rate[i] * t
        if v < last[i]:
            v = last[i]
        last[i] = v
        return v

    arb = Arbiter(local(0, 0.0), schedule=Side.QUAD)
    quad = participant(Side.QUAD, fencing=fencing)
    rover = participant(Side.ROVER, fencing=fencing)
    parts: list[Participant] = [quad, quad, rover]  # index = agent
    heap: list[tuple[float, int, int, int, object]] = []
    lo, span = delay_s[0], delay_s[1] - delay_s[0]
    push, pop = heapq.heappush, heapq.heappop
    ticket = itertools.count().__next__  # FIFO among equal times
    n_lost = n_dup = 0

    def send(dest: int, kind: int, payload: object, t: float) -> None:
        nonlocal n_lost, n_dup
        if rnd() < loss:
            n_lost += 1
            return
        push(heap, (t + lo + span * rnd(), ticket(), dest, kind, payload))
        if rnd() < dup:
            n_dup += 1
            push(heap, (t + lo + span * rnd(), ticket(), dest, kind, payload))

    # timers (true time): arbiter deadline, quad, rover, commander, trigger
    timers = [inf, 0.0, 0.0, 0.0, 1.0 + uni(*trigger_s)]

    def arb_timer() -> None:
        d = arb.deadline()
        timers[0] = inf if d is None else (d - off[0]) / rate[0]

    def part_timer(i: int) -> None:
        timers[i] = (parts[i].deadline() - off[i]) / rate[i]

    arb_timer()
    max_seen = [0, 0, 0]
    last_lead_epoch, last_leader = 0, -1
    force_limit = P.max_force_age_s
    t = 0.0
    while res.handovers < min_handovers:
        tm = min(timers)
        if heap and heap[0][0] <= tm:
            t, _, dest, kind, payload = pop(heap)
            if dest == 0:
                la = local(0, t)
                arb.receive(payload, la)
                for m in arb.next_messages(la):
                    send(m.to + 1, _MSG, m, t)
                arb_timer()
                continue
            p = parts[dest]
            lp = local(dest, t)
            if kind == _MSG:
                e = payload.epoch
                if e > max_seen[dest]:
                    max_seen[dest] = e
                p.receive(payload, lp)
                for m in p.next_messages(lp):
                    send(0, _MSG, m, t)
                part_timer(dest)
                if p.state is PState.LEADING and p.role(lp) is Role.LEAD:
                    other = 3 - dest
                    if parts[other].role(off[other] + rate[other] * t) is Role.LEAD:
                        res.two_leader_instants += 1
                    if p.epoch > last_lead_epoch:
                        last_lead_epoch = p.epoch
                        res.grants += 1
                        if last_leader not in (-1, dest):
                            res.handovers += 1
                        last_leader = dest
                continue
            epoch, stamp_auth, t_made = payload
            stamp = p.local_time_of(stamp_auth)
            if kind == _CMD:
                if stamp is not None and p.accept_command(epoch, stamp, lp):
                    res.commands_applied += 1
                    if epoch < max_seen[dest]:
                        res.stale_epoch_applied += 1
                else:
                    res.commands_refused += 1
            elif stamp is not None and p.accept_force_estimate(epoch, stamp, lp):
                res.forces_used += 1
                if t - t_made > force_limit:
                    res.stale_force_used += 1
            if epoch > max_seen[dest]:
                max_seen[dest] = epoch
            part_timer(dest)
            continue
        t = tm
        i = timers.index(tm)
        if i == 0:
            d = arb.deadline()
            la = max(local(0, t), d if d is not None else -inf)
            last[0] = la
            arb.handle_deadline(la)
            arb_timer()
        elif i <= 2:
            p = parts[i]
            lp = max(local(i, t), p.deadline())  # the deadline itself, despite rounding
            last[i] = lp
            p.handle_deadline(lp)
            for m in p.next_messages(lp):
                send(0, _MSG, m, t)
            part_timer(i)
        elif i == 3:
            tag = (arb.epoch, local(0, t), t)
            send(1, _CMD, tag, t)
            send(2, _CMD, tag, t)
            h = arb.holder
            if h is not None:  # the force estimate feeds the follower's admittance
                send(2 - h, _FORCE, tag, t)
            timers[3] = t + cmd_period_s
        else:
            res.triggers += 1
            target = Side.ROVER if arb.desired() is Leader.QUAD else Side.QUAD
            u = rnd()
            la = local(0, t)
            if u < 0.15:  # operator command, now and then "both hold"
                arb.set_operator(Leader.NOBODY if rnd() < 0.1 else Leader(target), la)
            else:
                if arb._operator is not None:
                    arb.set_operator(None, la)
                if u < 0.5 and target is Side.ROVER:  # obstacle ahead: the rover asks
                    if not rover.wants_lead:
                        rover.set_wants_lead(True, local(2, t))
                else:  # the schedule; or past the obstacle, the rover hands back
                    if rover.wants_lead:
                        rover.set_wants_lead(False, local(2, t))
                    if arb._schedule is not target:
                        arb.set_schedule(target, la)
                part_timer(2)
            arb_timer()
            timers[4] = t + uni(*trigger_s)
    res.sim_time_s = t
    res.lost, res.duplicated = n_lost, n_dup
    res.sent = ticket() + n_lost - n_dup  # every send is lost or queued; dups queue twice
    res.delivered = res.sent - n_lost + n_dup - len(heap)
    res.wall_s = time.perf_counter() - t0
    res.cpu_s = time.process_time() - c0
    return res


def _run(args: tuple[int, int, bool]) -> SimResult:
    seed, n, fencing = args
    return simulate(seed, n, fencing=fencing)


def _report(results: list[SimResult], wall_s: float) -> str:
    lines = ["seed  handovers  grants  sim_s    sent     lost    dup    I1  I2  I3  "
             "cmds_ok  forces_ok  cpu_s"]
    for r in results:
        lines.append(f"{r.seed:4d}  {r.handovers:9d}  {r.grants:6d}  {r.sim_time_s:7.0f}  "
                     f"{r.sent:7d}  {r.lost / r.sent:5.1%}  {r.duplicated:5d}  "
                     f"{r.two_leader_instants:2d}  {r.stale_epoch_applied:2d}  "
                     f"{r.stale_force_used:2d}  {r.commands_applied:7d}  "
                     f"{r.forces_used:9d}  {r.cpu_s:5.1f}")
    lines.append(f"total handovers {sum(r.handovers for r in results)}, "
                 f"CPU {sum(r.cpu_s for r in results):.1f} s, wall {wall_s:.1f} s on 2 processes")
    return "\n".join(lines)


SEEDS = tuple(range(1, 11))
PER_SEED = 10_000


def test_randomized_handovers_no_split_brain_no_stale_epoch():
    """10 seeds × 10⁴ handovers (run on 2 processes): 20 % loss, 5 % duplication, 1–200 ms
    delay (reordering), ±1 % clock rates; 0 two-leader instants, 0 stale-epoch commands
    applied, 0 force estimates used older than 100 ms."""
    start = time.perf_counter()
    with ProcessPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(_run, [(s, PER_SEED, True) for s in SEEDS]))
    wall = time.perf_counter() - start
    print("\n" + _report(results, wall))
    assert sum(r.handovers for r in results) >= 100_000
    for r in results:
        assert 0.19 < r.lost / r.sent < 0.21
        assert r.commands_applied > 0 and r.forces_used > 0
        assert (r.two_leader_instants, r.stale_epoch_applied, r.stale_force_used) == (0, 0, 0), r


def test_randomized_without_fencing_fails():
    """The same simulation with fencing removed: ``Participant(side, fencing=False)`` makes
    ``accept_command`` / ``accept_force_estimate`` skip the epoch comparison (a command of
    any epoch is applied while the side leads or follows and the command is young enough) and
    stop learning newer epochs from commands.  Everything else, leases included, is
    unchanged, so there is still never a second leader; but commands computed under an older
    epoch, delayed past the next grant, are now applied, and the checker finds them."""
    r = simulate(1, 3_000, fencing=False)
    print(f"\nno fencing, seed 1: {r.handovers} handovers, {r.commands_applied} commands "
          f"applied, {r.stale_epoch_applied} from an older epoch (I2), "
          f"{r.two_leader_instants} two-leader instants, {r.wall_s:.1f} s")
    assert r.stale_epoch_applied > 100  # ≈ 1 500 per 3 000 handovers
    assert r.two_leader_instants == 0


def test_simulation_is_deterministic_per_seed():
    a, b = simulate(7, 300), simulate(7, 300)
    a.wall_s = b.wall_s = a.cpu_s = b.cpu_s = 0.0
    assert a == b


# ============================================================================================
# Hypothesis: a stateful test over random event sequences keeps the invariants


class ArbiterMachine(RuleBasedStateMachine):
    """Arbiter and both sides with drifting clocks (±1 %).  Messages either go through at
    once or into a bag that later rules deliver from in any of the four oldest positions
    (reordering, unbounded delay), duplicate or drop.  Invariants checked in true time after
    every rule: at most one leader (I1), no command applied below an epoch already delivered
    to that side (I2), no force estimate used more than 100 ms after it was made (I3)."""

    participant: type[Participant] = Participant

    @initialize(rates=st.tuples(*[st.floats(0.99, 1.01)] * 3),
                offsets=st.tuples(*[st.floats(-50.0, 50.0)] * 3))
    def setup(self, rates, offsets):
        self.rates, self.offsets = rates, offsets
        self.t = 0.0
        self.last = [-math.inf] * 3
        self.arb = Arbiter(self.local(0))
        self.t = P.quiet_s / 0.99 + 1e-6  # past STARTING (its pairs have their own tests)
        self.arb.handle_deadline(self.local(0))
        self.parts = {1: self.participant(Side.QUAD), 2: self.participant(Side.ROVER)}
        self.bag: list[tuple[int, str, object, float]] = []  # (dest, kind, payload, t_made)
        self.max_seen = {1: 0, 2: 0}
        self.stale_applied = 0
        self.stale_force = 0

    def local(self, i: int) -> float:
        v = max(self.offsets[i] + self.rates[i] * self.t, self.last[i])
        self.last[i] = v
        return v

    def _to_arbiter(self, m: object, instant: bool, reply_instant: bool) -> None:
        if not instant:
            self.bag.append((0, "msg", m, self.t))
            return
        now = self.local(0)
        self.arb.receive(m, now)
        for r in self.arb.next_messages(now):
            if reply_instant:
                self._to_side(r.to + 1, "msg", r, self.t)
            else:
                self.bag.append((r.to + 1, "msg", r, self.t))

    def _to_side(self, i: int, kind: str, payload: object, t_made: float) -> None:
        p = self.parts[i]
        now = self.local(i)
        if kind == "msg":
            self.max_seen[i] = max(self.max_seen[i], payload.epoch)
            p.receive(payload, now)
            for m in p.next_messages(now):
                self.bag.append((0, "msg", m, self.t))
            return
        epoch, stamp_auth = payload
        stamp = p.local_time_of(stamp_auth)
        if kind == "cmd":
            if stamp is not None and p.accept_command(epoch, stamp, now):
                self.stale_applied += epoch < self.max_seen[i]
        elif stamp is not None and p.accept_force_estimate(epoch, stamp, now):
            self.stale_force += (self.t - t_made) > P.max_force_age_s
        self.max_seen[i] = max(self.max_seen[i], epoch)

    @rule(dt=st.sampled_from([0.0, 0.001, 0.01, 0.05, 0.1, 0.3]),
          instant=st.tuples(st.booleans(), st.booleans()),
          reply_instant=st.tuples(st.booleans(), st.booleans()))
    def tick(self, dt, instant, reply_instant):
        """Time passes; every agent handles its deadline; due requests go out, each side's
        at once or into the bag, their replies likewise."""
        self.t += dt
        self.arb.handle_deadline(self.local(0))
        for i, p in self.parts.items():
            now = self.local(i)
            p.handle_deadline(now)
            for m in p.next_messages(now):
                self._to_arbiter(m, instant[i - 1], reply_instant[i - 1])

    @rule(i=st.sampled_from([0, 1, 2]), eps=st.sampled_from([0.0, 1e-4, 0.005]))
    def jump_to_deadline(self, i, eps):
        """Advance true time to just past agent i's next deadline (where races live)."""
        d = self.arb.deadline() if i == 0 else self.parts[i].deadline()
        if d is not None and math.isfinite(d):
            self.t = max(self.t, (d - self.offsets[i]) / self.rates[i] + eps)

    @precondition(lambda self: self.bag)
    @rule(k=st.integers(0, 3), dup=st.booleans(), reply_instant=st.booleans())
    def deliver(self, k, dup, reply_instant):
        """Deliver one of the four oldest messages in the bag, or a copy of it."""
        k = min(k, len(self.bag) - 1)
        dest, kind, payload, t_made = self.bag[k]
        if not dup:
            del self.bag[k]
        if dest == 0:
            self._to_arbiter(payload, True, reply_instant)
        else:
            self._to_side(dest, kind, payload, t_made)

    @precondition(lambda self: self.bag)
    @rule(k=st.integers(0, 3))
    def drop(self, k):
        del self.bag[min(k, len(self.bag) - 1)]

    @rule(kind=st.sampled_from(["cmd", "force"]), i=st.sampled_from([1, 2]),
          instant=st.booleans())
    def commander(self, kind, i, instant):
        tag = (self.arb.epoch, self.local(0))
        if instant:
            self._to_side(i, kind, tag, self.t)
        else:
            self.bag.append((i, kind, tag, self.t))

    @rule(side=st.sampled_from(Side))
    def schedule(self, side):
        self.arb.set_schedule(side, self.local(0))

    @rule(leader=st.sampled_from([None, *Leader]))
    def operator(self, leader):
        self.arb.set_operator(leader, self.local(0))

    @rule(wants=st.booleans())
    def obstacle(self, wants):
        self.parts[2].set_wants_lead(wants, self.local(2))

    @rule(i=st.sampled_from([1, 2]))
    def stand_down(self, i):
        p = self.parts[i]
        p.stand_down(self.local(i))
        for m in p.next_messages(self.local(i)):
            self.bag.append((0, "msg", m, self.t))

    @rule(i=st.sampled_from([0, 1, 2]), data=st.binary(max_size=40))
    def garbage(self, i, data):
        target = self.arb if i == 0 else self.parts[i]
        target.receive_bytes(data, self.local(i))

    @invariant()
    def at_most_one_leader(self):
        if hasattr(self, "parts"):
            roles_now = [self.parts[i].role(self.offsets[i] + self.rates[i] * self.t)
                         for i in (1, 2)]
            assert roles_now.count(Role.LEAD) <= 1, f"two leaders at t={self.t}"

    @invariant()
    def no_stale_epoch_or_force(self):
        if hasattr(self, "parts"):
            assert self.stale_applied == 0 and self.stale_force == 0


TestArbiterMachine = ArbiterMachine.TestCase
TestArbiterMachine.settings = settings(max_examples=300, stateful_step_count=80, deadline=None,
                                       suppress_health_check=[HealthCheck.too_slow])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=48), max_size=30))
def test_random_bytes_never_raise_from_either_side(frames):
    a = Arbiter(0.0)
    p = Participant(Side.ROVER)
    for k, f in enumerate(frames):
        a.receive_bytes(f, k * 0.01)
        p.receive_bytes(f, k * 0.01)
    bad = 0
    for f in frames:
        try:
            decode(f)
        except RemoteProtocolError:
            bad += 1
    assert a.counters.bad_bytes == p.counters.bad_bytes == bad


class _LeaseFromReceipt(Participant):
    """Mutation (test only): the holder counts its lease from when the grant *arrived*
    instead of from when it sent the request, so a slow reply lengthens it past the
    arbiter's view (reliability.md §6.3's first mutation)."""

    def receive(self, msg, now):
        if isinstance(msg, Reply) and msg.seq in self._sent:
            self._sent[msg.seq] = now
        super().receive(msg, now)


def test_checker_catches_a_lease_counted_from_receipt():
    """The discrete-event checker has the power to see split brain: with the mutation it
    counts two-leader instants.  (The stateful machine below found this mutation in one
    random run of 1 000 examples but not reliably, so it is not asserted for it.)"""
    r = simulate(1, 3_000, participant=_LeaseFromReceipt)
    print(f"\nlease from receipt, seed 1: {r.two_leader_instants} two-leader instants in "
          f"{r.handovers} handovers")
    assert r.two_leader_instants > 0
