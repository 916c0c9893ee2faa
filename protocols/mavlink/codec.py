"""MAVLink framing around pymavlink's generated v2 codec, used as a pure codec.

Why our own framing instead of ``MAVLink.parse_buffer``: pymavlink's parser, on a frame
whose CRC fails, throws away the whole length the (possibly corrupt) header claimed, so a
good frame that starts inside that span is lost; without ``robust_parsing`` it raises on
junk; and its ``MAVLink_unknown`` drops the header (sysid, compid and seq read as 0). Here
the header is read by us, a candidate frame is accepted only when

- its CRC (with the dialect's CRC_EXTRA) matches, for a message id the dialect knows, or
- for an id the dialect does *not* know (no CRC_EXTRA, so no CRC check is possible), when
  the next byte starts another frame or the datagram/stream ends exactly there,

and otherwise we skip one byte and look for the next start marker (0xFD or 0xFE), as the
C library does byte by byte. Consecutive unusable bytes are merged into one
:class:`BadFrame` so that one corrupt region counts once. Every input byte ends up in
exactly one :class:`Frame` or :class:`BadFrame` (after :meth:`Codec.reset`), and the
events do not depend on how the stream was split into chunks.

Unknown message ids are reported as ``BadFrame(reason=UNKNOWN_MSG_ID)`` and counted
separately from corrupt frames: a real ArduPilot link carries many ``ardupilotmega``-only
messages (AHRS, AHRS2, SIMSTATE, HWSTATUS, MEMINFO, ...) that the common dialect does not
define, and those are not transmission errors.

MAVLink 1 frames (0xFE) are decoded too (the common v2 module handles both). Signed
frames are accepted without checking the signature, as pymavlink and the C library do when
no key is set; signing is not part of this layer.
"""

from __future__ import annotations

import enum
import struct
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mav

from protocols.errors import LocalProtocolError

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_LEN_V1 = 6
HEADER_LEN_V2 = 10
CRC_LEN = 2
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
MAX_FRAME_LEN = HEADER_LEN_V2 + 255 + CRC_LEN + SIGNATURE_LEN
"""280: the longest frame a header can announce (signed MAVLink 2, 255-byte payload)."""

#: A run of unusable bytes is reported as one BadFrame up to this many bytes; longer runs
#: are cut into pieces of exactly this size (deterministic, so chunking cannot change it).
MAX_BAD_RUN = 4096

_MAGICS = (MAGIC_V1, MAGIC_V2)
_HEADER_V2 = struct.Struct("<BBBBBBHB")
"""A MAVLink 2 header after its magic byte: len, incompat and compat flags, seq, sysid,
compid, msgid (low 16 bits, high 8)."""
_CRC = struct.Struct("<H")


class BadReason(enum.Enum):
    """Why bytes could not be turned into a message (first cause in a merged region)."""

    JUNK = "junk"
    """Bytes that do not start a frame (no start marker, or an unconfirmed unknown id)."""
    BAD_HEADER = "bad_header"
    """MAVLink 2 header with incompatibility flags other than SIGNED."""
    BAD_CRC = "bad_crc"
    """Known message id, checksum mismatch."""
    BAD_PAYLOAD = "bad_payload"
    """Checksum fine but pymavlink could not build the message."""
    UNKNOWN_MSG_ID = "unknown_msg_id"
    """A well-framed frame whose message id the dialect does not define."""
    TRUNCATED = "truncated"
    """A frame cut off by the end of the datagram or stream."""
    NOT_DECODED = "not_decoded"
    """Well framed and CRC-correct, but of a message the receiver said it does not use
    (``decode_only``): not decoded, not an error (counted in ``CodecStats.not_decoded``)."""


@dataclass(frozen=True)
class FrameHeader:
    """The header of one MAVLink frame, as read from the wire."""

    version: int
    """1 (0xFE) or 2 (0xFD)."""
    payload_len: int
    incompat_flags: int
    compat_flags: int
    seq: int
    sysid: int
    compid: int
    msgid: int

    @property
    def header_len(self) -> int:
        return HEADER_LEN_V2 if self.version == 2 else HEADER_LEN_V1

    @property
    def signed(self) -> bool:
        return bool(self.incompat_flags & IFLAG_SIGNED)

    @property
    def frame_len(self) -> int:
        """Total bytes: header, payload, CRC and, if signed, the 13-byte signature."""
        sig = SIGNATURE_LEN if self.signed else 0
        return self.header_len + self.payload_len + CRC_LEN + sig


def peek_header(buf: bytes | bytearray, start: int = 0) -> FrameHeader | None:
    """Read the frame header at ``buf[start]``, or None if more bytes are needed.

    ``buf[start]`` must be a start marker (0xFE or 0xFD); raises ValueError otherwise.
    The header is not validated beyond the marker (see :meth:`FrameHeader.signed` and
    ``incompat_flags``).
    """
    magic = buf[start]
    if magic == MAGIC_V2:
        if len(buf) - start < HEADER_LEN_V2:
            return None
        _, plen, incompat, compat, seq, sysid, compid, id_lo, id_hi = struct.unpack_from(
            "<BBBBBBBHB", buf, start
        )
        return FrameHeader(2, plen, incompat, compat, seq, sysid, compid, id_lo | (id_hi << 16))
    if magic == MAGIC_V1:
        if len(buf) - start < HEADER_LEN_V1:
            return None
        _, plen, seq, sysid, compid, msgid = struct.unpack_from("<BBBBBB", buf, start)
        return FrameHeader(1, plen, 0, 0, seq, sysid, compid, msgid)
    raise ValueError(f"no MAVLink start marker at offset {start}: 0x{magic:02x}")


@dataclass(frozen=True)
class Frame:
    """A decoded message and the exact bytes it came from."""

    msg: Any
    """The pymavlink message object (``msg.get_type()``, fields as attributes)."""
    raw: bytes
    header: FrameHeader


@dataclass(frozen=True)
class BadFrame:
    """Bytes that did not yield a message: a corrupt region or an unknown-id frame."""

    reason: BadReason
    raw: bytes
    detail: str = ""
    header: FrameHeader | None = None
    """The frame header for UNKNOWN_MSG_ID and NOT_DECODED (pymavlink's MAVLink_unknown
    loses it)."""


Event = Frame | BadFrame


@dataclass
class CodecStats:
    """Counters of one codec (or tlog reader). Bad regions are counted when closed."""

    messages: int = 0
    """Frames decoded into messages."""
    sent: int = 0
    """Frames encoded."""
    unknown_frames: int = 0
    unknown_ids: Counter[int] = field(default_factory=Counter)
    bad: Counter[BadReason] = field(default_factory=Counter)
    """Corrupt regions by first cause (UNKNOWN_MSG_ID is not counted here)."""
    bad_bytes: int = 0
    not_decoded: int = 0
    """Good frames of messages outside ``decode_only`` (not errors, not decoded)."""

    @property
    def bad_frames(self) -> int:
        """Corrupt regions (CRC, junk, header, payload, truncated)."""
        return sum(self.bad.values())

    @property
    def dropped_frames(self) -> int:
        """Everything that did not become a message: corrupt regions and unknown ids."""
        return self.bad_frames + self.unknown_frames

    def count(self, ev: Event) -> None:
        if isinstance(ev, Frame):
            self.messages += 1
        elif ev.reason is BadReason.UNKNOWN_MSG_ID:
            self.unknown_frames += 1
            if ev.header is not None:
                self.unknown_ids[ev.header.msgid] += 1
        elif ev.reason is BadReason.NOT_DECODED:
            self.not_decoded += 1
        else:
            self.bad[ev.reason] += 1
            self.bad_bytes += len(ev.raw)


def _crc_with(mcrf4xx: Callable[[bytes, int], int]) -> Callable[[bytes, int], int]:
    """The frame CRC (CRC-16/MCRF4XX over ``header[1:] + payload``, then ``crc_extra``) by
    fastcrc's function directly: 0.8 µs a frame instead of 2.2 µs through pymavlink's
    ``x25crc`` object (the same function underneath)."""
    def crc(data: bytes, crc_extra: int) -> int:
        return mcrf4xx(bytes((crc_extra,)), mcrf4xx(data, 0xFFFF))
    return crc


def _crc_with_x25(dialect: Any) -> Callable[[bytes, int], int]:
    """The frame CRC by the dialect's ``x25crc`` (its pure-Python loop without fastcrc)."""
    def crc(data: bytes, crc_extra: int) -> int:
        c = dialect.x25crc(data)
        c.accumulate(bytes((crc_extra,)))
        return int(c.crc)
    return crc


class FrameClassifier:
    """Turns one complete candidate frame into a Frame or a BadFrame (pure, never raises).

    The CRC is checked here with the dialect's CRC_EXTRA (so ``MAV_IGNORE_CRC`` in the
    environment, which pymavlink honours, has no effect) before pymavlink decodes.
    """

    def __init__(self, dialect: Any = None, decode_only: frozenset[int] | None = None) -> None:
        self.dialect: Any = mav if dialect is None else dialect
        self._mav: Any = self.dialect.MAVLink(None, 0, 0)
        fast = getattr(self.dialect, "mcrf4xx", None)   # fastcrc's, when pymavlink found it
        self._crc: Callable[[bytes, int], int] = (
            _crc_with(fast) if fast is not None else _crc_with_x25(self.dialect))
        self.decode_only = decode_only
        """Message ids to decode (None: all). Others are CRC-checked and reported as
        ``BadFrame(NOT_DECODED)``: pymavlink's decode is ~30 µs a frame, and a companion
        that uses 4 of the 20 messages an autopilot streams need not pay it for the rest."""
        self._plain: dict[int, tuple[Any, struct.Struct, tuple[int, ...]] | None] = {}

    def _plain_layout(self, msgid: int, msgtype: Any) -> tuple[Any, struct.Struct,
                                                              tuple[int, ...]] | None:
        """(class, payload struct, wire order) of a message with neither arrays nor strings
        (ATTITUDE, LOCAL_POSITION_NED, HIGHRES_IMU, SET_POSITION_TARGET_LOCAL_NED, ...),
        which :meth:`_decode_plain` builds; None for the others (pymavlink decodes them)."""
        if msgid not in self._plain:
            fmt = msgtype.unpacker.format
            fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
            plain = (sum(msgtype.lengths) == len(msgtype.lengths)
                     and not any(c in fmt for c in "sc"))
            self._plain[msgid] = ((msgtype, msgtype.unpacker, tuple(msgtype.orders))
                                  if plain else None)
        return self._plain[msgid]

    def _decode_plain(self, raw: bytes, hdr: FrameHeader, layout: tuple[Any, struct.Struct,
                                                                        tuple[int, ...]],
                      wire_crc: int) -> Any:
        """What pymavlink's ``MAVLink.decode`` builds for an unsigned MAVLink 2 frame whose
        CRC was checked already (its fields, ``_header``, ``_msgbuf``, ``_payload``,
        ``_crc``, ``_signed``: tests/test_mavlink_protocol.py compares them for every such
        message of the dialect), without checking that CRC a second time: ~2 µs instead of
        ~5 µs a frame."""
        msgtype, unpacker, order = layout
        end = HEADER_LEN_V2 + hdr.payload_len
        mbuf = raw[HEADER_LEN_V2:end]
        if len(mbuf) < unpacker.size:   # MAVLink 2 trims trailing zeros of the payload
            mbuf += bytes(unpacker.size - len(mbuf))
        t = unpacker.unpack(mbuf[:unpacker.size])
        m = msgtype(*[t[i] for i in order])
        m._signed = False
        m._msgbuf = bytearray(raw)
        m._payload = bytearray(raw[6:end])
        m._crc = wire_crc
        m._header = self.dialect.MAVLink_header(hdr.msgid, hdr.incompat_flags, hdr.compat_flags,
                                                hdr.payload_len, hdr.seq, hdr.sysid,
                                                hdr.compid)
        return m

    def frame_crc(self, body: bytes, crc_extra: int) -> int:
        """The CRC of a frame whose ``header[1:] + payload`` is ``body``."""
        return self._crc(body, crc_extra)

    def classify(self, raw: bytes, hdr: FrameHeader) -> Frame | BadFrame:
        if hdr.version == 2 and hdr.incompat_flags & ~IFLAG_SIGNED:
            return BadFrame(BadReason.BAD_HEADER, raw, f"incompat_flags 0x{hdr.incompat_flags:02x}")
        msgtype = self.dialect.mavlink_map.get(hdr.msgid)
        if msgtype is None:
            return BadFrame(BadReason.UNKNOWN_MSG_ID, raw, f"msgid {hdr.msgid}", hdr)
        end = hdr.header_len + hdr.payload_len
        crc = self._crc(raw[1:end], msgtype.crc_extra)
        wire_crc = raw[end] | (raw[end + 1] << 8)
        if crc != wire_crc:
            return BadFrame(
                BadReason.BAD_CRC, raw, f"msgid {hdr.msgid}: 0x{wire_crc:04x} != 0x{crc:04x}"
            )
        if self.decode_only is not None and hdr.msgid not in self.decode_only:
            return BadFrame(BadReason.NOT_DECODED, raw, f"msgid {hdr.msgid}", hdr)
        try:
            layout = (self._plain_layout(hdr.msgid, msgtype)
                      if hdr.version == 2 and not hdr.incompat_flags else None)
            msg = (self._decode_plain(raw, hdr, layout, wire_crc) if layout is not None
                   else self._mav.decode(bytearray(raw)))
        except (self.dialect.MAVError, struct.error, ValueError, TypeError, IndexError) as exc:
            return BadFrame(BadReason.BAD_PAYLOAD, raw, f"msgid {hdr.msgid}: {exc}")
        return Frame(msg, raw, hdr)

    def decode_frame(self, raw: bytes | bytearray) -> Frame | BadFrame:
        """Classify exactly one complete frame given as bytes."""
        if len(raw) == 0 or raw[0] not in _MAGICS:
            return BadFrame(BadReason.JUNK, bytes(raw), "no start marker")
        hdr = peek_header(raw, 0)
        if hdr is None or hdr.frame_len != len(raw):
            return BadFrame(BadReason.TRUNCATED, bytes(raw), "length does not match header")
        return self.classify(bytes(raw), hdr)


class FrameScanner:
    """Resynchronising scanner over ``[prefix][frame][prefix][frame]...``.

    ``prefix_len`` is 0 for a plain MAVLink stream and 8 for a tlog (the timestamp). Each
    output item is ``(prefix, event)``: for an accepted frame the prefix that preceded it;
    for a bad region the first ``prefix_len`` bytes of the region if it began where a
    record was expected (else ``None``). A bad region's ``raw`` holds all its bytes,
    prefixes included; a Frame's ``raw`` is the frame alone.

    The rules (module docstring) decide at each offset from the bytes there alone, waiting
    for more input when those bytes are not all in yet, so output does not depend on how
    the input was chunked.
    """

    def __init__(
        self, classifier: FrameClassifier, *, prefix_len: int = 0, max_bad_run: int = MAX_BAD_RUN
    ) -> None:
        self._classifier = classifier
        self._prefix_len = prefix_len
        self._max_bad_run = max_bad_run
        self._buf = bytearray()
        self._bad = bytearray()
        self._bad_reason = BadReason.JUNK
        self._bad_detail = ""
        self._bad_prefix: bytes | None = None
        self._at_boundary = True

    @property
    def buffered(self) -> int:
        """Bytes held between calls: an undecided tail (< prefix_len + MAX_FRAME_LEN + 1:
        a frame waiting for its last byte, or an unknown-id frame waiting for the next
        marker) plus an open bad region (< max_bad_run). Bounded whatever the input."""
        return len(self._buf) + len(self._bad)

    def feed(self, data: bytes | bytearray) -> list[tuple[bytes | None, Event]]:
        """Add bytes; return what they complete. An undecided tail is kept."""
        self._buf += data
        return self._drain(final=False)

    def finish(self) -> list[tuple[bytes | None, Event]]:
        """End of input: settle the buffered tail (TRUNCATED, or an unknown-id frame that
        ends exactly there) and start afresh at a record boundary."""
        out = self._drain(final=True)
        self._at_boundary = True
        return out

    def _skip(
        self, n: int, reason: BadReason, detail: str, out: list[tuple[bytes | None, Event]]
    ) -> None:
        """Move the first n buffered bytes into the open bad region."""
        if not self._bad:
            self._bad_reason, self._bad_detail = reason, detail
            p = self._prefix_len
            self._bad_prefix = (
                bytes(self._buf[:p]) if self._at_boundary and len(self._buf) >= p else None
            )
        self._at_boundary = False
        self._bad += self._buf[:n]
        del self._buf[:n]
        if len(self._bad) >= self._max_bad_run:  # callers never skip past the cap
            self._close_bad(out)

    def _close_bad(self, out: list[tuple[bytes | None, Event]]) -> None:
        if self._bad:
            out.append(
                (self._bad_prefix, BadFrame(self._bad_reason, bytes(self._bad), self._bad_detail))
            )
            self._bad.clear()

    def _drain(self, *, final: bool) -> list[tuple[bytes | None, Event]]:
        out: list[tuple[bytes | None, Event]] = []
        buf = self._buf
        p = self._prefix_len
        while buf:
            if len(buf) <= p:
                if not final:
                    break
                n = min(len(buf), self._max_bad_run - len(self._bad))
                self._skip(n, BadReason.TRUNCATED, "record cut off at end of data", out)
                continue
            if buf[p] not in _MAGICS:
                # Jump to the next offset whose frame position holds a start marker.
                found = [
                    i for i in (buf.find(MAGIC_V1, p + 1), buf.find(MAGIC_V2, p + 1)) if i >= 0
                ]
                n = (min(found) - p) if found else len(buf) - p
                n = min(n, self._max_bad_run - len(self._bad))
                self._skip(n, BadReason.JUNK, "no start marker", out)
                continue
            hdr = peek_header(buf, p)
            end = p + hdr.frame_len if hdr is not None else len(buf) + 1
            if hdr is None or end > len(buf):
                if not final:
                    break
                self._skip(1, BadReason.TRUNCATED, "frame cut off at end of data", out)
                continue
            ev = self._classifier.classify(bytes(buf[p:end]), hdr)
            if isinstance(ev, BadFrame) and ev.reason is BadReason.UNKNOWN_MSG_ID:
                # No CRC check is possible; trust the framing only if the next record
                # starts right after it (or the data ends exactly there).
                if end + p < len(buf):
                    confirmed = buf[end + p] in _MAGICS
                elif final:
                    confirmed = True
                else:
                    break
                if not confirmed:
                    self._skip(1, BadReason.JUNK, f"unconfirmed frame, msgid {hdr.msgid}", out)
                    continue
            elif isinstance(ev, BadFrame) and ev.reason is not BadReason.NOT_DECODED:
                self._skip(1, ev.reason, ev.detail, out)
                continue
            self._close_bad(out)
            out.append((bytes(buf[:p]), ev))
            del buf[:end]
            self._at_boundary = True
        if final:
            self._close_bad(out)
        return out


class Codec:
    """Encode messages with a running sequence number; decode a byte stream into events.

    ``dialect`` is a pymavlink generated v2 module (default ``common``); passing
    ``pymavlink.dialects.v20.ardupilotmega`` lets a reader decode ArduPilot's own
    messages too. Build outgoing messages with the dialect's classes or with
    ``codec.mav.<name>_encode(...)`` (which only constructs, it sends nothing).
    """

    def __init__(self, src_system: int = 0, src_component: int = 0, *, dialect: Any = None,
                 decode_only: frozenset[int] | None = None) -> None:
        for name, value in (("src_system", src_system), ("src_component", src_component)):
            if not 0 <= value <= 255:
                raise LocalProtocolError(f"{name} must be 0..255, got {value}")
        self._classifier = FrameClassifier(dialect, decode_only)
        self._mav: Any = self._classifier.dialect.MAVLink(None, src_system, src_component)
        self._scanner = FrameScanner(self._classifier)
        self.stats = CodecStats()

    # -- sending ---------------------------------------------------------------------

    @property
    def mav(self) -> Any:
        """The pymavlink ``MAVLink`` object (file=None), for its ``*_encode`` builders."""
        return self._mav

    @property
    def seq(self) -> int:
        """Sequence number the next encoded frame will carry (0..255)."""
        return int(self._mav.seq)

    def encode(self, msg: Any) -> bytes:
        """Pack ``msg`` as one MAVLink 2 frame from our sysid/compid and advance seq.

        pymavlink's ``pack()`` stamps ``mav.seq`` but leaves advancing it to ``send()``,
        which needs a file; we advance it here (mod 256). Values that do not fit their
        wire type raise :class:`LocalProtocolError`.
        """
        raw = self._pack(msg)
        self._mav.seq = (self._mav.seq + 1) % 256
        self.stats.sent += 1
        return raw

    def _pack(self, msg: Any) -> bytes:
        """pymavlink's ``pack()`` at the current seq; a value that does not fit its wire type
        raises :class:`LocalProtocolError`."""
        try:
            return bytes(msg.pack(self._mav))
        except (struct.error, TypeError, ValueError, OverflowError, AttributeError) as exc:
            name = msg.get_type() if hasattr(msg, "get_type") else type(msg).__name__
            raise LocalProtocolError(f"cannot encode {name}: {exc}") from exc

    def encode_payload(self, msgtype: Any, payload: bytes) -> bytes:
        """:meth:`encode` of a message given as its class and its packed payload
        (``msgtype.unpacker.pack(...)`` of its fields in wire order, as the class's ``pack``
        does): the same unsigned MAVLink 2 frame, without building the pymavlink object
        (~2 µs a frame instead of ~8). For a sender that needs only the bytes -- the SITL's
        ground truth kept off the wire, written to the recording alone. Raises
        :class:`LocalProtocolError` on a class the dialect does not know or a payload of
        the wrong size."""
        if self._classifier.dialect.mavlink_map.get(getattr(msgtype, "id", None)) is not msgtype:
            raise LocalProtocolError(f"encode_payload(): {msgtype!r} is not a message class "
                                     "of the dialect")
        if len(payload) != msgtype.unpacker.size:
            raise LocalProtocolError(f"encode_payload(): {msgtype.msgname} payload of "
                                     f"{len(payload)} bytes, not {msgtype.unpacker.size}")
        body = payload.rstrip(b"\x00") or payload[:1]   # MAVLink 2 trims trailing zeros
        seq, mid = self._mav.seq, msgtype.id
        hdr = _HEADER_V2.pack(len(body), 0, 0, seq, self._mav.srcSystem,
                              self._mav.srcComponent, mid & 0xFFFF, mid >> 16)
        crc = self._classifier.frame_crc(hdr + body, msgtype.crc_extra)
        self._mav.seq = (seq + 1) % 256
        self.stats.sent += 1
        return b"%c%s%s%s" % (MAGIC_V2, hdr, body, _CRC.pack(crc))

    def encode_unsequenced(self, msg: Any) -> bytes:
        """:meth:`encode`'s frame packed ahead of its turn on the wire: with seq 0, the
        sequence left where it is. :meth:`sequence` gives it its number (and CRC) when it
        goes out -- so a sender can pack a message while it waits, and the frames on the
        wire still count up in the order they are sent. Raises as :meth:`encode` does."""
        saved = self._mav.seq
        self._mav.seq = 0
        try:
            return self._pack(msg)
        finally:
            self._mav.seq = saved

    def sequence(self, raw: bytes) -> bytes:
        """An unsigned MAVLink 2 frame of :meth:`encode_unsequenced` with the next sequence
        number and the CRC that goes with it -- byte for byte what :meth:`encode` of the
        message gives now; advances the sequence as :meth:`encode` does."""
        if len(raw) < HEADER_LEN_V2 + CRC_LEN or raw[0] != MAGIC_V2 or raw[2] & IFLAG_SIGNED:
            raise LocalProtocolError("sequence() takes an unsigned MAVLink 2 frame")
        msgtype = self._classifier.dialect.mavlink_map.get(raw[7] | (raw[8] << 8)
                                                           | (raw[9] << 16))
        if msgtype is None:
            raise LocalProtocolError("sequence(): unknown message id")
        seq = self._mav.seq
        end = len(raw) - CRC_LEN
        body = raw[1:4] + bytes((seq,)) + raw[5:end]
        crc = self._classifier.frame_crc(body, msgtype.crc_extra)
        self._mav.seq = (seq + 1) % 256
        self.stats.sent += 1
        return b"%c%s%s" % (MAGIC_V2, body, struct.pack("<H", crc))

    # -- receiving -------------------------------------------------------------------

    def receive_bytes(self, data: bytes | bytearray) -> list[Any]:
        """Feed stream bytes; return the decoded messages. Bad frames are counted in
        :attr:`stats` and dropped. Never raises on any input."""
        return [ev.msg for ev in self.receive_frames(data) if isinstance(ev, Frame)]

    def receive_frames(self, data: bytes | bytearray) -> list[Event]:
        """Feed stream bytes; return every complete :class:`Frame` and :class:`BadFrame`
        (corrupt regions and unknown-id frames). A partial frame is kept for next time."""
        return self._counted(self._scanner.feed(data))

    def receive_datagram(self, data: bytes | bytearray) -> list[Event]:
        """One whole datagram: exactly :meth:`receive_frames` then :meth:`reset`, with a
        shortcut for the usual case -- nothing buffered and the datagram one whole frame that
        classifies as a :class:`Frame` (or a good frame not decoded): then that one event,
        without the scanner (whose output for such a datagram is that event alone; the
        parser tests and the fuzzer run both ways)."""
        if not self._scanner.buffered and len(data) > 0 and data[0] in _MAGICS:
            hdr = peek_header(data, 0)
            if hdr is not None and hdr.frame_len == len(data):
                ev = self._classifier.classify(bytes(data), hdr)
                if isinstance(ev, Frame) or ev.reason is BadReason.NOT_DECODED:
                    self.stats.count(ev)
                    return [ev]
        return self.receive_frames(data) + self.reset()

    def reset(self) -> list[Event]:
        """End of a datagram (or of the stream): settle what is buffered and start afresh.

        Buffered bytes that cannot complete a frame become a TRUNCATED bad frame; an
        unknown-id frame that ends exactly at the boundary is accepted as such. Returns
        every event this produces (counted in :attr:`stats` too), **known frames
        included**: a damaged header whose length runs past the boundary held back the
        intact frames behind it, and they are decoded only now (fuzzing found that they
        were counted but dropped).
        """
        return self._counted(self._scanner.finish())

    @property
    def buffered_bytes(self) -> int:
        """Stream bytes held between calls; at most ``MAX_FRAME_LEN + MAX_BAD_RUN``
        (4 376) whatever a peer sends (tests/test_parser_resilience.py)."""
        return self._scanner.buffered

    def decode_frame(self, raw: bytes | bytearray) -> Frame | BadFrame:
        """Classify exactly one complete frame (not counted in stats). Never raises."""
        return self._classifier.decode_frame(raw)

    def _counted(self, items: list[tuple[bytes | None, Event]]) -> list[Event]:
        events = [ev for _, ev in items]
        for ev in events:
            self.stats.count(ev)
        return events
