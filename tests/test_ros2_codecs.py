"""ROS 2 CDR codecs, Zenoh keys and the rmw_zenoh attachment.

Oracles: payloads packed by hand with ``struct`` from the CDR layout rules (4-byte header,
then every primitive aligned to its size relative to the body; strings are a uint32 length
counting the NUL, the bytes, the NUL); the byte lengths and RIHS01 hashes recorded in
/work/shared/reference/tether-ros-zenoh.md §3; zenoh-ext's serializer for the attachment.
"""

from __future__ import annotations

import functools
import math
import struct
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocols import ros2, zenoh_keys
from protocols.errors import LocalProtocolError, RemoteProtocolError
from protocols.ros2 import (
    OdometryMsg,
    RadiationType,
    RangeMsg,
    TwistCmd,
    TwistStampedCmd,
)

PROPS = settings(deadline=None, max_examples=100, suppress_health_check=[HealthCheck.too_slow])
KEY = "rover/odom"
REASONS = (
    ros2.REASON_HEADER,
    ros2.REASON_LENGTH,
    ros2.REASON_MALFORMED,
    ros2.REASON_NON_FINITE,
    ros2.REASON_BAD_FIELD,
)

f64 = st.floats(allow_nan=False, allow_infinity=False)
f32 = st.floats(allow_nan=False, allow_infinity=False, width=32)
vec3s = st.tuples(f64, f64, f64)
stamps = st.integers(min_value=0, max_value=(2**31) * 10**9 - 1)
# any text a ROS string can carry: no NUL, no lone surrogates (not encodable as UTF-8; the
# encoder refuses them with LocalProtocolError, tested separately)
frame_ids = st.text(st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)),
                    max_size=24)
NON_FINITE_F64 = [
    struct.pack("<d", math.nan),
    struct.pack("<d", math.inf),
    struct.pack("<d", -math.inf),
    bytes.fromhex("010000000000f07f"),  # signalling NaN
    bytes.fromhex("ffffffffffffffff"),  # negative NaN, all payload bits set
]
NAN_F32 = [struct.pack("<f", math.nan), bytes.fromhex("0100807f"), bytes.fromhex("ffffffff")]
INF_F32 = [struct.pack("<f", math.inf), struct.pack("<f", -math.inf)]

twists = st.builds(TwistCmd, linear_flu_m_s=vec3s, angular_flu_rad_s=vec3s)
twist_stampeds = st.builds(TwistStampedCmd, stamp_ns=stamps, frame_id=frame_ids, twist=twists)
odometries = st.builds(
    OdometryMsg,
    stamp_ns=stamps,
    frame_id=frame_ids,
    child_frame_id=frame_ids,
    position_enu_m=vec3s,
    orientation_enu_flu_wxyz=st.tuples(f64, f64, f64, f64),
    linear_flu_m_s=vec3s,
    angular_flu_rad_s=vec3s,
    pose_covariance=st.lists(f64, min_size=36, max_size=36),
    twist_covariance=st.lists(f64, min_size=36, max_size=36),
)
ranges = st.builds(
    RangeMsg,
    stamp_ns=stamps,
    frame_id=frame_ids,
    radiation_type=st.sampled_from(RadiationType),
    field_of_view_rad=f32,
    min_range_m=f32,
    max_range_m=f32,
    range_m=st.one_of(f32, st.sampled_from([math.inf, -math.inf])),
    variance_m2=f32,
)

Encoder = Callable[[Any], bytes]
Decoder = Callable[..., Any]
CODECS: dict[str, tuple[Encoder, Decoder, st.SearchStrategy[Any]]] = {
    ros2.TWIST: (ros2.encode_twist, ros2.decode_twist, twists),
    ros2.TWIST_STAMPED: (ros2.encode_twist_stamped, ros2.decode_twist_stamped, twist_stampeds),
    ros2.ODOMETRY: (ros2.encode_odometry, ros2.decode_odometry, odometries),
    ros2.RANGE: (ros2.encode_range, ros2.decode_range, ranges),
}
DECODERS = [ros2.decode_twist, ros2.decode_twist_stamped, ros2.decode_odometry, ros2.decode_range]


def assert_rejected(decode: Decoder, data: bytes, kind: str | None = None) -> RemoteProtocolError:
    """The decoder raises RemoteProtocolError naming the key and a known reason, nothing else."""
    with pytest.raises(RemoteProtocolError) as info:
        decode(data, key=KEY)
    err = info.value
    assert err.key == KEY
    assert str(err).startswith(f"{KEY}: ")
    assert err.reason.split(":")[0] in REASONS
    if kind is not None:
        assert err.reason.startswith(kind), err.reason
    return err


def decodes_or_rejects(decode: Decoder, data: bytes) -> None:
    try:
        decode(data, key=KEY)
    except RemoteProtocolError as err:
        assert err.key == KEY
        assert err.reason.split(":")[0] in REASONS


# --- layout oracle ---------------------------------------------------------------------------


def _align(pos: int, n: int) -> int:
    return (pos + n - 1) // n * n


def _cdr_string(body: bytearray, s: str) -> None:
    raw = s.encode() + b"\x00"
    body += b"\x00" * (_align(len(body), 4) - len(body))
    body += struct.pack("<I", len(raw)) + raw


def _pad(body: bytearray, n: int) -> None:
    body += b"\x00" * (_align(len(body), n) - len(body))


def _stamp(stamp_ns: int) -> bytes:
    return struct.pack("<iI", *divmod(stamp_ns, 10**9))


def oracle_twist(cmd: TwistCmd) -> bytes:
    return ros2.CDR_HEADER_LE + struct.pack("<6d", *cmd.linear_flu_m_s, *cmd.angular_flu_rad_s)


def oracle_twist_stamped(cmd: TwistStampedCmd) -> bytes:
    body = bytearray(_stamp(cmd.stamp_ns))
    _cdr_string(body, cmd.frame_id)
    _pad(body, 8)
    body += struct.pack("<6d", *cmd.twist.linear_flu_m_s, *cmd.twist.angular_flu_rad_s)
    return ros2.CDR_HEADER_LE + bytes(body)


def oracle_odometry(o: OdometryMsg) -> bytes:
    body = bytearray(_stamp(o.stamp_ns))
    _cdr_string(body, o.frame_id)
    _cdr_string(body, o.child_frame_id)
    _pad(body, 8)
    w, x, y, z = o.orientation_enu_flu_wxyz
    body += struct.pack("<7d", *o.position_enu_m, x, y, z, w)  # message order is x, y, z, w
    body += struct.pack("<36d", *o.pose_covariance)
    body += struct.pack("<6d", *o.linear_flu_m_s, *o.angular_flu_rad_s)
    body += struct.pack("<36d", *o.twist_covariance)
    return ros2.CDR_HEADER_LE + bytes(body)


def oracle_range(r: RangeMsg) -> bytes:
    body = bytearray(_stamp(r.stamp_ns))
    _cdr_string(body, r.frame_id)
    body += struct.pack("<B", r.radiation_type)
    _pad(body, 4)
    body += struct.pack(
        "<5f", r.field_of_view_rad, r.min_range_m, r.max_range_m, r.range_m, r.variance_m2
    )
    return ros2.CDR_HEADER_LE + bytes(body)


ORACLES: dict[str, Callable[[Any], bytes]] = {
    ros2.TWIST: oracle_twist,
    ros2.TWIST_STAMPED: oracle_twist_stamped,
    ros2.ODOMETRY: oracle_odometry,
    ros2.RANGE: oracle_range,
}


def float_offsets(typename: str, data: bytes) -> tuple[int, list[int]]:
    """(float size, offsets of every float field) in a valid payload, from the layout."""
    n_doubles = {ros2.TWIST: 6, ros2.TWIST_STAMPED: 6, ros2.ODOMETRY: 85}
    if typename in n_doubles:
        first = len(data) - 8 * n_doubles[typename]  # all doubles are at the end
        return 8, list(range(first, len(data), 8))
    return 4, list(range(len(data) - 20, len(data), 4))  # Range: 5 float32 at the end


# --- fixtures: exact bytes -------------------------------------------------------------------

TWIST_FIXTURE = TwistCmd.planar(0.5, 0.2)
TWIST_STAMPED_FIXTURE = TwistStampedCmd(
    stamp_ns=1_700_000_000_123_456_789, frame_id="base_link", twist=TwistCmd.planar(0.5, -0.25)
)
ODOM_FIXTURE = OdometryMsg(
    stamp_ns=42_000_000_001,
    position_enu_m=(1.0, -2.0, 0.05),
    orientation_enu_flu_wxyz=(math.cos(0.3), 0.0, 0.0, math.sin(0.3)),
    linear_flu_m_s=(0.4, 0.0, 0.0),
    angular_flu_rad_s=(0.0, 0.0, 0.1),
    pose_covariance=[0.01 * (i % 7 == 0) for i in range(36)],
    twist_covariance=[0.02 * (i % 7 == 0) for i in range(36)],
)
RANGE_FIXTURE = RangeMsg(
    stamp_ns=5_500_000_000,
    frame_id="sonar_front",
    radiation_type=RadiationType.ULTRASOUND,
    field_of_view_rad=0.5,
    min_range_m=0.02,
    max_range_m=4.0,
    range_m=1.25,
    variance_m2=0.0004,
)
FIXTURES: dict[str, Any] = {
    ros2.TWIST: TWIST_FIXTURE,
    ros2.TWIST_STAMPED: TWIST_STAMPED_FIXTURE,
    ros2.ODOMETRY: ODOM_FIXTURE,
    ros2.RANGE: RANGE_FIXTURE,
}


def test_exact_lengths_and_header() -> None:
    twist = ros2.encode_twist(TWIST_FIXTURE)
    stamped = ros2.encode_twist_stamped(TWIST_STAMPED_FIXTURE)
    odom = ros2.encode_odometry(ODOM_FIXTURE)
    assert (len(twist), len(stamped), len(odom)) == (52, 76, 724)  # reference doc §3c
    # 4 header + 8 stamp + 4 length + 12 "sonar_front\0" + 1 type + 3 pad + 5 × f32
    assert len(ros2.encode_range(RANGE_FIXTURE)) == 52
    for data in (twist, stamped, odom):
        assert data[:4] == bytes([0x00, 0x01, 0x00, 0x00])


@pytest.mark.parametrize("typename", list(CODECS))
def test_fixture_bytes_match_layout_oracle(typename: str) -> None:
    encode, decode, _ = CODECS[typename]
    value = FIXTURES[typename]
    data = encode(value)
    assert data == ORACLES[typename](value)
    if typename != ros2.RANGE:  # float32 rounding: checked separately
        assert decode(data, key=KEY) == value


def test_twist_fixture_hex() -> None:
    """Recorded bytes: cmd_vel 0.5 m/s forward, 0.2 rad/s CCW."""
    assert ros2.encode_twist(TWIST_FIXTURE).hex() == (
        "00010000" + "000000000000e03f" + "00" * 8 * 4 + "9a9999999999c93f"
    )


def test_twist_stamped_stamp_split() -> None:
    data = ros2.encode_twist_stamped(TWIST_STAMPED_FIXTURE)
    assert struct.unpack_from("<iI", data, 4) == (1_700_000_000, 123_456_789)
    assert struct.unpack_from("<I", data, 12) == (10,)  # "base_link" + NUL
    assert data[16:26] == b"base_link\x00"


def test_odometry_quaternion_order_on_the_wire() -> None:
    data = ros2.encode_odometry(ODOM_FIXTURE)
    # pose.orientation is at body offset 64 (after 40 B of header and strings, 24 B position).
    assert struct.unpack_from("<4d", data, 4 + 64) == (0.0, 0.0, math.sin(0.3), math.cos(0.3))


def test_range_float32_rounding_and_rep117() -> None:
    r = ros2.decode_range(ros2.encode_range(RANGE_FIXTURE), key=KEY)
    assert r.frame_id == "sonar_front"
    assert r.min_range_m == struct.unpack("<f", struct.pack("<f", 0.02))[0]
    for rng_m in (math.inf, -math.inf):  # REP 117: nothing in range / too close
        msg = RangeMsg(**{**RANGE_FIXTURE.__dict__, "range_m": rng_m})
        assert ros2.decode_range(ros2.encode_range(msg), key=KEY).range_m == rng_m


def test_big_endian_payload_decodes() -> None:
    """A CDR_BE sample (header 00 00 00 00) is valid CDR and must decode to the same values."""
    ts = ros2.typestore()
    le = ros2.encode_odometry(ODOM_FIXTURE)
    be = bytes(
        ts.serialize_cdr(ts.deserialize_cdr(le, ros2.ODOMETRY), ros2.ODOMETRY, little_endian=False)
    )
    assert be[:4] == ros2.CDR_HEADER_BE
    assert ros2.decode_odometry(be, key=KEY) == ODOM_FIXTURE


# --- properties: round trips -----------------------------------------------------------------


@PROPS
@given(twists)
def test_twist_round_trip(cmd: TwistCmd) -> None:
    data = ros2.encode_twist(cmd)
    assert data == oracle_twist(cmd)
    assert ros2.decode_twist(data, key=KEY) == cmd


@PROPS
@given(twist_stampeds)
def test_twist_stamped_round_trip(cmd: TwistStampedCmd) -> None:
    data = ros2.encode_twist_stamped(cmd)
    assert data == oracle_twist_stamped(cmd)
    assert ros2.decode_twist_stamped(data, key=KEY) == cmd


@PROPS
@given(odometries)
def test_odometry_round_trip(odom: OdometryMsg) -> None:
    data = ros2.encode_odometry(odom)
    assert data == oracle_odometry(odom)
    assert ros2.decode_odometry(data, key=KEY) == odom


@PROPS
@given(ranges)
def test_range_round_trip(rng: RangeMsg) -> None:
    data = ros2.encode_range(rng)
    assert data == oracle_range(rng)
    assert ros2.decode_range(data, key=KEY) == rng  # f32 values survive exactly


# --- properties: rejection -------------------------------------------------------------------


@PROPS
@given(st.binary(max_size=800), st.sampled_from(DECODERS))
def test_random_bytes_never_raise_anything_else(data: bytes, decode: Decoder) -> None:
    decodes_or_rejects(decode, data)


@PROPS
@given(st.binary(max_size=200), st.sampled_from(DECODERS))
def test_random_body_behind_a_valid_header(body: bytes, decode: Decoder) -> None:
    decodes_or_rejects(decode, ros2.CDR_HEADER_LE + body)


@PROPS
@given(st.data())
def test_every_prefix_is_rejected(data: st.DataObject) -> None:
    typename = data.draw(st.sampled_from(list(CODECS)))
    encode, decode, values = CODECS[typename]
    payload = encode(data.draw(values))
    # All prefixes of short payloads; a sample of cut points of the 724-byte Odometry.
    cuts = (
        range(len(payload))
        if len(payload) < 100
        else sorted(
            set(data.draw(st.lists(st.integers(0, len(payload) - 1), min_size=1, max_size=60)))
        )
    )
    for n in cuts:
        assert_rejected(decode, payload[:n])


@pytest.mark.parametrize("typename", list(CODECS))
def test_every_prefix_of_fixture_is_rejected(typename: str) -> None:
    encode, decode, _ = CODECS[typename]
    payload = encode(FIXTURES[typename])
    for n in range(len(payload)):
        err = assert_rejected(decode, payload[:n])
        assert (n < 4) == err.reason.startswith(ros2.REASON_HEADER)


@PROPS
@given(st.data(), st.binary(min_size=1, max_size=16))
def test_trailing_bytes_are_rejected(data: st.DataObject, extra: bytes) -> None:
    typename = data.draw(st.sampled_from(list(CODECS)))
    encode, decode, values = CODECS[typename]
    assert_rejected(decode, encode(data.draw(values)) + extra, ros2.REASON_LENGTH)


@PROPS
@given(st.data())
def test_patched_non_finite_floats_are_rejected(data: st.DataObject) -> None:
    typename = data.draw(st.sampled_from(list(CODECS)))
    encode, decode, values = CODECS[typename]
    value = data.draw(values)
    payload = bytearray(encode(value))
    size, offsets = float_offsets(typename, bytes(payload))
    index = data.draw(st.integers(0, len(offsets) - 1))
    off = offsets[index]
    if size == 8:
        patch = data.draw(st.sampled_from(NON_FINITE_F64))
    elif index == 3:  # Range.range: ±inf is legal (REP 117), NaN is not
        patch = data.draw(st.sampled_from(NAN_F32))
    else:
        patch = data.draw(st.sampled_from(NAN_F32 + INF_F32))
    payload[off : off + size] = patch
    assert_rejected(decode, bytes(payload), ros2.REASON_NON_FINITE)


@pytest.mark.parametrize("typename", list(CODECS))
def test_float_offsets_oracle_finds_the_fields(typename: str) -> None:
    """Guards the NaN-patching test: the offsets point at the fields, in message order."""
    encode, _, _ = CODECS[typename]
    value = FIXTURES[typename]
    payload = encode(value)
    size, offsets = float_offsets(typename, payload)
    got = [struct.unpack_from("<d" if size == 8 else "<f", payload, o)[0] for o in offsets]
    if typename == ros2.ODOMETRY:
        w, x, y, z = value.orientation_enu_flu_wxyz
        want = [
            *value.position_enu_m,
            x,
            y,
            z,
            w,
            *value.pose_covariance,
            *value.linear_flu_m_s,
            *value.angular_flu_rad_s,
            *value.twist_covariance,
        ]
    elif typename == ros2.RANGE:
        want = [
            struct.unpack("<f", struct.pack("<f", v))[0] for v in (0.5, 0.02, 4.0, 1.25, 0.0004)
        ]
    else:
        twist = value if typename == ros2.TWIST else value.twist
        want = [*twist.linear_flu_m_s, *twist.angular_flu_rad_s]
    assert got == want


@pytest.mark.parametrize("typename", list(CODECS))
@pytest.mark.parametrize(
    "header",
    [
        b"\x00\x02\x00\x00",
        b"\x00\x03\x00\x00",
        b"\x00\x07\x00\x00",
        b"\x01\x01\x00\x00",
        b"\x00\x01\x00\x01",
        b"\x00\x01\x01\x00",
    ],
)
def test_wrong_cdr_header_is_rejected(typename: str, header: bytes) -> None:
    """PL_CDR, XCDR2 and non-zero options (our bodies end aligned, so no padding count)."""
    encode, decode, _ = CODECS[typename]
    assert_rejected(decode, header + encode(FIXTURES[typename])[4:], ros2.REASON_HEADER)


def _range_twist_collide(frame_id: str) -> bool:
    # Range body = 8 stamp + 4 length + n string (with NUL) + 1 type, aligned to 4, + 20;
    # it is a Twist's 48 exactly when the UTF-8 frame id is 11-14 bytes.
    return 11 <= len(frame_id.encode()) <= 14


@PROPS
@given(st.data())
def test_wrong_type_is_rejected(data: st.DataObject) -> None:
    """Any frame ids: no payload of one of our types decodes as another, except that a Range
    can pass for a Twist when the lengths collide (see the next test)."""
    sent, received = data.draw(st.permutations(list(CODECS)).map(lambda p: p[:2]))
    value = data.draw(CODECS[sent][2])
    if (sent, received) == (ros2.RANGE, ros2.TWIST) and _range_twist_collide(value.frame_id):
        return
    assert_rejected(CODECS[received][1], CODECS[sent][0](value))


def test_same_length_types_are_not_told_apart() -> None:
    """CDR has no type tag: a Range with an 11-14 byte frame id ("sonar_front") is 52 bytes,
    like a Twist, and decodes as one.  This is why the key (the topic, and for rmw_zenoh the
    type hash) must be what selects the decoder."""
    payload = ros2.encode_range(RANGE_FIXTURE)
    assert len(payload) == 52
    assert isinstance(ros2.decode_twist(payload, key=KEY), TwistCmd)
    short = RangeMsg(**{**RANGE_FIXTURE.__dict__, "frame_id": "sonar"})
    assert_rejected(ros2.decode_twist, ros2.encode_range(short), ros2.REASON_LENGTH)


def test_odometry_as_twist_names_the_lengths() -> None:
    err = assert_rejected(ros2.decode_twist, ros2.encode_odometry(ODOM_FIXTURE), ros2.REASON_LENGTH)
    assert "724" in err.reason
    assert "52" in err.reason


def test_bad_stamp_and_fields_are_rejected() -> None:
    data = bytearray(ros2.encode_twist_stamped(TWIST_STAMPED_FIXTURE))
    data[8:12] = struct.pack("<I", 10**9)  # nanosec out of range
    assert_rejected(ros2.decode_twist_stamped, bytes(data), ros2.REASON_BAD_FIELD)
    data[4:12] = struct.pack("<iI", -1, 0)  # negative seconds: rclcpp refuses such a time
    assert_rejected(ros2.decode_twist_stamped, bytes(data), ros2.REASON_BAD_FIELD)

    rng = bytearray(ros2.encode_range(RANGE_FIXTURE))
    rng[4 + 8 + 4 + 12] = 7  # radiation_type after "sonar_front\0"
    assert_rejected(ros2.decode_range, bytes(rng), ros2.REASON_BAD_FIELD)

    nul = TwistStampedCmd(stamp_ns=0, frame_id="ab", twist=TwistCmd())
    raw = bytearray(ros2.encode_twist_stamped(nul))
    raw[16] = 0  # "\0b\0": a NUL inside the frame id
    assert_rejected(ros2.decode_twist_stamped, bytes(raw), ros2.REASON_BAD_FIELD)

    bad_utf8 = bytearray(ros2.encode_twist_stamped(nul))
    bad_utf8[16] = 0xFF
    assert_rejected(ros2.decode_twist_stamped, bytes(bad_utf8), ros2.REASON_MALFORMED)


# --- encoding refuses what the contract forbids ----------------------------------------------


@PROPS
@given(st.data(), st.sampled_from([math.nan, math.inf, -math.inf]))
def test_encoding_non_finite_raises_local_error(data: st.DataObject, bad: float) -> None:
    i = data.draw(st.integers(0, 5))
    vec = [0.0] * 6
    vec[i] = bad
    cmd = TwistCmd(linear_flu_m_s=vec[:3], angular_flu_rad_s=vec[3:])
    with pytest.raises(LocalProtocolError):
        ros2.encode_twist(cmd)
    with pytest.raises(LocalProtocolError):
        ros2.encode_twist_stamped(TwistStampedCmd(stamp_ns=0, twist=cmd))
    field = data.draw(
        st.sampled_from(
            [
                "position_enu_m",
                "orientation_enu_flu_wxyz",
                "linear_flu_m_s",
                "angular_flu_rad_s",
                "pose_covariance",
                "twist_covariance",
            ]
        )
    )
    values = list(getattr(ODOM_FIXTURE, field))
    values[data.draw(st.integers(0, len(values) - 1))] = bad
    with pytest.raises(LocalProtocolError):
        ros2.encode_odometry(OdometryMsg(**{**ODOM_FIXTURE.__dict__, field: values}))
    rfield = data.draw(
        st.sampled_from(["field_of_view_rad", "min_range_m", "max_range_m", "variance_m2"])
    )
    with pytest.raises(LocalProtocolError):
        ros2.encode_range(RangeMsg(**{**RANGE_FIXTURE.__dict__, rfield: bad}))


def test_encoding_other_contract_violations() -> None:
    with pytest.raises(LocalProtocolError):
        ros2.encode_range(RangeMsg(**{**RANGE_FIXTURE.__dict__, "range_m": math.nan}))
    with pytest.raises(LocalProtocolError, match="float32"):
        ros2.encode_range(RangeMsg(**{**RANGE_FIXTURE.__dict__, "max_range_m": 1e39}))
    for stamp in (-1, 2**31 * 10**9, 1.5):
        with pytest.raises(LocalProtocolError):
            ros2.encode_twist_stamped(TwistStampedCmd(stamp_ns=stamp, twist=TwistCmd()))  # type: ignore[arg-type]
    with pytest.raises(LocalProtocolError, match="NUL"):
        ros2.encode_twist_stamped(TwistStampedCmd(stamp_ns=0, frame_id="a\x00b"))
    with pytest.raises(LocalProtocolError):
        ros2.encode_odometry(OdometryMsg(**{**ODOM_FIXTURE.__dict__, "child_frame_id": "\ud800"}))
    with pytest.raises(LocalProtocolError, match="3 elements"):
        TwistCmd(linear_flu_m_s=(1.0, 2.0))  # type: ignore[arg-type]
    with pytest.raises(LocalProtocolError, match="36 elements"):
        OdometryMsg(stamp_ns=0, position_enu_m=(0.0, 0.0, 0.0), pose_covariance=(0.0,) * 35)
    with pytest.raises(LocalProtocolError):
        RangeMsg(**{**RANGE_FIXTURE.__dict__, "radiation_type": 5})


def test_values_are_immutable_tuples() -> None:
    import numpy as np

    cmd = TwistCmd(linear_flu_m_s=np.array([1.0, 2.0, 3.0]))  # type: ignore[arg-type]
    assert cmd.linear_flu_m_s == (1.0, 2.0, 3.0)
    assert all(type(v) is float for v in cmd.linear_flu_m_s)
    assert hash(cmd) == hash(TwistCmd(linear_flu_m_s=(1.0, 2.0, 3.0)))
    assert ros2.vec3(np.array([1, 2, 3])) == (1.0, 2.0, 3.0)
    assert ros2.quat_wxyz([1, 0, 0, 0]) == (1.0, 0.0, 0.0, 0.0)


# --- Zenoh keys ------------------------------------------------------------------------------

# Reference doc §3c (checked there against rmw_zenoh's docs); Range from sensor_msgs 5.3.8
# (Jazzy) Range.json as quoted in public rmw_zenoh client code.
RIHS01 = {
    ros2.TWIST: "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    ros2.TWIST_STAMPED: "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    ros2.ODOMETRY: "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    ros2.RANGE: "RIHS01_b42b62562e93cbfe9d42b82fe5994dfa3d63d7d5c90a317981703f7388adff3a",
}


@pytest.mark.parametrize("typename", list(RIHS01))
def test_rihs01_hashes_match_reference(typename: str) -> None:
    assert ros2.type_hash_rihs01(typename) == RIHS01[typename]


def test_string_hash_matches_rmw_zenoh_docs() -> None:
    assert ros2.type_hash_rihs01("std_msgs/msg/String").startswith("RIHS01_df668c74")


def test_bridge_keys() -> None:
    keys = zenoh_keys.rover_keys("bridge")
    assert (keys.cmd_vel, keys.odom, keys.obstacle_range, keys.alive) == (
        "cmd_vel",
        "odom",
        "obstacle_range",
        "alive",
    )
    assert not keys.needs_attachment
    ns = zenoh_keys.rover_keys(
        zenoh_keys.KeyStyle.BRIDGE, zenoh_keys.RoverTopics(namespace="/botX/")
    )
    assert (ns.cmd_vel, ns.odom, ns.alive) == ("botX/cmd_vel", "botX/odom", "botX/alive")
    assert zenoh_keys.bridge_key("", "/cmd_vel") == "cmd_vel"
    assert (
        zenoh_keys.bridge_key("/a/b/", "/diff_drive_controller/cmd_vel/")
        == "a/b/diff_drive_controller/cmd_vel"
    )


def test_rmw_zenoh_keys() -> None:
    keys = zenoh_keys.rover_keys("rmw_zenoh", zenoh_keys.RoverTopics(namespace="/rover"))
    assert keys.needs_attachment
    assert (
        keys.cmd_vel == "0/rover/cmd_vel/geometry_msgs::msg::dds_::Twist_/" + RIHS01[ros2.TWIST]
    )  # doc §3b
    assert keys.odom == "0/rover/odom/nav_msgs::msg::dds_::Odometry_/" + RIHS01[ros2.ODOMETRY]
    assert (
        keys.obstacle_range
        == "0/rover/obstacle_range/sensor_msgs::msg::dds_::Range_/" + RIHS01[ros2.RANGE]
    )
    assert keys.alive == "rover/alive"
    stamped = zenoh_keys.rover_keys(
        "rmw_zenoh", zenoh_keys.RoverTopics(cmd_vel_type=ros2.TWIST_STAMPED), domain_id=42
    )
    assert (
        stamped.cmd_vel
        == "42/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/" + RIHS01[ros2.TWIST_STAMPED]
    )
    assert zenoh_keys.dds_type_name("std_msgs/msg/String") == "std_msgs::msg::dds_::String_"


def test_keys_are_valid_zenoh_key_expressions() -> None:
    zenoh = pytest.importorskip("zenoh")  # tests may use zenoh; protocols/ may not
    for style in zenoh_keys.KeyStyle:
        keys = zenoh_keys.rover_keys(style, zenoh_keys.RoverTopics(namespace="rover"))
        for k in (keys.cmd_vel, keys.odom, keys.obstacle_range, keys.alive):
            assert str(zenoh.KeyExpr(k)) == k


@pytest.mark.parametrize("bad", ["a//b", "a/*", "**", "1abc", "a b", "~/x", "a$", "{ns}/x", "a-b"])
def test_bad_names_are_local_errors(bad: str) -> None:
    with pytest.raises(LocalProtocolError):
        zenoh_keys.bridge_key(bad, "cmd_vel")
    with pytest.raises(LocalProtocolError):
        zenoh_keys.RoverTopics(odom=bad)


def test_bad_key_config_is_local_error() -> None:
    with pytest.raises(LocalProtocolError):
        zenoh_keys.rover_keys("dds")
    with pytest.raises(LocalProtocolError):
        zenoh_keys.rover_keys("rmw_zenoh", domain_id=-1)
    with pytest.raises(LocalProtocolError):
        zenoh_keys.RoverTopics(cmd_vel="/")
    with pytest.raises(LocalProtocolError):
        zenoh_keys.RoverTopics(cmd_vel_type=ros2.ODOMETRY)


tokens = st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,8}", fullmatch=True)


@PROPS
@given(st.lists(tokens, max_size=3), st.lists(tokens, min_size=1, max_size=3), st.booleans())
def test_bridge_key_is_the_name_without_slashes(
    ns: list[str], topic: list[str], slashes: bool
) -> None:
    s = "/" if slashes else ""
    key = zenoh_keys.bridge_key(s + "/".join(ns) + s, s + "/".join(topic) + s)
    assert key == "/".join(ns + topic)


# --- rmw_zenoh attachment --------------------------------------------------------------------

gids = st.binary(min_size=16, max_size=16)
int64s = st.integers(min_value=-(2**63), max_value=2**63 - 1)


@PROPS
@given(int64s, int64s, gids)
def test_attachment_round_trip_and_layout(seq: int, stamp_ns: int, gid: bytes) -> None:
    att = zenoh_keys.RmwAttachment(sequence_number=seq, source_timestamp_ns=stamp_ns, gid=gid)
    raw = zenoh_keys.encode_rmw_attachment(att)
    assert raw == struct.pack("<qqB", seq, stamp_ns, 16) + gid
    assert len(raw) == zenoh_keys.RMW_ATTACHMENT_LEN == 33
    assert zenoh_keys.decode_rmw_attachment(raw, key=KEY) == att


def test_attachment_matches_zenoh_ext_serializer() -> None:
    ext = pytest.importorskip("zenoh.ext")
    gid = bytes(range(16))
    raw = zenoh_keys.encode_rmw_attachment(
        zenoh_keys.RmwAttachment(
            sequence_number=7, source_timestamp_ns=1_700_000_000_000_000_000, gid=gid
        )
    )
    assert (
        raw == ext.z_serialize((ext.Int64(7), ext.Int64(1_700_000_000_000_000_000), gid)).to_bytes()
    )


@PROPS
@given(st.binary(max_size=64).filter(lambda b: len(b) != 33))
def test_attachment_wrong_length_rejected(raw: bytes) -> None:
    with pytest.raises(RemoteProtocolError) as info:
        zenoh_keys.decode_rmw_attachment(raw, key=KEY)
    assert info.value.key == KEY
    assert info.value.reason.startswith(zenoh_keys.REASON_ATTACHMENT)


@PROPS
@given(st.binary(min_size=33, max_size=33).filter(lambda b: b[16] != 16))
def test_attachment_bad_length_byte_rejected(raw: bytes) -> None:
    with pytest.raises(RemoteProtocolError, match="length byte") as info:
        zenoh_keys.decode_rmw_attachment(raw, key=KEY)
    assert info.value.key == KEY


def test_missing_attachment_rejected() -> None:
    with pytest.raises(RemoteProtocolError, match="missing"):
        zenoh_keys.decode_rmw_attachment(None, key=KEY)


@pytest.mark.parametrize(
    "att",
    [
        zenoh_keys.RmwAttachment(sequence_number=2**63, source_timestamp_ns=0, gid=bytes(16)),
        zenoh_keys.RmwAttachment(
            sequence_number=0, source_timestamp_ns=-(2**63) - 1, gid=bytes(16)
        ),
        zenoh_keys.RmwAttachment(sequence_number=0, source_timestamp_ns=0, gid=bytes(15)),
    ],
)
def test_attachment_encode_refuses_out_of_range(att: zenoh_keys.RmwAttachment) -> None:
    with pytest.raises(LocalProtocolError):
        zenoh_keys.encode_rmw_attachment(att)


# --- the wire layer stays pure ---------------------------------------------------------------


def test_importing_the_wire_layer_pulls_in_no_zenoh_and_builds_nothing() -> None:
    code = (
        "import sys, protocols.ros2, protocols.zenoh_keys, protocols.frames\n"
        "assert 'zenoh' not in sys.modules\n"
        "assert protocols.ros2.typestore.cache_info().currsize == 0\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[1])


# --- the struct paths of the per-tick messages ≡ rosbags ------------------------------------

_FRAME_IDS = st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=12)
_FINITE = st.floats(allow_nan=False, allow_infinity=False, width=64)
_STAMPS = st.integers(min_value=0, max_value=(2**31) * 10**9 - 1)


@settings(max_examples=300, deadline=None)
@given(stamp=_STAMPS, frame=_FRAME_IDS, child=_FRAME_IDS,
       v=st.lists(_FINITE, min_size=85, max_size=85))
def test_odometry_struct_path_is_rosbags_byte_for_byte(stamp: int, frame: str, child: str,
                                                       v: list[float]) -> None:
    """encode_odometry's struct path gives rosbags' bytes, and both decoders give the message
    back (frame ids of any length: the string padding; NUL frame ids take the checked path)."""
    msg = ros2.OdometryMsg(stamp_ns=stamp, frame_id=frame, child_frame_id=child,
                           position_enu_m=v[0:3], orientation_enu_flu_wxyz=v[3:7],
                           linear_flu_m_s=v[7:10], angular_flu_rad_s=v[10:13],
                           pose_covariance=v[13:49], twist_covariance=v[49:85])
    if "\x00" in frame or "\x00" in child:
        with pytest.raises(LocalProtocolError):
            ros2.encode_odometry(msg)
        return
    raw = ros2.encode_odometry(msg)
    assert raw == ros2._encode_odometry_rosbags(msg)
    assert ros2._decode_odometry_fast(raw) == msg
    assert ros2._decode_odometry_rosbags(raw, "k") == msg == ros2.decode_odometry(raw)


@settings(max_examples=300, deadline=None)
@given(stamp=_STAMPS, frame=_FRAME_IDS, v=st.lists(_FINITE, min_size=6, max_size=6))
def test_twist_stamped_struct_path_is_rosbags_byte_for_byte(stamp: int, frame: str,
                                                            v: list[float]) -> None:
    cmd = ros2.TwistStampedCmd(stamp_ns=stamp, frame_id=frame,
                               twist=ros2.TwistCmd(linear_flu_m_s=v[0:3],
                                                   angular_flu_rad_s=v[3:6]))
    if "\x00" in frame:
        with pytest.raises(LocalProtocolError):
            ros2.encode_twist_stamped(cmd)
        return
    raw = ros2.encode_twist_stamped(cmd)
    assert raw == ros2._encode_twist_stamped_rosbags(cmd)
    assert ros2._decode_twist_stamped_rosbags(raw, "k") == cmd == ros2.decode_twist_stamped(raw)


@settings(max_examples=300, deadline=None)
@given(v=st.lists(_FINITE, min_size=6, max_size=6))
def test_twist_struct_path_is_rosbags_byte_for_byte(v: list[float]) -> None:
    cmd = ros2.TwistCmd(linear_flu_m_s=tuple(v[0:3]), angular_flu_rad_s=tuple(v[3:6]))
    raw = ros2.encode_twist(cmd)
    assert raw == ros2._encode_twist_rosbags(cmd)
    assert ros2._decode_twist_rosbags(raw, "k") == cmd == ros2.decode_twist(raw)


def _outcome(fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except RemoteProtocolError as e:
        return ("refused", e.reason)


def _twist_fast(raw: bytes) -> Any:
    """What decode_twist's struct path accepts (None: it hands the bytes on)."""
    if len(raw) != 52 or raw[:4] != ros2.CDR_HEADER_LE:
        return None
    d = struct.unpack_from("<6d", raw, 4)
    return d if all(map(math.isfinite, d)) else None


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_struct_decoders_accept_nothing_rosbags_would_not(data: Any) -> None:
    """Mutated, truncated and extended encodings: what the struct path accepts, the rosbags
    path accepts with the same value; everything else gets rosbags' own verdict (so the error
    a peer sees is unchanged)."""
    odom = ros2.OdometryMsg(stamp_ns=12_345_678_901, position_enu_m=(1.0, -2.0, 0.0),
                            frame_id=data.draw(_FRAME_IDS.filter(lambda s: "\x00" not in s)))
    cmd = ros2.TwistStampedCmd(stamp_ns=5, twist=ros2.TwistCmd.planar(0.5, -0.1))
    for raw, fast, slow, full in (
            (ros2.encode_odometry(odom), ros2._decode_odometry_fast,
             ros2._decode_odometry_rosbags, ros2.decode_odometry),
            (ros2.encode_twist_stamped(cmd),
             lambda b: ros2._cdr_fast_parse_le(b, 1, ros2._TWIST_DOUBLES),
             ros2._decode_twist_stamped_rosbags, ros2.decode_twist_stamped),
            (ros2.encode_twist(cmd.twist), _twist_fast,
             ros2._decode_twist_rosbags, ros2.decode_twist)):
        b = bytearray(raw)
        for _ in range(data.draw(st.integers(0, 4))):
            b[data.draw(st.integers(0, len(b) - 1))] = data.draw(st.integers(0, 255))
        cut = data.draw(st.integers(0, 8))
        b = b[:len(b) - cut] + bytes(data.draw(st.integers(0, 8)) if cut == 0 else 0)
        bad = bytes(b)
        got_slow = _outcome(functools.partial(slow, bad, "k"))
        if fast(bad) is not None:
            assert not isinstance(got_slow, tuple)
        assert _outcome(functools.partial(full, bad, "k")) == got_slow
