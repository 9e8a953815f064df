"""Zenoh key space and session configuration for a fleet.

Key space, one fleet per prefix:

| key                                | payload |
|------------------------------------|---------|
| ``fleet/<fleet>/vessel/<id>/state`` | VesselState (bridge.vessel_state) |
| ``fleet/<fleet>/clock``             | the fleet-wide start grant |
| ``fleet/<fleet>/vessel/<id>/diag``  | per-tick diagnostics, JSON (bridge.diagnostics) |
| ``fleet/<fleet>/vessel/<id>/mavlink/{to_hull,from_hull}`` | raw MAVLink frames of the hull link (a tap) |
| ``fleet/<fleet>/vessel/<id>/...``   | anything else a vessel publishes for observers |

Session configurations are built here so that every process spells them the same way:
``peer_config`` (explicit listen/connect endpoints), ``client_config`` (through a router),
``router_config`` and ``loopback_config`` for tests (loopback only, multicast scouting off,
an explicit port, so parallel test runs cannot see each other). Nothing here opens a
session: callers do, as a context manager, after any process spawning (zenoh-python is
not fork-safe).
"""

from __future__ import annotations

import json
import re

import zenoh

TX_QUEUE_BATCHES = 16
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def _check_fleet(fleet: str) -> str:
    if not _NAME.match(fleet):
        raise ValueError(f"fleet name {fleet!r}: use 1-64 letters, digits, '-' or '_'")
    return fleet


def state_key(fleet: str, vessel_id: int) -> str:
    return f"fleet/{_check_fleet(fleet)}/vessel/{int(vessel_id)}/state"


def all_states_key(fleet: str) -> str:
    return f"fleet/{_check_fleet(fleet)}/vessel/*/state"


def clock_key(fleet: str) -> str:
    return f"fleet/{_check_fleet(fleet)}/clock"


def vessel_key(fleet: str, vessel_id: int, topic: str) -> str:
    if not _NAME.match(topic):
        raise ValueError(f"topic {topic!r}: use letters, digits, '-' or '_'")
    return f"fleet/{_check_fleet(fleet)}/vessel/{int(vessel_id)}/{topic}"


TAP_DIRECTIONS = ("to_hull", "from_hull")


def mavlink_tap_key(fleet: str, vessel_id: int, direction: str) -> str:
    """Where an agent republishes the raw MAVLink frames of its hull link, one frame per sample."""
    if direction not in TAP_DIRECTIONS:
        raise ValueError(f"direction {direction!r}: one of {TAP_DIRECTIONS}")
    return f"fleet/{_check_fleet(fleet)}/vessel/{int(vessel_id)}/mavlink/{direction}"


def vessel_id_from_key(key: str) -> int | None:
    """The id in ``fleet/<fleet>/vessel/<id>/...``, or None for any other key."""
    parts = str(key).split("/")
    if len(parts) >= 4 and parts[0] == "fleet" and parts[2] == "vessel" and parts[3].isascii() and parts[3].isdigit():
        return int(parts[3])
    return None


def _config(mode: str, listen: list[str], connect: list[str], multicast: bool) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(connect))
    config.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    # Zenoh queues 2 batches per link and priority before it drops (after waiting 1 ms): on a
    # loaded host a starved sender or router thread overflows that in a moment. 16 batches
    # (up to 64 KiB each) absorb a scheduler hiccup without blocking anyone (docs/recordings.md).
    config.insert_json5("transport/link/tx/queue/size/data", json.dumps(TX_QUEUE_BATCHES))
    return config


def peer_config(
    listen: list[str] | None = None, connect: list[str] | None = None, multicast: bool = False
) -> zenoh.Config:
    """A peer with explicit endpoints, e.g. listen=["tcp/0.0.0.0:7447"], connect=["tcp/10.0.0.2:7447"]."""
    return _config("peer", list(listen or []), list(connect or []), multicast)


def client_config(router: list[str], credentials=None) -> zenoh.Config:
    """A client of one or more routers, e.g. ["tcp/192.168.1.10:7447"]; ``credentials``
    (bridge.zenoh_auth.Credentials) for a router that authenticates."""
    if not router:
        raise ValueError("a client needs at least one router endpoint")
    config = _config("client", [], list(router), False)
    if credentials is not None:
        config.insert_json5(
            "transport/auth/usrpwd", json.dumps({"user": credentials.user, "password": credentials.password})
        )
    return config


def router_config(listen: list[str], auth: dict | None = None) -> zenoh.Config:
    """A router; ``auth`` (bridge.zenoh_auth.read_router_auth) turns on authentication and access control."""
    config = _config("router", list(listen), [], False)
    if auth is not None:
        config.insert_json5("transport/auth/usrpwd", json.dumps(auth["usrpwd"]))
        if "access_control" in auth:
            config.insert_json5("access_control", json.dumps(auth["access_control"]))
    return config


def loopback_config(port: int, *, listen: bool) -> zenoh.Config:
    """For tests: one side listens on tcp/127.0.0.1:port, the others connect to it."""
    endpoint = [f"tcp/127.0.0.1:{int(port)}"]
    return _config("peer", endpoint if listen else [], [] if listen else endpoint, False)
