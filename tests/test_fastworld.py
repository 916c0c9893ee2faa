"""The compiled world kernel (sitl.fastworld) against the numpy reference (sitl.world.step):
≤ 1e-12 per state at every step over 1 s in six regimes, batch of N ≡ N single runs bit for bit,
chunking invariance, purity, lazy compilation, and world.simulate on the kernel."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest

from companion.core import model as m
from companion.core.params import (
    LqrParams,
    MotorParams,
    QuadParams,
    RoverParams,
    TetherParams,
    WindParams,
    WorldParams,
    stack,
)
from sitl import autopilot, fastworld, quad, world

DT = WorldParams().physics_dt_s
N_1S = round(1.0 / DT)
TOL = 1e-12


def _reference_and_kernel(wm: world.WorldModel, x0: np.ndarray, u: world.Inputs,
                          n: int = N_1S) -> tuple[np.ndarray, np.ndarray]:
    """Trajectories ``(n + 1, batch, 23)`` from ``world.step`` (numpy) and from the kernel one
    step per call; also checks that one call of ``n`` steps lands on the same bits."""
    ref, ker = [x0], [x0]
    for _ in range(n):
        ref.append(world.step(ref[-1], u, DT, wm))
        ker.append(world.advance(wm, ker[-1], u, 1, DT))
    ref_a, ker_a = np.stack(ref), np.stack(ker)
    assert np.array_equal(fastworld.advance(fastworld.pack(wm), x0, u, n, DT), ker_a[-1])
    return ref_a, ker_a


def _assert_close(ref: np.ndarray, ker: np.ndarray) -> float:
    err = np.abs(ref - ker).max(axis=(0, 1))     # per state
    print(f"\nmax |kernel - numpy| over the run: {err.max():.3g} "
          f"(bit-equal states: {np.mean(ref == ker):.1%})")
    assert np.all(np.isfinite(ker))
    assert np.all(err <= TOL), {i: float(e) for i, e in enumerate(err) if e > TOL}
    return float(err.max())


def _tethered(params: WorldParams, batch: int = 1, quad_pos=(0.0, 0.0, 6.2),
              rover_cmd=(0.1, 0.2)):
    """Taut and moving: the rover circles under a quad holding an offset setpoint."""
    wm = world.build(params)
    x0 = world.initial_state(wm, batch, np.array([quad_pos]))
    u = world.hold_inputs(x0, wm)
    sp = u.setpoint.copy()
    sp[:, :3] = np.asarray(quad_pos) + np.array([0.5, 0.3, 0.1])
    return wm, x0, dataclasses.replace(u, setpoint=sp,
                                       rover_cmd=np.tile(rover_cmd, (batch, 1)))


def _tension(wm, xs):
    return np.linalg.norm(np.stack([world.tether_force_on_quad_n(x, wm) for x in xs]), axis=-1)


def test_a_hover_with_slack_tether():
    wm = world.build(WorldParams())
    x0 = world.initial_state(wm, 1, np.array([[0.0, 0.0, 2.0]]))
    u = world.hold_inputs(x0, wm)
    x0 = x0.copy()
    x0[0, [m.X, m.Y, m.PHI, m.THETA, m.PSI]] += [0.05, -0.03, 0.02, -0.01, 0.02]
    ref, ker = _reference_and_kernel(wm, x0, u)
    assert np.all(_tension(wm, ref) == 0.0)
    _assert_close(ref, ker)


def test_b_taut_moving_tether_rover_circling():
    wm, x0, u = _tethered(WorldParams())
    ref, ker = _reference_and_kernel(wm, x0, u)
    assert np.all(_tension(wm, ref[1:]) > 0.0)
    assert np.ptp(ref[:, 0, world.ROVER.start + 2]) > 0.1     # the rover turns
    _assert_close(ref, ker)


def test_c_drag_and_wind():
    params = WorldParams(quad=QuadParams(aero_drag_n_s2_m2=0.05),
                         wind=WindParams(steady_x_m_s=2.0))
    wm, x0, u = _tethered(params)
    assert wm.drag_on
    u = dataclasses.replace(u, wind_m_s=np.array([[2.0, -1.0, 0.3]]))
    ref, ker = _reference_and_kernel(wm, x0, u)
    still = _reference_and_kernel(wm, x0, dataclasses.replace(u, wind_m_s=np.zeros((1, 3))))[0]
    assert np.abs(ref[-1, 0, m.POS] - still[-1, 0, m.POS]).max() > 1e-3   # the wind acts
    _assert_close(ref, ker)


def test_d_rover_feels_pull():
    params = WorldParams(tether=TetherParams(rover_feels_pull=True))
    wm, x0, u = _tethered(params, quad_pos=(3.0, 0.0, 6.0), rover_cmd=(0.2, 0.1))
    ref, ker = _reference_and_kernel(wm, x0, u)
    free = _reference_and_kernel(world.build(WorldParams()), x0, u)[0]
    rv = world.ROVER.start + 3
    assert abs(ref[-1, 0, rv] - free[-1, 0, rv]) > 1e-3      # the pull acts on the rover
    _assert_close(ref, ker)


def _sixteen_sets() -> list[WorldParams]:
    rng = np.random.default_rng(11)
    return [WorldParams(
        quad=QuadParams(mass_kg=float(rng.uniform(0.8, 1.3)),
                        inertia_z_kg_m2=float(rng.uniform(0.1, 0.2)),
                        arm_length_m=float(rng.uniform(0.25, 0.4)),
                        aero_drag_n_s2_m2=float(rng.uniform(0.0, 0.1))),
        motor=MotorParams(time_constant_s=float(rng.uniform(0.01, 0.04)),
                          max_speed_rad_s=float(rng.uniform(70.0, 90.0))),
        lqr=LqrParams(q_scale=float(rng.uniform(0.5, 2.0))),
        rover=RoverParams(speed_gain_1_s=float(rng.uniform(1.0, 3.0)),
                          half_track_m=float(rng.uniform(0.15, 0.3))),
        tether=TetherParams(stiffness_n_m=float(rng.uniform(15.0, 35.0)),
                            rest_length_m=float(rng.uniform(5.8, 6.1))))
        for _ in range(16)]


def _sixteen_inputs(wm: world.WorldModel, batch: int, rows: slice = slice(None)):
    rng = np.random.default_rng(12)
    pos = np.column_stack([rng.uniform(-1, 1, 16), rng.uniform(-1, 1, 16),
                           rng.uniform(5.9, 6.4, 16)])[rows]
    x0 = world.initial_state(wm, batch, pos)
    u = world.hold_inputs(x0, wm)
    sp = u.setpoint.copy()
    sp[:, :3] += rng.uniform(-0.5, 0.5, (16, 3))[rows]
    sp[:, 6] += rng.uniform(-4.0, 4.0, 16)[rows]
    cmd = np.column_stack([rng.uniform(-0.5, 0.5, 16), rng.uniform(-0.5, 0.5, 16)])[rows]
    wind = np.column_stack([rng.uniform(-2, 2, 16), rng.uniform(-2, 2, 16),
                            np.zeros(16)])[rows]
    return x0, dataclasses.replace(u, setpoint=sp, rover_cmd=cmd, wind_m_s=wind)


def test_e_batch_of_16_with_different_parameters():
    sets = _sixteen_sets()
    wm = world.build(stack(sets))
    x0, u = _sixteen_inputs(wm, 16)
    ref, ker = _reference_and_kernel(wm, x0, u)
    _assert_close(ref, ker)
    # a batch of 16 gives the bits of 16 single runs
    for i, ps in enumerate(sets):
        wmi = world.build(ps)
        x0i, ui = _sixteen_inputs(wmi, 1, slice(i, i + 1))
        np.testing.assert_array_equal(x0i[0], x0[i])
        xi = world.advance(wmi, x0i, ui, N_1S, DT)
        assert np.array_equal(xi[0], ker[-1, i]), i


def test_batch_with_shared_parameters_equals_single_runs_bit_for_bit():
    """Parameters of batch size 1 broadcast over a batch of states."""
    wm = world.build(WorldParams(quad=QuadParams(aero_drag_n_s2_m2=0.05)))
    x0, u = _sixteen_inputs(wm, 16)
    assert fastworld.pack(wm).params.shape[0] == 1
    xb = world.advance(wm, x0, u, N_1S, DT)
    for i in range(16):
        ui = world.Inputs(u.setpoint[i:i + 1], u.rover_cmd[i:i + 1], u.wind_m_s[i:i + 1])
        assert np.array_equal(world.advance(wm, x0[i:i + 1], ui, N_1S, DT)[0], xb[i]), i


def test_f_saturation_active():
    """A 10 m / 15 m / 5 rad setpoint step: the commanded ω² leaves [ω_min², ω_max²] and the
    mixer desaturates; the yaw error starts beyond π, so the wrap acts too."""
    wm = world.build(WorldParams())
    x0 = world.initial_state(wm, 1, np.array([[0.0, 0.0, 6.0]]))
    u = world.hold_inputs(x0, wm)
    sp = u.setpoint.copy()
    sp[0, :3] += [10.0, -4.0, 15.0]
    sp[0, 6] += 5.0
    u = dataclasses.replace(u, setpoint=sp)
    ref, ker = _reference_and_kernel(wm, x0, u)
    p = wm.params
    lo, hi = float(p.motor.min_speed_rad_s) ** 2, float(p.motor.max_speed_rad_s) ** 2
    sat = 0
    for xk in ref:
        wrench = autopilot.wrench_command(xk[:, :12], xk[:, world.INTEG], sp, wm.gains, p.quad)
        w2 = quad.apply_rowwise(wm.mixer_inv, wrench)
        sat += int(np.any(w2 > hi) or np.any(w2 < lo))
    assert sat > N_1S // 4, sat
    assert ref[:, 0, quad.OMEGA].max() > 0.99 * float(p.motor.max_speed_rad_s)
    _assert_close(ref, ker)


def test_yaw_wrap_atan2_form_agrees_with_angle_of_exp():
    rng = np.random.default_rng(5)
    e = np.concatenate([rng.uniform(-50.0, 50.0, 20000), rng.uniform(-4.0, 4.0, 20000),
                        [0.0, -0.0, math.pi, -math.pi, 2 * math.pi, 3 * math.pi, 1e-300]])
    ref = np.angle(np.exp(1j * e))
    ours = np.array([fastworld.wrap_angle(float(v)) for v in e])
    # numpy's arctan2 (SIMD) and the C library's atan2 round differently on some inputs
    assert np.abs(ours - ref).max() <= 2.0 * np.spacing(math.pi)
    assert np.all(np.abs(ours) <= math.pi)


def test_advance_is_pure_and_checks_shapes():
    wm, x0, u = _tethered(WorldParams())
    x_keep, sp_keep = x0.copy(), u.setpoint.copy()
    x1 = world.advance(wm, x0, u, 10, DT)
    assert np.array_equal(x0, x_keep) and np.array_equal(u.setpoint, sp_keep)
    assert x1 is not x0 and not np.array_equal(x1, x0)
    assert np.array_equal(world.advance(wm, x0, u, 0, DT), x0)
    with pytest.raises(ValueError, match="batch"):
        world.advance(world.build(stack(_sixteen_sets()[:2])), np.tile(x0, (3, 1)),
                      world.hold_inputs(np.tile(x0, (3, 1)), wm), 1, DT)
    with pytest.raises(ValueError, match="setpoint"):
        world.advance(wm, x0, dataclasses.replace(u, setpoint=np.zeros((1, 6))), 1, DT)


def test_import_compiles_nothing():
    code = ("import sys; import sitl.world, sitl.fastworld; "
            "print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "False"


def _simulate_reference(wm, x0, u, duration_s, record_every=1, rng=None):
    """world.simulate as it was before the kernel: one world.step per physics step."""
    n_steps = round(duration_s / DT)
    x = np.array(x0, dtype=float)
    ts, xs = [0.0], [x.copy()]
    gust = np.zeros((x.shape[0], 2))
    for k in range(1, n_steps + 1):
        uk = u
        if wm.params.wind.enabled:
            gust = world.wind_step(gust, DT, wm, rng)
            uk = dataclasses.replace(u, wind_m_s=world.wind_vector(gust, wm))
        x = world.step(x, uk, DT, wm)
        if k % record_every == 0:
            ts.append(k * DT)
            xs.append(x.copy())
    return np.asarray(ts), np.stack(xs)


@pytest.mark.parametrize("windy", [False, True])
def test_simulate_on_the_kernel_matches_the_step_loop(windy):
    params = (WorldParams(quad=QuadParams(aero_drag_n_s2_m2=0.05),
                          wind=WindParams(steady_x_m_s=2.0, gust_std_m_s=1.0))
              if windy else WorldParams())
    wm, x0, u = _tethered(params, batch=2)
    rng = (lambda: np.random.default_rng(3)) if windy else (lambda: None)
    t_ref, x_ref = _simulate_reference(wm, x0, u, 1.0, record_every=7, rng=rng())
    t, xs = world.simulate(wm, x0, u, 1.0, record_every=7, rng=rng())
    np.testing.assert_array_equal(t, t_ref)
    assert xs.shape == x_ref.shape
    _assert_close(x_ref, xs)
