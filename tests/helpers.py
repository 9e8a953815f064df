"""What the tests share: finding leftover processes, short scenarios, reading tlogs, a controller's configuration."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

SHIPPED = Path(__file__).resolve().parents[1] / "fleet" / "scenarios"
BIN = Path(sys.executable).parent


def leftovers(marker: str, wait_s: float = 5.0) -> list[str]:
    """Processes whose command line contains ``marker``, after waiting up to ``wait_s`` for them to go."""
    deadline = time.monotonic() + wait_s
    while True:
        out = subprocess.run(["pgrep", "-af", marker], capture_output=True, text=True).stdout
        found = [line for line in out.splitlines() if "pgrep" not in line]
        if not found or time.monotonic() >= deadline:
            return found
        time.sleep(0.05)


def short_scenario(directory: Path, name: str, duration_s: float) -> Path:
    """A shipped scenario cut to ``duration_s`` and written into ``directory``."""
    text, found = re.subn(
        r"^duration_s = .*$", f"duration_s = {duration_s}", (SHIPPED / f"{name}.toml").read_text(), flags=re.M
    )
    assert found == 1, f"{name}.toml has no duration_s line to cut"
    path = directory / f"{name}-{int(duration_s)}s.toml"
    path.write_text(text)
    return path


def mavlogdump_types(tlog: Path) -> Counter[str]:
    """Message counts by type, as pymavlink's own mavlogdump.py reads the file."""
    out = subprocess.run(
        [sys.executable, str(BIN / "mavlogdump.py"), "--format", "json", str(tlog)],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    return Counter(json.loads(line)["meta"]["type"] for line in out.splitlines() if line.startswith("{"))


def run_fleet_beside(companion, timeout_s: float, scenario, options, clock, out_dir: Path, fleet: str):
    """``fleet.launch.launcher.run_fleet`` with a companion process (an impostor, an injector, a fuzzer)
    started once the fleet is up: ``companion(procs, router)`` returns its argv (and may do more).
    Returns the run and the companion's (stdout, stderr, exit code); it never outlives the call."""
    from fleet.launch.launcher import run_fleet

    held: dict = {}

    def on_start(procs):
        router_args = next(c for c in procs.children if c.name == "router").proc.args
        argv = companion(procs, router_args[router_args.index("--listen") + 1])
        held["proc"] = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    try:
        run = run_fleet(scenario, options, clock, out_dir, fleet=fleet, on_start=on_start)
        out, err = held["proc"].communicate(timeout=timeout_s)
    finally:
        if "proc" in held and held["proc"].poll() is None:
            held["proc"].kill()
            held["proc"].communicate()
    return run, (out, err, held["proc"].returncode)


def write_plant_config(scenario: str | Path, vessel_id: int, directory: Path) -> Path:
    """The hull-sitl TOML of one vessel of ``scenario`` (what ``fleet plant-config`` prints), in ``directory``."""
    from fleet.scenario import load_scenario
    from plant.config import plant_config_toml

    path = directory / f"hull-{vessel_id}.toml"
    path.write_text(plant_config_toml(load_scenario(scenario).plant_config(vessel_id)))
    return path


def as_the_wire_carries(result):
    """The simulator's states as an agent decodes them from ODOMETRY (float32), step by step: what a
    lockstep fleet's diagnostics record, so the two can be compared to the last bit."""
    import numpy as np

    from bridge.mavlink_profile import HullState, quantise_state

    steps = zip(result.t, result.x, strict=True)
    return np.array([[quantise_state(HullState(t, *row)).as_array() for row in frame] for t, frame in steps])


def braking_config(spec, **extra):
    """The controller configuration of vessel ``spec`` (vehicle_agent.vessel_spec) with the
    modified algorithm at 10 Hz and braking rows; ``extra`` sets any other field."""
    from vehicle_agent.core.controller import ControllerConfig

    return ControllerConfig(
        model=spec.model,
        pid=spec.pid,
        weights=spec.weights,
        barrier=spec.barrier,
        algorithm="modified",
        control_period_s=0.1,
        barrier_rows="braking",
        **extra,
    )
