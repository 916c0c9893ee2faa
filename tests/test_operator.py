"""The operator's role command (protocols/operator.py, ArbiterHost.operator, the CLI's parser):
the byte encoding round trips (hypothesis), garbage gets a clear MALFORMED reply and never an
exception, and an accepted command moves the arbiter's desire and then the lead (manual clock,
the quad's participant in-process and the rover's on the arbiter directly)."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion import operator_cli
from companion.arbiter_link import ArbiterHost
from companion.mission import load
from protocols import operator as op
from protocols.arbiter import Arbiter, Leader, Participant, Role, Side
from protocols.errors import LocalProtocolError, RemoteProtocolError
from protocols.zenoh_keys import operator_key

requests = st.builds(op.OperatorRequest, st.sampled_from(list(op.Command)),
                     st.integers(0, 2**32 - 1))
replies = st.builds(
    op.OperatorReply, request_id=st.integers(0, 2**32 - 1), status=st.sampled_from(list(op.Status)),
    command=st.none() | st.sampled_from(list(op.Command)),
    operator=st.none() | st.sampled_from(list(Leader)), desired=st.sampled_from(list(Leader)),
    holder=st.none() | st.sampled_from(list(Side)), epoch=st.integers(0, 2**64 - 1),
    authority_time_s=st.floats(allow_infinity=False, allow_nan=False),
    reason=st.text(max_size=60))


@given(requests)
def test_request_round_trip(req):
    data = op.encode_request(req)
    assert len(data) == op.REQUEST_SIZE == 9
    assert op.decode_request(data) == req


@given(replies)
def test_reply_round_trip(rep):
    data = op.encode_reply(rep)
    assert len(data) == op.REPLY_MIN_SIZE + len(rep.reason.encode())
    assert op.decode_reply(data) == rep
    assert op.encode_reply(op.decode_reply(data)) == data


def test_fixed_bytes():
    assert op.encode_request(op.OperatorRequest(op.Command.LEAD_ROVER, 7)) == \
        b"SO\x01\x01\x01\x00\x00\x00\x07"
    nan = op.decode_reply(op.encode_reply(op.OperatorReply(
        request_id=1, status=op.Status.REFUSED, command=op.Command.HOLD, operator=None,
        desired=Leader.NOBODY, holder=None, epoch=0, authority_time_s=math.nan, reason="x")))
    assert math.isnan(nan.authority_time_s) and nan.reason == "x"


@settings(max_examples=3000)
@given(st.binary(max_size=40))
def test_garbage_decodes_only_to_remote_errors(data):
    for decode in (op.decode_request, op.decode_reply):
        try:
            decode(data)
        except RemoteProtocolError as e:
            assert e.key == "operator" and e.reason
    arb = Arbiter(0.0)
    rep = op.answer(data, arb, 1.0)   # never raises
    if rep.status is op.Status.MALFORMED:
        assert rep.reason and rep.command is None and arb.operator is None
    else:
        assert rep.accepted and data == op.encode_request(
            op.OperatorRequest(rep.command, rep.request_id))


@pytest.mark.parametrize(("data", "reason"), [
    (b"", "short frame (0 B)"),
    (b"lead rover", "bad magic b'le' (want b'SO')"),
    (b"SO\x02\x01\x01\x00\x00\x00\x07", "unsupported version 2 (want 1)"),
    (b"SO\x01\x02\x01\x00\x00\x00\x07", "kind 2, want 1 (request)"),
    (b"SO\x01\x01\x01\x00\x00\x07", "request body 4 B, want 5"),
    (b"SO\x01\x01\x09\x00\x00\x00\x07", "unknown command 9"),
])
def test_malformed_requests_say_why(data, reason):
    arb = Arbiter(0.0)
    rep = op.answer(data, arb, 1.0)
    assert rep.status is op.Status.MALFORMED and rep.reason == reason
    assert op.decode_reply(op.encode_reply(rep)).reason == reason


def test_bad_reply_bytes():
    good = op.encode_reply(op.OperatorReply(
        request_id=1, status=op.Status.ACCEPTED, command=op.Command.HOLD,
        operator=Leader.NOBODY, desired=Leader.NOBODY, holder=Side.QUAD, epoch=3,
        authority_time_s=2.0, reason="ab"))
    with pytest.raises(RemoteProtocolError, match="length byte"):
        op.decode_reply(good[:-1])
    with pytest.raises(RemoteProtocolError, match="unknown status"):
        op.decode_reply(good[:8] + b"\x07" + good[9:])
    inf = good[:21] + struct.pack(">d", math.inf) + good[29:]
    with pytest.raises(RemoteProtocolError, match="infinite"):
        op.decode_reply(inf)
    with pytest.raises(LocalProtocolError):
        op.encode_request(op.OperatorRequest(op.Command.HOLD, 2**32))


def test_commands_drive_the_arbiter_and_the_lead():
    """Manual clock, 10 ms steps: both participants against the host's arbiter.  The schedule
    says quad; ``lead rover`` hands the lead over (one leader at every step), ``hold`` makes
    both hold, ``clear`` gives it back to the schedule's choice."""
    host = ArbiterHost(load("circle"))
    rover = Participant(Side.ROVER, host.params)
    roles: list[tuple[float, Role, Role]] = []

    def run(t0: float, t1: float) -> None:
        t = t0
        while t < t1:
            host.service(t, 0.0)
            assert host.arbiter is not None
            for m in rover.next_messages(t):
                host.arbiter.receive(m, t)
                for r in host.arbiter.next_messages(t):
                    rover.receive(r, t)
            rover.handle_deadline(t)
            q, r = host.role(t), rover.role(t)
            assert not (q is Role.LEAD and r is Role.LEAD), t
            roles.append((t, q, r))
            t = round(t + 0.01, 6)

    def send(cmd: op.Command, t: float) -> op.OperatorReply:
        return op.decode_reply(host.operator(op.encode_request(op.OperatorRequest(cmd, 5)), t))

    run(0.0, 2.0)
    assert roles[-1][1:] == (Role.LEAD, Role.FOLLOW)
    rep = send(op.Command.LEAD_ROVER, 2.0)
    assert rep.accepted and rep.operator is Leader.ROVER and rep.desired is Leader.ROVER
    assert rep.holder is Side.QUAD and rep.request_id == 5 and rep.authority_time_s == 2.0
    run(2.0, 3.0)
    t_rover = next(t for t, _, r in roles if t >= 2.0 and r is Role.LEAD)
    assert t_rover - 2.0 <= 0.2 and roles[-1][1:] == (Role.FOLLOW, Role.LEAD)
    assert send(op.Command.HOLD, 3.0).desired is Leader.NOBODY
    run(3.0, 4.0)
    assert roles[-1][1:] == (Role.HOLD, Role.HOLD)
    rep = send(op.Command.CLEAR, 4.0)
    assert rep.accepted and rep.operator is None and rep.desired is Leader.QUAD
    run(4.0, 5.0)
    assert roles[-1][1:] == (Role.LEAD, Role.FOLLOW)
    # before the autopilot's clock: refused, and the arbiter is not created by it
    fresh = ArbiterHost(load("circle"))
    rep = op.decode_reply(fresh.operator(op.encode_request(
        op.OperatorRequest(op.Command.HOLD, 1)), None))
    assert rep.status is op.Status.REFUSED and "not running" in rep.reason
    assert fresh.arbiter is None
    assert op.decode_reply(fresh.operator(b"\xff", 1.0)).status is op.Status.MALFORMED


def test_cli_parser_and_key():
    p = operator_cli.build_parser()
    a = p.parse_args(["rover", "--zenoh", "tcp/127.0.0.1:1", "--timeout", "0.5"])
    assert (a.command, a.zenoh, a.timeout) == ("rover", "tcp/127.0.0.1:1", 0.5)
    with pytest.raises(SystemExit) as e:
        p.parse_args(["sideways"])
    assert e.value.code == 2
    assert operator_key("") == "operator/role" and operator_key("/pair1/") == "pair1/operator/role"


@pytest.mark.timeout(20)
def test_cli_no_reply_exits_3(capsys):
    """Nobody answers on a lone peer (nothing to connect to): exit 3 with the reason."""
    rc = operator_cli.main(["clear", "--zenoh", "", "--timeout", "0.5"])
    assert rc == operator_cli.EXIT_NO_REPLY
    assert "no reply on operator/role within 0.5 s" in capsys.readouterr().err
