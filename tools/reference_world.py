"""A scalar, pure-Python RK4 of the world (quad with rotor lag and mixer desaturation, LQR-I,
rover, taut tether): the oracle the batched numpy/numba world must agree with, and the
per-run-step cost the sweep benchmark compares against. Floats and lists only — no numpy in the
arithmetic — so it measures what "one run at a time in plain Python" costs.

Same model as :mod:`sitl.world` (read that for the equations); drag, wind and the rover's pull
are left out (the sweep runs without them).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from sitl import world


class ScalarWorld:
    """Plain-Python copy of ``world.rhs``/``world.step`` for one run of a built WorldModel."""

    def __init__(self, wm: world.WorldModel, index: int = 0) -> None:
        p = wm.params

        def f(v: object) -> float:
            import numpy as np  # only to read the parameter, not in the arithmetic
            a = np.asarray(v, dtype=float).reshape(-1)
            return float(a[index] if a.size > 1 else a[0])

        self.m, self.g = f(p.quad.mass_kg), f(p.quad.gravity_m_s2)
        self.ix, self.iy, self.iz = (f(p.quad.inertia_x_kg_m2), f(p.quad.inertia_y_kg_m2),
                                     f(p.quad.inertia_z_kg_m2))
        self.tau = f(p.motor.time_constant_s)
        self.w2_lo, self.w2_hi = f(p.motor.min_speed_rad_s) ** 2, f(p.motor.max_speed_rad_s) ** 2
        k = wm.gains.k[index if wm.gains.k.shape[0] > 1 else 0]
        self.k = [[float(v) for v in row] for row in k]
        mix = wm.mixer[index if wm.mixer.shape[0] > 1 else 0]
        inv = wm.mixer_inv[index if wm.mixer_inv.shape[0] > 1 else 0]
        self.mix = [[float(v) for v in row] for row in mix]
        self.inv = [[float(v) for v in row] for row in inv]
        self.kc, self.l0 = f(p.tether.stiffness_n_m), f(p.tether.rest_length_m)
        self.half, self.wmax = f(p.rover.half_track_m), f(p.rover.max_wheel_speed_m_s)
        self.kv = f(p.rover.speed_gain_1_s)
        self.vmax, self.turn_max = f(p.rover.max_speed_m_s), f(p.rover.max_turn_rate_rad_s)

    def rhs(self, x: Sequence[float], sp: Sequence[float], cmd: Sequence[float]) -> list[float]:
        (phi, dphi, th, dth, psi, dpsi, px, vx, py, vy, pz, vz) = x[:12]
        om = x[12:16]
        xi = x[16:19]
        rx, ry, rth, rv = x[19:23]
        # tether (eq. 39)
        dx_, dy_, dz_ = px - rx, py - ry, pz
        length = math.sqrt(dx_ * dx_ + dy_ * dy_ + dz_ * dz_)
        t = self.kc * (length - self.l0) if length >= self.l0 else 0.0
        fx, fy, fz = ((-t * dx_ / length, -t * dy_ / length, -t * dz_ / length) if length > 0
                      else (0.0, 0.0, 0.0))
        # LQR-I in error coordinates (eq. 21)
        err = [phi, dphi, th, dth, psi - sp[6], dpsi, px - sp[0], vx - sp[3], py - sp[1],
               vy - sp[4], pz - sp[2], vz - sp[5]]
        err[4] = math.atan2(math.sin(err[4]), math.cos(err[4]))
        c, s = math.cos(psi), math.sin(psi)   # heading frame (autopilot.heading_frame)
        err[6], err[8] = c * err[6] + s * err[8], -s * err[6] + c * err[8]
        err[7], err[9] = c * err[7] + s * err[9], -s * err[7] + c * err[9]
        xi = [c * xi[0] + s * xi[1], -s * xi[0] + c * xi[1], xi[2]]
        xbar = err + list(xi)
        u = [-sum(kij * xj for kij, xj in zip(row, xbar, strict=True)) for row in self.k]
        u[0] += self.m * self.g
        # mixer with torque-preserving desaturation
        w2 = [sum(a * b for a, b in zip(row, u, strict=True)) for row in self.inv]
        mean = sum(w2) / 4.0
        dev = [w - mean for w in w2]
        spread = max(dev) - min(dev)
        scale = min(1.0, (self.w2_hi - self.w2_lo) / max(spread, 1e-12))
        dev = [d * scale for d in dev]
        mean = min(max(mean, self.w2_lo - min(dev)), self.w2_hi - max(dev))
        om_cmd = [math.sqrt(min(max(mean + d, self.w2_lo), self.w2_hi)) for d in dev]
        # rigid body (eqs. 1–6)
        o2 = [w * w for w in om]
        uu = [sum(a * b for a, b in zip(row, o2, strict=True)) for row in self.mix]
        cf, sf, ct, st, cp, sp_ = (math.cos(phi), math.sin(phi), math.cos(th), math.sin(th),
                                   math.cos(psi), math.sin(psi))
        ax = (cf * st * cp + sf * sp_) * uu[0] / self.m + fx / self.m
        ay = (cf * st * sp_ - sf * cp) * uu[0] / self.m + fy / self.m
        az = cf * ct * uu[0] / self.m + fz / self.m - self.g
        ddphi = dth * dpsi * (self.iy - self.iz) / self.ix + uu[1] / self.ix
        ddth = dphi * dpsi * (self.iz - self.ix) / self.iy + uu[2] / self.iy
        ddpsi = dphi * dth * (self.ix - self.iy) / self.iz + uu[3] / self.iz
        dom = [(c - w) / self.tau for c, w in zip(om_cmd, om, strict=True)]
        dxi = [sp[0] - px, sp[1] - py, sp[2] - pz]
        # rover (eqs. 36–38)
        v_cmd = min(max(cmd[0], -self.vmax), self.vmax)
        w_cmd = min(max(cmd[1], -self.turn_max), self.turn_max)
        v_r = min(max(rv + self.half * w_cmd, -self.wmax), self.wmax)
        v_l = min(max(rv - self.half * w_cmd, -self.wmax), self.wmax)
        vg = 0.5 * (v_r + v_l)
        return [dphi, ddphi, dth, ddth, dpsi, ddpsi, vx, ax, vy, ay, vz, az, *dom, *dxi,
                vg * math.cos(rth), vg * math.sin(rth), (v_r - v_l) / (2.0 * self.half),
                self.kv * (v_cmd - rv)]

    def step(self, x: Sequence[float], sp: Sequence[float], cmd: Sequence[float],
             dt: float) -> list[float]:
        k1 = self.rhs(x, sp, cmd)
        k2 = self.rhs([a + 0.5 * dt * b for a, b in zip(x, k1, strict=True)], sp, cmd)
        k3 = self.rhs([a + 0.5 * dt * b for a, b in zip(x, k2, strict=True)], sp, cmd)
        k4 = self.rhs([a + dt * b for a, b in zip(x, k3, strict=True)], sp, cmd)
        return [a + dt / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
                for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)]
