"""What the companion takes from a scenario file: the quad's mission, the role triggers, the
core's parameter overrides (the same TOML files as ``skyleash-sitl``; docs/companion.md).

Why a reader here and not ``sitl.scenario``: DESIGN.md's arrows forbid companion → sitl (the
companion must run on a vehicle without the simulator), yet the quad's leader path *is* the
companion's to fly. This module reads the subset the companion needs — ``duration_s``,
``quad_altitude_m``, ``quad_path``, ``roles``, ``obstacles``, ``params`` — and evaluates paths
with the same formulas; ``tests/test_companion_units.py`` checks it against ``sitl.scenario``
for every built-in at many times, so the two cannot drift apart silently. (The clean fix is to
move the scenario model below both; that is a refactor of sitl's files, not done here.)

Built-in names resolve to the TOML files shipped with the ``sitl`` package *as data*
(``importlib.resources``); no sitl code is imported.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from companion.core import core as cc
from companion.core import roles
from companion.core.model import F64
from companion.core.params import ParameterError
from companion.core.telemetry import RoverOdometry

BUILTINS = ("circle", "comparative", "obstacle-course", "transient", "validation")
WORLD_ONLY = {"noise", "wind", "motor", "lqr", "physics_dt_s", "world"}
"""Override sections that are the simulator's, not the core's (ignored here)."""


class MissionError(ValueError):
    """A scenario or parameter file the companion cannot use (the user's input's fault)."""


@dataclasses.dataclass(frozen=True)
class Path2D:
    """A time-parameterised planar path, ENU [m] (the scenario file's ``*_path`` table)."""

    spec: Mapping[str, Any]

    def at(self, t_s: float) -> tuple[F64, F64]:
        """(position ``(2,)`` [m], velocity ``(2,)`` [m/s]) at ``t_s``; formulas as in the
        scenario format (circle, line with bumps, square, polyline)."""
        d = self.spec
        kind = d["kind"]
        start_t = float(d.get("start_time_s", 0.0))
        tau = max(t_s - start_t, 0.0)
        moving = t_s >= start_t
        if kind == "circle":
            w = 2.0 * math.pi / float(d.get("period_s", 50.0))
            a = float(d.get("phase_rad", 0.0)) + w * tau
            r = float(d.get("radius_m", 3.0))
            c = np.asarray(d.get("center_m", (0.0, 0.0)), dtype=float)
            pos = c + r * np.array([math.cos(a), math.sin(a)])
            vel = r * w * np.array([-math.sin(a), math.cos(a)])
        elif kind == "line":
            speed = float(d.get("speed_m_s", 0.5))
            length = float(d.get("length_m", math.inf))
            h = float(d.get("heading_rad", 0.0))
            s = min(speed * tau, length)
            ds = speed if s < length else 0.0
            along = np.array([math.cos(h), math.sin(h)])
            left = np.array([-along[1], along[0]])
            off = doff = 0.0
            for b in d.get("bumps", ()):
                u = (s - float(b["station_m"])) / float(b["half_width_m"])
                if abs(u) < 1.0:
                    amp, hw = float(b["amplitude_m"]), float(b["half_width_m"])
                    off += amp * 0.5 * (1.0 + math.cos(math.pi * u))
                    doff += -amp * 0.5 * math.pi / hw * math.sin(math.pi * u)
            pos = np.asarray(d.get("start_m", (0.0, 0.0)), dtype=float) + s * along + off * left
            vel = ds * (along + doff * left)
        elif kind in ("square", "polyline"):
            speed = float(d.get("speed_m_s", 0.5))
            if kind == "square":
                cx, cy = (float(v) for v in d.get("center_m", (0.0, 0.0)))
                hs = float(d.get("side_m", 6.0)) / 2.0
                pts = np.array([(cx - hs, cy - hs), (cx + hs, cy - hs), (cx + hs, cy + hs),
                                (cx - hs, cy + hs), (cx - hs, cy - hs)])
            else:
                pts = np.asarray(d["waypoints_m"], dtype=float)
            seg = np.diff(pts, axis=0)
            seg_len = np.linalg.norm(seg, axis=1)
            total = float(seg_len.sum())
            s = speed * tau
            if kind == "square":
                s = s % total
            if s >= total:
                return pts[-1].astype(float), np.zeros(2)
            cum = np.cumsum(seg_len)
            i = int(np.searchsorted(cum, s, side="right"))
            s0 = float(np.concatenate([[0.0], cum])[i])
            unit = seg[i] / seg_len[i]
            pos = pts[i] + (s - s0) * unit
            vel = speed * unit
        else:
            raise MissionError(f"path kind must be circle, line, square or polyline, got {kind!r}")
        return pos, (vel if moving else np.zeros(2))


@dataclasses.dataclass(frozen=True)
class Mission:
    name: str
    duration_s: float
    quad_altitude_m: float
    quad_path: Path2D
    trigger: str
    initial_role: int
    switch_times_s: tuple[float, ...]
    detection_range_m: float
    obstacles_m: tuple[tuple[float, float], ...]
    params: Mapping[str, Any]

    def quad_row(self, t_s: float) -> F64:
        """The quad leader's setpoint row ``(7,)`` ENU at mission time ``t_s``: path, altitude,
        zero yaw (as the in-process loop's ``mission_row``)."""
        pos, vel = self.quad_path.at(t_s)
        return np.array([pos[0], pos[1], self.quad_altitude_m, vel[0], vel[1], 0.0, 0.0])


def load(name_or_path: str) -> Mission:
    """A built-in by name or a TOML file by path; MissionError says what is wrong."""
    if name_or_path in BUILTINS:
        text = resources.files("sitl").joinpath(f"scenarios/{name_or_path}.toml").read_text(
            encoding="utf-8")
        default = name_or_path
    else:
        p = Path(name_or_path)
        if not p.is_file():
            raise MissionError(f"no scenario named {name_or_path!r}: not a built-in "
                               f"({', '.join(BUILTINS)}) and no such file")
        text, default = p.read_text(encoding="utf-8"), p.stem
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise MissionError(f"{name_or_path}: not valid TOML: {e}") from None
    try:
        r = dict(d.get("roles", {}))
        trigger = str(r.get("trigger", "schedule"))
        if trigger not in ("schedule", "obstacles"):
            raise MissionError(f"roles.trigger must be schedule or obstacles, got {trigger!r}")
        initial = str(r.get("initial", "quad"))
        if initial not in ("quad", "rover"):
            raise MissionError(f"roles.initial must be quad or rover, got {initial!r}")
        m = Mission(
            name=str(d.get("name", default)), duration_s=float(d["duration_s"]),
            quad_altitude_m=float(d.get("quad_altitude_m", 6.2)),
            quad_path=Path2D(dict(d["quad_path"])), trigger=trigger,
            initial_role=roles.QUAD_LEADS if initial == "quad" else roles.ROVER_LEADS,
            switch_times_s=tuple(float(v) for v in r.get("switch_times_s", ())),
            detection_range_m=float(r.get("detection_range_m", 3.0)),
            obstacles_m=tuple((float(o["center_m"][0]), float(o["center_m"][1]))
                              for o in d.get("obstacles", ())),
            params=dict(d.get("params", {})))
        m.quad_path.at(0.0)
    except (KeyError, TypeError, ValueError, IndexError) as e:
        if isinstance(e, MissionError):
            raise
        raise MissionError(f"{name_or_path}: bad scenario: {e!r}") from None
    if not (m.duration_s > 0 and m.quad_altitude_m > 0):
        raise MissionError(f"{name_or_path}: duration_s and quad_altitude_m must be > 0")
    return m


class ScenarioRoles:
    """Roles from the scenario's trigger (schedule on mission time, or the rover near an
    obstacle): the stand-in for the role arbiter behind the same one-method interface
    (``role(mission_t_s, rover) -> QUAD_LEADS | ROVER_LEADS | None``; None = not granted)."""

    def __init__(self, mission: Mission) -> None:
        self.mission = mission

    def role(self, mission_t_s: float, rover: RoverOdometry | None) -> int | None:
        m = self.mission
        if m.trigger == "schedule":
            return int(roles.scheduled_role(mission_t_s, m.switch_times_s, m.initial_role, 1)[0])
        if rover is None:
            return None
        if not m.obstacles_m:
            return roles.QUAD_LEADS
        d = np.linalg.norm(np.asarray(m.obstacles_m) - rover.pos_m[0][None], axis=1)
        return roles.ROVER_LEADS if bool(np.any(d <= m.detection_range_m)) else roles.QUAD_LEADS


def _set(obj: Any, dotted: str, value: Any) -> Any:
    head, _, rest = dotted.partition(".")
    if not dataclasses.is_dataclass(obj) or head not in {f.name for f in
                                                         dataclasses.fields(obj)}:
        raise MissionError(f"unknown core parameter {dotted!r} on {type(obj).__name__}")
    if rest:
        return dataclasses.replace(obj, **{head: _set(getattr(obj, head), rest, value)})  # type: ignore[type-var]
    cur = getattr(obj, head)
    if isinstance(cur, bool) and not isinstance(value, bool):
        raise MissionError(f"{dotted} expects true/false, got {value!r}")
    if isinstance(cur, float | int) and not isinstance(cur, bool):
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise MissionError(f"{dotted} expects a number, got {value!r}")
        value = float(value)
    try:
        return dataclasses.replace(obj, **{head: value})  # type: ignore[type-var]
    except ParameterError as e:
        raise MissionError(str(e)) from None


def apply_core_overrides(cp: cc.CoreParams, overrides: Mapping[str, Any]) -> cc.CoreParams:
    """Dotted overrides on the core's parameters, as ``sitl.loop.apply_overrides`` applies them
    to the core: ``core.X`` and plain keys (``admittance.mass_kg``, ``variant``) and the shared
    sections (``quad``, ``tether``, ``rover``); world-only sections are skipped."""
    for key, value in overrides.items():
        head = key.split(".", 1)[0]
        if head in WORLD_ONLY:
            continue
        cp = _set(cp, key.split(".", 1)[1] if head == "core" else key, value)
    return cp


def load_params_file(path: str) -> dict[str, Any]:
    """A ``--params FILE.toml``: dotted keys (``"admittance.mass_kg" = 5``) or nested tables
    (``[admittance] mass_kg = 5``), flattened."""
    p = Path(path)
    if not p.is_file():
        raise MissionError(f"--params: no such file {path}")
    try:
        d = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise MissionError(f"--params {path}: not valid TOML: {e}") from None
    out: dict[str, Any] = {}

    def flat(prefix: str, v: Any) -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                flat(f"{prefix}.{k}" if prefix else k, x)
        else:
            out[prefix] = v
    flat("", d)
    return out


__all__ = ["BUILTINS", "Mission", "MissionError", "Path2D", "ScenarioRoles",
           "apply_core_overrides", "load", "load_params_file"]
