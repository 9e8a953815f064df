"""The messaging benchmarks: the floor of fleet bench scale, and fleet bench put."""

from __future__ import annotations

import math

import pytest

from fleet.studies.bench import bench_floor, bench_put

pytestmark = pytest.mark.process


@pytest.mark.serial
def test_the_floor_exchanges_states_and_measures_them(tmp_path):
    floor = bench_floor(3, 3.0, 500, [60, 70], tmp_path)
    # every process heard the other two within the tick, at loopback latency
    assert math.isfinite(floor["p50"]) and 0.0 < floor["p50"] < 50.0 and floor["p99"] < 100.0
    assert floor["cpu"] > 0.0 and floor["late"] < 5.0
    assert sorted(p.name for p in tmp_path.glob("floor-3-*.json")) == [f"floor-3-{i}.json" for i in (1, 2, 3)]
    # by thread: the bare processes' main threads and Zenoh's receiving threads did work, and the
    # threads add up to the processes (the same instants; the processes' clock ticks of 10 ms
    # make their total coarse over the 1.5 s measured)
    threads = floor["threads"]
    assert {kind for kind, _ in threads} == {"floor", "router"}
    assert threads[("floor", "main")] > 0.0 and threads[("floor", "Zenoh rx")] > 0.0
    assert threads[("router", "Zenoh rx")] > 0.0 and set(floor["queued"]) == set(threads)
    assert sum(threads.values()) == pytest.approx(floor["cpu"], abs=0.03)


@pytest.mark.serial
def test_the_skeleton_runs_the_fleets_processes_on_the_bytes_a_fleet_recorded(tmp_path):
    import json

    from bridge.clock import parse_clock
    from fleet.launch.launcher import run_fleet
    from fleet.options import RunOptions
    from fleet.scenario import load_scenario
    from fleet.studies.bench import _recorded_payloads, bench_skeleton, circle_scenario_toml
    from recordings.mcap_file import iter_messages
    from recordings.tlog import split_frames

    scenario = tmp_path / "circle.toml"
    scenario.write_text(circle_scenario_toml(2, 3.0))
    run_fleet(load_scenario(scenario), RunOptions(), parse_clock("realtime"), tmp_path / "up", fleet="bones")
    payloads = _recorded_payloads(tmp_path / "up" / "run.mcap", "bones")
    report = bytes.fromhex(payloads["report"])
    (tapped,) = (bytes.fromhex(h) for d, h in payloads["taps"] if d == "from_hull")  # one sample, as the agent taps it
    odometry, status = split_frames(tapped)
    assert report == tapped and {"t", "x", "u"} <= set(json.loads(bytes.fromhex(payloads["diag"])))
    assert [int.from_bytes(f[7:10], "little") for f in (bytes.fromhex(payloads["command"]), odometry, status)] == [
        93,
        331,
        375,
    ]

    bones = bench_skeleton(2, 3.0, tmp_path / "up", "bones", tmp_path / "up")
    assert {k for k in bones if k.startswith("cpu_")} == {"cpu_agent", "cpu_hull", "cpu_recorder", "cpu_router"}
    assert bones["cpu"] > 0.0 and bones["late"] < 5.0 and 0.0 < bones["p50"] < 50.0
    for vid in (1, 2):  # each stand-in agent woke on its hull's datagrams and each hull heard the answers
        agent = json.loads((tmp_path / "up" / f"skeleton2-agent-{vid}.json").read_text())
        hull = json.loads((tmp_path / "up" / f"skeleton2-hull-{vid}.json").read_text())
        assert agent["ticks"] >= 20 and hull["ticks"] >= agent["ticks"] and hull["commands"] >= agent["ticks"] - 1
    # the recorder did its real work on them: the diagnostics as recorded, the frames decoded
    topics: dict[str, list[bytes]] = {}
    for channel, _schema, message in iter_messages(tmp_path / "up" / "skeleton2.mcap"):
        topics.setdefault(channel.topic, []).append(bytes(message.data))
    assert set(topics["fleet/skeleton2/vessel/2/diag"]) == {bytes.fromhex(payloads["diag"])}
    assert len(topics["fleet/skeleton2/vessel/1/mavlink/from_hull/ODOMETRY"]) >= 20


@pytest.mark.serial
def test_the_put_benchmark_prices_both_publishers_and_everything_arrives():
    lines = []
    assert bench_put(lines.append, puts=60, rounds=1)
    rows = {line.split()[0]: float(line.split()[1].removesuffix("us")) for line in lines if line.endswith("us")}
    assert set(rows) == {"plain", "advanced"} and all(v > 0 for v in rows.values())
    assert lines[-1] == "received 120 of 120"


def test_the_simulator_benchmark_runs_a_baseline_worktree_and_judges_trajectories_and_outcomes():
    """One call for both of the benchmark's verdicts: each needs a worktree whose kernels compile
    from an empty cache (about 25 s), so the trajectory table and the outcome runs share one."""
    from fleet.studies.simbench import REPO, bench_sim_against

    lines = []
    # HEAD as the baseline: a worktree is made and removed, both trees run the same encounters
    bench_sim_against("HEAD", repeats=1, out=lines.append, duration_s=2.0, outcomes=1, outcome_duration_s=2.0)
    text = "\n".join(lines)
    assert "baseline HEAD" in text and "faster than baseline HEAD" in text
    # the work tree may differ from HEAD, but not in what two simulated seconds of these runs reach
    assert "the same results" in text, text
    for tree in ("current", "baseline HEAD"):  # one run per hull in each tree, each reported as it finishes
        assert sum(line.startswith(f"  {tree} ") for line in lines) == 2, text
    assert "milliampere: 1 runs, arrived 0/0 (baseline/current), 0 flipped" in text, text
    assert "results: the same trajectories" in text, text
    assert not any("cbf-bench-sim-" in line for line in _worktrees(REPO))


def test_a_baseline_that_is_no_commit_is_a_clear_error():
    from fleet.studies.simbench import bench_sim_against

    with pytest.raises(RuntimeError, match="git worktree add no-such-commit"):
        bench_sim_against("no-such-commit", repeats=1, out=lambda line: None, duration_s=1.0)


def _worktrees(repo) -> list[str]:
    import subprocess

    return subprocess.run(
        ["git", "-C", str(repo), "worktree", "list"], capture_output=True, text=True, check=True
    ).stdout.splitlines()
