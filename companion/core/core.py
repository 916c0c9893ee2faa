"""``CompanionCore.step(inputs, now) -> outputs``: one control tick of the tethered pair.

Per tick, for every batch element (a single vehicle pair is a batch of one):

1. the ESO (:mod:`companion.core.eso`) updates its tether-force estimate from the quad's
   telemetry;
2. the force on the *follower* is that estimate (quad follows) or its negative (rover follows:
   the rover has no force sensor, the tether's two ends feel equal and opposite forces);
3. the leader estimator (:mod:`companion.core.estimators`) turns force and the follower's own
   position into a leader position and velocity;
4. the follower's admittance (:mod:`companion.core.admittance`) advances, driven by that force,
   with the desired velocity zero or the leader-velocity estimate (:attr:`CoreParams.variant`);
5. outputs: the quad's position setpoint (ENU; the mission when it leads, the admittance
   reference when it follows) and the rover's ``cmd_vel`` (when it follows; when it leads its
   own planner drives it and the core sends nothing).

At a role switch the new follower's admittance starts from where its command was — the last
setpoint for the quad, the odometry for the velocity-commanded rover —
(:attr:`CoreParams.handover` ``"bumpless"``), or keeps the previous follower's reference as the
paper's simulation evidently did (``"paper"``: the jump of its Fig. 4c).

The core is pure: time is an argument, no I/O, no clock, no RNG; state is an explicit value
(:class:`CoreState`) that the class :class:`CompanionCore` only holds for convenience.

:func:`step_numpy` is the reference, every step above in its module's numpy function. With
``CoreParams.kernel = "numba"`` (the companion process) :func:`step` hands the steady ticks of
a batch of one (:func:`fast_path_applies`) to the compiled copy in
:mod:`companion.core.fastcore`, equal up to round-off; the other ticks stay numpy's.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np
import numpy.typing as npt

from companion.core import admittance, eso, estimators, fastcore, method28, rover
from companion.core.model import F64
from companion.core.params import (
    AdmittanceParams,
    ParameterError,
    QuadParams,
    RoverParams,
    TetherParams,
    _check,
)
from companion.core.roles import QUAD_LEADS, ROVER_LEADS, Roles
from companion.core.telemetry import QuadTelemetry, RoverOdometry

Variant = Literal["with_velocity_estimation", "without_velocity_estimation", "method_28"]
VARIANTS: tuple[Variant, ...] = ("with_velocity_estimation", "without_velocity_estimation",
                                 "method_28")
N_SETPOINT = 7  # [x y z vx vy vz yaw], ENU [m, m/s, rad]


@dataclasses.dataclass(frozen=True)
class CoreParams:
    """Everything the core knows: its model of the vehicles and tether, and its settings."""

    quad: QuadParams = dataclasses.field(default_factory=QuadParams)
    tether: TetherParams = dataclasses.field(default_factory=TetherParams)
    rover: RoverParams = dataclasses.field(default_factory=RoverParams)
    admittance: AdmittanceParams = dataclasses.field(default_factory=AdmittanceParams)
    eso: eso.EsoParams = dataclasses.field(default_factory=eso.EsoParams)
    estimator: estimators.EstimatorParams = dataclasses.field(
        default_factory=estimators.EstimatorParams)
    method28: method28.Method28Params = dataclasses.field(
        default_factory=method28.Method28Params)
    variant: Variant = "with_velocity_estimation"
    """The follower's desired velocity: the leader estimate ("with"), zero ("without"), or
    [28]'s leader-side admittance with a follower without estimation ("method_28")."""
    handover: Literal["bumpless", "paper"] = "bumpless"
    """Admittance state at a role switch (module docstring)."""
    control_dt_s: float = 0.02
    """Control period [s] (50 Hz, the companion's default rate)."""
    quad_velocity_feedforward: bool = False
    """Send the admittance velocity Ṙ with the quad follower's position setpoint. Off by
    default: it lowers the RMS only marginally at the nominal parameters (circle 0.133 vs
    0.139 m, validation 0.155 vs 0.157 m) but destabilises the heavier §4.4 admittance
    (m_v = 5 kg, c_v = 15 N·s/m: transient RMS 5.4 m with it, 0.079 m without), because the
    leader estimate, built from the quad's instantaneous position and the lagging force
    estimate, then feeds the quad's own motion back through Ẋ_D."""
    rover_position_gain_1_s: float = 0.0
    """Rover follower: v_cmd = Ṙ + k·(R − p_rover) [1/s]. 0 is the paper's reading (the
    rover's reference is the admittance velocity, R_m,gr = [R_Ẋ R_Ẏ], eq. 47)."""
    rover_allow_reverse: bool = True
    """The rover follower may back up rather than turn round (companion.core.rover)."""
    leader_rejoin_s: float = 2.0
    """With ``handover="bumpless"``: a quad that becomes the leader again rejoins its mission
    path over this long [s] — its setpoint starts at the last one sent and the offset to the
    path fades with a smoothstep (zero slope at both ends), instead of stepping there at once
    (0.3–0.7 m on the obstacle course, which the LQR answers with a lurch). 2 s keeps the
    extra speed at 1.5·offset/T ≈ 0.5 m/s for the largest offset seen (0.68 m). 0: step at
    once (the paper; also ``handover="paper"``)."""
    kernel: Literal["numpy", "numba"] = "numpy"
    """Who computes the steady ticks (:func:`fast_path_applies`) at a batch of one: the numpy
    reference (:func:`step_numpy`) or its compiled copy (:mod:`companion.core.fastcore`, equal
    up to round-off; every other tick is numpy's either way). Measured
    (tools/bench/bench_core.py, 2 cores shared with another job, two runs at load averages
    1.7 and 2.4): a steady tick 95–104 µs in numpy against 12–13.5 µs compiled back to back,
    189–275 µs against 41–59 µs (median) with a 2.5 ms sleep before each tick as in the
    companion's lockstep loop; the kernel call itself 4–5 µs, its first compile 1.8–2.0 s, a
    later process's cached load 0.26–0.30 s.

    "numpy" by default all the same, to keep the in-process results' bit-for-bit identities:
    a sweep's batch (numpy: batch > 1) equals its single runs exactly (the spot checks of
    tools/bench/bench_sweep.py, max |Δ| = 0; :func:`companion.core.eso._rowwise`), which
    single runs on the kernel would turn into round-off (the 100 s circle in-process: setpoints
    2e-14 m apart, RMS 0.13502636920037345 vs …33 m). (Tried with "numba" as the
    default: the golden traces, float32 on the wire, and tests/test_sweep.py, atol 1e-9,
    still pass.) The in-process loop, experiments and sweeps run the reference; the companion
    process selects "numba" (companion/cli.py, where its compute per tick, median in
    tools/bench/bench_loop.py, went 227 → 93 µs at load ≈ 1, 249–282 → 85–99 µs at load 2–5;
    ``core.kernel = "numpy"`` in ``--params``
    turns it back), whose setpoints over sockets differ from the in-process loop's by
    round-off (≤ 1e-12 relative per tick, tests/test_fastcore.py) on top of the link's
    differences (tests/test_run_e2e.py: within 2 %)."""

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ParameterError(f"CoreParams.variant must be one of {VARIANTS}, "
                                 f"got {self.variant!r}")
        if self.handover not in ("bumpless", "paper"):
            raise ParameterError("CoreParams.handover must be 'bumpless' or 'paper'")
        if self.kernel not in ("numpy", "numba"):
            raise ParameterError(f"CoreParams.kernel must be 'numpy' or 'numba', "
                                 f"got {self.kernel!r}")
        _check("CoreParams.control_dt_s", self.control_dt_s, positive=True)
        _check("CoreParams.rover_position_gain_1_s", self.rover_position_gain_1_s, nonneg=True)
        _check("CoreParams.leader_rejoin_s", self.leader_rejoin_s, nonneg=True)


@dataclasses.dataclass(frozen=True)
class CoreInputs:
    """One tick's inputs (telemetry-shaped; no ground truth)."""

    quad: QuadTelemetry
    rover: RoverOdometry
    role: Roles
    """Who leads ``(batch,)``: roles.QUAD_LEADS or roles.ROVER_LEADS (from the arbiter)."""
    quad_mission: F64
    """The quad leader's path at ``now`` ``(batch, 7)``: [x y z vx vy vz yaw] ENU; its z and
    yaw are also the follower quad's altitude and heading references."""
    hold_follower: bool = False
    """The mission has not started: the follower holds (the rover zero velocity; the quad the
    mission row, its start) while the ESO runs, and the follower's admittance and leader
    estimate are re-initialised at its pose every tick, so the follow starts bumpless from
    wherever the pair is when this goes False. Both loops set it before mission time 0 (the
    in-process loop's pre-roll, the companion before ``--mission-start``): a follower that
    tracked the tether's small pre-mission pulls drifted (a rover ended up reversed after a
    long hover) and started the mission from a state the other loop did not share."""
    quad_samples: tuple[eso.Sample, ...] | None = None
    """The quad's telemetry messages (attitude, position, thrust) that arrived since the last
    tick, stamped on the autopilot's clock, in arrival order (batch of one): the ESO then runs
    on its samples' clock, in stamp order (:func:`companion.core.eso.resequence`; off with
    ``eso.resequence_window_s = 0``). None: ``quad`` is this tick's sample and the ESO steps
    once on it (the in-process loop)."""


@dataclasses.dataclass(frozen=True)
class CoreOutputs:
    """One tick's outputs and diagnostics."""

    quad_setpoint: F64
    """Position setpoint ``(batch, 7)``: [x y z vx vy vz yaw] ENU [m, m/s, rad]."""
    rover_cmd: F64
    """cmd_vel ``(batch, 2)``: [linear.x, angular.z] FLU [m/s, rad/s] (zero where inactive)."""
    rover_cmd_active: npt.NDArray[np.bool_]
    """``(batch,)``: the core commands the rover (it follows); else the rover drives itself."""
    force_on_quad_n: F64
    """ESO estimate of the tether force on the quad ``(batch, 3)`` [N] (ENU)."""
    leader_pos_m: F64
    """Estimated leader position, horizontal ``(batch, 2)`` [m]."""
    leader_vel_m_s: F64
    """Estimated leader velocity, horizontal ``(batch, 2)`` [m/s]."""
    follower_ref_m: F64
    """The follower's admittance reference R ``(batch, 2)`` [m]."""
    role: Roles


@dataclasses.dataclass(frozen=True)
class CoreState:
    """Everything the core carries from one tick to the next."""

    eso_x: F64
    eso_u: F64
    adm: F64
    est: estimators.EstimatorState
    m28: F64
    role: Roles
    quad_sp: F64
    """The last quad setpoint sent ``(b, 7)``: a bumpless handover continues from it."""
    t_s: float
    rejoin_offset: F64 | None = None
    """A re-leading quad's setpoint minus its path ``(b, 2)`` [m] at the switch (None: none)."""
    rejoin_t0_s: F64 | None = None
    """When each element's rejoin started ``(b,)`` [s]."""
    eso_log: eso.SampleLog | None = None
    """The ESO on stamped samples (``CoreInputs.quad_samples``), else None."""


@dataclasses.dataclass(frozen=True)
class CoreDesign:
    """What is computed once from the parameters (gains, discretisations)."""

    params: CoreParams
    eso: eso.EsoDesign
    adm: admittance.AdmittanceDesign
    m28: method28.Method28Design
    fast: fastcore.FastCore | None = None
    """The design packed for the compiled steady tick (``kernel="numba"``, one parameter set,
    not ``method_28``), else None: every tick is numpy's."""


def design(params: CoreParams) -> CoreDesign:
    """All start-up computation: observer gain, exact discretisations (and, with
    ``kernel="numba"``, their packing for the kernel; nothing is compiled here)."""
    dt = params.control_dt_s
    d_eso = eso.design(params.quad, params.eso, dt)
    d_adm = admittance.design(params.admittance, dt)
    fast = None
    if params.kernel == "numba" and params.variant != "method_28":
        try:
            fast = fastcore.pack(
                params.quad, params.tether, params.rover, params.eso, params.estimator, d_eso,
                d_adm, control_dt_s=dt,
                with_velocity=params.variant == "with_velocity_estimation",
                velocity_feedforward=params.quad_velocity_feedforward,
                rover_position_gain_1_s=params.rover_position_gain_1_s,
                rover_allow_reverse=params.rover_allow_reverse)
        except ValueError:   # batched parameters: a batch runs on numpy anyway
            fast = None
    return CoreDesign(params=params, eso=d_eso, adm=d_adm,
                      m28=method28.design(params.method28, dt), fast=fast)


def _fade(age_s: F64, duration_s: float) -> tuple[F64, F64]:
    """The rejoin weight: 1 → 0 over ``duration_s`` by a smoothstep, and its time derivative
    [1/s], for ages ``(b,)`` [s] (before 0 or after the end: 1 / 0 with zero slope)."""
    u = np.clip(age_s / duration_s, 0.0, 1.0)
    w = 1.0 - u * u * (3.0 - 2.0 * u)
    w_dot = np.where((age_s > 0.0) & (age_s < duration_s), -6.0 * u * (1.0 - u) / duration_s,
                     0.0)
    return w, w_dot


def _follower_kinematics(inp: CoreInputs, role: Roles) -> tuple[F64, F64]:
    """The follower's 3-D position and horizontal velocity ``(b, 3)``, ``(b, 2)``."""
    quad_follows = (role == ROVER_LEADS)[:, None]
    rover_pos = np.zeros_like(inp.quad.pos_m)
    rover_pos[:, :2] = inp.rover.pos_m
    speed = inp.rover.speed_m_s
    rover_vel = np.empty((speed.shape[0], 2))
    rover_vel[:, 0] = speed * np.cos(inp.rover.yaw_rad)
    rover_vel[:, 1] = speed * np.sin(inp.rover.yaw_rad)
    pos = np.where(quad_follows, inp.quad.pos_m, rover_pos)
    vel = np.where(quad_follows, inp.quad.vel_m_s[:, :2], rover_vel)
    return pos, vel


def _measurement(inp: CoreInputs) -> F64:
    q = inp.quad
    return eso.measurement(q.att_rad, q.rates_rad_s, q.pos_m, q.vel_m_s)


def initial_state(d: CoreDesign, inp: CoreInputs, now_s: float) -> CoreState:
    """The state before the first tick: the ESO at the measured states with zero force, the
    follower's admittance and the leader estimator at the follower's pose."""
    p = d.params
    y = _measurement(inp)
    pos, vel = _follower_kinematics(inp, inp.role)
    force0 = np.zeros_like(pos)
    est = estimators.reset(estimators.measure(force0, pos, p.tether, p.estimator), p.estimator)
    return CoreState(
        eso_x=eso.initial_estimate(y),
        eso_u=eso.input_vector(inp.quad.att_rad, inp.quad.thrust_norm, p.quad, p.eso,
                               p.eso.model),
        adm=admittance.reset(pos[:, :2], vel),
        est=est,
        m28=method28.reset(inp.quad.pos_m[:, :2], inp.quad.vel_m_s[:, :2]),
        role=inp.role.copy(), quad_sp=inp.quad_mission.copy(), t_s=now_s)


def step(state: CoreState, inp: CoreInputs, now_s: float,
         d: CoreDesign) -> tuple[CoreState, CoreOutputs]:
    """One control tick (module docstring). ``now_s`` [s] is the tick's time.

    :func:`step_numpy` computes it, except a steady tick with ``kernel="numba"``
    (:func:`fast_path_applies`), which the compiled kernel computes (equal up to round-off)."""
    if d.fast is not None and fast_path_applies(state, inp, d):
        return _step_fast(state, inp, now_s, d, d.fast)
    return step_numpy(state, inp, now_s, d)


def fast_path_applies(state: CoreState, inp: CoreInputs, d: CoreDesign) -> bool:
    """The tick is a steady one the kernel computes: the design is packed (``kernel="numba"``,
    one parameter set, not ``method_28``), a batch of one, no role switch, no
    ``hold_follower``, no rejoin in progress. The ESO may run on stamped samples
    (:func:`companion.core.eso.resequence` stays numpy; the rest goes through the kernel)."""
    return (d.fast is not None and not inp.hold_follower and state.rejoin_offset is None
            and inp.role.shape == (1,) and state.role.shape == (1,)
            and inp.role[0] == state.role[0])


def _step_fast(state: CoreState, inp: CoreInputs, now_s: float, d: CoreDesign,
               fc: fastcore.FastCore) -> tuple[CoreState, CoreOutputs]:
    """:func:`step_numpy` of a steady tick (:func:`fast_path_applies`) by the kernel; the new
    state and the outputs are views of the kernel's one fresh output array."""
    q = inp.quad
    eso_log = state.eso_log
    eso_x = state.eso_x
    run_eso = True
    if inp.quad_samples is not None and d.params.eso.resequence_window_s > 0.0:
        eso_log = eso.resequence(eso_log or eso.SampleLog(), inp.quad_samples, d.eso,
                                 d.params.quad, d.params.eso, float(q.thrust_norm[0]))
        if eso_log.post:
            eso_x = eso_log.post[-1][1][None]
        run_eso = False
    est = state.est
    buf = fastcore.tick(fc, eso_x, state.eso_u, run_eso, q.att_rad, q.rates_rad_s, q.pos_m,
                        q.vel_m_s, q.thrust_norm, est.lowpass, est.kf_x, est.kf_p, state.adm,
                        inp.rover.pos_m, inp.rover.yaw_rad, inp.quad_mission,
                        int(inp.role[0]))
    role = inp.role.copy()
    quad_sp = buf[None, fastcore.O_QUAD_SP:fastcore.O_QUAD_SP + 7]
    leader_pos = buf[None, fastcore.O_LEADER_POS:fastcore.O_LEADER_POS + 2]
    leader_vel = buf[None, fastcore.O_LEADER_VEL:fastcore.O_LEADER_VEL + 2]
    new_state = CoreState(
        eso_x=buf[None, fastcore.O_ESO_X:fastcore.O_ESO_X + 15],
        eso_u=buf[None, fastcore.O_ESO_U:fastcore.O_ESO_U + fc.n_u],
        adm=buf[fastcore.O_ADM:fastcore.O_ADM + 6].reshape(1, 2, 3),
        est=estimators.EstimatorState(
            lowpass=buf[None, fastcore.O_LOWPASS:fastcore.O_LOWPASS + 2],
            kf_x=buf[fastcore.O_KF_X:fastcore.O_KF_X + 4].reshape(1, 2, 2),
            kf_p=buf[fastcore.O_KF_P:fastcore.O_KF_P + 4].reshape(1, 2, 2)),
        m28=state.m28, role=role, quad_sp=quad_sp, t_s=now_s, eso_log=eso_log)
    out = CoreOutputs(quad_setpoint=quad_sp,
                      rover_cmd=buf[None, fastcore.O_ROVER_CMD:fastcore.O_ROVER_CMD + 2],
                      rover_cmd_active=role == QUAD_LEADS,
                      force_on_quad_n=buf[None, fastcore.O_ESO_X + 12:fastcore.O_ESO_X + 15],
                      leader_pos_m=leader_pos, leader_vel_m_s=leader_vel,
                      follower_ref_m=buf[None, fastcore.O_REF:fastcore.O_REF + 2],
                      role=role.copy())
    return new_state, out


def step_numpy(state: CoreState, inp: CoreInputs, now_s: float,
               d: CoreDesign) -> tuple[CoreState, CoreOutputs]:
    """One control tick in numpy, any batch (module docstring): the reference, every equation
    in its module's function."""
    p = d.params
    q = inp.quad
    role = inp.role
    # 1. tether force on the quad (eq. 35)
    eso_log = state.eso_log
    if inp.quad_samples is not None and p.eso.resequence_window_s > 0.0:
        if q.pos_m.shape[0] != 1:
            raise ValueError("CoreInputs.quad_samples needs a batch of one")
        eso_log = eso.resequence(eso_log or eso.SampleLog(), inp.quad_samples, d.eso,
                                 p.quad, p.eso, float(q.thrust_norm[0]))
        eso_x = eso_log.post[-1][1][None] if eso_log.post else state.eso_x
    else:
        eso_x = eso.step(state.eso_x, state.eso_u, _measurement(inp), d.eso)
    eso_u = eso.input_vector(q.att_rad, q.thrust_norm, p.quad, p.eso, p.eso.model)
    f_quad = eso.force_estimate_n(eso_x)
    # 2. the follower and the force it feels
    quad_follows = role == ROVER_LEADS
    f_follower = np.where(quad_follows[:, None], f_quad, -f_quad)
    pos_f, vel_f = _follower_kinematics(inp, role)
    switched = role != state.role
    if inp.hold_follower:   # pre-mission: re-initialise the follower every tick (see CoreInputs)
        switched = np.ones_like(switched)
    any_switch = bool(switched.any())   # the resets below are built only at a switch
    # 3. leader estimate (restarted at a switch: the follower, and the force's sign, changed)
    meas = estimators.measure(f_follower, pos_f, p.tether, p.estimator)
    est = (estimators.select(switched, estimators.reset(meas, p.estimator), state.est)
           if any_switch else state.est)
    est, leader_pos, leader_vel = estimators.step(est, meas, p.estimator, p.control_dt_s)
    # 4. follower admittance (eqs. 40–41)
    adm_state = state.adm
    if (p.handover == "bumpless" and any_switch) or inp.hold_follower:
        # the new follower's reference starts where its command was: the last setpoint for the
        # quad (its autopilot sees no step), the odometry for the velocity-commanded rover
        start_pos = np.where(quad_follows[:, None], state.quad_sp[:, 0:2], pos_f[:, :2])
        start_vel = np.where(quad_follows[:, None], state.quad_sp[:, 3:5], vel_f)
        adm_state = np.where(switched[:, None, None], admittance.reset(start_pos, start_vel),
                             adm_state)
    desired_vel = (leader_vel if p.variant == "with_velocity_estimation"
                   else np.zeros_like(leader_vel))
    # the reference sent now is the state at this tick (held over the coming period); the
    # force measured now drives the state to the next tick (strictly proper, so a freshly
    # reset reference goes out unchanged: the handover is continuous)
    ref_pos, ref_vel = admittance.reference(adm_state)
    adm_state = admittance.step(adm_state, f_follower[:, :2], desired_vel, d.adm)
    # 5a. the quad: mission when leading ([28]: through its leader admittance), else follow
    m28_state = state.m28
    quad_leads = role == QUAD_LEADS
    became_leader = switched & quad_leads
    if any_switch:
        m28_state = np.where(became_leader[:, None, None],
                             method28.reset(state.quad_sp[:, 0:2], state.quad_sp[:, 3:5]),
                             m28_state)
    leader_sp = inp.quad_mission.copy()
    rejoin_offset, rejoin_t0 = state.rejoin_offset, state.rejoin_t0_s
    if (any_switch and p.handover == "bumpless" and p.leader_rejoin_s > 0.0
            and p.variant != "method_28" and not inp.hold_follower
            and bool(became_leader.any())):
        start = state.quad_sp[:, 0:2] - inp.quad_mission[:, 0:2]
        zero = np.zeros_like(start)
        rejoin_offset = np.where(became_leader[:, None], start,
                                 zero if rejoin_offset is None else rejoin_offset)
        rejoin_t0 = np.where(became_leader, now_s,
                             np.full(start.shape[0], -np.inf) if rejoin_t0 is None else rejoin_t0)
    if rejoin_offset is not None and rejoin_t0 is not None:
        w, w_dot = _fade(now_s - rejoin_t0, p.leader_rejoin_s)
        leader_sp[:, 0:2] += w[:, None] * rejoin_offset
        leader_sp[:, 3:5] += w_dot[:, None] * rejoin_offset
        if not bool((w > 0.0).any()):
            rejoin_offset = rejoin_t0 = None   # every rejoin is over
    if p.variant == "method_28":
        m28_state = method28.step(m28_state, f_quad[:, :2], inp.quad_mission[:, :2], d.m28)
        leader_sp[:, 0:2] = m28_state[:, :, 0]
        leader_sp[:, 3:5] = m28_state[:, :, 1]
    follow_sp = inp.quad_mission.copy()
    follow_sp[:, 0:2] = ref_pos
    follow_sp[:, 3:5] = ref_vel if p.quad_velocity_feedforward else 0.0
    if inp.hold_follower:
        follow_sp = inp.quad_mission.copy()
    quad_sp = np.where(quad_follows[:, None], follow_sp, leader_sp)
    # 5b. the rover follows the admittance velocity (eq. 47) when the quad leads
    vel_cmd = ref_vel + p.rover_position_gain_1_s * (ref_pos - inp.rover.pos_m)
    twist = rover.twist_from_planar_velocity(vel_cmd, inp.rover.yaw_rad, p.rover,
                                             allow_reverse=p.rover_allow_reverse)
    rover_active = quad_leads
    rover_cmd = np.where(rover_active[:, None] & (not inp.hold_follower), twist, 0.0)
    new_state = CoreState(eso_x=eso_x, eso_u=eso_u, adm=adm_state, est=est, m28=m28_state,
                          role=role.copy(), quad_sp=quad_sp, t_s=now_s,
                          rejoin_offset=rejoin_offset, rejoin_t0_s=rejoin_t0,
                          eso_log=eso_log)
    out = CoreOutputs(quad_setpoint=quad_sp, rover_cmd=rover_cmd, rover_cmd_active=rover_active,
                      force_on_quad_n=f_quad, leader_pos_m=leader_pos, leader_vel_m_s=leader_vel,
                      follower_ref_m=ref_pos, role=role.copy())
    return new_state, out


class CompanionCore:
    """The pure step with its state held: ``core.step(inputs, now) -> outputs``.

    Construction computes the design (no I/O); the first ``step`` initialises the state from
    that tick's inputs. :func:`step` is the same computation as a pure function (a test shows
    the two agree).
    """

    def __init__(self, params: CoreParams | None = None) -> None:
        self.design = design(params or CoreParams())
        self.state: CoreState | None = None

    @property
    def params(self) -> CoreParams:
        return self.design.params

    def step(self, inputs: CoreInputs, now_s: float) -> CoreOutputs:
        if self.state is None:
            self.state = initial_state(self.design, inputs, now_s)
        self.state, out = step(self.state, inputs, now_s, self.design)
        return out

    def reset(self) -> None:
        """Forget the state; the next step starts afresh (e.g. after a link loss)."""
        self.state = None


__all__ = ["VARIANTS", "CompanionCore", "CoreDesign", "CoreInputs", "CoreOutputs", "CoreParams",
           "CoreState", "design", "fast_path_applies", "initial_state", "step", "step_numpy"]
