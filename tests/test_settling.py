"""A run that ends once it has settled (RunOptions.until_settled): when it may, and that what
fleet evaluate judges is the same as at full length."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from fleet.options import RunOptions
from fleet.scenario import Fault, load_scenario
from fleet.sim import simulate
from fleet.sim.simulator import Settling
from fleet.studies import encounters
from fleet.studies.evaluate import Case, run_case

D_MIN, K_V = 10.0, 2.0


def _scenario(duration_s=100.0, faults=()):
    sc = load_scenario("crossing-milliampere")
    return replace(sc, duration_s=duration_s, faults=tuple(faults))


def _parked(goals: np.ndarray, samples: int, passed_at_m: float | None = 20.0) -> np.ndarray:
    """(samples, N, 6): every vessel at rest at its goal; for the first 50 samples vessel 2 sits
    ``passed_at_m`` east of vessel 1 instead (the encounter, closer than the goals ever are)."""
    x = np.zeros((samples, len(goals), 6))
    x[:, :, :2] = goals[:, :2]
    if passed_at_m is not None:
        x[:50, 1, :2] = goals[0, :2] + [0.0, passed_at_m]
    return x


def _feed(settling: Settling, history: np.ndarray, period=0.1) -> int | None:
    """The first sample at which ``settling`` says the run has settled, or None."""
    for k in range(len(history)):
        if settling.settled(k * period, history[k], history[: k + 1]):
            return k
    return None


GOALS = np.array([[0.0, 0.0, 0.0], [0.0, 100.0, 0.0], [100.0, 0.0, 0.0]])


def test_settles_after_the_steady_state_window_at_rest():
    sc = _scenario()
    need = round(sc.evaluation.steady_state_window_s / sc.control_period_s)
    assert _feed(Settling(sc, GOALS, D_MIN, K_V), _parked(GOALS, need + 70)) == 50 + need - 1


def test_moving_or_away_from_the_goal_restarts_the_window():
    sc = _scenario()
    need = round(sc.evaluation.steady_state_window_s / sc.control_period_s)
    x = _parked(GOALS, 3 * need)
    x[need - 5, 1, 3] = sc.evaluation.rest_speed_m_s * 1.5  # vessel 2 moves once
    x[need + 5, 2, 0] += sc.evaluation.arrival_tolerance_m * 1.01  # vessel 3 leaves its circle once
    assert _feed(Settling(sc, GOALS, D_MIN, K_V), x) == need + 5 + need


def test_never_before_the_last_fault_ends():
    sc = _scenario(faults=[Fault("silence", vessel=2, from_s=5.0, to_s=40.0, behaviour="follow")])
    k = _feed(Settling(sc, GOALS, D_MIN, K_V), _parked(GOALS, 500))
    assert k == 400  # t = 40 s
    forever = _scenario(faults=[Fault("silence", vessel=2, from_s=5.0, behaviour="follow")])
    assert _feed(Settling(forever, GOALS, D_MIN, K_V), _parked(GOALS, 500)) is None


def test_never_when_the_goals_are_closer_than_what_is_judged():
    sc = _scenario()
    tol = sc.evaluation.arrival_tolerance_m
    # goals closer than d_min plus two tolerances: station keeping could add time below d_min
    near = np.array([[0.0, 0.0, 0.0], [0.0, D_MIN + 1.5 * tol, 0.0]])
    assert _feed(Settling(sc, near, D_MIN, K_V), _parked(near, 400)) is None
    # goals 30 m apart and nobody came closer: the run's smallest distance is at the goals, and
    # station keeping could still move it (by millimetres)
    goals = np.array([[0.0, 0.0, 0.0], [0.0, 30.0, 0.0]])
    assert _feed(Settling(sc, goals, D_MIN, K_V), _parked(goals, 400, passed_at_m=None)) is None
    # the pair passed at 29 m: within two tolerances of the goals' 30 m, as uncertain
    assert _feed(Settling(sc, goals, D_MIN, K_V), _parked(goals, 400, passed_at_m=29.0)) is None
    # the pair passed at 20 m: whatever follows at the goals is farther, the run has settled
    assert _feed(Settling(sc, goals, D_MIN, K_V), _parked(goals, 400, passed_at_m=20.0)) is not None


def test_never_when_the_barrier_value_so_far_is_above_what_rest_allows():
    sc = _scenario()
    goals = np.array([[0.0, 0.0, 0.0], [0.0, 40.0, 0.0]])
    history = _parked(goals, 400)
    # passed at 20 m while opening at 20 m/s (sway, east, at yaw 0): h = 10 + 40 = 50 m stayed
    # above the 40 - 2 - 10 = 28 m that the pair at rest at its goals can be held to
    history[:50, 1, 4] = 20.0
    assert _feed(Settling(sc, goals, D_MIN, K_V), history) is None


@pytest.mark.slow
def test_a_settled_run_is_shorter_and_judged_the_same(tmp_path, capsys):
    # a five-vessel random encounter, both ways: every column of fleet evaluate's row is equal
    name, text = encounters.random_encounter("milliampere", 5, 1001)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    case = Case("milliampere", "random", str(path), name, "braking", True)
    settled = run_case(case)
    full = run_case(replace(case, full_length=True))
    assert settled["simulated_s"] < 0.7 * full["simulated_s"]
    assert full["simulated_s"] == pytest.approx(load_scenario(str(path)).duration_s)
    assert {k: v for k, v in settled.items() if k != "simulated_s"} == {
        k: v for k, v in full.items() if k != "simulated_s"
    }
    # fleet sim --until-settled repeats the study's run: the same end, the same smallest distance
    from fleet import cli

    assert cli.main(["sim", str(path), "--until-settled", "--json", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["simulated_s"] == settled["simulated_s"] == summary["settled_at_s"]
    assert summary["min_distance_ratio"] == settled["min_distance_ratio"]


def test_a_run_that_never_arrives_runs_to_its_end():
    sc = replace(load_scenario("crossing-drillship"), duration_s=40.0)
    r = simulate(sc, RunOptions(until_settled=True))
    assert r.settled_at_s is None and r.t[-1] == pytest.approx(40.0) and len(r.t) == 401
