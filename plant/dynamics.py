"""Integration of eq. (4): the simulated hull's equations of motion (pure, no I/O).

    eta_dot = R(yaw) nu
    M nu_dot = tau + tau_ext - C(nu) nu - D(nu) nu

with tau = b(u) held constant over a control period (zero-order hold) and integrated in
whole classical RK4 steps of the physics step. tau_ext is an optional steady force fixed in
NED (a current or wind load); it is not part of the paper's model.

The derivative works on Python floats, not small numpy arrays: for a 6-state system a
scalar derivative is about ten times faster, which is what lets the in-process simulator
run far faster than real time. The coefficients come from the vessel model
(``vessel_models.model``); ``tests/test_vessel.py`` checks this form against the matrix one.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

from vessel_models.model import VesselModel

State = tuple[float, float, float, float, float, float]
Derivative = Callable[..., State]


@functools.lru_cache(maxsize=64)
def derivative_of(model: VesselModel) -> Derivative:
    """x_dot of eq. (4) as a closure over the model's coefficients (the integrator hot path).

    Built once per model object (models compare by identity, so this cache is keyed on it).
    """
    mass, d = model.mass, model.damping
    mi = tuple(float(v) for v in model.M_inv.ravel())
    m11, m22, m23 = mass.m11, mass.m22, mass.m23
    Xu, Xuu, Xuuu = d.X_u, d.X_uu, d.X_uuu
    Yv, Yvv, Yrv, Yvvv, Yr, Yvr, Yrr = d.Y_v, d.Y_vv, d.Y_rv, d.Y_vvv, d.Y_r, d.Y_vr, d.Y_rr
    Nv, Nvv, Nrv, Nr, Nvr, Nrr, Nrrr = d.N_v, d.N_vv, d.N_rv, d.N_r, d.N_vr, d.N_rr, d.N_rrr
    i0, i1, i2, i3, i4, i5, i6, i7, i8 = mi
    cos, sin = math.cos, math.sin

    def derivative(yaw, u, v, r, X, Y, N, Fn=0.0, Fe=0.0):
        au, av, ar = abs(u), abs(v), abs(r)
        d11 = -Xu - Xuu * au - Xuuu * u * u
        d22 = -Yv - Yvv * av - Yrv * ar - Yvvv * v * v
        d23 = -Yr - Yvr * av - Yrr * ar
        d32 = -Nv - Nvv * av - Nrv * ar
        d33 = -Nr - Nvr * av - Nrr * ar - Nrrr * r * r
        c13 = -m22 * v - m23 * r
        c23 = m11 * u
        c, s = cos(yaw), sin(yaw)
        # (Fn, Fe): a steady external force fixed in NED (current, wind), seen in the body frame
        a0 = X + c * Fn + s * Fe - (c13 * r + d11 * u)
        a1 = Y - s * Fn + c * Fe - (c23 * r + d22 * v + d23 * r)
        a2 = N - (-c13 * u - c23 * v + d32 * v + d33 * r)
        return (
            c * u - s * v,
            s * u + c * v,
            r,
            i0 * a0 + i1 * a1 + i2 * a2,
            i3 * a0 + i4 * a1 + i5 * a2,
            i6 * a0 + i7 * a1 + i8 * a2,
        )

    return derivative


def state_derivative(model: VesselModel, x: State, tau: tuple[float, float, float]) -> State:
    """x_dot of eq. (4) for a constant generalised force tau."""
    return derivative_of(model)(x[2], x[3], x[4], x[5], tau[0], tau[1], tau[2])


def _rk4(f, x: State, X: float, Y: float, N: float, dt: float, steps: int, Fn: float = 0.0, Fe: float = 0.0) -> State:
    n, e, psi, u, v, r = x
    h2, h6 = 0.5 * dt, dt / 6.0
    for _ in range(steps):
        a = f(psi, u, v, r, X, Y, N, Fn, Fe)
        b = f(psi + h2 * a[2], u + h2 * a[3], v + h2 * a[4], r + h2 * a[5], X, Y, N, Fn, Fe)
        c = f(psi + h2 * b[2], u + h2 * b[3], v + h2 * b[4], r + h2 * b[5], X, Y, N, Fn, Fe)
        d = f(psi + dt * c[2], u + dt * c[3], v + dt * c[4], r + dt * c[5], X, Y, N, Fn, Fe)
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
    """Integrate over ``duration_s`` in whole RK4 steps of ``step_s`` (must divide evenly).

    ``external_ned_n`` is a steady force (north, east) in newtons on the hull, fixed in NED
    (a current or wind load); it is not part of the paper's model and is zero by default.
    """
    n = whole_steps(duration_s, step_s)
    return _rk4(derivative_of(model), tuple(x), tau[0], tau[1], tau[2], step_s, n, external_ned_n[0], external_ned_n[1])


def whole_steps(duration_s: float, step_s: float) -> int:
    """How many RK4 steps of ``step_s`` make ``duration_s``; ValueError unless whole."""
    n = round(duration_s / step_s)
    if n < 1 or abs(n * step_s - duration_s) > 1e-9 * max(1.0, duration_s):
        raise ValueError(f"physics step {step_s} s does not divide {duration_s} s")
    return n
