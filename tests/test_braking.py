"""The braking rows (vehicle_agent/core/braking.py): containment, nesting, feasibility, derivatives.

Each property the derivation in docs/design.md "Braking rows" rests on is checked with numbers:
the envelope holds every backup trajectory, braking shrinks it into itself, so one input meets
every row at once, and the rows' predicted dh/dt is the true one.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from vehicle_agent.core.barrier import BarrierParams, OwnAcceleration
from vehicle_agent.core.braking import (
    BrakingEnvelope,
    braking_constraint_rows,
    braking_envelope,
    braking_values,
    envelopes,
    worst_direction_thrust,
)
from vehicle_agent.vessel_spec import VESSEL_NAMES, load_vessel

MILLIAMPERE_LIKE = BrakingEnvelope(
    decel_m_s2=0.17, reaction_s=1.0, reaction_accel_m_s2=0.44, load_accel_m_s2=0.02, thrust_decay_s=0.2
)
PARAMS = BarrierParams(d_min_m=15.0, k_v_s=15.0, gamma_per_s=0.1)


def _backup_step(env: BrakingEnvelope, v: np.ndarray) -> np.ndarray:
    """The backup's braking acceleration: a_b against the velocity, in proportion below a_b T / 2."""
    s = float(np.hypot(*v))
    if s == 0.0:
        return np.zeros(2)
    if s <= env.speed_smoothing_m_s:
        return -(2.0 / env.reaction_s) * v
    return -env.decel_m_s2 * v / s


def test_hull_constants_from_the_thrust_set_and_rate_limits():
    m = load_vessel("milliampere").model
    # two centreline azimuths give 2 f_max in every direction with no moment; the LP's polygon
    # inscribed in each thrust disk gives between its inradius and that
    assert 2 * 500.0 * math.cos(math.pi / 16) - 1e-6 <= worst_direction_thrust(m) <= 1000.0
    env = braking_envelope(m, 0.1, 0.1)
    # 500 N winds down in 2 periods at 350 N per period, pi at pi/8 per period takes 8, and the
    # thrust ramps up again in 2 more
    assert env.reaction_s == pytest.approx(1.0)
    assert env.thrust_decay_s == pytest.approx(0.2)
    assert env.load_accel_m_s2 == pytest.approx(0.1 * 500.0 / 2389.657)
    assert env.decel_m_s2 == pytest.approx(0.5 * worst_direction_thrust(m) / 2533.911 - env.load_accel_m_s2)
    csad = braking_envelope(load_vessel("csad").model, 0.1, 0.1)
    assert csad.reaction_s == pytest.approx(1.1)  # 8 + ceil(1.5 / 0.5) periods
    assert csad.thrust_decay_s == pytest.approx(0.3)
    assert 0.0 < csad.decel_m_s2 < 0.5 * 6 * 1.5 / 156.81
    with pytest.raises(ValueError, match="no deceleration"):
        braking_envelope(m, 0.1, 0.95)


@pytest.mark.parametrize("seed", range(6))
def test_envelope_holds_every_backup_trajectory(seed):
    """Any acceleration up to a_r while the thrust winds down, up to the load's while the
    thrusters turn, then braking at a_b along the velocity: never outside."""
    env = MILLIAMPERE_LIKE
    rng = np.random.default_rng(seed)
    dt = 0.01
    worst = -np.inf
    for _ in range(40):
        p0 = rng.normal(size=2) * 10
        v0 = rng.normal(size=2) * rng.uniform(0, 1.5)
        e = envelopes(env, p0, v0)
        centre, radius = e.centre[0], e.radius[0]
        p, v = p0.copy(), v0.copy()
        # the reaction: a random acceleration of full size, turning at a random rate
        heading, turn = rng.uniform(0, 2 * math.pi), rng.normal() * 3
        for k in range(round(env.reaction_s / dt)):
            size = env.reaction_accel_m_s2 if k * dt < env.decay_s else env.load_accel_m_s2
            angle = heading + turn * k * dt
            a = size * np.array((math.cos(angle), math.sin(angle)))
            p, v = p + v * dt + 0.5 * a * dt * dt, v + a * dt
            worst = max(worst, float(np.hypot(*(p - centre))) - radius)
        while np.hypot(*v) > 1e-9:  # braking at a_b exactly (the least it is guaranteed)
            s = float(np.hypot(*v))
            step = min(dt, s / env.decel_m_s2)
            a = -env.decel_m_s2 * v / s
            p, v = p + v * step + 0.5 * a * step * step, v + a * step
            worst = max(worst, float(np.hypot(*(p - centre))) - radius)
    assert worst <= 1e-9


@pytest.mark.parametrize("seed", range(4))
def test_braking_shrinks_the_envelope_into_itself(seed):
    """Under the backup's braking, c_dot and R_dot satisfy |c_dot| + R_dot <= 0, so the own part of
    every row, e . c_dot - R_dot, is >= 0 in every direction e."""
    env = MILLIAMPERE_LIKE
    rng = np.random.default_rng(seed)
    for _ in range(500):
        v = rng.normal(size=2) * rng.choice([1e-3, 0.05, 0.2, 1.0, 2.0])
        e = envelopes(env, np.zeros(2), v)
        a = _backup_step(env, v)
        c_dot = v + e.centre_gain[0] @ a
        r_dot = float(e.radius_gain[0] @ a)
        assert float(np.hypot(*c_dot)) + r_dot <= 1e-12


def test_one_input_meets_every_row_however_many_neighbours():
    """15 neighbours all around, every pair inside the safe set: braking meets all 15 rows (the QP
    is feasible), while the input that keeps going does not."""
    env = BrakingEnvelope(
        decel_m_s2=0.17, reaction_s=1.0, reaction_accel_m_s2=0.44, load_accel_m_s2=0.0, thrust_decay_s=0.2
    )
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(200):
        own_v = rng.normal(size=2)
        peers = []
        while len(peers) < 15:
            q = np.r_[rng.uniform(-60, 60, size=2), rng.normal(size=2)]
            if braking_values(PARAMS, env, np.zeros(2), own_v, q[None])[0] >= 0:
                peers.append(q)
        peers = np.array(peers)
        # the own acceleration is du itself (gain I, no free part)
        accel = OwnAcceleration(free=np.zeros(2), gain=np.eye(2))
        rows = braking_constraint_rows(PARAMS, env, np.zeros(2), own_v, accel, peers, share=np.full(15, 0.5))
        brake = _backup_step(env, own_v)
        assert np.all(rows.coefficients @ brake >= rows.lower - 1e-12)
        checked += 1
    assert checked == 200


def test_the_load_reserve_is_met_by_braking_up_to_the_stated_speed():
    """With a load reserve the rows ask for |k| e_load more; braking at a_b + e_load covers it
    below max_speed_m_s (design.md)."""
    env = MILLIAMPERE_LIKE
    rng = np.random.default_rng(5)
    v_max = env.max_speed_m_s()
    assert 1.5 < v_max < 10.0  # above the speeds the hull reaches in the library (1.3 m/s)
    for _ in range(300):
        speed = rng.uniform(env.speed_smoothing_m_s, 0.99 * v_max)
        direction = rng.uniform(0, 2 * math.pi)
        own_v = speed * np.array((math.cos(direction), math.sin(direction)))
        peer = np.r_[rng.uniform(-80, 80, size=2), rng.normal(size=2)]
        h = braking_values(PARAMS, env, np.zeros(2), own_v, peer[None])[0]
        if h < 0:
            continue
        accel = OwnAcceleration(free=np.zeros(2), gain=np.eye(2))
        rows = braking_constraint_rows(PARAMS, env, np.zeros(2), own_v, accel, peer[None], share=np.array([0.5]))
        brake = -(env.decel_m_s2 + env.load_accel_m_s2) * own_v / speed
        assert rows.coefficients[0] @ brake >= rows.lower[0] - 1e-12


@pytest.mark.parametrize("share", [0.5, 1.0])
def test_predicted_h_dot_is_the_true_one(share):
    """h_dot_free + coefficients @ du against a finite difference of h along the motion (both
    vessels' parts for an uncontrolled peer, which keeps its velocity)."""
    env = MILLIAMPERE_LIKE
    rng = np.random.default_rng(11)
    for _ in range(50):
        p, v = rng.normal(size=2) * 20, rng.normal(size=2)
        peer = np.r_[rng.normal(size=2) * 20 + 30, rng.normal(size=2)]
        free, gain, du = rng.normal(size=2) * 0.1, rng.normal(size=(2, 3)) * 0.01, rng.normal(size=3)
        accel = OwnAcceleration(free=free, gain=gain)
        rows = braking_constraint_rows(PARAMS, env, p, v, accel, peer[None], share=np.array([share]))
        a = free + gain @ du
        dt = 1e-6
        moved_peer = peer.copy()
        if share == 1.0:
            moved_peer[:2] += peer[2:] * dt
        h0 = braking_values(PARAMS, env, p, v, peer[None])[0]
        h1 = braking_values(PARAMS, env, p + v * dt + 0.5 * a * dt * dt, v + a * dt, moved_peer[None])[0]
        predicted = rows.h_dot_free[0] + rows.coefficients[0] @ du
        assert (h1 - h0) / dt == pytest.approx(predicted, rel=1e-4, abs=1e-6)
        assert rows.h[0] == pytest.approx(h0)


def test_at_rest_the_envelope_is_a_small_disk_and_h_is_the_gap_less_it():
    env = MILLIAMPERE_LIKE
    e = envelopes(env, np.array([[3.0, 4.0]]), np.zeros((1, 2)))
    assert e.centre[0] == pytest.approx([3.0, 4.0])
    assert np.all(e.radius_gain == 0.0)
    h = braking_values(PARAMS, env, np.zeros(2), np.zeros(2), np.array([[40.0, 0.0, 0.0, 0.0]]))[0]
    assert h == pytest.approx(40.0 - 15.0 - 2 * float(e.radius[0]))


def test_stale_peer_gets_its_age_as_extra_reaction():
    """A peer row carried forward by tau at constant velocity is judged from where the peer said it
    was, with tau more reaction: never a smaller envelope than a fresh one."""
    env = MILLIAMPERE_LIKE
    accel = OwnAcceleration(free=np.zeros(2), gain=np.eye(2))
    peer = np.array([[40.0, 0.0, -1.0, 0.0]])
    fresh = braking_constraint_rows(PARAMS, env, np.zeros(2), np.zeros(2), accel, peer, np.array([0.5]))
    carried = peer.copy()
    carried[0, :2] += carried[0, 2:] * 1.5
    stale = braking_constraint_rows(
        PARAMS, env, np.zeros(2), np.zeros(2), accel, carried, np.array([0.5]), ages=np.array([1.5])
    )
    assert stale.h[0] < fresh.h[0]


@pytest.mark.parametrize("vessel", VESSEL_NAMES)
def test_every_shipped_hull_has_braking_constants(vessel):
    model = load_vessel(vessel).model
    env = braking_envelope(model, 0.1, 0.1)
    assert env.decel_m_s2 > 0 and env.max_speed_m_s() > 1.0


@pytest.mark.parametrize("vessel", VESSEL_NAMES)
def test_the_backup_command_reaches_braking_within_the_reaction_time(vessel):
    """From any thruster state, stepping the backup command (rate limits respected every period)
    gives within T the backup force's linear part, up to what the thrust set can give."""
    from vehicle_agent.core.braking import backup_command, backup_force
    from vessel_models.model import thrust_map

    model = load_vessel(vessel).model
    env = braking_envelope(model, 0.1, 0.1)
    lim = model.limits
    k = model.n_thrusters
    rng = np.random.default_rng(2)
    for _ in range(30):
        x = np.r_[0.0, 0.0, rng.uniform(-math.pi, math.pi), rng.uniform(0.2, 1.0) * (1 if k == 2 else 0.3), 0.0, 0.0]
        u = np.r_[rng.uniform(lim.f_min_n, lim.f_max_n, k), rng.uniform(-math.pi, math.pi, k)]
        for _ in range(round(env.reaction_s / 0.1)):
            new = backup_command(model, env, x, u)
            assert np.all(np.abs(new[:k] - u[:k]) <= lim.delta_f_max_n + 1e-9)
            turn = (new[k:] - u[k:] + np.pi) % (2 * np.pi) - np.pi
            assert np.all(np.abs(turn) <= lim.delta_alpha_max_rad + 1e-9)
            u = new
        want = backup_force(model, env, x)
        got = thrust_map(model, u)
        assert np.linalg.norm(got[:2] - want[:2]) <= 0.05 * np.linalg.norm(want[:2]) + 1e-9


def test_azimuth_trust_region_breaks_the_low_thrust_two_cycle():
    """A state seen in a random encounter: fore thrust -61 N, a demand of 260 N sway and 313 N m yaw.
    The linearised QP flips the thrust and turns the azimuth by its full rate, then predicts that
    going back is better: with the paper's single linearisation the force error never changes.
    With braking rows the step is only taken where it improves the exact objective."""
    from vehicle_agent.core.allocation import Algorithm, Allocator
    from vessel_models.model import thrust_map

    spec = load_vessel("milliampere")
    model = spec.model
    tau = np.array([0.37, 259.7, 312.7])
    errors = {}
    for label, env in (("paper", None), ("braking", braking_envelope(model, 0.1, 0.1))):
        allocator = Allocator(model, Algorithm.MODIFIED, spec.weights, 1)
        u = np.array([-60.94, 19.11, 0.178, -1.338])
        trace = []
        for _ in range(30):
            u = allocator.solve(u, tau, np.zeros(6), np.zeros((0, 4)), None, braking=env).u
            trace.append(float(np.linalg.norm(thrust_map(model, u) - tau)))
        errors[label] = trace
    assert max(errors["paper"]) - min(errors["paper"]) < 1.0  # the 2-cycle: stuck at 419 N
    assert errors["braking"][-1] < 0.3 * errors["paper"][-1]
    assert all(b <= a + 1.0 for a, b in zip(errors["braking"], errors["braking"][1:], strict=False))


def test_a_tick_whose_backup_is_out_of_reach_keeps_correcting_instead_of_relaxing():
    """random-drillship-n8-s1149, vessel 8 at 43.7 s: low thrust (about 1 N), azimuths turning by
    their full rate. The four corrections left the row for vessel 4 short by 0.018, 0.0065, 0.0005,
    0.0002, then 1e-5; the backup command, out of reach this period, missed it by 0.047, and was
    taken: the study's only relaxed tick. Going on correcting meets every row."""
    from vehicle_agent.core.allocation import Algorithm, AllocationStatus, Allocator
    from vessel_models.model import ned_velocity, thrust_map

    spec = load_vessel("csad")
    model = spec.model
    params = BarrierParams(d_min_m=2.5, k_v_s=15.0, gamma_per_s=0.1)
    env = braking_envelope(model, 0.1, 0.1)
    u0 = np.array(
        [1.1127552994832302, 1.116451950812897, 1.0751925872852306, 1.4877105539354256, 1.493057185123618,
         1.4999999987065764, -1.5321057537841414, -1.5048895081644535, -1.543617782270597, -0.8652233225529602,
         -0.8024943112738745, -0.7771021584024216]
    )  # fmt: skip
    tau = np.array([5.429591061392396, -6.912438965274372, -0.13321020668756345])
    x = np.array(
        [-5.298726760724769, -6.967835384875274, -0.5020456388447481, 0.10363438338563305, 0.06263101419436927,
         0.004289799562542088]
    )  # fmt: skip
    peers = np.array(
        [[-8.10511948710882, -2.899897319999345, 0.025692584080123343, -0.0925593738440954],
         [0.8716769453867741, 2.5727971041071362, 0.03723278951281208, -0.05257793729656152],
         [-8.490963533113433, -10.894605639291079, -0.2293412441932252, 0.05390026405312198],
         [0.2636370455876952, -5.976937954729583, -0.1787332577990441, 0.08542902807940658],
         [8.416865418343868, -1.9228460785492039, -0.1284839491618034, -0.0809202003191049],
         [-2.4667748530642277, 1.7643353551185106, -0.03367225997763183, 0.10833426739871535],
         [4.218693781586444, 0.750018974334135, -0.0246987229003963, 0.06897650078746305]]
    )  # fmt: skip
    share = np.full(7, 0.5)
    result = Allocator(model, Algorithm.MODIFIED, spec.weights, 7).solve(
        u0, tau, x, peers, params, share=share, braking=env
    )
    assert result.status is AllocationStatus.SOLVED
    assert result.slack.max() < 1e-6  # m/s, within the tolerance that counts as met
    # and the command really meets the rows with the exact thrust map, not only the linearisation
    from vehicle_agent.core.barrier import own_acceleration
    from vessel_models.model import thrust_map_and_jacobian

    b0, B0 = thrust_map_and_jacobian(model, u0)
    accel = own_acceleration(model, x, b0, B0, None)
    rows = braking_constraint_rows(params, env, x[:2], ned_velocity(x), accel, peers, share)
    c, s = math.cos(x[2]), math.sin(x[2])
    gain = rows.accel_coefficients @ (np.array(((c, -s), (s, c))) @ model.M_inv[:2])
    assert (gain @ (thrust_map(model, result.u) - b0) - rows.lower).min() >= -1e-6


@pytest.mark.parametrize("vessel", ["milliampere", "csad"])
def test_the_thrust_lps_are_solved_once_per_machine_and_read_back_to_the_bit(tmp_path, monkeypatch, vessel):
    """vehicle_agent.thrust_cache: the first process solves the LPs and writes the value; the next
    reads it instead of solving, to the last bit; a torn or foreign file is solved again."""
    import functools

    from vehicle_agent import thrust_cache
    from vehicle_agent.core import braking

    model = load_vessel(vessel).model
    original = braking._worst_direction_thrust
    original.cache_clear()
    reference = original(*braking.worst_direction_thrust_key(model))
    calls = []

    @functools.wraps(original)  # the digest reads the LP function's source through __wrapped__
    def counting(*key):
        calls.append(key)
        return original.__wrapped__(*key)

    monkeypatch.setattr(braking, "_worst_direction_thrust", counting)
    monkeypatch.setattr(braking, "_KNOWN_THRUST", {})
    monkeypatch.setenv(thrust_cache.ENV_DIR, str(tmp_path))

    assert thrust_cache.recall_worst_direction_thrust(model) == reference and len(calls) == 1  # solved, written
    (stored,) = tmp_path.glob("worst-direction-thrust-*.json")
    monkeypatch.setattr(braking, "_KNOWN_THRUST", {})  # a new process: nothing in memory
    value = thrust_cache.recall_worst_direction_thrust(model)
    assert value == reference and value.hex() == reference.hex() and len(calls) == 1  # read, not solved
    assert braking.worst_direction_thrust(model) == reference and len(calls) == 1  # the core takes it

    for damage in ("{not json", '{"digest": "0", "key": "()", "value": "0x1p+0"}'):
        stored.write_text(damage)
        monkeypatch.setattr(braking, "_KNOWN_THRUST", {})
        assert thrust_cache.recall_worst_direction_thrust(model) == reference  # solved again
        assert json.loads(stored.read_text())["value"] == reference.hex()  # and written again
    assert len(calls) == 3

    # a place nobody may write to: solved every time, and no error
    monkeypatch.setenv(thrust_cache.ENV_DIR, "/proc/no-such-place")
    monkeypatch.setattr(braking, "_KNOWN_THRUST", {})
    assert thrust_cache.recall_worst_direction_thrust(model) == reference and len(calls) == 4
