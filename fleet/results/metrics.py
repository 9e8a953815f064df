"""How a run is judged: distances, barrier values, arrival, deadlock, thruster utilisation.

Everything is computed from the recorded ground truth (the hulls' states), not from what
the controllers believed, so a run with barriers switched off is judged the same way.

Deadlock. A controlled vessel is *stuck* at t_k when it is slower than ``rest_speed_m_s``,
farther than ``arrival_tolerance_m`` from its goal, and one of its barrier rows was active
within the last second. The run is deadlocked if some vessel stays stuck for
``deadlock_time_s`` without a break, or if at the end some controlled vessel is at rest
short of its goal (whatever the reason, a vessel that stopped short did not succeed).

Utilisation (Table I). For each thruster, the mean over the last
``steady_state_window_s`` of |f| as a percentage of its limit on that side (f_max forward,
|f_min| reverse); the table gives the largest, smallest and mean over every thruster of
every vessel.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from fleet.sim import STATUS_BY_CODE, STATUS_CODES, SimResult
from fleet.sim.pairs import pairwise_barrier, pairwise_distances
from vehicle_agent.core.allocation import AllocationStatus
from vehicle_agent.core.barrier import RowVariant
from vehicle_agent.core.braking import braking_envelope, braking_values
from vessel_models.model import ned_velocity, utilization_percent

_ACTIVE_MEMORY_S = 1.0


@dataclass(frozen=True)
class Deadlock:
    detected: bool
    vessels: tuple[int, ...]
    since_s: float | None
    reason: str


def min_distance_series(result: SimResult) -> np.ndarray:
    d, _ = pairwise_distances(result.x)
    return d.min(axis=1) if d.shape[1] else np.full(len(result.t), np.inf)


def detect_deadlock(result: SimResult) -> Deadlock:
    ev = result.scenario.evaluation
    period = result.scenario.control_period_s
    speed = np.linalg.norm(ned_velocity(result.x), axis=-1)  # (T, N)
    away = np.linalg.norm(result.x[:, :, :2] - result.goals[None, :, :2], axis=-1) > ev.arrival_tolerance_m
    stopped = speed < ev.rest_speed_m_s
    window = max(1, round(_ACTIVE_MEMORY_S / period))
    # active within the last `window` samples: a windowed sum of the active flags
    cum = np.cumsum(result.barrier_active, axis=0)
    before = np.vstack([np.zeros((window, cum.shape[1]), dtype=cum.dtype), cum[:-window]])
    recent = (cum - before) > 0
    stuck = stopped & away & recent & result.controlled[None, :]
    need = round(ev.deadlock_time_s / period)
    vessels: list[int] = []
    since: float | None = None
    for i in range(stuck.shape[1]):
        start = _first_run(stuck[:, i], need)
        if start is not None:
            vessels.append(result.ids[i])
            t0 = float(result.t[start])
            since = t0 if since is None else min(since, t0)
    if vessels:
        return Deadlock(
            True, tuple(vessels), since, f"stopped short with an active barrier for {ev.deadlock_time_s:g} s"
        )
    short = stopped[-1] & away[-1] & result.controlled
    if np.any(short):
        ids = tuple(result.ids[i] for i in np.flatnonzero(short))
        return Deadlock(True, ids, float(result.t[-1]), "at rest short of the goal at the end of the run")
    return Deadlock(False, (), None, "")


def _first_run(mask: np.ndarray, length: int) -> int | None:
    """Index where the first run of ``length`` consecutive True values starts."""
    if length <= 0:
        return int(np.argmax(mask)) if mask.any() else None
    run = 0
    for k, flag in enumerate(mask):
        run = run + 1 if flag else 0
        if run >= length:
            return k - length + 1
    return None


def thruster_utilization(result: SimResult) -> np.ndarray:
    """(N, k) steady-state utilisation per thruster in percent (module docstring)."""
    model = result.spec.model
    k = model.n_thrusters
    window = max(1, round(result.scenario.evaluation.steady_state_window_s / result.scenario.control_period_s))
    f = result.u[-window - 1 : -1, :, :k]
    return utilization_percent(model, f).mean(axis=0)


def arrival_times(result: SimResult) -> list[float | None]:
    """First time each vessel is within tolerance of its goal and stays there to the end."""
    tol = result.scenario.evaluation.arrival_tolerance_m
    err = np.linalg.norm(result.x[:, :, :2] - result.goals[None, :, :2], axis=-1)
    out: list[float | None] = []
    for i in range(err.shape[1]):
        inside = err[:, i] <= tol
        if not inside[-1]:
            out.append(None)
            continue
        outside = np.flatnonzero(~inside)
        first = 0 if outside.size == 0 else int(outside[-1]) + 1
        out.append(float(result.t[first]))
    return out


FALLBACKS = (AllocationStatus.RELAXED, AllocationStatus.INACCURATE, AllocationStatus.FAILED)


def conflict_angle_deg(own_ne: np.ndarray, peers_ne: np.ndarray) -> float | None:
    """The largest angle between the normals of several barrier rows: the lines of sight from the
    vessel at ``own_ne`` to each peer in ``peers_ne`` (n, 2). 180 degrees: neighbours on opposite
    sides, no direction of escape helps both; None with fewer than two rows."""
    if len(peers_ne) < 2:
        return None
    normals = peers_ne - own_ne
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    cosines = np.clip(normals @ normals.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cosines.min())))


def relaxed_ticks(result: SimResult) -> list[dict[str, Any]]:
    """Every control tick at which a vessel's QP relaxed a barrier row: which rows were short
    (slack > 0) or binding, and the largest angle between their normals (true positions at t_k)."""
    if result.row_slack is None:
        return []
    relaxed = STATUS_CODES[AllocationStatus.RELAXED]
    out = []
    for k, i in zip(*np.nonzero(result.status[:-1] == relaxed), strict=True):
        slack, active = result.row_slack[k, i], result.row_active[k, i]
        rows = np.flatnonzero((np.nan_to_num(slack) > 0) | active)
        out.append(
            {
                "t_s": float(result.t[k]),
                "vessel": result.ids[i],
                "rows": [result.ids[j] for j in rows],
                "angle_deg": conflict_angle_deg(result.x[k, i, :2], result.x[k, rows, :2]),
                "max_slack_m_s": float(np.nanmax(slack)) if np.any(np.isfinite(slack)) else 0.0,
            }
        )
    return out


def started_inside_safe_set(result: SimResult) -> bool:
    """Every pair that some vessel avoids starts with h >= 0 (else the scenario asks the impossible):
    the paper's h, or for braking rows the braking envelopes' gap (vehicle_agent/core/braking.py)."""
    barrier = result.scenario.barrier_params(result.spec)
    _, pairs = pairwise_distances(result.x[:1])
    if result.barrier_rows is RowVariant.BRAKING:
        sc = result.scenario
        env = braking_envelope(result.spec.model, sc.control_period_s, sc.load_reserve_fraction)
        x0 = result.x[0]
        vel = ned_velocity(x0[None])[0]
        h0 = np.array(
            [braking_values(barrier, env, x0[i, :2], vel[i], np.r_[x0[j, :2], vel[j]][None])[0] for i, j in pairs]
        )
    else:
        h0 = pairwise_barrier(result.x[:1], barrier.d_min_m, barrier.k_v_s)[0]
    avoided = [p for p, (i, j) in enumerate(pairs) if result.controlled[i] or result.controlled[j]]
    return bool(np.all(h0[avoided] >= 0.0)) if result.cbf else True


def summarize(result: SimResult) -> dict[str, Any]:
    """The run's summary, as printed by ``fleet sim --json`` (docs/outputs.md lists the keys)."""
    sc = result.scenario
    ev = sc.evaluation
    barrier = sc.barrier_params(result.spec)
    d, pairs = pairwise_distances(result.x)
    h = pairwise_barrier(result.x, barrier.d_min_m, barrier.k_v_s)
    dmin_t = d.min(axis=1) if d.shape[1] else np.full(len(result.t), np.inf)
    k_min = int(np.argmin(dmin_t))
    final_err = np.linalg.norm(result.x[-1, :, :2] - result.goals[:, :2], axis=-1)
    arrivals = arrival_times(result)
    deadlock = detect_deadlock(result)
    util = thruster_utilization(result)
    steps = result.status[:-1]
    counts = {s.value: int(np.sum(steps == i)) for i, s in enumerate(STATUS_BY_CODE)}
    active_any = result.barrier_active[:-1].any(axis=1)
    below = dmin_t < barrier.d_min_m
    controlled = result.controlled
    arrived = bool(all(final_err[i] <= ev.arrival_tolerance_m for i in np.flatnonzero(controlled)))
    min_distance = float(dmin_t[k_min])
    safe = bool(min_distance >= ev.safety_ratio * barrier.d_min_m)
    violations = []
    per_pair = []
    for p, (i, j) in enumerate(pairs):
        k = int(np.argmin(d[:, p]))
        statuses = [STATUS_BY_CODE[result.status[k, v]].value for v in (i, j)]
        per_pair.append(
            {
                "pair": [result.ids[i], result.ids[j]],
                "min_distance_m": float(d[k, p]),
                "time_s": float(result.t[k]),
                "min_barrier_value": float(h[:, p].min()),
                "time_below_d_min_s": float(np.sum(d[:-1, p] < barrier.d_min_m) * sc.control_period_s),
            }
        )
        if d[k, p] < barrier.d_min_m:
            # solved: the QP met every row and the pair still came closer -- a limit of the method
            # itself; anything else means a fallback (relaxed slack, inaccurate, failed) was in use
            fallback = any(s != "solved" for s in statuses)
            violations.append(
                {
                    **per_pair[-1],
                    "qp_status": statuses,
                    "cause": "fallback in use" if fallback else "limit of the method (QP solved)",
                }
            )
    per_vessel = []
    for i, vid in enumerate(result.ids):
        others = [p for p, (a, b) in enumerate(pairs) if i in (a, b)]
        per_vessel.append(
            {
                "id": vid,
                "controlled": bool(controlled[i]),
                "qp_fallback_ticks": {s.value: int(np.sum(steps[:, i] == STATUS_CODES[s])) for s in FALLBACKS},
                "final_position_error_m": float(final_err[i]),
                "arrival_time_s": arrivals[i],
                "min_distance_m": float(d[:, others].min()) if others else None,
                "utilization_percent": [float(v) for v in util[i]],
                "held_s": float(result.holding[:, i].sum() * sc.control_period_s)
                if result.holding is not None
                else 0.0,
            }
        )
    solver_us = result.solver_time_s[:-1] * 1e6
    relaxed = relaxed_ticks(result)
    angles = [r["angle_deg"] for r in relaxed if r["angle_deg"] is not None]
    return {
        "scenario": sc.name,
        "vessel_type": result.spec.key,
        "algorithm": result.algorithm.value,
        "barrier_rows": result.barrier_rows,
        "delay_aware": result.delay_aware,
        "impairment": result.impairment.describe(),
        "link_counters": result.link_counters,
        "cbf": result.cbf,
        "deadlock_resolution": result.deadlock_resolution,
        "external_force_ned_n": [sc.environment.force_north_n, sc.environment.force_east_n],
        "uncontrolled": [vid for vid, c in zip(result.ids, controlled, strict=True) if not c],
        "vessels": len(result.ids),
        "d_min_m": barrier.d_min_m,
        "min_distance_m": min_distance,
        "min_distance_ratio": min_distance / barrier.d_min_m,
        "min_distance_time_s": float(result.t[k_min]),
        "time_below_d_min_s": float(np.sum(below[:-1]) * sc.control_period_s),
        "min_barrier_value": float(h.min()) if h.size else None,
        "max_final_position_error_m": float(final_err[controlled].max()) if controlled.any() else 0.0,
        "duration_s": sc.duration_s,
        "simulated_s": float(result.t[-1]),
        "settled_at_s": result.settled_at_s,
        "utilization_percent": {"max": float(util.max()), "min": float(util.min()), "mean": float(util.mean())},
        "qp_status_counts": counts,
        "cbf_active_fraction": float(active_any.mean()) if active_any.size else 0.0,
        "deadlock": deadlock.detected,
        "deadlock_vessels": list(deadlock.vessels),
        "deadlock_since_s": deadlock.since_s,
        "deadlock_reason": deadlock.reason,
        "violations": violations,
        "pairs": per_pair,
        "solver_time_us": {"p50": float(np.percentile(solver_us, 50)), "p99": float(np.percentile(solver_us, 99))},
        "started_inside_safe_set": started_inside_safe_set(result),
        "relaxed": {
            "ticks": len(relaxed),
            "one_row": sum(len(r["rows"]) == 1 for r in relaxed),
            "several_rows": len(angles),
            "max_angle_deg": max(angles) if angles else None,
            "median_angle_deg": float(np.median(angles)) if angles else None,
        },
        "safe": safe,
        "arrived": arrived,
        "success": bool(safe and arrived and not deadlock.detected),
        "safety_ratio": ev.safety_ratio,
        "arrival_tolerance_m": ev.arrival_tolerance_m,
        "per_vessel": per_vessel,
    }


def verdict(summary: dict[str, Any]) -> str:
    """One word for titles and logs: SUCCESS, or what went wrong first."""
    if summary["success"]:
        return "SUCCESS"
    problems = []
    if not summary["safe"]:
        problems.append("UNSAFE")
    if summary["deadlock"]:
        problems.append("DEADLOCK")
    elif not summary["arrived"]:
        problems.append("NOT ARRIVED")
    return " + ".join(problems)
