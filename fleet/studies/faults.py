"""``fleet faults``: each shipped fault file on each hull's crossing, as a fleet of processes.

A run is ``fleet up`` of a hull's four-vessel crossing (600 s, braking rows, the deadlock
resolution the library runs them with, the silent-peer rule on) at ``realtime:4`` with one
fault file of ``fleet/faults`` (``none``: no fault, the baseline of the same day). Judged per
run, from the run's own outputs:

- the smallest distance over d_min, and whether every vessel arrived;
- what fleet up's collector missed (``carried``: vessel-steps without diagnostics) and what
  Zenoh's recovery knows it could not fetch (``unrecovered``);
- messages lost on the way to the recording, counted against what was published: every agent's
  final record says how many messages it published on each key (state, diagnostics, the two
  MAVLink taps), and the recording's files, together and without repeats, say how many of them
  arrived. An agent that was started again is counted from its restart on (the killed process
  took its own count with it);
- the recorder's outage counters (``outages``, ``outage_s``) over all of the run's files.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import replace
from pathlib import Path

from bridge.clock import parse_clock
from fleet.options import RunOptions
from fleet.results.metrics import summarize
from fleet.scenario import load_faults, load_scenario, shipped_faults, with_faults
from fleet.studies.encounters import deadlock_resolution
from fleet.studies.parallel import write_csv
from vehicle_agent.core.barrier import RowVariant

SCENARIOS = {"milliampere": "crossing-milliampere", "drillship": "crossing-drillship"}
DURATION_S = 600.0  # as fleet silence: a vessel that held needs the time to reach its goal
CLOCK = "realtime:4"
TOPICS = ("state", "diag", "mavlink/to_hull", "mavlink/from_hull")
SAFE_RATIO = 0.98


def fault_names() -> list[str]:
    return ["none", *shipped_faults()]


def scenario_for(vessel: str, fault: str):
    sc = load_scenario(SCENARIOS[vessel])
    sc = replace(
        sc,
        name=f"{sc.name}-{fault}",
        duration_s=DURATION_S,
        barrier_rows=RowVariant.BRAKING,
        deadlock_resolution=deadlock_resolution(vessel),
    )
    return sc if fault == "none" else with_faults(sc, load_faults(fault)[0])


def recorded_counts(files: list[Path], fleet: str, since_unix: dict[int, float]) -> dict[tuple[int, str], int]:
    """Messages on each (vessel, key) across the run's files, each counted once; a vessel in
    ``since_unix`` only from that instant (its agent's restart) on. A file whose recorder was
    killed is read up to its last whole chunk."""
    from recordings.mcap_file import iter_payloads

    prefix = f"fleet/{fleet}/vessel/"
    wanted: set[str] = set()  # topics already found to be one of the counted keys
    seen: set[tuple[str, bytes]] = set()
    counts: dict[tuple[int, str], int] = {}

    def want(topic: str) -> bool:
        if topic in wanted:
            return True
        if not topic.startswith(prefix):
            return False
        vid_text, _, key = topic[len(prefix) :].partition("/")
        if key in TOPICS and vid_text.isdigit():
            wanted.add(topic)
            return True
        return False

    for path in files:
        for topic, log_time, _publish_time, data in iter_payloads(path, want):
            vid_text, _, key = topic[len(prefix) :].partition("/")
            vid = int(vid_text)
            if log_time < since_unix.get(vid, 0.0) * 1e9:
                continue
            # by content: every payload is unique (a state's seq and stamp, a record's t, a signed
            # frame's timestamp); a repeat's publish time can differ between files (a heartbeat
            # takes the recorder's latest time of its vessel)
            ident = (topic, hashlib.blake2b(data, digest_size=16).digest())
            if ident in seen:  # a file that began with what the caches held repeats the last one's end
                continue
            seen.add(ident)
            counts[(vid, key)] = counts.get((vid, key), 0) + 1
    return counts


def recorder_counters(files: list[Path]) -> dict[str, float]:
    """The recorders' own counters, summed over the files (a killed recorder's file has none)."""
    from recordings.mcap_file import read_metadata

    total = {"outages": 0, "outage_s": 0.0, "missed": 0, "unrecovered": 0}
    for path in files:
        counters = read_metadata(path).get("recorder", {})
        for key in total:
            total[key] += type(total[key])(float(counters.get(key, 0)))
    return total


def run_case(vessel: str, fault: str, out_dir: Path) -> dict:
    from fleet.launch.launcher import run_fleet

    sc = scenario_for(vessel, fault)
    fleet = "f" + hashlib.blake2b(f"{vessel}{fault}{time.time()}".encode(), digest_size=4).hexdigest()
    started = time.perf_counter()
    run = run_fleet(sc, RunOptions(), parse_clock(CLOCK), out_dir, fleet=fleet)
    wall = time.perf_counter() - started
    s = summarize(run.result)
    restarted = {
        int(e["process"].split("-")[1]): e["back_unix"]
        for e in run.faults
        if e["process"].startswith("agent-") and e.get("back_unix") is not None
    }
    counts = recorded_counts(run.recordings, fleet, restarted)
    published = lost = 0
    for vid, final in run.final.items():
        for key in TOPICS:
            n = int(final.get("published", {}).get(key, 0))
            published += n
            lost += max(0, n - counts.get((vid, key), 0))
    rec = recorder_counters(run.recordings)
    row = {
        "vessel": vessel,
        "fault": fault,
        "min_distance_ratio": round(s["min_distance_m"] / s["d_min_m"], 4),
        "safe": s["min_distance_m"] >= SAFE_RATIO * s["d_min_m"],
        "arrived": bool(s["arrived"]),
        "died": " | ".join(run.died),
        "carried": run.carried_ticks,
        "unrecovered": run.diagnostics_unrecovered + int(rec["unrecovered"]),
        "published": published,
        "lost": lost,
        "recordings": len(run.recordings),
        "outages": int(rec["outages"]),
        "outage_s": round(rec["outage_s"], 2),
        "faults": json.dumps(run.faults),
        "wall_s": round(wall, 1),
    }
    (out_dir / "faults-row.json").write_text(json.dumps(row, indent=1))
    return row


def describe(r: dict) -> str:
    return (
        f"{r['vessel']:11s} {r['fault']:17s} min {r['min_distance_ratio']:.3f} d_min  "
        f"{'arrived' if r['arrived'] else 'NOT ARRIVED'}  lost {r['lost']}/{r['published']}  "
        f"carried {r['carried']}  outages {r['outages']} ({r['outage_s']} s)  files {r['recordings']}"
    )


def run_study(vessels, faults, out: Path, say=print) -> list[dict]:
    rows = []
    total = len(vessels) * len(faults)
    for n, (vessel, fault) in enumerate(((v, f) for v in vessels for f in faults), start=1):
        say(f"[{n}/{total}] {vessel} {fault} ...")
        row = run_case(vessel, fault, out / f"{vessel}-{fault}")
        rows.append(row)
        say(f"[{n}/{total}] {describe(row)}")
        write_csv(out / "faults.csv", rows)
    return rows
