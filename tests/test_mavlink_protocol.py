"""protocols.mavlink: codec, mode tables, setpoint masks, tlog; against oracles.

Oracles: pymavlink's own ``MAVLink.send`` for the encoded bytes and sequence numbers; the
reference tables (shared/reference/mavlink-facts.md §2.1, §3.1, §1.1, §3.3) for mode values
and masks; shared/traces/real/SOURCES.md for the message counts of the three real logs
(read there with ``mavutil.mavlink_connection``, ardupilotmega dialect).
"""

from __future__ import annotations

import io
import itertools
import math
import struct
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega
from pymavlink.dialects.v20 import common as mav

from protocols.errors import LocalProtocolError, RemoteProtocolError
from protocols.mavlink import modes, setpoints
from protocols.mavlink.codec import BadFrame, BadReason, Codec, Frame
from protocols.mavlink.setpoints import MavFrame, TypeMask, UsedFields
from protocols.mavlink.tlog import TlogReader, TlogWriter, encode_record, mavproxy_link

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "traces" / "real"
NAN = math.nan


def heartbeat(custom_mode: int = 393216, base_mode: int = 145, autopilot: int = 12) -> object:
    return mav.MAVLink_heartbeat_message(2, autopilot, base_mode, custom_mode, 4, 3)


def sample_messages() -> list[object]:
    """Fresh message objects (pack() mutates them), float32-exact values."""
    return [
        heartbeat(),
        mav.MAVLink_set_position_target_local_ned_message(
            1234, 1, 1, 1, 2552, 1.5, -2.25, -10.0, 0, 0, 0, 0, 0, 0, 0.5, 0
        ),
        mav.MAVLink_command_long_message(1, 1, 176, 0, 129, 6, 0, NAN, NAN, NAN, NAN),
        mav.MAVLink_statustext_message(6, b"tether taut", 0, 0),
        mav.MAVLink_local_position_ned_message(99, 0.25, -0.5, -3.0, 0.125, 0, -1.0),
    ]


def stream(n_repeat: int = 2) -> bytes:
    codec = Codec(1, 1)
    return b"".join(codec.encode(m) for _ in range(n_repeat) for m in sample_messages())


def summary(events: list[Frame | BadFrame]) -> list[tuple[str, bytes]]:
    return [
        ("msg:" + e.msg.get_type() if isinstance(e, Frame) else "bad:" + e.reason.value, e.raw)
        for e in events
    ]


# --- codec ----------------------------------------------------------------------------


def test_encode_matches_pymavlink_send_bytes_and_seq():
    """Our encode() = pymavlink's send() byte for byte, seq included, over a wrap."""
    ours = Codec(7, 191)
    sink = io.BytesIO()
    ref = mav.MAVLink(sink, 7, 191)
    out = bytearray()
    for _ in range(60):  # 300 frames: seq wraps 255 -> 0
        for m in sample_messages():
            out += ours.encode(m)
        for m in sample_messages():
            ref.send(m)
    assert bytes(out) == sink.getvalue()
    seqs = [msg.get_seq() for msg in Codec().receive_bytes(bytes(out))]
    assert seqs == [i % 256 for i in range(300)]
    assert ours.seq == 300 % 256 and ours.stats.sent == 300


@given(st.lists(st.integers(0, 4), min_size=1, max_size=40), st.integers(0, 255))
def test_packed_ahead_then_sequenced_is_encode_byte_for_byte(order, start_seq):
    """encode_unsequenced() now, sequence() later (other frames encoded between, the seq
    wrapping) = encode() at the time it is sequenced, for every message and seq; the
    sequence is left alone by the first and advanced by the second, as by encode()."""
    ahead, ref = Codec(1, 1), Codec(1, 1)
    ahead._mav.seq = ref._mav.seq = start_seq
    packed = [ahead.encode_unsequenced(sample_messages()[i]) for i in order]
    assert ahead.seq == start_seq
    for k, (i, raw) in enumerate(zip(order, packed, strict=True)):
        if k % 3 == 2:   # a frame encoded the usual way in between
            assert ahead.encode(sample_messages()[4]) == ref.encode(sample_messages()[4])
        assert ahead.sequence(raw) == ref.encode(sample_messages()[i])
    assert ahead.seq == ref.seq and ahead.stats.sent == ref.stats.sent


def test_sequence_refuses_what_encode_unsequenced_does_not_give():
    c = Codec(1, 1)
    raw = c.encode_unsequenced(sample_messages()[0])
    for bad in (raw[:5], b"\xfe" + raw[1:], raw[:2] + bytes((raw[2] | 1,)) + raw[3:],
                raw[:7] + b"\xff\xff\xff" + raw[10:]):
        with pytest.raises(LocalProtocolError):
            c.sequence(bad)
    assert c.seq == 0
    with pytest.raises(LocalProtocolError):
        c.encode_unsequenced(mav.MAVLink_heartbeat_message(300, 12, 0, 0, 0, 3))
    assert c.seq == 0


def _full_payload(msg) -> bytes:
    """The payload a message's own ``pack`` gives before MAVLink 2 trims its trailing zeros
    (the trimmed one, padded back to the struct's size)."""
    msg.pack(mav.MAVLink(None, 0, 0))
    return bytes(msg._payload) + bytes(type(msg).unpacker.size - len(msg._payload))


_F32 = st.floats(width=32, allow_nan=True, allow_infinity=True)


@given(st.lists(st.integers(0, 4), min_size=1, max_size=20), st.integers(0, 255),
       _F32, _F32, _F32, st.integers(0, 2**64 - 1), st.binary(max_size=10))
def test_encode_payload_is_encode_byte_for_byte(order, start_seq, x, y, z, t_us, name):
    """encode_payload(class, packed payload) = encode(message) for every sample message and
    a DEBUG_VECT of any values (the ground truth the SITL records off the wire), the
    sequence advanced alike."""
    fast, ref = Codec(1, 1), Codec(1, 1)
    fast._mav.seq = ref._mav.seq = start_seq
    for i in order:
        msg = sample_messages()[i]
        assert fast.encode_payload(type(msg), _full_payload(msg)) == \
            ref.encode(sample_messages()[i])
    dv = mav.MAVLink_debug_vect_message
    assert fast.encode_payload(dv, dv.unpacker.pack(t_us, x, y, z, name)) == \
        ref.encode(mav.MAVLink_debug_vect_message(name, t_us, x, y, z))
    assert fast.seq == ref.seq and fast.stats.sent == ref.stats.sent


def test_encode_payload_refuses_a_wrong_class_or_size():
    c = Codec(1, 1)
    dv = mav.MAVLink_debug_vect_message
    good = dv.unpacker.pack(1, 0.0, 0.0, 0.0, b"X")
    for cls, payload in ((dv, good[:-1]), (dv, good + b"\x00"), (object, good),
                         (ardupilotmega.MAVLink_ahrs_message, good)):
        with pytest.raises(LocalProtocolError):
            c.encode_payload(cls, payload)
    assert c.seq == 0 and c.stats.sent == 0


def _plain_message_ids(dialect):
    """The message ids the classifier builds itself (no arrays, no strings)."""
    c = Codec(dialect=dialect)._classifier
    return [i for i, t in sorted(dialect.mavlink_map.items())
            if c._plain_layout(i, t) is not None]


@pytest.mark.parametrize("dialect", [mav, ardupilotmega], ids=["common", "ardupilotmega"])
def test_plain_decode_builds_what_pymavlink_decode_builds(dialect):
    """Every message of the dialect without arrays or strings (the classifier's own decode,
    ``_decode_plain``), with distinct field values and with trailing zeros trimmed: the same
    fields, header, buffers, CRC and flags as pymavlink's ``MAVLink.decode``."""
    ids = _plain_message_ids(dialect)
    assert {30, 32, 33, 84, 105} <= set(ids) and 83 not in ids and 253 not in ids
    for msgid in ids:
        cls = dialect.mavlink_map[msgid]
        for variant in range(2):
            values = []
            for k, ftype in enumerate(cls.fieldtypes):
                if variant:   # all zero: a MAVLink 2 payload of one byte
                    values.append(0)
                elif ftype in ("float", "double"):
                    values.append(1.25 + k)
                else:
                    values.append(k + 1)
            raw = Codec(3, 4, dialect=dialect).encode(cls(*values))
            ours = Codec(dialect=dialect).decode_frame(raw)
            ref = dialect.MAVLink(None, 0, 0).decode(bytearray(raw))
            assert isinstance(ours, Frame), (cls.msgname, ours)
            m = ours.msg
            assert type(m) is type(ref) and m.to_dict() == ref.to_dict(), cls.msgname
            assert m._header.__dict__ == ref._header.__dict__
            assert (m._msgbuf, m._payload, m._crc, m._signed) == \
                (ref._msgbuf, ref._payload, ref._crc, ref._signed)
            assert (m.get_seq(), m.get_srcSystem(), m.get_srcComponent()) == (0, 3, 4)


def test_round_trip_exact_fields():
    raw = stream(1)
    frames = [e for e in Codec().receive_frames(raw) if isinstance(e, Frame)]
    assert [f.msg.get_type() for f in frames] == [
        "HEARTBEAT",
        "SET_POSITION_TARGET_LOCAL_NED",
        "COMMAND_LONG",
        "STATUSTEXT",
        "LOCAL_POSITION_NED",
    ]
    hb, sp, cmd, text, lpos = (f.msg for f in frames)
    assert (hb.type, hb.autopilot, hb.base_mode, hb.custom_mode, hb.system_status) == (
        2,
        12,
        145,
        393216,
        4,
    )
    assert (sp.time_boot_ms, sp.coordinate_frame, sp.type_mask) == (1234, 1, 2552)
    assert (sp.x, sp.y, sp.z, sp.yaw) == (1.5, -2.25, -10.0, 0.5)
    assert (cmd.command, cmd.param1, cmd.param2, cmd.param3) == (176, 129.0, 6.0, 0.0)
    assert all(math.isnan(p) for p in (cmd.param4, cmd.param5, cmd.param6, cmd.param7))
    assert text.text == "tether taut" and text.severity == 6
    assert (lpos.x, lpos.y, lpos.z, lpos.vx, lpos.vz) == (0.25, -0.5, -3.0, 0.125, -1.0)
    assert all((f.header.sysid, f.header.compid, f.header.version) == (1, 1, 2) for f in frames)
    assert b"".join(f.raw for f in frames) == raw


def test_split_at_every_byte_boundary_parses_identically():
    junk = b"\x00\x13\xfd\x01\xfe\x02"  # start markers inside junk too
    data = junk + stream(2) + junk + stream(1)[:-4]  # ends in a truncated frame
    whole = Codec()
    expected = summary(whole.receive_frames(data) + whole.reset())
    assert sum(1 for k, _ in expected if k.startswith("msg:")) == 14
    for k in range(len(data) + 1):
        c = Codec()
        got = c.receive_frames(data[:k]) + c.receive_frames(data[k:]) + c.reset()
        assert summary(got) == expected, f"split at {k}"
        assert c.stats == whole.stats
    c = Codec()
    got = [e for i in range(len(data)) for e in c.receive_frames(data[i : i + 1])] + c.reset()
    assert summary(got) == expected


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.lists(st.integers(0, 600), max_size=5))
def test_random_bytes_never_raise_and_every_byte_is_accounted(data, cuts):
    c = Codec()
    events: list[Frame | BadFrame] = []
    bounds = [0, *sorted(x for x in cuts if x <= len(data)), len(data)]
    for a, b in itertools.pairwise(bounds):
        events += c.receive_frames(data[a:b])
    events += c.reset()
    assert b"".join(e.raw for e in events) == data
    whole = Codec()
    assert summary(whole.receive_frames(data) + whole.reset()) == summary(events)


NO_MARKERS = st.binary(max_size=40).map(lambda b: bytes(x for x in b if x not in (0xFD, 0xFE)))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(NO_MARKERS, st.integers(0, 4)), min_size=1, max_size=8))
def test_every_frame_between_junk_is_recovered(pieces):
    enc = Codec(1, 1)
    data, expected = bytearray(), []
    for junk, which in pieces:
        frame = enc.encode(sample_messages()[which])
        data += junk + frame
        expected.append(frame)
    c = Codec()
    frames = [e.raw for e in c.receive_frames(bytes(data)) + c.reset() if isinstance(e, Frame)]
    assert frames == expected
    assert c.stats.bad_bytes == sum(len(j) for j, _ in pieces)


def test_crc_error_and_truncation_count_once_and_next_frame_survives():
    enc = Codec(1, 1)
    f1, f2, f3 = (enc.encode(heartbeat()) for _ in range(3))
    corrupt = bytearray(f2)
    corrupt[12] ^= 0x40  # payload bit flip
    c = Codec()
    events = c.receive_frames(f1 + f2[:-3] + bytes(corrupt) + f3)
    assert summary(events) == [
        ("msg:HEARTBEAT", f1),
        ("bad:bad_crc", f2[:-3] + bytes(corrupt)),
        ("msg:HEARTBEAT", f3),
    ]
    assert c.stats.bad == Counter({BadReason.BAD_CRC: 1}) and c.stats.messages == 2


def test_reset_counts_a_truncated_datagram():
    frame = Codec(1, 1).encode(heartbeat())
    c = Codec()
    assert c.receive_bytes(frame[:-1]) == []
    bad = c.reset()
    assert [(b.reason, b.raw) for b in bad] == [(BadReason.TRUNCATED, frame[:-1])]
    assert [m.get_type() for m in c.receive_bytes(frame)] == ["HEARTBEAT"]


def test_unknown_message_id_is_counted_with_its_header_and_dropped():
    apm = Codec(1, 1, dialect=ardupilotmega)
    ahrs = apm.encode(ardupilotmega.MAVLink_ahrs_message(0.5, 0, 0, 0, 0, 0, 0))
    hb = apm.encode(heartbeat(0, 81, 3))
    c = Codec()
    events = c.receive_frames(ahrs + hb) + c.reset()
    assert isinstance(events[0], BadFrame) and events[0].reason is BadReason.UNKNOWN_MSG_ID
    assert events[0].header is not None
    assert (events[0].header.msgid, events[0].header.sysid, events[0].header.seq) == (163, 1, 0)
    assert [m.get_type() for m in (e.msg for e in events if isinstance(e, Frame))] == ["HEARTBEAT"]
    assert c.stats.unknown_ids == Counter({163: 1}) and c.stats.bad_frames == 0
    # Alone in a datagram it is confirmed by the datagram's end.
    c2 = Codec()
    assert c2.receive_frames(ahrs) == []
    assert [b.reason for b in c2.reset()] == [BadReason.UNKNOWN_MSG_ID]


def test_signed_frame_is_accepted_unchecked_and_bad_incompat_flag_is_not():
    signer = mav.MAVLink(None, 1, 1)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    signer.signing.timestamp = 1
    signed = bytes(heartbeat().pack(signer))
    c = Codec()
    (frame,) = c.receive_frames(signed)
    assert isinstance(frame, Frame) and frame.header.signed and len(frame.raw) == 21 + 13
    weird = bytearray(Codec(1, 1).encode(heartbeat()))
    weird[2] = 0x02  # an incompat flag nobody defines
    (bad,) = c.receive_frames(bytes(weird)) + c.reset()
    assert isinstance(bad, BadFrame) and bad.reason is BadReason.BAD_HEADER


def test_mavlink1_frames_decode():
    v1 = bytes(heartbeat(65536, 81).pack(mav.MAVLink(None, 1, 241), force_mavlink1=True))
    (frame,) = Codec().receive_frames(v1)
    assert isinstance(frame, Frame) and frame.header.version == 1 and frame.header.compid == 241
    assert frame.msg.custom_mode == 65536


def test_encode_rejects_values_that_do_not_fit():
    with pytest.raises(LocalProtocolError):
        Codec(1, 1).encode(mav.MAVLink_heartbeat_message(300, 12, 0, 0, 0, 3))
    with pytest.raises(LocalProtocolError):
        Codec(256, 1)


# --- modes ----------------------------------------------------------------------------

PX4_REFERENCE = {  # reference §2.1 table: name -> custom_mode
    "MANUAL": 65536,
    "ALTCTL": 131072,
    "POSCTL": 196608,
    "AUTO.READY": 17039360,
    "AUTO.TAKEOFF": 33816576,
    "AUTO.LOITER": 50593792,
    "AUTO.MISSION": 67371008,
    "AUTO.RTL": 84148224,
    "AUTO.LAND": 100925440,
    "ACRO": 327680,
    "OFFBOARD": 393216,
    "STABILIZED": 458752,
}


def test_px4_custom_mode_values_from_the_reference():
    assert modes.encode_custom_mode("px4", "OFFBOARD") == 393216 == 0x00060000
    for name, value in PX4_REFERENCE.items():
        assert modes.encode_custom_mode("px4", name) == value, name
        assert modes.decode_custom_mode("px4", value) == name
    assert modes.px4_split_custom_mode(0x06040000) == (4, 6)
    # Reserved low bits and non-AUTO sub-modes (POSCTL_SLOW) do not change the name.
    assert modes.decode_custom_mode("px4", 196608 | (1 << 24) | 0x1234) == "POSCTL"
    assert modes.decode_custom_mode("px4", modes.px4_custom_mode(4, 7)) is None  # reserved
    for name in modes.PX4_MODES:
        assert modes.decode_custom_mode("px4", modes.encode_custom_mode("px4", name)) == name


def test_arducopter_mode_numbers():
    expected = {
        "STABILIZE": 0,
        "ACRO": 1,
        "ALT_HOLD": 2,
        "AUTO": 3,
        "GUIDED": 4,
        "LOITER": 5,
        "RTL": 6,
        "CIRCLE": 7,
        "LAND": 9,
        "POSHOLD": 16,
        "BRAKE": 17,
        "SMART_RTL": 21,
    }
    for name, number in expected.items():
        assert modes.encode_custom_mode("ardupilot", name) == number
        assert modes.decode_custom_mode("ardupilot", number) == name
    assert modes.decode_custom_mode("ardupilot", 8) is None
    with pytest.raises(LocalProtocolError):
        modes.encode_custom_mode("ardupilot", "OFFBOARD")


def test_base_mode_flags():
    offboard = modes.encode_custom_mode("px4", "OFFBOARD")
    assert modes.px4_base_mode(offboard, armed=True) == 1 | 16 | 128
    loiter = modes.encode_custom_mode("px4", "AUTO.LOITER")
    assert modes.px4_base_mode(loiter, armed=True) == 1 | 4 | 8 | 16 | 128
    assert modes.px4_base_mode(65536, armed=False) == 81  # 2014 PX4 log, MANUAL disarmed
    assert modes.px4_base_mode(offboard, armed=False, attitude_control=False, hil=True) == 33
    assert modes.ardupilot_base_mode(0, armed=False) == 81  # SITL log values
    assert modes.ardupilot_base_mode(4, armed=False) == 89
    assert modes.ardupilot_base_mode(4, armed=True) == 217
    assert modes.is_armed(217) and not modes.is_armed(89)
    assert modes.custom_mode_enabled(81) and not modes.custom_mode_enabled(192)


def test_detect_autopilot():
    assert modes.detect_autopilot(heartbeat(autopilot=12)) == "px4"
    assert modes.detect_autopilot(heartbeat(autopilot=3)) == "ardupilot"
    gcs = mav.MAVLink_heartbeat_message(6, 8, 192, 0, 4, 3)
    assert modes.detect_autopilot(gcs) is None
    gimbal = mav.MAVLink_heartbeat_message(26, 3, 0, 0, 4, 3)
    assert modes.detect_autopilot(gimbal) is None
    assert modes.detect_autopilot(mav.MAVLink_system_time_message(0, 0)) is None


def test_do_set_mode_mapping():
    px4 = modes.do_set_mode_params("px4", "OFFBOARD", armed=True)
    assert px4[:3] == (129.0, 6.0, 0.0) and all(math.isnan(p) for p in px4[3:])  # MAVSDK
    assert modes.custom_mode_from_do_set_mode("px4", px4) == 393216
    land = modes.do_set_mode_params("px4", "AUTO.LAND")
    assert land[:3] == (1.0, 4.0, 6.0)
    assert modes.custom_mode_from_do_set_mode("px4", land) == 100925440
    # pymavlink's set_mode_px4 sends param1 = 29 for OFFBOARD; param3 NaN counts as 0.
    assert modes.custom_mode_from_do_set_mode("px4", (29, 6, NAN, 0, 0, 0, 0)) == 393216
    ap = modes.do_set_mode_params("ardupilot", "GUIDED")
    assert ap == (1.0, 4.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert modes.custom_mode_from_do_set_mode("ardupilot", ap) == 4
    for bad in [
        (0, 4, 0, 0, 0, 0, 0),
        (1, NAN, 0, 0, 0, 0, 0),
        (1, 4.5, 0, 0, 0, 0, 0),
        (1, 4),
        (NAN, 4, 0, 0, 0, 0, 0),
    ]:
        with pytest.raises(RemoteProtocolError):
            modes.custom_mode_from_do_set_mode("ardupilot", bad)


# --- setpoints ------------------------------------------------------------------------


def test_type_masks_from_the_reference():
    tm = setpoints.type_mask
    assert tm(position=True, yaw=True) == 2552  # MAVSDK set_position_ned
    assert tm(velocity=True, yaw=True) == 2503  # MAVSDK set_velocity_ned
    assert tm(position=True, velocity=True, yaw=True) == 2496
    assert tm(acceleration=True) == 3135
    assert tm(velocity=True, yaw_rate=True) == 1479  # set_velocity_body
    assert tm(position=True) == 3576  # ArduPilot documented masks
    assert tm(velocity=True) == 3527
    assert tm(position=True, velocity=True) == 3520
    assert tm(position=True, velocity=True, acceleration=True) == 3072
    assert tm(yaw=True) == 2559 and tm(yaw_rate=True) == 1535


def test_type_mask_decode_build_round_trip_for_every_mask():
    for mask in range(4096):
        assert UsedFields.from_type_mask(mask).to_type_mask() == mask
    used = UsedFields.from_type_mask(2552)
    assert used.position == (True, True, True) and used.yaw and not used.yaw_rate
    assert not used.uses_velocity and not used.uses_acceleration


def test_per_axis_versus_per_group_acceptance():
    xy_only = 2552 | TypeMask.Z_IGNORE
    px4 = setpoints.px4_accepted_fields(xy_only, MavFrame.LOCAL_NED)
    assert px4.position == (True, True, False)
    with pytest.raises(RemoteProtocolError):  # ArduPilot drops the whole group: nothing left
        setpoints.ardupilot_accepted_fields(xy_only, MavFrame.LOCAL_NED)
    # pos + partly masked velocity: PX4 keeps vx, ArduPilot treats it as position only.
    mixed = setpoints.type_mask(position=True, velocity=True) | TypeMask.VY_IGNORE
    assert setpoints.px4_accepted_fields(mixed, 1).velocity == (True, False, True)
    ap = setpoints.ardupilot_accepted_fields(mixed, 1)
    assert ap.position == (True, True, True) and not ap.uses_velocity


def test_acceptance_rules_frames_force_and_combinations():
    pos = setpoints.type_mask(position=True)
    assert setpoints.ardupilot_accepted_fields(pos, MavFrame.LOCAL_OFFSET_NED).uses_position
    with pytest.raises(RemoteProtocolError):
        setpoints.px4_accepted_fields(pos, MavFrame.LOCAL_OFFSET_NED)
    body = setpoints.type_mask(position=True, velocity=True)
    assert not setpoints.px4_accepted_fields(body, MavFrame.BODY_NED).uses_position
    with pytest.raises(RemoteProtocolError):  # position only in BODY_NED: nothing for PX4
        setpoints.px4_accepted_fields(pos, MavFrame.BODY_NED)
    force = setpoints.type_mask(acceleration=True) | TypeMask.FORCE_SET
    for who in ("px4", "ardupilot"):
        with pytest.raises(RemoteProtocolError):
            setpoints.accepted_fields(who, force, 1)
        with pytest.raises(RemoteProtocolError):
            setpoints.accepted_fields(who, setpoints.type_mask(yaw=True), 1)
    pos_acc = setpoints.type_mask(position=True, acceleration=True)
    assert setpoints.px4_accepted_fields(pos_acc, 1).uses_acceleration
    with pytest.raises(RemoteProtocolError):
        setpoints.ardupilot_accepted_fields(pos_acc, 1)
    with pytest.raises(RemoteProtocolError):
        setpoints.accepted_fields("ardupilot", 0, MavFrame.GLOBAL_INT)


def test_encoder_rejects_non_finite_and_refused_targets():
    for bad in [
        dict(pos_ned_m=(0, NAN, 0)),
        dict(pos_ned_m=(0, 0, 0), yaw_rad=math.inf),
        dict(pos_ned_m=None),
        dict(pos_ned_m=(0, 0)),
        dict(pos_ned_m=(0, 0, 0), vel_ned_m_s=(1, -math.inf, 0)),
    ]:
        with pytest.raises(LocalProtocolError):
            setpoints.position_target_local_ned(0, **bad)
    with pytest.raises(LocalProtocolError):
        setpoints.position_target_local_ned(2**32, (0, 0, 0))
    with pytest.raises(LocalProtocolError):
        setpoints.position_target_local_ned(
            0, (0, 0, 0), acc_ned_m_s2=(0, 0, 1), autopilot="ardupilot"
        )


FLOAT32 = st.floats(-1e3, 1e3, width=32, allow_nan=False)
VEC = st.tuples(FLOAT32, FLOAT32, FLOAT32)


@settings(max_examples=200, deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    VEC,
    st.one_of(st.none(), VEC),
    st.one_of(st.none(), FLOAT32),
    st.sampled_from(["px4", "ardupilot"]),
)
def test_setpoint_encode_wire_decode_round_trip(t_ms, pos, vel, yaw, who):
    msg = setpoints.position_target_local_ned(t_ms, pos, vel, yaw, target_component=1)
    (decoded,) = Codec().receive_bytes(Codec(255, 190).encode(msg))
    target = setpoints.decode_position_target_local_ned(decoded, who)
    assert target.time_boot_ms == t_ms and target.pos_ned_m == pos
    assert target.vel_ned_m_s == (vel if vel is not None else (None, None, None))
    assert target.yaw_rad == yaw and target.yaw_rate_rad_s is None
    assert target.acc_ned_m_s2 == (None, None, None)


def test_decoder_rejects_non_finite_used_fields_only():
    ok = mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 3576, 1, 2, 3, NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN
    )
    assert setpoints.decode_position_target_local_ned(ok, "px4").pos_ned_m == (1, 2, 3)
    bad = mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 2552, 1, 2, 3, 0, 0, 0, 0, 0, 0, NAN, 0
    )
    with pytest.raises(RemoteProtocolError) as err:
        setpoints.decode_position_target_local_ned(bad, "ardupilot")
    assert err.value.key == "SET_POSITION_TARGET_LOCAL_NED" and "yaw" in err.value.reason
    fast = mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 3527, 0, 0, 0, 1500, 0, 0, 0, 0, 0, 0, 0
    )
    with pytest.raises(RemoteProtocolError):
        setpoints.decode_position_target_local_ned(fast, "ardupilot")
    assert setpoints.decode_position_target_local_ned(fast, "px4").vel_ned_m_s[0] == 1500


# --- tlog -----------------------------------------------------------------------------


def test_tlog_write_read_round_trip_with_link_bits():
    enc = Codec(1, 1)
    frames = [enc.encode(m) for m in sample_messages()]
    sink = io.BytesIO()
    w = TlogWriter(sink, link=3)
    for i, f in enumerate(frames):
        w.write(1_655_273_325_940_579 + 1000 * i, f)
    data = sink.getvalue()
    assert data[:8] == struct.pack(">Q", 1_655_273_325_940_579 | 3)
    r = TlogReader()
    entries = r.read_all(data)
    assert [e.item.raw for e in entries] == frames
    assert [mavproxy_link(e.timestamp_us or 0) for e in entries] == [3] * 5
    assert [(e.timestamp_us or 0) >> 2 for e in entries] == [
        (1_655_273_325_940_579 + 1000 * i) >> 2 for i in range(5)
    ]
    assert entries[0].source == (1, 1) and r.stats.messages == 5 and r.stats.bad_frames == 0
    with pytest.raises(LocalProtocolError):
        encode_record(0, frames[0][:-1])
    with pytest.raises(LocalProtocolError):
        encode_record(-1, frames[0])


@pytest.mark.parametrize("link", [None, 0, 3])
def test_tlog_write_frame_writes_the_bytes_write_does(link):
    """``write_frame`` (framed by the codec, not parsed again) = ``write``, byte for byte,
    link bits included; the timestamp is still checked."""
    enc = Codec(1, 1)
    frames = [enc.encode(m) for m in sample_messages()]
    a, b = io.BytesIO(), io.BytesIO()
    wa, wb = TlogWriter(a, link=link), TlogWriter(b, link=link)
    for i, f in enumerate(frames):
        wa.write(1_655_273_325_940_579 + 1001 * i, f)
        wb.write_frame(1_655_273_325_940_579 + 1001 * i, f)
    assert a.getvalue() == b.getvalue() and wa.records == wb.records == len(frames)
    with pytest.raises(LocalProtocolError):
        wb.write_frame(-1, frames[0])
    with pytest.raises(LocalProtocolError):
        wb.write_frame(1 << 64, frames[0])


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=300), st.integers(0, 255))
def test_frame_crc_fastcrc_equals_pymavlinks_x25(data, extra):
    """The classifier's CRC by fastcrc's function directly equals pymavlink's x25crc object
    (its fallback without fastcrc)."""
    from protocols.mavlink.codec import _crc_with, _crc_with_x25

    c = mav.x25crc(data)
    c.accumulate(bytes([extra]))
    assert _crc_with_x25(mav)(data, extra) == c.crc
    if mav.mcrf4xx is not None:
        assert _crc_with(mav.mcrf4xx)(data, extra) == c.crc


def test_tlog_reader_resyncs_after_garbage_and_counts_a_truncated_tail():
    enc = Codec(1, 1)
    recs = [encode_record(10_000 + i, enc.encode(heartbeat())) for i in range(4)]
    data = recs[0] + b"\x00garbage\xfd\x05" + recs[1] + recs[2] + recs[3][:-5]
    r = TlogReader()
    entries = r.read_all(data)
    kinds = [
        ("msg" if isinstance(e.item, Frame) else e.item.reason.value, e.timestamp_us)
        for e in entries
    ]
    assert kinds == [
        ("msg", 10_000),
        ("junk", int.from_bytes(b"\x00garbage", "big")),
        ("msg", 10_001),
        ("msg", 10_002),
        ("truncated", 10_003),
    ]
    assert r.stats.bad == Counter({BadReason.JUNK: 1, BadReason.TRUNCATED: 1})
    # Fed one byte at a time: the same entries.
    r2 = TlogReader()
    one = [e for i in range(len(data)) for e in r2.feed(data[i : i + 1])] + r2.finish()
    assert [(e.timestamp_us, e.item.raw) for e in one] == [
        (e.timestamp_us, e.item.raw) for e in entries
    ]


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=800))
def test_tlog_reader_never_raises_on_garbage(data):
    r = TlogReader()
    entries = r.read_all(data)
    assert sum(
        len(e.item.raw)
        + (8 if isinstance(e.item, Frame) or (e.item.reason is BadReason.UNKNOWN_MSG_ID) else 0)
        for e in entries
    ) == len(data)


# --- the three real logs (shared/traces/real, see SOURCES.md) -------------------------

REAL_LOGS = {  # file -> (autopilot, messages per SOURCES.md, HEARTBEATs, bad regions)
    "ardupilot_copter_sitl_guided_arm.tlog": ("ardupilot", 21472, 546, 0),
    "ardupilot_copter_flight_auto_mission.tlog": ("ardupilot", 11743, 474, 1),
    "px4_2014_mavproxy_manual.tlog": ("px4", 129, 83, 0),
}


def _read(name: str, dialect: object = None) -> tuple[list, TlogReader]:
    path = REAL / name
    if not path.is_file():
        pytest.skip(f"real tlog {path} not present (shared/traces/real is outside the repo)")
    reader = TlogReader(dialect=dialect)
    return reader.read_all(path.read_bytes()), reader


@pytest.mark.parametrize("name", sorted(REAL_LOGS))
def test_real_tlog_reads_cleanly_and_names_its_autopilot(name, record_property):
    autopilot, n_messages, n_heartbeats, n_bad = REAL_LOGS[name]
    entries, reader = _read(name)
    stats = reader.stats
    counts = Counter(e.item.msg.get_type() for e in entries if isinstance(e.item, Frame))
    for msgid, n in stats.unknown_ids.items():
        counts[f"UNKNOWN_{msgid}"] += n
    print(
        f"\n{name}: {len(entries)} records, {stats.bad_frames} bad regions "
        f"({stats.bad_bytes} B), {stats.unknown_frames} not in common: {dict(counts.most_common())}"
    )
    record_property("message_counts", dict(counts.most_common()))
    assert stats.messages + stats.unknown_frames == n_messages  # SOURCES.md's count
    assert stats.bad_frames == n_bad and stats.bad_frames <= 0.001 * len(entries)
    assert counts["HEARTBEAT"] == n_heartbeats
    # Every id the common dialect lacks is an ardupilotmega message.
    assert set(stats.unknown_ids) <= set(ardupilotmega.mavlink_map)
    vehicle = [
        e.item.msg
        for e in entries
        if isinstance(e.item, Frame)
        and e.item.msg.get_type() == "HEARTBEAT"
        and modes.detect_autopilot(e.item.msg)
    ]
    assert vehicle and {modes.detect_autopilot(m) for m in vehicle} == {autopilot}
    for hb in vehicle:  # base_mode rules against what the autopilot really sent
        assert modes.decode_custom_mode(autopilot, hb.custom_mode) is not None
        assert hb.base_mode == modes.heartbeat_base_mode(
            autopilot, hb.custom_mode, armed=modes.is_armed(hb.base_mode)
        )
    others = {
        modes.detect_autopilot(e.item.msg)
        for e in entries
        if isinstance(e.item, Frame)
        and e.item.msg.get_type() == "HEARTBEAT"
        and e.item.msg.type == 6
    }
    assert others <= {None}  # the GCS heartbeats name no autopilot


@pytest.mark.parametrize("name", sorted(REAL_LOGS))
def test_real_tlog_with_ardupilotmega_dialect_has_nothing_unknown(name):
    _, reader = _read(name, ardupilotmega)
    assert reader.stats.unknown_frames == 0
    assert reader.stats.messages == REAL_LOGS[name][1]


def test_real_tlog_mode_and_arming_sequences():
    """(mode, armed) changes as the vehicles sent them (SOURCES.md, read in detail)."""
    seqs = {}
    for name, (autopilot, *_rest) in REAL_LOGS.items():
        entries, _ = _read(name)
        seq: list[tuple[str, bool]] = []
        for e in entries:
            m = e.item.msg if isinstance(e.item, Frame) else None
            if m is not None and m.get_type() == "HEARTBEAT" and modes.detect_autopilot(m):
                state = (
                    modes.decode_custom_mode(autopilot, m.custom_mode) or "?",
                    modes.is_armed(m.base_mode),
                )
                if not seq or seq[-1] != state:
                    seq.append(state)
        seqs[name] = seq
    # GUIDED, armed, then ArduPilot's own auto-disarm (no takeoff within DISARM_DELAY).
    assert seqs["ardupilot_copter_sitl_guided_arm.tlog"] == [
        ("STABILIZE", False),
        ("GUIDED", False),
        ("GUIDED", True),
        ("GUIDED", False),
    ]
    # The pilot cycles modes on the ground before the mission; armed in AUTO.
    assert seqs["ardupilot_copter_flight_auto_mission.tlog"] == [
        ("STABILIZE", False),
        ("ALT_HOLD", False),
        ("LOITER", False),
        ("STABILIZE", False),
        ("ALT_HOLD", False),
        ("AUTO", False),
        ("AUTO", True),
        ("AUTO", False),
    ]
    assert seqs["px4_2014_mavproxy_manual.tlog"] == [("MANUAL", False)]
