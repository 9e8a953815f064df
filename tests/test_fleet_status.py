"""fleet up's live table (fleet.cli.progress.FleetStatus): its rows are each vessel's newest
record, found without going over the run's records at every call (no process)."""

from __future__ import annotations

import io
import random

from fleet.cli.progress import FleetStatus


def _record(vid: int, step: int) -> dict:
    return {"t": step * 0.1, "x": [float(vid), float(step), 0.0], "status": "solved", "peers": [], "h": []}


def test_the_rows_follow_the_newest_step_of_every_vessel_however_the_records_arrive():
    rng = random.Random(5)
    stream = io.StringIO()
    status = FleetStatus(steps=200, stream=stream)
    records: dict[int, dict[int, dict]] = {1: {}, 2: {}, 3: {}}
    arrivals = [(vid, step) for vid in records for step in range(201)]
    rng.shuffle(arrivals)  # out of order, and several between calls
    arrivals += [(2, 7), (3, 150)]  # steps said twice
    while arrivals:
        k = rng.randint(1, 6)
        for vid, step in arrivals[:k]:
            records[vid][step] = _record(vid, step)
        del arrivals[:k]
        status(records)
        for vid, r in records.items():
            if r:
                assert status._newest[vid] == max(r), (vid, status._newest[vid], max(r))
    # the plain (no terminal) output: one block per decile of the slowest vessel, the last at 20.0 s
    blocks = stream.getvalue().split("vessel ")[1:]
    assert len(blocks) >= 2 and "20.0" in blocks[-1]
    for vid in records:
        assert f"{vid:>6} {20.0:8.1f}" in blocks[-1]
