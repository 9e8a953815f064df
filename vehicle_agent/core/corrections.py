"""An allocation's tick after its inputs, compiled, OSQP's calls included (``Allocator.solve``).

:func:`braking_tick` runs a tick with braking rows from its start to its result: the compiled
front, the QP, its corrections against the exact thrust map, the azimuth trust region, the check
of the rows the step misses and the finish. :func:`paper_tick` does the same for the paper's
rows and their shares, which take the first solution. :func:`tail` is the middle part alone, for
a braking tick that starts with fixed disks.

In Python this part of a tick is a loop of small steps: pick the rows that can bind, fill a
workspace, make OSQP's four C calls, clip the step, evaluate b(u), compare the rows, raise their
bounds, and again with half the azimuth rate when the step made things worse. Each step is
cheap; the calls between them cost some 70 us of a vessel's 280 us tick in ``fleet sim``.
Here the same steps run compiled, in the same order, on the same arrays:

- OSQP's C functions are called by name (``osqp_direct`` gives their addresses, llvmlite binds
  them when the code loads), with the workspaces' own arrays, so each solver's state (the
  warm duals) is the one the Python path would leave;
- the products that numpy computes with its BLAS (the thrust gain, the exact rows' residual,
  the rows at the step, the linearised force) call numpy's own BLAS routines
  (``vessel_models.blas``);
- ``min``, ``max`` and ``np.maximum`` keep Python's and numpy's behaviour on ties and NaN.

So a tick gives the Python path's result to the bit; ``tests/test_corrections.py`` runs both
side by side on both hulls and all three row variants. :data:`AVAILABLE` is False where OSQP's
C API or numpy's BLAS cannot be called this way, or where numpy's products do not read back; the
Python path runs then. The rare rest of a braking tick (the backup manoeuvre and its further
corrections) stays in Python, from the buffers the compiled call filled.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, types
from numba.extending import intrinsic

from vessel_models import blas

from . import kernels, osqp_direct

# how many workspaces a compiled call can see: capacities 0, 1, 2, 4, ... 64 rows
WORKSPACES = 8
MAX_ROWS = 1 << (WORKSPACES - 2)

_PREFIX = "cbf_fleet_"  # the names the compiled code calls OSQP's functions by
_p = types.intp
_update_vec = types.ExternalFunction(_PREFIX + "osqp_update_data_vec", types.int32(_p, _p, _p, _p))
_update_mat = types.ExternalFunction(
    _PREFIX + "osqp_update_data_mat", types.int32(_p, _p, _p, types.int32, _p, _p, types.int32)
)
_warm_start = types.ExternalFunction(_PREFIX + "osqp_warm_start", types.int32(_p, _p, _p))
_osqp_solve = types.ExternalFunction(_PREFIX + "osqp_solve", types.int32(_p))

_LINKED = osqp_direct.AVAILABLE and blas.AVAILABLE
if _LINKED:
    import llvmlite.binding as _llvm

    for _name, _address in osqp_direct.ADDRESSES.items():
        _llvm.add_symbol(_PREFIX + _name, _address)

# OSQPInfo's fields, in bytes from its start, in the order the compiled code reads them
INFO_AT = np.array(
    [osqp_direct.INFO_OFFSETS[f] for f in ("status_val", "iter", "update_time", "solve_time", "polish_time")],
    dtype=np.int64,
)


def capacity_index(rows: int) -> int:
    """The workspace of ``rows`` rows among those a compiled call sees: 0 rows at 0, up to 1 at 1,
    up to 2 at 2, up to 4 at 3, ..."""
    return 0 if rows <= 0 else (rows - 1).bit_length() + 1


@njit(cache=True)
def _capacity_index(rows):
    if rows <= 0:
        return 0
    index, capacity = 1, 1
    while capacity < rows:
        capacity *= 2
        index += 1
    return index


@njit(cache=True)
def _py_min(a):
    """Python's min over a list of floats: the first one unless a later one is smaller."""
    m = a[0]
    for i in range(1, a.shape[0]):
        if a[i] < m:
            m = a[i]
    return m


@njit(cache=True)
def _py_max(a):
    m = a[0]
    for i in range(1, a.shape[0]):
        if a[i] > m:
            m = a[i]
    return m


@njit(cache=True)
def _np_min(a):
    """ndarray.min: NaN if any entry is NaN."""
    m = a[0]
    for i in range(a.shape[0]):
        if a[i] != a[i]:
            return a[i]
        if a[i] < m:
            m = a[i]
    return m


@njit(cache=True)
def _np_max(a):
    m = a[0]
    for i in range(a.shape[0]):
        if a[i] != a[i]:
            return a[i]
        if a[i] > m:
            m = a[i]
    return m


@intrinsic
def _float_pointer(typingctx, address):
    """The address (an integer) as a float64 pointer, for numba.carray."""
    pointer = types.CPointer(types.float64)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(pointer))

    return pointer(types.intp), codegen


@intrinsic
def _int_pointer(typingctx, address):
    pointer = types.CPointer(types.int32)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(pointer))

    return pointer(types.intp), codegen


# a workspace's row of the table a compiled call gets (Allocator._compiled_table)
SOLVER, Q, L, U, PX, AX, N_PX, N_AX, ZERO, X, INFO, ROWS, COLUMNS = range(13)


@njit(cache=True)
def _solve_once(lin, boxes, u0, shift, rate, limits, table, info_at, inf):
    """Allocator._solve_linearised: (finite, status_val, iterations, seconds, du)."""
    S, P_upper, q_x, cx, lower, norms = lin
    low, high, worst, weight = boxes
    k, f_min, f_max = limits
    K = S.shape[0]
    raised, binding = kernels.binding_rows(worst, lower, shift, norms)
    p = table[_capacity_index(binding.shape[0])]
    rows, nv = p[ROWS], K + 1
    Ax = numba.carray(_float_pointer(p[AX]), p[N_AX])
    ls = numba.carray(_float_pointer(p[L]), nv + rows)
    coefficients = Ax[: K * (rows + 1)].reshape((K, rows + 1))[:, 1:].T  # _Workspace.coefficients
    kernels.fill_workspace(
        numba.carray(_float_pointer(p[PX]), p[N_PX]),
        numba.carray(_float_pointer(p[Q]), nv),
        ls,
        numba.carray(_float_pointer(p[U]), nv + rows),
        coefficients,
        ls[nv:],
        P_upper, q_x, weight, low, high, cx, raised, binding, inf,
    )  # fmt: skip
    solver = p[SOLVER]
    _update_vec(solver, p[Q], p[L], p[U])
    _update_mat(solver, p[PX], 0, np.int32(p[N_PX]), p[AX], 0, np.int32(p[N_AX]))
    _warm_start(solver, p[ZERO], 0)
    _osqp_solve(solver)
    status_val = numba.carray(_int_pointer(p[INFO] + info_at[0]), 1)[0]
    iterations = numba.carray(_int_pointer(p[INFO] + info_at[1]), 1)[0]
    update_time = numba.carray(_float_pointer(p[INFO] + info_at[2]), 1)[0]
    solve_time = numba.carray(_float_pointer(p[INFO] + info_at[3]), 1)[0]
    polish_time = numba.carray(_float_pointer(p[INFO] + info_at[4]), 1)[0]
    x = numba.carray(_float_pointer(p[X]), nv)
    du, finite = kernels.clip_step(x, S, rate, u0, k, f_min, f_max)
    return finite, status_val, iterations, update_time + solve_time + polish_time, du


@njit(cache=True)
def _corrected(lin, boxes, u0, rate, limits, exact, passes, relaxed_tolerance, first_miss_ratio, table, info_at, inf):
    """The inner function ``corrected`` of Allocator.solve, braking rows, not resumed:
    (finite, status_val, du, residual, b1, iterations, seconds, shift, last_miss, more)."""
    S, _, _, cx, lower, norms = lin
    thrust_gain, b0, row_lower, lx, ly = exact
    n, K = cx.shape[0], S.shape[0]
    shift = np.zeros(n)
    last_miss = 0.0
    more = True
    iterations, seconds = 0, 0.0
    status_val = 0
    du = np.zeros(K)
    residual = np.zeros(n)
    b1 = np.zeros(3)
    difference = np.empty(3)
    at_step = np.empty(n)
    scaled = np.empty(K)
    for _ in range(passes):
        finite, status_val, it, tm, du = _solve_once(lin, boxes, u0, shift, rate, limits, table, info_at, inf)
        if not finite:
            return False, status_val, du, residual, b1, iterations, seconds, shift, last_miss, more
        iterations += it
        seconds += tm
        b1 = kernels.thrust(u0 + du, lx, ly, False)[0]
        for i in range(3):
            difference[i] = b1[i] - b0[i]
        residual = np.empty(n)
        blas.matvec(thrust_gain, difference, residual)
        for i in range(n):
            residual[i] = residual[i] - row_lower[i]
        if _py_min(residual) >= 0.0:
            break
        miss = np.empty(n)
        for i in range(n):
            m = -residual[i]
            miss[i] = m if (m > 0.0 or m != m) else 0.0  # np.maximum(m, 0.0)
        ratios = np.empty(n)
        for i in range(n):
            ratios[i] = miss[i] / norms[i]
        worst = _py_max(ratios)
        if worst <= 0.1 * relaxed_tolerance:
            break
        for i in range(K):
            scaled[i] = du[i] / S[i]
        blas.matvec(cx, scaled, at_step)
        for i in range(n):
            at_step[i] = at_step[i] - lower[i] - shift[i] / norms[i]
        if _py_min(at_step) < -relaxed_tolerance:
            more = False
            break
        if last_miss > 0.0:
            ratio = worst / last_miss
            ratio = 0.5 if 0.5 < ratio else ratio  # min(ratio, 0.5)
        else:
            ratio = first_miss_ratio
        last_miss = worst
        factor = (1.0 + 1e-3) / (1.0 - ratio)
        for i in range(n):
            shift[i] += miss[i] * factor + 1e-9
    return True, status_val, du, residual, b1, iterations, seconds, shift, last_miss, more


@njit(cache=True)
def tail(
    lin, first_boxes, box_terms, u0, b0, B0, tau_d, rate, limits, exact, alone, objective, settings, table, info_at, inf
):
    """Allocator.solve with braking rows from the first solve to the end of the trust region.

    Returns (finite, status_val, du, residual, iterations, seconds, shift, last_miss, more): the
    command's step and its exact rows' residual, and where the first call's corrections stopped
    (its raised bounds, its last miss, whether raising them further could help). ``finite`` False:
    the first solve gave no finite iterate (the caller holds u0)."""
    S, _, _, cx, _, norms = lin
    q_norm, P_square = box_terms
    k, f_min, f_max = limits
    Q, R_abs, R_rel = objective
    passes, relaxed_tolerance, first_miss_ratio, slack_floor, slack_margin = settings
    finite, status_val, du, residual, b1, iterations, seconds, shift, last_miss, more = _corrected(
        lin, first_boxes, u0, rate, limits, exact, passes, relaxed_tolerance, first_miss_ratio, table, info_at, inf
    )
    if not finite:
        return False, status_val, du, residual, iterations, seconds, shift, last_miss, more
    n = residual.shape[0]
    misses = _py_min(residual) < 0.0
    evasion_missed = False
    if misses:
        for i in range(n):
            if alone[i] and residual[i] < 0.0:
                evasion_missed = True
    misses = misses and not evasion_missed
    hold = kernels.exact_objective(u0, b0, tau_d, u0, False, Q, R_abs, R_rel)
    taken = kernels.exact_objective(u0, b1, tau_d, du, True, Q, R_abs, R_rel)
    shrink = taken > hold and not misses
    if shrink and not evasion_missed:
        linear = np.empty(3)
        blas.matvec(B0, du, linear)
        for i in range(3):
            linear[i] = b0[i] + linear[i]
        predicted = kernels.exact_objective(u0, linear, tau_d, du, True, Q, R_abs, R_rel)
        shrink = taken - predicted > 0.5 * (taken - hold)
    smaller_rate = rate
    for _ in range(2 if shrink else 0):
        if taken <= hold:
            break
        smaller_rate = smaller_rate.copy()
        for i in range(k, smaller_rate.shape[0]):
            smaller_rate[i] *= 0.5
        low, high, worst, weight = kernels.boxes(
            S, u0[:k], smaller_rate, k, f_min, f_max, cx, q_norm, P_square, slack_floor, slack_margin
        )
        ok, sv, du2, res2, b2, it2, tm2, _s, _l, _m = _corrected(
            lin, (low, high, worst, weight), u0, smaller_rate, limits, exact, passes, relaxed_tolerance,
            first_miss_ratio, table, info_at, inf,
        )  # fmt: skip
        iterations += it2
        seconds += tm2
        if not ok:
            break
        value = kernels.exact_objective(u0, b2, tau_d, du2, True, Q, R_abs, R_rel)
        meets = _np_min(res2) >= 0.0
        if not meets and _np_min(residual) < 0.0:
            smaller_miss, miss = -res2 / norms, -residual / norms
            meets = _np_max(smaller_miss) <= _np_max(miss)
        if meets and value < taken:
            status_val, du, residual = sv, du2, res2
            taken = value
    return True, status_val, du, residual, iterations, seconds, shift, last_miss, more


# what braking_tick says of a tick
INVALID_INPUT, FAILED, BACKUP, DONE = 0, 1, 2, 3


@njit(cache=True)
def braking_tick(front, alone, objective, settings, table, info_at, inf, active_tolerance):
    """A whole allocation with braking rows and no fixed disks (Allocator.solve), but for the
    backup manoeuvre: kernels.braking_front with ``front`` (its arguments, in order; it fills
    their buffers), the rows' thrust gain, :func:`tail`, the check of the rows the step misses,
    and kernels.finish.

    Returns (what, status_val, du, residual, iterations, seconds, shift, last_miss, more, u,
    active, slack, worst, h, q_norm, P_square, weight). ``what``: INVALID_INPUT (a non-finite
    input; nothing else is set), FAILED (no finite iterate: h, iterations and seconds are set),
    BACKUP (no command meets every braking row: the caller takes it from the step, whose residual
    is here before normalising, and where the corrections stopped), DONE (u, active, slack and
    worst are kernels.finish's)."""
    tau_d, lx, ly, f_min, f_max, rate, k = front[1], front[4], front[5], front[6], front[7], front[25], front[26]
    Q, R_abs, R_rel = objective
    relaxed_tolerance = settings[1]
    finite, h, q_norm, P_square, weight = kernels.braking_front(*front)
    empty = np.zeros(0)
    flags = np.zeros(0, dtype=np.bool_)
    if not finite:
        return INVALID_INPUT, 0, empty, empty, 0, 0.0, empty, 0.0, False, empty, flags, empty, 0.0, h, 0.0, 0.0, 0.0
    u0, b0, B0, RM, S, P_upper, q, low, high = front[29]
    _, row_lower, _, _, k_acc, cx, cx_lower, norms, worst = front[30]
    thrust_gain = np.empty((k_acc.shape[0], 3))
    blas.matmul(k_acc, RM, thrust_gain)
    finite, status_val, du, residual, iterations, seconds, shift, last_miss, more = tail(
        (S, P_upper, q, cx, cx_lower, norms), (low, high, worst, weight), (q_norm, P_square), u0, b0, B0, tau_d,
        rate, (k, f_min, f_max), (thrust_gain, b0, row_lower, lx, ly), alone, (Q, R_abs, R_rel), settings, table,
        info_at, inf,
    )  # fmt: skip
    normalised = residual / norms
    what = DONE if finite else FAILED
    if finite:
        missed, missed_alone = False, False
        for i in range(residual.shape[0]):
            if -normalised[i] > relaxed_tolerance:
                missed = True
                missed_alone = missed_alone or alone[i]
        if missed and not missed_alone:
            what = BACKUP
    if what != DONE:
        stopped = (what, status_val, du, residual, iterations, seconds, shift, last_miss, more)
        return (*stopped, empty, flags, empty, 0.0, h, q_norm, P_square, weight)
    u, active, slack, worst_shortfall = kernels.finish(u0, du, k, normalised, norms, active_tolerance)
    return (
        DONE,
        status_val,
        du,
        normalised,
        iterations,
        seconds,
        shift,
        last_miss,
        more,
        u,
        active,
        slack,
        worst_shortfall,
        h,
        q_norm,
        P_square,
        weight,
    )


@njit(cache=True)
def paper_tick(front, rows, constants, table, info_at, inf, active_tolerance):
    """A whole allocation with the paper's rows or their shares (Allocator.solve without braking
    rows, with at least one row): kernels.prepare, own_acceleration, paper_rows, linearise and
    boxes, the one QP, the rows at the clipped step, and kernels.finish.

    ``front``: (u0, tau_d, x, peers, lx, ly, f_min, f_max, M_inv, hydro); ``rows``: (share,
    has_share, ages, has_ages, accel_bound, d_min, k_v, gamma); ``constants``: (Q, R, R_abs,
    curvature_floor, scale, p_flat, rate, k, slack_floor, slack_margin).
    Returns (what, status_val, du, iterations, seconds, u0 clamped, u, active, slack, worst, h):
    ``what`` INVALID_INPUT (a non-finite input; nothing else is set), FAILED (no finite iterate:
    u0 and h are set) or DONE."""
    u_in, tau_d, x, peers, lx, ly, f_min, f_max, M_inv, hydro = front
    share, has_share, ages, has_ages, accel_bound, d_min, k_v, gamma = rows
    Q, R, R_abs, curvature_floor, scale, p_flat, rate, k, slack_floor, slack_margin = constants
    empty = np.zeros(0)
    flags = np.zeros(0, dtype=np.bool_)
    finite, u0, b0, B0, own_vel = kernels.prepare(u_in, tau_d, x, peers, np.zeros((0, 3)), lx, ly, f_min, f_max)
    if not finite:
        return INVALID_INPUT, 0, empty, 0, 0.0, u0, empty, flags, empty, 0.0, empty
    free, gain, _ = kernels.own_acceleration(x[2], x[3], x[4], x[5], M_inv, b0, hydro, B0)
    h, _, row_lower, _, coefficients, _ = kernels.paper_rows(
        x[0], x[1], own_vel[0], own_vel[1], free, gain, peers, share, has_share, ages, has_ages, accel_bound,
        d_min, k_v, gamma,
    )  # fmt: skip
    n = row_lower.shape[0]
    S, P, q, q_norm, P_square, cx, cx_lower, norms = kernels.linearise(
        B0, b0, tau_d, u0, Q, R, R_abs, curvature_floor, scale, coefficients, row_lower, np.ones(n)
    )
    P_flat = P.ravel()
    P_upper = np.empty(p_flat.shape[0])
    for i in range(p_flat.shape[0]):  # P.take(p_flat)
        P_upper[i] = P_flat[p_flat[i]]
    low, high, worst, weight = kernels.boxes(
        S, u0[:k], rate, k, f_min, f_max, cx, q_norm, P_square, slack_floor, slack_margin
    )
    finite, status_val, iterations, seconds, du = _solve_once(
        (S, P_upper, q, cx, cx_lower, norms), (low, high, worst, weight), u0, np.zeros(n), rate, (k, f_min, f_max),
        table, info_at, inf,
    )  # fmt: skip
    if not finite:
        return FAILED, status_val, du, 0, 0.0, u0, empty, flags, empty, 0.0, h
    # judge the command actually returned (clipped), not the solver's slack variable
    K = S.shape[0]
    scaled = np.empty(K)
    for i in range(K):
        scaled[i] = du[i] / S[i]
    residual = np.empty(n)
    blas.matvec(cx, scaled, residual)
    for i in range(n):
        residual[i] = residual[i] - cx_lower[i]
    u, active, slack, worst_shortfall = kernels.finish(u0, du, k, residual, norms, active_tolerance)
    return DONE, status_val, du, iterations, seconds, u0, u, active, slack, worst_shortfall, h


def _products_agree() -> bool:
    """numpy's products as the compiled tail computes them, on both hulls' shapes, to the bit."""
    shapes = [(m, 3) for m in range(1, 10)] + [(m, K) for K in (4, 12) for m in (1, 2, 3, 5, 8)]
    shapes += [(3, 4), (3, 12)]
    return blas.agrees_with_numpy(shapes, trials=50, matrices=[(m, 2, 3) for m in range(1, 10)])


AVAILABLE = _LINKED and _products_agree()
