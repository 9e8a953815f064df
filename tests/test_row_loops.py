"""The per-row loops of the braking rows give numpy's array form to the bit; the deadlock terms
(now a compiled kernel, vehicle_agent/core/kernels.py) give it to rounding.

Both were written first as operations on whole arrays of rows; with a few neighbours a loop over
floats costs a third of numpy's calls, and it keeps every operation of the array form in its
order (the distances and the matrix products stay numpy's). The array forms are kept here as the
reference, on random draws of every branch (stale peers, uncontrolled peers, fixed disks, a
peer on top of the own vessel, neighbours ahead, abeam and out of range). The braking rows'
loop is itself the reference of the compiled rows (tests/test_kernels.py).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_agent.core.barrier import BarrierParams, BarrierRows, OwnAcceleration
from vehicle_agent.core.braking import (
    _MIN_SEPARATION_M,
    BrakingEnvelope,
    _disks,
    braking_constraint_rows,
    obstacle_constraint_rows,
)
from vehicle_agent.core.deadlock import BiasFrame, DeadlockResolution, deadlock_terms

ENV = BrakingEnvelope(
    decel_m_s2=0.17, reaction_s=1.0, reaction_accel_m_s2=0.44, load_accel_m_s2=0.02, thrust_decay_s=0.2
)
PARAMS = BarrierParams(d_min_m=15.0, k_v_s=15.0, gamma_per_s=0.1)


def _array_rows(params, env, own_pos, own_vel, accel, peer_centre, peer_radius, share, peers):
    n = peers.shape[0]
    vx, vy = float(own_vel[0]), float(own_vel[1])
    a_b = env.decel_m_s2
    T = env.reaction_s
    linear0, at_rest = env.current_spreads
    s0 = float(np.hypot(vx, vy))
    s0_eps = float(np.hypot(s0, env.speed_smoothing_m_s))
    kappa0 = T / 2 + s0 / (4 * a_b)
    radius = s0_eps * linear0 + s0 * s0 / (4 * a_b) + at_rest
    diff = np.array((float(own_pos[0]) + vx * kappa0, float(own_pos[1]) + vy * kappa0)) - peer_centre
    gap = np.hypot(diff[:, 0], diff[:, 1])
    e = diff / np.maximum(gap, _MIN_SEPARATION_M)[:, None]
    if n and min(gap.tolist()) < _MIN_SEPARATION_M:
        e[gap < _MIN_SEPARATION_M] = np.array([1.0, 0.0])
    h = gap - radius - peer_radius - params.d_min_m
    own_motion = e @ own_vel
    along = own_motion / (4 * a_b * max(s0, _MIN_SEPARATION_M))
    radius_gain = (linear0 / s0_eps + 1 / (2 * a_b)) * own_vel
    k = kappa0 * e
    k += along[:, None] * own_vel[None, :]
    k -= radius_gain[None, :]
    reserve = env.load_accel_m_s2 * np.hypot(k[:, 0], k[:, 1])
    uncontrolled = share >= 1.0
    peer_motion = np.where(uncontrolled, -(e * peers[:, 2:4]).sum(axis=1), 0.0) if uncontrolled.any() else 0.0
    own_free = k @ accel.free
    lower = share * (-params.gamma_per_s * h) - peer_motion - own_motion - own_free + reserve
    distance = np.hypot(own_pos[0] - peers[:, 0], own_pos[1] - peers[:, 1])
    return BarrierRows(
        h=h,
        h_dot_free=own_motion + peer_motion + own_free,
        coefficients=k @ accel.gain,
        lower=lower,
        distance_m=distance,
        accel_coefficients=k,
    )


def _array_braking_rows(params, env, own_pos, own_vel, accel, peers, share, ages):
    n = peers.shape[0]
    share = np.ones(n) if share is None else share
    extra, peer_pos = 0.0, peers[:, :2]
    if ages is not None:
        extra = np.maximum(ages, 0.0)
        peer_pos = peer_pos - peers[:, 2:4] * extra[:, None]
    centre, radius = _disks(env, peer_pos, peers[:, 2:4], extra)[:2]  # the array form envelopes() uses
    return _array_rows(params, env, own_pos, own_vel, accel, centre, radius, share, peers)


def _array_deadlock(params, d_min_m, own_pos, course_rad, peers, to_goal_m):
    none = (np.zeros(2), 0.0, np.zeros((0, 2)), np.zeros(2))
    c, s = math.cos(course_rad), math.sin(course_rad)
    dn = peers[:, 0] - own_pos[0]
    de = peers[:, 1] - own_pos[1]
    d = np.hypot(dn, de)
    near = (d < params.range_m) & (dn * c + de * s > 0.0)
    if not near.any():
        return none
    span = max(params.range_m - d_min_m, 1e-9)
    fade = min(1.0, to_goal_m / d_min_m)
    weight = min(1.0, (params.range_m - float(d[near].min())) / span) * fade
    bias = weight * params.accel_m_s2 * np.array((-s, c))
    ahead = near & (d > 0)
    directions = np.stack((dn[ahead], de[ahead]), axis=1) / d[ahead, None]
    push = np.zeros(2)
    if params.clearance_d_min is not None:
        close = (params.clearance_d_min * d_min_m - d[ahead]) / ((params.clearance_d_min - 1) * d_min_m)
        close = np.minimum(np.maximum(close, 0.0), 1.0)
        push = -2.0 * params.yield_accel_m_s2 * fade * (close @ directions)
        toward = directions @ bias
        push -= (close * np.maximum(toward, 0.0)) @ directions
    return bias, weight, directions, push


def _draw(rng, n):
    own_pos = rng.normal(size=2) * 40.0
    own_vel = rng.normal(size=2) * rng.choice([0.0, 0.05, 1.5])  # at rest, creeping, under way
    peers = np.column_stack((own_pos + rng.normal(size=(n, 2)) * 40.0, rng.normal(size=(n, 2))))
    if n and rng.random() < 0.3:
        peers[0, :2] = own_pos + (own_vel * (ENV.reaction_s / 2 + math.hypot(*own_vel) / (4 * ENV.decel_m_s2)))
        peers[0, 2:] = 0.0  # its envelope's centre on the own envelope's: the fallback direction
    K = int(rng.choice([4, 12]))
    accel = OwnAcceleration(free=rng.normal(size=2) * 0.05, gain=rng.normal(size=(2, K)) * 1e-3)
    return own_pos, own_vel, peers, accel


def _same(a: BarrierRows, b: BarrierRows) -> None:
    for field in ("h", "h_dot_free", "coefficients", "lower", "distance_m", "accel_coefficients"):
        x, y = np.asarray(getattr(a, field)), np.asarray(getattr(b, field))
        assert x.shape == y.shape, field
        assert np.array_equal(x, y), (field, np.max(np.abs(x - y)))


@pytest.mark.parametrize("n", [0, 1, 3, 7, 15])
def test_braking_rows_equal_their_array_form_to_the_bit(n):
    rng = np.random.default_rng(100 + n)
    for _ in range(200):
        own_pos, own_vel, peers, accel = _draw(rng, n)
        share = rng.choice([None, "half", "mixed"])
        share = None if share is None else np.where(rng.random(n) < (0.0 if share == "half" else 0.4), 1.0, 0.5)
        ages = None if rng.random() < 0.5 else rng.uniform(-0.05, 2.0, size=n)  # a negative age counts as 0
        got = braking_constraint_rows(PARAMS, ENV, own_pos, own_vel, accel, peers, share, ages)
        _same(got, _array_braking_rows(PARAMS, ENV, own_pos, own_vel, accel, peers, share, ages))


def test_rows_against_fixed_disks_equal_their_array_form_to_the_bit():
    rng = np.random.default_rng(7)
    for _ in range(200):
        m = int(rng.integers(0, 4))
        own_pos, own_vel, _, accel = _draw(rng, 0)
        disks = np.column_stack((own_pos + rng.normal(size=(m, 2)) * 30.0, rng.uniform(0.0, 20.0, size=m)))
        still = np.column_stack((disks[:, :2], np.zeros((m, 2))))
        want = _array_rows(PARAMS, ENV, own_pos, own_vel, accel, disks[:, :2], disks[:, 2], np.ones(m), still)
        _same(obstacle_constraint_rows(PARAMS, ENV, own_pos, own_vel, accel, disks), want)


@pytest.mark.parametrize("clearance", [None, 1.5])
def test_deadlock_terms_equal_their_array_form_to_rounding(clearance):
    params = DeadlockResolution(True, 0.1, 100.0, 0.05 if clearance else None, BiasFrame.GOAL, clearance)
    rng = np.random.default_rng(3)
    hits = 0
    for _ in range(500):
        n = int(rng.integers(0, 9))
        own = rng.normal(size=2) * 30.0
        peers = np.column_stack((own + rng.normal(size=(n, 2)) * 60.0, rng.normal(size=(n, 2))))
        if n and rng.random() < 0.1:
            peers[0, :2] = own  # on top of the own vessel: no direction to it
        course, to_goal = rng.uniform(-math.pi, math.pi), rng.choice([math.inf, rng.uniform(0.0, 40.0)])
        got = deadlock_terms(params, 15.0, own, course, peers, to_goal)
        want = _array_deadlock(params, 15.0, own, course, peers, to_goal)
        hits += want[1] > 0.0
        for x, y in zip(got, want, strict=True):
            assert np.shape(x) == np.shape(y)
            assert np.allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-15)
    assert hits > 100  # the draws reach the branch with neighbours ahead, not only the early return
