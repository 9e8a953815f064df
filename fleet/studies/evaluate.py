"""``fleet evaluate``: the encounter library and seeded random encounters, per barrier-row variant
and deadlock-resolution setting, in parallel; a table per vessel, a CSV and a PNG.

A run *arrived without violation* when every controlled vessel reached its goal and no pair
came below ``safety_ratio`` d_min (0.98). Deadlocks are counted on their own and are never a
success. QP fallbacks are control ticks whose allocation was not ``solved`` (relaxed,
inaccurate, failed or invalid input).

``loads``: each run again under a steady external force of that fraction of one thruster's
f_max, in a direction drawn per scenario and load (seeded by the scenario's name).
``uncontrolled``: vessel 1 of every run avoids nobody (it follows its own reference, as in the
paper's Fig. 4). A pair of it and a controlled vessel that comes below the safety ratio is
checked by the escape search of fleet/results/escape.py; it is listed as unavoidable only when
no escape existed, and never counted as a success.
"""

from __future__ import annotations

import math
import statistics
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleet.options import RunOptions
from fleet.results.escape import unavoidable_pairs
from fleet.results.metrics import summarize
from fleet.scenario import load_scenario
from fleet.sim import simulate
from fleet.studies import encounters
from fleet.studies.parallel import Engine, run_logged, write_csv

ROWS = ("paper", "shared", "braking")
DEADLOCK = (True, False)
RANDOM_SIZES = (4, 5, 6, 7, 8)
UNCONTROLLED_ID = 1


@dataclass(frozen=True)
class Case:
    vessel: str  # milliampere | drillship
    kind: str  # library | random
    scenario: str  # path of the TOML file
    name: str
    rows: str
    deadlock_resolution: bool
    load: float = 0.0  # steady external force, fraction of one thruster's f_max
    uncontrolled: bool = False  # vessel UNCONTROLLED_ID avoids nobody
    full_length: bool = False  # False: the run ends once settled (fleet.sim.simulator.Settling)


def load_direction_rad(scenario: str, load: float) -> float:
    """The seeded direction of a run's steady load: the same for every variant of one scenario."""
    rng = np.random.default_rng([zlib.crc32(scenario.encode()), round(load * 1e6)])
    return float(rng.uniform(0.0, 2.0 * math.pi))


def cases(
    vessels: tuple[str, ...],
    random_k: int,
    seed: int,
    scenario_dir: Path,
    rows=ROWS,
    deadlock=DEADLOCK,
    loads=(0.0,),
    uncontrolled: bool = False,
    library: bool = True,
    full_length: bool = False,
) -> list[Case]:
    scenario_dir.mkdir(parents=True, exist_ok=True)
    out = []
    for vessel in vessels:
        files = []
        for name, text in encounters.library(vessel) if library else []:
            path = scenario_dir / f"{name}.toml"
            path.write_text(text)
            files.append(("library", name, path))
        for i in range(random_k):
            n = RANDOM_SIZES[i % len(RANDOM_SIZES)]
            name, text = encounters.random_encounter(vessel, n, seed + i)
            path = scenario_dir / f"{name}.toml"
            path.write_text(text)
            files.append(("random", name, path))
        for r in rows:
            for dl in deadlock:
                for load in loads:
                    out += [
                        Case(vessel, kind, str(path), name, r, dl, load, uncontrolled, full_length)
                        for kind, name, path in files
                    ]
    return out


def run_case(case: Case) -> dict:
    scenario = load_scenario(case.scenario)
    force = None
    if case.load:
        magnitude = case.load * scenario.spec().model.limits.f_max_n
        angle = load_direction_rad(case.name, case.load)
        force = (magnitude * math.cos(angle), magnitude * math.sin(angle))
    options = RunOptions(
        barrier_rows=case.rows,
        deadlock_resolution=case.deadlock_resolution,
        external_force_ned_n=force,
        uncontrolled=(UNCONTROLLED_ID,) if case.uncontrolled else (),
        until_settled=not case.full_length,
    )
    result = simulate(scenario, options)
    s = summarize(result)
    lost = unavoidable_pairs(result, s["safety_ratio"]) if case.uncontrolled else []
    # below the ratio and not shown unavoidable: the controller's failure
    short = [p for p in s["pairs"] if p["min_distance_m"] < s["safety_ratio"] * s["d_min_m"]]
    unavoidable = {(e["controlled"], e["uncontrolled"]) for e in lost if e["unavoidable"]}
    avoidable = [p for p in short if tuple(p["pair"]) not in unavoidable and tuple(p["pair"][::-1]) not in unavoidable]
    arrivals = [v["arrival_time_s"] for v in s["per_vessel"] if v["controlled"]]
    counts = s["qp_status_counts"]
    return {
        "vessel": case.vessel,
        "kind": case.kind,
        "scenario": case.name,
        "vessels": s["vessels"],
        "barrier_rows": case.rows,
        "deadlock_resolution": case.deadlock_resolution,
        "load_percent": 100.0 * case.load,
        "uncontrolled": case.uncontrolled,
        "min_distance_ratio": s["min_distance_ratio"],
        "min_barrier_value": s["min_barrier_value"],
        "time_below_d_min_s": s["time_below_d_min_s"],
        "violations": len(s["violations"]),
        "violation_causes": ";".join(sorted({v["cause"] for v in s["violations"]})),
        "safe": s["safe"],
        "arrived": s["arrived"],
        "deadlock": s["deadlock"],
        "success": s["success"],
        "mean_arrival_time_s": statistics.fmean(arrivals) if arrivals and None not in arrivals else None,
        "qp_fallbacks": sum(v for k, v in counts.items() if k not in ("solved", "waiting")),
        "relaxed_ticks": s["relaxed"]["ticks"],
        "relaxed_max_angle_deg": s["relaxed"]["max_angle_deg"],
        "started_inside_safe_set": s["started_inside_safe_set"],
        "simulated_s": s["simulated_s"],
        "avoidable_violations": len(avoidable),
        "unavoidable_pairs": len(unavoidable),
        "unavoidable_detail": ";".join(
            f"{e['controlled']}-{e['uncontrolled']} min {e['min_distance_ratio']:.3f} "
            f"threat t={e['threat_time_s']:.1f} s "
            f"d={e['threat_distance_m']:.1f} m closing {e['threat_closing_speed_m_s']:.2f} m/s "
            f"best escape {e['best_escape_ratio']:.3f} d_min ({e['best_escape']})"
            for e in lost
            if e["unavoidable"]
        ),
    }


def outcome(r: dict) -> str:
    """One word for a run: ok, DEADLOCK, UNSAFE or NOT ARRIVED."""
    if r["success"]:
        return "ok"
    return "DEADLOCK" if r["deadlock"] else ("UNSAFE" if not r["safe"] else "NOT ARRIVED")


def table(rows: list[dict]) -> list[dict]:
    """One line per (vessel, barrier rows, deadlock resolution, load, uncontrolled)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        key = (r["vessel"], r["barrier_rows"], r["deadlock_resolution"], r["load_percent"], r["uncontrolled"])
        groups.setdefault(key, []).append(r)
    out = []
    for (vessel, rws, dl, load, unc), g in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], not kv[0][2])):
        arrivals = [r["mean_arrival_time_s"] for r in g if r["mean_arrival_time_s"] is not None]
        worst = min(g, key=lambda r: r["min_distance_ratio"])
        out.append(
            {
                "vessel": vessel,
                "barrier_rows": rws,
                "deadlock_resolution": "on" if dl else "off",
                "load_percent": load,
                "uncontrolled": unc,
                "runs": len(g),
                "arrived_without_violation_percent": 100.0 * sum(r["arrived"] and r["safe"] for r in g) / len(g),
                "arrived_percent": 100.0 * sum(r["arrived"] for r in g) / len(g),
                "worst_min_distance_ratio": worst["min_distance_ratio"],
                "worst_scenario": worst["scenario"],
                "below_0.98_d_min": sum(not r["safe"] for r in g),
                # runs with a pair below the ratio that the escape search did not show unavoidable
                "avoidable_below_0.98": sum(r["avoidable_violations"] > 0 for r in g),
                "unavoidable_runs": ";".join(r["scenario"] for r in g if r["unavoidable_pairs"]),
                "deadlocks": sum(r["deadlock"] for r in g),
                "mean_arrival_time_s": statistics.fmean(arrivals) if arrivals else None,
                "qp_fallbacks": sum(r["qp_fallbacks"] for r in g),
                "relaxed_ticks": sum(r["relaxed_ticks"] for r in g),
                "runs_with_relaxed_ticks": sum(r["relaxed_ticks"] > 0 for r in g),
                # a run that starts with some pair at h < 0 is a scenario error, not the barrier's
                "started_outside_safe_set": ";".join(r["scenario"] for r in g if not r["started_inside_safe_set"]),
            }
        )
    return out


def format_table(summary: list[dict]) -> list[str]:
    head = (
        f"{'vessel':12s} {'rows':7s} {'DR':3s} {'load':>4s} {'unc.':4s} {'runs':>4s} {'arrived':>7s} "
        f"{'arrived, no violation':>21s} {'worst min/d_min':>15s} {'< 0.98':>6s} {'avoidable':>9s} "
        f"{'deadlocks':>9s} {'mean arrival':>12s} {'QP fallbacks':>12s} {'relaxed':>8s} {'runs relaxed':>12s}"
        "  worst case"
    )
    lines = [head, "-" * len(head)]
    for s in summary:
        arrival = "-" if s["mean_arrival_time_s"] is None else f"{s['mean_arrival_time_s']:.0f} s"
        lines.append(
            f"{s['vessel']:12s} {s['barrier_rows']:7s} {s['deadlock_resolution']:3s} {s['load_percent']:3.0f}% "
            f"{'yes' if s['uncontrolled'] else 'no':4s} {s['runs']:4d} {s['arrived_percent']:6.1f}% "
            f"{s['arrived_without_violation_percent']:20.1f}% {s['worst_min_distance_ratio']:15.3f} "
            f"{s['below_0.98_d_min']:6d} {s['avoidable_below_0.98']:9d} {s['deadlocks']:9d} {arrival:>12s} "
            f"{s['qp_fallbacks']:12d} {s['relaxed_ticks']:8d} {s['runs_with_relaxed_ticks']:12d}  {s['worst_scenario']}"
        )
    for s in summary:
        for name in filter(None, s["unavoidable_runs"].split(";")):
            lines.append(f"UNAVOIDABLE (escape search, not a success): {s['vessel']} {name}")
    outside = [(s["vessel"], n) for s in summary for n in s["started_outside_safe_set"].split(";") if n]
    for vessel, name in sorted(set(outside)):
        lines.append(f"SCENARIO ERROR: {vessel} {name} starts with some pair at h < 0, outside the safe set")
    return lines


def plot(summary: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vessels = sorted({s["vessel"] for s in summary})
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    labels = sorted({(s["barrier_rows"], s["deadlock_resolution"]) for s in summary})
    width = 0.8 / max(len(labels), 1)
    by_key = {(s["vessel"], s["barrier_rows"], s["deadlock_resolution"]): s for s in summary}  # the last of each
    for j, (rws, dl) in enumerate(labels):
        lines = [by_key.get((v, rws, dl)) for v in vessels]
        xs = [i + j * width for i in range(len(vessels))]
        for ax, key in zip(axes, ("arrived_without_violation_percent", "worst_min_distance_ratio"), strict=True):
            ax.bar(xs, [line[key] if line else 0 for line in lines], width, label=f"{rws}, DR {dl}")
    for ax, title in zip(axes, ("arrived without violation [%]", "worst smallest distance / d_min"), strict=True):
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(vessels))], vessels)
        ax.set_title(title)
    axes[0].axhline(95, color="k", lw=0.8, ls="--")
    axes[1].axhline(0.98, color="r", lw=0.8, ls="--")
    axes[1].legend(fontsize=8, loc="lower right")
    fig.suptitle("fleet evaluate: encounter library + seeded random encounters")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def evaluate(
    vessels: tuple[str, ...],
    random_k: int,
    seed: int,
    out_dir: Path,
    *,
    rows=ROWS,
    deadlock=DEADLOCK,
    loads=(0.0,),
    uncontrolled: bool = False,
    library: bool = True,
    full_length: bool = False,
    jobs: Engine | int | None = None,
    log=print,
) -> list[dict]:
    out_dir.mkdir(parents=True, exist_ok=True)
    todo = cases(
        vessels, random_k, seed, out_dir / "scenarios", rows, deadlock, loads, uncontrolled, library, full_length
    )
    log(f"fleet evaluate: scenario files in {out_dir / 'scenarios'}")

    def describe(r: dict) -> str:
        return (
            f"{r['scenario']:34s} {r['barrier_rows']:7s} DR {'on ' if r['deadlock_resolution'] else 'off'} "
            f"load {r['load_percent']:2.0f}% {'unc. ' if r['uncontrolled'] else ''}"
            f"{outcome(r):11s} min {r['min_distance_ratio']:.3f} d_min relaxed {r['relaxed_ticks']}"
        )

    results = run_logged(run_case, todo, jobs, describe, log, "fleet evaluate", store_dir=out_dir / "runs")
    results.sort(
        key=lambda r: (
            r["vessel"],
            r["barrier_rows"],
            not r["deadlock_resolution"],
            r["load_percent"],
            r["kind"],
            r["scenario"],
        )
    )
    write_csv(out_dir / "evaluate.csv", results)
    summary = table(results)
    write_csv(out_dir / "evaluate_summary.csv", summary)
    plot(summary, out_dir / "evaluate.png")
    return summary
