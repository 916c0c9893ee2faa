"""The SITL rover node's sans-I/O core (no sockets): deadline, clamps, direction and speed,
odometry content and rate, stamped commands, the rmw_zenoh attachment, rejects, leader mode.

Oracles: the rover plant's first-order speed loop (V(t) = V_c·(1 − e^(−k t)), k = 2 1/s, so the
distance is V_c·(t − (1 − e^(−k t))/k)); diff_drive_controller's timeout rule (zero from
t_cmd + 0.5 s on); the pure leader planner :func:`sitl.loop.rover_leader_command`; payloads from
the rosbags typestore directly.  Time is a manual clock: ``now`` steps by the tick.
"""

from __future__ import annotations

import logging
import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion import scenario
from companion.core.params import RoverParams, WorldParams
from protocols import ros2, zenoh_keys
from protocols.zenoh_keys import KeyStyle, RoverTopics
from sitl import rover as rover_plant
from sitl.host import WorldHost
from sitl.loop import rover_leader_command
from sitl.rover_node import (
    REASON_IGNORED_LEADER,
    REASON_STALE,
    CmdVelGate,
    RoverCore,
    RoverNodeParams,
    nearest_obstacle_range_m,
    odom_covariances,
)

DT = 0.02
K_SPEED = 2.0
ORIGIN_NS = 1_700_000_000 * 10**9
GID = bytes(range(16))


def make(pose=(0.0, 0.0, 0.0), **kw):
    host = WorldHost(WorldParams(), np.array([pose[0], pose[1], 6.2]), np.asarray(pose, float))
    sc = kw.pop("scenario", None)
    core = RoverCore(host, RoverNodeParams(**kw), scenario=sc)
    return host, core


def twist(v, w=0.0):
    return ros2.encode_twist(ros2.TwistCmd.planar(v, w))


def att(seq=1):
    return zenoh_keys.encode_rmw_attachment(
        zenoh_keys.RmwAttachment(sequence_number=seq, source_timestamp_ns=0, gid=GID))


def rover_pose(host):
    return host.truth().rover_pose


def test_gate_deadline_manual_clock():
    g = CmdVelGate(0.5)
    assert g.deadline() is None and g.command(0.0) == (0.0, 0.0)
    assert g.offer(0.7, 0.1, 1.0, 1.0) is None
    assert g.deadline() == pytest.approx(1.5)
    assert g.command(g.deadline() - 1e-6) == (0.7, 0.1)
    assert g.command(g.deadline()) == (0.0, 0.0)
    # A command already as old as the timeout is stale on arrival; an older one is refused.
    assert g.offer(1.0, 0.0, 0.4, 0.9) == REASON_STALE
    assert g.offer(1.0, 0.0, 0.9, 1.2) == REASON_STALE
    assert g.command(1.2) == (0.7, 0.1)


def test_wheels_zero_exactly_timeout_after_last_command():
    """Commands at 20 Hz until t = 1.0 s; the wheel command is held through t_last + 0.5 − one
    tick and is zero from t_last + 0.5 on (0.5 s + at most one tick after the last put)."""
    host, core = make()
    t_last = None
    zero_at = None
    for k in range(120):
        t = k * DT
        if t <= 1.0 + 1e-9 and k % 3 == 0:
            assert core.ingest_cmd_vel(twist(0.5), None, t) is None
            t_last = t
        core.tick(t)
        if t_last is not None and t < t_last + 0.5 - 1e-9:
            assert host.rover_cmd[0] == 0.5
        elif zero_at is None and host.rover_cmd[0] == 0.0:
            zero_at = t
        host.advance(DT)
    assert t_last == pytest.approx(0.96)
    assert zero_at == pytest.approx(t_last + 0.5)
    assert core.deadline() == pytest.approx(t_last + 0.5)


@pytest.mark.parametrize("heading", [0.0, math.pi / 2, -3 * math.pi / 4])
def test_drives_in_commanded_direction_at_commanded_speed(heading):
    host, core = make(pose=(1.0, -2.0, heading))
    v_c, t_end = 0.6, 3.0
    n = round(t_end / DT)
    for k in range(n):
        core.ingest_cmd_vel(twist(v_c), None, k * DT)
        core.tick(k * DT)
        host.advance(DT)
    p = rover_pose(host)
    d = p[:2] - np.array([1.0, -2.0])
    expect = v_c * (t_end - (1.0 - math.exp(-K_SPEED * t_end)) / K_SPEED)
    assert np.linalg.norm(d) == pytest.approx(expect, abs=2e-3)
    assert d / np.linalg.norm(d) == pytest.approx([math.cos(heading), math.sin(heading)],
                                                  abs=1e-9)
    odom = ros2.decode_odometry(next(o for o in core.tick(t_end) if o.topic == "odom").payload)
    assert odom.linear_flu_m_s[0] == pytest.approx(v_c * (1 - math.exp(-K_SPEED * t_end)),
                                                   abs=1e-3)
    assert odom.position_enu_m[:2] == pytest.approx(tuple(p[:2]), abs=1e-12)


def test_turn_rate_is_ccw_positive_in_enu():
    host, core = make()
    for k in range(50):
        core.ingest_cmd_vel(twist(0.0, 0.5), None, k * DT)
        core.tick(k * DT)
        host.advance(DT)
    assert rover_pose(host)[2] == pytest.approx(0.5 * 50 * DT, abs=1e-9)
    odom = ros2.decode_odometry(next(o for o in core.tick(1.0) if o.topic == "odom").payload)
    assert odom.angular_flu_rad_s[2] == pytest.approx(0.5, abs=1e-6)


@given(st.floats(allow_nan=True, allow_infinity=True),
       st.floats(allow_nan=True, allow_infinity=True))
def test_float_clamp_is_the_array_clamp_bit_for_bit(v, w):
    """rover.clamp_command_1 (the rover node's tick) = rover.clamp_command (the world's), NaN,
    infinities and signed zeros included."""
    rp = RoverParams()
    got = rover_plant.clamp_command_1(v, w, rover_plant.command_limits(rp))
    want = rover_plant.clamp_command(np.array([[v, w]]), rp)[0]
    assert struct.pack("<2d", *got) == struct.pack("<2d", *want.tolist())


def test_clamps_to_rover_limits():
    host, core = make()
    rp = RoverParams()
    # inside the semantic gate's envelope (2 m/s, 10 rad/s) but beyond the node's limits;
    # beyond the envelope a command is refused (tests/test_gate.py)
    core.ingest_cmd_vel(twist(1.9, -3.0), None, 0.0)
    out = core.tick(0.0)
    assert tuple(host.rover_cmd) == (rp.max_speed_m_s, -rp.max_turn_rate_rad_s)
    applied = ros2.decode_twist_stamped(next(o for o in out if o.topic == "cmd_vel_out").payload)
    assert applied.twist.linear_flu_m_s[0] == rp.max_speed_m_s
    assert applied.twist.angular_flu_rad_s[2] == -rp.max_turn_rate_rad_s


def test_only_planar_components_are_used():
    host, core = make()
    cmd = ros2.TwistCmd(linear_flu_m_s=(0.3, 5.0, -2.0), angular_flu_rad_s=(1.0, 1.0, 0.2))
    core.ingest_cmd_vel(ros2.encode_twist(cmd), None, 0.0)
    core.tick(0.0)
    assert tuple(host.rover_cmd) == (0.3, 0.2)


def test_odometry_rate_stamps_frames_and_covariance():
    """Ticks at 250 Hz: odom at 50 Hz, range at 10 Hz, cmd_vel_out every tick."""
    host, core = make(pose=(2.0, 1.0, 0.3), clock_origin_ns=ORIGIN_NS, position_sigma_m=0.02,
                      heading_sigma_rad=0.01)
    counts: dict[str, list[int]] = {}
    dt = 0.004
    for k in range(250):
        for o in core.tick(k * dt):
            counts.setdefault(o.topic, []).append(o.stamp_ns)
            if o.topic == "odom":
                last = o
        host.advance(dt)
    assert len(counts["odom"]) == 50 and len(counts["obstacle_range"]) == 10
    assert len(counts["cmd_vel_out"]) == 250
    assert np.diff(counts["odom"]) == pytest.approx(20_000_000, abs=1)
    assert counts["odom"][0] == ORIGIN_NS
    msg = ros2.typestore().deserialize_cdr(last.payload, "nav_msgs/msg/Odometry")
    assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
    q = msg.pose.pose.orientation
    assert 2 * math.atan2(q.z, q.w) == pytest.approx(0.3, abs=1e-9)
    pose_cov, twist_cov = odom_covariances(core.params, 0.02)
    assert msg.pose.covariance.tolist() == pytest.approx(pose_cov, rel=1e-9)
    assert msg.twist.covariance.tolist() == pytest.approx(twist_cov, rel=1e-9)
    diag = np.diag(msg.pose.covariance.reshape(6, 6))
    assert diag[0] == pytest.approx(0.02**2) and diag[5] == pytest.approx(0.01**2)
    assert np.diag(msg.twist.covariance.reshape(6, 6))[5] == pytest.approx(2 * 0.01**2 / 0.02**2)


def test_twist_stamped_uses_the_stamp():
    topics = RoverTopics(cmd_vel_type=ros2.TWIST_STAMPED)
    host, core = make(topics=topics, clock_origin_ns=ORIGIN_NS)

    def stamped(t_s, v=0.5):
        ns = 0 if t_s is None else ORIGIN_NS + round(t_s * 1e9)
        return ros2.encode_twist_stamped(
            ros2.TwistStampedCmd(stamp_ns=ns, twist=ros2.TwistCmd.planar(v, 0.0)))

    # Delivered 0.6 s after its stamp: stale on arrival, the wheels never move.
    assert core.ingest_cmd_vel(stamped(1.0), None, 1.6) == REASON_STALE
    core.tick(1.6)
    assert tuple(host.rover_cmd) == (0.0, 0.0)
    # Delivered 0.3 s late: lives until stamp + 0.5.
    assert core.ingest_cmd_vel(stamped(1.7), None, 2.0) is None
    assert core.deadline() == pytest.approx(2.2)
    # A stamp from the future lives only until arrival + 0.5; a zero stamp means "now".
    assert core.ingest_cmd_vel(stamped(50.0), None, 3.0) is None
    assert core.deadline() == pytest.approx(3.5)
    assert core.ingest_cmd_vel(stamped(None), None, 4.0) is None
    assert core.deadline() == pytest.approx(4.5)
    # A plain Twist on a TwistStamped topic is the wrong type.
    assert core.ingest_cmd_vel(twist(0.5), None, 4.1) in (ros2.REASON_LENGTH,
                                                         ros2.REASON_MALFORMED)
    assert core.deadline() == pytest.approx(4.5)


def test_rmw_zenoh_needs_the_attachment():
    host, core = make(style=KeyStyle.RMW_ZENOH)
    assert core.keys.cmd_vel.startswith("0/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_")
    assert core.ingest_cmd_vel(twist(0.5), None, 0.0) == zenoh_keys.REASON_ATTACHMENT
    assert core.ingest_cmd_vel(twist(0.5), b"\x00" * 32, 0.0) == zenoh_keys.REASON_ATTACHMENT
    core.tick(0.0)
    assert tuple(host.rover_cmd) == (0.0, 0.0)
    assert core.ingest_cmd_vel(twist(0.5), att(), 0.02) is None
    core.tick(0.02)
    assert tuple(host.rover_cmd) == (0.5, 0.0)


def test_rejects_are_counted_and_logged_once_per_kind_per_second(caplog):
    _host, core = make()
    caplog.set_level(logging.INFO, logger="sitl.rover_node")
    for k in range(100):   # 100 of each kind within 0.99 s of simulated time
        t = k * 0.01
        core.ingest_cmd_vel(b"\x07" * 52, None, t)
        core.ingest_cmd_vel(twist(0.5)[:30], None, t)
    assert core.rejected == {ros2.REASON_HEADER: 100, ros2.REASON_LENGTH: 100}
    assert len(caplog.records) == 2
    core.ingest_cmd_vel(b"\x07" * 52, None, 1.0)
    assert len(caplog.records) == 3
    assert "×100 since last report, 101 in all" in caplog.records[-1].getMessage()


def test_leader_mode_ignores_cmd_vel_and_drives_the_path():
    sc = scenario.load("circle")
    r0, rv0 = sc.rover_path.at(0.0)
    host, core = make(pose=(r0[0], r0[1], math.atan2(rv0[1], rv0[0])), scenario=sc)
    core.set_leader(True)
    core.tick(0.0)
    host.advance(DT)
    for k in range(1, 250):
        t = k * DT
        assert core.ingest_cmd_vel(twist(-1.0, 1.0), None, t) == REASON_IGNORED_LEADER
        _, odom_before = host.telemetry()
        core.tick(t)
        # Pure planner ≈ class form: the wheel command is exactly the planner's, clamped.
        p, v = sc.rover_path.at(t)
        want = rover_plant.clamp_command(rover_leader_command(odom_before, p, v, core._core_params),
                                         core.rover_params)[0]
        assert host.rover_cmd == pytest.approx(want, abs=1e-12)
        host.advance(DT)
    p_end, _ = sc.rover_path.at(249 * DT)
    assert np.linalg.norm(rover_pose(host)[:2] - p_end) < 0.05
    # Back to follower: stopped until a fresh command comes.
    core.set_leader(False)
    core.tick(5.0)
    assert tuple(host.rover_cmd) == (0.0, 0.0)
    assert core.ingest_cmd_vel(twist(0.2), None, 5.02) is None
    core.tick(5.02)
    assert tuple(host.rover_cmd) == (0.2, 0.0)


def test_scenario_schedule_switches_leader():
    sc = scenario.load("circle")   # quad leads 0-50 s, rover after
    _host, core = make(scenario=sc)
    core.set_leader(None)
    core.tick(49.98)
    assert not core.leader
    core.tick(50.0)
    assert core.leader


def test_obstacle_range_reading():
    sc = scenario.from_mapping({
        "duration_s": 10.0, "quad_path": {"kind": "line"}, "rover_path": {"kind": "line"},
        "obstacles": [{"center_m": [2.0, 0.0], "radius_m": 0.5}, {"center_m": [9.0, 9.0]}],
        "roles": {"trigger": "obstacles", "detection_range_m": 3.0}})
    _host, core = make(scenario=sc, range_max_m=3.0)
    rng = ros2.decode_range(next(o for o in core.tick(0.0) if o.topic == "obstacle_range")
                            .payload)
    assert rng.range_m == pytest.approx(1.5, abs=1e-6)
    assert rng.max_range_m == 3.0
    assert nearest_obstacle_range_m(np.array([-5.0, 0.0]), sc.obstacles) == pytest.approx(6.5)
    _host2, core2 = make(pose=(-5.0, 0.0, 0.0), scenario=sc, range_max_m=3.0)
    far = ros2.decode_range(next(o for o in core2.tick(0.0) if o.topic == "obstacle_range")
                            .payload)
    assert far.range_m == math.inf


# --- properties: nothing bad a peer sends moves the rover -----------------------------------

PROPS = settings(deadline=None, max_examples=150, suppress_health_check=[HealthCheck.too_slow])
f64 = st.floats(allow_nan=False, allow_infinity=False)
NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])


def _valid_twist_payload(vals):
    return ros2.typestore().serialize_cdr(
        ros2.typestore().types[ros2.TWIST](
            linear=ros2.typestore().types["geometry_msgs/msg/Vector3"](
                x=vals[0], y=vals[1], z=vals[2]),
            angular=ros2.typestore().types["geometry_msgs/msg/Vector3"](
                x=vals[3], y=vals[4], z=vals[5])),
        ros2.TWIST)


def _wrong_type_payloads():
    ts = ros2.typestore()
    odom = ros2.encode_odometry(ros2.OdometryMsg(stamp_ns=1, position_enu_m=(1, 2, 0)))
    rng = ros2.encode_range(ros2.RangeMsg(stamp_ns=1, frame_id="x", field_of_view_rad=1.0,
                                          min_range_m=0.1, max_range_m=3.0, range_m=1.0))
    string = bytes(ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="forward 1 m/s"),
                                    "std_msgs/msg/String"))
    f64_ = bytes(ts.serialize_cdr(ts.types["std_msgs/msg/Float64"](data=0.5),
                                  "std_msgs/msg/Float64"))
    stamped = ros2.encode_twist_stamped(
        ros2.TwistStampedCmd(stamp_ns=1, twist=ros2.TwistCmd.planar(0.5, 0.1)))
    return [odom, rng, string, f64_, stamped]


class _Harness:
    """One world per style, reused across hypothesis examples: a rejected payload must leave
    the wheel command at zero and the rover where it is, example after example."""

    def __init__(self, style: KeyStyle, cmd_type: str = ros2.TWIST) -> None:
        self.host, self.core = make(style=style, topics=RoverTopics(cmd_vel_type=cmd_type))
        self.pose0 = rover_pose(self.host).copy()
        self.t = 0.0

    def check_rejected(self, payload: bytes, attachment: bytes | None = None) -> None:
        kind = self.core.ingest_cmd_vel(payload, attachment, self.t)
        assert kind is not None and kind != REASON_STALE
        self.core.tick(self.t)
        assert tuple(self.host.rover_cmd) == (0.0, 0.0)
        self.host.advance(DT)
        self.t += DT
        assert rover_pose(self.host) == pytest.approx(self.pose0, abs=1e-12)
        assert self.core.accepted == 0


HARNESS: dict[tuple[KeyStyle, str], _Harness] = {}


def harness(style=KeyStyle.BRIDGE, cmd_type=ros2.TWIST) -> _Harness:
    if (style, cmd_type) not in HARNESS:
        HARNESS[(style, cmd_type)] = _Harness(style, cmd_type)
    return HARNESS[(style, cmd_type)]


@PROPS
@given(st.binary(max_size=200), st.sampled_from([ros2.TWIST, ros2.TWIST_STAMPED]))
def test_random_bytes_never_move_the_rover(data, cmd_type):
    h = harness(cmd_type=cmd_type)
    try:
        ok = (ros2.decode_twist(data) if cmd_type == ros2.TWIST
              else ros2.decode_twist_stamped(data)) is not None
    except ros2.RemoteProtocolError:
        ok = False
    if not ok:   # the (astronomically rare) valid payload is not this test's subject
        h.check_rejected(data)


@PROPS
@given(st.tuples(*[f64] * 6), st.data())
def test_truncated_payloads_never_move_the_rover(vals, data):
    payload = bytes(_valid_twist_payload(vals))
    cut = data.draw(st.integers(min_value=0, max_value=len(payload) - 1))
    harness().check_rejected(payload[:cut])
    stamped = ros2.encode_twist_stamped(ros2.TwistStampedCmd(
        stamp_ns=1, twist=ros2.TwistCmd(linear_flu_m_s=vals[:3], angular_flu_rad_s=vals[3:])))
    cut = data.draw(st.integers(min_value=0, max_value=len(stamped) - 1))
    harness(cmd_type=ros2.TWIST_STAMPED).check_rejected(stamped[:cut])


@PROPS
@given(st.tuples(*[f64] * 6), st.integers(min_value=0, max_value=5), NON_FINITE,
       st.sampled_from([KeyStyle.BRIDGE, KeyStyle.RMW_ZENOH]))
def test_non_finite_fields_never_move_the_rover(vals, index, bad, style):
    payload = bytearray(_valid_twist_payload(vals))
    struct.pack_into("<d", payload, 4 + 8 * index, bad)
    harness(style).check_rejected(bytes(payload), att())


@PROPS
@given(st.sampled_from(range(5)), st.sampled_from([ros2.TWIST, ros2.TWIST_STAMPED]))
def test_wrong_type_payloads_never_move_the_rover(i, cmd_type):
    payload = _wrong_type_payloads()[i]
    if cmd_type == ros2.TWIST_STAMPED and i == 4:
        payload = twist(0.5)   # on a stamped topic the plain Twist is the wrong type
    harness(cmd_type=cmd_type).check_rejected(payload)


@PROPS
@given(st.one_of(st.none(), st.binary(max_size=64)))
def test_rmw_zenoh_bad_attachments_never_move_the_rover(attachment):
    if attachment is not None and len(attachment) == 33 and attachment[16] == 16:
        attachment = attachment[:32]
    harness(KeyStyle.RMW_ZENOH).check_rejected(twist(0.5), attachment)


def _twin_followers(cmd, ticks=30):
    """Two identical following rover cores on identical hosts, driven by ``cmd(k)`` (V, ω):
    yields ``(k, t, a, b)`` after each 20 ms step of both worlds."""
    host_a, a = make((1.0, 2.0, 0.3))
    host_b, b = make((1.0, 2.0, 0.3))
    for core in (a, b):
        core.set_leader(False)
    t = 0.0
    for k in range(ticks):
        t = round(t + 0.02, 9)
        for host in (host_a, host_b):
            host.rover_cmd = np.array(cmd(k))
            host.advance(0.02)
        yield k, t, a, b


def test_prepared_odometry_is_the_ticks_own():
    """RoverCore.prepare (the serve loop builds the odometry while the client computes) gives
    the tick the sample it would have built itself, byte for byte, tick after tick; a
    prepared sample for another time is not used."""
    for k, t, a, b in _twin_followers(lambda k: (0.4, 0.2)):
        a.prepare(t if k != 7 else t + 0.02)   # tick 7: prepared for the wrong time
        odom_a = [o.payload for o in a.tick(t) if o.topic == "odom"]
        odom_b = [o.payload for o in b.tick(t) if o.topic == "odom"]
        assert odom_a == odom_b and len(odom_a) == 1, k


def test_odometry_sent_when_prepared_is_left_out_of_its_tick():
    """``prepare(t, sent=True)`` (lockstep: RoverNode.early_odometry publishes the sample a tick
    ahead) returns the sample the tick would have built, byte for byte, and that tick then
    leaves it out; the yaw-rate state moves on as if the tick had built it."""
    for k, t, a, b in _twin_followers(lambda k: (0.4, 0.2 if k < 15 else -0.3)):
        sent = a.prepare(t, sent=True)
        assert [o.topic for o in a.tick(t)].count("odom") == 0, k
        odom_b = [o.payload for o in b.tick(t) if o.topic == "odom"]
        assert sent is not None and [sent.payload] == odom_b, k
    assert a.prepare(t + 0.001, sent=True) is None   # not due


def test_a_pending_lead_grant_ends_the_cmd_vel_wait():
    """The serve loop waits for the follower's cmd_vel each tick (awaiting_cmd_vel), except
    when a reply not yet taken in grants the rover the lead: the companion has stopped
    commanding it, and the wait would run its 20 ms out at every handover. A follow reply,
    a hold, garbage: still waiting."""
    import zenoh

    from protocols import arbiter as arb
    from sitl.rover_node import RoverNode

    host = WorldHost(WorldParams(), np.array([0.0, 0.0, 6.2]), np.zeros(3))
    node = RoverNode(host, zenoh.Config(), RoverNodeParams())   # not opened: no session
    node._cmd_each_tick = True

    def reply(leader):
        return arb.encode(arb.Reply(to=arb.Side.ROVER, seq=3, epoch=2, leader=leader,
                                    lease_s=0.5, authority_time_s=75.1))

    assert node.awaiting_cmd_vel() == 1
    for payload in (b"\x00garbage", reply(arb.Leader.QUAD), reply(arb.Leader.NOBODY)):
        node._replies.append(payload)
        assert node.awaiting_cmd_vel() == 1
    node._replies.append(reply(arb.Leader.ROVER))
    assert node.awaiting_cmd_vel() == 0
    node._replies.clear()
    node._cmd_each_tick = False
    assert node.awaiting_cmd_vel() == 0


def test_poll_replies_are_drained_from_their_channels():
    """The arbiter polls' replies wait in one FIFO channel per poll (no callback on Zenoh's
    thread) until the node's thread drains them: replies and error replies are counted,
    a closed channel (its query done) is dropped after what it held is read, an open one is
    kept; what the polls got is what the participant is fed."""
    import types

    import zenoh

    from sitl.rover_node import RoverNode

    class Channel:
        def __init__(self, items, closed):
            self.items, self.closed = list(items), closed

        def try_recv(self):
            if self.items:
                return self.items.pop(0)
            if self.closed:
                raise zenoh.ZError("channel is empty and closed")
            return None

    def ok(payload):
        return types.SimpleNamespace(ok=types.SimpleNamespace(
            payload=types.SimpleNamespace(to_bytes=lambda: payload)))

    host = WorldHost(WorldParams(), np.array([0.0, 0.0, 6.2]), np.zeros(3))
    node = RoverNode(host, zenoh.Config(), RoverNodeParams())   # not opened: no session
    done = Channel([ok(b"a"), types.SimpleNamespace(ok=None)], closed=True)
    waiting = Channel([], closed=False)
    node._gets = [done, waiting]
    node._tick_queries, node._replies_before = 2, 0
    assert node.awaiting_replies() == 0          # a reply and an error: both polls answered
    assert list(node._replies) == [b"a"] and node.replies_in == 2 and node.query_errors == 1
    assert node._gets == [waiting]
    waiting.items.append(ok(b"b"))
    waiting.closed = True
    node._drain_replies()
    assert list(node._replies) == [b"a", b"b"] and node._gets == []


def test_inputs_taken_before_the_burst_are_the_ticks_only():
    """Lockstep (``RoverNode.drive_after_burst``): ``take_inputs`` takes the tick's cmd_vel
    before the MAVLink burst and the tick, run after it, takes no more -- a command that
    came meanwhile (the client's answer to this very tick) waits for the next tick, as it
    would have with the whole tick before the burst. Without ``take_inputs`` a tick takes
    everything in."""
    import collections
    import types

    import zenoh

    from sitl.rover_node import RoverNode

    class Ring:
        def __init__(self):
            self.q = collections.deque()

        def put(self, payload):
            self.q.append(types.SimpleNamespace(
                payload=types.SimpleNamespace(to_bytes=lambda: payload), attachment=None))

        def try_recv(self):
            return self.q.popleft() if self.q else None

    host = WorldHost(WorldParams(), np.array([0.0, 0.0, 6.2]), np.zeros(3))
    node = RoverNode(host, zenoh.Config(), RoverNodeParams())   # not opened: no session
    node._sub = ring = Ring()
    ring.put(twist(0.4))
    node.take_inputs(0.0)
    ring.put(twist(0.9))                  # the answer to tick 0, in before the tick runs
    node.tick(0.0)
    assert host.rover_cmd[0] == pytest.approx(0.4)
    assert node.accepted == 1 and len(ring.q) == 1
    node.tick(DT)                         # no take_inputs for this tick: it drains the ring
    assert host.rover_cmd[0] == pytest.approx(0.9)
    assert node.accepted == 2 and not ring.q
    node._sub = None
