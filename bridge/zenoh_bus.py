"""Zenoh key space and session configuration for a fleet.

Key space, one fleet per prefix:

| key                                | payload |
|------------------------------------|---------|
| ``fleet/<fleet>/vessel/<id>/state`` | VesselState (bridge.vessel_state) |
| ``fleet/<fleet>/clock``             | the fleet-wide start grant |
| ``fleet/<fleet>/vessel/<id>/diag``  | per-tick diagnostics, JSON (bridge.diagnostics) |
| ``fleet/<fleet>/vessel/<id>/mavlink/{to_hull,from_hull}`` | raw MAVLink frames of the hull link (a tap) |
| ``fleet/<fleet>/vessel/<id>/...``   | anything else a vessel publishes for observers |

Every vessel publishes through ``recoverable_publisher``: Zenoh's advanced publisher, which
numbers its samples and keeps the last ``CACHE_SAMPLES`` of them. Observers that must hold every
message (the recorder, ``fleet up``'s collector) subscribe with ``recovering_subscriber``, which
notices a gap in the numbers (or a publisher it had not heard of, with its heartbeat) and asks
the publisher's cache for what it missed: a router that dies and comes back, or a recorder that
starts again, loses nothing the caches still hold (docs/recordings.md "Outages"). Agents read
peers' states with a plain subscriber: a state recovered late is of no use to a barrier.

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
# what a vessel's publisher keeps for observers that missed samples: 4096 diagnostics records
# are 410 s of a 10 Hz run; the busiest key, the MAVLink tap from the hull, has about 2 frames a
# tick (ODOMETRY, ACTUATOR_OUTPUT_STATUS, a heartbeat a second): 200 s
CACHE_SAMPLES = 4096
# what a subscriber that starts late (a recorder started again) asks each cache for: 100 s of
# a 10 Hz key, 50 s of the busiest MAVLink tap (fetch_caches)
HISTORY_SAMPLES = 1000
HEARTBEAT_S = 0.5  # a publisher says how far it has counted this often, so a gap at its end shows too
RECONNECT_MAX_MS = 1000  # a client whose router went away tries again at least this often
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
    # a router that dies and comes back (fleet up restarts it): every client connects again by
    # itself and declares its subscribers anew; by default it would wait up to 4 s between tries
    config.insert_json5(
        "connect/retry",
        json.dumps({"period_init_ms": 250, "period_max_ms": RECONNECT_MAX_MS, "period_increase_factor": 2}),
    )
    return config


def recoverable_publisher(session, key: str, congestion_control=None, cache_samples: int = CACHE_SAMPLES):
    """A publisher whose last ``cache_samples`` samples a recovering subscriber can ask for again."""
    from zenoh import ext

    return ext.declare_advanced_publisher(
        session,
        key,
        congestion_control=congestion_control,
        cache=ext.CacheConfig(cache_samples),
        sample_miss_detection=ext.MissDetectionConfig(heartbeat=HEARTBEAT_S),
        publisher_detection=True,
    )


def recovering_subscriber(session, key: str, handler):
    """A subscriber that asks recoverable publishers for the samples it missed; returns it, with
    ``missed()``: samples nobody could give back (a publisher's cache had moved on), counted by
    Zenoh's miss listener. What the publishers held before it started: :func:`fetch_caches`."""
    from zenoh import ext

    sub = ext.declare_advanced_subscriber(session, key, handler, recovery=ext.RecoveryConfig(heartbeat=True))
    lost = [0]
    listener = sub.sample_miss_listener(lambda miss: lost.__setitem__(0, lost[0] + miss.nb))
    return RecoveringSubscriber(sub, listener, lost)


class RecoveringSubscriber:
    def __init__(self, sub, listener, lost: list[int]) -> None:
        self._sub, self._listener, self._lost = sub, listener, lost

    def try_recv(self):
        return self._sub.try_recv()

    def missed(self) -> int:
        return self._lost[0]

    def undeclare(self) -> None:
        self._listener.undeclare()
        self._sub.undeclare()


def fetch_caches(session, key: str, max_samples: int = HISTORY_SAMPLES, timeout_s: float = 10.0):
    """The samples the recoverable publishers under ``key`` still hold, their last ``max_samples``
    each, by a plain query of their caches.

    Zenoh's own history for a late subscriber (``HistoryConfig``) loses a publisher's history
    whenever one of its live samples reaches the subscriber before the history does: four
    vessels publishing while a recorder started gave the whole history for some keys and none
    for others, and a restarted recorder lost 333-2 253 of 121 000 messages. Asked this way,
    every cache answers in full; the live samples that overlap are repeats a reader skips.
    """
    import zenoh

    selector = f"{key}/@adv/pub/**?_anyke;_max={int(max_samples)}"
    for reply in session.get(selector, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is not None:
            yield reply.ok


def connected_to_router(session) -> bool:
    """A client session's link to its router is up (False while the router is away)."""
    return bool(list(session.info.routers_zid()))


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
