"""Barrier rows of eq. (14)-(20): values, and predicted dh/dt against simulated finite differences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.dynamics import integrate
from vehicle_agent.core.barrier import BarrierParams, barrier_constraint_rows, barrier_values, own_acceleration
from vehicle_agent.vessel_spec import VESSEL_NAMES, load_vessel
from vessel_models.model import thrust_map_and_jacobian


def test_barrier_value_analytic():
    params = BarrierParams(d_min_m=15.0, k_v_s=15.0, gamma_per_s=0.1)
    # own vessel at the origin moving north at 1 m/s, neighbour 40 m north at rest:
    # d = 40, d_dot = -1, h = 40 - 15 + 15 * (-1) = 10
    h, d, d_dot = barrier_values(params, np.zeros(2), np.array([1.0, 0.0]), np.array([[40.0, 0.0, 0.0, 0.0]]))
    assert (h[0], d[0], d_dot[0]) == pytest.approx((10.0, 40.0, -1.0))
    # passing abeam at 3 m/s relative: d_dot = 0, h = d - d_min
    h, _, d_dot = barrier_values(params, np.zeros(2), np.array([3.0, 0.0]), np.array([[0.0, 20.0, 0.0, 0.0]]))
    assert (h[0], d_dot[0]) == pytest.approx((5.0, 0.0))


def _h_of(params, x, peer):
    c, s = math.cos(x[2]), math.sin(x[2])
    vel = np.array([c * x[3] - s * x[4], s * x[3] + c * x[4]])
    return barrier_values(params, np.array(x[:2]), vel, peer[None, :])[0][0]


def _setup(vessel: str, seed: int):
    rng = np.random.default_rng(seed)
    spec = load_vessel(vessel)
    m = spec.model
    k = m.n_thrusters
    scale = m.length_m
    x = (
        0.0,
        0.0,
        rng.uniform(-math.pi, math.pi),
        rng.uniform(0.2, 1.0),
        rng.uniform(-0.2, 0.2),
        rng.uniform(-0.05, 0.05),
    )
    u0 = np.concatenate([rng.uniform(0.2, 0.8, k) * m.limits.f_max_n, rng.uniform(-math.pi, math.pi, k)])
    peer = np.array([rng.uniform(3, 8) * scale, rng.uniform(-3, 3) * scale, rng.uniform(-1, 1), rng.uniform(-1, 1)])
    return spec, m, k, x, u0, peer


@pytest.mark.parametrize("vessel", VESSEL_NAMES)
@pytest.mark.parametrize("seed", range(5))
def test_predicted_h_dot_matches_finite_difference(vessel, seed):
    """h_dot_free + coefficients @ du against (h(t + dt) - h(t - dt)) / 2 dt of the simulated pair.

    The neighbour really keeps its velocity here, so eq. (18) is exact; the own hull runs
    with b(u0 + du). With du = 0 the prediction is exact up to the difference quotient;
    with du != 0 the linearisation b(u0 + du) ~ b(u0) + B du adds an O(|du|^2) error.
    """
    spec, m, k, x, u0, peer = _setup(vessel, seed)
    params = BarrierParams(spec.barrier.d_min_m, spec.barrier.k_v_s, spec.barrier.gamma_per_s)
    b0, B0 = thrust_map_and_jacobian(m, u0)
    c, s = math.cos(x[2]), math.sin(x[2])
    own_vel = np.array([c * x[3] - s * x[4], s * x[3] + c * x[4]])
    rows = barrier_constraint_rows(
        params, np.array(x[:2]), own_vel, own_acceleration(m, np.array(x), b0, B0), peer[None, :]
    )
    dt = 1e-3
    rng = np.random.default_rng(seed + 100)
    for du_size in (0.0, 0.02):
        du = (
            du_size
            * np.concatenate([np.full(k, m.limits.delta_f_max_n), np.full(k, m.limits.delta_alpha_max_rad)])
            * rng.uniform(-1, 1, 2 * k)
        )
        tau = tuple(thrust_map_and_jacobian(m, u0 + du)[0])
        fwd = integrate(m, x, tau, dt, dt)
        back = integrate(m, x, tau, -dt, -dt)
        peer_f = peer + np.array([peer[2] * dt, peer[3] * dt, 0.0, 0.0])
        peer_b = peer - np.array([peer[2] * dt, peer[3] * dt, 0.0, 0.0])
        fd = (_h_of(params, fwd, peer_f) - _h_of(params, back, peer_b)) / (2 * dt)
        predicted = rows.h_dot_free[0] + rows.coefficients[0] @ du
        scale = max(1.0, abs(fd))
        tol = 1e-5 if du_size == 0.0 else 1e-3
        assert abs(predicted - fd) < tol * scale, (du_size, predicted, fd)


def test_constraint_row_is_dh_dt_plus_gamma_h():
    _, m, _, x, u0, peer = _setup("milliampere", 7)
    params = BarrierParams(15.0, 15.0, 0.1)
    b0, B0 = thrust_map_and_jacobian(m, u0)
    c, s = math.cos(x[2]), math.sin(x[2])
    own_vel = np.array([c * x[3] - s * x[4], s * x[3] + c * x[4]])
    rows = barrier_constraint_rows(
        params, np.array(x[:2]), own_vel, own_acceleration(m, np.array(x), b0, B0), peer[None, :]
    )
    # coefficients @ du >= lower  <=>  h_dot(du) >= -gamma h
    np.testing.assert_allclose(rows.lower, -0.1 * rows.h - rows.h_dot_free)


def test_vectorised_rows_equal_one_at_a_time():
    _, m, _, x, u0, _ = _setup("csad", 3)
    params = BarrierParams(2.5, 15.0, 0.1)
    peers = np.random.default_rng(1).normal(0, 5, (15, 4))
    b0, B0 = thrust_map_and_jacobian(m, u0)
    acc = own_acceleration(m, np.array(x), b0, B0)
    vel = np.array([math.cos(x[2]) * x[3] - math.sin(x[2]) * x[4], math.sin(x[2]) * x[3] + math.cos(x[2]) * x[4]])
    together = barrier_constraint_rows(params, np.array(x[:2]), vel, acc, peers)
    for j in range(15):
        alone = barrier_constraint_rows(params, np.array(x[:2]), vel, acc, peers[j : j + 1])
        np.testing.assert_allclose(together.coefficients[j], alone.coefficients[0], rtol=1e-12)
        assert together.lower[j] == pytest.approx(alone.lower[0], rel=1e-12)


def _pair_rows(vessel: str, seed: int, share):
    """Rows of two controlled vessels about each other, from each one's own linearisation."""
    rng = np.random.default_rng(100 + seed)
    spec = load_vessel(vessel)
    m = spec.model
    k = m.n_thrusters
    params = spec.barrier
    sides = []
    for offset in (np.zeros(2), np.array([rng.uniform(2.0, 4.0), rng.uniform(-1.0, 1.0)]) * params.d_min_m):
        x = np.array([*offset, rng.uniform(-math.pi, math.pi), rng.uniform(0.3, 1.0), rng.uniform(-0.1, 0.1), 0.01])
        u0 = np.concatenate([rng.uniform(0.2, 0.8, k) * m.limits.f_max_n, rng.uniform(-math.pi, math.pi, k)])
        b0, B0 = thrust_map_and_jacobian(m, u0)
        c, s = math.cos(x[2]), math.sin(x[2])
        vel = np.array([c * x[3] - s * x[4], s * x[3] + c * x[4]])
        sides.append((x, vel, own_acceleration(m, x, b0, B0)))
    (xi, vi, ai), (xj, vj, aj) = sides
    row_i = barrier_constraint_rows(params, xi[:2], vi, ai, np.array([[*xj[:2], *vj]]), share)
    row_j = barrier_constraint_rows(params, xj[:2], vj, aj, np.array([[*xi[:2], *vi]]), share)
    return params, (xi, vi, ai, row_i), (xj, vj, aj, row_j)


@pytest.mark.parametrize("vessel", VESSEL_NAMES)
@pytest.mark.parametrize("seed", range(4))
def test_shared_rows_add_up_to_the_pairs_constraint(vessel, seed):
    """Both vessels meet their row with equality (the least-norm du for each). The pair's true
    h_dot, with both accelerations, is then exactly -gamma h for the shared rows (share 1/2),
    and -2 gamma h - f for the paper's rows: below -gamma h whenever f > -gamma h."""
    results = {}
    for name, share in (("paper", None), ("shared", np.array([0.5]))):
        params, (xi, vi, ai, ri), (xj, vj, aj, rj) = _pair_rows(vessel, seed, share)
        accel = []
        for a, r in ((ai, ri), (aj, rj)):
            c = r.coefficients[0]
            du = c * (r.lower[0] / (c @ c))  # on the row's boundary
            accel.append(a.free + a.gain @ du)
        p, p_dot = xi[:2] - xj[:2], vi - vj
        d = np.linalg.norm(p)
        n = p / d
        d_dot = n @ p_dot
        f = d_dot + params.k_v_s * (p_dot @ p_dot - d_dot**2) / d
        h = d - params.d_min_m + params.k_v_s * d_dot
        h_dot = f + params.k_v_s * n @ (accel[0] - accel[1])
        results[name] = (h_dot, h, f, params.gamma_per_s)
    h_dot, h, f, gamma = results["shared"]
    assert h_dot == pytest.approx(-gamma * h, rel=1e-9, abs=1e-9)
    h_dot, h, f, gamma = results["paper"]
    assert h_dot == pytest.approx(-2 * gamma * h - f, rel=1e-9, abs=1e-9)


def test_share_one_is_the_papers_row():
    _, (_, _, _, ri), _ = _pair_rows("milliampere", 0, np.array([1.0]))
    _, (_, _, _, rp), _ = _pair_rows("milliampere", 0, None)
    np.testing.assert_allclose(ri.lower, rp.lower, rtol=1e-14)
