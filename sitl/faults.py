"""Fault injection in the simulated world and in the telemetry the emulated autopilot reports
(issue 9 item 5; reliability note §7.2, modelled on PX4's ``failure`` types and ArduPilot's
``SIM_*`` knobs). Everything is on the SITL's simulated clock (``time_boot``: with
``--mission-start S``, mission time t is S + t), deterministic, and random only where asked
(a :func:`random_gusts` schedule, drawn from a seed and printed).

- **Sensor faults** (:class:`SensorFault`) change what goes on the wire, not the physics and
  not the autopilot's own estimator (its holds and takeoffs still see the truth): the messages
  the companion reads, per channel — ``attitude`` (ATTITUDE: roll, pitch, yaw and the body
  rates), ``position`` / ``velocity`` (LOCAL_POSITION_NED x y z / vx vy vz), ``thrust``
  (ATTITUDE_TARGET.thrust) — for a window [start, start + duration):
  ``off`` (the message is not sent), ``stuck`` (the values of the last message before the
  window, repeated), ``nan`` (the fields NaN), ``bias`` (a constant added, in the wire's
  units and frame: NED m, m/s, rad, normalised thrust), ``delay`` (the values of ``delay_s``
  earlier; ``time_boot_ms`` stays current, as a lagging estimator stamps its output).
  Applied by :class:`TelemetryFaults` to the message list of the autopilot's tick.
- **Wind gusts** (:class:`Gust`): a horizontal step of wind, ENU, for a window, added to the
  world's wind model (WindParams' steady wind and Ornstein–Uhlenbeck gusts) through the
  quad's drag (``quad.aero_drag_n_s2_m2`` must be > 0, as for any wind).
- **Tether slack and snag** (:class:`TetherFault`): for a window the tether's rest length
  changes by ``rest_length_delta_m`` and its stiffness is multiplied by ``stiffness_factor``
  — slack: the rest length grows (the rover's winch pays out; the taut-only tether goes
  slack); snag: a shorter, stiffer tether for a moment (a short high-stiffness pull on both
  vehicles). The world integrates the faulted tether exactly (its own world model for the
  window), so the SITL-only truth (``TETHER_F``) shows the fault.

Spec strings (``skyleash-sitl serve --fault SPEC``, repeatable): ``KIND@START+DURATION`` then
optionally ``:key=value,…``:

    sensor@30+2:ch=position,mode=bias,bias=0.5/0/0
    sensor@30+2:ch=attitude,mode=nan         sensor@30+1:ch=velocity,mode=delay,delay=0.3
    gust@40+2:speed=6,dir=90                  (toward dir degrees ENU: 0 east, 90 north)
    gusts@30+40:n=3,speed=3-8,dur=1-3         (n random gusts in the window, from the seed)
    slack@50+3:dl=0.5                         snag@60+0.3:dl=-0.2,k=4
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from companion.core.params import TetherParams, vec
from sitl import world

CHANNELS: dict[str, tuple[str, tuple[str, ...]]] = {
    "attitude": ("ATTITUDE", ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")),
    "position": ("LOCAL_POSITION_NED", ("x", "y", "z")),
    "velocity": ("LOCAL_POSITION_NED", ("vx", "vy", "vz")),
    "thrust": ("ATTITUDE_TARGET", ("thrust",)),
}
"""Channel -> (the message the companion reads, its faulted fields)."""
MODES = ("off", "stuck", "nan", "bias", "delay")
HISTORY_S = 5.0
"""How far back :class:`TelemetryFaults` keeps values for ``delay`` [s]."""


class FaultError(ValueError):
    """A fault spec or plan that cannot be applied (the caller's mistake)."""


def _window(start_s: float, duration_s: float) -> None:
    if not (math.isfinite(start_s) and math.isfinite(duration_s) and duration_s > 0):
        raise FaultError(f"a fault window needs a finite start and a duration > 0, got "
                         f"{start_s}+{duration_s}")


@dataclasses.dataclass(frozen=True)
class SensorFault:
    channel: str
    mode: str
    start_s: float
    duration_s: float
    bias: tuple[float, ...] = ()
    """``bias`` mode: added per field (missing fields 0; attitude: roll, pitch, yaw only)."""
    delay_s: float = 0.0
    """``delay`` mode: how old the reported values are [s] (≤ :data:`HISTORY_S`)."""

    def __post_init__(self) -> None:
        _window(self.start_s, self.duration_s)
        if self.channel not in CHANNELS:
            raise FaultError(f"sensor channel must be one of {sorted(CHANNELS)}, got "
                             f"{self.channel!r}")
        if self.mode not in MODES:
            raise FaultError(f"sensor mode must be one of {MODES}, got {self.mode!r}")
        if self.mode == "delay" and not 0 < self.delay_s <= HISTORY_S:
            raise FaultError(f"delay mode needs 0 < delay <= {HISTORY_S} s")
        if self.mode == "bias" and not (self.bias and all(math.isfinite(b) for b in self.bias)):
            raise FaultError("bias mode needs finite bias values")

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.start_s + self.duration_s


@dataclasses.dataclass(frozen=True)
class Gust:
    start_s: float
    duration_s: float
    wind_enu_m_s: tuple[float, float]
    """The gust's horizontal wind [m/s] ENU (x east, y north), added to the wind model."""

    def __post_init__(self) -> None:
        _window(self.start_s, self.duration_s)
        if not all(math.isfinite(v) for v in self.wind_enu_m_s):
            raise FaultError("a gust's wind must be finite")

    @property
    def speed_m_s(self) -> float:
        return math.hypot(*self.wind_enu_m_s)

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.start_s + self.duration_s


@dataclasses.dataclass(frozen=True)
class TetherFault:
    kind: str
    """``slack`` or ``snag`` (documentation of intent; the numbers decide)."""
    start_s: float
    duration_s: float
    rest_length_delta_m: float
    stiffness_factor: float = 1.0

    def __post_init__(self) -> None:
        _window(self.start_s, self.duration_s)
        if self.kind not in ("slack", "snag"):
            raise FaultError(f"tether fault is slack or snag, got {self.kind!r}")
        if not (math.isfinite(self.rest_length_delta_m) and self.stiffness_factor > 0):
            raise FaultError("tether fault: finite length change, stiffness factor > 0")

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.start_s + self.duration_s

    def tether(self, base: TetherParams) -> TetherParams:
        l0 = float(vec(base.rest_length_m)[0]) + self.rest_length_delta_m
        if l0 <= 0:
            raise FaultError(f"tether fault leaves a rest length of {l0} m")
        return dataclasses.replace(base, rest_length_m=l0, stiffness_n_m=float(
            vec(base.stiffness_n_m)[0]) * self.stiffness_factor)


Fault = SensorFault | Gust | TetherFault


@dataclasses.dataclass(frozen=True)
class FaultPlan:
    sensors: tuple[SensorFault, ...] = ()
    gusts: tuple[Gust, ...] = ()
    tether: tuple[TetherFault, ...] = ()

    @classmethod
    def of(cls, faults: Sequence[Fault]) -> FaultPlan:
        return cls(sensors=tuple(f for f in faults if isinstance(f, SensorFault)),
                   gusts=tuple(f for f in faults if isinstance(f, Gust)),
                   tether=tuple(f for f in faults if isinstance(f, TetherFault)))

    @property
    def empty(self) -> bool:
        return not (self.sensors or self.gusts or self.tether)

    def describe(self) -> list[str]:
        """One line per fault (logged at start, so a random schedule can be replayed)."""
        out = [f"sensor {f.channel} {f.mode} at {f.start_s:.3f} s for {f.duration_s:.3f} s"
               + (f" bias {list(f.bias)}" if f.mode == "bias" else "")
               + (f" delay {f.delay_s} s" if f.mode == "delay" else "") for f in self.sensors]
        out += [f"gust {g.speed_m_s:.2f} m/s toward ({g.wind_enu_m_s[0]:.3f}, "
                f"{g.wind_enu_m_s[1]:.3f}) ENU at {g.start_s:.3f} s for {g.duration_s:.3f} s"
                for g in self.gusts]
        out += [f"tether {f.kind}: rest length {f.rest_length_delta_m:+.3f} m, stiffness "
                f"x{f.stiffness_factor:g} at {f.start_s:.3f} s for {f.duration_s:.3f} s"
                for f in self.tether]
        return out


def gust_toward(start_s: float, duration_s: float, speed_m_s: float, dir_deg: float) -> Gust:
    a = math.radians(dir_deg)
    return Gust(start_s, duration_s, (speed_m_s * math.cos(a), speed_m_s * math.sin(a)))


def random_gusts(rng: np.random.Generator, n: int, start_s: float, window_s: float,
                 speed_m_s: tuple[float, float] = (3.0, 8.0),
                 duration_s: tuple[float, float] = (1.0, 3.0)) -> tuple[Gust, ...]:
    """``n`` gusts with speed and duration uniform in the ranges, direction uniform, each
    wholly inside [start, start + window)."""
    out = []
    for _ in range(n):
        d = float(rng.uniform(*duration_s))
        if d >= window_s:
            raise FaultError(f"a {d:.2f} s gust does not fit a {window_s} s window")
        t = start_s + float(rng.uniform(0.0, window_s - d))
        out.append(gust_toward(t, d, float(rng.uniform(*speed_m_s)),
                               float(rng.uniform(0.0, 360.0))))
    return tuple(sorted(out, key=lambda g: g.start_s))


def _range(text: str) -> tuple[float, float]:
    lo, sep, hi = text.partition("-")
    return (float(lo), float(hi)) if sep else (float(lo), float(lo))


def parse(spec: str, rng: np.random.Generator) -> list[Fault]:
    """One ``--fault`` spec (module docstring) -> its faults; ``rng`` draws random gusts."""
    head, _, rest = spec.partition(":")
    kind, at, window = head.partition("@")
    start, plus, dur = window.partition("+")
    try:
        if not (at and plus):
            raise ValueError("expected KIND@START+DURATION")
        t0, d = float(start), float(dur)
        kv = dict(p.split("=", 1) for p in rest.split(",") if p) if rest else {}
        known = {"sensor": {"ch", "mode", "bias", "delay"}, "gust": {"speed", "dir"},
                 "gusts": {"n", "speed", "dur"}, "slack": {"dl", "k"}, "snag": {"dl", "k"}}
        if kind not in known:
            raise ValueError(f"unknown fault kind {kind!r} (one of {sorted(known)})")
        extra = set(kv) - known[kind]
        if extra:
            raise ValueError(f"unknown key(s) {sorted(extra)} for {kind}")
        if kind == "sensor":
            return [SensorFault(kv.get("ch", ""), kv.get("mode", ""), t0, d,
                                tuple(float(b) for b in kv["bias"].split("/"))
                                if "bias" in kv else (), float(kv.get("delay", 0.0)))]
        if kind == "gust":
            return [gust_toward(t0, d, float(kv.get("speed", 5.0)), float(kv.get("dir", 0.0)))]
        if kind == "gusts":
            return list(random_gusts(rng, int(kv.get("n", 1)), t0, d,
                                     _range(kv.get("speed", "3-8")),
                                     _range(kv.get("dur", "1-3"))))
        default_dl, default_k = (0.5, 1.0) if kind == "slack" else (-0.2, 4.0)
        return [TetherFault(kind, t0, d, float(kv.get("dl", default_dl)),
                            float(kv.get("k", default_k)))]
    except (ValueError, KeyError) as e:
        if isinstance(e, FaultError):
            raise
        raise FaultError(f"bad fault spec {spec!r}: {e}") from e


def plan_from_specs(specs: Sequence[str], seed: int) -> FaultPlan:
    rng = np.random.default_rng([seed, 9])
    return FaultPlan.of([f for s in specs for f in parse(s, rng)])


# -- the world side ----------------------------------------------------------------------------


class WorldFaults:
    """Gusts and tether faults for :class:`sitl.host.WorldHost` (its ``faults``): the wind to
    add and the world model to integrate at a given time. The tether faults' world models are
    built here, once (building designs the LQR; no work mid-run)."""

    def __init__(self, plan: FaultPlan, base: world.WorldModel) -> None:
        if plan.gusts and not base.drag_on:
            raise FaultError("gusts need drag: set quad.aero_drag_n_s2_m2 > 0 (as for wind)")
        self.plan = plan
        self._models = [world.build(dataclasses.replace(
            base.params, tether=f.tether(base.params.tether))) for f in plan.tether]

    def model_at(self, t_s: float, base: world.WorldModel) -> world.WorldModel:
        for f, wm in zip(self.plan.tether, self._models, strict=True):
            if f.active(t_s):
                return wm
        return base

    def wind_at(self, t_s: float) -> np.ndarray | None:
        """The gusts' wind ``(1, 3)`` [m/s] ENU at ``t_s``, None when no gust blows."""
        active = [g for g in self.plan.gusts if g.active(t_s)]
        if not active:
            return None
        w = np.zeros((1, 3))
        for g in active:
            w[0, :2] += g.wind_enu_m_s
        return w


# -- the telemetry side ------------------------------------------------------------------------


class TelemetryFaults:
    """Sensor faults on the autopilot's outgoing messages (:class:`SensorFault`); ``apply``
    is called with each tick's message list. ``counts`` per (channel, mode): messages
    changed or dropped."""

    def __init__(self, faults: Sequence[SensorFault]) -> None:
        self.faults = tuple(faults)
        self._history: dict[str, collections.deque[tuple[float, tuple[float, ...]]]] = {
            ch: collections.deque() for ch in CHANNELS}
        self._stuck: dict[int, tuple[float, ...]] = {}
        self.counts: collections.Counter[str] = collections.Counter()

    def apply(self, now: float, msgs: list[Any]) -> list[Any]:
        if not self.faults:
            return msgs
        out = []
        for msg in msgs:
            kind = msg.get_type()
            keep = True
            for ch, (mtype, fields) in CHANNELS.items():
                if kind != mtype:
                    continue
                vals = tuple(float(getattr(msg, f)) for f in fields)
                hist = self._history[ch]
                new = vals
                for i, f in enumerate(self.faults):
                    if f.channel != ch:
                        continue
                    if not f.active(now):
                        self._stuck.pop(i, None)
                        continue
                    self.counts[f"{ch}:{f.mode}"] += 1
                    if f.mode == "off":
                        keep = False
                    elif f.mode == "nan":
                        new = (math.nan,) * len(fields)
                    elif f.mode == "stuck":
                        if i not in self._stuck:
                            self._stuck[i] = hist[-1][1] if hist else vals
                        new = self._stuck[i]
                    elif f.mode == "bias":
                        b = (*f.bias, *(0.0,) * len(fields))[:len(fields)]
                        if ch == "attitude":
                            b = (*f.bias[:3], *(0.0,) * 6)[:6]
                        new = tuple(v + bb for v, bb in zip(new, b, strict=True))
                    else:   # delay
                        old = [v for t, v in hist if t <= now - f.delay_s + 1e-9]
                        new = old[-1] if old else (hist[0][1] if hist else vals)
                hist.append((now, vals))
                while hist and hist[0][0] < now - HISTORY_S:
                    hist.popleft()
                if new is not vals:
                    for name, v in zip(fields, new, strict=True):
                        setattr(msg, name, v)
            if keep:
                out.append(msg)
        return out


__all__ = ["CHANNELS", "MODES", "FaultError", "FaultPlan", "Gust", "SensorFault",
           "TelemetryFaults", "TetherFault", "WorldFaults", "gust_toward", "parse",
           "plan_from_specs", "random_gusts"]
