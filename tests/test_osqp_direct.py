"""OSQP's C API called directly (vehicle_agent/core/osqp_direct.py): the binding's results to the bit."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp

from fleet.options import RunOptions
from fleet.scenario import load_scenario
from fleet.sim import simulate
from fleet.studies import encounters
from vehicle_agent.core import allocation, osqp_direct
from vehicle_agent.core.allocation import SolverSettings, _Workspace


def test_this_build_of_osqp_can_be_called_directly():
    """The checks at load (index and float types, the settings' layout) pass on the pinned osqp:
    if an upgrade breaks them the allocation falls back to the binding, and this says so."""
    assert osqp_direct.AVAILABLE, osqp_direct.WHY_NOT


def _fill(ws: _Workspace, rng, K: int) -> None:
    """One random QP of the workspace's shape, written into its arrays in place."""
    G = rng.normal(size=(K, K))
    H = G @ G.T + 0.1 * np.eye(K)
    ws.Px[:-1] = np.concatenate([H[: c + 1, c] for c in range(K)])  # the upper triangle in CSC order
    ws.q[:K] = rng.normal(size=K)
    ws.q[K] = 10.0
    ws.l[:K], ws.u[:K] = -rng.uniform(0.5, 2.0, K), rng.uniform(0.5, 2.0, K)
    if ws.rows:
        ws.coefficients[:] = rng.normal(size=(ws.rows, K))
        ws.lower[:] = rng.normal(size=ws.rows)


@pytest.mark.parametrize(("K", "rows"), [(4, 0), (4, 2), (12, 4)])
def test_a_workspace_solves_the_same_bits_both_ways(monkeypatch, K, rows):
    """Two workspaces of one shape, one through the binding and one direct, given the same 60 QPs
    in turn (the duals, rho and the scaling carry over between solves): the same status,
    iterations and iterate every time."""
    settings = SolverSettings()
    monkeypatch.setattr(allocation, "DIRECT_OSQP", False)
    bound = _Workspace(K, rows, settings)
    monkeypatch.setattr(allocation, "DIRECT_OSQP", True)
    direct = _Workspace(K, rows, settings)
    assert bound.direct is None and direct.direct is not None
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    for _ in range(60):
        _fill(bound, rng_a, K)
        _fill(direct, rng_b, K)
        status_a, iter_a, _, x_a = bound.solve()
        status_b, iter_b, _, x_b = direct.solve()
        assert (status_a, iter_a) == (status_b, iter_b)
        assert np.array_equal(x_a, x_b)


def test_a_random_encounter_runs_the_same_bits_both_ways(tmp_path, monkeypatch):
    """Five vessels with braking rows for 40 s: every command, state and row the same."""
    name, text = encounters.random_encounter("milliampere", 5, 1001)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    scenario = replace(load_scenario(str(path)), duration_s=40.0)
    options = RunOptions(barrier_rows="braking", deadlock_resolution=True)
    runs = []
    for direct in (False, True):
        monkeypatch.setattr(allocation, "DIRECT_OSQP", direct)
        runs.append(simulate(scenario, options))
    a, b = runs
    for field in ("x", "u", "iterations", "min_row_h", "row_slack"):
        assert np.array_equal(getattr(a, field), getattr(b, field), equal_nan=True), field
    assert int(a.barrier_active.sum()) > 0  # the rows were in play


def test_bad_setup_arguments_are_refused_with_the_reason():
    P = sp.csc_matrix(np.eye(2))
    A = sp.csc_matrix(np.eye(2))
    q, lower, upper = np.zeros(2), -np.ones(2), np.ones(2)
    with pytest.raises(ValueError, match="unknown OSQP setting"):
        osqp_direct.DirectSolver(P, q, A, lower, upper, P.data.copy(), A.data.copy(), no_such_setting=1)
    with pytest.raises(ValueError, match="as many entries"):
        osqp_direct.DirectSolver(P, q, A, lower, upper, np.zeros(3), A.data.copy())
    with pytest.raises(ValueError, match="contiguous float64"):
        osqp_direct.DirectSolver(P, q, A, lower, upper, P.data.astype(np.float32), A.data.copy())
    solver = osqp_direct.DirectSolver(P, q, A, lower, upper, P.data.copy(), A.data.copy(), verbose=0)
    status, iterations, _, x = solver.solve()
    assert status == 1 and iterations > 0 and np.allclose(x, 0.0, atol=1e-6)
