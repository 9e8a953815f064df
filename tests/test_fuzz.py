"""Fuzzing a running fleet: malformed input at every entry point, nothing moves, everything is counted.

A lockstep milliAmpere crossing runs as processes (fleet up: router, recorder, 4 hulls, 4 agents,
signed MAVLink, Zenoh with access control) while tests/fuzzing.py, holding vessel 2's
credentials and every vessel's signing key (the strongest position short of being the vessel),
sends malformed input to each entry point: the peer-state key, the diagnostics key and a MAVLink
tap key on Zenoh, every hull's and every agent's MAVLink port. Afterwards: no process died,
each process's counters hold exactly the inputs sent to it, the recording holds every sample,
and the trajectories are the simulator's without the fuzzer, so the smallest distance is the
undisturbed one (>= 0.98 d_min). This is also the test that the milliAmpere fleet of processes
reproduces the simulator (test_fleet_processes.py does the drillship and the 90-degree crossing).

The default run sends 200 inputs per entry point and ends at 260 s, once every vessel has
arrived (at 232 s; the barrier works from 27 s to 136 s); ``pytest -m fuzz`` (``make fuzz``)
sends 10 000 structured ones (hypothesis) plus 2 000 random byte strings per entry point, over
the full 400 s crossing.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from helpers import as_the_wire_carries, leftovers, run_fleet_beside, short_scenario

from bridge.clock import parse_clock
from bridge.mavlink_input import REJECTIONS
from fleet.options import RunOptions
from fleet.results.metrics import summarize
from fleet.scenario import load_scenario
from fleet.sim import simulate
from recordings.mcap_file import iter_messages, read_metadata

pytestmark = pytest.mark.process  # every test here starts processes

FUZZER = Path(__file__).with_name("fuzzing.py")
VICTIM = 2  # the vessel whose credentials the fuzzer holds


def _rejections(row: dict) -> int:
    """Inputs under a peer's key refused (docs/entry-points.md): not accepted, not a harmless repeat."""
    kept = {"received", "offered", "after_end", "repeat", "delivered:accepted", "delivered:restarts"}
    kept.add("delivered:repeat")
    return sum(v for k, v in row.items() if k not in kept)


def _refused(summary: dict) -> int:
    return sum(summary["inputs"].get(k, 0) for k in REJECTIONS) + sum(summary["invalid"].values())


@pytest.mark.parametrize(
    ("n", "n_random", "duration_s"),
    [
        pytest.param(150, 50, 260.0, id="smoke"),
        pytest.param(10_000, 2_000, 400.0, id="full", marks=pytest.mark.fuzz),
    ],
)
@pytest.mark.serial
def test_malformed_input_at_every_entry_point_moves_nothing_and_is_counted(tmp_path, n, n_random, duration_s):
    sc_path = short_scenario(tmp_path, "crossing-milliampere", duration_s)
    sc = load_scenario(sc_path)
    fleet = f"z{tmp_path.name[-8:]}"
    inputs = sc.spec().model.n_inputs

    # draw the inputs first, on an idle machine: during the run only sending is left
    drawn = tmp_path / "inputs.pickle"
    config = {"vessel": VICTIM, "n": n, "n_random": n_random, "seed": 6, "end_s": duration_s, "inputs": inputs}
    (tmp_path / "draw.json").write_text(json.dumps(config))
    made = subprocess.run(
        [sys.executable, str(FUZZER), "generate", str(tmp_path / "draw.json"), str(drawn)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert made.returncode == 0, made.stderr[-3000:]
    print("\ndrawn:", made.stdout.strip())

    def fuzzer(procs, router):
        args = {c.name: c.proc.args for c in procs.children}
        out = tmp_path / "up"
        targets = []
        for entry in sc.vessels:
            hull_args = args[f"hull-{entry.id}"]
            port = int(hull_args[hull_args.index("--mavlink") + 1].rsplit(":", 1)[1])
            key = str(out / "keys" / f"vessel-{entry.id}.key")
            targets.append({"name": f"hull-{entry.id}", "kind": "hull", "port": port, "key_file": key, "thrusters": 2})
        send = {
            **config,
            "inputs_file": str(drawn),
            "router": router,
            "fleet": fleet,
            "credentials": str(out / "zenoh" / f"vessel-{VICTIM}.credentials"),
            "start_after_s": 2.0,
            "mavlink": targets,
            "agents": {
                f"agent-{e.id}": next(c.proc.pid for c in procs.children if c.name == f"agent-{e.id}")
                for e in sc.vessels
            },
            "agent_keys": {f"agent-{e.id}": str(out / "keys" / f"vessel-{e.id}.key") for e in sc.vessels},
        }
        path = tmp_path / "fuzz.json"
        path.write_text(json.dumps(send))
        return [sys.executable, str(FUZZER), "send", str(path)]

    clock = parse_clock("lockstep")
    run, (out, err, code) = run_fleet_beside(fuzzer, 600, sc, RunOptions(), clock, tmp_path / "up", fleet)
    assert code == 0, err[-3000:]
    report = json.loads(out.strip().splitlines()[-1])
    print("\nfuzz report:", json.dumps(report, indent=1))
    assert report["finished_before_end"], "the run ended before the fuzzer was done: make the scenario longer"

    # nothing died, and the fleet did exactly what it does undisturbed
    assert run.died == [] and run.lockstep_timeouts == 0 and run.recorder_exit == 0
    assert run.carried_ticks == 0 and run.deadline_misses == 0
    logs = tmp_path / "up" / "logs"
    hull_lines = {}
    for entry in sc.vessels:
        text = (logs / f"hull-{entry.id}.log").read_text()
        line = next((ln for ln in text.splitlines() if ln.startswith(f"hull-sitl {entry.id}: stopped")), None)
        assert line is not None, f"hull {entry.id} did not stop cleanly: {text[-2000:]}"
        hull_lines[entry.id] = json.loads(line.split("; inputs ", 1)[1])
    reference = simulate(sc, RunOptions(wire=True))
    gap = np.linalg.norm(run.result.x[:, :, :2] - as_the_wire_carries(reference)[:, :, :2], axis=-1)
    assert gap.max() < 1e-6, f"the fuzzed fleet left the undisturbed trajectory by {gap.max():.2e} m"
    np.testing.assert_allclose(run.result.u, reference.u, atol=1e-6 * reference.spec.model.limits.f_max_n)
    summary = summarize(run.result)
    assert summary["min_distance_m"] >= 0.98 * summary["d_min_m"] and summary["success"], summary
    print(f"smallest distance {summary['min_distance_m']:.3f} m, d_min {summary['d_min_m']:.3f} m")

    # every entry point got its share, and the kernel dropped none of it
    for name in ("state", "diag", "tap"):
        assert report["zenoh"][name]["sent"] >= n + n_random, (name, report["zenoh"][name])
    for name, row in report["mavlink"].items():
        assert row["sent"] >= n + n_random, (name, row)
        assert row["kernel_drops"] == 0, f"{name}: the kernel dropped {row['kernel_drops']} datagrams"

    print("hull 1 inputs:", json.dumps(hull_lines[1]))
    print("agent 1 MAVLink inputs:", json.dumps(run.final[1]["inputs"]["mavlink"]))
    print("agent 1 peer inputs:", json.dumps(run.final[1]["inputs"]["peers"]))
    print("fleet up rejected diagnostics:", run.rejected_diagnostics)
    print("recorder:", json.dumps(read_metadata(run.recording)["recorder"]))

    # MAVLink: each hull and each agent refused exactly what was sent to it; the genuine link, nothing
    for entry in sc.vessels:
        hull = hull_lines[entry.id]
        assert _refused(hull) == report["mavlink"][f"hull-{entry.id}"]["sent"], hull
        assert hull["inputs"]["datagrams"] == hull["inputs"]["accepted"] + sum(
            hull["inputs"].get(k, 0) for k in REJECTIONS
        )
        agent = run.final[entry.id]["inputs"]["mavlink"]
        assert _refused(agent) == report["mavlink"][f"agent-{entry.id}"]["sent"], agent
        assert run.final[entry.id]["counters"]["inbox_overflow"] == 0

    # peer states: at every agent, each peer's key carried that peer's states, all accepted but the
    # repeats of its t_0 state (it says it again until the start), and the victim's key exactly
    # the fuzzer's inputs more, all refused
    steps = round(sc.duration_s / sc.control_period_s)
    for vid in (e.id for e in sc.vessels):
        for pid, row in run.final[vid]["inputs"]["peers"].items():
            fuzz = report["zenoh"]["state"]["sent"] if int(pid) == VICTIM else 0
            assert _rejections(row) == fuzz, (vid, pid, row)
            assert row["delivered:accepted"] == steps, (vid, pid, row)
    assert run.final[VICTIM]["counters"]["own_key"] >= report["zenoh"]["state"]["sent"]

    # fleet up's observer refused every diagnostics input
    assert run.rejected_diagnostics == report["zenoh"]["diag"]["sent"]

    # the recording holds every sample: the victim's genuine ones and the fuzzer's, decodable or not
    counts: Counter[str] = Counter(channel.topic for channel, _, _ in iter_messages(run.recording))
    base = f"fleet/{fleet}/vessel/{VICTIM}"
    published = run.final[VICTIM]["published"]
    for topic, name in (("state", "state"), ("diag", "diag"), ("mavlink/to_hull", "tap")):
        kept = counts[f"{base}/{topic}"] + counts[f"{base}/{topic}/_undecodable"]
        assert kept == published[topic] + report["zenoh"][name]["sent"], (topic, kept, published[topic])
    stats = read_metadata(run.recording)["recorder"]
    assert stats["dropped"] == "0", stats
    assert int(stats["missed"]) < 0.01 * int(stats["received"]), stats  # the fuzzer's numbers are not losses
    assert re.fullmatch(r"\d+", stats["undecodable"]) and int(stats["undecodable"]) > 0
    assert leftovers(str(tmp_path)) == []
