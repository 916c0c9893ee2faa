"""The SITL rover over real Zenoh sockets, seen from a plain Zenoh session.

The observing side uses no skyleash code: only ``zenoh``, ``rosbags`` and ``struct``.  Keys, type
hashes and the rmw_zenoh attachment are built here from the published conventions
(``../shared/reference/tether-ros-zenoh.md`` §3), so a mismatch between the rover and a real
ROS 2 peer would show.  The rover is ``python -m sitl rover`` in a child process on a free
loopback port, stopped by its PID; the last test runs a RoverNode in process on a caller-owned
session with a manual clock, as ``skyleash-sitl serve`` will.

Oracles: the commanded speed and heading (ENU: forward at yaw ψ moves along (cos ψ, sin ψ));
the plant's speed loop (V → V_c·(1 − e^(−2 t))); the cmd_vel timeout (0.5 s, ticks of 20 ms);
the message counts of a run of known simulated length (50 Hz odom, 10 Hz range).
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

pytestmark = pytest.mark.e2e

TS = get_typestore(Stores.ROS2_JAZZY)
TWIST = "geometry_msgs/msg/Twist"
ODOM = "nav_msgs/msg/Odometry"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
ROOT = Path(__file__).resolve().parents[1]
TICK_S = 0.02


def rmw_key(topic: str, typename: str) -> str:
    pkg, kind, name = typename.split("/")
    return f"0/{topic}/{pkg}::{kind}::dds_::{name}_/{TS.hash_rihs01(typename)}"


KEYS = {
    "bridge": {"cmd_vel": "cmd_vel", "odom": "odom", "cmd_vel_out": "cmd_vel_out"},
    "rmw_zenoh": {"cmd_vel": rmw_key("cmd_vel", TWIST), "odom": rmw_key("odom", ODOM),
                  "cmd_vel_out": rmw_key("cmd_vel_out", TWIST_STAMPED)},
}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def twist_cdr(v: float, w: float) -> bytes:
    V3 = TS.types["geometry_msgs/msg/Vector3"]
    msg = TS.types[TWIST](linear=V3(x=v, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=w))
    return bytes(TS.serialize_cdr(msg, TWIST))


def rmw_attachment(seq: int) -> bytes:
    return struct.pack("<qqB", seq, time.time_ns(), 16) + b"test-publisher!!"


class Rover:
    """``python -m sitl rover`` on a free port; stopped by PID."""

    def __init__(self, tmp_path: Path, *args: str) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.log = tmp_path / f"rover-{self.port}.log"
        with open(self.log, "wb") as f:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "sitl", "rover", "--zenoh-listen", self.endpoint, *args],
                cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, sig)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=5)
            raise

    def output(self) -> str:
        return self.log.read_text(errors="replace")


def wait_listening(port: int, timeout: float = 20.0) -> None:
    """Until the rover accepts TCP on ``port``: a Zenoh peer that connects before that waits
    for its ~1 s reconnect period, during which the rover already runs."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.01)
    raise AssertionError(f"nothing listens on 127.0.0.1:{port}")


def plain_session(endpoint: str) -> zenoh.Session:
    wait_listening(int(endpoint.rsplit(":", 1)[1]))
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", "[]")
    c.insert_json5("connect/endpoints", f'["{endpoint}"]')
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


class Inbox:
    """Samples of one key with their wall-clock arrival (a test may use a callback)."""

    def __init__(self, session: zenoh.Session, key: str, typename: str) -> None:
        self.items: list[tuple[float, object, bytes | None]] = []
        self._lock = threading.Lock()
        self._typename = typename
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        msg = TS.deserialize_cdr(sample.payload.to_bytes(), self._typename)
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self._lock:
            self.items.append((time.monotonic(), msg, att))

    def snapshot(self) -> list[tuple[float, object, bytes | None]]:
        with self._lock:
            return list(self.items)

    def wait(self, pred, timeout: float, after: float = -math.inf
             ) -> tuple[float, object, bytes | None]:
        """The first sample arrived after ``after`` (monotonic) that satisfies ``pred``."""
        end = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < end:
            items = self.snapshot()
            for item in items[seen:]:
                if item[0] > after and pred(item[1]):
                    return item
            seen = len(items)
            time.sleep(0.002)
        raise AssertionError(f"no matching sample within {timeout} s ({seen} seen)")


def wait_for_odom(rover: Rover, inbox: Inbox, timeout: float = 20.0):
    try:
        return inbox.wait(lambda m: True, timeout)
    except AssertionError:
        rover.stop()
        raise AssertionError("no odom from the rover:\n" + rover.output()) from None


@pytest.mark.timeout(60)
@pytest.mark.parametrize("style", ["bridge", "rmw_zenoh"])
def test_plain_session_drives_the_rover_and_it_stops(tmp_path, style):
    yaw0 = math.pi / 2   # facing north: forward must be +y in ENU
    rover = Rover(tmp_path, "--key-style", style, "--start-pose", "1.0", "-2.0", str(yaw0))
    keys = KEYS[style]
    session = None
    try:
        session = plain_session(rover.endpoint)
        odom = Inbox(session, keys["odom"], ODOM)
        out = Inbox(session, keys["cmd_vel_out"], TWIST_STAMPED)
        _, first, first_att = wait_for_odom(rover, odom)
        assert (first.header.frame_id, first.child_frame_id) == ("odom", "base_link")
        assert (first.pose.pose.position.x, first.pose.pose.position.y) == pytest.approx(
            (1.0, -2.0), abs=1e-9)
        q = first.pose.pose.orientation
        assert 2 * math.atan2(q.z, q.w) == pytest.approx(yaw0, abs=1e-9)
        assert first.pose.covariance.shape == (36,) and np.isfinite(first.pose.covariance).all()
        if style == "rmw_zenoh":
            assert first_att is not None and len(first_att) == 33 and first_att[16] == 16
        else:
            assert first_att is None

        pub = session.declare_publisher(keys["cmd_vel"], encoding=zenoh.Encoding.APPLICATION_CDR,
                                        express=True,
                                        congestion_control=zenoh.CongestionControl.DROP)
        seq = 0

        def put(v: float, w: float, with_attachment: bool = True) -> None:
            nonlocal seq
            seq += 1
            if style == "rmw_zenoh" and with_attachment:
                pub.put(twist_cdr(v, w), attachment=rmw_attachment(seq))
            else:
                pub.put(twist_cdr(v, w))

        if style == "rmw_zenoh":
            # As a real rmw_zenoh subscriber does, samples without the attachment are dropped.
            for _ in range(10):
                put(0.5, 0.0, with_attachment=False)
                time.sleep(0.02)
            time.sleep(0.1)
            assert all(m.twist.linear.x == 0.0 for _, m, _ in out.snapshot())

        v_c, drive_s = 0.5, 3.0
        t_first_put = time.monotonic()
        put(v_c, 0.0)
        t_last_put = t_first_put
        max_gap = 0.0
        while time.monotonic() - t_first_put < drive_s:
            time.sleep(0.05)   # 20 Hz, as recommended for diff_drive_controller
            put(v_c, 0.0)
            now = time.monotonic()
            max_gap, t_last_put = max(max_gap, now - t_last_put), now
        if max_gap > 0.4:   # the rover rightly stopped (0.5 s deadline): nothing to check
            pytest.skip(f"this test's own 20 Hz publisher stalled {max_gap:.2f} s (the "
                        "machine, not the rover): the drive was not continuous")
        t_cmd_seen, _, _ = out.wait(lambda m: m.twist.linear.x == v_c, 1.0, t_first_put)
        t_moving, _, _ = odom.wait(lambda m: m.twist.twist.linear.x > 0.0, 1.0, t_first_put)

        # Silence: the applied command drops to zero 0.5 s + one tick after the last put.
        t_zero, _, _ = out.wait(lambda m: m.twist.linear.x == 0.0, 2.0, t_cmd_seen)
        stop_delay = t_zero - t_last_put
        time.sleep(2.6)   # the body decelerates with the plant's speed loop, τ = 0.5 s
        samples = odom.snapshot()

        pos = np.array([[m.pose.pose.position.x, m.pose.pose.position.y] for _, m, _ in samples])
        speed = np.array([m.twist.twist.linear.x for _, m, _ in samples])
        stamps = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
                           for _, m, _ in samples])
        i_peak = int(np.argmax(speed))
        # Direction: straight north (ENU +y), no drift in x.
        d = pos[i_peak] - pos[0]
        assert d[1] > 1.0 and abs(d[0]) < 1e-6
        # Speed: after ~3 s of command the plant is at V_c·(1 − e^(−6)) ≈ 0.4988 m/s, and the
        # positions agree with the reported speed.
        assert speed[i_peak] == pytest.approx(v_c, rel=0.01)
        j = i_peak - 10
        v_from_pos = np.linalg.norm(pos[i_peak] - pos[j]) / (stamps[i_peak] - stamps[j])
        assert v_from_pos == pytest.approx(speed[j:i_peak + 1].mean(), rel=0.01)
        # Stop: the wheel command is zero within 0.5 s + one tick (+ scheduling slack on a
        # loaded 2-core CI box); then the body is at rest.
        assert 0.5 - 0.05 < stop_delay < 0.5 + TICK_S + 0.1, stop_delay
        assert abs(speed[-1]) < 0.01
        print(f"\n[{style}] cmd_vel→cmd_vel_out {1e3 * (t_cmd_seen - t_first_put):.1f} ms, "
              f"cmd_vel→odom moving {1e3 * (t_moving - t_first_put):.1f} ms, "
              f"stop after silence {1e3 * stop_delay:.1f} ms, final speed {speed[-1]:.4f} m/s")
    finally:
        if session is not None:
            session.close()
        assert rover.stop() == 0, rover.output()


@pytest.mark.timeout(40)
def test_liveliness_token_appears_and_disappears(tmp_path):
    rover = Rover(tmp_path)
    session = None
    try:
        session = plain_session(rover.endpoint)
        events: list[tuple[float, str, str]] = []
        lock = threading.Lock()

        def on(sample: zenoh.Sample) -> None:
            with lock:
                events.append((time.monotonic(), str(sample.kind), str(sample.key_expr)))

        sub = session.liveliness().declare_subscriber("**", on, history=True)
        end = time.monotonic() + 20
        while time.monotonic() < end and not any("PUT" in k for _, k, _ in events):
            time.sleep(0.01)
        assert any("PUT" in k and key == "alive" for _, k, key in events), rover.output()
        t_stop = time.monotonic()
        assert rover.stop(signal.SIGTERM) == 0
        end = time.monotonic() + 5
        while time.monotonic() < end and not any("DELETE" in k for _, k, _ in events):
            time.sleep(0.005)
        gone = [t for t, k, key in events if "DELETE" in k and key == "alive"]
        assert gone, events
        print(f"\nliveliness DELETE {1e3 * (gone[0] - t_stop):.1f} ms after SIGTERM")
        sub.undeclare()
    finally:
        if session is not None:
            session.close()
        rover.stop()


@pytest.mark.timeout(60)
def test_record_writes_a_readable_rosbag2(tmp_path):
    bag = tmp_path / "bag"
    duration_s = 6.0
    rover = Rover(tmp_path, "--record", str(bag), "--duration", str(duration_s), "--speedup", "3",
                  "--clock", "sim")
    session = None
    n_sent = 20
    try:
        session = plain_session(rover.endpoint)
        odom = Inbox(session, "odom", ODOM)
        wait_for_odom(rover, odom)
        pub = session.declare_publisher("cmd_vel")
        for _ in range(n_sent):
            pub.put(twist_cdr(0.3, 0.1))
            time.sleep(0.02)
        pub.put(b"not a twist")   # rejected, so not recorded
        assert rover.proc.wait(timeout=30) == 0, rover.output()
    finally:
        if session is not None:
            session.close()
        rover.stop()
    n_ticks = round(duration_s / TICK_S) + 1
    expected = {"/odom": (ODOM, n_ticks), "/cmd_vel_out": (TWIST_STAMPED, n_ticks),
                "/obstacle_range": ("sensor_msgs/msg/Range", round(duration_s * 10) + 1),
                "/cmd_vel": (TWIST, n_sent)}
    with Reader(bag) as reader:
        got = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        assert got == expected
        assert [f.suffix for f in bag.iterdir() if f.name != "metadata.yaml"] == [".mcap"]
        meta = (bag / "metadata.yaml").read_text()
        assert "storage_identifier: mcap" in meta and "version: 9" in meta
        assert all(c.ext.offered_qos_profiles for c in reader.connections)
        last_t = -1
        for conn, t_ns, raw in reader.messages():
            msg = TS.deserialize_cdr(raw, conn.msgtype)
            if conn.topic == "/odom":
                assert t_ns == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
                assert t_ns > last_t
                last_t = t_ns
        assert last_t == round(duration_s * 1e9)


@contextlib.contextmanager
def _lockstep_node(**node_kw: Any) -> Iterator[tuple[Any, Any, zenoh.Session, zenoh.Session]]:
    """A RoverNode on a session the caller owns (the serve integration path, in process),
    a plain client session connected to it; (host, node, client, shared), closed after."""
    from companion import zenoh_config
    from companion.core.params import WorldParams
    from sitl.host import WorldHost
    from sitl.rover_node import RoverNode

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    conf = zenoh_config.build_config(zenoh_config.ZenohOptions(listen=(endpoint,)), [])
    host = WorldHost(WorldParams(), np.array([0.0, 0.0, 6.2]), np.zeros(3))
    shared = zenoh.open(conf)
    client = None
    try:
        node = RoverNode(host, shared, **node_kw).open()
        client = plain_session(endpoint)
        yield host, node, client, shared
    finally:
        if client is not None:
            client.close()
        shared.close()


@pytest.mark.timeout(30)
def test_lockstep_node_on_a_shared_session_stops_exactly_on_the_deadline():
    """The serve integration path, in process: a RoverNode on a session the caller owns,
    ticked with a manual simulated clock (lockstep).  Over real sockets the wheel command goes
    to zero exactly 0.5 s (simulated) after the tick that took in the last command, and
    closing the node leaves the caller's session open."""
    with _lockstep_node() as (host, node, client, shared):
        odom = Inbox(client, "odom", ODOM)
        pub = client.declare_publisher("cmd_vel")
        t, k = 0.0, 0
        took_at = None
        while took_at is None:
            assert k < 500, "cmd_vel never arrived"
            if k % 5 == 0:
                pub.put(twist_cdr(0.4, 0.0))
            time.sleep(0.004)   # let the sample cross the socket
            node.tick(t)
            if host.rover_cmd[0] == 0.4:
                took_at = t
            host.advance(TICK_S)
            k += 1
            t = k * TICK_S
        # Silence from here on; tick as fast as we like (lockstep).
        zero_at = None
        for _ in range(40):
            node.tick(t)
            if zero_at is None and host.rover_cmd[0] == 0.0:
                zero_at = t
            host.advance(TICK_S)
            k += 1
            t = k * TICK_S
        assert zero_at == pytest.approx(took_at + 0.5, abs=1e-9)
        odom.wait(lambda m: m.twist.twist.linear.x > 0.0, 2.0)
        node.close()
        assert node.session is None
        shared.put("still/open", b"x")   # the caller's session survives the node
        assert node.accepted >= 1 and node.rejected == {}


@pytest.mark.timeout(30)
def test_cmd_vel_out_kept_off_the_wire_is_recorded(tmp_path):
    """``cmd_vel_out_on_wire=False`` (serve ``--cmd-vel-out record``): the applied command
    goes into the bag, a tick each, and not onto Zenoh, where odometry still flows."""
    from sitl.rover_node import RoverNode

    with pytest.raises(ValueError, match="record_dir"):
        RoverNode(None, zenoh.Config(), cmd_vel_out_on_wire=False)   # type: ignore[arg-type]
    bag = tmp_path / "bag"
    with _lockstep_node(record_dir=bag, cmd_vel_out_on_wire=False) as (host, node, client, _):
        odom = Inbox(client, "odom", ODOM)
        out = Inbox(client, "cmd_vel_out", TWIST_STAMPED)
        n_ticks = 0
        for k in range(400):
            node.tick(k * TICK_S)
            host.advance(TICK_S)
            n_ticks += 1
            time.sleep(0.002)
            if odom.snapshot() and k > 50:
                break
        time.sleep(0.2)   # anything in flight arrives
        assert odom.snapshot() and not out.snapshot()
        node.close()
    with Reader(bag) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts["/cmd_vel_out"] == n_ticks and counts["/odom"] == n_ticks


@pytest.mark.timeout(30)
def test_lockstep_node_awaits_the_cmd_vel_of_a_commander_that_answers_every_tick():
    """awaiting_cmd_vel (the serve loop's wait before the next tick): 0 until a commander has
    sent a cmd_vel every tick, then 1 until the tick's command has come, and 0 again for a
    tick without one (a commander that stopped is not waited for)."""
    with _lockstep_node() as (host, node, client, _shared):
        pub = client.declare_publisher("cmd_vel")

        def arrived(within_s: float = 2.0) -> bool:
            until = time.monotonic() + within_s
            while time.monotonic() < until:
                if node.awaiting_cmd_vel() == 0:
                    return True
                time.sleep(0.001)
            return False

        assert node.awaiting_cmd_vel() == 0          # nobody has commanded yet
        t = 0.0
        for k in range(5):                            # a command a tick
            pub.put(twist_cdr(0.3, 0.0))
            if k > 0:
                assert arrived(), k                   # waited for, and it came
            else:
                time.sleep(0.05)
            node.tick(t)
            assert host.rover_cmd[0] == pytest.approx(0.3)
            host.advance(TICK_S)
            t += TICK_S
        assert node.awaiting_cmd_vel() == 1           # the next tick's has not come yet
        node.tick(t)                                  # a tick without one
        assert node.awaiting_cmd_vel() == 0           # ... then it is not waited for
