"""``report.md``: our numbers next to the paper's, with the difference and why they differ."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

WHY = {
    "rms_m": ("Our RMS depends on choices the paper does not state (path size and speed, "
              "pretension, estimator); the paper's values come from its Simulink model."),
    "sync_index": ("The paper does not say how the phase is taken; we use the Hilbert phase "
                   "of the mean-removed position (the detrended and velocity variants are in "
                   "metrics.json). On short, drifting paths the variants differ a lot."),
    "rise_time_s": ("Our rover's speed loop (gain 2) and the 6 m vertical tether, whose "
                    "horizontal stiffness is only the tension over the length, set how fast "
                    "the follower picks up the leader's motion; the paper's signal is unstated."),
    "overshoot_pct": ("Our follower quad's velocity overshoots more: the emulated autopilot's "
                      "LQR-I with the paper's Q = I overshoots 35 % on a position step, and "
                      "the leader estimate, built from the quad's own position and the "
                      "lagging ESO force, first dips then overshoots while the ESO catches up "
                      "(transient.png)."),
}


def _fmt(v: Any) -> str:
    return "—" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))


def experiment_report(doc: Mapping[str, Any], figures: Sequence[Path]) -> str:
    lines = [f"# {doc['scenario']}: in-process experiment", "",
             f"software {doc['software_version']}, seed {doc['seed']}, "
             f"{doc['duration_s']:.0f} s, transport {doc['transport']}", ""]
    if doc["overrides"]:
        lines += ["Overrides: " + ", ".join(f"`{k}={v}`" for k, v in doc["overrides"].items()),
                  ""]
    paper = doc.get("paper", {})
    lines += ["| variant | metric | ours | paper | difference |", "|---|---|---|---|---|"]
    used: set[str] = set()
    for v, m in doc["variants"].items():
        ref = paper.get(v, {}) if isinstance(paper.get(v), Mapping) else {}
        keys = ["rms_m", "sync_index", "circular_variance"]
        if "rise_time_s" in m:
            keys += ["rise_time_s", "overshoot_pct", "settling_time_s"]
            ref = {k: paper.get(k) for k in ("rise_time_s", "overshoot_pct")}
        for k in keys:
            ours, theirs = m.get(k), ref.get(k)
            diff = (f"{ours - theirs:+.3f}" if isinstance(ours, float)
                    and isinstance(theirs, float) else "—")
            if theirs is not None:
                used.add(k)
            lines.append(f"| {v} | {k} | {_fmt(ours)} | {_fmt(theirs)} | {diff} |")
    lines.append("")
    if not used:
        lines += [f"The paper reports no numbers for this experiment "
                  f"({paper.get('section', 'figures only')}).", ""]
    for k in sorted(used):
        lines += [f"- **{k}**: {WHY.get(k, '')}"]
    if used:
        lines.append("")
    lines += ["`sync_index` is R of eq. 50 (1 = in phase: what the paper calls CV); "
              "`circular_variance` is 1 − R.", "", "## Figures", ""]
    lines += [f"![{p.stem}]({p.name})" for p in figures]
    return "\n".join(lines) + "\n"
