"""Micro-benchmark of the SITL process's per-tick pieces at batch 1 (sitl/mavlink_serve.py
``Server._advance``: what runs while the companion computes), the numpy references against the
float fast paths, in one run.

µs per call (median of single calls on a steady hover-to-circle state carried on from tick to
tick, the world advanced 20 ms between samples so that every call sees a new state):
``telemetry`` (sense.quad_telemetry + rover_telemetry vs WorldHost.telemetry's float path),
``truth`` (world.tether_force_on_quad_n + np.linalg.norm vs WorldHost.truth), ``observe``
(Snapshot.from_telemetry_reference vs MavlinkAutopilot.observe) and ``prepare``
(RoverCore.prepare: the rover's odometry built and CDR-encoded).

    python tools/bench/bench_sitl_tick.py [--out tools/bench/results/sitl_tick.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from companion.core.params import SensorNoiseParams, WorldParams  # noqa: E402
from sitl import sense, world  # noqa: E402
from sitl.host import WorldHost  # noqa: E402
from sitl.mavlink_autopilot import MavlinkAutopilot, Snapshot, TruthSample  # noqa: E402
from sitl.rover_node import RoverCore  # noqa: E402
from tools.bench import write_result  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "sitl_tick.json"
N_TICKS = 2000


def _median_us(samples: list[int]) -> float:
    return statistics.median(samples) / 1e3


def run(noise: bool) -> dict[str, float]:
    params = WorldParams(noise=SensorNoiseParams(position_m=0.02, attitude_rad=0.005)
                         if noise else SensorNoiseParams())
    host = WorldHost(params, np.array([0.0, 0.0, 3.0]), np.zeros(3))
    ap = MavlinkAutopilot("px4")
    node = RoverCore(host)
    host.setpoint = host.setpoint + np.array([0.3, 0.2, 0.1, 0.0, 0.0, 0.0, 0.2])
    host.rover_cmd = np.array([0.5, 0.1])
    t: dict[str, list[int]] = {k: [] for k in (
        "advance", "telemetry_numpy", "telemetry", "truth_numpy", "truth", "observe_numpy",
        "observe", "prepare")}
    prev = None

    def timed(name: str, f: Callable[..., Any], *args: Any) -> Any:
        t0 = time.perf_counter_ns()
        out = f(*args)
        t[name].append(time.perf_counter_ns() - t0)
        return out

    for _ in range(N_TICKS):
        timed("advance", lambda: host.advance(0.02))
        timed("telemetry_numpy", lambda: (
            sense.quad_telemetry(host.x, host.setpoint[None], host.model,
                                 np.zeros((1, 13)) if noise else None),
            sense.rover_telemetry(host.x, host.model, np.zeros((1, 3)) if noise else None)))
        tel, _ = timed("telemetry", host.telemetry)
        timed("truth_numpy", lambda: (
            world.tether_force_on_quad_n(host.x, host.model),
            float(np.linalg.norm(host.x[0, world.QUAD_POS] - world.rover_attach_m(host.x)[0]))))
        tr = timed("truth", host.truth)
        timed("observe_numpy", Snapshot.from_telemetry_reference, host.t_s, tel, ap.home_enu_m,
              prev, 0.02, 9.81)
        timed("observe", lambda tel, tr: ap.observe(host.t_s, tel, TruthSample(
            tr.tether_force_on_quad_n, tr.tether_length_m, tr.rover_pose)), tel, tr)
        prev = ap._snap.vel_ned_m_s if ap._snap is not None else None
        timed("prepare", lambda: node.prepare(host.t_s))
        node.tick(host.t_s)
    return {k: round(_median_us(v), 1) for k, v in t.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    res = {"noise_off_us": run(False), "noise_on_us": run(True),
           "n_ticks": N_TICKS, "python": platform.python_version(), "numpy": np.__version__,
           "machine": platform.machine()}
    for k in ("noise_off_us", "noise_on_us"):
        print(k, json.dumps(res[k]))
    write_result(args.out, res)


if __name__ == "__main__":
    main()
