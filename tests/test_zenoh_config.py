"""companion.zenoh_config: flags → Zenoh configuration (pure entries, then a real zenoh.Config
read back with ``get_json``), and the low-latency default on the wire: two sessions on
127.0.0.1, with it on both ends or on one only."""

from __future__ import annotations

import argparse
import json
import time

import pytest
from zenoh_helpers import free_port, wait_listening

from companion import zenoh_config as zc

LOOP = ["tcp/127.0.0.1:7448"]


def entries(**kw):
    return dict(zc.config_entries(zc.ZenohOptions(**kw), LOOP))


def test_defaults_are_a_loopback_peer_without_scouting_and_a_1s_lease():
    assert entries() == {
        "mode": '"peer"',
        "listen/endpoints": json.dumps(LOOP),
        "scouting/multicast/enabled": "false",
        "transport/link/tx/lease": "800",
        "transport/unicast/lowlatency": "false",
        "transport/unicast/qos/enabled": "true",
    }
    cfg = zc.build_config(zc.ZenohOptions(), LOOP)
    assert json.loads(cfg.get_json("transport/unicast/lowlatency")) is False
    assert json.loads(cfg.get_json("transport/unicast/qos/enabled")) is True
    e = entries(low_latency=True)
    assert (e["transport/unicast/lowlatency"], e["transport/unicast/qos/enabled"]) == \
        ("true", "false")
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("listen/endpoints")) == LOOP
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 800


def test_flags_override_the_defaults():
    e = entries(mode="router", listen=("tcp/0.0.0.0:7447",), connect=("tcp/10.0.0.2:7447",),
                lease_ms=3000, multicast_scouting=True, low_latency=False)
    assert e == {"mode": '"router"', "listen/endpoints": '["tcp/0.0.0.0:7447"]',
                 "connect/endpoints": '["tcp/10.0.0.2:7447"]',
                 "scouting/multicast/enabled": "true", "transport/link/tx/lease": "3000",
                 "transport/unicast/lowlatency": "false", "transport/unicast/qos/enabled": "true"}


def test_client_connects_and_never_listens():
    e = entries(mode="client", connect=("tcp/192.168.1.10:7447",))
    assert "listen/endpoints" not in e and e["mode"] == '"client"'
    with pytest.raises(zc.ZenohConfigError, match="needs --zenoh-connect"):
        entries(mode="client")
    with pytest.raises(zc.ZenohConfigError, match="does not listen"):
        entries(mode="client", connect=("tcp/a:1",), listen=("tcp/127.0.0.1:1",))


def test_a_config_file_is_the_base_and_flags_still_win(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/10.1.2.3:7447"] },\n'
                 '  transport: { link: { tx: { lease: 2500 } } } }')
    # No skyleash defaults over a file ...
    assert entries(config_file=str(f)) == {}
    cfg = zc.build_config(zc.ZenohOptions(config_file=str(f)), LOOP)
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 2500
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/10.1.2.3:7447"]
    # ... but an explicit flag overrides it.
    cfg = zc.build_config(zc.ZenohOptions(config_file=str(f), lease_ms=1000), LOOP)
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 1000


def test_bad_inputs_are_our_configuration_errors(tmp_path):
    with pytest.raises(zc.ZenohConfigError):
        zc.ZenohOptions(mode="bridge")
    with pytest.raises(zc.ZenohConfigError):
        zc.ZenohOptions(lease_ms=0)
    with pytest.raises(zc.ZenohConfigError):
        zc.ZenohOptions(connect=("127.0.0.1:7447",))
    with pytest.raises(zc.ZenohConfigError, match="does not exist"):
        zc.build_config(zc.ZenohOptions(config_file=str(tmp_path / "nope.json5")), LOOP)
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(zc.ZenohConfigError):
        zc.build_config(zc.ZenohOptions(config_file=str(bad)), LOOP)


def test_the_flags_parse_into_options():
    p = argparse.ArgumentParser()
    zc.add_zenoh_arguments(p, default_listen=LOOP[0])
    o = zc.options_from_args(p.parse_args([]))
    assert o == zc.ZenohOptions()
    o = zc.options_from_args(p.parse_args([
        "--zenoh-mode", "client", "--zenoh-connect", "tcp/a:1", "--zenoh-connect", "tcp/b:2",
        "--zenoh-lease-ms", "500", "--zenoh-multicast-scouting", "--zenoh-low-latency", "off"]))
    assert o == zc.ZenohOptions(mode="client", connect=("tcp/a:1", "tcp/b:2"), lease_ms=500,
                                multicast_scouting=True, low_latency=False)
    with pytest.raises(SystemExit):
        p.parse_args(["--zenoh-low-latency", "maybe"])


@pytest.mark.timeout(30)
@pytest.mark.parametrize("other", [None, False], ids=["both-low-latency", "other-default"])
def test_low_latency_peers_talk_to_each_other_and_to_an_ordinary_peer(other):
    """A session with low latency on (the main job's) delivers to and from a peer with it on,
    and to and from one that leaves the transport as Zenoh ships it (a router's, rmw_zenoh's):
    Zenoh settles on a transport both ends accept. (Under CPU load the second case lost
    samples in a longer run: companion.zenoh_config.DEFAULT_LOW_LATENCY.)"""
    import zenoh

    port = free_port()
    ours = zc.build_config(zc.ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",),
                                           low_latency=True), [])
    theirs = zc.build_config(zc.ZenohOptions(listen=(), connect=(f"tcp/127.0.0.1:{port}",),
                                             low_latency=True if other is None else other), [])
    if other is False:   # as Zenoh ships it: the keys not set at all
        theirs = zenoh.Config()
        theirs.insert_json5("mode", '"peer"')
        theirs.insert_json5("listen/endpoints", "[]")
        theirs.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        theirs.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(ours) as a:
        wait_listening(port)
        with zenoh.open(theirs) as b:
            got: dict[str, list[bytes]] = {"a": [], "b": []}
            sa = a.declare_subscriber("to/a", lambda s: got["a"].append(s.payload.to_bytes()))
            sb = b.declare_subscriber("to/b", lambda s: got["b"].append(s.payload.to_bytes()))
            end = time.monotonic() + 10.0
            while (not got["a"] or not got["b"]) and time.monotonic() < end:
                a.put("to/b", b"x" * 700)
                b.put("to/a", b"y" * 700)
                time.sleep(0.02)
            sa.undeclare()
            sb.undeclare()
    assert got["a"] and set(got["a"]) == {b"y" * 700}
    assert got["b"] and set(got["b"]) == {b"x" * 700}
