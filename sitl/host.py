"""The world behind the endpoints: one simulated pair (batch of one) that the MAVLink side (the
quad's autopilot emulation) and the Zenoh side (the rover node) both attach to.

The host owns the world state and the simulated clock and holds the newest inputs each side
delivers: the autopilot's position setpoint (ENU row, what the flight-mode logic decided to fly)
and the rover's wheel command (``cmd_vel`` after the rover node's deadline and clamps). Each
``advance(dt)`` integrates the physics with those inputs held. No sockets and no wall clock here:
the serve loop decides *when* to advance (lockstep: when the companion has answered a tick;
real time: from the wall clock) and the adapters translate the wire to and from these values.

Frames: everything here is the paper's ENU/FLU; the MAVLink adapter converts to NED at the wire.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from companion.core import model as m
from companion.core.model import F64
from companion.core.params import WorldParams
from companion.core.telemetry import QuadTelemetry, RoverOdometry
from sitl import rover, sense, world
from sitl.faults import WorldFaults
from sitl.loop import N_NOISE_QUAD, N_NOISE_ROVER, NoiseStream


@dataclasses.dataclass(frozen=True)
class Truth:
    """SITL-only ground truth, for evaluation (DEBUG_VECT / NAMED_VALUE_FLOAT), never control."""

    tether_force_on_quad_n: F64
    """(3,) [N] ENU."""
    tether_length_m: float
    rover_pose: F64
    """(3,): x, y [m] ENU, heading [rad]."""
    quad_pos_m: F64
    """(3,) [m] ENU."""


GROUND_CHECK_ABOVE_M = 1.0
"""Above this height [m] the quad cannot reach the ground plane within one tick, so
:meth:`WorldHost.advance` integrates the tick in one compiled call; below it, step by step
with the ground clamp after each step."""


class WorldHost:
    """One vehicle pair in a world, stepped on demand (module docstring)."""

    def __init__(self, params: WorldParams, quad_pos_m: F64, rover_pose: F64,
                 seed: int = 0) -> None:
        self.params = params
        self.model = world.build(params)
        self.x = world.initial_state(self.model, 1, np.asarray(quad_pos_m, float)[None],
                                     np.asarray(rover_pose, float)[None])
        self.t_s = 0.0
        self.setpoint = world.hold_inputs(self.x, self.model).setpoint[0].copy()
        """The autopilot's current position setpoint (7,) ENU: [x y z vx vy vz yaw]."""
        self.rover_cmd = np.zeros(2)
        """The rover's current wheel command (2,): [V m/s, ω rad/s]."""
        self._noise = (NoiseStream([seed], N_NOISE_QUAD + N_NOISE_ROVER)
                       if params.noise.enabled else None)
        self._wind = NoiseStream([seed + 1_000_003], 2) if params.wind.enabled else None
        self._gust = np.zeros((1, 2))
        self.motors_on = True
        """False: the rotors are stopped (disarmed, or landed). The quad then rests on the
        ground plane z = 0 (or, if it is above it, falls ballistically until it gets there);
        the world itself has no ground contact and no notion of arming, so this is where the
        autopilot emulation's "disarmed" becomes physics. True (the default) leaves the
        world exactly as before, plus a ground plane the quad cannot sink through."""

    def hold_here(self) -> None:
        """Setpoint := where the quad is, level, current yaw (a hold / loiter)."""
        self.setpoint = world.hold_inputs(self.x, self.model).setpoint[0].copy()

    def advance(self, dt_s: float) -> None:
        """Integrate ``dt_s`` [s] (a whole number of physics steps) with the inputs held."""
        dt_p = self.params.physics_dt_s
        n = round(dt_s / dt_p)
        if n < 1 or abs(n * dt_p - dt_s) > 1e-9:
            raise ValueError(f"advance({dt_s}) is not a whole number of {dt_p} s physics steps")
        self._telemetry = None
        wind = np.zeros((1, 3))
        u = world.Inputs(setpoint=self.setpoint[None].copy(),
                         rover_cmd=self.rover_cmd[None].copy(), wind_m_s=wind)
        # sitl/faults.py: a tether fault's world model and a gust's wind, held over the tick
        wm = self.model if self.faults is None else self.faults.model_at(self.t_s, self.model)
        gust = None if self.faults is None else self.faults.wind_at(self.t_s)
        if (self._wind is None and gust is None and self.motors_on
                and not (self.ground_contact and self.x[0, m.Z] < GROUND_CHECK_ABOVE_M)):
            # nothing to do between the physics steps: one call of the compiled kernel
            # (the same numbers as n single steps, bit for bit)
            self.x = world.advance(wm, self.x, u, n, dt_p)
            self.t_s += n * dt_p
            return
        for _ in range(n):
            if self._wind is not None:
                self._gust = world.wind_gust_update(self._gust, dt_p, self.model,
                                                    self._wind.next())
                u = dataclasses.replace(u, wind_m_s=world.wind_vector(self._gust, self.model))
            if gust is not None:
                u = dataclasses.replace(u, wind_m_s=(wind if self._wind is None else
                                                     world.wind_vector(self._gust, self.model))
                                        + gust)
            self.x = world.advance(wm, self.x, u, 1, dt_p)
            if not self.motors_on:
                self._rotors_stopped(dt_p)
            elif self.ground_contact and self.x[0, m.Z] < 0.0:
                self.x[0, m.Z] = 0.0
                self.x[0, m.Z_D] = max(0.0, float(self.x[0, m.Z_D]))
        self.t_s += n * dt_p

    faults: WorldFaults | None = None
    """Gusts and tether faults (:class:`sitl.faults.WorldFaults`; set by serve's
    ``--fault``); None leaves the world exactly as without."""

    ground_contact = False
    """Clamp the flying quad at z >= 0 (set per instance by the MAVLink serve loop; off by
    default so the paper's free-space world is unchanged)."""

    def _rotors_stopped(self, dt_s: float) -> None:
        """Overwrite the quad's rows after a step: resting on the ground with the rotors
        stopped and the autopilot's integrator cleared, or falling freely while above it."""
        x = self.x[0]
        g = float(np.asarray(self.params.quad.gravity_m_s2).reshape(-1)[0])
        if x[m.Z] > 0.0 and not self.resting():
            x[m.Z_D] = x[m.Z_D] - g * dt_s
            x[m.Z] = max(0.0, x[m.Z] + x[m.Z_D] * dt_s)
            if x[m.Z] > 0.0:
                x[m.N_STATE:world.QUAD.stop] = 0.0
                return
        if self._rest_xy is None:   # where it touched down, read before the rows are cleared
            self._rest_xy = (float(x[m.X]), float(x[m.Y]))
        psi = x[m.PSI]
        x[:m.N_STATE] = 0.0
        x[m.X], x[m.Y] = self._rest_xy
        x[m.PSI] = psi
        x[m.N_STATE:world.QUAD.stop] = 0.0
        x[world.INTEG] = 0.0

    _rest_xy: tuple[float, float] | None = None

    def resting(self) -> bool:
        """Rotors stopped and the quad on the ground (z = 0, not moving)."""
        return (not self.motors_on and self.x[0, m.Z] <= 0.0
                and abs(self.x[0, m.Z_D]) < 1e-9)

    def set_motors(self, on: bool) -> None:
        """Start or stop the rotors (see :attr:`motors_on`); stopping pins x, y where the quad
        touches down, starting clears that."""
        if on and not self.motors_on:
            self._rest_xy = None
        self.motors_on = on

    def telemetry(self) -> tuple[QuadTelemetry, RoverOdometry]:
        """What the autopilot and the rover would report now (with the configured noise):
        computed once per world state — the MAVLink side and the rover node of one tick see
        the same sample, drawn once, as :func:`sitl.loop.run` draws it once per tick."""
        if self._telemetry is None:
            draws = self._noise.next() if self._noise is not None else None
            c = self._batch1()
            if c is None:   # a batched model: only the numpy reference applies
                q = sense.quad_telemetry(self.x, self.setpoint[None], self.model,
                                         None if draws is None else draws[:, :N_NOISE_QUAD])
                r = sense.rover_telemetry(self.x, self.model,
                                          None if draws is None else draws[:, N_NOISE_QUAD:])
            else:           # the same bits on floats (sitl/sense.py, batch 1)
                row = self.x[0].tolist()
                d = None if draws is None else draws[0].tolist()
                q = sense.quad_telemetry_1(row, self.setpoint.tolist(), c,
                                           None if d is None else d[:N_NOISE_QUAD])
                r = sense.rover_telemetry_1(row, c, None if d is None else d[N_NOISE_QUAD:])
            self._telemetry = (q, r)
        return self._telemetry

    def _batch1(self) -> sense.Batch1 | None:
        """:func:`sitl.sense.batch1` of the current model, derived once per model."""
        if self._batch1_of is not self.model:
            self._batch1_c = sense.batch1(self.model)
            self._batch1_of = self.model
        return self._batch1_c

    _batch1_of: world.WorldModel | None = None
    _batch1_c: sense.Batch1 | None = None

    _telemetry: tuple[QuadTelemetry, RoverOdometry] | None = None

    def truth(self) -> Truth:
        """The tick's ground truth: :func:`sitl.world.tether_force_on_quad_n` and the tether's
        length, on floats in numpy's order (the same bits: tests/test_sense_fast.py)."""
        wm = self.model if self.faults is None else self.faults.model_at(self.t_s, self.model)
        if self._tether_of is not wm:
            tp = wm.params.tether
            self._tether_c = (float(np.asarray(tp.stiffness_n_m).reshape(-1)[0]),
                              float(np.asarray(tp.rest_length_m).reshape(-1)[0]))
            self._tether_of = wm
        xs = self.x[0].tolist()
        r0 = world.ROVER.start
        qp = [xs[m.X], xs[m.Y], xs[m.Z]]
        # tether.tension_n: rover attachment (x, y, 0), length by add.reduce (in turn)
        d = [qp[0] - xs[r0 + rover.RX], qp[1] - xs[r0 + rover.RY], qp[2] - 0.0]
        length = math.sqrt((d[0] * d[0] + d[1] * d[1]) + d[2] * d[2])
        k, l0 = self._tether_c
        stretch = length - l0
        tension = k * stretch if stretch >= 0.0 else 0.0   # eq. 39
        f = [-tension * (v / length) for v in d] if length > 0 else [-tension * 0.0] * 3
        dv = np.array(d)
        # np.linalg.norm of a vector is sqrt(dot): BLAS's order, not add.reduce's
        return Truth(tether_force_on_quad_n=np.array(f),
                     tether_length_m=math.sqrt(float(dv.dot(dv))),
                     rover_pose=np.array(xs[r0:r0 + 3]), quad_pos_m=np.array(qp))

    _tether_of: world.WorldModel | None = None
    _tether_c: tuple[float, float] = (0.0, 0.0)

    @property
    def quad_state(self) -> F64:
        """The quad's 12 rigid-body states (eq. 7 layout, ENU) — for the autopilot emulation."""
        return self.x[0, :m.N_STATE].copy()

    @property
    def rotor_speeds_rad_s(self) -> F64:
        return self.x[0, m.N_STATE:world.QUAD.stop].copy()

    def landed(self, ground_alt_m: float = 0.05) -> bool:
        """The quad at or below ``ground_alt_m`` [m] and not climbing."""
        return bool(self.x[0, m.Z] <= ground_alt_m and self.x[0, m.Z_D] <= 1e-3)


__all__ = ["Truth", "WorldHost"]
