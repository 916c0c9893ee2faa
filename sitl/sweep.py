"""The §4.3 Monte Carlo sweep: the obstacle course over a grid of admittance parameters, each
setting repeated with different seeds, as one vectorised batch through the same core and world
code as a single run.

The grid (default the paper's): m_v ∈ {5, 6, …, 25} kg × c_v ∈ {5, 6, …, 25} N·s/m × 3 repeats
= 1323 runs. Run r has seed ``seed + r``; the runs are split into contiguous chunks, each a
batched :func:`sitl.loop.run`, over local processes or a Dask cluster
(``dask.distributed``; a scheduler address instead of the local pool). A run's result does not
depend on the chunk it lands in (per-element RNG streams, row-wise arithmetic), so every split
gives the same table.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from companion import scenario
from companion.core.params import ParameterError, stack
from sitl import experiments, loop, metrics

DEFAULT_GRID = ("m_v=5:25:1", "c_v=5:25:1")
ALIASES = {"m_v": "admittance.mass_kg", "c_v": "admittance.damping_n_s_m",
           "k_v": "admittance.stiffness_n_m"}
COLUMNS = ("run", "m_v_kg", "c_v_n_s_m", "repeat", "seed", "rms_m", "sync_index",
           "circular_variance")


@dataclasses.dataclass(frozen=True)
class RunSpec:
    run: int
    mass_kg: float
    damping_n_s_m: float
    repeat: int
    seed: int


def parse_axis(text: str) -> tuple[str, list[float]]:
    """``KEY=START:STOP:STEP`` (inclusive STOP) or ``KEY=v1,v2,…``; KEY may be m_v, c_v."""
    if "=" not in text:
        raise ParameterError(f"--grid expects KEY=START:STOP:STEP, got {text!r}")
    key, spec = text.split("=", 1)
    key = ALIASES.get(key.strip(), key.strip())
    if key not in ("admittance.mass_kg", "admittance.damping_n_s_m"):
        raise ParameterError(f"the sweep grids m_v (admittance.mass_kg) and c_v "
                             f"(admittance.damping_n_s_m), got {key!r}")
    try:
        if ":" in spec:
            start, stop, step = (float(v) for v in spec.split(":"))
            if step <= 0 or stop < start:
                raise ValueError
            values = list(np.round(np.arange(start, stop + step / 2, step), 12))
        else:
            values = [float(v) for v in spec.split(",")]
    except ValueError:
        raise ParameterError(f"bad grid axis {text!r}: START:STOP:STEP with STEP > 0 and "
                             f"STOP ≥ START, or a comma list") from None
    if not values or any(not (v > 0 and math.isfinite(v)) for v in values):
        raise ParameterError(f"grid values must be positive and finite: {text!r}")
    return key, values


def grid_runs(grid: Sequence[str], repeats: int, seed: int) -> list[RunSpec]:
    axes = dict(parse_axis(g) for g in grid)
    m_vs = axes.get("admittance.mass_kg", [5.0])
    c_vs = axes.get("admittance.damping_n_s_m", [15.0])
    if repeats < 1:
        raise ParameterError("--repeats must be ≥ 1")
    runs = []
    for i, (mv, cv, rep) in enumerate(itertools.product(m_vs, c_vs, range(repeats))):
        runs.append(RunSpec(run=i, mass_kg=mv, damping_n_s_m=cv, repeat=rep, seed=seed + i))
    return runs


def run_chunk(scenario_name: str, overrides: Mapping[str, Any], runs: Sequence[RunSpec],
              variant: str = "with_velocity_estimation",
              duration_s: float | None = None) -> list[dict[str, Any]]:
    """One batch: every run of ``runs`` through one :func:`loop.run` call (the scenario cut to
    ``duration_s`` if given)."""
    sc = scenario.load(scenario_name)
    if duration_s is not None:
        sc = dataclasses.replace(sc, duration_s=duration_s)
    wp, cp = experiments.configure(sc, overrides, variant)
    adm = stack([dataclasses.replace(cp.admittance, mass_kg=r.mass_kg,
                                     damping_n_s_m=r.damping_n_s_m) for r in runs])
    cp = dataclasses.replace(cp, admittance=adm)
    res = loop.run(sc, wp, cp, batch=len(runs), seeds=[r.seed for r in runs],
                   record=loop.RECORD_POSITIONS)
    lead, fol = res.leader_follower_xy()
    rows = []
    for i, r in enumerate(runs):
        rms, _ = metrics.rms_error_m(lead[:, i], fol[:, i])
        s = metrics.sync_index(lead[:, i], fol[:, i], variant=experiments.SYNC_HEADLINE)
        rows.append({"run": r.run, "m_v_kg": r.mass_kg, "c_v_n_s_m": r.damping_n_s_m,
                     "repeat": r.repeat, "seed": r.seed, "rms_m": float(rms),
                     "sync_index": float(s.r), "circular_variance": float(s.circular_variance)})
    return rows


def _chunks(runs: Sequence[RunSpec], n: int) -> list[list[RunSpec]]:
    size = math.ceil(len(runs) / max(n, 1))
    return [list(runs[i:i + size]) for i in range(0, len(runs), size)]


def run_sweep(runs: Sequence[RunSpec], *, scenario_name: str = "obstacle-course",
              overrides: Mapping[str, Any] | None = None, workers: int = 2,
              chunks: int | None = None, scheduler: str | None = None,
              duration_s: float | None = None,
              progress: Callable[[int, int], None] | None = None) -> list[dict[str, Any]]:
    """Every run of ``runs``, as ``chunks`` batches (default: one per worker) on ``workers``
    local processes, or on the Dask scheduler at ``scheduler``. Rows sorted by run."""
    overrides = dict(overrides or {})
    parts = _chunks(runs, chunks or workers)
    rows: list[dict[str, Any]] = []
    done = 0
    if scheduler:
        from dask.distributed import Client
        from dask.distributed import as_completed as dask_completed
        with Client(scheduler) as client:
            futs = [client.submit(run_chunk, scenario_name, overrides, p,
                                  duration_s=duration_s, pure=False)
                    for p in parts]
            for fut in dask_completed(futs):
                rows += fut.result()
                done += 1
                if progress:
                    progress(done, len(parts))
    elif workers <= 1 and len(parts) == 1:
        rows = run_chunk(scenario_name, overrides, parts[0], duration_s=duration_s)
        if progress:
            progress(1, 1)
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futs = [pool.submit(run_chunk, scenario_name, overrides, p,
                                duration_s=duration_s) for p in parts]
            for fut in as_completed(futs):
                rows += fut.result()
                done += 1
                if progress:
                    progress(done, len(parts))
    return sorted(rows, key=lambda r: r["run"])


def write_table(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r[k] for k in COLUMNS})


def grid_means(rows: Sequence[Mapping[str, Any]], key: str) -> tuple[list[float], list[float],
                                                                       np.ndarray]:
    """(m_v values, c_v values, mean of ``key`` over repeats ``(n_mv, n_cv)``)."""
    m_vs = sorted({r["m_v_kg"] for r in rows})
    c_vs = sorted({r["c_v_n_s_m"] for r in rows})
    acc = np.zeros((len(m_vs), len(c_vs)))
    cnt = np.zeros_like(acc)
    for r in rows:
        i, j = m_vs.index(r["m_v_kg"]), c_vs.index(r["c_v_n_s_m"])
        acc[i, j] += r[key]
        cnt[i, j] += 1
    return m_vs, c_vs, acc / np.maximum(cnt, 1)


def feasible_region(rms: np.ndarray, factor: float = 1.25) -> tuple[np.ndarray, np.ndarray]:
    """(cells whose mean RMS is within ``factor`` × the best, the 4-connected component of
    those cells that holds the best one)."""
    mask = rms <= factor * np.nanmin(rms)
    start = np.unravel_index(np.nanargmin(rms), rms.shape)
    seen = np.zeros_like(mask)
    stack_ = [start]
    while stack_:
        i, j = stack_.pop()
        if seen[i, j] or not mask[i, j]:
            continue
        seen[i, j] = True
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            a, b = i + di, j + dj
            if 0 <= a < mask.shape[0] and 0 <= b < mask.shape[1]:
                stack_.append((a, b))
    return mask, seen


def summary(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    m_vs, c_vs, rms = grid_means(rows, "rms_m")
    _, _, sync = grid_means(rows, "sync_index")
    i, j = np.unravel_index(np.nanargmin(rms), rms.shape)
    mask, component = feasible_region(rms)
    return {"runs": len(rows), "best": {"m_v_kg": m_vs[i], "c_v_n_s_m": c_vs[j],
                                        "rms_m": float(rms[i, j]),
                                        "sync_index": float(sync[i, j])},
            "feasible_region": {
                "rule": "mean RMS ≤ 1.25 × best; the 4-connected region around the best cell",
                "cells": int(mask.sum()), "of": int(mask.size),
                "connected_cells": int(component.sum()),
                "connected_fraction": float(component.sum() / max(mask.sum(), 1)),
                "m_v_range_kg": [m_vs[int(i)] for i in (np.flatnonzero(component.any(1))[[0, -1]])],
                "c_v_range_n_s_m": [c_vs[int(j)] for j in
                                    (np.flatnonzero(component.any(0))[[0, -1]])]},
            "rms_range_m": [float(np.nanmin(rms)), float(np.nanmax(rms))],
            "sync_range": [float(np.nanmin(sync)), float(np.nanmax(sync))]}


def main_sweep(out: Path, *, grid: Sequence[str], repeats: int, seed: int, workers: int,
               scheduler: str | None, overrides: Mapping[str, Any],
               figures: bool = True, duration_s: float | None = None) -> dict[str, Any]:
    runs = grid_runs(grid, repeats, seed)
    t0 = time.perf_counter()

    def progress(done: int, total: int) -> None:
        bar = "#" * int(30 * done / total)
        print(f"\rsweep [{bar:<30s}] {done}/{total} batches, {len(runs)} runs, "
              f"{time.perf_counter() - t0:.1f} s", end="", file=sys.stderr, flush=True)

    rows = run_sweep(runs, overrides=overrides, workers=workers, scheduler=scheduler,
                     duration_s=duration_s, progress=progress)
    wall = time.perf_counter() - t0
    print(file=sys.stderr)
    out.mkdir(parents=True, exist_ok=True)
    write_table(rows, out / "sweep.csv")
    doc = {"schema": "skyleash.sweep/1", "software_version": experiments.software_version(),
           "scenario": "obstacle-course", "grid": list(grid), "repeats": repeats, "seed": seed,
           "workers": workers, "scheduler": scheduler, "wall_time_s": wall,
           "duration_s": duration_s or scenario.load("obstacle-course").duration_s,
           "overrides": dict(overrides), **summary(rows)}
    (out / "sweep.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    if figures:
        from sitl import figures as fig
        fig.sweep_heatmaps(rows, out)
    return doc


__all__ = ["COLUMNS", "DEFAULT_GRID", "RunSpec", "grid_runs", "main_sweep", "run_chunk",
           "run_sweep", "summary", "write_table"]
