"""``skyleash-sitl``: the simulated world and the paper's experiments.

Subcommands (each in :mod:`sitl.cli`): ``experiment`` runs a scenario in-process and writes
metrics, figures and a report; further subcommands (``serve``, ``run``, ``sweep``, ``replay``)
are registered the same way. ``main(argv) -> int``; argparse lives only here and in the
subcommand modules' ``add_parser``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

SUBCOMMANDS = ("experiment", "sweep", "serve", "run", "replay", "rover", "chaos", "router")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="skyleash-sitl", description="skyleash's simulated world: a tethered quadcopter and "
        "rover, the paper's experiments, and the SITL endpoints.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"sitl.cli.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"sitl.cli.{name}":
                raise
            continue   # not built yet
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    result: int = args.func(args)
    return result


def entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entry()
