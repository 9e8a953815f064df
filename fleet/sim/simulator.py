"""In-process fleet simulator: N vessels in lockstep, calling the same core as the agents.

    for every control period t_k:
        each vessel i sees its own full state and, of every other vessel, only
        position and velocity (NED) at t_k
        VesselController.step  ->  u_i(t_k)                  (reference, PID, allocation)
        each vessel's plant.hull.Hull (the hull-sitl's own plant step) integrates eq. (4)
        with tau = b(u_i) over [t_k, t_k+1)  (RK4, physics step; thrust clamped to its limits)

No processes, no transport: this is the fast path for batch runs, sweeps and tests, and
the reference that a lockstep run of the distributed fleet must reproduce.

With link impairment (bridge.impairment) every link gets the channel the processes use,
with the same seed, so a lockstep fleet run reproduces an impaired run too:

    from_hull:i   the own state agent i's controller uses is the newest one delivered (it
                  holds its last command until the first arrives); what it publishes to
                  peers is its fresh state, as a lockstep agent does
    peer:j>i      vessel i's PeerTable gets j's states when the channel delivers them
    to_hull:i     hull i applies the newest command delivered, zero thrust once that is
                  older than the hull's command timeout (bridge.mavlink_profile.COMMAND_TIMEOUT_S)

A scenario's ``[[faults]]`` (fleet.scenario.Fault) run on the same links: a silent vessel's
states reach nobody; ``brake`` also makes it deaf and stops it (VesselController.step's
``stop``); ``constant_velocity`` moves its hull at the velocity it had when the fault began,
with no control, until the fault ends.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields

import numpy as np

from bridge.impairment import ImpairedChannel, ImpairmentConfig, link_name
from bridge.mavlink_profile import (
    COMMAND_TIMEOUT_S,
    HullState,
    ThrustLimits,
    quantise_command,
    quantise_state,
    time_usec,
)
from bridge.vessel_state import VesselState
from fleet.options import RunOptions, resolve
from fleet.scenario import Scenario, goal_pose, start_state
from fleet.sim.pairs import pairwise_barrier, pairwise_distances
from plant import compiled as compiled_plant
from plant.hull import CommandHold, Hull
from vehicle_agent.core.allocation import Algorithm, AllocationStatus
from vehicle_agent.core.barrier import RowVariant
from vehicle_agent.core.controller import VesselController
from vehicle_agent.peers import PEER_TIMEOUT_S, PeerTable
from vehicle_agent.vessel_spec import VesselSpec
from vessel_models.model import ned_velocity

STATUS_BY_CODE = tuple(AllocationStatus)  # SimResult.status holds indices into this
STATUS_CODES = {status: i for i, status in enumerate(STATUS_BY_CODE)}


@dataclass(frozen=True, eq=False)
class SimResult:
    """Time series at the control instants t_k (T = steps + 1 samples, the last has no new command)."""

    scenario: Scenario
    spec: VesselSpec
    algorithm: Algorithm
    cbf: bool
    deadlock_resolution: bool
    ids: tuple[int, ...]
    controlled: np.ndarray  # (N,) bool
    goals: np.ndarray  # (N, 3)
    t: np.ndarray  # (T,)
    x: np.ndarray  # (T, N, 6) north, east, yaw, u, v, r
    u: np.ndarray  # (T, N, 2k) command applied from t_k
    tau_d: np.ndarray  # (T, N, 3)
    status: np.ndarray  # (T, N) index into AllocationStatus
    barrier_active: np.ndarray  # (T, N) bool: some row of vessel i held with equality
    min_row_h: np.ndarray  # (T, N) smallest h over vessel i's rows (inf without rows)
    max_slack: np.ndarray  # (T, N) largest barrier shortfall, m/s
    solver_time_s: np.ndarray  # (T, N)
    iterations: np.ndarray  # (T, N)
    barrier_rows: RowVariant = RowVariant.PAPER
    delay_aware: bool = False
    # (T, N, N): vessel i's row for vessel j at t_k: its shortfall (NaN: no row) and whether it held
    # with equality (fleet.results.metrics.relaxed_ticks reads which rows conflicted)
    row_slack: np.ndarray | None = None
    row_active: np.ndarray | None = None
    holding: np.ndarray | None = None  # (T, N) bool: holding for a lost peer (vehicle_agent/core/silence.py)
    impairment: ImpairmentConfig = field(default_factory=ImpairmentConfig)
    link_counters: dict | None = None  # impaired runs: each link's ChannelCounters, by link name
    settled_at_s: float | None = None  # the run ended here, before its duration (RunOptions.until_settled)

    @property
    def d_min_m(self) -> float:
        return self.scenario.barrier_params(self.spec).d_min_m


@dataclass(eq=False)
class Series:
    """The per-instant arrays of a :class:`SimResult` (same names, same shapes), allocated once:
    the simulator fills them as it runs, ``fleet up`` from the agents' diagnostics."""

    x: np.ndarray
    u: np.ndarray
    tau_d: np.ndarray
    status: np.ndarray
    barrier_active: np.ndarray
    min_row_h: np.ndarray
    max_slack: np.ndarray
    solver_time_s: np.ndarray
    iterations: np.ndarray
    row_slack: np.ndarray
    row_active: np.ndarray
    holding: np.ndarray

    @classmethod
    def empty(cls, T: int, N: int, K: int) -> Series:
        """T instants, N vessels, K inputs: states unknown (NaN), every tick solved, no rows."""
        return cls(
            x=np.full((T, N, 6), np.nan),
            u=np.zeros((T, N, K)),
            tau_d=np.zeros((T, N, 3)),
            status=np.full((T, N), STATUS_CODES[AllocationStatus.SOLVED], dtype=np.int8),
            barrier_active=np.zeros((T, N), dtype=bool),
            min_row_h=np.full((T, N), np.inf),
            max_slack=np.zeros((T, N)),
            solver_time_s=np.zeros((T, N)),
            iterations=np.zeros((T, N), dtype=np.int32),
            row_slack=np.full((T, N, N), np.nan),
            row_active=np.zeros((T, N, N), dtype=bool),
            holding=np.zeros((T, N), dtype=bool),
        )

    def arrays(self, T: int | None = None) -> dict[str, np.ndarray]:
        """The arrays by name, as SimResult takes them (the first ``T`` instants of each)."""
        return {f.name: getattr(self, f.name)[:T] for f in fields(self)}


class Settling:
    """Whether a run can end at t_k, before its duration, without changing how it is judged
    (``RunOptions.until_settled``; ``fleet evaluate`` asks for it).

    A run has settled when
      * every vessel, controlled or not, has been within the arrival tolerance of its goal and
        below the rest speed for the whole of the last ``steady_state_window_s`` (so the
        thruster utilisation, measured over that window, is taken on settled samples, as at
        the end of a full run);
      * no fault is active or still to come;
      * the goals are far enough apart that nothing the run is judged by can change while every
        vessel keeps inside its tolerance circle below the rest speed: with g the smallest
        distance between two goals less two tolerances, g >= d_min (no new time below d_min),
        g >= the smallest distance so far, and g - d_min - 2 k_v v_rest >= the smallest h of
        eq. (14) so far.
    What the rest of the run would have held is station keeping: its QP ticks, solver times and
    link counters are left out, and a pair whose closest approach is at its goals may end a few
    millimetres apart from where a full run would put it. ``summarize`` says when a run settled
    (``settled_at_s``).
    """

    def __init__(self, scenario: Scenario, goals: np.ndarray, d_min_m: float, k_v_s: float) -> None:
        ev = scenario.evaluation
        self.tol, self.rest = ev.arrival_tolerance_m, ev.rest_speed_m_s
        self.need = max(1, round(ev.steady_state_window_s / scenario.control_period_s))
        ends = [scenario.duration_s if f.to_s is None else f.to_s for f in scenario.faults]
        self.not_before = max(ends, default=0.0)
        self.goals = goals[:, :2]
        self.d_min, self.k_v = d_min_m, k_v_s
        i, j = np.triu_indices(len(goals), 1)
        gap = np.hypot(*(self.goals[i] - self.goals[j]).T) - 2.0 * self.tol
        self.goal_gap = float(gap.min()) if gap.size else math.inf
        self.count = 0
        self.possible = self.goal_gap >= d_min_m

    def settled(self, t: float, X: np.ndarray, history: np.ndarray) -> bool:
        """``X`` (N, 6) the states at t; ``history`` (k + 1, N, 6) every state up to and with t."""
        if not self.possible:
            return False
        home = np.hypot(*(X[:, :2] - self.goals).T) <= self.tol
        still = np.hypot(X[:, 3], X[:, 4]) < self.rest
        self.count = self.count + 1 if bool(np.all(home & still)) else 0
        if self.count < self.need or t < self.not_before:
            return False
        h = pairwise_barrier(history, self.d_min, self.k_v)
        closest = float(pairwise_distances(history)[0].min()) if h.size else math.inf
        # the smallest values so far only fall and the goals stay put: once short, never settled
        self.possible = self.goal_gap >= closest and (
            self.goal_gap - self.d_min - 2.0 * self.k_v * self.rest >= float(h.min(initial=math.inf))
        )
        return self.possible


def simulate(
    scenario: Scenario,
    options: RunOptions | None = None,
    progress: Callable[[float], None] | None = None,
) -> SimResult:
    """Run ``scenario`` to its end. ``progress`` is called with the completed fraction."""
    run = resolve(scenario, options)
    scenario, spec, wire = run.scenario, run.spec, run.wire
    model = spec.model
    period = scenario.control_period_s
    N = len(scenario.vessels)
    controllers = [
        VesselController(run.controller_config(e.id), goal_pose(e), max_neighbours=N - 1) for e in scenario.vessels
    ]
    external = (scenario.environment.force_north_n, scenario.environment.force_east_n)
    plant_model = scenario.plant_model()
    # the SITL's plant step and thrust map, compiled: the same bits (plant/compiled.py)
    rk4, b_of_u = compiled_plant.integrate, compiled_plant.thrust_map
    whole = compiled_plant.period_step if compiled_plant.AVAILABLE else None  # both in one call
    hulls = [
        Hull(
            plant_model,
            start_state(e),
            period,
            scenario.physics_step_s,
            external,
            integrator=rk4,
            thrust=b_of_u,
            period_step=whole,
        )
        for e in scenario.vessels
    ]
    # an agent starts its controller from the first state it receives; with the wire, quantised
    first_seen = [quantise_state(HullState(0.0, *h.x)).as_array() if wire else np.array(h.x) for h in hulls]
    states = [c.initial_state(x0) for c, x0 in zip(controllers, first_seen, strict=True)]

    steps = round(scenario.duration_s / period)
    T, K = steps + 1, model.n_inputs
    out = Series.empty(T, N, K)
    others = [np.array([j for j in range(N) if j != i], dtype=int) for i in range(N)]
    # which of each vessel's peers run the same avoidance (the shared rows split only with those)
    avoiding = np.array([run.avoiding[v] for v in scenario.ids])
    cooperative = [avoiding[o] for o in others]
    report_every = max(1, steps // 100)

    limits = ThrustLimits(model.limits.f_min_n, model.limits.f_max_n)
    k_thr = model.n_thrusters
    faults = tuple(f for f in scenario.faults if f.kind == "silence")  # kill faults are fleet up's (processes)
    links = None
    if not run.impairment.is_null or faults:
        carry = [c.config.silence.after_s if c.config.silence_active else None for c in controllers]
        links = _Links(scenario, run.impairment, run.delay_aware, carry)
    coasting: dict[int, np.ndarray] = {}  # vessel index: the NED velocity a constant_velocity fault holds
    settling = Settling(scenario, run.goals(), run.barrier.d_min_m, run.barrier.k_v_s) if run.until_settled else None
    settled_at = None
    for k in range(steps + 1):
        X = np.array([h.x for h in hulls])
        out.x[k] = X
        if settling is not None and k < steps and settling.settled(k * period, X, out.x[: k + 1]):
            settled_at, T = k * period, k + 1
        if k == steps or settled_at is not None:
            out.u[k] = out.u[k - 1] if k else 0.0
            break
        # what each agent sees of its own hull (ODOMETRY) and publishes (position, NED velocity)
        seen = np.array([quantise_state(HullState(k * period, *row)).as_array() for row in X]) if wire else X
        published = np.column_stack([seen[:, :2], ned_velocity(seen)])
        t = time_usec(k * period) / 1e6  # the instant as the wire carries it, bit for bit (stamps, ages)
        if links is not None:
            active = [f for f in faults if f.covers(t)]
            mute = {scenario.ids.index(f.vessel) for f in active}
            deaf = {scenario.ids.index(f.vessel) for f in active if f.behaviour == "brake"}
            links.publish(t, published, mute, deaf)
            coast = {scenario.ids.index(f.vessel) for f in active if f.behaviour == "constant_velocity"}
        for i in range(N):
            if links is not None and i in coast:
                # the fault's vessel drifts at the velocity it had when the fault began, no control
                velocity = coasting.setdefault(i, published[i, 2:4].copy())
                hulls[i].coast(velocity)
                out.u[k, i] = out.u[k - 1, i] if k else 0.0
                out.status[k, i] = STATUS_CODES[AllocationStatus.WAITING]
                continue
            if coasting.pop(i, None) is not None:  # the fault is over: the controller starts afresh from here
                states[i] = controllers[i].initial_state(seen[i], out.u[k - 1, i])
            if links is None:
                states[i], decided = controllers[i].step(states[i], seen[i], published[others[i]], cooperative[i])
                rows_of = others[i]
            else:
                own = links.own_state(i, t, seen[i])
                if own is None:  # nothing delivered from the hull yet: hold the last command
                    held = out.u[k - 1, i] if k else np.zeros(K)
                    sent = quantise_command(held[:k_thr], held[k_thr:], limits) if wire else held
                    hulls[i].apply(links.command(i, t, sent))
                    hulls[i].advance()
                    out.u[k, i] = held
                    out.status[k, i] = STATUS_CODES[AllocationStatus.WAITING]
                    continue
                if links.fresh_start[i]:
                    states[i] = controllers[i].initial_state(own)
                    links.fresh_start[i] = False
                ids, peer_rows, ages = links.tables[i].snapshot(t)
                mask = np.array([avoiding[scenario.ids.index(pid)] for pid in ids], dtype=bool)
                stop = i in deaf
                states[i], decided = controllers[i].step(states[i], own, peer_rows, mask, ages, stop=stop)
                rows_of = [scenario.ids.index(pid) for pid in ids]
            a = decided.allocation
            out.u[k, i] = decided.u
            out.tau_d[k, i] = decided.tau_d
            out.status[k, i] = STATUS_CODES[a.status]
            if a.h.size:
                out.min_row_h[k, i] = min(a.h.tolist())
                out.barrier_active[k, i] = a.any_active
                out.max_slack[k, i] = max(a.slack.tolist())
                out.row_slack[k, i, rows_of] = a.slack
                out.row_active[k, i, rows_of] = a.active
            out.holding[k, i] = decided.holding
            out.solver_time_s[k, i] = a.solver_time_s
            out.iterations[k, i] = a.iterations
            sent = quantise_command(decided.u[:k_thr], decided.u[k_thr:], limits) if wire else decided.u
            hulls[i].apply(sent if links is None else links.command(i, t, sent))
            hulls[i].advance()
        if progress is not None and (k % report_every == 0):
            progress(k / steps)
    if progress is not None:
        progress(1.0)
    return SimResult(
        scenario=scenario,
        spec=spec,
        algorithm=run.algorithm,
        cbf=run.cbf,
        deadlock_resolution=run.deadlock.enabled,
        ids=scenario.ids,
        controlled=np.array([e.controlled for e in scenario.vessels]),
        goals=np.array([goal_pose(e) for e in scenario.vessels]),
        t=np.arange(T) * period,
        **out.arrays(T),
        barrier_rows=run.barrier_rows,
        delay_aware=run.delay_aware,
        impairment=run.impairment,
        link_counters=None if links is None else links.counters(),
        settled_at_s=settled_at,
    )


class _Links:
    """Every impaired link of a run, as the processes have them (see the module docstring)."""

    def __init__(
        self,
        scenario: Scenario,
        impairment: ImpairmentConfig,
        delay_aware: bool,
        carry_after_s: list[float | None] | None = None,
    ) -> None:
        ids = scenario.ids
        period = scenario.control_period_s
        self.ids = ids

        def channel(kind: str, sender: int | None, receiver: int) -> ImpairedChannel:
            spec = impairment.link(kind, sender, receiver)
            return ImpairedChannel(spec, impairment.seed, link_name(kind, sender, receiver), period)

        self.peer = {(j, i): channel("peer", j, i) for i in ids for j in ids if j != i}
        self.from_hull = [channel("from_hull", None, i) for i in ids]
        self.to_hull = [channel("to_hull", None, i) for i in ids]
        model = "extrapolate" if delay_aware else "plain"
        carry = carry_after_s or [None] * len(ids)
        self.tables = [
            PeerTable(ids=tuple(j for j in ids if j != i), timeout_s=PEER_TIMEOUT_S, model=model, carry_after_s=c)
            for i, c in zip(ids, carry, strict=True)
        ]
        self.own: list[tuple[float, np.ndarray] | None] = [None] * len(ids)
        self.fresh_start = [True] * len(ids)
        self.holds = [CommandHold(COMMAND_TIMEOUT_S) for _ in ids]  # each hull's newest command (plant.hull)
        self.seq = 0

    def publish(self, t: float, published: np.ndarray, mute=frozenset(), deaf=frozenset()) -> None:
        """Every vessel's state stamped t enters every peer link, and what is due is delivered;
        the states of vessels (indices) in ``mute`` reach nobody, and those in ``deaf`` hear nobody."""
        states = [VesselState(vid, self.seq, t, *map(float, row)) for vid, row in zip(self.ids, published, strict=True)]
        self.seq += 1
        for i, receiver in enumerate(self.ids):
            for j, sender in enumerate(self.ids):
                if j != i:
                    ch = self.peer[(sender, receiver)]
                    if j not in mute:
                        ch.offer(t, t, states[j])
                    for state in ch.due(t):
                        if i not in deaf:
                            self.tables[i].add(state, t)

    def own_state(self, i: int, t: float, x: np.ndarray) -> np.ndarray | None:
        ch = self.from_hull[i]
        ch.offer(t, t, (t, x))
        for stamp, state in ch.due(t):
            if self.own[i] is None or stamp > self.own[i][0]:
                self.own[i] = (stamp, state)
        return None if self.own[i] is None else self.own[i][1]

    def command(self, i: int, t: float, u: np.ndarray) -> np.ndarray | None:
        """What hull i applies over [t, t + period) after agent i sent ``u`` stamped t (None: fail-safe)."""
        ch = self.to_hull[i]
        ch.offer(t, t, (t, np.array(u, dtype=float)))
        for stamp, cmd in ch.due(t):
            self.holds[i].offer(cmd, stamp, stamp)
        return self.holds[i].decide(t).command

    def counters(self) -> dict:
        from dataclasses import asdict

        out = {ch.link: asdict(ch.counters) for ch in self.peer.values()}
        out.update({ch.link: asdict(ch.counters) for ch in self.from_hull})
        for ch, hold in zip(self.to_hull, self.holds, strict=True):
            out[ch.link] = {**asdict(ch.counters), "failsafe_ticks": hold.failsafe_ticks}
        return out
