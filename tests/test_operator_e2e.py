"""The operator's role command end to end: ``skyleash-sitl serve --lockstep`` (its rover node
runs the rover's arbiter participant) and ``skyleash-companion --lockstep`` (hosting the
arbiter and the operator queryable ``operator/role``), real processes on 127.0.0.1, free
ports, stopped by PID; ``skyleash-companion role …`` as a third process.

A 1 m circle, schedule trigger with no switch (the quad leads throughout on its own):

- ``role rover`` is accepted (exit 0, reply ``status=accepted operator=rover desired=rover``),
  the rover leads (rover node log ``event=role side=rover role=lead``) and the quad follows;
- ``role clear`` is accepted and hands the lead back to the schedule's choice, the quad;
- never two leaders: the quad's LEAD intervals (companion log, autopilot clock = simulated
  time) and the rover's (rover node log) are disjoint;
- each command is one ``event=operator`` line in the companion's log;
- a garbage query on the key gets a MALFORMED reply and the companion keeps flying;
- the mission completes.
"""

from __future__ import annotations

import math
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sitl_mavlink_helpers import free_port, lead_intervals, process, wait_log

from protocols import operator as op

pytestmark = pytest.mark.e2e
ROOT = Path(__file__).resolve().parents[1]
TICK_S = 0.02
MISSION_START = 8.0
DURATION = 150.0
"""Long enough for the test's 2 s of wall time between the two commands at any lockstep speed
seen (2.5x on a loaded machine: 5 s simulated; 15x idle: 30 s; room up to ~40x)."""
HANDOVER_MAX_S = 0.5
"""Command applied → new leader, simulated time: R plus three deliveries, 80–240 ms seen; the
rover's replies cross Zenoh in wall time while the lockstep world runs on, so a loaded
machine lengthens it in simulated time (never two leaders is what must hold)."""
SCENARIO = f"""
name = "e2e-operator-circle"
duration_s = {DURATION}
quad_altitude_m = 6.2
[quad_path]
kind = "circle"
center_m = [0.0, 1.0]
radius_m = 1.0
period_s = 20.0
phase_rad = {-math.pi / 2!r}
[rover_path]
kind = "circle"
center_m = [0.0, 1.0]
radius_m = 1.0
period_s = 20.0
phase_rad = {-math.pi / 2!r}
[roles]
trigger = "schedule"
initial = "quad"
switch_times_s = []
"""
QUAD_ROLE = re.compile(r"event=role side=quad role=(\w+) epoch=(\d+) t_vehicle=([\d.]+)")
ROVER_ROLE = re.compile(r"event=role side=rover role=(\w+) epoch=(\d+) t_sim=([\d.]+)")
OPERATOR = re.compile(r"event=operator command=(\w+|-) status=(\w+) request_id=\d+ "
                      r"operator=(\w+|-) desired=(\w+) holder=(\w+|-) epoch=(\d+) "
                      r"arbiter=\S+ t_vehicle=([\d.nan]+)")


def role_cmd(command: str, endpoint: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "companion", "role", command, "--zenoh",
                           endpoint, "--timeout", "10"], cwd=ROOT, capture_output=True,
                          text=True, timeout=40)


def garbage_query(endpoint: str) -> op.OperatorReply | None:
    import zenoh
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    with zenoh.open(conf) as s:
        for _ in range(20):
            for r in s.get("operator/role", payload=b"lead rover please", timeout=2.0):
                return op.decode_reply(r.ok.payload.to_bytes())
            time.sleep(0.2)
    return None


@pytest.mark.timeout(240)
def test_operator_hands_the_lead_to_the_rover_and_back(tmp_path):
    scen = tmp_path / "scen.toml"
    scen.write_text(SCENARIO)
    zport, cport, mport = (free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM),
                           free_port())
    serve = ["-m", "sitl", "serve", "--lockstep", "--mavlink", f"udpout:127.0.0.1:{mport}",
             "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--scenario", str(scen),
             "--mission-start", str(MISSION_START), "--rover-start", "0,0,0",
             "--duration", str(MISSION_START + DURATION + 10.0)]
    comp = ["-m", "companion", "--mavlink", f"udpin:127.0.0.1:{mport}",
            "--zenoh", f"tcp/127.0.0.1:{zport}", "--zenoh-listen", f"tcp/127.0.0.1:{cport}",
            "--scenario", str(scen), "--takeoff", "6.2", "--lockstep",
            "--mission-start", str(MISSION_START)]
    cep = f"tcp/127.0.0.1:{cport}"
    slog, clog = tmp_path / "serve.log", tmp_path / "companion.log"
    wall0 = time.monotonic()
    with process(serve, slog) as sp, process(comp, clog) as cp:
        # the quad leads on the schedule, in the mission for a few seconds
        wait_log(clog, r"event=role side=quad role=lead", 60, cp)
        wait_log(clog, r"event=status state=ACTIVE .*mission_t=([4-9]|[1-9]\d+)\.", 60, cp)
        bad = garbage_query(cep)
        to_rover = role_cmd("rover", cep)
        assert to_rover.returncode == 0, (to_rover.stdout, to_rover.stderr)
        wait_log(slog, r"event=role side=rover role=lead", 30, cp)
        wait_log(clog, r"event=role side=quad role=follow", 30, cp)
        time.sleep(2.0)   # the rover leads for a while (5-30 s simulated: the loop's speed)
        back = role_cmd("clear", cep)
        assert back.returncode == 0, (back.stdout, back.stderr)
        assert cp.wait(150) == 0
        wall = time.monotonic() - wall0
        assert sp.poll() is None, "serve died"
    ctext, stext = clog.read_text(), slog.read_text()
    assert "reason='mission complete'" in ctext
    # the CLI printed the reply
    assert "status=accepted command=lead_rover operator=rover desired=rover" in to_rover.stdout
    assert "status=accepted command=clear operator=- desired=quad" in back.stdout
    # garbage: a clear MALFORMED reply, nothing changed
    assert bad is not None and bad.status is op.Status.MALFORMED
    assert bad.reason == "bad magic b'le' (want b'SO')"
    ops = [m.groups() for m in OPERATOR.finditer(ctext)]
    assert [(c, s, o, d) for c, s, o, d, *_ in ops] == [
        ("-", "malformed", "-", "quad"), ("lead_rover", "accepted", "rover", "rover"),
        ("clear", "accepted", "-", "quad")], ops
    t_cmd_rover, t_cmd_clear = float(ops[1][6]), float(ops[2][6])
    quad = [(m.group(1), float(m.group(3))) for m in QUAD_ROLE.finditer(ctext)]
    rv = [(m.group(1), float(m.group(3))) for m in ROVER_ROLE.finditer(stext)]
    # quad: hold → lead (schedule) → hold (revoked) → follow → hold → lead (clear) → ...
    t_rover_lead = next(t for r, t in rv if r == "lead")
    t_rover_end = next(t for r, t in rv if t > t_rover_lead and r != "lead")
    t_quad_back = next(t for r, t in quad if r == "lead" and t > t_cmd_clear)
    assert t_cmd_rover < t_rover_lead <= t_cmd_rover + HANDOVER_MAX_S, (t_cmd_rover, rv)
    assert any(r == "follow" and abs(t - t_rover_lead) <= HANDOVER_MAX_S
               for r, t in quad), quad
    assert t_cmd_clear < t_rover_end <= t_cmd_clear + HANDOVER_MAX_S, (t_cmd_clear, rv)
    assert t_rover_end <= t_quad_back <= t_cmd_clear + HANDOVER_MAX_S + 0.1, (t_cmd_clear, quad)
    assert any(r == "follow" and t > t_quad_back for r, t in rv), rv
    # never two leaders (the quad's decision at a tick lasts one tick on the SITL)
    end = MISSION_START + DURATION + 5.0
    ql = [(a, b + TICK_S) for a, b in lead_intervals(quad, end)]
    rl = lead_intervals(rv, end)
    assert len(ql) == 2 and len(rl) == 1, (ql, rl)
    for a0, a1 in ql:
        for b0, b1 in rl:
            assert a1 <= b0 or b1 <= a0, f"two leaders: quad {a0}-{a1}, rover {b0}-{b1}"
    print(f"\noperator: rover leads {1e3 * (t_rover_lead - t_cmd_rover):.0f} ms after "
          f"`role rover` was applied, quad leads again {1e3 * (t_quad_back - t_cmd_clear):.0f} "
          f"ms after `role clear` (simulated); rover led {t_rover_end - t_rover_lead:.1f} s; "
          f"{wall:.1f} s wall")
