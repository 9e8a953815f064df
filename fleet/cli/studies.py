"""fleet paper, evaluate, sweep and bench: studies over many runs."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from bridge import arguments
from bridge.config import ConfigError
from fleet.cli.common import EXIT_OK, floats
from vehicle_agent.core.barrier import RowVariant

HULLS = ("milliampere", "drillship")
VESSEL_CHOICES = [*HULLS, "both"]  # the studies' --vessel


def _vessels(choice: str) -> tuple[str, ...]:
    """The hulls a study's ``--vessel`` names."""
    return HULLS if choice == "both" else (choice,)


def _engine_options(parser) -> None:
    """Where a study's runs go: --jobs (a local Dask cluster), --scheduler, --resume."""
    parser.add_argument(
        "--jobs", type=arguments.count, help="worker processes of the local cluster (default: one per core)"
    )
    parser.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="run on this Dask cluster instead of a local one (its workers need the project installed; "
        "docs/deployment.md)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="take the runs a previous (interrupted) study stored in OUT/runs and run only the rest; a run is "
        "the same when its scenario file's content and options are",
    )


def _engine(args):
    from fleet.studies.parallel import Engine

    if args.scheduler and args.jobs:
        raise ConfigError("--jobs sizes the local cluster; a --scheduler cluster has the workers it has")
    if args.scheduler and not args.scheduler.startswith(("tcp://", "tls://", "inproc://")):
        raise ConfigError(f"--scheduler {args.scheduler!r}: a Dask scheduler address, e.g. tcp://10.0.0.5:8786")
    return Engine(jobs=args.jobs, scheduler=args.scheduler, resume=args.resume)


def register(sub) -> None:
    paper = sub.add_parser(
        "paper",
        help="run all the paper's cases: Table I beside the paper's, Figs. 2-4",
        description="Runs both crossings with the basic and modified algorithms, with and "
        "without an uncontrolled vessel (8 runs that must succeed), plus the plain-method "
        "and no-CBF checks; writes figures and Table I.",
    )
    paper.add_argument("--out", type=Path, default=Path("runs/paper"), help="output directory (default: runs/paper)")
    _engine_options(paper)

    ev = sub.add_parser(
        "evaluate",
        help="run the encounter library and seeded random encounters; a table per vessel",
        description="Runs head-on, 90-degree crossing, overtaking and circles of 3-8 vessels, plus K seeded random "
        "encounters of 4-8 vessels, for each barrier-row variant and deadlock-resolution setting, in parallel. "
        "Prints a table per vessel (share arrived without violation, worst smallest distance, deadlocks, mean "
        "arrival time, QP fallbacks) and writes evaluate.csv, evaluate_summary.csv and evaluate.png.",
    )
    ev.add_argument("--vessel", choices=VESSEL_CHOICES, default="both")
    ev.add_argument(
        "--random",
        type=arguments.int_in(0, 100_000),
        default=10,
        metavar="K",
        help="random encounters per vessel (default 10)",
    )
    ev.add_argument("--seed", type=arguments.seed, default=1, help="seed of the first random encounter (default 1)")
    ev.add_argument(
        "--barrier-rows", default="paper,shared,braking", help="comma list of variants (default paper,shared,braking)"
    )
    ev.add_argument(
        "--load",
        default="0",
        help="comma list of steady external loads, fractions of one thruster's f_max, each in a direction drawn "
        "per scenario (default 0)",
    )
    ev.add_argument(
        "--uncontrolled",
        action="store_true",
        help="vessel 1 of every run avoids nobody; pairs below 0.98 d_min with it get the escape search "
        "(fleet/results/escape.py) and are listed as unavoidable only when no escape existed",
    )
    ev.add_argument("--no-library", action="store_true", help="random encounters only")
    ev.add_argument(
        "--full-length",
        action="store_true",
        help="run every scenario for its whole duration; by default a run ends once it has settled: every "
        "vessel at rest within the arrival tolerance of its goal for the steady-state window, no fault to come, "
        "and no pair able to come closer than it already has (docs/outputs.md, simulated_s)",
    )
    ev.add_argument("--deadlock-resolution", default="on,off", help="comma list of on/off (default on,off)")
    _engine_options(ev)
    ev.add_argument("--out", type=Path, default=Path("runs/evaluate"), help="output directory (default runs/evaluate)")

    sw = sub.add_parser(
        "sweep",
        help="smallest distance, arrival and QP fallbacks against peer-link delay and loss; the safe envelope",
        description="Runs each hull's four-vessel crossing with the same delay and independent loss on every "
        "peer link, over a grid, with the plain and the delay-aware barrier, in parallel. Prints a table per hull "
        "and barrier and one sentence per hull stating where the fleet stayed >= 0.98 d_min; writes sweep.csv and "
        "sweep.png.",
    )
    sw.add_argument("--vessel", choices=VESSEL_CHOICES, default="both")
    sw.add_argument("--delays", default="0,0.1,0.2,0.5,1,1.5,2", help="comma list of delays, s (default 0..2)")
    sw.add_argument("--losses", default="0,0.2,0.4,0.6,0.8", help="comma list of loss rates (default 0..0.8)")
    sw.add_argument("--seeds", default="1", help="comma list of impairment seeds (default 1)")
    sw.add_argument(
        "--jitter", type=arguments.non_negative_float, default=0.0, help="uniform jitter +- s on every link (default 0)"
    )
    sw.add_argument("--barrier", choices=["plain", "delay-aware", "both"], default="both")
    sw.add_argument(
        "--barrier-rows",
        choices=[v.value for v in RowVariant],
        help="barrier rows (default: the scenario's; the crossings use paper)",
    )
    _engine_options(sw)
    sw.add_argument("--out", type=Path, default=Path("runs/sweep"), help="output directory (default runs/sweep)")

    si = sub.add_parser(
        "silence",
        help="the crossings with vessel 2 falling silent: smallest distance, arrival, holds",
        description="Runs each hull's four-vessel crossing with braking rows while nobody hears vessel 2 from "
        "30, 60 or 120 s, for 10 s, 30 s or for good, as it follows its reference (hearing the others), keeps a "
        "constant velocity, or brakes to a stop; the others run the silent-peer rule "
        "(vehicle_agent/core/silence.py). Prints one line per run and a table, writes silence.csv.",
    )
    si.add_argument("--vessel", choices=VESSEL_CHOICES, default="both")
    si.add_argument(
        "--behaviours",
        default="follow,constant_velocity,brake",
        help="comma list of what the silent vessel does (default follow,constant_velocity,brake)",
    )
    _engine_options(si)
    si.add_argument("--out", type=Path, default=Path("runs/silence"), help="output directory (default runs/silence)")

    fa = sub.add_parser(
        "faults",
        help="each fault file (router, agent, hull, recorder killed and restarted) on the crossings as processes",
        description="Runs each hull's four-vessel crossing under fleet up (realtime:4, 600 s, braking rows, the "
        "silent-peer rule) once per fault file of fleet/faults and once without ('none'), one run after the "
        "other (each run is a whole fleet of processes). Prints one line per run and writes faults.csv: smallest "
        "distance / d_min, arrival, messages lost against what was published, the recorder's outage counters.",
    )
    fa.add_argument("--vessel", choices=VESSEL_CHOICES, default="both")
    fa.add_argument("--faults", help="comma list of fault files (default: none and every shipped one)")
    fa.add_argument("--out", type=Path, default=Path("runs/faults"), help="output directory (default runs/faults)")

    bench = sub.add_parser(
        "bench",
        help="benchmarks (print a table; CVXPY needed for 'allocation')",
        description="allocation: QP step time against the same QP in CVXPY+OSQP; "
        "sim: in-process real-time factor of the crossing scenarios, and wall time per simulated vessel-second on "
        "random encounters against a git worktree of --baseline (same results required); "
        "scale: N vessels as processes at 1x "
        "(CPU, late ticks, peer latency, memory), the same messages through bare processes (the floor), the "
        "CPU of both by kind of process and thread with their run-queue time, and the lockstep real-time "
        "factor; recording: recorder "
        "throughput with 32 vessels at 1x and replay speed of a 10-minute 16-vessel recording; put: CPU of one "
        "Zenoh put through a local router, plain and advanced (cached) publisher; sensitivity: how far the "
        "simulator's trajectories move when one start coordinate moves by one unit in the last place (with "
        "--outcomes N: how far the outcomes of N whole random encounters per hull move).",
    )
    bench.add_argument("what", choices=["allocation", "sim", "scale", "recording", "put", "sensitivity"])
    bench.add_argument("--sizes", default="4,8,16,32", help="scale: fleet sizes (default 4,8,16,32)")
    bench.add_argument(
        "--seconds", type=arguments.positive_float, default=60.0, help="scale: simulated seconds per size (default 60)"
    )
    bench.add_argument(
        "--samples", type=arguments.count, default=2000, help="allocation: QP instances per case (default 2000)"
    )
    bench.add_argument(
        "--baseline",
        metavar="REV",
        help="sim: the git commit the simulator is compared with, run from a worktree of it "
        "(default: the commit its speed-up started from; 'none': no comparison)",
    )
    bench.add_argument(
        "--tick-profile",
        action="store_true",
        help="scale: every agent and hull times the parts of its loop in CPU time; prints a table per size",
    )
    bench.add_argument(
        "--aligned-ticks",
        action="store_true",
        help="scale: every hull (and floor process) ticks at the same instants, as before tick phases "
        "(default: spread over the period, as fleet up does)",
    )
    bench.add_argument(
        "--skeleton",
        action="store_true",
        help="scale: after each floor, the fleet's processes with no work in them (a stand-in agent and hull per "
        "vessel exchanging recorded datagrams, the recorder on recorded payloads): what the architecture costs "
        "before control, physics and MAVLink coding, beside the floor and the fleet",
    )
    bench.add_argument(
        "--repeats",
        type=arguments.count,
        default=None,
        help="sim: alternating passes per tree (default 3); scale: runs of each fleet size, its floor and "
        "lockstep, the targets judged on the medians (default 1)",
    )
    bench.add_argument(
        "--outcomes",
        type=arguments.count,
        metavar="N",
        help="sensitivity: N random encounters per hull at full length (seeds 1000 on), each run again with the "
        "ulp nudge on a local Dask cluster (--jobs); prints how far arrivals, smallest distances and last arrivals "
        "move (30: 19 min on 2 cores). sim: the same N encounters in both trees, the results judged on their "
        "outcomes where the trajectories differ (the same arrivals, smallest distances within 5e-3 d_min)",
    )
    bench.add_argument("--jobs", type=arguments.count, help="sensitivity --outcomes: worker processes (default: cores)")
    bench.add_argument(
        "--replay-seconds",
        type=float,
        default=600.0,
        help="recording: simulated seconds of the recording the replay is timed on (default 600; 0: skip the replay)",
    )
    paper.set_defaults(run=run_paper)
    ev.set_defaults(run=run_evaluate)
    sw.set_defaults(run=run_sweep)
    si.set_defaults(run=run_silence)
    fa.set_defaults(run=run_faults)
    bench.set_defaults(run=run_bench)


def run_evaluate(args: argparse.Namespace) -> int:
    from fleet.studies.evaluate import evaluate, format_table

    rows = tuple(v.strip() for v in args.barrier_rows.split(","))
    variants = [v.value for v in RowVariant]
    if not rows or any(r not in variants for r in rows):
        raise ConfigError(f"--barrier-rows {args.barrier_rows!r}: a comma list of {', '.join(variants)}")
    dl_words = [v.strip() for v in args.deadlock_resolution.split(",")]
    if not dl_words or any(w not in ("on", "off") for w in dl_words):
        raise ConfigError(f"--deadlock-resolution {args.deadlock_resolution!r}: a comma list of on, off")
    if args.random < 0:
        raise ConfigError("--random must be >= 0")
    vessels = _vessels(args.vessel)
    start = time.perf_counter()
    summary = evaluate(
        vessels,
        args.random,
        args.seed,
        args.out,
        rows=rows,
        deadlock=tuple(w == "on" for w in dl_words),
        loads=floats(args.load, "--load", 0.0, 0.9),
        uncontrolled=args.uncontrolled,
        library=not args.no_library,
        full_length=args.full_length,
        jobs=_engine(args),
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


def run_sweep(args: argparse.Namespace) -> int:
    from fleet.studies.sweep import BARRIERS, envelope_sentence, format_table, sweep

    delays = floats(args.delays, "--delays", 0.0, 60.0)
    losses = floats(args.losses, "--losses", 0.0, 1.0)
    try:
        seeds = tuple(int(v) for v in args.seeds.split(","))
    except ValueError:
        raise ConfigError(f"--seeds {args.seeds!r}: a comma list of integers") from None
    if not 0.0 <= args.jitter <= 10.0:
        raise ConfigError("--jitter must be in [0, 10] s")
    vessels = _vessels(args.vessel)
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
        jobs=_engine(args),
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


def run_faults(args: argparse.Namespace) -> int:
    from fleet.studies.faults import fault_names, run_study

    names = fault_names()
    chosen = names if not args.faults else [f.strip() for f in args.faults.split(",")]
    unknown = sorted(set(chosen) - set(names))
    if unknown:
        raise ConfigError(f"--faults: unknown {', '.join(unknown)}; shipped: {', '.join(names)}")
    args.out.mkdir(parents=True, exist_ok=True)
    rows = run_study(_vessels(args.vessel), chosen, args.out, say=lambda line: print(line, flush=True))
    bad = [r for r in rows if not r["safe"] or not r["arrived"] or r["lost"]]
    print(f"{len(rows)} runs, {len(bad)} below 0.98 d_min, not arrived or losing messages; {args.out / 'faults.csv'}")
    return EXIT_OK


def run_silence(args: argparse.Namespace) -> int:
    from fleet.scenario import SILENT_BEHAVIOURS
    from fleet.studies.silence import format_table, run_silence

    vessels = _vessels(args.vessel)
    behaviours = tuple(b.strip() for b in args.behaviours.split(","))
    if not behaviours or any(b not in SILENT_BEHAVIOURS for b in behaviours):
        raise ConfigError(f"--behaviours {args.behaviours!r}: a comma list of {', '.join(SILENT_BEHAVIOURS)}")
    start = time.perf_counter()
    log = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    rows = run_silence(vessels, args.out, _engine(args), log=log, behaviours=behaviours)
    print()
    for line in format_table(rows):
        print(line)
    unsafe = [r for r in rows if not r["safe"]]
    print(
        f"\n{len(rows)} runs in {time.perf_counter() - start:.0f} s; {len(unsafe)} below 0.98 d_min; "
        f"{sum(not r['arrived'] for r in rows)} where a vessel that could arrive did not; {args.out / 'silence.csv'}"
    )
    return 0 if not unsafe else 1


def run_paper(args: argparse.Namespace) -> int:
    from fleet.studies.paper import run_paper as paper

    return paper(args.out, jobs=_engine(args), log=lambda line: print(line, flush=True))


def run_bench(args: argparse.Namespace) -> int:
    from fleet.studies import bench

    try:
        sizes = tuple(int(v) for v in args.sizes.split(","))
    except ValueError:
        raise ConfigError(f"--sizes {args.sizes!r}: a comma list of integers") from None
    if args.replay_seconds < 0:
        raise ConfigError("--replay-seconds must be >= 0")
    if args.outcomes and args.what not in ("sensitivity", "sim"):
        raise ConfigError("--outcomes is an option of 'fleet bench sensitivity' and 'fleet bench sim'")
    if args.jobs and args.what != "sensitivity":
        raise ConfigError("--jobs is an option of 'fleet bench sensitivity --outcomes'")
    return bench.main(
        args.what,
        samples=args.samples,
        sizes=sizes,
        seconds=args.seconds,
        replay_seconds=args.replay_seconds,
        baseline=args.baseline,
        repeats=args.repeats,
        tick_profile=args.tick_profile,
        aligned=args.aligned_ticks,
        skeleton=args.skeleton,
        outcomes=args.outcomes,
        jobs=args.jobs,
    )
