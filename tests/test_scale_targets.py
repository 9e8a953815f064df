"""fleet bench scale's verdict (the targets of the scale work, each with what was measured) and
its CPU by thread, with no process."""

from __future__ import annotations

import pytest

from fleet.studies.bench import scale_verdicts


def test_scale_verdicts_are_the_targets_of_the_scale_work_each_with_its_value():
    good = {"late": 0.0, "p50": 3.9, "p99": 25.2, "min_ratio": 1.278, "floor_ratio": 1.9}
    verdicts = scale_verdicts({16: good, 32: dict(good, p50=25.0, p99=99.0)}, 10.7)
    assert all(met for _, _, met in verdicts)
    targets = [t for t, _, _ in verdicts]
    assert targets == [
        "16 vessels: late ticks < 1 %",
        "16 vessels: peer latency p50 < 5 ms",
        "16 vessels: peer latency p99 < 50 ms",
        "16 vessels: CPU within 2x of the floor",
        "16 vessels: smallest distance >= 0.98 d_min",
        "32 vessels: late ticks < 1 %",
        "32 vessels: peer latency p99 < 100 ms",
        "32 vessels: CPU within 2x of the floor",
        "32 vessels: smallest distance >= 0.98 d_min",
        "lockstep, 4 vessels: >= 10x with start-up",
    ]
    # today's misses, one at a time, each named with what was measured
    missed = scale_verdicts({16: dict(good, p50=5.7, floor_ratio=2.91), 32: dict(good, p99=189.5)}, 8.8)
    assert [(t, v) for t, v, met in missed if not met] == [
        ("16 vessels: peer latency p50 < 5 ms", "5.70 ms"),
        ("16 vessels: CPU within 2x of the floor", "2.91x"),
        ("32 vessels: peer latency p99 < 100 ms", "189.50 ms"),
        ("lockstep, 4 vessels: >= 10x with start-up", "8.8x"),
    ]
    # no latency sample at all is not a pass; a size without latency targets still gets the floor
    nan = scale_verdicts({8: dict(good, p50=float("nan"), floor_ratio=float("nan"))}, 12.0)
    assert [t for t, _, met in nan if not met] == ["8 vessels: CPU within 2x of the floor"]
    assert not scale_verdicts({16: dict(good, p50=float("nan"))}, 12.0)[1][2]


def test_repeated_runs_are_judged_on_their_medians_and_a_run_without_a_value_is_no_value():
    import math

    from fleet.studies.bench import _median

    assert _median([7.3, 3.9, 11.7]) == 7.3
    assert math.isnan(_median([3.9, float("nan")]))  # a run with no latency sample cannot pass for one
    assert not scale_verdicts(
        {16: {"late": 0.0, "p50": _median([4.0, float("nan")]), "p99": 20.0, "min_ratio": 1.2, "floor_ratio": 1.5}},
        11.0,
    )[1][2]


def test_threads_are_classed_by_their_names():
    from fleet.studies.bench import thread_class

    assert thread_class(10, 10, "python") == "main"
    assert [thread_class(10, 11, n) for n in ("rx-0", "rx-1", "tx-0", "app-12", "net-0", "acc-0")] == [
        "Zenoh rx", "Zenoh rx", "Zenoh tx", "Zenoh app", "Zenoh other", "Zenoh other",
    ]  # fmt: skip
    assert thread_class(10, 12, "python") == thread_class(10, 13, "Watchdog Confir") == "other threads"


def test_cpu_by_thread_is_the_difference_of_the_first_and_last_samples_inside():
    from fleet.studies.bench import _ProcSampler

    sampler = _ProcSampler()
    main, rx = "main", "Zenoh rx"
    sampler.thread_samples = [
        (0.0, {(1, 1): (main, 0.0, 0.0)}),  # before the window
        (1.0, {(1, 1): (main, 1.0, 0.1), (1, 7): (rx, 0.5, 0.0), (1, 8): (rx, 0.4, 0.0), (2, 2): (main, 0.2, 0.0)}),
        (2.0, {(1, 1): (main, 1.5, 0.2), (1, 7): (rx, 0.7, 0.0), (1, 8): (rx, 0.6, 0.0), (3, 3): (main, 0.1, 0.0)}),
        # thread 8 ended (counted up to its last sample); thread 9 and process 3 started after the first
        (3.0, {(1, 1): (main, 2.0, 0.4), (1, 7): (rx, 0.9, 0.1), (1, 9): (rx, 0.2, 0.0), (3, 3): (main, 0.3, 0.0)}),
        (9.0, {(1, 1): (main, 9.0, 0.0)}),  # after it
    ]
    roles = {1: "agent", 3: "agent"}  # pid 2 is nobody's
    got = sampler.cpu_cores_by_thread(0.5, 3.5, roles)
    assert got == pytest.approx({("agent", "main"): (1.0 + 0.3) / 2, ("agent", "Zenoh rx"): (0.4 + 0.2 + 0.2) / 2})
    assert sampler.waiting_by_thread(0.5, 3.5, roles) == pytest.approx(
        {("agent", "main"): 0.15, ("agent", "Zenoh rx"): 0.05}
    )
    assert sampler.cpu_cores_by_thread(0.5, 1.5, roles) == {}  # one sample: no span


def test_the_thread_table_puts_each_fleet_beside_its_floor():
    from fleet.studies.bench import THREAD_CLASSES, _thread_table

    fleet = {("agent", "main"): 0.30, ("agent", "Zenoh rx"): 0.21, ("hull", "main"): 0.15}
    floor = {("floor", "main"): 0.04, ("floor", "Zenoh rx"): 0.15, ("router", "Zenoh tx"): 0.03}
    queued = {("agent", "main"): 0.4, ("agent", "Zenoh rx"): 0.1, ("recorder", "main"): 0.2}
    lines = []
    _thread_table({16: (fleet, queued)}, {16: (floor, {("floor", "main"): 0.05})}, lines.append)
    rows = {" ".join(line.split()[1:-8]): [float(v) for v in line.split()[-8:]] for line in lines[4:]}
    assert list(rows) == ["agents", "hulls", "floor: bare", "floor: router"]  # no recorder or router measured
    main, rx = THREAD_CLASSES.index("main"), THREAD_CLASSES.index("Zenoh rx")
    assert rows["agents"][main] == 0.30 and rows["agents"][rx] == 0.21 and rows["agents"][-2:] == [0.51, 0.5]
    assert rows["hulls"][-2:] == [0.15, 0.0] and rows["floor: bare"][-2:] == [0.19, 0.05]
    assert rows["floor: router"][-2:] == [0.03, 0.0]
