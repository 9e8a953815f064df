"""Reference filter and nonlinear PID: the high-level controller that outputs tau_d (pure).

    reference r --> [reference filter] --> eta_d, eta_d_dot, eta_d_ddot
                                               |
    eta, nu -----------------------------> [nonlinear PID] --> tau_d
                                               ^
                               NED acceleration bias (deadlock resolution, optional)

Nonlinear PID (Fossen 2021, ch. 15; MSS ``PIDnonlinearMIMO.m``): an output-linearising
controller. The commanded NED acceleration is

    a = eta_d_ddot - K_d (eta_dot - eta_d_dot) - K_p (eta - eta_d) - K_i z,   z_dot = eta - eta_d

and tau_d = M nu_dot_cmd + C(nu) nu + D(nu) nu with nu_dot_cmd = R^T a - S(r) nu, so that
with tau = tau_d and K_i = 0 the pose error obeys eq. (27):
e_ddot + 2 Omega_n Z e_dot + Omega_n^2 e = 0.

Gains: K_p = Omega_n^2, K_d = 2 Z Omega_n, K_i = (integral_factor) Omega_n K_p. Omega_n comes
from the bandwidth by Fossen's relation

    omega_n = omega_b / sqrt(1 - 2 zeta^2 + sqrt(4 zeta^4 - 4 zeta^2 + 2)),

because eq. (28) as printed takes sqrt(1 - 2 zeta^2) separately, which is imaginary for
zeta = 0.95 (Table II). For zeta = 0.95, omega_b = 0.1 this gives omega_n = 0.1445 rad/s.

Reference filter: each DOF of the setpoint goes through a critically damped second-order
low-pass with natural frequency omega_n / ``reference_slowdown`` (default 5, a time
constant of about 35 s here). Without it the step to the far corner of the square asks
for several times the available thrust at t = 0 and the PID winds up. The filter is
discretised exactly (zero-order hold on the setpoint).

The per-tick functions here (reference_acceleration, reference_step, nonlinear_pid,
integral_step) are the readable forms: the controller runs them as one compiled call,
``kernels.control_terms``, which tests/test_kernels.py holds to them bit for bit. A change
here must be made there too.

Anti-windup: the integral state is clamped so that |K_i z| stays below
``integral_limit`` (m/s^2 for north/east, rad/s^2 for yaw). A vessel held back by a
barrier accumulates error for a long time; unclamped, the integral would make it lunge
at its reference once released.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vessel_models.model import VesselModel, hydrodynamic_force, wrap_angle

from . import kernels

_NO_DIRECTIONS = np.zeros((0, 2))  # no direction the PID's demand is held back along
_NO_BIAS = np.zeros(3)


@dataclass(frozen=True)
class PidParams:
    """Tuning of eq. (27) by bandwidth and relative damping per DOF (north, east, yaw)."""

    omega_bw: tuple[float, float, float]
    zeta: tuple[float, float, float]
    integral_factor: float = 0.1
    integral_limit: tuple[float, float, float] = (0.01, 0.01, 0.01)
    reference_slowdown: float = 5.0

    def __post_init__(self) -> None:
        if len(self.omega_bw) != 3 or len(self.zeta) != 3:
            raise ValueError("omega_bw and zeta need three values (north, east, yaw)")
        if any(w <= 0 for w in self.omega_bw) or any(z <= 0 for z in self.zeta):
            raise ValueError("omega_bw and zeta must be positive")
        if self.reference_slowdown <= 0:
            raise ValueError("reference_slowdown must be positive")


def natural_frequency(omega_bw: float, zeta: float) -> float:
    """Fossen's bandwidth-to-natural-frequency relation (the evaluable form of eq. 28)."""
    return omega_bw / math.sqrt(1.0 - 2.0 * zeta**2 + math.sqrt(4.0 * zeta**4 - 4.0 * zeta**2 + 2.0))


@dataclass(frozen=True, eq=False)
class PidGains:
    omega_n: np.ndarray
    K_p: np.ndarray
    K_d: np.ndarray
    K_i: np.ndarray
    integral_max: np.ndarray  # bound on |z| from integral_limit

    def __post_init__(self) -> None:
        # the gains as the compiled PID reads them (kernels.pid_force), the bounds as floats (integral_step)
        arrays = tuple(np.ascontiguousarray(g, dtype=float) for g in (self.K_d, self.K_p, self.K_i))
        object.__setattr__(self, "_arrays", arrays)
        object.__setattr__(self, "_bounds", tuple(float(v) for v in np.asarray(self.integral_max)))


def pid_gains(params: PidParams) -> PidGains:
    omega_n = np.array([natural_frequency(w, z) for w, z in zip(params.omega_bw, params.zeta, strict=True)])
    zeta = np.asarray(params.zeta)
    K_p = omega_n**2
    K_d = 2.0 * zeta * omega_n
    K_i = params.integral_factor * omega_n * K_p
    with np.errstate(divide="ignore"):
        integral_max = np.where(K_i > 0, np.asarray(params.integral_limit) / np.where(K_i > 0, K_i, 1.0), np.inf)
    return PidGains(omega_n=omega_n, K_p=K_p, K_d=K_d, K_i=K_i, integral_max=integral_max)


# --- reference filter -------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ReferenceFilter:
    """Exact discretisation of x_ddot = w^2 (r - x) - 2 w x_dot per DOF over one period."""

    omega: np.ndarray
    period_s: float
    Phi: np.ndarray  # (3, 2, 2) state transition per DOF, in coordinates relative to the setpoint

    def __post_init__(self) -> None:
        # the per-tick functions work on Python floats (a 3-vector costs more as numpy arrays
        # than its arithmetic): per DOF (w^2, 2 w, Phi00, Phi01, Phi10, Phi11), computed as the
        # array expressions did, so every result is the same to the bit
        w2, w2x = self.omega**2, 2.0 * self.omega
        rows = [(float(w2[i]), float(w2x[i]), *(float(v) for v in np.asarray(self.Phi[i]).ravel())) for i in range(3)]
        object.__setattr__(self, "_dof", tuple(rows))


def make_reference_filter(gains: PidGains, params: PidParams, period_s: float) -> ReferenceFilter:
    omega = gains.omega_n / params.reference_slowdown
    Phi = np.empty((3, 2, 2))
    T = period_s
    for i, w in enumerate(omega):
        # critically damped: closed form of expm([[0, 1], [-w^2, -2w]] T)
        e = math.exp(-w * T)
        Phi[i] = e * np.array([[1.0 + w * T, T], [-(w**2) * T, 1.0 - w * T]])
    return ReferenceFilter(omega=omega, period_s=period_s, Phi=Phi)


@dataclass(frozen=True, eq=False)
class ReferenceState:
    eta_d: np.ndarray  # (3,) filtered pose setpoint
    eta_d_dot: np.ndarray  # (3,)


def reference_start(eta: np.ndarray) -> ReferenceState:
    """The filter starts at rest at the vessel's own pose."""
    return ReferenceState(eta_d=np.array(eta, dtype=float), eta_d_dot=np.zeros(3))


def _error3(a, b) -> tuple[float, float, float]:
    """a - b for 3-vectors (pose minus pose), yaw wrapped, as floats."""
    a0, a1, a2 = a.tolist() if isinstance(a, np.ndarray) else a
    b0, b1, b2 = b.tolist() if isinstance(b, np.ndarray) else b
    return a0 - b0, a1 - b1, wrap_angle(a2 - b2)


def reference_acceleration(filt: ReferenceFilter, ref: ReferenceState, target: np.ndarray) -> np.ndarray:
    err = _error3(target, ref.eta_d)
    dd = ref.eta_d_dot.tolist()
    return np.array([d[0] * e - d[1] * v for d, e, v in zip(filt._dof, err, dd, strict=True)])


def reference_step(filt: ReferenceFilter, ref: ReferenceState, target: np.ndarray) -> ReferenceState:
    """Advance the filter by one control period towards ``target`` (yaw taken the short way)."""
    error = _error3(target, ref.eta_d)  # r - x, yaw wrapped
    # in coordinates relative to the setpoint (x' = x - r) the input is zero
    eta_d, eta_d_dot = [], []
    for d, err, x, v0 in zip(filt._dof, error, ref.eta_d.tolist(), ref.eta_d_dot.tolist(), strict=True):
        x0 = -err
        eta_d.append(d[2] * x0 + d[3] * v0 + x + err)  # back to absolute
        eta_d_dot.append(d[4] * x0 + d[5] * v0)
    eta_d[2] = wrap_angle(eta_d[2])
    return ReferenceState(eta_d=np.array(eta_d), eta_d_dot=np.array(eta_d_dot))


# --- nonlinear PID ----------------------------------------------------------------------


def pose_error(eta: np.ndarray, eta_d: np.ndarray) -> np.ndarray:
    return np.array(_error3(eta, eta_d))


def nonlinear_pid(
    model: VesselModel,
    gains: PidGains,
    eta: np.ndarray,
    nu: np.ndarray,
    eta_d: np.ndarray,
    eta_d_dot: np.ndarray,
    eta_d_ddot: np.ndarray,
    integral: np.ndarray,
    accel_bias_ned: np.ndarray | None = None,
    hydro: np.ndarray | None = None,
    accel_limit_m_s2: float = math.inf,
    limit_along: np.ndarray | None = None,
) -> np.ndarray:
    """tau_d of the output-linearising PID (module docstring). Returns a (3,) array.

    ``hydro`` is (C(nu) + D(nu)) nu if the caller has it already. With ``limit_along`` ((m, 2)
    unit NED vectors), the PID's own horizontal acceleration demand (before the bias is added)
    is scaled down until its component along each of them is at most ``accel_limit_m_s2``.
    """
    if hydro is None:
        hydro = hydrodynamic_force(model, float(nu[0]), float(nu[1]), float(nu[2]))
    along = _NO_DIRECTIONS if limit_along is None or not len(limit_along) else np.asarray(limit_along, dtype=float)
    return kernels.pid_force(
        np.asarray(eta, dtype=float),
        np.asarray(nu, dtype=float),
        np.asarray(eta_d, dtype=float),
        np.asarray(eta_d_dot, dtype=float),
        np.asarray(eta_d_ddot, dtype=float),
        np.asarray(integral, dtype=float),
        gains._arrays[0],
        gains._arrays[1],
        gains._arrays[2],
        _NO_BIAS if accel_bias_ned is None else np.asarray(accel_bias_ned, dtype=float),
        float(accel_limit_m_s2),
        along,
        model.M,
        np.asarray(hydro, dtype=float),
    )


def integral_step(gains: PidGains, integral: np.ndarray, error: np.ndarray, period_s: float) -> np.ndarray:
    """z_{k+1} = clamp(z_k + T e_k), the clamp being the anti-windup bound."""
    out = []
    for z, e, bound in zip(integral.tolist(), error.tolist(), gains._bounds, strict=True):
        out.append(min(max(z + period_s * e, -bound), bound))
    return np.array(out)
