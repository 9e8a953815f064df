"""Message delay, loss and faults in the fleet of processes (lockstep, loopback, explicit ports).

Every impaired lockstep run here is also run in the in-process simulator with the same seed:
the processes must reproduce it (the impairment is drawn per link and message from the seed,
so nothing depends on timing). Each test checks that no process it started is left.
"""

from __future__ import annotations

import json
import math
import re
import sys
from collections import defaultdict

import numpy as np
import pytest
from helpers import SHIPPED, leftovers, run_fleet_beside, short_scenario

from bridge.clock import parse_clock
from bridge.impairment import ImpairmentConfig, parse_spec
from fleet.launch.launcher import run_fleet
from fleet.options import RunOptions
from fleet.results.metrics import summarize
from fleet.scenario import load_scenario
from fleet.sim import simulate
from recordings.mcap_file import iter_messages

pytestmark = pytest.mark.process  # every test here starts processes

Z999 = 3.2905  # two-sided 99.9 % normal quantile: the confidence of the loss-rate bounds


def _diagnostics(mcap) -> dict[int, list[dict]]:
    """Every agent's per-tick diagnostics, from the run's recording."""
    out: dict[int, list[dict]] = defaultdict(list)
    for channel, _, message in iter_messages(mcap):
        m = re.fullmatch(r"fleet/[^/]+/vessel/(\d+)/diag", channel.topic)
        if m:
            out[int(m.group(1))].append(json.loads(message.data))
    return out


def _reproduces(run, reference) -> None:
    gap = np.linalg.norm(run.result.x[:, :, :2] - reference.x[:, :, :2], axis=-1)
    assert gap.max() < 1e-3, f"the processes left the simulator's trajectory by {gap.max():.2e} m"
    limit = 1e-6 * reference.spec.model.limits.f_max_n
    np.testing.assert_allclose(run.result.u, reference.u, atol=limit)


@pytest.mark.parametrize(
    "duration_s", [250.0, pytest.param(400.0, id="400s", marks=pytest.mark.long)], ids=lambda d: f"{d:g}s"
)
def test_delay_and_loss_on_every_peer_link_and_a_hull_link_that_drops(tmp_path, duration_s):
    """The milliAmpere crossing, 200 ms delay and 20 % loss on every peer link, the
    delay-aware barrier; hull 1's command link drops for 10 s and comes back; agent 3's own
    state arrives 0.1 s late. Shows: the fleet reproduces the simulator; every delivered peer
    state is first used exactly 0.2 s after its stamp, later only by whole lost periods; the
    loss rates match 20 % within a 99.9 % bound; hull 1 fails safe for exactly the ticks its
    newest command is older than the 1 s timeout; the fleet keeps >= 0.98 d_min. The default run
    ends at 250 s, once every vessel has arrived (at 219-221 s; the barrier works from 26 s to
    152 s); ``-m long`` runs the full 400 s."""
    sc = load_scenario(short_scenario(tmp_path, "crossing-milliampere", duration_s))
    impairment = ImpairmentConfig(
        seed=11,
        rules=(
            parse_spec("peer:delay_s=0.2,loss=0.2"),
            parse_spec("to_hull:1:outages=60-70"),
            parse_spec("from_hull:3:delay_s=0.1"),
        ),
    )
    options = RunOptions(impairment=impairment, delay_aware=True)
    out = tmp_path / "up"
    run = run_fleet(sc, options, parse_clock("lockstep"), out, fleet=f"i{tmp_path.name[-8:]}")
    assert run.died == [] and run.carried_ticks == 0 and run.lockstep_timeouts == 0
    reference = simulate(sc, RunOptions(impairment=impairment, delay_aware=True, wire=True))
    _reproduces(run, reference)
    summary = summarize(run.result)
    assert summary["min_distance_m"] >= 0.98 * summary["d_min_m"] and summary["success"]

    # the links' own counts: exactly the simulator's, and the loss rate as configured
    offered = lost = 0
    for final in run.final.values():
        for name, counters in final["links"].items():
            expected = reference.link_counters[name]
            assert {k: counters[k] for k in ("offered", "lost")} == {k: expected[k] for k in ("offered", "lost")}
            if name.startswith("peer:"):
                n, p = counters["offered"], 0.2
                assert abs(counters["lost"] / n - p) <= Z999 * math.sqrt(p * (1 - p) / n), name
                offered, lost = offered + n, lost + counters["lost"]
    assert abs(lost / offered - 0.2) <= Z999 * math.sqrt(0.16 / offered)

    # when each peer state was used: the age of the newest one at every tick
    period = sc.control_period_s
    fresh = total = 0
    for vid, records in _diagnostics(run.recording).items():
        for rec in records:
            if rec["done"] or rec["t"] < 0.2 - 1e-9 or "peer_age_s" not in rec:
                continue
            for age in rec["peer_age_s"]:
                lost_periods = (age - 0.2) / period
                assert lost_periods > -1e-6, f"vessel {vid} used a state {age} s old at t = {rec['t']}: too early"
                assert abs(lost_periods - round(lost_periods)) < 1e-6  # later only by whole periods
                fresh += abs(age - 0.2) < 1e-6
                total += 1
    assert abs(fresh / total - 0.8) <= Z999 * math.sqrt(0.16 / total)

    # hull 1: the outage loses the commands stamped [60, 70); the one of 59.9 s is held until it is
    # older than 1 s, so zero thrust from 61.0 s to 69.9 s: 90 ticks, as the simulator counts
    log = (out / "logs" / "hull-1.log").read_text()
    assert "fail-safe from t = 61.00 s" in log and "commands again from t = 70.00 s" in log
    assert re.search(r"fail-safe ticks 90\b", log), log[-300:]
    assert reference.link_counters["to_hull:1"]["failsafe_ticks"] == 90
    assert reference.link_counters["to_hull:1"]["lost_outage"] == 100
    assert leftovers(str(tmp_path)) == []


_INJECTOR = r"""
import struct, sys, time, zenoh
from bridge.vessel_state import VesselState, decode_state, encode_state
from bridge.zenoh_auth import read_credentials
from bridge.zenoh_bus import client_config, state_key, vessel_key
router, fleet, n, credentials = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
with zenoh.open(client_config([router], read_credentials(credentials))) as s:
    states = s.declare_subscriber(state_key(fleet, 1), zenoh.handlers.RingChannel(64))
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # begin once the run is under way
        if decode_state(states.recv().payload.to_bytes()).stamp_s >= 2.0:
            break
    pub = s.declare_publisher(state_key(fleet, 2), congestion_control=zenoh.CongestionControl.BLOCK)
    other = s.declare_publisher(state_key(fleet, 3), congestion_control=zenoh.CongestionControl.BLOCK)
    diag = s.declare_publisher(vessel_key(fleet, 2, "diag"), congestion_control=zenoh.CongestionControl.BLOCK)
    for k in range(n):
        pub.put(encode_state(VesselState(2, 9000 + k, 5000.0 + k, 0.0, 0.0, 0.0, 0.0)))   # from the future
        pub.put(struct.pack("<BBHIddddd", 1, 0, 2, 9000 + k, -500.0 - k, 0, 0, 0, 0))     # before time began
        pub.put(b"\x01\x00garbage")                                                        # not a state
        pub.put(struct.pack("<BBHIddddd", 1, 0, 2, k, float("nan"), 0, 0, 0, 0))          # NaN stamp
        other.put(encode_state(VesselState(2, k, 3.0, 0.0, 0.0, 0.0, 0.0)))               # id 2 on 3's key
        diag.put(b'{"t": "soon", "x": [], "u": []}' if k % 2 else b"\xff not json")        # for the launcher
        time.sleep(0.002)
print("sent", n)
"""


def test_rogue_stamps_garbage_and_a_silent_peer_change_nothing_but_the_counters(tmp_path):
    """While a lockstep drillship crossing runs, a second session with vessel 2's credentials (a
    vessel gone wrong) publishes under vessel 2's key states stamped far in the future and the far
    past, garbage, a NaN stamp and malformed diagnostics (for the launcher), and tries a state
    claiming id 2 under vessel 3's key (the router's access control drops that one); meanwhile
    vessel 2 goes silent for everyone for 10 s (an outage on its peer links). Every rogue message
    is counted where it should be, the trajectories equal the simulator's run without the rogue
    sender, and the silent peer is held, not forgotten: its age grows to 10 s and drops back to 0
    when it speaks again."""
    n = 200
    sc = load_scenario(short_scenario(tmp_path, "crossing-drillship", 40.0))
    impairment = ImpairmentConfig(seed=3, rules=(parse_spec("peer:2>*:outages=10-20"),))
    options = RunOptions(impairment=impairment, delay_aware=True)
    fleet = f"r{tmp_path.name[-8:]}"

    def injector(procs, router):
        return [sys.executable, "-c", _INJECTOR, router, fleet, str(n), str(tmp_path / "up/zenoh/vessel-2.credentials")]

    run, (out, err, _) = run_fleet_beside(injector, 60, sc, options, parse_clock("lockstep"), tmp_path / "up", fleet)
    assert f"sent {n}" in out, err
    assert run.died == [] and run.lockstep_timeouts == 0
    assert run.rejected_diagnostics == n  # the launcher counted every malformed diagnostics sample
    _reproduces(run, simulate(sc, RunOptions(impairment=impairment, delay_aware=True, wire=True)))
    for vid in (1, 3, 4):
        final = run.final[vid]
        table, counters = final["peer_table"], final["counters"]
        assert table["future"] == n and table["stale"] == 0, (vid, table)
        # garbage, NaN and the negative (far-past) stamps under 2's key; the state under 3's key
        # never got past the router
        assert counters["peer_rejected"] == 3 * n, (vid, counters)
        inputs = final["inputs"]["peers"]["2"]
        assert (inputs["size"], inputs["non_finite"], inputs["out_of_range"], inputs["future"]) == (n, n, n, n)
        assert table["conflict"] == 0 and table["restarts"] == 0
    assert run.final[2]["peer_table"]["future"] == 0  # vessel 2 ignores states published under its own key
    ages = {
        r["t"]: r["peer_age_s"][r["peers"].index(2)]
        for r in _diagnostics(run.recording)[1]
        if not r["done"] and "peers" in r
    }
    assert max(ages.values()) == max(ages[t] for t in ages if 10.0 <= t < 20.05)
    assert abs(ages[19.9] - 10.0) < 1e-6 and ages[20.0] == 0.0 and ages[9.9] == 0.0
    assert leftovers(str(tmp_path)) == []


@pytest.mark.serial
def test_realtime_delay_is_wall_time_and_a_restarted_agent_is_heard_again(tmp_path):
    """Realtime at 4x with 0.25 s (wall) on every peer link: the age of the peer states the agents
    use is about 0.25 s x 4 = 1 s of simulation time. Agent 2 is killed mid-run and started again
    (its seq restarts at 0, its hull ran on): the others take its new stream at once."""
    import signal

    sc = load_scenario(short_scenario(tmp_path, "crossing-drillship", 80.0))
    impairment = ImpairmentConfig(seed=2, rules=(parse_spec("peer:delay_s=0.25"),))
    held: dict = {}

    def on_start(procs):
        held["procs"] = procs

    def progress(fraction):
        procs = held["procs"]
        if fraction >= 0.3 and "killed" not in held:
            victim = next(c for c in procs.children if c.name == "agent-2")
            victim.proc.send_signal(signal.SIGKILL)
            victim.proc.wait()
            held["killed"] = fraction
            argv = [a for a in victim.proc.args if a != "--wait-start"]  # the fleet has long started
            procs.spawn("agent-2-again", argv, tmp_path / "up" / "logs", expected_exit=True)

    run = run_fleet(
        sc,
        RunOptions(impairment=impairment),
        parse_clock("realtime:4"),
        tmp_path / "up",
        fleet=f"t{tmp_path.name[-8:]}",
        on_start=on_start,
        progress=progress,
    )
    assert "killed" in held and [d.split()[0] for d in run.died] == ["agent-2"]
    diags = _diagnostics(run.recording)
    ages = [a for vid in (1, 3, 4) for r in diags[vid] if not r["done"] and r["t"] > 5 for a in r["peer_age_s"]]
    median = float(np.median(ages))
    assert 0.95 <= median <= 1.4, median  # 1 s of impairment, plus the transport and a tick's phase
    # agent 2's second life: seq from 0, stamps going on; every other vessel heard it until the end
    restarted = [r for r in diags[2] if r["done"]]
    assert restarted and 0.3 * 800 <= restarted[-1]["published"]["state"] < 800  # a second life, to the end
    seqs = [
        json.loads(m.data)["seq"]
        for channel, _, m in iter_messages(run.recording)
        if channel.topic.endswith("/vessel/2/state")
    ]
    drops = [i for i in range(1, len(seqs)) if seqs[i] < seqs[i - 1]]
    assert len(drops) == 1 and seqs[drops[0]] == 0  # its seq restarted once, at 0
    for vid in (1, 3, 4):
        final = next(r for r in reversed(diags[vid]) if not r["done"])
        assert final["peer_age_s"][final["peers"].index(2)] < 2.0  # fresh, not a held obstacle
        assert run.final[vid]["peer_table"]["restarts"] == 0  # its stamps went on: no special rule needed
    summary = summarize(run.result)
    assert summary["min_distance_m"] >= 0.98 * summary["d_min_m"]
    assert leftovers(str(tmp_path)) == []


def test_a_silent_peer_makes_the_agents_hold_exactly_as_in_the_simulator(tmp_path):
    """A lockstep circle of four milliAmpere ferries with braking rows (the silent-peer rule on
    by default): nobody hears vessel 2 from 20 s to 50 s. The processes reproduce the
    simulator; the diagnostics say from 21 s (1 s after the last state) that vessels 1, 3 and 4
    have lost vessel 2 and hold, until it is heard again at 50 s; vessel 2 lost nobody."""
    path = tmp_path / "circle.toml"
    path.write_text((SHIPPED / "circle-4-milliampere.toml").read_text().replace("duration_s = 500", "duration_s = 80"))
    sc = load_scenario(path)
    impairment = ImpairmentConfig(seed=1, rules=(parse_spec("peer:2>*:outages=20-50"),))
    options = RunOptions(impairment=impairment)
    run = run_fleet(sc, options, parse_clock("lockstep"), tmp_path / "up", fleet=f"s{tmp_path.name[-8:]}")
    assert run.died == [] and run.lockstep_timeouts == 0
    reference = simulate(sc, RunOptions(impairment=impairment, wire=True))
    _reproduces(run, reference)
    np.testing.assert_array_equal(run.result.holding, reference.holding)
    records = _diagnostics(run.recording)
    for vid in (1, 3, 4):
        ticks = [r for r in records[vid] if not r["done"]]
        lost = {round(r["t"], 1) for r in ticks if r["lost"][r["peers"].index(2)]}
        held = {round(r["t"], 1) for r in ticks if r["holding"]}
        assert min(lost) == 21.0 and max(lost) == 49.9, vid  # unheard for more than 1 s: 21.0 .. 49.9
        assert held and held <= lost, vid
    assert not any(any(r["lost"]) for r in records[2] if not r["done"])
    assert summarize(run.result)["min_distance_m"] >= 0.98 * summarize(run.result)["d_min_m"]
    assert leftovers(str(tmp_path)) == []
