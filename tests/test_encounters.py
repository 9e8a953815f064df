"""The encounter library, random encounters, the safety report and fleet evaluate's table."""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from fleet.options import RunOptions
from fleet.results.metrics import summarize
from fleet.scenario import load_scenario, shipped_scenarios
from fleet.sim import simulate
from fleet.studies import encounters
from fleet.studies.evaluate import format_table, table

SHIPPED = Path(__file__).resolve().parents[1] / "fleet" / "scenarios"


@pytest.mark.parametrize("vessel", list(encounters.VESSELS))
def test_shipped_library_is_what_the_generator_writes(vessel):
    names = shipped_scenarios()
    for name, text in encounters.library(vessel):
        assert name in names
        assert (SHIPPED / f"{name}.toml").read_text() == text, f"{name}: run fleet.studies.encounters.write_library"
        load_scenario(name)  # and it loads, strictly


@pytest.mark.parametrize("vessel", list(encounters.VESSELS))
@pytest.mark.parametrize("n", [4, 8])
def test_random_encounters_are_seeded_and_keep_their_separations(tmp_path, vessel, n):
    name, text = encounters.random_encounter(vessel, n, 7)
    assert encounters.random_encounter(vessel, n, 7) == (name, text)
    assert encounters.random_encounter(vessel, n, 8)[1] != text
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    sc = load_scenario(path)
    k = encounters.SCALE[vessel]
    sep = 2.0 * 15.0 * k
    starts = [(v.start.north_m, v.start.east_m) for v in sc.vessels]
    goals = [(v.goal.north_m, v.goal.east_m) for v in sc.vessels]
    assert len(starts) == n and sc.barrier_rows == "braking"
    for pts in (starts, goals):
        assert min(math.dist(a, b) for i, a in enumerate(pts) for b in pts[i + 1 :]) >= sep - 1e-6
    assert min(math.dist(s, g) for s, g in zip(starts, goals, strict=True)) >= 40.0 * k - 1e-6
    assert tomllib.loads(text)["name"] == name


@pytest.mark.slow
def test_ninety_degree_crossing_paper_row_violates_shared_row_holds():
    """The independent finding (0.87 d_min with the paper's row, plain method). With the basic
    algorithm (22) the paper's row comes to 0.83 d_min here, while the QP was solved: a limit of
    the row itself. The shared row keeps d_min. With the modified algorithm (24) the paper's row
    does not break d_min but deadlocks 50 m short; the shared row arrives."""
    sc = load_scenario("crossing-90-milliampere")
    report = {}
    for algorithm in ("basic", "modified"):
        for rows in ("paper", "shared"):
            opts = RunOptions(algorithm=algorithm, barrier_rows=rows, deadlock_resolution=False)
            report[algorithm, rows] = summarize(simulate(sc, opts))
    basic_paper = report["basic", "paper"]
    assert basic_paper["min_distance_ratio"] < 0.9 and not basic_paper["safe"]
    assert basic_paper["violations"] and basic_paper["violations"][0]["cause"] == "limit of the method (QP solved)"
    assert basic_paper["time_below_d_min_s"] > 0 and basic_paper["min_barrier_value"] < 0
    for algorithm in ("basic", "modified"):
        shared = report[algorithm, "shared"]
        assert shared["min_distance_ratio"] >= 0.98 and shared["violations"] == [] and shared["success"]
        assert shared["barrier_rows"] == "shared"
    assert report["modified", "paper"]["deadlock"]
    assert {"pair", "min_distance_m", "min_barrier_value", "time_below_d_min_s"} <= set(basic_paper["pairs"][0])


def test_evaluation_table_never_counts_a_deadlock_as_success():
    base = {"vessel": "milliampere", "barrier_rows": "shared", "deadlock_resolution": True, "qp_fallbacks": 0,
            "relaxed_ticks": 0, "started_inside_safe_set": True, "load_percent": 0.0, "uncontrolled": False,
            "avoidable_violations": 0, "unavoidable_pairs": 0}  # fmt: skip
    rows = [
        {**base, "scenario": "a", "min_distance_ratio": 1.2, "safe": True, "arrived": True, "deadlock": False,
         "mean_arrival_time_s": 200.0},
        {**base, "scenario": "b", "min_distance_ratio": 1.0, "safe": True, "arrived": False, "deadlock": True,
         "mean_arrival_time_s": None},
        {**base, "scenario": "c", "min_distance_ratio": 0.9, "safe": False, "arrived": True, "deadlock": False,
         "mean_arrival_time_s": 220.0, "qp_fallbacks": 3, "relaxed_ticks": 2, "avoidable_violations": 1},
        {**base, "scenario": "d", "min_distance_ratio": 1.1, "safe": True, "arrived": False, "deadlock": False,
         "mean_arrival_time_s": None, "started_inside_safe_set": False},
    ]  # fmt: skip
    (line,) = table(rows)
    assert line["runs"] == 4 and line["arrived_without_violation_percent"] == pytest.approx(100 / 4)
    assert line["deadlocks"] == 1 and line["below_0.98_d_min"] == 1 and line["worst_scenario"] == "c"
    assert line["mean_arrival_time_s"] == pytest.approx(210.0) and line["qp_fallbacks"] == 3
    assert line["relaxed_ticks"] == 2 and line["runs_with_relaxed_ticks"] == 1
    assert line["avoidable_below_0.98"] == 1 and line["arrived_percent"] == pytest.approx(50.0)
    assert line["started_outside_safe_set"] == "d"  # a scenario error, and the printed table says so
    assert (
        format_table([line])[-1] == "SCENARIO ERROR: milliampere d starts with some pair at h < 0, outside the safe set"
    )


@pytest.mark.process
def test_fleet_encounter_and_scenarios_commands():
    out = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "encounter", "--vessel", "drillship", "--vessels", "5", "--seed", "3"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert tomllib.loads(out)["vessel"] == "csad" and len(tomllib.loads(out)["vessels"]) == 5
    listed = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "scenarios"], capture_output=True, text=True, check=True
    ).stdout
    for name in ("head-on-milliampere", "crossing-90-drillship", "overtaking-milliampere", "circle-8-drillship"):
        assert name in listed


@pytest.mark.slow
def test_a_squeezed_random_encounter_reports_its_relaxed_ticks_and_their_conflicts(tmp_path):
    """random-milliampere-n6-s3 (the worst run of the evaluation with shared rows, 0.863 d_min): every
    relaxed tick is reported with the rows that conflicted; here they are neighbours on nearly
    opposite sides. With braking rows (the default now) the same encounter has no relaxed tick."""
    from dataclasses import replace

    from fleet.results.metrics import relaxed_ticks
    from fleet.studies.encounters import random_encounter
    from vehicle_agent.core.deadlock import DeadlockResolution

    name, text = random_encounter("milliampere", 6, 3)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    braking = summarize(simulate(load_scenario(path)))
    assert braking["barrier_rows"] == "braking" and braking["relaxed"]["ticks"] == 0 and braking["safe"]
    # shared rows with the deadlock resolution the library had before the braking rows
    before = replace(load_scenario(path), deadlock_resolution=DeadlockResolution(True, 0.05, 100.0))
    result = simulate(before, RunOptions(barrier_rows="shared"))
    summary = summarize(result)
    ticks = relaxed_ticks(result)
    assert len(ticks) == summary["qp_status_counts"]["relaxed"] == summary["relaxed"]["ticks"] > 100
    assert all(t["rows"] for t in ticks) and summary["started_inside_safe_set"]
    angles = [t["angle_deg"] for t in ticks if t["angle_deg"] is not None]
    assert all(0.0 <= a <= 180.0 for a in angles) and summary["relaxed"]["median_angle_deg"] > 120.0
    per_vessel = sum(v["qp_fallback_ticks"]["relaxed"] for v in summary["per_vessel"])
    assert per_vessel == len(ticks)
