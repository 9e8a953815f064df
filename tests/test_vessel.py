"""Vessel models: thruster map and Jacobian, dynamics forms, energy, integrator accuracy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.dynamics import integrate, state_derivative
from vehicle_agent.vessel_spec import VESSEL_NAMES, load_vessel
from vessel_models.model import (
    coriolis_matrix,
    damping_matrix,
    kinetic_energy,
    rotation,
    thrust_jacobian,
    thrust_map,
)

RNG = np.random.default_rng(20261212)


@pytest.fixture(params=VESSEL_NAMES)
def model(request):
    return load_vessel(request.param).model


def test_thrust_map_single_thruster_analytic():
    m = load_vessel("milliampere").model
    # fore thruster (Lx = 1.8 m) at 90 deg pushing 100 N to starboard: Y = 100 N, N = 180 N m
    u = np.array([100.0, 0.0, math.pi / 2, 0.0])
    np.testing.assert_allclose(thrust_map(m, u), [0.0, 100.0, 180.0], atol=1e-9)
    # CSAD thruster 2 at (0.9344, 0.11) pointing ahead: the lateral offset gives N = -Ly f
    c = load_vessel("csad").model
    u = np.zeros(12)
    u[1] = 1.0
    np.testing.assert_allclose(thrust_map(c, u), [1.0, 0.0, -0.11], atol=1e-12)


def test_jacobian_matches_central_differences(model):
    k = model.n_thrusters
    for _ in range(20):
        u = np.concatenate(
            [RNG.uniform(model.limits.f_min_n, model.limits.f_max_n, k), RNG.uniform(-math.pi, math.pi, k)]
        )
        B = thrust_jacobian(model, u)
        fd = np.empty_like(B)
        for j in range(2 * k):
            h = 1e-6 * max(1.0, abs(u[j]))
            e = np.zeros(2 * k)
            e[j] = h
            fd[:, j] = (thrust_map(model, u + e) - thrust_map(model, u - e)) / (2 * h)
        # central differences of sin/cos: truncation ~h^2, rounding ~eps/h; 1e-6 relative is ample
        np.testing.assert_allclose(B, fd, rtol=1e-6, atol=1e-6 * model.limits.f_max_n)


def test_derivative_equals_matrix_form(model):
    """The scalar fast path is eq. (4) written with M, C(nu), D(nu), R(yaw)."""
    for _ in range(20):
        x = np.concatenate([RNG.normal(0, 10, 2), RNG.uniform(-3, 3, 1), RNG.normal(0, 1, 2), RNG.normal(0, 0.2, 1)])
        tau = RNG.normal(0, model.limits.f_max_n, 3)
        nu = x[3:]
        expected = np.concatenate(
            [
                rotation(x[2]) @ nu,
                np.linalg.solve(model.M, tau - coriolis_matrix(model, nu) @ nu - damping_matrix(model, nu) @ nu),
            ]
        )
        np.testing.assert_allclose(state_derivative(model, tuple(x), tuple(tau)), expected, rtol=1e-10, atol=1e-12)


def test_coriolis_is_skew_and_damping_dissipates(model):
    for _ in range(20):
        nu = RNG.normal(0, 1, 3) * np.array([1.0, 0.5, 0.1])
        assert abs(nu @ coriolis_matrix(model, nu) @ nu) < 1e-9
        assert nu @ damping_matrix(model, nu) @ nu > 0.0


def test_zero_thrust_vessel_coasts_to_rest(model):
    """Damping dissipates: the energy with sym(M) falls and the vessel stops."""
    x = (0.0, 0.0, 0.3, 1.0, 0.3, 0.05)
    energies = []
    for _ in range(600):  # 600 s in 1 s chunks
        energies.append(kinetic_energy(model, np.array(x[3:])))
        x = integrate(model, x, (0.0, 0.0, 0.0), 1.0, 0.05)
    energies = np.array(energies)
    assert energies[-1] < 1e-4 * energies[0]
    # M is not symmetric for milliAmpere, so sym(M) energy is not an exact Lyapunov function;
    # sampled once a second it still never rises
    assert np.all(np.diff(energies) <= 1e-12 * energies[0])
    assert math.hypot(x[3], x[4]) < 1e-2 and abs(x[5]) < 1e-3


def test_physics_step_is_converged(model):
    """0.05 s RK4 (the shipped physics step) against 0.001 s: under 1e-5 m after 100 s at high thrust."""
    f = model.limits.f_max_n
    x0 = (0.0, 0.0, 0.3, 0.5, 0.1, 0.05)
    tau = (1.6 * f, 0.6 * f, 0.4 * f)
    ref = np.array(integrate(model, x0, tau, 100.0, 0.001))
    coarse = np.array(integrate(model, x0, tau, 100.0, 0.05))
    assert math.hypot(*(coarse[:2] - ref[:2])) < 1e-5
    assert abs(coarse[2] - ref[2]) < 1e-6


def test_integrate_rejects_a_step_that_does_not_divide(model):
    with pytest.raises(ValueError, match="does not divide"):
        integrate(model, (0.0,) * 6, (0.0, 0.0, 0.0), 0.1, 0.03)


def test_data_files_mark_substitutes():
    assert load_vessel("milliampere").substitutes == ()
    csad = load_vessel("csad")
    assert "damping.N_r" in csad.substitutes and "damping.Y_vvv" in csad.substitutes
    # the handbook's added masses add mass: M = M_RB + M_A
    np.testing.assert_allclose(np.diag(csad.model.M), [127.92 + 3.262, 127.92 + 28.89, 61.967 + 13.98])


def test_steady_external_force_gives_the_terminal_drift_speed():
    """A hull heading north with no thrust under a steady northward force F drifts at the
    speed where surge damping balances it: d11(u) u = F."""
    model = load_vessel("milliampere").model
    F = 50.0
    x = integrate(model, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 600.0, 0.05, external_ned_n=(F, 0.0))
    d = model.damping
    speed = x[3]
    assert (-d.X_u - d.X_uu * speed - d.X_uuu * speed**2) * speed == pytest.approx(F, rel=1e-6)
    assert abs(x[1]) < 1e-9 and abs(x[2]) < 1e-12  # no sideways drift, no turn
    # a force towards east on a hull heading north pushes it to starboard (east): sway
    y = integrate(model, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 10.0, 0.05, external_ned_n=(0.0, F))
    assert y[1] > 0.0 and y[4] > 0.0
