"""The agent driven without Zenoh or a socket: AgentNode objects on an in-memory bus, each with a
plant.hull.Hull, in lockstep. Nothing here opens a session, a port or a process."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import short_scenario

from bridge import diagnostics
from bridge import mavlink_profile as mp
from bridge.clock import Clock
from bridge.vessel_state import VesselState, encode_state
from bridge.zenoh_bus import state_key
from fleet.options import resolve
from fleet.scenario import load_scenario
from fleet.sim import simulate
from plant.hull import Hull
from plant.sitl import hull_state
from vehicle_agent.node import AgentNode
from vehicle_agent.peers import Verdict

FLEET = "mem"


class MemoryBus:
    """Every published sample goes at once to every other node (Zenoh's fan-out, minus the network)."""

    def __init__(self) -> None:
        self.nodes: dict[int, AgentNode] = {}
        self.diagnostics: dict[int, list[dict]] = {}
        self.wall = 0.0

    def publisher(self, vid: int):
        self.diagnostics[vid] = []

        def publish(topic: str, payload: bytes) -> None:
            if topic == "state":
                for other, node in self.nodes.items():
                    if other != vid:
                        node.on_peer_sample(state_key(FLEET, vid), payload, self.wall)
            elif topic == "diag":
                self.diagnostics[vid].append(json.loads(payload))

        return publish


def _fleet(scenario, bus: MemoryBus, lockstep: bool = True):
    clock = Clock(lockstep=lockstep)
    nodes, hulls = {}, {}
    run = resolve(scenario)
    for vid in scenario.ids:
        cfg = run.agent_config(vid, FLEET)
        nodes[vid] = AgentNode(cfg, clock, bus.publisher(vid), wall=lambda: bus.wall)
        plant = scenario.plant_config(vid)
        hulls[vid] = Hull(plant.model(), plant.start_state(), plant.control_period_s, plant.physics_step_s)
    bus.nodes = nodes
    return nodes, hulls


def _step_all(nodes, hulls, bus) -> bool:
    """One lockstep period: every hull reports, every node commands, every hull advances. False: the end."""
    ticks = {vid: nodes[vid].on_own_state(hull_state(hulls[vid]), bus.wall) for vid in nodes}
    if any(t.final for t in ticks.values()):
        for vid, tick in ticks.items():
            nodes[vid].final_command(tick)
            nodes[vid].finish(tick, signing=None, mavlink={})
        return False
    for vid, node in nodes.items():
        assert node.missing_peers(ticks[vid].t) == []  # the bus delivered every peer's state of t_k
        node.deliver(ticks[vid].t, ticks[vid].t)
        cmd = node.act(ticks[vid])
        hulls[vid].apply(np.concatenate([cmd.thrust_n, cmd.azimuth_rad]), armed=cmd.armed)
        hulls[vid].advance()
    bus.wall += 0.1
    return True


def test_agents_on_an_in_memory_bus_reproduce_fleet_sim(tmp_path):
    """The four-vessel milliAmpere crossing, 60 s, through four AgentNodes: the simulator's trajectories
    to 1e-9 m (the same core, the same plant step; states travel as float64 VesselState)."""
    scenario = load_scenario(short_scenario(tmp_path, "crossing-milliampere", 60.0))
    reference = simulate(scenario)
    bus = MemoryBus()
    nodes, hulls = _fleet(scenario, bus)
    x = [np.array([hulls[v].x for v in scenario.ids])]
    while _step_all(nodes, hulls, bus):
        x.append(np.array([hulls[v].x for v in scenario.ids]))
    x = np.array(x)
    assert x.shape == reference.x.shape  # 601 instants x 4 vessels x 6 states
    assert np.max(np.abs(x[:, :, :2] - reference.x[:, :, :2])) < 1e-9
    assert np.max(np.abs(x - reference.x)) < 1e-9
    # the vessels really avoided each other within these 60 s (so the comparison covers the barrier)
    assert any(rec.get("active") for recs in bus.diagnostics.values() for rec in recs)
    for vid in scenario.ids:
        final = bus.diagnostics[vid][-1]
        assert final["done"] and final["counters"]["ticks"] == 600
        assert final["published"] == {"state": 601, "diag": 601}
        assert final["peer_table"]["accepted"] == 3 * 600  # every peer's state of every commanded instant


def _crossing_fleet(tmp_path):
    scenario = load_scenario(short_scenario(tmp_path, "crossing-milliampere", 30.0))
    bus = MemoryBus()
    nodes, hulls = _fleet(scenario, bus)
    return scenario, bus, nodes, hulls


def test_a_peer_that_goes_quiet_is_held_still_where_last_believed(tmp_path):
    scenario, bus, nodes, hulls = _crossing_fleet(tmp_path)
    quiet = scenario.ids[1]
    listener = nodes[scenario.ids[0]]
    for _ in range(20):
        _step_all(nodes, hulls, bus)
    last = listener.peers.latest[quiet]
    del nodes[quiet]  # it stops taking part (the bus holds the same table): no more states from it
    hull = hulls.pop(quiet)
    for k in range(60):  # 6 s > the 5 s peer timeout
        ticks = {vid: nodes[vid].on_own_state(hull_state(hulls[vid]), bus.wall) for vid in nodes}
        for vid, node in nodes.items():
            missing = node.missing_peers(ticks[vid].t)
            assert missing == ([quiet] if k == 0 else [])  # waited for once, then not until it speaks
            if missing:
                node.go_on_without(missing, ticks[vid].t)
        for vid, node in nodes.items():
            node.deliver(ticks[vid].t, ticks[vid].t)
            cmd = node.act(ticks[vid])
            hulls[vid].apply(np.concatenate([cmd.thrust_n, cmd.azimuth_rad]))
            hulls[vid].advance()
    t = listener.last_odometry[0]
    ids, rows, ages = listener.peers.snapshot(t)
    row = rows[ids.index(quiet)]
    assert ages[ids.index(quiet)] == pytest.approx(t - last.stamp_s) and ages[ids.index(quiet)] > 5.0
    np.testing.assert_array_equal(row, [last.north_m, last.east_m, 0.0, 0.0])  # still, where last heard
    assert listener.counters.lockstep_timeouts == 1 and hull.step == 20


def test_repeats_future_stamps_garbage_and_strangers_are_counted_not_taken(tmp_path):
    scenario, bus, nodes, hulls = _crossing_fleet(tmp_path)
    me, peer = scenario.ids[0], scenario.ids[1]
    node = nodes[me]
    for _ in range(3):
        _step_all(nodes, hulls, bus)
    held = node.peers.latest[peer]
    key = state_key(FLEET, peer)
    said_again = VesselState(
        peer, held.seq + 1, held.stamp_s, held.north_m, held.east_m, held.v_north_m_s, held.v_east_m_s
    )
    future = VesselState(peer, held.seq + 2, held.stamp_s + 100.0, 0.0, 0.0, 0.0, 0.0)
    node.on_peer_sample(key, encode_state(said_again), bus.wall)
    node.on_peer_sample(key, encode_state(future), bus.wall)
    node.on_peer_sample(key, b"\x00garbage", bus.wall)
    node.on_peer_sample(state_key(FLEET, 999), encode_state(future), bus.wall)  # nobody of this fleet
    node.on_peer_sample(state_key(FLEET, peer), encode_state(VesselState(me, 0, 0.0, 0, 0, 0, 0)), bus.wall)
    counts = node.peer_inputs[peer]
    assert counts[Verdict.REPEAT.value] == 1 and counts[Verdict.FUTURE.value] == 1
    assert node.counters.peer_rejected == 2  # the garbage and the state claiming another id
    assert node.counters.peer_unknown_id == 1
    assert node.peers.latest[peer] is held  # nothing of that reached the belief
    assert _step_all(nodes, hulls, bus)  # and the fleet goes on


def test_every_record_of_a_run_validates_against_the_schema(tmp_path):
    """The diagnostics module's schema against real records (waiting, tick, final) of in-memory agents;
    the observer's decoder takes each one back unchanged."""
    jsonschema = pytest.importorskip("jsonschema")
    scenario, bus, nodes, hulls = _crossing_fleet(tmp_path)
    while _step_all(nodes, hulls, bus):
        pass
    validator = jsonschema.Draft202012Validator(diagnostics.JSON_SCHEMA)
    records = [rec for recs in bus.diagnostics.values() for rec in recs]
    assert len(records) == len(scenario.ids) * 301
    for rec in records:
        validator.validate(rec)
        assert diagnostics.decode(json.dumps(rec).encode(), 4, 30.0) == rec
    waiting = diagnostics.encode_tick(0.0, np.zeros(6), np.zeros(4), None, status="waiting")
    validator.validate(json.loads(waiting))
    with pytest.raises(jsonschema.ValidationError):
        validator.validate({**records[0], "surprise": 1})  # a key nobody documented is an error


def test_a_command_is_the_controllers_output_and_the_final_one_is_disarmed(tmp_path):
    scenario, _, nodes, hulls = _crossing_fleet(tmp_path)
    node = nodes[scenario.ids[0]]
    tick = node.on_own_state(mp.HullState(0.0, *hulls[scenario.ids[0]].x), 0.0)
    for vid, other in nodes.items():
        if vid != scenario.ids[0]:
            other.on_own_state(hull_state(hulls[vid]), 0.0)
    node.deliver(0.0, 0.0)
    cmd = node.act(tick)
    assert cmd.armed and cmd.lockstep and cmd.sim_time_s == 0.0
    np.testing.assert_array_equal(np.concatenate([cmd.thrust_n, cmd.azimuth_rad]), node.u_last)
    last = node.final_command(tick)
    assert not last.armed and np.all(last.thrust_n == 0.0)
    np.testing.assert_array_equal(last.azimuth_rad, node.u_last[2:])


@pytest.mark.parametrize("behaviour", ["follow", "brake"])
def test_a_silence_fault_carried_out_by_the_agent_gives_the_simulators_run(tmp_path, behaviour):
    """fleet up runs a silence fault in the silent vessel's own agent (it stops publishing; with
    brake it also stops listening and is stopped); fleet sim runs it on its links. Same core, same
    trajectories: the milliAmpere crossing with braking rows, vessel 2 silent from 20 s to 45 s."""
    from dataclasses import replace

    from fleet.scenario import Fault
    from vehicle_agent.core.barrier import RowVariant

    base = load_scenario(short_scenario(tmp_path, "crossing-milliampere", 60.0))
    scenario = replace(base, barrier_rows=RowVariant.BRAKING, faults=(Fault("silence", 2, 20.0, 45.0, behaviour),))
    reference = simulate(scenario)
    bus = MemoryBus()
    nodes, hulls = _fleet(scenario, bus)
    x = [np.array([hulls[v].x for v in scenario.ids])]
    while True:
        ticks = {vid: nodes[vid].on_own_state(hull_state(hulls[vid]), bus.wall) for vid in nodes}
        if any(t.final for t in ticks.values()):
            break
        for vid, node in nodes.items():
            if missing := node.missing_peers(ticks[vid].t):  # lockstep: waited for once, then not
                node.go_on_without(missing, ticks[vid].t)
            node.deliver(ticks[vid].t, ticks[vid].t)
            cmd = node.act(ticks[vid])
            hulls[vid].apply(np.concatenate([cmd.thrust_n, cmd.azimuth_rad]), armed=cmd.armed)
            hulls[vid].advance()
        bus.wall += 0.1
        x.append(np.array([hulls[v].x for v in scenario.ids]))
    x = np.array(x)
    assert np.max(np.abs(x - reference.x)) < 1e-9
    silent = nodes[2].counters
    assert silent.muted_states == 250  # 20.0 <= t < 45.0
    assert silent.deaf_dropped == (3 * 250 if behaviour == "brake" else 0)
    assert reference.holding.any()  # the others held for the lost vessel: the rule was exercised
