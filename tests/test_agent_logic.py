"""The agent's and hull's logic without processes: peer bookkeeping and the hull's fail-safe."""

from __future__ import annotations

import numpy as np
import pytest

from bridge import mavlink_profile as mp
from bridge.vessel_state import VesselState
from fleet.hull import Hull
from vehicle_agent.agent import PeerTable
from vehicle_agent.models import load_vessel


def _state(vid, seq, t, north=0.0, east=0.0, vn=1.0, ve=-0.5):
    return VesselState(id=vid, seq=seq, stamp_s=t, north_m=north, east_m=east, v_north_m_s=vn, v_east_m_s=ve)


def test_a_quiet_peer_is_extrapolated_then_held_still():
    peers = PeerTable(ids=(2,), timeout_s=5.0)
    peers.add(_state(2, 0, 10.0, north=100.0, east=50.0))
    # exact when a state stamped t exists
    np.testing.assert_allclose(peers.rows_at(10.0), [[100.0, 50.0, 1.0, -0.5]])
    # constant velocity (eq. 18) while younger than the timeout
    np.testing.assert_allclose(peers.rows_at(13.0), [[103.0, 48.5, 1.0, -0.5]])
    # then a stationary obstacle where it was last expected, forever
    np.testing.assert_allclose(peers.rows_at(15.0), [[105.0, 47.5, 1.0, -0.5]])
    np.testing.assert_allclose(peers.rows_at(60.0), [[105.0, 47.5, 0.0, 0.0]])
    np.testing.assert_allclose(peers.rows_at(600.0), [[105.0, 47.5, 0.0, 0.0]])


def test_unheard_peers_are_not_invented_and_lockstep_waits_only_for_present_ones():
    peers = PeerTable(ids=(2, 3), timeout_s=5.0)
    assert peers.rows_at(0.0).shape == (0, 4)
    peers.add(_state(2, 0, 0.0))
    assert not peers.has_all_at(0.0) and peers.missing_at(0.0) == [3]
    peers.absent.update(peers.missing_at(0.0))
    assert peers.has_all_at(0.0)  # going on without 3 ...
    peers.add(_state(3, 0, 0.1))
    assert 3 not in peers.absent  # ... until it speaks again
    assert peers.rows_at(0.1).shape == (2, 4)


def test_a_restarted_peer_replaces_its_old_state():
    peers = PeerTable(ids=(2,), timeout_s=5.0)
    peers.add(_state(2, 500, 50.0, north=10.0))
    peers.add(_state(2, 0, 20.0, north=-3.0))  # seq back to 0: the publisher restarted, its clock too
    assert peers.latest[2].seq == 0 and peers.latest[2].north_m == -3.0
    peers.add(_state(2, 1, 19.0, north=99.0))  # but an older stamp of the same run does not win
    assert peers.latest[2].north_m == -3.0


def test_hull_fails_safe_and_clamps_commands():
    model = load_vessel("milliampere").model
    hull = Hull(model, np.zeros(6), 0.1, 0.05)
    armed = mp.ThrusterCommand(0.0, np.array([900.0, -900.0]), np.array([0.3, -0.2]), armed=True, lockstep=True)
    hull.apply(armed)
    np.testing.assert_allclose(hull.applied, [500.0, -350.0, 0.3, -0.2])  # within the vessel's limits
    assert hull.armed
    hull.apply(None)  # no command (timeout) or disarmed: zero thrust, azimuths where they were
    np.testing.assert_allclose(hull.applied, [0.0, 0.0, 0.3, -0.2])
    assert not hull.armed
    hull.apply(mp.ThrusterCommand(0.0, np.array([100.0, 100.0]), np.zeros(2), armed=False, lockstep=True))
    assert hull.applied[0] == 0.0 and not hull.armed
    hull.advance()
    assert hull.step == 1 and hull.time_s == pytest.approx(0.1) and hull.state().u_m_s == 0.0
