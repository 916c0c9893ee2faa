"""tools/bench/stall_watch.py's pure parts: the slow-tick lines it reads from serve.log, and
its verdict on whether the canary ran through a slow tick."""

from __future__ import annotations

import datetime as dt
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools.bench import stall_watch as sw  # noqa: E402

LINE = ("2026-12-15 17:28:32,651 INFO sitl.mavlink: lockstep: tick t=81.700 s took 129.6 ms of "
        "wall time (over the 20 ms period): 129.2 ms for the tick (autopilot, burst, rover), "
        "0.4 ms integrating and preparing the next, 0.0 ms waiting for the answer")


def test_slow_ticks_are_read_from_the_serve_log_and_nothing_else(tmp_path):
    log = tmp_path / "serve.log"
    log.write_text("2026-12-15 17:28:30,000 INFO sitl.mavlink: lockstep engaged\n" + LINE + "\n"
                   "garbage line\n")
    (tick,) = sw.slow_ticks(log)
    end = dt.datetime(2026, 12, 15, 17, 28, 32, 651000).timestamp()
    assert abs(tick["end_wall_s"] - end) < 1e-6
    assert tick["t_sim_s"] == 81.7 and tick["took_ms"] == 129.6


def _samples(t0: float, t1: float, gap: tuple[float, float] | None) -> list:
    out, t = [], t0
    while t < t1:
        if gap is not None and gap[0] <= t < gap[1]:
            t = gap[1]
        out.append((t, 0.0, [0, 0]))
        t += sw.PERIOD_S
    return out


def test_a_canary_that_ran_through_the_tick_missed_nothing():
    tick = {"end_wall_s": 100.0, "took_ms": 50.0}
    m = sw.match(tick, _samples(99.0, 101.0, None), sw.PERIOD_S)
    assert m["canary_missed_ms"] == 0.0 and m["canary_samples"] > 20
    assert m["steal_ticks_per_cpu"] == [0, 0]


def test_a_canary_stopped_over_the_tick_is_seen():
    tick = {"end_wall_s": 100.0, "took_ms": 50.0}
    m = sw.match(tick, _samples(99.0, 101.0, (99.955, 99.999)), sw.PERIOD_S)
    assert 40.0 <= m["canary_missed_ms"] <= 50.0
    assert m["canary_longest_gap_ms"] >= 44.0


def test_read_steal_gives_one_count_per_cpu_or_nothing():
    steal = sw.read_steal()
    assert all(isinstance(v, int) and v >= 0 for v in steal)
