"""The compiled middle of an allocation with braking rows (vehicle_agent/core/corrections.py):
the Python loop's results to the bit, on both hulls."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fleet.options import RunOptions
from fleet.scenario import load_scenario
from fleet.sim import simulate
from fleet.studies import encounters
from vehicle_agent.core import allocation, corrections, kernels
from vessel_models import blas

FIELDS = ("x", "u", "tau_d", "status", "iterations", "min_row_h", "row_slack", "row_active")


def test_numpys_products_read_back_from_compiled_code():
    """numpy's own dgemv and ddot, called from numba, give ``A @ x`` to the bit for every shape
    the tail multiplies (rows by 3, rows by 2k, 3 by 2k, one row through ddot): the check the
    module makes at import, with more draws. If an upgrade of numpy breaks it, the allocation
    falls back to Python and this says so."""
    assert corrections.AVAILABLE
    shapes = [(m, n) for m in range(1, 17) for n in (2, 3, 4, 12, 13)]
    assert blas.agrees_with_numpy(shapes, trials=300, seed=7)


def test_the_workspace_index_is_the_allocators_capacity():
    for rows in range(0, 70):
        capacity = allocation._capacity(rows)
        index = corrections.capacity_index(rows)
        assert corrections._capacity_index(rows) == index
        assert index == (0 if capacity == 0 else capacity.bit_length())


@pytest.mark.parametrize(
    ("vessel", "n", "seed", "uncontrolled"),
    [("milliampere", 6, 1002, False), ("drillship", 6, 1002, False), ("milliampere", 5, 1003, True)],
)
def test_a_random_encounter_runs_the_same_bits_both_ways(tmp_path, monkeypatch, vessel, n, seed, uncontrolled):
    """A random encounter for 40 s with the Python loop and with the compiled tail: every state,
    command, status, row and iteration count the same. The counts say both paths ran, and that
    the trust region re-solved with half the azimuth rate (its only call of kernels.boxes with
    rows, made inside the tail when it is compiled)."""
    name, text = encounters.random_encounter(vessel, n, seed)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    scenario = replace(load_scenario(str(path)), duration_s=40.0)
    options = RunOptions(
        barrier_rows="braking", deadlock_resolution=True, uncontrolled=(scenario.ids[0],) if uncontrolled else ()
    )
    calls = {"tail": 0, "boxes": 0}
    tail, boxes = corrections.tail, kernels.boxes

    def counted_tail(*args):
        calls["tail"] += 1
        return tail(*args)

    def counted_boxes(*args):
        calls["boxes"] += args[6].shape[0] > 0  # with rows: a vessel that avoids someone
        return boxes(*args)

    monkeypatch.setattr(corrections, "tail", counted_tail)
    monkeypatch.setattr(kernels, "boxes", counted_boxes)
    runs = {}
    for compiled in (False, True):
        monkeypatch.setattr(allocation, "COMPILED_TAIL", compiled)
        before = dict(calls)
        runs[compiled] = simulate(scenario, options)
        runs[compiled, "calls"] = {key: calls[key] - before[key] for key in calls}
    assert runs[False, "calls"]["tail"] == 0 and runs[False, "calls"]["boxes"] > 0
    assert runs[True, "calls"]["tail"] > 100 and runs[True, "calls"]["boxes"] == 0
    for field in FIELDS:
        a, b = np.asarray(getattr(runs[False], field)), np.asarray(getattr(runs[True], field))
        assert np.array_equal(a, b, equal_nan=True), field
    assert int(runs[True].barrier_active.sum()) > 0  # the rows were in play
