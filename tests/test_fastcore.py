"""The compiled steady core tick (companion.core.fastcore) against the numpy reference
(companion.core.core.step_numpy): ≤ 1e-12 on generated inputs of every configuration and over
recorded trajectories where fallback and fast ticks interleave (role switches both ways,
hold_follower, rejoins), the fallback cases exactly, stamped-sample ESO, purity, the class
against the pure step, mutations of the packed design that the comparison catches, and lazy
compilation."""

from __future__ import annotations

import dataclasses
import functools
import itertools
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion import scenario
from companion.core import core as cc
from companion.core import eso, estimators, fastcore, roles
from companion.core.params import AdmittanceParams, QuadParams, WorldParams, stack
from companion.core.telemetry import QuadTelemetry, RoverOdometry
from sitl import loop

TOL = 1e-12
"""Per component, relative to max(1, |value|): positions reach ~10 m."""
STATE_ARRAYS = ("eso_x", "eso_u", "adm", "quad_sp", "m28", "role")
OUTPUT_ARRAYS = ("quad_setpoint", "rover_cmd", "rover_cmd_active", "force_on_quad_n",
                 "leader_pos_m", "leader_vel_m_s", "follower_ref_m", "role")


def _numba(cp: cc.CoreParams) -> cc.CoreDesign:
    d = cc.design(dataclasses.replace(cp, kernel="numba"))
    assert d.fast is not None
    return d


def _diff(a: object, b: object) -> float:
    """Largest relative difference between two arrays (inf if the shapes differ)."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.shape != y.shape:
        return float("inf")
    if x.size == 0:
        return 0.0
    return float((np.abs(x - y) / np.maximum(1.0, np.abs(x))).max())


def _state_diff(s: cc.CoreState, t: cc.CoreState) -> dict[str, float]:
    out = {f: _diff(getattr(s, f), getattr(t, f)) for f in STATE_ARRAYS}
    for f in ("lowpass", "kf_x", "kf_p"):
        out["est." + f] = _diff(getattr(s.est, f), getattr(t.est, f))
    assert (s.rejoin_offset is None) == (t.rejoin_offset is None)
    if s.rejoin_offset is not None:
        out["rejoin_offset"] = _diff(s.rejoin_offset, t.rejoin_offset)
        out["rejoin_t0_s"] = _diff(s.rejoin_t0_s, t.rejoin_t0_s)
    out["t_s"] = abs(s.t_s - t.t_s)
    return out


def _out_diff(a: cc.CoreOutputs, b: cc.CoreOutputs) -> dict[str, float]:
    return {f: _diff(getattr(a, f), getattr(b, f)) for f in OUTPUT_ARRAYS}


def _assert_agree(ref: tuple[cc.CoreState, cc.CoreOutputs],
                  fast: tuple[cc.CoreState, cc.CoreOutputs], tol: float = TOL) -> float:
    diffs = {**_state_diff(ref[0], fast[0]), **_out_diff(ref[1], fast[1])}
    bad = {k: v for k, v in diffs.items() if not v <= tol}
    assert not bad, bad
    for o in (ref[1], fast[1]):   # the types and shapes the runtime relies on
        assert o.quad_setpoint.shape == (1, 7) and o.rover_cmd.shape == (1, 2)
        assert o.rover_cmd_active.dtype == np.bool_ and o.role.dtype == np.int64
    return max(diffs.values())


# --- generated inputs ---------------------------------------------------------------------

CONFIGS = st.fixed_dictionaries({
    "variant": st.sampled_from(["with_velocity_estimation", "without_velocity_estimation"]),
    "kind": st.sampled_from(["eq48", "geometric", "kalman"]),
    "kalman_source": st.sampled_from(["eq48", "geometric"]),
    "eso_model": st.sampled_from(["measured_attitude", "paper_linear"]),
    "feedforward": st.booleans(),
    "allow_reverse": st.booleans(),
    "pos_gain": st.sampled_from([0.0, 0.7]),
    "mass": st.sampled_from([1.0, 1.7]),
    "adm_mass": st.floats(0.05, 5.0),
})


@pytest.fixture(scope="module")
def cached_eso_design():
    """eso.design (pole placement, 50 ms) once per quad and ESO parameter set: the generated
    cases share four."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cc.eso, "design", functools.lru_cache(maxsize=None)(eso.design))
        yield


def _params(c: dict) -> cc.CoreParams:
    return cc.CoreParams(
        variant=c["variant"], quad_velocity_feedforward=c["feedforward"],
        rover_allow_reverse=c["allow_reverse"], rover_position_gain_1_s=c["pos_gain"],
        quad=QuadParams(mass_kg=c["mass"]), admittance=AdmittanceParams(mass_kg=c["adm_mass"]),
        eso=eso.EsoParams(model=c["eso_model"]),
        estimator=estimators.EstimatorParams(kind=c["kind"], kalman_source=c["kalman_source"]))


def _vec(n: int, lo: float, hi: float) -> st.SearchStrategy[list[float]]:
    return st.lists(st.floats(lo, hi), min_size=n, max_size=n)


def _a(v: list[float]) -> np.ndarray:
    return np.array([v], dtype=float)


@st.composite
def _tick(draw: st.DrawFn) -> tuple[cc.CoreParams, cc.CoreState, cc.CoreInputs]:
    """A configuration, a previous state and this tick's inputs, the role unchanged."""
    cp = _params(draw(CONFIGS))
    role = draw(st.sampled_from([roles.QUAD_LEADS, roles.ROVER_LEADS]))
    n_u = 4 if cp.eso.model == "paper_linear" else 3
    quad = QuadTelemetry(att_rad=_a(draw(_vec(3, -0.6, 0.6))),
                         rates_rad_s=_a(draw(_vec(3, -2.0, 2.0))),
                         pos_m=_a(draw(_vec(3, -10.0, 10.0))),
                         vel_m_s=_a(draw(_vec(3, -3.0, 3.0))),
                         thrust_norm=np.array([draw(st.floats(0.0, 1.0))]))
    rover = RoverOdometry(pos_m=_a(draw(_vec(2, -10.0, 10.0))),
                          yaw_rad=np.array([draw(st.floats(-4.0, 4.0))]),
                          speed_m_s=np.array([draw(st.floats(-1.5, 1.5))]))
    eso_x = _a(draw(_vec(15, -8.0, 8.0)))
    if draw(st.booleans()):           # slack tether: the geometric estimator's other branch
        eso_x[0, 12:15] *= 1e-3
    cov = draw(_vec(3, 0.001, 1.0))
    kf_p = np.array([[[cov[0], cov[2] * np.sqrt(cov[0] * cov[1])],
                      [cov[2] * np.sqrt(cov[0] * cov[1]), cov[1]]]])
    state = cc.CoreState(
        eso_x=eso_x, eso_u=_a(draw(_vec(n_u, -12.0, 12.0))),
        adm=np.array([draw(_vec(3, -10.0, 10.0)), draw(_vec(3, -10.0, 10.0))])[None],
        est=estimators.EstimatorState(lowpass=_a(draw(_vec(2, -10.0, 10.0))),
                                      kf_x=np.array([draw(_vec(2, -10.0, 10.0)),
                                                     draw(_vec(2, -3.0, 3.0))])[None],
                                      kf_p=kf_p),
        m28=np.zeros((1, 2, 3)), role=np.array([role], dtype=np.int64),
        quad_sp=_a(draw(_vec(7, -10.0, 10.0))), t_s=0.0)
    inp = cc.CoreInputs(quad=quad, rover=rover, role=np.array([role], dtype=np.int64),
                        quad_mission=_a(draw(_vec(7, -10.0, 10.0))))
    return cp, state, inp


@settings(max_examples=300, deadline=None)
@given(_tick())
def test_kernel_equals_numpy_on_generated_ticks(cached_eso_design, case):
    cp, state, inp = case
    d = _numba(cp)
    assert cc.fast_path_applies(state, inp, d)
    _assert_agree(cc.step_numpy(state, inp, 0.02, cc.design(cp)), cc.step(state, inp, 0.02, d))


# --- trajectories ---------------------------------------------------------------------------

SWITCH_TIMES_S = (1.5, 3.0, 4.5, 6.5)


@pytest.fixture(scope="module")
def recorded() -> list[tuple[float, cc.CoreInputs]]:
    """The in-process circle's inputs, roles flipping at SWITCH_TIMES_S (both ways, twice),
    after a 0.5 s pre-roll (hold_follower): 25 + 401 ticks."""
    sc = scenario.load("circle")
    sc = dataclasses.replace(sc, duration_s=8.0,
                             roles=dataclasses.replace(sc.roles, switch_times_s=SWITCH_TIMES_S))
    seen: list[tuple[float, cc.CoreInputs]] = []
    loop.run(sc, WorldParams(), cc.CoreParams(), pre_roll_s=0.5,
             on_tick=lambda t, inp: seen.append((t, inp)))
    return seen


def _replay(cp: cc.CoreParams, ticks: list[tuple[float, cc.CoreInputs]],
            d_fast: cc.CoreDesign | None = None) -> tuple[float, list[bool]]:
    """The recorded inputs through the numpy step and through the dispatching step (kernel
    on); each tick compared. Returns the largest difference and which ticks were fast."""
    d_ref, d_fast = cc.design(cp), d_fast or _numba(cp)
    t0, inp0 = ticks[0]
    ref = cc.initial_state(d_ref, inp0, t0 - cp.control_dt_s)
    fast = cc.initial_state(d_fast, inp0, t0 - cp.control_dt_s)
    worst, kinds = 0.0, []
    for k, (t, inp) in enumerate(ticks):
        now = -0.5 + k * cp.control_dt_s if inp.hold_follower else t
        kinds.append(cc.fast_path_applies(fast, inp, d_fast))
        r = cc.step_numpy(ref, inp, now, d_ref)
        f = cc.step(fast, inp, now, d_fast)
        worst = max(worst, _assert_agree(r, f))
        ref, fast = r[0], f[0]
    return worst, kinds


TRAJECTORY_CASES = [
    dict(),
    dict(variant="without_velocity_estimation", handover="paper"),
    dict(rover_allow_reverse=False, rover_position_gain_1_s=0.5,
         quad_velocity_feedforward=True),
    dict(handover="paper", rover_position_gain_1_s=1.0, quad_velocity_feedforward=True,
         estimator=estimators.EstimatorParams(kind="kalman")),
    dict(variant="without_velocity_estimation", rover_allow_reverse=False,
         estimator=estimators.EstimatorParams(kind="eq48"),
         eso=eso.EsoParams(model="paper_linear")),
]


@pytest.mark.parametrize("kw", TRAJECTORY_CASES, ids=lambda kw: ",".join(kw) or "defaults")
def test_kernel_equals_numpy_over_a_trajectory_with_switches_and_holds(recorded, kw):
    cp = cc.CoreParams(**kw)
    worst, fast = _replay(cp, recorded)
    held = [inp.hold_follower for _, inp in recorded]
    switches = sum(a != b for a, b in itertools.pairwise(fast))
    print(f"\n{kw or 'defaults'}: {sum(fast)} fast ticks of {len(fast)}, max relative "
          f"difference {worst:.2g}")
    assert not any(f and h for f, h in zip(fast, held, strict=True))   # holds are numpy's
    assert sum(fast) > 200 and switches >= 6                 # fast and fallback interleave
    if cp.handover == "bumpless":   # the quad's rejoins after the 3.0 s (2 s) and 6.5 s
        assert sum(fast) <= len(fast) - 25 - 100 - 75          # (to the end) switches
    else:
        assert sum(fast) == len(fast) - 25 - len(SWITCH_TIMES_S)


def test_trajectory_roles_switch_both_ways(recorded):
    r = np.array([int(inp.role[0]) for _, inp in recorded])
    flips = np.flatnonzero(np.diff(r))
    assert len(flips) == len(SWITCH_TIMES_S)
    assert {(int(r[i]), int(r[i + 1])) for i in flips} == {
        (roles.QUAD_LEADS, roles.ROVER_LEADS), (roles.ROVER_LEADS, roles.QUAD_LEADS)}


MUTATIONS = [("par", fastcore.P_SLACK_N, 1e3), ("par", fastcore.P_MIN_SPEED, 1e2)] + [
    ("par", i, None) for i in range(fastcore.N_PAR)
    if i not in (fastcore.P_SLACK_N, fastcore.P_MIN_SPEED)] + [
    ("flags", i, None) for i in range(fastcore.N_FLAGS)] + [
    (name, (3, 4), None) for name in ("eso_phi", "eso_gain")] + [
    ("eso_gamma", (7, 0), None), ("adm_phi", (1, 0), None), ("adm_gamma", (1, 0), None),
    ("kf_f", (0, 1), None), ("kf_q", (1, 1), None)]


@pytest.mark.parametrize(("field", "index", "value"), MUTATIONS)
def test_a_mutated_kernel_design_is_caught(recorded, field, index, value):
    """Each packed number the kernel reads, changed by 1e-6 relative (a flag flipped, the
    slack and min-speed thresholds moved to where they matter), makes the trajectory
    comparison fail in at least one configuration: none of them goes unchecked."""
    caught = []
    for kw in TRAJECTORY_CASES:
        cp = cc.CoreParams(**kw)
        d = _numba(cp)
        assert d.fast is not None
        arr = np.array(getattr(d.fast, field))
        if field == "flags":
            arr[index] = 1.0 - arr[index]
        else:
            arr[index] = value if value is not None else arr[index] * (1.0 + 1e-6) + 1e-9
        d_mut = dataclasses.replace(d, fast=dataclasses.replace(d.fast, **{field: arr}))
        try:
            _replay(cp, recorded[:120], d_mut)
        except AssertionError:
            caught.append(kw)
            break
    assert caught, f"{field}[{index}] mutated and no comparison failed"


# --- fallback, stamped samples, purity --------------------------------------------------------

def test_fallback_exactly_in_the_listed_cases(recorded):
    cp = cc.CoreParams(kernel="numba")
    d = cc.design(cp)
    _, inp = recorded[30]
    state, _ = cc.step_numpy(cc.initial_state(d, inp, 0.0), inp, 0.0, d)
    assert cc.fast_path_applies(state, inp, d)                                    # steady
    other = np.array([1 - int(inp.role[0])], dtype=np.int64)
    assert not cc.fast_path_applies(state, dataclasses.replace(inp, role=other), d)   # switch
    assert not cc.fast_path_applies(state, dataclasses.replace(inp, hold_follower=True), d)
    rejoin = dataclasses.replace(state, rejoin_offset=np.zeros((1, 2)),
                                 rejoin_t0_s=np.zeros(1))
    assert not cc.fast_path_applies(rejoin, inp, d)
    two = dataclasses.replace(inp, role=np.repeat(inp.role, 2))
    assert not cc.fast_path_applies(dataclasses.replace(state, role=two.role), two, d)
    samples = (eso.Sample(0, "position", np.zeros(6)),)
    assert cc.fast_path_applies(state, dataclasses.replace(inp, quad_samples=samples), d)
    assert cc.design(dataclasses.replace(cp, variant="method_28")).fast is None
    assert cc.design(dataclasses.replace(cp, kernel="numpy")).fast is None
    batched = dataclasses.replace(cp, admittance=stack([AdmittanceParams(mass_kg=m)
                                                        for m in (0.1, 0.2)]))
    assert cc.design(batched).fast is None
    assert cc.CoreParams().kernel == "numpy"
    with pytest.raises(ValueError, match="kernel"):
        cc.CoreParams(kernel="cuda")  # type: ignore[arg-type]


def _samples(inp: cc.CoreInputs, stamp_ms: int) -> tuple[eso.Sample, ...]:
    q = inp.quad
    return (eso.Sample(stamp_ms, "attitude", np.concatenate([q.att_rad[0], q.rates_rad_s[0]])),
            eso.Sample(stamp_ms, "thrust", q.thrust_norm.copy()),
            eso.Sample(stamp_ms, "position", np.concatenate([q.pos_m[0], q.vel_m_s[0]])))


def test_stamped_samples_numpy_eso_then_the_kernel(recorded):
    """With ``quad_samples`` the ESO is resequenced in numpy and the rest is the kernel's:
    the same as the numpy step, one tick's samples arriving late."""
    ticks = [(t, dataclasses.replace(inp, quad_samples=_samples(inp, 1000 + 20 * k)))
             for k, (t, inp) in enumerate(recorded[25:200])]
    t5, i5 = ticks[5]
    t6, i6 = ticks[6]
    assert i5.quad_samples is not None and i6.quad_samples is not None
    ticks[5] = (t5, dataclasses.replace(i5, quad_samples=()))                   # lost, then
    ticks[6] = (t6, dataclasses.replace(i6, quad_samples=i6.quad_samples + i5.quad_samples))
    _, fast = _replay(cc.CoreParams(), ticks)
    assert sum(fast) == len(ticks) - 1 - 25   # the 1.5 s switch, the rejoin from 3.0 to 3.5 s


def test_step_is_pure_and_the_class_equals_the_pure_step(recorded):
    cp = cc.CoreParams(kernel="numba")
    d = cc.design(cp)
    obj = cc.CompanionCore(cp)
    state = cc.initial_state(d, recorded[0][1], recorded[0][0])
    for k, (t, inp) in enumerate(recorded[:200]):
        keep = {f: np.array(getattr(state, f)) for f in STATE_ARRAYS}
        a = obj.step(inp, t + k)
        s1, b = cc.step(state, inp, t + k, d)
        s2, c = cc.step(state, inp, t + k, d)      # the same state again: the same bits
        for f in OUTPUT_ARRAYS:
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
            np.testing.assert_array_equal(getattr(b, f), getattr(c, f))
        for f in STATE_ARRAYS:
            np.testing.assert_array_equal(getattr(state, f), keep[f])   # not written
            np.testing.assert_array_equal(getattr(s1, f), getattr(s2, f))
        assert s1.eso_x is not s2.eso_x
        state = s1


def test_import_compiles_nothing():
    code = ("import sys; import companion.core.core, companion.core.fastcore; "
            "import companion.core.core as cc; cc.design(cc.CoreParams(kernel='numba')); "
            "print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "False"
