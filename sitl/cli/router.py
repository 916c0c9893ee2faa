"""``skyleash-sitl router``: a Zenoh router (a zenoh-python session in router mode).

For tests and bench setups where ``zenohd`` is not installed: the vehicles' sessions are
clients of it, and its ``--zenoh-config`` file carries the authentication and the ACL
(``companion/zenoh_configs/router_*.json5``, docs/rover-zenoh.md "Security").  The session
runs Zenoh's own routing; this process only opens it, says where it listens, and waits.

Prints ``router: zid=<zid> listen=<endpoints>`` once the session is open, then runs until
SIGINT/SIGTERM (or ``--duration`` wall-clock seconds) and closes the session; exit status 0.
A configuration that cannot be opened (a missing certificate, a port in use) exits 2.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
from typing import Any

import zenoh

from companion import zenoh_config

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
"""Loopback only unless a file or ``--zenoh-listen`` says otherwise."""
log = logging.getLogger("skyleash.sitl.router")


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "router", help="a Zenoh router (zenoh-python, router mode) for the vehicles' clients",
        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--duration", type=float, default=math.inf,
                   help="stop after this many wall-clock seconds; inf: until interrupted")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO")
    zenoh_config.add_zenoh_arguments(p, default_listen=DEFAULT_LISTEN)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    opts = zenoh_config.options_from_args(args)
    if opts.mode is None:
        # the router subcommand is a router whatever the file says, unless told otherwise
        args.zenoh_mode = "router"
        opts = zenoh_config.options_from_args(args)
    conf = zenoh_config.build_config(opts, [DEFAULT_LISTEN])
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as e:
            log.error("router: cannot open the session: %s", e)
            return 2
        try:
            listen = conf.get_json("listen/endpoints")
            print(f"router: zid={session.info.zid()} listen={listen}", flush=True)
            stop.wait(None if math.isinf(args.duration) else args.duration)
        finally:
            session.close()  # type: ignore[no-untyped-call]
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m sitl.cli.router …``: the same command without loading every other
    subcommand (``skyleash-sitl`` imports them all to build its parser, which takes seconds
    on a busy machine; a restarted router should be back at once)."""
    parser = argparse.ArgumentParser(prog="python -m sitl.cli.router", description=__doc__,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(["router", *(argv if argv is not None else sys.argv[1:])])
    result: int = args.func(args)
    return result


if __name__ == "__main__":
    sys.exit(main())
