"""The RK4 step of :mod:`plant.dynamics` and the thrust map b(u), compiled (numba): the
in-process simulator's plant.

``fleet sim`` integrates every vessel every control period; in plain Python the eight
derivative evaluations of a period cost about 30 us, a tenth of a vessel's tick. This is the
same arithmetic in the same order on the same IEEE doubles (numba does not fuse a multiply
and an add unless asked to, and ``math.cos``/``math.sin`` are the C library's in both), so
it gives :func:`plant.dynamics.integrate`'s result to the bit: ``tests/test_plant.py``
replays a simulated run through the plain-Python hull and compares every state with ``==``.

b(u) (:func:`thrust_map`) calls numpy's own BLAS routine for its product, as numpy does (below).

The hull process (``hull-sitl``) keeps the plain-Python step and does not load numba; only
the simulator imports this module (docs/design.md, "Why the tick's arithmetic is compiled").
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit

from vessel_models import blas as _blas
from vessel_models.model import VesselModel, hydrodynamic_coefficients
from vessel_models.model import thrust_map as numpy_thrust_map

from .dynamics import State, whole_steps


@functools.lru_cache(maxsize=64)
def coefficients_of(model: VesselModel) -> np.ndarray:
    """The model's coefficients in the order :func:`_derivative` reads them (one array per model):
    vessel_models.model.hydrodynamic_coefficients, then M^-1 row by row."""
    values = (*hydrodynamic_coefficients(model), *(float(v) for v in model.M_inv.ravel()))
    out = np.array(values, dtype=np.float64)
    out.setflags(write=False)
    return out


@njit(cache=True)
def _derivative(p, yaw, u, v, r, X, Y, N, Fn, Fe):
    """plant.dynamics.derivative_of's closure, term for term."""
    m11, m22, m23 = p[0], p[1], p[2]
    Xu, Xuu, Xuuu = p[3], p[4], p[5]
    Yv, Yvv, Yrv, Yvvv, Yr, Yvr, Yrr = p[6], p[7], p[8], p[9], p[10], p[11], p[12]
    Nv, Nvv, Nrv, Nr, Nvr, Nrr, Nrrr = p[13], p[14], p[15], p[16], p[17], p[18], p[19]
    au, av, ar = abs(u), abs(v), abs(r)
    d11 = -Xu - Xuu * au - Xuuu * u * u
    d22 = -Yv - Yvv * av - Yrv * ar - Yvvv * v * v
    d23 = -Yr - Yvr * av - Yrr * ar
    d32 = -Nv - Nvv * av - Nrv * ar
    d33 = -Nr - Nvr * av - Nrr * ar - Nrrr * r * r
    c13 = -m22 * v - m23 * r
    c23 = m11 * u
    c, s = math.cos(yaw), math.sin(yaw)
    a0 = X + c * Fn + s * Fe - (c13 * r + d11 * u)
    a1 = Y - s * Fn + c * Fe - (c23 * r + d22 * v + d23 * r)
    a2 = N - (-c13 * u - c23 * v + d32 * v + d33 * r)
    return (
        c * u - s * v,
        s * u + c * v,
        r,
        p[20] * a0 + p[21] * a1 + p[22] * a2,
        p[23] * a0 + p[24] * a1 + p[25] * a2,
        p[26] * a0 + p[27] * a1 + p[28] * a2,
    )


@njit(cache=True)
def _rk4(p, n, e, psi, u, v, r, X, Y, N, dt, steps, Fn, Fe):
    """plant.dynamics._rk4, term for term."""
    h2, h6 = 0.5 * dt, dt / 6.0
    for _ in range(steps):
        a = _derivative(p, psi, u, v, r, X, Y, N, Fn, Fe)
        b = _derivative(p, psi + h2 * a[2], u + h2 * a[3], v + h2 * a[4], r + h2 * a[5], X, Y, N, Fn, Fe)
        c = _derivative(p, psi + h2 * b[2], u + h2 * b[3], v + h2 * b[4], r + h2 * b[5], X, Y, N, Fn, Fe)
        d = _derivative(p, psi + dt * c[2], u + dt * c[3], v + dt * c[4], r + dt * c[5], X, Y, N, Fn, Fe)
        n += h6 * (a[0] + 2.0 * (b[0] + c[0]) + d[0])
        e += h6 * (a[1] + 2.0 * (b[1] + c[1]) + d[1])
        psi += h6 * (a[2] + 2.0 * (b[2] + c[2]) + d[2])
        u += h6 * (a[3] + 2.0 * (b[3] + c[3]) + d[3])
        v += h6 * (a[4] + 2.0 * (b[4] + c[4]) + d[4])
        r += h6 * (a[5] + 2.0 * (b[5] + c[5]) + d[5])
    return (n, e, psi, u, v, r)


def integrate(
    model: VesselModel,
    x: State,
    tau: tuple[float, float, float],
    duration_s: float,
    step_s: float,
    external_ned_n: tuple[float, float] = (0.0, 0.0),
) -> State:
    """:func:`plant.dynamics.integrate`, compiled: the same arguments, the same result to the bit."""
    n = whole_steps(duration_s, step_s)
    x0, x1, x2, x3, x4, x5 = (float(v) for v in x)
    return _rk4(
        coefficients_of(model),
        x0,
        x1,
        x2,
        x3,
        x4,
        x5,
        float(tau[0]),
        float(tau[1]),
        float(tau[2]),
        float(step_s),
        n,
        float(external_ned_n[0]),
        float(external_ned_n[1]),
    )


# --- b(u), compiled: numpy's product through numpy's own BLAS ------------------------------------
# vessel_models.model.thrust_map is b = B[:, :k] @ f, which numpy computes with its bundled
# OpenBLAS (dgemv, row-major, lda = 2k): a plain loop rounds differently in a fifth to half of
# random cases. So the compiled map calls that same routine of that same library
# (vessel_models.blas), and is only used if a check at import time finds it equal to numpy's
# map on random inputs (AVAILABLE).


if _blas.AVAILABLE:

    @njit(cache=True)
    def _thrust(u, lx, ly):
        k = lx.shape[0]
        B = np.empty((3, 2 * k))
        for i in range(k):
            c, s = math.cos(u[k + i]), math.sin(u[k + i])
            B[0, i], B[1, i], B[2, i] = c, s, lx[i] * s - ly[i] * c
        f = np.ascontiguousarray(u[:k])
        b = np.empty(3)
        _blas.dgemv(
            _blas.ROW_MAJOR, _blas.NO_TRANS, 3, k, 1.0, B.ctypes.data, 2 * k, f.ctypes.data, 1, 0.0, b.ctypes.data, 1
        )
        return b


def _agrees() -> bool:
    """The compiled map against numpy's on random inputs of both hulls' sizes, to the bit."""

    class _Model:  # what thrust_map reads of a model
        def __init__(self, k: int, rng) -> None:
            self.n_thrusters = k
            self.thruster_x, self.thruster_y = rng.uniform(-20, 20, k), rng.uniform(-5, 5, k)

    rng = np.random.default_rng(20261218)
    for k in (2, 6):
        model = _Model(k, rng)
        for _ in range(200):
            u = np.concatenate((rng.uniform(-1e3, 1e3, k) * 10.0 ** rng.uniform(-3, 1, k), rng.uniform(-7, 7, k)))
            if not np.array_equal(_thrust(u, model.thruster_x, model.thruster_y), numpy_thrust_map(model, u)):
                return False
    return True


AVAILABLE = _blas.AVAILABLE and _agrees()


if _blas.AVAILABLE:

    @njit(cache=True)
    def _period(p, n, e, psi, u, v, r, command, lx, ly, dt, steps, Fn, Fe):
        b = _thrust(command, lx, ly)
        return _rk4(p, n, e, psi, u, v, r, b[0], b[1], b[2], dt, steps, Fn, Fe)


def period_step(
    model: VesselModel,
    x: State,
    u: np.ndarray,
    period_s: float,
    physics_step_s: float,
    external_ned_n: tuple[float, float] = (0.0, 0.0),
) -> State:
    """:func:`plant.hull.plant_step` with this module's b(u) and RK4, in one compiled call: the same
    bits. Only where :data:`AVAILABLE` is True (the simulator's hulls use it then)."""
    steps = whole_steps(period_s, physics_step_s)
    lx, ly, command = model.thruster_x, model.thruster_y, np.asarray(u, dtype=np.float64)
    Fn, Fe = float(external_ned_n[0]), float(external_ned_n[1])
    return _period(coefficients_of(model), *x, command, lx, ly, float(physics_step_s), steps, Fn, Fe)


def thrust_map(model: VesselModel, u: np.ndarray) -> np.ndarray:
    """:func:`vessel_models.model.thrust_map`, compiled where the check above passed (the same bits);
    numpy's own map otherwise."""
    if AVAILABLE:
        return _thrust(np.asarray(u, dtype=np.float64), model.thruster_x, model.thruster_y)
    return numpy_thrust_map(model, u)
