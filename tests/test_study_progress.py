"""A study's progress line: its estimate of the time left."""

from __future__ import annotations

from fleet.studies.parallel import _time_left


def test_time_left_at_the_pace_of_the_runs_run_so_far():
    assert _time_left(60.0, 10, 30) == "~3 min"  # 6 s a run, 30 to go
    assert _time_left(20.0, 10, 30) == "~60 s"
    assert _time_left(20.0, 0, 30) == ""  # only stored runs so far: no pace yet
    assert _time_left(20.0, 10, 0) == ""  # the last one
