"""fleet sim: one scenario in the in-process simulator."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from fleet.cli.common import force_pair, options_from, report, run_options, scenario_from


def register(sub) -> None:
    sim = sub.add_parser(
        "sim",
        parents=[run_options()],
        help="run one scenario in the in-process simulator",
        description="Run a scenario in lockstep in one process and judge it "
        "(smallest distance, arrival, deadlock, thruster utilisation).",
    )
    sim.add_argument("scenario", help="shipped scenario name (see 'fleet scenarios') or path to a .toml file")
    sim.add_argument(
        "--external-force",
        type=force_pair,
        metavar="NORTH_N,EAST_N",
        help="steady force on every hull, fixed in NED (current/wind; not in the paper), e.g. 25,0",
    )
    sim.add_argument(
        "--wire-quantisation",
        action="store_true",
        help="round states and commands as the MAVLink link does (float32), as a distributed run sees them",
    )
    sim.add_argument(
        "--until-settled",
        action="store_true",
        help="end the run once it has settled, as fleet evaluate does: every vessel at rest at its goal for the "
        "steady-state window, no fault to come, no pair able to come closer (summary: simulated_s, settled_at_s)",
    )
    sim.add_argument("--out", type=Path, help="directory for summary.json, timeseries.csv, utilization.csv, run.png")
    sim.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    sim.add_argument("--quiet", action="store_true", help="no progress output")
    sim.set_defaults(run=run_sim)


def run_sim(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from fleet.cli.progress import Progress
    from fleet.results.metrics import summarize
    from fleet.results.output import write_run
    from fleet.sim import simulate

    scenario = scenario_from(args)
    options = options_from(args, scenario)
    options = replace(
        options, external_force_ned_n=args.external_force, wire=args.wire_quantisation, until_settled=args.until_settled
    )
    if options.uncontrolled:
        scenario.with_uncontrolled(options.uncontrolled)  # unknown ids fail here, before running
    if kills := [f for f in scenario.faults if f.kind == "kill"]:
        print(f"fleet sim: {len(kills)} kill fault(s) ignored: they stop processes (fleet up)", file=sys.stderr)
    progress = Progress(f"sim {scenario.name}", enabled=not args.quiet)
    start = time.perf_counter()
    result = simulate(scenario, options, progress=progress)
    wall = time.perf_counter() - start
    summary = summarize(result)
    if args.out:
        write_run(result, summary, args.out)
    return report(summary, scenario, wall, args.out, args.json)
