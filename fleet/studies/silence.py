"""``fleet silence``: the four-vessel crossings with one vessel falling silent.

Each run is a hull's crossing, run for 600 s instead of 400 s, with braking rows and the
deadlock resolution the library runs them with, and one ``silence`` fault
(fleet.scenario.Fault): vessel 2 is heard by nobody from an onset, for a duration or for
good, while it follows its reference (still hearing the others), keeps a constant velocity
with no control, or brakes to a stop and keeps station (hearing nobody either). The other
vessels run the silent-peer rule (vehicle_agent/core/silence.py).

Judged per run: the smallest distance over d_min; whether every vessel that can still reach
its goal did (vessel 2 cannot while it is stopped or drifting for good); how long each vessel
held; and every hold that ran out (``hold_max_s``) while vessel 2 was still silent, from which
on the rule no longer guarantees the pair against a silent vessel that keeps moving.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from fleet.results.metrics import summarize
from fleet.scenario import Fault, load_scenario
from fleet.sim import simulate
from fleet.studies.encounters import deadlock_resolution
from fleet.studies.parallel import Engine, run_logged, write_csv
from vehicle_agent.core.barrier import RowVariant

SCENARIOS = {"milliampere": "crossing-milliampere", "drillship": "crossing-drillship"}
LIBRARY = {"milliampere": "milliampere", "drillship": "drillship"}
BEHAVIOURS = ("follow", "constant_velocity", "brake")
ONSETS = (30.0, 60.0, 120.0)
DURATIONS = (10.0, 30.0, math.inf)
SILENT = 2
SAFE_RATIO = 0.98
# the crossings' 400 s leave no time for a hold: a vessel held 60 s restarts from rest, and its
# reference filter (a 35 s time constant) needs about 200 s more to bring it to its goal
DURATION_S = 600.0


@dataclass(frozen=True)
class Case:
    vessel: str
    behaviour: str
    onset_s: float
    duration_s: float  # inf: for good

    @property
    def name(self) -> str:
        lasting = "for-good" if math.isinf(self.duration_s) else f"{self.duration_s:g}s"
        return f"{self.vessel}-{self.behaviour}-from-{self.onset_s:g}s-{lasting}"


def cases(vessels, behaviours=BEHAVIOURS, onsets=ONSETS, durations=DURATIONS) -> list[Case]:
    return [Case(v, b, t, d) for v in vessels for b in behaviours for t in onsets for d in durations]


def scenario_for(case: Case):
    sc = load_scenario(SCENARIOS[case.vessel])
    end = None if math.isinf(case.duration_s) else case.onset_s + case.duration_s
    return replace(
        sc,
        name=case.name,
        duration_s=DURATION_S,
        barrier_rows=RowVariant.BRAKING,
        deadlock_resolution=deadlock_resolution(LIBRARY[case.vessel]),
        faults=(Fault("silence", SILENT, case.onset_s, end, case.behaviour),),
    )


def run_case(case: Case) -> dict:
    sc = scenario_for(case)
    result = simulate(sc)
    s = summarize(result)
    period = sc.control_period_s
    ids = list(sc.ids)
    silent = ids.index(SILENT)
    fault = sc.faults[0]
    end_s = sc.duration_s if fault.to_s is None else fault.to_s
    # vessel 2 cannot reach its goal while it is stopped or drifting for good
    stranded = fault.to_s is None and case.behaviour != "follow"
    error = np.hypot(*(result.x[-1, :, :2] - result.goals[:, :2]).T)
    can = [i for i in range(len(ids)) if not (stranded and i == silent)]
    arrived = bool(all(error[i] <= sc.evaluation.arrival_tolerance_m for i in can))
    held = result.holding.sum(axis=0) * period
    policy = sc.silence
    lapses = []
    for i in range(len(ids)):
        for start, stop in _runs(result.holding[:, i]):
            t_stop = stop * period
            if (stop - start) * period >= policy.hold_max_s - 1e-9 and t_stop < end_s:
                lapses.append(f"{ids[i]}@{t_stop:.0f}s")
    relaxed = int((result.status == 1).sum())  # AllocationStatus.RELAXED
    return {
        "vessel": case.vessel,
        "behaviour": case.behaviour,
        "onset_s": case.onset_s,
        "duration_s": "for good" if math.isinf(case.duration_s) else case.duration_s,
        "min_distance_ratio": round(s["min_distance_m"] / s["d_min_m"], 4),
        "safe": s["min_distance_m"] >= SAFE_RATIO * s["d_min_m"],
        "arrived": arrived,
        "not_arrived": " ".join(str(ids[i]) for i in can if error[i] > sc.evaluation.arrival_tolerance_m),
        "held_s": " ".join(f"{ids[i]}:{held[i]:.0f}" for i in range(len(ids)) if held[i] > 0),
        "lapsed": " ".join(lapses),
        "relaxed_ticks": relaxed,
    }


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index ranges where ``mask`` is true."""
    edges = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


def describe(r: dict) -> str:
    return (
        f"{r['vessel']:11s} {r['behaviour']:17s} from {r['onset_s']:4.0f} s {r['duration_s']!s:>8s}  "
        f"min {r['min_distance_ratio']:.3f} d_min  {'arrived' if r['arrived'] else 'NOT ARRIVED ' + r['not_arrived']}"
        f"  held {r['held_s'] or '-'}{'  lapsed ' + r['lapsed'] if r['lapsed'] else ''}"
    )


def run_silence(
    vessels, out_dir: Path, jobs: Engine | int | None = None, log=print, behaviours=BEHAVIOURS
) -> list[dict]:
    out_dir.mkdir(parents=True, exist_ok=True)
    todo = cases(vessels, behaviours)
    rows = run_logged(run_case, todo, jobs, describe, log, "fleet silence", store_dir=out_dir / "runs")
    order = {c.name: i for i, c in enumerate(todo)}
    rows.sort(key=lambda r: order[Case(r["vessel"], r["behaviour"], r["onset_s"], _duration(r)).name])
    write_csv(out_dir / "silence.csv", rows)
    return rows


def _duration(r: dict) -> float:
    return math.inf if r["duration_s"] == "for good" else float(r["duration_s"])


def format_table(rows: list[dict]) -> list[str]:
    lines = [
        "| hull | silent vessel | from | lasting | min / d_min | arrived | held (vessel: s) | hold ran out |",
        "|---|---|---:|---:|---:|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['vessel']} | {r['behaviour'].replace('_', ' ')} | {r['onset_s']:g} s | {r['duration_s']}"
            f"{'' if r['duration_s'] == 'for good' else ' s'} | {r['min_distance_ratio']:.3f} | "
            f"{'yes' if r['arrived'] else 'no (' + r['not_arrived'] + ')'} | {r['held_s'] or '-'} | "
            f"{r['lapsed'] or '-'} |"
        )
    return lines
