"""Benchmark of one steady core tick at batch 1: the numpy reference
(``companion.core.core.step_numpy``) against the compiled kernel (``CoreParams.kernel =
"numba"``, ``companion.core.fastcore``), in one run.

µs per ``core.step`` on the in-process circle's recorded inputs (the quad leading, no switch:
the tick the companion runs 99 % of the time), the state carried on from tick to tick. Two
regimes: back to back (warm caches; best of repeats of the mean) and spaced by a 2.5 ms sleep
as in the companion's lockstep loop, where every tick starts with cold caches (median and p99
of single ticks). Also the kernel call alone (``fastcore.tick``, no CoreState/CoreOutputs
wrapping) and, in fresh processes with an empty numba cache, the first compile and a later
process's cached load.

    python tools/bench/bench_core.py [--out tools/bench/results/core.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import numba  # noqa: E402
import numpy as np  # noqa: E402

from companion import scenario  # noqa: E402
from companion.core import core as cc  # noqa: E402
from companion.core import fastcore  # noqa: E402
from companion.core.params import WorldParams  # noqa: E402
from sitl import loop  # noqa: E402
from tools.bench import numba_compile_and_load_s, write_result  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "core.json"
N_TICKS = 250   # 5 s of the circle at 50 Hz, all steady (the switch is at 50 s)


def _inputs() -> list[cc.CoreInputs]:
    sc = dataclasses.replace(scenario.load("circle"), duration_s=N_TICKS * 0.02)
    seen: list[cc.CoreInputs] = []
    loop.run(sc, WorldParams(), cc.CoreParams(), on_tick=lambda t, inp: seen.append(inp))
    return seen


class _Stepper:
    """One ``cc.step`` per call through the recorded inputs, the state carried on (restarted
    at the end of the recording)."""

    def __init__(self, d: cc.CoreDesign, inputs: list[cc.CoreInputs]) -> None:
        self.d, self.inputs, self.k = d, inputs, 0
        self.state = cc.initial_state(d, inputs[0], 0.0)

    def __call__(self) -> None:
        if self.k == len(self.inputs):
            self.k, self.state = 0, cc.initial_state(self.d, self.inputs[0], 0.0)
        self.state, _ = cc.step(self.state, self.inputs[self.k], 0.02 * self.k, self.d)
        self.k += 1


def _back_to_back_us(fn: Callable[[], None], calls: int = 2000, repeats: int = 7) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best * 1e6


def _spaced_us(fn: Callable[[], None], calls: int = 1000, gap_s: float = 0.0025
               ) -> tuple[float, float]:
    ts = []
    for _ in range(calls):
        time.sleep(gap_s)
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    ts.sort()
    return 1e6 * statistics.median(ts), 1e6 * ts[int(0.99 * len(ts))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()

    first_compile_s, cache_load_s = numba_compile_and_load_s("companion.core.fastcore")
    inputs = _inputs()
    fastcore.compile_now()
    d_np = cc.design(cc.CoreParams())
    d_nb = cc.design(cc.CoreParams(kernel="numba"))
    assert d_nb.fast is not None
    rows = {}
    for name, d in (("numpy", d_np), ("numba", d_nb)):
        fn = _Stepper(d, inputs)
        for _ in range(N_TICKS):
            fn()
        b2b = _back_to_back_us(fn)
        med, p99 = _spaced_us(fn)
        rows[name] = {"back_to_back_us": b2b, "spaced_median_us": med, "spaced_p99_us": p99}
        print(f"{name}: back to back {b2b:6.1f} µs/tick; spaced by 2.5 ms: median {med:6.1f} "
              f"µs, p99 {p99:6.1f} µs", flush=True)
    state, _ = cc.step(cc.initial_state(d_nb, inputs[0], 0.0), inputs[1], 0.0, d_nb)
    q, est, fc = inputs[2].quad, state.est, d_nb.fast

    def kernel_only() -> None:
        fastcore.tick(fc, state.eso_x, state.eso_u, True, q.att_rad, q.rates_rad_s, q.pos_m,
                      q.vel_m_s, q.thrust_norm, est.lowpass, est.kf_x, est.kf_p, state.adm,
                      inputs[2].rover.pos_m, inputs[2].rover.yaw_rad, inputs[2].quad_mission,
                      0)

    kernel_us = _back_to_back_us(kernel_only)
    print(f"kernel call alone (fastcore.tick): {kernel_us:.1f} µs; first compile "
          f"{first_compile_s:.2f} s, cached load {cache_load_s:.2f} s")
    result = {
        "what": "µs per steady core.step at batch 1 (circle, quad leading, no switch)",
        "numpy": rows["numpy"], "numba": rows["numba"],
        "speedup_back_to_back": rows["numpy"]["back_to_back_us"]
        / rows["numba"]["back_to_back_us"],
        "speedup_spaced_median": rows["numpy"]["spaced_median_us"]
        / rows["numba"]["spaced_median_us"],
        "kernel_call_only_us": kernel_us,
        "first_compile_s": first_compile_s, "cache_load_s": cache_load_s,
        "machine": {"python": platform.python_version(), "numpy": np.__version__,
                    "numba": numba.__version__, "cpu_count": os.cpu_count(),
                    "load_average_1min": os.getloadavg()[0],
                    "processor": platform.processor() or platform.machine()},
    }
    write_result(args.out, result)


if __name__ == "__main__":
    main()
