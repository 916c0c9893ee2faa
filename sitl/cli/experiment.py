"""``skyleash-sitl experiment NAME|FILE``: a paper experiment in-process."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from companion import scenario
from companion.core.params import ParameterError


def add_parser(sub: Any) -> None:
    p = sub.add_parser("experiment", help="run a scenario in-process; write metrics, figures, "
                       "report", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("scenario", help=f"built-in ({', '.join(scenario.BUILTINS)}) or a TOML file")
    p.add_argument("--out", type=Path, default=None, help="output directory (default out/NAME)")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="parameter override, e.g. admittance.mass_kg=5 (repeatable)")
    p.add_argument("--variant", action="append", default=None, metavar="NAME",
                   help="run this variant instead of the scenario's list (repeatable): "
                   "with_velocity_estimation, without_velocity_estimation, method_28")
    p.add_argument("--no-figures", action="store_true", help="metrics and report only")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sitl import experiments
    try:
        sc = scenario.load(args.scenario)
        overrides = scenario.parse_overrides(args.param)
        out = args.out or Path("out") / sc.name
        doc = experiments.run_experiment(args.scenario, out, seed=args.seed,
                                         overrides=overrides, figures=not args.no_figures,
                                         variants=args.variant)
    except (scenario.ScenarioError, ParameterError) as e:
        print(f"skyleash-sitl experiment: {e}", file=sys.stderr)
        return 2
    for v, m in doc["variants"].items():
        print(f"{doc['scenario']:16s} {v:28s} RMS {m['rms_m']:.3f} m  "
              f"sync R {m['sync_index']:.3f}  CV(1-R) {m['circular_variance']:.3f}")
    print(f"wrote {out}/metrics.json, report.md and figures")
    sys.stdout.flush()
    return 0
