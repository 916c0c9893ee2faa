"""Benchmarks (each writes its numbers to ``results/``; the README quotes them)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any


def numba_compile_and_load_s(module: str) -> tuple[float, float]:
    """Wall time [s] of ``module.compile_now()`` in a fresh process with an empty numba cache
    (the first compile), then in another with that cache (a later process's cached load)."""
    code = (f"import time; import {module} as m; t0 = time.perf_counter(); m.compile_now(); "
            "print(time.perf_counter() - t0)")
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        runs = [subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                               text=True, check=True) for _ in range(2)]
    first, cached = (float(r.stdout.strip().splitlines()[-1]) for r in runs)
    return first, cached


def write_result(path: Path, doc: Any) -> None:
    """Write a benchmark's numbers to ``path`` (JSON, indented; its folder made) and say so."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {path}")
