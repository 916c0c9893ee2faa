"""sitl/faults.py: fault specs, the sensor faults on the autopilot's messages, and gusts and
tether faults in the world (WorldHost) against hand-computed values and the unfaulted world.

The random gust schedule is seeded; its seed is printed (``SKYLEASH_SEED=N`` replays another).
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.core.params import QuadParams, WorldParams
from sitl import faults, world
from sitl.faults import FaultError, Gust, SensorFault, TelemetryFaults, TetherFault
from sitl.host import WorldHost

SEED = int(os.environ.get("SKYLEASH_SEED", "9"))
MAV = mavlink.MAVLink(None, 1, 1)


def _tick_msgs(t_s: float) -> list:
    """One tick's ATTITUDE, LOCAL_POSITION_NED and ATTITUDE_TARGET with values = f(t)."""
    ms = round(t_s * 1000)
    return [MAV.attitude_encode(ms, 0.1 * t_s, 0.2, 0.3, 0.01, 0.02, 0.03),
            MAV.local_position_ned_encode(ms, t_s, 2.0, -6.0, 0.5, 0.0, 0.0),
            MAV.attitude_target_encode(ms, 7, [1, 0, 0, 0], 0, 0, 0, 0.4),
            MAV.heartbeat_encode(2, 12, 0, 0, 4)]


def _run(fs, t_end=3.0, dt=0.02):
    tf = TelemetryFaults(fs)
    out = {}
    for k in range(round(t_end / dt)):
        t = k * dt
        out[round(t, 3)] = {m.get_type(): m for m in tf.apply(t, _tick_msgs(t))}
    return out, tf


def test_no_fault_leaves_the_messages_untouched():
    msgs = _tick_msgs(1.0)
    before = [m.pack(MAV) for m in msgs]
    assert TelemetryFaults([]).apply(1.0, msgs) is msgs
    out = TelemetryFaults([SensorFault("position", "nan", 5.0, 1.0)]).apply(1.0, msgs)
    assert [m.pack(MAV) for m in out] == before


def test_nan_off_bias_in_their_window_only():
    out, tf = _run([SensorFault("attitude", "nan", 1.0, 0.5),
                    SensorFault("thrust", "off", 1.0, 0.5),
                    SensorFault("position", "bias", 2.0, 0.5, bias=(0.5, -1.0, 0.0))])
    for t, ms in out.items():
        nan_on = 1.0 <= t < 1.5
        assert math.isnan(ms["ATTITUDE"].roll) == nan_on
        assert math.isnan(ms["ATTITUDE"].yawspeed) == nan_on
        assert ("ATTITUDE_TARGET" not in ms) == nan_on
        assert "HEARTBEAT" in ms and "LOCAL_POSITION_NED" in ms
        lp = ms["LOCAL_POSITION_NED"]
        biased = 2.0 <= t < 2.5
        assert lp.x == pytest.approx(t + (0.5 if biased else 0.0))
        assert lp.y == pytest.approx(2.0 - (1.0 if biased else 0.0))
        assert lp.vx == 0.5                      # the velocity channel is not touched
        assert ms["ATTITUDE"].time_boot_ms == round(t * 1000)
    assert tf.counts == {"attitude:nan": 25, "thrust:off": 25, "position:bias": 25}


def test_stuck_repeats_the_last_value_before_the_window_and_delay_lags():
    out, _ = _run([SensorFault("position", "stuck", 1.0, 0.5),
                   SensorFault("velocity", "delay", 2.0, 0.5, delay_s=0.3)])
    ts = sorted(out)
    for t in ts:
        lp = out[t]["LOCAL_POSITION_NED"]
        if 1.0 <= t < 1.5:
            assert lp.x == pytest.approx(0.98)           # the tick before the window
        else:
            assert lp.x == pytest.approx(t)
    # delay on a channel whose value is constant changes nothing; use attitude's roll = 0.1 t
    out, _ = _run([SensorFault("attitude", "delay", 2.0, 0.5, delay_s=0.3)])
    for t in sorted(out):
        want = 0.1 * (t - 0.3) if 2.0 <= t < 2.5 else 0.1 * t
        assert out[t]["ATTITUDE"].roll == pytest.approx(want, abs=1e-9)
        assert out[t]["ATTITUDE"].time_boot_ms == round(t * 1000)     # stamp stays current


def test_specs_parse_and_bad_ones_say_why():
    rng = np.random.default_rng(0)
    assert faults.parse("sensor@30+2:ch=position,mode=bias,bias=0.5/0/0", rng) == [
        SensorFault("position", "bias", 30.0, 2.0, bias=(0.5, 0.0, 0.0))]
    assert faults.parse("sensor@30+1:ch=velocity,mode=delay,delay=0.3", rng)[0].delay_s == 0.3
    (g,) = faults.parse("gust@40+2:speed=6,dir=90", rng)
    assert g.wind_enu_m_s == pytest.approx((0.0, 6.0), abs=1e-12) and g.duration_s == 2.0
    assert faults.parse("slack@50+3", rng) == [TetherFault("slack", 50.0, 3.0, 0.5, 1.0)]
    assert faults.parse("snag@60+0.3:dl=-0.1,k=8", rng) == [
        TetherFault("snag", 60.0, 0.3, -0.1, 8.0)]
    for bad in ("sensor@30+2:ch=baro,mode=nan", "sensor@30+2:ch=position,mode=garbage",
                "gust@40", "gust@40+0", "wind@1+1", "gust@1+1:speed=x",
                "sensor@1+1:ch=position,mode=delay", "snag@1+1:k=-1", "gust@1+1:spd=3",
                "slack@1+1:dl=-7"):
        with pytest.raises(FaultError):
            f = faults.parse(bad, rng)
            if f and isinstance(f[0], TetherFault):
                f[0].tether(WorldParams().tether)


def test_random_gusts_are_seeded_and_in_range():
    print(f"seed {SEED}")
    a = faults.plan_from_specs(["gusts@30+40:n=5"], SEED)
    b = faults.plan_from_specs(["gusts@30+40:n=5"], SEED)
    c = faults.plan_from_specs(["gusts@30+40:n=5"], SEED + 1)
    assert a == b and a != c and len(a.gusts) == 5
    for g in a.gusts:
        assert 3.0 <= g.speed_m_s <= 8.0 and 1.0 <= g.duration_s <= 3.0
        assert 30.0 <= g.start_s and g.start_s + g.duration_s <= 70.0
    print("\n".join(a.describe()))


# -- the world side ----------------------------------------------------------------------------

DRAG = WorldParams(quad=QuadParams(aero_drag_n_s2_m2=0.05))


def _host(params: WorldParams = DRAG, plan: faults.FaultPlan | None = None) -> WorldHost:
    """Hovering at 6.2 m above a rover at the origin: the tether taut (5.1 N pretension)."""
    h = WorldHost(params, np.array([0.0, 0.0, 6.2]), np.array([0.0, 0.0, 0.0]))
    if plan is not None:
        h.faults = faults.WorldFaults(plan, h.model)
    return h


def _fly(h: WorldHost, t_end: float) -> list[tuple[float, np.ndarray, np.ndarray]]:
    out = []
    while h.t_s < t_end - 1e-9:
        h.advance(0.02)
        tr = h.truth()
        out.append((h.t_s, tr.quad_pos_m.copy(), tr.tether_force_on_quad_n.copy()))
    return out


def test_an_empty_plan_is_the_unfaulted_world_bit_for_bit():
    a, b = _fly(_host(), 2.0), _fly(_host(plan=faults.FaultPlan()), 2.0)
    assert all(np.array_equal(p, q) and np.array_equal(f, g)
               for (_, p, f), (_, q, g) in zip(a, b, strict=True))


def test_a_gust_pushes_the_quad_downwind_and_it_recovers():
    """6 m/s east for 2 s: drag 0.05·6² = 1.8 N at rest; the LQR-I brings it back."""
    plan = faults.FaultPlan(gusts=(Gust(1.0, 2.0, (6.0, 0.0)),))
    clean, gust = _fly(_host(), 12.0), _fly(_host(plan=plan), 12.0)
    dx = [(t, p[0] - q[0]) for (t, p, _), (_, q, _) in zip(gust, clean, strict=True)]
    assert all(abs(d) < 1e-12 for t, d in dx if t <= 1.0 + 1e-9)      # nothing before
    peak_t, peak = max(dx, key=lambda v: v[1])
    print(f"gust: peak downwind {peak:.3f} m at t={peak_t:.2f} s, at 12 s {dx[-1][1]:.4f} m")
    assert 0.02 < peak < 1.0 and 1.0 < peak_t < 5.0
    assert abs(dx[-1][1]) < 0.1 * peak
    with pytest.raises(FaultError, match="drag"):
        faults.WorldFaults(plan, world.build(WorldParams()))


def test_slack_drops_the_tension_within_a_tick_and_a_snag_pulls_hard():
    k = float(DRAG.tether.stiffness_n_m)
    base = _fly(_host(), 0.02)[0][2][2]
    assert base == pytest.approx(-k * 0.2, rel=0.02)                   # 5.1 N down
    plan = faults.FaultPlan(tether=(TetherFault("slack", 1.0, 1.0, 0.5),
                                    TetherFault("snag", 4.0, 0.3, -0.2, 4.0)))
    run = _fly(_host(plan=plan), 15.0)
    pulls = []
    for t, p, f in run:
        fz = f[2]
        if 1.0 + 0.02 <= t < 2.0 - 1e-9:
            assert fz == 0.0                      # stretch 0.2 m < 0.5 m more rest length
        if 4.0 + 0.02 <= t < 4.3 - 1e-9:
            stretch = max(0.0, p[2] - (6.0 - 0.2))   # taut only: pulled below, it goes slack
            assert fz == pytest.approx(-4 * k * stretch, rel=1e-9)
            pulls.append(-fz)
    assert max(pulls) > 5 * -base                 # the snag: > 5× the pretension
    _, p_end, f_end = run[-1]
    print(f"snag: peak {max(pulls):.1f} N, quad down to {min(p[2] for _, p, _ in run):.2f} m;"
          f" at 15 s: z {p_end[2]:.3f} m, tension {-f_end[2]:.2f} N")
    assert abs(p_end[2] - 6.2) < 0.05 and f_end[2] == pytest.approx(base, rel=0.2)



def test_in_process_lost_telemetry_samples_cost_the_core_nothing():
    """The oracle behind docs/reliability.md §5's headline: 20 % of the quad's telemetry
    samples lost at a fixed-rate companion (each message group — ATTITUDE, LOCAL_POSITION_NED,
    ATTITUDE_TARGET — independently: the core gets that group's previous sample again), in the
    in-process loop on the built-in circle. Measured: RMS 0.127 m with and without (< 2 mm
    apart; 40 % alike). So repeated samples as such cost nothing: what cost over sockets was
    the jump after them — several periods in one tick, as a late sample newer than the held
    one brings, which a lockstep loop never produces — and the stalling mission clock
    (docs/reliability.md §5; fixed: the ESO on its samples' clock, the projected clock)."""
    from companion import scenario
    from sitl import experiments, loop

    print(f"seed {SEED}")
    sc = scenario.load("circle")
    wp, cp = experiments.configure(sc, {}, "with_velocity_estimation")
    groups = (("att_rad", "rates_rad_s"), ("pos_m", "vel_m_s"), ("thrust_norm",))

    def rms(p: float) -> float:
        rng = np.random.default_rng(SEED)
        held: dict[int, list[np.ndarray]] = {}

        def on_tick(_t, inp):
            for g, fields in enumerate(groups):
                if g in held and rng.random() < p:
                    for f, v in zip(fields, held[g], strict=True):
                        getattr(inp.quad, f)[...] = v
                else:
                    held[g] = [getattr(inp.quad, f).copy() for f in fields]
        r = loop.run(sc, wp, cp, on_tick=on_tick, pre_roll_s=12.6)
        return float(experiments.variant_metrics(r, sc)["rms_m"])

    clean, lossy = rms(0.0), rms(0.2)
    print(f"in-process RMS: clean {clean:.4f} m, 20 % of samples lost {lossy:.4f} m")
    assert abs(lossy - clean) < 0.005
