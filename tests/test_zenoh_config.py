"""companion.zenoh_config: flags → Zenoh configuration (pure entries, then a real zenoh.Config
read back with ``get_json``; no session is opened)."""

from __future__ import annotations

import argparse
import json

import pytest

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
    }
    cfg = zc.build_config(zc.ZenohOptions(), LOOP)
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("listen/endpoints")) == LOOP
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 800


def test_flags_override_the_defaults():
    e = entries(mode="router", listen=("tcp/0.0.0.0:7447",), connect=("tcp/10.0.0.2:7447",),
                lease_ms=3000, multicast_scouting=True)
    assert e == {"mode": '"router"', "listen/endpoints": '["tcp/0.0.0.0:7447"]',
                 "connect/endpoints": '["tcp/10.0.0.2:7447"]',
                 "scouting/multicast/enabled": "true", "transport/link/tx/lease": "3000"}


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
        "--zenoh-lease-ms", "500", "--zenoh-multicast-scouting"]))
    assert o == zc.ZenohOptions(mode="client", connect=("tcp/a:1", "tcp/b:2"), lease_ms=500,
                                multicast_scouting=True)
