"""The follower's estimate of the leader, from the tether force alone (§2.4, eq. 48).

Three selectable position estimators (:attr:`EstimatorParams.kind`), with the force F on the
*follower* (the quad's ESO estimate, negated when the rover follows) and the follower's own
position x, world frame (ENU):

- ``"eq48"``: the paper's x̃ = F/k_c + x (eq. 48), per horizontal axis. It reads the tether as a
  spring along the axis; with the leader mostly *above* (a 6 m vertical tether), the horizontal
  force is only the stretch times the lean, so this underestimates the horizontal offset.
- ``"geometric"``: inverts the taut tether: the leader lies along F at the stretched length,
  x̃ = x + (l_0 + |F|/k_c)·F/|F| (3-D; its horizontal part is used). Exact when F̂ is; undefined
  when the tether is slack (|F| below ``slack_force_n``), where it falls back to the follower's
  own position.
- ``"kalman"``: a constant-velocity Kalman filter per horizontal axis whose measurement is the
  ``kalman_source`` estimate above; it gives the velocity as a filter state.

The leader's velocity for "with velocity estimation" comes from the Kalman state, or for the two
direct estimators from a filtered ("dirty") derivative v = s/(τ s + 1)·x̃, discretised exactly:
z⁺ = a z + (1 − a) x̃, v = (x̃ − z)/τ with a = exp(−T/τ). The paper says nothing of how its
velocity is obtained (reading notes, §2.4/48).

Pure and batched: every array has a leading batch axis; the Kalman covariance is carried per
batch element (it restarts at each role switch). The KF equations are written out batched and
checked against ``filterpy.kalman.KalmanFilter`` on single runs (tests/test_estimators.py);
Q is filterpy's ``Q_discrete_white_noise``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal

import numpy as np
from filterpy.common import Q_discrete_white_noise

from companion.core.model import F64
from companion.core.params import ParameterError, TetherParams, _check, col, vec

EstimatorKind = Literal["eq48", "geometric", "kalman"]


@dataclasses.dataclass(frozen=True)
class EstimatorParams:
    """Leader estimator settings."""

    kind: EstimatorKind = "geometric"
    """Which position estimator (module docstring). Default chosen by the experiments
    (README, "Leader estimators"): the geometric inversion tracks the leader's velocity with the
    least lag and error on the paper's geometry."""
    derivative_time_constant_s: float = 0.3
    """τ of the filtered derivative [s] for ``eq48``/``geometric``."""
    kalman_source: Literal["eq48", "geometric"] = "geometric"
    """What the Kalman filter measures."""
    kalman_accel_std_m_s2: float = 0.5
    """Leader acceleration noise of the constant-velocity model (white, per axis) [m/s²]."""
    kalman_meas_std_m: float = 0.05
    """Measurement noise of the position estimate [m]."""
    kalman_init_vel_std_m_s: float = 1.0
    """Initial velocity uncertainty after a reset [m/s]."""
    slack_force_n: float = 0.05
    """Below this |F| the tether counts as slack: no geometric direction [N]."""

    def __post_init__(self) -> None:
        if self.kind not in ("eq48", "geometric", "kalman"):
            raise ParameterError(f"EstimatorParams.kind must be eq48, geometric or kalman, "
                                 f"got {self.kind!r}")
        if self.kalman_source not in ("eq48", "geometric"):
            raise ParameterError("EstimatorParams.kalman_source must be eq48 or geometric")
        for name in ("derivative_time_constant_s", "kalman_accel_std_m_s2",
                     "kalman_meas_std_m", "kalman_init_vel_std_m_s"):
            _check("EstimatorParams." + name, getattr(self, name), positive=True)
        _check("EstimatorParams.slack_force_n", self.slack_force_n, nonneg=True)


@dataclasses.dataclass(frozen=True)
class EstimatorState:
    """Per batch element: derivative filter state ``lowpass`` ``(b, 2)`` [m], Kalman mean
    ``kf_x`` ``(b, 2 axes, 2)`` [m, m/s] and covariance ``kf_p`` ``(b, 2, 2)`` (shared by the two
    axes, which see the same model)."""

    lowpass: F64
    kf_x: F64
    kf_p: F64


def position_eq48(force_on_follower_n: F64, follower_pos_m: F64, tp: TetherParams) -> F64:
    """x̃ = F/k_c + x (eq. 48), horizontal ``(batch, 2)`` [m]."""
    out: F64 = force_on_follower_n[:, :2] / col(tp.stiffness_n_m) + follower_pos_m[:, :2]
    return out


def position_geometric(force_on_follower_n: F64, follower_pos_m: F64, tp: TetherParams,
                       slack_force_n: float) -> F64:
    """The leader's attachment point from the taut tether's direction and stretched length,
    ``(batch, 3)`` [m]; the follower's own position where |F| < ``slack_force_n``."""
    mag = np.sqrt(np.add.reduce(force_on_follower_n * force_on_follower_n, axis=1))  # = norm
    taut = mag >= max(slack_force_n, 1e-12)
    unit = np.divide(force_on_follower_n, mag[:, None], out=np.zeros_like(force_on_follower_n),
                     where=taut[:, None])
    length = vec(tp.rest_length_m) + mag / vec(tp.stiffness_n_m)
    out: F64 = follower_pos_m + np.where(taut, length, 0.0)[:, None] * unit
    return out


@functools.lru_cache(maxsize=16)
def _transition(dt_s: float) -> F64:
    f = np.array([[1.0, dt_s], [0.0, 1.0]])
    f.setflags(write=False)
    return f


_EYE2 = np.eye(2)[None]
_H = np.array([1.0, 0.0])[None, None, :]
_EYE2.setflags(write=False)
_H.setflags(write=False)


@functools.lru_cache(maxsize=16)
def process_noise(ep: EstimatorParams, dt_s: float) -> F64:
    """Q of the constant-velocity model, filterpy's discrete white-noise acceleration
    (computed once per parameter set and period, not per tick; read-only)."""
    q = np.asarray(Q_discrete_white_noise(dim=2, dt=dt_s, var=ep.kalman_accel_std_m_s2 ** 2))
    q.setflags(write=False)
    return q


def reset(pos_est_m: F64, ep: EstimatorParams) -> EstimatorState:
    """Start (or restart at a role switch) at the current position estimate ``(b, 2)``, zero
    velocity."""
    b = pos_est_m.shape[0]
    kf_x = np.zeros((b, 2, 2))
    kf_x[:, :, 0] = pos_est_m
    p0 = np.diag([ep.kalman_meas_std_m ** 2, ep.kalman_init_vel_std_m_s ** 2])
    return EstimatorState(lowpass=pos_est_m.copy(), kf_x=kf_x,
                          kf_p=np.broadcast_to(p0, (b, 2, 2)).copy())


def select(mask: F64, new: EstimatorState, old: EstimatorState) -> EstimatorState:
    """Element-wise choice between two states (``mask`` ``(b,)`` bool: take ``new``)."""
    return EstimatorState(lowpass=np.where(mask[:, None], new.lowpass, old.lowpass),
                          kf_x=np.where(mask[:, None, None], new.kf_x, old.kf_x),
                          kf_p=np.where(mask[:, None, None], new.kf_p, old.kf_p))


def measure(force_on_follower_n: F64, follower_pos_m: F64, tp: TetherParams,
            ep: EstimatorParams) -> F64:
    """The direct position estimate ``(b, 2)`` the chosen estimator works from."""
    kind = ep.kalman_source if ep.kind == "kalman" else ep.kind
    if kind == "eq48":
        return position_eq48(force_on_follower_n, follower_pos_m, tp)
    return position_geometric(force_on_follower_n, follower_pos_m, tp, ep.slack_force_n)[:, :2]


def step(state: EstimatorState, pos_meas_m: F64, ep: EstimatorParams,
         dt_s: float) -> tuple[EstimatorState, F64, F64]:
    """One control period: (new state, leader position ``(b, 2)`` [m], velocity ``(b, 2)``
    [m/s]) from the direct position estimate ``pos_meas_m`` ``(b, 2)``."""
    if ep.kind != "kalman":
        tau = ep.derivative_time_constant_s
        a = np.exp(-dt_s / tau)
        lowpass = a * state.lowpass + (1.0 - a) * pos_meas_m
        vel = (pos_meas_m - lowpass) / tau
        return dataclasses.replace(state, lowpass=lowpass), pos_meas_m, vel
    f = _transition(dt_s)
    q = process_noise(ep, dt_s)
    r = ep.kalman_meas_std_m ** 2
    x = np.einsum("ij,baj->bai", f, state.kf_x)                        # predict
    p = np.einsum("ij,bjk,lk->bil", f, state.kf_p, f) + q
    s = p[:, 0, 0] + r                                                  # H = [1 0]
    k = p[:, :, 0] / s[:, None]                                         # (b, 2)
    innov = pos_meas_m - x[:, :, 0]                                     # (b, 2 axes)
    x = x + k[:, None, :] * innov[:, :, None]
    i_kh = _EYE2 - k[:, :, None] * _H
    # Joseph form, as filterpy's update uses: (I − KH) P (I − KH)ᵀ + K R Kᵀ
    p = np.einsum("bij,bjk,blk->bil", i_kh, p, i_kh) + r * k[:, :, None] * k[:, None, :]
    return EstimatorState(lowpass=state.lowpass, kf_x=x, kf_p=p), x[:, :, 0], x[:, :, 1]
