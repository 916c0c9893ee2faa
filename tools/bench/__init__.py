"""Benchmarks (each writes its numbers to ``results/``; the README quotes them)."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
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


def run_loop_with_children(scenario: str, autopilot: str,
                           prefix: Callable[[str], list[str]]) -> None:
    """``skyleash-sitl run SCENARIO`` as :func:`sitl.run.run_end_to_end` runs it (figures off,
    outputs in a temporary folder), each child's ``python`` arguments led by
    ``prefix(name)`` -- ``name`` is ``"sitl"`` or ``"companion"`` -- e.g. a profiler's or a
    tracer's (``profile_loop.py``, ``trace_loop.py``)."""
    from sitl import run
    original = run._process

    @contextlib.contextmanager
    def wrapped(cmd: Sequence[str], log_path: Path, cpu: int | None = None) -> Iterator[Any]:
        name = "companion" if "companion" in cmd[:2] else "sitl"
        with original([*prefix(name), *cmd], log_path, cpu) as proc:
            yield proc

    run._process = wrapped   # type: ignore[assignment]
    try:
        with tempfile.TemporaryDirectory() as tmp:
            run.run_end_to_end(scenario, Path(tmp) / "run", autopilot=autopilot,
                               figures=False, progress=None)
    finally:
        run._process = original   # type: ignore[assignment]


def write_result(path: Path, doc: Any) -> None:
    """Write a benchmark's numbers to ``path`` (JSON, indented; its folder made) and say so."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {path}")
