"""Benchmark of the world's RK4: numpy reference (``sitl.world.step``) against the numba kernel
(``sitl.world.advance``), in one run, at batch 1, 64 and 1323.

µs per physics step (the whole batch advanced by one step), best of several repeats, on a taut
moving tethered case (the rover circling under an offset quad), the state carried on from call
to call. The kernel is timed three ways:
many steps per call (``n_steps=250``: the pure kernel cost), five per call (the in-process
loop's 50 Hz tick at a 4 ms step) and one per call (the windy case, the call overhead included).
The kernel's compile time is measured in fresh processes with an empty numba cache (first
compile) and then with the cache filled (a later process's load).

    python tools/bench/bench_world.py [--out tools/bench/results/world.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import numba  # noqa: E402
import numpy as np  # noqa: E402

from companion.core.params import WorldParams  # noqa: E402
from sitl import world  # noqa: E402
from tools.bench import numba_compile_and_load_s, write_result  # noqa: E402

BATCHES = (1, 64, 1323)
OUT = Path(__file__).resolve().parent / "results" / "world.json"


def _case(batch: int) -> tuple[world.WorldModel, np.ndarray, world.Inputs]:
    wm = world.build(WorldParams())
    rng = np.random.default_rng(0)
    pos = np.column_stack([rng.uniform(-1, 1, batch), rng.uniform(-1, 1, batch),
                           rng.uniform(6.0, 6.4, batch)])
    x0 = world.initial_state(wm, batch, pos)
    u = world.hold_inputs(x0, wm)
    sp = u.setpoint.copy()
    sp[:, :3] += [0.5, 0.3, 0.1]
    return wm, x0, dataclasses.replace(u, setpoint=sp, rover_cmd=np.tile([0.1, 0.2], (batch, 1)))


def _best_us_per_step(fn: Callable[[], None], steps_per_call: int, calls: int,
                      repeats: int = 7) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / (calls * steps_per_call))
    return best * 1e6


def _stepper(x0: np.ndarray, advance) -> Callable[[], None]:
    """A call of ``advance`` that carries the state on from call to call (so the timing covers
    an evolving trajectory, not the same first steps again and again)."""
    state = [x0]

    def call() -> None:
        state[0] = advance(state[0])

    return call


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()

    first_compile_s, cache_load_s = numba_compile_and_load_s("sitl.fastworld")
    dt = WorldParams().physics_dt_s
    rows = []
    for batch in BATCHES:
        wm, x0, u = _case(batch)
        world.advance(wm, x0, u, 1, dt)                       # compile / load, pack
        numpy_us = _best_us_per_step(_stepper(x0, lambda x, u=u, wm=wm: world.step(x, u, dt, wm)),
                                     1, max(20, 200 // batch))
        n250, n5, n1 = (
            _best_us_per_step(_stepper(x0, lambda x, n=n, u=u, wm=wm: world.advance(wm, x, u, n,
                                                                                   dt)),
                              n, calls)
            for n, calls in ((250, max(2, 400 // batch)), (5, max(4, 10000 // batch)),
                             (1, max(10, 20000 // batch))))
        row = {"batch": batch, "numpy_us_per_step": numpy_us,
               "numba_us_per_step_250_per_call": n250, "numba_us_per_step_5_per_call": n5,
               "numba_us_per_step_1_per_call": n1,
               "speedup_numpy_over_numba_250_per_call": numpy_us / n250,
               "speedup_numpy_over_numba_5_per_call": numpy_us / n5,
               "speedup_numpy_over_numba_1_per_call": numpy_us / n1,
               "numba_us_per_step_per_element": n250 / batch}
        rows.append(row)
        print(f"batch {batch:5d}: numpy {numpy_us:9.1f} µs/step | numba {n250:8.2f} (250/call) "
              f"{n5:8.2f} (5/call) {n1:8.2f} (1/call) µs/step | speed-up "
              f"{numpy_us / n250:7.1f}× {numpy_us / n5:7.1f}× {numpy_us / n1:7.1f}×")
    print(f"first compile {first_compile_s:.2f} s, cached load {cache_load_s:.2f} s")
    result = {
        "what": "µs per physics step (whole batch), best of repeats; speedup = numpy / numba",
        "case": "taut moving tether, rover circling, drag off, dt = 4 ms",
        "first_compile_s": first_compile_s,
        "cache_load_s": cache_load_s,
        "rows": rows,
        "machine": {"python": platform.python_version(), "numpy": np.__version__,
                    "numba": numba.__version__, "cpu_count": os.cpu_count(),
                    "processor": platform.processor() or platform.machine()},
    }
    write_result(args.out, result)


if __name__ == "__main__":
    main()
