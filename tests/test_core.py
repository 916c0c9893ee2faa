"""The companion's control core against oracles: the ESO on the nonlinear plant, the leader
estimators on known geometry and against filterpy, the admittance against its analytic
solution, bumpless handover, and the in-process closed loop."""

from __future__ import annotations

import dataclasses

import control
import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from companion import scenario
from companion.core import admittance, eso, estimators, roles
from companion.core import core as cc
from companion.core import model as m
from companion.core.params import (
    AdmittanceParams,
    ParameterError,
    QuadParams,
    SensorNoiseParams,
    TetherParams,
    WorldParams,
    stack,
)
from companion.core.telemetry import QuadTelemetry, RoverOdometry
from sitl import loop, metrics, sense, world

DT = 0.02


def _eso_run(force_n, params=None, ep=None, seconds=2.0, seed=0):
    """Hover with a slack tether; a constant external force from t = 0; the ESO at 50 Hz."""
    params = params or WorldParams()
    wm = world.build(params)
    ep = ep or eso.EsoParams()
    d = eso.design(params.quad, ep, DT)
    batch = force_n.shape[0]
    x = world.initial_state(wm, batch, np.array([[0.0, 0.0, 2.0]]))
    u = dataclasses.replace(world.hold_inputs(x, wm), extra_force_n=force_n)
    noise = loop.NoiseStream([seed] * batch, loop.N_NOISE_QUAD) if params.noise.enabled else None

    def measure():
        tel = sense.quad_telemetry(x, u.setpoint, wm, None if noise is None else noise.next())
        return tel, eso.measurement(tel.att_rad, tel.rates_rad_s, tel.pos_m, tel.vel_m_s)

    tel, y = measure()
    xh = eso.initial_estimate(y)
    up = eso.input_vector(tel.att_rad, tel.thrust_norm, params.quad, ep, ep.model)
    out = []
    for _ in range(round(seconds / DT)):
        for _ in range(round(DT / params.physics_dt_s)):
            x = world.step(x, u, params.physics_dt_s, wm)
        tel, y = measure()
        xh = eso.step(xh, up, y, d)
        up = eso.input_vector(tel.att_rad, tel.thrust_norm, params.quad, ep, ep.model)
        out.append(eso.force_estimate_n(xh))
    return np.stack(out)   # (n, batch, 3)


def test_eso_model_observable_rank_15():
    for model in ("measured_attitude", "paper_linear"):
        a, _, c = eso.continuous_model(QuadParams(), model)
        assert np.linalg.matrix_rank(control.obsv(a, c)) == 15   # eq. 34


def test_eso_estimates_a_constant_force_within_2pct_after_1s_each_axis():
    force = np.diag([1.5, -2.0, 1.0])            # one axis per batch element [N]
    est = _eso_run(force)
    at_1s = est[round(1.0 / DT) - 1]
    for i in range(3):
        rel = abs(at_1s[i, i] - force[i, i]) / abs(force[i, i])
        assert rel < 0.02, (i, rel)
        off_axis = np.delete(at_1s[i], i)
        assert np.abs(off_axis).max() < 0.02 * abs(force[i, i])


def test_eso_paper_linear_option_is_worse_than_measured_attitude():
    force = np.array([[0.0, -2.0, 0.0]])
    lin = _eso_run(force, ep=eso.EsoParams(model="paper_linear"))[-1, 0, 1]
    meas = _eso_run(force)[-1, 0, 1]
    assert abs(meas + 2.0) < abs(lin + 2.0)
    print(f"\nESO 2 s after a −2 N y step: measured_attitude {meas:.4f} N, "
          f"paper_linear {lin:.4f} N")


def test_eso_noise_std_reported():
    params = WorldParams(noise=SensorNoiseParams(attitude_rad=0.005, rate_rad_s=0.01,
                                                 position_m=0.02, velocity_m_s=0.05,
                                                 thrust_frac=0.01))
    force = np.array([[1.0, 0.0, 0.0]])
    est = _eso_run(force, params=params, seconds=6.0, seed=11)
    tail = est[int(2.0 / DT):, 0]
    std = tail.std(axis=0)
    mean = tail.mean(axis=0)
    print(f"\nESO with sensor noise (att 5 mrad, pos 2 cm, vel 5 cm/s, thrust 1 %): "
          f"steady mean {np.round(mean, 3)} N, std {np.round(std, 3)} N")
    assert abs(mean[0] - 1.0) < 0.1
    assert np.all(std < 1.0)


def test_geometric_estimator_recovers_leader_to_1e9():
    tp = TetherParams()
    rng = np.random.default_rng(5)
    follower = rng.normal(size=(50, 3))
    dirs = rng.normal(size=(50, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    lengths = float(tp.rest_length_m) + rng.uniform(0.01, 1.0, size=50)
    leader = follower + dirs * lengths[:, None]
    tension = float(tp.stiffness_n_m) * (lengths - float(tp.rest_length_m))
    force_on_follower = tension[:, None] * dirs     # pulled towards the leader
    est = estimators.position_geometric(force_on_follower, follower, tp, 1e-9)
    assert np.abs(est - leader).max() < 1e-9
    # eq. 48 reads the same geometry as a 1-D spring: it is off unless the tether is horizontal
    eq48 = estimators.position_eq48(force_on_follower, follower, tp)
    assert np.abs(eq48 - leader[:, :2]).max() > 0.1


def test_batched_kalman_equals_filterpy_and_converges_on_constant_velocity():
    ep = estimators.EstimatorParams(kind="kalman")
    v_true = np.array([0.4, -0.25])
    n = 200
    t = np.arange(1, n + 1) * DT
    rng = np.random.default_rng(2)
    meas = (np.array([1.0, 2.0]) + t[:, None] * v_true)[:, None, :] + \
        0.05 * rng.standard_normal((n, 3, 2))
    st = estimators.reset(np.tile([1.0, 2.0], (3, 1)), ep)
    vel = []
    for k in range(n):
        st, _, v = estimators.step(st, meas[k], ep, DT)
        vel.append(v)
    vel = np.stack(vel)
    # oracle: filterpy's KalmanFilter, one axis of batch element 1
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x = np.array([[2.0], [0.0]])
    kf.F = np.array([[1.0, DT], [0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0]])
    kf.R = np.array([[ep.kalman_meas_std_m ** 2]])
    kf.Q = estimators.process_noise(ep, DT)
    kf.P = np.diag([ep.kalman_meas_std_m ** 2, ep.kalman_init_vel_std_m_s ** 2])
    ref = []
    for k in range(n):
        kf.predict()
        kf.update(meas[k, 1, 1])
        ref.append(kf.x[1, 0])
    np.testing.assert_allclose(vel[:, 1, 1], ref, rtol=0, atol=1e-12)
    late = vel[t >= 3.0]
    rel_rms = np.sqrt(np.mean((late - v_true) ** 2, axis=(0, 1))) / np.abs(v_true)
    print(f"\nKalman leader velocity with 5 cm position noise: RMS error after 3 s "
          f"{np.round(100 * rel_rms, 1)} % of the true velocity per axis")
    assert np.all(rel_rms < 0.15)


def test_kalman_noise_free_converges_within_2pct_in_stated_time():
    ep = estimators.EstimatorParams(kind="kalman")
    v_true = np.array([[0.3, 0.1]])
    st = estimators.reset(np.zeros((1, 2)), ep)
    for k in range(1, int(2.0 / DT) + 1):
        st, _, v = estimators.step(st, v_true * k * DT, ep, DT)
    assert np.all(np.abs(v - v_true) <= 0.02 * np.abs(v_true))   # within 2 % by t = 2 s


def _analytic_step(t, m_v, b_v, k_v, f):
    """R(t) for m R̈ + b Ṙ + k R = F, R(0) = Ṙ(0) = 0 (underdamped, overdamped, k = 0)."""
    if k_v == 0.0:
        tau = m_v / b_v
        return f / b_v * (t - tau * (1.0 - np.exp(-t / tau)))
    wn = np.sqrt(k_v / m_v)
    zeta = b_v / (2.0 * np.sqrt(k_v * m_v))
    r_inf = f / k_v
    if zeta < 1.0:
        wd = wn * np.sqrt(1.0 - zeta ** 2)
        return r_inf * (1.0 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta * wn / wd
                                                         * np.sin(wd * t)))
    s1 = -wn * (zeta - np.sqrt(zeta ** 2 - 1.0))
    s2 = -wn * (zeta + np.sqrt(zeta ** 2 - 1.0))
    return r_inf * (1.0 + (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s1 - s2))


@pytest.mark.parametrize(("m_v", "b_v", "k_v"), [(1.0, 0.8, 4.0), (0.1, 3.0, 0.0002),
                                                   (5.0, 15.0, 2.0), (2.0, 3.0, 0.0)])
def test_admittance_step_equals_analytic_second_order(m_v, b_v, k_v):
    f = 2.0
    p = AdmittanceParams(mass_kg=m_v, damping_n_s_m=b_v, stiffness_n_m=k_v)
    d = admittance.design(p, DT)
    s = admittance.reset(np.zeros((1, 2)), np.zeros((1, 2)))
    rs = []
    for _ in range(500):
        s = admittance.step(s, np.array([[f, -f]]), np.zeros((1, 2)), d)
        rs.append(admittance.reference(s)[0][0])
    rs = np.stack(rs)
    t = np.arange(1, 501) * DT
    expected = _analytic_step(t, m_v, b_v, k_v, f)
    assert np.abs(rs[:, 0] - expected).max() < 1e-6
    assert np.abs(rs[:, 1] + expected).max() < 1e-6


def test_admittance_discretisation_equals_python_control_c2d():
    p = AdmittanceParams(mass_kg=5.0, damping_n_s_m=15.0, stiffness_n_m=0.002)
    phi, gamma = admittance.discretise(p, DT)
    a, b = admittance.continuous(p)
    ref = control.c2d(control.ss(a, b, np.eye(3), 0), DT, method="zoh")
    np.testing.assert_allclose(phi, ref.A, rtol=0, atol=1e-12)
    np.testing.assert_allclose(gamma, ref.B, rtol=0, atol=1e-12)


def test_admittance_speed_tends_to_force_over_damping():
    p = AdmittanceParams(mass_kg=5.0, damping_n_s_m=15.0, stiffness_n_m=1e-9)
    d = admittance.design(p, DT)
    s = admittance.reset(np.zeros((1, 2)), np.zeros((1, 2)))
    for _ in range(1000):
        s = admittance.step(s, np.array([[3.0, 0.0]]), np.zeros((1, 2)), d)
    assert admittance.reference(s)[1][0, 0] == pytest.approx(3.0 / 15.0, rel=1e-6)


def test_admittance_batch_of_parameters_equals_single():
    sets = [AdmittanceParams(mass_kg=mv, damping_n_s_m=cv) for mv, cv in
            [(5, 5), (10, 20), (25, 7)]]
    d = admittance.design(stack(sets), DT)
    s = admittance.reset(np.zeros((3, 2)), np.zeros((3, 2)))
    singles = [admittance.reset(np.zeros((1, 2)), np.zeros((1, 2))) for _ in sets]
    ds = [admittance.design(p, DT) for p in sets]
    for _ in range(50):
        s = admittance.step(s, np.ones((3, 2)), np.full((3, 2), 0.1), d)
        singles = [admittance.step(si, np.ones((1, 2)), np.full((1, 2), 0.1), di)
                   for si, di in zip(singles, ds, strict=True)]
    np.testing.assert_array_equal(s, np.concatenate(singles))


def _circle(**core_kw):
    sc = scenario.load("circle")
    return loop.run(sc, WorldParams(), cc.CoreParams(**core_kw))


def _switch_jumps(r: loop.LoopResult) -> np.ndarray:
    """Jump of the quad's horizontal setpoint at each role switch [m]: the first follower
    reference against the last leader setpoint."""
    k = np.flatnonzero(np.diff(r.role[:, 0]) != 0) + 1
    sp = r.quad_setpoint[:, 0, :2]
    return np.linalg.norm(sp[k] - sp[k - 1], axis=1)


@pytest.fixture(scope="module")
def circle_runs():
    return {v: _circle(variant=v) for v in ("with_velocity_estimation",
                                              "without_velocity_estimation")}


def test_circle_velocity_estimation_lowers_rms(circle_runs):
    rms = {}
    for v, r in circle_runs.items():
        lead, fol = r.leader_follower_xy()
        rms[v] = metrics.rms_error_m(lead[:, 0], fol[:, 0])[0]
    print(f"\ncircle 100 s in-process: RMS with velocity estimation "
          f"{rms['with_velocity_estimation']:.3f} m, without "
          f"{rms['without_velocity_estimation']:.3f} m")
    assert rms["with_velocity_estimation"] < rms["without_velocity_estimation"]


def test_bumpless_handover_jump_below_1mm_and_paper_option_jumps(circle_runs):
    bumpless = _switch_jumps(circle_runs["without_velocity_estimation"])
    paper = _switch_jumps(_circle(variant="without_velocity_estimation", handover="paper"))
    print(f"\nquad setpoint jump at the 50 s switch: bumpless {bumpless.max() * 1e3:.3f} mm, "
          f"paper option {paper.max():.3f} m")
    assert bumpless.size == 1 and bumpless.max() < 1e-3
    assert paper.max() > 0.2   # the quad's reference jumps to where the rover's reference was


def test_core_sees_only_telemetry_shaped_inputs():
    """The loop hands the core CoreInputs made of telemetry types; with noise on, its quad
    position differs from the truth, and nothing in it carries the tether force."""
    sc = dataclasses.replace(scenario.load("circle"), duration_s=1.0)
    wp = WorldParams(noise=SensorNoiseParams(position_m=0.01))
    seen: list[cc.CoreInputs] = []
    r = loop.run(sc, wp, cc.CoreParams(), on_tick=lambda t, inp: seen.append(inp))
    assert {f.name for f in dataclasses.fields(cc.CoreInputs)} == {
        "quad", "rover", "role", "quad_mission", "hold_follower", "quad_samples"}
    for inp in seen:   # quad_samples: stamped telemetry, given by the companion over a link
        assert type(inp.quad) is QuadTelemetry and type(inp.rover) is RoverOdometry
        assert inp.quad_samples is None
    pos_in = np.stack([inp.quad.pos_m for inp in seen])
    assert not np.allclose(pos_in, r.quad_pos_m)     # noisy telemetry, not the truth
    assert np.abs(pos_in - r.quad_pos_m).max() < 0.1


def test_pure_step_equals_class():
    sc = dataclasses.replace(scenario.load("circle"), duration_s=0.5)
    inputs: list[cc.CoreInputs] = []
    loop.run(sc, WorldParams(), cc.CoreParams(), on_tick=lambda t, inp: inputs.append(inp))
    obj = cc.CompanionCore()
    d = cc.design(cc.CoreParams())
    state = cc.initial_state(d, inputs[0], 0.0)
    for k, inp in enumerate(inputs):
        a = obj.step(inp, k * DT)
        state, b = cc.step(state, inp, k * DT, d)
        np.testing.assert_array_equal(a.quad_setpoint, b.quad_setpoint)
        np.testing.assert_array_equal(a.rover_cmd, b.rover_cmd)


def test_roles_schedule_and_obstacles():
    assert roles.scheduled_role(49.99, [50.0], roles.QUAD_LEADS, 2).tolist() == [0, 0]
    assert roles.scheduled_role(50.0, [50.0], roles.QUAD_LEADS, 1).tolist() == [1]
    assert roles.scheduled_role(70.0, [50.0, 60.0], roles.QUAD_LEADS, 1).tolist() == [0]
    assert roles.obstacle_role(np.array([True, False])).tolist() == [1, 0]


def test_bad_core_parameters_refused():
    with pytest.raises(ParameterError, match="variant"):
        cc.CoreParams(variant="fast")  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="kind"):
        estimators.EstimatorParams(kind="magic")  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="model"):
        eso.EsoParams(model="x")  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="mass_kg"):
        AdmittanceParams(mass_kg=0.0)


def test_eso_state_layout_matches_model():
    assert eso.FORCE == slice(12, 15) and m.N_STATE == 12


def test_hold_follower_before_the_mission_then_a_continuous_start():
    """``hold_follower`` (the pre-mission phase of both loops): the rover follower gets zero
    velocity and its admittance reference is its odometry at every held tick, the quad's
    setpoint is the mission row at rest; on release the first reference is the held pose (no
    jump), and the rover's heading after a 20 s pre-roll is the one it started with (it
    drifted to the opposite heading when it followed the hovering quad's pulls)."""
    sc = dataclasses.replace(scenario.load("circle"), duration_s=2.0)
    wp, cp = WorldParams(), cc.CoreParams()
    seen: list[tuple[float, cc.CoreInputs]] = []
    r = loop.run(sc, wp, cp, pre_roll_s=20.0, on_tick=lambda t, inp: seen.append((t, inp)))
    held = [inp for _, inp in seen if inp.hold_follower]
    assert len(held) == 1000 and not seen[-1][1].hold_follower
    assert all(float(np.abs(inp.quad_mission[0, 3:6]).max()) == 0.0 for inp in held)
    d = cc.design(cp)
    st = cc.initial_state(d, held[0], -20.0)
    for k, inp in enumerate(held):
        st, out = cc.step(st, inp, -20.0 + 0.02 * k, d)
        assert np.all(out.rover_cmd == 0.0) and bool(out.rover_cmd_active[0])
        np.testing.assert_allclose(out.follower_ref_m, inp.rover.pos_m, atol=1e-12)
        np.testing.assert_array_equal(out.quad_setpoint, inp.quad_mission)
    first = next(inp for _, inp in seen if not inp.hold_follower)
    _, out = cc.step(st, first, 0.0, d)
    assert np.linalg.norm(out.follower_ref_m - held[-1].rover.pos_m) < 1e-2   # one tick of motion
    yaw0 = float(r.rover_yaw_rad.reshape(-1)[0])
    assert abs(yaw0) < 0.05, yaw0


def test_a_quad_that_leads_again_rejoins_its_path_without_a_step():
    """Quad leads → rover leads → quad leads again (obstacle-course style): at the hand-back
    the quad's setpoint continues from the last one sent and reaches its path after
    ``leader_rejoin_s``; with 0 (the paper) it steps onto the path at once."""
    base = dataclasses.replace(scenario.load("circle"), duration_s=40.0)
    rover_path = dataclasses.replace(base.rover_path, center_m=(0.0, 0.5))   # off the quad's
    sc = dataclasses.replace(base, rover_path=rover_path, roles=dataclasses.replace(
        base.roles, switch_times_s=(10.0, 20.0)))
    steps = {}
    for rejoin in (2.0, 0.0):
        r = loop.run(sc, WorldParams(), cc.CoreParams(leader_rejoin_s=rejoin))
        sp = r.quad_setpoint.reshape(len(r.quad_setpoint), -1)[:, :2]
        k = round(20.0 / 0.02)
        steps[rejoin] = float(np.linalg.norm(sp[k] - sp[k - 1]))
        path = r.quad_path_m.reshape(len(r.quad_path_m), -1)[:, :2]
        assert np.linalg.norm(sp[k + 150] - path[k + 150]) < 1e-9   # on the path after 3 s
        if rejoin:
            gap = float(np.linalg.norm(sp[k - 1] - path[k - 1]))
            assert gap > 0.1, gap                # the follower was off the path ...
    print(f"\nhand-back setpoint step: rejoin 2 s {1e3 * steps[2.0]:.1f} mm, paper "
          f"{1e3 * steps[0.0]:.0f} mm")
    assert steps[2.0] < 0.02 and steps[0.0] > 0.1  # ... and rejoins without the step


def _eso_samples(force_n, seconds=3.0):
    """The quad hovering under a constant force (as _eso_run): each control period's stamped
    samples (attitude, position, thrust) and the per-tick ESO's estimates."""
    params = WorldParams()
    wm = world.build(params)
    ep = eso.EsoParams()
    x = world.initial_state(wm, 1, np.array([[0.0, 0.0, 2.0]]))
    u = dataclasses.replace(world.hold_inputs(x, wm), extra_force_n=force_n)
    ticks = []
    for k in range(round(seconds / DT)):
        if k:
            for _ in range(round(DT / params.physics_dt_s)):
                x = world.step(x, u, params.physics_dt_s, wm)
        tel = sense.quad_telemetry(x, u.setpoint, wm, None)
        ms = 20 * k
        ticks.append((tel, (eso.Sample(ms, "thrust", tel.thrust_norm.copy()),
                            eso.Sample(ms, "attitude", np.concatenate([tel.att_rad[0],
                                                                       tel.rates_rad_s[0]])),
                            eso.Sample(ms, "position", np.concatenate([tel.pos_m[0],
                                                                       tel.vel_m_s[0]])))))
    return params, ep, ticks


def test_resequenced_eso_in_order_is_the_per_tick_eso_and_late_samples_find_their_place():
    """The ESO on stamped samples (CoreInputs.quad_samples, the companion over a link): fed one
    tick's samples per tick in order, it is the per-tick ESO (to 1e-12); fed the same samples
    shuffled within 0.2 s and with 20 % lost, it ends near the same estimate, where the
    per-tick ESO on the newest sample each tick (what the companion did) is far off."""
    f = np.array([[1.5, -0.8, -4.0]])
    params, ep, ticks = _eso_samples(f)
    d = eso.design(params.quad, ep, DT)
    tel0 = ticks[0][0]
    xh = eso.initial_estimate(eso.measurement(tel0.att_rad, tel0.rates_rad_s, tel0.pos_m,
                                              tel0.vel_m_s))
    up = eso.input_vector(tel0.att_rad, tel0.thrust_norm, params.quad, ep, ep.model)
    log = eso.SampleLog()
    for i, (tel, smp) in enumerate(ticks):
        log = eso.resequence(log, smp, d, params.quad, ep, 0.0)
        if i:
            y = eso.measurement(tel.att_rad, tel.rates_rad_s, tel.pos_m, tel.vel_m_s)
            xh = eso.step(xh, up, y, d)
            up = eso.input_vector(tel.att_rad, tel.thrust_norm, params.quad, ep, ep.model)
        np.testing.assert_allclose(log.post[-1][1], xh[0], rtol=0, atol=1e-12)
    assert log.late == log.dropped == 0
    # a lossy, jittery link: each sample lost with p 0.2, else delayed U(1, 200) ms
    rng = np.random.default_rng(3)
    arrivals = sorted((20 * i + rng.uniform(1, 200), j, s) for i, (_, smp) in enumerate(ticks)
                      for j, s in enumerate(smp) if rng.random() >= 0.2)
    log, newest, k = eso.SampleLog(), None, 0
    naive_x, naive_u = None, None
    for i in range(len(ticks) + 10):
        batch = []
        while k < len(arrivals) and arrivals[k][0] <= 20 * i:
            batch.append(arrivals[k][2])
            k += 1
        log = eso.resequence(log, tuple(batch), d, params.quad, ep, 0.0)
        for s in batch:   # the newest of each kind, older ones dropped, as the cache does
            if newest is None:
                newest = {}
            if s.stamp_ms >= newest.get(s.kind, (-1, None))[0]:
                newest[s.kind] = (s.stamp_ms, s.values)
        if newest and {"attitude", "position", "thrust"} <= newest.keys():
            a, pv = newest["attitude"][1], newest["position"][1]
            y = eso.measurement(a[None, :3], a[None, 3:], pv[None, :3], pv[None, 3:])
            un = eso.input_vector(a[None, :3], newest["thrust"][1], params.quad, ep, ep.model)
            naive_x = eso.initial_estimate(y) if naive_x is None else eso.step(
                naive_x, naive_u, y, d)
            naive_u = un
    assert log.late > 50 and log.post[-1][0] == 20 * (len(ticks) - 1)
    err = np.abs(log.post[-1][1][12:] - xh[0, 12:]).max()
    naive_err = np.abs(naive_x[0, 12:] - xh[0, 12:]).max()
    print(f"late {log.late}; resequenced vs in-order {err:.2e} N, the newest-sample ESO "
          f"{naive_err:.3f} N off")   # measured 4.4e-04 N vs 0.045 N
    assert err < 0.005 and naive_err > 20 * err
    assert np.allclose(log.post[-1][1][12:], f[0], rtol=0.02)
    # window 0 is off: the core steps on the tick's sample as without samples
    assert eso.EsoParams(resequence_window_s=0.0).resequence_window_s == 0.0
    with pytest.raises(ParameterError):
        eso.EsoParams(resequence_window_s=-1.0)
