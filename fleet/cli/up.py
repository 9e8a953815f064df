"""fleet up: a scenario as a fleet of processes."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from bridge import options
from bridge.config import ConfigError
from fleet.cli.common import EXIT_FAILED_RUN, options_from, report, run_options, scenario_from


def timing_line(timing: dict) -> str:
    """fleet up's line on a realtime run's timing (FleetRun.timing)."""
    line = f"  timing: {timing['late_tick_percent']:.2f} % of ticks late"
    if timing["peer_latency_p50_ms"] is not None:
        line += (
            f", peer states {timing['peer_latency_p50_ms']:.1f} ms old on arrival (median), "
            f"{timing['peer_latency_p99_ms']:.1f} ms (99th percentile)"
        )
    return line + ("" if timing["kept_up"] else "; the host did not keep up")


def register(sub) -> None:
    up = sub.add_parser(
        "up",
        parents=[run_options(), options.clock_options()],
        help="run a scenario as a fleet of processes (agents, hulls, a Zenoh router)",
        description="Spawns a Zenoh router, one hull-sitl and one vehicle-agent per vessel; agents share only "
        "position and velocity over Zenoh and command their hull over MAVLink 2. Writes the same outputs and "
        "summary as 'fleet sim'. Ctrl-C or SIGTERM stops every child.",
    )
    up.add_argument("scenario", help="shipped scenario name or path to a .toml file")
    up.add_argument("--fleet", default="up", help="Zenoh key prefix fleet/<FLEET>/... (default 'up')")
    up.add_argument("--out", type=Path, default=Path("runs/up"), help="outputs and child logs (default runs/up)")
    up.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    up.add_argument("--quiet", action="store_true", help="no progress output")
    up.add_argument(
        "--aligned-ticks",
        action="store_true",
        help="realtime: every hull ticks at the same instants (default: each vessel has its own phase within "
        "the control period, so the processes do not all want the CPU at once)",
    )
    up.add_argument(
        "--no-record", action="store_true", help="do not record the run (default: OUT/run.mcap, every message)"
    )
    up.add_argument(
        "--rerun", action="store_true", help="stream a live view to a Rerun viewer (spawns one unless --rerun-url)"
    )
    up.add_argument(
        "--rerun-url",
        metavar="URL",
        help="live view to this Rerun gRPC endpoint, e.g. rerun+http://127.0.0.1:9876/proxy (implies --rerun)",
    )
    up.add_argument(
        "--foxglove",
        nargs="?",
        const="127.0.0.1:8765",
        metavar="HOST:PORT",
        help="serve the run live to Foxglove (open ws://HOST:PORT in Foxglove; default 127.0.0.1:8765), "
        "from the recorder: the vessels on a map, the 3D scene, distances and barrier values",
    )
    up.add_argument(
        "--no-foxglove-channels",
        action="store_true",
        help="record only the project's own channels, not Foxglove's (LocationFix, FrameTransform, SceneUpdate, ...)",
    )
    up.set_defaults(run=run_up)


def run_up(args: argparse.Namespace) -> int:
    from bridge.clock import parse_clock
    from fleet.cli.progress import FleetStatus
    from fleet.launch.argv import RecorderOptions
    from fleet.launch.launcher import ChildDied, run_fleet
    from fleet.results.metrics import summarize
    from fleet.results.output import write_run

    scenario = scenario_from(args)
    options = options_from(args, scenario)
    if options.uncontrolled:
        scenario.with_uncontrolled(options.uncontrolled)
    if args.foxglove is not None:
        if args.no_foxglove_channels:
            raise ConfigError("fleet up: --foxglove serves the Foxglove channels; drop --no-foxglove-channels")
        if args.no_record:
            raise ConfigError("fleet up: --foxglove is served by the recorder; drop --no-record")
        from recordings.foxglove import parse_address

        try:
            parse_address(args.foxglove)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    try:
        clock = parse_clock(args.clock)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if not args.quiet:
        print(
            f"fleet up {scenario.name}: {len(scenario.vessels)} hulls, {len(scenario.vessels)} agents and a Zenoh "
            f"router, clock {clock}; logs in {args.out}/logs",
            file=sys.stderr,
        )
    start = time.perf_counter()
    try:
        status = FleetStatus(round(scenario.duration_s / scenario.control_period_s), enabled=not args.quiet)
        run = run_fleet(
            scenario,
            options,
            clock,
            args.out,
            fleet=args.fleet,
            status_line=status,
            record=not args.no_record,
            recorder=RecorderOptions(args.rerun_url, args.rerun, args.foxglove, not args.no_foxglove_channels),
            spread_phases=not args.aligned_ticks,
        )
    except ChildDied as exc:
        print(
            f"fleet up: a process died: {exc}; every other process was stopped (logs in {args.out}/logs)",
            file=sys.stderr,
        )
        return EXIT_FAILED_RUN
    wall = time.perf_counter() - start
    summary = summarize(run.result)
    summary.update(
        clock=str(clock),
        deadline_misses=run.deadline_misses,
        carried_ticks=run.carried_ticks,
        filled_from_hulls=run.filled_from_hulls,
        lockstep_timeouts=run.lockstep_timeouts,
        died=run.died,
        recording=None
        if run.recording is None
        else {
            "path": str(run.recording),
            "files": [str(f) for f in run.recordings],
            "recorder_exit": run.recorder_exit,
        },
        faults=run.faults,
        diagnostics_unrecovered=run.diagnostics_unrecovered,
        timing=run.timing(clock),
    )
    if run.died:
        summary["success"] = False
    write_run(run.result, summary, args.out)
    code = report(summary, scenario, wall, args.out, args.json)
    if (timing := summary["timing"]) is not None:  # realtime
        if not args.json:
            print(timing_line(timing))
        if not timing["kept_up"]:
            print(
                f"fleet up: WARNING: this host did not keep up with {len(scenario.vessels)} vessels at {clock}: the "
                "vessels acted on states the host had made old, so this is not what the fleet does in real time; "
                "run fewer vessels, a slower clock (e.g. realtime:0.5) or --clock lockstep",
                file=sys.stderr,
            )
    for reason in run.died:
        print(f"fleet up: {reason}; the run went on without it", file=sys.stderr)
    if len(run.recordings) > 1 and not args.json:
        print(
            "  the recorder was started again: the run is in "
            + ", ".join(str(f) for f in run.recordings)
            + " (each but the last ends where its recorder was killed; docs/recordings.md)"
        )
    if run.recording is not None and not args.json:
        state = "finalised" if run.recorder_exit == 0 else f"recorder exit {run.recorder_exit}"
        print(
            f"  recording {run.recording} ({state}); look at it with\n"
            f"    fleet replay {run.recording} --spawn        (native viewer)\n"
            f"    fleet replay {run.recording} --web          (browser, http://127.0.0.1:9090)\n"
            f"    fleet replay {run.recording} --save run.rrd (headless; open later with 'rerun run.rrd')"
        )
    return EXIT_FAILED_RUN if run.died else code
