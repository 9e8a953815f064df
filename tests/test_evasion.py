"""The evasion rows against a vessel that avoids nobody (vehicle_agent/core/braking.py).

docs/design.md "Evasion rows" derives them; each claim is checked with numbers: the predicted
dh/dt is the true one, the row is feasible on its own (accelerating away at a_e plus the
pursuit bound meets it wherever h >= 0), h >= 0 means the evasion keeps d_min against a
pursuer within the bound, and the allocation ranks the row above braking rows.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_agent.core.allocation import Algorithm, AllocationStatus, Allocator
from vehicle_agent.core.barrier import BarrierParams, OwnAcceleration
from vehicle_agent.core.braking import (
    BrakingEnvelope,
    braking_envelope,
    evading_peers,
    evasion_constraint_rows,
    evasion_values,
)
from vehicle_agent.vessel_spec import load_vessel

ENV = BrakingEnvelope(
    decel_m_s2=0.17,
    reaction_s=1.0,
    reaction_accel_m_s2=0.44,
    load_accel_m_s2=0.02,
    thrust_decay_s=0.2,
    evasion_accel_m_s2=0.29,
    pursuit_accel_m_s2=0.15,
)
PARAMS = BarrierParams(d_min_m=15.0, k_v_s=15.0, gamma_per_s=0.1)


def _state(rng):
    p = rng.uniform(-60, 60, 2)
    while np.hypot(*p) < 18.0:
        p = rng.uniform(-60, 60, 2)
    return p, rng.uniform(-1.5, 1.5, 2), np.r_[0.0, 0.0, rng.uniform(-1.5, 1.5, 2)]


def test_predicted_h_dot_is_the_true_one():
    rng = np.random.default_rng(3)
    for _ in range(200):
        p, v, peer = _state(rng)
        free, gain, du = rng.normal(size=2) * 0.1, rng.normal(size=(2, 3)) * 0.01, rng.normal(size=3)
        rows = evasion_constraint_rows(PARAMS, ENV, p, v, OwnAcceleration(free=free, gain=gain), peer[None])
        a = free + gain @ du
        dt = 1e-6
        moved = peer.copy()
        moved[:2] += peer[2:] * dt  # the other vessel keeps its velocity
        h0 = evasion_values(PARAMS, ENV, p, v, peer[None])[0]
        h1 = evasion_values(PARAMS, ENV, p + v * dt + 0.5 * a * dt * dt, v + a * dt, moved[None])[0]
        assert rows.h[0] == pytest.approx(h0)
        assert (h1 - h0) / dt == pytest.approx(rows.h_dot_free[0] + rows.coefficients[0] @ du, rel=1e-4, abs=1e-6)


def test_getting_away_meets_the_row_wherever_h_is_not_negative():
    """n . a = a_e + pursuit + load (what the hull plans to deliver) meets the row on its own."""
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(4000):
        p, v, peer = _state(rng)
        h = evasion_values(PARAMS, ENV, p, v, peer[None])[0]
        if h < 0:
            continue
        n = p / np.hypot(*p)
        away = n * (ENV.evasion_m_s2 + ENV.pursuit_accel_m_s2 + ENV.load_accel_m_s2)
        rows = evasion_constraint_rows(PARAMS, ENV, p, v, OwnAcceleration(free=away, gain=np.zeros((2, 1))), peer[None])
        assert rows.lower[0] <= 1e-12  # coefficients @ du >= lower holds with du = 0
        checked += 1
    assert checked > 500


@pytest.mark.parametrize("seed", range(4))
def test_h_not_negative_means_the_evasion_keeps_d_min(seed):
    """From states with h >= 0: the thrusters do the worst for T (accelerate towards the other
    vessel at a_r), then the vessel accelerates away along the line of sight at its evasion
    acceleration while the other closes in at the pursuit bound. Loses at most a_r T^2 / 8."""
    rng = np.random.default_rng(seed)
    T, a_r = ENV.reaction_s, ENV.reaction_accel_m_s2
    own_accel = ENV.evasion_m_s2 + ENV.pursuit_accel_m_s2
    floor = PARAMS.d_min_m - a_r * T * T / 8 - 1e-6
    tested = 0
    while tested < 60:
        p, v, peer = _state(rng)
        h = evasion_values(PARAMS, ENV, p, v, peer[None])[0]
        if not 0.0 <= h < 0.3:  # the boundary is where it matters
            continue
        q, w = peer[:2].copy(), peer[2:].copy()
        dt, t, closest = 0.01, 0.0, math.inf
        while t < 200.0:
            rel = p - q
            n = rel / np.hypot(*rel)
            a = -a_r * n if t < T else own_accel * n
            b = ENV.pursuit_accel_m_s2 * n if t >= T else np.zeros(2)
            p, v = p + v * dt + 0.5 * a * dt * dt, v + a * dt
            q, w = q + w * dt + 0.5 * b * dt * dt, w + b * dt
            closest = min(closest, float(np.hypot(*(p - q))))
            if t > T and (p - q) @ (v - w) > 0:
                break
            t += dt
        assert closest >= floor - 0.02  # 0.02 m: the Euler steps
        tested += 1


def test_hull_evasion_constants():
    env = braking_envelope(load_vessel("milliampere").model, 0.1, 0.1)
    assert env.pursuit_accel_m_s2 > 0
    assert env.evasion_m_s2 > 0
    # what the hull is asked for at most stays within its worst-direction capacity
    capacity = (env.decel_m_s2 + env.load_accel_m_s2) / 0.5
    assert env.evasion_m_s2 + env.pursuit_accel_m_s2 + env.load_accel_m_s2 <= capacity + 1e-12
    with pytest.raises(ValueError, match="evasion"):
        BrakingEnvelope(0.1, 1.0, 0.4, 0.0, evasion_accel_m_s2=0.1, pursuit_accel_m_s2=0.1)


def test_the_evasion_row_outranks_a_braking_row_it_conflicts_with(monkeypatch):
    """A vessel between a controlled peer ahead and an uncontrolled one closing from astern: no
    command meets both rows, and the evasion row is relaxed less than it is at equal rank."""
    import vehicle_agent.core.allocation as allocation

    spec = load_vessel("milliampere")
    m = spec.model
    env = braking_envelope(m, 0.1, 0.1)
    k = m.n_thrusters
    u0 = np.r_[np.full(k, 100.0), np.zeros(k)]
    x = np.zeros(6)
    peers = np.array([[17.0, 0.0, 0.0, 0.0], [-22.0, 0.0, 1.0, 0.0]])  # parked ahead; closing from astern

    def solve():
        al = Allocator(m, Algorithm.MODIFIED, spec.weights, 2)
        return al.solve(u0, np.zeros(3), x, peers, spec.barrier, share=np.array([0.5, 1.0]), braking=env)

    ranked = solve()
    monkeypatch.setattr(allocation, "EVASION_PRIORITY", 1.0)
    equal = solve()
    assert ranked.status is AllocationStatus.RELAXED and equal.status is AllocationStatus.RELAXED
    assert ranked.slack[1] < 0.5 * equal.slack[1]
    assert ranked.slack[0] > equal.slack[0]


def test_a_peer_busy_evading_an_uncontrolled_vessel_is_taken_whole():
    """Peer 0 has the uncontrolled vessel (peer 2) closing on it from 25 m; peer 1 is far from
    it. The own vessel, at rest at the origin, takes peer 0 whole while it is inside its own
    evasion set against it, and keeps the braking row once it is not."""
    peers = np.array(
        [
            [40.0, 0.0, 0.0, 0.0],
            [-40.0, 0.0, 0.0, 0.0],
            [15.0 + 25.0, -25.0, 0.0, 1.2],
        ]
    )
    cooperative = np.array([True, True, False])
    still = np.zeros(2)
    busy = evading_peers(PARAMS, ENV, np.zeros(2), still, peers, cooperative)
    assert busy.tolist() == [True, False, False]
    assert not evading_peers(PARAMS, ENV, np.zeros(2), still, peers, np.array([True, True, True])).any()
    # heading for peer 0 at 2 m/s from 20 m: outside the evasion set against it
    assert evasion_values(PARAMS, ENV, np.array([20.0, 0.0]), np.array([2.0, 0.0]), peers[:1])[0] < 0
    assert not evading_peers(PARAMS, ENV, np.array([20.0, 0.0]), np.array([2.0, 0.0]), peers, cooperative).any()
