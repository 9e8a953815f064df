"""What several fleet subcommands share: exit codes, the run options (argparse parent), turning
them into RunOptions, and the printed report of a run."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from bridge import arguments
from bridge.config import ConfigError
from vehicle_agent.core.allocation import Algorithm
from vehicle_agent.core.barrier import RowVariant

EXIT_OK, EXIT_FAILED_RUN, EXIT_USAGE = 0, 1, 2


def run_options() -> argparse.ArgumentParser:
    """The switches a run takes whether it is simulated in-process or as a fleet of processes (a parent parser)."""
    parser = argparse.ArgumentParser(add_help=False)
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
        choices=[v.value for v in RowVariant],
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
    parser.add_argument(
        "--faults",
        metavar="NAME|FILE",
        help="add a fault file's [[faults]] to the scenario: a shipped one by name (the files of fleet/faults/; "
        "an unknown name lists them) or a TOML path. Kill and freeze faults run under fleet up with a realtime "
        "clock; silence faults under fleet sim, and under fleet up when the vessel follows or brakes "
        "(docs/design.md 'Restarts')",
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

    return parser


def scenario_from(args: argparse.Namespace):
    """The scenario the command line names, with the faults of ``--faults`` added."""
    from fleet.scenario import load_faults, load_scenario, with_faults

    scenario = load_scenario(args.scenario)
    if getattr(args, "faults", None):
        scenario = with_faults(scenario, load_faults(args.faults)[0])
    return scenario


def force_pair(text: str) -> tuple[float, float]:
    try:
        north, east = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NORTH_N,EAST_N (two numbers), got {text!r}") from None
    if not all(map(math.isfinite, (north, east))):
        raise argparse.ArgumentTypeError("forces must be finite")
    return north, east


def options_from(args: argparse.Namespace, scenario):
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


def floats(text: str, name: str, low: float, high: float) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"{name} {text!r}: a comma list of numbers") from None
    if not values or not all(low <= v <= high for v in values):
        raise ConfigError(f"{name} {text!r}: every value in [{low:g}, {high:g}]")
    return values


def report(summary: dict, scenario, wall: float, out: Path | None, as_json: bool) -> int:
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
        relaxed = summary["relaxed"]
        if relaxed["ticks"]:
            print(
                f"  relaxed ticks {relaxed['ticks']}: {relaxed['one_row']} against one row (the thrust limits), "
                f"{relaxed['several_rows']} between several, their normals up to {relaxed['max_angle_deg']:.0f} "
                f"degrees apart (median {relaxed['median_angle_deg']:.0f}); every tick in relaxed.csv with --out"
                if relaxed["several_rows"]
                else f"  relaxed ticks {relaxed['ticks']}, each against one row (the thrust limits)"
            )
        held = {v["id"]: v["held_s"] for v in summary["per_vessel"] if v.get("held_s")}
        if held:
            print(
                "  held for a lost peer (vehicle_agent/core/silence.py): "
                + ", ".join(f"vessel {vid} {sec:.1f} s" for vid, sec in held.items())
            )
        if not summary["started_inside_safe_set"]:
            print("  SCENARIO ERROR: some pair starts with h < 0, outside the safe set; no barrier can keep it")
        print(f"  {scenario.duration_s:g} s simulated in {wall:.1f} s ({summary['real_time_factor']:.0f}x real time)")
        if out:
            print(f"  outputs in {out}/")
    return EXIT_OK if summary["success"] else EXIT_FAILED_RUN
