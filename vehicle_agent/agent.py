"""``vehicle-agent``: one vessel's control stack as its own process.

    hull --ODOMETRY(t_k)--> agent --VesselState(t_k)--> Zenoh --> other agents
                              |  <--VesselState(t_k)-- peers
                              |  VesselController.step (PID + CBF allocation, locally)
    hull <--HIL_ACTUATOR_CONTROLS(t_k)--+
                              +--diagnostics(t_k)--> Zenoh (observers: fleet up, recorders)

lockstep: for each ODOMETRY(t_k) the agent publishes its own state, waits (bounded by
``--peer-wait``) for every peer's state stamped t_k, then commands. Deterministic.
realtime: it acts on each ODOMETRY with whatever peer states have arrived.

Peers go through ``vehicle_agent.peers.PeerTable``: the newest delivered state of each, as it
is (the paper) or, with the delay-aware barrier, extrapolated to now; a peer that goes quiet
is held still where last believed to be after ``--peer-timeout`` seconds of simulation time.
Malformed peer payloads, unknown ids, non-finite values, stamps from the future or the far
past, repeats and a second sender for one id are counted and dropped.

Link impairment (``--impair``, bridge.impairment) is applied here, at the receiver: on every
peer link into this agent and on the hull link's ODOMETRY. In lockstep the ODOMETRY frame is
still the clock; the impairment decides which own state the controller gets.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from bridge import arguments, signing
from bridge import impairment as impairment_cli
from bridge import mavlink_profile as mp
from bridge.clock import Clock, parse_clock
from bridge.impairment import ImpairedChannel, ImpairmentConfig, link_name
from bridge.mavlink_input import MavlinkInput
from bridge.process import RateLimitedLog, orphan_check, stop_flag
from bridge.vessel_state import StateDecodeError, VesselState, decode_state, encode_state
from bridge.zenoh_auth import CredentialsError, read_credentials
from bridge.zenoh_bus import (
    all_states_key,
    client_config,
    clock_key,
    mavlink_tap_key,
    peer_config,
    state_key,
    vessel_id_from_key,
    vessel_key,
)

from .agent_config import AgentConfig, load_agent_config
from .config import ConfigError
from .core.controller import VesselController
from .core.vessel import ned_velocity
from .peers import PEER_TIMEOUT_S, PeerTable

INBOX_LIMIT = 4096  # Zenoh samples of one key waiting for the loop; beyond it the oldest is dropped (counted)
INBOX_KEYS = 1024  # keys the agent keeps a queue for (peer mode without access control: anyone may invent some)


@dataclass
class AgentCounters:
    ticks: int = 0
    peer_messages: int = 0  # decoded states of expected peers (then screened by the peer table)
    peer_rejected: int = 0  # samples under an expected peer's key that are not a valid state of that peer
    peer_unknown_id: int = 0
    own_key: int = 0  # samples under this vessel's own state key, which it does not read
    bad_grants: int = 0  # samples on the clock key that are not a start grant
    inbox_overflow: int = 0  # samples dropped because the loop fell INBOX_LIMIT behind on one key (oldest first)
    lockstep_timeouts: int = 0
    mavlink_rejected: int = 0
    deadline_misses: int = 0  # the command left more than one control period after its state arrived
    skipped_states: int = 0  # realtime: states overtaken by a newer one before we could act


class ArrivalLog:
    """Lockstep: which control steps each peer's raw (not yet impaired) states have reached us for.

    The agent waits until every peer it still waits for has sent its state of step k; only then
    are the links' deliveries up to t_k known, whatever delay and loss the links add.
    """

    def __init__(self, ids: tuple[int, ...], period_s: float) -> None:
        self.ids = ids
        self.period_s = period_s
        self.steps: dict[int, set[int]] = {pid: set() for pid in ids}
        self.absent: set[int] = set()  # peers we stopped waiting for, until they speak again

    def add(self, pid: int, stamp_s: float) -> None:
        self.absent.discard(pid)
        steps = self.steps[pid]
        steps.add(round(stamp_s / self.period_s))
        if len(steps) > 16:
            steps.discard(min(steps))

    def missing_at(self, t_s: float) -> list[int]:
        step = round(t_s / self.period_s)
        return [pid for pid in self.ids if pid not in self.absent and step not in self.steps[pid]]


def run_agent(
    cfg: AgentConfig,
    mavlink_endpoint: str,
    zenoh_config,
    clock: Clock,
    *,
    peer_wait_s: float,
    peer_timeout_s: float,
    stop: list[bool],
    wait_start: bool = False,
    mavlink_tap: bool = True,
    impairment: ImpairmentConfig | None = None,
    signing_key: bytes | None = None,
    orphaned=lambda: False,
    log=lambda line: print(line, file=sys.stderr),
) -> AgentCounters:
    import zenoh
    from pymavlink import mavutil

    controller_cfg = replace(cfg.controller_config(), age_cap_s=peer_timeout_s)
    model = controller_cfg.model
    k = model.n_thrusters
    limits = mp.ThrustLimits(model.limits.f_min_n, model.limits.f_max_n)
    controller = VesselController(controller_cfg, cfg.goal_eta(), max_neighbours=len(cfg.peers))
    period = cfg.control_period_s
    model_name = "extrapolate" if cfg.delay_aware else "plain"
    peers = PeerTable(ids=cfg.peers, timeout_s=peer_timeout_s, model=model_name)
    arrivals = ArrivalLog(cfg.peers, period)
    impairment = impairment or ImpairmentConfig()
    links = {
        pid: ImpairedChannel(
            impairment.link("peer", pid, cfg.id), impairment.seed, link_name("peer", pid, cfg.id), period
        )
        for pid in cfg.peers
    }
    own_link = ImpairedChannel(
        impairment.link("from_hull", None, cfg.id), impairment.seed, link_name("from_hull", None, cfg.id), period
    )
    own_known: tuple[float, np.ndarray] | None = None  # the newest own state delivered (lockstep impairment)
    own_offered: int | None = None  # the last step offered to the hull link (the t_0 state repeats)
    cooperative_ids = set(cfg.cooperative_peers)
    counters = AgentCounters()
    steps = round(cfg.duration_s / cfg.control_period_s) if cfg.duration_s > 0 else None
    conn = mavutil.mavlink_connection(
        mavlink_endpoint, source_system=200 + cfg.id % 50, source_component=1, dialect="common"
    )
    if signing_key is not None:
        signing.enable(conn, signing_key)
    else:
        signing.warn_unsigned(f"vehicle-agent {cfg.id}", mavlink_endpoint)
    mav = conn.mav
    with zenoh.open(zenoh_config) as session:
        # The callback only stamps and queues (never blocks, never calls Zenoh); the loop does the
        # work. A bounded deque drops the oldest when full, like a ring channel, but the arrival
        # time is taken when the sample arrives, not when the loop gets round to it.
        # one queue per key, so that a peer that floods us pushes out only its own states
        inboxes: dict[str, deque[tuple[float, bytes]]] = {}
        # what became of every sample under each peer's key (docs/entry-points.md): "received",
        # then one verdict each: why it was refused, "after_end", or "offered" to the peer's link
        # (whose counters tell lost and delivered) and, once delivered, the peer table's verdict
        # as "delivered:<verdict>"
        peer_inputs: dict[int, dict[str, int]] = {pid: {"received": 0} for pid in cfg.peers}

        def tally(pid: int, verdict: str) -> None:
            row = peer_inputs[pid]
            row[verdict] = row.get(verdict, 0) + 1

        def on_sample(sample) -> None:
            key = str(sample.key_expr)
            box = inboxes.get(key)
            if box is None:
                if len(inboxes) >= INBOX_KEYS:  # only without access control can anyone invent keys
                    counters.inbox_overflow += 1
                    return
                box = inboxes.setdefault(key, deque())
            if len(box) >= INBOX_LIMIT:
                box.popleft()
                counters.inbox_overflow += 1
            box.append((time.monotonic(), sample.payload.to_bytes()))

        sub = session.declare_subscriber(all_states_key(cfg.fleet), on_sample)
        # lockstep: nothing may be lost (every observer can count on every message), so a full
        # queue waits instead of dropping; realtime keeps Zenoh's default of dropping
        congestion = zenoh.CongestionControl.BLOCK if clock.lockstep else zenoh.CongestionControl.DROP
        published: dict[str, int] = {}

        def publisher(topic: str, key: str):
            pub = session.declare_publisher(key, congestion_control=congestion)
            published[topic] = 0

            def put(payload: bytes) -> None:
                pub.put(payload)
                published[topic] += 1

            put.undeclare = pub.undeclare
            return put

        put_state = publisher("state", state_key(cfg.fleet, cfg.id))
        put_diag = publisher("diag", vessel_key(cfg.fleet, cfg.id, "diag"))
        taps = []
        if mavlink_tap:  # every frame of the hull link, both directions, for recorders (docs/recordings.md)
            put_to_hull = publisher("mavlink/to_hull", mavlink_tap_key(cfg.fleet, cfg.id, "to_hull"))
            put_from_hull = publisher("mavlink/from_hull", mavlink_tap_key(cfg.fleet, cfg.id, "from_hull"))
            mav.set_send_callback(lambda msg: put_to_hull(msg.get_msgbuf()))
            conn.message_hooks.append(lambda _conn, msg: put_from_hull(bytes(msg.get_msgbuf())))
            taps = [put_to_hull, put_from_hull]
        start_sub = session.declare_subscriber(clock_key(cfg.fleet), zenoh.handlers.RingChannel(16))
        latencies: list[float] = []  # realtime: wall seconds from a peer state's stamp to its arrival
        last_odometry = None  # (sim time, wall time) of the newest own state
        started = not wait_start  # under fleet up: command only after the fleet-wide start
        held_start = None
        state = None
        seq = 0
        next_beat = 0.0
        u_last = np.zeros(2 * k)

        def now_sim() -> float | None:
            """Our best idea of the present simulation time (realtime: from the newest own state)."""
            if last_odometry is None:
                return None
            if clock.lockstep:
                return last_odometry[0]
            return last_odometry[0] + (time.monotonic() - last_odometry[1]) * clock.speed

        def drain() -> None:
            """Raw arrivals into the links (applied at the receiver: here)."""
            for key, box in list(inboxes.items()):
                while box:
                    arrived, payload = box.popleft()
                    take(key, arrived, payload)

        def take(key: str, arrived: float, payload: bytes) -> None:
            """One sample under a state key: into the peer's link, or refused and counted."""
            pid = vessel_id_from_key(key)
            if pid == cfg.id:
                counters.own_key += 1  # our own states (and whatever else a holder of our credentials says)
                return
            if pid not in cfg.peers:
                counters.peer_unknown_id += 1
                rate_limited("unknown_id", f"a sample under {key}, not a peer of this vessel")
                return
            tally(pid, "received")
            try:
                peer_state = decode_state(payload)
            except StateDecodeError as exc:
                counters.peer_rejected += 1
                tally(pid, exc.reason)
                rate_limited(exc.reason, f"peer {pid}: {exc}")
                return
            if peer_state.id != pid:
                counters.peer_rejected += 1
                tally(pid, "id_mismatch")
                rate_limited("id_mismatch", f"a state claiming id {peer_state.id} under peer {pid}'s key")
                return
            counters.peer_messages += 1
            verdict = peers.check(peer_state, now_sim())
            if verdict != "accepted":
                tally(pid, verdict)
                if verdict != "repeat":  # said again: harmless, not worth a line
                    rate_limited(verdict, f"peer {pid}: {verdict} state stamped {peer_state.stamp_s:.3f} s")
                return
            if steps is not None and round(peer_state.stamp_s / period) >= steps:
                tally(pid, "after_end")  # the run's last instant: no command follows it (its arrival is a race)
                return
            tally(pid, "offered")
            if clock.lockstep:
                arrivals.add(pid, peer_state.stamp_s)
                links[pid].offer(peer_state.stamp_s, peer_state.stamp_s, peer_state)  # sim time
            else:
                links[pid].offer(peer_state.stamp_s, arrived, peer_state)  # wall time
                if last_odometry is not None and started:
                    now = last_odometry[0] + (arrived - last_odometry[1]) * clock.speed
                    latencies.append((now - peer_state.stamp_s) / clock.speed)

        def deliver(now_link: float, now_s: float | None) -> None:
            """What the links have delivered by ``now_link`` enters the peer table."""
            for link in links.values():
                for peer_state in link.due(now_link):
                    verdict = peers.add(peer_state, now_s)
                    tally(peer_state.id, f"delivered:{verdict}")
                    if verdict in ("future", "stale", "conflict", "older", "duplicate"):
                        stamp = peer_state.stamp_s
                        rate_limited(verdict, f"peer {peer_state.id}: {verdict} state stamped {stamp:.3f} s")

        # at most one line per kind of rejection every 10 s (whichever peer or frame caused it)
        rate_limited = RateLimitedLog(log, f"vehicle-agent {cfg.id}")
        mav_in = MavlinkInput(
            conn,
            {"ODOMETRY", "HEARTBEAT", "ACTUATOR_OUTPUT_STATUS"},
            RateLimitedLog(log, f"vehicle-agent {cfg.id} MAVLink"),
        )
        frames: deque = deque()

        def next_frame(timeout: float):
            """The next accepted frame from the hull link, waiting up to ``timeout`` s for one."""
            if not frames:
                frames.extend(mav_in.poll(timeout))
            return frames.popleft() if frames else None

        def own_state(msg) -> mp.HullState | None:
            """The hull's state from ODOMETRY, or None (refused, counted) if it is unusable or from the future."""
            try:
                hull_state = mp.decode_odometry(msg)
            except mp.WireError as exc:
                mav_in.refuse(exc.reason, str(exc))
                return None
            t_new = hull_state.sim_time_s
            if last_odometry is not None:
                if clock.lockstep:  # the hull is never more than the step we are about to command ahead
                    ahead = round(t_new / period) > counters.ticks + 1
                else:
                    ahead = t_new > now_sim() + 1.0
                if ahead:
                    mav_in.refuse("future", f"ODOMETRY stamped {t_new:.3f} s, ahead of the hull's clock")
                    return None
            return hull_state

        try:
            while not stop[0] and not orphaned():
                now = time.monotonic()
                if now >= next_beat:
                    mav.send(mp.heartbeat(mav, hull=False, armed=True))
                    next_beat = now + (1.0 if state is not None else 0.2)
                drain()
                if not clock.lockstep:
                    deliver(time.monotonic(), now_sim())
                if not started:
                    while (grant := start_sub.try_recv()) is not None:
                        start_at = _start_instant(grant.payload.to_bytes())
                        if start_at is None:
                            counters.bad_grants += 1
                            rate_limited("bad_grant", "a sample on the clock key that is not 'start [unix seconds]'")
                        else:
                            _sleep_until(start_at)  # the fleet starts together, not when each agent notices
                            started = True
                if started and held_start is not None:
                    # the fleet-wide start: act at once on the t_0 state already in hand, so every
                    # hull's clock starts within milliseconds of the others
                    msg, held_start = held_start, None
                else:
                    msg = next_frame(0.005)
                    if not clock.lockstep:
                        # realtime: every ODOMETRY goes through the hull link's impairment (wall
                        # time); act on the newest one delivered
                        while msg is not None:
                            if msg.get_type() == "ODOMETRY" and (checked := own_state(msg)) is not None:
                                own_link.offer(checked.sim_time_s, time.monotonic(), (msg, checked))
                            msg = next_frame(0.0)
                        due = own_link.due(time.monotonic())
                        if not due:
                            continue
                        counters.skipped_states += len(due) - 1
                        msg = max(due, key=lambda m: m[0].time_usec)
                if isinstance(msg, tuple):  # realtime: checked when it arrived
                    msg, hull_state = msg
                elif msg is None or msg.get_type() != "ODOMETRY":
                    continue
                elif (hull_state := own_state(msg)) is None:
                    continue
                received = time.monotonic()
                t = hull_state.sim_time_s
                last_odometry = (t, received)
                step = round(t / cfg.control_period_s)
                if state is not None and step < counters.ticks:
                    continue  # a repeat of a state we already acted on
                x = hull_state.as_array()
                if clock.lockstep:
                    # the frame is the fleet's clock and always counts; the link's impairment decides
                    # which own state the controller has (the newest delivered by t)
                    if (own_offered is None or step > own_offered) and (steps is None or step < steps):
                        own_link.offer(t, t, (t, x))
                        own_offered = step
                    for stamp, x_own in own_link.due(t):
                        if own_known is None or stamp > own_known[0]:
                            own_known = (stamp, x_own)
                else:
                    own_known = (t, x)
                if state is None and own_known is not None:
                    state = controller.initial_state(own_known[1])
                vel = ned_velocity(x)
                put_state(
                    encode_state(VesselState(cfg.id, seq, t, float(x[0]), float(x[1]), float(vel[0]), float(vel[1])))
                )
                seq += 1
                if steps is not None and step >= steps:
                    mav.send(
                        mp.encode_command(
                            mav, mp.ThrusterCommand(t, np.zeros(k), u_last[k:], False, clock.lockstep), limits
                        )
                    )
                    published["diag"] += 1  # this record counts itself
                    counters.mavlink_rejected = mav_in.rejected()
                    final = _diag(
                        t,
                        x,
                        u_last,
                        None,
                        done=True,
                        lockstep_timeouts=counters.lockstep_timeouts,
                        latencies=latencies,
                        published=published,
                        counters=counters,
                        links={ch.link: asdict(ch.counters) for ch in (*links.values(), own_link)},
                        peer_table=asdict(peers.counters),
                        signing=None if signing_key is None else signing.counts(conn),
                        inputs={"peers": {str(p): row for p, row in peer_inputs.items()}, "mavlink": mav_in.summary()},
                    )
                    published["diag"] -= 1
                    put_diag(final)
                    break
                if not started:
                    held_start = msg  # the hull holds t_0 until our first command
                    state = None  # initialise from the state held at the start
                    continue
                if clock.lockstep:
                    deadline = time.monotonic() + peer_wait_s
                    while arrivals.missing_at(t) and time.monotonic() < deadline and not stop[0] and not orphaned():
                        drain()
                        time.sleep(0.0005)
                    if stop[0] or orphaned():
                        break  # told to stop, or fleet up is gone: not a peer's fault
                    if missing := arrivals.missing_at(t):
                        counters.lockstep_timeouts += 1
                        arrivals.absent.update(missing)  # go on without them until they speak again
                        log(f"vehicle-agent {cfg.id}: no state from {missing} at t = {t:.1f} s; going on without")
                    deliver(t, t)
                if state is None:  # the hull link has delivered no own state yet: hold the last command
                    mav.send(
                        mp.encode_command(
                            mav, mp.ThrusterCommand(t, u_last[:k], u_last[k:], True, clock.lockstep), limits
                        )
                    )
                    put_diag(_diag(t, x, u_last, None, done=False, status="waiting"))
                    counters.ticks = step + 1
                    continue
                x_own = own_known[1]
                peer_ids, rows, ages = peers.snapshot(t)
                reference = state.reference.eta_d
                cooperative = np.array([pid in cooperative_ids for pid in peer_ids], dtype=bool)
                state, out = controller.step(state, x_own, rows, cooperative, ages)
                u_last = out.u
                mav.send(
                    mp.encode_command(mav, mp.ThrusterCommand(t, out.u[:k], out.u[k:], True, clock.lockstep), limits)
                )
                late = not clock.lockstep and time.monotonic() - received > clock.period_wall(cfg.control_period_s)
                counters.deadline_misses += late
                put_diag(_diag(t, x, out.u, out, done=False, late=late, peers=(peer_ids, ages), reference=reference))
                counters.ticks = step + 1
        finally:
            sub.undeclare()
            start_sub.undeclare()
            for put in (put_state, put_diag, *taps):
                put.undeclare()
            counters.mavlink_rejected = mav_in.rejected()
    conn.close()
    return counters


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


def _sleep_until(unix_time: float) -> None:
    """Sleep to within about a millisecond of ``unix_time`` (at most 10 s, whatever the grant says)."""
    deadline = time.monotonic() + min(10.0, max(0.0, unix_time - time.time()))
    while (left := deadline - time.monotonic()) > 0.002:
        time.sleep(left - 0.001)
    while time.monotonic() < deadline:
        pass


def _diag(
    t: float,
    x: np.ndarray,
    u: np.ndarray,
    out,
    done: bool,
    late: bool = False,
    lockstep_timeouts: int = 0,
    latencies: list[float] | None = None,
    peers: tuple[list[int], list[float]] | None = None,
    reference: np.ndarray | None = None,
    published: dict[str, int] | None = None,
    counters: AgentCounters | None = None,
    links: dict | None = None,
    peer_table: dict | None = None,
    status: str | None = None,
    signing: dict | None = None,
    inputs: dict | None = None,
) -> bytes:
    """Diagnostics for observers (JSON, schema in bridge.diagnostics): what the vessel saw, decided and why."""
    record = {"t": t, "x": [float(v) for v in x], "u": [float(v) for v in u], "done": done, "late": late}
    if status is not None:
        record["status"] = status
    if links is not None:
        record["links"] = links
    if peer_table is not None:
        record["peer_table"] = peer_table
    if done:
        record["signing"] = signing  # null: the hull link was not signed
    if inputs is not None:
        record["inputs"] = inputs
    if reference is not None:
        record["eta_ref"] = [float(v) for v in reference]
    if peers is not None:
        record["peers"] = list(peers[0])
        record["peer_age_s"] = [float(a) for a in peers[1]]
    if done:
        record["lockstep_timeouts"] = lockstep_timeouts
        if published is not None:
            record["published"] = dict(published)
        if counters is not None:
            record["counters"] = asdict(counters)
        if latencies:
            ms = np.asarray(latencies) * 1e3
            record["peer_latency_ms"] = {
                "p50": float(np.percentile(ms, 50)),
                "p99": float(np.percentile(ms, 99)),
                "n": len(ms),
            }
    if out is not None:
        a = out.allocation
        record.update(
            {
                "tau_d": [float(v) for v in out.tau_d],
                "status": a.status.value,
                "active": bool(a.any_active),
                "min_h": float(np.min(a.h)) if a.h.size else None,
                "max_slack": float(np.max(a.slack)) if a.slack.size else 0.0,
                "solver_time_us": a.solver_time_s * 1e6,
                "iterations": a.iterations,
                "h": [float(v) for v in a.h],
            }
        )
    return json.dumps(record).encode()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="vehicle-agent",
        description="One vessel's agent: PID + CBF allocation computed locally; own state and commands over "
        "MAVLink 2, peers' position and velocity over Zenoh.",
    )
    parser.add_argument("--config", required=True, help="agent TOML (fleet agent-config SCENARIO --id N writes one)")
    parser.add_argument(
        "--mavlink",
        required=True,
        help="the hull's MAVLink endpoint, any pymavlink string: udpout:127.0.0.1:14550, tcp:host:5760, "
        "/dev/ttyUSB0,57600",
    )
    parser.add_argument("--clock", default="lockstep", help="lockstep | realtime[:SPEED] (default lockstep)")
    parser.add_argument(
        "--zenoh-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to (router or peer), e.g. tcp/127.0.0.1:7447; repeatable",
    )
    parser.add_argument(
        "--zenoh-listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on (peer mode); repeatable",
    )
    parser.add_argument(
        "--zenoh-mode", choices=["client", "peer"], default="client", help="client (through a router, default) or peer"
    )
    parser.add_argument(
        "--peer-wait",
        type=arguments.positive_float,
        default=10.0,
        help="lockstep: wall seconds to wait for peers' states before going on without (default 10)",
    )
    parser.add_argument(
        "--exit-with-parent",
        action="store_true",
        help="stop when the process that started this one goes away (fleet up sets it)",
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
    parser.add_argument(
        "--zenoh-credentials-file",
        type=Path,
        metavar="PATH",
        help="user:password (mode 0600) for a router that authenticates; fleet up writes vessel-N.credentials",
    )
    parser.add_argument(
        "--signing-key-file",
        type=Path,
        metavar="PATH",
        help="MAVLink 2 signing key shared with the hull (64 hex digits, mode 0600; fleet up writes one per vessel); "
        "without it the link is unsigned, for endpoints that cannot sign, and the agent says so loudly",
    )
    impairment_cli.add_arguments(
        parser, "peer:delay_s=0.2,loss=0.2 | peer:3>*:jitter_s=0.05,jitter=normal | from_hull:burst=0.05/0.5"
    )
    parser.add_argument(
        "--no-mavlink-tap",
        action="store_true",
        help="do not republish the hull link's MAVLink frames on Zenoh (recorders then see no MAVLink)",
    )
    args = parser.parse_args(argv)
    try:
        cfg = load_agent_config(args.config)
        clock = parse_clock(args.clock)
        links = impairment_cli.from_arguments(args)
        key = None if args.signing_key_file is None else signing.read_key_file(args.signing_key_file)
        credentials = None if args.zenoh_credentials_file is None else read_credentials(args.zenoh_credentials_file)
        if args.zenoh_mode == "client":
            zconfig = client_config(args.zenoh_connect, credentials)
        else:
            zconfig = peer_config(listen=args.zenoh_listen, connect=args.zenoh_connect)
    except (ConfigError, impairment_cli.ImpairmentError, signing.SigningError, CredentialsError, ValueError) as exc:
        print(f"vehicle-agent: error: {exc}", file=sys.stderr)
        return 2
    stop = stop_flag()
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
        orphaned=orphan_check(args.exit_with_parent),
    )
    print(
        f"vehicle-agent {cfg.id}: {counters.ticks} ticks, peer messages {counters.peer_messages}, "
        f"rejected {counters.peer_rejected}, unknown ids {counters.peer_unknown_id}, "
        f"lockstep timeouts {counters.lockstep_timeouts}, MAVLink rejected {counters.mavlink_rejected}, "
        f"deadline misses {counters.deadline_misses}, skipped states {counters.skipped_states}",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
