"""The operator's role command: who leads, from outside the companion (sans-I/O).

The role arbiter (:mod:`protocols.arbiter`) ranks desire as *operator command* > the one side
asking for the lead > the schedule.  This module is the operator's way in: a request naming a
command, applied to the :class:`~protocols.arbiter.Arbiter` with
:meth:`~protocols.arbiter.Arbiter.set_operator`, and one reply saying whether it was taken and
what the arbiter looks like right after.  Over Zenoh the request is the payload of a ``get`` on
``<ns>/operator/role`` (:func:`protocols.zenoh_keys.operator_key`), answered by the companion's
queryable with one reply (docs/arbiter.md, "The operator command").

Commands (:class:`Command`): ``lead quad`` / ``lead rover`` (that side leads until cleared),
``hold`` (``Leader.NOBODY``: both vehicles hold), ``clear`` (the command is withdrawn; the
rover's obstacle request or the schedule decide again).  Accepting a command only changes the
arbiter's desire: the handover itself takes the usual revoke → release → grant (≈ R plus three
one-way delays), so the reply's ``holder`` is still the old one.  A command is idempotent, so a
client may resend a request whose reply it did not get.

Bytes (big-endian, fixed layout as the arbiter's, magic ``b"SO"``, version 1)::

    REQUEST (operator → companion), 9 B:
        magic 2s, version u8, kind u8 = 1, command u8 (0 lead quad, 1 lead rover, 2 hold,
        3 clear), request_id u32
    REPLY (companion → operator), 30 B + reason:
        magic 2s, version u8, kind u8 = 2, request_id u32 (echo; 0 if undecodable),
        status u8 (0 accepted, 1 refused, 2 malformed request), command u8 (echo; 255 if
        undecodable), operator u8 (the command in effect afterwards: 0 quad, 1 rover,
        255 nobody = hold, 254 none = cleared), desired u8 (0, 1, 255), holder u8 (0, 1,
        255 = nobody holds the lease), epoch u64, authority_time_s f64 (the arbiter's clock;
        NaN if it is not running), reason_len u8, reason UTF-8 (≤ 255 B; why refused or
        malformed, empty when accepted)

:func:`decode_request` / :func:`decode_reply` raise only :class:`RemoteProtocolError` (key
``"operator"``); :func:`answer` never raises on a peer's bytes: garbage gets a MALFORMED reply
that says what was wrong.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass
from typing import Final

from protocols.arbiter import Arbiter, Leader, Side
from protocols.errors import LocalProtocolError, RemoteProtocolError

KEY: Final = "operator"
"""``key`` of the :class:`RemoteProtocolError`\\ s raised here."""
MAGIC: Final = b"SO"
VERSION: Final = 1
_HEADER = struct.Struct(">2sBB")
_REQUEST = struct.Struct(">BI")
_REPLY = struct.Struct(">IBBBBBQdB")
REQUEST_SIZE: Final = _HEADER.size + _REQUEST.size
REPLY_MIN_SIZE: Final = _HEADER.size + _REPLY.size
MAX_REASON_BYTES: Final = 255
_U32_MAX: Final = 2**32 - 1
UNKNOWN_COMMAND: Final = 255
NO_OPERATOR: Final = 254
NO_HOLDER: Final = 255


class Kind(enum.IntEnum):
    REQUEST = 1
    REPLY = 2


class Command(enum.IntEnum):
    """What the operator asks for."""

    LEAD_QUAD = 0
    LEAD_ROVER = 1
    HOLD = 2
    CLEAR = 3

    @property
    def leader(self) -> Leader | None:
        """The argument of :meth:`Arbiter.set_operator` (None: clear the command)."""
        return _LEADER_OF_COMMAND[self]

    @property
    def label(self) -> str:
        return self.name.lower()


_LEADER_OF_COMMAND: Final = {Command.LEAD_QUAD: Leader.QUAD, Command.LEAD_ROVER: Leader.ROVER,
                             Command.HOLD: Leader.NOBODY, Command.CLEAR: None}


class Status(enum.IntEnum):
    ACCEPTED = 0
    REFUSED = 1
    """Well-formed, but the companion cannot take it now (e.g. its arbiter is not running)."""
    MALFORMED = 2
    """The request was not one well-formed request of this version; ``reason`` says why."""


@dataclass(frozen=True, slots=True)
class OperatorRequest:
    command: Command
    request_id: int
    """Chosen by the operator's client, echoed in the reply (u32)."""


@dataclass(frozen=True, slots=True)
class OperatorReply:
    request_id: int
    status: Status
    command: Command | None
    """The request's command; None when the request could not be decoded."""
    operator: Leader | None
    """The operator command in effect after this request (None: none)."""
    desired: Leader
    """The arbiter's :meth:`~Arbiter.desired` after this request: who will lead."""
    holder: Side | None
    """Who holds the lease of :attr:`epoch` now (the handover to ``desired`` follows)."""
    epoch: int
    authority_time_s: float
    """The arbiter's clock [s] when it answered; NaN when it is not running."""
    reason: str = ""

    @property
    def accepted(self) -> bool:
        return self.status is Status.ACCEPTED


def _check_u32(name: str, v: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= _U32_MAX:
        raise LocalProtocolError(f"{name} must be an int in [0, 2**32), got {v!r}")


def encode_request(req: OperatorRequest) -> bytes:
    """The 9 bytes of ``req``; :class:`LocalProtocolError` for an out-of-range field."""
    _check_u32("request_id", req.request_id)
    try:
        command = Command(req.command)
    except ValueError as e:
        raise LocalProtocolError(f"unknown command {req.command!r}") from e
    return _HEADER.pack(MAGIC, VERSION, Kind.REQUEST) + _REQUEST.pack(command, req.request_id)


def _header(data: bytes, kind: Kind) -> bytes:
    if len(data) < _HEADER.size:
        raise RemoteProtocolError(f"short frame ({len(data)} B)", key=KEY)
    magic, version, k = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise RemoteProtocolError(f"bad magic {magic!r} (want {MAGIC!r})", key=KEY)
    if version != VERSION:
        raise RemoteProtocolError(f"unsupported version {version} (want {VERSION})", key=KEY)
    if k != kind:
        raise RemoteProtocolError(f"kind {k}, want {int(kind)} ({kind.name.lower()})", key=KEY)
    return data[_HEADER.size:]


def decode_request(data: bytes | bytearray | memoryview) -> OperatorRequest:
    """The request in ``data``; :class:`RemoteProtocolError` (only) unless it is exactly one
    well-formed request of this version."""
    body = _header(bytes(data), Kind.REQUEST)
    if len(body) != _REQUEST.size:
        raise RemoteProtocolError(f"request body {len(body)} B, want {_REQUEST.size}", key=KEY)
    command, request_id = _REQUEST.unpack(body)
    if command not in Command._value2member_map_:
        raise RemoteProtocolError(f"unknown command {command}", key=KEY)
    return OperatorRequest(Command(command), request_id)


def _leader_code(v: Leader | None) -> int:
    return NO_OPERATOR if v is None else int(Leader(v))


def encode_reply(rep: OperatorReply) -> bytes:
    """The bytes of ``rep``; :class:`LocalProtocolError` for an out-of-range field.  A reason
    longer than 255 UTF-8 bytes is cut (at a character boundary)."""
    _check_u32("request_id", rep.request_id)
    if isinstance(rep.epoch, bool) or not isinstance(rep.epoch, int) or \
            not 0 <= rep.epoch < 2**64:
        raise LocalProtocolError(f"epoch must be a u64, got {rep.epoch!r}")
    if math.isinf(rep.authority_time_s):
        raise LocalProtocolError("authority_time_s must be finite or NaN")
    reason = rep.reason.encode("utf-8")
    if len(reason) > MAX_REASON_BYTES:
        reason = reason[:MAX_REASON_BYTES].decode("utf-8", "ignore").encode("utf-8")
    command = UNKNOWN_COMMAND if rep.command is None else int(Command(rep.command))
    holder = NO_HOLDER if rep.holder is None else int(Side(rep.holder))
    return (_HEADER.pack(MAGIC, VERSION, Kind.REPLY)
            + _REPLY.pack(rep.request_id, Status(rep.status), command,
                          _leader_code(rep.operator), int(Leader(rep.desired)), holder,
                          rep.epoch, rep.authority_time_s, len(reason))
            + reason)


def decode_reply(data: bytes | bytearray | memoryview) -> OperatorReply:
    """The reply in ``data``; :class:`RemoteProtocolError` (only) if it is malformed."""
    body = _header(bytes(data), Kind.REPLY)
    if len(body) < _REPLY.size:
        raise RemoteProtocolError(f"reply body {len(body)} B, want ≥ {_REPLY.size}", key=KEY)
    (request_id, status, command, operator, desired, holder, epoch, t_auth,
     n) = _REPLY.unpack_from(body)
    reason_b = body[_REPLY.size:]
    if len(reason_b) != n:
        raise RemoteProtocolError(f"reason {len(reason_b)} B, length byte says {n}", key=KEY)
    if status not in Status._value2member_map_:
        raise RemoteProtocolError(f"unknown status {status}", key=KEY)
    if command != UNKNOWN_COMMAND and command not in Command._value2member_map_:
        raise RemoteProtocolError(f"unknown command {command}", key=KEY)
    if operator not in (0, 1, 255, NO_OPERATOR):
        raise RemoteProtocolError(f"bad operator {operator}", key=KEY)
    if desired not in (0, 1, 255):
        raise RemoteProtocolError(f"bad desired leader {desired}", key=KEY)
    if holder not in (0, 1, NO_HOLDER):
        raise RemoteProtocolError(f"bad holder {holder}", key=KEY)
    if math.isinf(t_auth):
        raise RemoteProtocolError("infinite authority time", key=KEY)
    try:
        reason = reason_b.decode("utf-8")
    except UnicodeDecodeError as e:
        raise RemoteProtocolError(f"reason is not UTF-8: {e}", key=KEY) from None
    return OperatorReply(
        request_id=request_id, status=Status(status),
        command=None if command == UNKNOWN_COMMAND else Command(command),
        operator=None if operator == NO_OPERATOR else Leader(operator),
        desired=Leader(desired), holder=None if holder == NO_HOLDER else Side(holder),
        epoch=epoch, authority_time_s=t_auth, reason=reason)


def answer(data: bytes | bytearray | memoryview, arbiter: Arbiter | None, now: float,
           *, refuse: str = "") -> OperatorReply:
    """Apply one request's bytes to ``arbiter`` at ``now`` [s, the arbiter's clock] and return
    the reply (encode it with :func:`encode_reply`).  Never raises on the peer's bytes: an
    undecodable request gets ``MALFORMED`` with the reason, and the arbiter is not touched.

    ``arbiter`` None, or a non-empty ``refuse`` (the host's reason), refuses a well-formed
    request without applying it.
    """
    req: OperatorRequest | None
    try:
        req = decode_request(data)
    except RemoteProtocolError as e:
        req, status, reason = None, Status.MALFORMED, e.reason
    else:
        if arbiter is None or refuse:
            status, reason = Status.REFUSED, refuse or "the arbiter is not running"
        else:
            arbiter.set_operator(req.command.leader, now)
            status, reason = Status.ACCEPTED, ""
    if arbiter is None:
        return OperatorReply(request_id=0 if req is None else req.request_id, status=status,
                             command=None if req is None else req.command, operator=None,
                             desired=Leader.NOBODY, holder=None, epoch=0,
                             authority_time_s=math.nan, reason=reason)
    return OperatorReply(request_id=0 if req is None else req.request_id, status=status,
                         command=None if req is None else req.command,
                         operator=arbiter.operator, desired=arbiter.desired(),
                         holder=arbiter.holder, epoch=arbiter.epoch,
                         authority_time_s=now if math.isfinite(now) else math.nan,
                         reason=reason)


__all__ = ["KEY", "MAGIC", "REPLY_MIN_SIZE", "REQUEST_SIZE", "VERSION", "Command", "Kind",
           "OperatorReply", "OperatorRequest", "Status", "answer", "decode_reply",
           "decode_request", "encode_reply", "encode_request"]
