"""Run judgement on synthetic time series: deadlock detection, arrival, utilisation."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fleet.results.metrics import arrival_times, detect_deadlock, summarize, thruster_utilization
from fleet.scenario import load_scenario
from fleet.sim import simulate


@pytest.fixture(scope="module")
def short_run():
    """A real 60 s drillship run, whose arrays the tests then overwrite."""
    return simulate(replace(load_scenario("crossing-drillship"), duration_s=60.0))


def _parked(result, where: np.ndarray, active_every: int | None):
    """All vessels at rest at `where` (N, 2) for the whole run; barrier active every k-th sample."""
    T, N = result.status.shape
    x = np.zeros((T, N, 6))
    x[:, :, :2] = where[None]
    active = np.zeros((T, N), dtype=bool)
    if active_every:
        active[::active_every] = True
    return replace(result, x=x, barrier_active=active)


def test_stopped_short_with_an_active_barrier_is_a_deadlock(short_run):
    # 0.3 s between active samples: always "active within the last second"
    r = _parked(short_run, np.zeros((4, 2)), active_every=3)
    d = detect_deadlock(r)
    assert d.detected and d.vessels == (1, 2, 3, 4) and d.since_s == 0.0
    assert "active barrier" in d.reason


def test_stopped_short_without_barrier_is_still_a_deadlock_at_the_end(short_run):
    d = detect_deadlock(_parked(short_run, np.zeros((4, 2)), active_every=None))
    assert d.detected and "end of the run" in d.reason


def test_barrier_active_only_now_and_then_is_not_enough_mid_run(short_run):
    # active once every 2 s: the 1 s memory lapses, so no 30 s stretch of "stuck" forms;
    # the vessels still end short of their goals, which the end-of-run rule reports
    d = detect_deadlock(_parked(short_run, np.zeros((4, 2)), active_every=20))
    assert d.detected and "end of the run" in d.reason


def test_parked_at_the_goals_is_no_deadlock(short_run):
    r = _parked(short_run, short_run.goals[:, :2], active_every=3)
    assert not detect_deadlock(r).detected
    assert arrival_times(r) == [0.0] * 4
    s = summarize(r)
    assert s["arrived"] and not s["deadlock"] and s["max_final_position_error_m"] == 0.0


def test_utilisation_uses_the_limit_on_each_side(short_run):
    u = np.zeros_like(short_run.u)
    u[:, :, 0] = 1.5  # f_max of the drillship: 100 %
    u[:, :, 1] = -0.4  # half of |f_min| = 0.8: 50 %
    util = thruster_utilization(replace(short_run, u=u))
    np.testing.assert_allclose(util[:, 0], 100.0)
    np.testing.assert_allclose(util[:, 1], 50.0)
    np.testing.assert_allclose(util[:, 2:], 0.0)


def test_conflict_angle_of_rows_from_neighbours_around_a_vessel():
    from fleet.results.metrics import conflict_angle_deg

    own = np.array([0.0, 0.0])
    assert conflict_angle_deg(own, np.array([[10.0, 0.0]])) is None  # one row: nothing to conflict with
    assert conflict_angle_deg(own, np.array([[10.0, 0.0], [-5.0, 0.0]])) == pytest.approx(180.0)  # squeezed
    assert conflict_angle_deg(own, np.array([[10.0, 0.0], [0.0, 3.0]])) == pytest.approx(90.0)
    # three rows: the widest pair counts (0 and 135 degrees apart, the third in between)
    three = np.array([[1.0, 0.0], [-1.0, 1.0], [0.0, 2.0]])
    assert conflict_angle_deg(own, three) == pytest.approx(135.0)


def test_relaxed_ticks_name_the_rows_that_were_short_and_their_angle(short_run):
    """A relaxed tick made by hand: vessel 1 short on its rows to 2 and 3, which stand on opposite sides."""
    from fleet.results.metrics import relaxed_ticks
    from fleet.sim import STATUS_CODES
    from vehicle_agent.core.allocation import AllocationStatus

    T, N = short_run.status.shape
    x = np.zeros((T, N, 6))
    x[:, 1, :2], x[:, 2, :2], x[:, 3, :2] = [20.0, 0.0], [-20.0, 0.0], [0.0, 50.0]
    status = np.full((T, N), STATUS_CODES[AllocationStatus.SOLVED], dtype=np.int8)
    status[10, 0] = STATUS_CODES[AllocationStatus.RELAXED]
    slack = np.full((T, N, N), np.nan)
    slack[10, 0, 1:] = [0.02, 0.01, 0.0]  # short on 2 and 3 (ids), met on 4
    run = replace(short_run, x=x, status=status, row_slack=slack, row_active=np.zeros((T, N, N), dtype=bool))
    [tick] = relaxed_ticks(run)
    assert tick["vessel"] == run.ids[0] and tick["t_s"] == pytest.approx(1.0)
    assert tick["rows"] == [run.ids[1], run.ids[2]] and tick["angle_deg"] == pytest.approx(180.0)
    assert tick["max_slack_m_s"] == pytest.approx(0.02)
    summary = summarize(run)
    assert summary["relaxed"] == {
        "ticks": 1,
        "one_row": 0,
        "several_rows": 1,
        "max_angle_deg": pytest.approx(180.0),
        "median_angle_deg": pytest.approx(180.0),
    }
    assert summary["per_vessel"][0]["qp_fallback_ticks"] == {"relaxed": 1, "inaccurate": 0, "failed": 0}


def test_a_scenario_that_starts_inside_the_barrier_says_so(short_run):
    from fleet.results.metrics import started_inside_safe_set

    assert started_inside_safe_set(short_run)
    x = short_run.x.copy()
    x[0, 1, :2] = x[0, 0, :2] + [0.1, 0.0]  # two vessels 10 cm apart at t = 0: h < 0
    assert not started_inside_safe_set(replace(short_run, x=x))
