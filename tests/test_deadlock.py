"""Deadlock resolution: the bias, its frame, the yield and the back-off, with numbers."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest
from helpers import SHIPPED, braking_config

from bridge.config import ConfigError
from fleet.scenario import scenario_from_mapping
from vehicle_agent.core.control import nonlinear_pid, pid_gains
from vehicle_agent.core.deadlock import BiasFrame, DeadlockResolution, deadlock_terms
from vehicle_agent.vessel_spec import load_vessel

D_MIN = 15.0
PARAMS = DeadlockResolution(True, 0.1, 100.0, 0.05, BiasFrame.GOAL, 1.5)


def test_bias_is_starboard_of_the_course_it_is_given_and_ramps_with_distance():
    peer = np.array([[57.5, 0.0, 0.0, 0.0]])  # dead ahead on a northbound course, half-way into range
    bias, weight, ahead, push = deadlock_terms(PARAMS, D_MIN, np.zeros(2), 0.0, peer)
    assert weight == pytest.approx((100 - 57.5) / (100 - 15))
    assert bias == pytest.approx([0.0, 0.1 * weight])  # east: starboard of north
    np.testing.assert_allclose(ahead, [[1.0, 0.0]])
    assert push == pytest.approx([0.0, 0.0])  # beyond the clearance
    # on a course of 100 degrees the same vessel is abaft the beam to port: nothing acts
    bias, weight, ahead, _ = deadlock_terms(PARAMS, D_MIN, np.zeros(2), math.radians(100), peer)
    assert weight == 0.0 and not bias.any() and len(ahead) == 0


def test_bias_fades_over_the_last_d_min_to_the_goal():
    peer = np.array([[20.0, 0.0, 0.0, 0.0]])
    full = deadlock_terms(PARAMS, D_MIN, np.zeros(2), 0.0, peer)
    near_goal = deadlock_terms(PARAMS, D_MIN, np.zeros(2), 0.0, peer, to_goal_m=0.25 * D_MIN)
    assert near_goal[1] == pytest.approx(0.25 * full[1])
    assert near_goal[3] == pytest.approx(0.25 * full[3])


@pytest.mark.parametrize(("distance", "expected"), [(15.0, 0.1), (18.75, 0.05), (22.5, 0.0), (30.0, 0.0)])
def test_back_off_is_two_yields_at_d_min_and_nothing_at_the_clearance(distance, expected):
    peer = np.array([[distance, 0.0, 0.0, 0.0]])
    push = deadlock_terms(PARAMS, D_MIN, np.zeros(2), 0.0, peer)[3]
    assert push == pytest.approx([-expected, 0.0])


@pytest.mark.parametrize(("distance", "cancelled"), [(15.0, 1.0), (18.75, 0.5), (22.5, 0.0), (40.0, 0.0)])
def test_bias_does_not_press_the_vessel_into_a_neighbour_on_its_starboard_bow(distance, cancelled):
    """Within the clearance the bias's component towards a neighbour ahead is taken out, in
    proportion to how close it is (all of it at d_min), on top of the back-off; the bias itself,
    whose length carries the weight, is unchanged."""
    n = np.array([math.cos(math.radians(45)), math.sin(math.radians(45))])  # 45 degrees to starboard
    peer = np.array([[*(distance * n), 0.0, 0.0]])
    bias, weight, _, push = deadlock_terms(PARAMS, D_MIN, np.zeros(2), 0.0, peer)
    assert bias == pytest.approx([0.0, 0.1 * weight])
    close = (22.5 - distance) / 7.5 if distance < 22.5 else 0.0
    back_off = -2 * 0.05 * close * n
    np.testing.assert_allclose(push, back_off - cancelled * (bias @ n) * n, atol=1e-15)
    # towards the neighbour, bias and push together leave the bias's part that is not cancelled
    assert (bias + push) @ n == pytest.approx((1 - cancelled) * (bias @ n) - 2 * 0.05 * close)


def test_a_neighbour_to_port_keeps_the_whole_bias():
    n = np.array([math.cos(math.radians(-45)), math.sin(math.radians(-45))])  # port bow: the bias points away
    peer = np.array([[*(16.0 * n), 0.0, 0.0]])
    bias, _, _, push = deadlock_terms(PARAMS, D_MIN, np.zeros(2), 0.0, peer)
    assert bias @ n < 0.0  # the bias already points away from it: nothing is taken out
    close = (22.5 - 16.0) / 7.5
    np.testing.assert_allclose(push, -2 * 0.05 * close * n, atol=1e-15)


def test_goal_frame_measures_ahead_from_the_goal_not_the_bow():
    """A DP vessel heading east whose goal is north, a vessel on the way: the controller passes the
    bearing to the goal in the goal frame, so the bias is across the way (east), never backwards."""
    from vehicle_agent.core.controller import VesselController

    spec = load_vessel("csad")
    goal = np.array([10.0, 0.0, math.pi / 2])
    peer = np.array([[4.0, 0.0, 0.0, 0.0]])
    biases = {}
    for frame in BiasFrame:
        deadlock = DeadlockResolution(True, 0.02, 20.0, 0.01, frame)
        cfg = braking_config(spec, deadlock=deadlock)
        controller = VesselController(cfg, goal, 1)
        x = np.array([0.0, 0.0, math.pi / 2, 0.0, 0.0, 0.0])
        _, out = controller.step(controller.initial_state(x), x, peer)
        biases[frame] = out.accel_bias_ned[:2]
    assert biases[BiasFrame.GOAL][1] > 0 and abs(biases[BiasFrame.GOAL][0]) < 1e-12  # east, across the way
    assert biases[BiasFrame.BOW][0] < 0  # starboard of an eastbound bow is south: away from the goal


def test_yield_scales_the_pid_demand_and_never_reverses_it():
    spec = load_vessel("milliampere")
    m = spec.model
    gains = pid_gains(spec.pid)
    eta = np.zeros(3)
    nu = np.zeros(3)
    eta_d = np.array([-100.0, -30.0, 0.0])  # far behind: a large demand towards south-south-west
    zero = np.zeros(3)
    directions = np.array([[-1.0, 0.0], [-math.sqrt(0.5), -math.sqrt(0.5)]])
    free = nonlinear_pid(m, gains, eta, nu, eta_d, zero, zero, zero)
    held = nonlinear_pid(m, gains, eta, nu, eta_d, zero, zero, zero, accel_limit_m_s2=0.1, limit_along=directions)
    a_free = np.linalg.solve(m.M, free)[:2]  # at rest, heading north: tau = M a
    a_held = np.linalg.solve(m.M, held)[:2]
    assert max(directions @ a_held) == pytest.approx(0.1)
    # the same direction, shorter: a scaled demand cannot turn into a push backwards
    assert a_held / np.linalg.norm(a_held) == pytest.approx(a_free / np.linalg.norm(a_free))


def _scenario(deadlock: dict) -> dict:
    """The shipped head-on encounter with another [deadlock_resolution] table."""
    data = tomllib.loads((SHIPPED / "head-on-milliampere.toml").read_text())
    data["deadlock_resolution"] = deadlock
    return data


def test_config_names_the_frames_and_the_clearance_needs_the_yield():
    ok = scenario_from_mapping(_scenario({"frame": "goal", "yield_accel_m_s2": 0.05, "clearance_d_min": 1.5}), "t")
    assert ok.deadlock_resolution.frame is BiasFrame.GOAL
    with pytest.raises(ConfigError, match="bow, goal"):
        scenario_from_mapping(_scenario({"frame": "stern"}), "t")
    with pytest.raises(ConfigError, match="needs yield_accel_m_s2"):
        scenario_from_mapping(_scenario({"clearance_d_min": 1.5}), "t")
