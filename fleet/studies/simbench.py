"""``fleet bench sim``: the simulator's speed against an earlier commit, measured in the same run.

The current tree and a git worktree of ``--baseline`` (default: the commit the simulator's
speed-up started from) each run the same random encounters in a fresh interpreter, in
alternating passes. Every pass reports wall and CPU time per simulated vessel-second and
writes the trajectories; the table gives the medians, their ratio, and the largest difference
between the two trees' trajectories (the speed-up must not change a result). With ``--outcomes
N`` both trees also run N full-length encounters per hull, and where the trajectories differ (a
reordered computation) the results count as the same when the outcomes agree within
OUTCOME_TOLERANCE; ``fleet bench sensitivity --outcomes`` measures the noise floor behind it.

The child program is passed with ``python -c`` and uses only what both trees have
(``random_encounter``, ``load_scenario``, ``RunOptions``, ``simulate``, ``summarize``), so any commit since
the random encounters existed can be the baseline.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
BASELINE = "ea3a1f9"  # main when the simulator's speed-up began (issue: studies and fleets at scale)
TARGET_RATIO = 2.0
TOLERANCE_M = 1e-12  # the largest position difference between the trees that counts as the same result
HULLS = ("milliampere", "drillship")
SEEDS = range(1000, 1005)  # 4, 5, 6, 7 and 8 vessels, as fleet evaluate cycles them
SIZES = (4, 5, 6, 7, 8)
DURATION_S = 120.0
# where the trajectories differ (a reordered computation), the documented tolerance on outcomes:
# the same arrivals and successes, and each run's smallest distance within this many d_min of
# the baseline's. 3.5 times the largest shift a one-ulp nudge of one start made in 60 full-length
# encounters (fleet bench sensitivity --outcomes 30: 1.4e-3, milliAmpere), docs/results.md
OUTCOME_TOLERANCE = 5e-3

# what each pass runs, in the tree on its PYTHONPATH: argv[1] a JSON job, argv[2] the .npz to write
_CHILD = r"""
import json, sys, time
from dataclasses import replace
from pathlib import Path
import numpy as np
from fleet.options import RunOptions
from fleet.scenario import load_scenario
from fleet.sim import simulate
from fleet.studies import encounters

job = json.loads(sys.argv[1])
scratch = Path(job["scratch"])
options = RunOptions(barrier_rows="braking", deadlock_resolution=True)

def scenario(vessel, n, seed, duration):
    name, text = encounters.random_encounter(vessel, n, seed)
    path = scratch / f"{name}.toml"
    path.write_text(text)
    return name, replace(load_scenario(str(path)), duration_s=duration)

for vessel in job["hulls"]:  # warm up: the braking constants' LPs are cached per process
    simulate(scenario(vessel, 2, 1, 1.0)[1], options)
report, arrays = {}, {}
for vessel in job["hulls"]:
    wall = cpu = vessel_s = 0.0
    for n, seed in zip(job["sizes"], job["seeds"]):
        name, sc = scenario(vessel, n, seed, job["duration_s"])
        w, c = time.perf_counter(), time.process_time()
        result = simulate(sc, options)
        wall += time.perf_counter() - w
        cpu += time.process_time() - c
        vessel_s += n * sc.duration_s
        arrays[name] = result.x
    report[vessel] = {"wall_s": wall, "cpu_s": cpu, "vessel_s": vessel_s}
np.savez(sys.argv[2], **arrays)
print(json.dumps(report))
"""

# ``fleet bench sim --outcomes N``: N full-length encounters per hull in the tree on PYTHONPATH,
# one JSON line of outcomes per run (argv[1] a JSON job). The row is nudged_run's, written out:
# the baseline tree has no nudged_run to call
_OUTCOME_CHILD = r"""
import json, sys
from dataclasses import replace
from pathlib import Path
from fleet.options import RunOptions
from fleet.results.metrics import summarize
from fleet.scenario import load_scenario
from fleet.sim import simulate
from fleet.studies import encounters

job = json.loads(sys.argv[1])
options = RunOptions(barrier_rows="braking", deadlock_resolution=True)
for hull in job["hulls"]:
    for n, seed in zip(job["sizes"], job["seeds"]):
        name, text = encounters.random_encounter(hull, n, seed)
        path = Path(job["scratch"]) / f"{name}.toml"
        path.write_text(text)
        sc = load_scenario(str(path))
        if job["duration_s"] is not None:
            sc = replace(sc, duration_s=job["duration_s"])
        s = summarize(simulate(sc, options))
        arrivals = [v["arrival_time_s"] for v in s["per_vessel"] if v["controlled"]]
        last = None if not arrivals or None in arrivals else max(arrivals)
        row = {"hull": hull, "seed": seed, "vessels": n, "min_distance_ratio": s["min_distance_ratio"],
               "arrived": bool(s["arrived"]), "success": bool(s["success"]), "last_arrival_s": last}
        print(json.dumps(row), flush=True)
"""


@dataclass
class Tree:
    name: str
    path: Path
    wall_ms: dict[str, list[float]]  # hull: wall ms per simulated vessel-second, one per pass
    cpu_ms: dict[str, list[float]]
    arrays: dict[str, np.ndarray] | None = None


def _pass(tree: Tree, job: dict, npz: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(tree.path), "PYTHONHASHSEED": "0"}
    done = subprocess.run(
        [sys.executable, "-c", _CHILD, json.dumps(job), str(npz)],
        cwd=tree.path,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        raise RuntimeError(f"{tree.name} tree ({tree.path}): the simulator pass failed:\n{done.stderr[-3000:]}")
    report = json.loads(done.stdout.strip().splitlines()[-1])
    for hull, r in report.items():
        tree.wall_ms.setdefault(hull, []).append(1000.0 * r["wall_s"] / r["vessel_s"])
        tree.cpu_ms.setdefault(hull, []).append(1000.0 * r["cpu_s"] / r["vessel_s"])
    with np.load(npz) as data:
        tree.arrays = {k: data[k] for k in data.files}


def _worktree(rev: str, where: Path) -> Path:
    if shutil.which("git") is None or not (REPO / ".git").exists():
        raise RuntimeError(f"the baseline needs git and a checkout ({REPO} is not one); pass --baseline none")
    path = where / "baseline"
    done = subprocess.run(
        ["git", "-C", str(REPO), "worktree", "add", "--detach", str(path), rev], capture_output=True, text=True
    )
    if done.returncode != 0:
        raise RuntimeError(f"git worktree add {rev}: {done.stderr.strip()}")
    return path


def bench_sim_against(
    baseline: str | None = BASELINE,
    repeats: int = 3,
    out=print,
    duration_s: float = DURATION_S,
    outcomes: int | None = None,
    outcome_duration_s: float | None = None,
) -> bool:
    """The table of the module docstring; True when the ratio reaches TARGET_RATIO with the same
    results: the same trajectories, or with ``outcomes`` (N full-length encounters per hull in
    both trees) outcomes within OUTCOME_TOLERANCE where the trajectories differ."""
    with tempfile.TemporaryDirectory(prefix="cbf-bench-sim-") as tmp:
        tmp_path = Path(tmp)
        trees = [Tree("current", REPO, {}, {})]
        if baseline:
            trees.append(Tree(f"baseline {baseline}", _worktree(baseline, tmp_path), {}, {}))
        try:
            job = {
                "hulls": list(HULLS),
                "sizes": list(SIZES),
                "seeds": list(SEEDS),
                "duration_s": duration_s,
                "scratch": str(tmp_path),
            }
            out(
                f"in-process simulator: random encounters of {SIZES[0]}-{SIZES[-1]} vessels (seeds {SEEDS[0]}-"
                f"{SEEDS[-1]}), braking rows and deadlock resolution, first {duration_s:g} s; "
                f"{repeats} alternating passes per tree"
            )
            for r in range(repeats):
                for tree in trees:
                    _pass(tree, job, tmp_path / f"{tree.name.split()[0]}-{r}.npz")
                out(f"pass {r + 1}/{repeats} done")
            fast, same = _report(trees, out)
            met = fast and same
            if outcomes and len(trees) == 2:
                rows = compare_outcomes(trees, outcomes, tmp_path, out, outcome_duration_s)
                within = outcome_verdict(outcome_shifts(rows), out)
                met = fast and (same or within)
                verdict = "the same trajectories" if same else "outcomes within" if within else "OUTCOMES DIFFER"
                out(f"results: {verdict} (outcome tolerance {OUTCOME_TOLERANCE:g} d_min)")
            return met
        finally:
            if baseline:
                subprocess.run(
                    ["git", "-C", str(REPO), "worktree", "remove", "--force", str(trees[1].path)],
                    capture_output=True,
                    check=False,
                )


def _report(trees: list[Tree], out) -> tuple[bool, bool]:
    """Print the table; (whether the speed-up reaches TARGET_RATIO on both hulls, whether the
    trajectories are the same to TOLERANCE_M)."""
    header = f"{'hull':12s} {'tree':18s} {'wall ms / vessel-s':>18s} {'CPU ms / vessel-s':>17s}"
    out(header)
    out("-" * len(header))
    for hull in HULLS:
        for tree in trees:
            wall, cpu = statistics.median(tree.wall_ms[hull]), statistics.median(tree.cpu_ms[hull])
            out(f"{hull:12s} {tree.name:18s} {wall:18.3f} {cpu:17.3f}")
    if len(trees) == 1:
        out("no baseline: nothing to compare")
        return True, True
    current, base = trees
    ratios = [statistics.median(base.wall_ms[h]) / statistics.median(current.wall_ms[h]) for h in HULLS]
    worst = 0.0
    for name, x in current.arrays.items():
        other = base.arrays[name]
        worst = max(worst, float(np.max(np.abs(x - other))) if x.shape == other.shape else float("inf"))
    same = worst <= TOLERANCE_M
    for hull, ratio in zip(HULLS, ratios, strict=True):
        out(f"{hull}: {ratio:.2f}x faster than {base.name} (wall, median of passes)")
    out(
        f"trajectories: largest position difference {worst:.3g} m over {len(current.arrays)} runs "
        f"({'the same results' if same else 'RESULTS DIFFER'}; tolerance {TOLERANCE_M:g} m)"
    )
    out(f"target: >= {TARGET_RATIO:g}x on both hulls with the same results")
    return min(ratios) >= TARGET_RATIO, same


def compare_outcomes(
    trees: list[Tree], runs: int, scratch: Path, out=print, duration_s: float | None = None
) -> list[dict]:
    """``runs`` random encounters per hull (seeds from 1000; full length, or ``duration_s``) in each
    tree, both trees at once (one process each: the outcomes are not timed); returns rows as
    :func:`nudged_run` makes them, the baseline's with ``nudged`` False and the current tree's True."""
    import threading

    seeds = list(range(SEEDS[0], SEEDS[0] + runs))
    sizes = [SIZES[i % len(SIZES)] for i in range(runs)]
    out(
        f"outcomes: {runs} random encounters per hull (seeds {seeds[0]}-{seeds[-1]}, "
        f"{'full length' if duration_s is None else f'first {duration_s:g} s'}) in both trees; "
        f"judged: the same arrivals and successes, smallest distances within {OUTCOME_TOLERANCE:g} d_min"
    )
    rows: list[dict] = []
    errors: list[str] = []

    def run(tree: Tree, is_current: bool) -> None:
        where = scratch / f"outcomes-{'current' if is_current else 'baseline'}"
        where.mkdir()
        job = {"hulls": list(HULLS), "sizes": sizes, "seeds": seeds, "scratch": str(where), "duration_s": duration_s}
        env = {**os.environ, "PYTHONPATH": str(tree.path), "PYTHONHASHSEED": "0"}
        cmd = [sys.executable, "-c", _OUTCOME_CHILD, json.dumps(job)]
        log = where / "stderr.txt"
        with log.open("w") as err:
            child = subprocess.Popen(cmd, cwd=tree.path, env=env, stdout=subprocess.PIPE, stderr=err, text=True)
            for line in child.stdout:
                row = {**json.loads(line), "nudged": is_current}
                rows.append(row)
                out(f"  {tree.name:18s} {row['hull']} seed {row['seed']}: min {row['min_distance_ratio']:.6f} d_min")
        if child.wait() != 0:
            errors.append(f"{tree.name} ({tree.path}): the outcome runs failed:\n{log.read_text()[-3000:]}")

    threads = [threading.Thread(target=run, args=(tree, i == 0)) for i, tree in enumerate(trees)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise RuntimeError("\n".join(errors))
    return rows


def outcome_verdict(shifts: dict[str, dict], out=print) -> bool:
    """Print the baseline/current outcome table; True when no arrival or success flipped and every
    run's smallest distance stayed within OUTCOME_TOLERANCE d_min."""
    ok = True
    for hull, h in shifts.items():
        worst = max(h["ratio_shift"])
        fine = h["flips"] == 0 and worst <= OUTCOME_TOLERANCE
        ok = ok and fine
        out(
            f"{hull}: {h['runs']} runs, arrived {h['arrived_plain']}/{h['arrived_nudged']} (baseline/current), "
            f"{h['flips']} flipped, smallest distance shift median {statistics.median(h['ratio_shift']):.2g} "
            f"max {worst:.2g} d_min: {'within' if fine else 'OUTSIDE'} the tolerance"
        )
    return ok and bool(shifts)


def sensitivity(
    out=print, seeds: range = range(1000, 1010), duration_s: float = DURATION_S, hulls: tuple[str, ...] = HULLS
) -> dict[str, list[float]]:
    """How far the simulator's own trajectories move when one input moves by one unit in the last
    place: each random encounter (as in the table above, braking rows and deadlock resolution) is
    run twice, the second time with vessel 1's start north nudged to the next float. Prints the
    largest position difference over the run per encounter; returns them by hull.

    This is why a speed-up is held to the same trajectories to the bit (TOLERANCE_M): a change of
    floating-point order is a change of that size, and the encounters amplify it to centimetres
    and more, so no looser tolerance on trajectories tells a reordering from an error."""
    from dataclasses import replace

    from fleet.options import RunOptions
    from fleet.scenario import load_scenario
    from fleet.sim import simulate
    from fleet.studies import encounters

    options = RunOptions(barrier_rows="braking", deadlock_resolution=True)
    worst: dict[str, list[float]] = {}
    out(
        f"sensitivity: random encounters (seeds {seeds[0]}-{seeds[-1]}, {SIZES[0]}-{SIZES[-1]} vessels), first "
        f"{duration_s:g} s, run again with vessel 1's start north moved by one ulp"
    )
    out(f"{'hull':12s} {'encounter':34s} {'largest difference':>18s} {'at':>8s} {'at 60 s':>9s}")
    with tempfile.TemporaryDirectory(prefix="cbf-sensitivity-") as tmp:
        for hull in hulls:
            for i, seed in enumerate(seeds):
                name, text = encounters.random_encounter(hull, SIZES[i % len(SIZES)], seed)
                path = Path(tmp) / f"{name}.toml"
                path.write_text(text)
                sc = replace(load_scenario(str(path)), duration_s=duration_s)
                first = sc.vessels[0]
                nudged_start = replace(first.start, north_m=float(np.nextafter(first.start.north_m, np.inf)))
                nudged = replace(sc, vessels=(replace(first, start=nudged_start), *sc.vessels[1:]))
                a, b = simulate(sc, options).x, simulate(nudged, options).x
                gap = np.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]).max(axis=1)  # (T,): over vessels
                worst.setdefault(hull, []).append(float(gap.max()))
                at_60 = gap[min(len(gap) - 1, round(60.0 / sc.control_period_s))]
                when = gap.argmax() * sc.control_period_s
                out(f"{hull:12s} {name:34s} {gap.max():16.3g} m {when:6.1f} s {at_60:7.2g} m")
    for hull, values in worst.items():
        out(
            f"{hull}: largest difference median {statistics.median(values):.3g} m, max {max(values):.3g} m "
            f"over {len(values)} encounters"
        )
    return worst


@dataclass(frozen=True)
class NudgedRun:
    """One random encounter at full length, as ``fleet evaluate`` runs it (braking rows, deadlock
    resolution), with vessel 1's start north moved to the next float when ``nudged``."""

    hull: str
    seed: int
    vessels: int
    scenario: str  # the encounter's file (it travels with the run to a Dask worker)
    nudged: bool


def nudged_run(run: NudgedRun) -> dict:
    """The outcomes of one :class:`NudgedRun`: what a study's table is made of."""
    from dataclasses import replace

    from fleet.options import RunOptions
    from fleet.results.metrics import summarize
    from fleet.scenario import load_scenario
    from fleet.sim import simulate

    sc = load_scenario(run.scenario)
    if run.nudged:
        first = sc.vessels[0]
        start = replace(first.start, north_m=float(np.nextafter(first.start.north_m, np.inf)))
        sc = replace(sc, vessels=(replace(first, start=start), *sc.vessels[1:]))
    s = summarize(simulate(sc, RunOptions(barrier_rows="braking", deadlock_resolution=True)))
    arrivals = [v["arrival_time_s"] for v in s["per_vessel"] if v["controlled"]]
    return {
        "hull": run.hull,
        "seed": run.seed,
        "vessels": run.vessels,
        "nudged": run.nudged,
        "min_distance_ratio": s["min_distance_ratio"],
        "arrived": bool(s["arrived"]),
        "success": bool(s["success"]),
        "last_arrival_s": None if None in arrivals or not arrivals else max(arrivals),
    }


def outcome_shifts(rows: list[dict]) -> dict[str, dict]:
    """Per hull, how far the outcomes moved between each encounter's plain and nudged run (rows
    as :func:`nudged_run` returns them; an encounter with only one of its two runs is left out)."""
    pairs: dict[tuple[str, int], dict[bool, dict]] = {}
    for r in rows:
        pairs.setdefault((r["hull"], r["seed"]), {})[r["nudged"]] = r
    out: dict[str, dict] = {}
    for (hull, _seed), pair in sorted(pairs.items()):
        if len(pair) != 2:
            continue
        a, b = pair[False], pair[True]
        h = out.setdefault(hull, {"runs": 0, "ratio_shift": [], "arrival_shift_s": [], "flips": 0})
        h["runs"] += 1
        h["ratio_shift"].append(abs(a["min_distance_ratio"] - b["min_distance_ratio"]))
        h["flips"] += a["arrived"] != b["arrived"] or a["success"] != b["success"]
        if a["last_arrival_s"] is not None and b["last_arrival_s"] is not None:
            h["arrival_shift_s"].append(abs(a["last_arrival_s"] - b["last_arrival_s"]))
        for key, r in (("plain", a), ("nudged", b)):
            h.setdefault(f"worst_{key}", math.inf)
            h[f"worst_{key}"] = min(h[f"worst_{key}"], r["min_distance_ratio"])
            h[f"below_{key}"] = h.get(f"below_{key}", 0) + (r["min_distance_ratio"] < 0.98)
            h[f"arrived_{key}"] = h.get(f"arrived_{key}", 0) + r["arrived"]
    return out


def outcome_sensitivity(
    out=print, runs: int = 30, first_seed: int = 1000, hulls: tuple[str, ...] = HULLS, engine=None
) -> dict[str, dict]:
    """:func:`sensitivity` judged on whole runs: ``runs`` random encounters per hull (seeds from
    ``first_seed``, 4-8 vessels as ``fleet evaluate`` cycles them, full length), each run twice,
    the second time nudged by one ulp. Prints how far the outcomes a study reports move: arrivals
    and successes that flip, the smallest distance of each run (in d_min), the last arrival. That
    spread is the noise floor a reordered simulator's outcomes would be judged against."""
    from fleet.studies import encounters
    from fleet.studies.parallel import Engine, run_logged

    engine = engine or Engine()
    with tempfile.TemporaryDirectory(prefix="cbf-outcomes-") as tmp:
        items = []
        for hull in hulls:
            for i in range(runs):
                n = SIZES[i % len(SIZES)]
                name, text = encounters.random_encounter(hull, n, first_seed + i)
                path = Path(tmp) / f"{name}.toml"
                path.write_text(text)
                items += [NudgedRun(hull, first_seed + i, n, str(path), nudged) for nudged in (False, True)]
        out(
            f"outcome sensitivity: {runs} random encounters per hull (seeds {first_seed}-{first_seed + runs - 1}, "
            f"{SIZES[0]}-{SIZES[-1]} vessels, full length, braking rows and deadlock resolution), each run again "
            "with vessel 1's start north moved by one ulp"
        )
        describe = lambda r: (  # noqa: E731
            f"{r['hull']} seed {r['seed']}{' nudged' if r['nudged'] else ''}: "
            f"min {r['min_distance_ratio']:.6f} d_min, {'arrived' if r['arrived'] else 'NOT ARRIVED'}"
        )
        rows = run_logged(nudged_run, items, engine, describe, out, "outcome sensitivity")
    shifts = outcome_shifts(rows)
    header = (
        f"{'hull':12s} {'runs':>4s} {'arrived':>9s} {'below 0.98':>10s} {'worst / d_min':>19s} {'flips':>5s} "
        f"{'min-distance shift p50':>22s} {'max':>8s} {'last-arrival shift max':>22s}"
    )
    out(header)
    out("-" * len(header))
    for hull, h in shifts.items():
        arrival = f"{max(h['arrival_shift_s']):.1f} s" if h["arrival_shift_s"] else "-"
        out(
            f"{hull:12s} {h['runs']:4d} {h['arrived_plain']:4d}/{h['arrived_nudged']:<4d} "
            f"{h['below_plain']:4d}/{h['below_nudged']:<5d} {h['worst_plain']:9.5f}/{h['worst_nudged']:<9.5f} "
            f"{h['flips']:5d} {statistics.median(h['ratio_shift']):22.2g} {max(h['ratio_shift']):8.2g} {arrival:>22s}"
        )
    out("columns: plain/nudged; shifts are per encounter, between its two runs, in d_min")
    return shifts
