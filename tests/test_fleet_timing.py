"""fleet up's verdict on a realtime run's timing (fleet.launch.launcher.FleetRun.timing): whether the
host kept up, from the late ticks and the peer states' age on arrival, with the limits at their edges."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from bridge.clock import parse_clock
from fleet.cli.up import timing_line
from fleet.launch.launcher import KEPT_UP_LATE_FRACTION, KEPT_UP_P50_PERIODS, FleetRun


def _run(misses: int, ticks: int, latencies: list[tuple[float, float]], period_s: float = 0.1) -> FleetRun:
    result = SimpleNamespace(scenario=SimpleNamespace(control_period_s=period_s))
    final = {i + 1: {"peer_latency_ms": {"p50": p50, "p99": p99, "n": 100}} for i, (p50, p99) in enumerate(latencies)}
    return FleetRun(result=result, died=[], deadline_misses=misses, carried_ticks=0, final=final, ticks_on_record=ticks)


def test_lockstep_has_no_timing_to_judge():
    assert _run(0, 100, [(1.0, 2.0)]).timing(parse_clock("lockstep")) is None


def test_latency_is_the_median_of_the_medians_and_the_largest_tail():
    timing = _run(3, 1000, [(4.0, 40.0), (8.0, 90.0), (6.0, 60.0)]).timing(parse_clock("realtime"))
    assert timing == {
        "late_tick_percent": 0.3,
        "peer_latency_p50_ms": 6.0,
        "peer_latency_p99_ms": 90.0,
        "kept_up": True,
    }
    assert timing_line(timing) == (
        "  timing: 0.30 % of ticks late, peer states 6.0 ms old on arrival (median), 90.0 ms (99th percentile)"
    )


@pytest.mark.parametrize(
    ("misses", "p50_periods", "kept_up"),
    [
        (10, KEPT_UP_P50_PERIODS, True),  # both at their limits: still kept up
        (11, 0.1, False),  # one late tick too many
        (0, KEPT_UP_P50_PERIODS * 1.01, False),  # states too old on arrival, no tick late
    ],
)
def test_the_host_kept_up_within_both_limits_and_not_beyond_either(misses, p50_periods, kept_up):
    """The limit on the age is in periods of wall time: at realtime:2 a 50 ms period lasts 25 ms."""
    ticks = round(10 / KEPT_UP_LATE_FRACTION)  # 1000: ten late ones are exactly the limit
    period_s, speed = 0.05, 2.0
    p50_ms = p50_periods * period_s / speed * 1e3
    timing = _run(misses, ticks, [(p50_ms, 100 * p50_ms)], period_s).timing(parse_clock(f"realtime:{speed:g}"))
    assert timing["kept_up"] is kept_up  # the tail (here 100 times the median) is not judged
    assert timing_line(timing).endswith("the host did not keep up") is not kept_up


def test_an_agent_with_no_latencies_leaves_them_unknown_not_zero():
    timing = _run(0, 50, []).timing(parse_clock("realtime"))
    assert timing["peer_latency_p50_ms"] is None and timing["peer_latency_p99_ms"] is None
    assert timing["kept_up"] and timing_line(timing) == "  timing: 0.00 % of ticks late"
