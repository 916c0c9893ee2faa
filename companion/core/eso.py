"""Extended state observer of the tether force on the quadcopter (eqs. 26–35).

The model is the paper's: the 12 rigid-body states plus the three force components as states
with zero rate of change (eqs. 26–27), every rigid-body state measured (eq. 33), observable
(rank 15, eq. 34), gain by pole placement (``control.place``) with the observer faster than the
tracking loop (eq. 35).

What a real autopilot reports decides the inputs. PX4 and ArduPilot stream attitude, body
rates, local position and velocity, and the collective thrust they command
(ATTITUDE_TARGET.thrust, normalised 0…1, whose hover value is the MPC_THR_HOVER /
MOT_THST_HOVER parameter); neither reports the body torques U2–U4. Two readings, a named option
(:attr:`EsoParams.model`):

- ``"measured_attitude"`` (default): the thrust acceleration R(Φ,Θ,Ψ)·e₃·U1/m − g·e₃ is
  computed from the *measured* attitude and the reconstructed U1 and enters the velocity rows as
  a known input; the attitude-to-velocity couplings of the hover linearisation (ẍ ≈ gΘ,
  ÿ ≈ −gΦ) are replaced by it. The force estimate then needs no torque and no small-angle
  approximation.
- ``"paper_linear"``: eq. 35 as written, u_m = [δU1, U2, U3, U4] with the unreported torques
  set to zero. Its force estimate carries the small-angle error of the linearisation
  (tan Θ vs Θ) and a transient from the missing torques.

Discretisation: the observer model is discretised exactly (zero-order hold) at the control
period T and run as a *current* estimator (the newest measurement corrects the prediction
before the estimate is used): x̄ₖ = Φ x̂ₖ₋₁ + Γ uₖ₋₁, x̂ₖ = x̄ₖ + L (yₖ − C x̄ₖ), with L
placing the eigenvalues of Φ − L C Φ at exp(sᵢ T) for the continuous poles sᵢ of
:func:`observer_poles`.

Errors of the thrust reconstruction: U1 = thrust_norm · m g / hover_thrust_norm is exact when
the thrust is linear in the normalised command and the hover parameter is right; a hover value
off by ε biases the vertical force estimate by ε·U1 and the horizontal ones by ε·U1·tan(tilt).
ATTITUDE_TARGET carries the *commanded* thrust, so the rotor lag (τ_m ≈ 20 ms) shows as a short
transient in the estimate.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import control
import numpy as np

from companion.core import model as m
from companion.core.model import F64
from companion.core.params import ParameterError, QuadParams, Scalar, _check, unstack, vec

EsoModel = Literal["measured_attitude", "paper_linear"]
N_ESO = 15
FORCE = slice(12, 15)


@dataclasses.dataclass(frozen=True)
class EsoParams:
    """Tether-force observer settings."""

    model: EsoModel = "measured_attitude"
    """Which input model (module docstring); the default needs no torques."""
    pole_factor: float = 5.0
    """Observer poles are this many times faster than the tracking loop's translational
    bandwidth (:attr:`tracking_bandwidth_rad_s`) [-]. 5× gives a 2 % settling of the force
    estimate in ≈ 0.35 s (tests/test_eso.py) while keeping the discrete poles (at 50 Hz) at
    |z| ≈ 0.73, well inside the unit circle."""
    tracking_bandwidth_rad_s: float = 3.1
    """|λ| of the LQR-I loop's dominant translational poles, −2.2 ± 2.2j (printed by
    tests/test_world.py) [rad/s]."""
    pole_spread: float = 0.05
    """Relative spacing of the 15 distinct poles (place needs multiplicities ≤ rank C) [-]."""
    hover_thrust_norm: Scalar = 9.81 / 25.6
    """Normalised collective thrust at hover (PX4 MPC_THR_HOVER, ArduPilot MOT_THST_HOVER) [-];
    the SITL's value, m·g over 4·b·ω_max²."""
    resequence_window_s: float = 0.5
    """With stamped samples (:func:`resequence`, the companion over a link): how far back [s,
    autopilot clock, behind the newest position sample] a late sample is still put in its
    place and the observer re-run from there. 0: off — the observer steps once per control
    tick on the newest sample whatever its stamp (the in-process loop's way). 0.5 s covers the
    1–200 ms jitter of the chaos link (reliability.md §5) with room, and is the companion's
    telemetry watchdog: an older sample means a HOLD anyway."""

    def __post_init__(self) -> None:
        if self.model not in ("measured_attitude", "paper_linear"):
            raise ParameterError(f"EsoParams.model must be 'measured_attitude' or "
                                 f"'paper_linear', got {self.model!r}")
        for name in ("pole_factor", "tracking_bandwidth_rad_s", "hover_thrust_norm"):
            _check("EsoParams." + name, getattr(self, name), positive=True)
        _check("EsoParams.pole_spread", self.pole_spread, nonneg=True)
        _check("EsoParams.resequence_window_s", self.resequence_window_s, nonneg=True)
        if not np.all(np.asarray(self.hover_thrust_norm) < 1.0):
            raise ParameterError("EsoParams.hover_thrust_norm must be < 1")


@dataclasses.dataclass(frozen=True)
class EsoDesign:
    """The discrete observer: x̂ₖ = (I − L C)(Φ x̂ₖ₋₁ + Γ uₖ₋₁) + L yₖ, batched ``(batch|1, …)``."""

    phi: F64
    """Φ ``(b, 15, 15)``."""
    gamma: F64
    """Γ ``(b, 15, n_u)``."""
    gain: F64
    """L ``(b, 15, 12)``."""
    c: F64
    """C ``(12, 15)``."""
    model: EsoModel
    dt_s: float


def continuous_model(p: QuadParams, model: EsoModel) -> tuple[F64, F64, F64]:
    """(A, B, C) of the observer for a scalar parameter set.

    ``paper_linear``: A_o, B_o, C_o of eqs. 29–33 (inputs [δU1 U2 U3 U4]).
    ``measured_attitude``: A_o without the gΘ/−gΦ couplings, inputs the thrust acceleration
    [a_x a_y a_z] [m/s²] into the velocity rows.
    """
    a_o, b_o, c_o = m.extended_model(p)
    if model == "paper_linear":
        return a_o, b_o, c_o
    a = a_o.copy()
    a[m.X_D, m.THETA] = 0.0
    a[m.Y_D, m.PHI] = 0.0
    b = np.zeros((N_ESO, 3))
    b[m.X_D, 0] = b[m.Y_D, 1] = b[m.Z_D, 2] = 1.0
    return a, b, c_o


def observer_poles(ep: EsoParams) -> F64:
    """The 15 continuous observer poles [1/s]: −k·ω_t·(1 + spread·i), i = 0…14."""
    base = ep.pole_factor * ep.tracking_bandwidth_rad_s
    poles: F64 = -base * (1.0 + ep.pole_spread * np.arange(N_ESO, dtype=float))
    return poles


def design(p: QuadParams, ep: EsoParams, dt_s: float) -> EsoDesign:
    """Observer for each parameter set in a (possibly batched) ``p``; ``dt_s`` the control
    period [s]. Raises ParameterError if the model is not observable (rank < 15)."""
    n = max((np.asarray(getattr(p, f.name)).size for f in dataclasses.fields(p)), default=1)
    phis, gammas, gains = [], [], []
    c_o = np.zeros((12, N_ESO))
    for i in range(n):
        a, b, c_o = continuous_model(unstack(p, i), ep.model)
        rank = np.linalg.matrix_rank(control.obsv(a, c_o))   # eq. 34
        if rank != N_ESO:
            raise ParameterError(f"ESO model not observable: rank {rank} < {N_ESO}")
        sysd = control.c2d(control.ss(a, b, c_o, 0), dt_s, method="zoh")
        phi, gamma = np.asarray(sysd.A), np.asarray(sysd.B)
        z = np.exp(observer_poles(ep) * dt_s)
        # current estimator: eig(Φ − L C Φ) = z  ⇔  place on (Φᵀ, (CΦ)ᵀ)
        gain = np.asarray(control.place(phi.T, (c_o @ phi).T, z)).T
        phis.append(phi)
        gammas.append(gamma)
        gains.append(gain)
    return EsoDesign(phi=np.stack(phis), gamma=np.stack(gammas), gain=np.stack(gains), c=c_o,
                     model=ep.model, dt_s=dt_s)


def collective_thrust_n(thrust_norm: F64, p: QuadParams, ep: EsoParams) -> F64:
    """U1 [N] ``(batch,)`` from ATTITUDE_TARGET.thrust (normalised), via the hover parameter."""
    return thrust_norm * vec(p.hover_thrust_n) / vec(ep.hover_thrust_norm)


def input_vector(att_rad: F64, thrust_norm: F64, p: QuadParams, ep: EsoParams,
                 model: EsoModel) -> F64:
    """The observer input ``(batch, n_u)`` from the measured attitude ``(batch, 3)`` [rad]
    (Φ, Θ, Ψ, ENU/FLU ZYX) and the normalised thrust ``(batch,)``."""
    u1 = collective_thrust_n(thrust_norm, p, ep)
    if model == "paper_linear":
        u = np.zeros((att_rad.shape[0], 4))
        u[:, 0] = u1 - vec(p.hover_thrust_n)   # δU1; U2–U4 are not reported (zero)
        return u
    dirn = m.thrust_direction(att_rad[:, 0], att_rad[:, 1], att_rad[:, 2])
    acc = dirn * (u1 / vec(p.mass_kg))[:, None]
    acc[:, 2] -= vec(p.gravity_m_s2)
    return acc


def measurement(att_rad: F64, rates_rad_s: F64, pos_m: F64, vel_m_s: F64) -> F64:
    """y = C_o x ``(batch, 12)`` in the eq. 7 layout from the telemetry pieces (ENU, z up)."""
    y = np.empty((att_rad.shape[0], 12))
    y[:, m.ATT] = att_rad
    y[:, m.RATES] = rates_rad_s
    y[:, m.POS] = pos_m
    y[:, m.VEL] = vel_m_s
    return y


def initial_estimate(y: F64) -> F64:
    """x̂ at start-up ``(batch, 15)``: the measured states, zero force."""
    x = np.zeros((y.shape[0], N_ESO))
    x[:, :12] = y
    return x


def _rowwise(mat: F64, v: F64) -> F64:
    """Row-wise ``mat @ v``. einsum's own loops (no BLAS) give a row the same bits alone or in
    a batch (tests/test_sweep.py checks batch ≡ single runs)."""
    out: F64 = (np.einsum("ij,bj->bi", mat[0], v) if mat.shape[0] == 1
                else np.einsum("bij,bj->bi", mat, v))
    return out


def step(x_hat: F64, u_prev: F64, y: F64, d: EsoDesign) -> F64:
    """One observer update (eq. 35, discretised): the estimate ``(batch, 15)`` after the
    measurement ``y`` ``(batch, 12)``, given the input ``u_prev`` held over the last period."""
    x_bar = _rowwise(d.phi, x_hat) + _rowwise(d.gamma, u_prev)
    x_bar[:, m.PSI] = y[:, m.PSI] + np.angle(np.exp(1j * (x_bar[:, m.PSI] - y[:, m.PSI])))
    innov = y - x_bar[:, :12]
    return x_bar + _rowwise(d.gain, innov)


SampleKind = Literal["attitude", "position", "thrust"]


@dataclasses.dataclass(frozen=True)
class Sample:
    """One telemetry message's content, stamped on the autopilot's clock."""

    stamp_ms: int
    """The message's ``time_boot_ms`` [ms]."""
    kind: SampleKind
    values: F64
    """attitude: [Φ Θ Ψ p q r] (ENU/FLU, rad, rad/s); position: [x y z vx vy vz] (ENU, m,
    m/s); thrust: [normalised collective thrust]."""


@dataclasses.dataclass(frozen=True)
class SampleLog:
    """The observer on its samples' own clock (:func:`resequence`): the recent samples of each
    kind, by stamp, and the estimate after each position sample's correction."""

    att: tuple[tuple[int, F64], ...] = ()
    pos: tuple[tuple[int, F64], ...] = ()
    thrust: tuple[tuple[int, F64], ...] = ()
    post: tuple[tuple[int, F64], ...] = ()
    """(stamp of a position sample, x̂ ``(15,)`` after it), ascending."""
    late: int = 0
    """Samples that arrived after a newer one of their kind and were put in their place."""
    dropped: int = 0
    """Samples too old for the window (or repeated stamps), ignored."""


def _at(items: tuple[tuple[int, F64], ...], t_ms: float) -> F64 | None:
    """The newest item stamped at or before ``t_ms`` (the oldest if none is), None if empty."""
    best = None
    for st, v in items:
        if st <= t_ms + 1e-9:
            best = v
        else:
            break
    if best is None and items:
        best = items[0][1]
    return best


def resequence(log: SampleLog, new: tuple[Sample, ...], d: EsoDesign, p: QuadParams,
               ep: EsoParams, fallback_thrust_norm: float) -> SampleLog:
    """The observer fed by stamped samples in stamp order, whatever order they arrived in
    (batch of one).

    A link loses and reorders the autopilot's messages: stepping once per control tick on the
    newest one makes the observer predict a period of motion that a repeated sample then
    contradicts, and jump several periods at once when a late one is newer — each an innovation
    that reads as a tether force. Here each position sample (LOCAL_POSITION_NED: the
    translational measurement the force is estimated from) is a correction at its own stamp,
    the periods in between are predictions with the input of the newest attitude and thrust
    samples stamped before them (the control period's grid: the stamp gap rounded to periods),
    and a late sample re-runs the observer from the last estimate before it (kept for
    ``ep.resequence_window_s``). The estimate to use is ``post[-1]``: the force at the newest
    position sample. Without a thrust sample in the window, ``fallback_thrust_norm``."""
    dt_ms = 1000.0 * d.dt_s
    window_ms = 1000.0 * ep.resequence_window_s
    lists = {"attitude": list(log.att), "position": list(log.pos), "thrust": list(log.thrust)}
    newest_pos = log.pos[-1][0] if log.pos else None
    earliest: int | None = None
    late, dropped = log.late, log.dropped
    for smp in new:
        items = lists[smp.kind]
        st = int(smp.stamp_ms)
        stamps = [s for s, _ in items]
        floor = (newest_pos if newest_pos is not None else st) - window_ms
        if st in stamps or st < floor:
            dropped += 1
            continue
        if stamps and st < stamps[-1]:
            late += 1
        i = int(np.searchsorted(np.asarray(stamps, dtype=float), st))
        items.insert(i, (st, np.asarray(smp.values, dtype=float).reshape(-1)))
        if smp.kind == "position":
            newest_pos = st if newest_pos is None else max(newest_pos, st)
        earliest = st if earliest is None else min(earliest, st)
    if newest_pos is None or earliest is None:
        return dataclasses.replace(log, late=late, dropped=dropped)
    keep = newest_pos - window_ms
    att = tuple(x for x in lists["attitude"] if x[0] >= keep) or tuple(lists["attitude"][-1:])
    thr = tuple(x for x in lists["thrust"] if x[0] >= keep)   # none: the fallback
    pos = tuple(x for x in lists["position"] if x[0] >= keep)
    # restart from the last estimate before the earliest new sample (or the oldest kept one)
    post = [x for x in log.post if x[0] >= keep]
    base = [x for x in post if x[0] < earliest]
    if not base and post:
        base = post[:1]
    if not base:   # no estimate yet: start at the oldest position sample, zero force
        if not att:
            return SampleLog(att, pos, thr, (), late, dropped)
        y0 = _measurement_at(att, pos[0][0], pos[0][1])
        base = [(pos[0][0], initial_estimate(y0)[0])]
    out = list(base)
    t_prev, x = base[-1][0], base[-1][1][None]

    def u_at(t: float) -> F64:
        a = _at(att, t)
        th = _at(thr, t)
        assert a is not None
        tn = np.array([fallback_thrust_norm if th is None else float(th[0])])
        return input_vector(a[None, 0:3], tn, p, ep, d.model)

    max_steps = max(1, round(window_ms / dt_ms))
    for st, pv in pos:
        if st <= t_prev:
            continue
        n = min(max_steps, max(1, round((st - t_prev) / dt_ms)))
        for j in range(n - 1):
            x = _rowwise(d.phi, x) + _rowwise(d.gamma, u_at(t_prev + j * dt_ms))
        x = step(x, u_at(t_prev + (n - 1) * dt_ms), _measurement_at(att, st, pv), d)
        out.append((st, x[0].copy()))
        t_prev = st
    return SampleLog(att, pos, thr, tuple(out), late, dropped)


def _measurement_at(att: tuple[tuple[int, F64], ...], t_ms: float, pos_vel: F64) -> F64:
    a = _at(att, t_ms)
    assert a is not None
    return measurement(a[None, 0:3], a[None, 3:6], pos_vel[None, 0:3], pos_vel[None, 3:6])


def force_estimate_n(x_hat: F64) -> F64:
    """F̂_D, the estimated tether force on the quad ``(batch, 3)`` [N], world frame (z up)."""
    return x_hat[:, FORCE]
