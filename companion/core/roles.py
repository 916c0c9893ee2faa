"""Which vehicle leads: a pure input to the core, decided by a schedule or by an event.

Roles as integers in arrays (one per batch element): :data:`QUAD_LEADS` or :data:`ROVER_LEADS`.
Two triggers from the paper, each a pure function of time and what the vehicles report:

- a time schedule (§4.1: the quad leads for 50 s, then the rover): :func:`scheduled_role`;
- an event (§4.3: the rover takes the lead while it detects an obstacle and hands it back once
  past it): :func:`obstacle_role`.
Negotiating a change between the two vehicles (leases, epochs) is the arbiter's job, in
``protocols``; this module only says who *should* lead.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

QUAD_LEADS = 0
ROVER_LEADS = 1
Roles = npt.NDArray[np.int64]


def scheduled_role(t_s: float, switch_times_s: Sequence[float], initial: int,
                   batch: int) -> Roles:
    """The role at ``t_s`` [s] for a schedule starting with ``initial`` and flipping at each of
    ``switch_times_s`` (sorted, [s]); ``(batch,)``."""
    flips = bisect.bisect_right(switch_times_s, t_s)   # = np.searchsorted(..., side="right")
    role = initial if flips % 2 == 0 else 1 - initial
    return np.full(batch, role, dtype=np.int64)


def obstacle_role(obstacle_detected: npt.NDArray[np.bool_]) -> Roles:
    """The rover leads exactly while it reports an obstacle ``(batch,)``."""
    return np.where(obstacle_detected, ROVER_LEADS, QUAD_LEADS).astype(np.int64)
