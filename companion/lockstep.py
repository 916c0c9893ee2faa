"""The loops of the SITL and the companion: waiting for a lockstep peer (poll before sleeping),
and the heap at the loop's start (:func:`freeze_startup_heap`).

A lockstep exchange waits ~1 ms of wall time for the peer's answer, every tick. Sleeping in
``select`` for it costs a wake-up and a cold CPU each time (the core step: 95 µs back to back,
294 µs after a 2.5 ms sleep, 130 µs after a busy wait), so both ends of the SITL loop -- the
companion (``--lockstep-spin``) and ``skyleash-sitl serve`` (``--lockstep-spin``) -- poll for
a bounded time first, yielding the CPU at each poll, then sleep for the rest.
"""

from __future__ import annotations

import gc
import os
import selectors
import time
from collections.abc import Callable
from typing import Any


def freeze_startup_heap() -> None:
    """Collect once, then move every object alive now -- the start-up's: numpy, numba, zenoh,
    pymavlink, rosbags, the scenario -- out of the garbage collector's reach (``gc.freeze``).
    A full collection otherwise walks them all: 17-140 ms, measured in both processes of the
    circle over sockets, once in a while in the loop (a 73 ms tick there). Call it once, where
    the loop starts."""
    gc.collect()
    gc.freeze()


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


__all__ = ["select_spinning"]
