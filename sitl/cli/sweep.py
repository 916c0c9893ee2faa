"""``skyleash-sitl sweep``: the §4.3 Monte Carlo grid, batched, local processes or Dask."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from companion import scenario
from companion.core.params import ParameterError


def add_parser(sub: Any) -> None:
    p = sub.add_parser("sweep", help="the §4.3 Monte Carlo grid over (m_v, c_v)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    from sitl.sweep import DEFAULT_GRID
    p.add_argument("--out", type=Path, default=Path("out/sweep"), help="output directory")
    p.add_argument("--seed", type=int, default=0, help="seed of run 0 (run r: seed + r)")
    p.add_argument("--grid", nargs="+", default=list(DEFAULT_GRID), metavar="KEY=A:B:STEP",
                   help="grid axes (m_v, c_v), inclusive ranges or comma lists")
    p.add_argument("--repeats", type=int, default=3, help="runs per grid cell")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="local worker processes")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a dask.distributed scheduler (tcp://host:port) instead of the local pool")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="parameter override for every run (repeatable)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="cut the course to S seconds (default: the whole 150 s course)")
    p.add_argument("--no-figures", action="store_true", help="table and summary only")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sitl import sweep
    try:
        doc = sweep.main_sweep(args.out, grid=args.grid, repeats=args.repeats, seed=args.seed,
                               workers=max(1, args.workers), scheduler=args.scheduler,
                               overrides=scenario.parse_overrides(args.param),
                               figures=not args.no_figures, duration_s=args.duration)
    except (ParameterError, scenario.ScenarioError) as e:
        print(f"skyleash-sitl sweep: {e}", file=sys.stderr)
        return 2
    b = doc["best"]
    print(f"{doc['runs']} runs in {doc['wall_time_s']:.1f} s; min RMS {b['rms_m']:.3f} m at "
          f"m_v = {b['m_v_kg']:g} kg, c_v = {b['c_v_n_s_m']:g} N·s/m (sync R "
          f"{b['sync_index']:.3f}); low-RMS region (≤ 1.25 × best): "
          f"{doc['feasible_region']['connected_cells']} connected cells of "
          f"{doc['feasible_region']['cells']}")
    print(f"wrote {args.out}/sweep.csv, sweep.json and heat maps")
    return 0
