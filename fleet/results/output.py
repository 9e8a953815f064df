"""What a run writes to its ``--out`` directory, and how to read it back.

    summary.json      the summary of ``fleet sim --json`` (docs/outputs.md lists every key)
    timeseries.csv    one row per vessel per control instant (columns below)
    utilization.csv   steady-state utilisation per thruster (Table I's raw numbers)
    run.png           trajectories and smallest pairwise distance (paper-style figure)

``timeseries.csv`` columns, SI units, NED frame, angles in radians:

    t_s, vessel_id, controlled, north_m, east_m, yaw_rad, u_m_s, v_m_s, r_rad_s,
    tau_d_x_n, tau_d_y_n, tau_d_n_nm, f1_n..fk_n, alpha1_rad..alphak_rad,
    qp_status, barrier_active, min_row_h_m, max_slack_m_s, solver_time_us, iterations

``f``/``alpha`` are the command applied from ``t_s`` on; the last instant repeats the last
command. ``qp_status`` is the allocation status word (solved, relaxed, ...).
``load_timeseries`` returns the file as a dict of numpy columns.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from fleet.results.metrics import relaxed_ticks, thruster_utilization
from fleet.sim import STATUS_BY_CODE, SimResult


def timeseries_columns(k: int) -> list[str]:
    return (
        [
            "t_s",
            "vessel_id",
            "controlled",
            "north_m",
            "east_m",
            "yaw_rad",
            "u_m_s",
            "v_m_s",
            "r_rad_s",
            "tau_d_x_n",
            "tau_d_y_n",
            "tau_d_n_nm",
        ]
        + [f"f{i + 1}_n" for i in range(k)]
        + [f"alpha{i + 1}_rad" for i in range(k)]
        + ["qp_status", "barrier_active", "min_row_h_m", "max_slack_m_s", "solver_time_us", "iterations"]
    )


def write_timeseries(result: SimResult, path: Path) -> None:
    k = result.spec.model.n_thrusters
    T, N = result.status.shape
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(timeseries_columns(k))
        for t in range(T):
            for i in range(N):
                h = result.min_row_h[t, i]
                writer.writerow(
                    [f"{result.t[t]:.3f}", result.ids[i], int(result.controlled[i])]
                    + [repr(float(v)) for v in result.x[t, i]]
                    + [repr(float(v)) for v in result.tau_d[t, i]]
                    + [repr(float(v)) for v in result.u[t, i]]
                    + [
                        STATUS_BY_CODE[result.status[t, i]].value,
                        int(result.barrier_active[t, i]),
                        "" if math.isinf(h) else repr(float(h)),
                        repr(float(result.max_slack[t, i])),
                        f"{result.solver_time_s[t, i] * 1e6:.2f}",
                        int(result.iterations[t, i]),
                    ]
                )


def load_timeseries(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a ``timeseries.csv`` as arrays (numbers as float/int, status as str)."""
    with Path(path).open(newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader)
        rows = list(reader)
    out: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        col = [r[j] for r in rows]
        if name == "qp_status":
            out[name] = np.array(col)
        elif name in ("vessel_id", "controlled", "barrier_active", "iterations"):
            out[name] = np.array([int(v) for v in col])
        else:
            out[name] = np.array([float(v) if v != "" else math.inf for v in col])
    return out


def write_utilization(result: SimResult, path: Path) -> None:
    util = thruster_utilization(result)
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["vessel_id", "thruster", "utilization_percent"])
        for i, vid in enumerate(result.ids):
            for j, value in enumerate(util[i]):
                writer.writerow([vid, j + 1, f"{value:.6f}"])


def write_relaxed(result: SimResult, path: Path) -> None:
    """Every relaxed tick: when, which vessel, which of its rows were short or binding (peer ids,
    space-separated), the largest angle between their normals, and the largest shortfall."""
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["t_s", "vessel", "rows", "angle_deg", "max_slack_m_s"])
        for r in relaxed_ticks(result):
            angle = "" if r["angle_deg"] is None else f"{r['angle_deg']:.2f}"
            rows = " ".join(map(str, r["rows"]))
            writer.writerow([f"{r['t_s']:.1f}", r["vessel"], rows, angle, f"{r['max_slack_m_s']:.6g}"])


def write_run(result: SimResult, summary: dict[str, Any], out_dir: str | Path, figure: bool = True) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    write_timeseries(result, out / "timeseries.csv")
    write_utilization(result, out / "utilization.csv")
    write_relaxed(result, out / "relaxed.csv")
    if figure:
        from fleet.results.plots import run_figure  # matplotlib only when a figure is wanted

        run_figure(result, summary, out / "run.png")
    return out
