"""A fleet of processes that survives a killed agent, hull, router or recorder (fleet.launch.faults).

Each test runs a two-vessel crossing as real processes with one kill or freeze fault from the scenario's
``[[faults]]``, and checks what a user would: the run completes, every vessel arrives, no pair
comes below 0.98 d_min (counting where the hulls really were while nobody reported them), and
no process is left behind.

These six fleets (6 minutes) are a lane of their own, ``make test-restarts``, so that ``make test``
stays inside 15 minutes on two cores. ``make test`` keeps a recorder killed outright
(tests/test_recording_processes.py) and the watchdog test at the end of this file.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from helpers import leftovers

from bridge.clock import parse_clock
from fleet.launch.launcher import run_fleet
from fleet.options import RunOptions
from fleet.results.metrics import summarize
from fleet.scenario import Fault, load_scenario
from fleet.studies.encounters import deadlock_resolution
from fleet.studies.faults import TOPICS, recorded_counts
from recordings.mcap_file import read_metadata
from vehicle_agent.core.barrier import RowVariant

pytestmark = pytest.mark.process

CLOCK = "realtime:8"  # 400 s of crossing in 50 s of wall time (at 10x a milliAmpere hull restart once did not arrive)
KILL_AT_S = 40.0  # under way, 40-50 m from the crossing point
DURATION_S = 400.0  # both arrive by about 235 s undisturbed; a vessel whose agent restarted, later


def _crossing(hull: str, fault: Fault):
    sc = load_scenario(f"crossing-90-{hull}")
    return replace(
        sc,
        duration_s=DURATION_S,
        barrier_rows=RowVariant.BRAKING,
        deadlock_resolution=deadlock_resolution(hull),
        faults=(fault,),
    )


def _judge(run, tmp_path):
    summary = summarize(run.result)
    assert run.died == []
    assert summary["min_distance_m"] >= 0.98 * summary["d_min_m"], summary["min_distance_m"]
    assert summary["arrived"], summary.get("final_position_error_m")
    assert leftovers(str(tmp_path)) == []
    return summary


def _restarted(tmp_path, hull: str, process: str):
    """Vessel 2's ``process`` killed at KILL_AT_S and started again a wall second later: the run
    (judged), the fault's summary entry, and the process's log."""
    fault = Fault("kill", vessel=2, from_s=KILL_AT_S, process=process, restart_after_s=1.0)
    fleet = f"{process[0]}{hull[:2]}"
    run = run_fleet(_crossing(hull, fault), RunOptions(), parse_clock(CLOCK), tmp_path / "up", fleet=fleet)
    _judge(run, tmp_path)
    (event,) = run.faults
    return run, event, (tmp_path / "up" / "logs" / f"{process}-2.log").read_text()


@pytest.mark.restarts  # a lane of its own (make test-restarts): four fleets of 50 s each
@pytest.mark.parametrize("hull", ["milliampere", "drillship"])
def test_an_agent_killed_and_started_again_rejoins_and_arrives(tmp_path, hull):
    run, event, log = _restarted(tmp_path, hull, "agent")
    assert event["process"] == "agent-2" and event["at_s"] >= KILL_AT_S and event["back_after_s"] >= 1.0
    assert "joining the run" in log  # the new agent found its hull running and took up from its odometry
    # while the agent was away nobody reported vessel 2: its hull's own log filled those steps
    assert run.carried_ticks > 0 and run.filled_from_hulls >= run.carried_ticks - 2 * 2
    assert run.final[2]["counters"]["ticks"] > 0


@pytest.mark.restarts
@pytest.mark.parametrize("hull", ["milliampere", "drillship"])
def test_a_hull_killed_and_started_again_resumes_where_it_was(tmp_path, hull):
    run, event, log = _restarted(tmp_path, hull, "hull")
    assert event["process"] == "hull-2" and event["back_after_s"] >= 1.0
    assert "resumed at t = " in log
    resumed_at = float(log.split("resumed at t = ")[1].split(" s")[0])
    # the restarted SITL takes up on the fleet's clock: at least a second of wall time (8 s of the
    # run) after the kill, not where its agent last saw it
    assert resumed_at >= event["at_s"] + 8.0 - 0.2
    # no jump where it took up: the state it resumed from was run forward, not reset
    x = run.result.x[:, 1, :2]
    k = round(resumed_at / run.result.scenario.control_period_s)
    steps = np.linalg.norm(np.diff(x[k - 5 : k + 5], axis=0), axis=1)
    speed_limit = 2.5 if hull == "milliampere" else 1.5  # m/s, above either hull's top speed
    assert steps.max() <= speed_limit * run.result.scenario.control_period_s * 2


@pytest.mark.restarts
def test_a_hull_frozen_and_continued_catches_up_with_the_fleet_and_is_heard_again(tmp_path):
    """Vessel 2's hull SITL stopped (SIGSTOP) for 1.5 wall seconds, 12 s of the run: woken, it
    steps the periods it missed and its states are current again, so its peer takes them."""
    fault = Fault("freeze", vessel=2, from_s=KILL_AT_S, process="hull", thaw_after_s=1.5)
    run = run_fleet(_crossing("milliampere", fault), RunOptions(), parse_clock(CLOCK), tmp_path / "up", fleet="fz")
    _judge(run, tmp_path)
    (event,) = run.faults
    assert event["kind"] == "freeze" and event["back_after_s"] >= 1.5
    log = (tmp_path / "up" / "logs" / "hull-2.log").read_text()
    late = int(log.split("late periods ")[1].split(";")[0])
    assert late >= 0.9 * 1.5 * 80  # 80 periods a wall second at 8x
    # nobody reported vessel 2 while its hull slept (its agent had no odometry): the hull's log fills it
    assert run.carried_ticks > 0 and run.filled_from_hulls >= run.carried_ticks - 2 * 2
    x = run.result.x[:, 1, :2]
    steps = np.linalg.norm(np.diff(x, axis=0), axis=1)
    assert steps.max() <= 2.5 * run.result.scenario.control_period_s * 2  # no jump where it woke
    # vessel 1 heard vessel 2 all the way to the end: the states after the thaw were not stale
    heard = run.final[1]["inputs"]["peers"]["2"]
    assert heard.get("stale", 0) < 10 and heard["offered"] >= 0.9 * run.final[2]["counters"]["ticks"]


@pytest.mark.restarts
def test_a_recorder_and_then_the_router_killed_and_started_again_lose_nothing_on_record(tmp_path):
    """The recorder dies at 30 s and comes back a wall second later, writing run-2.mcap, which
    begins with what the vessels' caches hold; the router dies at 150 s and comes back a wall
    second later, and the vessels go on deaf meanwhile (the silent-peer rule). The two files,
    joined, hold every message every agent published, and the second recorder names the outage.

    The second recorder must be up before the router goes: a recorder takes 3-4 wall seconds to
    start on a slow host, and with the router killed at 60 s (3.75 wall s after the recorder, at
    8x) it sometimes was not, and saw no outage. 150 s leaves 15 wall seconds."""
    faults = (
        Fault("kill", process="recorder", from_s=30.0, restart_after_s=1.0),
        Fault("kill", process="router", from_s=150.0, restart_after_s=1.0),
    )
    fleet = "rt"
    sc = replace(_crossing("milliampere", faults[0]), faults=faults)
    run = run_fleet(sc, RunOptions(), parse_clock(CLOCK), tmp_path / "up", fleet=fleet)
    _judge(run, tmp_path)
    assert [e["process"] for e in run.faults] == ["recorder", "router"]
    assert all(e["back_after_s"] >= 1.0 for e in run.faults)
    router_killed_unix = run.faults[1]["back_unix"] - run.faults[1]["back_after_s"]
    recorder_ready_unix = (tmp_path / "up" / "recorder.ready").stat().st_mtime
    assert recorder_ready_unix < router_killed_unix, "the second recorder was not up when the router was killed"
    assert [p.name for p in run.recordings] == ["run.mcap", "run-2.mcap"] and run.recorder_exit == 0
    assert run.diagnostics_unrecovered == 0
    counts = recorded_counts(run.recordings, fleet, {})
    for vid, final in run.final.items():
        for key in TOPICS:
            assert counts.get((vid, key), 0) == final["published"][key], (vid, key)
    recorder = read_metadata(run.recordings[-1])["recorder"]
    assert int(recorder["from_caches"]) > 0  # it began with what the caches held
    assert int(recorder["outages"]) == 1 and float(recorder["outage_s"]) >= 0.9
    assert int(recorder["unrecovered"]) == 0 and int(recorder["missed"]) == 0
    # every vessel held while it heard nobody, and went on once it heard again
    assert run.result.holding.any(axis=0).all()


@pytest.mark.serial
def test_a_process_stuck_where_no_signal_handler_runs_still_exits_when_told(tmp_path):
    """The exit watchdog (bridge.process): a main thread that never returns to the interpreter
    (here a lock nobody releases; in the wild a Zenoh session that never finished closing)
    cannot run the stop flag's handler, and the process ends anyway, grace_s after SIGTERM."""
    import signal
    import subprocess
    import sys
    import time

    script = (
        "import threading, sys\n"
        "from bridge.process import exit_watchdog, stop_flag\n"
        "stop = stop_flag()\n"
        "exit_watchdog(lambda: False, 0.5, 'stuck')\n"
        "lock = threading.Lock(); lock.acquire()\n"
        "print('stuck', flush=True)\n"
        "lock.acquire()\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "stuck"
        proc.send_signal(signal.SIGTERM)
        began = time.monotonic()
        code = proc.wait(timeout=10.0)
        assert code == 3 and 0.4 < time.monotonic() - began < 5.0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
