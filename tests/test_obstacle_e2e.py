"""The §4.3 obstacle trigger end to end: a short obstacle course (derived from
``companion/scenarios/obstacle-course.toml``: two obstacles, 26 s, 13 m along x) through
``skyleash-sitl run`` (:func:`sitl.run.run_end_to_end`: serve and the companion as separate
processes on 127.0.0.1, lockstep, PX4 personality).

The rover node's participant asks for the lead while its sensor sees an obstacle
(``companion.scenario.obstacle_detected`` on its true pose) and clears the request once past;
the companion's arbiter grants it.  Asserted:

- the rover's LEAD intervals (rover node log, simulated time) are exactly the detection windows
  predicted by ``obstacle_detected`` on the *recorded* rover path (``rover.mcap`` odometry),
  each starting and ending within the arbiter's handover latency after the predicted edge;
- never two leaders: the quad's LEAD intervals (companion log) and the rover's are disjoint;
- the mission completes (``run_end_to_end`` raises otherwise);
- the quad's reference does not jump at any switch: ``handover_jump_m`` of metrics.json
  (at the switches the companion logged) < 0.05 m, one per logged switch, and, from the
  companion's tlog, the largest step between consecutive quad setpoints within ±1 s of each
  start of the rover's lead (the quad becomes the follower: bumpless admittance) and of each
  hand-back (the quad leads again: it rejoins its path over ``leader_rejoin_s``; it stepped
  0.34–0.68 m there before) < 0.05 m.
"""

from __future__ import annotations

import itertools
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from sitl_mavlink_helpers import lead_intervals

from companion import scenario as scn
from protocols.mavlink.tlog import TlogReader

pytestmark = pytest.mark.e2e
MISSION_START = 12.0
TICK_S = 0.02
HANDOVER_MAX_S = 0.5
"""Obstacle seen → rover leads: the rover's immediate poll, the quad revoked at its next poll
(≤ R = 0.1 s), its release, the rover's next poll (≤ R): ≈ 0.15 s measured in the arbiter's
e2e test; 0.5 s leaves room for a loaded machine's late ticks (lockstep keeps them in order)."""
EDGE_TOL_S = 0.06
"""How early a role change may come against the predicted edge: the smoothed odometry's
residual noise (2 cm / √11 at 0.5 m/s radial speed ≈ 12 ms) and one 20 ms tick between the
rover's sensor and its odometry stamp, with margin."""
OBSTACLES_X = (3.5, 9.5)
SCENARIO = f"""
# two obstacles of the §4.3 course on a 13 m line (obstacle-course.toml, shortened: obstacles
# 6 m apart, detection range 2 m and a 1.5 m detour so that the windows do not touch)
name = "e2e-obstacle-short"
duration_s = 26.0
quad_altitude_m = 6.2
variants = ["with_velocity_estimation"]
seed = 3

[params]
"admittance.mass_kg" = 5.0
"admittance.damping_n_s_m" = 15.0
"admittance.stiffness_n_m" = 0.002
"noise.position_m" = 0.02
"noise.velocity_m_s" = 0.02
"noise.attitude_rad" = 0.002
"noise.rover_position_m" = 0.02

[quad_path]
kind = "line"
start_m = [0.0, 0.0]
speed_m_s = 0.5
length_m = 13.0

[rover_path]
kind = "line"
start_m = [0.0, 0.0]
speed_m_s = 0.5
length_m = 13.0
bumps = [{{ station_m = {OBSTACLES_X[0]}, amplitude_m = 1.5, half_width_m = 2.0 }},
         {{ station_m = {OBSTACLES_X[1]}, amplitude_m = 1.5, half_width_m = 2.0 }}]

[[obstacles]]
center_m = [{OBSTACLES_X[0]}, 0.0]
[[obstacles]]
center_m = [{OBSTACLES_X[1]}, 0.0]

[roles]
trigger = "obstacles"
initial = "quad"
detection_range_m = 2.0
"""
QUAD_ROLE = re.compile(r"event=role side=quad role=(\w+) epoch=(\d+) t_vehicle=([\d.]+)")
ROVER_ROLE = re.compile(r"event=role side=rover role=(\w+) epoch=(\d+) t_sim=([\d.]+) "
                        r"mission_t=(-?[\d.]+) last_reply_t_sim=[\d.-]+ wants_lead=(\w+)")


def rover_odometry(bag: Path) -> np.ndarray:
    """(n, 3): simulated stamp [s], x, y [m] of the recorded rover odometry, in time order."""
    from rosbags.highlevel import AnyReader

    rows = []
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.msgtype == "nav_msgs/msg/Odometry"]
        for conn, _t, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, conn.msgtype)
            rows.append((m.header.stamp.sec + m.header.stamp.nanosec * 1e-9,
                         m.pose.pose.position.x, m.pose.pose.position.y))
    a = np.asarray(rows)
    return a[np.argsort(a[:, 0], kind="stable")]


@pytest.mark.timeout(150)
def test_the_rover_leads_round_each_obstacle_and_hands_back(tmp_path):
    from sitl.run import run_end_to_end

    scen_path = tmp_path / "obstacle-short.toml"
    scen_path.write_text(SCENARIO)
    out = tmp_path / "out"
    doc = run_end_to_end(str(scen_path), out, autopilot="px4", mission_start_s=MISSION_START,
                         timeout_s=120.0, figures=False, progress=None)
    sc = scn.load(str(scen_path))
    ctext = (out / "companion.log").read_text(errors="replace")
    stext = (out / "serve.log").read_text(errors="replace")
    assert "reason='mission complete'" in ctext
    # the prediction: the sensor's windows on the recorded rover path, in mission time.  The
    # odometry carries the scenario's 2 cm position noise, the rover's sensor sees its true
    # pose: a centred 0.2 s mean (11 samples at 50 Hz) keeps the noise from flickering the
    # prediction at the window edges (it shifts an edge by < 1 ms at 0.5 m/s)
    odo = rover_odometry(out / "rover.mcap")
    kernel = np.ones(11) / 11
    # (edge-padded, so the recording's ends are not pulled toward the origin by zero padding)
    xy = np.stack([np.convolve(np.pad(odo[:, j], 5, mode="edge"), kernel, mode="valid")
                   for j in (1, 2)], axis=1)
    seen = scn.obstacle_detected(xy, sc)
    mission = (odo[:, 0] >= MISSION_START) & (odo[:, 0] <= MISSION_START + sc.duration_s)
    edges = np.flatnonzero(np.diff(seen.astype(int)) != 0) + 1
    t_edges = [float(odo[k, 0]) for k in edges if mission[k]]
    assert len(t_edges) == 4, t_edges
    predicted = list(zip(t_edges[0::2], t_edges[1::2], strict=True))
    assert all(seen[np.searchsorted(odo[:, 0], a)] for a, _ in predicted)
    # what happened: the rover's and the quad's lead intervals
    rv = [(m.group(1), float(m.group(3))) for m in ROVER_ROLE.finditer(stext)]
    quad = [(m.group(1), float(m.group(3))) for m in QUAD_ROLE.finditer(ctext)]
    end = MISSION_START + sc.duration_s + 5.0
    rl = lead_intervals(rv, end)
    ql = [(a, b + TICK_S) for a, b in lead_intervals(quad, end)]
    assert len(rl) == len(predicted) == 2, (rl, predicted)
    lags = []
    for (r0, r1), (p0, p1), ox in zip(rl, predicted, OBSTACLES_X, strict=True):
        assert -EDGE_TOL_S <= r0 - p0 <= HANDOVER_MAX_S, f"lead at {r0:.3f}, seen at {p0:.3f}"
        assert -EDGE_TOL_S <= r1 - p1 <= HANDOVER_MAX_S, f"back at {r1:.3f}, past at {p1:.3f}"
        lags += [r0 - p0, r1 - p1]
        # near the obstacle: at the grant the rover is within range of that obstacle, and
        # past it (beyond its centre) at the hand-back
        k0, k1 = np.searchsorted(odo[:, 0], [r0, r1])
        assert math.dist(odo[k0, 1:3], (ox, 0.0)) <= sc.roles.detection_range_m + 0.2
        assert odo[k1, 1] > ox
    # the quad leads before, between and after the obstacles, and never with the rover
    assert len(ql) == 3, ql
    for a0, a1 in ql:
        for b0, b1 in rl:
            assert a1 <= b0 or b1 <= a0, f"two leaders: quad {a0}-{a1}, rover {b0}-{b1}"
    # bumpless: metrics at the predicted switches, and the tlog at the logged ones
    m = doc["variants"]["with_velocity_estimation"]
    # metrics.json takes the roles from the companion's role lines (sitl.run.read_run): the
    # 4 real switches
    assert m["role_switches"] == 4 and len(m["handover_jump_m"]) == m["role_switches"]
    assert max(m["handover_jump_m"]) < 0.05, m["handover_jump_m"]
    sps = [e.item.msg for e in TlogReader().read_all((out / "companion.tlog").read_bytes())
           if getattr(e.item, "msg", None) is not None
           and e.item.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    def largest_step(times: list[float]) -> tuple[float, int]:
        near = [math.hypot(b.x - a.x, b.y - a.y) for a, b in itertools.pairwise(sps)
                if any(abs(b.time_boot_ms / 1e3 - t) <= 1.0 for t in times)]
        return max(near), len(near)

    # the quad becomes the follower (the rover takes the lead): its reference starts at its
    # last setpoint (bumpless), so the steps are the path's own per-tick motion
    follow_step, n = largest_step([r0 for r0, _ in rl])
    assert n > 100 and follow_step < 0.05, follow_step
    # the quad becomes the leader again (the hand-back): it rejoins its mission path from its
    # last setpoint over leader_rejoin_s (it stepped there at once before: 0.34–0.68 m)
    back_steps = [largest_step([r1])[0] for _, r1 in rl]
    assert max(back_steps) < 0.05, back_steps
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["variants"]["with_velocity_estimation"]["handover_jump_m"] == \
        m["handover_jump_m"]
    print(f"\nobstacles: rover lead {[(round(a, 2), round(b, 2)) for a, b in rl]} vs predicted "
          f"{[(round(a, 2), round(b, 2)) for a, b in predicted]} (sim s); handover lags "
          f"{[round(1e3 * v) for v in lags]} ms; handover_jump_m "
          f"{[round(v, 4) for v in m['handover_jump_m']]}; largest setpoint step near the "
          f"quad's follow start {1e3 * follow_step:.1f} mm, at the hand-backs "
          f"{[round(v, 3) for v in back_steps]} m (leader rejoin); RMS {m['rms_m']:.3f} m; "
          f"wall {doc['wall_time_s']:.1f} s")
