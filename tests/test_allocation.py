"""The allocation QP (22)/(24): optimality against closed forms and an independent solver,
constraint satisfaction, the relaxed fallback, and bad input."""

from __future__ import annotations

import math

import clarabel
import numpy as np
import pytest
import scipy.sparse as sp

from vehicle_agent.core.allocation import (
    Algorithm,
    AllocationStatus,
    Allocator,
    allocation_objective,
)
from vehicle_agent.core.barrier import barrier_constraint_rows, own_acceleration
from vehicle_agent.vessel_spec import VESSEL_NAMES, load_vessel
from vessel_models.model import thrust_map_and_jacobian


def _instance(vessel: str, seed: int):
    """Thrusters at 20-60 % with random azimuths; tau_d close to what they give now."""
    rng = np.random.default_rng(seed)
    spec = load_vessel(vessel)
    m = spec.model
    k = m.n_thrusters
    u0 = np.concatenate([rng.uniform(0.2, 0.6, k) * m.limits.f_max_n, rng.uniform(-math.pi, math.pi, k)])
    b0, _ = thrust_map_and_jacobian(m, u0)
    tau_d = b0 + 0.01 * m.limits.delta_f_max_n * rng.normal(0, 1, 3)
    speed = 0.1 * m.length_m  # m/s: 0.5 for milliAmpere, 0.26 for the 1:90 drillship
    x = np.array([0.0, 0.0, rng.uniform(-math.pi, math.pi), speed, 0.0, 0.0])
    return spec, m, k, u0, tau_d, x


def reference_allocation(spec, algorithm, u0, tau_d, rows=None):
    """The same QP solved by Clarabel (interior point), an independent reference for OSQP.

    Returns (du, objective). Variables z = du / rate; constraints: rate and absolute boxes,
    and coefficients @ du >= lower for each barrier row.
    """
    m = spec.model
    k = m.n_thrusters
    rate = np.r_[np.full(k, m.limits.delta_f_max_n), np.full(k, m.limits.delta_alpha_max_rad)]
    b0, B, Q, H, r_abs = _physical_hessian(spec, Algorithm(algorithm), u0)
    g = B.T @ (Q * (b0 - tau_d)) + r_abs * u0
    D = np.diag(rate)
    P = sp.csc_matrix(np.triu(2.0 * D @ H @ D))
    q = 2.0 * rate * g
    lo = np.r_[np.maximum(-rate[:k], m.limits.f_min_n - u0[:k]), -rate[k:]] / rate
    hi = np.r_[np.minimum(rate[:k], m.limits.f_max_n - u0[:k]), rate[k:]] / rate
    A = [np.eye(2 * k), -np.eye(2 * k)]
    b = [hi, -lo]
    if rows is not None:
        A.append(-(rows.coefficients * rate))
        b.append(-rows.lower)
    A = sp.csc_matrix(np.vstack(A))
    b = np.concatenate(b)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-10
    solution = clarabel.DefaultSolver(P, q, A, b, [clarabel.NonnegativeConeT(A.shape[0])], settings).solve()
    assert str(solution.status) == "Solved", solution.status
    du = np.asarray(solution.x) * rate
    return du, allocation_objective(m, algorithm, spec.weights, u0, tau_d, du)


def _physical_hessian(spec, algorithm, u0):
    m = spec.model
    k = m.n_thrusters
    b0, B = thrust_map_and_jacobian(m, u0)
    if algorithm is Algorithm.BASIC:
        Q, r_abs, r_rel = np.ones(3), 0.0, 0.0
    else:
        Q, r_abs, r_rel = np.array(spec.weights.q_diag), spec.weights.r_abs, spec.weights.r_rel
    H = B.T @ np.diag(Q) @ B + np.diag(np.r_[np.full(k, r_abs), np.full(k, r_rel)])
    return b0, B, Q, H, np.r_[np.full(k, r_abs), np.zeros(k)]


@pytest.mark.parametrize("vessel", VESSEL_NAMES)
@pytest.mark.parametrize("seed", range(4))
def test_no_active_constraint_gives_the_unconstrained_least_squares(vessel, seed):
    """Modified problem: du* = -H^-1 g in closed form when no bound binds.

    u0 is first brought to the nonlinear least-squares optimum by Gauss-Newton steps, then
    tau_d is nudged, so the optimal increment is small and far from every bound.
    """
    spec, m, k, u0, tau_d, x = _instance(vessel, seed)
    rng = np.random.default_rng(seed)
    # a vessel under way: steady thrust ahead with a little sway and yaw
    tau_d = np.array([0.4 * k * m.limits.f_max_n, 0.0, 0.0]) + 0.05 * m.limits.f_max_n * rng.normal(0, 1, 3)
    u0 = np.concatenate([np.full(k, 0.3 * m.limits.f_max_n), rng.normal(0, 0.05, k)])
    for _ in range(50):
        b0, B, Q, H, r_abs = _physical_hessian(spec, Algorithm.MODIFIED, u0)
        u0 = u0 - np.linalg.solve(H, B.T @ (Q * (b0 - tau_d)) + r_abs * u0)
    tau_d = tau_d + 0.02 * m.limits.delta_f_max_n * np.random.default_rng(seed).normal(0, 1, 3)
    b0, B, Q, H, r_abs = _physical_hessian(spec, Algorithm.MODIFIED, u0)
    g = B.T @ (Q * (b0 - tau_d)) + r_abs * u0
    du_star = -np.linalg.solve(H, g)
    rate = np.r_[np.full(k, m.limits.delta_f_max_n), np.full(k, m.limits.delta_alpha_max_rad)]
    # premise: the optimum is well inside every bound
    assert np.all(np.abs(du_star) < 0.5 * rate)
    assert np.all(u0[:k] + du_star[:k] < 0.9 * m.limits.f_max_n) and np.all(
        u0[:k] + du_star[:k] > 0.9 * m.limits.f_min_n
    )
    alloc = Allocator(m, Algorithm.MODIFIED, spec.weights, max_neighbours=0)
    res = alloc.solve(u0, tau_d, x, np.zeros((0, 4)), None)
    assert res.status is AllocationStatus.SOLVED
    J = allocation_objective(m, Algorithm.MODIFIED, spec.weights, u0, tau_d, res.delta_u)
    J_star = allocation_objective(m, Algorithm.MODIFIED, spec.weights, u0, tau_d, du_star)
    # OSQP at eps 1e-5: objective to 1e-6 relative, minimiser to 1e-3 of a rate step
    assert J == pytest.approx(J_star, rel=1e-6, abs=1e-12)
    assert np.max(np.abs(res.delta_u - du_star) / rate) < 1e-3


@pytest.mark.parametrize("vessel", VESSEL_NAMES)
def test_basic_problem_produces_an_achievable_tau_d_exactly(vessel):
    spec, m, _, u0, tau_d, x = _instance(vessel, 11)
    alloc = Allocator(m, Algorithm.BASIC, spec.weights, max_neighbours=0)
    res = alloc.solve(u0, tau_d, x, np.zeros((0, 4)), None)
    b0, B = thrust_map_and_jacobian(m, u0)
    np.testing.assert_allclose(b0 + B @ res.delta_u, tau_d, atol=1e-4 * m.limits.f_max_n)


def _closing_neighbour(spec, x, h_over_d_min: float, closing_speed: float):
    """A neighbour dead ahead approaching at ``closing_speed`` (own speed x[3] adds to it),
    placed so that the barrier value is h = h_over_d_min * d_min."""
    b = spec.barrier
    bow = np.array([math.cos(x[2]), math.sin(x[2])])
    distance = b.d_min_m * (1.0 + h_over_d_min) + b.k_v_s * (x[3] + closing_speed)
    pos, vel = bow * distance, -bow * closing_speed
    return np.array([[pos[0], pos[1], vel[0], vel[1]]])


def _rows(spec, m, x, u0, peers):
    params = spec.barrier
    b0, B0 = thrust_map_and_jacobian(m, u0)
    vel = np.array([math.cos(x[2]) * x[3] - math.sin(x[2]) * x[4], math.sin(x[2]) * x[3] + math.cos(x[2]) * x[4]])
    return barrier_constraint_rows(params, x[:2], vel, own_acceleration(m, x, b0, B0), peers)


@pytest.mark.parametrize("vessel", VESSEL_NAMES)
@pytest.mark.parametrize("algorithm", list(Algorithm))
def test_active_barrier_is_satisfied_and_optimal(vessel, algorithm):
    """Full ahead is asked for with a neighbour ahead: the barrier row binds, every constraint
    holds, and the objective equals Clarabel's on the same problem."""
    spec, m, k, u0, _, x = _instance(vessel, 5)
    tau_d = np.array([2.0 * m.limits.f_max_n, 0.0, 0.0])
    peers = _closing_neighbour(spec, x, 0.3, 0.6 * x[3])
    alloc = Allocator(m, algorithm, spec.weights, max_neighbours=1)
    res = alloc.solve(u0, tau_d, x, peers, spec.barrier)
    assert res.status is AllocationStatus.SOLVED
    assert res.active.all()
    rows = _rows(spec, m, x, u0, peers)
    rate = np.r_[np.full(k, m.limits.delta_f_max_n), np.full(k, m.limits.delta_alpha_max_rad)]
    row_scale = np.linalg.norm(rows.coefficients[0] * rate)
    assert rows.coefficients[0] @ res.delta_u >= rows.lower[0] - 1e-4 * row_scale
    assert np.all(np.abs(res.delta_u) <= rate * (1 + 1e-12))
    u = u0 + res.delta_u
    assert np.all(u[:k] >= m.limits.f_min_n) and np.all(u[:k] <= m.limits.f_max_n)
    _, J_ref = reference_allocation(spec, algorithm, u0, tau_d, rows)
    J = allocation_objective(m, algorithm, spec.weights, u0, tau_d, res.delta_u)
    # eps 1e-5 in OSQP; the row may be short by up to 1e-4 (normalised), worth a little objective
    assert J == pytest.approx(J_ref, rel=1e-4)


def _random_neighbours(vessel: str, seed: int, closing_m_s: float):
    """Three neighbours all around at 1.5-4 d_min (plus the k_v margin), closing at ``closing_m_s``."""
    spec, m, _, u0, tau_d, x = _instance(vessel, 40 + seed)
    rng = np.random.default_rng(seed)
    tau_d = tau_d + rng.normal(0, 0.5 * m.limits.f_max_n, 3)
    angles = rng.uniform(-math.pi, math.pi, 3)
    dist = spec.barrier.d_min_m * rng.uniform(1.5, 4.0, 3) + spec.barrier.k_v_s * x[3]
    toward = -closing_m_s * np.column_stack([np.cos(angles), np.sin(angles)])
    peers = np.column_stack([dist * np.cos(angles), dist * np.sin(angles), toward])
    return spec, m, u0, tau_d, x, peers


@pytest.mark.parametrize(
    ("vessel", "seed", "closing_m_s", "binding"),
    # at rest: every instance is feasible and no row binds; closing at 0.6 m/s, these two milliAmpere
    # draws bind one row each and stay feasible (found by scanning seeds 0-5 of both hulls)
    [*((v, s, 0.0, 0) for v in VESSEL_NAMES for s in range(6)), ("milliampere", 3, 0.6, 1), ("milliampere", 5, 0.6, 1)],
)
def test_random_barrier_instances_match_the_reference(vessel, seed, closing_m_s, binding):
    """Neighbours all around: solved, the rows that bind as expected, objective equal to Clarabel's."""
    spec, m, u0, tau_d, x, peers = _random_neighbours(vessel, seed, closing_m_s)
    res = Allocator(m, Algorithm.MODIFIED, spec.weights, 3).solve(u0, tau_d, x, peers, spec.barrier)
    assert res.status is AllocationStatus.SOLVED
    assert int(res.active.sum()) == binding
    _, J_ref = reference_allocation(spec, Algorithm.MODIFIED, u0, tau_d, _rows(spec, m, x, u0, peers))
    J = allocation_objective(m, Algorithm.MODIFIED, spec.weights, u0, tau_d, res.delta_u)
    assert J == pytest.approx(J_ref, rel=1e-4)


@pytest.mark.parametrize("vessel", VESSEL_NAMES)
def test_conflict_with_actuator_limits_returns_least_unsafe_command(vessel):
    """A neighbour too close and too fast to stop for: the QP cannot meet the row. The result is
    'relaxed', finite, and gets as close to meeting the row as the actuators allow."""
    spec, m, k, u0, _, x = _instance(vessel, 2)
    rate = np.r_[np.full(k, m.limits.delta_f_max_n), np.full(k, m.limits.delta_alpha_max_rad)]
    lo = np.r_[np.maximum(-rate[:k], m.limits.f_min_n - u0[:k]), -rate[k:]]
    hi = np.r_[np.minimum(rate[:k], m.limits.f_max_n - u0[:k]), rate[k:]]
    # the slowest closing speed (in steps of the own speed) that no command in the box survives
    for factor in np.arange(1.0, 40.0, 0.5):
        peers = _closing_neighbour(spec, x, -0.2, factor * x[3])
        rows = _rows(spec, m, x, u0, peers)
        c = rows.coefficients[0]
        best_row = np.sum(np.maximum(c * lo, c * hi))  # the most h_dot any command in the box gives
        if best_row < rows.lower[0] - 0.1 * abs(rows.lower[0]):
            break
    assert best_row < rows.lower[0]  # premise: truly infeasible
    tau_d = np.array([m.limits.f_max_n, 0.0, 0.0])
    alloc = Allocator(m, Algorithm.MODIFIED, spec.weights, max_neighbours=1)
    res = alloc.solve(u0, tau_d, x, peers, spec.barrier)
    assert res.status is AllocationStatus.RELAXED
    assert np.all(np.isfinite(res.u)) and res.slack[0] > 0
    achieved = c @ res.delta_u
    assert achieved >= best_row - 1e-3 * abs(best_row)
    # reported slack is the shortfall of h_dot of the command returned
    assert res.slack[0] == pytest.approx(rows.lower[0] - achieved, rel=1e-6)


def test_non_finite_input_holds_the_previous_command():
    spec, m, _, u0, tau_d, x = _instance("milliampere", 1)
    alloc = Allocator(m, Algorithm.MODIFIED, spec.weights, max_neighbours=3)
    for bad in ("tau", "peer", "state"):
        t, p, xx = tau_d.copy(), np.array([[30.0, 0.0, 0.0, 0.0]]), x.copy()
        if bad == "tau":
            t[1] = np.nan
        elif bad == "peer":
            p[0, 2] = np.inf
        else:
            xx[4] = np.nan
        res = alloc.solve(u0, t, xx, p, spec.barrier)
        assert res.status is AllocationStatus.INVALID_INPUT
        np.testing.assert_array_equal(res.u, u0)
    # and the allocator keeps working afterwards
    assert alloc.solve(u0, tau_d, x, np.zeros((0, 4)), spec.barrier).status is AllocationStatus.SOLVED


def test_more_neighbours_than_configured_grows_the_workspace():
    spec, m, _, u0, tau_d, x = _instance("csad", 4)
    alloc = Allocator(m, Algorithm.MODIFIED, spec.weights, max_neighbours=2)
    ring = np.linspace(0, 2 * math.pi, 6, endpoint=False)
    far = 10 * spec.barrier.d_min_m  # at rest and far away: no row can bind
    peers = np.column_stack([far * np.cos(ring), far * np.sin(ring), np.zeros(6), np.zeros(6)])
    res = alloc.solve(u0, tau_d, x, peers, spec.barrier)
    assert alloc.max_neighbours == 6 and res.h.shape == (6,) and res.active.shape == (6,)
    assert res.status is AllocationStatus.SOLVED


def test_azimuths_are_wrapped_and_rates_hold():
    spec, m, k, _, _, x = _instance("milliampere", 3)
    u0 = np.array([300.0, 300.0, math.pi - 0.05, -math.pi + 0.05])
    tau_d = np.array([0.0, 400.0, 0.0])
    res = Allocator(m, Algorithm.MODIFIED, spec.weights, 0).solve(u0, tau_d, x, np.zeros((0, 4)), None)
    unwrapped = u0[k:] + res.delta_u[k:]
    # a sway force turns both azimuths through +-pi: thruster 2 from -pi + 0.05 past -pi (measured -3.48)
    assert np.any(np.abs(unwrapped) > math.pi)
    np.testing.assert_allclose(res.u[k:], (unwrapped + math.pi) % (2 * math.pi) - math.pi, atol=1e-12)
    assert np.all(res.u[k:] >= -math.pi) and np.all(res.u[k:] < math.pi)
    assert np.all(np.abs(res.delta_u[k:]) <= m.limits.delta_alpha_max_rad + 1e-12)
    assert np.all(np.abs(res.delta_u[:k]) <= m.limits.delta_f_max_n + 1e-9)
