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
