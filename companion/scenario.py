"""Scenarios as data: each vehicle's path, obstacles, role triggers, parameters, duration, seed.

A scenario is a TOML file (the built-ins ship in ``companion/scenarios/``; a user passes a path).
Paths are time-parameterised in the world frame (ENU, metres, seconds):

- ``circle``: centre, radius, period, phase; counter-clockwise for a positive period;
- ``line``: a start, a heading and a speed, with optional smooth lateral detours ("bumps",
  y_⊥ = A·(1 + cos(π s/w))/2 for |s| < w about each bump's station) for obstacle avoidance;
- ``square``: centre, side and speed, starting at a corner, counter-clockwise;
- ``polyline``: waypoints flown at a constant speed.

Role triggers: ``schedule`` (the initial leader and the switch times, §4.1) or ``obstacles``
(the rover leads while it detects an obstacle within ``detection_range_m``, §4.3).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path as FsPath
from typing import Any

import numpy as np

from companion.core.model import F64
from companion.core.params import ParameterError
from companion.core.roles import QUAD_LEADS, ROVER_LEADS

BUILTINS = ("circle", "comparative", "obstacle-course", "transient", "validation")


class ScenarioError(ValueError):
    """A scenario file that cannot be used (missing, malformed, impossible values)."""


@dataclasses.dataclass(frozen=True)
class Bump:
    """A lateral detour of a ``line`` path."""

    station_m: float
    """Distance along the line of the detour's centre [m]."""
    amplitude_m: float
    """Peak lateral offset (positive to the left of the heading) [m]."""
    half_width_m: float
    """Half the length of the detour along the line [m]."""


@dataclasses.dataclass(frozen=True)
class PathSpec:
    """A time-parameterised planar path (module docstring)."""

    kind: str
    center_m: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 3.0
    period_s: float = 50.0
    phase_rad: float = 0.0
    start_m: tuple[float, float] = (0.0, 0.0)
    heading_rad: float = 0.0
    speed_m_s: float = 0.5
    length_m: float = math.inf
    side_m: float = 6.0
    bumps: tuple[Bump, ...] = ()
    waypoints_m: tuple[tuple[float, float], ...] = ()
    start_time_s: float = 0.0
    """The path holds its first point until this time [s]."""

    def __post_init__(self) -> None:
        if self.kind not in ("circle", "line", "square", "polyline"):
            raise ScenarioError(f"path kind must be circle, line, square or polyline, "
                                f"got {self.kind!r}")
        for name in ("radius_m", "speed_m_s", "side_m", "length_m"):
            v = getattr(self, name)
            if not (v > 0):
                raise ScenarioError(f"path {name} must be > 0, got {v!r}")
        if self.kind == "circle" and (self.period_s == 0 or not math.isfinite(self.period_s)):
            raise ScenarioError("circle period_s must be finite and non-zero")
        if self.kind == "polyline" and len(self.waypoints_m) < 2:
            raise ScenarioError("a polyline needs at least two waypoints")

    def at(self, t_s: float) -> tuple[F64, F64]:
        """(position ``(2,)`` [m], velocity ``(2,)`` [m/s]) at time ``t_s``."""
        tau = max(t_s - self.start_time_s, 0.0)
        moving = t_s >= self.start_time_s
        if self.kind == "circle":
            w = 2.0 * math.pi / self.period_s
            a = self.phase_rad + w * tau
            ca, sa = math.cos(a), math.sin(a)
            r, rw = self.radius_m, self.radius_m * w
            # on floats, in numpy's order (c + r·[cos, sin], (r·w)·[−sin, cos]): the same bits
            # as the array expressions, without their temporaries (the companion's every tick)
            pos = np.array([self.center_m[0] + r * ca, self.center_m[1] + r * sa])
            vel = np.array([rw * -sa, rw * ca])
        elif self.kind == "line":
            s = min(self.speed_m_s * tau, self.length_m)
            ds = self.speed_m_s if s < self.length_m else 0.0
            along = np.array([math.cos(self.heading_rad), math.sin(self.heading_rad)])
            left = np.array([-along[1], along[0]])
            off, doff = 0.0, 0.0
            for b in self.bumps:
                u = (s - b.station_m) / b.half_width_m
                if abs(u) < 1.0:
                    off += b.amplitude_m * 0.5 * (1.0 + math.cos(math.pi * u))
                    doff += -b.amplitude_m * 0.5 * math.pi / b.half_width_m * math.sin(math.pi * u)
            pos = np.asarray(self.start_m) + s * along + off * left
            vel = ds * (along + doff * left)
        else:
            pts = np.asarray(self.waypoints_m if self.kind == "polyline" else self._square())
            seg = np.diff(pts, axis=0)
            seg_len = np.linalg.norm(seg, axis=1)
            total = float(seg_len.sum())
            s = self.speed_m_s * tau
            if self.kind == "square":
                s = s % total
            if s >= total:
                return pts[-1].astype(float), np.zeros(2)
            i = int(np.searchsorted(np.cumsum(seg_len), s, side="right"))
            s0 = float(np.concatenate([[0.0], np.cumsum(seg_len)])[i])
            unit = seg[i] / seg_len[i]
            pos = pts[i] + (s - s0) * unit
            vel = self.speed_m_s * unit
        return pos, (vel if moving else np.zeros(2))

    def _square(self) -> list[tuple[float, float]]:
        cx, cy = self.center_m
        h = self.side_m / 2.0
        return [(cx - h, cy - h), (cx + h, cy - h), (cx + h, cy + h), (cx - h, cy + h),
                (cx - h, cy - h)]


@dataclasses.dataclass(frozen=True)
class Obstacle:
    """A cylinder on the ground the rover must go round."""

    center_m: tuple[float, float]
    radius_m: float = 0.5


@dataclasses.dataclass(frozen=True)
class RoleSpec:
    """Who leads, and when it changes."""

    trigger: str = "schedule"
    """``schedule`` or ``obstacles``."""
    initial: str = "quad"
    """The first leader: ``quad`` or ``rover``."""
    switch_times_s: tuple[float, ...] = ()
    """For ``schedule``: when the lead changes hands [s]."""
    detection_range_m: float = 3.0
    """For ``obstacles``: the rover leads while an obstacle's centre is this close [m]."""

    def __post_init__(self) -> None:
        if self.trigger not in ("schedule", "obstacles"):
            raise ScenarioError(f"roles.trigger must be schedule or obstacles, "
                                f"got {self.trigger!r}")
        if self.initial not in ("quad", "rover"):
            raise ScenarioError(f"roles.initial must be quad or rover, got {self.initial!r}")
        if list(self.switch_times_s) != sorted(self.switch_times_s):
            raise ScenarioError("roles.switch_times_s must be sorted")

    @property
    def initial_role(self) -> int:
        return QUAD_LEADS if self.initial == "quad" else ROVER_LEADS


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One experiment's world and schedule (module docstring)."""

    name: str
    duration_s: float
    quad_path: PathSpec
    rover_path: PathSpec
    description: str = ""
    quad_altitude_m: float = 6.2
    """The quad's altitude reference above the rover's attachment plane [m]: 6 m (§4.3) plus a
    0.2 m stretch so the 6 m tether stays taut (5.1 N of pretension at k_c = 25.4 N/m)."""
    roles: RoleSpec = dataclasses.field(default_factory=RoleSpec)
    obstacles: tuple[Obstacle, ...] = ()
    variants: tuple[str, ...] = ("with_velocity_estimation", "without_velocity_estimation")
    params: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """Parameter overrides, dotted keys as on the command line (``admittance.mass_kg = 5``)."""
    seed: int = 0
    paper: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """The paper's reported numbers for this experiment, for the report."""

    def __post_init__(self) -> None:
        if not (self.duration_s > 0 and math.isfinite(self.duration_s)):
            raise ScenarioError(f"duration_s must be > 0, got {self.duration_s!r}")
        if not self.quad_altitude_m > 0:
            raise ScenarioError("quad_altitude_m must be > 0")


def _path(d: Mapping[str, Any], where: str) -> PathSpec:
    if not isinstance(d, Mapping) or "kind" not in d:
        raise ScenarioError(f"{where} must be a table with a 'kind'")
    kw = dict(d)
    try:
        if "bumps" in kw:
            kw["bumps"] = tuple(Bump(**b) for b in kw["bumps"])
        for key in ("center_m", "start_m"):
            if key in kw:
                kw[key] = tuple(float(v) for v in kw[key])
        if "waypoints_m" in kw:
            kw["waypoints_m"] = tuple(tuple(float(v) for v in p) for p in kw["waypoints_m"])
        return PathSpec(**kw)
    except TypeError as e:
        raise ScenarioError(f"{where}: {e}") from None


def from_mapping(d: Mapping[str, Any], default_name: str = "scenario") -> Scenario:
    """A :class:`Scenario` from parsed TOML; ScenarioError names what is wrong."""
    known = {f.name for f in dataclasses.fields(Scenario)}
    unknown = set(d) - known
    if unknown:
        raise ScenarioError(f"unknown scenario keys {sorted(unknown)}")
    for key in ("duration_s", "quad_path", "rover_path"):
        if key not in d:
            raise ScenarioError(f"scenario needs '{key}'")
    try:
        roles = RoleSpec(**{k: (tuple(v) if k == "switch_times_s" else v)
                            for k, v in dict(d.get("roles", {})).items()})
        obstacles = tuple(Obstacle(center_m=tuple(o["center_m"]),
                                   radius_m=float(o.get("radius_m", 0.5)))
                          for o in d.get("obstacles", ()))
        return Scenario(
            name=str(d.get("name", default_name)), description=str(d.get("description", "")),
            duration_s=float(d["duration_s"]), quad_path=_path(d["quad_path"], "quad_path"),
            rover_path=_path(d["rover_path"], "rover_path"),
            quad_altitude_m=float(d.get("quad_altitude_m", 6.2)), roles=roles,
            obstacles=obstacles,
            variants=tuple(d.get("variants", Scenario.__dataclass_fields__["variants"].default)),
            params=dict(d.get("params", {})), seed=int(d.get("seed", 0)),
            paper=dict(d.get("paper", {})))
    except (TypeError, KeyError, ValueError, ParameterError) as e:
        if isinstance(e, ScenarioError):
            raise
        raise ScenarioError(f"bad scenario: {e}") from None


def load(name_or_path: str) -> Scenario:
    """A built-in by name (:data:`BUILTINS`) or a TOML file by path."""
    if name_or_path in BUILTINS:
        text = resources.files("companion").joinpath(f"scenarios/{name_or_path}.toml").read_text(
            encoding="utf-8")
        default_name = name_or_path
    else:
        path = FsPath(name_or_path)
        if not path.is_file():
            raise ScenarioError(f"no scenario named {name_or_path!r}: not a built-in "
                                f"({', '.join(BUILTINS)}) and no such file")
        text = path.read_text(encoding="utf-8")
        default_name = path.stem
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{name_or_path}: not valid TOML: {e}") from None
    return from_mapping(data, default_name)


def mission_row(sc: Scenario, t_s: float) -> F64:
    """The quad leader's setpoint row ``(7,)`` at ``t_s``: its path, the scenario's altitude,
    zero yaw — ENU [x y z vx vy vz yaw]. Before the mission (``t_s < 0``) the path's start at
    rest: the pair waits there (no velocity feed-forward toward a path not yet begun)."""
    if t_s < 0.0:
        pos, _ = sc.quad_path.at(0.0)
        return np.array([pos[0], pos[1], sc.quad_altitude_m, 0.0, 0.0, 0.0, 0.0])
    pos, vel = sc.quad_path.at(t_s)
    return np.array([pos[0], pos[1], sc.quad_altitude_m, vel[0], vel[1], 0.0, 0.0])


def obstacle_detected(rover_xy_m: F64, scenario: Scenario) -> np.ndarray:
    """The rover's obstacle sensor ``(batch,)`` bool: an obstacle centre within range."""
    if not scenario.obstacles:
        return np.zeros(rover_xy_m.shape[0], dtype=bool)
    centers = np.asarray([o.center_m for o in scenario.obstacles])
    d = np.linalg.norm(rover_xy_m[:, None, :] - centers[None], axis=2)
    return bool_any(d <= scenario.roles.detection_range_m)


def bool_any(a: np.ndarray) -> np.ndarray:
    return np.asarray(a.any(axis=1), dtype=bool)


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings (dotted keys) to a mapping; values parsed as TOML scalars."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ScenarioError(f"--param expects KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            out[key.strip()] = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value.strip()
    return out
