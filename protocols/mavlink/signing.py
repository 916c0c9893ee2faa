"""MAVLink 2 message signing, sans-I/O: sign outgoing frames, verify incoming ones.

The frame format and the rules are the MAVLink signing spec's (mavlink-devguide
``guide/message_signing.md``): incompatibility flag 0x01 and a 13-byte trailer
``link_id (1) | timestamp (6, little endian, 10 µs units since 2015-01-01 00:00 UTC) |
signature (6)``, the signature being the first 6 bytes of
``SHA-256(key | header | payload | CRC | link_id | timestamp)``.

Order of the checks in :meth:`SigningState.check` (reliability note §4.4):

1. MAVLink 1 frames cannot carry a signature: rejected (``MAVLINK1``) -- a peer that
   "downgrades" to v1 would otherwise bypass signing (CVE-2020-10283).
2. Unsigned frames: accepted only if their message id is in the whitelist
   (``UNSIGNED_ALLOWED``), else rejected (``UNSIGNED``).
3. **The signature is verified first** (``BAD_SIGNATURE``) -- nothing about the frame, its
   timestamp or its stream is trusted or stored before that. pymavlink 2.4.50's
   ``check_signature`` stores the stream timestamp *before* comparing the hash, so one forged
   frame (or a natural bit flip in the timestamp field, which the CRC does not cover) moves
   the genuine stream's timestamp hours ahead and locks it out; the C library and the spec
   ("never updated with the timestamp from an incorrectly signed packet") verify first.
4. Then the timestamp rules: on a known stream ``(sysid, compid, link_id)`` the timestamp
   must be strictly greater than the last accepted one (``REPLAY``: byte-exact replays and
   reordered older frames); a new stream must not be more than 60 s (6 000 000 units) behind
   our local timestamp (``STALE_STREAM``).
5. Only then the stream's timestamp is advanced, and our local timestamp raised to it.

Because nothing is stored before the signature verifies, the stream table can only grow by
frames signed with the key: a stranger cannot fill it.

Time is an argument (``now_ts`` in signing units, see :func:`timestamp_from_unix`); the key
file, the timestamp file and the clock are the adapters' (``companion/mavlink_signing.py``).
"""

from __future__ import annotations

import enum
import hashlib
import hmac
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mav

from protocols.errors import LocalProtocolError
from protocols.mavlink.codec import (
    CRC_LEN,
    HEADER_LEN_V2,
    IFLAG_SIGNED,
    MAGIC_V2,
    SIGNATURE_LEN,
    Frame,
    FrameHeader,
)

KEY_LEN = 32
"""Bytes of a signing key."""
EPOCH_UNIX_S = 1_420_070_400
"""2015-01-01 00:00:00 UTC, the signing timestamp's epoch, as a Unix time [s]."""
UNITS_PER_S = 100_000
"""Signing timestamps count 10 µs units."""
STALE_NEW_STREAM_UNITS = 6_000_000
"""A new stream more than this far (60 s) behind our local timestamp is rejected."""
MAX_TIMESTAMP = (1 << 48) - 1
MSG_RADIO_STATUS = 109

DEFAULT_ALLOW_UNSIGNED: frozenset[int] = frozenset({MSG_RADIO_STATUS})
"""Message ids accepted unsigned while signing is on: RADIO_STATUS only (the spec's own
example). A SiK-type radio injects it into the stream itself and has no key; it carries link
quality only and nothing here acts on it. HEARTBEAT is *not* in it: the companion detects the
autopilot, its mode and its armed state from HEARTBEAT, and the SITL's link-loss failsafe
counts it as proof of life, so an unsigned HEARTBEAT could spoof or mask a vehicle state on a
link that carries commands."""

StreamKey = tuple[int, int, int]
"""(sysid, compid, link_id)."""


def timestamp_from_unix(unix_s: float) -> int:
    """Signing timestamp (10 µs units since 2015-01-01 UTC) of a Unix time [s]; never < 0."""
    return max(0, int((unix_s - EPOCH_UNIX_S) * UNITS_PER_S))


def signature(key: bytes, signed_part: bytes | bytearray) -> bytes:
    """The 6-byte signature of ``signed_part`` = header | payload | CRC | link_id | timestamp."""
    return hashlib.sha256(bytes(key) + bytes(signed_part)).digest()[:6]


def sign_frame(key: bytes, raw: bytes, *, link_id: int, timestamp: int, crc_extra: int) -> bytes:
    """Sign one complete unsigned MAVLink 2 frame ``raw``: set the SIGNED flag, recompute the
    CRC (it covers the flags) with the message's ``crc_extra``, append the trailer.

    Raises :class:`LocalProtocolError` for anything that is not an unsigned v2 frame.
    """
    if len(raw) < HEADER_LEN_V2 + CRC_LEN or raw[0] != MAGIC_V2:
        raise LocalProtocolError("only MAVLink 2 frames can be signed")
    if raw[2] & IFLAG_SIGNED:
        raise LocalProtocolError("frame is already signed")
    end = HEADER_LEN_V2 + raw[1]
    if len(raw) != end + CRC_LEN:
        raise LocalProtocolError(f"frame length {len(raw)} does not match its header")
    if not 0 <= link_id <= 255:
        raise LocalProtocolError(f"link_id must be 0..255, got {link_id}")
    if not 0 <= timestamp <= MAX_TIMESTAMP:
        raise LocalProtocolError(f"timestamp {timestamp} does not fit 48 bits")
    body = bytearray(raw[:end])
    body[2] |= IFLAG_SIGNED
    crc = mav.x25crc(bytes(body[1:]))
    crc.accumulate(bytes([crc_extra]))
    body += crc.crc.to_bytes(2, "little")
    body.append(link_id)
    body += timestamp.to_bytes(6, "little")
    return bytes(body) + signature(key, body)


def trailer(raw: bytes) -> tuple[int, int, bytes]:
    """(link_id, timestamp, signature) of a signed frame's last 13 bytes."""
    t = raw[-SIGNATURE_LEN:]
    return t[0], int.from_bytes(t[1:7], "little"), bytes(t[7:])


class Verdict(enum.Enum):
    """What :meth:`SigningState.check` decided about one frame."""

    ACCEPTED = "accepted"
    """Signed, signature good, timestamp acceptable."""
    UNSIGNED_ALLOWED = "unsigned_allowed"
    """Unsigned, but its message id is whitelisted."""
    UNSIGNED = "unsigned"
    MAVLINK1 = "mavlink1"
    BAD_SIGNATURE = "bad_signature"
    """Wrong key, forged, or damaged where the CRC does not look (trailer)."""
    REPLAY = "replay"
    """Timestamp not newer than the stream's last: a replay or a reordered older frame."""
    STALE_STREAM = "stale_stream"
    """A new stream more than 60 s behind our local timestamp."""
    MALFORMED = "malformed"
    """Signed flag set but the frame is too short to carry the trailer."""

    @property
    def ok(self) -> bool:
        return self in (Verdict.ACCEPTED, Verdict.UNSIGNED_ALLOWED)


@dataclass(frozen=True)
class SigningParams:
    """Signing configuration of one side. The key is kept out of ``repr`` (logs)."""

    key: bytes = field(repr=False)
    """The 32-byte secret key."""
    link_id: int = 0
    """The link id our outgoing frames carry (0..255)."""
    allow_unsigned: frozenset[int] = DEFAULT_ALLOW_UNSIGNED
    """Message ids accepted unsigned (see :data:`DEFAULT_ALLOW_UNSIGNED`)."""
    stale_new_stream_units: int = STALE_NEW_STREAM_UNITS
    """How far behind our local timestamp a new stream may start [10 µs]."""

    def __post_init__(self) -> None:
        if len(self.key) != KEY_LEN:
            raise LocalProtocolError(f"signing key must be {KEY_LEN} bytes, got {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise LocalProtocolError(f"link_id must be 0..255, got {self.link_id}")
        if self.stale_new_stream_units < 0:
            raise LocalProtocolError("stale_new_stream_units must be >= 0")


class SigningState:
    """Our outgoing timestamp, the per-stream incoming timestamps, and counters.

    ``timestamp`` is the last timestamp we used or accepted (the spec's local timestamp);
    restore it (and ``streams``) from persisted state with the constructor arguments.
    """

    def __init__(self, params: SigningParams, *, timestamp: int = 0,
                 streams: Mapping[StreamKey, int] | None = None, dialect: Any = None) -> None:
        self.params = params
        self.timestamp = max(0, min(int(timestamp), MAX_TIMESTAMP))
        self.streams: dict[StreamKey, int] = dict(streams or {})
        self._dialect: Any = mav if dialect is None else dialect
        self.stats: Counter[Verdict] = Counter()
        self.signed_out = 0

    def local_timestamp(self, now_ts: int) -> int:
        """max(our last timestamp, the clock)."""
        return max(self.timestamp, now_ts)

    def sign(self, raw: bytes, now_ts: int) -> bytes:
        """Sign an unsigned v2 frame with the next timestamp: > every one used before and
        >= ``now_ts``. Raises :class:`LocalProtocolError` for an unknown message id."""
        msgid = raw[7] | (raw[8] << 8) | (raw[9] << 16) if len(raw) >= HEADER_LEN_V2 else -1
        msgtype = self._dialect.mavlink_map.get(msgid)
        if msgtype is None:
            raise LocalProtocolError(f"cannot sign msgid {msgid}: not in the dialect")
        ts = min(max(self.timestamp + 1, now_ts), MAX_TIMESTAMP)
        out = sign_frame(self.params.key, raw, link_id=self.params.link_id, timestamp=ts,
                         crc_extra=int(msgtype.crc_extra))
        self.timestamp = ts
        self.signed_out += 1
        return out

    def check(self, frame: Frame, now_ts: int) -> Verdict:
        """Decide whether a decoded frame (CRC already good) may be acted on (module
        docstring for the order). Never raises; counts the verdict in :attr:`stats`."""
        v = self._check(frame.raw, frame.header, now_ts)
        self.stats[v] += 1
        return v

    def _check(self, raw: bytes, hdr: FrameHeader, now_ts: int) -> Verdict:
        if hdr.version != 2:
            return Verdict.MAVLINK1
        if not hdr.signed:
            ok = hdr.msgid in self.params.allow_unsigned
            return Verdict.UNSIGNED_ALLOWED if ok else Verdict.UNSIGNED
        if len(raw) < HEADER_LEN_V2 + CRC_LEN + SIGNATURE_LEN:
            return Verdict.MALFORMED
        # 1. the signature, before anything from the frame is believed
        want = signature(self.params.key, raw[:-6])
        if not hmac.compare_digest(want, raw[-6:]):
            return Verdict.BAD_SIGNATURE
        # 2. the timestamp rules
        link_id, ts, _ = trailer(raw)
        key = (hdr.sysid, hdr.compid, link_id)
        last = self.streams.get(key)
        if last is not None:
            if ts <= last:
                return Verdict.REPLAY
        elif ts + self.params.stale_new_stream_units < self.local_timestamp(now_ts):
            return Verdict.STALE_STREAM
        # 3. only now advance
        self.streams[key] = ts
        self.timestamp = max(self.timestamp, ts)
        return Verdict.ACCEPTED

    def refused(self) -> dict[str, int]:
        """Refusals so far by verdict name (for status lines)."""
        return {v.value: n for v, n in self.stats.items() if not v.ok and n}

    def summary(self) -> str:
        acc = self.stats[Verdict.ACCEPTED]
        uns = self.stats[Verdict.UNSIGNED_ALLOWED]
        ref = self.refused()
        return (f"signed in {acc}, unsigned allowed {uns}, signed out {self.signed_out}, "
                f"refused {sum(ref.values())} {ref}")


def restore(params: SigningParams, persisted_ts: int, now_ts: int,
            streams: Iterable[tuple[StreamKey, int]] = (), *, dialect: Any = None
            ) -> SigningState:
    """A state after a restart: local timestamp max(persisted, clock) (the spec's start-up
    rule), the persisted per-stream timestamps kept (so a replay of a frame accepted before
    the restart is still a REPLAY, not a new stream)."""
    return SigningState(params, timestamp=max(persisted_ts, now_ts), streams=dict(streams),
                        dialect=dialect)


__all__ = [
    "DEFAULT_ALLOW_UNSIGNED",
    "EPOCH_UNIX_S",
    "KEY_LEN",
    "MSG_RADIO_STATUS",
    "STALE_NEW_STREAM_UNITS",
    "UNITS_PER_S",
    "SigningParams",
    "SigningState",
    "StreamKey",
    "Verdict",
    "restore",
    "sign_frame",
    "signature",
    "timestamp_from_unix",
    "trailer",
]
