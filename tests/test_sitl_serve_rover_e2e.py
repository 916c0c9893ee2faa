"""``skyleash-sitl serve`` puts both vehicles of one world on the wire: the quad on MAVLink and
the rover on Zenoh. A plain MAVLink client and a plain Zenoh session (no skyleash code on the
Zenoh side: zenoh + rosbags only) talk to the same process."""

from __future__ import annotations

import socket
import time

import pytest
import zenoh
from rosbags.typesys import Stores, get_typestore
from sitl_mavlink_helpers import Client, free_port, serve

pytestmark = pytest.mark.e2e
TS = get_typestore(Stores.ROS2_JAZZY)


def _session(endpoint: str) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", "[]")
    c.insert_json5("connect/endpoints", f'["{endpoint}"]')
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


def _twist(v: float, w: float) -> bytes:
    t = TS.types["geometry_msgs/msg/Twist"]
    v3 = TS.types["geometry_msgs/msg/Vector3"]
    return bytes(TS.serialize_cdr(t(linear=v3(x=v, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=w)),
                                  "geometry_msgs/msg/Twist"))


@pytest.mark.timeout(90)
def test_serve_puts_quad_on_mavlink_and_rover_on_zenoh(tmp_path):
    udp = free_port()
    zport = free_port(socket.SOCK_STREAM)
    endpoint = f"tcp/127.0.0.1:{zport}"
    args = ["--realtime", "--mavlink", f"udpout:127.0.0.1:{udp}", "--zenoh-listen", endpoint,
            "--rover-start", "0,0,0"]
    client = Client(udp_port=udp)
    odom: list[object] = []
    with serve(args, tmp_path / "serve.log") as proc:
        try:
            deadline = time.monotonic() + 30
            while "HEARTBEAT" not in client.latest and time.monotonic() < deadline:
                client.poll(0.2)
            assert client.latest["HEARTBEAT"].autopilot == 12   # PX4 personality
            while True:
                with socket.socket() as s:
                    if s.connect_ex(("127.0.0.1", zport)) == 0:
                        break
                assert proc.poll() is None and time.monotonic() < deadline, \
                    (tmp_path / "serve.log").read_text()
                time.sleep(0.05)
            with _session(endpoint) as z:
                sub = z.declare_subscriber("odom", lambda s: odom.append(
                    TS.deserialize_cdr(s.payload.to_bytes(), "nav_msgs/msg/Odometry")))
                pub = z.declare_publisher("cmd_vel")
                while not odom and time.monotonic() < deadline:
                    time.sleep(0.05)
                assert odom, (tmp_path / "serve.log").read_text()
                x0 = odom[-1].pose.pose.position.x
                t_end = time.monotonic() + 3.0
                while time.monotonic() < t_end:   # 0.5 m/s forward, facing +x (east)
                    pub.put(_twist(0.5, 0.0))
                    client.poll(0.05)             # the quad's stream keeps flowing
                x1 = odom[-1].pose.pose.position.x
                sub.undeclare()
            assert 0.8 < x1 - x0 < 1.6, (x0, x1)   # ≈ 3 s × 0.5 m/s less the speed lag
            assert "LOCAL_POSITION_NED" in client.latest
        finally:
            client.close()
