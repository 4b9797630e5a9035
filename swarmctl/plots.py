"""Matplotlib figures (PNG) of experiment results and traces.

This module owns the figures: compactness per episode for each scheme (the paper's
Figs. 4 and 5), the conventional weight sweep (Fig. 2), the magnitude of each rule's
weighted vector over time for one drone (Figs. 6 and 7), and trajectories over the
obstacle points. Functions take results or a Trace and a path, write one PNG, and
return the path. The Agg backend is used, so no display is needed.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from swarmctl.experiment.results import ExperimentResult
from swarmctl.trace import RULES, Trace

__all__ = ["plot_compactness", "plot_rule_magnitudes", "plot_sweep", "plot_trajectories"]

# One colour per rule, kept across figures (avoidance purple, as in the paper's Fig. 6).
RULE_COLOURS = {
    "separation": "tab:red",
    "avoidance": "tab:purple",
    "migration": "tab:green",
    "alignment": "tab:blue",
    "cohesion": "tab:orange",
}
SCHEME_COLOURS = {"adaptive": "tab:blue", "conventional": "tab:red"}


def _save(fig: Figure, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def plot_compactness(result: ExperimentResult, path: str | Path) -> Path:
    """Mean pairwise distance of every episode, one series per scheme (Figs. 4, 5)."""
    fig, ax = plt.subplots(figsize=(9, 4))
    exclude = result.spec.procedure.capped_episodes == "exclude"
    for cell in result.cells:
        if cell.weight is not None:
            continue
        eps = [e for e in cell.episodes if not (exclude and e.capped)]
        idx = np.array([e.index for e in eps])
        comp = np.array([e.compactness for e in eps])
        colour = SCHEME_COLOURS.get(cell.scheme)
        ax.plot(idx, comp, ".-", lw=0.6, ms=3, color=colour, label=f"{cell.scheme}")
        m = cell.summary.compactness_mean
        ax.axhline(m, color=colour, ls="--", lw=1.2, label=f"{cell.scheme} mean {m:.1f}")
    unit = result.spec.units
    ax.set_xlabel("episode")
    ax.set_ylabel(f"flock compactness: mean pairwise distance ({unit})")
    note = ", capped episodes left out" if exclude else ""
    ax.set_title(f"{result.spec.name}: compactness per episode (seed {result.spec.seed}{note})")
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_sweep(result: ExperimentResult, path: str | Path) -> Path:
    """Crashed drones and compactness against the conventional weight (Fig. 2)."""
    cells = sorted((c for c in result.cells if c.weight is not None), key=lambda c: c.weight or 0.0)
    if not cells:
        raise ValueError("the results hold no sweep (run swarmctl experiment --sweep)")
    w = np.array([c.weight for c in cells], dtype=np.float64)
    crashes = np.array([c.summary.crashed for c in cells])
    comp = np.array([c.summary.compactness_mean for c in cells])
    lo = np.array([c.summary.compactness_ci95[0] for c in cells])
    hi = np.array([c.summary.compactness_ci95[1] for c in cells])
    fig, ax = plt.subplots(figsize=(7, 4))
    step = float(np.min(np.diff(w))) if w.size > 1 else 0.4
    ax.bar(w, crashes, width=0.6 * step, color="tab:gray", label="crashed drones")
    ax.set_xlabel("conventional separation = avoidance weight")
    ax.set_ylabel(f"crashed drones in {cells[0].summary.episodes} episodes")
    ax2 = ax.twinx()
    ax2.errorbar(w, comp, yerr=[comp - lo, hi - comp], color="tab:red", marker="o", capsize=3,
                 label="compactness (95% CI)")
    ax2.set_ylabel(f"mean compactness ({result.spec.units})")
    ax.set_title(f"{result.spec.name}: weight sweep (seed {result.spec.seed})")
    handles = ax.get_legend_handles_labels()
    handles2 = ax2.get_legend_handles_labels()
    ax.legend(handles[0] + handles2[0], handles[1] + handles2[1], loc="upper center", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def _time_label(trace: Trace) -> str:
    return "update" if trace.units == "unit" else "time (s)"


def plot_rule_magnitudes(trace: Trace, path: str | Path, drone: int = 0, title: str = "") -> Path:
    """|w_r z_r| of each rule over the ticks one drone was flying (Figs. 6, 7)."""
    if not 0 <= drone < trace.vehicles:
        raise ValueError(f"drone {drone} not in the trace (0..{trace.vehicles - 1})")
    flying = trace.active[:, drone]
    t = trace.time_s[flying]
    fig, ax = plt.subplots(figsize=(9, 4))
    for r in RULES:
        mag = np.linalg.norm(trace.vectors[r][flying, drone], axis=-1)
        ax.plot(t, mag, lw=0.9, color=RULE_COLOURS[r], label=r)
    ax.set_xlabel(_time_label(trace))
    ax.set_ylabel("magnitude of weighted rule vector")
    ax.set_title(title or f"rule magnitudes, drone {trace.vehicle_ids[drone]}")
    ax.legend(loc="upper right", fontsize=8, ncol=5)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_trajectories(trace: Trace, path: str | Path, title: str = "") -> Path:
    """Every drone's path (first two axes) over the obstacle points and the target."""
    fig, ax = plt.subplots(figsize=(9, 5.5))
    pts = trace.obstacle_points
    if pts.size:
        ax.scatter(pts[:, 0], pts[:, 1], s=3, color="black", label="obstacle points")
    for j in range(trace.vehicles):
        flying = trace.active[:, j]
        xy = trace.position[flying, j, :2]
        if xy.shape[0] == 0:
            continue
        # Break the line where the world wrapped, so wraps do not draw across the map.
        jumps = np.flatnonzero(np.linalg.norm(np.diff(xy, axis=0), axis=1) > 50.0) + 1
        for seg in np.split(xy, jumps):
            ax.plot(seg[:, 0], seg[:, 1], lw=0.8)
        ax.plot(xy[0, 0], xy[0, 1], "o", ms=3, color="tab:gray")
    target = trace.target[np.all(np.isfinite(trace.target), axis=1)]
    if target.size:
        ax.plot(target[:, 0], target[:, 1], "*", ms=12, color="gold", mec="black", label="target")
    unit = trace.units
    ax.set_xlabel(f"x ({unit})" if unit == "unit" else "first axis, north (m)")
    ax.set_ylabel(f"y ({unit})" if unit == "unit" else "second axis, east (m)")
    ax.set_aspect("equal", adjustable="datalim")
    if unit == "unit":
        ax.invert_yaxis()  # the paper's window: y grows downward
    ax.set_title(title or "trajectories")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower left", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)
