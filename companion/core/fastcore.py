"""The steady tick of :func:`companion.core.core.step` at a batch of one, as one compiled kernel.

:func:`companion.core.core.step_numpy` is the readable reference: numpy, vectorised over the
batch, every paper equation in one function. At a batch of one — the companion on a vehicle —
it is about a hundred numpy calls on arrays of 2 to 15 numbers, 100 µs back to back and 200–300
µs in the companion's loop (cold caches between ticks). This module computes the same tick
for the common case, the *steady* tick (:func:`companion.core.core.fast_path_applies`):
no role switch, no pre-mission hold, no rejoin fading, not the ``method_28`` variant. Written
out element by element and compiled with numba, it mirrors, in order:

1. :func:`companion.core.eso.step` — the ESO's current-estimator update (eq. 35,
   discretised: x̄ = Φ x̂ + Γ u, yaw wrapped to the measurement, x̂⁺ = x̄ + L (y − C x̄)) on
   :func:`companion.core.eso.measurement`'s y (eq. 7 layout); skipped when the caller ran
   :func:`companion.core.eso.resequence` (stamped samples) and passes its estimate instead;
2. :func:`companion.core.eso.input_vector` — the next period's input (``measured_attitude``:
   the thrust acceleration R·e₃·U1/m − g·e₃, eqs. 4–6; ``paper_linear``: [δU1 0 0 0]);
3. :func:`companion.core.eso.force_estimate_n` and the follower's force (core step 2:
   F̂ for a quad follower, −F̂ for a rover follower) and
   :func:`companion.core.core._follower_kinematics`;
4. :func:`companion.core.estimators.measure` (eq. 48 or the geometric inversion) and
   :func:`companion.core.estimators.step` (filtered derivative, or the constant-velocity
   Kalman filter in Joseph form);
5. :func:`companion.core.admittance.reference` and :func:`companion.core.admittance.step`
   (eqs. 40–41, exact ZOH);
6. the quad setpoint of core step 5a (mission row when leading, admittance reference when
   following, Ṙ with ``quad_velocity_feedforward``) and the rover's cmd_vel of step 5b
   (v = Ṙ + k·(R − p), :func:`companion.core.rover.twist_from_planar_velocity`, eq. 47).

Equal to the reference up to round-off, not bit for bit: sums of products are taken in order
(numpy's einsum may group them otherwise), no FMA contraction (fastmath off), sin/cos/atan2 are
the C library's (numpy's SIMD arctan2 and its complex exp may differ by one ulp), and the ESO's
yaw wrap ``angle(exp(1j·e))`` is written ``atan2(sin e, cos e)`` as in :mod:`sitl.fastworld`.
Measured: ≤ 8.4e-14 relative (state and outputs) over the recorded trajectories of
tests/test_fastcore.py; the 100 s circle in closed loop on the kernel, in-process, keeps its
quad setpoints within 2.2e-14 m of the numpy run's.

Everything else — the switch ticks and their resets, ``hold_follower``, ``method_28``, a
rejoin in progress, batches of more than one, batched parameters — stays with the numpy step,
which remains the reference: this kernel adds no equation of its own.

The state stays an explicit value: the kernel reads the previous :class:`CoreState`'s arrays
and writes the new state and the outputs into one fresh array per call (:data:`N_OUT`), which
:func:`companion.core.core.step` hands out as views; nothing is kept between calls.

Nothing is compiled or written at import: numba is imported and the kernel jitted
(``cache=True``: later processes load it from ``__pycache__``) on the first :func:`tick` or
:func:`compile_now`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from companion.core import admittance, eso, estimators
from companion.core.model import F64
from companion.core.params import QuadParams, RoverParams, TetherParams, vec

# Columns of FastCore.par.
(P_HOVER_THRUST_N, P_HOVER_THRUST_NORM, P_MASS, P_GRAVITY, P_TETHER_K, P_TETHER_L0,
 P_SLACK_N, P_TAU, P_LOWPASS_A, P_KF_R, P_ROVER_POS_GAIN, P_HEADING_GAIN,
 P_MIN_SPEED) = range(13)
N_PAR = 13
# Entries of FastCore.flags.
(F_ESO_PAPER_LINEAR, F_MEASURE_GEOMETRIC, F_KALMAN, F_WITH_VELOCITY, F_VEL_FEEDFORWARD,
 F_ALLOW_REVERSE) = range(6)
N_FLAGS = 6
# The kernel's output vector: the new state's arrays, then the outputs that are not state.
O_ESO_X = 0          # x̂ (15)
O_ESO_U = 15         # the observer input for the next period (3 or 4; 4 reserved)
O_LOWPASS = 19       # derivative filter state (2)
O_KF_X = 21          # Kalman mean (2 axes, 2)
O_KF_P = 25          # Kalman covariance (2, 2)
O_ADM = 29           # admittance state (2 axes, 3)
O_LEADER_POS = 35    # (2)
O_LEADER_VEL = 37    # (2)
O_REF = 39           # the follower's reference R sent this tick (2)
O_QUAD_SP = 41       # quad setpoint (7)
O_ROVER_CMD = 48     # cmd_vel (2)
N_OUT = 50
MIN_SPEED_M_S = 1e-3
""":func:`companion.core.rover.twist_from_planar_velocity`'s default ``min_speed_m_s``, the
one :func:`companion.core.core.step_numpy` uses [m/s]."""


@dataclasses.dataclass(frozen=True)
class FastCore:
    """A :class:`companion.core.core.CoreDesign` with scalar parameters, packed once for the
    kernel (contiguous float64, the batch axis dropped)."""

    eso_phi: F64
    """Φ ``(15, 15)``."""
    eso_gamma: F64
    """Γ ``(15, n_u)``, n_u = 3 (``measured_attitude``) or 4 (``paper_linear``)."""
    eso_gain: F64
    """L ``(15, 12)``."""
    adm_phi: F64
    """The admittance's Φ ``(3, 3)``."""
    adm_gamma: F64
    """Its Γ ``(3, 2)``."""
    kf_f: F64
    """The Kalman transition ``(2, 2)``."""
    kf_q: F64
    """The Kalman process noise ``(2, 2)``."""
    par: F64
    """``(N_PAR,)``, columns ``P_*``."""
    flags: F64
    """``(N_FLAGS,)`` 0/1, entries ``F_*`` (float: one array type fewer to dispatch on)."""
    n_u: int


def _scalar(v: Any, name: str) -> float:
    a = vec(v)
    if a.size != 1:
        raise ValueError(f"{name}: the kernel is for one parameter set, got {a.size}")
    return float(a[0])


def pack(quad: QuadParams, tether: TetherParams, rover: RoverParams, ep: eso.EsoParams,
         est: estimators.EstimatorParams, d_eso: eso.EsoDesign,
         d_adm: admittance.AdmittanceDesign, *, control_dt_s: float, with_velocity: bool,
         velocity_feedforward: bool, rover_position_gain_1_s: float,
         rover_allow_reverse: bool) -> FastCore:
    """Pack one parameter set and its design for :func:`tick` (ValueError if batched). Every
    derived number is computed by the same numpy expression as in the reference (the hover
    thrust m·g, exp(−T/τ), Q), so the kernel starts from the same bits."""
    for name, arr in (("eso.phi", d_eso.phi), ("admittance.phi", d_adm.phi)):
        if arr.shape[0] != 1:
            raise ValueError(f"{name}: the kernel is for one parameter set, got {arr.shape[0]}")

    def c64(a: Any) -> F64:
        out = np.ascontiguousarray(a, dtype=np.float64)
        out.setflags(write=False)
        return out

    tau = est.derivative_time_constant_s
    cols = {P_HOVER_THRUST_N: _scalar(quad.hover_thrust_n, "hover_thrust_n"),
            P_HOVER_THRUST_NORM: _scalar(ep.hover_thrust_norm, "hover_thrust_norm"),
            P_MASS: _scalar(quad.mass_kg, "mass_kg"),
            P_GRAVITY: _scalar(quad.gravity_m_s2, "gravity_m_s2"),
            P_TETHER_K: _scalar(tether.stiffness_n_m, "stiffness_n_m"),
            P_TETHER_L0: _scalar(tether.rest_length_m, "rest_length_m"),
            P_SLACK_N: max(est.slack_force_n, 1e-12),        # as position_geometric
            P_TAU: tau, P_LOWPASS_A: float(np.exp(-control_dt_s / tau)),
            P_KF_R: est.kalman_meas_std_m ** 2,
            P_ROVER_POS_GAIN: rover_position_gain_1_s,
            P_HEADING_GAIN: _scalar(rover.heading_gain_1_s, "heading_gain_1_s"),
            P_MIN_SPEED: MIN_SPEED_M_S}
    assert sorted(cols) == list(range(N_PAR))
    par = np.array([cols[i] for i in range(N_PAR)])
    source = est.kalman_source if est.kind == "kalman" else est.kind
    flags = np.zeros(N_FLAGS)
    flags[F_ESO_PAPER_LINEAR] = d_eso.model == "paper_linear"
    flags[F_MEASURE_GEOMETRIC] = source == "geometric"
    flags[F_KALMAN] = est.kind == "kalman"
    flags[F_WITH_VELOCITY] = with_velocity
    flags[F_VEL_FEEDFORWARD] = velocity_feedforward
    flags[F_ALLOW_REVERSE] = rover_allow_reverse
    return FastCore(eso_phi=c64(d_eso.phi[0]), eso_gamma=c64(d_eso.gamma[0]),
                    eso_gain=c64(d_eso.gain[0]), adm_phi=c64(d_adm.phi[0]),
                    adm_gamma=c64(d_adm.gamma[0]),
                    kf_f=c64(np.array([[1.0, control_dt_s], [0.0, 1.0]])),   # _transition
                    kf_q=c64(estimators.process_noise(est, control_dt_s)), par=c64(par),
                    flags=c64(flags), n_u=int(d_eso.gamma.shape[2]))


@functools.cache
def _kernel() -> Callable[..., Any]:
    """The jitted kernel, compiled (or loaded from numba's cache) on first use."""
    import numba

    kernel: Callable[..., Any] = numba.njit(cache=True)(_tick_kernel)
    return kernel


def tick(fc: FastCore, eso_x: F64, eso_u: F64, run_eso: bool, att: F64, rates: F64, pos: F64,
         vel: F64, thrust_norm: F64, lowpass: F64, kf_x: F64, kf_p: F64, adm: F64,
         rover_pos: F64, rover_yaw: F64, mission: F64, role: int) -> F64:
    """One steady tick (batch of one; every array with its leading batch axis of 1, as in
    :class:`companion.core.core.CoreState` and :class:`companion.core.core.CoreInputs`):
    the new state and the outputs, laid out as ``O_*`` in a new ``(N_OUT,)`` array.
    ``run_eso`` False: ``eso_x`` is already this tick's estimate (resequenced)."""
    out: F64 = _kernel()(eso_x, eso_u, run_eso, att, rates, pos, vel, thrust_norm, lowpass,
                         kf_x, kf_p, adm, rover_pos, rover_yaw, mission, role, fc.eso_phi,
                         fc.eso_gamma, fc.eso_gain, fc.adm_phi, fc.adm_gamma, fc.kf_f, fc.kf_q,
                         fc.par, fc.flags)
    return out


def compile_now() -> None:
    """Compile (or load) the kernel now for the companion's array layouts, e.g. at start-up
    or before timing (the core reads no clock: the caller times it)."""
    z = np.zeros

    def ro(shape: int | tuple[int, ...]) -> F64:   # pack's arrays are read-only: own type
        a = np.ones(shape)
        a.setflags(write=False)
        return a

    # one signature serves both ESO models (n_u = 3 or 4 is a shape, not a type)
    _kernel()(z((1, 15)), z((1, 3)), True, z((1, 3)), z((1, 3)), z((1, 3)), z((1, 3)), z(1),
              z((1, 2)), z((1, 2, 2)), z((1, 2, 2)), z((1, 2, 3)), z((1, 2)), z(1), z((1, 7)),
              0, ro((15, 15)), ro((15, 3)), ro((15, 12)), ro((3, 3)), ro((3, 2)), ro((2, 2)),
              ro((2, 2)), ro(N_PAR), ro(N_FLAGS))


def _tick_kernel(eso_x: F64, eso_u: F64, run_eso: bool, att: F64, rates: F64, pos: F64,
                 vel: F64, thrust: F64, lowpass: F64, kf_x: F64, kf_p: F64, adm: F64,
                 rover_pos: F64, rover_yaw: F64, mission: F64, role: int,
                 phi: F64, gamma: F64, gain: F64, a_phi: F64, a_gamma: F64, kf_f: F64,
                 kf_q: F64, par: F64, flags: F64) -> F64:
    """The kernel (plain Python; :func:`_kernel` jits it). Arguments as :func:`tick`'s, then
    :class:`FastCore`'s arrays. Each block names the numpy function it mirrors, in its
    operation order."""
    out = np.zeros(N_OUT)
    n_u = gamma.shape[1]
    quad_follows = role == 1     # roles.ROVER_LEADS
    quad_leads = role == 0       # roles.QUAD_LEADS
    # eso.measurement: y in the eq. 7 layout [Φ Φ̇ Θ Θ̇ Ψ Ψ̇ x ẋ y ẏ z ż]
    y = np.empty(12)
    for j in range(3):
        y[2 * j] = att[0, j]
        y[2 * j + 1] = rates[0, j]
        y[6 + 2 * j] = pos[0, j]
        y[7 + 2 * j] = vel[0, j]
    x = out[O_ESO_X:O_ESO_X + 15]
    if run_eso:
        # eso.step: x̄ = Φ x̂ + Γ u; Ψ̄ wrapped to the measured yaw; x̂⁺ = x̄ + L (y − x̄[:12])
        x_bar = np.empty(15)
        for i in range(15):
            acc = 0.0
            for j in range(15):
                acc += phi[i, j] * eso_x[0, j]
            acc_u = 0.0
            for j in range(n_u):
                acc_u += gamma[i, j] * eso_u[0, j]
            x_bar[i] = acc + acc_u
        e_psi = x_bar[4] - y[4]
        x_bar[4] = y[4] + math.atan2(math.sin(e_psi), math.cos(e_psi))
        innov = np.empty(12)
        for j in range(12):
            innov[j] = y[j] - x_bar[j]
        for i in range(15):
            acc = 0.0
            for j in range(12):
                acc += gain[i, j] * innov[j]
            x[i] = x_bar[i] + acc
    else:
        for i in range(15):
            x[i] = eso_x[0, i]
    # eso.input_vector (collective_thrust_n: U1 = thrust·m g / hover_thrust_norm)
    u1 = thrust[0] * par[P_HOVER_THRUST_N] / par[P_HOVER_THRUST_NORM]
    if flags[F_ESO_PAPER_LINEAR] != 0.0:
        out[O_ESO_U] = u1 - par[P_HOVER_THRUST_N]       # δU1; U2–U4 not reported (zero)
    else:   # model.thrust_direction (eqs. 4–6) · U1/m − g e₃
        cf, sf = math.cos(att[0, 0]), math.sin(att[0, 0])
        ct, st = math.cos(att[0, 1]), math.sin(att[0, 1])
        cp, sp = math.cos(att[0, 2]), math.sin(att[0, 2])
        a_thr = u1 / par[P_MASS]
        out[O_ESO_U] = (cf * st * cp + sf * sp) * a_thr
        out[O_ESO_U + 1] = (cf * st * sp - sf * cp) * a_thr
        out[O_ESO_U + 2] = cf * ct * a_thr - par[P_GRAVITY]
    # core step 2: the force on the follower (eso.force_estimate_n, negated for a rover
    # follower) and its position (core._follower_kinematics; its velocity serves only resets)
    f0 = x[12] if quad_follows else -x[12]
    f1 = x[13] if quad_follows else -x[13]
    f2 = x[14] if quad_follows else -x[14]
    if quad_follows:
        p0, p1 = pos[0, 0], pos[0, 1]
    else:
        p0, p1 = rover_pos[0, 0], rover_pos[0, 1]
    # estimators.measure: position_geometric or position_eq48, horizontal part
    k_c = par[P_TETHER_K]
    if flags[F_MEASURE_GEOMETRIC] != 0.0:
        mag = math.sqrt((f0 * f0 + f1 * f1) + f2 * f2)
        if mag >= par[P_SLACK_N]:
            length = par[P_TETHER_L0] + mag / k_c
            m0 = p0 + length * (f0 / mag)
            m1 = p1 + length * (f1 / mag)
        else:
            m0 = p0 + 0.0 * 0.0
            m1 = p1 + 0.0 * 0.0
    else:
        m0 = f0 / k_c + p0
        m1 = f1 / k_c + p1
    # estimators.step
    lp = out[O_LOWPASS:O_LOWPASS + 2]
    kx = out[O_KF_X:O_KF_X + 4]          # [axis 0: pos, vel, axis 1: pos, vel]
    kp = out[O_KF_P:O_KF_P + 4]          # row-major 2×2
    if flags[F_KALMAN] == 0.0:           # filtered derivative
        a = par[P_LOWPASS_A]
        tau = par[P_TAU]
        lp[0] = a * lowpass[0, 0] + (1.0 - a) * m0
        lp[1] = a * lowpass[0, 1] + (1.0 - a) * m1
        out[O_LEADER_POS] = m0
        out[O_LEADER_POS + 1] = m1
        out[O_LEADER_VEL] = (m0 - lp[0]) / tau
        out[O_LEADER_VEL + 1] = (m1 - lp[1]) / tau
        for ax in range(2):
            for j in range(2):
                kx[2 * ax + j] = kf_x[0, ax, j]
                kp[2 * ax + j] = kf_p[0, ax, j]
    else:                                # constant-velocity Kalman filter, H = [1 0]
        lp[0] = lowpass[0, 0]
        lp[1] = lowpass[0, 1]
        r = par[P_KF_R]
        pp = np.empty((2, 2))            # predict: F P Fᵀ + Q
        for i in range(2):
            for el in range(2):
                acc = 0.0
                for j in range(2):
                    for k in range(2):
                        acc += kf_f[i, j] * kf_p[0, j, k] * kf_f[el, k]
                pp[i, el] = acc + kf_q[i, el]
        s = pp[0, 0] + r
        g0 = pp[0, 0] / s
        g1 = pp[1, 0] / s
        meas = (m0, m1)
        for ax in range(2):
            xp0 = kf_f[0, 0] * kf_x[0, ax, 0] + kf_f[0, 1] * kf_x[0, ax, 1]
            xp1 = kf_f[1, 0] * kf_x[0, ax, 0] + kf_f[1, 1] * kf_x[0, ax, 1]
            innov_ax = meas[ax] - xp0
            kx[2 * ax] = xp0 + g0 * innov_ax
            kx[2 * ax + 1] = xp1 + g1 * innov_ax
        ikh = np.empty((2, 2))           # I − K H
        ikh[0, 0] = 1.0 - g0
        ikh[0, 1] = 0.0 - g0 * 0.0
        ikh[1, 0] = 0.0 - g1
        ikh[1, 1] = 1.0 - g1 * 0.0
        gk = (g0, g1)
        for i in range(2):               # Joseph form: (I − KH) P (I − KH)ᵀ + K R Kᵀ
            for el in range(2):
                acc = 0.0
                for j in range(2):
                    for k in range(2):
                        acc += ikh[i, j] * pp[j, k] * ikh[el, k]
                kp[2 * i + el] = acc + r * gk[i] * gk[el]
        out[O_LEADER_POS] = kx[0]
        out[O_LEADER_POS + 1] = kx[2]
        out[O_LEADER_VEL] = kx[1]
        out[O_LEADER_VEL + 1] = kx[3]
    # admittance.reference (the state at this tick) and admittance.step (eqs. 40–41)
    with_vel = flags[F_WITH_VELOCITY] != 0.0
    forces = (f0, f1)
    for ax in range(2):
        u_f = forces[ax]
        u_v = out[O_LEADER_VEL + ax] if with_vel else 0.0
        out[O_REF + ax] = adm[0, ax, 0]
        for i in range(3):
            acc_s = (a_phi[i, 0] * adm[0, ax, 0] + a_phi[i, 1] * adm[0, ax, 1]) \
                + a_phi[i, 2] * adm[0, ax, 2]
            acc_u = a_gamma[i, 0] * u_f + a_gamma[i, 1] * u_v
            out[O_ADM + 3 * ax + i] = acc_s + acc_u
    ref_p0, ref_p1 = adm[0, 0, 0], adm[0, 1, 0]
    ref_v0, ref_v1 = adm[0, 0, 1], adm[0, 1, 1]
    # core step 5a: the mission row when leading, the admittance reference when following
    for j in range(7):
        out[O_QUAD_SP + j] = mission[0, j]
    if quad_follows:
        out[O_QUAD_SP] = ref_p0
        out[O_QUAD_SP + 1] = ref_p1
        ff = flags[F_VEL_FEEDFORWARD] != 0.0
        out[O_QUAD_SP + 3] = ref_v0 if ff else 0.0
        out[O_QUAD_SP + 4] = ref_v1 if ff else 0.0
    # core step 5b, rover.twist_from_planar_velocity (computed as the reference does, sent
    # only while the quad leads)
    kpos = par[P_ROVER_POS_GAIN]
    c0 = ref_v0 + kpos * (ref_p0 - rover_pos[0, 0])
    c1 = ref_v1 + kpos * (ref_p1 - rover_pos[0, 1])
    speed = math.hypot(c0, c1)
    two_pi = 2.0 * np.pi
    err = (math.atan2(c1, c0) - rover_yaw[0] + np.pi) % two_pi - np.pi      # rover.wrap_angle
    sign = 1.0
    if flags[F_ALLOW_REVERSE] != 0.0 and abs(err) > 0.5 * np.pi:
        err = (err + np.pi + np.pi) % two_pi - np.pi
        sign = -1.0
    if quad_leads and speed > par[P_MIN_SPEED]:
        out[O_ROVER_CMD] = sign * speed * math.cos(err)
        out[O_ROVER_CMD + 1] = par[P_HEADING_GAIN] * err
    return out
