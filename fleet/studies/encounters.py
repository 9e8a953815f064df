"""Standard encounters beyond the paper's square, and seeded random ones (both vessels).

Geometry is written for milliAmpere (d_min 15 m) and scaled by 1/5 for the CSAD model
(d_min 2.5 m), the ratio of the two crossing scenarios (100 m and 20 m squares).

| name              | what                                                                |
|-------------------|---------------------------------------------------------------------|
| ``head-on``       | two vessels 120 m apart on one line, heading for each other's start |
| ``crossing-90``   | starts (0, 60) heading north and (60, 0) heading east, goals 120 m ahead |
| ``overtaking``    | a vessel 40 m behind a slower one on the same track, its goal further on |
| ``circle-N``      | N = 3..8 on a circle, each heading for its antipode                 |
| random            | N vessels, starts and goals drawn in an area with a minimum separation |

The shipped files in ``fleet/scenarios/`` are written by :func:`write_library`; a test checks
they are what this module produces. The speed of the reference filter scales with the
distance to the goal, which is how ``overtaking`` makes one vessel faster than the other.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from vehicle_agent.core.deadlock import BiasFrame, DeadlockResolution

VESSELS = {"milliampere": "milliampere", "drillship": "csad"}
SCALE = {"milliampere": 1.0, "drillship": 0.2}
# deadlock resolution: starboard bias (m/s^2), range (m), and the PID demand it holds below
# while it acts (m/s^2, vehicle_agent/core/deadlock.py); the braking rows need the PID held back,
# or it presses every vessel of a stalled group into its neighbours' envelopes (docs/design.md)
DEADLOCK = {"milliampere": (0.1, 100.0, 0.05), "drillship": (0.02, 20.0, 0.01)}
CLEARANCE_D_MIN = 1.5  # a vessel pressed against one on its way backs off to half-way (deadlock.py)
TOLERANCE = {"milliampere": (1.0, 0.02), "drillship": (0.2, 0.004)}
D_MIN = {"milliampere": 15.0, "drillship": 2.5}
CIRCLE_SIZES = range(3, 9)
DEFAULT_ROWS = "braking"  # the library's default; the paper's scenarios keep "paper" (docs/design.md)


def deadlock_resolution(vessel: str) -> DeadlockResolution:
    """The deadlock resolution the braking rows run with (library, random encounters, and the
    braking cases of ``fleet paper``): bias, range and yield of DEADLOCK, measured from the bearing
    to the goal, with the back-off."""
    accel, reach, hold = DEADLOCK[vessel]
    return DeadlockResolution(True, accel, reach, hold, BiasFrame.GOAL, CLEARANCE_D_MIN)


def _toml(
    name: str,
    description: str,
    vessel: str,
    poses: list[tuple[float, float, float, float, float]],
    duration_s: float,
    *,
    barrier_rows: str = DEFAULT_ROWS,
    note: str = "",
) -> str:
    """A scenario file; ``poses`` are (north, east, yaw_deg, goal_north, goal_east) in metres at full scale."""
    k = SCALE[vessel]
    dl = deadlock_resolution(vessel)
    tol, rest = TOLERANCE[vessel]
    lines = [
        f"# {note}" if note else "# Written by fleet.studies.encounters.write_library: edit the generator, not this."
    ]
    lines += [
        f'name = "{name}"',
        f'description = "{description}"',
        f'vessel = "{VESSELS[vessel]}"',
        f"duration_s = {duration_s:g}",
        "control_period_s = 0.1",
        "physics_step_s = 0.05",
        'algorithm = "modified"',
        f'barrier_rows = "{barrier_rows}"',
        "",
        "[deadlock_resolution]",
        "enabled = true",
        f"accel_m_s2 = {dl.accel_m_s2!r}",
        f"range_m = {dl.range_m!r}",
        f"yield_accel_m_s2 = {dl.yield_accel_m_s2!r}",
        f'frame = "{dl.frame}"',
        f"clearance_d_min = {dl.clearance_d_min!r}",
        "",
        "[evaluation]",
        f"arrival_tolerance_m = {tol!r}",
        f"rest_speed_m_s = {rest!r}",
        "deadlock_time_s = 30.0",
    ]
    for i, (n, e, yaw, gn, ge) in enumerate(poses):
        lines += [
            "",
            "[[vessels]]",
            f"id = {i + 1}",
            f"start = {{ north_m = {_r(n * k)}, east_m = {_r(e * k)}, yaw_deg = {_r(yaw)} }}",
            f"goal = {{ north_m = {_r(gn * k)}, east_m = {_r(ge * k)} }}",
        ]
    return "\n".join(lines) + "\n"


def _r(value: float) -> str:
    return repr(round(float(value), 6) + 0.0)


def _heading(n: float, e: float, gn: float, ge: float) -> float:
    return math.degrees(math.atan2(ge - e, gn - n))


def head_on(vessel: str) -> tuple[str, str]:
    name = f"head-on-{vessel}"
    poses = [(0.0, 0.0, 0.0, 120.0, 0.0), (120.0, 0.0, 180.0, 0.0, 0.0)]
    return name, _toml(name, "Two vessels meet head-on, 120 m apart (scaled for CSAD)", vessel, poses, 400.0)


def crossing_90(vessel: str) -> tuple[str, str]:
    name = f"crossing-90-{vessel}"
    poses = [(0.0, 60.0, 0.0, 120.0, 60.0), (60.0, 0.0, 90.0, 60.0, 120.0)]
    return name, _toml(
        name, "Two vessels cross at right angles, goals 120 m ahead (scaled for CSAD)", vessel, poses, 400.0
    )


def overtaking(vessel: str) -> tuple[str, str]:
    name = f"overtaking-{vessel}"
    # the slower vessel ahead goes 80 m; the one 40 m behind (2 m to port) goes 200 m in the same time
    poses = [(40.0, 0.0, 0.0, 120.0, 0.0), (0.0, -2.0, 0.0, 200.0, -2.0)]
    return name, _toml(name, "A faster vessel overtakes a slower one on the same track", vessel, poses, 500.0)


def circle(vessel: str, n: int) -> tuple[str, str]:
    name = f"circle-{n}-{vessel}"
    radius = max(60.0, 8.0 * n)
    poses = []
    for i in range(n):
        a = 2 * math.pi * i / n
        north, east = radius * math.cos(a), radius * math.sin(a)
        poses.append((north, east, _heading(north, east, -north, -east), -north, -east))
    text = _toml(
        name, f"{n} vessels on a {radius * SCALE[vessel]:g} m circle swap to the antipodes", vessel, poses, 500.0
    )
    return name, text


def library(vessel: str) -> list[tuple[str, str]]:
    """(name, TOML) of every library scenario for one vessel."""
    return [head_on(vessel), crossing_90(vessel), overtaking(vessel)] + [circle(vessel, n) for n in CIRCLE_SIZES]


def write_library(directory: Path) -> list[Path]:
    out = []
    for vessel in VESSELS:
        for name, text in library(vessel):
            path = Path(directory) / f"{name}.toml"
            path.write_text(text)
            out.append(path)
    return out


def random_encounter(
    vessel: str,
    n: int,
    seed: int,
    *,
    area_m: float = 160.0,
    min_separation_d_min: float = 2.0,
    min_travel_m: float = 40.0,
    barrier_rows: str = DEFAULT_ROWS,
    duration_s: float = 500.0,
) -> tuple[str, str]:
    """N vessels with starts and goals drawn uniformly in a square of side ``area_m`` (full scale).

    Starts are at least ``min_separation_d_min`` d_min apart, and so are goals (otherwise two
    vessels could never both arrive); every vessel travels at least ``min_travel_m``; each
    starts heading for its goal. The same (vessel, n, seed) always gives the same file.
    """
    if vessel not in VESSELS:
        raise ValueError(f"vessel {vessel!r}: one of {list(VESSELS)}")
    if not 2 <= n <= 16:
        raise ValueError("n must be between 2 and 16")
    rng = np.random.default_rng([seed, n, list(VESSELS).index(vessel)])
    sep = min_separation_d_min * D_MIN["milliampere"]  # full-scale metres

    def draw(points: list, far_from=None) -> tuple[float, float]:
        for _ in range(10_000):
            p = rng.uniform(-area_m / 2, area_m / 2, size=2)
            if all(math.dist(p, q) >= sep for q in points) and (
                far_from is None or math.dist(p, far_from) >= min_travel_m
            ):
                return float(p[0]), float(p[1])
        raise ValueError(f"cannot place {n} vessels {sep:g} m apart in a {area_m:g} m square")

    starts: list = []
    goals: list = []
    for _ in range(n):
        starts.append(draw(starts))
    for s in starts:
        goals.append(draw(goals, far_from=s))
    poses = [(s[0], s[1], _heading(*s, *g), g[0], g[1]) for s, g in zip(starts, goals, strict=True)]
    name = f"random-{vessel}-n{n}-s{seed}"
    note = f"fleet.studies.encounters.random_encounter({vessel!r}, {n}, {seed}): starts and goals {sep:g} m apart"
    text = _toml(
        name,
        f"{n} vessels, random starts and goals (seed {seed})",
        vessel,
        poses,
        duration_s,
        barrier_rows=barrier_rows,
        note=note,
    )
    return name, text
