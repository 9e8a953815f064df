"""The paper's crossing scenarios at full length, judged as the issue's acceptance states.

Each run simulates 400 s of four vessels (about 4 s of CPU); runs are cached per session.
"""

from __future__ import annotations

import json

import matplotlib
import numpy as np
import pytest

from fleet.options import RunOptions
from fleet.results.metrics import verdict
from fleet.results.output import load_timeseries, write_run
from fleet.scenario import load_scenario
from vehicle_agent.core.allocation import Algorithm

matplotlib.use("Agg")

pytestmark = pytest.mark.slow  # every test here judges full-length runs

SCENARIOS = ("crossing-milliampere", "crossing-drillship")


@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("algorithm", [Algorithm.BASIC, Algorithm.MODIFIED])
@pytest.mark.parametrize("uncontrolled", [(), (1,)])
def test_reproduction_runs_are_safe_and_arrive(run_case, scenario, algorithm, uncontrolled):
    _, s = run_case(scenario, RunOptions(algorithm=algorithm, uncontrolled=uncontrolled))
    side = load_scenario(scenario).square_side_m
    assert s["min_distance_m"] >= 0.98 * s["d_min_m"]
    for vessel in s["per_vessel"]:
        if vessel["controlled"]:
            assert vessel["final_position_error_m"] <= 0.01 * side
    assert s["deadlock"] is False and s["success"] is True
    assert s["qp_status_counts"]["failed"] == 0 and s["qp_status_counts"]["invalid_input"] == 0
    assert s["uncontrolled"] == list(uncontrolled)
    assert 0.0 < s["cbf_active_fraction"] < 1.0  # the barrier did work, and not all the time


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_plain_method_deadlocks_and_says_so(run_case, scenario):
    """Without deadlock resolution the symmetric crossing stalls, as the independent check predicted."""
    _, s = run_case(scenario, RunOptions(algorithm=Algorithm.MODIFIED, deadlock_resolution=False))
    side = load_scenario(scenario).square_side_m
    stopped_short = [v for v in s["per_vessel"] if v["final_position_error_m"] > 0.01 * side]
    assert len(stopped_short) == 4  # all four stop in a square around the centre
    assert s["deadlock"] is True and s["success"] is False
    assert sorted(s["deadlock_vessels"]) == [1, 2, 3, 4]
    assert s["min_distance_m"] >= 0.98 * s["d_min_m"]  # stuck, but safe
    assert verdict(s) == "DEADLOCK"


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_without_barrier_the_crossing_is_a_real_conflict(run_case, scenario):
    _, s = run_case(scenario, RunOptions(cbf=False, deadlock_resolution=False))
    assert s["min_distance_m"] < s["d_min_m"]
    assert s["cbf_active_fraction"] == 0.0 and s["violations"]
    assert s["success"] is False and verdict(s).startswith("UNSAFE")


def _utilisation(run_case, scenario, algorithm, current: bool):
    from fleet.studies.paper import CURRENT_FRACTION

    force = CURRENT_FRACTION * load_scenario(scenario).spec().model.limits.f_max_n if current else 0.0
    _, s = run_case(scenario, RunOptions(algorithm=algorithm, external_force_ned_n=(force, 0.0) if current else None))
    return s["utilization_percent"]


def test_table_i_in_kind_as_the_paper_ran_it(run_case):
    """No disturbance: the drillship's basic allocation keeps thrusters working against each
    other (mean >= 5x the modified one's). milliAmpere at rest needs no force at all, and
    both algorithms settle below 0.1 % of full thrust (the paper: 1.8 % and 0.84 %)."""
    ds_basic = _utilisation(run_case, "crossing-drillship", Algorithm.BASIC, False)
    ds_modified = _utilisation(run_case, "crossing-drillship", Algorithm.MODIFIED, False)
    assert ds_basic["mean"] >= 5.0 * ds_modified["mean"] and ds_modified["max"] < ds_basic["max"]
    for algorithm in Algorithm:
        assert _utilisation(run_case, "crossing-milliampere", algorithm, False)["max"] < 0.1


def test_table_i_in_kind_under_a_steady_load(run_case):
    """With a steady load the steady state has a demand: modified uses less thrust than basic
    for both vessels, and the drillship's basic mean is >= 5x the modified one's."""
    for scenario in SCENARIOS:
        basic = _utilisation(run_case, scenario, Algorithm.BASIC, True)
        modified = _utilisation(run_case, scenario, Algorithm.MODIFIED, True)
        assert modified["mean"] < basic["mean"] and modified["max"] < basic["max"]
    ds_basic = _utilisation(run_case, "crossing-drillship", Algorithm.BASIC, True)["mean"]
    ds_modified = _utilisation(run_case, "crossing-drillship", Algorithm.MODIFIED, True)["mean"]
    assert ds_basic >= 5.0 * ds_modified


def test_outputs_round_trip(run_case, tmp_path):
    result, s = run_case("crossing-drillship", RunOptions(algorithm=Algorithm.MODIFIED))
    write_run(result, s, tmp_path)
    ts = load_timeseries(tmp_path / "timeseries.csv")
    N = len(result.ids)
    assert len(ts["t_s"]) == len(result.t) * N  # 4001 instants x 4 vessels
    for i, vid in enumerate(result.ids):
        rows = ts["vessel_id"] == vid
        np.testing.assert_array_equal(ts["north_m"][rows], result.x[:, i, 0])
        np.testing.assert_array_equal(ts["f1_n"][rows], result.u[:, i, 0])
    assert set(ts["qp_status"]) <= {"solved", "relaxed", "inaccurate", "failed", "invalid_input"}
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["min_distance_m"] == s["min_distance_m"]
    assert (tmp_path / "run.png").stat().st_size > 10_000
    util_rows = (tmp_path / "utilization.csv").read_text().strip().splitlines()
    assert len(util_rows) == 1 + 4 * 6  # header + 4 vessels x 6 thrusters


REQUIRED_KEYS = {
    "scenario",
    "algorithm",
    "vessels",
    "d_min_m",
    "min_distance_m",
    "max_final_position_error_m",
    "duration_s",
    "utilization_percent",
    "qp_status_counts",
    "deadlock",
    "min_barrier_value",
    "cbf_active_fraction",
}


def test_cli_json_exit_code_and_figure_of_a_deadlocked_run(tmp_path, run_case, capsys):
    """``fleet sim --json`` of a deadlocked run, called as the console entry point calls it (in this
    process: what a subprocess would add, the interpreter's start, the process tests cover). The
    milliAmpere's: the drillship's deadlock runs its QP to the iteration cap on most ticks, three
    times the CPU for the same check (test_plain_method_deadlocks_and_says_so judges both hulls)."""
    from fleet.cli import main

    code = main(["sim", "crossing-milliampere", "--deadlock-resolution", "off", "--json", "--out", str(tmp_path)])
    out, err = capsys.readouterr()
    assert code == 1, err  # finished, but failed its criteria
    summary = json.loads(out)  # stdout is exactly one JSON object
    assert REQUIRED_KEYS <= set(summary)
    assert set(summary["utilization_percent"]) == {"max", "min", "mean"}
    assert summary["deadlock"] is True and summary["success"] is False
    assert "sim crossing-milliampere" in err  # progress went to stderr
    # the figure title carries the verdict: build it the same way and read the title back
    from fleet.results.plots import draw_run

    # the same run in-process (shared with the test above: the session caches it)
    result, _ = run_case("crossing-milliampere", RunOptions(algorithm=Algorithm.MODIFIED, deadlock_resolution=False))
    fig, (a, b) = matplotlib.pyplot.subplots(1, 2)
    draw_run(a, b, result, summary)
    assert "DEADLOCK" in a.get_title() and "SUCCESS" not in a.get_title()
    matplotlib.pyplot.close(fig)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_wire_quantisation_changes_nothing_that_matters(run_case, scenario):
    """float32 states and commands (as over MAVLink): still safe and arrived, the smallest distance
    within 1e-4 d_min of the exact run's and every arrival within a tick of it (measured: 1.2e-7
    d_min and 0.1 s on both hulls). The trajectories do move: the encounter amplifies the 1e-7
    rounding to 10.4 cm (milliAmpere, 7.8 cm before the compiled kernels) and 2.1 mm (drillship),
    as it amplifies any rounding (docs/results.md, "Why the same trajectories means the same
    bits"), so their bound is the loose one of 1 % of the square's side. A distributed lockstep
    run must therefore be compared with a wire-quantised simulation, not an exact one."""
    exact, s_exact = run_case(scenario, RunOptions())
    wired, s_wired = run_case(scenario, RunOptions(wire=True))
    assert s_wired["success"] and s_wired["min_distance_m"] >= 0.98 * s_wired["d_min_m"]
    assert abs(s_wired["min_distance_ratio"] - s_exact["min_distance_ratio"]) < 1e-4
    for a, b in zip(s_exact["per_vessel"], s_wired["per_vessel"], strict=True):
        assert abs(a["arrival_time_s"] - b["arrival_time_s"]) <= 0.1 + 1e-9
    gap = np.max(np.linalg.norm(wired.x[:, :, :2] - exact.x[:, :, :2], axis=-1))
    side = load_scenario(scenario).square_side_m
    assert 0.0 < gap < 1e-2 * side
