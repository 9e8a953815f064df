"""Could the controlled vessel have avoided the uncontrolled one? A search over escape manoeuvres.

A pair of a controlled vessel c and an uncontrolled vessel u that comes below the safety
ratio of d_min counts as *unavoidable* only when this check says so:

1. The threat instant t0: the first tick at which u is within c's braking range, that is,
   the pair is closing and c could no longer take out the whole relative velocity before
   d_min even at its full thrust, d - d_min <= s_rel T + s_rel^2 / (2 a_max), with T the
   hull's reaction (braking.py) and a_max its best-direction acceleration.
2. From t0 on, every escape in a generous family is tried against u's *recorded* path: c as
   a double integrator with no reaction delay, no speed limit and a_max (the hull's largest
   acceleration, more than the braking rows ever plan with) held in one of 72 fixed
   directions, or holding its velocity, or braking to rest at a_max. Other vessels are ignored.
3. Unavoidable: no escape keeps the pair at or above the safety ratio of d_min until the
   end of the run. Anything else is a failure of the controller, however late the threat.

The family is generous to the controlled vessel on purpose (no rate limits, no other
neighbours, full thrust in the best direction): a pair it cannot save was lost to physics.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vehicle_agent.core.braking import braking_envelope
from vehicle_agent.core.controller import max_acceleration
from vessel_models.model import ned_velocity

DIRECTIONS = 72


def threat_tick(p_rel: np.ndarray, v_rel: np.ndarray, d_min: float, reaction_s: float, a_max: float) -> int | None:
    """First index where the pair is closing and within braking range (module docstring), or None."""
    d = np.hypot(p_rel[:, 0], p_rel[:, 1])
    d_dot = (p_rel * v_rel).sum(axis=1) / np.maximum(d, 1e-9)
    s_rel = np.hypot(v_rel[:, 0], v_rel[:, 1])
    inside = (d_dot < 0) & (d - d_min <= s_rel * reaction_s + s_rel * s_rel / (2 * a_max))
    hits = np.flatnonzero(inside)
    return int(hits[0]) if hits.size else None


def best_escape(t: np.ndarray, p0: np.ndarray, v0: np.ndarray, other: np.ndarray, a_max: float) -> tuple[float, str]:
    """Largest smallest distance to the recorded path ``other`` (n, 2) over the escape family,
    starting at ``p0``, ``v0`` at t[0]; and which manoeuvre gave it."""
    tau = (t - t[0])[:, None]
    best, name = -np.inf, ""
    angles = 2 * np.pi * np.arange(DIRECTIONS) / DIRECTIONS
    for k, theta in enumerate(angles):
        a = a_max * np.array((np.cos(theta), np.sin(theta)))
        p = p0 + v0 * tau + 0.5 * a * tau * tau
        worst = float(np.hypot(*(p - other).T).min())
        if worst > best:
            best, name = worst, f"accelerate towards {np.degrees(angles[k]):.0f} deg"
    held = p0 + v0 * tau
    worst = float(np.hypot(*(held - other).T).min())
    if worst > best:
        best, name = worst, "hold velocity"
    speed = float(np.hypot(*v0))
    if speed > 0:
        stop = speed / a_max
        ts = np.minimum(tau, stop)
        braked = p0 + v0 * ts - 0.5 * a_max * (v0 / speed) * ts * ts
        worst = float(np.hypot(*(braked - other).T).min())
        if worst > best:
            best, name = worst, "brake to rest"
    return best, name


def unavoidable_pairs(result, ratio: float) -> list[dict[str, Any]]:
    """Every (controlled, uncontrolled) pair of ``result`` that came below ``ratio`` d_min, with the
    criterion's numbers and its verdict ("unavoidable": True only when no escape existed)."""
    sc = result.scenario
    d_min = result.d_min_m
    model = result.spec.model
    a_max = max_acceleration(model)
    reaction = braking_envelope(model, sc.control_period_s, 0.0).reaction_s
    vel = ned_velocity(result.x)
    out = []
    ids = result.ids
    for c in np.flatnonzero(result.controlled):
        for u in np.flatnonzero(~result.controlled):
            p_rel = result.x[:, c, :2] - result.x[:, u, :2]
            d = np.hypot(p_rel[:, 0], p_rel[:, 1])
            if float(d.min()) >= ratio * d_min:
                continue
            k0 = threat_tick(p_rel, vel[:, c] - vel[:, u], d_min, reaction, a_max)
            entry = {
                "controlled": ids[c],
                "uncontrolled": ids[u],
                "min_distance_ratio": float(d.min()) / d_min,
                "threat_time_s": None,
                "threat_distance_m": None,
                "threat_closing_speed_m_s": None,
                "best_escape_ratio": None,
                "best_escape": "",
                "unavoidable": False,
            }
            if k0 is not None:
                best, name = best_escape(result.t[k0:], result.x[k0, c, :2], vel[k0, c], result.x[k0:, u, :2], a_max)
                v_rel = vel[k0, c] - vel[k0, u]
                entry.update(
                    threat_time_s=float(result.t[k0]),
                    threat_distance_m=float(d[k0]),
                    threat_closing_speed_m_s=float(np.hypot(*v_rel)),
                    best_escape_ratio=best / d_min,
                    best_escape=name,
                    unavoidable=bool(best < ratio * d_min),
                )
            out.append(entry)
    return out
