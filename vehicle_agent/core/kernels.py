"""Compiled per-tick arithmetic of the controller and its allocation (numba, pure, no I/O).

A vessel's tick is many small computations on arrays of a few entries: its rows against its
neighbours, the QP's objective in scaled units, the boxes, the thrust map, the PID. Written
with numpy, each is a chain of calls that each cost a microsecond whatever the size; written
as loops and compiled, the same arithmetic takes a fraction of that (docs/design.md, "Why the
tick's arithmetic is compiled"). Each kernel has a readable reference that the tests hold it
to: braking.py's row functions, and numpy forms in tests/test_kernels.py and
tests/test_row_loops.py. The kernels evaluate the same formulas but sum in their own order, so
they agree with the references to rounding (1e-12 relative in the tests), not to the bit;
docs/results.md "A compiled per-tick core" says what that does to a run's outcome.

Compiled functions are cached on disk beside this file (numba's ``cache=True``): the first
process on a machine compiles them (a few seconds), every later one loads them. Setting
``NUMBA_DISABLE_JIT=1`` runs them as plain Python, for a debugger.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from vessel_models.model import hydrodynamic_coefficients

_MIN_SEPARATION_M = 1e-9  # as braking.py: below this the direction of a pair is taken as north


@njit(cache=True)
def thrust(u, lx, ly, jacobian):
    """b(u) of eq. (26) and B(u) = db/du of eq. (6) (vessel_models.model.thrust_map_and_jacobian;
    only B's force columns unless ``jacobian``): thruster i's unit direction
    [cos a_i, sin a_i, Lx_i sin a_i - Ly_i cos a_i] is B's column i, f_i times its derivative
    in a_i column k + i, and b sums f_i times the directions in thruster order (both maps alike)."""
    k = lx.shape[0]
    B = np.zeros((3, 2 * k))
    b = np.zeros(3)
    for i in range(k):
        f, c, s = u[i], math.cos(u[k + i]), math.sin(u[k + i])
        moment = lx[i] * s - ly[i] * c
        B[0, i], B[1, i], B[2, i] = c, s, moment
        b[0] += f * c
        b[1] += f * s
        b[2] += f * moment
        if jacobian:
            B[0, k + i], B[1, k + i], B[2, k + i] = -f * s, f * c, f * (lx[i] * c + ly[i] * s)
    return b, B


@njit(cache=True)
def _staleness_margin(accel_bound, k_v, tau, rel_speed, d_safe):
    """barrier.staleness_margin of one row: how far h may be off for information ``tau`` old (>= 0),
    with the row's sensitivity ``k_v`` to the range rate."""
    half_sq = 0.5 * tau * tau
    return accel_bound * (half_sq + k_v * (tau + half_sq * rel_speed / d_safe))


@njit(cache=True)
def _row_arrays(n, K):
    """The outputs of a row kernel for n rows over K inputs: h, h_dot_free, lower, distance (n,),
    coefficients (n, K) and k_v n (n, 2)."""
    return np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty((n, K)), np.empty((n, 2))


@njit(cache=True)
def paper_rows(
    own_n, own_e, vx, vy, free, gain, peers, share, has_share, ages, has_ages, accel_bound, d_min, k_v, gamma
):
    """The rows of eq. (22b) for every peer (barrier.barrier_constraint_rows): h = d - d_min +
    k_v d_dot (d_min widened by the staleness margin for ``ages`` when ``has_ages`` and
    ``accel_bound`` > 0), h_dot = d_dot + k_v (tangential + n . (own acceleration)), and the
    bound -gamma h - h_dot_free, or with ``share`` share (-gamma h - motion) - own_free.

    Returns h, h_dot_free, lower, distance (n,), coefficients (n, K) and k_v n (n, 2)."""
    n, K = peers.shape[0], gain.shape[1]
    h, h_dot_free, lower, distance, coefficients, k = _row_arrays(n, K)
    for i in range(n):
        px, py = own_n - peers[i, 0], own_e - peers[i, 1]
        qx, qy = vx - peers[i, 2], vy - peers[i, 3]
        d = math.hypot(px, py)
        d_safe = max(d, _MIN_SEPARATION_M)
        if d < _MIN_SEPARATION_M:  # on top of each other: along the relative velocity, or north
            speed = math.hypot(qx, qy)
            nx, ny = (qx / speed, qy / speed) if speed > 0 else (1.0, 0.0)
        else:
            nx, ny = px / d_safe, py / d_safe
        d_dot = nx * qx + ny * qy
        tangential = (qx * qx + qy * qy - d_dot * d_dot) / d_safe
        floor = d_min
        if has_ages and accel_bound > 0:
            floor = d_min + _staleness_margin(accel_bound, k_v, max(ages[i], 0.0), math.hypot(qx, qy), d_safe)
        hi = d - floor + k_v * d_dot
        motion = d_dot + k_v * tangential
        own_free = k_v * (nx * free[0] + ny * free[1])
        h[i] = hi
        h_dot_free[i] = motion + own_free
        if has_share:
            lower[i] = share[i] * (-gamma * hi - motion) - own_free
        else:
            lower[i] = -gamma * hi - (motion + own_free)
        distance[i] = d
        k[i, 0], k[i, 1] = k_v * nx, k_v * ny
        for j in range(K):
            coefficients[i, j] = k_v * (nx * gain[0, j] + ny * gain[1, j])
    return h, h_dot_free, lower, distance, coefficients, k


@njit(cache=True)
def braking_rows(
    own_n,
    own_e,
    vx,
    vy,
    free,
    gain,
    peers,
    share,
    ages,
    has_ages,
    accel_bound,
    env,
    d_min,
    gamma,
    evasion_rate,
):
    """The rows a vessel with braking rows puts in its QP for each neighbour (braking.py).

    ``peers`` (n, 4) north, east, v_north, v_east; ``share`` (n,): a neighbour with share >= 1
    gets the evasion row (evasion_constraint_rows), the others the braking row with that share
    (braking_constraint_rows). ``ages`` (n,) is read when ``has_ages``. ``env`` is
    :func:`envelope_constants`. The own acceleration is ``free + gain @ du``.

    Returns h, h_dot_free, lower, distance (n,), coefficients (n, K) and the acceleration
    coefficients k (n, 2), as BarrierRows holds them.
    """
    a_b, T0, decay, a_r, load, eps, linear0, at_rest0, a_e, pursuit, c_ev = (
        env[0],
        env[1],
        env[2],
        env[3],
        env[4],
        env[5],
        env[6],
        env[7],
        env[8],
        env[9],
        env[10],
    )
    coast = T0 - decay
    n, K = peers.shape[0], gain.shape[1]
    h, h_dot_free, lower, distance, coefficients, k = _row_arrays(n, K)
    # the own envelope (no extra reaction) and its gains
    s0 = math.hypot(vx, vy)
    s0_eps = math.hypot(s0, eps)
    kappa0 = T0 / 2 + s0 / (4 * a_b)
    radius0 = s0_eps * linear0 + s0 * s0 / (4 * a_b) + at_rest0
    cn, ce = own_n + vx * kappa0, own_e + vy * kappa0
    along_scale = 4 * a_b * max(s0, _MIN_SEPARATION_M)
    rg = linear0 / s0_eps + 1 / (2 * a_b)
    rgx, rgy = rg * vx, rg * vy
    for i in range(n):
        pn, pe, vn, ve = peers[i, 0], peers[i, 1], peers[i, 2], peers[i, 3]
        extra = max(ages[i], 0.0) if has_ages else 0.0
        distance[i] = math.hypot(own_n - pn, own_e - pe)
        if share[i] >= 1.0:
            # evasion row: get away along the line of sight (braking.evasion_constraint_rows)
            px, py = own_n - pn, own_e - pe
            qx, qy = vx - vn, vy - ve
            d = math.hypot(px, py)
            d_safe = max(d, _MIN_SEPARATION_M)
            if d < _MIN_SEPARATION_M:
                nx, ny = 1.0, 0.0
            else:
                nx, ny = px / d_safe, py / d_safe
            d_dot = nx * qx + ny * qy
            tangential = (qx * qx + qy * qy - d_dot * d_dot) / d_safe
            closing = d_dot < 0.0
            X = d - d_min - a_r * T0 * T0 / 2 + (T0 * d_dot if closing else 0.0)
            root = math.sqrt(max(2 * a_e * X + c_ev * c_ev, 1e-6 * c_ev * c_ev))
            hi = root - c_ev + d_dot - a_r * T0
            rho = a_e / root
            kap = 1.0 + (rho * T0 if closing else 0.0)
            motion = rho * d_dot + kap * tangential
            reserve = (load + pursuit) * kap
            if has_ages and accel_bound > 0:
                # barrier.staleness_margin with this row's sensitivities
                hi -= rho * _staleness_margin(accel_bound, kap / rho, extra, math.hypot(qx, qy), d_safe)
            kx, ky = kap * nx, kap * ny
            own_free = kx * free[0] + ky * free[1]
            h[i] = hi
            lower[i] = -evasion_rate * hi - motion - own_free + reserve
            h_dot_free[i] = motion + own_free
        else:
            # braking row: keep the two envelopes apart (braking.braking_constraint_rows)
            s = math.hypot(vn, ve)
            s_eps = math.hypot(s, eps)
            if has_ages:
                T = T0 + extra
                dv = a_r * (decay + extra) + load * coast
                lin = T / 2 + dv / a_b
                dec = decay + extra
                at_rest = a_r * dec * dec / 2 + a_r * dec * coast + load * coast * coast / 2 + dv * dv / (2 * a_b)
                pn, pe = pn - vn * extra, pe - ve * extra  # back to where the peer was when it said so
            else:
                T, lin, at_rest = T0, linear0, at_rest0
            kappa = T / 2 + s / (4 * a_b)
            dn = cn - (pn + vn * kappa)
            de = ce - (pe + ve * kappa)
            r = s_eps * lin + s * s / (4 * a_b) + at_rest
            gap = math.hypot(dn, de)
            hi = gap - radius0 - r - d_min
            if gap < _MIN_SEPARATION_M:
                ex, ey = 1.0, 0.0
            else:
                ex, ey = dn / gap, de / gap
            own_motion = ex * vx + ey * vy
            along = own_motion / along_scale
            kx = kappa0 * ex + along * vx - rgx
            ky = kappa0 * ey + along * vy - rgy
            reserve = load * math.hypot(kx, ky)
            own_free = kx * free[0] + ky * free[1]
            h[i] = hi
            lower[i] = share[i] * (-gamma * hi) - own_motion - own_free + reserve
            h_dot_free[i] = own_motion + own_free
        k[i, 0], k[i, 1] = kx, ky
        for j in range(K):
            coefficients[i, j] = kx * gain[0, j] + ky * gain[1, j]
    return h, h_dot_free, lower, distance, coefficients, k


def envelope_constants(env) -> np.ndarray:
    """A BrakingEnvelope's numbers as :func:`braking_rows` reads them."""
    from .braking import evasion_smoothing_m_s

    linear0, at_rest0 = env.current_spreads
    return np.array(
        (
            env.decel_m_s2,
            env.reaction_s,
            env.decay_s,
            env.reaction_accel_m_s2,
            env.load_accel_m_s2,
            env.speed_smoothing_m_s,
            linear0,
            at_rest0,
            env.evasion_m_s2,
            env.pursuit_accel_m_s2,
            evasion_smoothing_m_s(env),
        )
    )


def hydro_constants(model) -> np.ndarray:
    """A VesselModel's m11, m22, m23 and damping coefficients as :func:`control_terms` reads them."""
    return np.array(hydrodynamic_coefficients(model), dtype=float)


@njit(cache=True)
def linearise(B, b_lin, tau_d, u0, Q, R, R_abs, curvature_floor, scale, coefficients, row_lower, priority):
    """The QP's objective and rows in scaled units (Allocator._linearise, _variable_scale,
    _normalised): with b(u0 + du) = b_lin + B du and du = S x,

        H = B' Q B + diag(R),  g = B' Q (b_lin - tau_d) + R_abs u0,  S_i = 1 / sqrt(2 c max(H_ii, floor_i))
        P = 2 c S H S,  q = 2 c S g;  row j: (coefficients_j S) / |.| * priority_j, bound / |.| * priority_j

    S is the Jacobi scaling of H, recomputed every tick: an azimuth's curvature f_i^2 |.|_Q +
    r_rel swings by orders of magnitude with its thrust, and a fixed scale leaves ADMM crawling
    along the flat or stiff azimuth directions; the floor keeps the basic problem (r_rel = 0)
    finite at f = 0. Each row is scaled to unit length, or to length P for a row of ``priority``
    P, so that the one shared slack relaxes it P times less (``norms`` is divided by P, so a
    shortfall in these units stays residual / norms). A row with no authority (length below
    1e-12) keeps its bound unscaled.

    ``priority`` (n,) (all 1: none). Returns S, P (K, K), q, |q|, |P|_F^2, cx (n, K), lower (n,),
    norms (n,).
    """
    K = B.shape[1]
    n = coefficients.shape[0]
    H = np.empty((K, K))
    err0, err1, err2 = b_lin[0] - tau_d[0], b_lin[1] - tau_d[1], b_lin[2] - tau_d[2]
    g = np.empty(K)
    for i in range(K):
        qb0, qb1, qb2 = Q[0] * B[0, i], Q[1] * B[1, i], Q[2] * B[2, i]
        for j in range(i, K):
            v = qb0 * B[0, j] + qb1 * B[1, j] + qb2 * B[2, j]
            H[i, j] = v
            H[j, i] = v
        H[i, i] += R[i]
        g[i] = qb0 * err0 + qb1 * err1 + qb2 * err2 + R_abs[i] * u0[i]
    S = np.empty(K)
    for i in range(K):
        S[i] = 1.0 / math.sqrt(2.0 * scale * max(H[i, i], curvature_floor[i]))
    P = np.empty((K, K))
    q = np.empty(K)
    two_c = 2.0 * scale
    q_square = P_square = 0.0
    for i in range(K):
        for j in range(K):
            v = two_c * (S[i] * H[i, j] * S[j])
            P[i, j] = v
            P_square += v * v
        q[i] = two_c * S[i] * g[i]
        q_square += q[i] * q[i]
    cx = np.empty((n, K))
    lower = np.empty(n)
    norms = np.empty(n)
    for r in range(n):
        total = 0.0
        for j in range(K):
            v = coefficients[r, j] * S[j]
            cx[r, j] = v
            total += v * v
        norm = math.sqrt(total)
        if norm <= 1e-12:
            norm = 1.0
        norm = norm / priority[r]
        for j in range(K):
            cx[r, j] /= norm
        lower[r] = row_lower[r] / norm
        norms[r] = norm
    return S, P, q, math.sqrt(q_square), P_square, cx, lower, norms


@njit(cache=True)
def boxes(S, f0, rate, k, f_min, f_max, cx, q_norm, P_square, slack_floor, slack_margin):
    """The boxes (22c), (22d) in scaled units, each row's least value over them, and the slack's
    weight (Allocator._boxes): low, high (K,), worst (n,), weight."""
    K = S.shape[0]
    low = np.empty(K)
    high = np.empty(K)
    reach = 0.0
    for i in range(K):
        if i < k:
            lo = max(-rate[i], f_min - f0[i]) / S[i]
            hi = min(rate[i], f_max - f0[i]) / S[i]
        else:
            lo = -rate[i] / S[i]
            hi = rate[i] / S[i]
        low[i], high[i] = lo, hi
        m = max(-lo, hi)
        reach += m * m
    n = cx.shape[0]
    worst = np.empty(n)
    for r in range(n):
        total = 0.0
        for j in range(K):
            total += min(cx[r, j] * low[j], cx[r, j] * high[j])
        worst[r] = total
    bound = q_norm + math.sqrt(P_square * reach)
    return low, high, worst, max(slack_floor, slack_margin * bound)


@njit(cache=True)
def deadlock_terms(accel, range_m, d_min, clearance_d_min, yield_accel, own_n, own_e, c, s, peers, to_goal):
    """deadlock.deadlock_terms once it is enabled, for course (cos, sin) = (c, s): the bias (2,),
    its weight, the unit vectors to the neighbours ahead within range (m, 2) and the push (2,)
    away from those within ``clearance_d_min`` d_min (0: no clearance)."""
    n = peers.shape[0]
    bias = np.zeros(2)
    push = np.zeros(2)
    d = np.empty(n)
    near = np.zeros(n, dtype=np.bool_)
    closest = math.inf
    count = 0
    for i in range(n):
        x, y = peers[i, 0] - own_n, peers[i, 1] - own_e
        d[i] = math.hypot(x, y)
        if d[i] < range_m and x * c + y * s > 0.0:
            near[i] = True
            closest = min(closest, d[i])
            if d[i] > 0:
                count += 1
    if closest == math.inf:  # none within range and ahead of the beam
        return bias, 0.0, np.zeros((0, 2)), push
    span = max(range_m - d_min, 1e-9)
    fade = min(1.0, to_goal / d_min)
    weight = min(1.0, (range_m - closest) / span) * fade
    bias[0], bias[1] = weight * accel * -s, weight * accel * c
    directions = np.empty((count, 2))
    m = 0
    for i in range(n):
        if near[i] and d[i] > 0:
            directions[m, 0] = (peers[i, 0] - own_n) / d[i]
            directions[m, 1] = (peers[i, 1] - own_e) / d[i]
            if clearance_d_min > 0.0:
                clearance, scale = clearance_d_min * d_min, (clearance_d_min - 1) * d_min
                close = min(max((clearance - d[i]) / scale, 0.0), 1.0)
                # backing away; and the bias's component towards this one taken out, in proportion
                toward = directions[m, 0] * bias[0] + directions[m, 1] * bias[1]
                back = 2.0 * yield_accel * fade * close + close * max(toward, 0.0)
                push[0] -= back * directions[m, 0]
                push[1] -= back * directions[m, 1]
            m += 1
    return bias, weight, directions, push


@njit(cache=True)
def own_acceleration(yaw, u, v, r, M_inv, b0, hydro, B0):
    """barrier.own_acceleration: p_ddot = free + gain @ du with RM = R2(yaw) M^-1[:2],
    free = RM (b0 - hydro) + R2 [-r v, r u], gain = RM B0. Returns free (2,), gain (2, K), RM (2, 3)."""
    c, s = math.cos(yaw), math.sin(yaw)
    RM = np.empty((2, 3))
    for j in range(3):
        RM[0, j] = c * M_inv[0, j] - s * M_inv[1, j]
        RM[1, j] = s * M_inv[0, j] + c * M_inv[1, j]
    free = np.empty(2)
    K = B0.shape[1]
    gain = np.empty((2, K))
    for i in range(2):
        total = 0.0
        for j in range(3):
            total += RM[i, j] * (b0[j] - hydro[j])
        free[i] = total
        for col in range(K):
            gain[i, col] = RM[i, 0] * B0[0, col] + RM[i, 1] * B0[1, col] + RM[i, 2] * B0[2, col]
    free[0] += -c * r * v - s * r * u
    free[1] += -s * r * v + c * r * u
    return free, gain, RM


@njit(cache=True)
def clip_step(x, S, rate, u0, k, f_min, f_max):
    """du = S x within the rate limits, then the thrusts (the first k inputs) within their limits
    (Allocator._solve_linearised). Returns du and whether every entry of x was finite."""
    K = S.shape[0]
    du = np.empty(K)
    for i in range(K):
        if not math.isfinite(x[i]):
            return du, False
        ui = u0[i]
        w = ui + min(max(S[i] * x[i], -rate[i]), rate[i])
        du[i] = (min(max(w, f_min), f_max) if i < k else w) - ui
    return du, True


@njit(cache=True)
def exact_objective(u0, b1, tau_d, du, with_du, Q, R_abs, R_rel):
    """(22a) or (24a) with the exact force b1 = b(u0 + du) (Allocator._exact_objective); without
    ``with_du`` the value of holding u0 (du ignored, no rate term)."""
    value = 0.0
    for i in range(3):
        e = b1[i] - tau_d[i]
        value += e * (Q[i] * e)
    for i in range(u0.shape[0]):
        ui = u0[i] + du[i] if with_du else u0[i]
        value += R_abs[i] * ui * ui
        if with_du:
            value += R_rel[i] * du[i] * du[i]
    return value


@njit(cache=True)
def binding_rows(worst, lower, shift, norms):
    """The rows' bounds raised by ``shift`` (in the units before normalising) and the indices of
    the rows that can bind: those whose least value over the box (``worst``) is below the bound."""
    n = lower.shape[0]
    raised = np.empty(n)
    count = 0
    for i in range(n):
        raised[i] = lower[i] + shift[i] / norms[i]
        if worst[i] < raised[i]:
            count += 1
    binding = np.empty(count, dtype=np.intp)
    m = 0
    for i in range(n):
        if worst[i] < raised[i]:
            binding[m] = i
            m += 1
    return raised, binding


@njit(cache=True)
def fill_workspace(
    Px, q, lower_bound, upper_bound, coefficients, row_lower, P_upper, q_x, weight, low, high, cx, raised, binding, inf
):
    """Write one QP into a workspace's arrays in place (Allocator._solve_linearised): P's upper
    triangle, the cost and the slack's weight, the boxes, and the binding rows (the workspace's
    other rows get zero coefficients and no lower bound)."""
    K = q_x.shape[0]
    for i in range(P_upper.shape[0]):
        Px[i] = P_upper[i]
    for i in range(K):
        q[i] = q_x[i]
        lower_bound[i] = low[i]
        upper_bound[i] = high[i]
    q[K] = weight
    nb = binding.shape[0]
    for r in range(coefficients.shape[0]):
        if r < nb:
            for j in range(K):
                coefficients[r, j] = cx[binding[r], j]
            row_lower[r] = raised[binding[r]]
        else:
            for j in range(K):
                coefficients[r, j] = 0.0
            row_lower[r] = -inf


@njit(cache=True)
def pid_force(eta, nu, eta_d, eta_d_dot, eta_d_ddot, integral, Kd, Kp, Ki, bias, limit, along, M, hydro):
    """control.nonlinear_pid: the NED acceleration demand a = eta_d_ddot - Kd (eta_dot -
    eta_d_dot) - Kp e - Ki z (yaw error wrapped), its horizontal part scaled down until its
    component along each row of ``along`` is at most ``limit``, plus ``bias``; then
    tau = M (R^T a - S(r) nu) + hydro."""
    yaw = eta[2]
    c, s = math.cos(yaw), math.sin(yaw)
    u, v, r = nu[0], nu[1], nu[2]
    eta_dot = (c * u - s * v, s * u + c * v, r)
    a = np.empty(3)
    for i in range(3):
        e = eta[i] - eta_d[i]
        if i == 2:
            e = (e + math.pi) % (2.0 * math.pi) - math.pi
        a[i] = eta_d_ddot[i] - Kd[i] * (eta_dot[i] - eta_d_dot[i]) - Kp[i] * e - Ki[i] * integral[i]
    toward = -math.inf
    for j in range(along.shape[0]):
        toward = max(toward, along[j, 0] * a[0] + along[j, 1] * a[1])
    if toward > limit:
        scale = limit / toward
        a[0] *= scale
        a[1] *= scale
    for i in range(3):
        a[i] += bias[i]
    nu_dot = (c * a[0] + s * a[1] + r * v, -s * a[0] + c * a[1] - r * u, a[2])
    tau = np.empty(3)
    for i in range(3):
        tau[i] = M[i, 0] * nu_dot[0] + M[i, 1] * nu_dot[1] + M[i, 2] * nu_dot[2] + hydro[i]
    return tau


@njit(cache=True)
def _wrap(angle):
    """vessel_models.model.wrap_angle: to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def control_terms(eta, nu, eta_d, eta_d_dot, goal, integral, dof, bounds, period, gains, bias, limit, along, M, hyd):
    """The controller's arithmetic of one tick around the allocation, in one call
    (VesselController.step): the hydrodynamic force at nu (vessel_models.model.hydrodynamic_force),
    the PID's tau_d (control.reference_acceleration, then pid_force), the reference filter's next
    state (control.reference_step) and the next integral (control.integral_step). Each is the
    float arithmetic of its Python form in the same order, so the results are the same to the bit.

    ``dof`` (3, 6): per DOF w^2, 2w, Phi00, Phi01, Phi10, Phi11 (ReferenceFilter._dof); ``bounds``
    (3,) the integral's; ``gains`` (3, 3) rows K_d, K_p, K_i; ``hyd`` (20,) the model's m11, m22,
    m23 and damping coefficients (hydro_constants). Returns one (15,) array: tau_d, hydro, the
    next eta_d and eta_d_dot, the next integral."""
    out = np.empty(15)
    u, v, r = nu[0], nu[1], nu[2]
    # (C(nu) + D(nu)) nu
    m11, m22, m23 = hyd[0], hyd[1], hyd[2]
    au, av, ar = abs(u), abs(v), abs(r)
    d11 = -hyd[3] - hyd[4] * au - hyd[5] * u * u
    d22 = -hyd[6] - hyd[7] * av - hyd[8] * ar - hyd[9] * v * v
    d23 = -hyd[10] - hyd[11] * av - hyd[12] * ar
    d32 = -hyd[13] - hyd[14] * av - hyd[15] * ar
    d33 = -hyd[16] - hyd[17] * av - hyd[18] * ar - hyd[19] * r * r
    c13 = -m22 * v - m23 * r
    c23 = m11 * u
    out[3] = c13 * r + d11 * u
    out[4] = c23 * r + d22 * v + d23 * r
    out[5] = -c13 * u - c23 * v + d32 * v + d33 * r
    # the reference's acceleration, its next state, and the next integral
    ddot = np.empty(3)
    for i in range(3):
        err = goal[i] - eta_d[i]
        if i == 2:
            err = _wrap(err)
        x, v0 = eta_d[i], eta_d_dot[i]
        ddot[i] = dof[i, 0] * err - dof[i, 1] * v0
        x0 = -err
        out[6 + i] = dof[i, 2] * x0 + dof[i, 3] * v0 + x + err
        out[9 + i] = dof[i, 4] * x0 + dof[i, 5] * v0
        e = eta[i] - eta_d[i]
        if i == 2:
            e = _wrap(e)
        out[12 + i] = min(max(integral[i] + period * e, -bounds[i]), bounds[i])
    out[8] = _wrap(out[8])
    hydro = out[3:6]
    Kd, Kp, Ki = gains[0], gains[1], gains[2]
    tau = pid_force(eta, nu, eta_d, eta_d_dot, ddot, integral, Kd, Kp, Ki, bias, limit, along, M, hydro)
    out[0], out[1], out[2] = tau[0], tau[1], tau[2]
    return out


@njit(cache=True)
def prepare(u0, tau_d, x, peers, disks, lx, ly, f_min, f_max):
    """What every allocation starts from (Allocator.solve): whether every input is finite (a sum
    of squares is finite exactly when every entry is, below 1e150), the previous input with its
    thrusts clamped to their limits, b and B there (vessel_models.model.thrust_map_and_jacobian)
    and the own NED velocity. A non-finite input returns the previous input as given."""
    total = 0.0
    for i in range(u0.shape[0]):
        total += u0[i] * u0[i]
    for i in range(tau_d.shape[0]):
        total += tau_d[i] * tau_d[i]
    for i in range(x.shape[0]):
        total += x[i] * x[i]
    for i in range(peers.shape[0]):
        for j in range(peers.shape[1]):
            total += peers[i, j] * peers[i, j]
    for i in range(disks.shape[0]):
        for j in range(disks.shape[1]):
            total += disks[i, j] * disks[i, j]
    K, k = u0.shape[0], lx.shape[0]
    if not math.isfinite(total):
        return False, u0, np.zeros(3), np.zeros((3, K)), np.zeros(2)
    u = u0.copy()
    for i in range(k):
        u[i] = min(max(u0[i], f_min), f_max)
    b, B = thrust(u, lx, ly, True)
    c, s = math.cos(x[2]), math.sin(x[2])
    vel = np.array((c * x[3] - s * x[4], s * x[3] + c * x[4]))
    return True, u, b, B, vel


@njit(cache=True)
def braking_front(
    u0,
    tau_d,
    x,
    peers,
    lx,
    ly,
    f_min,
    f_max,
    M_inv,
    hydro,
    share,
    ages,
    has_ages,
    accel_bound,
    env,
    d_min,
    gamma,
    evasion_rate,
    Q,
    R,
    R_abs,
    curvature_floor,
    scale,
    priority,
    p_flat,
    rate,
    k,
    slack_floor,
    slack_margin,
    buf,
    rows_buf,
):
    """The start of an allocation with braking rows and no fixed disks, in one call: prepare, the
    own acceleration, the braking and evasion rows, the QP's data in scaled units and the boxes of
    the full rate (Allocator.solve, in that order, each by the kernel of the same name, so the
    numbers are theirs to the bit). What the rest of the tick reads is written into buffers
    instead of returned: a returned array costs about a microsecond to hand back to Python.

    ``buf``: u0 clamped (K), b0 (3), B0 (3, K), RM (2, 3), S (K),
    P's upper triangle (K (K + 1) / 2), q (K), low (K), high (K), as a tuple of arrays;
    ``rows_buf``: h_dot_free, lower, distance (n), coefficients (n, K), k_v n (n, 2), cx (n, K),
    normalised lower (n), norms (n), worst (n). Returns whether every input was finite, h (n,),
    |q|, |P|_F^2 and the slack's weight. With a non-finite input nothing is written."""
    finite, u, b, B, vel = prepare(u0, tau_d, x, peers, np.zeros((0, 3)), lx, ly, f_min, f_max)
    if not finite:
        return False, np.zeros(0), 0.0, 0.0, 0.0
    u_o, b_o, B_o, RM_o, S_o, P_o, q_o, low_o, high_o = buf
    free, gain, RM = own_acceleration(x[2], x[3], x[4], x[5], M_inv, b, hydro, B)
    h, h_dot_free, lower, distance, coefficients, k_acc = braking_rows(
        x[0],
        x[1],
        vel[0],
        vel[1],
        free,
        gain,
        peers,
        share,
        ages,
        has_ages,
        accel_bound,
        env,
        d_min,
        gamma,
        evasion_rate,
    )
    S, P, q, q_norm, P_square, cx, cx_lower, norms = linearise(
        B, b, tau_d, u, Q, R, R_abs, curvature_floor, scale, coefficients, lower, priority
    )
    f0 = u[:k]
    low, high, worst, weight = boxes(S, f0, rate, k, f_min, f_max, cx, q_norm, P_square, slack_floor, slack_margin)
    u_o[:] = u
    b_o[:] = b
    B_o[:, :] = B
    RM_o[:, :] = RM
    S_o[:] = S
    P_flat = P.ravel()
    for i in range(p_flat.shape[0]):
        P_o[i] = P_flat[p_flat[i]]
    q_o[:] = q
    low_o[:] = low
    high_o[:] = high
    hdf_o, lower_o, dist_o, coef_o, kacc_o, cx_o, cxl_o, norms_o, worst_o = rows_buf
    hdf_o[:] = h_dot_free
    lower_o[:] = lower
    dist_o[:] = distance
    coef_o[:, :] = coefficients
    kacc_o[:, :] = k_acc
    cx_o[:, :] = cx
    cxl_o[:] = cx_lower
    norms_o[:] = norms
    worst_o[:] = worst
    return True, h, q_norm, P_square, weight


@njit(cache=True)
def finish(u0, du, k, residual, norms, active_tolerance):
    """The command and what the rows say of it (Allocator.solve): u = u0 + du with the azimuths
    (inputs k..) wrapped to [-pi, pi); for each row, from its residual in normalised units,
    whether it holds with equality (within ``active_tolerance``) and its shortfall in m/s.
    Returns u, active, slack and the largest normalised shortfall (0 without rows)."""
    u = u0 + du
    for i in range(k, u.shape[0]):
        u[i] = (u[i] + math.pi) % (2.0 * math.pi) - math.pi
    n = residual.shape[0]
    active = np.empty(n, dtype=np.bool_)
    slack = np.empty(n)
    worst = 0.0
    for i in range(n):
        shortfall = max(-residual[i], 0.0)
        worst = max(worst, shortfall)
        active[i] = residual[i] <= active_tolerance
        slack[i] = shortfall * norms[i]
    return u, active, slack, worst
