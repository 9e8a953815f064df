"""The silent-peer rule (vehicle_agent/core/silence.py) and what carries it.

Checked with numbers: when a peer counts as lost and where the table carries it; the hold's
transitions (enter near a lost peer, leave when none is near or when it runs out, no second
hold in the same loss); a holding vessel brakes to rest within the braking envelope's stopping
distance and then keeps station; the fixed-disk rows' predicted dh/dt is the true one and the
backup meets them; a scenario's faults are checked; a coasting hull moves at its velocity.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import braking_config

from bridge.config import ConfigError
from bridge.vessel_state import VesselState
from fleet.scenario import Fault, load_scenario, scenario_from_mapping
from plant.hull import Hull
from vehicle_agent.core.barrier import BarrierParams, OwnAcceleration
from vehicle_agent.core.braking import braking_envelope, envelopes, obstacle_constraint_rows
from vehicle_agent.core.controller import VesselController
from vehicle_agent.core.silence import NOT_HOLDING, HoldState, SilencePolicy, lost_peers, near_lost, next_hold
from vehicle_agent.peers import PeerTable
from vehicle_agent.vessel_spec import load_vessel

POLICY = SilencePolicy(after_s=1.0, hold_range_m=90.0, hold_max_s=2.0)


def test_a_peer_is_lost_after_the_threshold_and_carried_at_its_velocity():
    table = PeerTable(ids=(2,), timeout_s=5.0, carry_after_s=1.0)
    table.add(VesselState(2, 0, 10.0, 5.0, -3.0, 1.0, 0.5), 10.0)
    _, rows, ages = table.snapshot(10.5)
    assert rows[0].tolist() == [5.0, -3.0, 1.0, 0.5]  # still heard: as received (the plain model)
    _, rows, ages = table.snapshot(18.0)  # past the table's own 5 s timeout, too
    assert ages[0] == pytest.approx(8.0)
    assert rows[0] == pytest.approx([5.0 + 8.0, -3.0 + 4.0, 1.0, 0.5])  # carried, velocity kept
    assert lost_peers(ages, 1, POLICY).tolist() == [True]
    assert lost_peers(np.array([0.9, 1.1]), 2, POLICY).tolist() == [False, True]
    assert not lost_peers(None, 2, POLICY).any()
    # without the rule: held still after the timeout, as before
    plain = PeerTable(ids=(2,), timeout_s=5.0)
    plain.add(VesselState(2, 0, 10.0, 5.0, -3.0, 1.0, 0.5), 10.0)
    assert plain.snapshot(18.0)[1][0].tolist() == [5.0, -3.0, 0.0, 0.0]


def test_near_counts_where_the_peer_is_carried_to_and_where_it_was_last_heard_of():
    # carried 100 m away at 10 m/s for 10 s: its last known position is 0 m from us
    peers = np.array([[100.0, 0.0, 10.0, 0.0]])
    assert near_lost(np.zeros(2), peers, np.array([10.0]), np.array([True]), 50.0)
    assert not near_lost(np.zeros(2), peers, np.array([10.0]), np.array([False]), 50.0)
    far = np.array([[100.0, 0.0, 0.0, 0.0]])
    assert not near_lost(np.zeros(2), far, np.array([10.0]), np.array([True]), 50.0)


def test_hold_transitions():
    period = 0.1
    hold = next_hold(NOT_HOLDING, near=True, any_lost=True, period_s=period, policy=POLICY)
    assert hold.holding and hold.ticks == 1
    for _ in range(19):
        hold = next_hold(hold, True, True, period, POLICY)
    assert hold.holding and hold.ticks == 20
    hold = next_hold(hold, True, True, period, POLICY)  # 2 s held: it runs out
    assert not hold.holding and hold.expired
    # no second hold while the same peer stays lost...
    assert not next_hold(hold, True, True, period, POLICY).holding
    # ...until every peer is heard again
    cleared = next_hold(hold, False, False, period, POLICY)
    assert not cleared.expired
    assert next_hold(cleared, True, True, period, POLICY).holding
    # leaving when nothing lost is near any more
    assert next_hold(HoldState(ticks=5), False, True, period, POLICY) == NOT_HOLDING


def _controller(policy=None):
    spec = load_vessel("milliampere")
    cfg = braking_config(spec, silence=policy or SilencePolicy())
    return spec, VesselController(cfg, np.array([500.0, 0.0, 0.0]), max_neighbours=1)


def test_a_vessel_near_a_lost_peer_brakes_to_rest_within_its_stopping_distance_and_keeps_station():
    spec, ctl = _controller(SilencePolicy(hold_max_s=300.0))
    env = braking_envelope(spec.model, 0.1, 0.1)
    x0 = np.array([0.0, 0.0, 0.0, 1.2, 0.0, 0.0])  # 1.2 m/s north, goal 500 m ahead
    hull = Hull(spec.model, x0, 0.1, 0.05)
    state = ctl.initial_state(x0)
    # a peer 60 m to the east, last heard 3 s ago, at rest: lost and within range (6 d_min = 90 m)
    peer = np.array([[0.0, 60.0, 0.0, 0.0]])
    reach = envelopes(env, x0[:2], x0[3:5][None] * np.array([[1.0, 1.0]]))
    stop_by = float(np.hypot(*(reach.centre[0] - x0[:2])) + reach.radius[0])
    path, holding = [], []
    for _ in range(1200):  # 120 s
        x = np.array(hull.x)
        state, out = ctl.step(state, x, peer, np.array([True]), np.array([3.0]))
        assert out.lost.tolist() == [True]
        holding.append(out.holding)
        hull.apply(out.u)
        hull.advance()
        path.append(x)
    path = np.array(path)
    assert all(holding)
    travelled = np.hypot(*(path[:, :2] - x0[:2]).T)
    assert travelled.max() <= stop_by  # never left its braking envelope
    speed = np.hypot(path[:, 3], path[:, 4])
    assert speed[-300:].max() < 0.05  # at rest for the last 30 s
    assert np.ptp(path[-300:, 0]) < 0.5 and np.ptp(path[-300:, 1]) < 0.5  # and kept station


def test_the_hold_runs_out_and_the_vessel_goes_on():
    _, ctl = _controller(SilencePolicy(hold_max_s=5.0))
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    state = ctl.initial_state(x)
    peer = np.array([[0.0, 60.0, 0.0, 0.0]])
    flags = []
    for _ in range(80):
        state, out = ctl.step(state, x, peer, np.array([True]), np.array([3.0]))
        flags.append(out.holding)
    assert all(flags[:50]) and not any(flags[51:])
    # heard again: the rule is quiet and the peer is a cooperative one
    state, out = ctl.step(state, x, peer, np.array([True]), np.array([0.1]))
    assert not out.holding and out.lost.tolist() == [False]


def test_fixed_disk_rows_predict_h_dot_and_the_backup_meets_them():
    spec = load_vessel("milliampere")
    env = braking_envelope(spec.model, 0.1, 0.1)
    params = BarrierParams(d_min_m=15.0, k_v_s=15.0, gamma_per_s=0.1)
    rng = np.random.default_rng(5)
    dt = 1e-6
    for _ in range(200):
        p, v = rng.uniform(-80, 80, 2), rng.uniform(-1.5, 1.5, 2)
        disks = np.array([[0.0, 0.0, 12.0], [40.0, -30.0, 5.0]])
        free, gain, du = rng.normal(size=2) * 0.1, rng.normal(size=(2, 3)) * 0.01, rng.normal(size=3)
        accel = OwnAcceleration(free=free, gain=gain)
        rows = obstacle_constraint_rows(params, env, p, v, accel, disks)
        a = free + gain @ du
        later = obstacle_constraint_rows(params, env, p + v * dt + 0.5 * a * dt * dt, v + a * dt, accel, disks)
        if np.abs(rows.h).min() < 1e-3:
            continue
        assert (later.h - rows.h) / dt == pytest.approx(rows.h_dot_free + rows.coefficients @ du, rel=1e-4, abs=1e-5)
        # braking along the own velocity at a_b plus the load meets every row where h >= 0
        s = math.hypot(*v)
        if s > env.speed_smoothing_m_s:
            k = rows.accel_coefficients
            brake = -(env.decel_m_s2 + env.load_accel_m_s2) * v / s
            own_motion = rows.h_dot_free - k @ free
            reserve = env.load_accel_m_s2 * np.hypot(k[:, 0], k[:, 1])
            ok = rows.h >= 0
            assert (own_motion + k @ brake - reserve >= -params.gamma_per_s * rows.h - 1e-9)[ok].all()


def test_faults_are_checked():
    base = {
        "name": "f",
        "description": "",
        "vessel": "milliampere",
        "duration_s": 10.0,
        "evaluation": {"arrival_tolerance_m": 1.0, "rest_speed_m_s": 0.02},
        "vessels": [{"id": 1, "start": {"north_m": 0.0, "east_m": 0.0}, "goal": {"north_m": 1.0, "east_m": 0.0}}],
    }
    ok = scenario_from_mapping({**base, "faults": [{"kind": "silence", "vessel": 1, "from_s": 2.0}]}, "f.toml")
    assert ok.faults == (Fault("silence", 1, 2.0),) and ok.faults[0].covers(100.0)
    for bad, words in [
        ({"kind": "silence", "vessel": 7, "from_s": 2.0}, r"vessels \[7\]"),
        ({"kind": "jam", "vessel": 1, "from_s": 2.0}, "fault kind"),
        ({"kind": "kill", "vessel": 1, "from_s": 2.0}, "kill fault process"),
        ({"kind": "silence", "vessel": 1, "from_s": 2.0, "behaviour": "dance"}, "behaviour"),
        ({"kind": "silence", "vessel": 1, "from_s": 5.0, "to_s": 4.0}, "to_s"),
        ({"kind": "silence", "vessel": 1, "from_s": 2.0, "colour": "red"}, "colour"),
    ]:
        with pytest.raises(ConfigError, match=words):
            scenario_from_mapping({**base, "faults": [bad]}, "f.toml")
    with pytest.raises(ConfigError, match="after_s"):
        scenario_from_mapping({**base, "silence": {"after_s": 0.0}}, "f.toml")
    assert load_scenario("crossing-milliampere").silence.active(braking_rows=True)
    assert not load_scenario("crossing-milliampere").silence.active(braking_rows=False)


def test_a_coasting_hull_moves_at_its_velocity():
    spec = load_vessel("milliampere")
    hull = Hull(spec.model, np.array([1.0, 2.0, 0.5, 0.0, 0.0, 0.3]), 0.1, 0.05)
    for _ in range(10):
        hull.coast(np.array([0.3, -0.4]))
    x = np.array(hull.x)
    assert x[:2] == pytest.approx([1.0 + 0.3, 2.0 - 0.4])
    c, s = math.cos(0.5), math.sin(0.5)
    assert [c * x[3] - s * x[4], s * x[3] + c * x[4]] == pytest.approx([0.3, -0.4])
    assert x[2] == 0.5 and x[5] == 0.0 and hull.step == 10


def test_diagnostics_and_the_live_table_say_what_a_vessel_hears():
    import json

    import jsonschema

    from bridge.diagnostics import JSON_SCHEMA, encode_tick
    from fleet.cli.progress import hearing

    _, ctl = _controller()
    x = np.zeros(6)
    state = ctl.initial_state(x)
    peers = np.array([[0.0, 60.0, 0.0, 0.0], [0.0, -300.0, 0.0, 0.0]])
    for ages, words in [([0.1, 0.1], "all heard"), ([3.0, 0.1], "lost 1, hold"), ([3.0, 3.0], "deaf, hold")]:
        state, out = ctl.step(state, x, peers, np.array([True, True]), np.array(ages))
        record = json.loads(encode_tick(1.0, x, out.u, out, peers=([2, 3], np.array(ages))))
        jsonschema.validate(record, JSON_SCHEMA)
        assert record["lost"] == [a > 1.0 for a in ages]
        assert hearing(record) == words
    assert hearing({"t": 0.0}) == "-"


def test_a_commanded_stop_brakes_and_avoids_nobody():
    _, ctl = _controller()
    x = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    state = ctl.initial_state(x)
    peers = np.array([[0.0, 30.0, 0.0, 0.0]])
    state, out = ctl.step(state, x, peers, np.array([True]), np.array([0.0]), stop=True)
    assert out.holding and out.allocation.h.size == 0  # no rows: it does what its peers' disks assume
    assert out.tau_d[0] < 0  # braking along its velocity
