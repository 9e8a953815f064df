"""The ``braking`` barrier rows: keep every pair's braking envelopes apart (pure).

docs/design.md "Braking rows" has the derivation; the short version:

Envelope. A vessel at position p with velocity v (speed s) that starts its backup manoeuvre
now takes at most T (``reaction_s``) to bring its thrusters from whatever state they are in to
braking: for T_d (``thrust_decay_s``) its thrust winds down to zero, accelerating it by at most
a_r (``reaction_accel_m_s2``) in any direction; for the rest of T the azimuths finish turning
with no thrust and only the load (e_load) accelerates it; then it brakes along its velocity at
no less than a_b (``decel_m_s2``) until it stops. Every such trajectory stays inside the disk

    c = p + v (T/2 + s / (4 a_b))                         (the middle of the stopping line)
    R = s T/2 + s^2 / (4 a_b) + W(s),    W = e_p + (s + dv/2) dv / a_b

with dv = a_r T_d + e_load (T - T_d) the most the velocity can change before braking and
e_p = a_r T_d^2/2 + a_r T_d (T - T_d) + e_load (T - T_d)^2/2 the most the position can stray
from the line of constant velocity (half the nominal line p .. p + v (T + s / (2 a_b)),
widened by e_p, and by what dv can move the stopping point, (2 s + dv) dv / (2 a_b)). The
terms linear in s are smoothed at rest, see :func:`envelopes`. The disk depends only on p, v and the hull's constants,
so a vessel computes its neighbours' envelopes from what they publish, exactly as they do.

Barrier. h = |c_i - c_j| - R_i - R_j - d_min. h >= 0 says: if everyone started braking now,
no pair would come closer than d_min, whatever their thrusters were doing.

Rows. With e = (c_i - c_j) / |c_i - c_j|, h_dot = g_i + g_j where g_i = e . c_dot_i - R_dot_i
depends on vessel i's own acceleration a only (affine), and g_j on j's. Vessel i asks

    g_i(a) - |k_i| e_load  >=  share * (-gamma h)         [- e . v_j for an uncontrolled j]

with k_i = dg_i/da; e_load bounds the acceleration a steady external load adds that the model
does not predict. Braking along the own velocity at a_b makes g_i >= min(s, a_b T) + a_r T > 0
for *every* direction e at once, so one input meets every row of a vessel however many
neighbours it has; two controlled vessels with share 1/2 each add up to h_dot >= -gamma h. An
uncontrolled neighbour does not brake: :func:`braking_constraint_rows` can take its envelope
to translate at its velocity (share 1), but the allocation gives it an evasion row instead
(:func:`evasion_constraint_rows`: get away along the line of sight, feasible on its own).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from vessel_models.model import VesselModel, hydrodynamic_force

from .barrier import BarrierParams, BarrierRows, staleness_margin

_MIN_SEPARATION_M = 1e-9


@dataclass(frozen=True)
class BrakingEnvelope:
    """A hull's braking constants (docs/design.md "Braking rows"); see :func:`braking_envelope`."""

    decel_m_s2: float  # a_b: the deceleration the backup is guaranteed, after the load reserve
    reaction_s: float  # T: the longest time from any thruster state to braking
    reaction_accel_m_s2: float  # a_r: the largest acceleration while thrust winds down (thrust + load)
    load_accel_m_s2: float  # e_load: the unmodelled acceleration of a steady external load
    # T_d <= T: how long the thrust takes to wind down to zero; for the rest of T the thrusters
    # turn with no thrust and the hull coasts, accelerated by at most the load
    thrust_decay_s: float | None = None  # None: the whole of T (the cautious bound)
    # evasion rows (against a neighbour that avoids nobody): the acceleration the own vessel
    # plans to get away with, and the most it assumes of the other vessel towards it
    evasion_accel_m_s2: float | None = None  # None: decel_m_s2
    pursuit_accel_m_s2: float = 0.0

    @property
    def evasion_m_s2(self) -> float:
        """a_e - a_u: the relative acceleration an evasion is sure of (design.md "Evasion rows")."""
        own = self.decel_m_s2 if self.evasion_accel_m_s2 is None else self.evasion_accel_m_s2
        return own - self.pursuit_accel_m_s2

    def __post_init__(self) -> None:
        if not (self.decel_m_s2 > 0 and self.reaction_s >= 0 and self.reaction_accel_m_s2 >= 0):
            raise ValueError("need decel_m_s2 > 0, reaction_s >= 0, reaction_accel_m_s2 >= 0")
        if not self.load_accel_m_s2 >= 0:
            raise ValueError("load_accel_m_s2 must be >= 0")
        if self.thrust_decay_s is not None and not 0 <= self.thrust_decay_s <= self.reaction_s:
            raise ValueError("thrust_decay_s must be in [0, reaction_s]")
        if not (self.pursuit_accel_m_s2 >= 0 and self.evasion_m_s2 > 0):
            raise ValueError("need pursuit_accel_m_s2 >= 0 and an evasion acceleration above it")

    @property
    def decay_s(self) -> float:
        return self.reaction_s if self.thrust_decay_s is None else self.thrust_decay_s

    @property
    def speed_smoothing_m_s(self) -> float:
        """eps of the radius's smoothing at rest: a_b T / 2, the speed below which the backup
        brakes in proportion to the speed (at rate 2 / T) rather than at a_b (design.md)."""
        return self.decel_m_s2 * self.reaction_s / 2

    def velocity_spread_m_s(self, extra_s=0.0):
        """dv: how much the velocity can change before braking starts (``extra_s`` of anything first)."""
        coast = self.reaction_s - self.decay_s
        return self.reaction_accel_m_s2 * (self.decay_s + extra_s) + self.load_accel_m_s2 * coast

    def position_spread_m(self, extra_s=0.0):
        """How far from the line of constant velocity the vessel can be when braking starts."""
        a_r, a_c = self.reaction_accel_m_s2, self.load_accel_m_s2
        decay = self.decay_s + extra_s
        coast = self.reaction_s - self.decay_s
        return a_r * decay * decay / 2 + a_r * decay * coast + a_c * coast * coast / 2

    @functools.cached_property
    def current_spreads(self) -> tuple[float, float]:
        """dR/ds_eps = T/2 + dv/a_b and the radius at rest less its smoothing, e_p + dv^2/(2 a_b),
        of a state that is current (no extra reaction): what every row of a tick shares."""
        a_b, dv = self.decel_m_s2, self.velocity_spread_m_s(0.0)
        return self.reaction_s / 2 + dv / a_b, self.position_spread_m(0.0) + dv * dv / (2 * a_b)

    def max_speed_m_s(self) -> float:
        """Up to this speed the load reserve is covered by the braking margin (design.md)."""
        a_b, T, e = self.decel_m_s2, self.reaction_s, self.load_accel_m_s2
        if e == 0.0:
            return math.inf
        return a_b * (self.velocity_spread_m_s() + a_b * T - e * T) / e


# The share of the worst-direction capacity the backup plans with: the rest holds the yaw
# moment, the lateral acceleration the hull's own dynamics ask for, and the transition.
PLANNING_FRACTION = 0.5
# Evasion rows: the own vessel gets away at EVASION_FRACTION of its worst-direction capacity
# (less the load), and assumes the vessel that avoids nobody may close in at PURSUIT_FRACTION of
# it (a hull following its own reference was seen at 0.6 of it for a few seconds, 0.35 at the
# 99th percentile; design.md "Evasion rows")
EVASION_FRACTION = 0.8
PURSUIT_FRACTION = 0.4
# the evasion rows' class-K slope, 1/s: their h is a speed margin (m/s), and the paper's gamma
# (0.1 /s, for a distance) had them asking for evasion from 50 m away, into the other vessels
EVASION_RATE_PER_S = 0.5


def worst_direction_thrust(model: VesselModel, directions: int = 72, sides: int = 16) -> float:
    """The largest force the thrusters can hold in their worst horizontal direction with no yaw
    moment, N: an LP per direction (every 2.5 degrees), each thruster's force vector in a regular
    polygon inscribed in its thrust disk (azimuths turn freely, so that disk is what one
    thruster can give; the polygon keeps every LP solution reachable). Cached on the thrust
    set itself: every vessel of a fleet loads its own model object, the LPs take 0.1-0.4 s
    (and importing scipy.optimize for them another 0.4 s). A value an edge already holds for
    these inputs (:func:`remember_worst_direction_thrust`) is taken instead of solving."""
    key = worst_direction_thrust_key(model, directions, sides)
    known = _KNOWN_THRUST.get(key)
    return known if known is not None else _worst_direction_thrust(*key)


def worst_direction_thrust_key(model: VesselModel, directions: int = 72, sides: int = 16) -> tuple:
    """What :func:`worst_direction_thrust` depends on: the name, the thrust limit, the thruster
    positions, and the LPs' resolution."""
    f = max(model.limits.f_max_n, -model.limits.f_min_n)
    lx = tuple(float(v) for v in model.thruster_x)
    ly = tuple(float(v) for v in model.thruster_y)
    return (model.name, float(f), lx, ly, int(directions), int(sides))


# values computed elsewhere for a key of worst_direction_thrust_key (vehicle_agent.thrust_cache keeps
# them on disk, so that an agent's start does not solve 72 LPs the launcher solved a second ago)
_KNOWN_THRUST: dict[tuple, float] = {}


def remember_worst_direction_thrust(key: tuple, value: float) -> None:
    """Take ``value`` as worst_direction_thrust's result for ``key`` from now on (no check: the
    caller vouches that it came from this module's LPs for the same inputs)."""
    _KNOWN_THRUST[key] = float(value)


@functools.lru_cache(maxsize=32)
def _worst_direction_thrust(
    name: str, f: float, lx: tuple[float, ...], ly: tuple[float, ...], directions: int, sides: int
) -> float:
    from scipy.optimize import linprog  # scipy comes with osqp

    k = len(lx)
    r = f * math.cos(math.pi / sides)  # the polygon's inradius: every point of it is reachable
    angles = 2 * math.pi * (np.arange(sides) + 0.5) / sides
    # variables [x_1..x_k, y_1..y_k, F]; maximise F
    c = np.zeros(2 * k + 1)
    c[-1] = -1.0
    A_ub = np.zeros((k * sides, 2 * k + 1))
    for i in range(k):
        A_ub[i * sides : (i + 1) * sides, i] = np.cos(angles)
        A_ub[i * sides : (i + 1) * sides, k + i] = np.sin(angles)
    b_ub = np.full(k * sides, r)
    best = math.inf
    for theta in np.linspace(0.0, math.pi, directions, endpoint=False):  # F >= 0: a direction and its opposite
        A_eq = np.zeros((3, 2 * k + 1))
        A_eq[0, :k], A_eq[0, -1] = 1.0, -math.cos(theta)
        A_eq[1, k : 2 * k], A_eq[1, -1] = 1.0, -math.sin(theta)
        A_eq[2, :k], A_eq[2, k : 2 * k] = -np.asarray(ly), np.asarray(lx)  # yaw moment = sum Lx y - Ly x
        out = linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=np.zeros(3), bounds=[(None, None)] * (2 * k + 1))
        if not out.success:
            raise ValueError(f"{name}: thrust LP failed ({out.message})")
        best = min(best, float(out.x[-1]))
    return best


def braking_envelope(model: VesselModel, control_period_s: float, load_fraction: float) -> BrakingEnvelope:
    """A hull's braking constants from its thrust set and rate limits.

    ``load_fraction``: the steady external load the rows must tolerate, as a fraction of one
    thruster's f_max (0.1 covers 10 %).
    """
    if not 0.0 <= load_fraction < 1.0:
        raise ValueError("load_fraction must be in [0, 1)")
    lim = model.limits
    mass = max(float(model.M[0, 0]), float(model.M[1, 1]))  # the heavier direction
    light = min(float(model.M[0, 0]), float(model.M[1, 1]))
    load = load_fraction * lim.f_max_n / light  # the most a load can accelerate the hull
    capacity = worst_direction_thrust(model) / mass
    decel = PLANNING_FRACTION * capacity - load
    if decel <= 0:
        raise ValueError(f"{model.name}: a load of {load_fraction:g} f_max leaves no deceleration to plan with")
    # the way into braking from any thruster state: wind every thrust down to zero while the
    # azimuths turn (at most half round) to the braking direction, then ramp the thrust up
    ramp = math.ceil(max(lim.f_max_n, -lim.f_min_n) / lim.delta_f_max_n - 1e-9)
    turn = math.ceil(math.pi / lim.delta_alpha_max_rad - 1e-9)
    total = model.n_thrusters * max(lim.f_max_n, -lim.f_min_n)
    return BrakingEnvelope(
        decel_m_s2=decel,
        reaction_s=(max(ramp, turn) + ramp) * control_period_s,
        reaction_accel_m_s2=total / light + load,
        load_accel_m_s2=load,
        thrust_decay_s=ramp * control_period_s,
        evasion_accel_m_s2=EVASION_FRACTION * capacity - load,
        pursuit_accel_m_s2=PURSUIT_FRACTION * capacity,
    )


@dataclass(frozen=True, eq=False)
class Envelopes:
    """Braking envelopes of n vessels and their sensitivity to each one's acceleration."""

    centre: np.ndarray  # (n, 2)
    radius: np.ndarray  # (n,)
    centre_gain: np.ndarray  # (n, 2, 2): c_dot = v + centre_gain @ a
    radius_gain: np.ndarray  # (n, 2): R_dot = radius_gain . a


def envelopes(env: BrakingEnvelope, pos: np.ndarray, vel: np.ndarray, extra_reaction_s=0.0) -> Envelopes:
    """The envelope disks of vessels at ``pos`` (n, 2) with ``vel`` (n, 2).

    ``extra_reaction_s`` (scalar or (n,)): time added to the reaction (a neighbour whose last
    state is that old may have done anything for that long, docs/design.md).

    The radius's terms linear in the speed use s_eps = sqrt(s^2 + eps^2) >= s (eps =
    ``env.speed_smoothing_m_s``): R(s) has a kink at rest, and a row linearised there would
    miss how fast the envelope grows when a vessel starts to move.
    """
    pos = np.asarray(pos, dtype=float).reshape(-1, 2)
    vel = np.asarray(vel, dtype=float).reshape(-1, 2)
    centre, radius, s, s_eps, kappa, linear = _disks(env, pos, vel, extra_reaction_s)
    unit = vel / np.maximum(s, _MIN_SEPARATION_M)[:, None]
    # d/dt of v * kappa(s): kappa a + v (unit . a) / (4 a_b)
    centre_gain = kappa[:, None, None] * np.eye(2)[None] + vel[:, :, None] * unit[:, None, :] / (4 * env.decel_m_s2)
    radius_gain = (linear / s_eps)[:, None] * vel + vel / (2 * env.decel_m_s2)
    return Envelopes(centre=centre, radius=radius, centre_gain=centre_gain, radius_gain=radius_gain)


def _disks(env: BrakingEnvelope, pos: np.ndarray, vel: np.ndarray, extra):
    """Centres (n, 2) and radii (n,) of the envelopes, with the speed s, the smoothed speed
    s_eps, kappa = T/2 + s/(4 a_b) and dR/ds_eps = T/2 + dv/a_b that the gains need. ``extra``
    is a scalar (every state current: the spreads are numbers) or (n,)."""
    a_b = env.decel_m_s2
    T = env.reaction_s + extra
    s = np.hypot(vel[:, 0], vel[:, 1])
    s_eps = np.hypot(s, env.speed_smoothing_m_s)
    if isinstance(extra, float) and extra == 0.0:
        linear, at_rest = env.current_spreads
    else:
        dv = env.velocity_spread_m_s(extra)
        linear = T / 2 + dv / a_b  # dR / ds_eps
        at_rest = env.position_spread_m(extra) + dv * dv / (2 * a_b)
    kappa = T / 2 + s / (4 * a_b)
    centre = pos + vel * kappa[:, None]
    radius = s_eps * linear + s * s / (4 * a_b) + at_rest
    return centre, radius, s, s_eps, kappa, linear


def braking_values(
    params: BarrierParams, env: BrakingEnvelope, own_pos: np.ndarray, own_vel: np.ndarray, peers: np.ndarray
) -> np.ndarray:
    """h of the braking rows for each peer row [north, east, v_north, v_east]."""
    own = envelopes(env, own_pos, own_vel)
    other = envelopes(env, peers[:, :2], peers[:, 2:4])
    gap = np.hypot(*(own.centre - other.centre).T)
    return gap - own.radius - other.radius - params.d_min_m


def braking_constraint_rows(
    params: BarrierParams,
    env: BrakingEnvelope,
    own_pos: np.ndarray,
    own_vel: np.ndarray,
    accel,  # barrier.OwnAcceleration: p_ddot = free + gain @ du
    peers: np.ndarray,
    share: np.ndarray | None = None,
    ages: np.ndarray | None = None,
) -> BarrierRows:
    """The braking rows of every peer as ``coefficients @ du >= lower`` (module docstring).

    ``share`` (n,): 1/2 for a peer that runs the same rule, 1 for one that does not (its
    envelope is then taken to translate at its velocity); None: no peer runs it (all 1).
    ``ages`` (n,): how old each peer's state is; the peer row is then the state as received
    carried forward at constant velocity, and its envelope gets the age as extra reaction.
    """
    peers = np.asarray(peers, dtype=float).reshape(-1, 4)
    n = peers.shape[0]
    share = [1.0] * n if share is None else np.asarray(share, dtype=float).tolist()
    # the peers' disks as _disks computes them, per peer in floats (the same operations in the
    # same order; numpy's hypot, which math.hypot is not to the bit)
    a_b = env.decel_m_s2
    speed = np.hypot(peers[:, 2], peers[:, 3])
    smoothed = np.hypot(speed, env.speed_smoothing_m_s).tolist()
    rows = peers.tolist()
    centres, radii = [], []
    if ages is None:
        T = env.reaction_s
        linear, at_rest = env.current_spreads
        for (pn, pe, vn, ve), s, s_eps in zip(rows, speed.tolist(), smoothed, strict=True):
            kappa = T / 2 + s / (4 * a_b)
            centres.append((pn + vn * kappa, pe + ve * kappa))
            radii.append(s_eps * linear + s * s / (4 * a_b) + at_rest)
    else:
        # the state as received is carried back to where the peer was when it said so
        extras = np.maximum(np.asarray(ages, dtype=float), 0.0).tolist()
        for (pn, pe, vn, ve), s, s_eps, extra in zip(rows, speed.tolist(), smoothed, extras, strict=True):
            T = env.reaction_s + extra
            dv = env.velocity_spread_m_s(extra)
            linear = T / 2 + dv / a_b
            at_rest = env.position_spread_m(extra) + dv * dv / (2 * a_b)
            kappa = T / 2 + s / (4 * a_b)
            centres.append(((pn - vn * extra) + vn * kappa, (pe - ve * extra) + ve * kappa))
            radii.append(s_eps * linear + s * s / (4 * a_b) + at_rest)
    return _rows_against_disks(params, env, own_pos, own_vel, accel, centres, radii, share, rows)


def obstacle_constraint_rows(
    params: BarrierParams,
    env: BrakingEnvelope,
    own_pos: np.ndarray,
    own_vel: np.ndarray,
    accel,  # barrier.OwnAcceleration
    disks: np.ndarray,
) -> BarrierRows:
    """Braking rows against fixed disks (m, 3) [north, east, radius], taken whole: the own
    envelope kept d_min clear of each (a lost peer's envelope where it was last heard of,
    silence.py). ``distance_m`` is the distance to each disk's centre."""
    disks = np.asarray(disks, dtype=float).reshape(-1, 3).tolist()
    still = [(n, e, 0.0, 0.0) for n, e, _ in disks]  # whole (share 1), not moving
    centres = [(n, e) for n, e, _ in disks]
    radii = [r for _, _, r in disks]
    return _rows_against_disks(params, env, own_pos, own_vel, accel, centres, radii, [1.0] * len(disks), still)


def _rows_against_disks(params, env, own_pos, own_vel, accel, centres, radii, share, peers) -> BarrierRows:
    """The rows of :func:`braking_constraint_rows` once the other side's disks are known: lists
    of their centres (north, east) and radii, the shares, and the peers' rows (north, east,
    v_north, v_east) for an uncontrolled peer's velocity and every peer's distance.

    Each row is a handful of operations on floats; a loop over the rows in Python takes a third
    of the time numpy's calls on arrays of a few rows do. The sums and products are written in
    the order numpy evaluated them, and the distances and the matrix products stay numpy's."""
    n = len(peers)
    a_b = env.decel_m_s2
    vx, vy = (float(v) for v in own_vel)
    # the own envelope as _disks computes it (no extra reaction)
    T = env.reaction_s
    linear0, at_rest = env.current_spreads  # linear0 = dR / ds_eps
    s0 = float(np.hypot(vx, vy))
    s0_eps = float(np.hypot(s0, env.speed_smoothing_m_s))
    kappa0 = T / 2 + s0 / (4 * a_b)
    radius = s0_eps * linear0 + s0 * s0 / (4 * a_b) + at_rest
    own_n, own_e = float(own_pos[0]), float(own_pos[1])
    cn, ce = own_n + vx * kappa0, own_e + vy * kappa0
    dn = [cn - c[0] for c in centres]
    de = [ce - c[1] for c in centres]
    gaps = np.hypot(dn, de).tolist()
    # g_i(a) = e . (v_i + Gc a) - gr . a  =  e . v_i + k . a,   k = Gc^T e - gr, with the own
    # envelope's gains (envelopes()): Gc = kappa I + v v^T / (4 a_b s), gr = (dR/ds_eps / s_eps + 1 / (2 a_b)) v
    along_scale = 4 * a_b * max(s0, _MIN_SEPARATION_M)
    rg = linear0 / s0_eps + 1 / (2 * a_b)
    rgx, rgy = rg * vx, rg * vy
    d_min = params.d_min_m
    h, e = [], []
    for x, y, gap, r in zip(dn, de, gaps, radii, strict=True):
        h.append(gap - radius - r - d_min)
        e.append((1.0, 0.0) if gap < _MIN_SEPARATION_M else (x / gap, y / gap))
    e_arr = np.array(e, dtype=float).reshape(n, 2)
    own_motion = (e_arr @ np.array((vx, vy))).tolist()  # numpy's product: a sum written out rounds differently
    k = []
    for (ex, ey), motion in zip(e, own_motion, strict=True):
        along = motion / along_scale
        k.append((kappa0 * ex + along * vx - rgx, kappa0 * ey + along * vy - rgy))
    k_arr = np.array(k, dtype=float).reshape(n, 2)
    reserve = (env.load_accel_m_s2 * np.hypot(k_arr[:, 0], k_arr[:, 1])).tolist()
    own_free = (k_arr @ accel.free).tolist()
    coefficients = k_arr @ accel.gain
    rows = np.array(peers, dtype=float).reshape(n, 4)
    distance = np.hypot(own_n - rows[:, 0], own_e - rows[:, 1])
    gamma = params.gamma_per_s
    lower, h_dot_free = [], []
    for i in range(n):
        # an uncontrolled peer's envelope translates at its velocity
        peer_motion = -(e[i][0] * peers[i][2] + e[i][1] * peers[i][3]) if share[i] >= 1.0 else 0.0
        lower.append(share[i] * (-gamma * h[i]) - peer_motion - own_motion[i] - own_free[i] + reserve[i])
        h_dot_free.append(own_motion[i] + peer_motion + own_free[i])
    return BarrierRows(
        h=np.array(h, dtype=float),
        h_dot_free=np.array(h_dot_free, dtype=float),
        coefficients=coefficients,
        lower=np.array(lower, dtype=float),
        distance_m=distance,
        accel_coefficients=k_arr,
    )


def backup_force(
    model: VesselModel, env: BrakingEnvelope, x: np.ndarray, yaw_rate_gain_per_s: float = 1.0
) -> np.ndarray:
    """tau (3,) of the backup manoeuvre at state x: brake along the own velocity at a_b plus the
    load reserve (in proportion to the speed below eps = a_b T / 2, so it ends at rest), no
    lateral acceleration, and the yaw rate damped at ``yaw_rate_gain_per_s``."""
    yaw, u, v, r = float(x[2]), float(x[3]), float(x[4]), float(x[5])
    c, s = math.cos(yaw), math.sin(yaw)
    vel = np.array((c * u - s * v, s * u + c * v))
    speed = math.hypot(vel[0], vel[1])
    if speed <= env.speed_smoothing_m_s:
        a = -(2.0 / env.reaction_s) * vel
    else:
        a = -(env.decel_m_s2 + env.load_accel_m_s2) * vel / speed
    # body acceleration that gives this NED acceleration: nu_dot = R^T a - S(r) nu
    nu_dot = np.array((c * a[0] + s * a[1] + r * v, -s * a[0] + c * a[1] - r * u, -yaw_rate_gain_per_s * r))
    return model.M @ nu_dot + np.array(hydrodynamic_force(model, u, v, r))


def backup_command(
    model: VesselModel, env: BrakingEnvelope, x: np.ndarray, u0: np.ndarray, yaw_rate_gain_per_s: float = 1.0
) -> np.ndarray:
    """The next command of the backup manoeuvre from the previous one, within the rate limits.

    The backup force (:func:`backup_force`) is split over the thrusters by least squares in
    Cartesian thrust components, which is exact and linear (b is linear in each thruster's
    force vector); each azimuth turns towards its share by at most its rate limit (choosing the
    nearer of the two directions, thrust of either sign), and each thrust moves towards the part
    of its share that lies along where its azimuth now points, by at most its rate limit. Unlike
    a QP on the linearised map, this cannot cycle: at low thrust the linearisation gives an
    azimuth no authority and a 2-cycle between opposite thrust signs was seen."""
    k = model.n_thrusters
    lim = model.limits
    tau = backup_force(model, env, x, yaw_rate_gain_per_s)
    lx, ly = model.thruster_x, model.thruster_y
    # tau = sum_i [X_i, Y_i, Lx_i Y_i - Ly_i X_i]
    A = np.zeros((3, 2 * k))
    A[0, :k], A[1, k:] = 1.0, 1.0
    A[2, :k], A[2, k:] = -ly, lx
    xy = np.linalg.lstsq(A, tau, rcond=None)[0]
    X, Y = xy[:k], xy[k:]
    f0 = np.clip(u0[:k], lim.f_min_n, lim.f_max_n)
    a0 = u0[k:]
    want = np.arctan2(Y, X)
    size = np.hypot(X, Y)
    # either point along the share with positive thrust, or opposite with negative thrust
    forward = (want - a0 + np.pi) % (2 * np.pi) - np.pi
    backward = (want - a0) % (2 * np.pi) - np.pi  # towards want + pi
    turn = np.where(np.abs(forward) <= np.abs(backward), forward, backward)
    a1 = a0 + np.clip(turn, -lim.delta_alpha_max_rad, lim.delta_alpha_max_rad)
    along = size * np.cos(want - a1)  # the share's component along the azimuth's new direction
    f1 = f0 + np.clip(along - f0, -lim.delta_f_max_n, lim.delta_f_max_n)
    f1 = np.clip(f1, lim.f_min_n, lim.f_max_n)
    return np.concatenate((f1, a1))


def evasion_values(
    params: BarrierParams, env: BrakingEnvelope, own_pos: np.ndarray, own_vel: np.ndarray, peers: np.ndarray
) -> np.ndarray:
    """h of the evasion rows (:func:`evasion_constraint_rows`) for each peer row."""
    peers = np.asarray(peers, dtype=float).reshape(-1, 4)
    los = _line_of_sight(np.reshape(own_pos, (1, 2)) - peers[:, :2], np.reshape(own_vel, (1, 2)) - peers[:, 2:4])
    return _evasion_h(params.d_min_m, env, los.d, los.d_dot)[0]


@dataclass(frozen=True, eq=False)
class _LineOfSight:
    """Relative geometry of pairs: distance d, its floor d_safe, unit normal n (own side) and range rate."""

    d: np.ndarray
    d_safe: np.ndarray
    normal: np.ndarray
    d_dot: np.ndarray
    tangential: np.ndarray  # (|p_dot|^2 - d_dot^2) / d_safe: the range's curvature term of d_ddot


def _line_of_sight(p: np.ndarray, p_dot: np.ndarray) -> _LineOfSight:
    """The pairs' geometry from relative positions p and velocities p_dot, (m, 2) each."""
    d = np.hypot(p[:, 0], p[:, 1])
    d_safe = np.maximum(d, _MIN_SEPARATION_M)
    normal = p / d_safe[:, None]
    if d.min(initial=np.inf) < _MIN_SEPARATION_M:
        normal[d < _MIN_SEPARATION_M] = np.array([1.0, 0.0])
    d_dot = (normal * p_dot).sum(axis=1)
    tangential = ((p_dot * p_dot).sum(axis=1) - d_dot * d_dot) / d_safe
    return _LineOfSight(d=d, d_safe=d_safe, normal=normal, d_dot=d_dot, tangential=tangential)


def _evasion_h(d_min, env: BrakingEnvelope, d, d_dot):
    """h, dh/dd (rho) and dh/dd_dot (kappa) of the evasion barrier at distance d and range rate
    d_dot (:func:`evasion_constraint_rows`)."""
    a_e, T, a_r = env.evasion_m_s2, env.reaction_s, env.reaction_accel_m_s2
    c = evasion_smoothing_m_s(env)
    closing = d_dot < 0.0
    X = d - d_min - a_r * T * T / 2 + np.where(closing, T * d_dot, 0.0)
    root = np.sqrt(np.maximum(2 * a_e * X + c * c, 1e-6 * c * c))
    h = root - c + d_dot - a_r * T
    rho = a_e / root
    kappa = 1.0 + np.where(closing, rho * T, 0.0)
    return h, rho, kappa


def evasion_smoothing_m_s(env: BrakingEnvelope) -> float:
    """c of the evasion barrier: c^2 / (2 a_e) = a_r T^2 / 8 is the most the smoothing lets an
    opening pair lose below d_min (design.md "Evasion rows")."""
    return env.reaction_s * math.sqrt(env.evasion_m_s2 * env.reaction_accel_m_s2) / 2


def evasion_constraint_rows(
    params: BarrierParams,
    env: BrakingEnvelope,
    own_pos: np.ndarray,
    own_vel: np.ndarray,
    accel,  # barrier.OwnAcceleration
    peers: np.ndarray,
    ages: np.ndarray | None = None,
    accel_bound_m_s2: float = 0.0,
) -> BarrierRows:
    """Rows against neighbours that avoid nobody: the own vessel takes the whole pair.
    docs/design.md "Evasion rows" has the derivation. With T the reaction (``reaction_s``), a_r
    the most the thrusters accelerate the hull meanwhile, a_e = ``env.evasion_m_s2`` the relative
    acceleration an evasion is sure of, and c a smoothing (:func:`evasion_smoothing_m_s`):

        X = d - d_min - a_r T^2 / 2 + T min(d_dot, 0)
        h = sqrt(2 a_e X + c^2) - c + d_dot - a_r T

    h >= 0 says (Wang, Ames and Egerstedt's barrier, with a reaction): whatever the thrusters do
    for T, accelerating away along the line of sight afterwards keeps the pair at least d_min
    apart (less a_r T^2 / 8 while the pair opens), while the other vessel closes in at up to
    ``env.pursuit_accel_m_s2``. h_dot = rho d_dot + kappa d_ddot with rho = a_e / sqrt(..),
    kappa = 1 + rho T [d_dot < 0] and d_ddot = (|p_dot|^2 - d_dot^2) / d + n . (a - a_other);
    where h >= 0, n . a = a_e + a_pursuit meets h_dot >= 0, so the row is feasible on its own,
    unlike (22b) whose demand |d_dot| / k_v grows without bound with the closing speed.
    """
    p_dot = np.reshape(own_vel, (1, 2)) - peers[:, 2:4]
    los = _line_of_sight(np.reshape(own_pos, (1, 2)) - peers[:, :2], p_dot)
    h, rho, kappa, motion, reserve = _evasion_terms(params, env, los)
    if ages is not None and accel_bound_m_s2 > 0:
        # the staleness margin of barrier.py, with this row's sensitivities rho to d, kappa to d_dot
        margin = staleness_margin(accel_bound_m_s2, kappa / rho, ages, np.hypot(p_dot[:, 0], p_dot[:, 1]), los.d_safe)
        h = h - rho * margin
    k = kappa[:, None] * los.normal  # d h_dot / d p_ddot
    own_free = k @ accel.free
    lower = -EVASION_RATE_PER_S * h - motion - own_free + reserve
    return BarrierRows(
        h=h,
        h_dot_free=motion + own_free,
        coefficients=k @ accel.gain,
        lower=lower,
        distance_m=los.d,
        accel_coefficients=k,
    )


def _evasion_terms(params: BarrierParams, env: BrakingEnvelope, los: _LineOfSight):
    """h, rho, kappa, the free motion rho d_dot + kappa (curvature) and the reserve of the
    evasion rows of the pairs ``los`` (the row is kappa n . a >= -rate h - motion + reserve)."""
    h, rho, kappa = _evasion_h(params.d_min_m, env, los.d, los.d_dot)
    motion = rho * los.d_dot + kappa * los.tangential
    reserve = (env.load_accel_m_s2 + env.pursuit_accel_m_s2) * kappa  # the load, and the other closing in
    return h, rho, kappa, motion, reserve


def evading_peers(
    params: BarrierParams,
    env: BrakingEnvelope,
    own_pos: np.ndarray,
    own_vel: np.ndarray,
    peers: np.ndarray,
    cooperative: np.ndarray,
) -> np.ndarray:
    """(n,) bool: the cooperative peers the vessel takes whole, with an evasion row, because
    they are busy getting out of the way of an uncontrolled one (design.md "Evasion rows").

    A peer is evading when its own evasion row against some uncontrolled peer (computed from
    what both publish, its acceleration taken as zero) asks it to accelerate away; it may then
    leave its braking envelope. It is handed on only while the vessel is inside its own evasion
    set against the peer (h >= 0): the evasion barrier is more cautious than the braking one,
    and switching to it outside that set starts a row that cannot be met."""
    peers = np.asarray(peers, dtype=float).reshape(-1, 4)
    coop = np.asarray(cooperative, dtype=bool)
    out = np.zeros(len(peers), dtype=bool)
    if coop.all() or not coop.any():
        return out
    # every (cooperative peer, uncontrolled peer) pair at once: the peer's row against the threat
    # with its own acceleration unknown (0), as evasion_constraint_rows writes it
    helpers, threats = peers[coop], peers[~coop]
    p = (helpers[:, None, :2] - threats[None, :, :2]).reshape(-1, 2)
    p_dot = (helpers[:, None, 2:4] - threats[None, :, 2:4]).reshape(-1, 2)
    h, _, _, motion, reserve = _evasion_terms(params, env, _line_of_sight(p, p_dot))
    lower = -EVASION_RATE_PER_S * h - motion - 0.0 + reserve
    out[coop] = (lower > 0.0).reshape(len(helpers), len(threats)).any(axis=1)
    if out.any():
        out[out] = evasion_values(params, env, own_pos, own_vel, peers[out]) >= 0.0
    return out
