"""The escape search that decides whether a pair lost to an uncontrolled vessel was unavoidable."""

from __future__ import annotations

import numpy as np
import pytest

from fleet.results.escape import best_escape, threat_tick


def _line(p0, v, t):
    return np.asarray(p0, dtype=float) + np.asarray(v, dtype=float) * t[:, None]


def test_threat_is_when_braking_alone_can_no_longer_take_out_the_closing_speed():
    t = np.arange(0, 60, 0.1)
    # closing at 2 m/s from 100 m: d - d_min <= s T + s^2 / (2 a) = 2 + 4 / 0.8 = 7 first at d = 22
    p_rel = _line((100.0, 0.0), (-2.0, 0.0), t)
    v_rel = np.tile((-2.0, 0.0), (len(t), 1))
    k = threat_tick(p_rel, v_rel, d_min=15.0, reaction_s=1.0, a_max=0.4)
    assert p_rel[k, 0] == pytest.approx(22.0, abs=0.21)
    # opening: never a threat, however close
    opening = _line((16.0, 0.0), (2.0, 0.0), t)
    assert threat_tick(opening, -v_rel, 15.0, 1.0, 0.4) is None


def test_a_slow_vessel_from_far_away_can_be_escaped_and_a_fast_one_from_close_cannot():
    t = np.arange(0, 40, 0.1)
    # the uncontrolled vessel comes straight at a vessel at rest, from 60 m at 1 m/s: stepping
    # aside at 0.4 m/s^2 keeps it well clear
    other = _line((60.0, 0.0), (-1.0, 0.0), t)
    best, how = best_escape(t, np.zeros(2), np.zeros(2), other, a_max=0.4)
    assert best > 15.0 and how.startswith("accelerate")
    # from 16 m at 5 m/s nothing helps: it arrives in 3 s, sideways the vessel makes 1.8 m
    other = _line((16.0, 0.0), (-5.0, 0.0), t)
    best, _ = best_escape(t, np.zeros(2), np.zeros(2), other, a_max=0.4)
    assert best < 15.0 * 0.98
