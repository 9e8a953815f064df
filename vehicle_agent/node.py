"""One vessel's agent as an object with explicit inputs and outputs, and no transport of its own.

    inputs                                   outputs
    on_peer_sample(key, payload, arrived)    publish("state", VesselState bytes)   (to peers)
    on_own_state(HullState, received)  --->  publish("diag", diagnostics record)   (to observers)
    act(tick) / final_command(tick)          ThrusterCommand                        (to the hull)

The process (``vehicle_agent.agent``) wires a Zenoh session and a MAVLink connection to it; a
test wires an in-memory bus and a ``plant.hull.Hull`` (``tests/test_agent_node.py``) and gets
the same numbers. Times: ``arrived``/``received`` are wall-clock seconds (monotonic) when a
message reached the process; every stamp inside a message is simulation time.

Peers go through ``vehicle_agent.peers.PeerTable``: the newest delivered state of each, as it
is (the paper) or, with the delay-aware barrier, extrapolated to now; a peer that goes quiet
is held still where last believed to be after ``peer_timeout_s`` of simulation time.
Malformed peer payloads, unknown ids, non-finite values, stamps from the future or the far
past, repeats and a second sender for one id are counted and dropped. Link impairment
(bridge.impairment) is applied here, at the receiver: on every peer link into this agent and
on the hull link's own states.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import numpy as np

from bridge import diagnostics
from bridge import mavlink_profile as mp
from bridge.clock import Clock, step_of
from bridge.impairment import ImpairedChannel, ImpairmentConfig, link_name
from bridge.process import RateLimitedLog
from bridge.tick_profile import TickProfile
from bridge.vessel_state import StateDecodeError, VesselState, decode_state, encode_state
from bridge.zenoh_bus import vessel_id_from_key
from vessel_models.model import ned_velocity

from .agent_config import AgentConfig
from .core.controller import VesselController
from .peers import PEER_TIMEOUT_S, PeerTable, Verdict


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
    muted_states: int = 0  # own states not published: a silence fault (AgentConfig.silent)
    deaf_dropped: int = 0  # peer samples not listened to: a silence fault with behaviour brake
    start_late_us: int = 0  # realtime: how long after its instant the fleet-wide start's first command went out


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
        steps.add(step_of(stamp_s, self.period_s))
        if len(steps) > 16:
            steps.discard(min(steps))

    def missing_at(self, t_s: float) -> list[int]:
        step = step_of(t_s, self.period_s)
        return [pid for pid in self.ids if pid not in self.absent and step not in self.steps[pid]]


@dataclass(frozen=True)
class Tick:
    """An own state the agent has taken: the instant it is for, and what it arrived as."""

    t: float
    step: int
    x: np.ndarray  # the state as ODOMETRY said it (published to peers)
    received: float  # wall time of its arrival
    final: bool  # the run's last instant: no command follows but the final one


LOGGER = "vehicle_agent"  # the logger of every agent line (bridge.process.setup_logging routes it)

# verdicts of the peer table that are worth a (rate-limited) line when a delivered state gets them
_LOUD_ON_DELIVERY = {Verdict.FUTURE, Verdict.STALE, Verdict.CONFLICT, Verdict.OLDER, Verdict.DUPLICATE}
_DELIVERED = {v: f"delivered:{v.value}" for v in Verdict}  # each delivered state's tally, made once
_KEY_CACHE = 1024  # peer keys whose vessel id an agent remembers (the agent queues at most as many keys)


class AgentNode:
    """The agent's state and decisions; see the module docstring for its inputs and outputs."""

    def __init__(
        self,
        cfg: AgentConfig,
        clock: Clock,
        publish: Callable[[str, bytes], None],
        *,
        peer_timeout_s: float = PEER_TIMEOUT_S,
        impairment: ImpairmentConfig | None = None,
        wall: Callable[[], float] = time.monotonic,
        profile: TickProfile | None = None,
    ) -> None:
        self.cfg = cfg
        self.profile = profile or TickProfile("agent", directory=None)
        self.clock = clock
        self.wall = wall
        self.published: dict[str, int] = {}
        self._publish = publish
        controller_cfg = replace(cfg.controller_config(), age_cap_s=peer_timeout_s)
        self.model = controller_cfg.model
        self.controller = VesselController(controller_cfg, cfg.goal_eta(), max_neighbours=len(cfg.peers))
        self.controller.warm_up()  # before the fleet starts, not in its first tick
        self.period = cfg.control_period_s
        self.steps = round(cfg.duration_s / self.period) if cfg.duration_s > 0 else None
        self.peers = PeerTable(
            ids=cfg.peers,
            timeout_s=peer_timeout_s,
            model="extrapolate" if cfg.delay_aware else "plain",
            carry_after_s=controller_cfg.silence.after_s if controller_cfg.silence_active else None,
        )
        self.arrivals = ArrivalLog(cfg.peers, self.period)
        impairment = impairment or ImpairmentConfig()

        def channel(kind: str, sender: int | None) -> ImpairedChannel:
            spec = impairment.link(kind, sender, cfg.id)
            return ImpairedChannel(spec, impairment.seed, link_name(kind, sender, cfg.id), self.period)

        self.links = {pid: channel("peer", pid) for pid in cfg.peers}
        self.own_link = channel("from_hull", None)
        self.own_known: tuple[float, np.ndarray] | None = None  # the newest own state delivered
        self.own_offered: int | None = None  # the last step offered to the hull link (the t_0 state repeats)
        self.cooperative_ids = set(cfg.cooperative_peers)
        self.counters = AgentCounters()
        # what became of every sample under each peer's key (docs/entry-points.md): "received",
        # then one verdict each: why it was refused, "after_end", or "offered" to the peer's link
        # (whose counters tell lost and delivered) and, once delivered, the peer table's verdict
        # as "delivered:<verdict>"
        self.peer_inputs: dict[int, dict[str, int]] = {pid: {"received": 0} for pid in cfg.peers}
        self._key_ids: dict[str, int | None] = {}  # a sample's key and the vessel id in it
        # at most one line per kind of rejection every 10 s (whichever peer or frame caused it)
        self.rate_limited = RateLimitedLog(LOGGER, f"vehicle-agent {cfg.id}")
        self.latencies: list[float] = []  # realtime: wall seconds from a peer state's stamp to its arrival
        self.last_odometry: tuple[float, float] | None = None  # (sim time, wall time) of the newest own state
        self.started = True  # the process holds this False until the fleet-wide start
        self.state = None  # the controller's state, from the first own state delivered
        self.seq = 0
        self.u_last = np.zeros(self.model.n_inputs)

    # --- outputs ---------------------------------------------------------------------------

    def publish(self, topic: str, payload: bytes) -> None:
        self._publish(topic, payload)
        self.published[topic] = self.published.get(topic, 0) + 1

    def _command(self, t: float, u: np.ndarray, armed: bool) -> mp.ThrusterCommand:
        k = self.model.n_thrusters
        return mp.ThrusterCommand(t, u[:k], u[k:], armed, self.clock.lockstep)

    # --- time ------------------------------------------------------------------------------

    def now_sim(self, wall: float | None = None) -> float | None:
        """Our best idea of the present simulation time (realtime: from the newest own state)."""
        if self.last_odometry is None:
            return None
        if self.clock.lockstep:
            return self.last_odometry[0]
        wall = self.wall() if wall is None else wall
        return self.last_odometry[0] + (wall - self.last_odometry[1]) * self.clock.speed

    def _silent(self, t_s: float | None, behaviours=("follow", "brake")) -> bool:
        return t_s is not None and any(w.behaviour in behaviours and w.covers(t_s) for w in self.cfg.silent)

    # --- peers -----------------------------------------------------------------------------

    def _tally(self, pid: int, verdict: str) -> None:
        row = self.peer_inputs[pid]
        row[verdict] = row.get(verdict, 0) + 1

    def on_peer_sample(self, key: str, payload: bytes, arrived: float) -> None:
        """One sample under a state key: into the peer's link, or refused and counted."""
        cfg = self.cfg
        pid = self._key_ids.get(key, -1)
        if pid == -1:
            pid = vessel_id_from_key(key)
            if len(self._key_ids) < _KEY_CACHE:
                self._key_ids[key] = pid
        if pid == cfg.id:
            self.counters.own_key += 1  # our own states (and whatever else a holder of our credentials says)
            return
        row = self.peer_inputs.get(pid)  # the expected peers' rows (a dict: no scan of cfg.peers)
        if row is None:
            self.counters.peer_unknown_id += 1
            self.rate_limited("unknown_id", f"a sample under {key}, not a peer of this vessel")
            return
        row["received"] += 1
        try:
            peer_state = decode_state(payload)
        except StateDecodeError as exc:
            self.counters.peer_rejected += 1
            self._tally(pid, exc.reason)
            self.rate_limited(exc.reason, f"peer {pid}: {exc}")
            return
        if peer_state.id != pid:
            self.counters.peer_rejected += 1
            self._tally(pid, "id_mismatch")
            self.rate_limited("id_mismatch", f"a state claiming id {peer_state.id} under peer {pid}'s key")
            return
        if cfg.silent and self._silent(peer_state.stamp_s, ("brake",)):
            self.counters.deaf_dropped += 1  # deaf by a silence fault: it hears no state of that time
            self._tally(pid, "deaf")
            return
        self.counters.peer_messages += 1
        verdict = self.peers.check(peer_state, self.now_sim(arrived))
        if verdict is not Verdict.ACCEPTED:
            self._tally(pid, verdict.value)
            if verdict is not Verdict.REPEAT:  # said again: harmless, not worth a line
                self.rate_limited(
                    verdict.value, f"peer {pid}: {verdict.value} state stamped {peer_state.stamp_s:.3f} s"
                )
            return
        if self.steps is not None and step_of(peer_state.stamp_s, self.period) >= self.steps:
            self._tally(pid, "after_end")  # the run's last instant: no command follows it (its arrival is a race)
            return
        row["offered"] = row.get("offered", 0) + 1
        if self.clock.lockstep:
            self.arrivals.add(pid, peer_state.stamp_s)
            self.links[pid].offer(peer_state.stamp_s, peer_state.stamp_s, peer_state)  # sim time
        else:
            self.links[pid].offer(peer_state.stamp_s, arrived, peer_state)  # wall time
            if self.last_odometry is not None and self.started:
                now = self.last_odometry[0] + (arrived - self.last_odometry[1]) * self.clock.speed
                self.latencies.append((now - peer_state.stamp_s) / self.clock.speed)

    def deliver(self, now_link: float, now_s: float | None) -> None:
        """What the links have delivered by ``now_link`` (sim time in lockstep, wall time in realtime)
        enters the peer table."""
        for link in self.links.values():
            for peer_state in link.due(now_link):
                verdict = self.peers.add(peer_state, now_s)
                self._tally(peer_state.id, _DELIVERED[verdict])
                if verdict in _LOUD_ON_DELIVERY:
                    stamp = peer_state.stamp_s
                    self.rate_limited(
                        verdict.value, f"peer {peer_state.id}: {verdict.value} state stamped {stamp:.3f} s"
                    )

    def missing_peers(self, t: float) -> list[int]:
        """Lockstep: peers whose state of instant t has not arrived (and that we still wait for)."""
        return self.arrivals.missing_at(t)

    def go_on_without(self, missing: list[int], t: float) -> None:
        """Lockstep: stop waiting for ``missing`` until they speak again."""
        self.counters.lockstep_timeouts += 1
        self.arrivals.absent.update(missing)
        logging.getLogger(LOGGER).warning(
            "vehicle-agent %d: no state from %s at t = %.1f s; going on without", self.cfg.id, missing, t
        )

    # --- own state -------------------------------------------------------------------------

    def refuse_own_state(self, hull_state: mp.HullState) -> str | None:
        """Why an own state cannot be used (it is ahead of the hull's clock), or None."""
        if self.last_odometry is None:
            return None
        t_new = hull_state.sim_time_s
        if self.clock.lockstep:  # the hull is never more than the step we are about to command ahead
            ahead = step_of(t_new, self.period) > self.counters.ticks + 1
        else:
            ahead = t_new > self.now_sim() + 1.0
        return f"ODOMETRY stamped {t_new:.3f} s, ahead of the hull's clock" if ahead else None

    def on_own_state(self, hull_state: mp.HullState, received: float) -> Tick | None:
        """Take the hull's state of instant t: publish it to the peers; None if it repeats one acted on.

        In lockstep the state is the fleet's clock and always counts; the hull link's impairment
        decides which own state the controller has (the newest delivered by t). In realtime the
        process has put every state through that link already (in wall time).
        """
        t = hull_state.sim_time_s
        self.last_odometry = (t, received)
        step = step_of(t, self.period)
        if self.state is not None and step < self.counters.ticks:
            return None  # a repeat of a state we already acted on
        x = hull_state.as_array()
        if self.clock.lockstep:
            if (self.own_offered is None or step > self.own_offered) and (self.steps is None or step < self.steps):
                self.own_link.offer(t, t, (t, x))
                self.own_offered = step
            for stamp, x_own in self.own_link.due(t):
                if self.own_known is None or stamp > self.own_known[0]:
                    self.own_known = (stamp, x_own)
        else:
            self.own_known = (t, x)
        if self.state is None and self.own_known is not None:
            self.state = self.controller.initial_state(self.own_known[1])
        vel = ned_velocity(x)
        state = VesselState(self.cfg.id, self.seq, t, float(x[0]), float(x[1]), float(vel[0]), float(vel[1]))
        if self.cfg.silent and self._silent(t):
            self.counters.muted_states += 1  # a silence fault: nobody hears this vessel now
        else:
            self.publish("state", encode_state(state))
        self.seq += 1
        return Tick(t, step, x, received, final=self.steps is not None and step >= self.steps)

    def restart_controller(self) -> None:
        """Before the fleet-wide start: the controller starts afresh from the state held then."""
        self.state = None

    # --- decisions -------------------------------------------------------------------------

    def act(self, tick: Tick, sent: Callable[[], float] | None = None) -> mp.ThrusterCommand:
        """The command for ``tick`` (peers delivered up to now already), with its diagnostics published.

        ``sent`` gives the wall time the command leaves (realtime deadline check); default: now.
        """
        t = tick.t
        if self.state is None:  # the hull link has delivered no own state yet: hold the last command
            self.publish("diag", diagnostics.encode_tick(t, tick.x, self.u_last, None, status="waiting"))
            self.counters.ticks = tick.step + 1
            return self._command(t, self.u_last, True)
        peer_ids, rows, ages = self.peers.snapshot(t)
        reference = self.state.reference.eta_d
        cooperative = np.array([pid in self.cooperative_ids for pid in peer_ids], dtype=bool)
        stop = bool(self.cfg.silent) and self._silent(t, ("brake",))  # stopped outright, as fleet sim's brake fault
        with self.profile.part("controller"):
            self.state, out = self.controller.step(self.state, self.own_known[1], rows, cooperative, ages, stop=stop)
        self.u_last = out.u
        command = self._command(t, out.u, True)
        wall = (sent or self.wall)()
        late = not self.clock.lockstep and wall - tick.received > self.clock.period_wall(self.period)
        self.counters.deadline_misses += late
        with self.profile.part("encode diagnostics"):
            record = diagnostics.encode_tick(
                t, tick.x, out.u, out, late=late, peers=(peer_ids, ages), reference=reference
            )
        self.publish("diag", record)
        self.counters.ticks = tick.step + 1
        return command

    def final_command(self, tick: Tick) -> mp.ThrusterCommand:
        """The run's end: a disarmed command (zero thrust, the azimuths where they are). Send it
        before :meth:`finish`, whose record counts what was sent."""
        k = self.model.n_thrusters
        return self._command(tick.t, np.concatenate([np.zeros(k), self.u_last[k:]]), False)

    def finish(self, tick: Tick, *, signing: dict | None, mavlink: dict) -> None:
        """Publish the final diagnostics record: the counters, what was published, every input's verdict."""
        self.published["diag"] = self.published.get("diag", 0) + 1  # this record counts itself
        record = diagnostics.encode_final(
            tick.t,
            tick.x,
            self.u_last,
            latencies=self.latencies,
            published=self.published,
            counters=asdict(self.counters),
            links={ch.link: asdict(ch.counters) for ch in (*self.links.values(), self.own_link)},
            peer_table=asdict(self.peers.counters),
            signing=signing,
            inputs={"peers": {str(p): row for p, row in self.peer_inputs.items()}, "mavlink": mavlink},
        )
        self.published["diag"] -= 1
        self.publish("diag", record)
