"""Subcommands of ``skyleash-sitl``: each module has ``add_parser(subparsers)`` registering its
parser with ``func=run`` and ``run(args) -> int``."""
