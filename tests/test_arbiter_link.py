"""The arbiter's adapters glued back to back on a manual clock: the companion's
:class:`~companion.arbiter_link.ArbiterHost` / :class:`~companion.arbiter_link.ArbiterRoles`
and the SITL rover's :class:`~sitl.rover_node.RoverCore` in arbiter mode, exchanging the same
bytes the Zenoh query/reply carries, with one tick of delay each way; plus one loopback run of
the real queryable and ``get`` (marked e2e)."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
from sitl_mavlink_helpers import circle_scenario

from companion import mission as mi
from companion import scenario as scn
from companion.arbiter_link import ArbiterHost, ArbiterLink, ArbiterRoles
from companion.core import roles
from companion.core.params import WorldParams
from protocols import arbiter as arb
from protocols import ros2, zenoh_keys
from sitl.host import WorldHost
from sitl.rover_node import REASON_FENCED, RoverCore, RoverNodeParams

DT = 0.02
LEASE = arb.ArbiterParams()

SCHEDULE = circle_scenario('t-circle', 20.0, (3.0,))

OBSTACLE = SCHEDULE.replace('trigger = "schedule"', 'trigger = "obstacles"').replace(
    "switch_times_s = [3.0]", "detection_range_m = 1.5") + """
[[obstacles]]
center_m = [0.5, 0.0]
radius_m = 0.2
"""


def twist(v: float) -> bytes:
    return ros2.encode_twist(ros2.TwistCmd.planar(v, 0.0))


class Pair:
    """Companion (arbiter + quad participant) and rover core on one simulated clock; queries
    and replies, and cmd_vel, each take one tick."""

    def __init__(self, tmp_path, text: str = SCHEDULE, *, ahead: bool = False,
                 extra_service: bool = False) -> None:
        self.ahead = ahead
        self.extra_service = extra_service
        """After each of its ticks the companion asks for its role once more at the same
        clock reading (the lockstep runtime's wall-clock ticks between two SITL ticks)."""
        """The rover's arbiter part of each tick runs before its cmd_vel intake and its tick
        (RoverCore.arbiter_step: lockstep's RoverNode.arbiter_ahead), polls sent then."""
        self.wheels: list[tuple[float, float]] = []
        path = tmp_path / "scen.toml"
        path.write_text(text)
        sc = scn.load(str(path))
        self.host = WorldHost(WorldParams(), np.array([0.0, 0.0, 6.2]),
                              np.array([0.0, 0.0, 0.0]))
        self.rover = RoverCore(self.host, RoverNodeParams(), scenario=sc)
        self.rover.use_arbiter()
        self.t = 0.0
        self.ah = ArbiterHost(mi.Mission(sc))
        self.roles = ArbiterRoles(self.ah, None, lambda: self.t)
        self.companion_alive = True
        self._queries: list[bytes] = []
        self._replies: list[bytes] = []
        self._cmds: list[bytes] = []
        self.accepted_not_following = 0
        self.two_leaders = 0
        self.quad_roles: list[tuple[float, int | None]] = []

    def tick(self) -> None:
        t = self.t
        # companion: answer last tick's queries, then its own tick
        if self.companion_alive:
            for q in self._queries:
                self._replies += self.ah.answer(q, t)
            role = self.roles.role(t, None)
            self.quad_roles.append((t, role))
            tag = self.roles.rover_command_tag(False)
            cmds = [tag] if tag is not None and role == roles.QUAD_LEADS else []
            if self.extra_service:
                self.roles.role(t, None)
        else:
            cmds = []
        self._queries = []
        # rover: replies and commands from the last tick, then its tick, then its queries
        for r in self._replies:
            self.rover.arbiter_receive(r, t)
        self._replies = []
        if self.ahead:
            self.rover.arbiter_step(t)
            self._queries += self.rover.arbiter_outgoing(t)
        for tag in self._cmds:
            p = self.rover.participant
            assert p is not None
            following = p.role(t) is arb.Role.FOLLOW
            if self.rover.ingest_cmd_vel(twist(0.4), tag, t) is None and not following:
                self.accepted_not_following += 1
        self._cmds = cmds
        self.rover.tick(t)
        self.wheels.append(tuple(self.host.rover_cmd.tolist()))
        if not self.ahead:
            self._queries += self.rover.arbiter_outgoing(t)
        quad_leads = self.ah.role(t) is arb.Role.LEAD
        if quad_leads and self.rover.role is arb.Role.LEAD:
            self.two_leaders += 1
        self.t = round(t + DT, 9)

    def run_until(self, t_end: float) -> None:
        while self.t < t_end - 1e-9:
            self.tick()


def test_arbiter_step_ahead_of_the_tick_makes_the_same_decisions(tmp_path):
    """The rover's participant step run ahead of the cmd_vel intake and the tick (lockstep's
    RoverNode.arbiter_ahead) gives the same role changes, fencing verdicts and wheel commands,
    tick for tick, through a scheduled handover and back (0.5 s leases, 0.1 s polls)."""
    text = SCHEDULE.replace("[3.0]", "[3.0, 6.0]")
    a, b = Pair(tmp_path, text), Pair(tmp_path, text, ahead=True)
    for pair in (a, b):
        pair.run_until(9.0)
    assert a.rover.role_changes == b.rover.role_changes
    assert [r for _, r, _ in a.rover.role_changes].count(arb.Role.LEAD) == 1
    assert a.wheels == b.wheels and a.quad_roles == b.quad_roles
    assert (a.rover.accepted, a.rover.rejected) == (b.rover.accepted, b.rover.rejected)
    assert a.two_leaders == b.two_leaders == 0


def test_a_second_service_at_the_same_clock_changes_nothing(tmp_path):
    """The lockstep companion also ticks on the wall clock between two SITL ticks (its
    watchdogs'), at the same autopilot clock reading. Such a tick must not move the arbiter
    exchange on: it once sent the quad's release of a revoked lead a tick early, so the
    rover's next poll was granted 0.12 s sooner -- in about one lockstep circle in 30-60, by
    when the wall-clock tick fell. With ``ArbiterHost.service`` doing nothing at a clock
    reading it has served, every role change, wheel command and verdict is the same tick for
    tick, both ways through the swap (without that, the rover leads a poll earlier here)."""
    # the swap at each phase of the rover's 0.1 s polls: one of them falls on a poll
    for switch_s, ahead in itertools.product((3.0, 3.02, 3.04, 3.06, 3.08, 3.1), (False, True)):
        text = SCHEDULE.replace("[3.0]", f"[{switch_s}, 6.0]")
        a = Pair(tmp_path, text, ahead=ahead)
        b = Pair(tmp_path, text, ahead=ahead, extra_service=True)
        for pair in (a, b):
            pair.run_until(7.0)
        assert a.rover.role_changes == b.rover.role_changes
        assert a.wheels == b.wheels and a.quad_roles == b.quad_roles
        assert (a.rover.accepted, a.rover.rejected) == (b.rover.accepted, b.rover.rejected)
        assert a.two_leaders == b.two_leaders == 0


def first(changes, role, after=0.0):
    return next(t for t, r, _ in changes if r is role and t >= after)


def test_schedule_handover_quad_then_rover_one_leader_and_fenced(tmp_path):
    p = Pair(tmp_path)
    p.run_until(6.0)
    quad = [(t, r) for t, r in p.quad_roles]
    t_quad_lead = next(t for t, r in quad if r == roles.QUAD_LEADS)
    assert t_quad_lead <= LEASE.quiet_s + 0.15          # the arbiter's quiet period, then a poll
    assert first(p.rover.role_changes, arb.Role.FOLLOW) <= t_quad_lead + 0.15
    t_rover_lead = first(p.rover.role_changes, arb.Role.LEAD)
    # the switch is at mission time 3 s: revoke at the quad's next poll, release, grant the
    # rover at its next poll: ≈ R + a few ticks
    assert 3.0 < t_rover_lead <= 3.0 + 2 * LEASE.renew_period_s + 3 * DT
    t_quad_follow = next(t for t, r in quad if r == roles.ROVER_LEADS)
    assert t_rover_lead <= t_quad_follow <= t_rover_lead + LEASE.renew_period_s + DT
    # the quad holds in between, never leads after the switch; never two leaders
    assert all(r is None for t, r in quad if 3.0 + LEASE.renew_period_s < t < t_quad_follow
               and t > next(t2 for t2, r2 in quad if t2 > 3.0 and r2 is None) - 1e-9)
    assert not any(r == roles.QUAD_LEADS for t, r in quad if t >= t_rover_lead)
    assert p.two_leaders == 0
    # cmd_vel: applied only while following; the companion stops tagging at the revoke
    assert p.rover.accepted > 50 and p.accepted_not_following == 0
    assert p.roles.rover_command_tag(False) is None
    assert p.rover.leader and p.rover.role is arb.Role.LEAD
    assert np.linalg.norm(p.host.rover_cmd) > 0.0     # driving its path


def test_companion_gone_rover_holds_within_its_lease_plus_a_tick(tmp_path):
    p = Pair(tmp_path)
    p.run_until(5.0)                     # the rover leads since ≈ 3.1 s, driving its path
    assert p.rover.role is arb.Role.LEAD and np.linalg.norm(p.host.rover_cmd) > 0
    p.companion_alive = False
    t_kill = p.t
    p.run_until(6.0)
    t_hold = first(p.rover.role_changes, arb.Role.HOLD, after=t_kill)
    last = max(t for t, _, _ in p.rover.role_changes if t < t_hold)
    assert p.rover.last_reply_s is not None and p.rover.last_reply_s <= t_kill
    # the lease counts from the send of the last renewed request (≤ last reply), on the
    # holder's side L(1−2ρ) − g = 0.47 s
    assert t_hold - t_kill <= LEASE.lease_s + DT
    assert t_hold - p.rover.last_reply_s <= LEASE.holder_lease_s + DT
    assert last <= t_kill
    assert np.all(p.host.rover_cmd == 0.0)
    print(f"\nrover HOLD {1e3 * (t_hold - t_kill):.0f} ms after the companion's last tick "
          f"(last reply {1e3 * (t_hold - p.rover.last_reply_s):.0f} ms before)")


def test_obstacle_rover_asks_and_gets_the_lead(tmp_path):
    p = Pair(tmp_path, OBSTACLE)
    p.run_until(2.0)
    assert p.rover.participant is not None and p.rover.participant.wants_lead
    assert p.rover.role is arb.Role.LEAD
    assert p.ah.role(p.t) is arb.Role.FOLLOW
    assert p.two_leaders == 0 and p.accepted_not_following == 0


def test_untagged_cmd_vel_only_while_following(tmp_path):
    p = Pair(tmp_path)
    assert p.rover.ingest_cmd_vel(twist(0.3), None, 0.0) == "not_following"
    p.run_until(1.0)
    assert p.rover.role is arb.Role.FOLLOW
    assert p.rover.ingest_cmd_vel(twist(0.3), None, p.t) is None
    # a tag from a future epoch is refused and makes the rover hold (it no longer knows)
    bad = arb.encode(arb.EpochTag(99, p.t))
    assert p.rover.ingest_cmd_vel(twist(0.3), bad, p.t) == REASON_FENCED
    p.rover.tick(p.t)
    assert p.rover.role is arb.Role.HOLD and np.all(p.host.rover_cmd == 0.0)


def test_a_command_of_an_older_epoch_is_fenced(tmp_path):
    text = SCHEDULE.replace("switch_times_s = [3.0]", "switch_times_s = [2.0, 4.0]")
    p = Pair(tmp_path, text)
    p.run_until(1.5)
    old = p.roles.rover_command_tag(False)
    assert old is not None and arb.decode(old) == arb.EpochTag(1, p.t)
    p.run_until(5.0)                   # rover led in epoch 2, the quad leads again in epoch 3
    assert p.rover.role is arb.Role.FOLLOW and p.rover.participant is not None
    assert p.rover.participant.epoch == 3
    assert p.rover.ingest_cmd_vel(twist(0.3), old, p.t) == REASON_FENCED
    assert p.rover.ingest_cmd_vel(twist(0.3), p.roles.rover_command_tag(False), p.t) is None
    assert p.two_leaders == 0 and p.accepted_not_following == 0


def test_arbiter_key():
    assert zenoh_keys.arbiter_key("") == "arbiter"
    assert zenoh_keys.arbiter_key("/botX/") == "botX/arbiter"
    for style in ("bridge", "rmw_zenoh"):
        k = zenoh_keys.rover_keys(style, zenoh_keys.RoverTopics(namespace="r1"))
        assert k.arbiter == "r1/arbiter"


def _loopback_confs():
    import socket

    import zenoh
    from sitl_mavlink_helpers import free_port

    port = free_port(socket.SOCK_STREAM)

    def conf(listen: bool) -> zenoh.Config:
        c = zenoh.Config()
        c.insert_json5("mode", '"peer"')
        c.insert_json5("scouting/multicast/enabled", "false")
        if listen:
            c.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
        else:
            c.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
        return c
    return conf(True), conf(False)


def _loopback_rover(tmp_path):
    """A Zenoh rover node with an arbiter participant listening on loopback, the companion's
    ArbiterHost for its scenario (a schedule that never switches), and the config that
    connects to the node."""
    from sitl.rover_node import RoverNode

    listen, connect = _loopback_confs()
    path = tmp_path / "scen.toml"
    path.write_text(SCHEDULE.replace("[3.0]", "[100.0]"))
    sc = scn.load(str(path))
    host = WorldHost(WorldParams(), np.array([0.0, 0.0, 6.2]), np.array([0.0, 0.0, 0.0]))
    node = RoverNode(host, listen, RoverNodeParams(), scenario=sc)
    node.use_arbiter()
    return node, ArbiterHost(mi.Mission(sc)), connect


def _await_queryable(session, key: str, timeout_s: float = 10.0) -> None:
    """Until ``session`` has a route to a queryable on ``key``: Zenoh propagates a new
    queryable's declaration to the peer asynchronously, and a get sent before it arrives
    completes with no reply (the query never reaches the queryable)."""
    querier = session.declare_querier(key)
    try:
        end = time.monotonic() + timeout_s
        while not querier.matching_status.matching:
            assert time.monotonic() < end, f"no queryable on {key!r} within {timeout_s} s"
            time.sleep(0.005)
    finally:
        querier.undeclare()


@pytest.mark.e2e
@pytest.mark.timeout(60)
def test_queries_taken_while_waiting_are_answered_between_ticks(tmp_path):
    """Lockstep: the runtime's spin asks ``take_queries`` (True once a poll waits), and
    ``answer_queries`` answers every waiting one between ticks -- what the SITL waits for
    before it sends the tick's burst -- and the rover gets to follow on those answers alone."""
    import zenoh

    node, ah, connect = _loopback_rover(tmp_path)
    clock = [0.0]
    with node, zenoh.open(connect) as s:
        link = ArbiterLink(ah, zenoh_keys.arbiter_key("")).open(s)
        _await_queryable(node.session, zenoh_keys.arbiter_key(""))   # or the first poll is lost
        rs = ArbiterRoles(ah, link, lambda: clock[0])
        answered = 0
        try:
            end = time.monotonic() + 20
            while node.core.role is not arb.Role.FOLLOW and time.monotonic() < end:
                sent = node.queries
                node.tick(clock[0])
                polled = node.queries - sent
                until = time.monotonic() + (1.0 if polled else 0.0)
                while not rs.take_queries() and time.monotonic() < until:
                    time.sleep(0.001)
                before = ah.queries
                assert before == answered                # taken in, not answered
                rs.answer_queries()
                answered = ah.queries
                assert answered - before == polled, (answered, before, polled)
                until = time.monotonic() + 1.0
                while node.awaiting_replies() and time.monotonic() < until:
                    time.sleep(0.001)
                assert node.awaiting_replies() == 0      # the replies reach the rover
                ah.service(clock[0], clock[0])
                time.sleep(0.005)
                clock[0] += DT
        finally:
            link.close()
    assert node.core.role is arb.Role.FOLLOW and answered > 0


@pytest.mark.e2e
@pytest.mark.timeout(60)
def test_queryable_and_get_on_loopback(tmp_path):
    """The real adapters on two Zenoh sessions: the rover node's get reaches the companion's
    queryable and the replies make it follow; the tick never waits for them."""
    import zenoh

    node, ah, connect = _loopback_rover(tmp_path)
    clock = [0.0]
    with node, zenoh.open(connect) as s:
        link = ArbiterLink(ah, zenoh_keys.arbiter_key("")).open(s)
        rs = ArbiterRoles(ah, link, lambda: clock[0])
        worst = 0.0
        try:
            end = time.monotonic() + 20
            while node.core.role is not arb.Role.FOLLOW and time.monotonic() < end:
                t0 = time.perf_counter()
                node.tick(clock[0])
                worst = max(worst, time.perf_counter() - t0)
                rs.role(clock[0], None)
                time.sleep(0.005)
                clock[0] += DT
        finally:
            link.close()
    assert node.core.role is arb.Role.FOLLOW
    assert ah.role(clock[0]) is arb.Role.LEAD and ah.queries > 0
    assert worst < 0.05, f"a tick took {worst * 1e3:.1f} ms"
