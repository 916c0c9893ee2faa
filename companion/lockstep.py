"""The loops of the SITL and the companion: waiting for a lockstep peer (poll before sleeping),
the heap at the loop's start (:func:`freeze_startup_heap`), and where the process's other
threads run (:func:`pin_other_threads`).

A lockstep exchange waits ~1 ms of wall time for the peer's answer, every tick. Sleeping in
``select`` for it costs a wake-up and a cold CPU each time (the core step: 95 µs back to back,
294 µs after a 2.5 ms sleep, 130 µs after a busy wait), so both ends of the SITL loop -- the
companion (``--lockstep-spin``) and ``skyleash-sitl serve`` (``--lockstep-spin``) -- poll for
a bounded time first, yielding the CPU at each poll, then sleep for the rest.
"""

from __future__ import annotations

import gc
import logging
import os
import selectors
import threading
import time
from collections.abc import Callable, Set
from typing import Any

log = logging.getLogger("skyleash.lockstep")


def freeze_startup_heap() -> None:
    """Collect once, then move every object alive now -- the start-up's: numpy, numba, zenoh,
    pymavlink, rosbags, the scenario -- out of the garbage collector's reach (``gc.freeze``).
    A full collection otherwise walks them all: 17-140 ms, measured in both processes of the
    circle over sockets, once in a while in the loop (a 73 ms tick there). Call it once, where
    the loop starts."""
    gc.collect()
    gc.freeze()


def parse_cpus(text: str) -> frozenset[int]:
    """``"1"``, ``"0,1"``: a set of CPU numbers (``--zenoh-cpus``); ValueError for anything
    else (empty, negative, not a number)."""
    try:
        cpus = frozenset(int(part) for part in text.split(","))
    except ValueError:
        raise ValueError(f"expected CPU numbers like 1 or 0,1, got {text!r}") from None
    if not cpus or min(cpus) < 0:
        raise ValueError(f"expected CPU numbers like 1 or 0,1, got {text!r}")
    return cpus


def pin_other_threads(cpus: Set[int] | None) -> int:
    """Move every thread of this process except the calling one -- at a loop's start: Zenoh's
    runtime threads -- to ``cpus`` (``--zenoh-cpus``); the caller keeps its own CPUs. Returns
    how many threads were moved (0: ``cpus`` None, or not Linux). A thread started later
    inherits its starter's CPUs: Zenoh's own start from Zenoh's. A CPU this process may not
    use, or a thread gone meanwhile, is logged and skipped: the loop runs anyway.

    Why (``sitl.run.ZENOH_CPUS``): in the main job each process's main thread has a CPU of
    its own, and its Zenoh threads -- woken by every message -- then run on the *other*
    process's CPU, instead of preempting the very thread that waits for what they carry."""
    if cpus is None or not hasattr(os, "sched_setaffinity"):
        return 0
    me = threading.get_native_id()
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError as e:
        log.warning("event=pin_threads_failed cpus=%s error=%r", sorted(cpus), e)
        return 0
    moved = 0
    for tid in tids:
        if tid == me:
            continue
        try:
            os.sched_setaffinity(tid, cpus)
            moved += 1
        except ProcessLookupError:   # the thread ended meanwhile
            continue
        except OSError as e:   # CPUs this process may not use: every thread stays where it was
            log.warning("event=pin_threads_failed cpus=%s error=%r (threads left where they "
                        "were)", sorted(cpus), e)
            return moved
    log.info("event=pin_threads cpus=%s threads=%d main_thread_cpus=%s", sorted(cpus), moved,
             sorted(os.sched_getaffinity(0)))
    return moved


def select_spinning(sel: selectors.BaseSelector, timeout_s: float, spin_s: float,
                    ready: Callable[[], bool] | None = None
                    ) -> list[tuple[selectors.SelectorKey, Any]]:
    """``sel.select(timeout_s)``, polling without blocking for the first ``spin_s`` [s] of it
    (``os.sched_yield`` between polls, so other runnable threads -- Zenoh's -- go first);
    ``spin_s`` = 0: the plain select. ``ready``: also asked at each poll of the spin; True
    ends the wait (with no events): something outside the selector -- a Zenoh ring -- is in."""
    events = sel.select(0.0)
    if events or timeout_s <= 0.0:
        return events
    spin = min(max(spin_s, 0.0), timeout_s)
    until = time.monotonic() + spin
    while spin > 0.0 and time.monotonic() < until:
        os.sched_yield()
        events = sel.select(0.0)
        if events or (ready is not None and ready()):
            return events
    return sel.select(timeout_s - spin)


__all__ = ["freeze_startup_heap", "parse_cpus", "pin_other_threads", "select_spinning"]
