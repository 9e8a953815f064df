"""``vehicle-agent``: one vessel's control stack as its own process.

    hull --ODOMETRY(t_k)--> agent --VesselState(t_k)--> Zenoh --> other agents
                              |  <--VesselState(t_k)-- peers
                              |  VesselController.step (PID + CBF allocation, locally)
    hull <--HIL_ACTUATOR_CONTROLS(t_k)--+
                              +--diagnostics(t_k)--> Zenoh (observers: fleet up, recorders)

An agent started while its hull runs (its first ODOMETRY is past t = 0) joins at once, from
that state: a restarted agent needs no start grant, and its peers take its states by their
stamps, which go on from where its hull is.

lockstep: for each ODOMETRY(t_k) the agent publishes its own state, waits (bounded by
``--peer-wait``) for every peer's state stamped t_k, then commands. Deterministic.
realtime: it acts on each ODOMETRY with whatever peer states have arrived.

What the agent believes and decides lives in ``vehicle_agent.node.AgentNode`` (no transport);
this module is its process: a Zenoh session, a MAVLink connection, the fleet-wide start, the
lockstep wait, and ``main()``. Link impairment (``--impair``, bridge.impairment) is applied in
the node, at the receiver: on every peer link into this agent and on the hull link's ODOMETRY
(in realtime this loop puts each ODOMETRY through that link in wall time).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from collections import deque

from bridge import arguments, mavlink_pack, options, signing
from bridge import impairment as impairment_cli
from bridge import mavlink_profile as mp
from bridge.clock import Clock, parse_clock
from bridge.config import ConfigError
from bridge.impairment import ImpairmentConfig
from bridge.mavlink_input import MavlinkInput
from bridge.process import (
    RateLimitedLog,
    StopFlag,
    exit_watchdog,
    orphan_check,
    profiled,
    setup_logging,
    stop_flag,
)
from bridge.tick_profile import TickProfile
from bridge.zenoh_bus import (
    all_states_key,
    clock_key,
    mavlink_tap_key,
    recoverable_publisher,
    state_key,
    vessel_key,
)

from .agent_config import AgentConfig, load_agent_config
from .node import LOGGER, AgentCounters, AgentNode
from .peers import PEER_TIMEOUT_S
from .thrust_cache import recall_worst_direction_thrust

log = logging.getLogger(LOGGER)

INBOX_LIMIT = 4096  # Zenoh samples of one key waiting for the loop; beyond it the oldest is dropped (counted)
WATCHDOG_GRACE_S = 5.0  # an agent stops in well under a second; fleet up waits 3 s before SIGKILL
INBOX_KEYS = 1024  # keys the agent keeps a queue for (peer mode without access control: anyone may invent some)


BUSY_WAIT_S = 0.005  # the wait for a hull frame before the start, whose grant comes over Zenoh (wait_s)
IDLE_WAIT_S = 0.1  # the longest wait when nothing but a frame can be due: how soon a stop is noticed
LOCKSTEP_LOOK_S = 0.05  # lockstep, waiting for peers: how soon a stop is noticed (a peer's state wakes it at once)


def run_agent(
    cfg: AgentConfig,
    mavlink_endpoint: str,
    zenoh_config,
    clock: Clock,
    *,
    peer_wait_s: float,
    peer_timeout_s: float,
    stop: StopFlag,
    wait_start: bool = False,
    mavlink_tap: bool = True,
    impairment: ImpairmentConfig | None = None,
    signing_key: bytes | None = None,
    orphaned=lambda: False,
) -> AgentCounters:
    """The agent process's event loop: a Zenoh session and a MAVLink connection wired to an AgentNode."""
    import zenoh
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(
        mavlink_endpoint, source_system=200 + cfg.id % 50, source_component=1, dialect="common"
    )
    if signing_key is not None:
        signing.enable(conn, signing_key)
    else:
        signing.warn_unsigned(f"vehicle-agent {cfg.id}", mavlink_endpoint)
    mav = conn.mav
    prof = TickProfile(f"agent-{cfg.id}")  # CPU per part of the loop, with CBF_FLEET_TICK_PROFILE set
    recall_worst_direction_thrust(cfg.controller_config().model)  # the braking LPs, from the machine's cache
    with zenoh.open(zenoh_config) as session:
        # lockstep: nothing may be lost (every observer can count on every message), so a full
        # queue waits instead of dropping; realtime keeps Zenoh's default of dropping
        congestion = zenoh.CongestionControl.BLOCK if clock.lockstep else zenoh.CongestionControl.DROP
        # every publisher keeps a cache that observers ask for what they missed (a router that
        # died and came back, a recorder started again: bridge.zenoh_bus)
        publishers = {
            "state": recoverable_publisher(session, state_key(cfg.fleet, cfg.id), congestion),
            "diag": recoverable_publisher(session, vessel_key(cfg.fleet, cfg.id, "diag"), congestion),
        }
        put_parts = {"state": "put state", "diag": "put diagnostics"}
        # What only observers read (the diagnostics and the MAVLink taps) waits for the tick's next
        # state put or command: each burst of puts leaves as one batch, two a tick instead of four
        # or five, for the agent's, the router's and the recorder's threads to carry
        # (docs/design.md "One batch per burst"). A state is never held: peers want it at once.
        held: list[tuple[str, bytes]] = []

        def put(topic: str, payload: bytes) -> None:
            if topic != "state":
                held.append((topic, payload))
                return
            flush()  # the report's tap first, as it came
            with prof.part("put state"):
                publishers["state"].put(payload)

        def flush() -> None:
            for topic, payload in held:
                with prof.part(put_parts.get(topic, "put MAVLink taps")):
                    publishers[topic].put(payload)
            held.clear()

        node = AgentNode(cfg, clock, put, peer_timeout_s=peer_timeout_s, impairment=impairment, profile=prof)
        # The callback only stamps and queues (never blocks, never calls Zenoh); the loop does the
        # work. A bounded deque drops the oldest when full, like a ring channel, but the arrival
        # time is taken when the sample arrives, not when the loop gets round to it.
        # one queue per key, so that a peer that floods us pushes out only its own states
        inboxes: dict[str, deque[tuple[float, bytes]]] = {}
        arrived = threading.Event()  # set by every peer sample in lockstep, which waits on it, not on a timer
        lockstep = clock.lockstep

        def on_sample(sample) -> None:
            with prof.part("peer callback"):
                take(sample)

        def take(sample) -> None:
            key = str(sample.key_expr)
            box = inboxes.get(key)
            if box is None:
                if len(inboxes) >= INBOX_KEYS:  # only without access control can anyone invent keys
                    node.counters.inbox_overflow += 1
                    return
                box = inboxes.setdefault(key, deque())
            if len(box) >= INBOX_LIMIT:
                box.popleft()
                node.counters.inbox_overflow += 1
            box.append((time.monotonic(), sample.payload.to_bytes()))
            if lockstep:  # only the lockstep wait listens for it (an Event's set takes a lock)
                arrived.set()

        # not our own puts (the session would hand them back): one callback fewer per tick
        sub = session.declare_subscriber(all_states_key(cfg.fleet), on_sample, allowed_origin=zenoh.Locality.REMOTE)
        if mavlink_tap:  # every frame of the hull link, both directions, for recorders (docs/recordings.md)
            for direction in ("to_hull", "from_hull"):
                publishers[f"mavlink/{direction}"] = recoverable_publisher(
                    session, mavlink_tap_key(cfg.fleet, cfg.id, direction), congestion
                )
                node.published[f"mavlink/{direction}"] = 0
            mav.set_send_callback(lambda msg: node.publish("mavlink/to_hull", msg.get_msgbuf()))
        start_sub = session.declare_subscriber(clock_key(cfg.fleet), zenoh.handlers.RingChannel(16))
        node.started = not wait_start  # under fleet up: command only after the fleet-wide start
        held_start = None
        send_at: float | None = None  # realtime: the system time the fleet-wide start's first command goes out
        next_beat = 0.0

        def drain() -> None:
            """Raw arrivals into the node (its links apply the impairment: here, at the receiver)."""
            with prof.part("peer states"):
                for key, box in list(inboxes.items()):
                    while box:
                        arrived, payload = box.popleft()
                        node.on_peer_sample(key, payload, arrived)

        mav_in = MavlinkInput(
            conn,
            {"ODOMETRY", "HEARTBEAT", "ACTUATOR_OUTPUT_STATUS"},
            RateLimitedLog(LOGGER, f"vehicle-agent {cfg.id} MAVLink"),
            # the hull's report (ODOMETRY and ACTUATOR_OUTPUT_STATUS in one datagram) is one tap sample
            tap=(lambda frames: node.publish("mavlink/from_hull", frames)) if mavlink_tap else None,
        )
        frames: deque = deque()

        def next_frame(timeout: float):
            """The next accepted frame from the hull link, waiting up to ``timeout`` s for one."""
            if not frames:
                with prof.part("MAVLink in"):
                    frames.extend(mav_in.poll(timeout))
            return frames.popleft() if frames else None

        def own_state(msg) -> mp.HullState | None:
            """The hull's state from ODOMETRY, or None (refused, counted) if it is unusable or from the future."""
            with prof.part("MAVLink in"):
                return checked_state(msg)

        def checked_state(msg) -> mp.HullState | None:
            try:
                hull_state = mp.decode_odometry(msg)
            except mp.WireError as exc:
                mav_in.refuse(exc.reason, str(exc))
                return None
            if (why := node.refuse_own_state(hull_state)) is not None:
                mav_in.refuse("future", why)
                return None
            return hull_state

        limits = mp.ThrustLimits(node.model.limits.f_min_n, node.model.limits.f_max_n)

        def wait_s(beat_at: float) -> float:
            """How long the loop may wait for a hull frame. Running: until the heartbeat is due, or
            in realtime a delayed own state, at most IDLE_WAIT_S (a frame wakes it at once; peers'
            states are taken when it acts). Before the start (its grant comes over Zenoh): briefly."""
            if not node.started:
                return BUSY_WAIT_S
            now = time.monotonic()
            wait = min(IDLE_WAIT_S, beat_at - now)
            if not clock.lockstep and (due := node.own_link.next_due()) is not None:
                wait = min(wait, due - now)
            return max(0.0, wait)

        def send(command: mp.ThrusterCommand) -> None:
            with prof.part("MAVLink out"):  # the frame mav.send(mp.encode_command(...)) would write
                mavlink_pack.write(mav, mavlink_pack.command_frame(mav, command, limits))

        try:
            while not stop.is_set() and not orphaned():
                flush()  # nothing waits across a wait of the loop
                now = time.monotonic()
                if now >= next_beat:
                    with prof.part("MAVLink out"):
                        mav.send(mp.heartbeat(mav, hull=False, armed=True))
                    # often while the hull says nothing (before its first state, or a SITL started
                    # again, which answers only once it has heard from us)
                    quiet = node.last_odometry is None or now - node.last_odometry[1] > 1.0
                    next_beat = now + (0.2 if quiet else 1.0)
                drain()
                if not clock.lockstep:
                    with prof.part("peer states"):
                        node.deliver(time.monotonic(), node.now_sim())
                if not node.started:
                    while (grant := start_sub.try_recv()) is not None:
                        start_at = _start_instant(grant.payload.to_bytes())
                        if start_at is None:
                            node.counters.bad_grants += 1
                            node.rate_limited(
                                "bad_grant", "a sample on the clock key that is not 'start [unix seconds]'"
                            )
                        else:
                            # the fleet starts together, not when each agent notices; a hull whose
                            # t_0 has a phase (plant.config) starts that much later on the same clock
                            phase = 0.0 if held_start is None else clock.period_wall(held_start.sim_time_s)
                            send_at = start_at + phase
                            if clock.lockstep or held_start is None:
                                _sleep_until(send_at)
                                send_at = None
                            node.started = True
                if node.started and held_start is not None:
                    # the fleet-wide start, on the t_0 state already in hand. In realtime the first
                    # command is computed now and sent at the start instant: its hull's clock starts
                    # when it arrives, so the time the controller took would shift that hull's clock
                    # against the others (by up to 46 ms in a 16-vessel start, docs/results.md).
                    # The tick counts as taken at the start instant, where the own clock is anchored.
                    hull_state, held_start = held_start, None
                else:
                    msg = next_frame(wait_s(next_beat))
                    if clock.lockstep:
                        if msg is None or msg.get_type() != "ODOMETRY" or (hull_state := own_state(msg)) is None:
                            continue
                    else:
                        # realtime: every ODOMETRY goes through the hull link's impairment (wall
                        # time); act on the newest one delivered
                        while msg is not None:
                            if msg.get_type() == "ODOMETRY" and (checked := own_state(msg)) is not None:
                                node.own_link.offer(checked.sim_time_s, time.monotonic(), checked)
                            msg = next_frame(0.0)
                        due = node.own_link.due(time.monotonic())
                        if not due:
                            continue
                        node.counters.skipped_states += len(due) - 1
                        hull_state = max(due, key=lambda s: mp.time_usec(s.sim_time_s))
                with prof.part("own state"):
                    taken = time.monotonic() if send_at is None else _monotonic_at(send_at)
                    tick = node.on_own_state(hull_state, taken)
                if tick is None:
                    send_at = None  # (never the start's t_0 state, which is always acted on)
                    continue
                prof.tick()
                if tick.final:
                    send(node.final_command(tick))
                    node.counters.mavlink_rejected = mav_in.rejected()
                    node.finish(
                        tick, signing=None if signing_key is None else signing.counts(conn), mavlink=mav_in.summary()
                    )
                    break
                if not node.started and tick.step > 0:
                    # the hull's clock runs already: this agent was started again mid-run (fleet up's
                    # fault schedule, or by hand); it joins at once, from the hull's odometry
                    node.started = True
                    log.warning("vehicle-agent %d: the hull is at t = %.1f s already; joining the run", cfg.id, tick.t)
                if not node.started:
                    held_start = hull_state  # the hull holds t_0 until our first command
                    node.restart_controller()  # initialise from the state held at the start
                    continue
                if not clock.lockstep:
                    # the peers' states that came since the loop last woke (it sleeps until a frame
                    # or a heartbeat is due, not every few milliseconds), the newest there are
                    drain()
                    with prof.part("peer states"):
                        node.deliver(time.monotonic(), node.now_sim())
                if clock.lockstep:
                    # blocked until a peer's sample comes (cleared before the drain, so one that
                    # comes during it wakes the next wait): a timer that woke every half
                    # millisecond cost each waiting agent CPU the ones still computing needed
                    deadline = time.monotonic() + peer_wait_s
                    while (left := deadline - time.monotonic()) > 0:
                        arrived.clear()
                        drain()
                        if not node.missing_peers(tick.t) or stop.is_set() or orphaned():
                            break
                        arrived.wait(min(left, LOCKSTEP_LOOK_S))
                    if stop.is_set() or orphaned():
                        break  # told to stop, or fleet up is gone: not a peer's fault
                    if missing := node.missing_peers(tick.t):
                        node.go_on_without(missing, tick.t)
                    node.deliver(tick.t, tick.t)
                command = node.act(tick)
                if send_at is None:
                    send(command)
                else:  # the fleet-wide start's first command, computed ahead of its instant
                    _sleep_until(send_at)
                    send(command)
                    node.counters.start_late_us = max(0, round((time.time() - send_at) * 1e6))
                    send_at = None
                flush()  # the tick's diagnostics and its command's tap, together
        finally:
            try:  # the final record (and whatever else is held) is out before the publishers go
                flush()
            except zenoh.ZError as exc:  # a session already broken: say so, without hiding why the loop ended
                log.warning("vehicle-agent %d: %d held samples not published (%s)", cfg.id, len(held), exc)
            sub.undeclare()
            start_sub.undeclare()
            for pub in publishers.values():
                pub.undeclare()
            node.counters.mavlink_rejected = mav_in.rejected()
            prof.write()
    conn.close()
    return node.counters


def _start_instant(payload: bytes) -> float | None:
    """The system time in a start grant ``b"start <unix seconds>"``; a bare ``b"start"`` means now."""
    text = payload[:64].decode("ascii", errors="replace").split()
    if not text or text[0] != "start" or len(text) > 2 or len(payload) > 64:
        return None
    try:
        at = float(text[1]) if len(text) > 1 else time.time()
    except ValueError:
        return None
    return at if math.isfinite(at) else None


def _monotonic_at(unix_time: float) -> float:
    """The monotonic clock's reading at ``unix_time`` (system time), at most 10 s ahead, never behind."""
    return time.monotonic() + min(10.0, max(0.0, unix_time - time.time()))


def _sleep_until(unix_time: float) -> None:
    """Sleep to within about a millisecond of ``unix_time`` (at most 10 s, whatever the grant says)."""
    deadline = _monotonic_at(unix_time)
    while (left := deadline - time.monotonic()) > 0.002:
        time.sleep(left - 0.001)
    while time.monotonic() < deadline:
        pass


def parser() -> argparse.ArgumentParser:
    """The command line (fleet up builds its argv with fleet.launch.argv; a test parses it with this)."""
    parser = argparse.ArgumentParser(
        prog="vehicle-agent",
        description="One vessel's agent: PID + CBF allocation computed locally; own state and commands over "
        "MAVLink 2, peers' position and velocity over Zenoh.",
        parents=[
            options.clock_options(),
            options.zenoh_options(),
            options.signing_options("agent and its hull"),
            options.lifetime_options(),
            options.logging_options(),
        ],
    )
    parser.add_argument("--config", required=True, help="agent TOML (fleet agent-config SCENARIO --id N writes one)")
    parser.add_argument(
        "--mavlink",
        required=True,
        help="the hull's MAVLink endpoint, any pymavlink string: udpout:127.0.0.1:14550, tcp:host:5760, "
        "/dev/ttyUSB0,57600",
    )
    parser.add_argument(
        "--peer-wait",
        type=arguments.positive_float,
        default=10.0,
        help="lockstep: wall seconds to wait for peers' states before going on without (default 10)",
    )
    parser.add_argument(
        "--wait-start",
        action="store_true",
        help="wait for 'start' on fleet/<fleet>/clock before the first command (fleet up sets it)",
    )
    parser.add_argument(
        "--peer-timeout",
        type=arguments.positive_float,
        default=PEER_TIMEOUT_S,
        help="simulation seconds after a peer's newest state before it is held still where last believed to be "
        f"(default {PEER_TIMEOUT_S:g})",
    )
    impairment_cli.add_arguments(
        parser, "peer:delay_s=0.2,loss=0.2 | peer:3>*:jitter_s=0.05,jitter=normal | from_hull:burst=0.05/0.5"
    )
    parser.add_argument(
        "--no-mavlink-tap",
        action="store_true",
        help="do not republish the hull link's MAVLink frames on Zenoh (recorders then see no MAVLink)",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    setup_logging(args.log_level, args.log_json)
    try:
        cfg = load_agent_config(args.config)
        clock = parse_clock(args.clock)
        links = impairment_cli.from_arguments(args)
        key = options.signing_key(args)
        zconfig = options.zenoh_config(args)
    except (ConfigError, impairment_cli.ImpairmentError, signing.SigningError, ValueError) as exc:
        log.error("vehicle-agent: error: %s", exc)
        return 2
    stop = stop_flag()
    orphaned = orphan_check(args.exit_with_parent)
    exit_watchdog(orphaned, WATCHDOG_GRACE_S, f"vehicle-agent {cfg.id}")  # even if zenoh never returns
    with profiled(f"agent-{cfg.id}"):
        counters = run_agent(
            cfg,
            args.mavlink,
            zconfig,
            clock,
            peer_wait_s=args.peer_wait,
            peer_timeout_s=args.peer_timeout,
            stop=stop,
            wait_start=args.wait_start,
            mavlink_tap=not args.no_mavlink_tap,
            impairment=links,
            signing_key=key,
            orphaned=orphaned,
        )
    log.info(
        f"vehicle-agent {cfg.id}: {counters.ticks} ticks, peer messages {counters.peer_messages}, "
        f"rejected {counters.peer_rejected}, unknown ids {counters.peer_unknown_id}, "
        f"lockstep timeouts {counters.lockstep_timeouts}, MAVLink rejected {counters.mavlink_rejected}, "
        f"deadline misses {counters.deadline_misses}, skipped states {counters.skipped_states}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
