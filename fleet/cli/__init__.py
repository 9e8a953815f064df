"""``fleet``: run, reproduce and measure the fleet harness from the command line.

Exit codes: 0 the run(s) succeeded; 1 a run finished but failed its criteria (unsafe,
deadlocked or not arrived); 2 bad usage or configuration.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from bridge import arguments
from bridge.config import ConfigError
from vehicle_agent.core.allocation import Algorithm

EXIT_OK, EXIT_FAILED_RUN, EXIT_USAGE = 0, 1, 2


def _add_run_options(parser: argparse.ArgumentParser) -> None:
    """The switches a run takes whether it is simulated in-process or as a fleet of processes."""
    parser.add_argument(
        "--algorithm",
        choices=[a.value for a in Algorithm],
        help="basic = eq. (22), modified = eq. (24); default: the scenario's",
    )
    parser.add_argument(
        "--uncontrolled",
        type=arguments.vessel_id,
        action="append",
        default=[],
        metavar="ID",
        help="vessel ID that allocates without barrier rows (Fig. 4); repeatable",
    )
    parser.add_argument("--no-cbf", action="store_true", help="no barrier rows for anyone (the baseline that collides)")
    parser.add_argument(
        "--barrier-rows",
        choices=["paper", "shared"],
        help="paper = eq. (22b) as printed; shared = half of each pair's constraint between controlled vessels "
        "(docs/design.md); default: the scenario's",
    )
    parser.add_argument(
        "--deadlock-resolution",
        choices=["on", "off"],
        help="starboard bias on/off (off = the paper's plain method); default: the scenario's",
    )
    parser.add_argument(
        "--impair",
        action="append",
        default=[],
        metavar="LINK:SETTINGS",
        help="impair links, on top of the scenario's [impairment] (docs/delay.md): peer:delay_s=0.2,loss=0.2 "
        "(every peer link) | peer:1>2:jitter_s=0.05,jitter=normal | peer:*>3:burst=0.05/0.5 | "
        "to_hull:2:outages=60-70 | from_hull:delay_s=0.1; settings delay_s, jitter_s, jitter (uniform|normal), "
        "loss, burst (p_enter/p_exit[/loss_bad[/loss_good]]), reorder (yes|no), outages (FROM-TO[;FROM-TO]); "
        "repeatable",
    )
    parser.add_argument(
        "--impair-seed", type=arguments.seed, help="seed of the impairment draws (default: the scenario's, or 0)"
    )
    aware = parser.add_mutually_exclusive_group()
    aware.add_argument(
        "--delay-aware",
        dest="delay_aware",
        action="store_const",
        const=True,
        help="delay-aware barrier: peers extrapolated to now, d_min widened by the information's age",
    )
    aware.add_argument(
        "--plain",
        dest="delay_aware",
        action="store_const",
        const=False,
        help="the paper's plain use of the newest peer message (default unless the scenario says otherwise)",
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fleet",
        description="Decentralised CBF collision avoidance inside thruster allocation: "
        "simulate the paper's scenarios, reproduce its figures and Table I, benchmark the QP.",
        epilog="Exit codes: 0 success, 1 a run failed its criteria (unsafe, deadlock, not arrived), 2 usage error.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sub.add_parser("scenarios", help="list the shipped scenarios")

    sim = sub.add_parser(
        "sim",
        help="run one scenario in the in-process simulator",
        description="Run a scenario in lockstep in one process and judge it "
        "(smallest distance, arrival, deadlock, thruster utilisation).",
    )
    sim.add_argument("scenario", help="shipped scenario name (see 'fleet scenarios') or path to a .toml file")
    _add_run_options(sim)
    sim.add_argument(
        "--external-force",
        type=_force_pair,
        metavar="NORTH_N,EAST_N",
        help="steady force on every hull, fixed in NED (current/wind; not in the paper), e.g. 25,0",
    )
    sim.add_argument(
        "--wire-quantisation",
        action="store_true",
        help="round states and commands as the MAVLink link does (float32), as a distributed run sees them",
    )
    sim.add_argument("--out", type=Path, help="directory for summary.json, timeseries.csv, utilization.csv, run.png")
    sim.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    sim.add_argument("--quiet", action="store_true", help="no progress output")

    up = sub.add_parser(
        "up",
        help="run a scenario as a fleet of processes (agents, hulls, a Zenoh router)",
        description="Spawns a Zenoh router, one hull-sitl and one vehicle-agent per vessel; agents share only "
        "position and velocity over Zenoh and command their hull over MAVLink 2. Writes the same outputs and "
        "summary as 'fleet sim'. Ctrl-C or SIGTERM stops every child.",
    )
    up.add_argument("scenario", help="shipped scenario name or path to a .toml file")
    up.add_argument("--clock", default="lockstep", help="lockstep (deterministic, default) | realtime[:SPEED]")
    _add_run_options(up)
    up.add_argument("--fleet", default="up", help="Zenoh key prefix fleet/<FLEET>/... (default 'up')")
    up.add_argument("--out", type=Path, default=Path("runs/up"), help="outputs and child logs (default runs/up)")
    up.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    up.add_argument("--quiet", action="store_true", help="no progress output")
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

    rec = sub.add_parser(
        "record",
        help="record every message of a running fleet into an MCAP file",
        description="Subscribes to fleet/<FLEET>/** and writes every sample (states, diagnostics, the MAVLink "
        "frames agents tap from their hull links) to MCAP, one channel per topic with a schema. The open chunk "
        "is closed every 0.5 s, so a killed recorder loses at most that; SIGINT/SIGTERM finalise the file. "
        "'fleet up' starts one by default.",
    )
    rec.add_argument("--fleet", default="up", help="the fleet's key prefix (default 'up')")
    rec.add_argument("--out", type=Path, required=True, help="the .mcap file to write")
    rec.add_argument(
        "--zenoh-connect", action="append", default=[], metavar="ENDPOINT", help="router endpoint (client mode)"
    )
    rec.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT", help="peer mode: listen here")
    rec.add_argument(
        "--zenoh-credentials-file",
        type=Path,
        metavar="PATH",
        help="user:password for a router that authenticates (recorder.credentials from fleet up or fleet credentials)",
    )
    rec.add_argument("--scenario", help="scenario of the run, for the replay's geometry (fleet up passes its own)")
    rec.add_argument("--metadata-file", type=Path, help="JSON {name: {key: value}} written as MCAP metadata")
    rec.add_argument("--attach", type=Path, action="append", default=[], help="file to attach (repeatable)")
    rec.add_argument(
        "--duration", type=arguments.positive_float, help="stop after this many wall seconds (default: until signalled)"
    )
    rec.add_argument("--ready-file", type=Path, help="write this file once subscribed (fleet up waits for it)")
    rec.add_argument("--exit-with-parent", action="store_true", help="stop (and finalise) when the parent goes away")
    rec.add_argument("--rerun", action="store_true", help="also stream a live view to a spawned Rerun viewer")
    rec.add_argument("--rerun-url", metavar="URL", help="live view to this Rerun gRPC endpoint (implies --rerun)")
    rec.add_argument("--quiet", action="store_true", help="no progress lines")

    replay = sub.add_parser(
        "replay",
        help="turn a recording into a Rerun view (save .rrd, spawn a viewer, or serve the web viewer)",
        description="Builds a Rerun recording on a 'sim_time' timeline: a top-down map (hulls at their pose, "
        "trails, references, d_min circles, thruster force arrows) and time series (smallest distance against "
        "d_min, barrier values, thrust, azimuths, QP status and solve time, message age), with a blueprint.",
    )
    replay.add_argument("file", type=Path, help="a .mcap written by 'fleet record' / 'fleet up'")
    replay.add_argument("--save", type=Path, metavar="OUT.rrd", help="write the Rerun recording here (headless)")
    replay.add_argument("--spawn", action="store_true", help="open it in a native Rerun viewer")
    replay.add_argument("--web", action="store_true", help="serve it in Rerun's web viewer")
    replay.add_argument("--bind", default="127.0.0.1", help="--web: address to bind (default 127.0.0.1)")
    replay.add_argument("--web-port", type=arguments.port, default=9090, help="--web: HTTP port (default 9090)")
    replay.add_argument("--grpc-port", type=arguments.port, default=9876, help="--web: gRPC port (default 9876)")

    recs = sub.add_parser("recordings", help="inspect, recover and export recordings")
    recs_sub = recs.add_subparsers(dest="recordings_command", required=True, metavar="ACTION")
    info = recs_sub.add_parser("info", help="channels, message counts, metadata of a recording")
    info.add_argument("file", type=Path)
    recover = recs_sub.add_parser(
        "recover",
        help="rebuild a killed recorder's file (no summary) into a complete one",
        description="Reads every whole chunk of FILE and writes OUT (default FILE.recovered.mcap) with a fresh "
        "summary and index. The input is not modified.",
    )
    recover.add_argument("file", type=Path)
    recover.add_argument("--out", type=Path)
    tlog = recs_sub.add_parser(
        "export-tlog",
        help="one vessel's MAVLink hull link as a .tlog (mavlogdump.py, MAVProxy, QGroundControl read it)",
    )
    tlog.add_argument("file", type=Path)
    tlog.add_argument("--vessel", type=arguments.vessel_id, required=True, metavar="ID")
    tlog.add_argument("--out", type=Path, help="default: <file>-vessel<ID>.tlog")
    tlog.add_argument(
        "--direction", choices=["both", "to_hull", "from_hull"], default="both", help="which side (default both)"
    )

    router = sub.add_parser("router", help="run a Zenoh router (for agents on several hosts)")
    router.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="e.g. tcp/0.0.0.0:7447 (repeatable; default tcp/0.0.0.0:7447)",
    )
    router.add_argument("--pid-file", help="write the router's process id to this file once it listens")
    router.add_argument(
        "--auth-file",
        metavar="PATH",
        help="users and access control (router-auth.json from 'fleet credentials' or fleet up); without it, "
        "anyone may join",
    )
    router.add_argument(
        "--exit-with-parent",
        action="store_true",
        help="stop when the process that started this one goes away (fleet up sets it)",
    )

    creds = sub.add_parser(
        "credentials",
        help="write Zenoh users and access control for a fleet spread over several hosts",
        description="Writes, into OUT (mode 0700): router-auth.json for 'fleet router --auth-file', and one "
        "user:password file (0600) per vessel (vessel-N.credentials, for 'vehicle-agent --zenoh-credentials-file') "
        "and per observer (recorder, launcher). Vessel N may publish only under fleet/FLEET/vessel/N/ and subscribe "
        "to peers' states and the clock; the recorder may only subscribe; everything else is denied. Copy each file "
        "to the host that needs it, and only there (docs/deployment.md).",
    )
    creds.add_argument("--fleet", required=True)
    creds.add_argument("--vessels", required=True, help="comma list of vessel ids, e.g. 1,2,3,4")
    creds.add_argument("--out", type=Path, required=True)

    agent_cfg = sub.add_parser(
        "agent-config",
        help="print the agent TOML for one vessel of a scenario",
        description="What 'fleet up' writes for each agent; use it to start agents by hand.",
    )
    agent_cfg.add_argument("scenario")
    agent_cfg.add_argument("--id", type=arguments.vessel_id, required=True)
    agent_cfg.add_argument("--fleet", default="up")
    agent_cfg.add_argument("--algorithm", choices=[a.value for a in Algorithm])
    agent_cfg.add_argument(
        "--delay-aware", action="store_true", default=None, help="the delay-aware barrier (default: the scenario's)"
    )

    plant_cfg = sub.add_parser(
        "plant-config",
        help="print the hull SITL TOML for one vessel of a scenario",
        description="What 'fleet up' writes for each hull-sitl; use it to start hulls by hand.",
    )
    plant_cfg.add_argument("scenario")
    plant_cfg.add_argument("--id", type=arguments.vessel_id, required=True)

    paper = sub.add_parser(
        "paper",
        help="run all the paper's cases: Table I beside the paper's, Figs. 2-4",
        description="Runs both crossings with the basic and modified algorithms, with and "
        "without an uncontrolled vessel (8 runs that must succeed), plus the plain-method "
        "and no-CBF checks; writes figures and Table I.",
    )
    paper.add_argument("--out", type=Path, default=Path("runs/paper"), help="output directory (default: runs/paper)")
    paper.add_argument("--jobs", type=arguments.count, help="worker processes (default: one per core)")

    ev = sub.add_parser(
        "evaluate",
        help="run the encounter library and seeded random encounters; a table per vessel",
        description="Runs head-on, 90-degree crossing, overtaking and circles of 3-8 vessels, plus K seeded random "
        "encounters of 4-8 vessels, for each barrier-row variant and deadlock-resolution setting, in parallel. "
        "Prints a table per vessel (share arrived without violation, worst smallest distance, deadlocks, mean "
        "arrival time, QP fallbacks) and writes evaluate.csv, evaluate_summary.csv and evaluate.png.",
    )
    ev.add_argument("--vessel", choices=["milliampere", "drillship", "both"], default="both")
    ev.add_argument(
        "--random",
        type=arguments.int_in(0, 100_000),
        default=10,
        metavar="K",
        help="random encounters per vessel (default 10)",
    )
    ev.add_argument("--seed", type=arguments.seed, default=1, help="seed of the first random encounter (default 1)")
    ev.add_argument("--barrier-rows", default="paper,shared", help="comma list of variants (default paper,shared)")
    ev.add_argument("--deadlock-resolution", default="on,off", help="comma list of on/off (default on,off)")
    ev.add_argument("--jobs", type=arguments.count, help="worker processes (default: one per core)")
    ev.add_argument("--out", type=Path, default=Path("runs/evaluate"), help="output directory (default runs/evaluate)")

    sw = sub.add_parser(
        "sweep",
        help="smallest distance, arrival and QP fallbacks against peer-link delay and loss; the safe envelope",
        description="Runs each hull's four-vessel crossing with the same delay and independent loss on every "
        "peer link, over a grid, with the plain and the delay-aware barrier, in parallel. Prints a table per hull "
        "and barrier and one sentence per hull stating where the fleet stayed >= 0.98 d_min; writes sweep.csv and "
        "sweep.png.",
    )
    sw.add_argument("--vessel", choices=["milliampere", "drillship", "both"], default="both")
    sw.add_argument("--delays", default="0,0.1,0.2,0.5,1,1.5,2", help="comma list of delays, s (default 0..2)")
    sw.add_argument("--losses", default="0,0.2,0.4,0.6,0.8", help="comma list of loss rates (default 0..0.8)")
    sw.add_argument("--seeds", default="1", help="comma list of impairment seeds (default 1)")
    sw.add_argument(
        "--jitter", type=arguments.non_negative_float, default=0.0, help="uniform jitter +- s on every link (default 0)"
    )
    sw.add_argument("--barrier", choices=["plain", "delay-aware", "both"], default="both")
    sw.add_argument(
        "--barrier-rows",
        choices=["paper", "shared"],
        help="barrier rows (default: the scenario's; the crossings use paper)",
    )
    sw.add_argument("--jobs", type=arguments.count, help="worker processes (default: one per core)")
    sw.add_argument("--out", type=Path, default=Path("runs/sweep"), help="output directory (default runs/sweep)")

    enc = sub.add_parser(
        "encounter",
        help="print a seeded random encounter as a scenario file",
        description="The random encounters fleet evaluate runs: N vessels, starts and goals drawn in an area "
        "(at least 2 d_min apart, each travelling at least 40 m at milliAmpere scale), each heading for its goal.",
    )
    enc.add_argument("--vessel", choices=["milliampere", "drillship"], default="milliampere")
    enc.add_argument("--vessels", type=arguments.int_in(2, 64), default=6, metavar="N")
    enc.add_argument("--seed", type=arguments.seed, default=1)

    bench = sub.add_parser(
        "bench",
        help="benchmarks (print a table; CVXPY needed for 'allocation')",
        description="allocation: QP step time against the same QP in CVXPY+OSQP; "
        "sim: in-process real-time factor of the crossing scenarios; scale: N vessels as processes at 1x "
        "(CPU, late ticks, peer latency, memory) and the lockstep real-time factor; recording: recorder "
        "throughput with 32 vessels at 1x and replay speed of a 10-minute 16-vessel recording.",
    )
    bench.add_argument("what", choices=["allocation", "sim", "scale", "recording"])
    bench.add_argument("--sizes", default="4,8,16,32", help="scale: fleet sizes (default 4,8,16,32)")
    bench.add_argument(
        "--seconds", type=arguments.positive_float, default=60.0, help="scale: simulated seconds per size (default 60)"
    )
    bench.add_argument(
        "--samples", type=arguments.count, default=2000, help="allocation: QP instances per case (default 2000)"
    )
    return parser


def _force_pair(text: str) -> tuple[float, float]:
    try:
        north, east = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NORTH_N,EAST_N (two numbers), got {text!r}") from None
    if not all(map(math.isfinite, (north, east))):
        raise argparse.ArgumentTypeError("forces must be finite")
    return north, east


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "scenarios":
            return _scenarios()
        if args.command == "sim":
            return _sim(args)
        if args.command == "up":
            return _up(args)
        if args.command == "evaluate":
            return _evaluate(args)
        if args.command == "sweep":
            return _sweep(args)
        if args.command == "encounter":
            from fleet.studies.encounters import random_encounter

            try:
                print(random_encounter(args.vessel, args.vessels, args.seed)[1], end="")
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
            return EXIT_OK
        if args.command == "record":
            return _record(args)
        if args.command == "replay":
            return _replay(args)
        if args.command == "recordings":
            return _recordings(args)
        if args.command == "router":
            from fleet.launch.router import serve_router

            return serve_router(
                args.listen or ["tcp/0.0.0.0:7447"], args.pid_file, args.exit_with_parent, args.auth_file
            )
        if args.command == "credentials":
            from bridge.zenoh_auth import write_fleet_credentials

            try:
                ids = [int(v) for v in args.vessels.split(",")]
            except ValueError:
                raise ConfigError(f"--vessels {args.vessels!r}: a comma list of integers") from None
            made = write_fleet_credentials(args.out, args.fleet, ids)
            print(f"router: {made.router}")
            for user, path in made.users.items():
                print(f"{user}: {path}")
            return EXIT_OK
        if args.command == "agent-config":
            from fleet.options import RunOptions, resolve
            from fleet.scenario import load_scenario
            from vehicle_agent.agent_config import agent_config_toml

            options = RunOptions(algorithm=args.algorithm, delay_aware=args.delay_aware)
            run = resolve(load_scenario(args.scenario), options)
            print(agent_config_toml(run.agent_config(args.id, args.fleet)), end="")
            return EXIT_OK
        if args.command == "plant-config":
            from fleet.scenario import load_scenario
            from plant.config import plant_config_toml

            print(plant_config_toml(load_scenario(args.scenario).plant_config(args.id)), end="")
            return EXIT_OK
        if args.command == "paper":
            from fleet.studies.paper import run_paper

            return run_paper(args.out, jobs=args.jobs, log=lambda line: print(line, flush=True))
        if args.command == "bench":
            from fleet.studies import bench

            sizes = tuple(int(v) for v in args.sizes.split(","))
            return bench.main(args.what, samples=args.samples, sizes=sizes, seconds=args.seconds)
    except ConfigError as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("fleet: interrupted", file=sys.stderr)
        return 130
    return EXIT_USAGE


def _scenarios() -> int:
    from fleet.scenario import load_scenario, shipped_scenarios

    for name in shipped_scenarios():
        sc = load_scenario(name)
        print(f"{name:28s} {sc.vessel:12s} {len(sc.vessels)} vessels, {sc.duration_s:g} s  {sc.description}")
    return EXIT_OK


def _options(args: argparse.Namespace, scenario):
    from dataclasses import replace

    from bridge.impairment import ImpairmentError, parse_spec
    from fleet.options import RunOptions

    impairment = None
    if args.impair or args.impair_seed is not None:
        try:
            rules = tuple(parse_spec(spec) for spec in args.impair)
        except ImpairmentError as exc:
            raise ConfigError(str(exc)) from None
        impairment = scenario.impairment.with_rules(rules)
        if args.impair_seed is not None:
            impairment = replace(impairment, seed=args.impair_seed)
    return RunOptions(
        algorithm=Algorithm(args.algorithm) if args.algorithm else None,
        uncontrolled=tuple(args.uncontrolled),
        cbf=not args.no_cbf,
        deadlock_resolution=None if args.deadlock_resolution is None else args.deadlock_resolution == "on",
        barrier_rows=args.barrier_rows,
        impairment=impairment,
        delay_aware=args.delay_aware,
    )


def _floats(text: str, name: str, low: float, high: float) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"{name} {text!r}: a comma list of numbers") from None
    if not values or not all(low <= v <= high for v in values):
        raise ConfigError(f"{name} {text!r}: every value in [{low:g}, {high:g}]")
    return values


def _sweep(args: argparse.Namespace) -> int:
    from fleet.studies.sweep import BARRIERS, envelope_sentence, format_table, sweep

    delays = _floats(args.delays, "--delays", 0.0, 60.0)
    losses = _floats(args.losses, "--losses", 0.0, 1.0)
    try:
        seeds = tuple(int(v) for v in args.seeds.split(","))
    except ValueError:
        raise ConfigError(f"--seeds {args.seeds!r}: a comma list of integers") from None
    if not 0.0 <= args.jitter <= 10.0:
        raise ConfigError("--jitter must be in [0, 10] s")
    vessels = ("milliampere", "drillship") if args.vessel == "both" else (args.vessel,)
    barriers = BARRIERS if args.barrier == "both" else (args.barrier,)
    start = time.perf_counter()
    rows = sweep(
        vessels,
        args.out,
        delays=delays,
        losses=losses,
        seeds=seeds,
        barriers=barriers,
        jitter_s=args.jitter,
        rows=args.barrier_rows,
        jobs=args.jobs,
        log=lambda line: print(line, file=sys.stderr, flush=True),
    )
    print()
    for line in format_table(rows):
        print(line)
    print()
    for vessel in vessels:
        print(envelope_sentence(rows, vessel))
    print(f"\n{time.perf_counter() - start:.0f} s; sweep.csv (every run) and sweep.png in {args.out}/")
    return EXIT_OK


def _report(summary: dict, scenario, wall: float, out: Path | None, as_json: bool) -> int:
    from fleet.results.metrics import verdict

    summary["wall_time_s"] = wall
    summary["real_time_factor"] = scenario.duration_s / wall if wall > 0 else None
    if as_json:
        print(json.dumps(summary))
    else:
        u = summary["utilization_percent"]
        print(
            f"{summary['scenario']} ({summary['algorithm']}, {summary['barrier_rows']} rows, "
            f"cbf {'on' if summary['cbf'] else 'off'}, "
            f"deadlock resolution {'on' if summary['deadlock_resolution'] else 'off'}"
            + (", delay-aware barrier" if summary["delay_aware"] else "")
            + (f", uncontrolled {summary['uncontrolled']}" if summary["uncontrolled"] else "")
            + ")"
        )
        if summary["impairment"]["specs"]:
            print(f"  impairment (seed {summary['impairment']['seed']}): {'  '.join(summary['impairment']['specs'])}")
        print(f"  verdict: {verdict(summary)}")
        print(
            f"  smallest distance {summary['min_distance_m']:.3f} m = {summary['min_distance_ratio']:.3f} d_min "
            f"at t = {summary['min_distance_time_s']:.1f} s"
        )
        print(
            f"  largest final position error {summary['max_final_position_error_m']:.3f} m "
            f"(tolerance {summary['arrival_tolerance_m']:g} m); deadlock {summary['deadlock']}"
            + (f" ({summary['deadlock_reason']}, vessels {summary['deadlock_vessels']})" if summary["deadlock"] else "")
        )
        for v in summary["violations"]:
            print(
                f"  below d_min: pair {v['pair']} at {v['min_distance_m']:.2f} m (t = {v['time_s']:.1f} s), "
                f"{v['time_below_d_min_s']:.1f} s below, smallest h {v['min_barrier_value']:.2f}; {v['cause']}"
            )
        print(f"  steady-state utilisation max {u['max']:.3f} %, min {u['min']:.3f} %, mean {u['mean']:.3f} %")
        print(
            f"  QP status counts {summary['qp_status_counts']}; barrier active in "
            f"{100 * summary['cbf_active_fraction']:.1f} % of steps"
        )
        print(f"  {scenario.duration_s:g} s simulated in {wall:.1f} s ({summary['real_time_factor']:.0f}x real time)")
        if out:
            print(f"  outputs in {out}/")
    return EXIT_OK if summary["success"] else EXIT_FAILED_RUN


def _up(args: argparse.Namespace) -> int:
    from bridge.clock import parse_clock
    from fleet.cli.progress import FleetStatus
    from fleet.launch.launcher import ChildDied, run_fleet
    from fleet.results.metrics import summarize
    from fleet.results.output import write_run
    from fleet.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    options = _options(args, scenario)
    if options.uncontrolled:
        scenario.with_uncontrolled(options.uncontrolled)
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
            rerun_url=args.rerun_url,
            rerun_spawn=args.rerun,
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
        lockstep_timeouts=run.lockstep_timeouts,
        died=run.died,
        recording=None if run.recording is None else {"path": str(run.recording), "recorder_exit": run.recorder_exit},
    )
    if run.died:
        summary["success"] = False
    write_run(run.result, summary, args.out)
    code = _report(summary, scenario, wall, args.out, args.json)
    for reason in run.died:
        print(f"fleet up: {reason}; the run went on without it", file=sys.stderr)
    if run.recording is not None and not args.json:
        state = "finalised" if run.recorder_exit == 0 else f"recorder exit {run.recorder_exit}"
        print(
            f"  recording {run.recording} ({state}); look at it with\n"
            f"    fleet replay {run.recording} --spawn        (native viewer)\n"
            f"    fleet replay {run.recording} --web          (browser, http://127.0.0.1:9090)\n"
            f"    fleet replay {run.recording} --save run.rrd (headless; open later with 'rerun run.rrd')"
        )
    return EXIT_FAILED_RUN if run.died else code


def _evaluate(args: argparse.Namespace) -> int:
    from fleet.studies.evaluate import evaluate, format_table

    rows = tuple(v.strip() for v in args.barrier_rows.split(","))
    if not rows or any(r not in ("paper", "shared") for r in rows):
        raise ConfigError(f"--barrier-rows {args.barrier_rows!r}: a comma list of paper, shared")
    dl_words = [v.strip() for v in args.deadlock_resolution.split(",")]
    if not dl_words or any(w not in ("on", "off") for w in dl_words):
        raise ConfigError(f"--deadlock-resolution {args.deadlock_resolution!r}: a comma list of on, off")
    if args.random < 0:
        raise ConfigError("--random must be >= 0")
    vessels = ("milliampere", "drillship") if args.vessel == "both" else (args.vessel,)
    start = time.perf_counter()
    summary = evaluate(
        vessels,
        args.random,
        args.seed,
        args.out,
        rows=rows,
        deadlock=tuple(w == "on" for w in dl_words),
        jobs=args.jobs,
        log=lambda line: print(line, file=sys.stderr, flush=True),
    )
    print()
    for line in format_table(summary):
        print(line)
    print(
        f"\n{time.perf_counter() - start:.0f} s; evaluate.csv (every run), evaluate_summary.csv and evaluate.png "
        f"in {args.out}/"
    )
    return EXIT_OK


def _record(args: argparse.Namespace) -> int:
    from bridge.process import orphan_check, stop_flag
    from bridge.zenoh_bus import client_config, peer_config
    from fleet.launch.recording import load_metadata_file, vessels_metadata
    from recordings.recorder import record, run_metadata_base

    if not args.zenoh_connect and not args.zenoh_listen:
        raise ConfigError("fleet record: give --zenoh-connect ROUTER (or --zenoh-listen for peer mode)")
    try:
        metadata = load_metadata_file(args.metadata_file) if args.metadata_file else {"run": run_metadata_base()}
    except (OSError, ValueError) as exc:
        raise ConfigError(f"--metadata-file: {exc}") from None
    if args.scenario and "vessels" not in metadata:
        from fleet.scenario import load_scenario

        metadata["vessels"] = vessels_metadata(load_scenario(args.scenario))
    attachments = {}
    for path in args.attach:
        try:
            attachments[path.name] = path.read_bytes()
        except OSError as exc:
            raise ConfigError(f"--attach: {exc}") from None
    from bridge.zenoh_auth import CredentialsError, read_credentials

    try:
        credentials = None if args.zenoh_credentials_file is None else read_credentials(args.zenoh_credentials_file)
    except CredentialsError as exc:
        raise ConfigError(str(exc)) from None
    config = (
        client_config(args.zenoh_connect, credentials)
        if not args.zenoh_listen
        else peer_config(listen=args.zenoh_listen, connect=args.zenoh_connect)
    )
    live = None
    if args.rerun or args.rerun_url:
        from recordings.live import LiveView

        try:
            live = LiveView(metadata, url=args.rerun_url)
        except Exception as exc:  # no viewer to be had: record anyway
            print(f"fleet record: no live view ({type(exc).__name__}: {exc}); recording goes on", file=sys.stderr)

    def progress(stats, elapsed):
        if not args.quiet:
            print(
                f"fleet record: {elapsed:.0f} s, {stats.received} samples ({stats.received / elapsed:.0f}/s), "
                f"written {stats.written}, dropped {stats.dropped}, queue max {stats.max_queue}",
                file=sys.stderr,
                flush=True,
            )

    stats = record(
        config,
        args.fleet,
        args.out,
        stop=stop_flag(),
        metadata=metadata,
        attachments=attachments,
        ready_file=args.ready_file,
        duration_s=args.duration,
        orphaned=orphan_check(args.exit_with_parent),
        on_record=live.on_record if live else None,
        progress=progress,
    )
    if live is not None:
        try:
            live.close()
        except Exception as exc:
            print(f"fleet record: live view: {exc}", file=sys.stderr)
    print(
        f"fleet record: {args.out}: {stats.received} samples received, {stats.written} messages written, "
        f"{stats.dropped} dropped, {stats.undecodable} undecodable",
        file=sys.stderr,
    )
    return EXIT_OK


def _replay(args: argparse.Namespace) -> int:
    from recordings.replay import replay

    if not (args.save or args.spawn or args.web):
        raise ConfigError("fleet replay: say where the view goes: --save OUT.rrd, --spawn or --web")
    if not args.file.is_file():
        raise ConfigError(f"fleet replay: no such file {args.file}")
    start = time.perf_counter()
    info = replay(
        args.file,
        save=args.save,
        spawn=args.spawn,
        web=args.web,
        bind=args.bind,
        web_port=args.web_port,
        grpc_port=args.grpc_port,
        log=lambda line: print(line, file=sys.stderr, flush=True),
    )
    wall = time.perf_counter() - start
    print(
        f"fleet replay: {info['messages']} messages, {info['vessels']} vessels, {info['sim_time_s']:.1f} s of "
        f"simulation time in {wall:.1f} s ({info['sim_time_s'] / max(wall, 1e-9):.0f}x)"
        + (f"; saved {args.save}" if args.save else ""),
        file=sys.stderr,
    )
    return EXIT_OK


def _recordings(args: argparse.Namespace) -> int:
    from recordings import mcap_file

    if not args.file.is_file():
        raise ConfigError(f"fleet recordings: no such file {args.file}")
    if args.recordings_command == "recover":
        if mcap_file.has_summary(args.file):
            print(f"fleet recordings: {args.file} is complete (it has a summary); nothing to recover", file=sys.stderr)
            return EXIT_OK
        out = mcap_file.recover(args.file, args.out)
        print(f"fleet recordings: recovered {out['messages']} messages on {out['channels']} channels into {out['out']}")
        return EXIT_OK
    if args.recordings_command == "export-tlog":
        from recordings.tlog import export_tlog

        out = args.out or args.file.with_name(f"{args.file.stem}-vessel{args.vessel}.tlog")
        try:
            counts = export_tlog(args.file, args.vessel, out, args.direction)
        except LookupError as exc:
            raise ConfigError(str(exc)) from None
        print(f"fleet recordings: {out}: {counts['to_hull']} frames to the hull, {counts['from_hull']} from it")
        return EXIT_OK
    from collections import Counter

    counts: Counter[str] = Counter()
    for channel, _schema, _message in mcap_file.iter_messages(args.file):
        counts[channel.topic] += 1
    complete = mcap_file.has_summary(args.file)
    print(
        f"{args.file}: {sum(counts.values())} messages on {len(counts)} channels"
        + ("" if complete else " (NO SUMMARY: the recorder was killed; 'fleet recordings recover' rebuilds it)")
    )
    for topic, n in sorted(counts.items()):
        print(f"  {n:8d}  {topic}")
    for name, data in mcap_file.read_metadata(args.file).items():
        if name == "channel_counts":
            continue
        print(f"metadata {name}:")
        for key, value in sorted(data.items()):
            print(f"  {key}: {value if len(value) < 100 else value[:97] + '...'}")
    return EXIT_OK


def _sim(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from fleet.cli.progress import Progress
    from fleet.results.metrics import summarize
    from fleet.results.output import write_run
    from fleet.scenario import load_scenario
    from fleet.sim import simulate

    scenario = load_scenario(args.scenario)
    options = replace(_options(args, scenario), external_force_ned_n=args.external_force, wire=args.wire_quantisation)
    if options.uncontrolled:
        scenario.with_uncontrolled(options.uncontrolled)  # unknown ids fail here, before running
    progress = Progress(f"sim {scenario.name}", enabled=not args.quiet)
    start = time.perf_counter()
    result = simulate(scenario, options, progress=progress)
    wall = time.perf_counter() - start
    summary = summarize(result)
    if args.out:
        write_run(result, summary, args.out)
    return _report(summary, scenario, wall, args.out, args.json)


if __name__ == "__main__":
    sys.exit(main())
