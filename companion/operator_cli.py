"""``skyleash-companion role {quad,rover,hold,clear}``: the operator's role command.

Sends one :class:`protocols.operator.OperatorRequest` as a Zenoh ``get`` on
``<namespace>/operator/role`` to the companion's arbiter host (docs/arbiter.md, "The operator
command") and prints its reply.  ``main(argv) -> int``:

- 0: accepted (the arbiter's desire is now the command; the handover follows within ≈ 0.2 s);
- 1: refused or the request was called malformed (the reply's reason is printed), or the
  reply could not be decoded;
- 2: bad flags (argparse);
- 3: no reply within ``--timeout`` (no companion reachable, or it runs ``--roles scenario``),
  or the Zenoh session could not be opened.

A fresh session may not yet know the companion's queryable when it sends (declarations
propagate asynchronously), and a ``get`` that matches no queryable ends at once without a
reply; so the request is resent every 0.2 s until a reply or the timeout.  That is safe: the
command sets a state and is idempotent.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Sequence
from typing import Any

from companion.cli import DEFAULT_ZENOH, positive_number

CHOICES = {"quad": "LEAD_QUAD", "rover": "LEAD_ROVER", "hold": "HOLD", "clear": "CLEAR"}
RETRY_S = 0.2
EXIT_ACCEPTED, EXIT_REFUSED, EXIT_USAGE, EXIT_NO_REPLY = 0, 1, 2, 3


def build_parser() -> argparse.ArgumentParser:
    from companion import zenoh_config

    p = argparse.ArgumentParser(
        prog="skyleash-companion role", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="The operator's role command to a running companion's arbiter: quad or "
        "rover leads, both hold, or clear the command (the obstacle request or the schedule "
        "decide again). Exit 0 accepted, 1 refused, 3 no reply.")
    p.add_argument("command", choices=tuple(CHOICES),
                   help="quad | rover: that side leads; hold: both hold; clear: withdraw")
    p.add_argument("--zenoh", default=DEFAULT_ZENOH, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (a router, the companion's or the "
                   "rover's peer); '' for none (then give --zenoh-connect or --zenoh-config)")
    zenoh_config.add_zenoh_arguments(p, default_listen="tcp/127.0.0.1:0")
    p.add_argument("--namespace", default="", help="the pair's namespace (the companion's "
                   "--namespace)")
    p.add_argument("--timeout", type=positive_number, default=3.0, metavar="S",
                   help="give up without a reply after S s of wall time")
    p.add_argument("--request-id", type=int, default=None, metavar="N",
                   help="u32 echoed in the reply (default: from the wall clock)")
    return p


def describe(rep: Any) -> str:
    """One line of the reply, ``key=value`` as the companion's logs."""
    return (f"status={rep.status.name.lower()} command="
            f"{'-' if rep.command is None else rep.command.label} "
            f"operator={'-' if rep.operator is None else rep.operator.name.lower()} "
            f"desired={rep.desired.name.lower()} "
            f"holder={'-' if rep.holder is None else rep.holder.name.lower()} "
            f"epoch={rep.epoch} t_vehicle={rep.authority_time_s:.3f} request_id={rep.request_id}"
            + (f" reason={rep.reason!r}" if rep.reason else ""))


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return run(args, parser)


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    import zenoh

    from companion import zenoh_config
    from protocols import operator as op
    from protocols.errors import LocalProtocolError, RemoteProtocolError
    from protocols.zenoh_keys import operator_key

    try:
        key = operator_key(args.namespace)
        rid = args.request_id if args.request_id is not None else \
            (time.time_ns() // 1_000_000) & 0xFFFFFFFF
        payload = op.encode_request(op.OperatorRequest(op.Command[CHOICES[args.command]], rid))
        zopts = zenoh_config.options_from_args(args)
        if args.zenoh:
            zopts = dataclasses.replace(zopts, connect=(*zopts.connect, args.zenoh))
        zconf = zenoh_config.build_config(zopts, ["tcp/127.0.0.1:0"])
    except (ValueError, LocalProtocolError) as e:
        parser.exit(EXIT_USAGE, f"skyleash-companion role: error: {e}\n")
    try:
        session = zenoh.open(zconf)
    except Exception as e:   # zenoh raises its own ZError
        print(f"skyleash-companion role: cannot open Zenoh session: {e}", file=sys.stderr)
        return EXIT_NO_REPLY
    deadline = time.monotonic() + args.timeout
    try:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            replies = session.get(key, payload=payload, timeout=max(0.05, min(left, 1.0)))
            for reply in replies:
                if reply.ok is None:
                    print(f"skyleash-companion role: error reply on {key}: "
                          f"{reply.err.payload.to_string()}", file=sys.stderr)
                    return EXIT_REFUSED
                try:
                    rep = op.decode_reply(reply.ok.payload.to_bytes())
                except RemoteProtocolError as e:
                    print(f"skyleash-companion role: undecodable reply on {key}: {e}",
                          file=sys.stderr)
                    return EXIT_REFUSED
                print(f"event=operator_reply key={key} {describe(rep)}")
                if rep.accepted:
                    return EXIT_ACCEPTED
                print(f"skyleash-companion role: {rep.status.name.lower()}: {rep.reason}",
                      file=sys.stderr)
                return EXIT_REFUSED
            time.sleep(min(RETRY_S, max(0.0, deadline - time.monotonic())))
    finally:
        session.close()
    where = args.zenoh or "the configured endpoints"
    print(f"skyleash-companion role: no reply on {key} within {args.timeout:g} s (is a "
          f"companion with --roles arbiter reachable at {where}?)", file=sys.stderr)
    return EXIT_NO_REPLY


if __name__ == "__main__":
    sys.exit(main())
