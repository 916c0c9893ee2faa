"""The chaos proxy (sitl/chaos.py): the pure per-direction decisions against their statistics
and exact invariants, then the socket runner in-process and as ``python -m sitl chaos``.

Every randomized test prints its seed; ``SKYLEASH_SEED=N`` replays with another.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time

import pytest
from sitl_mavlink_helpers import ROOT, free_port

from sitl import chaos
from sitl.chaos import ChaosConfig, ChaosConfigError

SEED = int(os.environ.get("SKYLEASH_SEED", "20261214"))
N = 20_000


def _arrivals(n: int = N, period_s: float = 0.02) -> list[tuple[float, bytes]]:
    return [(k * period_s, k.to_bytes(4, "big") + bytes(28)) for k in range(n)]


def _sim(cfg: ChaosConfig, seed: int = SEED, n: int = N):
    print(f"seed {seed}")
    return chaos.simulate(cfg, seed, _arrivals(n))


def _within(count: int, n: int, p: float, sigmas: float = 5.0) -> bool:
    """``count`` of ``n`` Bernoulli(p) trials within ``sigmas`` standard deviations."""
    return abs(count - n * p) <= sigmas * math.sqrt(n * p * (1 - p)) + 1


def test_quiet_config_is_the_identity():
    out, counts = _sim(ChaosConfig())
    arr = _arrivals()
    assert [(e.at_s, e.data) for e in out] == arr
    assert counts["forwarded"] == counts["received"] == N
    assert sum(counts[a] for a in chaos.ACTIONS if a not in ("received", "forwarded")) == 0


def test_same_seed_same_emissions_other_seed_other():
    cfg = ChaosConfig(loss=0.2, duplicate=0.05, delay_s=0.001, jitter_s=0.199, corrupt=0.01,
                      truncate=0.01, burst_enter=0.01)
    a, ca = _sim(cfg)
    b, cb = _sim(cfg)
    c, _ = _sim(cfg, seed=SEED + 1)
    assert a == b and ca == cb
    assert a != c


def test_independent_loss_rate_and_seq_accounting():
    out, counts = _sim(ChaosConfig(loss=0.2))
    assert _within(counts["loss"], N, 0.2)
    assert counts["forwarded"] == len(out) == N - counts["loss"]
    assert len({e.seq for e in out}) == len(out)


def test_gilbert_elliott_bursts_have_the_configured_mean_length_and_rate():
    enter, exit_ = 0.02, 0.25
    out, counts = _sim(ChaosConfig(burst_enter=enter, burst_exit=exit_))
    kept = {e.seq for e in out}
    runs, run = [], 0
    for k in range(N):
        if k in kept:
            if run:
                runs.append(run)
            run = 0
        else:
            run += 1
    mean_burst = sum(runs) / len(runs)
    stationary = enter / (enter + exit_)       # P(bad) of the two-state chain
    print(f"bursts {len(runs)}, mean {mean_burst:.2f} (1/exit = {1 / exit_:.2f}), loss "
          f"{counts['burst_loss'] / N:.4f} (stationary {stationary:.4f})")
    # the mean of a geometric(exit) run: 4 ± its standard error over ~300 runs
    assert abs(mean_burst - 1 / exit_) < 5 * math.sqrt((1 - exit_) / exit_ ** 2 / len(runs))
    assert abs(counts["burst_loss"] / N - stationary) < 0.3 * stationary
    # bursty, not independent: far fewer, longer runs than iid loss at the same rate would give
    assert len(runs) < 0.6 * N * stationary * (1 - stationary)


def test_delay_and_jitter_bounds_and_they_reorder():
    cfg = ChaosConfig(delay_s=0.001, jitter_s=0.199)
    out, counts = _sim(cfg)
    arrive = dict(enumerate(t for t, _ in _arrivals()))
    lat = [e.at_s - arrive[e.seq] for e in out]
    assert min(lat) >= 0.001 and max(lat) <= 0.2 + 1e-12
    assert abs(sum(lat) / len(lat) - 0.1005) < 0.003          # uniform: mean in the middle
    seqs = [e.seq for e in out]
    overtaken = sum(1 for a, b in itertools.pairwise(seqs) if b < a)
    print(f"out-of-order neighbours {overtaken} of {N}")
    assert overtaken > 0.2 * N and counts["delayed"] == N


def test_reorder_holds_back_and_duplicates_are_copies():
    out, counts = _sim(ChaosConfig(reorder=0.1, reorder_delay_s=0.05, duplicate=0.1))
    assert _within(counts["reordered"], N, 0.1) and _within(counts["duplicated"], N, 0.1)
    by_seq: dict[int, list[chaos.Emission]] = {}
    for e in out:
        by_seq.setdefault(e.seq, []).append(e)
    arrive = dict(enumerate(t for t, _ in _arrivals()))
    for seq, es in by_seq.items():
        assert len(es) in (1, 2) and all(e.data == es[0].data for e in es)
        first = next(e for e in es if "duplicated" not in e.actions)
        held = first.at_s - arrive[seq]
        assert math.isclose(held, 0.05 if "reordered" in first.actions else 0.0, abs_tol=1e-12)
    assert counts["forwarded"] == len(out) == N + counts["duplicated"]


def test_corruption_flips_one_to_n_bits_truncation_cuts():
    n = 5000
    arr = _arrivals(n)
    out, counts = chaos.simulate(ChaosConfig(corrupt=0.5, corrupt_bits=3), SEED, arr)
    print(f"seed {SEED}")
    flips = []
    for e in out:
        orig = arr[e.seq][1]
        d = sum(bin(a ^ b).count("1") for a, b in zip(orig, e.data, strict=True))
        assert ("corrupted" in e.actions) == (d > 0) or d == 0   # two flips may cancel
        if "corrupted" in e.actions:
            flips.append(d)
    assert set(flips) <= {0, 1, 2, 3} and {1, 3} <= set(flips)
    assert _within(counts["corrupted"], n, 0.5)
    out, counts = chaos.simulate(ChaosConfig(truncate=0.3), SEED, arr)
    cut = [e for e in out if "truncated" in e.actions]
    assert _within(len(cut), n, 0.3)
    assert all(len(e.data) < 32 and arr[e.seq][1].startswith(e.data) for e in cut)
    assert all(e.data == arr[e.seq][1] for e in out if "truncated" not in e.actions)


def test_blackout_drops_exactly_the_window():
    out, counts = _sim(ChaosConfig(blackouts=((10.0, 12.5),)), n=1000)
    kept = {e.seq for e in out}
    for k, (t, _) in enumerate(_arrivals(1000)):
        assert (k in kept) == (not 10.0 <= t < 12.5)
    assert counts["blackout"] == 125


def test_one_fault_does_not_reshuffle_another():
    """Fixed draws per datagram: the same datagrams are lost with or without duplication."""
    a, _ = _sim(ChaosConfig(loss=0.2))
    b, _ = _sim(ChaosConfig(loss=0.2, duplicate=0.3, jitter_s=0.1))
    assert {e.seq for e in a} == {e.seq for e in b}


@pytest.mark.parametrize("bad", [dict(loss=1.5), dict(jitter_s=-1.0), dict(corrupt_bits=0),
                                 dict(burst_enter=0.1, burst_exit=0.0),
                                 dict(blackouts=((2.0, 1.0),)), dict(delay_s=math.nan)])
def test_impossible_configs_are_refused(bad):
    with pytest.raises(ChaosConfigError):
        ChaosConfig(**bad)


# -- the socket runner ---------------------------------------------------------------------


class _Peer:
    def __init__(self, port: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]

    def drain(self, seconds: float) -> list[tuple[bytes, tuple[str, int]]]:
        end, got = time.monotonic() + seconds, []
        self.times: list[float] = []
        while time.monotonic() < end:
            try:
                got.append(self.sock.recvfrom(65536))
                self.times.append(time.monotonic())
            except TimeoutError:
                pass
        return got


@pytest.mark.timeout(30)
def test_proxy_in_process_both_directions_and_summary():
    """A → proxy → B with 30 % loss on fwd, and B's answers back to A unharmed; what arrives
    is exactly what the pure model says for the same seed."""
    print(f"seed {SEED}")
    b = _Peer()
    proxy = chaos.ChaosProxy(("127.0.0.1", 0), ("127.0.0.1", b.port),
                             fwd=ChaosConfig(loss=0.3), back=ChaosConfig(), seed=SEED).start()
    a = _Peer()
    try:
        msgs = [k.to_bytes(4, "big") for k in range(300)]
        for m in msgs:
            a.sock.sendto(m, proxy.listen)
            time.sleep(0.001)
        got = b.drain(0.5)
        want, _ = chaos.simulate(ChaosConfig(loss=0.3), SEED, [(0.0, m) for m in msgs])
        assert [d for d, _ in got] == [e.data for e in want]
        for d, addr in got:                      # answer each, from B to the proxy's socket
            b.sock.sendto(b"re" + d, addr)
        back = a.drain(0.5)
        assert [d for d, _ in back] == [b"re" + d for d, _ in got]
        assert all(addr == tuple(proxy.listen) for _, addr in back)
    finally:
        proxy.stop()
        a.sock.close()
        b.sock.close()
    s = proxy.summary()
    assert s["fwd"]["received"] == 300 and s["fwd"]["loss"] == 300 - len(got)
    assert s["back"]["received"] == s["back"]["forwarded"] == len(got)


@pytest.mark.timeout(30)
def test_proxy_subcommand_delays_and_stops_cleanly_with_a_summary(tmp_path):
    print(f"seed {SEED}")
    b = _Peer()
    lport = free_port()
    summary = tmp_path / "chaos.json"
    log = open(tmp_path / "chaos.log", "wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl", "chaos", "--listen", f"127.0.0.1:{lport}", "--forward",
         f"127.0.0.1:{b.port}", "--seed", str(SEED), "--fwd-delay-s", "0.15",
         "--duplicate", "0.2", "--summary", str(summary)], cwd=ROOT, stdout=log,
        stderr=subprocess.STDOUT)
    a = _Peer()
    try:
        deadline = time.monotonic() + 10
        while b"chaos proxy" not in (tmp_path / "chaos.log").read_bytes():
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.05)
        sent = {}
        for k in range(50):
            sent[k.to_bytes(4, "big")] = time.monotonic()
            a.sock.sendto(k.to_bytes(4, "big"), ("127.0.0.1", lport))
            time.sleep(0.005)
        got = [(d, t) for (d, _), t in zip(b.drain(1.0), b.times, strict=True)]
    finally:
        os.kill(proc.pid, signal.SIGTERM)
        rc = proc.wait(10)
        log.close()
        a.sock.close()
        b.sock.close()
    assert rc == 0
    doc = json.loads(summary.read_text())
    assert doc["seed"] == SEED and doc["fwd"]["received"] == 50
    assert doc["fwd"]["forwarded"] == 50 + doc["fwd"]["duplicated"] == len(got)
    assert doc["fwd"]["duplicated"] > 0 and doc["fwd"]["delayed"] == 50
    # the fixed delay is a lower bound; the upper one is loaded-machine scheduling
    assert all(t - sent[d] >= 0.15 for d, t in got)
