"""Whose stall is a slow lockstep tick? Runs the main job with a canary beside it (developer tool).

    python tools/bench/stall_watch.py [--runs 10] [--scenario circle] [--out FILE.json]

The lockstep loop's stall bound (no engaged tick over one 20 ms control period) is missed once
in a while on this shared 2-core machine, by one tick in a run, with the time spread over all
the loop's parts at once (the serve loop logs each such tick with its parts). This says whether
the machine, rather than the loop, stalled then: each run of ``skyleash-sitl run`` gets a
canary process beside it, which wakes every :data:`PERIOD_S` and records

- how late it woke (a machine that runs nobody's work for 50 ms wakes the canary 50 ms late as
  well: it is not pinned, so either CPU free would have run it), and
- the hypervisor's *steal* time of each CPU (``/proc/stat``, the 8th field, in USER_HZ ticks:
  time this virtual CPU had work and the host ran something else instead).

Each slow tick of the run (the ``lockstep: tick t=… took … ms`` lines of ``serve.log``, stamped
by the wall clock when the tick ended) is then matched against the canary's samples over the
tick's wall-time span: for how much of it the canary did not run (gaps between its samples
longer than :data:`GAP_S`), and the steal ticks that accrued over it. A stall of the loop that
the canary shares is the machine's; one the canary runs through is the loop's own.

The canary costs a wake-up every 2 ms (~1 % of a CPU): a run with it is slightly slower, so
its real-time factor is not the benchmark's (``bench_loop.py`` is).

Writes every slow tick with its match, and per run the steal that accrued, to ``--out`` (JSON),
and prints a summary.
"""

from __future__ import annotations

import argparse
import datetime as dt
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

PERIOD_S = 0.002
"""The canary's sleep between samples [s]."""

SLOW = re.compile(r"^(\S+ \S+) INFO sitl\.mavlink: lockstep: tick t=([\d.]+) s took ([\d.]+) ms")
"""A slow-tick line of serve.log: its log stamp (local time, ms), the tick's simulated time,
its wall time [ms]."""


def read_steal() -> list[int]:
    """Steal time of each CPU so far [USER_HZ ticks] (``/proc/stat`` ``cpuN`` lines, 8th
    value); [] where there is no /proc/stat."""
    try:
        lines = Path("/proc/stat").read_text().splitlines()
    except OSError:
        return []
    out = []
    for line in lines:
        name, *vals = line.split()
        if name.startswith("cpu") and name != "cpu" and len(vals) >= 8:
            out.append(int(vals[7]))
    return out


def canary(out_path: str) -> int:
    """The canary's loop, until SIGTERM: samples (wall time, lateness [s], steal per CPU),
    written to ``out_path`` as JSON at the end."""
    stop = False

    def on_term(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    samples: list[tuple[float, float, list[int]]] = []
    while not stop:
        t0 = time.monotonic()
        time.sleep(PERIOD_S)
        late = time.monotonic() - t0 - PERIOD_S
        samples.append((time.time(), late, read_steal()))
    Path(out_path).write_text(json.dumps({"period_s": PERIOD_S, "samples": samples}))
    return 0


def slow_ticks(serve_log: Path) -> list[dict[str, Any]]:
    """The slow ticks of one run: end wall time [s since the epoch], simulated time, wall ms."""
    out = []
    for line in serve_log.read_text(errors="replace").splitlines():
        m = SLOW.match(line)
        if m:
            stamp = dt.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
            out.append({"end_wall_s": stamp, "t_sim_s": float(m.group(2)),
                        "took_ms": float(m.group(3)), "line": line})
    return out


def match(tick: dict[str, Any], samples: list[Any], period_s: float) -> dict[str, Any]:
    """The canary over one slow tick's wall span (the log stamp has 1 ms resolution: the span
    is widened by that and one canary period at each end): how much of it the canary did not
    run -- the gaps between its consecutive samples longer than :data:`GAP_S`, clipped to the
    span -- its longest such gap, and the steal ticks that accrued over it."""
    end = tick["end_wall_s"] + 0.001 + period_s
    start = tick["end_wall_s"] - tick["took_ms"] / 1000.0 - 0.001 - period_s
    stamps = [s[0] for s in samples]
    missed, longest = 0.0, 0.0
    for a, b in itertools.pairwise(stamps):
        if b - a > GAP_S and b > start and a < end:
            longest = max(longest, b - a)
            missed += min(b, end) - max(a, start)
    before = [s for s in samples if s[0] <= start]
    after = [s for s in samples if s[0] >= end]
    steal = None
    if before and after and before[-1][2] and after[0][2]:
        steal = [y - x for x, y in zip(before[-1][2], after[0][2], strict=False)]
    return {"canary_samples": sum(1 for t in stamps if start <= t <= end),
            "canary_missed_ms": round(missed * 1e3, 1),
            "canary_longest_gap_ms": round(longest * 1e3, 1),
            "steal_ticks_per_cpu": steal}


GAP_S = 0.005
"""A gap between two canary samples longer than this [s] (2.5 periods) is time it did not
run: no CPU was given to it, though it only slept 2 ms."""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--scenario", default="circle")
    ap.add_argument("--out", type=Path, default=None, metavar="FILE.json")
    ap.add_argument("--canary", metavar="FILE", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.canary is not None:
        return canary(args.canary)
    if args.runs < 1:
        ap.error("--runs must be >= 1")
    report: dict[str, Any] = {"tool": "stall_watch", "scenario": args.scenario, "runs": []}
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with tempfile.TemporaryDirectory(prefix="stall_watch_") as tmp:
        for i in range(args.runs):
            run_dir, canary_file = Path(tmp) / f"run{i}", Path(tmp) / f"canary{i}.json"
            c = subprocess.Popen([sys.executable, __file__, "--canary", str(canary_file)],
                                 env=env)
            steal0 = read_steal()
            try:
                res = subprocess.run([sys.executable, "-m", "sitl", "run", args.scenario,
                                      "--no-figures", "--out", str(run_dir)], env=env,
                                     cwd=ROOT, capture_output=True, text=True, timeout=900)
            finally:
                c.send_signal(signal.SIGTERM)
                c.wait(30)
            steal1 = read_steal()
            if res.returncode != 0:
                print(f"run {i}: exited {res.returncode}\n{res.stdout[-2000:]}{res.stderr[-2000:]}",
                      file=sys.stderr)
                return 1
            can = json.loads(canary_file.read_text())
            ticks = slow_ticks(run_dir / "serve.log")
            for t in ticks:
                t.update(match(t, can["samples"], can["period_s"]))
            lates = sorted(s[1] for s in can["samples"])
            summary = next((ln for ln in (run_dir / "serve.log").read_text().splitlines()
                            if "in lockstep" in ln), "")
            run = {"run": i, "slow_ticks": ticks,
                   "steal_ticks_per_cpu": [b - a for a, b in zip(steal0, steal1, strict=False)],
                   "canary_samples": len(lates),
                   "canary_late_p99_ms": round(lates[int(0.99 * (len(lates) - 1))] * 1e3, 2)
                   if lates else None,
                   "serve_summary": summary[summary.find("in lockstep"):][:200]}
            report["runs"].append(run)
            print(f"run {i}: {len(ticks)} slow ticks; steal over the run "
                  f"{run['steal_ticks_per_cpu']} ticks; canary late p99 "
                  f"{run['canary_late_p99_ms']} ms")
            for t in ticks:
                print(f"  t={t['t_sim_s']:.2f} s took {t['took_ms']} ms: the canary did not run "
                      f"for {t['canary_missed_ms']} ms of it (longest gap "
                      f"{t['canary_longest_gap_ms']} ms), steal {t['steal_ticks_per_cpu']}")
    if args.out is not None:
        args.out.write_text(json.dumps(report, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
