"""Real processes: agents over Zenoh, hulls over MAVLink, on loopback with explicit ports.

Every test checks afterwards that no process it started is still running (each process's
command line carries the test's own temporary directory, so this is exact).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import SHIPPED, as_the_wire_carries, write_plant_config
from helpers import leftovers as _leftovers
from helpers import short_scenario as _short

from bridge.clock import parse_clock
from fleet.launch.launcher import free_port, run_fleet
from fleet.options import RunOptions
from fleet.results.metrics import summarize
from fleet.scenario import load_scenario
from fleet.sim import simulate

pytestmark = pytest.mark.process  # every test here starts processes


@pytest.mark.parametrize(
    ("scenario", "duration_s"),
    [
        pytest.param("crossing-drillship", 250.0, id="crossing-drillship"),
        pytest.param("crossing-90-milliampere", 260.0, id="crossing-90-milliampere"),
        pytest.param("crossing-drillship", 400.0, id="crossing-drillship-400s", marks=pytest.mark.long),
        pytest.param("crossing-90-milliampere", 400.0, id="crossing-90-milliampere-400s", marks=pytest.mark.long),
    ],
)
def test_lockstep_fleet_reproduces_the_simulator(tmp_path, scenario, duration_s):
    """fleet up --clock lockstep is the same computation as fleet sim with the wire's rounding:
    every vessel's position within 1e-6 m at every step of the simulator's states as ODOMETRY
    carries them (float32; the raw float64 states differ from those by up to 7e-7 m) and the same
    commands. The default runs end once every vessel has arrived (the barrier works from 26 s to
    119 s of the drillship crossing and from 30 s to 54 s of the 90-degree one; they arrive at
    197 s and 234 s); ``-m long`` (make test-long) runs the full 400 s, station keeping included.
    The 90-degree crossing uses the braking rows (the library's), so the agents' cooperative-peer
    lists, the exact-thrust corrections and the deadlock resolution's settings are tested too.
    The milliAmpere crossing is reproduced the same way, under fuzzing, in test_fuzz.py."""
    sc = load_scenario(_short(tmp_path, scenario, duration_s))
    out = tmp_path / "up"
    run = run_fleet(sc, RunOptions(), parse_clock("lockstep"), out, fleet=f"t{tmp_path.name[-8:]}")
    assert run.died == [] and run.carried_ticks == 0 and run.deadline_misses == 0 and run.lockstep_timeouts == 0
    distributed = run.result
    reference = simulate(sc, RunOptions(wire=True))
    gap = np.linalg.norm(distributed.x[:, :, :2] - as_the_wire_carries(reference)[:, :, :2], axis=-1)
    assert gap.max() < 1e-6
    np.testing.assert_allclose(distributed.u, reference.u, atol=1e-9 * sc.spec().model.limits.f_max_n)
    # every vessel's rows, as its diagnostics carry them: the same rows, the same shortfalls
    assert np.array_equal(np.isnan(distributed.row_slack), np.isnan(reference.row_slack))
    np.testing.assert_allclose(np.nan_to_num(distributed.row_slack), np.nan_to_num(reference.row_slack), atol=1e-9)
    assert np.array_equal(distributed.row_active, reference.row_active)
    summary = summarize(distributed)
    assert summary["min_distance_m"] >= 0.98 * summary["d_min_m"] and summary["success"]
    assert (out / "timeseries.csv").exists() is False  # run_fleet returns the result; fleet up writes files
    assert len(list((out / "logs").glob("*.log"))) == 2 + 2 * len(sc.vessels)  # router, recorder, hulls, agents
    assert _leftovers(str(tmp_path)) == []


def _solo(tmp_path: Path) -> Path:
    """One drillship going 20 m north-east in 300 s (no peers)."""
    solo = tmp_path / "solo.toml"
    head, _, _ = (SHIPPED / "crossing-drillship.toml").read_text().partition("[[vessels]]")
    solo.write_text(
        head.replace("duration_s = 400.0", "duration_s = 300.0")
        + "[[vessels]]\nid = 1\nstart = { north_m = -10.0, east_m = -10.0, yaw_deg = 45.0 }\n"
        + "goal = { north_m = 10.0, east_m = 10.0 }\n"
    )
    return solo


def _drive_solo(tmp_path: Path, hull_extra: tuple[str, ...] = ()) -> list[dict]:
    """Start a hull and an agent by hand (chosen ports, Zenoh peer to peer) and let the agent
    drive the hull for the whole scenario; return the agent's diagnostics."""
    import zenoh

    from bridge.zenoh_bus import loopback_config, vessel_key

    solo = _solo(tmp_path)
    mav_port, zenoh_port = free_port(socket.SOCK_DGRAM), free_port()  # MAVLink over UDP, Zenoh over TCP
    cfg = tmp_path / "agent-1.toml"
    made = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "agent-config", str(solo), "--id", "1", "--fleet", "solo"],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    )
    cfg.write_text(made.stdout)
    hull_argv = [
        sys.executable,
        "-m",
        "plant.sitl",
        "--config",
        str(write_plant_config(solo, 1, tmp_path)),
        "--mavlink",
        f"udpin:127.0.0.1:{mav_port}",
        *hull_extra,
    ]
    agent_argv = [
        sys.executable,
        "-m",
        "vehicle_agent.agent",
        "--config",
        str(cfg),
        "--mavlink",
        f"udpout:127.0.0.1:{mav_port}",
        "--zenoh-mode",
        "peer",
        "--zenoh-connect",
        f"tcp/127.0.0.1:{zenoh_port}",
    ]
    hull = subprocess.Popen(hull_argv, stderr=subprocess.PIPE, text=True)
    agent = None
    records: list[dict] = []
    try:
        with zenoh.open(loopback_config(zenoh_port, listen=True)) as session:
            sub = session.declare_subscriber(vessel_key("solo", 1, "diag"), zenoh.handlers.FifoChannel(1 << 14))
            agent = subprocess.Popen(agent_argv, stderr=subprocess.PIPE, text=True)
            deadline = time.monotonic() + 120.0
            while time.monotonic() < deadline and not (records and records[-1]["done"]):
                sample = sub.try_recv()
                if sample is None:
                    if agent.poll() is not None:
                        break
                    time.sleep(0.005)
                    continue
                records.append(json.loads(sample.payload.to_bytes()))
            sub.undeclare()
        assert records and records[-1]["done"], "the agent never finished"
        assert agent.wait(timeout=30) == 0
    finally:
        for proc in (agent, hull):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=10)
    return records


@pytest.mark.serial
def test_agent_drives_a_separately_started_hull(tmp_path):
    """As a user would: a hull on a chosen UDP port, an agent pointed at it, Zenoh peer-to-peer on
    a chosen loopback port. The agent brings the hull to its goal."""
    records = _drive_solo(tmp_path)
    last = records[-1]
    assert last["t"] == pytest.approx(300.0) and len(records) == 3001  # 300 s at 10 Hz, and the final state
    assert np.hypot(last["x"][0] - 10.0, last["x"][1] - 10.0) < 0.2  # 1 % of the 20 m square
    assert _leftovers(str(tmp_path)) == []


@pytest.mark.serial
def test_a_ground_station_nobody_here_wrote_sees_the_boat(tmp_path):
    """MAVProxy on the hull's second endpoint while the agent drives it; its telemetry log, read by
    pymavlink's mavlogdump.py, shows a surface boat whose positions match the hull's own state."""
    from bridge.mavlink_profile import geodetic_to_ned

    gcs_port = free_port(socket.SOCK_DGRAM)
    tlog = tmp_path / "gcs.tlog"
    bin_dir = Path(sys.executable).parent
    mavproxy = subprocess.Popen(
        [
            sys.executable,
            str(bin_dir / "mavproxy.py"),
            f"--master=udpin:127.0.0.1:{gcs_port}",
            "--non-interactive",
            f"--logfile={tlog}",
            f"--state-basedir={tmp_path}",
        ],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and not tlog.exists():  # MAVProxy is up once its log exists
            assert mavproxy.poll() is None
            time.sleep(0.05)
        records = _drive_solo(tmp_path, ("--gcs", f"udpout:127.0.0.1:{gcs_port}"))
    finally:
        mavproxy.send_signal(__import__("signal").SIGINT)
        killed = False
        try:
            output, _ = mavproxy.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            mavproxy.kill()  # what it had not written to its log yet is lost
            killed = True
            output, _ = mavproxy.communicate()
    assert "Detected vehicle 1:1" in output
    dump = subprocess.run(
        [
            sys.executable,
            str(bin_dir / "mavlogdump.py"),
            "--types",
            "HEARTBEAT,GLOBAL_POSITION_INT",
            "--format",
            "json",
            str(tlog),
        ],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    messages = [json.loads(line) for line in dump.stdout.splitlines() if line.startswith("{")]
    boats = [m for m in messages if m["meta"]["type"] == "HEARTBEAT" and m["data"]["type"] == 11]
    positions = [m["data"] for m in messages if m["meta"]["type"] == "GLOBAL_POSITION_INT"]
    # once (a fresh clone's serial pass) the log held neither; say what MAVProxy said if it happens again
    said = f"MAVProxy {'killed after 20 s' if killed else 'exited'}, {tlog.stat().st_size} B of log: {output[-1500:]}"
    assert boats and len(positions) > 20, said
    truth = {round(r["t"] * 1000): r["x"] for r in records}
    matched = 0
    for p in positions:
        x = truth.get(p["time_boot_ms"])
        if x is None:  # sent before the first command (t = 0 repeats) or between diagnostics
            continue
        north, east = geodetic_to_ned(p["lat"] * 1e-7, p["lon"] * 1e-7)
        assert abs(north - x[0]) < 0.02 and abs(east - x[1]) < 0.02  # 1e-7 degree is about 1 cm
        matched += 1
    assert matched > 20
    moved = {p["lat"] for p in positions}
    assert len(moved) > 10  # the boat was seen moving
    assert _leftovers(str(tmp_path)) == []


@pytest.mark.serial
def test_realtime_fleet_is_safe_and_reports_deadline_misses(tmp_path):
    """realtime:5 (nobody waits for anybody): safe, and the misses are counted, not hidden."""
    sc = load_scenario(_short(tmp_path, "crossing-drillship", 60.0))
    run = run_fleet(sc, RunOptions(), parse_clock("realtime:5"), tmp_path / "up", fleet=f"r{tmp_path.name[-8:]}")
    summary = summarize(run.result)
    assert run.died == []
    assert summary["min_distance_m"] >= 0.98 * summary["d_min_m"]
    # two tallies of the same misses: the agents' own counters, and the 'late' flags of the records
    # fleet up received; the second can fall short only by records that never reached it
    counted = sum(final["counters"]["deadline_misses"] for final in run.final.values())
    assert run.deadline_misses <= counted <= run.deadline_misses + run.carried_ticks
    # the hulls' clocks start together: each first command went out at its start instant (it is
    # computed ahead of it), not a controller step later; 0.3-1.8 ms measured with 16 vessels at 1x
    late_starts = [final["counters"]["start_late_us"] for final in run.final.values()]
    assert len(late_starts) == 4 and max(late_starts) < 20_000, late_starts
    assert run.carried_ticks < 0.2 * run.result.x.shape[0] * 4
    # what fleet up says of the timing: the same misses, over the records it holds, and every
    # agent measured its peers' states on arrival
    timing = run.timing(parse_clock("realtime:5"))
    assert run.ticks_on_record + run.carried_ticks >= run.result.x.shape[0] * 4 - 4
    assert timing["late_tick_percent"] == round(100 * run.deadline_misses / run.ticks_on_record, 3)
    assert 0 < timing["peer_latency_p50_ms"] <= timing["peer_latency_p99_ms"]
    # the realtime run approximates the lockstep one: same encounter, the same places at 60 s
    # give or take the timing (measured 0.02-0.64 m at 5x on a loaded 2-core machine; at 10x,
    # on a day this machine ran 40 % slower, up to 2.3 m: that is why this runs at 5x)
    reference = simulate(sc, RunOptions(wire=True))
    gap = np.max(np.linalg.norm(run.result.x[-1, :, :2] - reference.x[-1, :, :2], axis=-1))
    assert gap < 1.0, f"the realtime run ended {gap:.2f} m from the lockstep one"
    assert _leftovers(str(tmp_path)) == []


@pytest.mark.serial
def test_killing_an_agent_mid_run(tmp_path):
    """SIGKILL to one agent: its hull goes to zero thrust within its timeout, the others go on and
    keep their distance, and the death is reported. The distance counts where the dead vessel's
    hull really drifted (its own trajectory log): with the paper's rows the others hold it still
    where last heard of after the peer timeout, and it drifted into them (0.663 d_min); braking
    rows carry it forward at its last velocity and take it whole (the silent-peer rule)."""
    import signal

    from vehicle_agent.core.barrier import RowVariant

    sc = load_scenario(_short(tmp_path, "crossing-drillship", 80.0))
    held: dict = {}

    def on_start(procs):
        held["procs"] = procs

    def progress(fraction):  # the launcher's own progress: the slowest vessel's share of the run
        if fraction >= 0.35 and "killed_at" not in held:
            victim = next(c for c in held["procs"].children if c.name == "agent-2")
            victim.proc.send_signal(signal.SIGKILL)
            held["killed_at"] = fraction

    run = run_fleet(
        sc,
        RunOptions(barrier_rows=RowVariant.BRAKING),
        parse_clock("realtime:5"),
        tmp_path / "up",
        fleet=f"k{tmp_path.name[-8:]}",
        on_start=on_start,
        progress=progress,
    )
    assert "killed_at" in held
    assert len(run.died) == 1 and run.died[0].startswith("agent-2 exited with code -9")
    hull_log = (tmp_path / "up" / "logs" / "hull-2.log").read_text()
    line = next(ln for ln in hull_log.splitlines() if "fail-safe from" in ln)
    # "fail-safe from t = A s: newest delivered command from t = B s (timeout 1 s)" (B: when it arrived):
    # A - B within the timeout + a period
    a = float(line.split("fail-safe from t = ")[1].split(" s")[0])
    b = float(line.split("command from t = ")[1].split(" s")[0])
    assert 0.0 < a - b <= 1.0 + 0.1 + 1e-9
    assert 20.0 < b < 60.0  # it died mid-run (at 35 % of 80 s), not at the start or the end
    assert run.filled_from_hulls > 0.9 * run.carried_ticks > 0  # the dead vessel's steps, from its hull
    summary = summarize(run.result)
    assert summary["min_distance_m"] >= 0.98 * summary["d_min_m"]
    assert _leftovers(str(tmp_path)) == []


def _fleet_up_running(tmp_path: Path, prefix: str) -> tuple[subprocess.Popen, Path]:
    """``fleet up crossing-drillship`` as a user would start it, once its status table is moving
    and all eleven of its processes (launcher, router, recorder, 4 hulls, 4 agents) are up."""
    err = tmp_path / "up.err"
    with err.open("w") as handle:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "fleet.cli",
                "up",
                "crossing-drillship",
                "--out",
                str(tmp_path / "up"),
                "--fleet",
                f"{prefix}{tmp_path.name[-8:]}",
            ],
            stdout=subprocess.DEVNULL,
            stderr=handle,
        )
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline and " solved " not in err.read_text():
        if proc.poll() is not None:
            raise AssertionError(err.read_text())
        time.sleep(0.1)
    if " solved " not in err.read_text() or len(_leftovers(str(tmp_path), wait_s=0.0)) != 11:
        proc.kill()
        raise AssertionError(f"fleet up did not get under way: {err.read_text()[-500:]}")
    return proc, err


@pytest.mark.serial
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_fleet_up_stops_every_child_within_5_s(tmp_path, sig):
    import signal

    proc, err = _fleet_up_running(tmp_path, "s")
    try:
        sent = time.monotonic()
        proc.send_signal(getattr(signal, sig))
        code = proc.wait(timeout=10.0)
        gone = time.monotonic()
        while _leftovers(str(tmp_path), wait_s=0.0) and time.monotonic() - sent < 10.0:
            time.sleep(0.05)
            gone = time.monotonic()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 130 and "interrupted" in err.read_text()
    assert _leftovers(str(tmp_path)) == []
    assert gone - sent < 5.0


@pytest.mark.serial
def test_a_launcher_killed_outright_leaves_nothing_behind(tmp_path):
    """SIGKILL gives fleet up no chance to clean up: its children notice they were orphaned and go."""
    import signal

    proc, _ = _fleet_up_running(tmp_path, "o")
    try:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert _leftovers(str(tmp_path), wait_s=10.0) == []


@pytest.mark.serial
def test_an_agent_that_exits_without_its_final_record_does_not_keep_fleet_up_waiting(tmp_path):
    """In realtime a final record can be lost (publishers drop when congested) or refused; fleet up
    then counts the agent as died after a grace period instead of waiting for ever."""
    from fleet.launch.launcher import FINAL_RECORD_WAIT_S, Child, Fleet, _finished_silently

    quiet = subprocess.Popen([sys.executable, "-c", "pass"])
    quiet.wait()
    procs = Fleet([Child("agent-3", quiet, tmp_path / "agent-3.log", True)])
    exited_at: dict[int, float] = {}
    assert _finished_silently(procs, set(), exited_at, 100.0) == []  # just noticed: give it time
    assert _finished_silently(procs, {3}, exited_at, 200.0) == []  # its record came
    assert _finished_silently(procs, set(), exited_at, 100.0 + FINAL_RECORD_WAIT_S + 0.1) == [3]
    # on a slow host the final record can still be queued behind others: the wait runs only while
    # nothing is queued
    exited_at.clear()
    assert _finished_silently(procs, set(), exited_at, 100.0) == []
    assert _finished_silently(procs, set(), exited_at, 100.0 + FINAL_RECORD_WAIT_S + 0.1, backlog=True) == []
    assert _finished_silently(procs, set(), exited_at, 100.0 + FINAL_RECORD_WAIT_S + 0.2) == []
    assert _finished_silently(procs, set(), exited_at, 100.0 + 2 * FINAL_RECORD_WAIT_S + 0.2) == [3]
