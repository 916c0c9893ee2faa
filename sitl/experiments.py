"""The paper's experiments, in-process: run a scenario's variants, compute the metrics, write
``metrics.json``, the figures and ``report.md``.

``metrics.json`` schema (``"schema": "skyleash.metrics/1"``)::

    {
      "schema": "skyleash.metrics/1", "software_version": str, "scenario": str,
      "seed": int, "duration_s": float, "transport": "in-process" | "sockets",
      "overrides": {dotted key: value},
      "parameters": {"world": {...}, "core": {...}},          # as run, units in the names
      "variants": {
        "<variant>": {                 # with_velocity_estimation, without_velocity_estimation,
                                       # method_28 where the scenario runs it
          "rms_m": float,              # eq. 49 over the run, leader vs follower, horizontal
          "rms_axes_m": [x, y],
          "sync_index": float,         # eq. 50, R (1 = in phase), variant "sync_variant"
          "circular_variance": float,  # 1 − R
          "mean_phase_lag_rad": float,
          "sync_variant": str,         # which phase signal the headline R uses
          "sync_by_variant": {"mean_removed": R, "detrended": R, "velocity": R},
          "role_switches": int,
          "handover_jump_m": [float],  # quad setpoint jump at each switch
          "force_estimate_rms_error_n": float,   # ESO vs the SITL's true tether force
          "rise_time_s", "overshoot_pct", "settling_time_s"   # transient scenario only
        }
      },
      "paper": {...}                   # the paper's numbers for this experiment, if any
    }

Leader and follower are whoever holds each role at each instant
(:meth:`LoopResult.leader_follower_xy`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from companion import scenario
from companion.core import core as cc
from companion.core.params import WorldParams
from sitl import loop, metrics

SCHEMA = "skyleash.metrics/1"
SYNC_HEADLINE = "mean_removed"
"""The phase signal of the headline sync index: the mean-removed position, as the mirror-game
literature the paper cites does (reading notes §3.2). The detrended and velocity variants are
reported beside it."""


def software_version() -> str:
    try:
        return metadata.version("skyleash")
    except metadata.PackageNotFoundError:
        return "unknown"


def _jsonable(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _jsonable(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def configure(sc: scenario.Scenario, overrides: Mapping[str, Any],
              variant: str) -> tuple[WorldParams, cc.CoreParams]:
    """World and core parameters for one variant: defaults, the scenario's overrides, then the
    user's."""
    wp, cp = loop.apply_overrides(WorldParams(), cc.CoreParams(variant=variant),  # type: ignore[arg-type]
                                  {**sc.params, **overrides})
    return wp, cp


def handover_jumps_m(r: loop.LoopResult, i: int = 0) -> list[float]:
    """The quad setpoint's horizontal jump at each role switch of run ``i`` [m]."""
    k = np.flatnonzero(np.diff(r.role[:, i]) != 0) + 1
    sp = r.quad_setpoint[:, i, :2]
    return [float(v) for v in np.linalg.norm(sp[k] - sp[k - 1], axis=1)]


def variant_metrics(r: loop.LoopResult, sc: scenario.Scenario, i: int = 0) -> dict[str, Any]:
    """The metrics of one run (batch element ``i``) of a loop result."""
    lead, fol = r.leader_follower_xy()
    lead, fol = lead[:, i], fol[:, i]
    rms, rms_axes = metrics.rms_error_m(lead, fol)
    sync = {v: metrics.sync_index(lead, fol, variant=v) for v in metrics.SYNC_VARIANTS}
    head = sync[SYNC_HEADLINE]
    f_err = r.force_est_n[:, i] - r.force_true_n[:, i]
    settle = r.t_s >= 1.0
    out: dict[str, Any] = {
        "rms_m": float(rms), "rms_axes_m": [float(v) for v in rms_axes],
        "sync_index": float(head.r), "circular_variance": float(head.circular_variance),
        "mean_phase_lag_rad": float(head.mean_phase_lag_rad), "sync_variant": SYNC_HEADLINE,
        "sync_by_variant": {v: float(s.r) for v, s in sync.items()},
        "role_switches": int(np.count_nonzero(np.diff(r.role[:, i]))),
        "handover_jump_m": handover_jumps_m(r, i),
        "force_estimate_rms_error_n": float(np.sqrt(np.mean(np.sum(f_err[settle] ** 2,
                                                                     axis=1)))),
    }
    if sc.name == "transient":
        info = transient_info(r, i)
        out.update(rise_time_s=info.rise_time_s, overshoot_pct=info.overshoot_pct,
                   settling_time_s=info.settling_time_s)
    return out


def transient_info(r: loop.LoopResult, i: int = 0) -> metrics.StepInfo:
    """Step metrics of the follower quad's x-velocity while the leader steps to its path speed
    (the §4.4 experiment; scenario comment says why this signal). The final value is the mean
    over the last 20 % of the run (the leader's cruise speed as the follower sees it)."""
    v = r.quad_vel_m_s[:, i, 0]
    n = len(v)
    return metrics.step_info(r.t_s, v, y0=0.0, y_final=float(v[int(0.8 * n):].mean()))


def run_variants(sc: scenario.Scenario, overrides: Mapping[str, Any],
                 variants: Sequence[str] | None = None) -> dict[str, loop.LoopResult]:
    """Run each of the scenario's variants (or ``variants``) once, in-process."""
    out = {}
    for v in variants or sc.variants:
        wp, cp = configure(sc, overrides, v)
        out[v] = loop.run(sc, wp, cp)
    return out


def metrics_document(sc: scenario.Scenario, overrides: Mapping[str, Any],
                     results: Mapping[str, loop.LoopResult],
                     transport: str = "in-process") -> dict[str, Any]:
    """The ``metrics.json`` content (module docstring)."""
    first = next(iter(results))
    wp, cp = configure(sc, overrides, first)
    return _jsonable({
        "schema": SCHEMA, "software_version": software_version(), "scenario": sc.name,
        "seed": sc.seed, "duration_s": sc.duration_s, "transport": transport,
        "overrides": dict(overrides),
        "parameters": {"world": wp, "core": dataclasses.replace(cp, variant=first)},
        "variants": {v: variant_metrics(r, sc) for v, r in results.items()},
        "paper": dict(sc.paper),
    })


def run_experiment(name_or_path: str, out_dir: Path, *, seed: int | None = None,
                   overrides: Mapping[str, Any] | None = None, figures: bool = True,
                   variants: Sequence[str] | None = None) -> dict[str, Any]:
    """Run a scenario's variants (or ``variants``), write ``metrics.json``, figures and
    ``report.md`` in ``out_dir``; return the metrics document."""
    sc = scenario.load(name_or_path)
    if seed is not None:
        sc = dataclasses.replace(sc, seed=seed)
    if variants:
        unknown = set(variants) - set(cc.VARIANTS)
        if unknown:
            raise scenario.ScenarioError(f"unknown variant(s) {sorted(unknown)}; "
                                         f"choose from {', '.join(cc.VARIANTS)}")
        sc = dataclasses.replace(sc, variants=tuple(variants))
    overrides = dict(overrides or {})
    results = run_variants(sc, overrides)
    doc = metrics_document(sc, overrides, results)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "metrics.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    written: list[Path] = []
    if figures:
        from sitl import figures as fig  # matplotlib only when figures are asked for
        written = fig.experiment_figures(sc, results, out_dir)
    from sitl import report
    (out_dir / "report.md").write_text(report.experiment_report(doc, written), encoding="utf-8")
    return doc
