"""``fleet sweep``: where safety ends as peer messages get late and lost.

For each hull's four-vessel crossing, every peer link gets the same fixed delay and
independent loss (bridge.impairment, seeded), over a grid of delays and loss rates, once
with the paper's plain use of the newest message and once with the delay-aware barrier
(peers extrapolated to now, d_min widened with the information's age). Each point is an
in-process lockstep run (the fleet of processes reproduces these exactly: tests show it).

Judged as everywhere else: safe while the smallest distance stays >= 0.98 d_min; arrived
when every vessel reached its goal; QP fallbacks are ticks whose allocation was relaxed,
inaccurate, failed or had invalid input. The envelope is stated per hull and barrier: the
largest tested delay up to which every loss rate stayed safe.
"""

from __future__ import annotations

import csv
import statistics
from dataclasses import dataclass
from pathlib import Path

from bridge.impairment import ImpairmentConfig, Target
from fleet.options import RunOptions
from fleet.results.metrics import summarize
from fleet.scenario import load_scenario
from fleet.sim import simulate
from fleet.studies.parallel import Engine, run_logged, write_csv

DELAYS = (0.0, 0.1, 0.2, 0.5, 1.0, 1.5, 2.0)
LOSSES = (0.0, 0.2, 0.4, 0.6, 0.8)
SCENARIOS = {"milliampere": "crossing-milliampere", "drillship": "crossing-drillship"}
BARRIERS = ("plain", "delay-aware")
SAFE_RATIO = 0.98
FALLBACKS = ("relaxed", "inaccurate", "failed", "invalid_input")


@dataclass(frozen=True)
class Point:
    vessel: str
    scenario: str
    delay_s: float
    loss: float
    barrier: str
    seed: int
    jitter_s: float = 0.0
    rows: str | None = None  # barrier rows; None: the scenario's (the crossings: paper)


def points(vessels, delays, losses, seeds, barriers=BARRIERS, jitter_s: float = 0.0, rows=None) -> list[Point]:
    return [
        Point(v, SCENARIOS[v], d, loss, b, s, jitter_s, rows)
        for v in vessels
        for b in barriers
        for d in delays
        for loss in losses
        for s in seeds
    ]


def impairment_for(p: Point) -> ImpairmentConfig:
    settings = {"delay_s": p.delay_s, "loss": p.loss}
    if p.jitter_s:
        settings["jitter_s"] = p.jitter_s
    return ImpairmentConfig(seed=p.seed, rules=((Target("peer"), settings),))


def run_point(p: Point) -> dict:
    options = RunOptions(impairment=impairment_for(p), delay_aware=p.barrier == "delay-aware", barrier_rows=p.rows)
    result = simulate(load_scenario(p.scenario), options)
    s = summarize(result)
    arrivals = [v["arrival_time_s"] for v in s["per_vessel"] if v["controlled"]]
    peer = [c for name, c in (result.link_counters or {}).items() if name.startswith("peer:")]
    offered = sum(c["offered"] for c in peer)
    return {
        "vessel": p.vessel,
        "scenario": p.scenario,
        "barrier": p.barrier,
        "barrier_rows": result.barrier_rows,
        "delay_s": p.delay_s,
        "loss": p.loss,
        "jitter_s": p.jitter_s,
        "seed": p.seed,
        "min_distance_ratio": s["min_distance_ratio"],
        "safe": s["min_distance_ratio"] >= SAFE_RATIO,
        "arrived": s["arrived"],
        "deadlock": s["deadlock"],
        "max_arrival_time_s": max(arrivals) if arrivals and None not in arrivals else None,
        "mean_arrival_time_s": statistics.fmean(arrivals) if arrivals and None not in arrivals else None,
        "qp_fallbacks": sum(s["qp_status_counts"].get(k, 0) for k in FALLBACKS),
        "time_below_d_min_s": s["time_below_d_min_s"],
        "measured_loss": (sum(c["lost"] for c in peer) / offered) if offered else 0.0,
    }


def _grid(rows: list[dict], vessel: str, barrier: str) -> dict[tuple[float, float], list[dict]]:
    grid: dict[tuple[float, float], list[dict]] = {}
    for r in rows:
        if r["vessel"] == vessel and r["barrier"] == barrier:
            grid.setdefault((r["delay_s"], r["loss"]), []).append(r)
    return grid


def envelope(rows: list[dict], vessel: str, barrier: str) -> dict:
    """The largest tested delay up to which every tested loss stayed safe (all seeds), and the worst point."""
    grid = _grid(rows, vessel, barrier)
    if not grid:
        return {"points": 0}
    delays = sorted({d for d, _ in grid})
    safe_up_to = None
    first_unsafe = None
    for d in delays:
        cells = [r for (dd, _), rs in grid.items() if dd == d for r in rs]
        if all(r["safe"] for r in cells):
            safe_up_to = d
        else:
            worst = min(cells, key=lambda r: r["min_distance_ratio"])
            first_unsafe = (d, worst["loss"], worst["min_distance_ratio"])
            break
    every = [r for rs in grid.values() for r in rs]
    worst = min(every, key=lambda r: r["min_distance_ratio"])
    return {
        "safe_up_to_delay_s": safe_up_to,
        "all_safe": all(r["safe"] for r in every),
        "first_unsafe": first_unsafe,
        "worst": (worst["delay_s"], worst["loss"], worst["min_distance_ratio"]),
        "not_arrived": sum(not r["arrived"] for r in every),
        "first_not_arrived_delay_s": min((r["delay_s"] for r in every if not r["arrived"]), default=None),
        "points": len(every),
        "max_delay_s": max(delays),
        "max_loss": max(loss for _, loss in grid),
    }


def envelope_sentence(rows: list[dict], vessel: str) -> str:
    """One sentence per hull: where each barrier kept >= 0.98 d_min."""
    parts = []
    for barrier in BARRIERS:
        e = envelope(rows, vessel, barrier)
        if not e["points"]:
            continue
        wd, wl, wr = e["worst"]
        if e["all_safe"]:
            text = (
                f"the {barrier} barrier kept >= {SAFE_RATIO} d_min at every tested point (delay <= "
                f"{e['max_delay_s']:g} s, loss <= {e['max_loss']:.0%}; worst {wr:.3f} d_min at {wd:g} s, {wl:.0%})"
            )
        else:
            d, loss, r = e["first_unsafe"]
            upto = "at no tested delay" if e["safe_up_to_delay_s"] is None else f"up to {e['safe_up_to_delay_s']:g} s"
            text = (
                f"the {barrier} barrier kept >= {SAFE_RATIO} d_min {upto} at every loss rate and fell to "
                f"{r:.3f} d_min at {d:g} s, {loss:.0%} (worst {wr:.3f} at {wd:g} s, {wl:.0%})"
            )
        if e["not_arrived"]:
            text += (
                f", but at {e['not_arrived']} of {e['points']} points not every vessel arrived "
                f"(from {e['first_not_arrived_delay_s']:g} s)"
            )
        parts.append(text)
    return f"{vessel} ({SCENARIOS[vessel]}): " + "; ".join(parts) + "."


def format_table(rows: list[dict]) -> list[str]:
    """Per hull and barrier: smallest distance / d_min over delay (rows) and loss (columns).

    Worst over seeds; '!' below 0.98 d_min, '*' some vessel did not arrive."""
    lines = []
    for vessel in sorted({r["vessel"] for r in rows}):
        for barrier in BARRIERS:
            grid = _grid(rows, vessel, barrier)
            if not grid:
                continue
            losses = sorted({loss for _, loss in grid})
            delays = sorted({d for d, _ in grid})
            lines.append(f"{vessel}, {barrier} barrier: smallest distance / d_min (loss across, delay down)")
            lines.append("  delay  " + "".join(f"{loss:>9.0%}" for loss in losses) + "   QP fallbacks   last arrival")
            for d in delays:
                cells = []
                fallbacks = 0
                arrival = None
                for loss in losses:
                    rs = grid.get((d, loss), [])
                    if not rs:
                        cells.append(f"{'-':>9}")
                        continue
                    r = min(rs, key=lambda x: x["min_distance_ratio"])
                    mark = ("!" if not all(x["safe"] for x in rs) else " ") + (
                        "*" if not all(x["arrived"] for x in rs) else " "
                    )
                    cells.append(f"{r['min_distance_ratio']:7.3f}{mark}")
                    fallbacks += sum(x["qp_fallbacks"] for x in rs)
                    times = [x["max_arrival_time_s"] for x in rs if x["max_arrival_time_s"] is not None]
                    arrival = max([*([] if arrival is None else [arrival]), *times], default=None)
                last = "-" if arrival is None else f"{arrival:.1f} s"
                lines.append(f"  {d:4.1f} s " + "".join(cells) + f"   {fallbacks:12d}   {last:>12s}")
            lines.append("")
    lines.append(
        "! below 0.98 d_min   * some vessel did not arrive in the run's time   QP fallbacks: ticks relaxed, "
        "inaccurate or failed, summed over the row's loss rates   last arrival: latest over the row's runs "
        "in which every vessel arrived"
    )
    return lines


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vessels = sorted({r["vessel"] for r in rows})
    fig, axes = plt.subplots(3, len(vessels), figsize=(5.5 * len(vessels), 10), squeeze=False, sharex=True)
    cmap = plt.get_cmap("viridis")
    for col, vessel in enumerate(vessels):
        losses = sorted({r["loss"] for r in rows if r["vessel"] == vessel})
        for barrier, style in zip(BARRIERS, ("--", "-"), strict=True):
            grid = _grid(rows, vessel, barrier)
            for n, loss in enumerate(losses):
                delays = sorted(d for d, ll in grid if ll == loss)
                worst = [min(r["min_distance_ratio"] for r in grid[(d, loss)]) for d in delays]
                arrival = [max((r["max_arrival_time_s"] or float("nan")) for r in grid[(d, loss)]) for d in delays]
                fallbacks = [max(1, sum(r["qp_fallbacks"] for r in grid[(d, loss)])) for d in delays]
                color = cmap(n / max(1, len(losses) - 1))
                label = f"{barrier}, loss {loss:.0%}"
                for ax, values in zip(axes[:, col], (worst, arrival, fallbacks), strict=True):
                    ax.plot(delays, values, style, color=color, marker="o", ms=3, label=label)
        axes[0, col].axhline(SAFE_RATIO, color="r", lw=0.8, ls=":")
        axes[0, col].set_title(f"{vessel} ({SCENARIOS[vessel]})")
        axes[0, col].set_ylabel("smallest distance / d_min")
        axes[1, col].set_ylabel("last arrival [s] (gap: not all arrived)")
        axes[2, col].set_ylabel("QP fallback ticks (relaxed, inaccurate, failed)")
        axes[2, col].set_yscale("log")
        axes[2, col].set_xlabel("delay on every peer link [s]")
    axes[0, -1].legend(fontsize=7, ncol=2, loc="best")
    fig.suptitle("fleet sweep: dashed = plain (newest message as is), solid = delay-aware barrier")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def read_csv(path: Path) -> list[dict]:
    """The rows of a sweep.csv, typed as :func:`run_point` returns them (to re-plot or re-tabulate)."""
    text = {"vessel", "scenario", "barrier", "barrier_rows"}
    flags = {"safe", "arrived", "deadlock"}
    rows = []
    with Path(path).open(newline="") as f:
        for raw in csv.DictReader(f):
            row = {}
            for key, value in raw.items():
                if key in text:
                    row[key] = value
                elif key in flags:
                    row[key] = value == "True"
                elif value == "":
                    row[key] = None
                elif key in ("seed", "qp_fallbacks"):
                    row[key] = int(value)
                else:
                    row[key] = float(value)
            rows.append(row)
    return rows


def sweep(
    vessels: tuple[str, ...],
    out_dir: Path,
    *,
    delays=DELAYS,
    losses=LOSSES,
    seeds=(1,),
    barriers=BARRIERS,
    jitter_s: float = 0.0,
    rows: str | None = None,
    jobs: Engine | int | None = None,
    log=print,
) -> list[dict]:
    out_dir.mkdir(parents=True, exist_ok=True)
    todo = points(vessels, delays, losses, seeds, barriers, jitter_s, rows)

    def describe(r: dict) -> str:
        flag = "ok" if r["safe"] and r["arrived"] else ("UNSAFE" if not r["safe"] else "NOT ARRIVED")
        return (
            f"{r['vessel']:11s} {r['barrier']:11s} delay {r['delay_s']:4.1f} s loss {r['loss']:4.0%} "
            f"seed {r['seed']}  {flag:11s} min {r['min_distance_ratio']:.3f} d_min"
        )

    results = run_logged(run_point, todo, jobs, describe, log, "fleet sweep", store_dir=out_dir / "runs")
    results.sort(key=lambda r: (r["vessel"], r["barrier"], r["delay_s"], r["loss"], r["seed"]))
    write_csv(out_dir / "sweep.csv", results)
    plot(results, out_dir / "sweep.png")
    return results
