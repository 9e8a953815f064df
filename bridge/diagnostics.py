"""The diagnostics record an agent publishes each control period (JSON): encoder, decoder, schema.

Key: ``fleet/<fleet>/vessel/<id>/diag``. One record per control tick, stamped with the tick's
simulation time ``t`` (:func:`encode_tick`); the last record of a run has ``done: true`` and
carries the agent's counters (:func:`encode_final`). Observers (``fleet up``, the recorder, the
live view) read them with :func:`decode`; nothing in the control loop of another vessel does:
vessels exchange only :mod:`bridge.vessel_state`. :data:`JSON_SCHEMA` describes a record; a
test validates real records of a fleet run against it.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from . import jsonio

_NUMBERS = {"type": "array", "items": {"type": "number"}}
_NULLABLE = {"type": ["number", "null"]}

JSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "AgentDiagnostics",
    "description": "What one vessel's agent saw and decided in one control period (bridge.diagnostics)",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "simulation time of the tick, s"},
        "x": {**_NUMBERS, "description": "own state [north m, east m, yaw rad, u m/s, v m/s, r rad/s]"},
        "u": {**_NUMBERS, "description": "input [f_1..f_k N, alpha_1..alpha_k rad] sent to the hull"},
        "done": {"type": "boolean", "description": "the last record of the run"},
        "late": {"type": "boolean", "description": "realtime: the command left after its deadline"},
        "tau_d": {**_NUMBERS, "description": "desired generalised force from the PID [N, N, N m]"},
        "eta_ref": {**_NUMBERS, "description": "reference-filter pose [north m, east m, yaw rad]"},
        "status": {
            "type": "string",
            "description": "allocation status: solved, relaxed, inaccurate, failed, invalid_input, waiting",
        },
        "active": {"type": "boolean", "description": "some barrier row held with equality"},
        "min_h": _NULLABLE,
        "max_slack": {"type": "number"},
        "solver_time_us": {"type": "number"},
        "iterations": {"type": "integer"},
        "peers": {"type": "array", "items": {"type": "integer"}, "description": "ids of the rows below"},
        "h": {**_NUMBERS, "description": "barrier value h^ij for each peer in 'peers', as this vessel saw it"},
        "slack": {**_NUMBERS, "description": "shortfall of each peer's row in 'peers', m/s (0: met)"},
        "row_active": {
            "type": "array",
            "items": {"type": "boolean"},
            "description": "whether each peer's row in 'peers' held with equality",
        },
        "peer_age_s": {
            **_NUMBERS,
            "description": "simulation-time age of the newest state of each peer in 'peers' at this tick",
        },
        "holding": {
            "type": "boolean",
            "description": "braking to rest or keeping station for a lost peer (vehicle_agent/core/silence.py)",
        },
        "lost": {
            "type": "array",
            "items": {"type": "boolean"},
            "description": "whether each peer in 'peers' is lost (unheard longer than the silent-peer rule's after_s)",
        },
        "lockstep_timeouts": {"type": "integer"},
        "peer_latency_ms": {"type": "object"},
        "published": {"type": "object", "description": "final record: messages this agent published, by topic"},
        "counters": {"type": "object", "description": "final record: the agent's counters"},
        "links": {
            "type": "object",
            "description": "final record: each impaired link into this agent (bridge.impairment counters)",
        },
        "peer_table": {"type": "object", "description": "final record: what became of delivered peer states"},
        "signing": {
            "type": ["object", "null"],
            "description": "final record: hull-link frames accepted and rejected by signature (null: unsigned)",
        },
        "inputs": {
            "type": "object",
            "description": "final record: every input's verdict, per peer key and for the MAVLink link",
        },
    },
    "required": ["t", "x", "u", "done", "late"],
    "additionalProperties": False,
}


def _floats(values) -> list[float]:
    # numpy's tolist makes the Python floats float() would, without a numpy scalar for each
    return np.asarray(values, dtype=float).tolist()


def _bools(values) -> list[bool]:
    return np.asarray(values, dtype=bool).tolist()


def encode_tick(
    t: float,
    x: np.ndarray,
    u: np.ndarray,
    out=None,
    *,
    late: bool = False,
    status: str | None = None,
    peers: tuple[list[int], np.ndarray] | None = None,
    reference: np.ndarray | None = None,
) -> bytes:
    """One control period's record: the state acted on, the command, and (``out``: the controller's
    ControlOutput) what the allocation decided and why; ``status`` overrides it ("waiting")."""
    record: dict[str, Any] = {"t": t, "x": _floats(x), "u": _floats(u), "done": False, "late": late}
    if status is not None:
        record["status"] = status
    if reference is not None:
        record["eta_ref"] = _floats(reference)
    if peers is not None:
        record["peers"] = list(peers[0])
        record["peer_age_s"] = _floats(peers[1])
    if out is not None:
        a = out.allocation
        record.update(
            {
                "tau_d": _floats(out.tau_d),
                "status": a.status.value,
                "active": bool(a.any_active),
                "min_h": float(np.min(a.h)) if a.h.size else None,
                "max_slack": float(np.max(a.slack)) if a.slack.size else 0.0,
                "solver_time_us": a.solver_time_s * 1e6,
                "iterations": a.iterations,
                "h": _floats(a.h),
                "slack": _floats(a.slack),
                "row_active": _bools(a.active),
            }
        )
        if getattr(out, "lost", None) is not None:  # the silent-peer rule runs
            record["holding"] = bool(out.holding)
            record["lost"] = _bools(out.lost)
    return _dumps(record)


def _dumps(record: dict) -> bytes:
    """The record as JSON: by orjson (about 8 times faster, compact), unless it holds a None or a
    non-finite number. orjson writes both as null, and a NaN must reach ``fleet up`` as NaN (it
    fills arrays with what it reads, and None is no float), so those records take json.dumps,
    which writes Python's NaN token."""
    try:
        data = jsonio.dumps(record)
    except TypeError:
        return json.dumps(record).encode()
    return json.dumps(record).encode() if b"null" in data else data


def encode_final(
    t: float,
    x: np.ndarray,
    u: np.ndarray,
    *,
    latencies: list[float],
    published: dict[str, int],
    counters: dict[str, int],
    links: dict,
    peer_table: dict,
    signing: dict | None,
    inputs: dict,
) -> bytes:
    """The run's last record: the agent's counters, what it published and what became of its inputs."""
    record: dict[str, Any] = {"t": t, "x": _floats(x), "u": _floats(u), "done": True, "late": False}
    record.update(
        links=links,
        peer_table=peer_table,
        signing=signing,  # null: the hull link was not signed
        inputs=inputs,
        lockstep_timeouts=counters["lockstep_timeouts"],
        published=dict(published),
        counters=dict(counters),
    )
    if latencies:
        ms = np.asarray(latencies) * 1e3
        record["peer_latency_ms"] = {
            "p50": float(np.percentile(ms, 50)),
            "p99": float(np.percentile(ms, 99)),
            "n": len(ms),
        }
    return json.dumps(record).encode()


def decode(payload: bytes, inputs: int, end_s: float = math.inf) -> dict | None:
    """A record as :func:`encode_tick` / :func:`encode_final` write it, or None: not JSON, not an
    object, or ``t``, ``x`` or ``u`` missing, of the wrong type or length (``inputs`` values of
    ``u``), non-finite, or ``t`` outside [0, ``end_s``] (the run's end: a stamp from the future).

    This is the cheap check an observer makes on every sample; the full schema is for tests and
    for tools that read recordings."""
    try:
        record = jsonio.loads(payload)
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None
    if not isinstance(record, dict):
        return None
    t, x, u = record.get("t"), record.get("x"), record.get("u")
    if not _finite_number(t) or not 0.0 <= t <= end_s:
        return None
    if not (isinstance(x, list) and len(x) == 6 and all(_finite_number(v) for v in x)):
        return None
    if not (isinstance(u, list) and len(u) == inputs and all(_finite_number(v) for v in u)):
        return None
    return record


def _finite_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
