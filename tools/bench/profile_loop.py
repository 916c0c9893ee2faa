"""Profile both processes of the main loop (developer tool, not a benchmark).

    python tools/bench/profile_loop.py [--scenario circle] [--autopilot px4] [--out DIR]

Runs ``skyleash-sitl run`` as :func:`sitl.run.run_end_to_end` does, with each child process
(the SITL's ``serve`` and the companion) under ``cProfile``; writes ``DIR/sitl.prof`` and
``DIR/companion.prof`` (both processes exit normally at the mission's end, so the profiles
are complete) and prints the top functions of each by own time. Profiling slows both
processes down 2-3x: read the shares, not the absolute times (``bench_loop.py`` measures).
"""

from __future__ import annotations

import argparse
import pstats
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tools.bench import run_loop_with_children  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="circle")
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    ap.add_argument("--out", type=Path, default=Path("out/profile"))
    ap.add_argument("--top", type=int, default=25, help="functions printed per process")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    out = args.out.resolve()
    run_loop_with_children(args.scenario, args.autopilot,
                           lambda name: ["-m", "cProfile", "-o", str(out / f"{name}.prof")])
    for name in ("sitl", "companion"):
        prof = args.out / f"{name}.prof"
        if not prof.exists():
            print(f"{name}: no profile written", file=sys.stderr)
            continue
        print(f"==== {name} ({prof})")
        pstats.Stats(str(prof)).sort_stats("tottime").print_stats(args.top)
    return 0


if __name__ == "__main__":
    sys.exit(main())
