"""fleet bench sensitivity: the simulator's trajectories after a one-ulp change of one input."""

from fleet.studies.simbench import sensitivity


def test_a_one_ulp_nudge_of_a_start_moves_the_trajectory_by_about_that_much_at_first():
    lines = []
    worst = sensitivity(lines.append, seeds=range(1000, 1002), duration_s=2.0, hulls=("milliampere",))
    # the nudge is there (a start north of tens of metres: one ulp is about 1e-14 m), and two
    # seconds are too short for the encounter to amplify it
    assert len(worst["milliampere"]) == 2 and all(0.0 < w < 1e-9 for w in worst["milliampere"])
    assert sum("random-milliampere" in line for line in lines) == 2
    assert lines[-1].startswith("milliampere: largest difference median")
