"""The compiled kernels (vehicle_agent/core/kernels.py) compute what their readable forms do.

Each kernel is checked against the numpy or float form it replaced, on random draws of every
branch it has (stale and uncontrolled peers, a peer on top of the own vessel, rows that vanish,
thrust at its limits, a non-finite iterate). The kernels sum in their own order, so they agree
to rounding: 1e-12 relative, against the 1e-16 a reordered sum moves a result by.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import braking_config

from vehicle_agent.core import kernels
from vehicle_agent.core.barrier import BarrierParams, OwnAcceleration, barrier_constraint_rows
from vehicle_agent.core.braking import (
    EVASION_RATE_PER_S,
    BrakingEnvelope,
    braking_constraint_rows,
    evasion_constraint_rows,
)
from vehicle_agent.vessel_spec import VESSEL_NAMES, load_vessel
from vessel_models.model import hydrodynamic_force, thrust_map, thrust_map_and_jacobian

ENV = BrakingEnvelope(
    decel_m_s2=0.17,
    reaction_s=1.0,
    reaction_accel_m_s2=0.44,
    load_accel_m_s2=0.02,
    thrust_decay_s=0.2,
    evasion_accel_m_s2=0.3,
    pursuit_accel_m_s2=0.1,
)
PARAMS = BarrierParams(d_min_m=15.0, k_v_s=15.0, gamma_per_s=0.1)
RTOL, ATOL = 1e-12, 1e-13


def _close(got, want, what=""):
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    assert got.shape == want.shape, what
    scale = max(1.0, float(np.max(np.abs(want), initial=0.0)))
    assert np.allclose(got, want, rtol=RTOL, atol=ATOL * scale), (what, float(np.max(np.abs(got - want))))


@pytest.mark.parametrize("n", [0, 1, 3, 8])
def test_braking_and_evasion_rows_in_one_pass_are_the_readable_rows(n):
    rng = np.random.default_rng(20 + n)
    consts = kernels.envelope_constants(ENV)
    for _ in range(300):
        own_pos = rng.normal(size=2) * 40.0
        own_vel = rng.normal(size=2) * rng.choice([0.0, 0.05, 1.5])
        peers = np.column_stack((own_pos + rng.normal(size=(n, 2)) * 40.0, rng.normal(size=(n, 2))))
        if n and rng.random() < 0.2:
            peers[0, :2] = own_pos  # on top of the own vessel: the fallback directions
            peers[0, 2:] = 0.0
        K = int(rng.choice([4, 12]))
        accel = OwnAcceleration(free=rng.normal(size=2) * 0.05, gain=rng.normal(size=(2, K)) * 1e-3)
        share = np.where(rng.random(n) < 0.4, 1.0, 0.5)
        ages = None if rng.random() < 0.5 else rng.uniform(-0.05, 2.0, size=n)
        bound = float(rng.choice([0.0, 0.05]))
        got = kernels.braking_rows(
            *own_pos,
            *own_vel,
            accel.free,
            accel.gain,
            peers,
            share,
            np.zeros(0) if ages is None else ages,
            ages is not None,
            bound,
            consts,
            PARAMS.d_min_m,
            PARAMS.gamma_per_s,
            EVASION_RATE_PER_S,
        )
        braking = braking_constraint_rows(PARAMS, ENV, own_pos, own_vel, accel, peers, share, ages)
        evasion = evasion_constraint_rows(PARAMS, ENV, own_pos, own_vel, accel, peers, ages, bound)
        alone = share >= 1.0
        fields = ("h", "h_dot_free", "lower", "distance_m", "coefficients", "accel_coefficients")
        for value, field in zip(got, fields, strict=True):
            a, b = getattr(evasion, field), getattr(braking, field)
            want = np.where(alone if a.ndim == 1 else alone[:, None], a, b)
            _close(value, want, field)


@pytest.mark.parametrize("n", [1, 3, 8])
def test_paper_rows_are_the_readable_rows(n):
    """(The allocation asks for rows only when there are neighbours.) A peer on top of the own
    vessel divides the range's curvature term by d_safe = 1e-9 m: there the two forms agree to
    the rounding of |p_dot|^2 - d_dot^2 times 1e9, and h_dot and the bound are held to 1e-6."""
    rng = np.random.default_rng(40 + n)
    fields = ("h", "h_dot_free", "lower", "distance_m", "coefficients", "accel_coefficients")
    for _ in range(300):
        own_pos = rng.normal(size=2) * 40.0
        own_vel = rng.normal(size=2) * rng.choice([0.0, 0.05, 1.5])
        peers = np.column_stack((own_pos + rng.normal(size=(n, 2)) * 40.0, rng.normal(size=(n, 2))))
        if n and rng.random() < 0.2:
            peers[0, :2] = own_pos  # on top of the own vessel: along the relative velocity, or north
            if rng.random() < 0.5:
                peers[0, 2:] = own_vel
        K = int(rng.choice([4, 12]))
        accel = OwnAcceleration(free=rng.normal(size=2) * 0.05, gain=rng.normal(size=(2, K)) * 1e-3)
        share = None if rng.random() < 0.5 else np.where(rng.random(n) < 0.5, 1.0, 0.5)
        ages = None if rng.random() < 0.5 else rng.uniform(-0.05, 2.0, size=n)
        bound = float(rng.choice([0.0, 0.05]))
        got = kernels.paper_rows(
            *own_pos,
            *own_vel,
            accel.free,
            accel.gain,
            peers,
            np.zeros(0) if share is None else share,
            share is not None,
            np.zeros(0) if ages is None else ages,
            ages is not None,
            bound,
            PARAMS.d_min_m,
            PARAMS.k_v_s,
            PARAMS.gamma_per_s,
        )
        want = barrier_constraint_rows(PARAMS, own_pos, own_vel, accel, peers, share, ages, bound)
        degenerate = float(np.hypot(*(own_pos - peers[0, :2]))) < 1e-9
        for value, field in zip(got, fields, strict=True):
            if degenerate and field in ("h_dot_free", "lower"):
                assert np.allclose(value, getattr(want, field), rtol=0.0, atol=1e-6), field
            else:
                _close(value, getattr(want, field), field)


def _linearise_reference(B, b_lin, tau_d, u0, Q, R, R_abs, floor, c, coefficients, lower, priority):
    """The objective and rows in scaled units as Allocator._linearise wrote them in numpy."""
    H = B.T @ np.diag(Q) @ B + np.diag(R)
    g = B.T @ (Q * (b_lin - tau_d)) + R_abs * u0
    S = 1.0 / np.sqrt(2.0 * c * np.maximum(np.diagonal(H), floor))
    P = 2.0 * c * (S[:, None] * H * S[None, :])
    q = 2.0 * c * S * g
    cx = coefficients * S
    norms = np.sqrt((cx * cx).sum(axis=1))
    norms[norms <= 1e-12] = 1.0
    norms = norms / priority
    return S, P, q, np.linalg.norm(q), float(np.vdot(P, P)), cx / norms[:, None], lower / norms, norms


@pytest.mark.parametrize("vessel", VESSEL_NAMES)
def test_linearised_objective_rows_and_boxes_are_the_numpy_forms(vessel):
    model = load_vessel(vessel).model
    lim = model.limits
    k = model.n_thrusters
    K = 2 * k
    rng = np.random.default_rng(5)
    Q, R_abs = np.array((1.0, 2.0, 30.0)), np.concatenate((np.full(k, 1e-3), np.zeros(k)))
    R = R_abs + np.concatenate((np.zeros(k), np.full(k, 0.5)))
    floor = np.concatenate((np.zeros(k), np.full(k, 4.0)))
    rate = np.concatenate((np.full(k, lim.delta_f_max_n), np.full(k, lim.delta_alpha_max_rad)))
    for _ in range(200):
        n = int(rng.integers(0, 6))
        u0 = np.concatenate((rng.uniform(lim.f_min_n, lim.f_max_n, k), rng.uniform(-math.pi, math.pi, k)))
        if rng.random() < 0.2:
            u0[:k] = 0.0  # no thrust: the azimuths' curvature is the floor
        b0, B0 = thrust_map_and_jacobian(model, u0)
        tau_d = rng.normal(size=3) * 50.0
        coefficients = rng.normal(size=(n, K)) * 1e-3
        if n and rng.random() < 0.2:
            coefficients[0] = 0.0  # a row with no authority keeps its bound, unscaled
        lower = rng.normal(size=n)
        priority = np.where(rng.random(n) < 0.3, 10.0, 1.0)
        args = (B0, b0, tau_d, u0, Q, R, R_abs, floor, 1.0 / lim.delta_f_max_n**2, coefficients, lower, priority)
        got = kernels.linearise(*args)
        want = _linearise_reference(*args)
        for g, w, what in zip(got, want, ("S", "P", "q", "|q|", "|P|^2", "cx", "lower", "norms"), strict=True):
            _close(g, w, what)
        S, _, _, q_norm, P_square, cx, _, _ = got
        f0 = np.clip(u0[:k], lim.f_min_n, lim.f_max_n)
        low, high, worst, weight = kernels.boxes(
            S, f0, rate, k, lim.f_min_n, lim.f_max_n, cx, q_norm, P_square, 10.0, 3.0
        )
        want_low = np.concatenate((np.maximum(-rate[:k], lim.f_min_n - f0), -rate[k:])) / S
        want_high = np.concatenate((np.minimum(rate[:k], lim.f_max_n - f0), rate[k:])) / S
        _close(low, want_low, "low")
        _close(high, want_high, "high")
        _close(worst, np.minimum(cx * want_low, cx * want_high).sum(axis=1), "worst")
        reach = np.maximum(-want_low, want_high)
        _close(weight, max(10.0, 3.0 * (q_norm + math.sqrt(P_square * float(reach @ reach)))), "weight")


@pytest.mark.parametrize("vessel", VESSEL_NAMES)
def test_thrust_map_jacobian_and_own_acceleration_are_the_matrix_forms(vessel):
    model = load_vessel(vessel).model
    k = model.n_thrusters
    lx, ly = model.thruster_x, model.thruster_y
    rng = np.random.default_rng(9)
    for _ in range(100):
        u = np.concatenate((rng.normal(size=k) * 100.0, rng.uniform(-4.0, 4.0, k)))
        f, a = u[:k], u[k:]
        c, s = np.cos(a), np.sin(a)
        columns = np.vstack((c, s, lx * s - ly * c))
        b, B = kernels.thrust(u, lx, ly, True)
        _close(b, columns @ f, "b")
        _close(b, thrust_map(model, u), "thrust_map")
        _close(B, thrust_map_and_jacobian(model, u)[1], "thrust_map_and_jacobian")
        _close(kernels.thrust(u, lx, ly, False)[0], b, "b without the Jacobian")
        _close(B[:, :k], columns, "force columns")
        _close(B[:, k:], np.vstack((-f * s, f * c, f * (lx * c + ly * s))), "azimuth columns")
        x = np.concatenate((rng.normal(size=2) * 50.0, rng.uniform(-4.0, 4.0, 1), rng.normal(size=3) * 0.5))
        hydro = np.array(hydrodynamic_force(model, *x[3:]))
        free, gain, RM = kernels.own_acceleration(*x[2:], model.M_inv, b, hydro, B)
        yaw, nu = x[2], x[3:]
        R2 = np.array(((math.cos(yaw), -math.sin(yaw)), (math.sin(yaw), math.cos(yaw))))
        rotation_rate = R2 @ np.array((-nu[2] * nu[1], nu[2] * nu[0]))  # d/dt R2 applied to nu[:2]
        _close(RM, R2 @ model.M_inv[:2], "RM")
        _close(free, R2 @ (model.M_inv @ (b - hydro))[:2] + rotation_rate, "free")
        _close(gain, R2 @ model.M_inv[:2] @ B, "gain")


def test_clip_step_keeps_the_rate_and_thrust_limits_and_refuses_a_non_finite_iterate():
    k, K = 2, 4
    S = np.array((2.0, 2.0, 0.5, 0.5))
    rate = np.array((10.0, 10.0, 0.1, 0.1))
    u0 = np.array((495.0, -10.0, 3.0, -3.0))
    du, finite = kernels.clip_step(np.array((100.0, -2.0, 1.0, -0.1)), S, rate, u0, k, -400.0, 500.0)
    assert finite
    # thrust 1: +10 by rate, then 500 by its limit; thrust 2: -4; azimuths: 0.1 by rate, -0.05
    _close(du, (5.0, -4.0, 0.1, -0.05))
    x = np.array((1.0, np.nan, 0.0, 0.0))
    assert not kernels.clip_step(x, S, rate, u0, k, -400.0, 500.0)[1]
    assert K == len(du)


def test_exact_objective_is_the_weighted_sum_of_squares():
    rng = np.random.default_rng(2)
    for _ in range(50):
        u0, du, b1, tau_d = rng.normal(size=6), rng.normal(size=6), rng.normal(size=3), rng.normal(size=3)
        Q, R_abs, R_rel = rng.uniform(0, 3, 3), rng.uniform(0, 1, 6), rng.uniform(0, 1, 6)
        err, u = b1 - tau_d, u0 + du
        want = err @ (Q * err) + (R_abs * u) @ u + (R_rel * du) @ du
        _close(kernels.exact_objective(u0, b1, tau_d, du, True, Q, R_abs, R_rel), want)
        _close(kernels.exact_objective(u0, b1, tau_d, du, False, Q, R_abs, R_rel), err @ (Q * err) + (R_abs * u0) @ u0)


def test_warming_up_the_kernels_changes_nothing_a_controller_decides():
    """VesselController.warm_up steps a twin: the controller's own QP workspaces (their warm
    duals) and state are untouched, so twenty ticks with and without it are the same bits."""
    from plant.hull import Hull
    from vehicle_agent.core.controller import VesselController

    spec = load_vessel("milliampere")
    cfg = braking_config(spec)
    peers = np.array(((40.0, 4.0, -1.0, 0.0), (20.0, -30.0, 0.0, 1.0)))
    runs = []
    for warm in (False, True):
        ctl = VesselController(cfg, np.array((200.0, 0.0, 0.0)), max_neighbours=2)
        if warm:
            ctl.warm_up()
        x0 = np.array((0.0, 0.0, 0.0, 1.0, 0.0, 0.0))
        hull, state, commands = Hull(spec.model, x0, 0.1, 0.05), ctl.initial_state(x0), []
        for _ in range(20):
            state, out = ctl.step(state, np.array(hull.x), peers, np.array((True, False)))
            commands.append(out.u)
            hull.apply(out.u)
            hull.advance()
        runs.append(np.array(commands))
    assert np.array_equal(runs[0], runs[1])
    assert np.abs(runs[0]).max() > 0.0


@pytest.mark.parametrize("vessel", VESSEL_NAMES)
def test_control_terms_are_the_python_controller_functions_to_the_bit(vessel):
    """kernels.control_terms against control.py's reference_acceleration, nonlinear_pid,
    reference_step and integral_step and the model's hydrodynamic_force, compared with ==:
    random poses, setpoints (yaw errors across the wrap), integrals at their bounds, biases and
    acceleration limits with and without directions."""
    from vehicle_agent.core.control import (
        PidParams,
        ReferenceState,
        integral_step,
        make_reference_filter,
        nonlinear_pid,
        pid_gains,
        pose_error,
        reference_acceleration,
        reference_step,
    )

    model = load_vessel(vessel).model
    params = PidParams(omega_bw=(0.3, 0.3, 0.4), zeta=(1.0, 1.0, 1.0), integral_factor=0.1)
    gains = pid_gains(params)
    filt = make_reference_filter(gains, params, 0.1)
    dof, bounds = np.array(filt._dof), np.array(gains._bounds)
    rows, hyd = np.array(gains._arrays), kernels.hydro_constants(model)
    rng = np.random.default_rng(11)
    for i in range(500):
        eta = rng.normal(size=3) * (50.0, 50.0, 3.0)
        nu = rng.normal(size=3) * (1.5, 0.5, 0.2)
        ref = ReferenceState(eta_d=rng.normal(size=3) * (50.0, 50.0, 3.0), eta_d_dot=rng.normal(size=3) * 0.5)
        goal = rng.normal(size=3) * (80.0, 80.0, 3.0)
        integral = rng.normal(size=3) * gains.integral_max * (10.0 if i % 3 == 0 else 0.5)
        bias = np.r_[rng.normal(size=2) * 0.05, 0.0]
        limit, along = (0.02, rng.normal(size=(2, 2))) if i % 2 else (math.inf, np.zeros((0, 2)))
        got = kernels.control_terms(
            eta, nu, ref.eta_d, ref.eta_d_dot, goal, integral, dof, bounds, 0.1, rows, bias, limit, along, model.M, hyd
        )
        hydro = np.array(hydrodynamic_force(model, *nu.tolist()))
        ddot = reference_acceleration(filt, ref, goal)
        tau = nonlinear_pid(model, gains, eta, nu, ref.eta_d, ref.eta_d_dot, ddot, integral, bias, hydro, limit, along)
        nxt = reference_step(filt, ref, goal)
        z = integral_step(gains, integral, pose_error(eta, ref.eta_d), 0.1)
        want = np.concatenate((tau, hydro, nxt.eta_d, nxt.eta_d_dot, z))
        assert np.array_equal(got, want), (i, np.abs(got - want).max())


@pytest.mark.parametrize("vessel", VESSEL_NAMES)
def test_the_fused_start_of_a_braking_tick_gives_the_kernels_own_results(vessel, monkeypatch):
    """allocation.FUSED_FRONT: two allocators, one starting each tick with kernels.braking_front
    (which writes into buffers it reuses), one with the kernels one by one, given the same 150
    ticks (neighbours near and far, some that avoid nobody, ages or none, a non-finite input):
    every output the same to the bit, tick after tick."""
    from vehicle_agent.core import allocation
    from vehicle_agent.core.allocation import Allocator
    from vehicle_agent.core.braking import braking_envelope

    spec = load_vessel(vessel)
    cfg = braking_config(spec)
    model = spec.model
    env = braking_envelope(model, cfg.control_period_s, cfg.load_reserve_fraction)
    monkeypatch.setattr(allocation, "FUSED_FRONT", True)
    fused = Allocator(model, cfg.algorithm, cfg.weights, 3)
    monkeypatch.setattr(allocation, "FUSED_FRONT", False)
    plain = Allocator(model, cfg.algorithm, cfg.weights, 3)
    k = model.n_thrusters
    rng = np.random.default_rng(5)
    u = {id(fused): np.zeros(2 * k), id(plain): np.zeros(2 * k)}
    for tick in range(150):
        n = int(rng.integers(1, 4))
        x = np.r_[rng.normal(size=2) * 5.0, rng.uniform(-3, 3), rng.normal(size=3) * (0.8, 0.2, 0.05)]
        peers = np.column_stack((x[:2] + rng.normal(size=(n, 2)) * 25.0, rng.normal(size=(n, 2))))
        tau_d = rng.normal(size=3) * model.limits.f_max_n * 0.5
        share = np.where(rng.random(n) < 0.3, 1.0, 0.5)
        ages = rng.uniform(0.0, 1.0, size=n) if tick % 3 == 0 else None
        if tick == 77:
            tau_d[1] = np.nan  # an invalid input holds the command on both paths
        results = []
        for allocator in (fused, plain):
            monkeypatch.setattr(allocation, "FUSED_FRONT", allocator is fused)
            r = allocator.solve(
                u[id(allocator)], tau_d, x, peers, cfg.barrier, share=share, ages=ages, accel_bound_m_s2=0.05,
                braking=env,
            )  # fmt: skip
            u[id(allocator)] = r.u
            results.append(r)
        a, b = results
        assert a.status == b.status and a.iterations == b.iterations, tick
        for field in ("u", "delta_u", "h", "active", "slack"):
            assert np.array_equal(getattr(a, field), getattr(b, field), equal_nan=True), (tick, field)


_UNWARMED_PROBE = """
import sys
from dataclasses import replace
from fleet.options import RunOptions, resolve
from fleet.scenario import goal_pose, load_scenario
from fleet.sim import simulate
from vehicle_agent.core import corrections, kernels
from vessel_models import blas
from vehicle_agent.core.controller import VesselController

rows, uncontrolled, silent = sys.argv[1], sys.argv[2] == "1", sys.argv[3]
if silent:  # the silence study's case: vessel 2 silent from 20 s to 50 s, braking or following
    from fleet.studies import silence

    scenario = silence.scenario_for(silence.Case("milliampere", silent, 20.0, 30.0))
else:
    scenario = load_scenario("crossing-milliampere")
options = RunOptions(barrier_rows=rows, uncontrolled=(scenario.ids[3],) if uncontrolled else ())
run = resolve(scenario, options)
for vessel in run.scenario.vessels:  # each agent warms its own controller
    VesselController(run.controller_config(vessel.id), goal_pose(vessel), max_neighbours=3).warm_up()
compiled = [(m, n) for m in (kernels, corrections, blas) for n in dir(m) if hasattr(getattr(m, n), "signatures")]
warmed = {(m, n): set(getattr(m, n).signatures) for m, n in compiled}
simulate(replace(scenario, duration_s=60.0), options)
for m, n in compiled:
    for signature in set(getattr(m, n).signatures) - warmed[m, n]:
        print(m.__name__, n, signature)
"""


@pytest.mark.process
@pytest.mark.parametrize(
    ("rows", "uncontrolled", "silent"),
    [(rows, unc, "") for rows in ("paper", "shared", "braking") for unc in (False, True)]
    + [("braking", False, "brake"), ("braking", False, "follow")],
)
def test_warm_up_loads_every_kernel_signature_a_run_uses(rows, uncontrolled, silent):
    """In a fresh interpreter, the vessels' VesselController.warm_up (what each agent runs
    before the fleet starts) load every kernel signature a 60 s crossing then calls: every row
    variant, with every vessel controlled and with one uncontrolled, and the silence study's
    vessel falling silent (its neighbours keep clear of disks; braking, it stops). None may be
    compiled mid-run. An
    unwarmed signature (the workspace without rows, before warm_up stepped a twin against
    far-away neighbours) was compiled in the first tick that needed it, by every agent of a
    fleet's first run on a fresh cache at once."""
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _UNWARMED_PROBE, rows, "1" if uncontrolled else "0", silent],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    assert out.stdout.strip() == "", f"compiled during the run, not by warm_up:\n{out.stdout}"
