"""``skyleash-sitl run SCENARIO``: the SITL world and the companion as separate processes over
MAVLink and Zenoh on 127.0.0.1, lockstep; metrics, figures and traces (sitl/run.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from companion import scenario


def add_parser(sub: Any) -> None:
    from sitl.run import DEFAULT_MISSION_START_S
    p = sub.add_parser("run", help="the main job: world + companion over real protocols, "
                       "lockstep; metrics, figures, tlog and rosbag2",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("scenario", help=f"built-in ({', '.join(scenario.BUILTINS)}) or a TOML file")
    p.add_argument("--out", type=Path, default=None, help="output directory (default out/NAME)")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                   help="which autopilot the SITL behaves like")
    p.add_argument("--variant", default=None,
                   help="the core's variant (default: the scenario's first)")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="parameter override (world or core), repeatable")
    p.add_argument("--mission-start", type=float, default=DEFAULT_MISSION_START_S, metavar="S",
                   help="simulated time of mission time 0 (after takeoff)")
    p.add_argument("--timeout", type=float, default=900.0, metavar="S",
                   help="give up after this much wall time")
    p.add_argument("--no-figures", action="store_true", help="metrics, report and traces only")
    p.add_argument("--no-pin-cpus", dest="pin_cpus", action="store_false",
                   help="leave both processes to the scheduler (default: the SITL on one CPU, "
                   "the companion on another, when there are two)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from companion.core.core import VARIANTS
    from companion.core.params import ParameterError
    from sitl.run import RunError, run_end_to_end
    try:
        sc = scenario.load(args.scenario)
        if args.variant is not None and args.variant not in VARIANTS:
            raise scenario.ScenarioError(f"--variant must be one of {', '.join(VARIANTS)}")
        out = args.out or Path("out") / sc.name
        doc = run_end_to_end(args.scenario, out, autopilot=args.autopilot, seed=args.seed,
                             overrides=scenario.parse_overrides(args.param),
                             variant=args.variant, mission_start_s=args.mission_start,
                             timeout_s=args.timeout, figures=not args.no_figures,
                             pin_cpus=args.pin_cpus)
    except (scenario.ScenarioError, ParameterError, ValueError) as e:
        print(f"skyleash-sitl run: {e}", file=sys.stderr)
        return 2
    except RunError as e:
        print(f"skyleash-sitl run: {e}", file=sys.stderr)
        return 1
    for v, m in doc["variants"].items():
        print(f"{doc['scenario']:16s} {v:28s} RMS {m['rms_m']:.3f} m  sync R "
              f"{m['sync_index']:.3f}  CV(1-R) {m['circular_variance']:.3f}  "
              f"[{doc['autopilot']}, sockets, {doc['wall_time_s']:.0f} s wall]")
    print(f"wrote {out}/metrics.json, report.md, figures, quad.tlog, companion.tlog, rover.mcap")
    return 0
