"""What the companion takes from a scenario file: the quad's mission, the role triggers, the
core's parameter overrides (the same TOML files as ``skyleash-sitl``; docs/companion.md).

The scenario model itself (paths, obstacles, role triggers, loading) is
:mod:`companion.scenario`, which the simulator imports too: one reader, one set of path
formulas for the companion and the SITL.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from companion import scenario
from companion.core import core as cc
from companion.core import roles
from companion.core.model import F64
from companion.core.params import ParameterError, replace_dotted
from companion.core.telemetry import RoverOdometry
from protocols import gate

BUILTINS = scenario.BUILTINS
WORLD_ONLY = {"noise", "wind", "motor", "lqr", "physics_dt_s", "world"}
"""Override sections that are the simulator's, not the core's (ignored here)."""
MissionError = scenario.ScenarioError
"""A scenario or parameter file the companion cannot use (the user's input's fault)."""


@dataclasses.dataclass(frozen=True)
class Mission:
    """The companion's view of a scenario: the quad's leader path and what decides roles."""

    scenario: scenario.Scenario

    @property
    def name(self) -> str:
        return self.scenario.name

    @property
    def duration_s(self) -> float:
        return self.scenario.duration_s

    @property
    def params(self) -> Mapping[str, Any]:
        return self.scenario.params

    def quad_row(self, t_s: float) -> F64:
        """The quad leader's setpoint row ``(7,)`` ENU at mission time ``t_s``: path, altitude,
        zero yaw (the in-process loop's ``sitl.loop.mission_row`` is this function)."""
        return scenario.mission_row(self.scenario, t_s)


def load(name_or_path: str) -> Mission:
    """A built-in by name or a TOML file by path; MissionError says what is wrong."""
    return Mission(scenario.load(name_or_path))


class ScenarioRoles:
    """Roles from the scenario's trigger (schedule on mission time, or the rover near an
    obstacle): the stand-in for the role arbiter behind the same one-method interface
    (``role(mission_t_s, rover) -> QUAD_LEADS | ROVER_LEADS | None``; None = not granted)."""

    def __init__(self, mission: Mission) -> None:
        self.mission = mission

    def role(self, mission_t_s: float, rover: RoverOdometry | None) -> int | None:
        sc = self.mission.scenario
        if sc.roles.trigger == "schedule":
            return int(roles.scheduled_role(mission_t_s, sc.roles.switch_times_s,
                                            sc.roles.initial_role, 1)[0])
        if rover is None:
            return None
        return int(roles.obstacle_role(scenario.obstacle_detected(rover.pos_m, sc))[0])


def apply_core_overrides(cp: cc.CoreParams, overrides: Mapping[str, Any]) -> cc.CoreParams:
    """Dotted overrides on the core's parameters, as ``sitl.loop.apply_overrides`` applies them
    to the core: ``core.X`` and plain keys (``admittance.mass_kg``, ``variant``) and the shared
    sections (``quad``, ``tether``, ``rover``); world-only sections are skipped."""
    for key, value in overrides.items():
        head = key.split(".", 1)[0]
        if head in WORLD_ONLY or head == gate.GATE_SECTION:   # gate: envelope_overrides
            continue
        try:
            cp = replace_dotted(cp, key.split(".", 1)[1] if head == "core" else key, value)
        except ParameterError as e:
            raise MissionError(f"core parameter: {e}") from None
    return cp


def envelope_overrides(env: gate.Envelope, overrides: Mapping[str, Any]) -> gate.Envelope:
    """The semantic gate's envelope with the ``gate.*`` keys of ``overrides`` (a scenario's
    ``[params]`` or a ``--params`` file's ``[gate]`` table) applied; MissionError names a bad
    one."""
    try:
        return gate.envelope_from_overrides(overrides.items(), env)
    except ValueError as e:
        raise MissionError(f"gate parameter: {e}") from None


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


__all__ = ["BUILTINS", "Mission", "MissionError", "ScenarioRoles", "apply_core_overrides",
           "envelope_overrides", "load", "load_params_file"]
