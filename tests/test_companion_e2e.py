"""``skyleash-companion`` end to end: real processes on loopback, stopped by PID.

- against ``skyleash-sitl serve`` (its rover on Zenoh in the same world), PX4 and ArduPilot:
  the companion arms, takes off, enters OFFBOARD / GUIDED, flies the mission's circle, and on
  SIGINT leaves the quad in the hold mode and the rover stopped, exit 0;
- killing the SITL's MAVLink side (serve ``--no-rover``; the rover is ``skyleash-sitl rover``):
  the companion commands the rover to zero within 0.5 s + one tick;
- killing the rover node: the companion puts the quad in its hold mode within 1 s + one tick.

Timing is measured on two clocks the processes share: the system-wide monotonic clock (the
companion logs ``t_wall=time.monotonic()`` with every state change) and the wall clock (tlog
timestamps). The test's Zenoh session sees the companion's cmd_vel directly.
"""

from __future__ import annotations

import math
import os
import re
import signal
import socket
import threading
import time
from pathlib import Path

import pytest
from sitl_mavlink_helpers import circle_scenario, free_port, process, wait_log

from protocols import ros2
from protocols.mavlink.tlog import TlogReader

pytestmark = pytest.mark.e2e
ROOT = Path(__file__).resolve().parents[1]
TICK_S = 0.02
SCENARIO = circle_scenario('e2e-circle', 60.0)


class CmdVelTap:
    """A plain Zenoh session that records every cmd_vel sample (monotonic time, v, w)."""

    def __init__(self, *endpoints: str) -> None:
        import zenoh
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
        conf.insert_json5("connect/endpoints", str(list(endpoints)).replace("'", '"'))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.samples: list[tuple[float, float, float]] = []
        self._lock = threading.Lock()
        self.session = zenoh.open(conf)
        self.sub = self.session.declare_subscriber("cmd_vel", self._on)

    def _on(self, sample) -> None:
        t = ros2.decode_twist(sample.payload.to_bytes())
        with self._lock:
            self.samples.append((time.monotonic(), t.linear_flu_m_s[0], t.angular_flu_rad_s[2]))

    def after(self, t0: float) -> list[tuple[float, float, float]]:
        with self._lock:
            return [s for s in self.samples if s[0] >= t0]

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def read_tlog(path: Path):
    return [(e.timestamp_us / 1e6, e.item.header.compid, e.item.msg)
            for e in TlogReader().read_all(path.read_bytes()) if hasattr(e.item, "msg")]


def companion_args(mavlink: str, zenoh_port: int, listen_port: int, scen: Path, tlog: Path,
                   *extra: str) -> list[str]:
    return ["-m", "companion", "--mavlink", mavlink, "--zenoh", f"tcp/127.0.0.1:{zenoh_port}",
            "--zenoh-listen", f"tcp/127.0.0.1:{listen_port}", "--scenario", str(scen),
            "--takeoff", "6.2", "--record", str(tlog), *extra]


def lockstep_pair(autopilot: str) -> tuple[int, int, list[str], str]:
    """Free ports and the serve command for a lockstep SITL of ``autopilot`` (PX4: UDP as PX4
    SITL, ArduPilot: TCP as ArduPilot SITL): (Zenoh port, companion's Zenoh port, serve args,
    the companion's MAVLink URL)."""
    zport, cport = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    if autopilot == "px4":
        mport = free_port()
        serve_ep, comp_ep = f"udpout:127.0.0.1:{mport}", f"udpin:127.0.0.1:{mport}"
    else:
        mport = free_port(socket.SOCK_STREAM)
        serve_ep, comp_ep = f"tcpin:127.0.0.1:{mport}", f"tcp:127.0.0.1:{mport}"
    serve = ["-m", "sitl", "serve", "--lockstep", "--autopilot", autopilot, "--mavlink",
             serve_ep, "--rover-start", "0,0,0", "--zenoh-listen", f"tcp/127.0.0.1:{zport}"]
    return zport, cport, serve, comp_ep


HOLD = {"px4": (4 << 16) | (3 << 24), "ardupilot": 5}        # AUTO.LOITER, LOITER
CONTROL = {"px4": 6 << 16, "ardupilot": 4}                   # OFFBOARD, GUIDED


@pytest.mark.timeout(120)
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_flies_the_mission_and_sigint_leaves_hold_and_rover_stopped(tmp_path, autopilot):
    scen = tmp_path / "scen.toml"
    scen.write_text(SCENARIO)
    zport, cport, serve, comp_ep = lockstep_pair(autopilot)
    tlog = tmp_path / "companion.tlog"
    clog = tmp_path / "companion.log"
    with process(serve, tmp_path / "serve.log") as sp:
        time.sleep(1.0)
        tap = CmdVelTap(f"tcp/127.0.0.1:{zport}", f"tcp/127.0.0.1:{cport}")
        try:
            with process(companion_args(comp_ep, zport, cport, scen, tlog, "--lockstep"),
                         clog) as cp:
                wait_log(clog, r"to=ACTIVE", 60, cp)
                wait_log(clog, r"event=status state=ACTIVE .*mission_t=(1[2-9]|[2-9]\d)\.", 60,
                         cp)
                t_int = time.monotonic()
                os.kill(cp.pid, signal.SIGINT)
                assert cp.wait(10) == 0
            assert sp.poll() is None, "serve died"
        finally:
            tap.close()
    log = clog.read_text()
    assert "to=STOPPED cause=SHUTDOWN" in log and "reason='SIGINT'" in log
    rows = read_tlog(tlog)
    ours = [m for _, c, m in rows if c == 191]
    theirs = [(t, m) for t, c, m in rows if c == 1]
    # modes seen in the autopilot's HEARTBEATs: the control mode, then the hold mode at the end
    modes = [m.custom_mode for _, m in theirs if m.get_type() == "HEARTBEAT"]
    assert CONTROL[autopilot] in modes and modes[-1] == HOLD[autopilot]
    assert any(m.get_type() == "COMMAND_ACK" and m.command == 176 and m.result == 0
               for _, m in theirs)
    # flew the setpoints: position vs the latest setpoint sent, from the last control-mode
    # request (STREAMING -> ACTIVE; ArduPilot's first GUIDED request precedes the takeoff)
    want = {"px4": 6.0, "ardupilot": 4.0}[autopilot]
    start = max(i for i, (_t, c, m) in enumerate(rows) if c == 191
                and m.get_type() == "COMMAND_LONG" and m.command == 176 and m.param2 == want)
    sp, errs, mode = None, [], None
    for _t, c, m in rows[start:]:
        k = m.get_type()
        if c == 191 and k == "SET_POSITION_TARGET_LOCAL_NED":
            sp = (m.x, m.y, m.z)
        elif c == 1 and k == "HEARTBEAT":
            mode = m.custom_mode
        elif c == 1 and k == "LOCAL_POSITION_NED" and sp is not None and mode == CONTROL[
                autopilot]:
            errs.append(math.dist((m.x, m.y, m.z), sp))
    assert len(errs) > 100
    rms = math.sqrt(sum(e * e for e in errs) / len(errs))
    assert rms < 0.35, f"tracking RMS {rms:.3f} m"
    assert sum(1 for m in ours if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED") > 500
    # the rover followed (non-zero commands) and was stopped last
    moving = [s for s in tap.samples if abs(s[1]) > 0.05]
    assert moving, "the rover was never commanded"
    after = tap.after(t_int)
    assert after and after[-1][1:] == (0.0, 0.0)
    print(f"\n{autopilot}: tracking RMS {rms:.3f} m over {len(errs)} samples; "
          + re.search(r"compute median.*", log).group(0))


def _kill_setup(tmp_path):
    scen = tmp_path / "scen.toml"
    scen.write_text(SCENARIO)
    zport, cport, mport = (free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM),
                           free_port())
    serve = ["-m", "sitl", "serve", "--lockstep", "--no-rover", "--mavlink",
             f"udpout:127.0.0.1:{mport}", "--rover-start", "0,1,0"]
    rover = ["-m", "sitl", "rover", "--scenario", str(scen), "--zenoh-listen",
             f"tcp/127.0.0.1:{zport}"]
    comp = companion_args(f"udpin:127.0.0.1:{mport}", zport, cport, scen,
                          tmp_path / "companion.tlog")
    return serve, rover, comp, zport, cport


@pytest.mark.timeout(90)
def test_killing_the_mavlink_side_stops_the_rover_within_half_a_second(tmp_path):
    serve, rover, comp, zport, cport = _kill_setup(tmp_path)
    clog = tmp_path / "companion.log"
    with process(rover, tmp_path / "rover.log"), process(serve, tmp_path / "serve.log") as sp:
        time.sleep(1.0)
        tap = CmdVelTap(f"tcp/127.0.0.1:{zport}", f"tcp/127.0.0.1:{cport}")
        try:
            with process(comp, clog) as cp:
                wait_log(clog, r"to=ACTIVE", 60, cp)
                time.sleep(3.0)
                assert any(abs(s[1]) > 0.05 for s in tap.after(time.monotonic() - 1.0)), \
                    "rover not commanded before the kill"
                t_kill = time.monotonic()
                os.kill(sp.pid, signal.SIGKILL)
                sp.wait(5)
                m = wait_log(clog, r"to=HOLD cause=QUAD_LINK_LOST reason='([^']*)' "
                             r"t_wall=([\d.]+)", 5, cp)
                time.sleep(0.3)
                assert cp.poll() is None
        finally:
            tap.close()
    zeros = [s for s in tap.after(t_kill) if s[1:] == (0.0, 0.0)]
    assert zeros, "no zero cmd_vel after the kill"
    react = zeros[0][0] - t_kill
    hold = float(m.group(2)) - t_kill
    print(f"\nMAVLink killed: HOLD after {1e3 * hold:.0f} ms ({m.group(1)}), first zero cmd_vel "
          f"after {1e3 * react:.0f} ms")
    # The watchdog counts from the last telemetry *received*, which can precede the kill by a
    # few ticks (measured: up to 33 ms); the lower bound only shows it was this watchdog.
    # 30 ms on top of 0.5 s + one tick: loopback delivery and scheduling on 2 loaded cores.
    assert 0.4 <= hold <= 0.5 + TICK_S + 0.03
    assert react <= 0.5 + TICK_S + 0.03


@pytest.mark.timeout(90)
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGSTOP], ids=["SIGKILL", "SIGSTOP"])
def test_killing_the_rover_node_holds_the_quad_within_a_second(tmp_path, sig):
    """SIGKILL: the OS closes the socket, the liveliness token goes at once. SIGSTOP (a frozen
    rover, a radio out of range): no FIN, so odometry age (1 s) or the 1 s Zenoh lease."""
    serve, rover, comp, _, _ = _kill_setup(tmp_path)
    clog, tlog = tmp_path / "companion.log", tmp_path / "companion.tlog"
    with process(serve, tmp_path / "serve.log") as sp, \
            process(rover, tmp_path / "rover.log") as rp:
        time.sleep(1.0)
        with process(comp, clog) as cp:
            wait_log(clog, r"to=ACTIVE", 60, cp)
            time.sleep(2.0)
            t_kill, t_kill_wall = time.monotonic(), time.time()
            os.kill(rp.pid, sig)
            try:
                m = wait_log(clog, r"to=HOLD cause=ROVER_LINK_LOST reason='([^']*)' "
                             r"t_wall=([\d.]+)", 5, cp)
                time.sleep(0.5)
            finally:
                if sig == signal.SIGSTOP:
                    os.kill(rp.pid, signal.SIGCONT)
            assert sp.poll() is None and cp.poll() is None
    hold = float(m.group(2)) - t_kill
    rows = read_tlog(tlog)
    cmd = [t for t, c, msg in rows if c == 191 and t >= t_kill_wall
           and msg.get_type() == "COMMAND_LONG" and msg.command == 176
           and (msg.param2, msg.param3) == (4.0, 3.0)]
    hb = [t for t, c, msg in rows if c == 1 and t >= t_kill_wall
          and msg.get_type() == "HEARTBEAT" and msg.custom_mode == HOLD["px4"]]
    assert cmd and hb
    print(f"\nrover {sig.name}: HOLD after {1e3 * hold:.0f} ms ({m.group(1)}); AUTO.LOITER "
          f"command after {1e3 * (cmd[0] - t_kill_wall):.0f} ms, in HEARTBEAT after "
          f"{1e3 * (hb[0] - t_kill_wall):.0f} ms")
    assert hold <= 1.0 + TICK_S
    assert hb[0] - t_kill_wall <= 1.0 + TICK_S + 0.03


LAND_SCENARIO = circle_scenario("e2e-circle", 8.0)
LANDED = {"px4": 1, "ardupilot": 1}   # EXTENDED_SYS_STATE MAV_LANDED_STATE_ON_GROUND


@pytest.mark.timeout(150)
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_land_at_the_mission_end_exits_on_the_ground_disarmed(tmp_path, autopilot):
    """``--land``: after the mission the companion sends NAV_LAND (accepted), stops
    streaming, waits in LANDING until the autopilot says ON_GROUND, exits 0; the autopilot is
    disarmed at the end and no hold mode was requested after the land command."""
    scen = tmp_path / "scen.toml"
    scen.write_text(LAND_SCENARIO)
    zport, cport, serve, comp_ep = lockstep_pair(autopilot)
    tlog = tmp_path / "companion.tlog"
    clog = tmp_path / "companion.log"
    with process(serve, tmp_path / "serve.log") as sp:
        time.sleep(1.0)
        with process(companion_args(comp_ep, zport, cport, scen, tlog, "--lockstep",
                                    "--land"), clog) as cp:
            assert cp.wait(120) == 0
        assert sp.poll() is None, "serve died"
    log = clog.read_text()
    assert "to=LANDING cause=MISSION_DONE" in log and "to=STOPPED cause=LANDED" in log, log[-3000:]
    assert "reason='mission complete'" in log
    rows = read_tlog(tlog)
    land_i = next(i for i, (_t, c, m) in enumerate(rows) if c == 191
                  and m.get_type() == "COMMAND_LONG" and m.command == 21)
    assert any(c == 1 and m.get_type() == "COMMAND_ACK" and m.command == 21 and m.result == 0
               for _t, c, m in rows[land_i:])
    after = [m for _t, c, m in rows[land_i:] if c == 191]
    assert not any(m.get_type() == "COMMAND_LONG" and m.command == 176 for m in after)
    theirs = [m for _t, c, m in rows if c == 1]
    states = [m.landed_state for m in theirs if m.get_type() == "EXTENDED_SYS_STATE"]
    assert states[-1] == LANDED[autopilot]
    last_hb = [m for m in theirs if m.get_type() == "HEARTBEAT"][-1]
    assert not last_hb.base_mode & 128, "still armed"
