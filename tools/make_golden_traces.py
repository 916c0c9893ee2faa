"""Regenerate the golden traces in ``tests/traces/`` (one command; see tests/traces/README.md).

    python tools/make_golden_traces.py            # all of them
    python tools/make_golden_traces.py NAME ...   # some

Each trace is recorded by :func:`sitl.traces.record_golden` on a manual clock with the seed in
its ``.meta.json`` (and, for the role-swap traces, the arbiter exchange in ``NAME.arb`` with
the lossy channel's ``loss_seed``); running this twice gives byte-identical files (the tests
check that). The seeds are printed.
"""

from __future__ import annotations

import sys
from pathlib import Path

from sitl import traces

OUT = Path(__file__).resolve().parents[1] / "tests" / "traces"


def main(argv: list[str]) -> int:
    names = argv or list(traces.GOLDEN)
    unknown = [n for n in names if n not in traces.GOLDEN]
    if unknown:
        print(f"unknown trace(s) {unknown}; known: {sorted(traces.GOLDEN)}", file=sys.stderr)
        return 2
    for name in names:
        path = traces.write_golden(name, OUT)
        size = (sum(f.stat().st_size for f in path.rglob("*")) if path.is_dir()
                else path.stat().st_size)
        meta = traces.GOLDEN[name][0]
        line = f"{path.relative_to(OUT.parents[1])}: {size} bytes, seed {meta.seed}"
        if meta.arbiter_file:
            arb = OUT / meta.arbiter_file
            line += (f"; {arb.relative_to(OUT.parents[1])}: {arb.stat().st_size} bytes, "
                     f"loss {meta.loss:.0%} (loss seed {meta.loss_seed})")
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
