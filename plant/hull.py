"""The simulated hull without I/O: its state, the input it applies, one control period at a time.

    command (or none) --CommandHold--> applied u --clamp to [f_min, f_max]--> b(u) --RK4--> x(t_k+1)

``fleet sim`` steps one :class:`Hull` per vessel and ``hull-sitl`` serves one over MAVLink, so
both run the very same plant step (:func:`plant_step`). The fail-safe (zero thrust once the
newest command is older than the command timeout) is :class:`CommandHold`, shared the same way.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vessel_models.model import VesselModel, thrust_map

from .dynamics import State, integrate

Integrator = Callable[[VesselModel, State, tuple[float, float, float], float, float, tuple[float, float]], State]
ThrustMap = Callable[[VesselModel, np.ndarray], np.ndarray]
PeriodStep = Callable[[VesselModel, State, np.ndarray, float, float, tuple[float, float]], State]


def plant_step(
    model: VesselModel,
    x: State,
    u: np.ndarray,
    period_s: float,
    physics_step_s: float,
    external_ned_n: tuple[float, float],
    integrator: Integrator = integrate,
    thrust: ThrustMap = thrust_map,
) -> State:
    """x(t_k+1) from x(t_k) with the thruster input ``u`` (already clamped) held over the period.

    ``integrator``, ``thrust``: :func:`plant.dynamics.integrate` and
    :func:`vessel_models.model.thrust_map`, or their compiled twins (plant.compiled, the same
    bits) that the in-process simulator passes."""
    tau = tuple(thrust(model, u).tolist())
    return integrator(model, x, tau, period_s, physics_step_s, external_ned_n)


class Hull:
    """One simulated vessel: state x = [north, east, yaw, u, v, r], applied input, step counter."""

    def __init__(
        self,
        model: VesselModel,
        x0: np.ndarray,
        period_s: float,
        physics_step_s: float,
        external_ned_n: tuple[float, float] = (0.0, 0.0),
        phase_s: float = 0.0,
        integrator: Integrator = integrate,
        thrust: ThrustMap = thrust_map,
        period_step: PeriodStep | None = None,
    ) -> None:
        """``integrator``, ``thrust``: as :func:`plant_step`'s; ``period_step``: all of
        :func:`plant_step` in one (plant.compiled.period_step, the same bits), used instead."""
        self.model = model
        self.integrator = integrator
        self.thrust = thrust
        self.period_step = period_step
        self.x: State = tuple(float(v) for v in x0)
        self.period_s = period_s
        self.physics_step_s = physics_step_s
        self.external = (float(external_ned_n[0]), float(external_ned_n[1]))
        self.step = 0
        self.applied = np.zeros(model.n_inputs)
        self.armed = False
        self.phase_s = phase_s  # its control instants are t_k = k T + phase_s (plant.config.PlantConfig)

    @property
    def time_s(self) -> float:
        return self.step * self.period_s + self.phase_s

    def apply(self, u: np.ndarray | None, armed: bool = True) -> None:
        """Take thruster input ``u`` = [f_1..f_k, alpha_1..alpha_k], thrust clamped to the hull's limits.

        ``None`` or ``armed=False`` is the fail-safe: zero thrust, the azimuths stay where they are.
        """
        k = self.model.n_thrusters
        if u is None or not armed:
            self.applied = np.concatenate([np.zeros(k), self.applied[k:]])
            self.armed = False
        else:
            lo, hi = self.model.limits.f_min_n, self.model.limits.f_max_n
            values = np.asarray(u, dtype=float).tolist()
            # as floats: a few entries cost more as numpy calls than their clamps (NaN passes either way)
            self.applied = np.array([min(max(f, lo), hi) for f in values[:k]] + values[k:])
            self.armed = True

    def coast(self, velocity_ned: np.ndarray) -> None:
        """Move one control period at a constant NED velocity, heading fixed, no dynamics (a
        simulator fault: a vessel that keeps its velocity whatever happens)."""
        n, e, yaw = self.x[0], self.x[1], self.x[2]
        vn, ve = float(velocity_ned[0]), float(velocity_ned[1])
        c, s = np.cos(yaw), np.sin(yaw)
        T = self.period_s
        self.x = (n + vn * T, e + ve * T, yaw, c * vn + s * ve, -s * vn + c * ve, 0.0)
        self.step += 1

    def advance(self) -> None:
        """Integrate one control period with the applied input."""
        if self.period_step is not None:
            self.x = self.period_step(
                self.model, self.x, self.applied, self.period_s, self.physics_step_s, self.external
            )
            self.step += 1
            return
        self.x = plant_step(
            self.model,
            self.x,
            self.applied,
            self.period_s,
            self.physics_step_s,
            self.external,
            self.integrator,
            self.thrust,
        )
        self.step += 1


@dataclass
class HoldDecision:
    command: object | None  # the command to apply, or None: fail-safe
    entered_failsafe: bool  # this tick is the first without a fresh command
    left_failsafe: bool  # this tick is the first with a fresh command again


class CommandHold:
    """The newest command a hull has been given, and whether it is still fresh enough to apply.

    ``offer`` takes a command with its stamp (which one is newest) and the simulation time its
    freshness is measured from: the lockstep hull and the simulator measure from the command's own
    stamp, the realtime hull from when it arrived (a realtime agent's stamp is the state it acted
    on, which can lag by the link's delay). ``decide`` is asked once per control period.
    Before any command, nothing is applied and nothing is counted as a fail-safe tick.
    """

    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self.command = None
        self._stamp = -np.inf
        self._fresh_from = -np.inf
        self.failsafe_ticks = 0
        self.in_failsafe = False

    def offer(self, command, stamp_s: float, fresh_from_s: float) -> None:
        if self.command is None or stamp_s >= self._stamp:
            self.command, self._stamp, self._fresh_from = command, stamp_s, fresh_from_s

    @property
    def newest_stamp_s(self) -> float:
        return self._fresh_from

    def decide(self, now_s: float) -> HoldDecision:
        fresh = self.command is not None and now_s - self._fresh_from <= self.timeout_s + 1e-9
        failsafe = not fresh and self.command is not None
        self.failsafe_ticks += failsafe
        decision = HoldDecision(
            self.command if fresh else None,
            entered_failsafe=failsafe and not self.in_failsafe,
            left_failsafe=fresh and self.in_failsafe,
        )
        self.in_failsafe = failsafe
        return decision
