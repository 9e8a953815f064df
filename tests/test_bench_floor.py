"""The messaging benchmarks: the floor of fleet bench scale, and fleet bench put."""

from __future__ import annotations

import math

import pytest

from fleet.studies.bench import bench_floor, bench_put

pytestmark = pytest.mark.process


def test_the_floor_exchanges_states_and_measures_them(tmp_path):
    floor = bench_floor(3, 3.0, 500, [60, 70], tmp_path)
    # every process heard the other two within the tick, at loopback latency
    assert math.isfinite(floor["p50"]) and 0.0 < floor["p50"] < 50.0 and floor["p99"] < 100.0
    assert floor["cpu"] > 0.0 and floor["late"] < 5.0
    assert sorted(p.name for p in tmp_path.glob("floor-3-*.json")) == [f"floor-3-{i}.json" for i in (1, 2, 3)]


def test_the_put_benchmark_prices_both_publishers_and_everything_arrives():
    lines = []
    assert bench_put(lines.append, puts=60, rounds=1)
    rows = {line.split()[0]: float(line.split()[1].removesuffix("us")) for line in lines if line.endswith("us")}
    assert set(rows) == {"plain", "advanced"} and all(v > 0 for v in rows.values())
    assert lines[-1] == "received 120 of 120"
