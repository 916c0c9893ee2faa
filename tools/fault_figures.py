"""Figures of the fault-injection tests (docs/reliability.md §5) from the series they save.

    SKYLEASH_FAULT_DATA=out/faults python -m pytest -m e2e tests/test_faults_e2e.py \\
        tests/test_chaos_circle_e2e.py tests/test_gust_snag_e2e.py
    python tools/fault_figures.py out/faults docs/figures

Writes ``circle_chaos.png`` (the circle over a clean link and under 20 % loss + 1–200 ms
jitter), ``link_freeze.png`` (the rover's command around a frozen SITL and a frozen / killed
companion, with the 0.5 s deadline) and ``gust_snag.png`` (the circle through an 8 m/s gust and
a tether snag). A figure whose data file is missing is skipped (said so on stdout).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def _load(d: Path, name: str) -> Any:
    p = d / f"{name}.json"
    if not p.exists():
        print(f"skipped: no {p}")
        return None
    return json.loads(p.read_text())


def circle_chaos(doc: dict[str, Any], out: Path) -> Path:
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.6), gridspec_kw={"width_ratios": [1, 1.5]})
    style = {"clean": ("tab:blue", "clean link"),
             "lossy": ("tab:red", "20 % loss + 1–200 ms jitter")}
    for k, (c, label) in style.items():
        r = doc[k]
        q, rv = np.asarray(r["quad"]), np.asarray(r["rover"])
        ax0.plot(q[:, 0], q[:, 1], color=c, lw=1.2, label=f"quad, {label}")
        ax0.plot(rv[:, 0], rv[:, 1], color=c, lw=1.0, ls="--", label=f"rover, {label}")
        t = np.asarray(r["t"])
        e = np.linalg.norm(np.asarray(r["leader"]) - np.asarray(r["follower"]), axis=1)
        ax1.plot(t, e, color=c, lw=1.0, label=f"{label}: RMS {r['rms_m']:.3f} m")
    ax0.set_aspect("equal")
    ax0.set_xlabel("x east [m]")
    ax0.set_ylabel("y north [m]")
    ax0.set_title("top view (ENU)")
    ax0.legend(fontsize=7, loc="center left")
    t_sw = float(np.asarray(doc["clean"]["t"])[-1]) / 2
    ax1.axvline(t_sw, color="k", lw=0.8, ls=":")
    ax1.text(t_sw, ax1.get_ylim()[1] * 0.02, " rover leads →", fontsize=8, va="bottom")
    ax1.text(t_sw, ax1.get_ylim()[1] * 0.02, "← quad leads ", fontsize=8, va="bottom",
             ha="right")
    ax1.set_xlabel("mission time [s]")
    ax1.set_ylabel("leader–follower distance error [m]")
    ax1.set_title("error over time (eq. 49 integrand)")
    ax1.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.38, 1.0))
    ch = doc["lossy"].get("chaos") or {}
    if ch:
        fig.suptitle(f"30 s circle in real time, MAVLink through the chaos proxy (seed "
                     f"{ch.get('seed')}): fwd lost {ch['fwd']['loss']}/{ch['fwd']['received']}, "
                     f"back lost {ch['back']['loss']}/{ch['back']['received']}", fontsize=10)
    fig.tight_layout()
    p = out / "circle_chaos.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def link_freeze(freeze: dict[str, Any] | None, comp: dict[str, dict[str, Any]],
                out: Path) -> Path:
    n = (freeze is not None) + len(comp)
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.7 * n), squeeze=False)
    axes_l = list(axes[:, 0])
    if freeze is not None:
        ax = axes_l.pop(0)
        t0 = freeze["t_stop"]
        c = np.asarray(freeze["cmd"])
        ax.step(c[:, 0] - t0, c[:, 1], where="post", color="tab:blue",
                label="cmd_vel linear.x sent by the companion")
        ax.axvline(0.0, color="k", lw=1, label="SIGSTOP skyleash-sitl serve")
        ax.axvline(freeze["hold"] - t0, color="tab:red", ls="--",
                   label=f"companion HOLD (+{freeze['hold'] - t0:.3f} s)")
        ax.axvspan(0.0, 0.5, color="tab:red", alpha=0.08, label="0.5 s deadline")
        ax.axvline(freeze["t_cont"] - t0, color="k", ls=":", label="SIGCONT")
        ax.axvline(freeze["links_ok"] - t0, color="tab:green", ls="--",
                   label=f"LINKS_OK (+{freeze['links_ok'] - freeze['t_cont']:.2f} s after "
                   "SIGCONT)")
        ax.axvline(freeze["active"] - t0, color="tab:green", lw=1, label="ACTIVE again")
        ax.set_xlim(-1.5, freeze["active"] - t0 + 1.5)
        ax.set_ylabel("rover speed cmd [m/s]")
        ax.set_title("SITL (MAVLink side) frozen 2 s: the companion zeroes the rover\n(the rover "
                     "runs in its own world in this test: its commands saturate)", fontsize=10)
        ax.legend(fontsize=7, loc="lower left", ncol=2)
    for (sig, d), ax in zip(comp.items(), axes_l, strict=True):
        t0 = d["last_cmd"]
        c, w = np.asarray(d["cmd"]), np.asarray(d["wheels"])
        ax.step(c[:, 0] - t0, c[:, 1], where="post", color="tab:blue",
                label="cmd_vel from the companion")
        ax.step(w[:, 0] - t0, w[:, 1], where="post", color="tab:orange",
                label="cmd_vel_out: what the wheels get")
        ax.axvline(d["t_sig"] - t0, color="k", lw=1, label=f"{sig} skyleash-companion")
        ax.axvspan(0.0, 0.5, color="tab:red", alpha=0.08,
                   label="0.5 s after the last cmd_vel")
        ax.axvline(d["failsafe_after_last_setpoint_s"] + (d["t_sig"] - t0), color="tab:purple",
                   ls="--", label=f"PX4 failsafe → Hold ({d['failsafe_after_last_setpoint_s']:.3f}"
                   " s after the last setpoint)")
        ax.set_xlim(-2.0, 2.0)
        ax.set_ylabel("rover speed [m/s]")
        ax.set_title(f"companion {sig}: the rover stops by itself, the autopilot holds")
        ax.legend(fontsize=7, loc="lower left")
    axes[-1, 0].set_xlabel("time [s] (top: from the SIGSTOP; others: from the last cmd_vel)")
    fig.tight_layout()
    p = out / "link_freeze.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def gust_snag(d: dict[str, Any], out: Path) -> Path:
    t = np.asarray(d["t"])
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for k, c in (("clean", "tab:blue"), ("faults", "tab:red")):
        ax0.plot(t, d[f"err_{k}"], color=c, lw=1.0,
                 label=f"{'no faults' if k == 'clean' else 'gust + snag'}: RMS "
                 f"{d['rms_m'][k]:.3f} m")
        ax1.plot(t, d[f"tension_{k}"], color=c, lw=1.0)
    g, s = d["gust"], d["snag"]
    for ax in (ax0, ax1):
        ax.axvspan(g[0], g[0] + g[1], color="tab:orange", alpha=0.2)
        ax.axvspan(s[0], s[0] + max(s[1], 0.15), color="tab:purple", alpha=0.3)
        ax.axvline(float(t[-1]) / 2, color="k", lw=0.8, ls=":")
    ax0.text(g[0], ax0.get_ylim()[1] * 0.92, f" gust {g[2]:g} m/s, {g[1]:g} s", fontsize=8)
    ax0.text(s[0], ax0.get_ylim()[1] * 0.92, f" snag {s[1]:g} s", fontsize=8)
    ax0.set_ylabel("leader–follower error [m]")
    ax0.legend(fontsize=8, loc="upper center")
    ax0.set_title("30 s circle (lockstep) through a gust (quad leads) and a snag (rover leads)")
    ax1.set_ylabel("true tether tension [N]")
    ax1.set_xlabel("mission time [s]")
    fig.tight_layout()
    p = out / "gust_snag.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("data", type=Path, help="the tests' SKYLEASH_FAULT_DATA directory")
    ap.add_argument("out", type=Path, help="where the PNGs go")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    written = []
    doc = _load(a.data, "circle_chaos")
    if doc:
        written.append(circle_chaos(doc, a.out))
    freeze = _load(a.data, "freeze_sitl")
    comp = {s: d for s in ("SIGSTOP", "SIGKILL") if (d := _load(a.data, f"companion_{s}"))}
    if freeze or comp:
        written.append(link_freeze(freeze, comp, a.out))
    gs = _load(a.data, "gust_snag")
    if gs:
        written.append(gust_snag(gs, a.out))
    for p in written:
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
