"""The fuzz targets of :mod:`tools.fuzz.fuzz_protocols` (see its docstring): one entry point,
:func:`one_input`, and the splice material (CRC-correct frames, valid CDR, arbiter messages).

Importable without atheris, so that the tests can run inputs through the same code.
"""

from __future__ import annotations

import itertools
import math
import re
import struct
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav

from companion.core.telemetry import QuadTelemetry
from companion.mavlink_link import MavlinkLink
from companion.mavlink_link import parse_url as _parse_link_url
from companion.mavlink_signing import LinkSigning
from companion.mavlink_state import TelemetryCache
from protocols import arbiter, gate, ros2, traces, zenoh_keys
from protocols.errors import LocalProtocolError, RemoteProtocolError
from protocols.mavlink import modes, setpoints
from protocols.mavlink import signing as sg
from protocols.mavlink.codec import Codec, Frame
from protocols.mavlink.commands import CommandSender
from protocols.mavlink.tlog import TlogReader
from sitl.mavlink_autopilot import MavlinkAutopilot
from sitl.rover_node import RoverCore, RoverNodeParams

TARGETS = ("mavlink", "tlog", "ros2", "arbiter", "zenoh")


class Finding(AssertionError):
    """A property the harness checks was broken (the message says which)."""


class _Reader:
    """Bytes consumed from the front; an exhausted reader yields zeros / empty bytes, so
    every input is a valid program."""

    def __init__(self, data: bytes) -> None:
        self.data, self.pos = data, 0

    def more(self) -> bool:
        return self.pos < len(self.data)

    def u8(self) -> int:
        if self.pos >= len(self.data):
            return 0
        self.pos += 1
        return self.data[self.pos - 1]

    def take(self, n: int) -> bytes:
        out = self.data[self.pos:self.pos + n]
        self.pos += len(out)
        return out


# --- MAVLink frames --------------------------------------------------------------------------

_GCS = mav.MAVLink(None, 255, 190)
_VEHICLE = mav.MAVLink(None, 1, 1)
_NAN = math.nan

# The messages the SITL autopilot and the companion act on.
HANDLED_IDS: tuple[int, ...] = tuple(sorted({
    getattr(mav, f"MAVLINK_MSG_ID_{n}") for n in (
        "HEARTBEAT", "PING", "TIMESYNC", "REQUEST_DATA_STREAM", "SET_POSITION_TARGET_LOCAL_NED",
        "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ",
        "PARAM_SET", "ATTITUDE", "LOCAL_POSITION_NED", "ATTITUDE_TARGET", "HIGHRES_IMU",
        "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT", "SYS_STATUS", "STATUSTEXT", "COMMAND_ACK",
        "POSITION_TARGET_LOCAL_NED", "SET_MESSAGE_INTERVAL")
    if hasattr(mav, f"MAVLINK_MSG_ID_{n}")}))


def template_messages() -> list[Any]:
    """Well-formed messages of every kind the handlers act on (the splice material)."""
    g, v = _GCS, _VEHICLE
    cl = g.command_long_encode
    msgs = [
        g.heartbeat_encode(6, 8, 0, 0, 4),
        v.heartbeat_encode(2, 12, 29, 6 << 16, 4),   # PX4 OFFBOARD
        v.heartbeat_encode(2, 3, 89, 4, 3),          # ArduCopter GUIDED
        g.set_position_target_local_ned_encode(10, 1, 1, 1, 2552, 1, 2, -5, 0, 0, 0, 0, 0, 0,
                                               0.5, 0),
        g.set_position_target_local_ned_encode(10, 1, 1, 1, 3527, 0, 0, 0, 1, 0, 0, 0, 0, 0,
                                               0, 0),
        g.set_position_target_local_ned_encode(10, 1, 1, 1, 0, 1, 2, -5, 1, 0, 0, 0, 0, 0,
                                               0, 0.1),
        cl(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),                      # arm
        cl(1, 1, 176, 0, 1, 6, 0, _NAN, _NAN, _NAN, _NAN),         # PX4 OFFBOARD
        cl(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0),                     # ArduCopter GUIDED
        cl(1, 1, 22, 0, 0, 0, 0, _NAN, _NAN, _NAN, 5),             # takeoff
        cl(1, 1, 21, 0, 0, 0, 0, _NAN, _NAN, _NAN, _NAN),          # land
        cl(1, 1, 511, 0, 30, 20000, 0, 0, 0, 0, 0),                # set message interval
        cl(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0),                   # request message
        g.command_int_encode(1, 1, 1, 192, 0, 0, 0, 0, 0, 0, 0, 0, 10),
        g.set_mode_encode(1, 1, 4),
        g.param_request_list_encode(1, 1),
        g.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1),
        g.param_set_encode(1, 1, b"COM_OF_LOSS_T", 2.0, 9),
        g.ping_encode(123, 7, 0, 0),
        g.timesync_encode(0, 123456789),
        g.request_data_stream_encode(1, 1, 0, 10, 1),
        v.attitude_encode(100, 0.01, -0.02, 1.0, 0.1, 0.2, 0.3),
        v.local_position_ned_encode(100, 1, 2, -6, 0.1, 0.2, -0.1),
        v.attitude_target_encode(100, 0, [1, 0, 0, 0], 0, 0, 0, 0.38),
        v.highres_imu_encode(100, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
        v.extended_sys_state_encode(0, 2),
        v.global_position_int_encode(100, 473977418, 85455940, 494000, 6000, 0, 0, 0, 0),
        v.sys_status_encode(0, 0, 0, 500, 12000, -1, -1, 0, 0, 0, 0, 0, 0),
        v.statustext_encode(6, b"Arming motors"),
        v.command_ack_encode(400, 0, 0, 0, 255, 190),
        v.position_target_local_ned_encode(10, 1, 2552, 1, 2, -5, 0, 0, 0, 0, 0, 0, 0, 0),
    ]
    return msgs


def _frame(msgid: int, payload: bytes, *, v1: bool, signed: bool, seq: int, sysid: int,
           compid: int, signature: bytes = b"") -> bytes:
    """A frame around ``payload`` with a correct CRC (CRC_EXTRA of ``msgid``)."""
    cls = mav.mavlink_map[msgid]
    if v1:
        head = struct.pack("<BBBBBB", 0xFE, len(payload), seq, sysid, compid, msgid & 0xFF)
    else:
        head = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 1 if signed else 0, 0, seq, sysid,
                           compid, msgid & 0xFFFF, msgid >> 16)
    crc = mav.x25crc(head[1:] + payload)
    crc.accumulate(bytes([cls.crc_extra]))
    tail = struct.pack("<H", crc.crc)
    if signed and not v1:
        tail += (signature + bytes(13))[:13]
    return head + payload + tail


_TEMPLATES: list[bytes] = []


def templates() -> list[bytes]:
    if not _TEMPLATES:
        c = Codec(255, 190)
        _TEMPLATES.extend(c.encode(m) for m in template_messages())
        hb = template_messages()[1]
        _TEMPLATES.append(bytes(hb.pack(mav.MAVLink(None, 1, 1), force_mavlink1=True)))
    return _TEMPLATES


KEY = bytes(range(32))
"""The signing key of the fuzzed links (crafted frames may carry a valid signature with it)."""
NOW_TS = sg.timestamp_from_unix(1.8e9)
_ENVELOPE = gate.Envelope()
_LINK_URL = _parse_link_url("udpin:127.0.0.1:14540")
_SYSIDS = (1, 255, 0)
_COMPIDS = (1, 190, 0)


def build_stream(r: _Reader, *, tlog: bool) -> tuple[bytes, list[int]]:
    """The byte stream an input describes, and where it is to be cut (see the docstring)."""
    out = bytearray()
    cuts: list[int] = []
    tmpl = templates()
    while r.more():
        op = r.u8()
        kind, arg = op >> 6, op & 0x3F
        if kind == 3:  # chunk boundary
            cuts.append(len(out))
            continue
        if tlog and kind != 0:
            out += r.take(8).ljust(8, b"\x00")
        if kind == 0:  # junk run
            out += r.take(arg)
        elif kind == 1:  # template frame
            out += tmpl[arg % len(tmpl)]
        else:  # crafted, CRC-correct frame with a fuzzed payload
            msgid = HANDLED_IDS[arg % len(HANDLED_IDS)]
            flags = r.u8()
            size = mav.mavlink_map[msgid].unpacker.size
            n = r.u8()
            n = n if flags & 0x40 else n % (size + 1)
            payload = r.take(n)
            sysid = _SYSIDS[(flags >> 2) & 3] if (flags >> 2) & 3 < 3 else r.u8()
            compid = _COMPIDS[(flags >> 4) & 3] if (flags >> 4) & 3 < 3 else r.u8()
            v1 = bool(flags & 1) and msgid < 256
            seq = r.u8()
            if flags & 0x82 == 0x82 and not v1:  # signed with the link key: a valid signature
                raw = _frame(msgid, payload, v1=False, signed=False, seq=seq, sysid=sysid,
                             compid=compid)
                trailer = r.take(7).ljust(7, b"\x00")  # link_id, 48-bit timestamp
                out += sg.sign_frame(KEY, raw, link_id=trailer[0],
                                     timestamp=int.from_bytes(trailer[1:], "little"),
                                     crc_extra=mav.mavlink_map[msgid].crc_extra)
            else:
                out += _frame(msgid, payload, v1=v1, signed=bool(flags & 2), seq=seq,
                              sysid=sysid, compid=compid,
                              signature=r.take(13) if flags & 0x80 else b"")
    return bytes(out), cuts


def _summary(events: list[Any]) -> list[tuple[str, str, bytes]]:
    return [("F", e.msg.get_type(), e.raw) if isinstance(e, Frame)
            else ("B", e.reason.value, e.raw) for e in events]


def _pieces(data: bytes, cuts: list[int]) -> Iterator[bytes]:
    bounds = [0, *sorted(c for c in cuts if c <= len(data)), len(data)]
    for a, b in itertools.pairwise(bounds):
        yield data[a:b]


def _tel(pos: tuple[float, float, float] = (0.0, 0.0, 6.0)) -> QuadTelemetry:
    return QuadTelemetry(att_rad=np.zeros((1, 3)), rates_rad_s=np.zeros((1, 3)),
                         pos_m=np.array([pos]), vel_m_s=np.zeros((1, 3)),
                         thrust_norm=np.array([0.38]))


def _encode_all(enc: Codec, msgs: list[Any], who: str) -> None:
    for m in msgs:
        try:
            enc.encode(m)
        except LocalProtocolError as exc:
            raise Finding(f"{who} produced a message it cannot send: {exc}") from exc


def _check_cache(cache: TelemetryCache) -> None:
    """What the companion's cache promises: values it keeps are finite (thrust in [0, 1])."""
    vals: list[float] = []
    if cache.attitude is not None:
        vals += [*cache.attitude.rpy_ned_frd_rad, *cache.attitude.rates_frd_rad_s]
    if cache.local_position is not None:
        vals += [*cache.local_position.pos_ned_m, *cache.local_position.vel_ned_m_s]
    if cache.imu_zacc is not None:
        vals.append(cache.imu_zacc.value)
    if not all(math.isfinite(v) for v in vals):
        raise Finding(f"telemetry cache holds a non-finite value: {vals}")
    if cache.thrust is not None and not 0.0 <= cache.thrust.value <= 1.0:
        raise Finding(f"telemetry cache holds thrust {cache.thrust.value}")


def _check_signing(state: sg.SigningState, f: Frame) -> None:
    """The verify-first signing check: never raises, accepts only a valid signature with a
    timestamp above the stream's last, and a replay of what it accepted is refused."""
    before = dict(state.streams)
    v = state.check(f, NOW_TS)
    if v is not sg.Verdict.ACCEPTED:
        if state.streams != before:
            raise Finding(f"signing: a refused frame ({v.value}) moved a stream timestamp")
        return
    link_id, ts, sig = sg.trailer(f.raw)
    if sg.signature(KEY, f.raw[:-6]) != sig:
        raise Finding("signing: accepted a frame whose signature is wrong")
    last = before.get((f.header.sysid, f.header.compid, link_id))
    if last is not None and ts <= last:
        raise Finding("signing: accepted a timestamp that does not advance its stream")
    if state.check(f, NOW_TS) is not sg.Verdict.REPLAY:
        raise Finding("signing: a replay of an accepted frame was not refused")


def feed_handlers(frames: list[Frame]) -> None:
    """Every decoded message into the handlers of the SITL autopilot and the companion."""
    aps = [MavlinkAutopilot(p, tick_dt_s=0.02, truth_rate_hz=0) for p in ("px4", "ardupilot")]
    t = 0.0
    for ap in aps:
        ap.observe(t, _tel())
    cache = TelemetryCache(target_system=1)
    sender = CommandSender(own_system=255, own_component=190)
    sender.submit(400, [1, 0, 0, 0, 0, 0, 0], 0.0)
    sender.messages_to_send(0.0)
    enc = Codec(1, 1)
    signing = sg.SigningState(sg.SigningParams(KEY))
    for k, f in enumerate(frames):
        msg, hdr = f.msg, f.header
        _check_signing(signing, f)
        t += 0.005
        for ap in aps:
            _encode_all(enc, ap.receive(msg, t, (hdr.sysid, hdr.compid)),
                        f"{ap.personality} autopilot")
        cache.receive(msg, hdr.sysid, hdr.compid, t)
        _check_cache(cache)
        sender.receive(msg, t)
        kind = msg.get_type()
        if kind in ("SET_POSITION_TARGET_LOCAL_NED", "POSITION_TARGET_LOCAL_NED"):
            gate_ok = gate.check_setpoint_msg(_ENVELOPE, msg, rover_ned_m=(0.0, 0.0)) is None
            for who in ("px4", "ardupilot"):
                try:
                    pt = setpoints.decode_position_target_local_ned(msg, who)
                except RemoteProtocolError:
                    continue
                used = [x for v in (pt.pos_ned_m, pt.vel_ned_m_s, pt.acc_ned_m_s2)
                        for x in v if x is not None]
                used += [x for x in (pt.yaw_rad, pt.yaw_rate_rad_s) if x is not None]
                if not all(math.isfinite(x) for x in used):
                    raise Finding(f"non-finite setpoint field accepted: {pt}")
                # The gate's promise: nothing either autopilot would fly escapes its check.
                if gate_ok and gate.check_target(
                        _ENVELOPE, pt.pos_ned_m, pt.vel_ned_m_s, pt.acc_ned_m_s2, pt.yaw_rad,
                        pt.yaw_rate_rad_s, rover_ned_m=(0.0, 0.0)) is not None:
                    raise Finding(f"gate passed a setpoint that {who} flies outside the "
                                  f"envelope: {pt}")
        gate.check_message_type(kind, gate.SITL_RX)
        if kind in ("COMMAND_LONG", "COMMAND_INT") and msg.command == 176:
            ps = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7] if kind == "COMMAND_LONG" else [
                msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y),
                msg.z]
            for who in ("px4", "ardupilot"):
                try:
                    cm = modes.custom_mode_from_do_set_mode(who, ps)
                except RemoteProtocolError:
                    continue
                modes.decode_custom_mode(who, cm)
        if k % 8 == 7 or k == len(frames) - 1:  # the flight-mode rules act on what came in
            t += 0.02
            for ap in aps:
                ap.observe(t, _tel())
                res, out = ap.tick(t)
                if not np.isfinite(res.setpoint).all():
                    raise Finding(f"{ap.personality} autopilot flies a non-finite setpoint "
                                  f"{res.setpoint}")
                _encode_all(enc, out, f"{ap.personality} autopilot tick")
    cache.telemetry_age(t)
    cache.thrust_age(t)
    sender.handle_deadline(t + 10.0)
    while sender.next_outcome() is not None:
        pass


def fuzz_mavlink(r: _Reader) -> None:
    data, cuts = build_stream(r, tlog=False)
    whole = Codec()
    ev_whole = whole.receive_frames(data) + whole.reset()
    if b"".join(e.raw for e in ev_whole) != data:
        raise Finding("codec: events do not account for every byte")
    dgram = Codec()
    ev_dgram = [e for p in _pieces(data, cuts) for e in dgram.receive_datagram(p)]
    per_piece = Codec()
    ev_piece = [e for p in _pieces(data, cuts) for e in per_piece.receive_frames(p)
                + per_piece.reset()]
    if _summary(ev_dgram) != _summary(ev_piece) or dgram.stats != per_piece.stats:
        raise Finding("codec: receive_datagram differs from receive_frames + reset")
    split = Codec()
    ev_split = [e for p in _pieces(data, cuts) for e in split.receive_frames(p)] + split.reset()
    if _summary(ev_split) != _summary(ev_whole):
        raise Finding(f"codec: events depend on chunking (cuts {cuts})")
    if split.stats != whole.stats:
        raise Finding("codec: stats depend on chunking")
    frames = [e for e in ev_whole if isinstance(e, Frame)]
    for f in frames:
        again = whole.decode_frame(f.raw)
        if not isinstance(again, Frame) or again.msg.get_type() != f.msg.get_type():
            raise Finding("codec: decode_frame disagrees with the stream decoder")
    feed_handlers(frames)
    feed_companion_link(data, cuts)


def feed_companion_link(data: bytes, cuts: list[int]) -> None:
    """The companion's own MAVLink adapter on its in-memory transport: each piece between
    boundaries is one datagram (decoded, reset, cached, ACKs matched), then its periodic
    output (HEARTBEAT, stream requests, command resends), which must encode."""
    signing = LinkSigning(sg.SigningParams(KEY), None, clock=lambda: 1.8e9,
                          monotonic=lambda: 0.0) if len(cuts) % 2 else None
    link = MavlinkLink(_LINK_URL, autopilot="auto", signing=signing)
    sent = link.open_memory()
    t = 100.0
    for piece in _pieces(data, cuts):
        link.receive_bytes(piece, t)
        _check_cache(link.cache)
        link.service(t)
        t += 0.02
    link.service(t + 5.0)
    if not all(isinstance(b, bytes) for b in sent):
        raise Finding("companion link sent something that is not bytes")


def fuzz_tlog(r: _Reader) -> None:
    data, cuts = build_stream(r, tlog=True)
    whole = TlogReader()
    ent = whole.read_all(data)
    n = sum(len(e.item.raw) + (8 if e.item.header is not None else 0) for e in ent)
    if n != len(data):
        raise Finding(f"tlog: entries account for {n} of {len(data)} bytes")
    split = TlogReader()
    ent2 = [e for p in _pieces(data, cuts) for e in split.feed(p)] + split.finish()
    if [(e.timestamp_us, e.item.raw) for e in ent2] != [(e.timestamp_us, e.item.raw)
                                                         for e in ent]:
        raise Finding("tlog: entries depend on chunking")
    recs = traces.mavlink_records(ent)
    obs = [traces.observe_record(x) for x in recs]
    if not traces.compare(obs, obs).identical:
        raise Finding("traces: a recording is not identical to itself")
    merged = traces.merge(recs, recs[::-1])
    if len(merged) != 2 * len(recs):
        raise Finding("traces: merge lost records")


# --- ROS 2 -----------------------------------------------------------------------------------

_ROS: list[tuple[str, Callable[..., Any], Callable[[Any], bytes], list[bytes]]] = []

_SPECIAL_F64 = (math.nan, math.inf, -math.inf, 1e308, -0.0, 5e-324, 2.0**31, -1.0)


def _ros_targets() -> list[tuple[str, Callable[..., Any], Callable[[Any], bytes], list[bytes]]]:
    if _ROS:
        return _ROS
    tw = ros2.TwistCmd.planar(0.5, -0.1)
    values: list[tuple[str, Callable[..., Any], Callable[[Any], bytes], list[Any]]] = [
        (ros2.TWIST, ros2.decode_twist, ros2.encode_twist,
         [tw, ros2.TwistCmd(linear_flu_m_s=(1, 2, 3), angular_flu_rad_s=(4, 5, 6))]),
        (ros2.TWIST_STAMPED, ros2.decode_twist_stamped, ros2.encode_twist_stamped,
         [ros2.TwistStampedCmd(stamp_ns=1_500_000_000, twist=tw),
          ros2.TwistStampedCmd(stamp_ns=7, frame_id="", twist=tw)]),
        (ros2.ODOMETRY, ros2.decode_odometry, ros2.encode_odometry,
         [ros2.OdometryMsg(stamp_ns=123, position_enu_m=(1, 2, 0), linear_flu_m_s=(0.5, 0, 0),
                           pose_covariance=tuple(float(i) for i in range(36)))]),
        (ros2.RANGE, ros2.decode_range, ros2.encode_range,
         [ros2.RangeMsg(stamp_ns=9, frame_id="sonar", field_of_view_rad=0.3, min_range_m=0.1,
                        max_range_m=4.0, range_m=math.inf),
          ros2.RangeMsg(stamp_ns=9, frame_id="ir", radiation_type=ros2.RadiationType.INFRARED,
                        field_of_view_rad=0.1, min_range_m=0.1, max_range_m=4.0, range_m=1.5,
                        variance_m2=0.01)]),
    ]
    ts = ros2.typestore()
    for typename, dec, enc, vals in values:
        raws = [enc(v) for v in vals]
        raws += [bytes(ts.serialize_cdr(ts.deserialize_cdr(x, typename), typename,
                                        little_endian=False)) for x in raws]
        _ROS.append((typename, dec, enc, raws))
    return _ROS


def _mutate(r: _Reader, base: bytes) -> bytes:
    buf = bytearray(base)
    while r.more():
        op, pos, val = r.u8(), r.u8() | (r.u8() << 8), r.u8()
        kind = op & 3
        if kind == 0 and buf:
            buf[pos % len(buf)] = val
        elif kind == 1 and len(buf) >= 8:
            at = pos % (len(buf) - 7)
            fmt = "<d" if op & 4 else ">d"
            buf[at:at + 8] = struct.pack(fmt, _SPECIAL_F64[val % len(_SPECIAL_F64)])
        elif kind == 2:
            del buf[pos % (len(buf) + 1):]
        else:
            buf += bytes([val]) * (1 + (pos & 7))
    return bytes(buf)


def fuzz_ros2(r: _Reader) -> None:
    targets = _ros_targets()
    typename, dec, enc, raws = targets[r.u8() % len(targets)]
    mode = r.u8()
    data = r.take(len(r.data)) if mode & 1 else _mutate(r, raws[(mode >> 1) % len(raws)])
    if typename in (ros2.TWIST, ros2.TWIST_STAMPED):
        feed_rover(typename, mode, data)
    try:
        value = dec(data, key="fuzz")
    except RemoteProtocolError as exc:
        if exc.key != "fuzz":
            raise Finding(f"{typename}: error without the key: {exc!r}") from exc
        return
    floats = _floats_of(value)
    if typename == ros2.RANGE:
        if any(math.isnan(x) for x in floats) or not all(
                math.isfinite(x) for x in floats if x is not value.range_m):
            raise Finding(f"Range decoded with a forbidden non-finite value: {value}")
    elif not all(math.isfinite(x) for x in floats):
        raise Finding(f"{typename} decoded with a non-finite value: {value}")
    if typename == ros2.TWIST:
        gate.check_twist(_ENVELOPE, value.linear_flu_m_s, value.angular_flu_rad_s)
    try:
        again = dec(enc(value))
    except (LocalProtocolError, RemoteProtocolError) as exc:
        raise Finding(f"{typename}: accepted from a peer but cannot be re-sent: {exc}") from exc
    if again != value:
        raise Finding(f"{typename}: decode(encode(x)) != x for x = {value}")


_ATTACHMENT = zenoh_keys.encode_rmw_attachment(
    zenoh_keys.RmwAttachment(sequence_number=1, source_timestamp_ns=2, gid=bytes(16)))


class _NoHost:
    """The rover node's host is not touched by ``ingest_cmd_vel``."""

    rover_cmd = np.zeros(2)


def feed_rover(typename: str, mode: int, data: bytes) -> None:
    """The SITL rover node's cmd_vel path (bridge or rmw_zenoh keys, with or without the
    attachment): never raises, and what it takes passes the gate."""
    style = zenoh_keys.KeyStyle.RMW_ZENOH if mode & 0x40 else zenoh_keys.KeyStyle.BRIDGE
    params = RoverNodeParams(style=style,
                             topics=zenoh_keys.RoverTopics(cmd_vel_type=typename))
    core = RoverCore(_NoHost(), params)  # type: ignore[arg-type]
    attachment = _ATTACHMENT if mode & 0x80 else None
    why = core.ingest_cmd_vel(data, attachment, 12.0)
    if why is None:
        dec = ros2.decode_twist if typename == ros2.TWIST else ros2.decode_twist_stamped
        v = dec(data)
        tw = v if isinstance(v, ros2.TwistCmd) else v.twist
        if gate.check_twist(params.envelope, tw.linear_flu_m_s, tw.angular_flu_rad_s,
                            planar=False) is not None:
            raise Finding(f"rover node took a cmd_vel the gate refuses: {tw}")


def _floats_of(value: Any) -> list[float]:
    out: list[float] = []
    for name in getattr(value, "__dataclass_fields__", {}):
        v = getattr(value, name)
        if isinstance(v, float):
            out.append(v)
        elif isinstance(v, tuple):
            out += [x for x in v if isinstance(x, float)]
        elif hasattr(v, "__dataclass_fields__"):
            out += _floats_of(v)
    return out


# --- arbiter and Zenoh -----------------------------------------------------------------------

_ARB_TEMPLATES = [arbiter.encode(m) for m in (
    arbiter.Request(arbiter.Side.ROVER, 1, 3, True),
    arbiter.Release(arbiter.Side.QUAD, 5, 2),
    arbiter.Reply(arbiter.Side.ROVER, 1, 4, arbiter.Leader.ROVER, 0.5, 12.5),
    arbiter.Reply(arbiter.Side.ROVER, 1, 4, arbiter.Leader.NOBODY, 0.5, 12.5),
    arbiter.EpochTag(4, 12.25),
)]


def fuzz_arbiter(r: _Reader) -> None:
    mode = r.u8()
    data = r.take(len(r.data)) if mode & 1 else _mutate(
        r, _ARB_TEMPLATES[(mode >> 1) % len(_ARB_TEMPLATES)])
    try:
        msg = arbiter.decode(data)
    except RemoteProtocolError:
        msg = None
    if msg is not None and arbiter.encode(msg) != data:
        raise Finding(f"arbiter: {msg} re-encodes to other bytes")
    arb = arbiter.Arbiter(0.0)
    arb.handle_deadline(1.0)
    arb.receive_bytes(data, 1.0)
    arb.bytes_to_send(1.01)
    for side in arbiter.Side:
        p = arbiter.Participant(side)
        p.next_messages(0.9)  # request seq 1 outstanding, so a Reply can be anchored
        p.receive_bytes(data, 1.0)
        p.bytes_to_send(1.0)
        if p.role(1.0) is arbiter.Role.LEAD and p.epoch == 0:
            raise Finding("participant leads without an epoch")
        if isinstance(msg, arbiter.EpochTag):
            stamp = p.local_time_of(msg.stamp_s)
            if stamp is not None:
                p.accept_command(msg.epoch, stamp, 1.05)
                p.accept_force_estimate(msg.epoch, stamp, 1.05)


_NAME_OK = re.compile(r"([A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*)?")


def fuzz_zenoh(r: _Reader) -> None:
    mode = r.u8()
    raw = r.take(len(r.data))
    if mode & 1:
        try:
            att = zenoh_keys.decode_rmw_attachment(raw if mode & 2 else memoryview(raw))
        except RemoteProtocolError:
            return
        if zenoh_keys.encode_rmw_attachment(att) != raw:
            raise Finding("rmw attachment re-encodes to other bytes")
        return
    parts = [*raw.decode("utf-8", "replace").split("\x00"), "", "", ""]
    ns, topic, typename = parts[0], parts[1], parts[2]
    for fn in (lambda: zenoh_keys.ros_name(ns), lambda: zenoh_keys.bridge_key(ns, topic),
               lambda: zenoh_keys.rmw_zenoh_key(mode >> 1, ns, topic, typename or ros2.TWIST),
               lambda: zenoh_keys.rover_keys(
                   "rmw_zenoh" if mode & 2 else "bridge",
                   zenoh_keys.RoverTopics(namespace=ns, cmd_vel=topic or "cmd_vel"))):
        try:
            fn()
        except LocalProtocolError:
            pass
    try:
        name = zenoh_keys.ros_name(ns)
    except LocalProtocolError:
        return
    if not _NAME_OK.fullmatch(name) or zenoh_keys.ros_name(name) != name:
        raise Finding(f"ros_name({ns!r}) = {name!r} is not a clean ROS name")


_FUZZERS = (fuzz_mavlink, fuzz_tlog, fuzz_ros2, fuzz_arbiter, fuzz_zenoh)


def one_input(data: bytes) -> None:
    """The libFuzzer entry point: run one input through the target its first byte picks."""
    if not data:
        return
    _FUZZERS[data[0] % len(_FUZZERS)](_Reader(data[1:]))


# --- seeds ------------------------------------------------------------------


def seed_inputs() -> list[bytes]:
    """A starting corpus: every template in a MAVLink and a tlog stream, one crafted frame of
    every handled id, each ROS 2 and arbiter template, some names."""
    n_t = len(templates())
    seeds = [bytes([0, *[0x40 | (i % 64) for i in range(n_t)]])]
    seeds.append(bytes([1, *[b for i in range(n_t) for b in (0x40 | i, *bytes(8))]]))
    ts = NOW_TS.to_bytes(6, "little")
    for k, msgid in enumerate(HANDLED_IDS):
        size = mav.mavlink_map[msgid].unpacker.size
        body = bytes([size]) + bytes(range(1, size + 1))
        seeds.append(bytes([0, 0x80 | k, 0x00]) + body + bytes([7, 0xC0]))
        # signed with the link key (a valid signature), then the same frame again: a replay
        signed = bytes([0x80 | k, 0x82]) + body + bytes([7, 0]) + ts
        seeds.append(bytes([0]) + signed + signed)
    for t in range(4):
        seeds.append(bytes([2, t, 0, 0, 0, 0]))
        seeds.append(bytes([2, t, 2, 1, 40, 0, 0]))
    for k in range(len(_ARB_TEMPLATES)):
        seeds.append(bytes([3, 2 * k]))
    seeds.append(b"\x04\x00/rover/\x00cmd_vel\x00geometry_msgs/msg/Twist")
    seeds.append(b"\x04\x01" + zenoh_keys.encode_rmw_attachment(
        zenoh_keys.RmwAttachment(sequence_number=1, source_timestamp_ns=2, gid=bytes(16))))
    return seeds
