"""The diagnostics record an agent publishes each control period (JSON), and its schema.

Key: ``fleet/<fleet>/vessel/<id>/diag``. One record per control tick, stamped with the tick's
simulation time ``t``; the last record of a run has ``done: true`` and carries the agent's
counters. Observers (``fleet up``, the recorder, the live view) read these; nothing in the
control loop of another vessel does: vessels exchange only :mod:`bridge.vessel_state`.
"""

from __future__ import annotations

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
        "peer_age_s": {
            **_NUMBERS,
            "description": "simulation-time age of the newest state of each peer in 'peers' at this tick",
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
    },
    "required": ["t", "x", "u", "done"],
}
