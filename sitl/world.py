"""The simulated world: the quadcopter with its emulated autopilot, the rover, and the tether
between them, integrated together with a fixed-step RK4.

World state, shape ``(batch, 23)``, all in the world frame (ENU, z up, SI units):

- ``[0:16]``  the quadcopter (:mod:`sitl.quad`: eq. 7 states, then rotor speeds),
- ``[16:19]`` the autopilot's integral state ξ = ∫(r − y) [m·s] (eq. 20),
- ``[19:23]`` the rover (:mod:`sitl.rover`: x, y, Θ, V).

Per step the inputs are held (zero-order hold): the autopilot's position setpoint
``(batch, 7)`` (:mod:`sitl.autopilot`), the rover's ``cmd_vel`` ``(batch, 2)``, and the wind
``(batch, 3)`` [m/s]. The tether force is computed inside the right-hand side from the current
positions, so the coupling is integrated, not lagged. Pure functions; a ``numpy.random.Generator``
is an argument wherever randomness enters (wind gusts here, sensor noise in :mod:`sitl.sense`).
"""

from __future__ import annotations

import dataclasses
import weakref

import numpy as np

from companion.core import model as m
from companion.core.model import F64
from companion.core.params import WorldParams, col, vec
from sitl import autopilot, fastworld, quad, rover, tether

QUAD = slice(0, quad.N_QUAD)
INTEG = slice(quad.N_QUAD, quad.N_QUAD + autopilot.N_INTEGRATOR)
ROVER = slice(INTEG.stop, INTEG.stop + rover.N_ROVER)
N_WORLD = ROVER.stop
QUAD_POS = np.array(m.POS)
QUAD_VEL = np.array(m.VEL)
ROVER_XY = np.array([ROVER.start + rover.RX, ROVER.start + rover.RY])


@dataclasses.dataclass(frozen=True)
class WorldModel:
    """Parameters plus what is derived from them once, at start-up (LQR gains, mixer)."""

    params: WorldParams
    gains: autopilot.LqrDesign
    mixer: F64
    mixer_inv: F64
    drag_on: bool
    """Body drag (and so wind) acts: evaluated once, not per right-hand side."""


def build(params: WorldParams) -> WorldModel:
    """Design the autopilot and the mixer for ``params`` (scalar or batched)."""
    mixer = quad.mixer_matrix(params.quad)
    return WorldModel(params=params, gains=autopilot.design(params.quad, params.lqr),
                      mixer=mixer, mixer_inv=np.linalg.inv(mixer),
                      drag_on=bool(np.any(vec(params.quad.aero_drag_n_s2_m2) > 0)))


@dataclasses.dataclass(frozen=True)
class Inputs:
    """What is held over one physics step."""

    setpoint: F64
    """Autopilot position setpoint rows ``(batch, 7)``: [x y z vx vy vz yaw] [m, m/s, rad]."""
    rover_cmd: F64
    """Rover command ``(batch, 2)``: [V, ω] [m/s, rad/s] (cmd_vel linear.x, angular.z)."""
    wind_m_s: F64
    """Wind velocity ``(batch, 3)`` [m/s]."""
    extra_force_n: F64 | None = None
    """Any further world-frame force on the quad ``(batch, 3)`` [N] (tests, a snag); None = 0."""


def initial_state(wm: WorldModel, batch: int, quad_pos_m: F64 | None = None,
                  rover_pose: F64 | None = None) -> F64:
    """The quad hovering at ``quad_pos_m`` (``(batch|1, 3)``; default l_0 straight above the
    origin: the tether just taut, zero tension), rover at rest at ``rover_pose``
    (``(batch|1, 3)``: x, y, Θ; default the origin, facing +x)."""
    p = wm.params
    x = np.zeros((batch, N_WORLD))
    if quad_pos_m is None:
        quad_pos_m = np.array([0.0, 0.0, 0.0])
        quad_pos_m = np.broadcast_to(quad_pos_m, (batch, 3)).copy()
        quad_pos_m[:, 2] = vec(p.tether.rest_length_m)
    x[:, QUAD] = quad.hover_state(p.quad, batch, quad_pos_m)
    if rover_pose is not None:
        x[:, ROVER.start:ROVER.start + 3] = rover_pose
    return x


def rover_attach_m(x: F64) -> F64:
    """The tether's attachment on the rover, ``(batch, 3)`` [m]: the rover's centre (eq. 39
    attaches both ends at the centres of mass; the ground plane is z = 0)."""
    pt = np.zeros((x.shape[0], 3))
    pt[:, :2] = x[:, ROVER_XY]
    return pt


def tether_force_on_quad_n(x: F64, wm: WorldModel) -> F64:
    """Ground truth: the tether's force on the quad ``(batch, 3)`` [N] in state ``x``."""
    return tether.force_on_quad_n(x[:, QUAD_POS], rover_attach_m(x), wm.params.tether)


def rhs(x: F64, u: Inputs, wm: WorldModel) -> F64:
    """dx/dt of the whole world, ``(batch, 23)``."""
    p = wm.params
    xq = x[:, QUAD]
    f_tether = tether_force_on_quad_n(x, wm)
    f_ext = f_tether if u.extra_force_n is None else f_tether + u.extra_force_n
    if wm.drag_on:
        f_ext = f_ext + quad.drag_force_n(xq[:, m.VEL], u.wind_m_s, p.quad)
    wrench = autopilot.wrench_command(xq[:, :m.N_STATE], x[:, INTEG], u.setpoint, wm.gains, p.quad)
    omega_cmd = quad.rotor_speed_command(wrench, p.quad, p.motor, wm.mixer_inv)
    dx = np.empty_like(x)
    dx[:, QUAD] = quad.rhs(xq, omega_cmd, f_ext, p.quad, p.motor, wm.mixer)
    dx[:, INTEG] = autopilot.integrator_rate(xq[:, :m.N_STATE], u.setpoint)
    pull = -f_tether if p.tether.rover_feels_pull else None
    dx[:, ROVER] = rover.rhs(x[:, ROVER], rover.clamp_command(u.rover_cmd, p.rover), pull, p.rover)
    return dx


def step(x: F64, u: Inputs, dt: float, wm: WorldModel) -> F64:
    """One classical RK4 step of length ``dt`` [s] with the inputs held: the readable numpy
    reference; :func:`advance` computes the same with the compiled kernel."""
    k1 = rhs(x, u, wm)
    k2 = rhs(x + 0.5 * dt * k1, u, wm)
    k3 = rhs(x + 0.5 * dt * k2, u, wm)
    k4 = rhs(x + dt * k3, u, wm)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def advance(wm: WorldModel, x: F64, u: Inputs, n_steps: int, dt: float) -> F64:
    """``n_steps`` RK4 steps of length ``dt`` [s] with ``u`` held: ``n_steps`` calls of
    :func:`step` up to round-off, computed by the compiled kernel of :mod:`sitl.fastworld`
    (compiled on the first call). Returns the new state; ``x`` is not modified."""
    return fastworld.advance(_packed(wm), x, u, n_steps, dt)


_PACKED: dict[int, fastworld.FastWorld] = {}
"""fastworld.pack(wm) per live WorldModel (keyed by id, dropped when the model is collected)."""


def _packed(wm: WorldModel) -> fastworld.FastWorld:
    fw = _PACKED.get(id(wm))
    if fw is None:
        fw = fastworld.pack(wm)
        _PACKED[id(wm)] = fw
        weakref.finalize(wm, _PACKED.pop, id(wm), None)
    return fw


def wind_gust_update(gust_m_s: F64, dt: float, wm: WorldModel, normals: F64) -> F64:
    """Advance the horizontal gusts ``(batch, 2)`` [m/s] by ``dt`` with standard normal draws
    ``normals`` ``(batch, 2)``: an exactly discretised Ornstein–Uhlenbeck process with the
    stationary std and time constant of WindParams."""
    w = wm.params.wind
    a = np.exp(-dt / col(w.gust_time_constant_s))
    s = col(w.gust_std_m_s) * np.sqrt(1.0 - a * a)
    return a * gust_m_s + s * normals


def wind_step(gust_m_s: F64, dt: float, wm: WorldModel, rng: np.random.Generator) -> F64:
    """:func:`wind_gust_update` drawing from ``rng``."""
    return wind_gust_update(gust_m_s, dt, wm, rng.standard_normal(gust_m_s.shape))


def wind_vector(gust_m_s: F64, wm: WorldModel) -> F64:
    """Wind velocity ``(batch, 3)`` [m/s]: steady part plus gusts, horizontal."""
    w = wm.params.wind
    out = np.zeros((gust_m_s.shape[0], 3))
    out[:, 0] = vec(w.steady_x_m_s) + gust_m_s[:, 0]
    out[:, 1] = vec(w.steady_y_m_s) + gust_m_s[:, 1]
    return out


def hold_inputs(x: F64, wm: WorldModel) -> Inputs:
    """Inputs that hold the quad where it is (yaw too) and stop the rover, no wind."""
    sp = np.zeros((x.shape[0], autopilot.N_SETPOINT))
    sp[:, autopilot.SP_POS] = x[:, QUAD_POS]
    sp[:, autopilot.SP_YAW] = x[:, m.PSI]
    return Inputs(setpoint=sp, rover_cmd=np.zeros((x.shape[0], 2)),
                  wind_m_s=np.zeros((x.shape[0], 3)))


def simulate(wm: WorldModel, x0: F64, u: Inputs, duration_s: float,
             record_every: int = 1, rng: np.random.Generator | None = None) -> tuple[F64, F64]:
    """Integrate from ``x0`` for ``duration_s`` with constant setpoint and rover command (wind
    from ``rng`` when WindParams is on). Returns (t ``(n,)`` [s], states ``(n, batch, 23)``)
    recorded every ``record_every`` steps, the initial state included. Runs on :func:`advance`
    (the compiled kernel), equal to a loop of :func:`step` up to round-off."""
    dt = wm.params.physics_dt_s
    n_steps = round(duration_s / dt)
    x = np.array(x0, dtype=float)
    ts, xs = [0.0], [x.copy()]
    gust = np.zeros((x.shape[0], 2))
    if wm.params.wind.enabled and rng is None:
        raise ValueError("wind is on: pass a seeded numpy.random.Generator as rng")
    k = 0
    while k < n_steps:
        if wm.params.wind.enabled:   # the gust changes every step
            assert rng is not None
            gust = wind_step(gust, dt, wm, rng)
            x = advance(wm, x, dataclasses.replace(u, wind_m_s=wind_vector(gust, wm)), 1, dt)
            k += 1
        else:                        # up to the next recorded step in one call
            n = min(record_every - k % record_every, n_steps - k)
            x = advance(wm, x, u, n, dt)
            k += n
        if k % record_every == 0:
            ts.append(k * dt)
            xs.append(x.copy())
    return np.asarray(ts), np.stack(xs)
