"""The in-process closed loop: the world and the companion core, no sockets, batched.

Each control tick (default 50 Hz): telemetry from the world (sitl.sense, optional seeded noise)
→ the role for this tick (the scenario's schedule or the rover's obstacle sensor) → the quad's
mission reference → ``companion.core.core.step`` → the quad setpoint and, when the rover
follows, its ``cmd_vel``; when the rover leads, its own planner (:func:`rover_leader_command`)
drives it along its scenario path → the physics advances ``control_dt / physics_dt`` RK4 steps.

The core sees only :class:`CoreInputs` (telemetry-shaped); ground truth (the tether force, the
leader's pose) is recorded beside it for the metrics, never handed to it.

Randomness is per batch element: element i draws from its own ``numpy.random.Generator``
(seeded by ``seeds[i]``) in chunks, so a run inside a batch is bit-identical to the same run on
its own, and the same seed gives the same run.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from companion import scenario
from companion.core import core as cc
from companion.core import roles
from companion.core import rover as rover_ctl
from companion.core.model import F64
from companion.core.params import ParameterError, WorldParams, replace_dotted
from companion.mission import WORLD_ONLY
from sitl import rover, sense, world

N_NOISE_QUAD = 13   # att 3, rates 3, pos 3, vel 3, thrust 1
N_NOISE_ROVER = 3   # pos 2, yaw 1
ROVER_LEADER_GAIN_1_S = 1.0
"""The SITL rover planner's position gain when it leads: v = v_path + k·(p_path − p) [1/s]."""


class NoiseStream:
    """Standard normal draws per tick ``(batch, n)``, element i from its own Generator."""

    def __init__(self, seeds: Sequence[int], n: int, chunk: int = 512) -> None:
        self._rngs = [np.random.default_rng(s) for s in seeds]
        self._n, self._chunk = n, chunk
        self._buf = np.empty((len(seeds), 0, n))
        self._i = 0

    def next(self) -> F64:
        if self._i >= self._buf.shape[1]:
            self._buf = np.stack([r.standard_normal((self._chunk, self._n)) for r in self._rngs])
            self._i = 0
        out = self._buf[:, self._i]
        self._i += 1
        return out


@dataclasses.dataclass(frozen=True)
class LoopResult:
    """Records at the control rate: ``(n_ticks, batch, …)``; paths ``(n_ticks, 2)``."""

    t_s: F64
    quad_pos_m: F64
    quad_vel_m_s: F64
    rover_pos_m: F64
    rover_yaw_rad: F64
    quad_setpoint: F64
    rover_cmd: F64
    follower_ref_m: F64
    force_est_n: F64
    force_true_n: F64
    leader_pos_est_m: F64
    leader_vel_est_m_s: F64
    role: np.ndarray
    quad_path_m: F64
    rover_path_m: F64
    variant: str

    def leader_follower_xy(self) -> tuple[F64, F64]:
        """Horizontal positions of whoever leads and follows at each tick ``(n, b, 2)``."""
        rover_leads = (self.role == roles.ROVER_LEADS)[..., None]
        q = self.quad_pos_m[..., :2]
        return np.where(rover_leads, self.rover_pos_m, q), np.where(rover_leads, q,
                                                                     self.rover_pos_m)


SHARED_SECTIONS = ("quad", "tether", "rover")
"""Sections that are both the world's truth and the core's model: an override sets both
(``world.quad.mass_kg`` or ``core.quad.mass_kg`` sets one)."""


def apply_overrides(wp: WorldParams, cp: cc.CoreParams,
                    overrides: Mapping[str, Any]) -> tuple[WorldParams, cc.CoreParams]:
    """Dotted ``KEY=VALUE`` overrides: ``world.*`` / ``core.*`` explicitly, the shared sections
    on both, world-only sections (``noise``, ``wind``, ``motor``, ``lqr``, ``physics_dt_s``) on
    the world, everything else on the core (``admittance.mass_kg``, ``variant``, …)."""
    for key, value in overrides.items():
        head = key.split(".", 1)[0]
        if head == "world":
            wp = replace_dotted(wp, key.split(".", 1)[1], value)
        elif head == "core":
            cp = replace_dotted(cp, key.split(".", 1)[1], value)
        elif head in SHARED_SECTIONS:
            wp, cp = replace_dotted(wp, key, value), replace_dotted(cp, key, value)
        elif head in WORLD_ONLY:
            wp = replace_dotted(wp, key, value)
        elif head == "gate":   # the semantic gate's envelope (protocols.gate): not a loop's
            continue
        else:
            cp = replace_dotted(cp, key, value)
    return wp, cp


def rover_leader_command(odom: Any, path_pos: F64, path_vel: F64, cp: cc.CoreParams) -> F64:
    """The SITL rover's own planner when it leads: track its path, ``(batch, 2)`` twist."""
    v = path_vel[None] + ROVER_LEADER_GAIN_1_S * (path_pos[None] - odom.pos_m)
    return rover_ctl.twist_from_planar_velocity(v, odom.yaw_rad, cp.rover, allow_reverse=False)


mission_row = scenario.mission_row


def initial_world(wm: world.WorldModel, sc: scenario.Scenario, batch: int) -> F64:
    """Both vehicles at the start of their paths, the quad above the rover at its altitude."""
    r0, rv0 = sc.rover_path.at(0.0)
    heading = float(np.arctan2(rv0[1], rv0[0])) if np.hypot(*rv0) > 0 else 0.0
    q0 = np.array([[r0[0], r0[1], sc.quad_altitude_m]])
    return world.initial_state(wm, batch, q0, np.array([[r0[0], r0[1], heading]]))


RECORD_ALL = ("quad_pos_m", "quad_vel_m_s", "rover_pos_m", "rover_yaw_rad", "quad_setpoint",
              "rover_cmd", "follower_ref_m", "force_est_n", "force_true_n", "leader_pos_est_m",
              "leader_vel_est_m_s", "role", "quad_path_m", "rover_path_m")
RECORD_POSITIONS = ("quad_pos_m", "rover_pos_m", "role")
"""What the RMS and sync metrics need: a sweep records only these."""


def _recorded(name: str, x: F64, out: cc.CoreOutputs, rover_cmd: F64, mission: F64,
              rover_path_pos: F64, wm: world.WorldModel) -> F64:
    """The value of record field ``name`` at this tick."""
    if name == "quad_pos_m":
        return x[:, world.QUAD_POS].copy()
    if name == "quad_vel_m_s":
        return x[:, world.QUAD_VEL].copy()
    if name == "rover_pos_m":
        return x[:, world.ROVER_XY].copy()
    if name == "rover_yaw_rad":
        return x[:, world.ROVER.start + rover.RTHETA].copy()
    if name == "force_true_n":
        return world.tether_force_on_quad_n(x, wm)
    if name == "rover_cmd":
        return rover_cmd
    if name == "quad_path_m":
        return mission[0, :2]
    if name == "rover_path_m":
        return rover_path_pos
    field = {"quad_setpoint": "quad_setpoint", "follower_ref_m": "follower_ref_m",
             "force_est_n": "force_on_quad_n", "leader_pos_est_m": "leader_pos_m",
             "leader_vel_est_m_s": "leader_vel_m_s", "role": "role"}[name]
    value: F64 = getattr(out, field)
    return value


def run(sc: scenario.Scenario, wp: WorldParams, cp: cc.CoreParams, *, batch: int = 1,
        seeds: Sequence[int] | None = None,
        on_tick: Callable[[float, cc.CoreInputs], None] | None = None,
        record: Sequence[str] = RECORD_ALL, pre_roll_s: float = 0.0) -> LoopResult:
    """Run ``sc`` for every element of a (possibly batched) parameter set. ``seeds`` per element
    (default ``sc.seed`` for all). ``on_tick`` sees each tick's core inputs (for tests).
    ``record`` names the :class:`LoopResult` fields to keep (others are empty arrays).
    ``pre_roll_s`` runs the closed loop that long with the mission held at its start before
    mission time 0 (unrecorded): the tether's pretension, the autopilot's integrator and the
    ESO settle, as they do over sockets between takeoff and the mission start."""
    seeds = list(seeds) if seeds is not None else [sc.seed] * batch
    if len(seeds) != batch:
        raise ValueError(f"{len(seeds)} seeds for a batch of {batch}")
    wm = world.build(wp)
    d = cc.design(cp)
    dt_c, dt_p = cp.control_dt_s, wp.physics_dt_s
    n_sub = round(dt_c / dt_p)
    if abs(n_sub * dt_p - dt_c) > 1e-12:
        raise ParameterError(f"control period {dt_c} s is not a multiple of the physics step "
                             f"{dt_p} s")
    n_ticks = round(sc.duration_s / dt_c)
    x = initial_world(wm, sc, batch)
    noisy = wp.noise.enabled
    windy = wp.wind.enabled
    qn = NoiseStream(seeds, N_NOISE_QUAD + N_NOISE_ROVER) if noisy else None
    wn = NoiseStream([s + 1_000_003 for s in seeds], 2 * n_sub) if windy else None
    gust = np.zeros((batch, 2))
    unknown = set(record) - set(RECORD_ALL)
    if unknown:
        raise ValueError(f"unknown record fields {sorted(unknown)}")
    rec: dict[str, list[F64]] = {k: [] for k in RECORD_ALL}
    keep = set(record)
    state: cc.CoreState | None = None
    prev_sp = world.hold_inputs(x, wm).setpoint
    n_pre = round(pre_roll_s / dt_c)
    for k in range(-n_pre, n_ticks + 1):
        t = max(k, 0) * dt_c
        draws = qn.next() if qn is not None else None
        tel_q = sense.quad_telemetry(x, prev_sp, wm, None if draws is None
                                     else draws[:, :N_NOISE_QUAD])
        tel_r = sense.rover_telemetry(x, wm, None if draws is None
                                      else draws[:, N_NOISE_QUAD:])
        if sc.roles.trigger == "schedule":
            role = roles.scheduled_role(t, sc.roles.switch_times_s, sc.roles.initial_role, batch)
        else:
            role = roles.obstacle_role(scenario.obstacle_detected(x[:, world.ROVER_XY], sc))
        mission = np.broadcast_to(mission_row(sc, k * dt_c if k < 0 else t), (batch, 7)).copy()
        inp = cc.CoreInputs(quad=tel_q, rover=tel_r, role=role, quad_mission=mission,
                            hold_follower=k < 0)
        if on_tick is not None:
            on_tick(t, inp)
        if state is None:
            state = cc.initial_state(d, inp, t)
        state, out = cc.step(state, inp, t, d)
        rp, rv = sc.rover_path.at(t)
        if k < 0:   # before the mission a leading rover waits at its path's start
            rv = np.zeros_like(rv)
        rover_cmd = np.where(out.rover_cmd_active[:, None], out.rover_cmd,
                             rover_leader_command(tel_r, rp, rv, cp))
        if k >= 0:
            for name in keep:
                rec[name].append(_recorded(name, x, out, rover_cmd, mission, rp, wm))
        if k == n_ticks:
            break
        u = world.Inputs(setpoint=out.quad_setpoint, rover_cmd=rover_cmd,
                         wind_m_s=np.zeros((batch, 3)))
        if wn is None:
            x = world.advance(wm, x, u, n_sub, dt_p)
        else:
            wdraw = wn.next()
            for j in range(n_sub):
                gust = world.wind_gust_update(gust, dt_p, wm, wdraw[:, 2 * j:2 * j + 2])
                u = dataclasses.replace(u, wind_m_s=world.wind_vector(gust, wm))
                x = world.advance(wm, x, u, 1, dt_p)
        prev_sp = out.quad_setpoint
    return LoopResult(t_s=np.arange(n_ticks + 1) * dt_c, variant=cp.variant,
                      **{k: np.stack(v) if v else np.empty(0) for k, v in rec.items()})
