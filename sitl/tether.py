"""The tether: a massless, taut-only linear spring between the two attachment points (eq. 39).

F_t = k_c·(l − l_0) when l ≥ l_0, else 0, directed along the line. The quadcopter is pulled
towards the rover; the rover feels the equal and opposite force (used only when
:attr:`TetherParams.rover_feels_pull` is set, as the paper assumes the rover unaffected).
"""

from __future__ import annotations

import numpy as np

from companion.core.model import F64
from companion.core.params import TetherParams, vec


def tension_n(quad_pos_m: F64, rover_attach_m: F64, p: TetherParams) -> tuple[F64, F64, F64]:
    """(tension [N] ``(batch,)``, length [m] ``(batch,)``, unit vector rover→quad ``(batch, 3)``).

    The unit vector is zero where the two points coincide (length 0, necessarily slack).
    """
    d = quad_pos_m - rover_attach_m
    length = np.linalg.norm(d, axis=1)
    unit = np.divide(d, length[:, None], out=np.zeros_like(d), where=length[:, None] > 0)
    stretch = length - vec(p.rest_length_m)
    tension = np.where(stretch >= 0.0, vec(p.stiffness_n_m) * stretch, 0.0)   # eq. 39
    return tension, length, unit


def force_on_quad_n(quad_pos_m: F64, rover_attach_m: F64, p: TetherParams) -> F64:
    """World-frame force of the tether on the quadcopter [N], ``(batch, 3)``; the force on the
    rover is its negative."""
    tension, _, unit = tension_n(quad_pos_m, rover_attach_m, p)
    return -tension[:, None] * unit
