"""What one hull SITL needs to know, as a strict TOML file (``fleet up`` writes one per vessel).

Example (``fleet plant-config crossing-milliampere --id 2`` prints one):

    vessel = "milliampere"
    id = 2
    control_period_s = 0.1
    physics_step_s = 0.05
    [start]
    north_m = -50.0
    east_m = 50.0
    yaw_deg = 135.0
    [external_force]
    north_n = 0.0
    east_n = 0.0

``phase_s`` (default 0) shifts the hull's control instants to t_k = k T + phase_s on the
fleet's clock: ``fleet up`` in realtime gives each vessel its own phase within the period, so
that the hulls and agents of a fleet do not all wake at one instant
(docs/design.md "Tick phases").

``[resume]`` (written by ``fleet up`` when it starts a hull again after its SITL died) starts
the hull at ``time_s`` in ``state`` instead of at rest at t = 0; with ``fleet_start_unix``
(realtime) the hull first integrates that state forward to the fleet's present instant as its
fail-safe would have had it (the last ``command`` until the command timeout, then zero thrust)
and runs on its clock at once (docs/design.md "Restarts").

``vessel`` is a shipped vessel name or a vessel TOML path; it may differ from the one the
agent's controller uses (model mismatch: the controller then plans with a model that is not
the boat it drives).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import tomli_w

from bridge.clock import phase_fits
from bridge.config import from_mapping, load_toml
from vessel_models.loader import load_model
from vessel_models.model import VesselModel


@dataclass(frozen=True)
class StartPose:
    north_m: float
    east_m: float
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class ExternalForce:
    """A steady force on the hull fixed in NED (a current or wind load), newtons."""

    north_n: float = 0.0
    east_n: float = 0.0


@dataclass(frozen=True)
class Resume:
    """Where a restarted hull takes up: the last state known of it (north, east, yaw, u, v, r)."""

    time_s: float
    state: tuple[float, float, float, float, float, float]
    fleet_start_unix: float | None = None  # realtime: the fleet-wide start instant (system time)
    command: tuple[float, ...] = ()  # the last command it was given ([f..., alpha...]; empty: none)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.time_s) and self.time_s >= 0):
            raise ValueError("resume.time_s must be >= 0")
        if not all(math.isfinite(v) for v in (*self.state, *self.command)):
            raise ValueError("resume.state and resume.command must be finite")


@dataclass(frozen=True)
class PlantConfig:
    vessel: str
    id: int
    start: StartPose
    control_period_s: float = 0.1
    physics_step_s: float = 0.05
    external_force: ExternalForce = field(default_factory=ExternalForce)
    phase_s: float = 0.0  # the hull's control instants are t_k = k control_period_s + phase_s
    resume: Resume | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.id <= 0xFFFF:
            raise ValueError("the vessel id must be 0..65535 (VesselState carries a uint16)")
        if not (0 < self.physics_step_s <= self.control_period_s <= 10.0):
            raise ValueError("need 0 < physics_step_s <= control_period_s <= 10")
        ratio = self.control_period_s / self.physics_step_s
        if abs(ratio - round(ratio)) > 1e-9 or ratio > 1000:
            raise ValueError("physics_step_s must divide control_period_s (into at most 1000 steps)")
        if not phase_fits(self.phase_s, self.control_period_s):
            # within the period, bridge.clock.step_of names each stamp's step everywhere
            raise ValueError("phase_s must be >= 0 and less than control_period_s")

    def model(self) -> VesselModel:
        return load_model(self.vessel).model

    def start_state(self) -> np.ndarray:
        s = self.start
        return np.array([s.north_m, s.east_m, math.radians(s.yaw_deg), 0.0, 0.0, 0.0])


def load_plant_config(path: str | Path) -> PlantConfig:
    cfg = from_mapping(PlantConfig, load_toml(path), where=str(path))
    load_model(cfg.vessel)  # an unknown vessel fails now, naming the file
    return cfg


def plant_config_toml(cfg: PlantConfig) -> str:
    """The TOML text of a config (what ``fleet up`` writes for each hull); loads back equal."""
    data = asdict(cfg)
    if data["resume"] is None:
        del data["resume"]
    else:
        data["resume"] = {k: v for k, v in data["resume"].items() if v is not None and v != ()}
    return tomli_w.dumps(data)
