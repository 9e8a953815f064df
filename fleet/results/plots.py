"""Paper-style figures (matplotlib, headless Agg backend).

Left panel: each vessel's track (uncontrolled vessels in black), boat-shaped hull outlines
at evenly spaced instants and a cross at each goal. Right panel: the smallest pairwise
distance against d_min over time. The title carries the run's verdict, so a deadlocked or
unsafe run can never look like a success.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from fleet.results.metrics import min_distance_series, verdict
from fleet.sim import SimResult

_COLOURS = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive"]
_SNAPSHOTS = 9


def hull_outline(length_m: float, beam_m: float) -> np.ndarray:
    """Boat-shaped polygon in the body frame (x forward, y starboard), (5, 2)."""
    L, B = length_m, beam_m
    return np.array(
        [[0.5 * L, 0.0], [0.2 * L, 0.5 * B], [-0.5 * L, 0.5 * B], [-0.5 * L, -0.5 * B], [0.2 * L, -0.5 * B]]
    )


def _outline_ned(outline: np.ndarray, north: float, east: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    return outline @ R.T + np.array([north, east])


def draw_run(ax_map, ax_dist, result: SimResult, summary: dict[str, Any], title: str | None = None) -> None:
    model = result.spec.model
    outline = hull_outline(model.length_m, model.beam_m)
    T = len(result.t)
    last = T - 1
    arrivals = [p["arrival_time_s"] for p in summary["per_vessel"]]
    done = [a for a in arrivals if a is not None]
    horizon = min(result.t[-1], max(done) * 1.05) if done and len(done) == len(arrivals) else result.t[-1]
    snaps = np.linspace(0, min(last, round(horizon / result.scenario.control_period_s)), _SNAPSHOTS).astype(int)
    for i, vid in enumerate(result.ids):
        colour = _COLOURS[i % len(_COLOURS)] if result.controlled[i] else "black"
        north, east = result.x[:, i, 0], result.x[:, i, 1]
        ax_map.plot(
            east,
            north,
            color=colour,
            lw=1.2,
            label=f"vessel {vid}" + ("" if result.controlled[i] else " (uncontrolled)"),
        )
        for k in snaps:
            poly = _outline_ned(outline, north[k], east[k], result.x[k, i, 2])
            ax_map.fill(poly[:, 1], poly[:, 0], facecolor=colour, alpha=0.25, edgecolor=colour, lw=0.8)
        ax_map.plot(result.goals[i, 1], result.goals[i, 0], marker="x", ms=9, mew=2, color=colour)
    ax_map.set_xlabel("east [m]")
    ax_map.set_ylabel("north [m]")
    ax_map.set_aspect("equal", adjustable="datalim")
    ax_map.grid(alpha=0.3)
    ax_map.legend(fontsize=7, loc="best")
    dmin = min_distance_series(result)
    ax_dist.plot(result.t, dmin, color="tab:blue", lw=1.2, label="smallest distance")
    ax_dist.axhline(result.d_min_m, color="tab:red", ls="--", lw=1.0, label=r"$d_{min}$")
    ax_dist.set_xlabel("time [s]")
    ax_dist.set_ylabel("distance [m]")
    ax_dist.set_ylim(0.0, max(3.0 * result.d_min_m, float(np.nanmin(dmin)) * 1.1))
    ax_dist.grid(alpha=0.3)
    ax_dist.legend(fontsize=7, loc="upper right")
    word = verdict(summary)
    text = title or f"{summary['scenario']}, {summary['algorithm']}"
    ax_map.set_title(
        f"{text}\n{word}: min distance {summary['min_distance_ratio']:.3f} d_min",
        fontsize=9,
        color="black" if summary["success"] else "tab:red",
    )


def run_figure(result: SimResult, summary: dict[str, Any], path: Path) -> None:
    fig, (ax_map, ax_dist) = plt.subplots(1, 2, figsize=(11, 4.8), gridspec_kw={"width_ratios": [1.1, 1]})
    draw_run(ax_map, ax_dist, result, summary)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def paper_figure(runs: list[tuple[SimResult, dict[str, Any], str]], suptitle: str, path: Path) -> None:
    """One figure of the paper: a row (map, distance) per run."""
    fig, axes = plt.subplots(
        len(runs), 2, figsize=(11, 4.6 * len(runs)), gridspec_kw={"width_ratios": [1.1, 1]}, squeeze=False
    )
    for row, (result, summary, title) in enumerate(runs):
        draw_run(axes[row, 0], axes[row, 1], result, summary, title)
    fig.suptitle(suptitle, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
