"""Benchmark of the main loop: the same scenario in-process and over sockets, in one run.

    python tools/bench/bench_loop.py [--scenario circle] [--autopilot px4] [--repeat 3]
        [--out tools/bench/results/loop.json]

Measures the real-time factor (simulated seconds per wall second) of the in-process closed loop
(world + core, no sockets) and of ``skyleash-sitl run`` (SITL and companion as processes over
MAVLink and Zenoh, lockstep) twice: the lockstep loop itself (the ticks the SITL ran engaged in
lockstep, from its summary line: the issue's goal) and the whole run (simulated time from boot
to the mission's end over the whole wall time, process start-up, connection and the real-time
phase before the companion answers included), their ratios to in-process, the lockstep
loop's longest tick and how many ticks took longer than one 20 ms control period (the SITL's
summary line: the issue's stall bound), and the companion's per-tick compute (telemetry →
core inputs → core step; median, p99, max, late ticks) from the companion's own summary line.
Writes the numbers to ``--out`` (JSON) and prints them.

``--repeat K`` rounds, each an in-process run then a run over sockets, back to back: the
numbers written are the medians over the rounds, with their ranges, the rounds themselves
under ``rounds``, and each ratio to in-process is taken within its round. One run is not
enough on a shared machine: the same code measured 12.2-16.9× over sockets in eight
consecutive runs (2026-12-15), and a CPU-bound Python loop 0.29-0.44 s from one second to
the next; a change smaller than that spread needs several interleaved rounds of each side
to be seen at all.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from companion import scenario  # noqa: E402
from sitl import experiments, loop  # noqa: E402
from sitl.run import DEFAULT_MISSION_START_S, run_end_to_end  # noqa: E402
from tools.bench import write_result  # noqa: E402

SUMMARY = re.compile(r"(\d+) ticks, (\d+) core ticks; compute median (\d+) us, p99 (\d+) us, "
                     r"max (\d+) us; with output median (\d+) us, p99 (\d+) us, max (\d+) us; "
                     r"(\d+) late")
LOCKSTEP = re.compile(r"in lockstep ([\d.]+) s simulated in ([\d.]+) s wall")
LONGEST = re.compile(r"longest tick ([\d.]+) ms, (\d+) over (\d+) ms")


SLOW_TICK = "lockstep: tick t="
"""The serve loop's line for an engaged tick over the period (with its three parts): kept per
round in the result (``lockstep_slow_ticks``), so that a stall can be told apart."""


def _in_process(sc: Any, wp: Any, cp: Any) -> float:
    """Wall time [s] of one in-process run of ``sc`` (no sockets)."""
    t0 = time.perf_counter()
    loop.run(sc, wp, cp, pre_roll_s=0.0)
    return time.perf_counter() - t0


def _sockets(name: str, autopilot: str, variant: str) -> dict[str, Any]:
    """One ``skyleash-sitl run``: the numbers of its lockstep loop, whole run and companion."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        doc = run_end_to_end(name, out, autopilot=autopilot, figures=False, progress=None)
        log = (out / "companion.log").read_text(errors="replace")
        slog = (out / "serve.log").read_text(errors="replace")
    ls = LOCKSTEP.findall(slog)
    lock_sim, lock_wall = (float(ls[-1][0]), float(ls[-1][1])) if ls else (0.0, 0.0)
    lg = LONGEST.findall(slog)
    longest_ms, over = (float(lg[-1][0]), int(lg[-1][1])) if lg else (float("nan"), -1)
    slow = [ln.split("lockstep: ", 1)[1] for ln in slog.splitlines() if SLOW_TICK in ln]
    m = SUMMARY.search(log)
    compute = None
    if m:
        v = [int(g) for g in m.groups()]
        compute = {"ticks": v[0], "core_ticks": v[1], "median_us": v[2], "p99_us": v[3],
                   "max_us": v[4], "with_output_median_us": v[5], "with_output_p99_us": v[6],
                   "with_output_max_us": v[7], "late_ticks": v[8]}
    return {"wall_s": doc["wall_time_s"], "lockstep_simulated_s": lock_sim,
            "lockstep_wall_s": lock_wall,
            "lockstep_real_time_factor": lock_sim / lock_wall if lock_wall > 0 else float("nan"),
            "lockstep_longest_tick_ms": longest_ms, "lockstep_ticks_over_period": over,
            "lockstep_slow_ticks": slow,
            "companion_tick": compute, "rms_m": doc["variants"][variant]["rms_m"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="circle")
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    ap.add_argument("--repeat", type=int, default=3, metavar="K",
                    help="rounds, each an in-process run then a run over sockets (>= 1)")
    ap.add_argument("--out", type=Path, default=ROOT / "tools/bench/results/loop.json")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error("--repeat must be >= 1")

    sc = scenario.load(args.scenario)
    variant = sc.variants[0]
    wp, cp = experiments.configure(sc, {}, variant)
    sim_s = DEFAULT_MISSION_START_S + sc.duration_s
    loop.run(sc, wp, cp, pre_roll_s=0.0)   # warm-up: numba cache, imports
    rounds: list[dict[str, Any]] = []
    for k in range(args.repeat):
        inproc_wall = _in_process(sc, wp, cp)
        r = _sockets(args.scenario, args.autopilot, variant)
        r["in_process_wall_s"] = inproc_wall
        r["in_process_real_time_factor"] = sc.duration_s / inproc_wall
        r["lockstep_over_in_process"] = (r["lockstep_real_time_factor"]
                                         / r["in_process_real_time_factor"])
        r["sockets_real_time_factor"] = sim_s / r["wall_s"]
        r["load_average_1min"] = os.getloadavg()[0]
        rounds.append(r)
        print(f"round {k + 1}/{args.repeat}: in-process "
              f"{r['in_process_real_time_factor']:.1f}×; sockets ({args.autopilot}), the "
              f"lockstep loop {r['lockstep_real_time_factor']:.1f}× "
              f"({r['lockstep_over_in_process']:.2f} of in-process), longest tick "
              f"{r['lockstep_longest_tick_ms']:.1f} ms ({r['lockstep_ticks_over_period']} over "
              f"20 ms); whole run {r['sockets_real_time_factor']:.1f}×; RMS {r['rms_m']:.5f} m",
              flush=True)
        for line in r["lockstep_slow_ticks"]:
            print(f"  slow: {line}", flush=True)

    def med(key: str) -> float:
        return float(statistics.median(r[key] for r in rounds))

    def span(key: str) -> list[float]:
        vals = [r[key] for r in rounds]
        return [min(vals), max(vals)]

    computes = [r["companion_tick"] for r in rounds if r["companion_tick"]]
    compute = ({k: int(statistics.median(c[k] for c in computes)) for k in computes[0]}
               if computes else None)
    result = {"benchmark": "loop", "python": platform.python_version(), "cpus": os.cpu_count(),
              "load_average_1min": os.getloadavg()[0], "scenario": args.scenario,
              "autopilot": args.autopilot, "rounds_run": args.repeat,
              "statistic": "median over the rounds (ranges: min, max)",
              "in_process_wall_s": med("in_process_wall_s"),
              "in_process_real_time_factor": med("in_process_real_time_factor"),
              "in_process_real_time_factor_range": span("in_process_real_time_factor"),
              "sockets_simulated_s": sim_s, "sockets_wall_s": med("wall_s"),
              "sockets_real_time_factor": med("sockets_real_time_factor"),
              "lockstep_simulated_s": med("lockstep_simulated_s"),
              "lockstep_wall_s": med("lockstep_wall_s"),
              "lockstep_real_time_factor": med("lockstep_real_time_factor"),
              "lockstep_real_time_factor_range": span("lockstep_real_time_factor"),
              "lockstep_over_in_process": med("lockstep_over_in_process"),
              "lockstep_over_in_process_range": span("lockstep_over_in_process"),
              "lockstep_longest_tick_ms": max(r["lockstep_longest_tick_ms"] for r in rounds),
              "lockstep_ticks_over_period": max(r["lockstep_ticks_over_period"]
                                                for r in rounds),
              "sockets_over_in_process": med("sockets_real_time_factor")
              / med("in_process_real_time_factor"),
              "companion_tick": compute,
              "sockets_rms_m": med("rms_m"),
              "rounds": rounds}
    print(f"median of {args.repeat}: in-process {result['in_process_real_time_factor']:.1f}×; "
          f"the lockstep loop over sockets {result['lockstep_real_time_factor']:.1f}× "
          f"({result['lockstep_real_time_factor_range'][0]:.1f}–"
          f"{result['lockstep_real_time_factor_range'][1]:.1f}), "
          f"{result['lockstep_over_in_process']:.2f} of in-process "
          f"({result['lockstep_over_in_process_range'][0]:.2f}–"
          f"{result['lockstep_over_in_process_range'][1]:.2f}); longest tick of all rounds "
          f"{result['lockstep_longest_tick_ms']:.1f} ms, "
          f"{result['lockstep_ticks_over_period']} over 20 ms in the worst round", flush=True)
    if compute:
        print(f"companion per tick (median of the rounds' medians): compute {compute['median_us']} "
              f"µs, p99 {compute['p99_us']} µs; {compute['late_ticks']} late ticks", flush=True)
    write_result(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
