"""The batched world agrees with the scalar pure-Python oracle in tools/ to 1e-9."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from companion.core.params import QuadParams, TetherParams, WorldParams, stack
from sitl import world

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tools.reference_world import ScalarWorld


def test_batched_world_equals_scalar_reference_to_1e9():
    sets = [WorldParams(quad=QuadParams(mass_kg=m), tether=TetherParams(stiffness_n_m=k))
            for m, k in ((1.0, 25.4), (1.2, 20.0), (0.9, 30.0))]
    wm = world.build(stack(sets))
    x = world.initial_state(wm, 3, np.array([[0.0, 0.0, 6.2]]))
    u = world.hold_inputs(x, wm)
    u.setpoint[:, :3] = [[1.0, 0.5, 6.4], [-0.5, 0.3, 6.0], [0.2, -1.0, 6.3]]
    cmd = np.array([[0.4, 0.2], [0.1, -0.3], [0.6, 0.0]])
    u = world.Inputs(setpoint=u.setpoint, rover_cmd=cmd, wind_m_s=np.zeros((3, 3)))
    refs = [ScalarWorld(wm, i) for i in range(3)]
    xs = [list(map(float, x[i])) for i in range(3)]
    dt = wm.params.physics_dt_s
    for _ in range(500):   # 2 s
        x = world.step(x, u, dt, wm)
        xs = [r.step(xi, list(u.setpoint[i]), list(cmd[i]), dt)
              for i, (r, xi) in enumerate(zip(refs, xs, strict=True))]
    np.testing.assert_allclose(x, np.asarray(xs), rtol=0, atol=1e-9)
