"""The role arbiter on the wire, end to end: ``skyleash-sitl serve --lockstep --scenario S
--mission-start T`` (its rover node runs the rover's participant, ``--rover-role arbiter`` by
default) and ``skyleash-companion --lockstep`` (hosting the arbiter as a Zenoh queryable, the
quad's participant in-process, ``--roles arbiter`` by default), real processes on 127.0.0.1,
stopped by PID.

A 20 s circle with the switch at mission time 10 s (the built-in circle's 50 s swap, scaled):

- the quad leads first, the rover gets the lead shortly after 10 s, the quad then follows;
- never two leaders: the quad's LEAD interval (companion log, autopilot clock = simulated time
  in lockstep) and the rover's (rover node log, simulated time) are disjoint;
- the rover obeyed cmd_vel while following (accepted count) and drives its own path while
  leading (its odometry against the scenario path, from a Zenoh tap on ``odom``);
- the quad's reference does not jump at the switch (< 0.05 m between consecutive
  SET_POSITION_TARGET_LOCAL_NED in the companion's tlog);
- killing the companion: the rover holds (zero velocity on ``cmd_vel_out``) within its lease
  (0.5 s) + one tick of simulated time after the last tick the companion answered (the serve
  log names it; the lockstep world stands still while it waits for the dead client).
"""

from __future__ import annotations

import itertools
import math
import os
import re
import signal
import socket
import threading
import time
from pathlib import Path

import pytest
from sitl_mavlink_helpers import free_port, lead_intervals, process, wait_log

from protocols import ros2
from protocols.mavlink.tlog import TlogReader

pytestmark = pytest.mark.e2e
ROOT = Path(__file__).resolve().parents[1]
TICK_S = 0.02
MISSION_START = 10.0
SWITCH = 10.0
RADIUS, PERIOD, CENTER, PHASE = 1.0, 20.0, (0.0, 1.0), -math.pi / 2
SCENARIO = f"""
name = "e2e-arbiter-circle"
duration_s = 20.0
quad_altitude_m = 6.2
[quad_path]
kind = "circle"
center_m = [{CENTER[0]}, {CENTER[1]}]
radius_m = {RADIUS}
period_s = {PERIOD}
phase_rad = {PHASE!r}
[rover_path]
kind = "circle"
center_m = [{CENTER[0]}, {CENTER[1]}]
radius_m = {RADIUS}
period_s = {PERIOD}
phase_rad = {PHASE!r}
[roles]
trigger = "schedule"
initial = "quad"
switch_times_s = [{SWITCH}]
"""
QUAD_ROLE = re.compile(r"event=role side=quad role=(\w+) epoch=(\d+) t_vehicle=([\d.]+)")
ROVER_ROLE = re.compile(r"event=role side=rover role=(\w+) epoch=(\d+) t_sim=([\d.]+) "
                        r"mission_t=(-?[\d.]+) last_reply_t_sim=([\d.-]+) wants_lead=\w+ "
                        r"accepted=(\d+) ignored_leader=(\d+)")


def rover_path(t: float) -> tuple[float, float]:
    a = PHASE + 2 * math.pi * t / PERIOD
    return CENTER[0] + RADIUS * math.cos(a), CENTER[1] + RADIUS * math.sin(a)


class RoverTap:
    """A plain Zenoh session recording the rover's odom and cmd_vel_out (simulated stamps)."""

    def __init__(self, endpoint: str) -> None:
        import zenoh
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.odom: list[tuple[float, float, float]] = []
        self.out: list[tuple[float, float, float, float]] = []
        self._lock = threading.Lock()
        self.session = zenoh.open(conf)
        self.subs = [self.session.declare_subscriber("odom", self._on_odom),
                     self.session.declare_subscriber("cmd_vel_out", self._on_out)]

    def _on_odom(self, sample) -> None:
        m = ros2.decode_odometry(sample.payload.to_bytes())
        with self._lock:
            self.odom.append((m.stamp_ns / 1e9, m.position_enu_m[0], m.position_enu_m[1]))

    def _on_out(self, sample) -> None:
        m = ros2.decode_twist_stamped(sample.payload.to_bytes())
        with self._lock:
            self.out.append((time.monotonic(), m.stamp_ns / 1e9, m.twist.linear_flu_m_s[0],
                             m.twist.angular_flu_rad_s[2]))

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def commands(tmp_path: Path):
    scen = tmp_path / "scen.toml"
    scen.write_text(SCENARIO)
    zport, cport, mport = (free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM),
                           free_port())
    serve = ["-m", "sitl", "serve", "--lockstep", "--mavlink", f"udpout:127.0.0.1:{mport}",
             "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--scenario", str(scen),
             "--mission-start", str(MISSION_START), "--rover-start", "0,0,0",
             "--duration", str(MISSION_START + 25.0)]
    comp = ["-m", "companion", "--mavlink", f"udpin:127.0.0.1:{mport}",
            "--zenoh", f"tcp/127.0.0.1:{zport}", "--zenoh-listen", f"tcp/127.0.0.1:{cport}",
            "--scenario", str(scen), "--takeoff", "6.2", "--lockstep",
            "--mission-start", str(MISSION_START), "--record", str(tmp_path / "c.tlog")]
    return serve, comp, f"tcp/127.0.0.1:{zport}"


@pytest.mark.timeout(120)
def test_quad_leads_then_the_rover_one_leader_bumpless(tmp_path):
    serve, comp, zep = commands(tmp_path)
    slog, clog = tmp_path / "serve.log", tmp_path / "companion.log"
    wall0 = time.monotonic()
    with process(serve, slog) as sp:
        time.sleep(1.0)
        tap = RoverTap(zep)
        try:
            with process(comp, clog) as cp:
                assert cp.wait(90) == 0
                wall = time.monotonic() - wall0
            assert sp.poll() is None, "serve died"
        finally:
            tap.close()
    ctext, stext = clog.read_text(), slog.read_text()
    assert "reason='mission complete'" in ctext
    quad = [(m.group(1), float(m.group(3))) for m in QUAD_ROLE.finditer(ctext)]
    rover = [m for m in ROVER_ROLE.finditer(stext)]
    assert quad and rover, (ctext[-2000:], stext[-2000:])
    rv = [(m.group(1), float(m.group(3))) for m in rover]
    t_switch = MISSION_START + SWITCH
    # the quad leads first; the rover follows it
    assert quad[0][0] == "hold" and quad[1][0] == "lead" and quad[1][1] < MISSION_START
    assert [r for r, _ in rv[:2]] == ["hold", "follow"]
    # the lead passes to the rover right after the switch, the quad then follows
    t_rover_lead = next(t for r, t in rv if r == "lead")
    t_quad_follow = next(t for r, t in quad if r == "follow")
    handover = t_rover_lead - t_switch
    assert 0 < handover <= 0.3, handover
    # the quad's follow grant comes from the arbiter host in its own process: it may be logged
    # a tick before the rover logs the lead reply it polled for (20 ms seen in CI), or trail it
    # by one or two of its polls (60–80 ms idle; 160 ms with both cores busy). Either order is
    # safe -- what must hold, never two leaders, is checked below
    assert t_switch < t_quad_follow and abs(t_quad_follow - t_rover_lead) <= 0.3
    # never two leaders (the quad's decision at a tick lasts one tick on the SITL)
    end = MISSION_START + 30.0
    ql = [(a, b + TICK_S) for a, b in lead_intervals(quad, end)]
    rl = lead_intervals(rv, end)
    assert ql and rl
    for a0, a1 in ql:
        for b0, b1 in rl:
            assert a1 <= b0 or b1 <= a0, f"two leaders: quad {a0}-{a1}, rover {b0}-{b1}"
    # the rover obeyed cmd_vel while following, refused it while leading
    lead_line = next(m for m in rover if m.group(1) == "lead")
    assert int(lead_line.group(6)) > 200
    # ... and drove its own path while leading (after a settling second)
    errs = [math.dist((x, y), rover_path(t - MISSION_START)) for t, x, y in tap.odom
            if t_rover_lead + 1.0 <= t <= MISSION_START + 20.0]
    span = (tap.odom[0][0], tap.odom[-1][0]) if tap.odom else None
    assert len(errs) > 200, (f"{len(tap.odom)} odometry samples at the tap, stamps {span}; "
                             f"lead at {t_rover_lead}", stext[-1500:])
    rms = math.sqrt(sum(e * e for e in errs) / len(errs))
    assert rms < 0.15, f"rover path RMS {rms:.3f} m"
    # the follower's reference does not jump at the switch
    rows = [e.item.msg for e in TlogReader().read_all((tmp_path / "c.tlog").read_bytes())
            if hasattr(e.item, "msg") and e.item.header.compid == 191]
    sp_ = [m for m in rows if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    near = [(a, b) for a, b in itertools.pairwise(sp_)
            if abs(b.time_boot_ms / 1e3 - t_switch) <= 1.5]
    assert len(near) > 100
    jump = max(math.hypot(b.x - a.x, b.y - a.y) for a, b in near)
    assert jump < 0.05, f"reference jump {jump:.3f} m"
    print(f"\nhandover: rover leads {1e3 * handover:.0f} ms after the switch (sim), quad "
          f"follows {1e3 * (t_quad_follow - t_rover_lead):+.0f} ms from it; largest reference "
          f"step near the switch {1e3 * jump:.1f} mm; rover path RMS {rms:.3f} m; "
          f"{wall:.1f} s wall")


@pytest.mark.timeout(120)
def test_killing_the_companion_holds_the_rover_within_its_lease(tmp_path):
    serve, comp, zep = commands(tmp_path)
    slog, clog = tmp_path / "serve.log", tmp_path / "companion.log"
    with process(serve, slog) as sp:
        time.sleep(1.0)
        tap = RoverTap(zep)
        try:
            with process(comp, clog) as cp:
                wait_log(slog, r"event=role side=rover role=lead", 90, cp)
                # a second into the rover's lead, by the tap's simulated stamps (the
                # companion's 1 Hz status line skipped that window once the loop ran ~15x
                # real time: mission 9.4 s, then the mission's end)
                after_s, end = MISSION_START + SWITCH + 1.0, time.monotonic() + 60
                while True:
                    with tap._lock:
                        if tap.out and tap.out[-1][1] >= after_s:
                            break
                    assert cp.poll() is None and time.monotonic() < end, \
                        f"the rover's cmd_vel_out never reached t_sim={after_s} s"
                    time.sleep(0.002)
                with tap._lock:
                    moving = [s for s in tap.out[-50:] if abs(s[2]) > 0.05]
                assert moving, "the rover is not driving before the kill"
                t_kill = time.monotonic()
                os.kill(cp.pid, signal.SIGKILL)
                cp.wait(5)
            k = wait_log(slog, r"lockstep: no answer to tick t=([\d.]+) s", 10, sp)
            h = wait_log(slog, r"event=role side=rover role=hold epoch=\d+ t_sim=([\d.]+) "
                         r"mission_t=[\d.]+ last_reply_t_sim=([\d.]+)", 10, sp)
            time.sleep(0.5)
            assert sp.poll() is None, "serve died"
        finally:
            tap.close()
    t_unanswered, t_hold, t_reply = float(k.group(1)), float(h.group(1)), float(h.group(2))
    after = [s for s in tap.out if s[1] >= t_hold]
    assert after and all(s[2:] == (0.0, 0.0) for s in after), "not held at zero"
    before = [s for s in tap.out if t_unanswered - 1.0 <= s[1] < t_hold - 1e-9]
    assert before and any(abs(s[2]) > 0.05 for s in before)
    react = t_hold - t_unanswered
    wall_zero = next(s[0] for s in tap.out if s[1] >= t_hold) - t_kill
    print(f"\ncompanion killed: rover HOLD at t_sim={t_hold:.3f}, {1e3 * react:.0f} ms "
          f"(simulated) after the first unanswered tick, {1e3 * (t_hold - t_reply):.0f} ms "
          f"after its last arbiter reply; zero cmd_vel_out {wall_zero:.2f} s wall after the "
          f"kill (the lockstep world waits 1 s for the dead client first)")
    assert react <= 0.5 + TICK_S
    assert t_hold - t_reply <= 0.5 + TICK_S
