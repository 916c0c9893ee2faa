"""Where the main loop's wall time goes, both processes on one clock (developer tool).

    python tools/bench/trace_loop.py [--scenario circle] [--autopilot px4] [--out DIR]

Runs ``skyleash-sitl run`` as :func:`sitl.run.run_end_to_end` does, each child process (the
SITL's ``serve`` and the companion) started through this module's ``--child`` mode: it wraps
the loop's phases (:data:`PHASES`) so that each call records its start and end on
``time.perf_counter_ns`` -- CLOCK_MONOTONIC, the same clock in both processes -- then runs the
child's module as ``python -m`` would, and writes the events to ``DIR/<child>.pkl`` at exit.

Prints, per engaged lockstep tick (the middle of the mission: the 25 % to 90 % of the SITL's
ticks), what each process spends in each phase, and the overlap of the two: how long both are
busy, only one is busy while the other waits for it, or both wait (a message in flight --
MAVLink or Zenoh). ``cProfile`` (``profile_loop.py``) says which functions cost; this says
who waits for whom. The wrappers cost ~1 µs a call, so a traced tick is some 20 % longer than
an untraced one: read the shares and the overlaps, not the absolute speed (``bench_loop.py``
measures that).
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import pickle
import runpy
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

Event = tuple[str, int, int]
"""(phase, start ns, end ns) on CLOCK_MONOTONIC."""

PHASES: dict[str, tuple[tuple[str, str, str], ...]] = {
    "sitl": (
        ("sitl.mavlink_serve", "Server", "_tick_out"),
        ("sitl.mavlink_serve", "Server", "_advance"),
        ("sitl.mavlink_serve", "Server", "_poll"),
        ("sitl.mavlink_serve", "Server", "_await"),
        ("sitl.mavlink_serve", "Server", "_send"),
        ("sitl.mavlink_serve", "Server", "_observe"),
        ("sitl.mavlink_autopilot", "MavlinkAutopilot", "tick_control"),
        ("sitl.mavlink_autopilot", "MavlinkAutopilot", "tick_rest"),
        ("sitl.mavlink_autopilot", "MavlinkAutopilot", "prepare_control"),
        ("sitl.mavlink_autopilot", "MavlinkAutopilot", "receive"),
        ("sitl.rover_node", "RoverNode", "tick"),
        ("sitl.rover_node", "RoverNode", "flush"),
        ("sitl.rover_node", "RoverNode", "prepare"),
        ("sitl.host", "WorldHost", "advance"),
    ),
    "companion": (
        ("companion.runtime", "Runtime", "tick"),
        ("companion.runtime", "Runtime", "_await_odometry"),
        ("companion.runtime", "Runtime", "observe"),
        ("companion.runtime", "Runtime", "_send_quad"),
        ("companion.runtime", "Runtime", "_publish_rover"),
        ("companion.mavlink_link", "MavlinkLink", "poll"),
        ("companion.rover_link", "RoverLink", "poll"),
        ("companion.arbiter_link", "ArbiterRoles", "answer_queries"),
        ("companion.core.core", "CompanionCore", "step"),
    ),
}
"""The methods traced in each child: (module, class, method)."""

WAITS = {"sitl": {"Server._await": (), "Server._poll": ("MavlinkAutopilot.receive",)},
         "companion": {"select": (), "Runtime._await_odometry": ("RoverLink.poll",)}}
"""Per child, the phases that wait for the peer, and the work nested in them (not waiting)."""


def _install(child: str, events: list[Event]) -> None:
    clock = time.perf_counter_ns

    def wrap(owner: Any, name: str, label: str) -> None:
        fn = getattr(owner, name)

        def traced(*a: Any, **k: Any) -> Any:
            t0 = clock()
            try:
                return fn(*a, **k)
            finally:
                events.append((label, t0, clock()))
        setattr(owner, name, traced)

    for mod, cls, meth in (*PHASES[child], *_also(child)):
        owner = getattr(importlib.import_module(mod), cls, None)
        if owner is None or not hasattr(owner, meth):
            print(f"trace_loop: {mod}.{cls}.{meth} not found, not traced", file=sys.stderr)
            continue
        wrap(owner, meth, f"{cls}.{meth}")
    if child == "companion":   # the wait for the next burst: the runtime's select
        import companion.runtime as rt
        wrap(rt, "select_spinning", "select")


ALSO_ENV = "SKYLEASH_TRACE_ALSO"
"""How ``--also`` reaches the children: ``child:module:Class.method`` items, comma-separated."""


def _also(child: str) -> list[tuple[str, str, str]]:
    import os
    out = []
    for item in filter(None, os.environ.get(ALSO_ENV, "").split(",")):
        who, mod, qual = item.split(":")
        if who == child:
            cls, meth = qual.split(".")
            out.append((mod, cls, meth))
    return out


def _child(out: Path, argv: Sequence[str]) -> None:
    """Run ``python -m MODULE ARGS...`` (``argv`` = ``["-m", MODULE, *ARGS]``) traced."""
    if len(argv) < 2 or argv[0] != "-m":
        raise SystemExit("trace_loop --child OUT -m MODULE [ARGS...]")
    module = argv[1]
    child = "companion" if module == "companion" else "sitl"
    events: list[Event] = []
    _install(child, events)

    @atexit.register
    def dump() -> None:
        with open(out, "wb") as fh:
            pickle.dump(events, fh)
    sys.argv = [module, *argv[2:]]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


def _mask(iv: list[tuple[int, int]], t0: int, n: int) -> Any:
    import numpy as np
    m = np.zeros(n, bool)
    for a, b in iv:
        m[max(0, (a - t0) // 1000):max(0, (b - t0) // 1000)] = True   # 1 µs bins
    return m


def _waiting(events: list[Event], waits: dict[str, tuple[str, ...]], t0: int, t1: int
             ) -> list[tuple[int, int]]:
    """The intervals spent in a waiting phase, less the work nested in them."""
    nested = sorted((a, b) for name, a, b in events
                    if any(name in inner for inner in waits.values()) and t0 <= a < t1)
    out: list[tuple[int, int]] = []
    for name, a, b in events:
        if name not in waits or not t0 <= a < t1:
            continue
        cur = a
        for na, nb in nested:
            if nb <= a or na >= b:
                continue
            if na > cur:
                out.append((cur, na))
            cur = max(cur, nb)
        if cur < b:
            out.append((cur, b))
    return out


def report(sitl: list[Event], comp: list[Event]) -> str:
    """The per-tick table (module docstring) of the two event lists."""
    ticks = sorted(a for name, a, _ in sitl if name == "Server._tick_out")
    if len(ticks) < 20:
        return "too few SITL ticks traced"
    t0, t1 = ticks[len(ticks) // 4], ticks[int(len(ticks) * 0.9)]
    n_ticks = sum(1 for t in ticks if t0 <= t < t1)
    n = (t1 - t0) // 1000 + 1
    lines = [f"{n_ticks} ticks, {n / n_ticks:.0f} µs a tick (traced)"]
    for label, events in (("SITL", sitl), ("companion", comp)):
        per: dict[str, int] = {}
        calls: dict[str, int] = {}
        for name, a, b in events:
            if t0 <= a < t1:
                per[name] = per.get(name, 0) + (b - a)
                calls[name] = calls.get(name, 0) + 1
        for name, ns in sorted(per.items(), key=lambda kv: -kv[1]):
            lines.append(f"  {label:9s} {name:34s} {ns / 1000 / n_ticks:7.1f} µs/tick"
                         f"  {calls[name] / n_ticks:5.2f} calls/tick"
                         f"  {ns / 1000 / calls[name]:7.1f} µs/call")
    sw = _mask(_waiting(sitl, WAITS["sitl"], t0, t1), t0, n)
    cw = _mask(_waiting(comp, WAITS["companion"], t0, t1), t0, n)

    def per_tick(m: Any) -> str:
        return f"{m.sum() / n_ticks:6.0f} µs"
    lines += ["overlap per tick:",
              f"  both busy                          {per_tick(~sw & ~cw)}",
              f"  SITL busy, companion waits for it  {per_tick(~sw & cw)}",
              f"  companion busy, SITL waits for it  {per_tick(sw & ~cw)}",
              f"  both wait (a message in flight)    {per_tick(sw & cw)}"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args_in = sys.argv[1:] if argv is None else argv
    if args_in[:1] == ["--child"]:
        _child(Path(args_in[1]), args_in[2:])
        return 0
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="circle")
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    ap.add_argument("--out", type=Path, default=Path("out/trace"))
    ap.add_argument("--also", action="append", default=[], metavar="CHILD:MODULE:CLASS.METHOD",
                    help="trace one more method (CHILD sitl or companion), e.g. "
                         "sitl:sitl.rover_node:RoverNode._publish; repeatable")
    args = ap.parse_args(args_in)
    if args.also:
        import os
        for item in args.also:
            if item.count(":") != 2 or item.split(":")[0] not in PHASES \
                    or "." not in item.split(":")[2]:
                ap.error(f"--also wants CHILD:MODULE:CLASS.METHOD, got {item!r}")
        os.environ[ALSO_ENV] = ",".join(args.also)
    args.out.mkdir(parents=True, exist_ok=True)
    from tools.bench import run_loop_with_children
    out = args.out.resolve()
    run_loop_with_children(
        args.scenario, args.autopilot,
        lambda name: ["-m", "tools.bench.trace_loop", "--child", str(out / f"{name}.pkl")])
    loaded: list[list[Event]] = []
    for name in ("sitl", "companion"):
        pkl = args.out / f"{name}.pkl"
        if not pkl.exists():
            print(f"{name}: no trace written", file=sys.stderr)
            return 1
        with open(pkl, "rb") as fh:
            loaded.append(pickle.load(fh))
    print(report(*loaded))
    return 0


if __name__ == "__main__":
    sys.exit(main())
