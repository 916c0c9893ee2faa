"""The operator's key through the shipped router ACL (``router_usrpwd.json5``, deployed as in
tests/test_zenoh_security.py): the companion (its account) hosts ``operator/role`` with the
real :class:`~companion.arbiter_link.ArbiterLink`; ``skyleash-companion role`` with the
shipped ``operator_usrpwd.json5`` gets its reply and the arbiter's desire changes; the rover's
account and a valid account the ACL names nowhere get no reply and change nothing."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
import zenoh
from zenoh_helpers import CONFIGS, Router, config, deploy, free_port

from companion import operator_cli
from companion.arbiter_link import ArbiterHost, ArbiterLink
from companion.mission import load
from protocols import operator as op
from protocols.arbiter import Leader
from protocols.zenoh_keys import arbiter_key, operator_key

pytestmark = pytest.mark.e2e


def replies_to(session: zenoh.Session, payload: bytes) -> list[bytes]:
    out: list[bytes] = []
    for _ in range(5):
        out += [r.ok.payload.to_bytes() for r in session.get(operator_key(""), payload=payload,
                                                              timeout=0.5) if r.ok is not None]
        time.sleep(0.1)
    return out


@pytest.mark.timeout(90)
def test_only_the_operator_account_reaches_the_operator_key(tmp_path: Path, capsys) -> None:
    port = free_port()
    users = tmp_path / "users.txt"
    users.write_text((CONFIGS / "users.example.txt").read_text() + "intruder:intruder-secret\n")
    router_conf = deploy("router_usrpwd.json5", tmp_path, port)
    comp_conf = deploy("companion_usrpwd.json5", tmp_path, port)
    rover_conf = deploy("rover_usrpwd.json5", tmp_path, port)
    op_conf = deploy("operator_usrpwd.json5", tmp_path, port)
    host = ArbiterHost(load("circle"))
    stop = threading.Event()
    with Router(router_conf, port, tmp_path):
        comp = zenoh.open(config(comp_conf))
        link = ArbiterLink(host, arbiter_key(""), operator_key=operator_key("")).open(comp)

        def tick() -> None:   # the companion's ticks: poll the queryables at 50 Hz
            t = 0.0
            while not stop.is_set():
                link.poll(t)
                t += 0.02
                time.sleep(0.02)

        ticker = threading.Thread(target=tick, daemon=True)
        ticker.start()
        try:
            time.sleep(0.5)
            rover = zenoh.open(config(rover_conf))
            stranger = zenoh.open(config(comp_conf, transport__auth__usrpwd__user='"intruder"',
                                         transport__auth__usrpwd__password='"intruder-secret"'))
            try:
                hold = op.encode_request(op.OperatorRequest(op.Command.HOLD, 9))
                from_rover, from_stranger = replies_to(rover, hold), replies_to(stranger, hold)
            finally:
                rover.close()
                stranger.close()
            assert host.arbiter is None or host.arbiter.operator is None
            rc = operator_cli.main(["rover", "--zenoh", "", "--zenoh-config", str(op_conf),
                                    "--timeout", "10"])
        finally:
            stop.set()
            ticker.join(5)
            link.close()
            comp.close()
    out = capsys.readouterr().out
    assert from_rover == [] and from_stranger == [], (from_rover, from_stranger)
    assert rc == 0, out
    assert "status=accepted command=lead_rover operator=rover desired=rover" in out
    assert host.operator_requests == 1
    assert host.arbiter is not None and host.arbiter.operator is Leader.ROVER
