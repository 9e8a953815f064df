"""Control barrier functions for collision avoidance, eq. (13)-(20) (pure).

For vessel i and neighbour j, with p = p_i - p_j (NED north/east), d = |p|, n = p / d:

    h      = d - d_min + k_v d_dot                                  (14)
    d_dot  = n . p_dot,             p_dot = v_i - v_j (NED)         (17)
    d_ddot = (|p_dot|^2 - d_dot^2) / d + n . p_ddot                 (differentiating d_dot)
    h_dot  = d_dot + k_v d_ddot                                     (15)

The neighbour is assumed to keep its velocity, so p_ddot = p_ddot_i (eq. 18), and the own
acceleration is affine in the input increment (eq. 19, 20):

    nu_dot = M^-1 (b(u0) + B(u0) du - (C(nu) + D(nu)) nu) = a0 + G du
    p_ddot = R2(yaw) (nu_dot[:2] + [-r v, r u]) = p_ddot_free + p_ddot_gain du

Constraint (22b), h_dot >= -gamma h, is then one linear row in du:

    k_v n^T p_ddot_gain du  >=  -gamma h - d_dot - k_v (|p_dot|^2 - d_dot^2) / d - k_v n^T p_ddot_free

Only the neighbour's position and velocity enter. Everything here is vectorised over
neighbours: a vessel with 15 neighbours builds its 15 rows in one pass.

Responsibility (``share``, docs/design.md "Barrier rows"). Write f = d_dot + k_v (|p_dot|^2 -
d_dot^2) / d for the part of h_dot that no acceleration changes. The true derivative of the
pair's h is f + k_v n^T (p_ddot_i - p_ddot_j). Row (22b) as printed (``share`` 1) asks vessel i
for k_v n^T p_ddot_i >= -gamma h - f, crediting i with all of f. When j is controlled too, it
asks the same of j with -n; if both spend that margin the pair's h_dot is only bounded by
-2 gamma h - f, below -gamma h whenever f > -gamma h. With ``share`` s_j the row is

    k_v n^T p_ddot_i >= s_j (-gamma h - f)

and two controlled vessels using s = 1/2 add up to exactly h_dot >= -gamma h, provided both
satisfy their rows (QP solved without slack), both see the same h and f (the same, current
information: no delay), and each one's linearised acceleration is what it gets. An
uncontrolled neighbour keeps its velocity (p_ddot_j = 0), so it gets s = 1, which is exact.

Staleness (``ages``, docs/design.md "Delay and loss"). When the neighbour's row comes from a
message of age tau, extrapolated at constant velocity (eq. 18), and the neighbour's true
acceleration is at most a_bar, the prediction is off by at most |dp| <= a_bar tau^2 / 2 in
position and |dv| <= a_bar tau in velocity. Then |d - d_true| <= |dp| and, to first order in
|dp| / d (below 0.06 for tau <= 2 s at d >= d_min on either hull), |d_dot - d_dot_true| <=
|dv| + |p_dot| |dp| / d (the direction n turns too), so

    |h - h_true| <= delta(tau) = a_bar (tau^2 / 2 + k_v (tau + |p_dot| tau^2 / (2 d)))

and the row uses d_min + delta(tau) in place of d_min: keeping the predicted h >= delta
keeps the true h >= 0. delta does not enter h_dot (the margin is treated as constant over a
period); it drops back when a fresh message arrives.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from vessel_models.model import VesselModel, hydrodynamic_force

from . import kernels

# Below this separation the direction n is undefined; the row then uses n along the
# relative velocity (or north when both are zero). Vessels are never this close in practice.
_MIN_SEPARATION_M = 1e-9


class RowVariant(enum.StrEnum):
    """Which barrier row a vessel puts in its QP for each neighbour (``barrier_rows`` in configs)."""

    PAPER = "paper"  # eq. (22b) as printed: each vessel takes the whole constraint
    SHARED = "shared"  # half of each pair's constraint when the peer runs the same avoidance (below)
    BRAKING = "braking"  # keep the pair's braking envelopes apart (braking.py, docs/design.md)


@dataclass(frozen=True)
class BarrierParams:
    """Table II: minimum safe distance, relative-speed coefficient, linear class-K slope."""

    d_min_m: float
    k_v_s: float
    gamma_per_s: float

    def __post_init__(self) -> None:
        if self.d_min_m <= 0 or self.k_v_s < 0 or self.gamma_per_s <= 0:
            raise ValueError("need d_min_m > 0, k_v_s >= 0, gamma_per_s > 0")


@dataclass(frozen=True, eq=False)
class OwnAcceleration:
    """p_ddot_i = free + gain @ du: the own NED acceleration, affine in du (eq. 19-20)."""

    free: np.ndarray  # (2,)
    gain: np.ndarray  # (2, K)


def own_acceleration(
    model: VesselModel, x: np.ndarray, b0: np.ndarray, B0: np.ndarray, hydro: np.ndarray | None = None
) -> OwnAcceleration:
    """Linearised NED acceleration of the own vessel around the previous input u0.

    ``hydro`` is (C(nu) + D(nu)) nu if the caller has it already.
    """
    yaw, u, v, r = float(x[2]), float(x[3]), float(x[4]), float(x[5])
    if hydro is None:
        hydro = hydrodynamic_force(model, u, v, r)
    # p_ddot = R2 (M^-1 (tau - hydro))[:2] + R2 [-r v, r u], with R2 M^-1[:2] as one 2 x 3 matrix
    free, gain, _ = kernels.own_acceleration(
        yaw, u, v, r, model.M_inv, np.asarray(b0, dtype=float), np.asarray(hydro, dtype=float), B0
    )
    return OwnAcceleration(free=free, gain=gain)


@dataclass(frozen=True, eq=False)
class BarrierRows:
    """Rows of (22b) for n neighbours: ``coefficients @ du >= lower``.

    h_dot(du) = h_dot_free + coefficients @ du is the predicted derivative of h.
    """

    h: np.ndarray  # (n,)
    h_dot_free: np.ndarray  # (n,)
    coefficients: np.ndarray  # (n, K)
    lower: np.ndarray  # (n,)
    distance_m: np.ndarray  # (n,)
    accel_coefficients: np.ndarray | None = None  # (n, 2): d h_dot / d p_ddot (coefficients = this @ gain)


def barrier_values(
    params: BarrierParams, own_pos: np.ndarray, own_vel: np.ndarray, peers: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """h, d and d_dot for each peer row [north, east, v_north, v_east] (eq. 14)."""
    p = own_pos[None, :] - peers[:, :2]
    p_dot = own_vel[None, :] - peers[:, 2:4]
    d = np.hypot(p[:, 0], p[:, 1])
    d_safe = np.maximum(d, _MIN_SEPARATION_M)
    d_dot = np.einsum("ij,ij->i", p, p_dot) / d_safe
    return d - params.d_min_m + params.k_v_s * d_dot, d, d_dot


def barrier_constraint_rows(
    params: BarrierParams,
    own_pos: np.ndarray,
    own_vel: np.ndarray,
    accel: OwnAcceleration,
    peers: np.ndarray,
    share: np.ndarray | None = None,
    ages: np.ndarray | None = None,
    accel_bound_m_s2: float = 0.0,
) -> BarrierRows:
    """Constraint (22b) for every peer; ``peers`` is (n, 4): north, east, v_north, v_east.

    ``share`` (n,): the part of each pair's constraint this vessel takes (1 = the paper's row).
    ``ages`` (n,) with ``accel_bound_m_s2``: the staleness margin of the module docstring.
    """
    p = own_pos[None, :] - peers[:, :2]
    p_dot = own_vel[None, :] - peers[:, 2:4]
    d = np.hypot(p[:, 0], p[:, 1])
    d_safe = np.maximum(d, _MIN_SEPARATION_M)
    n_vec = p / d_safe[:, None]
    if d.min() < _MIN_SEPARATION_M:
        n_vec = _degenerate_directions(n_vec, p_dot, d)
    d_dot = (n_vec * p_dot).sum(axis=1)
    tangential = ((p_dot * p_dot).sum(axis=1) - d_dot * d_dot) / d_safe
    k_v = params.k_v_s
    d_min = params.d_min_m
    if ages is not None and accel_bound_m_s2 > 0:
        d_min = d_min + staleness_margin(accel_bound_m_s2, k_v, ages, np.hypot(p_dot[:, 0], p_dot[:, 1]), d_safe)
    h = d - d_min + k_v * d_dot
    motion = d_dot + k_v * tangential  # f: the part of h_dot no acceleration changes
    own_free = k_v * (n_vec @ accel.free)
    h_dot_free = motion + own_free
    coefficients = k_v * (n_vec @ accel.gain)
    if share is None:
        lower = -params.gamma_per_s * h - h_dot_free
    else:
        lower = np.asarray(share, dtype=float) * (-params.gamma_per_s * h - motion) - own_free
    return BarrierRows(
        h=h, h_dot_free=h_dot_free, coefficients=coefficients, lower=lower, distance_m=d, accel_coefficients=k_v * n_vec
    )


def staleness_margin(
    accel_bound_m_s2: float, k_v_s: float, ages: np.ndarray, rel_speed: np.ndarray, d: np.ndarray
) -> np.ndarray:
    """delta(tau) of the module docstring: how far h may be off for information ``ages`` old."""
    tau = np.maximum(np.asarray(ages, dtype=float), 0.0)
    half_sq = 0.5 * tau * tau
    return accel_bound_m_s2 * (half_sq + k_v_s * (tau + half_sq * rel_speed / d))


def _degenerate_directions(n_vec: np.ndarray, p_dot: np.ndarray, d: np.ndarray) -> np.ndarray:
    out = n_vec.copy()
    for i in np.flatnonzero(d < _MIN_SEPARATION_M):
        speed = math.hypot(p_dot[i, 0], p_dot[i, 1])
        out[i] = p_dot[i] / speed if speed > 0 else np.array([1.0, 0.0])
    return out
