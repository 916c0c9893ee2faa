"""The simulated world against oracles: equilibrium, the linearised closed loop (python-control),
step tracking, the tether law, the rover's analytic arc, batch ≡ single runs, determinism and the
integrator's step-size error."""

from __future__ import annotations

import dataclasses

import control
import numpy as np
import pytest

from companion.core import model as m
from companion.core.params import (
    ParameterError,
    QuadParams,
    RoverParams,
    TetherParams,
    WindParams,
    WorldParams,
    stack,
    tether_stiffness_n_m,
)
from sitl import autopilot, quad, rover, tether, world

SLACK_ALT_M = 2.0   # below the 6 m rest length: the tether is slack


def _hover_world(params: WorldParams | None = None, batch: int = 1):
    wm = world.build(params or WorldParams())
    x0 = world.initial_state(wm, batch, np.array([[0.0, 0.0, SLACK_ALT_M]]))
    return wm, x0, world.hold_inputs(x0, wm)


def test_hover_holds_with_slack_tether():
    wm, x0, u = _hover_world()
    assert np.all(world.tether_force_on_quad_n(x0, wm) == 0.0)
    _, xs = world.simulate(wm, x0, u, 10.0, record_every=25)
    drift = np.abs(xs[:, 0, m.POS] - x0[0, m.POS]).max()
    assert drift < 1e-6, drift


def test_controllability_rank_12():
    a, b_m, _ = m.hover_linearisation(QuadParams())
    assert np.linalg.matrix_rank(control.ctrb(a, b_m)) == 12   # eq. 18


def test_hover_linearisation_matches_numerical_jacobian():
    """A and B of eqs. 12–17 equal central differences of the nonlinear eqs. 1–6 at hover."""
    p = QuadParams()
    a, b_m, b_d = m.hover_linearisation(p)
    mixer = quad.mixer_matrix(p)
    minv = np.linalg.inv(mixer)

    def f(x12, u_m, f_d):
        x = np.zeros((1, quad.N_QUAD))
        x[0, :12] = x12
        omega = np.sqrt(minv[0] @ u_m)       # rotors already at the wrench (no motor lag)
        x[0, quad.OMEGA] = omega
        return quad.rhs(x, omega[None], f_d[None], p, dataclasses.replace(
            WorldParams().motor), mixer)[0, :12]

    u0 = np.array([float(p.hover_thrust_n), 0, 0, 0])
    h = 1e-6
    jac_x = np.column_stack([(f(h * e, u0, np.zeros(3)) - f(-h * e, u0, np.zeros(3))) / (2 * h)
                             for e in np.eye(12)])
    jac_u = np.column_stack([(f(np.zeros(12), u0 + h * e, np.zeros(3))
                              - f(np.zeros(12), u0 - h * e, np.zeros(3))) / (2 * h)
                             for e in np.eye(4)])
    jac_d = np.column_stack([(f(np.zeros(12), u0, h * e) - f(np.zeros(12), u0, -h * e)) / (2 * h)
                             for e in np.eye(3)])
    np.testing.assert_allclose(jac_x, a, atol=1e-6)
    np.testing.assert_allclose(jac_u, b_m, atol=1e-6)
    np.testing.assert_allclose(jac_d, b_d, atol=1e-6)


def _linear_closed_loop(params: WorldParams) -> control.StateSpace:
    """Oracle: hover linearisation + first-order rotor lag on each wrench channel + LQR-I.

    Near hover, ω̇ = (ω_c − ω)/τ gives d(ω²)/dt ≈ (ω_c² − ω²)/τ, and the wrench is linear in
    ω², so each wrench channel is a first-order lag of the commanded one. States:
    [δx (12), δU (4), ξ (3)].
    """
    a, b_m, _ = m.hover_linearisation(params.quad)
    c = m.position_output_matrix()
    k = autopilot.design(params.quad, params.lqr).k[0]
    kx, ki = k[:, :12], k[:, 12:]
    tau = float(params.motor.time_constant_s)
    acl = np.zeros((19, 19))
    acl[:12, :12] = a
    acl[:12, 12:16] = b_m
    acl[12:16, :12] = -kx / tau
    acl[12:16, 12:16] = -np.eye(4) / tau
    acl[12:16, 16:19] = -ki / tau
    acl[16:19, :12] = -c
    return control.ss(acl, np.zeros((19, 1)), np.eye(19), np.zeros((19, 1)))


def _nonlinear_vs_linear(dx0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    params = WorldParams()
    wm, x0, u = _hover_world(params)
    x0 = x0.copy()
    x0[0, :12] += dx0
    t, xs = world.simulate(wm, x0, u, 10.0)
    nl = xs[:, 0, :12].copy()
    nl[:, m.Z] -= SLACK_ALT_M
    lin = control.initial_response(_linear_closed_loop(params), T=t,
                                   X0=np.concatenate([dx0, np.zeros(7)])).states[:12]
    return nl, np.asarray(lin).T


@pytest.mark.parametrize(("state", "amplitude"), [
    (m.X, 0.05), (m.Y, 0.05), (m.Z, 0.05), (m.PHI, 0.02), (m.THETA, 0.02), (m.PSI, 0.02)])
def test_nonlinear_matches_linearised_closed_loop_within_1pct(state, amplitude):
    """A 0.05 m or 0.02 rad perturbation of one state: every state the linear closed loop moves
    follows it within 1 % of that state's peak over 10 s. The states it leaves at rest move only
    by second-order cross-coupling (chiefly yaw, through the rotor-speed lag: ω², not ω, sets
    the torques, and d = 0.001 makes yaw the most sensitive axis); they stay below 5 mm, 5 mrad,
    5 mm/s or 5 mrad/s."""
    dx0 = np.zeros(12)
    dx0[state] = amplitude
    nl, lin = _nonlinear_vs_linear(dx0)
    for i in range(12):
        scale = np.abs(lin[:, i]).max()
        err = np.abs(nl[:, i] - lin[:, i]).max()
        if scale > 1e-9:
            assert err <= 0.01 * scale, (i, err, scale)
        else:
            assert err <= 5e-3, (i, err)


def test_combined_perturbation_report():
    """All six perturbed at once. The products of small angles in eqs. 4–6 (e.g. sinΘ·sinΨ in
    ÿ, 2 % of the Θ term at Ψ = 0.02 rad) are then first-order-sized relative to the smaller
    responses, so the per-state agreement is a few per cent on the position and attitude states;
    we report it and bound it at 2 % of the position peak."""
    dx0 = np.zeros(12)
    dx0[[m.X, m.Y, m.Z]] = 0.05
    dx0[[m.PHI, m.THETA, m.PSI]] = 0.02
    nl, lin = _nonlinear_vs_linear(dx0)
    rel = {i: np.abs(nl[:, i] - lin[:, i]).max() / np.abs(lin[:, i]).max() for i in range(12)}
    print("\ncombined perturbation, max |nonlinear − linear| / peak, per state [%]: "
          + " ".join(f"{100 * v:.2f}" for v in rel.values()))
    for i in m.POS:
        assert rel[i] < 0.02, (i, rel[i])


def _step_info(t, y, final):
    y = y / final
    t10, t90 = t[np.argmax(y >= 0.1)], t[np.argmax(y >= 0.9)]
    return t90 - t10, 100.0 * (y.max() - 1.0)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_lqr_i_tracks_1m_steps_without_steady_state_error(axis):
    wm, x0, u = _hover_world()
    sp = u.setpoint.copy()
    sp[0, axis] += 1.0
    t, xs = world.simulate(wm, x0, dataclasses.replace(u, setpoint=sp), 40.0, record_every=5)
    y = xs[:, 0, m.POS[axis]] - x0[0, m.POS[axis]]
    assert abs(y[-1] - 1.0) < 1e-3
    assert np.abs(y[t > 30.0] - 1.0).max() < 1e-3      # settled: < 1 mm
    rise, overshoot = _step_info(t, y, 1.0)
    print(f"\n{'xyz'[axis]} step 1 m: rise time (10-90 %) {rise:.2f} s, "
          f"overshoot {overshoot:.1f} %")


def test_lqr_i_flies_at_any_heading():
    """A 90° yaw step with a 1 m x step: the heading-frame errors keep the loop the same at
    any heading, so it settles at both, with no steady-state error."""
    wm, x0, u = _hover_world()
    sp = u.setpoint.copy()
    sp[0, autopilot.SP_YAW] = np.pi / 2
    sp[0, 0] += 1.0
    _, xs = world.simulate(wm, x0, dataclasses.replace(u, setpoint=sp), 40.0, record_every=25)
    final = xs[-1, 0]
    assert abs(final[m.PSI] - np.pi / 2) < 1e-4
    assert np.abs(final[m.POS] - (x0[0, m.POS] + [1.0, 0.0, 0.0])).max() < 1e-3


def test_tether_law():
    p = TetherParams()
    assert abs(float(p.stiffness_n_m) - 25.4) < 0.05          # §3.1: k_c = E A / l_c
    assert tether_stiffness_n_m() == pytest.approx(194.10e6 * np.pi * 0.25e-6 / 6.0, rel=1e-12)
    rng = np.random.default_rng(1)
    rover_pt = rng.normal(size=(200, 3))
    dirs = rng.normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    lengths = rng.uniform(0.5, 9.0, size=200)
    quad_pt = rover_pt + dirs * lengths[:, None]
    f = tether.force_on_quad_n(quad_pt, rover_pt, p)
    taut = lengths >= p.rest_length_m
    assert np.all(f[~taut] == 0.0)
    expected = -(float(p.stiffness_n_m) * (lengths - 6.0))[:, None] * dirs
    np.testing.assert_allclose(f[taut], expected[taut], rtol=0, atol=1e-12)
    # equal and opposite: the rover is pulled towards the quad with the negated force
    f_rev = tether.force_on_quad_n(rover_pt, quad_pt, p)   # the same line seen from the rover
    np.testing.assert_allclose(f_rev, -f, rtol=0, atol=1e-12)


def test_rover_feels_opposite_pull_when_enabled():
    params = WorldParams(tether=TetherParams(rover_feels_pull=True))
    wm = world.build(params)
    x = world.initial_state(wm, 1, np.array([[3.0, 0.0, 6.0]]))  # 6.708 m: taut, pulls +x
    f_quad = world.tether_force_on_quad_n(x, wm)
    dx = world.rhs(x, world.hold_inputs(x, wm), wm)
    expected_dv = -f_quad[0, 0] / float(params.rover.mass_kg)   # rover faces +x
    assert dx[0, world.ROVER.start + rover.RV] == pytest.approx(expected_dv, rel=1e-12)
    assert expected_dv > 0


def test_rover_constant_command_gives_analytic_arc():
    p = RoverParams()
    v, w = 0.8, 0.3
    wm = world.build(WorldParams(rover=p))
    x0 = world.initial_state(wm, 1, np.array([[0.0, 0.0, SLACK_ALT_M]]),
                             rover_pose=np.array([[1.0, -2.0, 0.4]]))
    x0[0, world.ROVER.start + rover.RV] = v     # already at speed: V̇ = 2(V − V) = 0
    u = dataclasses.replace(world.hold_inputs(x0, wm), rover_cmd=np.array([[v, w]]))
    t, xs = world.simulate(wm, x0, u, 20.0, record_every=10)
    th0 = 0.4
    th = th0 + w * t
    x_exp = 1.0 + v / w * (np.sin(th) - np.sin(th0))
    y_exp = -2.0 - v / w * (np.cos(th) - np.cos(th0))
    r = xs[:, 0, world.ROVER]
    assert np.abs(r[:, rover.RX] - x_exp).max() < 1e-6
    assert np.abs(r[:, rover.RY] - y_exp).max() < 1e-6


def _tethered_case(params: WorldParams, batch: int):
    """A taut, moving case: the rover circles under a quad holding an offset setpoint."""
    wm = world.build(params)
    x0 = world.initial_state(wm, batch, np.array([[0.0, 0.0, 6.2]]))
    u = world.hold_inputs(x0, wm)
    sp = u.setpoint.copy()
    sp[:, :3] = [0.5, 0.3, 6.3]
    return wm, x0, dataclasses.replace(u, setpoint=sp,
                                       rover_cmd=np.tile([0.1, 0.2], (batch, 1)))


def test_batch_of_64_equals_64_single_runs():
    rng = np.random.default_rng(7)
    sets = [WorldParams(quad=QuadParams(mass_kg=float(rng.uniform(0.8, 1.3))),
                        tether=TetherParams(stiffness_n_m=float(rng.uniform(15, 35))),
                        rover=RoverParams(speed_gain_1_s=float(rng.uniform(1, 3))))
            for _ in range(64)]
    batched = stack(sets)
    wm, x0, u = _tethered_case(batched, 64)
    _, xs_b = world.simulate(wm, x0, u, 1.0, record_every=250)
    for i, ps in enumerate(sets):
        wmi, x0i, ui = _tethered_case(ps, 1)
        _, xs_i = world.simulate(wmi, x0i, ui, 1.0, record_every=250)
        np.testing.assert_allclose(xs_b[:, i], xs_i[:, 0], rtol=0, atol=1e-12)


def test_same_seed_bit_identical_and_different_seed_differs():
    params = WorldParams(quad=QuadParams(aero_drag_n_s2_m2=0.05),
                         wind=WindParams(steady_x_m_s=2.0, gust_std_m_s=1.0))

    def run(seed):
        wm, x0, u = _tethered_case(params, 2)
        return world.simulate(wm, x0, u, 2.0, record_every=50,
                              rng=np.random.default_rng(seed))[1]

    a, b, c = run(3), run(3), run(4)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_step_halving_changes_60s_trajectory_by_less_than_1mm():
    def run(dt):
        wm, x0, u = _tethered_case(WorldParams(physics_dt_s=dt), 1)
        return world.simulate(wm, x0, u, 60.0, record_every=round(0.1 / dt))[1]

    coarse, fine = run(WorldParams().physics_dt_s), run(WorldParams().physics_dt_s / 2)
    pos = [*m.POS, *world.ROVER_XY]
    diff = np.abs(coarse[:, 0, pos] - fine[:, 0, pos]).max()
    print(f"\nstep halving 60 s: max position change {diff * 1e3:.4f} mm")
    assert diff < 1e-3


def test_impossible_parameters_are_refused():
    with pytest.raises(ParameterError, match="mass_kg"):
        QuadParams(mass_kg=-1.0)
    with pytest.raises(ParameterError, match="finite"):
        TetherParams(stiffness_n_m=float("nan"))
    with pytest.raises(ParameterError, match="min_speed"):
        WorldParams(motor=dataclasses.replace(WorldParams().motor, min_speed_rad_s=100.0))
    with pytest.raises(ParameterError, match="drag"):
        WorldParams(wind=WindParams(steady_x_m_s=3.0))
    with pytest.raises(ParameterError, match="mass_kg"):   # one bad element of a batch
        QuadParams(mass_kg=np.array([1.0, 0.0]))
