"""Benchmark of the main loop: the same scenario in-process and over sockets, in one run.

    python tools/bench/bench_loop.py [--scenario circle] [--autopilot px4]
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
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import sys
import tempfile
import time
from pathlib import Path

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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="circle")
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    ap.add_argument("--out", type=Path, default=ROOT / "tools/bench/results/loop.json")
    args = ap.parse_args(argv)

    sc = scenario.load(args.scenario)
    variant = sc.variants[0]
    wp, cp = experiments.configure(sc, {}, variant)
    loop.run(sc, wp, cp, pre_roll_s=0.0)   # warm-up: numba cache, imports
    t0 = time.perf_counter()
    loop.run(sc, wp, cp, pre_roll_s=0.0)
    inproc_wall = time.perf_counter() - t0
    inproc_rtf = sc.duration_s / inproc_wall
    print(f"in-process: {sc.duration_s:.0f} s simulated in {inproc_wall:.2f} s wall = "
          f"{inproc_rtf:.1f}× real time", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        doc = run_end_to_end(args.scenario, out, autopilot=args.autopilot, figures=False,
                             progress=None)
        log = (out / "companion.log").read_text(errors="replace")
        slog = (out / "serve.log").read_text(errors="replace")
    ls = LOCKSTEP.findall(slog)
    lock_sim, lock_wall = (float(ls[-1][0]), float(ls[-1][1])) if ls else (0.0, 0.0)
    lock_rtf = lock_sim / lock_wall if lock_wall > 0 else float("nan")
    lg = LONGEST.findall(slog)
    longest_ms, over = (float(lg[-1][0]), int(lg[-1][1])) if lg else (float("nan"), -1)
    sim_s = DEFAULT_MISSION_START_S + sc.duration_s
    sockets_rtf = sim_s / doc["wall_time_s"]
    m = SUMMARY.search(log)
    compute = None
    if m:
        v = [int(g) for g in m.groups()]
        compute = {"ticks": v[0], "core_ticks": v[1], "median_us": v[2], "p99_us": v[3],
                   "max_us": v[4], "with_output_median_us": v[5], "with_output_p99_us": v[6],
                   "with_output_max_us": v[7], "late_ticks": v[8]}
    print(f"sockets ({args.autopilot}), the lockstep loop: {lock_sim:.0f} s simulated in "
          f"{lock_wall:.1f} s wall = {lock_rtf:.1f}× real time ({lock_rtf / inproc_rtf:.2f} of "
          f"the in-process rate)", flush=True)
    print(f"sockets ({args.autopilot}), the lockstep loop's longest tick: {longest_ms:.1f} ms "
          f"({over} ticks over one 20 ms control period)", flush=True)
    print(f"sockets ({args.autopilot}), whole run incl. start-up: {sim_s:.0f} s simulated in "
          f"{doc['wall_time_s']:.1f} s wall = {sockets_rtf:.1f}× real time "
          f"({sockets_rtf / inproc_rtf:.2f} of the in-process rate)", flush=True)
    if compute:
        print(f"companion per tick: compute median {compute['median_us']} µs, p99 "
              f"{compute['p99_us']} µs, max {compute['max_us']} µs; {compute['late_ticks']} "
              f"late of {compute['ticks']}", flush=True)
    result = {"benchmark": "loop", "python": platform.python_version(), "cpus": os.cpu_count(),
              "load_average_1min": os.getloadavg()[0], "scenario": args.scenario,
              "autopilot": args.autopilot, "in_process_wall_s": inproc_wall,
              "in_process_real_time_factor": inproc_rtf,
              "sockets_simulated_s": sim_s, "sockets_wall_s": doc["wall_time_s"],
              "sockets_real_time_factor": sockets_rtf,
              "lockstep_simulated_s": lock_sim, "lockstep_wall_s": lock_wall,
              "lockstep_real_time_factor": lock_rtf,
              "lockstep_over_in_process": lock_rtf / inproc_rtf,
              "lockstep_longest_tick_ms": longest_ms,
              "lockstep_ticks_over_period": over,
              "sockets_over_in_process": sockets_rtf / inproc_rtf,
              "companion_tick": compute,
              "sockets_rms_m": doc["variants"][variant]["rms_m"]}
    write_result(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
