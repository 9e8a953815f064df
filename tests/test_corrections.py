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


class _Counted:
    """A module, with some of its functions replaced."""

    def __init__(self, module, **replaced) -> None:
        self._module, self._replaced = module, replaced

    def __getattr__(self, name):
        return self._replaced.get(name) or getattr(self._module, name)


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
    ("vessel", "n", "seed", "uncontrolled", "duration_s"),
    [
        ("milliampere", 6, 1002, False, 40.0),
        ("drillship", 6, 1002, False, 40.0),
        ("milliampere", 5, 1003, True, 40.0),
        ("drillship", 7, 1003, True, 90.0),  # six ticks that head for the backup manoeuvre
    ],
)
def test_a_random_encounter_runs_the_same_bits_both_ways(
    tmp_path, monkeypatch, vessel, n, seed, uncontrolled, duration_s
):
    """A random encounter with the Python loop and with the compiled tick: every state, command,
    status, row and iteration count the same. The counts say both paths ran, that the trust
    region re-solved with half the azimuth rate (its only call of kernels.boxes with rows, made
    inside the tick when it is compiled), and, in the last case, that ticks went on in Python to
    the backup manoeuvre after the compiled part."""
    name, text = encounters.random_encounter(vessel, n, seed)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    scenario = replace(load_scenario(str(path)), duration_s=duration_s)
    options = RunOptions(
        barrier_rows="braking", deadlock_resolution=True, uncontrolled=(scenario.ids[0],) if uncontrolled else ()
    )
    calls = {"tail": 0, "boxes": 0, "backup": 0}

    def counted_tail(*args):
        calls["tail"] += 1
        return corrections.tail(*args)

    def counted_tick(*args):
        calls["tail"] += 1
        out = corrections.braking_tick(*args)
        calls["backup"] += out[0] == corrections.BACKUP
        return out

    def counted_boxes(*args):
        calls["boxes"] += args[6].shape[0] > 0  # with rows: a vessel that avoids someone
        return kernels.boxes(*args)

    # counted where the allocation calls them, not in their modules: compiled callers of these
    # functions would otherwise see the wrappers
    monkeypatch.setattr(allocation, "corrections", _Counted(corrections, tail=counted_tail, braking_tick=counted_tick))
    monkeypatch.setattr(allocation, "kernels", _Counted(kernels, boxes=counted_boxes))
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
    assert (runs[True, "calls"]["backup"] > 0) == (duration_s > 40.0)


@pytest.mark.parametrize(("crossing", "rows"), [("crossing-milliampere", "paper"), ("crossing-drillship", "shared")])
def test_the_papers_rows_run_the_same_bits_both_ways(monkeypatch, crossing, rows):
    """The four-vessel crossing for 60 s with the paper's rows and with their shares, the Python
    path against corrections.paper_tick: every state, command, status, row and iteration count
    the same, and the compiled tick ran for every vessel-tick with rows."""
    calls = {"paper": 0}

    def counted_paper(*args):
        calls["paper"] += 1
        return corrections.paper_tick(*args)

    monkeypatch.setattr(allocation, "corrections", _Counted(corrections, paper_tick=counted_paper))
    scenario = replace(load_scenario(crossing), duration_s=60.0)
    runs = {}
    for compiled in (False, True):
        monkeypatch.setattr(allocation, "COMPILED_TAIL", compiled)
        runs[compiled] = simulate(scenario, RunOptions(barrier_rows=rows))
    assert calls["paper"] == 600 * 4
    for field in FIELDS:
        a, b = np.asarray(getattr(runs[False], field)), np.asarray(getattr(runs[True], field))
        assert np.array_equal(a, b, equal_nan=True), field
    assert int(runs[True].barrier_active.sum()) > 0
