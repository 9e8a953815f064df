"""What a run's recording says about the run: scenario, options, vessel geometry, provenance.

The replay needs hull outlines, thruster positions and d_min to draw a run; they are written
into the file as metadata (``run`` and ``vessels``) so that a recording is self-describing and
``recordings`` never has to load a vessel model or know about control.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from fleet.scenario import Scenario, goal_pose, start_state
from recordings.recorder import run_metadata_base


def vessels_metadata(scenario: Scenario) -> dict[str, str]:
    spec = scenario.spec()
    model = spec.model
    barrier = scenario.barrier_params(spec)
    out = {}
    for entry in scenario.vessels:
        out[str(entry.id)] = json.dumps(
            {
                "model": model.name,
                "length_m": model.length_m,
                "beam_m": model.beam_m,
                "thrusters_xy_m": [[t.x_m, t.y_m] for t in model.thrusters],
                "f_min_n": model.limits.f_min_n,
                "f_max_n": model.limits.f_max_n,
                "d_min_m": barrier.d_min_m,
                "start": [float(v) for v in start_state(entry)[:3]],
                "goal": [float(v) for v in goal_pose(entry)],
                "controlled": entry.controlled,
            }
        )
    return out


def recording_metadata(scenario: Scenario, options, clock, fleet: str) -> dict[str, dict[str, str]]:
    spec = scenario.spec()
    run = {
        **run_metadata_base(),
        "scenario": scenario.name,
        "scenario_file": str(scenario.source),
        "fleet": fleet,
        "clock": str(clock),
        "options": json.dumps(asdict(options), default=str, sort_keys=True),
        "ids": json.dumps(list(scenario.ids)),
        "d_min_m": str(scenario.barrier_params(spec).d_min_m),
        "control_period_s": str(scenario.control_period_s),
        "duration_s": str(scenario.duration_s),
        "origin_latitude_deg": repr(scenario.origin.latitude_deg),
        "origin_longitude_deg": repr(scenario.origin.longitude_deg),
    }
    return {"run": run, "vessels": vessels_metadata(scenario)}


def write_metadata_file(path: Path, metadata: dict[str, dict[str, str]]) -> None:
    path.write_text(json.dumps(metadata, indent=1, sort_keys=True))


def load_metadata_file(path: Path) -> dict[str, dict[str, str]]:
    data = json.loads(Path(path).read_text())
    if not isinstance(data, dict) or not all(
        isinstance(v, dict) and all(isinstance(x, str) for x in v.values()) for v in data.values()
    ):
        raise ValueError(f"{path}: expected {{name: {{key: string}}}}")
    return data
