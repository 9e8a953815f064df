"""One vessel's control stack as named blocks, the function every agent calls each tick.

    goal --> reference filter --> eta_d ----+
                                            v
    own state x ------------------------> nonlinear PID --> tau_d --> allocation QP --> u
    peers (position, velocity) --> starboard bias --^            peers --^  (barrier rows)

The controller's memory (filtered reference, PID integral, previous input u0) lives in an
explicit :class:`ControllerState` that :meth:`VesselController.step` takes and returns, so
the in-process simulator and the agent process run exactly the same computation. The only
hidden state is the OSQP workspace inside the allocator (a warm start; it changes the
iteration count, not the problem).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace

import numpy as np

from vessel_models.model import VesselModel, ned_velocity

from . import kernels
from .allocation import Algorithm, AllocationResult, AllocationWeights, Allocator, SolverSettings
from .barrier import BarrierParams, RowVariant
from .braking import backup_force, braking_envelope, envelopes, evading_peers
from .control import PidParams, ReferenceState, make_reference_filter, pid_gains, reference_start
from .deadlock import BiasFrame, DeadlockResolution, deadlock_terms
from .silence import NOT_HOLDING, HoldState, SilencePolicy, last_heard, lost_peers, near_lost, next_hold

_NO_DIRECTIONS = np.zeros((0, 2))


@dataclass(frozen=True)
class ControllerConfig:
    model: VesselModel
    pid: PidParams
    weights: AllocationWeights
    barrier: BarrierParams
    algorithm: Algorithm
    control_period_s: float
    use_barrier: bool = True  # False: an uncontrolled vessel (Fig. 4) or the --no-cbf baseline
    deadlock: DeadlockResolution = field(default_factory=lambda: DeadlockResolution(enabled=False))
    solver: SolverSettings = field(default_factory=SolverSettings)
    # "paper": row (22b) as printed; "shared": half of each pair's constraint when the peer is
    # controlled too (barrier.py has the derivation and its condition)
    barrier_rows: RowVariant = RowVariant.PAPER
    # delay-aware barrier (barrier.py "Staleness"): peers' ages widen d_min by a margin for a
    # neighbour accelerating at most staleness_accel_m_s2 (None: this hull's thrust-limited
    # maximum); ages beyond age_cap_s (a peer gone quiet, held still) count as age_cap_s
    delay_aware: bool = False
    staleness_accel_m_s2: float | None = None
    age_cap_s: float = 5.0
    # "braking" rows: the steady external load they must tolerate, as a fraction of one
    # thruster's f_max (braking.py; it lowers the deceleration the backup plans with)
    load_reserve_fraction: float = 0.1
    # peers unheard for long: carried forward, taken whole, and held for when near (silence.py)
    silence: SilencePolicy = field(default_factory=SilencePolicy)

    def __post_init__(self) -> None:
        object.__setattr__(self, "barrier_rows", RowVariant(self.barrier_rows))
        object.__setattr__(self, "algorithm", Algorithm(self.algorithm))
        if self.staleness_accel_m_s2 is not None and not self.staleness_accel_m_s2 >= 0:
            raise ValueError("staleness_accel_m_s2 must be >= 0")
        if not 0.0 <= self.load_reserve_fraction < 1.0:
            raise ValueError("load_reserve_fraction must be in [0, 1)")

    @property
    def accel_bound_m_s2(self) -> float:
        """The neighbour acceleration the staleness margin assumes (0 without the delay-aware barrier)."""
        if not self.delay_aware:
            return 0.0
        if self.staleness_accel_m_s2 is not None:
            return self.staleness_accel_m_s2
        return max_acceleration(self.model)

    @property
    def silence_active(self) -> bool:
        """Whether the silent-peer rule runs (never for a vessel that avoids nobody)."""
        return self.use_barrier and self.silence.active(self.barrier_rows is RowVariant.BRAKING)


def _per_peer(result: AllocationResult, n: int, owners: np.ndarray) -> AllocationResult:
    """Fold the rows after the first ``n`` (one per lost peer ``owners``) into their peer's
    entry: the smaller h, the larger slack, active if either is."""
    h, slack, active = result.h[:n].copy(), result.slack[:n].copy(), result.active[:n].copy()
    h[owners] = np.minimum(h[owners], result.h[n:])
    slack[owners] = np.maximum(slack[owners], result.slack[n:])
    active[owners] |= result.active[n:]
    return replace(result, h=h, slack=slack, active=active)


def max_acceleration(model: VesselModel) -> float:
    """A hull's largest linear acceleration from rest: every thruster at full thrust, one direction,
    over the smaller of the surge and sway masses (m/s^2; milliAmpere 0.42, CSAD 0.069)."""
    total = model.n_thrusters * max(model.limits.f_max_n, -model.limits.f_min_n)
    return total / min(float(model.M[0, 0]), float(model.M[1, 1]))


@dataclass(frozen=True, eq=False)
class ControllerState:
    reference: ReferenceState
    integral: np.ndarray  # (3,)
    u: np.ndarray  # (2k,) the input applied during the last period (u0 of eq. 21)
    hold: HoldState = NOT_HOLDING  # the silent-peer rule's hold (silence.py)


@dataclass(frozen=True, eq=False)
class ControlOutput:
    u: np.ndarray
    tau_d: np.ndarray
    allocation: AllocationResult
    accel_bias_ned: np.ndarray
    holding: bool = False  # holding for a lost peer (silence.py)
    lost: np.ndarray | None = None  # (n,) bool: the peers lost this tick (None: the rule is off)


class VesselController:
    """Configured once per vessel; :meth:`step` is called once per control period."""

    def __init__(self, config: ControllerConfig, goal_eta: np.ndarray, max_neighbours: int) -> None:
        self.config = config
        self.goal = np.asarray(goal_eta, dtype=float)
        self.gains = pid_gains(config.pid)
        self.reference_filter = make_reference_filter(self.gains, config.pid, config.control_period_s)
        self.braking = None
        if config.barrier_rows is RowVariant.BRAKING:
            self.braking = braking_envelope(config.model, config.control_period_s, config.load_reserve_fraction)
        self.allocator = Allocator(
            config.model,
            config.algorithm,
            config.weights,
            max_neighbours if config.use_barrier else 0,
            config.solver,
        )
        # what the config's properties give, once (step reads them every control period)
        self._silence_active = config.silence_active
        self._accel_bound = config.accel_bound_m_s2
        self._hold_range_m = config.silence.range_m(config.barrier.d_min_m)
        self._goal_list = self.goal.tolist()
        # the constants kernels.control_terms reads
        self._filter_dof = np.array(self.reference_filter._dof, dtype=float)
        self._integral_bounds = np.array(self.gains._bounds, dtype=float)
        self._gain_rows = np.array(self.gains._arrays, dtype=float)
        self._hydro_constants = kernels.hydro_constants(config.model)

    @functools.cached_property
    def _backup(self):
        """The backup manoeuvre a hold runs: the braking rows' own, or the same constants for the
        other row variants (built on the first hold: its thrust LP need not slow every start-up)."""
        if self.braking is not None:
            return self.braking
        cfg = self.config
        return braking_envelope(cfg.model, cfg.control_period_s, cfg.load_reserve_fraction)

    def warm_up(self) -> None:
        """Load the compiled kernels (kernels.py) now rather than in the first tick that counts.

        The first call of each kernel in a process loads it from numba's cache: some tenths of
        a second in all, which a realtime agent cannot spend in its first control period. This
        steps a twin of this controller (its own QP workspaces: this one's state is untouched)
        against a neighbour that avoids the same way and one that does not, with and without
        ages, once with both so far away that no row is left for OSQP (the workspace without
        rows is a kernel signature of its own: unwarmed, the first agent to need it compiled it in
        a realtime tick, and a fleet's first run on a fresh cache had p99 latencies of seconds),
        once with one of them silent for a minute (the silent-peer disks) and once stopped, and
        throws it away. It does all that twice: with the compiled tick (corrections.py) and with
        the allocator's Python loop, whose kernels a braking tick that heads for the backup
        manoeuvre still calls (rarely, and then in the middle of an encounter)."""
        for compiled in (True, False):
            twin = VesselController(self.config, self.goal, max_neighbours=2)
            twin.allocator.compiled_tail = compiled
            x = np.array((0.0, 0.0, 0.0, 0.5, 0.0, 0.0))
            peers = np.array(((20.0, 5.0, -0.5, 0.0), (-10.0, 15.0, 0.0, -0.5)))
            cooperative = np.array((True, False))
            state = twin.initial_state(x)
            twin.step(state, x, peers, cooperative)
            twin.step(state, x, peers, cooperative, ages=np.array((0.1, 0.2)))
            twin.step(state, x, peers + np.array((5000.0, 5000.0, 0.0, 0.0)), cooperative)
            # a peer silent for a minute (its fixed disk: the allocation's other start) and a stop
            twin.step(state, x, peers, cooperative, ages=np.array((0.1, 60.0)))
            twin.step(state, x, peers, cooperative, stop=True)

    def initial_state(self, x0: np.ndarray, u0: np.ndarray | None = None) -> ControllerState:
        x0 = np.asarray(x0, dtype=float)
        k = self.config.model.n_thrusters
        u = np.zeros(2 * k) if u0 is None else np.asarray(u0, dtype=float)
        return ControllerState(reference=reference_start(x0[:3]), integral=np.zeros(3), u=u)

    def step(
        self,
        state: ControllerState,
        x: np.ndarray,
        peers: np.ndarray,
        cooperative: np.ndarray | None = None,
        ages: np.ndarray | None = None,
        stop: bool = False,
    ) -> tuple[ControllerState, ControlOutput]:
        """One control period: own state ``x`` (6,), peers (n, 4) north/east/v_north/v_east.

        ``cooperative`` (n,) bool: which peers run the same avoidance (used by ``shared`` and
        ``braking`` rows; None = none of them: every row takes the whole pair). ``ages`` (n,): how old each peer
        row's information is, s (used by the delay-aware barrier and the silent-peer rule,
        silence.py; None = current). ``stop``: brake to rest and keep station, avoiding nobody (a stop
        commanded from outside: the simulator's ``brake`` fault, a vessel that does exactly what
        its neighbours' fixed disks assume of it), with the rule on or not.
        """
        cfg = self.config
        x = np.asarray(x, dtype=float)
        peers = np.asarray(peers, dtype=float).reshape(-1, 4)
        eta, nu = x[:3], x[3:]
        ref, integral, goal = state.reference, state.integral, self.goal
        lost, hold, peer_ages, any_lost = None, NOT_HOLDING, ages, False
        if self._silence_active and not stop and ages is None and state.hold is NOT_HOLDING:
            # every peer current and no hold to leave: what the branch below gives, without its work
            lost = np.zeros(len(peers), bool)
        elif self._silence_active or stop:
            lost = lost_peers(ages, len(peers), cfg.silence) if self._silence_active else np.zeros(len(peers), bool)
            near = near_lost(eta[:2], peers, ages, lost, self._hold_range_m)
            hold = next_hold(state.hold, near or stop, bool(lost.any()), cfg.control_period_s, cfg.silence)
            if stop and not hold.holding:  # a commanded stop does not run out
                hold = HoldState(ticks=1)
            if hold.holding != state.hold.holding:  # entering or leaving a hold: start the reference here
                ref, integral = reference_start(eta), np.zeros(3)
            if hold.holding and hold.pose is None:  # braking: the reference waits where the vessel is
                ref, integral = reference_start(eta), np.zeros(3)
                if math.hypot(nu[0], nu[1]) <= self._backup.speed_smoothing_m_s:  # at rest: keep station here
                    hold = HoldState(ticks=hold.ticks, pose=eta.copy())
            if hold.holding:
                goal = eta if hold.pose is None else hold.pose
            any_lost = True in lost.tolist()
            if cooperative is not None and any_lost:  # a lost peer is taken whole, as one that avoids nobody
                cooperative = np.asarray(cooperative, dtype=bool) & ~lost
        obstacles, lost_idx, dl_peers = None, None, peers
        if any_lost and self.braking is not None:
            # where a lost peer that brakes ends up: its envelope from its last known state, with
            # the rule's own delay as extra reaction (silence.py), kept clear as a fixed disk
            lost_idx = np.flatnonzero(lost)
            last = last_heard(peers[lost_idx], np.asarray(peer_ages, dtype=float)[lost_idx])
            disks = envelopes(self.braking, last, peers[lost_idx, 2:4], cfg.silence.after_s)
            obstacles = np.column_stack((disks.centre, disks.radius))
            # the deadlock resolution steers round them as round a vessel at the disk's edge
            away = eta[:2] - disks.centre
            gap = np.maximum(np.hypot(away[:, 0], away[:, 1]), 1e-9)
            edge = disks.centre + away * (np.minimum(disks.radius, gap) / gap)[:, None]
            dl_peers = np.vstack((peers, np.column_stack((edge, np.zeros((len(edge), 2))))))
        bias = np.zeros(3)
        limit = math.inf
        along = None
        if cfg.deadlock.enabled and not hold.holding:
            g0, g1 = self._goal_list[0], self._goal_list[1]
            e0, e1, course = float(eta[0]), float(eta[1]), float(eta[2])
            to_goal = math.hypot(g0 - e0, g1 - e1)
            if cfg.deadlock.frame is BiasFrame.GOAL and to_goal > 0.0:
                course = math.atan2(g1 - e1, g0 - e0)
            bias[:2], _, ahead, push = deadlock_terms(
                cfg.deadlock, cfg.barrier.d_min_m, eta[:2], course, dl_peers, to_goal
            )
            # the weight as the bias's length carries it (the rounding every recorded run used)
            weight = math.hypot(bias[0], bias[1]) / cfg.deadlock.accel_m_s2 if cfg.deadlock.accel_m_s2 else 0.0
            if cfg.deadlock.yield_accel_m_s2 is not None and weight > 0:
                limit = cfg.deadlock.yield_accel_m_s2 / weight
                along = ahead
            bias[:2] += push
        # the hydrodynamic force, the PID's tau_d, the reference's and the integral's next values:
        # control.py's functions, compiled into one call (kernels.control_terms, the same bits)
        terms = kernels.control_terms(
            eta,
            nu,
            ref.eta_d,
            ref.eta_d_dot,
            goal,
            integral,
            self._filter_dof,
            self._integral_bounds,
            cfg.control_period_s,
            self._gain_rows,
            bias,
            limit,
            _NO_DIRECTIONS if along is None or not len(along) else along,
            cfg.model.M,
            self._hydro_constants,
        )
        hydro = terms[3:6]
        if hold.holding and hold.pose is None:
            tau_d = backup_force(cfg.model, self._backup, x)  # braking to rest (braking.py)
        else:
            tau_d = terms[:3]
        share = None
        if cfg.barrier_rows is not RowVariant.PAPER and cooperative is not None:
            cooperative = np.asarray(cooperative, dtype=bool)
            share = np.where(cooperative, 0.5, 1.0)
            if self.braking is not None and cfg.use_barrier and False in cooperative.tolist():
                # a cooperative peer busy getting out of an uncontrolled one's way is taken
                # whole, with an evasion row (braking.evading_peers)
                handed = evading_peers(cfg.barrier, self.braking, eta[:2], ned_velocity(x), peers, cooperative)
                share[handed] = 1.0
        accel_bound = self._accel_bound
        if ages is not None and accel_bound > 0:
            ages = np.minimum(np.asarray(ages, dtype=float), cfg.age_cap_s)
        else:
            ages = None
        result = self.allocator.solve(
            state.u,
            tau_d,
            x,
            peers,
            cfg.barrier if cfg.use_barrier and not stop else None,
            hydro=hydro,
            share=share,
            ages=ages,
            accel_bound_m_s2=accel_bound,
            braking=self.braking,
            obstacles=obstacles,
        )
        if lost_idx is not None and result.h.size > len(peers):
            result = _per_peer(result, len(peers), lost_idx)
        new_state = ControllerState(
            reference=ReferenceState(eta_d=terms[6:9], eta_d_dot=terms[9:12]),
            integral=terms[12:],
            u=result.u,
            hold=hold,
        )
        output = ControlOutput(
            u=result.u, tau_d=tau_d, allocation=result, accel_bias_ned=bias, holding=hold.holding, lost=lost
        )
        return new_state, output
