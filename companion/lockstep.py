"""The loops of the SITL and the companion: waiting for a lockstep peer (poll before sleeping),
the heap at the loop's start (:func:`freeze_startup_heap`), and where and how the process's
other threads run (:func:`pin_other_threads`).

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


THREAD_POLICIES = ("other", "batch", "idle")
"""``--zenoh-thread-policy``: the Linux scheduling policy for a process's other threads
(:func:`pin_other_threads`): SCHED_OTHER, SCHED_BATCH or SCHED_IDLE."""


def pin_other_threads(cpus: Set[int] | None, policy: str | None = None) -> int:
    """Move every thread of this process except the calling one -- at a loop's start: Zenoh's
    runtime threads -- to ``cpus`` (``--zenoh-cpus``), and/or give them the scheduling
    ``policy`` (``--zenoh-thread-policy``, one of :data:`THREAD_POLICIES`); the caller keeps
    its own CPUs and policy. Returns how many threads were changed (0: both None, or not
    Linux). A thread started later inherits its starter's CPUs and policy: Zenoh's own start
    from Zenoh's. A CPU this process may not use, a policy it may not set, or a thread gone
    meanwhile, is logged and skipped: the loop runs anyway.

    Why (``sitl.run.ZENOH_THREADS``): in the main job each process's main thread has a CPU of
    its own, and its Zenoh threads -- woken by every message -- run beside it at ``batch``
    policy: a wake-up does not preempt the main thread, which yields at once whenever it
    waits for what they carry. ``idle`` never lets them preempt it, but starves them while
    the CPU has any other work (their Zenoh lease, 800 ms, is then at risk)."""
    if policy is not None and policy not in THREAD_POLICIES:
        raise ValueError(f"thread policy must be one of {', '.join(THREAD_POLICIES)}, "
                         f"got {policy!r}")
    if (cpus is None and policy is None) or not hasattr(os, "sched_setaffinity"):
        return 0
    sched = None if policy is None else getattr(os, f"SCHED_{policy.upper()}", None)
    what = f"cpus={'-' if cpus is None else sorted(cpus)} policy={policy or '-'}"
    me = threading.get_native_id()
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError as e:
        log.warning("event=pin_threads_failed %s error=%r", what, e)
        return 0
    moved = 0
    for tid in tids:
        if tid == me:
            continue
        try:
            if cpus is not None:
                os.sched_setaffinity(tid, cpus)
            if sched is not None:
                os.sched_setscheduler(tid, sched, os.sched_param(0))
            moved += 1
        except ProcessLookupError:   # the thread ended meanwhile
            continue
        except OSError as e:   # CPUs or a policy this process may not use: the rest stay
            log.warning("event=pin_threads_failed %s error=%r (threads left as they were)",
                        what, e)
            return moved
    log.info("event=pin_threads %s threads=%d main_thread_cpus=%s", what, moved,
             sorted(os.sched_getaffinity(0)))
    return moved


PAUSE_GAP_S = 0.002
"""A gap this long [s] between two polls of a :class:`WaitBudget` is a pause -- the process
did not run -- and is not counted against the budget. The polls of a lockstep wait come
every few µs (a yield, a non-blocking read) to ~140 µs (a 50 µs sleep); this machine pauses
every process at once now and then for 27-130 ms (``tools/bench/stall_watch.py``)."""


class WaitBudget:
    """A bound on a polling wait that counts only the time this process ran: a pause of the
    whole machine (or of this process: a stop, a preemption) between two polls of
    :meth:`left` -- a gap of more than ``gap_s`` -- moves the deadline on by its length. A
    lockstep wait bounds how long a dead peer costs; a pause during it is no sign of one, and
    counted, it ended the wait before what the peer had sent was read -- and the run then
    differed (an odometry sample or an arbiter reply taken a tick late). Whatever the
    pauses, the wait lasts at most ``max_wall_s`` of wall time. ``clock``: for tests."""

    def __init__(self, budget_s: float, *, gap_s: float = PAUSE_GAP_S,
                 max_wall_s: float = 2.0, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        now = clock()
        self._deadline, self._last = now + budget_s, now
        self._hard = now + max(budget_s, max_wall_s)
        self._gap = gap_s
        self.paused_s = 0.0
        """The pauses not counted so far [s]."""

    def left(self) -> float:
        """The budget left [s] (<= 0: spent), pauses since the last call not counted."""
        now = self._clock()
        gap = now - self._last
        if gap > self._gap:
            self._deadline += gap
            self.paused_s += gap
        self._last = now
        return min(self._deadline, self._hard) - now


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


__all__ = ["PAUSE_GAP_S", "THREAD_POLICIES", "WaitBudget", "freeze_startup_heap", "parse_cpus",
           "pin_other_threads", "select_spinning"]
