"""Nonlinear PID and reference filter against their linear closed forms."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from plant.dynamics import integrate
from vehicle_agent.core.control import (
    make_reference_filter,
    natural_frequency,
    nonlinear_pid,
    pid_gains,
    reference_acceleration,
    reference_start,
    reference_step,
)
from vehicle_agent.vessel_spec import VESSEL_NAMES, load_vessel


def test_bandwidth_relation_value_from_vessel_parameters():
    # vessel-parameters.md: zeta = 0.95, omega_b = 0.1 -> omega_n = 0.1445 rad/s
    assert natural_frequency(0.1, 0.95) == pytest.approx(0.1445, abs=5e-5)
    # zeta = 1/sqrt(2): the bandwidth equals the natural frequency
    assert natural_frequency(0.3, 1 / math.sqrt(2)) == pytest.approx(0.3, rel=1e-12)


def _second_order_response(e0: float, zeta: float, wn: float, t: np.ndarray) -> np.ndarray:
    """e'' + 2 zeta wn e' + wn^2 e = 0, e(0) = e0, e'(0) = 0, underdamped (zeta < 1)."""
    wd = wn * math.sqrt(1 - zeta**2)
    return e0 * np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta * wn / wd * np.sin(wd * t))


@pytest.mark.parametrize("vessel", VESSEL_NAMES)
def test_pid_without_saturation_follows_eq_27(vessel):
    """tau = tau_d applied directly (no thrust limits), K_i = 0: each DOF is the linear eq. (27).

    The controller runs every 0.01 s with the force held in between, so the closed loop is
    the sampled version of eq. (27); 0.5 % of the initial error bounds that difference.
    """
    spec = load_vessel(vessel)
    params = replace(spec.pid, integral_factor=0.0)
    gains = pid_gains(params)
    e0 = np.array([2.0, -1.5, 0.2])  # m, m, rad: the vessel starts off the setpoint
    eta_d = np.array([10.0, 5.0, 0.4])
    x = tuple(np.concatenate([eta_d + e0, np.zeros(3)]))
    dt, T = 0.01, 60.0
    times = np.arange(0.0, T, dt)
    errors = []
    for _ in times:
        errors.append(np.array(x[:3]) - eta_d)
        tau = nonlinear_pid(
            spec.model, gains, np.array(x[:3]), np.array(x[3:]), eta_d, np.zeros(3), np.zeros(3), np.zeros(3)
        )
        x = integrate(spec.model, x, tuple(tau), dt, dt)
    errors = np.array(errors)
    for dof in range(3):
        expected = _second_order_response(e0[dof], params.zeta[dof], gains.omega_n[dof], times)
        assert np.max(np.abs(errors[:, dof] - expected)) < 5e-3 * abs(e0[dof]), f"DOF {dof}"


def test_reference_filter_is_the_critically_damped_step_response():
    spec = load_vessel("milliampere")
    gains = pid_gains(spec.pid)
    filt = make_reference_filter(gains, spec.pid, 0.1)
    target = np.array([100.0, -40.0, 0.5])
    ref = reference_start(np.zeros(3))
    for k in range(1, 1501):
        ref = reference_step(filt, ref, target)
        t = 0.1 * k
        w = filt.omega
        exact = target * (1.0 - (1.0 + w * t) * np.exp(-w * t))  # discretised exactly: no tolerance beyond rounding
        np.testing.assert_allclose(ref.eta_d, exact, atol=1e-9)
    # omega_n / 5 with omega_n = 0.1445 rad/s: time constant of the filter about 35 s
    assert 1.0 / filt.omega[0] == pytest.approx(5 / 0.1445, rel=1e-3)


def test_reference_acceleration_is_the_filter_dynamics():
    spec = load_vessel("csad")
    gains = pid_gains(spec.pid)
    filt = make_reference_filter(gains, spec.pid, 0.001)
    target = np.array([3.0, 1.0, -0.3])
    ref = reference_step(filt, reference_start(np.zeros(3)), target)
    after = reference_step(filt, ref, target)
    fd = (after.eta_d_dot - ref.eta_d_dot) / 0.001
    np.testing.assert_allclose(reference_acceleration(filt, ref, target), fd, rtol=1e-3, atol=1e-9)
