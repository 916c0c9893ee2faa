"""``.tlog`` files: the MAVLink telemetry log that MAVProxy, QGroundControl, Mission Planner,
MAVSDK and ``mavlogdump.py`` read and write (reference §5.2).

Format: a sequence of records, no file header, no separator::

    [uint64 big-endian: µs since the Unix epoch][one complete MAVLink frame, v1 or v2,
                                                  CRC and signature included]

**Direction.** A tlog has no direction field. MAVProxy's convention (``mavproxy_link.py``)
is to put the link number in the low 2 bits of the timestamp for frames it received and
``3`` for frames it sent itself; pymavlink's own writer clears the 2 bits. The bits are
not reliable in practice: the real ArduPilot flight log in ``shared/traces/real`` (not
written by MAVProxy) has all four values on the vehicle's own frames, and in the MAVProxy
log the GCS frames MAVProxy forwarded from its outputs carry unmasked timestamps. So
skyleash marks direction by **source** (``header.sysid``/``compid``): frames from our own
system/component ids are outgoing; :meth:`TlogEntry.source` gives the pair. A writer may
still set MAVProxy's link bits (``link=``) so that MAVProxy-based tools show them.

The reader never raises on garbage. It accepts a record when its frame is good (CRC
checked) or is a well-framed frame with an id the dialect does not know (confirmed by the
next record's start marker), and otherwise resynchronises byte by byte; each unusable
region (e.g. the zero padding at the end of a preallocated file, or a truncated tail)
becomes one :class:`~.codec.BadFrame` record and is counted.
"""

from __future__ import annotations

import struct
from typing import Any, NamedTuple, Protocol

from protocols.errors import LocalProtocolError

from .codec import (
    BadFrame,
    CodecStats,
    Frame,
    FrameClassifier,
    FrameScanner,
    peek_header,
)

TIMESTAMP_LEN = 8
#: MAVProxy's link number for frames it sent itself (low 2 bits of the timestamp).
MAVPROXY_OUTGOING_LINK = 3
#: Bad regions longer than this are reported in pieces (only matters for huge garbage).
MAX_BAD_RUN_TLOG = 1 << 20

_TS = struct.Struct(">Q")


def encode_record(timestamp_us: int, frame: bytes, *, link: int | None = None) -> bytes:
    """One tlog record. ``link`` (0..3) replaces the low 2 bits of the timestamp, as
    MAVProxy does (3 = sent by the logger); None keeps the timestamp as given.

    Raises LocalProtocolError if the timestamp does not fit uint64 or ``frame`` is not
    exactly one complete MAVLink frame.
    """
    if not 0 <= timestamp_us < (1 << 64):
        raise LocalProtocolError(f"timestamp_us must fit uint64, got {timestamp_us}")
    if link is not None:
        if not 0 <= link <= 3:
            raise LocalProtocolError(f"link must be 0..3, got {link}")
        timestamp_us = (timestamp_us & ~3) | link
    if not frame or frame[0] not in (0xFD, 0xFE):
        raise LocalProtocolError("not a MAVLink frame (no start marker)")
    hdr = peek_header(frame)
    if hdr is None or hdr.frame_len != len(frame):
        raise LocalProtocolError(
            f"frame is {len(frame)} bytes, its header says "
            f"{'incomplete' if hdr is None else hdr.frame_len}"
        )
    return _TS.pack(timestamp_us) + bytes(frame)


class BinarySink(Protocol):
    def write(self, data: bytes, /) -> Any: ...


class TlogWriter:
    """Appends records to a binary sink the caller opened (a file, a BytesIO)."""

    def __init__(self, sink: BinarySink, *, link: int | None = None) -> None:
        self._sink = sink
        self._link = link
        self.records = 0

    def write(self, timestamp_us: int, frame: bytes) -> None:
        """Write one record; see :func:`encode_record`."""
        self._sink.write(encode_record(timestamp_us, frame, link=self._link))
        self.records += 1

    def write_frame(self, timestamp_us: int, frame: bytes) -> None:
        """:meth:`write` for a frame the codec framed (:meth:`.codec.Codec.encode`) or
        classified (a ``Frame``'s or ``NOT_DECODED`` ``BadFrame``'s ``raw``: one complete
        frame), so not parsed again: 0.1 µs a record instead of 2.6 µs, on a link's every
        message, both ways. The timestamp is still checked."""
        if not 0 <= timestamp_us < (1 << 64):
            raise LocalProtocolError(f"timestamp_us must fit uint64, got {timestamp_us}")
        if self._link is not None:
            timestamp_us = (timestamp_us & ~3) | self._link
        self._sink.write(_TS.pack(timestamp_us) + frame)
        self.records += 1


def mavproxy_link(timestamp_us: int) -> int:
    """The low 2 bits MAVProxy uses as link number (3 = its own). Meaningless for logs
    written by other tools; see the module docstring."""
    return timestamp_us & 3


class TlogEntry(NamedTuple):
    """``(timestamp_us, item)``: item is a decoded :class:`~.codec.Frame` or a
    :class:`~.codec.BadFrame` (unknown-id frame or unusable region)."""

    timestamp_us: int | None
    """µs since the Unix epoch; for a bad region the 8 bytes where a record was expected
    (may be garbage), None if the region did not start at a record boundary."""
    item: Frame | BadFrame

    @property
    def source(self) -> tuple[int, int] | None:
        """(sysid, compid) of the frame, for telling directions apart; None for a bad
        region."""
        hdr = self.item.header
        return None if hdr is None else (hdr.sysid, hdr.compid)


class TlogReader:
    """Incremental tlog reader: ``feed(bytes)`` as data arrives, ``finish()`` at the end.

    ``dialect`` as for :class:`~.codec.Codec` (default ``common``; with it, ArduPilot's
    own messages come out as UNKNOWN_MSG_ID bad frames, counted apart from corruption).
    """

    def __init__(self, *, dialect: Any = None) -> None:
        self._scanner = FrameScanner(
            FrameClassifier(dialect), prefix_len=TIMESTAMP_LEN, max_bad_run=MAX_BAD_RUN_TLOG
        )
        self.stats = CodecStats()

    def feed(self, data: bytes | bytearray) -> list[TlogEntry]:
        return self._entries(self._scanner.feed(data))

    def finish(self) -> list[TlogEntry]:
        """End of file: a truncated tail becomes a TRUNCATED bad record."""
        return self._entries(self._scanner.finish())

    def read_all(self, data: bytes | bytearray) -> list[TlogEntry]:
        """``feed(data) + finish()``."""
        return self.feed(data) + self.finish()

    def _entries(self, items: list[tuple[bytes | None, Frame | BadFrame]]) -> list[TlogEntry]:
        out: list[TlogEntry] = []
        for prefix, ev in items:
            self.stats.count(ev)
            ts = _TS.unpack(prefix)[0] if prefix is not None and len(prefix) == 8 else None
            out.append(TlogEntry(ts, ev))
        return out
