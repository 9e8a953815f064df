"""What one agent process needs to know, as a strict TOML file (written by ``fleet up``).

Example (``fleet agent-config crossing-milliampere --id 2`` prints one):

    vessel = "milliampere"
    id = 2
    fleet = "demo"
    peers = [1, 3, 4]
    goal = { north_m = 50.0, east_m = -50.0, yaw_deg = -45.0 }
    algorithm = "modified"
    use_barrier = true
    control_period_s = 0.1
    duration_s = 400.0
    [barrier]
    d_min_m = 15.0
    k_v_s = 15.0
    gamma_per_s = 0.1
    [deadlock]
    enabled = true
    accel_m_s2 = 0.05
    range_m = 100.0
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import tomli_w

from bridge.config import ConfigError, from_mapping, load_toml

from .core.allocation import Algorithm
from .core.barrier import BarrierParams, RowVariant
from .core.controller import ControllerConfig
from .core.deadlock import DeadlockResolution
from .core.silence import SilencePolicy
from .vessel_spec import VesselSpec, load_vessel


@dataclass(frozen=True)
class GoalPose:
    north_m: float
    east_m: float
    yaw_deg: float


SILENT_BEHAVIOURS = ("follow", "brake")


@dataclass(frozen=True)
class SilentWindow:
    """A scenario's silence fault as this vessel's agent carries it out (fleet.scenario.Fault):
    from ``from_s`` until ``to_s`` (None: the end) it publishes no state; with ``brake`` it also
    hears nobody and is stopped (the backup, then station keeping, no rows)."""

    from_s: float
    to_s: float | None = None
    behaviour: str = "follow"

    def __post_init__(self) -> None:
        if self.behaviour not in SILENT_BEHAVIOURS:
            raise ValueError(
                f"silent behaviour {self.behaviour!r}: one of {', '.join(SILENT_BEHAVIOURS)} (an agent cannot make "
                "its hull coast; constant_velocity runs in fleet sim)"
            )
        ends_before = self.to_s is not None and self.to_s <= self.from_s
        if not (math.isfinite(self.from_s) and self.from_s >= 0) or ends_before:
            raise ValueError("a silent window needs 0 <= from_s < to_s")

    def covers(self, t_s: float) -> bool:
        return self.from_s <= t_s and (self.to_s is None or t_s < self.to_s)


@dataclass(frozen=True)
class AgentConfig:
    vessel: str
    id: int
    fleet: str
    peers: tuple[int, ...]
    goal: GoalPose
    barrier: BarrierParams
    algorithm: Algorithm = Algorithm.MODIFIED
    use_barrier: bool = True
    control_period_s: float = 0.1
    duration_s: float = 0.0  # 0: run until stopped
    deadlock: DeadlockResolution = field(default_factory=lambda: DeadlockResolution(enabled=False))
    barrier_rows: RowVariant = RowVariant.PAPER  # vehicle_agent/core/barrier.py
    cooperative_peers: tuple[int, ...] = ()  # peers that run the same avoidance (shared rows split with these)
    delay_aware: bool = False  # extrapolate peers to now and widen d_min with their age (core/barrier.py)
    staleness_accel_m_s2: float | None = None  # the neighbour acceleration bound of that margin (None: hull's max)
    load_reserve_fraction: float = 0.1  # braking rows: steady load tolerated, fraction of one thruster's f_max
    silence: SilencePolicy = field(default_factory=SilencePolicy)  # peers unheard for long (core/silence.py)
    silent: tuple[SilentWindow, ...] = ()  # when this vessel itself goes silent (a scenario's silence faults)

    def __post_init__(self) -> None:
        object.__setattr__(self, "algorithm", Algorithm(self.algorithm))
        object.__setattr__(self, "barrier_rows", RowVariant(self.barrier_rows))
        if not set(self.cooperative_peers) <= set(self.peers):
            raise ValueError(f"cooperative_peers {list(self.cooperative_peers)} must be among peers")
        if self.id in self.peers or len(set(self.peers)) != len(self.peers):
            raise ValueError(f"peers {list(self.peers)} must be unique and exclude the vessel's own id {self.id}")
        if not 0.0 <= self.load_reserve_fraction < 1.0:
            raise ValueError("load_reserve_fraction must be in [0, 1)")
        if self.control_period_s <= 0 or self.duration_s < 0:
            raise ValueError("control_period_s must be positive and duration_s >= 0")
        if not all(0 <= v <= 0xFFFF for v in (self.id, *self.peers)):
            raise ValueError("vessel ids must be 0..65535 (VesselState carries a uint16)")
        if not 1 <= len(self.fleet) <= 64 or not all(c.isascii() and (c.isalnum() or c in "-_") for c in self.fleet):
            raise ValueError(f"fleet name {self.fleet!r}: use 1-64 letters, digits, '-' or '_'")

    def controller_config(self, spec: VesselSpec | None = None) -> ControllerConfig:
        """The controller this agent runs; ``spec`` is its vessel if already loaded (else read from ``vessel``)."""
        spec = spec or load_vessel(self.vessel)
        return ControllerConfig(
            model=spec.model,
            pid=spec.pid,
            weights=spec.weights,
            barrier=self.barrier,
            algorithm=self.algorithm,
            control_period_s=self.control_period_s,
            use_barrier=self.use_barrier,
            deadlock=self.deadlock,
            barrier_rows=self.barrier_rows,
            delay_aware=self.delay_aware,
            staleness_accel_m_s2=self.staleness_accel_m_s2,
            load_reserve_fraction=self.load_reserve_fraction,
            silence=self.silence,
        )

    def goal_eta(self) -> np.ndarray:
        return np.array([self.goal.north_m, self.goal.east_m, math.radians(self.goal.yaw_deg)])


def load_agent_config(path: str | Path) -> AgentConfig:
    cfg = from_mapping(AgentConfig, load_toml(path), where=str(path))
    load_vessel(cfg.vessel)  # unknown vessel: fail now, naming the file
    return cfg


def agent_config_toml(cfg: AgentConfig) -> str:
    """The TOML text of a config (what ``fleet up`` writes for each agent); loads back equal."""
    if not isinstance(cfg, AgentConfig):
        raise ConfigError("expected an AgentConfig")
    return tomli_w.dumps(_without_none(asdict(cfg)))


def _without_none(value):
    """TOML has no null: an absent key is the default (every optional setting defaults to None)."""
    if isinstance(value, dict):
        return {k: _without_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_without_none(v) for v in value]
    return value
