"""The agent's and hull's logic without processes: the lockstep wait and the hull's fail-safe
(the peer table has tests/test_peers.py)."""

from __future__ import annotations

import numpy as np
import pytest

from plant.hull import Hull
from plant.sitl import hull_state
from vehicle_agent.node import ArrivalLog
from vehicle_agent.vessel_spec import load_vessel


def test_lockstep_waits_only_for_present_peers():
    arrivals = ArrivalLog((2, 3), 0.1)
    arrivals.add(2, 0.0)
    assert arrivals.missing_at(0.0) == [3]
    arrivals.absent.update(arrivals.missing_at(0.0))
    assert arrivals.missing_at(0.0) == []  # going on without 3 ...
    arrivals.add(3, 0.1)
    assert 3 not in arrivals.absent  # ... until it speaks again
    assert arrivals.missing_at(0.1) == [2]


def test_hull_fails_safe_and_clamps_commands():
    model = load_vessel("milliampere").model
    hull = Hull(model, np.zeros(6), 0.1, 0.05)
    hull.apply(np.array([900.0, -900.0, 0.3, -0.2]))
    np.testing.assert_allclose(hull.applied, [500.0, -350.0, 0.3, -0.2])  # within the vessel's limits
    assert hull.armed
    hull.apply(None)  # no command (timeout) or disarmed: zero thrust, azimuths where they were
    np.testing.assert_allclose(hull.applied, [0.0, 0.0, 0.3, -0.2])
    assert not hull.armed
    hull.apply(np.array([100.0, 100.0, 0.0, 0.0]), armed=False)
    assert hull.applied[0] == 0.0 and not hull.armed
    hull.advance()
    assert hull.step == 1 and hull.time_s == pytest.approx(0.1) and hull_state(hull).u_m_s == 0.0
