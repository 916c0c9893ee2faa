"""``skyleash-companion``: the companion-computer process (MAVLink to the autopilot, Zenoh to
the rover, the control core in between). ``main(argv) -> int``."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    try:
        cli = importlib.import_module("companion.cli")
    except ModuleNotFoundError as e:
        if e.name != "companion.cli":
            raise
        print("skyleash-companion: the companion process is not part of this build yet; "
              "the control core runs in-process with `skyleash-sitl experiment`", file=sys.stderr)
        return 2
    result: int = cli.main(argv)
    return result


def entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entry()
