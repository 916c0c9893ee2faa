"""Hypothesis properties for the wire code that the other test files do not have yet (issue 9
item 6): structure-aware inputs (CRC-correct frames with arbitrary payloads, valid CDR and
arbiter frames with patches), every handled MAVLink message round-tripped field by field,
tlog/trace/.arb round trips, key parsing, and a byte-level stateful test of the arbiter.

What already exists and is not repeated here: random bytes into the codec, tlog reader, ROS 2
decoders and arbiter decoder (tests/test_mavlink_protocol.py, test_ros2_codecs.py,
test_arbiter.py), the ROS 2 and arbiter round trips, and the message-level ArbiterMachine.

Oracles: the encoder (round trips), byte accounting (every input byte in exactly one event),
the same input split differently (chunking invariance), the codecs' documented error types.

Two settings profiles: ``skyleash-fuzz`` (the default suite, 100 examples a property) and
``skyleash-fuzz-slow`` (5 000; the ``*_slow`` twin of every property, marked ``slow`` and run
only when selected: ``python -m pytest -q -m slow tests/test_fuzz_properties.py``).
"""

from __future__ import annotations

import io
import itertools
import math
import re
import struct
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule
from pymavlink.dialects.v20 import common as mav

from protocols import arbiter, gate, ros2, traces, zenoh_keys
from protocols.arbiter import Arbiter, ArbiterParams, Participant, Role, Side
from protocols.errors import LocalProtocolError, RemoteProtocolError
from protocols.mavlink import modes, setpoints, urls
from protocols.mavlink import signing as sg
from protocols.mavlink.codec import BadFrame, BadReason, Codec, Frame
from protocols.mavlink.commands import CommandSender
from protocols.mavlink.tlog import TlogReader, TlogWriter, mavproxy_link
from sitl import traces as sitl_traces

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tools.fuzz import protocol_targets as pt

settings.register_profile("skyleash-fuzz", max_examples=100, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow,
                                                 HealthCheck.filter_too_much])
settings.register_profile("skyleash-fuzz-slow", max_examples=5000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow,
                                                 HealthCheck.filter_too_much])
FAST = settings.get_profile("skyleash-fuzz")
SLOW = settings.get_profile("skyleash-fuzz-slow")
SLOW_MARKS = (pytest.mark.slow,
              pytest.mark.skipif("'slow' not in (config.getoption('markexpr') or '')",
                                 reason="slow profile: run with -m slow"))


def properties(*strategies: Any) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """``@given(*strategies)`` under the default profile, plus a ``<name>_slow`` twin under the
    slow profile (marked ``slow``) in the caller's module."""
    def deco(fn: Callable[..., None]) -> Callable[..., None]:
        slow = SLOW(given(*strategies)(fn))
        for mark in SLOW_MARKS:
            slow = mark(slow)
        slow.__name__ = slow.__qualname__ = f"{fn.__name__}_slow"
        sys._getframe(1).f_globals[slow.__name__] = slow
        return FAST(given(*strategies)(fn))
    return deco


def summary(events: list[Any]) -> list[tuple[str, str, bytes]]:
    return [("F", e.msg.get_type(), e.raw) if isinstance(e, Frame)
            else ("B", e.reason.value, e.raw) for e in events]


def same(a: Any, b: Any) -> bool:
    """Equal, with NaN equal to NaN (the codec carries NaN through)."""
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


# ============================================================================================
# MAVLink: every handled message, field by field

_INT_RANGES = {"uint8_t": (0, 2**8 - 1), "int8_t": (-2**7, 2**7 - 1),
               "uint16_t": (0, 2**16 - 1), "int16_t": (-2**15, 2**15 - 1),
               "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1),
               "uint64_t": (0, 2**64 - 1), "int64_t": (-2**63, 2**63 - 1)}
_ASCII = st.text(st.characters(min_codepoint=1, max_codepoint=127), max_size=50)


def _field(ftype: str, n: int) -> st.SearchStrategy[Any]:
    if ftype == "char":
        return _ASCII.filter(lambda s: len(s) <= n).map(lambda s: s.encode("ascii"))
    if ftype == "float":
        one: st.SearchStrategy[Any] = st.floats(width=32)
    elif ftype == "double":
        one = st.floats()
    else:
        one = st.integers(*_INT_RANGES[ftype.replace("_mavlink_version", "")])
    return st.lists(one, min_size=n, max_size=n) if n else one


@st.composite
def handled_messages(draw: st.DrawFn) -> Any:
    cls = mav.mavlink_map[draw(st.sampled_from(pt.HANDLED_IDS))]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    values = [draw(_field(t, lengths[name]))
              for name, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)]
    return cls(*values)


@properties(handled_messages(), st.integers(0, 255), st.integers(0, 255))
def test_every_handled_message_round_trips_field_by_field(msg: Any, sysid: int,
                                                          compid: int) -> None:
    raw = Codec(sysid, compid).encode(msg)
    c = Codec()
    (ev,) = c.receive_frames(raw) + c.reset()
    assert isinstance(ev, Frame) and ev.raw == raw
    assert (ev.header.sysid, ev.header.compid) == (sysid, compid)
    for name in msg.fieldnames:
        sent, got = getattr(msg, name), getattr(ev.msg, name)
        if isinstance(sent, bytes):
            sent = sent.decode("ascii")
        assert same(sent, got), (msg.get_type(), name, sent, got)
    assert isinstance(c.decode_frame(raw), Frame)


# ============================================================================================
# MAVLink framing: structure-aware streams (the fuzz harness's programs, driven by hypothesis)

programs = st.binary(max_size=600)
cut_lists = st.lists(st.integers(0, 3000), max_size=8)


@properties(programs, cut_lists)
def test_spliced_streams_account_for_every_byte_however_split(program: bytes,
                                                              cuts: list[int]) -> None:
    data, marks = pt.build_stream(pt._Reader(program), tlog=False)
    whole = Codec()
    ev = whole.receive_frames(data) + whole.reset()
    assert b"".join(e.raw for e in ev) == data
    for split_at in (marks, cuts):
        c = Codec()
        got = [e for p in pt._pieces(data, split_at) for e in c.receive_frames(p)] + c.reset()
        assert summary(got) == summary(ev)
        assert c.stats == whole.stats


_NO_MARKERS = st.binary(max_size=30).map(lambda b: bytes(x for x in b if x not in (0xFD, 0xFE)))


@st.composite
def intact_frames(draw: st.DrawFn) -> bytes:
    """A template frame, or a crafted CRC-correct one (any handled id, arbitrary payload,
    v1 or v2, signed or not), or an unknown-id frame."""
    kind = draw(st.integers(0, 2))
    if kind == 0:
        return draw(st.sampled_from(pt.templates()))
    if kind == 1:
        msgid = draw(st.sampled_from(pt.HANDLED_IDS))
        size = mav.mavlink_map[msgid].unpacker.size
        return pt._frame(msgid, draw(st.binary(max_size=size)),
                         v1=draw(st.booleans()) and msgid < 256, signed=draw(st.booleans()),
                         seq=draw(st.integers(0, 255)), sysid=draw(st.integers(0, 255)),
                         compid=draw(st.integers(0, 255)), signature=draw(st.binary(max_size=13)))
    payload = draw(st.binary(max_size=40))
    msgid = draw(st.sampled_from([42000, 11020, 0xFFFFFF]))  # not in common
    head = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 1, 1, 1, msgid & 0xFFFF,
                       msgid >> 16)
    return head + payload + b"\x00\x00"


def _unknown(frame: bytes) -> bool:
    return frame[0] == 0xFD and (frame[7] | frame[8] << 8 | frame[9] << 16) not in mav.mavlink_map


@properties(st.lists(st.tuples(_NO_MARKERS, intact_frames()), min_size=1, max_size=8))
def test_every_spliced_frame_between_junk_is_recovered(pieces: list[tuple[bytes, bytes]]
                                                       ) -> None:
    # An unknown id has no CRC_EXTRA: the codec trusts its framing only when the next frame
    # starts right behind it (module docstring), so no junk goes after one.
    pieces = [(b"" if k and _unknown(pieces[k - 1][1]) else j, f)
              for k, (j, f) in enumerate(pieces)]
    data = b"".join(j + f for j, f in pieces)
    c = Codec()
    ev = c.receive_frames(data) + c.reset()
    good = [e.raw for e in ev if isinstance(e, Frame)
            or e.reason in (BadReason.UNKNOWN_MSG_ID, BadReason.BAD_PAYLOAD)]
    assert good == [f for _, f in pieces]
    assert c.stats.bad_bytes == sum(len(j) for j, _ in pieces) + sum(
        len(e.raw) for e in ev if isinstance(e, BadFrame) and e.reason is BadReason.BAD_PAYLOAD)


@st.composite
def damaged_heads(draw: st.DrawFn) -> bytes:
    """The start of a known-id frame cut short, whose header claims more bytes than follow,
    with no start marker after its first byte (so nothing in it can pose as a frame).  A
    known id: an unknown one has no CRC, and one that happens to end exactly at the end of
    the datagram is accepted as framed (the documented rule)."""
    plen = draw(st.integers(40, 252))  # 0xFD, 0xFE would be start markers
    seq, sysid, compid = draw(st.lists(st.integers(0, 252), min_size=3, max_size=3))
    msgid = draw(st.sampled_from([i for i in pt.HANDLED_IDS if i < 0xFD]))
    head = bytes([0xFD, plen, 0, 0, seq, sysid, compid, msgid, 0, 0])
    return head + draw(_NO_MARKERS)


@properties(damaged_heads(), st.lists(intact_frames(), min_size=1, max_size=3))
def test_intact_frames_after_a_cut_frame_in_one_datagram_survive_reset(
        damaged: bytes, frames: list[bytes]) -> None:
    """Regression (found by fuzzing): a damaged header whose length runs past the end of the
    datagram held the intact frames behind it until ``reset()``, which then counted and
    dropped them."""
    c = Codec()
    ev = c.receive_frames(damaged + b"".join(frames)) + c.reset()
    kept = [e.raw for e in ev if isinstance(e, Frame)
            or e.reason in (BadReason.UNKNOWN_MSG_ID, BadReason.BAD_PAYLOAD)]
    assert kept == frames
    assert c.stats.messages == sum(isinstance(e, Frame) for e in ev)


# ============================================================================================
# tlog and traces

_links = st.one_of(st.none(), st.integers(0, 3))


@properties(st.lists(st.tuples(st.integers(0, 2**64 - 1), intact_frames()), max_size=10),
            _links, cut_lists)
def test_tlog_write_read_round_trip_however_split(records: list[tuple[int, bytes]],
                                                  link: int | None, cuts: list[int]) -> None:
    records = [(t, f) for t, f in records if f[7:10] != b"\x10\xa4\x00"]  # 42000: unknown id
    sink = io.BytesIO()
    w = TlogWriter(sink, link=link)
    for t, f in records:
        w.write(t, f)
    data = sink.getvalue()
    r = TlogReader()
    ent = [e for p in pt._pieces(data, cuts) for e in r.feed(p)] + r.finish()
    assert [e.item.raw for e in ent] == [f for _, f in records]
    want = [t if link is None else (t & ~3) | link for t, _ in records]
    assert [e.timestamp_us for e in ent] == want
    if link is not None:
        assert all(mavproxy_link(e.timestamp_us or 0) == link for e in ent)


@properties(programs, cut_lists)
def test_spliced_tlogs_account_for_every_byte_however_split(program: bytes,
                                                            cuts: list[int]) -> None:
    data, _ = pt.build_stream(pt._Reader(program), tlog=True)
    whole = TlogReader()
    ent = whole.read_all(data)
    assert sum(len(e.item.raw) + (8 if e.item.header is not None else 0) for e in ent) \
        == len(data)
    r = TlogReader()
    ent2 = [e for p in pt._pieces(data, cuts) for e in r.feed(p)] + r.finish()
    assert [(e.timestamp_us, e.item.raw) for e in ent2] == [(e.timestamp_us, e.item.raw)
                                                             for e in ent]
    recs = traces.mavlink_records(ent)
    obs = [traces.observe_record(x) for x in recs]
    assert traces.compare(obs, obs).identical
    if obs:
        d = traces.compare(obs, obs[1:])
        assert not d.ok and d.n_diffs >= 1


_stamped = st.lists(st.integers(0, 50), max_size=12).map(sorted)


@properties(st.lists(_stamped, min_size=1, max_size=4))
def test_merge_is_time_ordered_stable_and_keeps_each_stream_in_order(
        stamps: list[list[int]]) -> None:
    streams = [[traces.TraceRecord(t, f"s{i}", "k", bytes([i, j])) for j, t in enumerate(ts)]
               for i, ts in enumerate(stamps)]
    merged = traces.merge(*streams)
    assert sorted(merged, key=lambda r: r.payload) == sorted(
        itertools.chain(*streams), key=lambda r: r.payload)
    keys = [(r.t_ns, r.payload[0]) for r in merged]
    assert keys == sorted(keys)  # by time, ties to the stream given first
    for i, s in enumerate(streams):
        assert [r for r in merged if r.channel == f"s{i}"] == s


_arb_records = st.lists(st.builds(
    sitl_traces.ArbiterRecord, st.integers(0, 2**64 - 1), st.sampled_from(
        sorted(sitl_traces.ARB_STREAMS)), st.booleans(), st.binary(max_size=40)), max_size=8)


@properties(_arb_records, st.binary(max_size=60))
def test_arbiter_record_files_round_trip_and_reject_garbage_as_value_error(
        records: list[Any], junk: bytes) -> None:
    data = sitl_traces.encode_arbiter_records(records)
    assert sitl_traces.decode_arbiter_records(data) == records
    for bad in (junk, data + junk, data[:len(data) - 1 - len(junk) % 9]):
        try:
            sitl_traces.decode_arbiter_records(bad)
        except ValueError:
            pass


# ============================================================================================
# ROS 2 CDR: valid encodings with patches (special float64s, bytes, truncation, extension)

@properties(st.integers(0, 3), st.integers(0, 255), st.binary(max_size=60))
def test_patched_cdr_decodes_cleanly_or_is_the_peers_error(kind: int, mode: int,
                                                           patches: bytes) -> None:
    pt.fuzz_ros2(pt._Reader(bytes([kind, mode & ~1]) + patches))


# ============================================================================================
# Zenoh keys and the rmw_zenoh attachment

_token = st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,8}", fullmatch=True)
_names = st.lists(_token, max_size=3).map("/".join)


@properties(st.text(max_size=40))
def test_ros_name_parses_or_is_our_error(text: str) -> None:
    try:
        name = zenoh_keys.ros_name(text)
    except LocalProtocolError:
        assert not re.fullmatch(r"/*([A-Za-z_]\w*(/[A-Za-z_]\w*)*)?/*", text, re.ASCII)
        return
    assert zenoh_keys.ros_name(name) == name
    assert name == text.strip("/")


@properties(st.integers(0, 232), _names, _names.filter(bool),
            st.sampled_from([ros2.TWIST, ros2.TWIST_STAMPED, ros2.ODOMETRY, ros2.RANGE]),
            st.booleans(), st.booleans())
def test_rmw_zenoh_key_parses_back_into_its_parts(domain: int, ns: str, topic: str,
                                                  typename: str, lead: bool,
                                                  trail: bool) -> None:
    key = zenoh_keys.rmw_zenoh_key(domain, ("/" if lead else "") + ns + ("/" if trail else ""),
                                   topic, typename)
    chunks = key.split("/")
    assert all(chunks) and not set(key) & set("*$?#")
    assert chunks[0] == str(domain)
    assert "/".join(chunks[1:-2]) == "/".join(p for p in (ns, topic) if p)
    pkg, kind, name = typename.split("/")
    assert chunks[-2] == f"{pkg}::{kind}::dds_::{name}_"
    assert re.fullmatch(r"RIHS01_[0-9a-f]{64}", chunks[-1])


@properties(st.text(max_size=30).map(lambda s: s.replace("/", "")).filter(bool))
def test_unknown_message_type_is_our_error(name: str) -> None:
    """Regression (found by fuzzing): an unknown type name escaped as rosbags' KeyError."""
    with pytest.raises(LocalProtocolError):
        zenoh_keys.rmw_zenoh_key(0, "", "cmd_vel", f"no_pkg/msg/{name}")


@properties(st.one_of(st.none(), st.binary(max_size=40), st.binary(min_size=33, max_size=33)),
            st.sampled_from([bytes, bytearray, memoryview]))
def test_attachment_decodes_exactly_or_is_the_peers_error(raw: bytes | None,
                                                          kind: type) -> None:
    try:
        att = zenoh_keys.decode_rmw_attachment(None if raw is None else kind(raw), key="k")
    except RemoteProtocolError as e:
        assert e.key == "k"
        return
    assert zenoh_keys.encode_rmw_attachment(att) == raw


# ============================================================================================
# MAVLink mode and command helpers on anything a peer can send

_params = st.lists(st.one_of(st.floats(width=32), st.integers(0, 300).map(float)),
                   min_size=0, max_size=8)


@properties(st.sampled_from(["px4", "ardupilot"]), _params)
def test_do_set_mode_params_decode_or_are_the_peers_error(who: str, params: list[float]
                                                          ) -> None:
    try:
        custom = modes.custom_mode_from_do_set_mode(who, params)  # type: ignore[arg-type]
    except RemoteProtocolError:
        return
    assert 0 <= custom < 2**32
    name = modes.decode_custom_mode(who, custom)  # type: ignore[arg-type]
    if name is not None:
        assert modes.encode_custom_mode(who, name) == custom or who == "px4"  # type: ignore


@properties(st.sampled_from(["px4", "ardupilot"]), st.booleans(), st.data())
def test_every_mode_round_trips_through_do_set_mode(who: str, armed: bool,
                                                    data: st.DataObject) -> None:
    table = modes.PX4_MODES if who == "px4" else modes.ARDUCOPTER_MODES
    mode = data.draw(st.sampled_from(sorted(table)))
    params = modes.do_set_mode_params(who, mode, armed=armed)  # type: ignore[arg-type]
    custom = modes.custom_mode_from_do_set_mode(who, params)  # type: ignore[arg-type]
    assert custom == modes.encode_custom_mode(who, mode)  # type: ignore[arg-type]
    assert modes.decode_custom_mode(who, custom) == mode  # type: ignore[arg-type]


# ============================================================================================
# The arbiter: patched valid frames, and a byte-level stateful test

@properties(st.integers(0, 255), st.binary(max_size=40))
def test_patched_arbiter_frames_decode_canonically_or_are_the_peers_error(
        mode: int, patches: bytes) -> None:
    pt.fuzz_arbiter(pt._Reader(bytes([mode & ~1]) + patches))


P = ArbiterParams()


class ArbiterOverBytes(RuleBasedStateMachine):
    """The arbiter and both participants exchanging **bytes** (``bytes_to_send`` /
    ``receive_bytes``) over a channel that loses, duplicates, reorders (any of the queued
    frames may go next), truncates and pads frames, on a manual true clock with each agent's
    clock ``offset + rate·t`` (rates within ±1 %).  The companion's commander sends EpochTag
    frames for commands and force estimates.

    Invariants after every step, in true time: at most one side leads (I1); a side that
    leads does so under the arbiter's current epoch, as its holder, inside the arbiter's own
    view of the lease (so fencing by epoch is sound); no command applied from an epoch below
    one already delivered to that side (I2); no force estimate used more than
    ``max_force_age_s`` = 100 ms after it was made (I3); no side has seen an epoch the
    arbiter never issued; every frame that does not decode is counted, never raised.
    """

    @initialize(rates=st.tuples(*[st.floats(0.99, 1.01)] * 3),
                offsets=st.tuples(*[st.floats(-20.0, 20.0)] * 3))
    def setup(self, rates: tuple[float, ...], offsets: tuple[float, ...]) -> None:
        self.rates, self.offsets = rates, offsets
        self.t = 0.0
        self.last = [-math.inf] * 3
        self.arb = Arbiter(self.clock(0))
        self.t = P.quiet_s / 0.99 + 1e-6  # past STARTING (its pairs have their own tests)
        self.arb.handle_deadline(self.clock(0))
        self.parts = {1: Participant(Side.QUAD), 2: Participant(Side.ROVER)}
        # (dest, kind, frame, true time made); kind "msg" | "cmd" | "force"
        self.wire: list[tuple[int, str, bytes, float]] = []
        self.max_seen = {1: 0, 2: 0}
        self.stale_cmd = self.stale_force = 0
        self.bad_sent = {0: 0, 1: 0, 2: 0}

    def clock(self, i: int) -> float:
        v = max(self.offsets[i] + self.rates[i] * self.t, self.last[i])
        self.last[i] = v
        return v

    def _send_from(self, i: int) -> None:
        now = self.clock(i)
        agent = self.arb if i == 0 else self.parts[i]
        for frame in agent.bytes_to_send(now):
            dest = 0 if i else arbiter.decode(frame).to + 1  # type: ignore[union-attr]
            self.wire.append((dest, "msg", frame, self.t))

    def _deliver(self, dest: int, kind: str, frame: bytes, t_made: float) -> None:
        try:
            msg = arbiter.decode(frame)
        except RemoteProtocolError:
            msg = None
            self.bad_sent[dest] += kind == "msg"  # tags are decoded by the adapter (here)
        now = self.clock(dest)
        if dest == 0:
            self.arb.receive_bytes(frame, now)
            self._send_from(0)
            return
        p = self.parts[dest]
        if kind == "msg":
            if isinstance(msg, arbiter.Reply):
                self.max_seen[dest] = max(self.max_seen[dest], msg.epoch)
            p.receive_bytes(frame, now)
            self._send_from(dest)
            return
        if not isinstance(msg, arbiter.EpochTag):
            return
        stamp = p.local_time_of(msg.stamp_s)
        if kind == "cmd":
            if stamp is not None and p.accept_command(msg.epoch, stamp, now):
                self.stale_cmd += msg.epoch < self.max_seen[dest]
        elif stamp is not None and p.accept_force_estimate(msg.epoch, stamp, now):
            self.stale_force += (self.t - t_made) > P.max_force_age_s
        self.max_seen[dest] = max(self.max_seen[dest], msg.epoch)

    @rule(dt=st.sampled_from([0.0, 0.002, 0.02, 0.05, 0.1, 0.25]))
    def tick(self, dt: float) -> None:
        self.t += dt
        self.arb.handle_deadline(self.clock(0))
        for i in (1, 2):
            self._send_from(i)

    @rule(i=st.sampled_from([0, 1, 2]), eps=st.sampled_from([0.0, 1e-6, 0.003]))
    def jump_to_deadline(self, i: int, eps: float) -> None:
        d = self.arb.deadline() if i == 0 else self.parts[i].deadline()
        if d is not None and math.isfinite(d):
            self.t = max(self.t, (d - self.offsets[i]) / self.rates[i] + eps)

    @rule(i=st.sampled_from([1, 2]))
    def round_trip(self, i: int) -> None:
        """A healthy link for a moment: side i's due frames and the replies to them are
        delivered at once, in order."""
        n = len(self.wire)
        self.parts[i].handle_deadline(self.clock(i))
        self._send_from(i)
        out, self.wire = self.wire[n:], self.wire[:n]
        for dest, kind, frame, t_made in out:
            m = len(self.wire)
            self._deliver(dest, kind, frame, t_made)
            replies, self.wire = self.wire[m:], self.wire[:m]
            for d2, k2, f2, t2 in replies:
                self._deliver(d2, k2, f2, t2)

    @precondition(lambda self: self.wire)
    @rule(k=st.integers(-4, 7), how=st.sampled_from(["deliver", "dup", "drop", "cut", "pad"]))
    def channel(self, k: int, how: str) -> None:
        """One queued frame (any of the 8 oldest or 4 newest: reordering) is delivered,
        delivered and kept for a duplicate, dropped, truncated or padded."""
        at = max(-len(self.wire), min(k, len(self.wire) - 1))
        dest, kind, frame, t_made = self.wire[at]
        if how != "dup":
            del self.wire[at]
        if how == "drop":
            return
        if how == "cut":
            frame = frame[:len(frame) - 1 - k % len(frame)]
        elif how == "pad":
            frame = frame + bytes(k % 4 + 1)
        self._deliver(dest, kind, frame, t_made)

    @rule(kind=st.sampled_from(["cmd", "force"]), i=st.sampled_from([1, 2]))
    def commander(self, kind: str, i: int) -> None:
        frame = arbiter.encode(arbiter.EpochTag(self.arb.epoch, self.clock(0)))
        self.wire.append((i, kind, frame, self.t))

    @rule(side=st.sampled_from(Side))
    def schedule(self, side: Side) -> None:
        self.arb.set_schedule(side, self.clock(0))

    @rule(leader=st.sampled_from([None, *arbiter.Leader]))
    def operator(self, leader: arbiter.Leader | None) -> None:
        self.arb.set_operator(leader, self.clock(0))

    @rule(wants=st.booleans())
    def obstacle(self, wants: bool) -> None:
        self.parts[2].set_wants_lead(wants, self.clock(2))

    @rule(i=st.sampled_from([1, 2]))
    def stand_down(self, i: int) -> None:
        self.parts[i].stand_down(self.clock(i))
        self._send_from(i)

    def _role(self, i: int) -> Role:
        return self.parts[i].role(self.offsets[i] + self.rates[i] * self.t)

    @invariant()
    def one_leader_under_the_current_epoch(self) -> None:
        if not hasattr(self, "parts"):
            return
        leaders = [i for i in (1, 2) if self._role(i) is Role.LEAD]
        assert len(leaders) <= 1, f"two leaders at t={self.t}"
        arb_now = self.offsets[0] + self.rates[0] * self.t
        for i in leaders:
            p = self.parts[i]
            assert p.epoch == self.arb.epoch, (p.epoch, self.arb.epoch)
            assert self.arb.holder is p.side
            assert self.arb.lease_expiry > arb_now, "leads beyond the arbiter's view"

    @invariant()
    def no_stale_command_or_force_and_no_unknown_epoch(self) -> None:
        if not hasattr(self, "parts"):
            return
        assert self.stale_cmd == 0 and self.stale_force == 0
        for p in self.parts.values():
            assert p.epoch <= self.arb.epoch

    @invariant()
    def bad_frames_are_counted(self) -> None:
        if not hasattr(self, "parts"):
            return
        assert self.arb.counters.bad_bytes == self.bad_sent[0]
        for i in (1, 2):
            assert self.parts[i].counters.bad_bytes == self.bad_sent[i]


TestArbiterOverBytes = ArbiterOverBytes.TestCase
TestArbiterOverBytes.settings = settings(FAST, max_examples=100, stateful_step_count=60)


class TestArbiterOverBytesSlow(ArbiterOverBytes.TestCase):  # type: ignore[misc,valid-type]
    settings = settings(SLOW, max_examples=2000, stateful_step_count=120)


for _m in SLOW_MARKS:
    TestArbiterOverBytesSlow = _m(TestArbiterOverBytesSlow)


# ============================================================================================
# MAVLink command sender and endpoint URLs

_ops = st.lists(st.one_of(
    st.tuples(st.just("submit"), st.sampled_from([400, 176, 22, 511]), st.floats(width=32)),
    st.tuples(st.just("ack"), st.sampled_from([400, 176, 22, 511, 0]), st.integers(0, 255),
              st.sampled_from([0, 255, 7]), st.sampled_from([0, 190, 3])),
    st.tuples(st.just("wait"), st.sampled_from([0.0, 0.1, 0.5, 2.0]))), max_size=30)


@properties(_ops)
def test_command_sender_ends_every_command_exactly_once_whatever_comes_back(ops: list[Any]
                                                                             ) -> None:
    s = CommandSender(own_system=255, own_component=190)
    enc, t, handles = Codec(255, 190), 0.0, []
    for op in ops:
        if op[0] == "submit":
            handles.append(s.submit(op[1], [op[2]] * 7, t))
        elif op[0] == "ack":
            _, command, result, ts, tc = op
            s.receive(mav.MAVLink_command_ack_message(command, result, 0, 0, ts, tc), t)
        else:
            t += op[1]
        for m in s.messages_to_send(t):
            enc.encode(m)  # every (re)send is a valid frame
    for _ in range(100):
        if not s.pending():
            break
        t += 1.0
        for m in s.messages_to_send(t):
            enc.encode(m)
    outcomes = []
    while (o := s.next_outcome()) is not None:
        outcomes.append(o.handle)
    assert sorted(outcomes) == handles and not s.pending()


@properties(st.text(max_size=40), st.sampled_from([("udpin", "udpout", "tcp"),
                                                    ("udpin", "udpout", "tcpin")]))
def test_endpoint_urls_parse_back_or_say_what_is_wrong(text: str, kinds: tuple[str, ...]
                                                       ) -> None:
    try:
        url = urls.parse_url(text, kinds)
    except ValueError:
        return
    assert url.kind in kinds and 0 < url.port < 65536
    assert urls.parse_url(str(url), kinds) == url


# ============================================================================================
# The semantic gate against the autopilots' own reading of a setpoint

_sp_values = st.one_of(st.floats(-200, 200, width=32),
                       st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -60.0]))


@properties(st.integers(0, 0xFFFF), st.sampled_from([*sorted(gate.LOCAL_FRAMES), 8, 9]),
            st.lists(_sp_values, min_size=11, max_size=11))
def test_what_the_gate_passes_no_autopilot_flies_outside_the_envelope(
        mask: int, frame: int, values: list[float]) -> None:
    """protocols/gate.py checks fields "per axis (PX4's reading, the superset of ArduCopter's
    per-group reading)": whatever it passes, each autopilot's decoder (the fields it would
    fly) must pass the same envelope check."""
    env = gate.Envelope()
    msg = mav.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *values)
    if gate.check_setpoint_msg(env, msg, rover_ned_m=(0.0, 0.0)) is not None:
        return
    for who in ("px4", "ardupilot"):
        try:
            sp = setpoints.decode_position_target_local_ned(msg, who)  # type: ignore[arg-type]
        except RemoteProtocolError:
            continue
        assert gate.check_target(env, sp.pos_ned_m, sp.vel_ned_m_s, sp.acc_ned_m_s2, sp.yaw_rad,
                                 sp.yaw_rate_rad_s, rover_ned_m=(0.0, 0.0)) is None, (who, sp)


# ============================================================================================
# MAVLink 2 signing: sign/verify round trip, replay, and no damaged frame accepted or locking out

@properties(handled_messages(), st.integers(0, 255), st.integers(0, sg.MAX_TIMESTAMP - 10),
            st.integers(0, 255), st.integers(0, 7))
def test_signed_frames_verify_once_and_no_damaged_copy_is_accepted_or_locks_out(
        msg: Any, link_id: int, now_ts: int, at: int, bit: int) -> None:
    key = bytes(range(32))
    tx = sg.SigningState(sg.SigningParams(key, link_id=link_id))
    rx = sg.SigningState(sg.SigningParams(key))
    raw = Codec(1, 1).encode(msg)
    first, second = tx.sign(raw, now_ts), tx.sign(raw, now_ts)
    damaged = bytearray(first)
    damaged[at % len(damaged)] ^= 1 << bit
    c = Codec()
    for ev in c.receive_frames(bytes(damaged)) + c.reset():
        if isinstance(ev, Frame):  # the CRC does not cover the trailer: this path is reached
            assert rx.check(ev, now_ts) is not sg.Verdict.ACCEPTED
    for frame, want in ((first, sg.Verdict.ACCEPTED), (first, sg.Verdict.REPLAY),
                        (second, sg.Verdict.ACCEPTED)):
        (ev,) = c.receive_frames(frame) + c.reset()
        assert isinstance(ev, Frame) and rx.check(ev, now_ts) is want
