"""fleet bench sensitivity --outcomes: pairing each encounter's plain and nudged run, and what moved."""

from __future__ import annotations

import pytest

from fleet.studies.simbench import OUTCOME_TOLERANCE, outcome_shifts, outcome_verdict


def _row(hull, seed, nudged, ratio, arrived=True, success=True, last=200.0):
    return {
        "hull": hull,
        "seed": seed,
        "vessels": 4,
        "nudged": nudged,
        "min_distance_ratio": ratio,
        "arrived": arrived,
        "success": success,
        "last_arrival_s": last,
    }


def test_shifts_pair_each_encounter_and_count_flips_and_the_worst():
    rows = [
        _row("milliampere", 1000, False, 1.10),
        _row("milliampere", 1001, True, 0.97, arrived=False, last=None),
        _row("milliampere", 1000, True, 1.1004, last=201.5),
        _row("milliampere", 1001, False, 0.99),
        _row("milliampere", 1002, False, 1.5),  # its nudged run is missing (it raised): left out
        _row("drillship", 1000, True, 1.2),
        _row("drillship", 1000, False, 1.2),
    ]
    shifts = outcome_shifts(rows)
    m = shifts["milliampere"]
    assert m["runs"] == 2 and m["flips"] == 1
    assert m["ratio_shift"] == pytest.approx([0.0004, 0.02])
    assert m["arrival_shift_s"] == pytest.approx([1.5])  # the flipped run has no last arrival to compare
    assert (m["worst_plain"], m["worst_nudged"]) == (0.99, 0.97)
    assert (m["below_plain"], m["below_nudged"]) == (0, 1)
    assert (m["arrived_plain"], m["arrived_nudged"]) == (2, 1)
    d = shifts["drillship"]
    assert d["runs"] == 1 and d["flips"] == 0 and d["ratio_shift"] == [0.0]


def test_a_flipped_success_counts_even_when_both_arrived():
    shifts = outcome_shifts([_row("drillship", 7, False, 1.1), _row("drillship", 7, True, 1.1, success=False)])
    assert shifts["drillship"]["flips"] == 1


def test_the_outcome_verdict_takes_no_flip_and_no_shift_beyond_the_tolerance():
    def verdict(*pairs):
        rows = []
        for seed, (base, current) in enumerate(pairs):
            rows.append(_row("milliampere", seed, False, base[0], arrived=base[1]))
            rows.append(_row("milliampere", seed, True, *current))
        return outcome_verdict(outcome_shifts(rows), out=lambda line: None)

    assert verdict(((1.1, True), (1.1 + 0.9 * OUTCOME_TOLERANCE, True)), ((1.3, True), (1.3, True)))
    assert not verdict(((1.1, True), (1.1 + 1.1 * OUTCOME_TOLERANCE, True)))  # moved too far
    assert not verdict(((1.1, True), (1.1, False)))  # the same distance, but it no longer arrives
    assert not outcome_verdict({}, out=lambda line: None)  # nothing compared is no verdict
