"""``skyleash-sitl replay TRACE [--against sitl|companion]``: feed a recorded trace's inbound
side into the SITL's autopilot (or rover) emulation, or into the companion (its control core
and its own MAVLink adapter, ``companion.mavlink_link.MavlinkLink``), on a manual clock, and
compare what it produces with the recorded outbound side (``docs/traces.md``).

Exit status: 0 when identical (or, with ``--float-tol``, equal within it), 1 when different,
2 when the trace cannot be read or replayed.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any


def add_parser(sub: Any) -> None:
    p = sub.add_parser("replay", help="replay a recorded trace (.tlog or rosbag2 directory) "
                       "against the SITL or the companion core and diff the outputs",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("trace", metavar="TRACE",
                   help=".tlog file, rosbag2 directory, or a directory of both; metadata from "
                   "TRACE's sidecar NAME.meta.json, else guessed (autopilot from HEARTBEAT)")
    p.add_argument("--against", choices=("sitl", "companion"), default="sitl",
                   help="which side to rebuild: the SITL (fed the peer's frames) or the "
                   "companion: core + its MavlinkLink in memory (fed the autopilot's frames)")
    p.add_argument("--float-tol", type=float, default=0.0, metavar="ABS",
                   help="accept float fields differing by at most this much (0: exact)")
    p.add_argument("--max-lines", type=int, default=20, help="differences to print")
    p.add_argument("--conformance", action="store_true",
                   help="for a real autopilot's log: print the conformance table (message "
                   "types, ACK results, HEARTBEAT mode transitions) instead of the diff")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import logging

    from sitl import traces

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        trace = traces.load_trace(args.trace)
        if args.conformance:
            print(traces.conformance_markdown(traces.conformance(trace)))
            return 0
        result = traces.replay(trace, args.against, float_tol=args.float_tol)
    except (OSError, ValueError) as e:
        print(f"skyleash-sitl replay: {e}", file=sys.stderr)
        return 2
    print(result.report(args.max_lines))
    return 0 if result.diff.ok else 1
