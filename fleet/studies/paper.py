"""``fleet paper``: every case of the paper's Section VI, Table I beside the paper's, Figs. 2-4.

Reproduction runs (must all succeed): both crossings x {basic (22), modified (24)} x
{all controlled, vessel 1 uncontrolled}. Checks printed beside them: the plain method
without deadlock resolution (the symmetric crossing deadlocks) and the barrier switched
off (the crossing is a real conflict).

The same 8 runs with braking rows (vehicle_agent/core/braking.py), and with them under a 5 %
load, are reported beside them, with Table I for both row variants side by side. They run
with the deadlock resolution the library's braking scenarios use
(fleet.studies.encounters.deadlock_resolution: the PID held back while the bias acts, the bias
measured from the bearing to the goal, the back-off); the crossing files' own settings are the
paper reproduction's.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from fleet.options import RunOptions
from fleet.results.metrics import summarize, verdict
from fleet.results.output import write_run
from fleet.scenario import load_scenario
from fleet.sim import SimResult, simulate
from fleet.studies.encounters import deadlock_resolution
from fleet.studies.parallel import Engine, run_parallel
from vehicle_agent.core.allocation import Algorithm
from vehicle_agent.core.barrier import RowVariant
from vehicle_agent.vessel_spec import load_vessel

# Table I of the paper: steady-state thruster utilisation [%] (max, min, mean)
PAPER_TABLE_I = {
    ("milliampere", "basic"): (2.074, 1.550, 1.822),
    ("milliampere", "modified"): (0.838, 0.835, 0.837),
    ("csad", "basic"): (100.000, 1.282, 51.496),
    ("csad", "modified"): (6.161, 0.259, 3.816),
}
SCENARIOS = {"milliampere": "crossing-milliampere", "csad": "crossing-drillship"}
LIBRARY_NAME = {"milliampere": "milliampere", "csad": "drillship"}
UNCONTROLLED_ID = 1
# Steady state without disturbances asks for no force at all, so Table I is also computed
# under a steady load towards north of this fraction of one thruster's f_max.
CURRENT_FRACTION = 0.05


@dataclass(frozen=True)
class Case:
    name: str
    scenario: str
    options: RunOptions
    reproduction: bool  # part of the paper's results (must succeed) or a check
    braking: bool = False  # the braking-rows counterpart of a reproduction run


def paper_cases() -> list[Case]:
    cases = []
    for vessel, scenario in SCENARIOS.items():
        for algorithm in (Algorithm.BASIC, Algorithm.MODIFIED):
            cases.append(Case(f"{vessel}-{algorithm.value}", scenario, RunOptions(algorithm=algorithm), True))
            cases.append(
                Case(
                    f"{vessel}-{algorithm.value}-uncontrolled",
                    scenario,
                    RunOptions(algorithm=algorithm, uncontrolled=(UNCONTROLLED_ID,)),
                    True,
                )
            )
        for algorithm in (Algorithm.BASIC, Algorithm.MODIFIED):
            cases.append(
                Case(
                    f"{vessel}-{algorithm.value}-plain",
                    scenario,
                    RunOptions(algorithm=algorithm, deadlock_resolution=False),
                    False,
                )
            )
        cases.append(
            Case(
                f"{vessel}-modified-no-cbf",
                scenario,
                RunOptions(algorithm=Algorithm.MODIFIED, cbf=False, deadlock_resolution=False),
                False,
            )
        )
        force = CURRENT_FRACTION * load_vessel(vessel).model.limits.f_max_n
        for algorithm in (Algorithm.BASIC, Algorithm.MODIFIED):
            cases.append(
                Case(
                    f"{vessel}-{algorithm.value}-current",
                    scenario,
                    RunOptions(algorithm=algorithm, external_force_ned_n=(force, 0.0)),
                    False,
                )
            )
        for algorithm in (Algorithm.BASIC, Algorithm.MODIFIED):
            rows = RowVariant.BRAKING
            name = f"{vessel}-{algorithm.value}-braking"
            cases += [
                Case(name, scenario, RunOptions(algorithm=algorithm, barrier_rows=rows), False, True),
                Case(
                    f"{name}-uncontrolled",
                    scenario,
                    RunOptions(algorithm=algorithm, barrier_rows=rows, uncontrolled=(UNCONTROLLED_ID,)),
                    False,
                    True,
                ),
                Case(
                    f"{name}-current",
                    scenario,
                    RunOptions(algorithm=algorithm, barrier_rows=rows, external_force_ned_n=(force, 0.0)),
                    False,
                    True,
                ),
            ]
    return cases


def _scenario(case: Case):
    scenario = load_scenario(case.scenario)
    if case.braking:
        scenario = replace(scenario, deadlock_resolution=deadlock_resolution(LIBRARY_NAME[scenario.vessel]))
    return scenario


def _run_case(case: Case) -> tuple[Case, SimResult, dict[str, Any]]:
    result = simulate(_scenario(case), case.options)
    return case, result, summarize(result)


def run_paper(out_dir: Path, jobs: Engine | int | None = None, log=print) -> int:
    """Run every case, write figures and tables under ``out_dir``; 0 if every reproduction succeeded."""
    from fleet.results.plots import paper_figure

    out_dir.mkdir(parents=True, exist_ok=True)
    cases = paper_cases()
    engine = jobs if isinstance(jobs, Engine) else Engine(jobs=jobs or min(len(cases), os.cpu_count() or 1))
    done: dict[str, tuple[Case, SimResult, dict[str, Any]]] = {}
    log(f"running {engine.describe(len(cases))}")
    # every case is needed for the figures and Table I: the first run that raised stops the study
    runs = run_parallel(_run_case, cases, engine=engine, store_dir=out_dir / "runs")
    for n, (case, result, summary) in enumerate(runs, start=1):
        done[case.name] = (case, result, summary)
        write_run(result, summary, out_dir / case.name)
        log(
            f"[{n:2d}/{len(cases)}] {case.name:34s} {verdict(summary):22s} "
            f"min distance {summary['min_distance_ratio']:.3f} d_min, "
            f"max final error {summary['max_final_position_error_m']:.3f} m, deadlock {summary['deadlock']}"
        )

    def run(name: str, title: str):
        _, result, summary = done[name]
        return result, summary, title

    for number, suffix, label in ((2, "", "Algorithm (22) basic"), (3, "", "Algorithm (24) modified")):
        algorithm = "basic" if number == 2 else "modified"
        paper_figure(
            [
                run(f"milliampere-{algorithm}{suffix}", f"(a) {label} on four milliAmpere"),
                run(f"csad-{algorithm}{suffix}", f"(b) {label} on four drillships"),
            ],
            f"Fig. {number}: {label}",
            out_dir / f"figure{number}.png",
        )
    paper_figure(
        [
            run("milliampere-modified-uncontrolled", "(a) Algorithm (24), milliAmpere, vessel 1 uncontrolled"),
            run("csad-modified-uncontrolled", "(b) Algorithm (24), drillships, vessel 1 uncontrolled"),
        ],
        "Fig. 4: modified algorithm with one uncontrolled vessel (black)",
        out_dir / "figure4.png",
    )

    table = table_i(
        {key: done[f"{key[0]}-{key[1]}"][2] for key in PAPER_TABLE_I},
        "Table I: steady-state thruster utilisation [%], as the paper ran it (no disturbance)",
    )
    current = table_i(
        {key: done[f"{key[0]}-{key[1]}-current"][2] for key in PAPER_TABLE_I},
        f"Table I under a steady load towards north of {100 * CURRENT_FRACTION:g} % of f_max "
        "(not in the paper; gives the steady state a demand)",
    )
    both = table_i_rows(
        {key: done[f"{key[0]}-{key[1]}"][2] for key in PAPER_TABLE_I},
        {key: done[f"{key[0]}-{key[1]}-braking"][2] for key in PAPER_TABLE_I},
        "Table I for both row variants (no disturbance): paper rows (eq. 22b) beside braking rows",
    )
    (out_dir / "table1.md").write_text(table + "\n\n" + current + "\n\n" + both + "\n")
    log("")
    log(table)
    log("")
    log(current)
    log("")
    log(both)
    log("")
    log("braking rows on the paper's cases (not the reproduction; >= 0.98 d_min and arrival asked):")
    for name in sorted(n for n, (case, _, _) in done.items() if case.braking):
        s = done[name][2]
        log(
            f"  {name:38s} {verdict(s):22s} min distance {s['min_distance_ratio']:.3f} d_min, "
            f"relaxed ticks {s['relaxed']['ticks']}, max final error {s['max_final_position_error_m']:.2f} m"
        )
    summaries = {name: s for name, (_, _, s) in sorted(done.items())}
    (out_dir / "paper_summary.json").write_text(json.dumps(summaries, indent=2) + "\n")
    failed = [name for name, (case, _, s) in done.items() if case.reproduction and not s["success"]]
    log("")
    log(f"figures and tables written to {out_dir}/")
    if failed:
        log(f"FAILED reproduction runs: {', '.join(sorted(failed))}")
        return 1
    log("all 8 reproduction runs succeeded")
    return 0


def table_i(summaries: dict[tuple[str, str], dict[str, Any]], title: str) -> str:
    """Markdown table: our steady-state utilisation beside Table I of the paper."""
    lines = [
        title,
        "",
        "| vessel | algorithm | max (ours) | max (paper) | min (ours) | min (paper) | mean (ours) | mean (paper) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for (vessel, algorithm), paper in PAPER_TABLE_I.items():
        ours = summaries[(vessel, algorithm)]["utilization_percent"]
        lines.append(
            f"| {'MA' if vessel == 'milliampere' else 'DS'} | {algorithm} | {ours['max']:.3f} | {paper[0]:.3f} | "
            f"{ours['min']:.3f} | {paper[1]:.3f} | {ours['mean']:.3f} | {paper[2]:.3f} |"
        )
    lines.append("")
    for vessel in ("milliampere", "csad"):
        basic = summaries[(vessel, "basic")]["utilization_percent"]["mean"]
        modified = summaries[(vessel, "modified")]["utilization_percent"]["mean"]
        ratio = basic / modified if modified > 0 else float("inf")
        lines.append(f"{'MA' if vessel == 'milliampere' else 'DS'}: basic/modified mean utilisation = {ratio:.1f}x  ")
    return "\n".join(lines)


def table_i_rows(paper: dict, braking: dict, title: str) -> str:
    """Markdown: steady-state utilisation with paper rows and with braking rows, and the paper's."""
    lines = [
        title,
        "",
        "| vessel | algorithm | paper rows max / min / mean | braking rows max / min / mean | paper's Table I |",
        "|---|---|---:|---:|---:|",
    ]
    for (vessel, algorithm), printed in PAPER_TABLE_I.items():
        cells = []
        for summaries in (paper, braking):
            u = summaries[(vessel, algorithm)]["utilization_percent"]
            cells.append(f"{u['max']:.3f} / {u['min']:.3f} / {u['mean']:.3f}")
        lines.append(
            f"| {'MA' if vessel == 'milliampere' else 'DS'} | {algorithm} | {cells[0]} | {cells[1]} | "
            f"{printed[0]:.3f} / {printed[1]:.3f} / {printed[2]:.3f} |"
        )
    return "\n".join(lines)
