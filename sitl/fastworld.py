"""The world's RK4 (:func:`sitl.world.step`) as one compiled kernel: ``n_steps`` steps with the
inputs held, for every element of a batch, in a single call.

:func:`sitl.world.step` is the readable reference: numpy, vectorised over the batch, about 0.6 ms
per step at batch 1 because every line is a numpy call on a handful of numbers. This module
computes exactly the same model — :func:`sitl.world.rhs` with the quad's eqs. 1–6 and rotor lag
(:mod:`sitl.quad`), the mixer and its desaturation (:func:`sitl.quad.rotor_speed_command`), the
LQR-I law and its integrator (:mod:`sitl.autopilot`), optional quadratic drag with wind, the
taut-only tether (:mod:`sitl.tether`) and the rover with wheel clipping and optional pull
(:mod:`sitl.rover`) — written out element by element and compiled with numba.

Equal to the reference up to round-off, not bit for bit: the sums are taken in numpy's order
(sequential for the 3- and 4-term sums, numpy's 8-way pairwise block for the 15-term gain row),
there is no FMA contraction (numba's default, fastmath off), and sin/cos are the C library's as
in numpy here; the one known difference is the yaw wrap. The reference wraps the yaw error as
``angle(exp(1j·e))``, i.e. ``atan2(sin e, cos e)``; the kernel uses that atan2 form directly and
the C library's atan2 and numpy's SIMD arctan2 disagree by one ulp on a few per cent of inputs.

The kernel loops over the batch, and one element's arithmetic never depends on the others or on
the batch size: a batch of N gives the same bits as N single runs.

Nothing is compiled or written at import: numba is imported, the kernel jitted (``cache=True``,
so later processes load it from ``__pycache__``) and the cache touched on the first
:func:`advance`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from companion.core.model import F64
from companion.core.params import vec
from sitl import autopilot, quad, rover

if TYPE_CHECKING:
    from sitl.world import Inputs, WorldModel

N_WORLD = quad.N_QUAD + autopilot.N_INTEGRATOR + rover.N_ROVER

# Columns of FastWorld.params.
(P_MASS, P_G, P_IX, P_IY, P_IZ, P_AERO_DRAG, P_HOVER_THRUST, P_MOTOR_TAU, P_OMEGA_MIN,
 P_OMEGA_MAX, P_TETHER_K, P_TETHER_L0, P_ROVER_HALF_TRACK, P_ROVER_WHEEL_MAX, P_ROVER_SPEED_GAIN,
 P_ROVER_V_MAX, P_ROVER_TURN_MAX, P_ROVER_MASS) = range(18)
N_PARAMS = 18


@dataclasses.dataclass(frozen=True)
class FastWorld:
    """A :class:`sitl.world.WorldModel` packed for the kernel. Each array's leading axis is the
    batch or 1 (one parameter set shared by the whole batch)."""

    params: F64
    """``(batch|1, N_PARAMS)``, columns ``P_*``."""
    gain: F64
    """LQR-I gain [K  K_I], ``(batch|1, 4, 15)``."""
    mixer: F64
    """``(batch|1, 4, 4)``, :func:`sitl.quad.mixer_matrix`."""
    mixer_inv: F64
    """``(batch|1, 4, 4)``, its inverse."""
    drag_on: bool
    """Evaluate the drag term (as :attr:`WorldModel.drag_on`)."""
    rover_feels_pull: bool
    """The tether's pull acts on the rover (:attr:`TetherParams.rover_feels_pull`)."""


def pack(wm: WorldModel) -> FastWorld:
    """Pack ``wm`` (from :func:`sitl.world.build`, scalar or batched) once, for :func:`advance`."""
    p = wm.params
    cols = [p.quad.mass_kg, p.quad.gravity_m_s2, p.quad.inertia_x_kg_m2, p.quad.inertia_y_kg_m2,
            p.quad.inertia_z_kg_m2, p.quad.aero_drag_n_s2_m2, p.quad.hover_thrust_n,
            p.motor.time_constant_s, p.motor.min_speed_rad_s, p.motor.max_speed_rad_s,
            p.tether.stiffness_n_m, p.tether.rest_length_m, p.rover.half_track_m,
            p.rover.max_wheel_speed_m_s, p.rover.speed_gain_1_s, p.rover.max_speed_m_s,
            p.rover.max_turn_rate_rad_s, p.rover.mass_kg]
    assert len(cols) == N_PARAMS
    vs = [vec(c) for c in cols]
    n = max(v.size for v in vs)
    params = np.empty((n, N_PARAMS))
    for j, v in enumerate(vs):
        params[:, j] = np.broadcast_to(v, (n,))

    def c64(a: F64) -> F64:
        return np.ascontiguousarray(a, dtype=np.float64)

    return FastWorld(params=params, gain=c64(wm.gains.k), mixer=c64(wm.mixer),
                     mixer_inv=c64(wm.mixer_inv), drag_on=bool(wm.drag_on),
                     rover_feels_pull=bool(p.tether.rover_feels_pull))


def _rows(a: F64, batch: int, width: int, name: str) -> F64:
    if (type(a) is np.ndarray and a.dtype == np.float64 and a.shape == (batch, width)
            and a.flags.c_contiguous):
        return a                                      # the usual case, without copies
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != width or arr.shape[0] not in (1, batch):
        raise ValueError(f"{name} must have shape ({batch}|1, {width}), got {arr.shape}")
    return np.ascontiguousarray(np.broadcast_to(arr, (batch, width)))


def advance(fw: FastWorld, x: F64, inputs: Inputs, n_steps: int, dt: float) -> F64:
    """``n_steps`` RK4 steps of length ``dt`` [s] from ``x`` ``(batch, 23)`` with ``inputs``
    held; returns the new state (``x`` is not modified). Equals ``n_steps`` calls of
    :func:`sitl.world.step` up to round-off."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != N_WORLD:
        raise ValueError(f"state must have shape (batch, {N_WORLD}), got {x.shape}")
    batch = x.shape[0]
    for name, arr in (("params", fw.params), ("gain", fw.gain), ("mixer", fw.mixer),
                      ("mixer_inv", fw.mixer_inv)):
        if arr.shape[0] not in (1, batch):
            raise ValueError(f"FastWorld.{name} has batch {arr.shape[0]}, the state {batch}")
    n = int(n_steps)
    if n != n_steps or n < 0:
        raise ValueError(f"n_steps must be a non-negative integer, got {n_steps!r}")
    extra = (np.zeros((batch, 3)) if inputs.extra_force_n is None
             else _rows(inputs.extra_force_n, batch, 3, "extra_force_n"))
    return _kernel()(np.ascontiguousarray(x), _rows(inputs.setpoint, batch, 7, "setpoint"),
                     _rows(inputs.rover_cmd, batch, 2, "rover_cmd"),
                     _rows(inputs.wind_m_s, batch, 3, "wind_m_s"), extra,
                     fw.params, fw.gain, fw.mixer, fw.mixer_inv, n, float(dt),
                     fw.drag_on, fw.rover_feels_pull)


@functools.cache
def _kernel() -> Callable[..., Any]:
    """The jitted kernel, compiled (or loaded from numba's cache) on first use."""
    import numba

    return numba.njit(cache=True)(_advance_kernel)   # type: ignore[no-any-return]


def compile_now() -> float:
    """Compile (or load) the kernel now, e.g. before timing; returns the seconds it took."""
    import time

    t0 = time.perf_counter()
    _kernel()(np.zeros((1, N_WORLD)), np.zeros((1, 7)), np.zeros((1, 2)), np.zeros((1, 3)),
              np.zeros((1, 3)), np.ones((1, N_PARAMS)), np.zeros((1, 4, 15)),
              np.eye(4)[None].copy(), np.eye(4)[None].copy(), 0, 0.004, False, False)
    return time.perf_counter() - t0


def wrap_angle(e: float) -> float:
    """The yaw-error wrap of the kernel, ``atan2(sin e, cos e)`` ∈ [−π, π]: the reference's
    ``angle(exp(1j·e))`` (numpy's complex exp is (cos e, sin e) at zero real part)."""
    return math.atan2(math.sin(e), math.cos(e))


def _advance_kernel(x0: F64, sp: F64, rcmd: F64, wind: F64, fextra: F64, par: F64, gain: F64,
                    mix: F64, minv: F64, n_steps: int, dt: float, drag_on: bool,
                    pull_on: bool) -> F64:
    """The kernel (plain Python; :func:`_kernel` jits it). Array shapes as in :func:`advance`.

    Each line mirrors the numpy reference's operation order (comments name the function)."""
    nb = x0.shape[0]
    out = np.empty_like(x0)
    x = np.empty(23)
    xs = np.empty(23)
    k = np.empty((4, 23))
    xbar = np.empty(15)
    uw = np.empty(4)
    w2 = np.empty(4)
    dev = np.empty(4)
    omc = np.empty(4)
    prod = np.empty(15)
    half_dt = 0.5 * dt
    sixth_dt = dt / 6.0
    for i in range(nb):
        ip = 0 if par.shape[0] == 1 else i
        ig = 0 if gain.shape[0] == 1 else i
        im = 0 if mix.shape[0] == 1 else i
        ii = 0 if minv.shape[0] == 1 else i
        mass = par[ip, P_MASS]
        g = par[ip, P_G]
        ix = par[ip, P_IX]
        iy = par[ip, P_IY]
        iz = par[ip, P_IZ]
        iy_iz, iz_ix, ix_iy = iy - iz, iz - ix, ix - iy
        neg_cd = -par[ip, P_AERO_DRAG]
        hover = par[ip, P_HOVER_THRUST]
        tau = par[ip, P_MOTOR_TAU]
        lo = par[ip, P_OMEGA_MIN] * par[ip, P_OMEGA_MIN]     # numpy's ** 2 is a square
        hi = par[ip, P_OMEGA_MAX] * par[ip, P_OMEGA_MAX]
        hi_lo = hi - lo
        kc = par[ip, P_TETHER_K]
        l0 = par[ip, P_TETHER_L0]
        half = par[ip, P_ROVER_HALF_TRACK]
        two_half = 2.0 * half
        wmax = par[ip, P_ROVER_WHEEL_MAX]
        kv = par[ip, P_ROVER_SPEED_GAIN]
        vlim = par[ip, P_ROVER_V_MAX]
        turnlim = par[ip, P_ROVER_TURN_MAX]
        mrover = par[ip, P_ROVER_MASS]
        # rover.clamp_command (np.clip = min(max(a, lo), hi)); the inputs are held
        v_cmd = min(max(rcmd[i, 0], -vlim), vlim)
        w_cmd = min(max(rcmd[i, 1], -turnlim), turnlim)
        for j in range(23):
            x[j] = x0[i, j]
        for _ in range(n_steps):
            for s in range(4):
                # world.step: the stage's state
                if s == 0:
                    for j in range(23):
                        xs[j] = x[j]
                elif s < 3:
                    for j in range(23):
                        xs[j] = x[j] + half_dt * k[s - 1, j]
                else:
                    for j in range(23):
                        xs[j] = x[j] + dt * k[2, j]
                phi, phi_d, th, th_d, psi, psi_d = xs[0], xs[1], xs[2], xs[3], xs[4], xs[5]
                px, vx, py, vy, pz, vz = xs[6], xs[7], xs[8], xs[9], xs[10], xs[11]
                rx, ry, rth, rv = xs[19], xs[20], xs[21], xs[22]
                # tether.tension_n / force_on_quad_n (the rover attachment is at z = 0)
                d0 = px - rx
                d1 = py - ry
                d2 = pz - 0.0
                length = math.sqrt((d0 * d0 + d1 * d1) + d2 * d2)
                if length > 0.0:
                    e0, e1, e2 = d0 / length, d1 / length, d2 / length
                else:
                    e0, e1, e2 = 0.0, 0.0, 0.0
                stretch = length - l0
                tension = kc * stretch if stretch >= 0.0 else 0.0
                ft0, ft1, ft2 = -tension * e0, -tension * e1, -tension * e2
                # world.rhs: external force (extra force, then drag)
                f0 = ft0 + fextra[i, 0]
                f1 = ft1 + fextra[i, 1]
                f2 = ft2 + fextra[i, 2]
                if drag_on:   # quad.drag_force_n
                    va0 = vx - wind[i, 0]
                    va1 = vy - wind[i, 1]
                    va2 = vz - wind[i, 2]
                    cn = neg_cd * math.sqrt((va0 * va0 + va1 * va1) + va2 * va2)
                    f0 = f0 + cn * va0
                    f1 = f1 + cn * va1
                    f2 = f2 + cn * va2
                # autopilot.wrench_command: error to x_ref, yaw wrapped, u = u_n − K·x̄
                e_psi = psi - sp[i, 6]
                xbar[0] = phi
                xbar[1] = phi_d
                xbar[2] = th
                xbar[3] = th_d
                xbar[4] = math.atan2(math.sin(e_psi), math.cos(e_psi))
                xbar[5] = psi_d
                # horizontal errors and integrals in the heading frame (autopilot.heading_frame)
                cpsi, spsi = math.cos(psi), math.sin(psi)
                ex, ey = px - sp[i, 0], py - sp[i, 1]
                evx, evy = vx - sp[i, 3], vy - sp[i, 4]
                gx, gy = xs[16], xs[17]
                xbar[6] = cpsi * ex + spsi * ey
                xbar[7] = cpsi * evx + spsi * evy
                xbar[8] = -spsi * ex + cpsi * ey
                xbar[9] = -spsi * evx + cpsi * evy
                xbar[10] = pz - sp[i, 2]
                xbar[11] = vz - sp[i, 5]
                xbar[12] = cpsi * gx + spsi * gy
                xbar[13] = -spsi * gx + cpsi * gy
                xbar[14] = xs[18]
                for r in range(4):
                    for j in range(15):
                        prod[j] = gain[ig, r, j] * xbar[j]
                    # numpy's pairwise sum of 15 terms: an 8-way block, then the rest in turn
                    acc = (((prod[0] + prod[1]) + (prod[2] + prod[3]))
                           + ((prod[4] + prod[5]) + (prod[6] + prod[7])))
                    for j in range(8, 15):
                        acc += prod[j]
                    uw[r] = -acc
                uw[0] = uw[0] + hover
                # quad.rotor_speed_command: mixer inverse, desaturation keeping the torques
                for r in range(4):
                    w2[r] = (((minv[ii, r, 0] * uw[0] + minv[ii, r, 1] * uw[1])
                              + minv[ii, r, 2] * uw[2]) + minv[ii, r, 3] * uw[3])
                mean = (((w2[0] + w2[1]) + w2[2]) + w2[3]) / 4.0
                for r in range(4):
                    dev[r] = w2[r] - mean
                spread = max(max(dev[0], dev[1]), max(dev[2], dev[3])) - \
                    min(min(dev[0], dev[1]), min(dev[2], dev[3]))
                scale = min(1.0, hi_lo / max(spread, 1e-12))
                for r in range(4):
                    dev[r] = dev[r] * scale
                dmax = max(max(dev[0], dev[1]), max(dev[2], dev[3]))
                dmin = min(min(dev[0], dev[1]), min(dev[2], dev[3]))
                mean = min(max(mean, lo - dmin), hi - dmax)
                for r in range(4):
                    omc[r] = math.sqrt(min(max(mean + dev[r], lo), hi))
                # quad.rhs: wrench from the rotor speeds, eqs. 1–6, motor lag
                o0, o1, o2, o3 = xs[12], xs[13], xs[14], xs[15]
                s0, s1, s2, s3 = o0 * o0, o1 * o1, o2 * o2, o3 * o3
                u0 = ((mix[im, 0, 0] * s0 + mix[im, 0, 1] * s1) + mix[im, 0, 2] * s2) \
                    + mix[im, 0, 3] * s3
                u1 = ((mix[im, 1, 0] * s0 + mix[im, 1, 1] * s1) + mix[im, 1, 2] * s2) \
                    + mix[im, 1, 3] * s3
                u2 = ((mix[im, 2, 0] * s0 + mix[im, 2, 1] * s1) + mix[im, 2, 2] * s2) \
                    + mix[im, 2, 3] * s3
                u3 = ((mix[im, 3, 0] * s0 + mix[im, 3, 1] * s1) + mix[im, 3, 2] * s2) \
                    + mix[im, 3, 3] * s3
                dxs = k[s]
                dxs[0] = phi_d
                dxs[2] = th_d
                dxs[4] = psi_d
                dxs[1] = th_d * psi_d * iy_iz / ix + u1 / ix      # eq. 1
                dxs[3] = phi_d * psi_d * iz_ix / iy + u2 / iy     # eq. 2
                dxs[5] = phi_d * th_d * ix_iy / iz + u3 / iz      # eq. 3
                cf, sf = math.cos(phi), math.sin(phi)
                ct, st = math.cos(th), math.sin(th)
                cp, spsi = math.cos(psi), math.sin(psi)
                a_thr = u0 / mass
                dxs[6] = vx
                dxs[8] = vy
                dxs[10] = vz
                dxs[7] = (cf * st * cp + sf * spsi) * a_thr + f0 / mass      # eq. 4
                dxs[9] = (cf * st * spsi - sf * cp) * a_thr + f1 / mass      # eq. 5
                dxs[11] = (cf * ct * a_thr + f2 / mass) - g                  # eq. 6
                dxs[12] = (omc[0] - o0) / tau
                dxs[13] = (omc[1] - o1) / tau
                dxs[14] = (omc[2] - o2) / tau
                dxs[15] = (omc[3] - o3) / tau
                # autopilot.integrator_rate
                dxs[16] = sp[i, 0] - px
                dxs[17] = sp[i, 1] - py
                dxs[18] = sp[i, 2] - pz
                # rover.rhs: wheel clipping, eqs. 36–38, speed loop, optional pull
                v_r = min(max(rv + half * w_cmd, -wmax), wmax)
                v_l = min(max(rv - half * w_cmd, -wmax), wmax)
                v_ground = 0.5 * (v_r + v_l)
                cth, sth = math.cos(rth), math.sin(rth)
                dxs[19] = v_ground * cth
                dxs[20] = v_ground * sth
                dxs[21] = (v_r - v_l) / two_half
                dv = kv * (v_cmd - rv)
                if pull_on:
                    dv = dv + ((-ft0) * cth + (-ft1) * sth) / mrover
                dxs[22] = dv
            # world.step: the RK4 combination
            for j in range(23):
                x[j] = x[j] + sixth_dt * (((k[0, j] + 2.0 * k[1, j]) + 2.0 * k[2, j]) + k[3, j])
        for j in range(23):
            out[i, j] = x[j]
    return out
