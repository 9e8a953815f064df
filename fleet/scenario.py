"""Scenario files: typed, strict TOML, shipped by name or given by path.

A scenario names the vessel type, the start pose and goal of every vessel, the run's
timing, optional overrides of the paper's barrier parameters, the deadlock-resolution
setting and the thresholds used to judge the run. Unknown keys are errors naming the key
and the file (see ``bridge.config``).
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

import numpy as np

from bridge.config import ConfigError, from_mapping, load_toml
from bridge.impairment import ImpairmentConfig, ImpairmentError
from bridge.impairment import from_table as impairment_from_table
from bridge.vessel_state import MAX_ID
from plant.config import ExternalForce, PlantConfig, StartPose
from recordings.geodesy import DEFAULT_ORIGIN
from vehicle_agent.core.allocation import Algorithm
from vehicle_agent.core.barrier import BarrierParams, RowVariant
from vehicle_agent.core.deadlock import DeadlockResolution
from vehicle_agent.core.silence import SilencePolicy
from vehicle_agent.vessel_spec import VesselSpec, load_vessel
from vessel_models.loader import load_model
from vessel_models.model import VesselModel

SCENARIO_EXTENT_M = 1.0e5  # starts and goals within 100 km of the origin (VesselState allows 1000 km)
MAX_DURATION_S = 1.0e6  # about 11 days of simulation time


@dataclass(frozen=True)
class Pose:
    north_m: float
    east_m: float
    yaw_deg: float | None = None  # goal: None keeps the start heading

    def __post_init__(self) -> None:
        if math.hypot(self.north_m, self.east_m) > SCENARIO_EXTENT_M:
            raise ValueError(f"a pose more than {SCENARIO_EXTENT_M:g} m from the origin")


@dataclass(frozen=True)
class VesselEntry:
    id: int
    start: Pose
    goal: Pose
    controlled: bool = True  # False: solves its allocation without barrier rows (Fig. 4)

    def __post_init__(self) -> None:
        if not 0 <= self.id <= MAX_ID:
            raise ValueError(f"vessel id {self.id}: must be 0..{MAX_ID} (VesselState carries a uint16)")


@dataclass(frozen=True)
class BarrierOverride:
    """Replace any of the vessel file's Table II barrier values for this scenario."""

    d_min_m: float | None = None
    k_v_s: float | None = None
    gamma_per_s: float | None = None


@dataclass(frozen=True)
class Environment:
    """A steady external force on every hull, fixed in NED (a current or wind load).

    Not part of the paper's simulations (zero by default). The barrier rows do not know
    about it: they predict the own acceleration from thrust and hydrodynamics only.
    """

    force_north_n: float = 0.0
    force_east_n: float = 0.0


@dataclass(frozen=True)
class GeodeticOrigin:
    """Where the scenario's NED origin is on the earth (WGS84 degrees), for recordings that put the
    vessels on a map (recordings.foxglove). Default: Trondheim harbour, where milliAmpere sails."""

    latitude_deg: float = DEFAULT_ORIGIN[0]
    longitude_deg: float = DEFAULT_ORIGIN[1]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.latitude_deg) and -89.0 <= self.latitude_deg <= 89.0):
            raise ValueError("origin latitude_deg must be within -89..89 (a NED plane at a pole has no east)")
        if not (math.isfinite(self.longitude_deg) and -180.0 <= self.longitude_deg <= 180.0):
            raise ValueError("origin longitude_deg must be within -180..180")


FAULT_KINDS = ("silence", "kill", "freeze")
SILENT_BEHAVIOURS = ("follow", "constant_velocity", "brake")
KILLABLE = ("router", "recorder", "agent", "hull")
FREEZABLE = ("hull",)


@dataclass(frozen=True)
class Fault:
    """One entry of a scenario's ``[[faults]]`` (docs/design.md "Silent peers" and "Restarts").

    ``silence`` (``fleet sim``; ``fleet up`` for ``follow`` and ``brake``, carried out by the
    silent vessel's own agent): nobody hears vessel ``vessel`` from ``from_s`` until ``to_s``
    (unset: the end), while it ``behaviour``: ``follow`` (its controller runs on and still hears
    the others), ``constant_velocity`` (its hull keeps the velocity and heading it had at
    ``from_s``, no control) or ``brake`` (it hears nobody either and is stopped: it brakes to
    rest and keeps station, avoiding nobody).

    ``kill`` (``fleet up``, realtime clocks): the ``process`` (``router``, ``recorder``, or
    vessel ``vessel``'s ``agent`` or ``hull``) gets SIGKILL once the fleet's simulation time
    reaches ``from_s``, and is started again ``restart_after_s`` wall seconds later (unset:
    never). Wall seconds, because that is what a process restart takes; at realtime:4 a 2 s
    outage is 8 s of the run.

    ``freeze`` (``fleet up``, realtime clocks): vessel ``vessel``'s ``hull`` SITL gets SIGSTOP
    once the fleet's simulation time reaches ``from_s`` and SIGCONT ``thaw_after_s`` wall
    seconds later: a simulator that hangs, with the vessel still moving on the water. Woken, the
    hull steps the periods it missed (``plant.server.HullServer.tick_due``).
    """

    kind: str
    vessel: int | None = None
    from_s: float = 0.0
    to_s: float | None = None
    behaviour: str = "follow"
    process: str | None = None
    restart_after_s: float | None = None
    thaw_after_s: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind {self.kind!r}: one of {', '.join(FAULT_KINDS)}")
        if not (math.isfinite(self.from_s) and self.from_s >= 0):
            raise ValueError("fault from_s must be >= 0")
        if self.kind == "silence":
            if self.vessel is None:
                raise ValueError("a silence fault names its vessel")
            if self.behaviour not in SILENT_BEHAVIOURS:
                raise ValueError(f"fault behaviour {self.behaviour!r}: one of {', '.join(SILENT_BEHAVIOURS)}")
            if self.to_s is not None and not self.to_s > self.from_s:
                raise ValueError("fault to_s must be after from_s")
            if self.process is not None or self.restart_after_s is not None or self.thaw_after_s is not None:
                raise ValueError("process, restart_after_s and thaw_after_s belong to kill and freeze faults")
            return
        if self.kind == "freeze":
            if self.process not in FREEZABLE or self.vessel is None:
                raise ValueError(f"a freeze fault names its vessel and a process: one of {', '.join(FREEZABLE)}")
            if self.to_s is not None or self.restart_after_s is not None:
                raise ValueError("a freeze fault has no to_s or restart_after_s: it ends after thaw_after_s (wall)")
            if self.thaw_after_s is None or not (math.isfinite(self.thaw_after_s) and self.thaw_after_s > 0):
                raise ValueError(
                    "a freeze fault needs thaw_after_s > 0 wall seconds (a process stopped for good "
                    "would hold the run up for good)"
                )
            return
        if self.thaw_after_s is not None:
            raise ValueError("thaw_after_s belongs to freeze faults")
        if self.process not in KILLABLE:
            raise ValueError(f"kill fault process {self.process!r}: one of {', '.join(KILLABLE)}")
        if (self.vessel is None) == (self.process in ("agent", "hull")):
            raise ValueError(
                f"a kill fault of the {self.process} "
                + ("names its vessel" if self.vessel is None else "names no vessel (there is one for the fleet)")
            )
        if self.to_s is not None:
            raise ValueError("a kill fault has no to_s: it ends when the process is back (restart_after_s)")
        if self.restart_after_s is not None and not (math.isfinite(self.restart_after_s) and self.restart_after_s >= 0):
            raise ValueError("fault restart_after_s must be >= 0 wall seconds")

    def covers(self, t_s: float) -> bool:
        return self.from_s <= t_s and (self.to_s is None or t_s < self.to_s)

    @property
    def target(self) -> str:
        """The child process a kill or freeze fault hits, by its name under fleet up."""
        return self.process if self.vessel is None else f"{self.process}-{self.vessel}"


@dataclass(frozen=True)
class Evaluation:
    """How a run is judged. Distances in metres, speeds in m/s, times in seconds."""

    arrival_tolerance_m: float  # a vessel has arrived within this of its goal
    rest_speed_m_s: float  # below this speed a vessel counts as stopped
    deadlock_time_s: float = 30.0  # stopped, away from goal, barrier active this long
    safety_ratio: float = 0.98  # safe while min distance >= safety_ratio * d_min
    steady_state_window_s: float = 30.0  # the end of the run used for thruster utilisation


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    vessel: str  # the vessel the controllers plan with (name or vessel TOML path)
    duration_s: float
    vessels: tuple[VesselEntry, ...]
    evaluation: Evaluation
    square_side_m: float | None = None
    control_period_s: float = 0.1
    physics_step_s: float = 0.05
    algorithm: Algorithm = Algorithm.MODIFIED
    barrier_rows: RowVariant = RowVariant.PAPER  # eq. 22b as printed, shared or braking (vehicle_agent/core/)
    # the delay-aware barrier (docs/design.md "Delay and loss"): peers extrapolated to now and a
    # staleness margin on d_min for a neighbour accelerating at most staleness_accel_m_s2
    # (unset: the hull's thrust-limited maximum)
    delay_aware: bool = False
    staleness_accel_m_s2: float | None = None
    # braking rows: the steady external load they tolerate, a fraction of one thruster's f_max
    load_reserve_fraction: float = 0.1
    barrier: BarrierOverride = field(default_factory=BarrierOverride)
    deadlock_resolution: DeadlockResolution = field(default_factory=DeadlockResolution)
    environment: Environment = field(default_factory=Environment)
    source: str = ""
    # the simulated hull's vessel, if it is not the one the controllers plan with (model mismatch)
    plant_vessel: str | None = None
    impairment: ImpairmentConfig = field(default_factory=ImpairmentConfig)  # the [impairment] table
    # peers unheard for long (vehicle_agent/core/silence.py), and the faults the simulator injects
    silence: SilencePolicy = field(default_factory=SilencePolicy)
    faults: tuple[Fault, ...] = ()
    origin: GeodeticOrigin = field(default_factory=GeodeticOrigin)  # the [origin] table

    def __post_init__(self) -> None:
        if self.duration_s <= 0 or self.control_period_s <= 0 or self.physics_step_s <= 0:
            raise ValueError("duration_s, control_period_s and physics_step_s must be positive")
        if self.duration_s > MAX_DURATION_S or self.control_period_s > 10.0:
            raise ValueError(f"duration_s at most {MAX_DURATION_S:g} and control_period_s at most 10")
        ratio = self.control_period_s / self.physics_step_s
        if abs(ratio - round(ratio)) > 1e-9 or ratio > 1000:
            raise ValueError("physics_step_s must divide control_period_s (into at most 1000 steps)")
        object.__setattr__(self, "algorithm", Algorithm(self.algorithm))
        object.__setattr__(self, "barrier_rows", RowVariant(self.barrier_rows))
        if not 0.0 <= self.load_reserve_fraction < 1.0:
            raise ValueError("load_reserve_fraction must be in [0, 1) (a fraction of one thruster's f_max)")
        ids = [v.id for v in self.vessels]
        if len(ids) < 1 or len(set(ids)) != len(ids):
            raise ValueError(f"vessel ids must be unique and at least one vessel given, got {ids}")
        unknown = sorted({f.vessel for f in self.faults if f.vessel is not None} - set(ids))
        if unknown:
            raise ValueError(f"faults name vessels {unknown} that the scenario does not have (ids {ids})")

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(v.id for v in self.vessels)

    def spec(self) -> VesselSpec:
        return load_vessel(self.vessel)

    def plant_model(self) -> VesselModel:
        """The model the simulated hulls integrate (the controllers' own unless ``plant_vessel`` is set)."""
        return load_model(self.plant_vessel or self.vessel).model

    def plant_config(self, vessel_id: int) -> PlantConfig:
        """What the hull SITL of ``vessel_id`` must be told to run this scenario (as ``fleet sim`` does)."""
        entry = self.entry(vessel_id)
        env = self.environment
        return PlantConfig(
            vessel=self.plant_vessel or self.vessel,
            id=vessel_id,
            start=StartPose(entry.start.north_m, entry.start.east_m, entry.start.yaw_deg or 0.0),
            control_period_s=self.control_period_s,
            physics_step_s=self.physics_step_s,
            external_force=ExternalForce(env.force_north_n, env.force_east_n),
        )

    def entry(self, vessel_id: int) -> VesselEntry:
        entry = next((v for v in self.vessels if v.id == vessel_id), None)
        if entry is None:
            raise ConfigError(f"{self.name}: no vessel with id {vessel_id}")
        return entry

    def barrier_params(self, spec: VesselSpec) -> BarrierParams:
        base = spec.barrier
        o = self.barrier
        return BarrierParams(
            d_min_m=base.d_min_m if o.d_min_m is None else o.d_min_m,
            k_v_s=base.k_v_s if o.k_v_s is None else o.k_v_s,
            gamma_per_s=base.gamma_per_s if o.gamma_per_s is None else o.gamma_per_s,
        )

    def with_uncontrolled(self, ids: tuple[int, ...]) -> Scenario:
        unknown = set(ids) - set(self.ids)
        if unknown:
            raise ConfigError(f"{self.name}: no vessel with id {sorted(unknown)}; ids are {list(self.ids)}")
        return replace(
            self, vessels=tuple(replace(v, controlled=v.controlled and v.id not in ids) for v in self.vessels)
        )


def start_state(entry: VesselEntry) -> np.ndarray:
    yaw = math.radians(entry.start.yaw_deg or 0.0)
    return np.array([entry.start.north_m, entry.start.east_m, yaw, 0.0, 0.0, 0.0])


def goal_pose(entry: VesselEntry) -> np.ndarray:
    yaw_deg = entry.goal.yaw_deg if entry.goal.yaw_deg is not None else (entry.start.yaw_deg or 0.0)
    return np.array([entry.goal.north_m, entry.goal.east_m, math.radians(yaw_deg)])


def _shipped(folder: str) -> list[str]:
    files = resources.files("fleet").joinpath(folder)
    return sorted(p.name.removesuffix(".toml") for p in files.iterdir() if p.name.endswith(".toml"))


def shipped_scenarios() -> list[str]:
    return _shipped("scenarios")


@contextmanager
def _named_toml(folder: str, what: str, name_or_path: str | Path):
    """The path of a shipped TOML of ``fleet/<folder>`` by name, or of a file by path."""
    text = str(name_or_path)
    path = Path(text)
    if text.endswith(".toml") or path.exists():
        yield path
        return
    names = _shipped(folder)
    if text not in names:
        raise ConfigError(f"unknown {what} '{text}': shipped ones are {', '.join(names)} (or give a .toml path)")
    with resources.as_file(resources.files("fleet").joinpath(folder, f"{text}.toml")) as shipped:
        yield shipped


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A shipped scenario by name (see ``fleet scenarios``) or a TOML file by path."""
    with _named_toml("scenarios", "scenario", name_or_path) as path:
        return _parse(path)


def _parse(path: Path) -> Scenario:
    data = load_toml(path)
    data.setdefault("source", str(path))
    return scenario_from_mapping(data, str(path))


def scenario_from_mapping(data: dict, where: str) -> Scenario:
    """A scenario from a TOML table (``where`` names it in errors); anything wrong is a ConfigError."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table, got {type(data).__name__}")
    data = dict(data)
    table = data.pop("impairment", None)
    scenario = from_mapping(Scenario, data, where=where)
    if table is not None:
        try:
            scenario = replace(scenario, impairment=impairment_from_table(table, where))
        except ImpairmentError as exc:
            raise ConfigError(str(exc)) from None
    load_vessel(scenario.vessel)  # fail now, naming the file, if the vessel is unknown
    if scenario.plant_vessel is not None:
        load_model(scenario.plant_vessel)
    return scenario


@dataclass(frozen=True)
class FaultFile:
    """A ``--faults`` file: faults to add to any scenario (``fleet/faults/*.toml`` are shipped)."""

    faults: tuple[Fault, ...]
    description: str = ""


def shipped_faults() -> list[str]:
    return _shipped("faults")


def load_faults(name_or_path: str | Path) -> tuple[tuple[Fault, ...], bytes]:
    """The faults of a shipped fault file by name or of a TOML file by path, and the file's bytes."""
    with _named_toml("faults", "faults", name_or_path) as path:
        return from_mapping(FaultFile, load_toml(path), where=str(path)).faults, path.read_bytes()


def with_faults(scenario: Scenario, faults: tuple[Fault, ...]) -> Scenario:
    """The scenario with more faults; a fault naming a vessel the scenario lacks is a ConfigError."""
    try:
        return replace(scenario, faults=scenario.faults + tuple(faults))
    except ValueError as exc:
        raise ConfigError(f"{scenario.name}: {exc}") from None
