"""``skyleash-sitl serve --record FILE.tlog --rover-record DIR``: the files open in the standard
tools — pymavlink's ``mavlogdump.py`` for the tlog, rosbags' ``Reader`` for the MCAP bag —
and in :func:`sitl.traces.load_trace` as one merged, time-ordered view.

The server is a process this test starts (ports free at run time on 127.0.0.1) and that ends
by itself after ``--duration``; it is stopped by PID if it does not.
"""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest
from sitl_mavlink_helpers import Client, free_port, serve

from protocols import traces as pt
from sitl import traces as st

pytestmark = pytest.mark.e2e
VENV_BIN = Path(sys.executable).parent


@pytest.mark.timeout(60)
def test_serve_record_opens_in_mavlogdump_and_rosbags(tmp_path):
    from rosbags.rosbag2 import Reader

    port = free_port()
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    tlog, bag = run_dir / "quad.tlog", run_dir / "rover"
    args = ["--realtime", "--speedup", "2", "--duration", "6",
            "--mavlink", f"udpout:127.0.0.1:{port}", "--record", str(tlog),
            "--rover-record", str(bag),
            "--zenoh-listen", f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"]
    client = Client(udp_port=port)
    try:
        with serve(args, tmp_path / "serve.log") as proc:
            client.wait_for(lambda m: m.get_type() == "HEARTBEAT", 20, "first HEARTBEAT")
            client.heartbeat()
            ack = client.command(400, 1.0, timeout=5)
            assert ack.result == 0
            proc.wait(30)
            assert proc.returncode == 0, (tmp_path / "serve.log").read_text()[-2000:]
    finally:
        client.close()
    out = subprocess.run([str(VENV_BIN / "mavlogdump.py"), "--types",
                          "HEARTBEAT,COMMAND_LONG,COMMAND_ACK", str(tlog)],
                         capture_output=True, text=True, timeout=60, check=True)
    lines = out.stdout.splitlines()
    assert any("COMMAND_LONG {target_system : 1, target_component : 1, command : 400" in ln
               for ln in lines)
    assert any("COMMAND_ACK {command : 400, result : 0" in ln for ln in lines)
    assert sum("HEARTBEAT" in ln for ln in lines) >= 3
    with Reader(bag) as reader:
        topics = {c.topic: c.msgcount for c in reader.connections}
        assert reader.message_count == sum(topics.values()) > 0
    assert topics["/odom"] > 10 and topics["/cmd_vel_out"] > 10
    trace = st.load_trace(run_dir)   # the tlog and the bag, merged in time
    chans = {r.channel for r in trace.records}
    assert pt.MAVLINK in chans and "/odom" in chans
    assert trace.tlog_stats is not None and trace.tlog_stats.bad_frames == 0
