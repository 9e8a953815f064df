"""The fault schedule and what restarted processes take up from, without starting any process."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bridge.clock import parse_clock
from bridge.config import ConfigError
from bridge.zenoh_auth import access_control
from fleet.launch.faults import UNPLANNED_RESTARTS, FaultSchedule
from fleet.launch.launcher import check_faults
from fleet.scenario import Fault, load_faults, load_scenario, shipped_faults, with_faults
from plant.config import PlantConfig, Resume, StartPose, load_plant_config, plant_config_toml
from plant.hull import Hull
from plant.sitl import TrajectoryLog, read_trajectory, resume
from recordings.recorder import RecorderStats, RouterLink
from vessel_models.loader import load_model

# --- the faults themselves -------------------------------------------------------------------


def test_every_shipped_fault_file_loads_and_fits_both_crossings():
    assert {"router-kill-2s", "router-kill-10s", "agent-restart", "hull-restart", "recorder-restart"} <= set(
        shipped_faults()
    )
    for name in shipped_faults():
        faults, raw = load_faults(name)
        assert faults and raw.startswith(b"#")
        for hull in ("milliampere", "drillship"):
            assert with_faults(load_scenario(f"crossing-{hull}"), faults).faults == faults


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"process": "router", "vessel": 2}, "names no vessel"),
        ({"process": "agent"}, "names its vessel"),
        ({"process": "gcs"}, "one of router, recorder, agent, hull"),
        ({"process": "router", "to_s": 70.0}, "has no to_s"),
        ({"process": "router", "restart_after_s": -1.0}, "restart_after_s must be >= 0"),
        ({"process": "router", "from_s": math.nan}, "from_s must be >= 0"),
    ],
)
def test_a_kill_fault_that_cannot_be_carried_out_is_refused_with_why(fields, message):
    with pytest.raises(ValueError, match=message):
        Fault("kill", **fields)


def test_a_silence_fault_takes_no_restart():
    with pytest.raises(ValueError, match="belong to kill and freeze faults"):
        Fault("silence", vessel=2, from_s=10.0, restart_after_s=1.0)


@pytest.mark.parametrize(
    "kind, fields, message",
    [
        ("freeze", {"process": "hull"}, "names its vessel and a process: one of hull"),
        ("freeze", {"process": "router"}, "names its vessel and a process"),
        ("freeze", {"process": "hull", "vessel": 2}, "needs thaw_after_s > 0"),
        ("freeze", {"process": "hull", "vessel": 2, "thaw_after_s": 0.0}, "needs thaw_after_s > 0"),
        ("freeze", {"process": "hull", "vessel": 2, "thaw_after_s": 1.0, "restart_after_s": 1.0}, "no to_s or"),
        ("kill", {"process": "hull", "vessel": 2, "thaw_after_s": 1.0}, "thaw_after_s belongs to freeze"),
    ],
)
def test_a_freeze_fault_names_a_hull_and_when_it_goes_on(kind, fields, message):
    with pytest.raises(ValueError, match=message):
        Fault(kind, from_s=10.0, **fields)
    assert Fault("freeze", vessel=2, process="hull", from_s=10.0, thaw_after_s=2.0).target == "hull-2"


def test_a_fault_file_with_a_wrong_key_or_vessel_is_a_config_error(tmp_path):
    path = tmp_path / "f.toml"
    path.write_text('[[faults]]\nkind = "kill"\nprocess = "router"\nfrom_s = 1.0\nrestart_after = 2.0\n')
    with pytest.raises(ConfigError, match=r"unknown key 'restart_after'.*restart_after_s"):
        load_faults(path)
    path.write_text('[[faults]]\nkind = "kill"\nprocess = "agent"\nvessel = 9\nfrom_s = 1.0\n')
    faults, _ = load_faults(path)
    with pytest.raises(ConfigError, match=r"vessels \[9\]"):
        with_faults(load_scenario("crossing-milliampere"), faults)
    with pytest.raises(ConfigError, match="unknown faults 'nope'"):
        load_faults("nope")


def test_fleet_up_refuses_kill_faults_in_lockstep_and_a_silence_it_cannot_carry_out():
    sc = load_scenario("crossing-milliampere")
    kill = replace(sc, faults=(Fault("kill", process="router", from_s=5.0, restart_after_s=1.0),))
    with pytest.raises(ConfigError, match="need a realtime clock"):
        check_faults(kill, parse_clock("lockstep"))
    freeze = replace(sc, faults=(Fault("freeze", vessel=2, process="hull", from_s=5.0, thaw_after_s=1.0),))
    with pytest.raises(ConfigError, match="freeze faults need a realtime clock"):
        check_faults(freeze, parse_clock("lockstep"))
    check_faults(freeze, parse_clock("realtime:4"))
    check_faults(kill, parse_clock("realtime:4"))
    coasting = replace(sc, faults=(Fault("silence", vessel=2, from_s=5.0, behaviour="constant_velocity"),))
    with pytest.raises(ConfigError, match="only 'fleet sim' can"):
        check_faults(coasting, parse_clock("realtime:4"))
    for behaviour in ("follow", "brake"):  # the agent goes quiet by itself, in either clock
        quiet = Fault("silence", vessel=2, from_s=5.0, behaviour=behaviour)
        check_faults(replace(sc, faults=(quiet,)), parse_clock("lockstep"))


# --- the schedule, on stand-in processes ----------------------------------------------------


class _Proc:
    def __init__(self, code=None):
        self.returncode = code
        self.signals: list[int] = []

    def poll(self):
        return self.returncode

    def send_signal(self, sig):
        self.signals.append(sig)


class _Child:
    def __init__(self, name, code=None):
        self.name, self.proc = name, _Proc(code)


class _Procs:
    def __init__(self, *names):
        self.children = {n: _Child(n) for n in names}
        self.killed: list[str] = []

    def get(self, name):
        return self.children.get(name)

    def kill(self, child):
        self.killed.append(child.name)
        child.proc.returncode = -9


def test_a_kill_waits_for_simulation_time_and_the_restart_for_wall_time():
    procs = _Procs("router", "agent-2")
    started: list[str] = []
    schedule = FaultSchedule(
        (
            Fault("kill", process="router", from_s=60.0, restart_after_s=2.0),
            Fault("kill", vessel=2, process="agent", from_s=90.0),
        ),
        started.append,
    )
    assert schedule.poll(procs, None, now=0.0) == [] and schedule.poll(procs, 59.9, now=1.0) == []
    assert schedule.poll(procs, 60.0, now=10.0) == ["fault: killed router at t = 60.0 s"]
    assert schedule.poll(procs, 61.0, now=11.9) == [] and started == []
    lines = schedule.poll(procs, 62.0, now=12.0)
    assert started == ["router"] and lines[0].startswith("fault: started router again")
    schedule.poll(procs, 95.0, now=20.0)  # the agent: killed, never started again
    assert procs.killed == ["router", "agent-2"] and started == ["router"]
    assert [e.note for e in schedule.events] == ["", "not restarted"] and schedule.abandoned == ["agent-2"]
    schedule.poll(procs, 200.0, now=30.0)  # each fault fires once
    assert procs.killed == ["router", "agent-2"]


def test_a_freeze_stops_the_hull_at_simulation_time_and_continues_it_after_wall_time():
    import signal

    procs = _Procs("hull-2")
    schedule = FaultSchedule((Fault("freeze", vessel=2, process="hull", from_s=60.0, thaw_after_s=2.0),), print)
    assert schedule.poll(procs, 59.0, now=0.0) == []
    assert schedule.poll(procs, 60.1, now=10.0) == ["fault: stopped hull-2 (SIGSTOP) at t = 60.1 s"]
    hull = procs.get("hull-2").proc
    assert hull.signals == [signal.SIGSTOP] and schedule.poll(procs, 60.1, now=11.9) == []
    lines = schedule.poll(procs, 60.1, now=12.0)
    assert hull.signals == [signal.SIGSTOP, signal.SIGCONT] and lines[0].startswith("fault: continued hull-2 (SIGCONT)")
    (event,) = [e.summary() for e in schedule.events]
    assert event["kind"] == "freeze" and event["at_s"] == 60.1 and event["back_unix"] is not None
    assert procs.killed == [] and schedule.abandoned == []


def test_a_router_or_recorder_that_dies_by_itself_is_started_again_a_few_times_but_not_an_agent():
    started: list[str] = []
    schedule = FaultSchedule((), started.append)
    assert not schedule.died(_Child("agent-1", 1))
    assert not schedule.died(_Child("hull-1", 1))
    for _ in range(UNPLANNED_RESTARTS):
        assert schedule.died(_Child("router", -11))
    assert not schedule.died(_Child("router", -11))  # a router that keeps dying: the run stops
    assert started == ["router"] * UNPLANNED_RESTARTS
    assert all(not e.planned and "code -11" in e.note for e in schedule.events)


# --- what a restarted hull takes up from ------------------------------------------------------


def _hull(vessel="milliampere"):
    return Hull(load_model(vessel).model, np.zeros(6), 0.1, 0.05)


def test_a_resumed_hull_runs_on_from_its_last_state_as_its_fail_safe_would_have():
    # last seen at t = 60 s under a command; the fleet started at unix 1000 and runs at 4x, so
    # at unix 1017.01 it is at t = 68.04 s: the present period is step 680, 80 periods on
    x0 = (10.0, 20.0, math.pi / 4, 1.0, 0.0, 0.0)
    command = (150.0, 150.0, 0.2, 0.2)
    state = Resume(60.0, x0, fleet_start_unix=1000.0, command=command)
    hull = _hull()
    logged = []
    next_tick = resume(hull, state, parse_clock("realtime:4"), now_unix=1017.01, now_mono=500.0, on_step=logged.append)
    assert hull.step == 680 and len(logged) == 80
    # the same as a hull that ran on: the command for the 1 s timeout, then zero thrust
    ref = _hull()
    ref.x, ref.step = x0, 600
    for k in range(80):
        ref.apply(np.array(command) if k < 10 else None)
        ref.advance()
    assert hull.x == ref.x and np.array_equal(hull.applied, ref.applied)
    assert 0.5 < np.hypot(hull.x[0] - x0[0], hull.x[1] - x0[1]) < 8.0  # it went on, and slowed
    # the next period ends at t = 68.1 s, unix 1017.025: 15 ms after now
    assert next_tick == pytest.approx(500.015)


def test_a_resumed_hull_in_lockstep_waits_where_it_was():
    hull = _hull()
    state = Resume(12.3, (1.0, 2.0, 0.5, 0.2, 0.0, 0.0))
    assert resume(hull, state, parse_clock("lockstep"), now_unix=5.0, now_mono=5.0) is None
    assert hull.step == 123 and hull.x == (1.0, 2.0, 0.5, 0.2, 0.0, 0.0)


def test_a_hull_config_with_resume_round_trips_and_without_it_has_no_table(tmp_path):
    base = PlantConfig("milliampere", 2, StartPose(1.0, 2.0))
    assert "resume" not in plant_config_toml(base)
    cfg = replace(base, resume=Resume(60.0, (1.0, 2.0, 0.1, 0.5, 0.0, 0.0), 1234.5, (10.0, 10.0, 0.0, 0.0)))
    path = tmp_path / "hull.toml"
    path.write_text(plant_config_toml(cfg))
    assert load_plant_config(path) == cfg
    with pytest.raises(ValueError, match="finite"):
        Resume(1.0, (math.inf, 0, 0, 0, 0, 0))


def test_the_trajectory_log_reads_back_and_skips_a_torn_last_line(tmp_path):
    path = tmp_path / "hull.trajectory.csv"
    hull = _hull()
    log = TrajectoryLog(path)
    for _ in range(3):
        hull.apply(np.array([100.0, 100.0, 0.1, -0.1]))
        hull.advance()
        log(hull)
    log.close()
    with Path(path).open("a") as handle:
        handle.write("0.4,1.0,2.0")  # a SITL killed mid-line
    back = read_trajectory(path, 4, 0.1)
    assert sorted(back) == [1, 2, 3]
    assert np.array_equal(back[3][0], np.array(hull.x)) and np.array_equal(back[3][1], hull.applied)
    assert read_trajectory(tmp_path / "missing.csv", 4, 0.1) == {}


# --- the recorder's view of its router ---------------------------------------------------------


class _Info:
    def __init__(self):
        self.routers: list[str] = []

    def routers_zid(self):
        return list(self.routers)


class _Session:
    def __init__(self):
        self.info = _Info()


def test_the_recorder_counts_an_outage_of_its_router_only_once_it_had_one():
    session = _Session()
    link = RouterLink(session, every_s=0.0)
    stats = RecorderStats()
    link.check(0.0, stats)  # a peer-mode session, or a router not reached yet: not an outage
    assert stats.outages == 0
    session.info.routers = ["r1"]
    link.check(1.0, stats)
    session.info.routers = []
    link.check(2.0, stats)
    link.check(3.0, stats)
    session.info.routers = ["r2"]
    link.check(4.5, stats)
    assert stats.outages == 1 and stats.outage_s == pytest.approx(2.5)
    assert link.outages[0]["ended"] == "reconnected" and link.outages[0]["s"] == pytest.approx(2.5)


# --- who may offer and ask for the caches -----------------------------------------------------


def test_a_vessel_may_offer_a_cache_only_under_its_own_keys():
    acl = access_control("F", [1, 2])
    rules = {r["id"]: r for r in acl["rules"]}
    own = rules["cache-vessel-2"]
    assert own["flows"] == ["ingress"] and "declare_queryable" in own["messages"] and "reply" in own["messages"]
    assert all(k.startswith("fleet/F/vessel/2/") for k in own["key_exprs"])
    policy = next(p for p in acl["policies"] if p["subjects"] == ["vessel-2"])
    assert "cache-vessel-1" not in policy["rules"] and "recover" not in policy["rules"]
    for observer in ("recorder", "launcher"):
        policy = next(p for p in acl["policies"] if p["subjects"] == [observer])
        assert {"recover", "recover-deliveries"} <= set(policy["rules"])


def test_a_vessels_silence_fault_reaches_its_agent_config_and_round_trips(tmp_path):
    from fleet.options import resolve
    from vehicle_agent.agent_config import SilentWindow, agent_config_toml, load_agent_config

    sc = replace(
        load_scenario("crossing-milliampere"),
        faults=(Fault("silence", 2, 60.0, None, "brake"), Fault("silence", 3, 10.0, 20.0)),
    )
    run = resolve(sc)
    cfg = run.agent_config(2, "F")
    assert cfg.silent == (SilentWindow(60.0, None, "brake"),) and run.agent_config(1, "F").silent == ()
    path = tmp_path / "agent.toml"
    path.write_text(agent_config_toml(cfg))
    assert load_agent_config(path) == cfg
    with pytest.raises(ValueError, match="constant_velocity runs in fleet sim"):
        SilentWindow(1.0, None, "constant_velocity")
