"""``skyleash-sitl serve`` end to end: real processes, loopback sockets, unmodified clients.

Every server is ``python -m sitl serve`` started by the test and stopped by PID (SIGTERM, then
SIGKILL) in a ``finally``; ports are chosen free at run time on 127.0.0.1.
"""

from __future__ import annotations

import itertools
import math
import queue
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink
from sitl_mavlink_helpers import Client, dist, free_port, serve, stop

pytestmark = pytest.mark.e2e
VENV_BIN = Path(sys.executable).parent   # mavlogdump.py / mavproxy.py live beside python


def _wait_until(pred, timeout: float, what: str, poll: float = 0.05):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(poll)
    raise AssertionError(f"timed out: {what}")


@pytest.mark.timeout(90)
def test_mavsdk_px4_offboard_flight_and_tlog(tmp_path):
    """MAVSDK-Python 4.x discovers PX4, healthy and armable, arms, takes off, offboard to two
    NED positions within 0.3 m, lands and disarms; the recorded tlog reads back with
    mavlogdump.py."""
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Offboard, PositionNedYaw
    from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry

    port = free_port()
    tlog = tmp_path / "flight.tlog"
    with serve(["--realtime", "--speedup", "2", "--mavlink", f"udpout:127.0.0.1:{port}",
                "--record", str(tlog)], tmp_path / "serve.log") as proc:
        sdk = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(
            mavsdk.ComponentType.GROUND_STATION))
        try:
            assert sdk.add_any_connection(f"udpin://127.0.0.1:{port}") == \
                mavsdk.ConnectionResult.SUCCESS
            system = sdk.first_autopilot(15.0)
            assert system is not None, "no autopilot discovered"
            assert system.autopilot_type() == mavsdk.Autopilot.PX4
            tel, act, off = Telemetry(system), Action(system), Offboard(system)

            def healthy():
                h = tel.health()
                return (h.is_global_position_ok and h.is_home_position_ok
                        and h.is_local_position_ok and h.is_armable)
            _wait_until(healthy, 10, "healthy and armable")
            assert tel.health_all_ok()
            t_arm = time.monotonic()
            act.arm()
            arm_latency = time.monotonic() - t_arm
            _wait_until(tel.armed, 3, "armed in HEARTBEAT")
            act.takeoff()
            _wait_until(lambda: tel.position_velocity_ned().position.down_m < -2.2, 15,
                        "takeoff to MIS_TAKEOFF_ALT")
            pos = tel.position_velocity_ned().position
            off.set_position_ned(PositionNedYaw(pos.north_m, pos.east_m, pos.down_m, 90.0))
            off.start()
            _wait_until(lambda: tel.flight_mode() == FlightMode.OFFBOARD, 3, "OFFBOARD")
            for target in ((2.0, 0.0, -3.0), (0.0, 2.0, -4.0)):
                off.set_position_ned(PositionNedYaw(*target, 90.0))

                def there(target=target):
                    p = tel.position_velocity_ned().position
                    return dist((p.north_m, p.east_m, p.down_m), target) < 0.3
                _wait_until(there, 20, f"reach {target} within 0.3 m")
            assert off.is_active()
            off.stop()
            act.land()
            _wait_until(lambda: not tel.armed(), 30, "land and disarm")
            assert tel.landed_state() == LandedState.ON_GROUND
        finally:
            sdk.destroy()
        assert proc.poll() is None, "server died"
    assert arm_latency < 0.5
    out = subprocess.run([str(VENV_BIN / "mavlogdump.py"), "--types",
                          "HEARTBEAT,COMMAND_LONG,COMMAND_ACK,SET_POSITION_TARGET_LOCAL_NED",
                          str(tlog)], capture_output=True, text=True, timeout=60, check=True)
    lines = out.stdout.splitlines()
    assert any("COMMAND_ACK {command : 400, result : 0" in ln for ln in lines)   # arm
    assert any("COMMAND_ACK {command : 176, result : 0" in ln for ln in lines)   # offboard
    assert sum("SET_POSITION_TARGET_LOCAL_NED" in ln for ln in lines) > 20
    assert any("custom_mode : 393216" in ln for ln in lines)      # OFFBOARD in a HEARTBEAT


def _ardupilot_client(tcp_port: int) -> Client:
    c = Client(tcp_port=tcp_port)
    c.heartbeat()
    c.wait_for(lambda m: m.get_type() == "HEARTBEAT", 5, "first HEARTBEAT")
    return c


@pytest.mark.timeout(60)
def test_ardupilot_pymavlink_client_like_mavproxy(tmp_path):
    """Request streams, GUIDED by number, arm, NAV_TAKEOFF, a position target: the ArduPilot
    answers and the vehicle flies there."""
    port = free_port(socket.SOCK_STREAM)
    with serve(["--realtime", "--speedup", "2", "--autopilot", "ardupilot",
                "--mavlink", f"tcpin:127.0.0.1:{port}"], tmp_path / "serve.log") as proc:
        c = _ardupilot_client(port)
        try:
            hb = c.latest["HEARTBEAT"]
            assert (hb.autopilot, hb.type, hb.custom_mode) == (3, 2, 0)   # STABILIZE
            c.poll(0.5)
            assert "LOCAL_POSITION_NED" not in c.latest      # nothing until asked
            c.send(c.mav.request_data_stream_encode(1, 1, mavlink.MAV_DATA_STREAM_ALL, 4, 1))
            c.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", 3, "streams")
            assert c.command(176, 1, 4).result == 0                        # GUIDED
            c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 4, 3, "GUIDED")
            ack = c.command(22, 0, 0, 0, 0, 0, 0, 3)                       # disarmed: FAILED
            assert ack.result == mavlink.MAV_RESULT_FAILED
            assert c.command(400, 1).result == 0
            c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.base_mode & 128, 3, "armed")
            assert c.command(22, 0, 0, 0, 0, 0, 0, 3).result == 0
            c.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -2.8, 15,
                       "climb to 3 m")
            target = (2.0, 1.0, -3.0)
            end = time.monotonic() + 20
            reached = False
            while time.monotonic() < end and not reached:
                c.send(c.mav.set_position_target_local_ned_encode(
                    0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 3576, *target, 0, 0, 0, 0, 0, 0, 0, 0))
                for m in c.poll(0.25):
                    if m.get_type() == "LOCAL_POSITION_NED" and dist((m.x, m.y, m.z),
                                                                      target) < 0.3:
                        reached = True
            assert reached, "did not reach the GUIDED position target"
        finally:
            c.close()
        assert proc.poll() is None


@pytest.mark.timeout(60)
def test_mavproxy_shows_mode_and_arms(tmp_path):
    """Unmodified MAVProxy (stdin piped, no terminal) against the ArduPilot personality."""
    mavproxy = VENV_BIN / "mavproxy.py"
    if not mavproxy.exists():
        pytest.skip("MAVProxy not installed")
    port = free_port(socket.SOCK_STREAM)
    with serve(["--realtime", "--autopilot", "ardupilot", "--mavlink",
                f"tcpin:127.0.0.1:{port}"], tmp_path / "serve.log"):
        time.sleep(0.5)
        mp = subprocess.Popen([str(mavproxy), "--master", f"tcp:127.0.0.1:{port}"],
                              cwd=tmp_path, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, bufsize=1)
        lines: queue.Queue[str] = queue.Queue()
        seen: list[str] = []
        threading.Thread(target=lambda: [lines.put(ln) for ln in mp.stdout], daemon=True).start()

        def expect(text: str, timeout: float = 20) -> None:
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                try:
                    ln = lines.get(timeout=0.2)
                except queue.Empty:
                    continue
                seen.append(ln)
                if text in ln:
                    return
            raise AssertionError(f"MAVProxy never printed {text!r}; got {seen[-20:]}")
        try:
            expect("online system 1")
            expect("Mode STABILIZE")
            mp.stdin.write("mode GUIDED\n")
            mp.stdin.flush()
            expect("DO_SET_MODE: ACCEPTED")
            expect("Mode GUIDED")
            mp.stdin.write("arm throttle\n")
            mp.stdin.flush()
            expect("COMPONENT_ARM_DISARM: ACCEPTED")
            expect("ARMED")
        finally:
            mp.stdin.close()
            stop(mp)


@pytest.mark.timeout(60)
def test_lockstep_companion_joins_flies_and_is_waited_for(tmp_path):
    """A client that answers every tick drives the world faster than real time and
    deterministically in simulated time; when it goes silent the SITL waits the bounded time,
    logs it and carries on."""
    port = free_port()
    log = tmp_path / "serve.log"
    with serve(["--lockstep", "--lockstep-timeout", "0.5", "--truth-rate", "0",
                "--mavlink", f"udpout:127.0.0.1:{port}"], log) as proc:
        c = Client(udp_port=port)
        try:
            target = (0.0, 0.0, -2.0)

            def answer(m):
                # Echo the tick's stamp: ATTITUDE goes out every tick (100 Hz > tick rate).
                if m.get_type() == "ATTITUDE":
                    c.send(c.mav.set_position_target_local_ned_encode(
                        m.time_boot_ms, 1, 1, 1, 2552, *target, 0, 0, 0, 0, 0, 0, 0, 0))

            def run_for(wall_s: float) -> None:
                end = time.monotonic() + wall_s
                while time.monotonic() < end:
                    for m in c.poll(0.0):
                        answer(m)
            c.wait_for(lambda m: m.get_type() == "ATTITUDE", 10, "telemetry (freewheeling)")
            run_for(1.0)
            c.heartbeat()
            t0_ms = c.latest["ATTITUDE"].time_boot_ms
            c.send(c.mav.command_long_encode(1, 1, 400, 0, 1, *([math.nan] * 6)))
            c.send(c.mav.command_long_encode(1, 1, 176, 0, 1, 6, 0, *([math.nan] * 4)))
            wall0 = time.monotonic()
            run_for(3.0)
            wall = time.monotonic() - wall0
            sim = (c.latest["ATTITUDE"].time_boot_ms - t0_ms) / 1000.0
            hb = c.latest["HEARTBEAT"]
            assert hb.custom_mode == 393216 and hb.base_mode & 128
            lp = c.latest["LOCAL_POSITION_NED"]
            assert dist((lp.x, lp.y, lp.z), target) < 0.3
            assert sim / wall > 1.0, f"lockstep slower than real time: {sim / wall:.2f}"
            # one answer 60 ms late: the longest engaged tick, counted over one period
            c.wait_for(lambda m: m.get_type() == "ATTITUDE", 5, "a tick to answer late")
            time.sleep(0.06)
            answer(c.latest["ATTITUDE"])
            run_for(0.5)
            silent_from = c.latest["ATTITUDE"].time_boot_ms
            c.poll(2.0)                                       # stop answering
            assert proc.poll() is None
            text = log.read_text()
            assert "lockstep: no answer" in text
            assert c.latest["ATTITUDE"].time_boot_ms > silent_from + 500   # carried on
        finally:
            c.close()
    m = re.search(r"longest tick ([\d.]+) ms, (\d+) over 20 ms", log.read_text())
    assert m, "the exit line reports the longest lockstep tick"
    # the late answer's tick at least (no upper bound: a loaded machine may stall a tick
    # longer; the 0.5 s wait that ended lockstep is not an answered tick and not counted)
    assert float(m.group(1)) >= 60.0 and int(m.group(2)) >= 1


@pytest.mark.timeout(30)
def test_udpin_endpoint_survives_bad_input(tmp_path):
    """Garbage datagrams, a NaN setpoint and an unknown command: counted refusals, the process
    keeps answering."""
    port = free_port()
    log = tmp_path / "serve.log"
    with serve(["--realtime", "--mavlink", f"udpin:127.0.0.1:{port}"], log) as proc:
        c = Client(udp_port=free_port())
        c.peer = ("127.0.0.1", port)
        try:
            end = time.monotonic() + 10
            while "HEARTBEAT" not in c.latest:              # the server may still be starting
                assert time.monotonic() < end, "no HEARTBEAT to a udpin peer"
                c.heartbeat()
                c.poll(0.2)
            c.sock.sendto(b"\xfd\x09garbage" * 20, c.peer)
            c.send(c.mav.set_position_target_local_ned_encode(
                0, 1, 1, 1, 2552, math.nan, 0, -3, 0, 0, 0, 0, 0, 0, 0, 0))
            c.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "refused" in m.text, 3,
                       "refusal STATUSTEXT")
            assert c.command(31000).result == mavlink.MAV_RESULT_UNSUPPORTED
            t0 = time.monotonic()
            c.send(c.mav.ping_encode(99, 3, 0, 0))
            c.wait_for(lambda m: m.get_type() == "PING" and m.time_usec == 99, 2, "PING reply")
            assert time.monotonic() - t0 < 0.1
        finally:
            c.close()
        assert proc.poll() is None
    summary = log.read_text()
    assert "refusals" in summary and "bad frames" in summary


@pytest.mark.timeout(60)
def test_truth_to_record_keeps_the_ground_truth_off_the_wire(tmp_path):
    """``--truth-to record``: a client sees the PX4 streams with a gapless sequence and no
    ground truth; the recording has the truth at ``--truth-rate``. Without ``--record`` the
    flag is refused (exit 2, the reason on stderr)."""
    bad = subprocess.run([sys.executable, "-m", "sitl", "serve", "--no-rover", "--truth-to",
                          "record"], capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "--truth-to record needs --record" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "sitl", "serve", "--no-rover", "--cmd-vel-out",
                          "record"], capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "--cmd-vel-out record needs" in bad.stderr
    port = free_port()
    tlog = tmp_path / "quad.tlog"
    with serve(["--realtime", "--speedup", "2", "--no-rover", "--truth-rate", "50",
                "--truth-to", "record", "--mavlink", f"udpout:127.0.0.1:{port}",
                "--record", str(tlog)], tmp_path / "serve.log") as proc:
        c = Client(udp_port=port)
        try:
            c.wait_for(lambda m: m.get_type() == "ATTITUDE", 15, "streams")
            got = c.poll(1.0)
        finally:
            c.close()
        assert proc.poll() is None
    kinds = {m.get_type() for m in got}
    assert "ATTITUDE" in kinds and not kinds & {"DEBUG_VECT", "NAMED_VALUE_FLOAT"}
    seqs = [m.get_seq() for m in got if m.get_srcComponent() == 1]
    assert len(seqs) > 100 and all((b - a) % 256 == 1 for a, b in itertools.pairwise(seqs))
    from protocols.mavlink.codec import Frame
    from protocols.mavlink.tlog import TlogReader
    names = [e.item.msg.name for e in TlogReader().read_all(tlog.read_bytes())
             if isinstance(e.item, Frame) and e.item.msg.get_type() == "DEBUG_VECT"]
    assert names.count("TETHER_F") > 50 and names.count("ROVER") == names.count("TETHER_F")
