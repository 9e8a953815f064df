"""Link impairment (bridge.impairment, pure) and the staleness margin of the delay-aware barrier."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from bridge.impairment import (
    Burst,
    ImpairedChannel,
    ImpairmentConfig,
    ImpairmentError,
    LinkImpairment,
    from_table,
    parse_spec,
)
from vehicle_agent.core.barrier import BarrierParams, barrier_values, staleness_margin

Z999 = 3.2905  # two-sided 99.9 % normal quantile: the stated confidence of every rate bound below
PERIOD = 0.1


def _run(spec: LinkImpairment, n: int, seed: int = 1, link: str = "peer:2>1", order=None):
    """Offer n messages stamped k * PERIOD (sim time); return {k: delivery time} of those delivered."""
    ch = ImpairedChannel(spec, seed, link, PERIOD)
    for k in order if order is not None else range(n):
        ch.offer(k * PERIOD, k * PERIOD, k)
    out = {}
    t = 0.0
    horizon = (n + 100) * PERIOD + spec.delay_s + 10 * spec.jitter_s
    while t <= horizon:
        for k in ch.due(t):
            out[k] = t
        t = round(t + PERIOD / 10, 9)
    return out, ch


def test_delivery_is_exactly_the_configured_delay_in_simulation_time():
    spec = LinkImpairment(delay_s=0.2)
    ch = ImpairedChannel(spec, 0, "peer:2>1", PERIOD)
    for k in range(50):
        t = k * PERIOD
        ch.offer(t, t, k)
        assert ch.due(t + 0.2 - 1e-6) == []  # not a microsecond early
        assert ch.due(t + 0.2) == [k]  # and not late
    assert ch.counters.offered == ch.counters.delivered == 50


@pytest.mark.parametrize("loss", [0.05, 0.2, 0.5, 0.8])
def test_independent_loss_matches_the_configured_rate(loss):
    n = 20_000
    delivered, ch = _run(LinkImpairment(loss=loss), n)
    measured = 1 - len(delivered) / n
    assert ch.counters.lost == n - len(delivered)
    assert abs(measured - loss) <= Z999 * math.sqrt(loss * (1 - loss) / n)


def test_burst_loss_has_the_gilbert_elliott_rate_and_burst_length():
    burst = Burst(p_enter=0.05, p_exit=0.4)  # loss_bad 1, loss_good 0: a loss run is a bad sojourn
    n = 100_000
    delivered, _ = _run(LinkImpairment(burst=burst), n)
    lost = np.array([k not in delivered for k in range(n)])
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, lost.astype(int), 0])))[::2]  # lengths of loss runs
    # sojourns in the bad state are geometric, mean 1 / p_exit, sd sqrt(1 - p) / p
    sd = math.sqrt(1 - burst.p_exit) / burst.p_exit / math.sqrt(len(runs))
    assert abs(runs.mean() - 1 / burst.p_exit) <= Z999 * sd
    # the long-run rate, with the variance of a two-state chain (inflated by (1 + lambda) / (1 - lambda))
    lam = 1 - burst.p_enter - burst.p_exit
    pi = burst.mean_loss
    sd_rate = math.sqrt(pi * (1 - pi) / n * (1 + lam) / (1 - lam))
    assert abs(lost.mean() - pi) <= Z999 * sd_rate


def test_same_seed_same_decisions_whatever_the_arrival_order():
    spec = LinkImpairment(delay_s=0.3, jitter_s=0.1, loss=0.3)
    a, _ = _run(spec, 2000, seed=7)
    order = list(range(2000))
    random.Random(3).shuffle(order)
    b, _ = _run(spec, 2000, seed=7, order=order)
    assert a == b  # counter-based draws: nothing depends on who asked first
    c, _ = _run(spec, 2000, seed=8)
    assert a != c
    d, _ = _run(spec, 2000, seed=7, link="peer:1>2")
    assert a != d  # every link has its own draws


@pytest.mark.parametrize("dist", ["uniform", "normal"])
def test_jitter_has_its_stated_distribution_and_can_reorder(dist):
    spec = LinkImpairment(delay_s=0.5, jitter_s=0.1, jitter=dist)
    ch = ImpairedChannel(spec, 2, "peer:2>1", PERIOD)
    n = 20_000
    delays, got = [], []
    for k in range(n):
        ch.offer(k * PERIOD, k * PERIOD, k)
        (due, _, _item) = max(ch._queue, key=lambda e: e[1])  # the entry just pushed
        delays.append(due - k * PERIOD)
        got += ch.due(k * PERIOD)  # keeps the queue short (and the test fast)
    delays = np.array(delays)
    if dist == "uniform":
        assert delays.min() >= 0.4 - 1e-12 and delays.max() <= 0.6 + 1e-12
        assert abs(delays.std() - 0.1 / math.sqrt(3)) < 0.002
    else:
        assert abs(delays.std() - 0.1) < 0.003
    assert abs(delays.mean() - 0.5) < Z999 * delays.std() / math.sqrt(n)
    got += ch.due(n * PERIOD + 10)
    assert sorted(got) == list(range(n)) and got != sorted(got)  # all delivered, some overtook others


def test_without_reorder_the_link_is_first_in_first_out():
    delivered, _ = _run(LinkImpairment(delay_s=0.5, jitter_s=0.3, reorder=False), 3000)
    times = [delivered[k] for k in sorted(delivered)]
    assert times == sorted(times)


def test_an_outage_loses_everything_in_its_window_and_nothing_else():
    delivered, ch = _run(LinkImpairment(outages=((2.0, 3.5),)), 100)
    lost = sorted(set(range(100)) - set(delivered))
    assert lost == list(range(20, 35)) and ch.counters.lost_outage == 15


def test_rules_merge_by_specificity_and_round_trip_through_the_command_line():
    cfg = ImpairmentConfig(
        seed=4,
        rules=(
            parse_spec("peer:1>2:jitter_s=0.05,jitter=normal,loss=0.0"),
            parse_spec("peer:delay_s=0.2,loss=0.2"),
            parse_spec("peer:*>2:delay_s=1.0"),
            parse_spec("to_hull:3:outages=20-25;40-41,reorder=no"),
            parse_spec("from_hull:burst=0.05/0.5"),
        ),
    )
    assert cfg.link("peer", 1, 2) == LinkImpairment(delay_s=1.0, jitter_s=0.05, jitter="normal", loss=0.0)
    assert cfg.link("peer", 3, 2) == LinkImpairment(delay_s=1.0, loss=0.2)
    assert cfg.link("peer", 2, 1) == LinkImpairment(delay_s=0.2, loss=0.2)
    assert cfg.link("to_hull", None, 3).outages == ((20.0, 25.0), (40.0, 41.0))
    assert cfg.link("to_hull", None, 1).is_null
    assert cfg.link("from_hull", None, 1).burst == Burst(0.05, 0.5)
    again = ImpairmentConfig(seed=4, rules=tuple(parse_spec(s) for s in cfg.to_specs()))
    for kind, sender, receiver in [("peer", 1, 2), ("peer", 3, 2), ("peer", 2, 1), ("to_hull", None, 3)]:
        assert again.link(kind, sender, receiver) == cfg.link(kind, sender, receiver)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("peer:delay=0.2", "unknown setting 'delay'"),
        ("peer:loss=1.5", "probability"),
        ("peer:delay_s=-1", ">= 0"),
        ("peer:delay_s=nan", ">= 0"),
        ("peers:loss=0.1", "starts with one of"),
        ("peer:1-2:loss=0.1", "SENDER>RECEIVER"),
        ("peer:jitter=gauss", "jitter 'gauss'"),
        ("to_hull:outages=5-2", "from_s <= to_s"),
        ("peer", "TARGET:key=value"),
    ],
)
def test_bad_specifications_say_what_is_wrong(spec, message):
    with pytest.raises(ImpairmentError, match=message):
        parse_spec(spec)


def test_the_scenario_table_is_strict():
    cfg = from_table({"seed": 3, "links": {"peer": {"delay_s": 0.2, "burst": [0.1, 0.5]}}}, "x.toml")
    assert cfg.link("peer", 1, 2).burst == Burst(0.1, 0.5)
    with pytest.raises(ImpairmentError, match="unknown key 'los'"):
        from_table({"links": {"peer": {"los": 0.2}}}, "x.toml")
    with pytest.raises(ImpairmentError, match="unknown key 'seeds'"):
        from_table({"seeds": 1}, "x.toml")
    with pytest.raises(ImpairmentError, match=r"x\.toml.*probability"):
        from_table({"links": {"peer": {"loss": 2}}}, "x.toml")


def test_staleness_margin_bounds_the_error_of_extrapolating_an_accelerating_peer():
    """A peer accelerating at most a_bar: h from its tau-old message, extrapolated at constant
    velocity, is within delta(tau) of the true h (random geometry, random accelerations)."""
    rng = np.random.default_rng(0)
    params = BarrierParams(d_min_m=15.0, k_v_s=15.0, gamma_per_s=0.1)
    a_bar = 0.42
    worst = 0.0
    for _ in range(5000):
        tau = rng.uniform(0.0, 2.0)
        own_pos, own_vel = rng.uniform(-5, 5, 2), rng.uniform(-2, 2, 2)
        p_old = own_pos + rng.uniform(-60, 60, 2)
        v_old = rng.uniform(-2, 2, 2)
        a = rng.normal(size=2)
        a *= rng.uniform(0, a_bar) / np.linalg.norm(a)
        p_true, v_true = p_old + v_old * tau + 0.5 * a * tau**2, v_old + a * tau
        p_pred = p_old + v_old * tau
        if min(np.linalg.norm(own_pos - p_true), np.linalg.norm(own_pos - p_pred)) < 5.0:
            continue
        h_true = barrier_values(params, own_pos, own_vel, np.r_[p_true, v_true][None])[0][0]
        h_pred, d_pred, _ = barrier_values(params, own_pos, own_vel, np.r_[p_pred, v_old][None])
        rel = np.linalg.norm(own_vel - v_old)
        delta = staleness_margin(a_bar, params.k_v_s, np.array([tau]), np.array([rel]), d_pred)[0]
        assert abs(h_pred[0] - h_true) <= delta * (1 + 1e-9) + 1e-12
        worst = max(worst, abs(h_pred[0] - h_true) / max(delta, 1e-12))
    assert worst > 0.9  # and nearly tight: the worst case comes within 10 % of it (0.99 measured)
