"""A vessel model: 3-DOF hull parameters, hydrodynamics and the azimuth-thruster force map (pure, no I/O).

Notation follows Fossen (2021) and the paper: pose eta = [north, east, yaw] in NED, body
velocity nu = [u, v, r] (surge, sway, yaw rate), generalised force tau = [X, Y, N].

    eta_dot = R(yaw) nu                                    (4a)
    M nu_dot + C(nu) nu + D(nu) nu = tau = b(u)            (4b)

The state vector is x = [north, east, yaw, u, v, r]. The thruster input vector is
u = [f_1..f_k, alpha_1..alpha_k] (eq. 25) and b(u) is eq. (26).

Both sides use it: the controller (hydrodynamic force, thrust map and its Jacobian) and the
simulated hull (``plant.dynamics`` integrates eq. 4 from these coefficients). The matrix forms
(``coriolis_matrix``, ``damping_matrix``) are the same model written as matrices; tests check
that they agree with the scalar forms the hot paths use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class MassMatrix:
    """Total (rigid body + added) mass matrix entries; m12 = m13 = m21 = m31 = 0."""

    m11: float
    m22: float
    m23: float
    m32: float
    m33: float


@dataclass(frozen=True)
class DampingCoefficients:
    """Hydrodynamic derivatives in Fossen's sign convention (damping ones are negative)."""

    X_u: float = 0.0
    X_uu: float = 0.0
    X_uuu: float = 0.0
    Y_v: float = 0.0
    Y_vv: float = 0.0
    Y_vvv: float = 0.0
    Y_rv: float = 0.0
    Y_r: float = 0.0
    Y_vr: float = 0.0
    Y_rr: float = 0.0
    N_v: float = 0.0
    N_vv: float = 0.0
    N_rv: float = 0.0
    N_r: float = 0.0
    N_vr: float = 0.0
    N_rr: float = 0.0
    N_rrr: float = 0.0


@dataclass(frozen=True)
class Thruster:
    """An azimuth thruster at (x_m, y_m) from the centre of mass, body frame."""

    x_m: float
    y_m: float


@dataclass(frozen=True)
class ActuatorLimits:
    """Absolute thrust limits and per-control-period rate limits (eq. 22c, 22d, 31)."""

    f_min_n: float
    f_max_n: float
    delta_f_max_n: float
    delta_alpha_max_rad: float

    def __post_init__(self) -> None:
        if not self.f_min_n < self.f_max_n:
            raise ValueError("f_min_n must be below f_max_n")
        if self.delta_f_max_n <= 0 or self.delta_alpha_max_rad <= 0:
            raise ValueError("rate limits must be positive")


@dataclass(frozen=True, eq=False)
class VesselModel:
    """Everything the dynamics need about one hull. Build with :func:`make_vessel_model`."""

    name: str
    mass: MassMatrix
    damping: DampingCoefficients
    thrusters: tuple[Thruster, ...]
    limits: ActuatorLimits
    length_m: float
    beam_m: float
    M: np.ndarray = field(repr=False)
    M_inv: np.ndarray = field(repr=False)
    thruster_x: np.ndarray = field(repr=False)
    thruster_y: np.ndarray = field(repr=False)

    @property
    def n_thrusters(self) -> int:
        return len(self.thrusters)

    @property
    def n_inputs(self) -> int:
        return 2 * len(self.thrusters)


def make_vessel_model(
    name: str,
    mass: MassMatrix,
    damping: DampingCoefficients,
    thrusters: tuple[Thruster, ...],
    limits: ActuatorLimits,
    length_m: float,
    beam_m: float,
) -> VesselModel:
    M = np.array([[mass.m11, 0.0, 0.0], [0.0, mass.m22, mass.m23], [0.0, mass.m32, mass.m33]])
    M_inv = np.linalg.inv(M)
    return VesselModel(
        name=name,
        mass=mass,
        damping=damping,
        thrusters=tuple(thrusters),
        limits=limits,
        length_m=length_m,
        beam_m=beam_m,
        M=M,
        M_inv=M_inv,
        thruster_x=np.array([t.x_m for t in thrusters]),
        thruster_y=np.array([t.y_m for t in thrusters]),
    )


# --- kinematics -------------------------------------------------------------------------


def rotation(yaw_rad: float) -> np.ndarray:
    """R(yaw): body to NED rotation of the 3-DOF pose (eq. 4a)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ned_velocity(x: np.ndarray) -> np.ndarray:
    """(..., 2) NED velocity [v_north, v_east] from states (..., 6): the first two rows of R nu."""
    c, s = np.cos(x[..., 2]), np.sin(x[..., 2])
    return np.stack([c * x[..., 3] - s * x[..., 4], s * x[..., 3] + c * x[..., 4]], axis=-1)


def wrap_angle(angle_rad: float) -> float:
    """Wrap to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


# --- hydrodynamics ----------------------------------------------------------------------


def _damping_entries(d: DampingCoefficients, u: float, v: float, r: float):
    au, av, ar = abs(u), abs(v), abs(r)
    d11 = -d.X_u - d.X_uu * au - d.X_uuu * u * u
    d22 = -d.Y_v - d.Y_vv * av - d.Y_rv * ar - d.Y_vvv * v * v
    d23 = -d.Y_r - d.Y_vr * av - d.Y_rr * ar
    d32 = -d.N_v - d.N_vv * av - d.N_rv * ar
    d33 = -d.N_r - d.N_vr * av - d.N_rr * ar - d.N_rrr * r * r
    return d11, d22, d23, d32, d33


def damping_matrix(model: VesselModel, nu: np.ndarray) -> np.ndarray:
    """D(nu) = [[d11, 0, 0], [0, d22, d23], [0, d32, d33]]."""
    d11, d22, d23, d32, d33 = _damping_entries(model.damping, *map(float, nu))
    return np.array([[d11, 0.0, 0.0], [0.0, d22, d23], [0.0, d32, d33]])


def coriolis_matrix(model: VesselModel, nu: np.ndarray) -> np.ndarray:
    """C(nu) for the total mass matrix: c13 = -m22 v - m23 r, c23 = m11 u, skew-symmetric."""
    u, v, r = map(float, nu)
    m = model.mass
    c13 = -m.m22 * v - m.m23 * r
    c23 = m.m11 * u
    return np.array([[0.0, 0.0, c13], [0.0, 0.0, c23], [-c13, -c23, 0.0]])


def hydrodynamic_coefficients(model: VesselModel) -> tuple[float, ...]:
    """m11, m22, m23 and the damping coefficients in the order the compiled forms of
    :func:`hydrodynamic_force` read them (the plant's RK4, the controller's terms): X_u, X_uu,
    X_uuu, Y_v, Y_vv, Y_rv, Y_vvv, Y_r, Y_vr, Y_rr, N_v, N_vv, N_rv, N_r, N_vr, N_rr, N_rrr."""
    m, d = model.mass, model.damping
    return (
        *(m.m11, m.m22, m.m23, d.X_u, d.X_uu, d.X_uuu),
        *(d.Y_v, d.Y_vv, d.Y_rv, d.Y_vvv, d.Y_r, d.Y_vr, d.Y_rr),
        *(d.N_v, d.N_vv, d.N_rv, d.N_r, d.N_vr, d.N_rr, d.N_rrr),
    )


def hydrodynamic_force(model: VesselModel, u: float, v: float, r: float):
    """(C(nu) + D(nu)) nu as three floats: the force the hull must overcome at nu."""
    d11, d22, d23, d32, d33 = _damping_entries(model.damping, u, v, r)
    m = model.mass
    c13 = -m.m22 * v - m.m23 * r
    c23 = m.m11 * u
    return (
        c13 * r + d11 * u,
        c23 * r + d22 * v + d23 * r,
        -c13 * u - c23 * v + d32 * v + d33 * r,
    )


def kinetic_energy(model: VesselModel, nu: np.ndarray) -> float:
    """0.5 nu^T sym(M) nu. The identified milliAmpere M is not symmetric, so use its symmetric part."""
    m_sym = 0.5 * (model.M + model.M.T)
    return 0.5 * float(nu @ m_sym @ nu)


# --- thrusters --------------------------------------------------------------------------


def thrust_map_and_jacobian(model: VesselModel, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """b(u) of eq. (26) and its analytic Jacobian B(u) = db/du of eq. (6), shape (3, 2k).

    b(u) = sum_i f_i [cos a_i, sin a_i, Lx_i sin a_i - Ly_i cos a_i]. The force columns of B
    are those unit directions, so b = B[:, :k] f; both share one evaluation of the
    trigonometry (this is the allocation hot path).
    """
    k = model.n_thrusters
    f = u[:k]
    B, c, s = _force_columns(model, u)
    lx, ly = model.thruster_x, model.thruster_y
    B[0, k:] = -f * s
    B[1, k:] = f * c
    B[2, k:] = f * (lx * c + ly * s)
    return B[:, :k] @ f, B


def _force_columns(model: VesselModel, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """B of (3, 2k) with its force columns set (the azimuth columns left unset), and cos, sin of
    the azimuths. Both maps take b = B[:, :k] @ f from this one layout: a matrix product's
    rounding depends on its operand's memory layout, and b must be the same to the bit."""
    k = model.n_thrusters
    a = u[k:]
    c, s = np.cos(a), np.sin(a)
    B = np.empty((3, 2 * k))
    B[0, :k] = c
    B[1, :k] = s
    B[2, :k] = model.thruster_x * s - model.thruster_y * c
    return B, c, s


def thrust_map(model: VesselModel, u: np.ndarray) -> np.ndarray:
    """b(u) of eq. (26), without the Jacobian's azimuth columns."""
    k = model.n_thrusters
    return _force_columns(model, u)[0][:, :k] @ u[:k]


def thrust_jacobian(model: VesselModel, u: np.ndarray) -> np.ndarray:
    """B(u) of eq. (6)."""
    return thrust_map_and_jacobian(model, u)[1]


def utilization_percent(model: VesselModel, thrust_n: np.ndarray) -> np.ndarray:
    """|f| as a percentage of the limit on its side (f_max forward, |f_min| reverse)."""
    lim = np.where(thrust_n >= 0.0, model.limits.f_max_n, -model.limits.f_min_n)
    return 100.0 * np.abs(thrust_n) / lim
