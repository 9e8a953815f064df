"""Thruster control allocation with barrier constraints, eq. (21)-(24), solved by OSQP (pure).

One :class:`Allocator` per vessel is built once (OSQP workspaces with fixed sparsity
patterns) and called every control period; each call overwrites the matrices in place.

Problem in the increment du (u = u0 + du, eq. 21):

    min  |b(u0) + B(u0) du - tau_d|^2_Q + |u0 + du|^2_Rabs + |du|^2_Rrel       (24a)
    s.t. h_dot_j(du) >= -gamma h_j            for every neighbour j             (22b)
         u_min <= u0 + du <= u_max                                             (22c)
         -du_max <= du <= du_max                                               (22d)

The *basic* algorithm (22) is the same with Q = I and R_abs = R_rel = 0; the *modified*
one (24) uses Q, R_abs = diag(r_abs I, 0), R_rel = diag(0, r_rel I) (eq. 29, 30).
Thrust has absolute limits; azimuths have only rate limits (the thrusters turn freely and
b(u) is 2 pi periodic in each azimuth, so azimuths are wrapped to [-pi, pi) after each step).

Conditioning. OSQP works on scaled variables x with du = S x, S_i = 1 / sqrt(2 c H_ii)
(Jacobi scaling of the Hessian H, recomputed every tick), and the objective is divided by
c^-1 = df_max^2. An azimuth's effect on tau is proportional to its thrust
(d tau / d alpha_i = f_i [...]), so its curvature f_i^2 |.|_Q + r_rel swings by orders of
magnitude during a run: with a fixed scale, cold starts took 500-4000 iterations and 8 % of
the milliAmpere crossing's ticks hit the iteration limit (docs/allocation.md). Each
barrier row is normalised to unit length in x.

Infeasibility. The barrier rows can contradict the actuator limits (a vessel cannot always
stop in time). The rows therefore share one slack sigma >= 0,

    row_j . x + sigma >= lower_j,      cost  + w_lin sigma + w_quad sigma^2,

an exact penalty: while a command that satisfies every row exists and w_lin exceeds the
rows' multipliers, sigma = 0 and the solution equals the hard-constrained one (status
``solved``). Otherwise the solver returns the command whose worst barrier shortfall is
smallest (status ``relaxed``): one shared slack is an L-infinity "least unsafe", and it
keeps the QP at K + 1 variables whatever the number of neighbours. A large fixed w_lin
makes ADMM slow (the slack bound's dual must grow to w_lin), so w_lin is set every tick to
a margin times a bound on what relaxing a unit-norm row can save: the largest cost
gradient in the box, |q| + |P| |x|_max, with a floor. ``slack`` reports, per row, the
shortfall of h_dot below -gamma h of the command actually returned (after clipping).

Presolve. A row that every command in the box already satisfies (its minimum over the box
is above its bound) can never bind, so it is left out for the tick; this is exact. The
remaining rows go to the smallest pre-built workspace that holds them (0, 1, 2, 4, 8, ...
rows). With 15 neighbours only 2-3 rows survive at the median in the benchmark, so OSQP
works on a problem the size of the 3-neighbour one.

With braking rows (braking.py; docs/design.md "Discrete time and the linearisation") the
linearisation is not trusted: every command is checked against the exact thrust map and
re-solved with the missed rows raised (``SolverSettings.corrections``); a step that makes the
exact objective worse than holding u0 is retried with the azimuth rate halved (a trust
region); and when no command meets every row the backup manoeuvre's command is taken. An
evasion row (a neighbour that avoids nobody) is ranked above the braking rows: the shared
slack relaxes it ``EVASION_PRIORITY`` times less. Every
solve of one tick shares its objective and normalised rows (``_linearise``). The paper's
variants take the first solution, as the paper does.

When OSQP stops before its tolerances (iteration limit), its iterate is still used and the
status is ``inaccurate``: ADMM reaches primal feasibility long before optimality, and the
hard cases here are degenerate (two neighbours giving nearly parallel rows while the
azimuths have almost no authority at low thrust). Only a non-finite iterate holds the
previous command u0 (status ``failed``); non-finite inputs give ``invalid_input`` and also
hold u0. The returned command never contains NaN.

Where it can, a tick runs as one compiled call (corrections.py: the same steps, the same bits);
the Python below is then the path of a braking tick's backup manoeuvre, of more than
``corrections.MAX_ROWS`` rows, and of a build where OSQP or numpy's BLAS cannot be called from
compiled code (``COMPILED_TAIL`` False runs it always, for tests).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from vessel_models.model import VesselModel, hydrodynamic_force, thrust_map_and_jacobian

from . import corrections, kernels, osqp_direct
from .barrier import BarrierParams, BarrierRows, OwnAcceleration
from .braking import EVASION_RATE_PER_S, BrakingEnvelope, backup_command, obstacle_constraint_rows

_EMPTY = np.zeros(0)
_NO_DISKS = np.zeros((0, 3))
_EMPTY_INT = np.zeros(0, dtype=np.intp)
_OSQP_INFTY = float(osqp.OSQP().constant("OSQP_INFTY"))
# call OSQP's C API directly where this build allows it (osqp_direct.AVAILABLE); False: the binding
DIRECT_OSQP = True
# braking rows without fixed disks: start the tick with kernels.braking_front; False: the
# kernels one by one, as with disks (the same numbers; tests compare the two)
FUSED_FRONT = True
# a tick with rows, from its inputs (or, with fixed disks, from its first solve) to its result,
# in one compiled call (corrections.py) where OSQP and numpy's BLAS can be called from it;
# False: the Python loop (the same bits; tests compare the two)
COMPILED_TAIL = True


class Algorithm(enum.StrEnum):
    BASIC = "basic"  # eq. (22)
    MODIFIED = "modified"  # eq. (24)


class AllocationStatus(enum.StrEnum):
    SOLVED = "solved"  # every barrier row met
    RELAXED = "relaxed"  # some barrier row could not be met; least violation
    INACCURATE = "inaccurate"  # OSQP stopped at reduced accuracy; solution used
    FAILED = "failed"  # OSQP failed; previous command held
    INVALID_INPUT = "invalid_input"  # non-finite input; previous command held
    WAITING = "waiting"  # no own state delivered yet (an impaired hull link); previous command held


@dataclass(frozen=True)
class AllocationWeights:
    """Table II weights of the modified problem (24): Q = diag(q_diag), r_abs, r_rel."""

    q_diag: tuple[float, float, float]
    r_abs: float
    r_rel: float

    def __post_init__(self) -> None:
        if len(self.q_diag) != 3 or any(q <= 0 for q in self.q_diag):
            raise ValueError("q_diag needs three positive values")
        if self.r_abs < 0 or self.r_rel < 0:
            raise ValueError("r_abs and r_rel must be >= 0")


@dataclass(frozen=True)
class SolverSettings:
    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    max_iter: int = 4000
    polishing: bool = False  # OSQP 1.x: unguarded stdout print (osqp#785), bad polish accepted (osqp#790)
    slack_linear_weight: float = 10.0  # floor of the exact-penalty weight (see module docs)
    slack_weight_margin: float = 3.0  # weight = max(floor, margin * bound on the multipliers)
    slack_quadratic_weight: float = 0.01
    relaxed_tolerance: float = 1e-4  # slack (normalised) above which a row counts as violated
    active_tolerance: float = 1e-4  # row residual (normalised) below which it counts as active
    # braking rows: QPs solved again, each missed row's bound raised by its miss, while the
    # command misses a row under the exact thrust map b(u) (the paper's linearisation at u0 can
    # be 0.1 m/s^2 off when thrust and azimuth both move by their rate limits)
    corrections: int = 4


@dataclass(frozen=True, eq=False)
class AllocationResult:
    u: np.ndarray  # (2k,) new input [f_1..f_k, alpha_1..alpha_k]
    delta_u: np.ndarray  # (2k,) u - u0 (before azimuth wrapping)
    status: AllocationStatus
    h: np.ndarray  # (n,) barrier values for the neighbours given
    active: np.ndarray  # (n,) bool: row j holds with equality
    slack: np.ndarray  # (n,) shortfall of h_dot below -gamma h, m/s (0 when met)
    iterations: int
    solver_time_s: float  # OSQP's own update + solve + polish time

    @property
    def any_active(self) -> bool:
        return True in self.active.tolist()


class _Workspace:
    """One OSQP problem of fixed size: K scaled increments, one slack, ``rows`` barrier rows.

    Variables z = [x (K), sigma]. Constraints: boxes on x, sigma >= 0, then
    row_j . x + sigma >= lower_j. The sparsity pattern is fixed at setup; every tick
    overwrites the values in place.

    The per-tick path skips the ``osqp`` package's Python layer: ``osqp.OSQP.update`` and
    ``.solve`` (1.1.3) cost about 4x the solve itself for a QP this small (``solve`` calls
    ``warnings.warn`` and copies every info field into a new namespace on each call,
    ``update`` keeps a scipy-matrix cache for derivatives we never take). Where the build
    allows it, it skips the binding too and calls OSQP's C functions (osqp_direct.py, the same
    bits); otherwise it calls the binding's compiled methods.
    """

    def __init__(self, K: int, rows: int, settings: SolverSettings) -> None:
        self.rows = rows
        nv = K + 1
        # P: dense upper triangle on x (CSC, column-major), then the slack's diagonal entry
        cols, rows_idx = np.tril_indices(K)
        P = sp.csc_matrix(
            (np.r_[np.ones(len(cols)), 2.0 * settings.slack_quadratic_weight], (np.r_[rows_idx, K], np.r_[cols, K])),
            shape=(nv, nv),
        )
        P.sort_indices()
        self.Px = P.data.copy()
        # A: identity on every variable, then the rows [coefficients | 1]
        indptr, indices = [0], []
        for c in range(nv):
            indices.append(c)
            indices.extend(range(nv, nv + rows))
            indptr.append(len(indices))
        self.Ax = np.ones(len(indices))
        A = sp.csc_matrix((self.Ax.copy(), np.array(indices), np.array(indptr)), shape=(nv + rows, nv))
        self.coefficients = self.Ax[: K * (rows + 1)].reshape(K, rows + 1)[:, 1:].T  # (rows, K) view
        inf = _OSQP_INFTY  # OSQP's stand-in for infinity
        self.l = np.full(nv + rows, -inf)
        self.u = np.full(nv + rows, inf)
        self.l[K] = 0.0
        self.lower = self.l[nv:]  # view: the rows' lower bounds
        self.q = np.zeros(nv)
        options = dict(
            eps_abs=settings.eps_abs, eps_rel=settings.eps_rel, max_iter=settings.max_iter, polishing=settings.polishing
        )
        self.direct = None
        if osqp_direct.AVAILABLE and DIRECT_OSQP:
            # OSQP's C functions straight from the extension: the binding's results, without its
            # per-call marshalling (osqp_direct.py)
            self.direct = osqp_direct.DirectSolver(
                P, self.q, A, self.l, self.u, self.Px, self.Ax, verbose=0, warm_starting=1, **options
            )
            return
        self.public = osqp.OSQP()
        self.public.setup(P, self.q, A, self.l, self.u, verbose=False, warm_starting=True, **options)
        self.ext = self.public._solver
        self._zero = np.zeros(nv)

    def solve(self) -> tuple[int, int, float, np.ndarray]:
        """Push the current values and solve: (status_val, iterations, solver seconds, z).

        The primal starts from du = 0 ("no change") every tick; the duals are kept warm.
        The basic problem (22) has a (K - 3)-dimensional set of minimisers and ADMM returns
        the one nearest its start: started from the previous increment, it keeps repeating
        that increment's null-space part, and milliAmpere's two thrusters climbed to 500 N
        each against one another (98 % steady-state utilisation, docs/allocation.md).
        """
        if self.direct is not None:
            return self.direct.solve()
        ext = self.ext
        ext.update_data_vec(q=self.q, l=self.l, u=self.u)
        ext.update_data_mat(P_x=self.Px, P_i=None, A_x=self.Ax, A_i=None)
        ext.warm_start(self._zero, None)
        ext.solve()
        info = ext.info
        return (info.status_val, info.iter, info.update_time + info.solve_time + info.polish_time, ext.solution.x)


# how many times less the shared slack relaxes an evasion row than a braking row
EVASION_PRIORITY = 10.0
# the ratio of a correction's miss to the last one, assumed for the first correction
FIRST_MISS_RATIO = 0.25


def _fields(rows: BarrierRows) -> tuple[np.ndarray, ...]:
    return (rows.h, rows.h_dot_free, rows.coefficients, rows.lower, rows.distance_m, rows.accel_coefficients)


def _capacity(rows: int) -> int:
    """Workspace sizes: 0, 1, 2, 4, 8, ... rows."""
    return 0 if rows <= 0 else 1 << (rows - 1).bit_length()


class Allocator:
    """The allocation QP of one vessel, configured once and solved every control period.

    Any number of neighbours may be given. After the presolve only the rows that can bind
    go to OSQP, in the smallest workspace that holds them (0, 1, 2, 4, 8, ... rows; each is
    set up once, on first use or up front for ``max_neighbours``).
    """

    def __init__(
        self,
        model: VesselModel,
        algorithm: Algorithm | str,
        weights: AllocationWeights,
        max_neighbours: int,
        settings: SolverSettings | None = None,
    ) -> None:
        self.model = model
        self.algorithm = Algorithm(algorithm)
        self.settings = settings or SolverSettings()
        k = model.n_thrusters
        K = 2 * k
        lim = model.limits
        self._K = K
        self._k = k
        self._rate = np.concatenate([np.full(k, lim.delta_f_max_n), np.full(k, lim.delta_alpha_max_rad)])
        # curvature floor for the Jacobi scaling: an azimuth at 1 % of full thrust
        thrust_floor = 0.01 * max(lim.f_max_n, -lim.f_min_n)
        self._curvature_floor = np.concatenate([np.zeros(k), np.full(k, thrust_floor**2 * min((*weights.q_diag, 1.0)))])
        self._objective_scale = 1.0 / lim.delta_f_max_n**2
        if self.algorithm is Algorithm.BASIC:
            q_diag, r_abs, r_rel = (1.0, 1.0, 1.0), 0.0, 0.0
        else:
            q_diag, r_abs, r_rel = weights.q_diag, weights.r_abs, weights.r_rel
        self._Q = np.asarray(q_diag, dtype=float)
        self._R_abs = np.concatenate([np.full(k, r_abs), np.zeros(k)])
        self._R = self._R_abs + np.concatenate([np.zeros(k), np.full(k, r_rel)])
        self._R_rel = self._R - self._R_abs
        cols, rows_idx = np.tril_indices(K)
        self._p_flat = rows_idx * K + cols  # H's upper triangle in CSC order, as flat indices
        self._inf = _OSQP_INFTY
        self._workspaces: dict[int, _Workspace] = {}
        self._front_buffers: dict[int, _FrontBuffers] = {}  # by row count (kernels.braking_front)
        self._envelope: BrakingEnvelope | None = None  # the last braking constants, as kernels read them
        self._envelope_array = _EMPTY
        self._no_rows = np.zeros((0, K))  # the coefficients of a tick without rows
        self._max_neighbours = max(0, int(max_neighbours))
        for rows in sorted({_capacity(r) for r in range(self._max_neighbours + 1)}):
            self._workspace(rows)
        self._table = np.zeros((corrections.WORKSPACES, corrections.COLUMNS), dtype=np.int64)
        self._table_top = -1  # the highest row of _table filled in
        # False: this allocator keeps to the Python loop (a warm-up loads that path's kernels too)
        self.compiled_tail = True

    @property
    def max_neighbours(self) -> int:
        """The most neighbours seen or configured."""
        return self._max_neighbours

    def _thrust(self, u: np.ndarray) -> np.ndarray:
        """b(u), compiled (kernels.thrust)."""
        return kernels.thrust(u, self.model.thruster_x, self.model.thruster_y, False)[0]

    def _envelope_constants(self, braking: BrakingEnvelope) -> np.ndarray:
        if braking is not self._envelope:
            self._envelope, self._envelope_array = braking, kernels.envelope_constants(braking)
        return self._envelope_array

    def _workspace(self, rows: int) -> _Workspace:
        ws = self._workspaces.get(rows)
        if ws is None:
            ws = self._workspaces[rows] = _Workspace(self._K, rows, self.settings)
        return ws

    def _compiled_table(self, rows: int) -> np.ndarray:
        """The workspaces corrections.tail may pick for a tick of ``rows`` rows, one row each
        (corrections.SOLVER ... ROWS); every capacity up to that of ``rows`` is set up first, so
        that the compiled call never needs one that does not exist (a workspace set up early
        solves nothing until it is picked: the results do not change)."""
        top = corrections.capacity_index(rows)
        if top > self._table_top:
            for index in range(top + 1):
                ws = self._workspace(0 if index == 0 else 1 << (index - 1))
                d = ws.direct
                self._table[index, : corrections.X] = d.pointers
                self._table[index, corrections.X] = d.x.ctypes.data
                self._table[index, corrections.INFO] = d.info_bytes.ctypes.data
                self._table[index, corrections.ROWS] = ws.rows
            self._table_top = top
        return self._table

    # -- the per-tick call ---------------------------------------------------------------

    def solve(
        self,
        u0: np.ndarray,
        tau_d: np.ndarray,
        x: np.ndarray,
        peers: np.ndarray,
        barrier: BarrierParams | None,
        hydro: np.ndarray | None = None,
        share: np.ndarray | None = None,
        ages: np.ndarray | None = None,
        accel_bound_m_s2: float = 0.0,
        braking: BrakingEnvelope | None = None,
        obstacles: np.ndarray | None = None,
    ) -> AllocationResult:
        """New input from the previous one, the desired force, own state and neighbours.

        ``peers`` is (n, 4): north, east, v_north, v_east of each neighbour. With
        ``barrier=None`` (an uncontrolled vessel, or CBF switched off) no row is added.
        ``hydro``, (C(nu) + D(nu)) nu at x, saves recomputing it if the caller has it.
        ``share`` (n,): each pair's responsibility taken by this vessel (barrier.py; None = 1).
        ``ages`` (n,), ``accel_bound_m_s2``: the staleness margin on d_min (barrier.py; None = none).
        ``braking``: the hull's braking constants; given, the rows are the braking rows
        (braking.py), with ``share`` 1/2 for a controlled peer and 1 for an uncontrolled one.
        With braking rows, a neighbour with ``share`` 1 gets an evasion row (braking.py): one that
        avoids nobody, or a cooperative peer handed on while it evades (braking.evading_peers).
        ``obstacles`` (m, 3) [north, east, radius], braking rows only: fixed disks the own envelope
        keeps d_min clear of (braking.obstacle_constraint_rows); their rows follow the peers' in
        the result's h, active and slack.
        """
        k, model = self._k, self.model
        peers = np.asarray(peers, dtype=float).reshape(-1, 4)
        n_peers = peers.shape[0] if barrier is not None else 0
        disks = _NO_DISKS
        if obstacles is not None and braking is not None and barrier is not None:
            disks = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        n = n_peers + len(disks)  # rows
        u0 = np.asarray(u0, dtype=float)
        x_arr = np.asarray(x, dtype=float)
        tau_d = np.asarray(tau_d, dtype=float)
        lim = model.limits
        s = self.settings
        exact = braking is not None and n > 0

        compiled = self._compiled(n)
        if braking is None and n and compiled:
            # the paper's rows or their shares: the whole tick in one compiled call (corrections.py)
            if hydro is None:
                hydro = hydrodynamic_force(model, float(x_arr[3]), float(x_arr[4]), float(x_arr[5]))
            done = corrections.paper_tick(
                (u0, tau_d, x_arr, peers, model.thruster_x, model.thruster_y, lim.f_min_n, lim.f_max_n, model.M_inv,
                 np.asarray(hydro, dtype=float)),
                (_EMPTY if share is None else np.asarray(share, dtype=float), share is not None,
                 _EMPTY if ages is None else np.asarray(ages, dtype=float), ages is not None,
                 float(accel_bound_m_s2), barrier.d_min_m, barrier.k_v_s, barrier.gamma_per_s),
                (self._Q, self._R, self._R_abs, self._curvature_floor, self._objective_scale, self._p_flat,
                 self._rate, k, s.slack_linear_weight, s.slack_weight_margin),
                self._compiled_table(n),
                corrections.INFO_AT,
                self._inf,
                s.active_tolerance,
            )  # fmt: skip
            if done[0] == corrections.INVALID_INPUT:
                return _held(np.where(np.isfinite(u0), u0, 0.0), AllocationStatus.INVALID_INPUT, n)
            self._max_neighbours = max(self._max_neighbours, n_peers)
            if done[0] == corrections.FAILED:
                return _held(done[5], AllocationStatus.FAILED, n, done[10])
            _, status_val, du, iterations, solver_time, _, u, active, slack, worst, h = done
            return _result(status_val, du, iterations, solver_time, u, active, slack, worst, h, s.relaxed_tolerance)

        # braking rows: the neighbours that do not brake for anyone (uncontrolled)
        alone_peers = np.ones(n_peers, dtype=bool) if share is None else np.asarray(share) >= 1.0
        any_alone = True in alone_peers.tolist()
        alone = alone_peers if not len(disks) else np.concatenate((alone_peers, np.zeros(len(disks), dtype=bool)))
        # with braking rows, an evasion row (a neighbour that avoids nobody) outranks the braking
        # rows when no command meets them all: a controlled peer brakes for its half, that one does not
        priority = None
        if exact and any_alone:
            priority = np.where(alone, EVASION_PRIORITY, 1.0)

        # braking rows without fixed disks, the common case: the whole start of the tick (below,
        # from prepare to the full rate's boxes) in one compiled call, the same numbers
        front = None
        stopped = None  # where the compiled tick stopped short of a result (corrections.braking_tick)
        if exact and not len(disks) and FUSED_FRONT and compiled:
            # the whole tick in one compiled call, but for the backup manoeuvre (corrections.py)
            buffers, arguments = self._front_arguments(
                u0, tau_d, x_arr, peers, hydro, share, ages, accel_bound_m_s2, braking, barrier, priority
            )
            stopped = corrections.braking_tick(
                arguments,
                alone,
                *self._tail_constants(),
                self._compiled_table(n),
                corrections.INFO_AT,
                self._inf,
                s.active_tolerance,
            )
            finite = stopped[0] != corrections.INVALID_INPUT
            if stopped[0] == corrections.DONE:
                self._max_neighbours = max(self._max_neighbours, n_peers)
                status_val, du, iterations, solver_time = stopped[1], stopped[2], stopped[4], stopped[5]
                u, active, slack, worst, h = stopped[9:14]
                return _result(status_val, du, iterations, solver_time, u, active, slack, worst, h, s.relaxed_tolerance)
            if finite:
                front = self._front_objects(buffers, *stopped[13:17])
        elif exact and not len(disks) and FUSED_FRONT:
            front = self._braking_front(
                u0, tau_d, x_arr, peers, hydro, share, ages, accel_bound_m_s2, braking, barrier, priority
            )
            finite = front is not None
        else:
            finite, u0, b0, B0, own_vel = kernels.prepare(
                u0, tau_d, x_arr, peers, disks, model.thruster_x, model.thruster_y, lim.f_min_n, lim.f_max_n
            )
        if not finite:
            # a non-finite input (NaN and inf, and entries beyond 1e150, which no physical input reaches)
            hold = np.where(np.isfinite(u0), u0, 0.0)
            return _held(hold, AllocationStatus.INVALID_INPUT, n)
        if front is not None:
            u0, b0, B0, R_M, rows, lin, first_boxes = front
        self._max_neighbours = max(self._max_neighbours, n_peers)
        f0 = u0[:k]
        yaw, uu, vv = float(x_arr[2]), float(x_arr[3]), float(x_arr[4])

        def rows_at(accel):
            own = (float(x_arr[0]), float(x_arr[1]), float(own_vel[0]), float(own_vel[1]))
            age_arr = _EMPTY if ages is None else np.asarray(ages, dtype=float)
            if braking is None:
                # eq. (22b), the paper's rows or their shares (barrier.barrier_constraint_rows), compiled
                h, h_dot_free, lower, distance, coefficients, k_acc = kernels.paper_rows(
                    *own,
                    accel.free,
                    accel.gain,
                    peers,
                    _EMPTY if share is None else np.asarray(share, dtype=float),
                    share is not None,
                    age_arr,
                    ages is not None,
                    float(accel_bound_m_s2),
                    barrier.d_min_m,
                    barrier.k_v_s,
                    barrier.gamma_per_s,
                )
                return BarrierRows(h, h_dot_free, coefficients, lower, distance, k_acc)
            # the braking row of every peer, the evasion row of one that does not brake for anyone
            # (braking.braking_constraint_rows, braking.evasion_constraint_rows), in one compiled pass
            h, h_dot_free, lower, distance, coefficients, k_acc = kernels.braking_rows(
                *own,
                accel.free,
                accel.gain,
                peers,
                np.ones(n_peers) if share is None else np.asarray(share, dtype=float),
                age_arr,
                ages is not None,
                float(accel_bound_m_s2),
                self._envelope_constants(braking),
                barrier.d_min_m,
                barrier.gamma_per_s,
                EVASION_RATE_PER_S,
            )
            rows = BarrierRows(h, h_dot_free, coefficients, lower, distance, k_acc)
            if len(disks):
                fixed = obstacle_constraint_rows(barrier, braking, x_arr[:2], own_vel, accel, disks)
                rows = BarrierRows(
                    *(np.concatenate((a, b)) for a, b in zip(_fields(rows), _fields(fixed), strict=True))
                )
            return rows

        accel0 = None
        if n and front is None:
            if hydro is None:
                hydro = hydrodynamic_force(model, float(x_arr[3]), float(x_arr[4]), float(x_arr[5]))
            free, gain, R_M = kernels.own_acceleration(
                yaw, uu, vv, float(x_arr[5]), model.M_inv, b0, np.asarray(hydro, dtype=float), B0
            )
            accel0 = OwnAcceleration(free=free, gain=gain)

        # The rows are linear in du through b(u0 + du) ~ b(u0) + B(u0) du (eq. 21). With braking
        # rows the returned command is checked against the exact thrust map; while it misses a
        # row, the QP is solved again with that row's bound raised by the miss (same model, same
        # boxes; SolverSettings.corrections). The paper's variants take the first solution.
        passes = 1 + (s.corrections if exact else 0)
        if front is None:
            rows = rows_at(accel0) if n else None
        iterations, solver_time = 0, 0.0
        if exact:
            # both row variants are affine in the own acceleration, k . p_ddot >= bound, and
            # p_ddot moves with the thrust by R M^-1 b: the exact row at du is
            # k R M^-1 (b(u0 + du) - b(u0)) >= lower, one evaluation of b per check
            thrust_gain = rows.accel_coefficients @ R_M  # (n, 3)

            def exact_residual(b1: np.ndarray) -> np.ndarray:
                return thrust_gain @ (b1 - b0) - rows.lower

        if front is None:
            lin, first_boxes = self._linearise(u0, b0, B0, tau_d, rows, priority), None
        S = lin.S

        carry: dict = {}  # where the corrections of the first, full-rate call stopped

        def corrected(rate: np.ndarray, resume: dict | None = None):
            """The QP, and with braking rows its corrections: (status_val, du, exact residual
            (None without rows), b(u0 + du)). ``resume``: go on from where a call stopped
            (its raised bounds and last miss), for ``corrections`` more solves."""
            nonlocal iterations, solver_time
            shift = np.zeros(n) if resume is None else resume["shift"].copy()
            residual = None
            last_miss = 0.0 if resume is None else resume["last_miss"]
            more = True  # whether raising the bounds further could still help
            boxes = first_boxes if rate is self._rate and first_boxes is not None else self._boxes(lin, f0, rate)
            for _ in range(passes if resume is None else s.corrections):
                step = self._solve_linearised(lin, boxes, u0, shift, rate)
                if step is None:
                    return None
                status_val, it, tm, du = step
                iterations += it
                solver_time += tm
                if not exact:
                    break
                b1 = self._thrust(u0 + du)
                residual = exact_residual(b1)
                if min(residual.tolist()) >= 0.0:
                    break
                miss = np.maximum(-residual, 0.0)
                worst = max((miss / lin.norms).tolist())
                if worst <= 0.1 * s.relaxed_tolerance:  # met, to a tenth of what counts as relaxed
                    break
                # the linearised rows themselves needed slack: raising their bounds cannot help
                if min((lin.cx @ (du / S) - lin.lower - shift / lin.norms).tolist()) < -s.relaxed_tolerance:
                    more = False
                    break
                # each raise leaves a miss a fraction r of the last one (the linearisation error
                # grows with the step): raise by the sum of that geometric series, with r = 1/4
                # before two misses give it (raising by the miss alone left 99 of 500 drillship
                # ticks on the benchmark needing a second correction)
                ratio = min(worst / last_miss, 0.5) if last_miss > 0.0 else FIRST_MISS_RATIO
                last_miss = worst
                shift += miss * ((1.0 + 1e-3) / (1.0 - ratio)) + 1e-9
            if not carry:
                carry.update(shift=shift, last_miss=last_miss, more=more)
            return status_val, du, residual, b1 if exact else None

        if stopped is not None:
            # failed, or on to the backup manoeuvre (below): the compiled tick's step and corrections
            finite = stopped[0] != corrections.FAILED
            status_val, du, residual, iterations, solver_time, shift, last_miss, more = stopped[1:9]
            if not finite:
                return _held(u0, AllocationStatus.FAILED, n, rows.h, iterations, solver_time)
            carry.update(shift=shift, last_miss=last_miss, more=more)
        elif exact and compiled:
            # the same solves and checks as corrected() and the trust region below, compiled
            boxes = first_boxes if first_boxes is not None else self._boxes(lin, f0, self._rate)
            finite, status_val, du, residual, iterations, solver_time, shift, last_miss, more = corrections.tail(
                (S, lin.P_upper, lin.q, lin.cx, lin.lower, lin.norms),
                (boxes.low, boxes.high, boxes.worst, boxes.slack_weight),
                (lin.q_norm, lin.P_square),
                u0,
                b0,
                B0,
                tau_d,
                self._rate,
                (k, lim.f_min_n, lim.f_max_n),
                (thrust_gain, b0, rows.lower, model.thruster_x, model.thruster_y),
                alone,
                *self._tail_constants(),
                self._compiled_table(n),
                corrections.INFO_AT,
                self._inf,
            )
            if not finite:
                return _held(u0, AllocationStatus.FAILED, n, rows.h, iterations, solver_time)
            carry.update(shift=shift, last_miss=last_miss, more=more)
        else:
            outcome = corrected(self._rate)
            if outcome is None:
                return _held(u0, AllocationStatus.FAILED, n, rows.h if n else None, iterations, solver_time)
            status_val, du, residual, b1 = outcome
            if braking is not None:
                status_val, du, residual = self._trust_region(
                    corrected, status_val, du, residual, b1, u0, b0, B0, tau_d, alone, lin
                )
        if n:
            cx, lower, norms = lin.cx, lin.lower, lin.norms
            if exact:
                residual = residual / norms  # in the units of the normalised rows
                missed = -residual > s.relaxed_tolerance
                if True in missed.tolist() and True not in (missed & alone).tolist():
                    # no command meets every braking row (the thrusters cannot get there within
                    # one period): head for the backup manoeuvre, which meets them all once
                    # reached (braking.py). Not when an evasion row is missed: braking does not
                    # get a vessel out of the way of one that keeps going; the least violation,
                    # which ranks the evasion rows first, may (getting away at full evasion
                    # along the missed rows, ignoring the braking rows, drove vessels into others)
                    backup = backup_command(model, braking, x_arr, u0) - u0
                    backup_residual = exact_residual(self._thrust(u0 + backup)) / norms
                    if float(backup_residual.min()) >= -s.relaxed_tolerance:
                        du, residual = backup, backup_residual
                    else:
                        # the backup misses too (its thrust state is out of reach this period):
                        # before relaxing, go on correcting the step (the misses of
                        # random-drillship-n8-s1149 at 43.7 s shrank 0.018, 0.0065, 0.0005,
                        # 0.0002, 1e-5 over the four corrections, the backup's was 0.047), and
                        # take whichever command misses least
                        candidates = [(status_val, du, residual), (status_val, backup, backup_residual)]
                        if carry["more"]:
                            further = corrected(self._rate, resume=carry)
                            if further is not None:
                                candidates.append((further[0], further[1], further[2] / norms))
                        status_val, du, residual = max(candidates, key=lambda c: float(c[2].min()))
            else:
                # judge the command actually returned (clipped), not the solver's slack variable
                residual = cx @ (du / S) - lower
            h = rows.h
        else:
            residual, norms, h = _EMPTY, _EMPTY, _EMPTY
        u, active, slack, worst = kernels.finish(u0, du, k, residual, norms, s.active_tolerance)
        return _result(status_val, du, iterations, solver_time, u, active, slack, worst, h, s.relaxed_tolerance)

    def _trust_region(self, corrected, status_val, du, residual, b1, u0, b0, B0, tau_d, alone, lin):
        """The azimuth trust region of a tick with braking rows (Allocator.solve, the Python path;
        corrections.tail is the same compiled): (status_val, du, residual) of the step taken."""
        k = self._k
        # A trust region on the azimuths (braking rows only; the paper's variants take the
        # first solution). The linearisation ignores the cross term df da: at low thrust the
        # QP can flip a thrust's sign and turn its azimuth by the full rate in one step, and
        # from there predict that going back is better, a 2-cycle in which the force never
        # follows tau_d (a milliAmpere drifted 90 m off its goal that way). When the step
        # makes the exact objective worse than holding u0, the azimuth rate is halved, twice
        # at most; the smaller step is taken if it is better and meets every row. Not when
        # the full step misses a braking row: a smaller box only shrinks what the rows can
        # reach, and the backup's command is taken anyway.
        # (an evasion row's miss keeps it: its least violation is the command taken, and
        # the 2-cycle was seen there, random-milliampere-n4-s1045 with an uncontrolled vessel)
        misses = residual is not None and min(residual.tolist()) < 0.0
        evasion_missed = misses and True in (alone & (residual < 0.0)).tolist()
        misses = misses and not evasion_missed
        hold = self._exact_objective(u0, b0, tau_d)
        if b1 is None:
            b1 = self._thrust(u0 + du)
        taken = self._exact_objective(u0, b1, tau_d, du)
        rate = self._rate
        shrink = taken > hold and not misses
        if shrink and not evasion_missed:
            # only when the linearisation, not the rows, made the step worse than holding: when
            # its own prediction is as bad, the rows asked for the loss and a smaller box
            # cannot win it back (on the benchmark 79 of 500 drillship ticks re-solved twice
            # for a gain below 1 %). Not when an evasion row is missed: the 2-cycle of
            # random-milliampere-n4-s1045 came back there (0.931 d_min against 1.35)
            predicted = self._exact_objective(u0, b0 + B0 @ du, tau_d, du)
            shrink = taken - predicted > 0.5 * (taken - hold)
        for _ in range(2 if shrink else 0):
            if taken <= hold:
                break
            rate = rate.copy()
            rate[k:] *= 0.5
            smaller = corrected(rate)
            if smaller is None:
                break
            b_small = smaller[3] if smaller[3] is not None else self._thrust(u0 + smaller[1])
            objective = self._exact_objective(u0, b_small, tau_d, smaller[1])
            meets = smaller[2] is None or float(smaller[2].min()) >= 0.0
            if not meets and residual is not None and float(residual.min()) < 0.0:
                # the full step misses an evasion row too: no worse a miss is good enough
                meets = float((-smaller[2] / lin.norms).max()) <= float((-residual / lin.norms).max())
            if meets and objective < taken:
                status_val, du, residual, b1 = smaller
                taken = objective
        return status_val, du, residual

    def _compiled(self, rows: int) -> bool:
        """Whether a tick of ``rows`` rows can run compiled (corrections.py)."""
        return (
            COMPILED_TAIL
            and self.compiled_tail
            and corrections.AVAILABLE
            and rows <= corrections.MAX_ROWS
            and self._workspace(0).direct is not None
        )

    def _tail_constants(self) -> tuple[tuple, tuple]:
        """corrections.tail's ``objective`` and ``settings``: (Q, R_abs, R_rel) and (passes, the
        relaxed tolerance, the first miss ratio, the slack's weight floor and margin)."""
        s = self.settings
        settings = (
            1 + s.corrections,
            s.relaxed_tolerance,
            FIRST_MISS_RATIO,
            s.slack_linear_weight,
            s.slack_weight_margin,
        )
        return (self._Q, self._R_abs, self._R_rel), settings

    def _front_arguments(self, u0, tau_d, x_arr, peers, hydro, share, ages, accel_bound, braking, barrier, priority):
        """kernels.braking_front's arguments for this tick, with this row count's buffers:
        (the buffers, the arguments)."""
        model, n, k = self.model, peers.shape[0], self._k
        buffers = self._front_buffers.get(n)
        if buffers is None:
            buffers = self._front_buffers[n] = _FrontBuffers(n, self._K)
        if hydro is None:
            hydro = hydrodynamic_force(model, float(x_arr[3]), float(x_arr[4]), float(x_arr[5]))
        lim, s = model.limits, self.settings
        arguments = (
            u0,
            tau_d,
            x_arr,
            peers,
            model.thruster_x,
            model.thruster_y,
            lim.f_min_n,
            lim.f_max_n,
            model.M_inv,
            np.asarray(hydro, dtype=float),
            buffers.ones if share is None else np.asarray(share, dtype=float),
            _EMPTY if ages is None else np.asarray(ages, dtype=float),
            ages is not None,
            float(accel_bound),
            self._envelope_constants(braking),
            barrier.d_min_m,
            barrier.gamma_per_s,
            EVASION_RATE_PER_S,
            self._Q,
            self._R,
            self._R_abs,
            self._curvature_floor,
            self._objective_scale,
            buffers.ones if priority is None else priority,
            self._p_flat,
            self._rate,
            k,
            s.slack_linear_weight,
            s.slack_weight_margin,
            buffers.tick,
            buffers.rows,
        )
        return buffers, arguments

    def _front_objects(self, b: _FrontBuffers, h, q_norm, P_square, weight):
        """What kernels.braking_front wrote into ``b``, as the rest of the tick reads it: (u0 clamped,
        b0, B0, R M^-1, the rows, the linearised QP, the full rate's boxes)."""
        rows = BarrierRows(h, b.h_dot_free, b.coefficients, b.lower, b.distance, b.accel_coefficients)
        lin = _Linearised(
            S=b.S, P_upper=b.P_upper, q=b.q, q_norm=q_norm, P_square=P_square, cx=b.cx, lower=b.cx_lower, norms=b.norms
        )
        boxes = _Boxes(low=b.low, high=b.high, worst=b.worst, slack_weight=weight)
        return b.u0, b.b0, b.B0, b.RM, rows, lin, boxes

    def _braking_front(self, u0, tau_d, x_arr, peers, hydro, share, ages, accel_bound, braking, barrier, priority):
        """kernels.braking_front for this tick, into this row count's buffers: (u0 clamped, b0, B0,
        R M^-1, the rows, the linearised QP, the full rate's boxes), or None for a non-finite input."""
        buffers, arguments = self._front_arguments(
            u0, tau_d, x_arr, peers, hydro, share, ages, accel_bound, braking, barrier, priority
        )
        finite, h, q_norm, P_square, weight = kernels.braking_front(*arguments)
        if not finite:
            return None
        return self._front_objects(buffers, h, q_norm, P_square, weight)

    def _exact_objective(
        self, u0: np.ndarray, b1: np.ndarray, tau_d: np.ndarray, du: np.ndarray | None = None
    ) -> float:
        """(22a) or (24a) with the exact force b1 = b(u0 + du) instead of its linearisation
        (du None: holding u0, which has no rate term)."""
        return kernels.exact_objective(
            u0, b1, tau_d, u0 if du is None else du, du is not None, self._Q, self._R_abs, self._R_rel
        )

    def _linearise(self, u0, b_lin, B_lin, tau_d, rows, priority=None) -> _Linearised:
        """The QP's objective and rows with b(u0 + du) = b_lin + B_lin du, in scaled units: what
        every solve of one tick shares (only the rows' bounds and the boxes change between them).
        The objective is 0.5 x'Px + q'x with du = S x (kernels.linearise has the formulas); the
        barrier rows (22b) are normalised to unit length in x."""
        if rows is None:
            coefficients, row_lower, weights = self._no_rows, _EMPTY, _EMPTY
        else:
            coefficients, row_lower = rows.coefficients, rows.lower
            weights = np.ones(len(row_lower)) if priority is None else np.asarray(priority, dtype=float)
        S, P, q, q_norm, P_square, cx, lower, norms = kernels.linearise(
            B_lin,
            b_lin,
            tau_d,
            u0,
            self._Q,
            self._R,
            self._R_abs,
            self._curvature_floor,
            self._objective_scale,
            coefficients,
            row_lower,
            weights,
        )
        has_rows = rows is not None
        return _Linearised(
            S=S,
            P_upper=P.take(self._p_flat),
            q=q,
            q_norm=q_norm,
            P_square=P_square,
            cx=cx if has_rows else None,
            lower=lower if has_rows else None,
            norms=norms if has_rows else None,
        )

    def _boxes(self, lin: _Linearised, f0, rate) -> _Boxes:
        """The boxes (22c), (22d) in scaled units for the rate limits ``rate``, with what the
        presolve and the slack's weight take from them: the same for every solve of one rate.
        Exact presolve: a row that every command in the box satisfies (its least value over the
        box, ``worst``, is above its bound) can never bind. Exact penalty: the slack's weight
        must exceed what relaxing a unit-norm row can save, which is at most the cost gradient
        anywhere in the box, |q| + |P| |x|_max."""
        lim = self.model.limits
        s = self.settings
        low, high, worst, weight = kernels.boxes(
            lin.S,
            f0,
            rate,
            self._k,
            lim.f_min_n,
            lim.f_max_n,
            self._no_rows if lin.cx is None else lin.cx,
            lin.q_norm,
            lin.P_square,
            s.slack_linear_weight,
            s.slack_weight_margin,
        )
        return _Boxes(low=low, high=high, worst=None if lin.cx is None else worst, slack_weight=weight)

    def _solve_linearised(self, lin: _Linearised, boxes: _Boxes, u0, shift, rate):
        """One QP of :meth:`_linearise`'s problem in the boxes of :meth:`_boxes` (of ``rate``)
        with the rows' bounds raised by ``shift``: (status_val, iterations, seconds, du), du
        clipped to the boxes; None if OSQP gave no finite iterate."""
        lim = self.model.limits
        binding, raised = _EMPTY_INT, _EMPTY
        if lin.cx is not None:
            raised, binding = kernels.binding_rows(boxes.worst, lin.lower, shift, lin.norms)
        ws = self._workspace(_capacity(len(binding)))
        cx = self._no_rows if lin.cx is None else lin.cx
        kernels.fill_workspace(
            ws.Px,
            ws.q,
            ws.l,
            ws.u,
            ws.coefficients,
            ws.lower,
            lin.P_upper,
            lin.q,
            boxes.slack_weight,
            boxes.low,
            boxes.high,
            cx,
            raised,
            binding,
            self._inf,
        )

        status_val, iterations, solver_time, sol = ws.solve()
        if sol is None:
            return None
        du, finite = kernels.clip_step(sol, lin.S, rate, u0, self._k, lim.f_min_n, lim.f_max_n)
        if not finite:
            return None
        return status_val, int(iterations), float(solver_time), du


class _FrontBuffers:
    """What kernels.braking_front writes for a tick of n rows over K inputs (overwritten every
    tick; nothing here outlives the tick: the rows' h, which the result keeps, is returned new)."""

    def __init__(self, n: int, K: int) -> None:
        self.ones = np.ones(n)
        self.u0, self.b0, self.B0, self.RM = np.empty(K), np.empty(3), np.empty((3, K)), np.empty((2, 3))
        self.S, self.P_upper, self.q = np.empty(K), np.empty(K * (K + 1) // 2), np.empty(K)
        self.low, self.high = np.empty(K), np.empty(K)
        self.h_dot_free, self.lower, self.distance = np.empty(n), np.empty(n), np.empty(n)
        self.coefficients, self.accel_coefficients = np.empty((n, K)), np.empty((n, 2))
        self.cx, self.cx_lower, self.norms, self.worst = np.empty((n, K)), np.empty(n), np.empty(n), np.empty(n)
        self.tick = (
            self.u0, self.b0, self.B0, self.RM, self.S, self.P_upper, self.q, self.low, self.high,
        )  # fmt: skip
        self.rows = (
            self.h_dot_free, self.lower, self.distance, self.coefficients, self.accel_coefficients, self.cx,
            self.cx_lower, self.norms, self.worst,
        )  # fmt: skip


@dataclass(frozen=True, eq=False)
class _Boxes:
    """The boxes of one rate in scaled units, each row's least value over them, and the slack's weight."""

    low: np.ndarray
    high: np.ndarray
    worst: np.ndarray | None  # (n,): min over the box of each normalised row (None: no rows)
    slack_weight: float


@dataclass(frozen=True, eq=False)
class _Linearised:
    """One tick's QP data in scaled units (du = S x), shared by its solves."""

    S: np.ndarray
    P_upper: np.ndarray  # P's upper triangle in the workspace's CSC order
    q: np.ndarray
    q_norm: float
    P_square: float  # squared Frobenius norm of P
    cx: np.ndarray | None  # unit-length rows (None: no rows)
    lower: np.ndarray | None
    norms: np.ndarray | None  # each row's length before normalising


def _held(
    u0: np.ndarray,
    status: AllocationStatus,
    n: int,
    h: np.ndarray | None = None,
    iterations: int = 0,
    solver_time_s: float = 0.0,
) -> AllocationResult:
    return AllocationResult(
        u=np.array(u0, dtype=float),
        delta_u=np.zeros_like(u0, dtype=float),
        status=status,
        h=np.full(n, np.nan) if h is None else h,
        active=np.zeros(n, dtype=bool),
        slack=np.zeros(n),
        iterations=iterations,
        solver_time_s=solver_time_s,
    )


def _result(
    status_val: int,
    du,
    iterations: int,
    solver_time: float,
    u,
    active,
    slack,
    worst: float,
    h,
    relaxed_tolerance: float,
) -> AllocationResult:
    """The end of Allocator.solve, on its own path or corrections.braking_tick's or paper_tick's."""
    if status_val != 1:
        # max_iter, time limit or reduced accuracy: ADMM's iterate is used as it stands;
        # its primal residual is normally far smaller than its dual one (see docs/allocation.md)
        status = AllocationStatus.INACCURATE
    elif worst > relaxed_tolerance:
        status = AllocationStatus.RELAXED
    else:
        status = AllocationStatus.SOLVED
    return AllocationResult(
        u=u,
        delta_u=du,
        status=status,
        h=h,
        active=active,
        slack=slack,
        iterations=int(iterations),
        solver_time_s=float(solver_time),
    )


def allocation_objective(
    model: VesselModel,
    algorithm: Algorithm | str,
    weights: AllocationWeights,
    u0: np.ndarray,
    tau_d: np.ndarray,
    du: np.ndarray,
) -> float:
    """The value of (22a) or (24a) at du, with the linearised force (for tests and benchmarks)."""
    k = model.n_thrusters
    b0, B0 = thrust_map_and_jacobian(model, u0)
    err = b0 + B0 @ du - tau_d
    if Algorithm(algorithm) is Algorithm.BASIC:
        return float(err @ err)
    Q = np.asarray(weights.q_diag)
    u = u0 + du
    return float(err @ (Q * err) + weights.r_abs * u[:k] @ u[:k] + weights.r_rel * du[k:] @ du[k:])
