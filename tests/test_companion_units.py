"""Unit tests of the companion process's pure parts: the supervisor table on a manual clock
(every (state, event) pair), the command sender (ACK matching, retries, IN_PROGRESS), the
telemetry → CoreInputs conversion against hand-computed values, the mission reader against
companion.scenario, and the per-autopilot command mapping."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from companion import mission as mi
from companion import supervisor as sv
from companion.mavlink_link import intent_commands, parse_url, stream_requests, takeoff_steps
from companion.mavlink_state import (
    Attitude,
    LocalPosition,
    TelemetryCache,
    enu_setpoint_to_ned,
    eso_samples,
    quad_telemetry,
    thrust_from_imu,
)
from protocols import attitude
from protocols.mavlink.commands import CommandResult, CommandSender, CommandTiming

S, E = sv.State, sv.Event

# --- the supervisor table ---------------------------------------------------------------------

EXPECTED_MOVES = {
    (S.CONNECTING, E.AUTOPILOT_FOUND): S.WAIT_POSITION,
    (S.WAIT_POSITION, E.READY_ON_GROUND): S.TAKEOFF,
    (S.WAIT_POSITION, E.READY_IN_AIR): S.STREAMING,
    (S.WAIT_POSITION, E.QUAD_LINK_LOST): S.CONNECTING,
    (S.TAKEOFF, E.TAKEOFF_DONE): S.STREAMING,
    (S.STREAMING, E.MODE_CONFIRMED): S.ACTIVE,
    (S.ACTIVE, E.MODE_LOST): S.HOLD,
    (S.HOLD, E.LINKS_OK): S.STREAMING,
}
for _s in (S.TAKEOFF, S.STREAMING, S.ACTIVE):
    for _e in (E.QUAD_LINK_LOST, E.ROVER_LINK_LOST, E.COMMAND_FAILED):
        EXPECTED_MOVES[(_s, _e)] = S.HOLD
for _s in (S.STREAMING, S.ACTIVE):
    EXPECTED_MOVES[(_s, E.NO_ROLE)] = S.HOLD
for _s in (S.TAKEOFF, S.STREAMING):
    EXPECTED_MOVES[(_s, E.TIMEOUT)] = S.HOLD
EXPECTED_MOVES[(S.ACTIVE, E.MISSION_DONE)] = S.LANDING
for _s in (S.STREAMING, S.ACTIVE):
    EXPECTED_MOVES[(_s, E.TETHER_FAULT)] = S.HOLD
for _e in (E.LANDED, E.TIMEOUT, E.COMMAND_FAILED):
    EXPECTED_MOVES[(S.LANDING, _e)] = S.STOPPED
for _s in S:
    if _s is not S.STOPPED:
        EXPECTED_MOVES[(_s, E.SHUTDOWN)] = S.STOPPED


@pytest.mark.parametrize("state", list(S), ids=lambda s: s.value)
@pytest.mark.parametrize("event", list(E), ids=lambda e: e.value)
def test_every_pair_of_the_table(state, event):
    """All |S|×|E| pairs are in the table; the moves are exactly the listed ones, the rest
    stay; STOPPED is terminal."""
    assert (state, event) in sv.TRANSITIONS
    assert sv.next_state(state, event) is EXPECTED_MOVES.get((state, event), state)


def test_table_is_complete_and_outputs_are_safe():
    assert len(sv.TRANSITIONS) == len(S) * len(E)
    for st, (quad, rover) in sv.OUTPUTS.items():
        # the core commands the rover only in ACTIVE; everywhere else it is told to stop
        assert (rover is sv.RoverOut.CORE) == (st is S.ACTIVE)
        assert (quad is sv.QuadOut.CORE) == (st is S.ACTIVE)


def healthy(t: float, **kw) -> sv.Observation:
    base = dict(autopilot_known=True, heartbeat_age_s=0.1, telemetry_age_s=0.01, in_air=False,
                altitude_m=0.0, mode="AUTO.LOITER", control_mode="OFFBOARD",
                rover_odom_age_s=0.02, rover_alive=True, vehicle_time_s=t)
    base.update(kw)
    return sv.Observation(**base)


class Flight:
    """Drives a supervisor on a manual clock through a PX4 flight."""

    def __init__(self, **cfg):
        self.t = 0.0
        self.sup = sv.Supervisor(sv.SupervisorConfig(**cfg), now=0.0)
        self.cmds: list[sv.Intent] = []

    def step(self, dt=0.02, **kw) -> sv.Decision:
        self.t += dt
        d = self.sup.update(self.t, healthy(self.t, **kw))
        self.cmds += d.commands
        return d

    def to_active(self):
        self.step()                                   # CONNECTING -> WAIT_POSITION
        d = self.step()                               # -> TAKEOFF, ARM issued
        assert d.state is S.TAKEOFF and d.commands == (sv.Intent.ARM,)
        assert d.quad is sv.QuadOut.TAKEOFF_TARGET and d.rover is sv.RoverOut.ZERO
        self.sup.command_result(sv.Intent.ARM, True)
        d = self.step()
        assert d.commands == (sv.Intent.TAKEOFF,)
        self.sup.command_result(sv.Intent.TAKEOFF, True)
        d = self.step(altitude_m=5.0, in_air=True)
        assert d.state is S.TAKEOFF                   # 5.0 < 6.2 - 0.3
        d = self.step(altitude_m=6.0, in_air=True)
        assert d.state is S.STREAMING and d.quad is sv.QuadOut.HOLD_POSITION
        t_stream = self.t
        while not self.cmds or self.cmds[-1] is not sv.Intent.CONTROL_MODE:
            d = self.step(altitude_m=6.0, in_air=True)
        # PX4: > 1 s of setpoints before the OFFBOARD request
        assert self.t - t_stream >= 1.2 - 1e-9
        self.sup.command_result(sv.Intent.CONTROL_MODE, True)
        d = self.step(altitude_m=6.0, in_air=True, mode="OFFBOARD")
        assert d.state is S.ACTIVE and d.quad is sv.QuadOut.CORE
        return d


def test_takeoff_to_active_on_a_manual_clock():
    f = Flight(takeoff_alt_m=6.2)
    f.to_active()
    assert [tr.dst for tr in f.sup.history] == [S.WAIT_POSITION, S.TAKEOFF, S.STREAMING,
                                                S.ACTIVE]


def test_takeoff_not_before_waits_on_the_autopilot_clock():
    """``takeoff_not_before_s``: ready on the ground, the supervisor stays in WAIT_POSITION
    until the autopilot's clock reaches it, then takes off as without; a quad already in the
    air is joined at once."""
    f = Flight(takeoff_alt_m=6.2, takeoff_not_before_s=1.0)
    f.step()                                          # CONNECTING -> WAIT_POSITION
    while f.t + 0.02 < 1.0 - 1e-9:                  # up to 0.98 s: ready, but too early
        d = f.step()
        assert d.state is S.WAIT_POSITION and not d.commands and d.quad is sv.QuadOut.NOTHING
    d = f.step()                                      # 1.0 s
    assert d.state is S.TAKEOFF and d.commands == (sv.Intent.ARM,)
    assert abs(f.sup.history[-1].t_s - 1.0) < 1e-9
    g = Flight(takeoff_alt_m=6.2, takeoff_not_before_s=1.0)
    g.step()
    assert g.step(in_air=True, altitude_m=3.0).state is S.STREAMING


def test_no_takeoff_without_altitude_waits_on_ground_and_joins_in_air():
    f = Flight()
    f.step()
    for _ in range(50):
        assert f.step().state is S.WAIT_POSITION      # landed, no --takeoff: wait
    assert f.step(in_air=True, altitude_m=3.0).state is S.STREAMING


@pytest.mark.parametrize("loss,kw", [
    ("telemetry", dict(telemetry_age_s=0.51)),
    ("heartbeat", dict(heartbeat_age_s=sv.SupervisorConfig().heartbeat_timeout_s + 0.01)),
    ("odom", dict(rover_odom_age_s=1.01)),
    ("liveliness", dict(rover_alive=False)),
])
def test_watchdogs_hold_both_and_resume_after_recovery(loss, kw):
    f = Flight(takeoff_alt_m=6.2)
    f.to_active()
    air = dict(altitude_m=6.0, in_air=True, mode="OFFBOARD")
    # just inside the limits: still ACTIVE
    edge = {k: (v - 0.02 if isinstance(v, float) else True) for k, v in kw.items()}
    assert f.step(**air, **edge).state is S.ACTIVE
    d = f.step(**air, **kw)
    assert d.state is S.HOLD and d.rover is sv.RoverOut.ZERO
    assert d.quad is sv.QuadOut.HOLD_POSITION and sv.Intent.HOLD_MODE in d.commands
    assert d.transition is not None and d.transition.event in (E.QUAD_LINK_LOST,
                                                               E.ROVER_LINK_LOST)
    hold = dict(altitude_m=6.0, in_air=True, mode="AUTO.LOITER")
    for _ in range(10):
        assert f.step(**hold, **kw).state is S.HOLD   # still lost
    t_ok = f.t
    while f.step(**hold).state is S.HOLD:
        pass
    assert f.sup.state is S.STREAMING and f.t - t_ok >= 1.0 - 1e-9   # recover_s


def test_mode_lost_holds_rover_and_does_not_fight_the_pilot():
    f = Flight(takeoff_alt_m=6.2)
    f.to_active()
    d = f.step(altitude_m=6.0, in_air=True, mode="POSCTL")
    assert d.state is S.HOLD and d.rover is sv.RoverOut.ZERO
    assert sv.Intent.HOLD_MODE not in d.commands
    for _ in range(200):                              # 4 s healthy: no resume by itself
        assert f.step(altitude_m=6.0, in_air=True, mode="POSCTL").state is S.HOLD


def test_failed_command_and_timeouts_hold():
    f = Flight(takeoff_alt_m=6.2)
    f.step()
    f.step()
    f.sup.command_result(sv.Intent.ARM, False, "TEMPORARILY_REJECTED")
    d = f.step()
    assert d.state is S.HOLD and d.transition.event is E.COMMAND_FAILED
    assert "arm failed" in d.transition.reason
    # a mode request that the HEARTBEAT never confirms
    g = Flight()
    g.step()
    g.step(in_air=True, altitude_m=3.0)
    while g.sup.state is S.STREAMING:
        g.step(in_air=True, altitude_m=3.0)
    assert g.sup.history[-1].event is E.TIMEOUT and g.sup.state is S.HOLD


def test_protocol_timers_run_on_the_vehicle_clock():
    """Lockstep: 1.2 s of *vehicle* time before OFFBOARD, however fast the wall clock runs."""
    sup = sv.Supervisor(sv.SupervisorConfig(), now=0.0)
    wall = 0.0
    vt = 0.0
    for _ in range(3):
        wall += 0.001
        vt += 0.02
        d = sup.update(wall, healthy(vt, in_air=True, altitude_m=3.0))
    assert sup.state is S.STREAMING
    entered_vt, entered_wall = sup.entered_vehicle_s, sup.entered_s
    while sv.Intent.CONTROL_MODE not in d.commands:
        wall += 0.001
        vt += 0.02
        d = sup.update(wall, healthy(vt, in_air=True, altitude_m=3.0))
    assert vt - entered_vt == pytest.approx(1.2)      # 60 vehicle ticks of 20 ms ...
    assert wall - entered_wall == pytest.approx(0.060)   # ... in 60 ms of wall time


def test_land_at_the_mission_end_then_stopped_without_a_hold_mode():
    """``--land``: the mission's end in ACTIVE issues LAND (not the hold mode); link losses
    during the landing change nothing (the autopilot lands by itself); on the ground the
    supervisor stops, and no hold mode is commanded on the way."""
    f = Flight(takeoff_alt_m=6.2, land_at_end=True)
    f.to_active()
    d = f.step(altitude_m=6.0, in_air=True, mode="OFFBOARD", mission_done=True)
    assert d.state is S.LANDING and d.commands == (sv.Intent.LAND,)
    assert d.quad is sv.QuadOut.NOTHING and d.rover is sv.RoverOut.ZERO
    f.sup.command_result(sv.Intent.LAND, True)
    d = f.step(altitude_m=3.0, in_air=True, mode="AUTO.LAND", mission_done=True,
               rover_alive=False, telemetry_age_s=2.0)
    assert d.state is S.LANDING and d.commands == ()
    d = f.step(altitude_m=0.2, in_air=False, mode="AUTO.LAND", mission_done=True, armed=True)
    assert d.state is S.LANDING   # MAV_LANDED_STATE_LANDING, below 0.5 m: not yet
    d = f.step(altitude_m=0.0, in_air=False, on_ground=True, armed=True, mode="AUTO.LAND",
               mission_done=True)
    assert d.state is S.LANDING   # on the ground, not yet disarmed (PX4: COM_DISARM_LAND)
    d = f.step(altitude_m=0.0, in_air=False, on_ground=True, mode="AUTO.LAND",
               mission_done=True)
    assert d.state is S.STOPPED and d.commands == () and d.transition.event is E.LANDED
    # without land_at_end the mission's end is the runtime's shutdown: hold mode, as before
    g = Flight(takeoff_alt_m=6.2)
    g.to_active()
    d = g.step(altitude_m=6.0, in_air=True, mode="OFFBOARD", mission_done=True)
    assert d.state is S.ACTIVE


def test_a_refused_land_stops_in_the_hold_mode_and_sigint_leaves_a_landing_alone():
    f = Flight(takeoff_alt_m=6.2, land_at_end=True)
    f.to_active()
    f.step(altitude_m=6.0, in_air=True, mode="OFFBOARD", mission_done=True)
    f.sup.command_result(sv.Intent.LAND, False, "DENIED")
    d = f.step(altitude_m=6.0, in_air=True, mode="OFFBOARD", mission_done=True)
    assert d.state is S.STOPPED and d.commands == (sv.Intent.HOLD_MODE,)
    g = Flight(takeoff_alt_m=6.2, land_at_end=True)
    g.to_active()
    g.step(altitude_m=6.0, in_air=True, mode="OFFBOARD", mission_done=True)
    g.sup.command_result(sv.Intent.LAND, True)
    d = g.step(altitude_m=4.0, in_air=True, mode="AUTO.LAND", shutdown=True)
    assert d.state is S.STOPPED and d.commands == ()


def test_tether_fault_holds_and_blocks_the_resume_until_it_clears():
    f = Flight(takeoff_alt_m=6.2)
    f.to_active()
    d = f.step(altitude_m=6.0, in_air=True, mode="OFFBOARD",
               tether_fault="tether span 10.20 m > 9 m")
    assert d.state is S.HOLD and d.commands == (sv.Intent.HOLD_MODE,)
    assert d.transition.event is E.TETHER_FAULT and "10.20 m" in d.transition.reason
    for _ in range(100):                                  # 2 s with the fault still there
        d = f.step(altitude_m=6.0, in_air=True, mode="AUTO.LOITER",
                   tether_fault="tether span 10.20 m > 9 m")
    assert d.state is S.HOLD
    for _ in range(60):                                   # cleared: resumes after recover_s
        d = f.step(altitude_m=6.0, in_air=True, mode="AUTO.LOITER")
    assert d.state is S.STREAMING


def test_runtime_tether_watchdog_span_and_force_for_two_tenths():
    """The runtime's watchdog: span from the quad's telemetry to the rover's odometry, force
    from the core's estimate; each must persist tether_fault_s (vehicle clock)."""
    import dataclasses as dc

    import numpy as np
    from test_gate import _runtime

    from companion.core.telemetry import RoverOdometry
    rt, _core, _buf, _d = _runtime(rover_xy=(0.0, 0.0))
    near = RoverOdometry(pos_m=np.array([[1.0, 2.0]]), yaw_rad=np.zeros(1), speed_m_s=np.zeros(1))
    far = dc.replace(near, pos_m=np.array([[1.0, 12.0]]))        # 11.7 m from the quad
    assert rt._tether_watch(10.0, near) is None
    assert rt._tether_watch(10.0, far) is None                  # not yet: 0 s
    assert rt._tether_watch(10.18, far) is None
    why = rt._tether_watch(10.2, far)
    assert why is not None and "span" in why
    assert rt._tether_watch(10.22, near) is None                # clears at once
    rt._outputs(_d, 1.0, True)                                  # a core step: a force estimate
    out = rt._last_out
    rt._last_out = dc.replace(out, force_on_quad_n=np.array([[0.0, 70.0, 0.0]]))
    rt.sup.state = S.ACTIVE
    assert rt._tether_watch(11.0, near) is None
    why = rt._tether_watch(11.2, near)
    assert why is not None and "force 70.0 N" in why


def test_shutdown_commands_hold_mode_when_flying():
    f = Flight(takeoff_alt_m=6.2)
    f.to_active()
    d = f.step(altitude_m=6.0, in_air=True, mode="OFFBOARD", shutdown=True)
    assert d.state is S.STOPPED and d.commands == (sv.Intent.HOLD_MODE,)
    assert d.rover is sv.RoverOut.ZERO
    g = Flight()
    d = g.step(shutdown=True)                         # on the ground: nothing to hold
    assert d.state is S.STOPPED and d.commands == ()


# --- the command sender ------------------------------------------------------------------------


def ack(cmd, result, ts=1, tc=191):
    return mav.MAVLink_command_ack_message(cmd, result, 0, 0, ts, tc)


def test_command_accepted_first_try():
    cs = CommandSender(own_system=1, own_component=191)
    h = cs.submit(400, [1.0], now=0.0)
    (m,) = cs.messages_to_send(0.0)
    assert (m.command, m.param1, m.confirmation, m.target_system, m.target_component) == \
        (400, 1.0, 0, 1, 1)
    assert cs.receive(ack(400, 0), 0.05)
    o = cs.next_outcome()
    assert (o.handle, o.result, o.attempts, o.finished_s) == (h, CommandResult.ACCEPTED, 1, 0.05)
    assert cs.deadline() is None


def test_command_retries_with_confirmation_then_times_out():
    cs = CommandSender(own_system=1, own_component=191, timing=CommandTiming(0.5, 4))
    cs.submit(176, [1, 6, 0], now=0.0)
    sent = cs.messages_to_send(0.0)
    while (d := cs.deadline()) is not None:
        sent += cs.messages_to_send(d)
    assert [m.confirmation for m in sent] == [0, 1, 2, 3]
    o = cs.next_outcome()
    assert o.result is CommandResult.TIMEOUT and o.attempts == 4 and o.finished_s == 2.0


def test_in_progress_waits_longer_without_resending_and_acks_for_others_ignored():
    cs = CommandSender(own_system=1, own_component=191,
                       timing=CommandTiming(0.5, 4, in_progress_timeout_s=3.0))
    cs.submit(22, [0] * 7, now=0.0)
    cs.messages_to_send(0.0)
    assert not cs.receive(ack(22, 0, ts=2), 0.1)      # for another system
    assert not cs.receive(ack(21, 0), 0.1)            # another command
    assert cs.receive(ack(22, 5), 0.2)                # IN_PROGRESS
    assert cs.deadline() == pytest.approx(3.2)
    assert cs.messages_to_send(1.0) == []             # no resend meanwhile
    assert cs.receive(ack(22, 4), 2.0)                # FAILED
    assert cs.next_outcome().result is CommandResult.FAILED
    assert cs.stats.unmatched_acks == 1


def test_same_id_queues_behind_and_rejections_map():
    cs = CommandSender(own_system=1, own_component=191)
    a = cs.submit(176, [1, 6], now=0.0)
    b = cs.submit(176, [1, 4, 3], now=0.0)
    (m1,) = cs.messages_to_send(0.0)
    assert m1.param2 == 6
    cs.receive(ack(176, 1), 0.1)                       # TEMPORARILY_REJECTED
    (m2,) = cs.messages_to_send(0.1)
    assert (m2.param2, m2.param3) == (4, 3)
    cs.receive(ack(176, 0), 0.2)
    o1, o2 = cs.next_outcome(), cs.next_outcome()
    assert (o1.handle, o1.result) == (a, CommandResult.TEMPORARILY_REJECTED)
    assert (o2.handle, o2.result) == (b, CommandResult.ACCEPTED)


# --- telemetry -> CoreInputs ------------------------------------------------------------------


def test_level_quad_facing_north_converts_by_hand():
    """Level, NED yaw 0 (facing north) = ENU Ψ = π/2; north 2 m, east 1 m, 5 m up, moving
    north at 1 m/s and climbing 0.5 m/s; FRD yaw rate +0.1 (clockwise) = FLU −0.1."""
    att = Attitude(100, (0.0, 0.0, 0.0), (0.0, 0.0, 0.1), 0.0)
    pos = LocalPosition(100, (2.0, 1.0, -5.0), (1.0, 0.0, -0.5), 0.0)
    tel = quad_telemetry(att, pos, 0.4, origin_enu_m=(10.0, 20.0, 0.0))
    np.testing.assert_allclose(tel.att_rad, [[0.0, 0.0, math.pi / 2]], atol=1e-12)
    np.testing.assert_allclose(tel.rates_rad_s, [[0.0, 0.0, -0.1]], atol=1e-12)
    np.testing.assert_allclose(tel.pos_m, [[11.0, 22.0, 5.0]])
    np.testing.assert_allclose(tel.vel_m_s, [[0.0, 1.0, 0.5]])
    np.testing.assert_allclose(tel.thrust_norm, [0.4])


def test_roll_pitch_signs_by_hand():
    """Facing east (NED yaw π/2 = ENU Ψ 0): FRD roll right-wing-down +0.1 is FLU Φ +0.1 (about
    the shared forward axis); FRD nose-up pitch +0.2 is FLU Θ −0.2 (y points left)."""
    phi, theta, psi = attitude.euler_ned_frd_to_enu_flu(0.1, 0.2, math.pi / 2)
    assert (phi, theta, psi) == pytest.approx((0.1, -0.2, 0.0), abs=1e-12)
    # the thrust axis of that attitude: nose up tilts thrust backwards (−x east) and right
    # wing down tilts it to the right (−y north... i.e. south)
    r = attitude.rotation_zyx(phi, theta, psi)
    assert r[0, 2] < 0 and r[1, 2] < 0


def test_euler_matrix_form_equals_closed_form_and_inverts():
    rng = np.random.default_rng(1)
    for _ in range(200):
        r, p, y = rng.uniform(-1.4, 1.4), rng.uniform(-1.4, 1.4), rng.uniform(-3.1, 3.1)
        a = attitude.euler_ned_frd_to_enu_flu(r, p, y)
        want_psi = (math.pi / 2 - y + math.pi) % (2 * math.pi) - math.pi
        assert a[0] == pytest.approx(r, abs=1e-9) and a[1] == pytest.approx(-p, abs=1e-9)
        assert math.cos(a[2] - want_psi) == pytest.approx(1.0, abs=1e-12)
        back = attitude.euler_enu_flu_to_ned_frd(*a)
        assert back[:2] == pytest.approx((r, p), abs=1e-9)
        assert math.cos(back[2] - y) == pytest.approx(1.0, abs=1e-12)


def test_setpoint_enu_to_ned_by_hand():
    pos, vel, yaw = enu_setpoint_to_ned([11.0, 22.0, 6.2, 0.3, 0.4, 0.0, 0.0],
                                        origin_enu_m=(10.0, 20.0, 0.0))
    assert pos == pytest.approx((2.0, 1.0, -6.2))
    assert vel == pytest.approx((0.4, 0.3, -0.0))
    assert yaw == pytest.approx(math.pi / 2)          # ENU east = NED 90°


def test_thrust_from_imu_hover_is_hover_thrust():
    assert thrust_from_imu(-9.81, 0.383, 9.81) == pytest.approx(0.383)
    assert thrust_from_imu(-2 * 9.81, 0.383, 9.81) == pytest.approx(0.766)
    assert thrust_from_imu(5.0, 0.383, 9.81) == 0.0


def test_cache_detects_autopilot_and_mode_and_rejects_bad_values():
    c = TelemetryCache()
    hb = mav.MAVLink_heartbeat_message(2, 12, 1 | 128, (6 << 16), 4, 3)
    c.receive(hb, 1, 1, 1.0)
    assert c.autopilot == "px4" and c.heartbeat.mode == "OFFBOARD" and c.heartbeat.armed
    c.receive(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 1, 190, 1.1)   # a GCS
    assert c.heartbeat.t_s == 1.0
    c.receive(mav.MAVLink_attitude_message(5, float("nan"), 0, 0, 0, 0, 0), 1, 1, 1.2)
    assert c.attitude is None and c.rejected == {"ATTITUDE": 1}
    c.receive(mav.MAVLink_attitude_message(5, 0, 0, 0, 0, 0, 0), 2, 1, 1.2)  # other system
    assert c.attitude is None
    ap = TelemetryCache()
    ap.receive(mav.MAVLink_heartbeat_message(2, 3, 81 | 8, 4, 4, 3), 1, 1, 0.0)
    assert ap.autopilot == "ardupilot" and ap.heartbeat.mode == "GUIDED"
    assert ap.telemetry_age(0.0) == math.inf



def test_cache_keeps_every_stamped_sample_and_projects_the_autopilot_clock():
    """Every finite ATTITUDE / LOCAL_POSITION_NED / ATTITUDE_TARGET goes to the sample queue,
    an overtaken one too (the cached value keeps the newer); the projected clock is the wall
    clock plus the largest (stamp − arrival) of the window: the fastest sample's."""
    c = TelemetryCache()
    c.receive(mav.MAVLink_attitude_message(1040, 0, 0, 0, 0, 0, 0), 1, 1, 10.045)   # 5 ms
    c.receive(mav.MAVLink_attitude_message(1000, 0, 0, 0, 0, 0, 0), 1, 1, 10.150)   # 150 ms
    c.receive(mav.MAVLink_attitude_message(1020, 0, 0, 0, 0, 0, 0), 1, 1, 10.160)   # 140 ms
    c.receive(mav.MAVLink_local_position_ned_message(1020, 1, 2, 3, 0, 0, 0), 1, 1, 10.161)
    c.receive(mav.MAVLink_attitude_target_message(1020, 7, [1, 0, 0, 0], 0, 0, 0, 0.4),
              1, 1, 10.162)
    assert c.attitude.time_boot_ms == 1040 and c.rejected == {"ATTITUDE:reordered": 2}
    assert [(k, st) for k, st, _ in c.samples] == [
        ("attitude", 1040), ("attitude", 1000), ("attitude", 1020), ("position", 1020),
        ("thrust", 1020)]
    (s_pos,) = [s for s in eso_samples(c.samples, (5.0, 0.0, 0.0)) if s.kind == "position"]
    np.testing.assert_allclose(s_pos.values[:3], [7.0, 1.0, -3.0])   # NED → ENU + origin
    assert c.projected_clock(10.200, 1.0) == pytest.approx(10.200 + 1.040 - 10.045)
    # the fast one leaves the window: the next fastest (140 ms) sets it; then none is left
    assert c.projected_clock(11.100, 1.0) == pytest.approx(11.100 + 1.020 - 10.160)
    assert c.projected_clock(11.200, 1.0) is None


# --- per-autopilot commands, URLs, mission -----------------------------------------------------


def test_intent_commands_per_autopilot():
    (cmd, p), = intent_commands(sv.Intent.TAKEOFF, "px4", armed=True, takeoff_alt_m=6.2,
                                home_amsl_m=488.0, hold_mode="AUTO.LOITER")
    assert cmd == 22 and p[6] == pytest.approx(494.2) and math.isnan(p[0])
    (cmd, p), = intent_commands(sv.Intent.TAKEOFF, "ardupilot", armed=True, takeoff_alt_m=6.2,
                                home_amsl_m=None, hold_mode="LOITER")
    assert cmd == 22 and p == (0.0,) * 6 + (6.2,)
    (cmd, p), = intent_commands(sv.Intent.CONTROL_MODE, "px4", armed=True, takeoff_alt_m=None,
                                home_amsl_m=None, hold_mode="AUTO.LOITER")
    assert (cmd, p[0], p[1], p[2]) == (176, 129.0, 6.0, 0.0)
    (cmd, p), = intent_commands(sv.Intent.HOLD_MODE, "ardupilot", armed=True,
                                takeoff_alt_m=None, home_amsl_m=None, hold_mode="BRAKE")
    assert (cmd, p[1]) == (176, 17.0)
    assert takeoff_steps("ardupilot")[0] is sv.Intent.CONTROL_MODE
    msgs, cmds = stream_requests("ardupilot", 50.0)
    assert {m.req_stream_id for m in msgs} == {1, 2, 6, 10} and all(m.start_stop for m in msgs)
    assert {c[1][0]: c[1][1] for c in cmds} == {30.0: 2e4, 32.0: 2e4, 83.0: 2e4, 245.0: 2e5,
                                                33.0: 1e6,    # GPI: home altitude, 1 Hz
                                                105.0: 2e5}   # the thrust's fallback, 5 Hz
    msgs, cmds = stream_requests("px4", 50.0)
    assert msgs == []
    rates = {c[1][0]: c[1][1] for c in cmds}
    assert rates == {30.0: 2e4, 32.0: 2e4, 83.0: 2e4, 245.0: 2e5, 33.0: 1e6, 105.0: 2e5,
                     31.0: -1.0, 331.0: -1.0, 74.0: -1.0, 85.0: -1.0}   # PX4's, unread: off
    kept = {c[1][0] for c in stream_requests("px4", 50.0, quiet_unused=False)[1]}
    assert kept == {30.0, 32.0, 83.0, 245.0, 33.0, 105.0}
    full = {c[1][0]: c[1][1] for c in stream_requests("px4", 50.0, imu_interval_us=2e4)[1]}
    assert full[105.0] == 2e4


def test_highres_imu_asked_at_the_control_rate_once_the_thrust_goes_missing(monkeypatch):
    """HIGHRES_IMU comes at 5 Hz while ATTITUDE_TARGET brings the thrust; 0.25 s without a
    thrust while the telemetry flows, the link asks for it at the control rate (one
    SET_MESSAGE_INTERVAL, once), and its stream requests ask that rate from then on."""
    from companion.mavlink_link import MavlinkLink
    from protocols.mavlink.codec import Codec
    ap = Codec(1, 1)
    m = ap.mav
    link = MavlinkLink(parse_url("udpout:127.0.0.1:14540"), rate_hz=50.0)
    out = link.open_memory()

    def telemetry(t, thrust=True):
        frames = [m.heartbeat_encode(2, 12, 157, 393216, 4, 3),
                  m.attitude_encode(int(t * 1000), 0, 0, 0, 0, 0, 0),
                  m.local_position_ned_encode(int(t * 1000), 0, 0, -3, 0, 0, 0)]
        if thrust:
            frames.append(m.attitude_target_encode(int(t * 1000), 7, [1, 0, 0, 0], 0, 0, 0,
                                                    0.4))
        for f in frames:
            link.receive_bytes(ap.encode(f), t)

    def imu_requests():
        return [msg for msg in (Codec().receive_bytes(raw) for raw in out)
                for msg in msg if msg.get_type() == "COMMAND_LONG" and msg.command == 511
                and msg.param1 == 105]

    telemetry(0.0)
    link._streams_for, link._last_streams_s = "px4", 0.0   # the stream round accepted
    for k in range(1, 40):   # 0.78 s: the thrust stops at 0.2 s
        t = k * 0.02
        telemetry(t, thrust=t <= 0.2)
        link.service(t)
    reqs = imu_requests()
    assert len(reqs) == 1 and reqs[0].param2 == 2e4 and link.imu_full
    link.service(0.9)
    assert len(imu_requests()) == 1                          # once
    from companion import mavlink_link
    asked = []
    real = mavlink_link.stream_requests
    monkeypatch.setattr(mavlink_link, "stream_requests",
                        lambda *a, **k: asked.append(k["imu_interval_us"]) or real(*a, **k))
    link._streams_for = None                                 # telemetry lost: a new round
    link.service(10.0)
    assert asked == [2e4]


def test_urls():
    assert str(parse_url("udpin:0.0.0.0:14540")) == "udpin:0.0.0.0:14540"
    assert str(parse_url("tcp://127.0.0.1:5760")) == "tcp:127.0.0.1:5760"
    for bad in ("serial:/dev/ttyACM0", "udpin:127.0.0.1", "tcp:h:99999", "udpin:h:x"):
        with pytest.raises(ValueError):
            parse_url(bad)


def test_scenario_roles_follow_the_trigger():
    from companion.core.roles import QUAD_LEADS, ROVER_LEADS
    from companion.core.telemetry import RoverOdometry

    circle = mi.ScenarioRoles(mi.load("circle"))
    assert circle.role(49.99, None) == QUAD_LEADS and circle.role(50.0, None) == ROVER_LEADS
    course = mi.ScenarioRoles(mi.load("obstacle-course"))

    def odom(x_m):
        return RoverOdometry(pos_m=np.array([[x_m, 0.0]]), yaw_rad=np.zeros(1),
                             speed_m_s=np.zeros(1))
    assert course.role(0.0, None) is None                 # no odometry: no grant
    assert course.role(0.0, odom(5.0)) == QUAD_LEADS
    assert course.role(0.0, odom(13.0)) == ROVER_LEADS     # 2 m from the obstacle at x = 15 m


def test_core_overrides_like_the_loop():
    from companion.core import core as cc
    from companion.core.params import WorldParams
    from sitl import loop
    over = {"admittance.mass_kg": 5.0, "noise.position_m": 0.02, "quad.mass_kg": 1.2,
            "core.variant": "without_velocity_estimation"}
    _, want = loop.apply_overrides(WorldParams(), cc.CoreParams(), over)
    assert mi.apply_core_overrides(cc.CoreParams(), over) == want
    with pytest.raises(mi.MissionError):
        mi.apply_core_overrides(cc.CoreParams(), {"admittance.nope": 1.0})


def test_lockstep_spin_flag_takes_milliseconds_and_refuses_bad_values(capsys):
    from companion import cli

    p = cli.build_parser()
    assert p.parse_args(["--lockstep"]).lockstep_spin == 3.0
    assert p.parse_args(["--lockstep", "--lockstep-spin", "0"]).lockstep_spin == 0.0
    for bad in ("-1", "nan", "inf", "x"):
        with pytest.raises(SystemExit) as e:
            p.parse_args(["--lockstep-spin", bad])
        assert e.value.code == 2
        assert "--lockstep-spin" in capsys.readouterr().err


def test_mission_end_waits_for_the_autopilots_own_report():
    """The mission completes on the projected clock only once the newest ATTITUDE stamp has
    reached its end too (a CI run stopped 200 ms early under jitter, before its last
    setpoints); without --mission-start the mission clock is the companion's own."""
    from types import SimpleNamespace

    from companion.mavlink_state import Attitude
    from companion.runtime import Runtime

    def rt(stamp_ms, start):
        att = None if stamp_ms is None else Attitude(stamp_ms, (0.0, 0.0, 0.0), (0.0,) * 3, 0.0)
        return SimpleNamespace(mav=SimpleNamespace(cache=SimpleNamespace(attitude=att)),
                               cfg=SimpleNamespace(mission_start_s=start),
                               mission=SimpleNamespace(duration_s=30.0))

    assert not Runtime._reported_mission_end(rt(44_840, 15.0))   # the newest lags: fly on
    assert Runtime._reported_mission_end(rt(45_000, 15.0))
    assert Runtime._reported_mission_end(rt(45_020, 15.0))
    assert Runtime._reported_mission_end(rt(1_000, None))
    assert Runtime._reported_mission_end(rt(None, 15.0))


def _odom_sample(stamp_ns, x):
    from companion.core.telemetry import RoverOdometry
    from companion.rover_link import OdomSample
    return OdomSample(RoverOdometry(pos_m=np.array([[x, 0.0]]), yaw_rad=np.zeros(1),
                                    speed_m_s=np.zeros(1)), stamp_ns, 0.0)


class _LateRover:
    """A RoverLink (unopened) whose poll delivers queued samples, one per poll."""

    def __init__(self, now, later=()):
        import zenoh

        from companion.rover_link import RoverLink
        from protocols.zenoh_keys import RoverTopics, rover_keys
        self.link = RoverLink(zenoh.Config(), rover_keys("bridge", RoverTopics()))
        for o in now:
            self.link.recent.append(o)
            self.link.odom = o
        self.later = list(later)
        self.polls = 0
        self.link.poll = self.poll   # type: ignore[method-assign]

    def poll(self, now):
        self.polls += 1
        if self.later:
            o = self.later.pop(0)
            self.link.recent.append(o)
            self.link.odom = o


def test_rover_link_at_stamp_finds_the_newest_sample_within_the_tolerance():
    r = _LateRover([_odom_sample(s, float(i)) for i, s in
                    enumerate((20_000_000, 40_000_000, 40_000_000, 60_000_000))]).link
    assert r.at_stamp(40_000_000, 0).odom.pos_m[0, 0] == 2.0        # the newer duplicate
    assert r.at_stamp(40_400_000, 500_000).odom.pos_m[0, 0] == 2.0
    assert r.at_stamp(50_000_000, 500_000) is None
    assert r.at_stamp(20_000_000, 0).odom.pos_m[0, 0] == 0.0


def test_lockstep_odometry_is_paired_with_the_attitude_by_stamp():
    """In lockstep the tick's odometry is the sample stamped at the ATTITUDE's time, though a
    newer one (the SITL sends each a tick ahead) is in; one not in yet is waited for; a rover
    on another clock misses once (a bounded wait), then the newest is taken without waiting
    until a stamp matches again."""
    from types import SimpleNamespace

    from companion.runtime import Runtime

    def rt(rover):
        return SimpleNamespace(rover=rover.link, _odom_each_tick=True, _tick_odom=None,
                               stats=SimpleNamespace(odom_waits_missed=0), clock=lambda: 0.0)

    early = _LateRover([_odom_sample(1_000_000_000, 1.0), _odom_sample(1_020_000_000, 2.0)])
    r = rt(early)
    Runtime._await_odometry(r, 1000)
    assert Runtime._odom(r).odom.pos_m[0, 0] == 1.0 and early.polls == 0
    assert early.link.odom.odom.pos_m[0, 0] == 2.0                  # not the newest

    late = _LateRover([_odom_sample(980_000_000, 0.0)],
                      [_odom_sample(990_000_000, 9.0), _odom_sample(1_000_000_000, 1.0)])
    r = rt(late)
    Runtime._await_odometry(r, 1000)
    assert Runtime._odom(r).odom.pos_m[0, 0] == 1.0 and late.polls == 2
    assert r.stats.odom_waits_missed == 0

    ahead = _LateRover([_odom_sample(980_000_000, 0.0), _odom_sample(1_020_000_000, 2.0)])
    r = rt(ahead)                                # the tick's own lost: not the next one
    Runtime._await_odometry(r, 1000)
    assert r.stats.odom_waits_missed == 1 and Runtime._odom(r).odom.pos_m[0, 0] == 0.0

    wall = _LateRover([_odom_sample(1_765_000_000_000_000_000, 5.0)])   # a wall-clock rover
    r = rt(wall)
    Runtime._await_odometry(r, 1000)
    assert r.stats.odom_waits_missed == 1 and Runtime._odom(r).odom.pos_m[0, 0] == 5.0
    polls = wall.polls
    Runtime._await_odometry(r, 1020)                                # no second wait
    assert wall.polls == polls and r.stats.odom_waits_missed == 1
    assert Runtime._odom(r).odom.pos_m[0, 0] == 5.0


def test_select_spinning_ready_ends_the_spin():
    """``ready`` (a Zenoh ring outside the selector) ends the spin at once; without it the
    wait runs its course."""
    import selectors
    import socket
    import time

    from companion.lockstep import select_spinning

    a, b = socket.socketpair()
    try:
        sel = selectors.DefaultSelector()
        sel.register(a, selectors.EVENT_READ)
        calls = []

        def ready():
            calls.append(1)
            return len(calls) >= 3

        t0 = time.monotonic()
        assert select_spinning(sel, 5.0, 5.0, ready) == []
        assert len(calls) == 3 and time.monotonic() - t0 < 2.0
        t0 = time.monotonic()
        assert select_spinning(sel, 0.05, 0.02) == []
        assert time.monotonic() - t0 >= 0.045
        b.send(b"x")
        assert len(select_spinning(sel, 5.0, 5.0, lambda: False)) == 1
        sel.close()
    finally:
        a.close()
        b.close()


def test_freeze_startup_heap_moves_the_live_objects_out_of_the_collectors_reach():
    import gc

    from companion.lockstep import freeze_startup_heap

    before = gc.get_freeze_count()
    try:
        freeze_startup_heap()
        assert gc.get_freeze_count() > before
    finally:
        gc.unfreeze()


def test_a_wait_budget_counts_only_the_time_the_process_ran():
    """``WaitBudget``: polls a few ms apart spend it; a gap longer than ``gap_s`` between
    two polls (the machine paused) is not counted; whatever the pauses, it is spent after
    ``max_wall_s`` of wall time."""
    from companion.lockstep import WaitBudget

    t = [100.0]

    def poll(b: WaitBudget, dt: float) -> float:
        t[0] += dt
        return b.left()

    b = WaitBudget(0.010, gap_s=0.002, max_wall_s=0.5, clock=lambda: t[0])
    for _ in range(5):   # 5 ms of polling, 1 ms apart
        assert poll(b, 0.001) > 0.0
    assert poll(b, 0.130) == pytest.approx(0.005)   # a 130 ms pause: not counted
    assert b.paused_s == pytest.approx(0.130)
    assert poll(b, 0.0015) == pytest.approx(0.0035)   # counted again
    assert poll(b, 0.0015) == pytest.approx(0.0020)
    assert poll(b, 0.0015) == pytest.approx(0.0005)
    assert poll(b, 0.0015) < 0.0   # spent: 10 ms of polling in all
    # pauses without end: spent at max_wall_s all the same
    h = WaitBudget(0.010, gap_s=0.002, max_wall_s=0.5, clock=lambda: t[0])
    spent_at = None
    for k in range(1, 40):
        if poll(h, 0.11) <= 0.0:
            spent_at = k
            break
    assert spent_at == 5   # 5 pauses of 110 ms: past 0.5 s of wall time
