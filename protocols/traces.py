"""Recorded message traces: one record type for MAVLink (``.tlog``) and ROS 2 (rosbag2) samples,
a merged time-ordered view of several recordings, and the field-by-field comparison that the
replay (``skyleash-sitl replay``) reports.

Pure: no files, no clock. Reading a ``.tlog`` or a rosbag2 directory is done by
:mod:`sitl.traces`, which hands the bytes / samples to the functions here.

Times are integers in **ns since the Unix epoch** for both kinds (a tlog's µs × 1000, a bag's
receive stamp as is), so that a MAVLink trace and a rover bag of the same run merge on one
axis.

Direction is not a property of a record: a tlog has no direction field (see
:mod:`protocols.mavlink.tlog`), so a record carries its MAVLink *source* ``(sysid, compid)``
and the caller decides which sources are "ours" (the side under test) and which are the peer.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

from protocols.mavlink.codec import BadFrame, Frame
from protocols.mavlink.tlog import TlogEntry

MAVLINK = "mavlink"
"""The :attr:`TraceRecord.channel` of every MAVLink record (ROS records use the topic name)."""


@dataclasses.dataclass(frozen=True)
class TraceRecord:
    """One recorded message of either kind."""

    t_ns: int
    """Receive/send time [ns since the Unix epoch]; -1 when the recording had none (a bad
    tlog region that did not start at a record boundary)."""
    channel: str
    """``"mavlink"`` or the ROS topic (``/cmd_vel``)."""
    kind: str
    """MAVLink message type (``HEARTBEAT``; ``BAD:<reason>`` for a bad region) or ROS type
    (``nav_msgs/msg/Odometry``)."""
    payload: bytes
    """The raw MAVLink frame, or the CDR-serialised ROS message."""
    source: tuple[int, int] | None = None
    """MAVLink (sysid, compid); None for ROS samples and bad regions."""
    item: Frame | BadFrame | None = dataclasses.field(default=None, compare=False)
    """The decoded MAVLink frame (None for ROS samples)."""

    @property
    def t_s(self) -> float:
        return self.t_ns / 1e9

    @property
    def is_frame(self) -> bool:
        """A decoded MAVLink frame (not a bad region, not a ROS sample)."""
        return isinstance(self.item, Frame)


def mavlink_records(entries: Iterable[TlogEntry]) -> list[TraceRecord]:
    """Tlog entries (from :class:`~protocols.mavlink.tlog.TlogReader`) as records, file order."""
    out: list[TraceRecord] = []
    for e in entries:
        t_ns = -1 if e.timestamp_us is None else e.timestamp_us * 1000
        it = e.item
        if isinstance(it, Frame):
            out.append(TraceRecord(t_ns, MAVLINK, str(it.msg.get_type()), it.raw, e.source, it))
        else:
            kind = f"BAD:{it.reason.value}"
            out.append(TraceRecord(t_ns, MAVLINK, kind, it.raw, e.source, it))
    return out


def ros_records(samples: Iterable[tuple[str, str, int, bytes]]) -> list[TraceRecord]:
    """``(topic, typename, t_ns, cdr_bytes)`` samples (a rosbag2 reader's order) as records."""
    return [TraceRecord(int(t), topic, typename, bytes(raw)) for topic, typename, t, raw in samples]


def merge(*streams: Iterable[TraceRecord]) -> list[TraceRecord]:
    """One time-ordered view of several recordings.

    Each stream keeps its own file order (the order the recorder saw, which for a tlog is also
    the causal order within one tick); streams are interleaved by time, ties going to the
    stream given first. A stream whose stamps go backwards (clock steps, MAVProxy's link bits)
    is not re-sorted: its records come out in file order at the earliest point the merge
    allows.
    """
    lists = [[((r.t_ns, i, j), r) for j, r in enumerate(s)] for i, s in enumerate(streams)]
    return [r for _, r in heapq.merge(*lists, key=lambda kr: kr[0])]


# --- comparison --------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Observed:
    """One message prepared for comparison: its time, type, exact bytes and named fields."""

    t_ns: int
    kind: str
    raw: bytes
    fields: tuple[tuple[str, Any], ...]


def _plain(v: Any) -> Any:
    if isinstance(v, bytes | bytearray):
        return bytes(v).rstrip(b"\x00")
    if isinstance(v, str):
        return v.rstrip("\x00")
    if isinstance(v, list | tuple):
        return tuple(_plain(x) for x in v)
    return v


def observe_frame(t_ns: int, frame: Frame) -> Observed:
    """A MAVLink frame as :class:`Observed`: header seq/sysid/compid, then every payload field
    in wire-definition order (pymavlink's ``fieldnames``)."""
    h = frame.header
    msg = frame.msg
    fields: list[tuple[str, Any]] = [("header.seq", h.seq), ("header.sysid", h.sysid),
                                     ("header.compid", h.compid)]
    fields += [(name, _plain(getattr(msg, name))) for name in msg.get_fieldnames()]
    return Observed(t_ns, str(msg.get_type()), frame.raw, tuple(fields))


def observe_record(r: TraceRecord, decode: Callable[[str, bytes], Mapping[str, Any]] | None = None
                   ) -> Observed:
    """A record as :class:`Observed`. MAVLink fields come from the frame; ROS fields from
    ``decode(typename, cdr)`` if given (else only the bytes are compared)."""
    if isinstance(r.item, Frame):
        return observe_frame(r.t_ns, r.item)
    fields: tuple[tuple[str, Any], ...] = ()
    if decode is not None and r.channel != MAVLINK:
        fields = tuple((k, _plain(v)) for k, v in decode(r.kind, r.payload).items())
    return Observed(r.t_ns, f"{r.channel} {r.kind}" if r.channel != MAVLINK else r.kind,
                    r.payload, fields)


@dataclasses.dataclass(frozen=True)
class FieldDiff:
    """One difference: the n-th message of a type differs in one field (or is missing)."""

    kind: str
    index: int
    """Which message of this type (0-based, in recorded order)."""
    t_ns: int
    """The recorded message's time (the produced one's when it is extra)."""
    field: str
    """A field name, ``time``, ``<missing>`` (recorded, not produced) or ``<extra>``."""
    expected: Any
    produced: Any

    def __str__(self) -> str:
        return (f"{self.kind}[{self.index}] at t={self.t_ns / 1e9:.6f} s: {self.field}: "
                f"recorded {self.expected!r}, produced {self.produced!r}")


@dataclasses.dataclass
class TypeCounts:
    expected: int = 0
    produced: int = 0
    identical: int = 0
    """Pairs equal byte for byte at the same time."""
    within_tolerance: int = 0
    """Pairs that differ only in float fields by at most the tolerance."""
    differing: int = 0


@dataclasses.dataclass
class TraceDiff:
    """The comparison of a recorded outbound side with what a replay produced."""

    counts: dict[str, TypeCounts]
    diffs: list[FieldDiff]
    """Every field difference found (up to ``max_diffs``), in recorded time order."""
    n_diffs: int
    """All of them, including those not kept."""
    order_divergence: int | None
    """First position where the sequence of message types differs (None: same sequence)."""
    float_tol: float

    @property
    def first(self) -> FieldDiff | None:
        return self.diffs[0] if self.diffs else None

    @property
    def identical(self) -> bool:
        """Same messages, same order, same bytes, same times."""
        return (self.n_diffs == 0 and self.order_divergence is None
                and all(c.identical == c.expected == c.produced for c in self.counts.values()))

    @property
    def ok(self) -> bool:
        """Identical, or differing only in float fields within :attr:`float_tol`."""
        return self.n_diffs == 0 and self.order_divergence is None

    def fields_by_kind(self) -> dict[str, Counter[str]]:
        out: dict[str, Counter[str]] = {}
        for d in self.diffs:
            out.setdefault(d.kind, Counter())[d.field] += 1
        return out

    def report(self, max_lines: int = 20) -> str:
        lines = []
        verdict = ("IDENTICAL" if self.identical else
                   f"EQUAL WITHIN TOLERANCE {self.float_tol:g}" if self.ok else "DIFFERENT")
        n_exp = sum(c.expected for c in self.counts.values())
        n_pro = sum(c.produced for c in self.counts.values())
        lines.append(f"{verdict}: {n_exp} recorded, {n_pro} produced, {self.n_diffs} field "
                     "difference(s)")
        if self.first is not None:
            lines.append(f"first divergence: {self.first}")
        if self.order_divergence is not None:
            lines.append(f"message order differs from position {self.order_divergence}")
        lines.append(f"{'type':40s} {'recorded':>8s} {'produced':>8s} {'identical':>9s} "
                     f"{'tol':>5s} {'differ':>6s}  fields")
        by_kind = self.fields_by_kind()
        for kind in sorted(self.counts):
            c = self.counts[kind]
            flds = ", ".join(f"{f}×{n}" for f, n in by_kind.get(kind, Counter()).most_common(6))
            lines.append(f"{kind:40s} {c.expected:8d} {c.produced:8d} {c.identical:9d} "
                         f"{c.within_tolerance:5d} {c.differing:6d}  {flds}")
        if self.diffs:
            lines.append(f"first {min(max_lines, len(self.diffs))} difference(s):")
            lines += [f"  {d}" for d in self.diffs[:max_lines]]
        return "\n".join(lines)


def _values_close(a: Any, b: Any, tol: float) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) and math.isnan(b):
            return True
        return abs(a - b) <= tol
    if isinstance(a, tuple) and isinstance(b, tuple) and len(a) == len(b):
        return all(_values_close(x, y, tol) for x, y in zip(a, b, strict=True))
    return bool(a == b) or (a != a and b != b)   # NaN == NaN for the comparison's purpose


def compare(expected: Sequence[Observed], produced: Sequence[Observed], *,
            float_tol: float = 0.0, compare_time: bool = True,
            max_diffs: int = 10_000) -> TraceDiff:
    """Compare a recorded outbound side with a replay's output.

    Messages are paired per type in order (the k-th recorded HEARTBEAT with the k-th produced
    one), so one missing message shows up once as ``<missing>`` instead of shifting every later
    pair; the overall interleaving is checked separately (:attr:`TraceDiff.order_divergence`).
    A pair is identical when bytes and (with ``compare_time``) times are equal; otherwise each
    field is compared, floats within ``float_tol`` (0: exact; NaN equals NaN).
    """
    if not (math.isfinite(float_tol) and float_tol >= 0):
        raise ValueError(f"float_tol must be finite and >= 0, got {float_tol}")
    by_e: dict[str, list[Observed]] = {}
    by_p: dict[str, list[Observed]] = {}
    for o in expected:
        by_e.setdefault(o.kind, []).append(o)
    for o in produced:
        by_p.setdefault(o.kind, []).append(o)
    counts: dict[str, TypeCounts] = {}
    found: list[FieldDiff] = []
    for kind in set(by_e) | set(by_p):
        es, ps = by_e.get(kind, []), by_p.get(kind, [])
        c = counts[kind] = TypeCounts(expected=len(es), produced=len(ps))
        for i in range(max(len(es), len(ps))):
            if i >= len(ps):
                found.append(FieldDiff(kind, i, es[i].t_ns, "<missing>", "recorded", None))
                c.differing += 1
                continue
            if i >= len(es):
                found.append(FieldDiff(kind, i, ps[i].t_ns, "<extra>", None, "produced"))
                c.differing += 1
                continue
            e, p = es[i], ps[i]
            same_time = not compare_time or e.t_ns == p.t_ns
            if e.raw == p.raw and same_time:
                c.identical += 1
                continue
            pair: list[FieldDiff] = []
            if not same_time:
                pair.append(FieldDiff(kind, i, e.t_ns, "time", e.t_ns, p.t_ns))
            pf = dict(p.fields)
            float_only = True
            for name, ev in e.fields:
                pv = pf.get(name, "<absent>")
                if ev == pv or (ev != ev and pv != pv):
                    continue
                if float_tol > 0 and _values_close(ev, pv, float_tol):
                    continue
                float_only = False
                pair.append(FieldDiff(kind, i, e.t_ns, name, ev, pv))
            if not e.fields and e.raw != p.raw:
                pair.append(FieldDiff(kind, i, e.t_ns, "<bytes>", e.raw.hex(), p.raw.hex()))
            if pair:
                c.differing += 1
                found.extend(pair)
            elif float_only:
                # The bytes differ (so some float differs) but every field is within tol.
                c.within_tolerance += 1
    found.sort(key=lambda d: (d.t_ns, d.kind, d.index))
    order = None
    for i, (e, p) in enumerate(zip(expected, produced, strict=False)):
        if e.kind != p.kind:
            order = i
            break
    else:
        if len(expected) != len(produced):
            order = min(len(expected), len(produced))
    return TraceDiff(counts=counts, diffs=found[:max_diffs], n_diffs=len(found),
                     order_divergence=order, float_tol=float_tol)


__all__ = ["MAVLINK", "FieldDiff", "Observed", "TraceDiff", "TraceRecord", "TypeCounts",
           "compare", "mavlink_records", "merge", "observe_frame", "observe_record",
           "ros_records"]
