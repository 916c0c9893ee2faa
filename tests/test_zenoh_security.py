"""Zenoh security (issue 9 item 4): the shipped ``--zenoh-config`` files on 127.0.0.1.

A router (``skyleash-sitl router``, a zenoh-python session in router mode, in a child process
stopped by its PID) runs ``router_usrpwd.json5`` or ``router_mtls.json5`` from
``companion/zenoh_configs/`` with only paths and port rewritten (``tests/zenoh_helpers.py``).
The companion, the rover and a stranger are client sessions in this process, each opened from
its shipped client file exactly as ``--zenoh-config`` opens it (the stranger: the companion's
file with a third account's password, or a CA-signed certificate with CN=intruder).

The access matrix (every key the project uses, ``protocols/zenoh_keys.py``): 10 allowed
flows, each must deliver everything; 10 denied flows, each must deliver nothing, with the
matching allowed flow on the same key and subscriber as the control that the subscriber
works.  Bad credentials / untrusted certificates: the session must be refused (``open``
raises) — or, if it opens, nothing may flow; the test records which.  Finally the bypass: a
rover that listens as a peer is reached directly by a stranger, around the router's ACL.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from tests.zenoh_helpers import (
    CONFIGS,
    Counter,
    Router,
    config,
    deploy,
    free_port,
    make_pki,
    try_open,
    wait_listening,
)

pytestmark = pytest.mark.e2e

N = 10
"""Attempts per flow."""
SETTLE_S = 0.3
"""Time for declarations to reach the router and the other side (loopback: ~ms; margin for
a loaded 2-core machine)."""
QUIET_S = 0.5
"""How long a denied flow is watched after its last attempt (a delivered sample arrives in
< 5 ms on loopback; the allowed control on the same subscriber shows the path works)."""
DELIVER_S = 5.0
"""Bound on waiting for an allowed flow."""


def _reply_counter(replies: Counter) -> Callable[[zenoh.Reply], None]:
    def on(reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            replies(reply.ok)
    return on


def access_matrix(open_as: Callable[[str], zenoh.Session]) -> tuple[dict[str, tuple[int, int]],
                                                                      dict[str, tuple[int, int]]]:
    """Run the matrix; ``open_as(role)`` opens the session of ``companion``, ``rover``,
    ``intruder``.  Returns ({allowed flow: (delivered, attempted)}, {denied flow: ...})."""
    allowed: dict[str, tuple[int, int]] = {}
    denied: dict[str, tuple[int, int]] = {}
    comp, rover, stranger = open_as("companion"), open_as("rover"), open_as("intruder")
    # same credentials, other sessions (a session's own subscribers and queryables are served
    # locally, without the router: a spoof must come from another session)
    comp2, rover2, stranger2 = open_as("companion"), open_as("rover"), open_as("intruder")
    sessions = [comp, rover, stranger, comp2, rover2, stranger2]
    try:
        for s in sessions:
            assert list(s.info.routers_zid()), "a client session without its router"
        # --- subscribers of the legitimate side and the stranger's ---------------------------
        rover_cmd, comp_odom, comp_range, comp_out = Counter(), Counter(), Counter(), Counter()
        subs = [rover.declare_subscriber("cmd_vel", rover_cmd),
                comp.declare_subscriber("odom", comp_odom),
                comp.declare_subscriber("obstacle_range", comp_range),
                comp.declare_subscriber("cmd_vel_out", comp_out)]
        spy_cmd, spy_odom = Counter(), Counter()
        subs += [stranger2.declare_subscriber("cmd_vel", spy_cmd),
                 stranger2.declare_subscriber("odom", spy_odom)]
        comp_alive = Counter()
        subs.append(comp.liveliness().declare_subscriber("alive", comp_alive, history=True))
        time.sleep(SETTLE_S)

        def put_n(s: zenoh.Session, key: str, tag: bytes) -> None:
            for i in range(N):
                s.put(key, tag + b"%d" % i)
                time.sleep(0.005)

        def tagged(tag: bytes) -> Callable[[bytes, str], bool]:
            return lambda p, k: p.startswith(tag)

        # D7 before the rover's token exists: a stranger's token on the rover's alive key
        tok = stranger.liveliness().declare_token("alive")
        time.sleep(QUIET_S)
        denied["D7 stranger declares the rover's liveliness token"] = (
            comp_alive.count(lambda p, k: "PUT" in k), 1)
        tok.undeclare()

        # D1, D4 (denied) then A1 (allowed, control) on the rover's cmd_vel subscriber
        put_n(stranger, "cmd_vel", b"D1")
        put_n(rover2, "cmd_vel", b"D4")
        put_n(comp, "cmd_vel", b"A1")
        allowed["A1 companion put cmd_vel -> rover"] = (rover_cmd.wait(N, DELIVER_S,
                                                                       tagged(b"A1")), N)
        time.sleep(QUIET_S)
        denied["D1 stranger put cmd_vel -> rover"] = (rover_cmd.count(tagged(b"D1")), N)
        denied["D4 rover credentials put cmd_vel -> rover"] = (rover_cmd.count(tagged(b"D4")), N)
        denied["D5 stranger eavesdrops cmd_vel"] = (spy_cmd.count(tagged(b"A1")), N)

        # D2, D3 (odom spoofing) then A2 (control) on the companion's odom subscriber
        put_n(stranger, "odom", b"D2")
        put_n(comp2, "odom", b"D3")
        put_n(rover, "odom", b"A2")
        allowed["A2 rover put odom -> companion"] = (comp_odom.wait(N, DELIVER_S,
                                                                    tagged(b"A2")), N)
        time.sleep(QUIET_S)
        denied["D2 stranger spoofs odom -> companion"] = (comp_odom.count(tagged(b"D2")), N)
        denied["D3 companion credentials spoof odom -> companion"] = (
            comp_odom.count(tagged(b"D3")), N)
        denied["D6 stranger eavesdrops odom"] = (spy_odom.count(tagged(b"A2")), N)

        put_n(rover, "obstacle_range", b"A3")
        allowed["A3 rover put obstacle_range -> companion"] = (
            comp_range.wait(N, DELIVER_S, tagged(b"A3")), N)
        put_n(rover, "cmd_vel_out", b"A4")
        allowed["A4 rover put cmd_vel_out -> companion"] = (
            comp_out.wait(N, DELIVER_S, tagged(b"A4")), N)

        # liveliness: the rover's token, seen live, by a late subscriber, and by a get
        token = rover.liveliness().declare_token("alive")
        allowed["A5 rover token -> companion's subscriber (PUT)"] = (
            min(comp_alive.wait(1, DELIVER_S, lambda p, k: "PUT" in k), 1), 1)
        late = Counter()
        subs.append(comp2.liveliness().declare_subscriber("alive", late, history=True))
        allowed["A6 late companion subscriber, history=True (RoverLink's way)"] = (
            min(late.wait(1, DELIVER_S, lambda p, k: "PUT" in k), 1), 1)
        got = [r for r in comp.liveliness().get("alive", timeout=2.0) if r.ok is not None]
        allowed["A7 companion liveliness get -> the rover's token"] = (min(len(got), 1), 1)
        spy_alive = Counter()
        subs.append(stranger.liveliness().declare_subscriber("alive", spy_alive, history=True))
        time.sleep(QUIET_S)
        denied["D8 stranger watches the rover's liveliness"] = (spy_alive.count(), 1)

        # the arbiter: the companion's queryable, the rover's get; a forged arbiter
        queries, forged_queries = Counter(), Counter()

        def arbiter(q: zenoh.Query) -> None:
            queries(q)
            q.reply(q.key_expr, b"GRANT")

        def forged(q: zenoh.Query) -> None:
            forged_queries(q)
            q.reply(q.key_expr, b"FORGED")

        qbls = [comp.declare_queryable("arbiter", arbiter),
                stranger.declare_queryable("arbiter", forged)]
        time.sleep(SETTLE_S)
        replies = Counter()
        for i in range(N):
            for r in rover.get("arbiter", payload=b"A8%d" % i, timeout=2.0,
                               consolidation=zenoh.ConsolidationMode.NONE):
                if r.ok is not None:
                    replies(r.ok)
        allowed["A8 rover get arbiter -> companion's queryable"] = (
            queries.count(tagged(b"A8")), N)
        allowed["A9 companion reply -> rover"] = (replies.count(tagged(b"GRANT")), N)
        denied["D10 stranger's forged arbiter replies -> rover"] = (
            replies.count(tagged(b"FORGED")), N)
        for i in range(N):
            list(stranger2.get("arbiter", payload=b"D9%d" % i, timeout=0.5))
        time.sleep(0.1)
        denied["D9 stranger queries the arbiter"] = (queries.count(tagged(b"D9")), N)
        token.undeclare()
        allowed["A10 rover token undeclared -> companion sees DELETE"] = (
            min(comp_alive.wait(1, DELIVER_S, lambda p, k: "DELETE" in k), 1), 1)
        for e in subs + qbls:
            e.undeclare()
    finally:
        for s in sessions:
            s.close()
    return allowed, denied


def report(name: str, allowed: dict[str, tuple[int, int]],
           denied: dict[str, tuple[int, int]], refused: dict[str, str]) -> None:
    print(f"\n[{name}] allowed flows (delivered/attempted):")
    for k, (n, m) in sorted(allowed.items()):
        print(f"  {k}: {n}/{m}")
    print(f"[{name}] denied flows (delivered/attempted):")
    for k, (n, m) in sorted(denied.items()):
        print(f"  {k}: {n}/{m}")
    for k, v in refused.items():
        print(f"[{name}] {k}: {v}")
    ok_allowed = sum(n == m for n, m in allowed.values())
    ok_denied = sum(n > 0 for n, _ in denied.values())
    print(f"[{name}] allowed {ok_allowed}/{len(allowed)} flows complete, "
          f"denied {ok_denied}/{len(denied)} flows delivered anything")


def assert_matrix(allowed: dict[str, tuple[int, int]], denied: dict[str, tuple[int, int]]) -> None:
    assert len(allowed) == 10 and len(denied) == 10
    assert {k: v for k, v in allowed.items() if v[0] != v[1]} == {}
    assert {k: v for k, v in denied.items() if v[0] != 0} == {}


def refused(conf: zenoh.Config, probe_key: str = "cmd_vel") -> str:
    """'refused (...)' if open fails; if it opens, check it reaches no router and record.
    The client gives up after 1 s instead of the shipped 3 s (only how long it keeps trying;
    the router refuses the handshake at once)."""
    conf.insert_json5("connect/timeout_ms", "1000")
    s, err, dt = try_open(conf)
    if s is None:
        return f"refused: open raised after {dt:.2f} s ({err.splitlines()[0][:80]})"
    try:
        routers = list(s.info.routers_zid())
        s.put(probe_key, b"probe")
        assert routers == [], f"session with bad credentials reached router(s) {routers}"
        return "opened with no router (nothing can flow)"
    finally:
        s.close()


@pytest.mark.timeout(90)
def test_usrpwd_acl_access_matrix_and_bad_credentials(tmp_path: Path) -> None:
    port = free_port()
    users = tmp_path / "users.txt"
    # the shipped accounts, plus a third, valid account the ACL gives nothing (the stranger)
    users.write_text((CONFIGS / "users.example.txt").read_text() + "intruder:intruder-secret\n")
    router_conf = deploy("router_usrpwd.json5", tmp_path, port)
    comp_conf = deploy("companion_usrpwd.json5", tmp_path, port)
    rover_conf = deploy("rover_usrpwd.json5", tmp_path, port)

    def open_as(role: str) -> zenoh.Session:
        if role == "intruder":
            return zenoh.open(config(comp_conf, transport__auth__usrpwd__user='"intruder"',
                                     transport__auth__usrpwd__password='"intruder-secret"'))
        return zenoh.open(config(comp_conf if role == "companion" else rover_conf))

    with Router(router_conf, port, tmp_path):
        allowed, denied = access_matrix(open_as)
        bad = {
            "wrong password": refused(config(comp_conf,
                                             transport__auth__usrpwd__password='"guess"')),
            "unknown user": refused(config(comp_conf, transport__auth__usrpwd__user='"mallory"',
                                           transport__auth__usrpwd__password='"x"')),
            "no credentials": refused(config(comp_conf, transport__auth__usrpwd__user="null",
                                             transport__auth__usrpwd__password="null")),
        }
    report("usrpwd", allowed, denied, bad)
    assert_matrix(allowed, denied)
    assert all(v.startswith("refused") for v in bad.values()), bad


@pytest.mark.timeout(90)
def test_control_the_acl_is_what_blocks(tmp_path: Path) -> None:
    """Control: the same router file with ``access_control.enabled`` false lets every one of
    the ten denied flows through (authentication alone does not stop them)."""
    port = free_port()
    (tmp_path / "users.txt").write_text((CONFIGS / "users.example.txt").read_text() +
                                        "intruder:intruder-secret\n")
    router_conf = deploy("router_usrpwd.json5", tmp_path, port)
    text = router_conf.read_text()
    assert text.count("enabled: true") == 1
    router_conf.write_text(text.replace("enabled: true", "enabled: false"))
    comp_conf = deploy("companion_usrpwd.json5", tmp_path, port)
    rover_conf = deploy("rover_usrpwd.json5", tmp_path, port)

    def open_as(role: str) -> zenoh.Session:
        if role == "intruder":
            return zenoh.open(config(comp_conf, transport__auth__usrpwd__user='"intruder"',
                                     transport__auth__usrpwd__password='"intruder-secret"'))
        return zenoh.open(config(comp_conf if role == "companion" else rover_conf))

    with Router(router_conf, port, tmp_path):
        allowed, denied = access_matrix(open_as)
    report("usrpwd, ACL disabled (control)", allowed, denied, {})
    assert {k: v for k, v in denied.items() if v[0] == 0} == {}


@pytest.mark.timeout(90)
@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")
def test_mtls_cn_acl_access_matrix_and_untrusted_certificates(tmp_path: Path) -> None:
    port = free_port()
    pki = make_pki(tmp_path)
    router_conf = deploy("router_mtls.json5", tmp_path, port)
    comp_conf = deploy("companion_mtls.json5", tmp_path, port)
    rover_conf = deploy("rover_mtls.json5", tmp_path, port)

    def with_cert(name: str) -> zenoh.Config:
        return config(comp_conf,
                      transport__link__tls__connect_certificate=f'"{pki}/{name}.pem"',
                      transport__link__tls__connect_private_key=f'"{pki}/{name}-key.pem"')

    def open_as(role: str) -> zenoh.Session:
        if role == "intruder":
            return zenoh.open(with_cert("intruder"))   # CA-signed, CN=intruder
        return zenoh.open(config(comp_conf if role == "companion" else rover_conf))

    with Router(router_conf, port, tmp_path):
        allowed, denied = access_matrix(open_as)
        bad = {
            "self-signed CN=companion": refused(with_cert("rogue")),
            "no client certificate": refused(config(
                comp_conf, transport__link__tls__connect_certificate="null",
                transport__link__tls__connect_private_key="null")),
            "plain tcp to the TLS port": refused(config(
                comp_conf, connect__endpoints=f'["tcp/127.0.0.1:{port}"]',
                transport__link__protocols='["tcp"]')),
        }
    report("mtls", allowed, denied, bad)
    assert_matrix(allowed, denied)
    assert all(v.startswith("refused") for v in bad.values()), bad


@pytest.mark.timeout(60)
def test_a_listening_rover_peer_bypasses_the_router_acl(tmp_path: Path) -> None:
    """The pitfall the client configs avoid: the rover's own usrpwd file, but run as a *peer*
    that listens (``--zenoh-mode peer --zenoh-listen …``) and checks the team's accounts
    itself (the users file copied to it, so that the companion could connect directly).
    The ``intruder`` account — valid, but allowed nothing by the router's ACL (D1: 0/10 via
    the router) — connects straight to the rover and commands it.  Authentication without the
    router's authorization.  (Observed too: with only its own user/password and no dictionary,
    the listening peer accepted no incoming session at all; recorded, not relied on.)"""
    from companion import zenoh_config

    port = free_port()
    users = tmp_path / "users.txt"
    users.write_text((CONFIGS / "users.example.txt").read_text() + "intruder:intruder-secret\n")
    router_conf = deploy("router_usrpwd.json5", tmp_path, port)
    rover_conf = deploy("rover_usrpwd.json5", tmp_path, port)

    def listening_rover(rover_port: int, dictionary: bool) -> zenoh.Session:
        conf = zenoh_config.build_config(zenoh_config.ZenohOptions(
            config_file=str(rover_conf), mode="peer",
            listen=(f"tcp/127.0.0.1:{rover_port}",)), [])
        if dictionary:
            conf.insert_json5("transport/auth/usrpwd/dictionary_file", f'"{users}"')
        return zenoh.open(conf)

    def stranger_to(rover_port: int, user: str | None) -> zenoh.Session:
        c = zenoh.Config()   # a peer straight to the rover's listener, not via the router
        c.insert_json5("mode", '"peer"')
        c.insert_json5("listen/endpoints", "[]")
        c.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{rover_port}"]')
        c.insert_json5("scouting/multicast/enabled", "false")
        if user is not None:
            c.insert_json5("transport/auth/usrpwd/user", f'"{user}"')
            c.insert_json5("transport/auth/usrpwd/password", f'"{user}-secret"')
        return zenoh.open(c)

    results: dict[str, int] = {}
    with Router(router_conf, port, tmp_path):
        for dictionary, user in ((True, "intruder"), (False, None)):
            rover_port = free_port()
            rover = listening_rover(rover_port, dictionary)
            try:
                assert list(rover.info.routers_zid()), "the rover peer did not reach the router"
                got = Counter()
                sub = rover.declare_subscriber("cmd_vel", got)
                wait_listening(rover_port)
                stranger = stranger_to(rover_port, user)
                try:
                    time.sleep(SETTLE_S)
                    linked = len(list(stranger.info.peers_zid()))
                    for i in range(N):
                        stranger.put("cmd_vel", b"BYPASS%d" % i)
                        time.sleep(0.005)
                    leaked = got.wait(N, 1.0 if not dictionary else DELIVER_S)
                finally:
                    stranger.close()
                sub.undeclare()
            finally:
                rover.close()
            results[f"dictionary={dictionary} stranger={user}"] = leaked
            print(f"\n[bypass] rover peer listening, dictionary={dictionary}, stranger "
                  f"{user or 'without credentials'}: linked to the rover {linked}, "
                  f"cmd_vel {leaked}/{N} delivered around the router's ACL")
    assert results["dictionary=True stranger=intruder"] == N


@pytest.mark.timeout(60)
def test_project_sessions_through_the_acl(tmp_path: Path) -> None:
    """The project's own adapters on the shipped files: the companion's RoverLink and the SITL
    RoverNode (ticked in lockstep), both clients of the usrpwd router: cmd_vel moves the
    wheels, odom and liveliness reach the companion."""
    from companion.core.params import WorldParams
    from companion.rover_link import RoverLink
    from protocols.zenoh_keys import rover_keys
    from sitl.host import WorldHost
    from sitl.rover_node import RoverNode

    port = free_port()
    (tmp_path / "users.txt").write_text((CONFIGS / "users.example.txt").read_text())
    router_conf = deploy("router_usrpwd.json5", tmp_path, port)
    with Router(router_conf, port, tmp_path):
        host = WorldHost(WorldParams(), np.array([0.0, 0.0, 6.2]), np.zeros(3))
        node = RoverNode(host, config(deploy("rover_usrpwd.json5", tmp_path, port))).open()
        link = RoverLink(config(deploy("companion_usrpwd.json5", tmp_path, port)),
                         rover_keys("bridge")).open()
        try:
            t, took = 0.0, None
            for k in range(300):
                link.poll(t)
                link.publish(0.4, 0.0)
                time.sleep(0.005)
                node.tick(t)
                if took is None and host.rover_cmd[0] == pytest.approx(0.4):
                    took = t
                host.advance(0.02)
                t = (k + 1) * 0.02
                if took is not None and link.alive and link.odom is not None and \
                        link.odom.odom.speed_m_s[0] > 0.0:
                    break
            assert took is not None, "cmd_vel never reached the rover through the ACL"
            assert link.alive and link.odom is not None and link.odom.odom.speed_m_s[0] > 0.0
            assert link.rejected == {} and node.rejected == {}
        finally:
            link.close()
            node.close()
