"""Figures in the spirit of the paper's Figs. 4–7 (matplotlib, Agg backend, PNG).

Colour roles follow the paper: the quadcopter red; the rover yellow with velocity estimation,
purple without, green with method [28] (Fig. 5); references grey. Solid lines are x, dashed y
(Fig. 4). Every axis is labelled with its unit.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from companion import scenario
from companion.core import roles
from sitl import loop

QUAD = "#d62728"
ROVER = {"with_velocity_estimation": "#e6b800", "without_velocity_estimation": "#7b3294",
         "method_28": "#2ca02c"}
REF = "#7f7f7f"
LABEL = {"with_velocity_estimation": "with velocity estimation",
         "without_velocity_estimation": "without velocity estimation",
         "method_28": "method [28]"}


def _shade_rover_lead(ax: plt.Axes, r: loop.LoopResult) -> None:
    lead = r.role[:, 0] == roles.ROVER_LEADS
    if lead.any():
        ax.fill_between(r.t_s, 0, 1, where=lead, transform=ax.get_xaxis_transform(),
                        color="0.9", zorder=0, label="rover leads")


def positions_vs_time(sc: scenario.Scenario, results: Mapping[str, loop.LoopResult],
                      path: Path) -> Path:
    """Fig. 4a/b: x (solid) and y (dashed) of both vehicles and the references, per variant."""
    n = len(results)
    fig, axes = plt.subplots(n, 1, figsize=(9, 3.2 * n), sharex=True, squeeze=False)
    for ax, (v, r) in zip(axes[:, 0], results.items(), strict=True):
        _shade_rover_lead(ax, r)
        ax.plot(r.t_s, r.quad_path_m[:, 0], color=REF, lw=1, label=r"$R_{x}$ reference")
        ax.plot(r.t_s, r.quad_path_m[:, 1], color=REF, lw=1, ls="--", label=r"$R_{y}$ reference")
        ax.plot(r.t_s, r.quad_pos_m[:, 0, 0], color=QUAD, label=r"$x_{quad}$")
        ax.plot(r.t_s, r.quad_pos_m[:, 0, 1], color=QUAD, ls="--", label=r"$y_{quad}$")
        ax.plot(r.t_s, r.rover_pos_m[:, 0, 0], color=ROVER[v], label=r"$x_{gr}$")
        ax.plot(r.t_s, r.rover_pos_m[:, 0, 1], color=ROVER[v], ls="--", label=r"$y_{gr}$")
        ax.set_ylabel("position [m]")
        ax.set_title(f"{sc.name}: {LABEL[v]}")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=7, ncol=4)
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def top_view(sc: scenario.Scenario, results: Mapping[str, loop.LoopResult], path: Path) -> Path:
    """Fig. 5a / insets of Fig. 4c–d: trajectories seen from above, obstacles as circles."""
    fig, ax = plt.subplots(figsize=(8, 6))
    first = next(iter(results.values()))
    ax.plot(first.quad_path_m[:, 0], first.quad_path_m[:, 1], color=REF, lw=1, ls=":",
            label="quad reference")
    for v, r in results.items():
        ax.plot(r.rover_pos_m[:, 0, 0], r.rover_pos_m[:, 0, 1], color=ROVER[v],
                label=f"rover, {LABEL[v]}")
        ax.plot(r.quad_pos_m[:, 0, 0], r.quad_pos_m[:, 0, 1], color=QUAD, lw=1,
                alpha=0.9 if v == "with_velocity_estimation" else 0.35,
                label=f"quadcopter ({LABEL[v]})")
    for o in sc.obstacles:
        ax.add_patch(plt.Circle(o.center_m, o.radius_m, color="k", alpha=0.5))
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(f"{sc.name}: top view")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def trajectories_3d(sc: scenario.Scenario, results: Mapping[str, loop.LoopResult],
                    path: Path) -> Path:
    """Fig. 4c/d, 6a: 3-D trajectories of both vehicles, per variant."""
    n = len(results)
    fig = plt.figure(figsize=(5.5 * n, 5))
    for k, (v, r) in enumerate(results.items()):
        ax = fig.add_subplot(1, n, k + 1, projection="3d")
        q, g = r.quad_pos_m[:, 0], r.rover_pos_m[:, 0]
        ax.plot(q[:, 0], q[:, 1], q[:, 2], color=QUAD, label="quadcopter")
        ax.plot(g[:, 0], g[:, 1], np.zeros(len(g)), color=ROVER[v], label="ground robot")
        for j in range(0, len(r.t_s), max(1, len(r.t_s) // 12)):
            ax.plot([q[j, 0], g[j, 0]], [q[j, 1], g[j, 1]], [q[j, 2], 0.0], color="0.6", lw=0.6)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.set_title(LABEL[v], fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle(f"{sc.name}: 3-D trajectories (grey: tether)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def transient(sc: scenario.Scenario, results: Mapping[str, loop.LoopResult], path: Path) -> Path:
    """Fig. 7a: the follower quad's x-velocity as the leader steps to its speed."""
    fig, ax = plt.subplots(figsize=(8, 4))
    for v, r in results.items():
        t = r.t_s
        keep = t <= 30.0
        ax.plot(t[keep], r.quad_vel_m_s[keep, 0, 0], color=ROVER[v],
                label=f"quadcopter (follower), {LABEL[v]}")
    ax.axhline(sc.rover_path.speed_m_s, color=REF, ls="--", label="leader path speed")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("follower x-velocity [m/s]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{sc.name}: transient response (first 30 s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def experiment_figures(sc: scenario.Scenario, results: Mapping[str, loop.LoopResult],
                       out_dir: Path) -> list[Path]:
    out = [positions_vs_time(sc, results, out_dir / "positions.png"),
           top_view(sc, results, out_dir / "top_view.png"),
           trajectories_3d(sc, results, out_dir / "trajectories_3d.png")]
    if sc.name == "transient":
        out.append(transient(sc, results, out_dir / "transient.png"))
    return out


def sweep_heatmaps(rows: list[dict], out_dir: Path) -> list[Path]:
    """Figs. 6b–c: mean RMS and sync index over the (m_v, c_v) grid."""
    from sitl import sweep  # local: figures is imported by sweep's caller, not the reverse

    paths = []
    for key, label, cmap in (("rms_m", "RMS of position error [m]", "viridis"),
                             ("sync_index", "sync index R (eq. 50) [-]", "viridis")):
        m_vs, c_vs, grid = sweep.grid_means(rows, key)
        fig, ax = plt.subplots(figsize=(6.5, 5.2))
        im = ax.imshow(grid, origin="lower", aspect="auto", cmap=cmap,
                       extent=(min(c_vs) - 0.5, max(c_vs) + 0.5, min(m_vs) - 0.5,
                               max(m_vs) + 0.5))
        fig.colorbar(im, ax=ax, label=label)
        if key == "rms_m":
            i, j = np.unravel_index(np.nanargmin(grid), grid.shape)
            ax.plot(c_vs[j], m_vs[i], "r*", ms=12, label=f"min RMS {grid[i, j]:.3f} m")
            _, region = sweep.feasible_region(grid)
            ax.contour(c_vs, m_vs, region.astype(float), levels=[0.5], colors="w",
                       linewidths=1.2)
            ax.plot([], [], "w-", label="RMS ≤ 1.25 × min (connected)")
            ax.legend(loc="upper right", fontsize=8)
        ax.set_xlabel("c_v [N·s/m]")
        ax.set_ylabel("m_v [kg]")
        ax.set_title(f"obstacle course sweep: {key} (mean of repeats)")
        fig.tight_layout()
        p = out_dir / f"sweep_{key}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths
