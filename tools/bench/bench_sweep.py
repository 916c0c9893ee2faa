"""Benchmark of the §4.3 sweep: wall time of the grid, and its cost per run-step as a ratio to
the scalar pure-Python world (tools/reference_world.py) timed in the same run.

    python tools/bench/bench_sweep.py [--workers 2] [--grid m_v=5:25:1 c_v=5:25:1]
        [--repeats 3] [--spot-checks 20] [--out tools/bench/results/sweep.json]

Writes the numbers to ``--out`` (JSON) and prints them. A run-step is one physics step (4 ms)
of one run; the batch's cost per run-step is wall time × workers / (runs × steps), so the ratio
charges the batch for everything it does (core, metrics, process start-up) and the scalar
reference only for physics. The spot checks rerun sampled grid points one at a time and compare
RMS and sync with the batch's table to 1e-9.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from companion import scenario  # noqa: E402
from companion.core.params import WorldParams  # noqa: E402
from sitl import sweep, world  # noqa: E402
from tools.bench import write_result  # noqa: E402
from tools.reference_world import ScalarWorld  # noqa: E402


def scalar_cost_us(n_runs: int = 3, n_steps: int = 1000) -> float:
    """µs per run-step of the pure-Python RK4 world on a taut, moving case."""
    wm = world.build(WorldParams())
    x0 = world.initial_state(wm, 1, np.array([[0.0, 0.0, 6.2]]))
    sp = [0.5, 0.3, 6.3, 0.1, 0.0, 0.0, 0.0]
    cmd = [0.3, 0.1]
    ref = ScalarWorld(wm)
    t0 = time.perf_counter()
    for _ in range(n_runs):
        x = list(map(float, x0[0]))
        for _ in range(n_steps):
            x = ref.step(x, sp, cmd, wm.params.physics_dt_s)
    return (time.perf_counter() - t0) / (n_runs * n_steps) * 1e6


def batch_physics_cost_us(batch: int = 662, n_steps: int = 500) -> float:
    """µs per run-step of the numba world alone, the same case as :func:`scalar_cost_us`."""
    wm = world.build(WorldParams())
    x = world.initial_state(wm, batch, np.array([[0.0, 0.0, 6.2]]))
    u = world.hold_inputs(x, wm)
    u.setpoint[:, :6] = [0.5, 0.3, 6.3, 0.1, 0.0, 0.0]
    u = world.Inputs(setpoint=u.setpoint, rover_cmd=np.tile([0.3, 0.1], (batch, 1)),
                     wind_m_s=u.wind_m_s)
    world.advance(wm, x, u, 1, wm.params.physics_dt_s)   # compile / load outside the timing
    t0 = time.perf_counter()
    world.advance(wm, x, u, n_steps, wm.params.physics_dt_s)
    return (time.perf_counter() - t0) / (batch * n_steps) * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--grid", nargs="+", default=list(sweep.DEFAULT_GRID))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--spot-checks", type=int, default=20)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--out", type=Path, default=ROOT / "tools/bench/results/sweep.json")
    args = ap.parse_args(argv)

    scalar_us = scalar_cost_us()
    physics_us = batch_physics_cost_us()
    print(f"scalar pure-Python world: {scalar_us:.1f} µs per run-step; batched numba world "
          f"alone: {physics_us:.3f} µs per run-step ({scalar_us / physics_us:.0f}×)", flush=True)
    runs = sweep.grid_runs(args.grid, args.repeats, seed=0)
    sc = scenario.load("obstacle-course")
    duration = args.duration or sc.duration_s
    steps = round(duration / WorldParams().physics_dt_s)
    t0 = time.perf_counter()
    rows = sweep.run_sweep(runs, workers=args.workers, duration_s=args.duration)
    wall = time.perf_counter() - t0
    batch_us = wall * args.workers / (len(runs) * steps) * 1e6
    print(f"sweep: {len(runs)} runs × {steps} steps in {wall:.1f} s on {args.workers} "
          f"workers = {batch_us:.2f} µs per run-step (core included); "
          f"scalar/batch = {scalar_us / batch_us:.0f}×", flush=True)
    rng = np.random.default_rng(0)
    picks = sorted(rng.choice(len(runs), size=min(args.spot_checks, len(runs)), replace=False))
    worst = 0.0
    t1 = time.perf_counter()
    for i in picks:
        single = sweep.run_chunk("obstacle-course", {}, [runs[i]], duration_s=args.duration)[0]
        for k in ("rms_m", "sync_index"):
            worst = max(worst, abs(single[k] - rows[i][k]))
    single_wall = (time.perf_counter() - t1) / max(len(picks), 1)
    print(f"spot checks: {len(picks)} single runs, worst |Δ| {worst:.3e} "
          f"({single_wall:.1f} s per single run)", flush=True)
    doc = {"benchmark": "sweep", "python": platform.python_version(),
           "machine": platform.machine(), "cpus": os.cpu_count(), "runs": len(runs),
           "steps_per_run": steps, "workers": args.workers, "wall_time_s": wall,
           "batch_us_per_run_step": batch_us, "scalar_reference_us_per_run_step": scalar_us,
           "speedup_vs_scalar": scalar_us / batch_us,
           "batch_physics_us_per_run_step": physics_us,
           "physics_speedup_vs_scalar": scalar_us / physics_us,
           "load_average_1min": os.getloadavg()[0], "spot_checks": len(picks),
           "spot_check_max_abs_diff": worst, "single_run_wall_s": single_wall,
           "summary": sweep.summary(rows)}
    write_result(args.out, doc)
    return 0 if worst <= 1e-9 else 1


if __name__ == "__main__":
    sys.exit(main())
