"""MAVLink 2 signing end to end: ``skyleash-sitl serve`` and ``skyleash-companion`` both with
``--signing-key`` fly the takeoff → OFFBOARD handshake; then a companion *without* the key,
against the same SITL with the quad in the air, gets no setpoint accepted (the SITL records
only what it accepted; its refusal counters are in its log and exit summary)."""

from __future__ import annotations

import os
import re
import signal
import socket
import time
from pathlib import Path

import pytest
from sitl_mavlink_helpers import free_port, process, stop, wait_log
from test_companion_e2e import SCENARIO, companion_args, read_tlog

pytestmark = pytest.mark.e2e
KEY = bytes.fromhex("5a" * 16 + "c3" * 16)


def _key(path: Path) -> Path:
    path.write_text(KEY.hex() + "\n")
    path.chmod(0o600)
    return path


def _setpoints(rows, t0: float = 0.0, t1: float = float("inf")) -> int:
    return sum(1 for t, c, m in rows if c == 191 and t0 <= t < t1
               and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")


@pytest.mark.timeout(150)
def test_signed_pair_flies_and_a_keyless_companion_gets_no_setpoint_accepted(tmp_path):
    scen = tmp_path / "scen.toml"
    scen.write_text(SCENARIO)
    zport, mport = free_port(socket.SOCK_STREAM), free_port()
    serve_tlog, slog = tmp_path / "serve.tlog", tmp_path / "serve.log"
    serve = ["-m", "sitl", "serve", "--lockstep", "--autopilot", "px4", "--mavlink",
             f"udpout:127.0.0.1:{mport}", "--rover-start", "0,0,0", "--zenoh-listen",
             f"tcp/127.0.0.1:{zport}", "--record", str(serve_tlog),
             "--signing-key", str(_key(tmp_path / "sitl.key"))]
    logs = [slog]
    with process(serve, slog) as sp:
        time.sleep(1.0)
        # 1. both sides signed: the companion arms, takes off and takes control
        c1log, c1tlog = tmp_path / "signed.log", tmp_path / "signed.tlog"
        logs.append(c1log)
        args = companion_args(f"udpin:127.0.0.1:{mport}", zport, free_port(socket.SOCK_STREAM),
                              scen, c1tlog, "--lockstep", "--signing-key",
                              str(_key(tmp_path / "companion.key")))
        with process(args, c1log) as cp:
            wait_log(c1log, r"to=ACTIVE", 90, cp)
            wait_log(c1log, r"event=status state=ACTIVE .*mission_t=([2-9]|[1-9]\d+)\.", 30, cp)
            os.kill(cp.pid, signal.SIGINT)
            assert cp.wait(10) == 0
        t_keyless = time.time()
        # 2. no key: the same SITL (quad in the air, in its hold mode), 8 s of trying
        c2log, c2tlog = tmp_path / "keyless.log", tmp_path / "keyless.tlog"
        logs.append(c2log)
        args = companion_args(f"udpin:127.0.0.1:{mport}", zport, free_port(socket.SOCK_STREAM),
                              scen, c2tlog)
        with process(args, c2log) as cp:
            # streaming its setpoints, and refused: the SITL's refusal line is rate-limited per
            # verdict and names the first refused message of each second, which can lock onto
            # the 1 Hz HEARTBEAT; the setpoints themselves are counted from the tlogs below
            wait_log(c2log, r"to=STREAMING", 30, cp)
            wait_log(slog, r"SITL: signing refused unsigned", 30, cp)
            time.sleep(3.0)
        assert sp.poll() is None, "serve died"
        stop(sp)   # SIGTERM: serve logs its summary
    slog_text = slog.read_text()
    summary = re.search(r"setpoints accepted (\d+); signing: signed in (\d+), unsigned allowed "
                        r"\d+, signed out (\d+), refused (\d+) (\{.*\})", slog_text)
    assert summary, slog_text[-2000:]
    refused = eval(summary.group(5))   # a dict literal the SITL printed
    # the signed companion flew: its setpoints were accepted and recorded by the SITL
    c1 = read_tlog(c1tlog)
    serve_rows = read_tlog(serve_tlog)
    assert "event=signing signed in" in c1log.read_text()
    sent1 = _setpoints(c1)
    assert sent1 > 50 and _setpoints(serve_rows, 0, t_keyless) > 50
    # the keyless companion sent setpoints, none was accepted
    sent2 = _setpoints(read_tlog(c2tlog))
    accepted2 = _setpoints(serve_rows, t_keyless)
    assert sent2 > 0, "the keyless companion never sent a setpoint: the test shows nothing"
    assert accepted2 == 0
    assert refused.get("unsigned", 0) >= sent2 // 2
    for p in logs:   # the key is never logged
        text = p.read_text(errors="replace")
        assert KEY.hex() not in text and KEY.hex().upper() not in text
    print(f"\nsigned companion: {sent1} setpoints sent; keyless companion: {sent2} sent, "
          f"{accepted2} accepted; SITL refusals {refused}; setpoints accepted in all "
          f"{summary.group(1)}")
