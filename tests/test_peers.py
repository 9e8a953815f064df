"""What a vessel believes of its neighbours: vehicle_agent.peers.PeerTable (pure)."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.vessel_state import VesselState
from vehicle_agent.peers import RESTART_GAP, PeerTable


def _state(vid, seq, t, north=0.0, east=0.0, vn=1.0, ve=-0.5):
    return VesselState(id=vid, seq=seq, stamp_s=t, north_m=north, east_m=east, v_north_m_s=vn, v_east_m_s=ve)


def test_plain_uses_the_newest_message_as_it_is_and_holds_a_quiet_peer_still():
    peers = PeerTable(ids=(2,), timeout_s=5.0, model="plain")
    peers.add(_state(2, 0, 10.0, north=100.0, east=50.0))
    ids, rows, ages = peers.snapshot(13.0)
    assert ids == [2] and ages.tolist() == [3.0]
    np.testing.assert_allclose(rows, [[100.0, 50.0, 1.0, -0.5]])  # as if it described now
    np.testing.assert_allclose(peers.snapshot(60.0)[1], [[100.0, 50.0, 0.0, 0.0]])


def test_extrapolate_carries_the_peer_forward_then_holds_it_where_last_believed():
    peers = PeerTable(ids=(2,), timeout_s=5.0, model="extrapolate")
    peers.add(_state(2, 0, 10.0, north=100.0, east=50.0))
    np.testing.assert_allclose(peers.snapshot(10.0)[1], [[100.0, 50.0, 1.0, -0.5]])  # age 0: exact
    np.testing.assert_allclose(peers.snapshot(13.0)[1], [[103.0, 48.5, 1.0, -0.5]])  # eq. 18
    np.testing.assert_allclose(peers.snapshot(15.0)[1], [[105.0, 47.5, 1.0, -0.5]])
    np.testing.assert_allclose(peers.snapshot(60.0)[1], [[105.0, 47.5, 0.0, 0.0]])  # silent: held still
    np.testing.assert_allclose(peers.snapshot(600.0)[1], [[105.0, 47.5, 0.0, 0.0]])
    assert peers.snapshot(600.0)[2].tolist() == [590.0]  # the age says how old it is


def test_unheard_peers_are_not_invented():
    peers = PeerTable(ids=(2, 3))
    assert peers.snapshot(0.0)[1].shape == (0, 4)
    peers.add(_state(3, 0, 0.0))
    assert peers.snapshot(0.1)[0] == [3]


def test_an_overtaken_message_does_not_replace_a_newer_one():
    peers = PeerTable(ids=(2,))
    peers.add(_state(2, 7, 0.7, north=7.0))
    assert peers.add(_state(2, 5, 0.5, north=5.0)) == "older"  # reordered by jitter, early in a run
    assert peers.latest[2].north_m == 7.0 and peers.counters.older == 1 and peers.counters.restarts == 0


def test_a_peer_that_restarts_clock_and_all_is_taken_afresh():
    peers = PeerTable(ids=(2,))
    peers.add(_state(2, 500, 50.0, north=10.0))
    assert peers.add(_state(2, 0, 20.0, north=-3.0)) == "restarts"  # seq back to 0, its clock too
    assert peers.latest[2].seq == 0 and peers.latest[2].north_m == -3.0
    assert peers.add(_state(2, 1, 19.0, north=99.0)) == "older"  # an older stamp of the new run does not win
    assert peers.latest[2].north_m == -3.0
    # a replayed message of the old run (large seq) is not a restart
    assert peers.add(_state(2, 300, 10.0)) == "older"
    # nor is a small seq that is close to the held one (reordering at the start of a run)
    fresh = PeerTable(ids=(2,))
    fresh.add(_state(2, RESTART_GAP, 6.4))
    assert fresh.add(_state(2, 3, 0.3)) == "older"


def test_a_peer_whose_agent_restarts_while_its_hull_runs_on_needs_no_rule():
    peers = PeerTable(ids=(2,))
    peers.add(_state(2, 400, 40.0))
    assert peers.add(_state(2, 0, 52.3, north=1.0)) == "accepted"  # seq restarts, the stamp goes on
    assert peers.latest[2].north_m == 1.0 and peers.counters.restarts == 0


@pytest.mark.parametrize(
    ("stamp", "verdict"), [(1000.0, "future"), (11.5, "future"), (10.9, "accepted"), (-100.0, "stale")]
)
def test_stamps_from_the_future_or_the_far_past_are_rejected(stamp, verdict):
    peers = PeerTable(ids=(2,), future_tolerance_s=1.0, max_age_s=60.0)
    assert peers.screen(_state(2, 1, stamp), now_s=10.0) is (verdict == "accepted")
    assert peers.add(_state(2, 1, stamp), now_s=10.0) == verdict
    if verdict != "accepted":
        assert 2 not in peers.latest
        assert getattr(peers.counters, verdict) == 2  # once at the screen, once at the table


def test_a_second_sender_for_one_id_is_counted_and_the_first_kept():
    peers = PeerTable(ids=(2,))
    genuine, impostor = _state(2, 3, 0.3, north=1.0), _state(2, 3, 0.3, north=80.0)
    assert peers.screen(genuine, 0.3) and peers.add(genuine, 0.3) == "accepted"
    assert not peers.screen(genuine, 0.3) and peers.counters.duplicate == 1  # a replay: dropped
    said_again = _state(2, 4, 0.3, north=1.0)  # the same state under a newer seq
    assert peers.check(said_again, 0.3) == "repeat" and peers.add(said_again, 0.3) == "repeat"
    assert not peers.screen(impostor, 0.3) and peers.counters.conflict == 1  # same stamp, other content
    assert peers.add(impostor, 0.3) == "conflict"
    assert peers.latest[2].north_m == 1.0


def test_every_verdict_has_its_counter():
    """The diagnostics' peer_table has one count per verdict, under the verdict's own name."""
    from dataclasses import asdict

    from vehicle_agent.peers import PeerCounters, Verdict

    counters = PeerCounters()
    assert set(asdict(counters)) == {v.value for v in Verdict}
    for verdict in Verdict:
        counters.count(verdict)
    assert set(asdict(counters).values()) == {1}
