"""Vessel data shipped with the package: ``load_vessel("milliampere")`` or a path to a TOML file.

Each data file holds one hull's model and the paper's Table II defaults for it; the numbers
and their sources are in the files themselves (see ``milliampere.toml``, ``csad.toml``).
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from ..config import ConfigError, from_mapping, load_toml
from ..core.allocation import AllocationWeights
from ..core.barrier import BarrierParams
from ..core.control import PidParams
from ..core.vessel import (
    ActuatorLimits,
    DampingCoefficients,
    MassMatrix,
    Thruster,
    VesselModel,
    make_vessel_model,
)

VESSEL_NAMES = ("milliampere", "csad")


@dataclass(frozen=True)
class _VesselFile:
    name: str
    length_m: float
    beam_m: float
    substitutes: tuple[str, ...]
    mass: MassMatrix
    damping: DampingCoefficients
    thrusters: tuple[Thruster, ...]
    limits: ActuatorLimits
    allocation: AllocationWeights
    pid: PidParams
    barrier: BarrierParams


@dataclass(frozen=True, eq=False)
class VesselSpec:
    """A hull model plus the Table II parameters that go with it."""

    key: str
    model: VesselModel
    weights: AllocationWeights
    pid: PidParams
    barrier: BarrierParams
    substitutes: tuple[str, ...]
    source: str


def load_vessel(name_or_path: str | Path) -> VesselSpec:
    """A shipped vessel by name (``milliampere``, ``csad``) or any vessel TOML file by path."""
    text_name = str(name_or_path)
    if text_name in VESSEL_NAMES:
        ref = resources.files(__package__).joinpath(f"{text_name}.toml")
        with resources.as_file(ref) as path:
            return _from_file(path, key=text_name)
    path = Path(name_or_path)
    if path.suffix != ".toml":
        raise ConfigError(f"unknown vessel '{text_name}': expected one of {', '.join(VESSEL_NAMES)} or a .toml path")
    return _from_file(path, key=path.stem)


def _from_file(path: Path, key: str) -> VesselSpec:
    raw = from_mapping(_VesselFile, load_toml(path), where=str(path))
    if not raw.thrusters:
        raise ConfigError(f"{path}: a vessel needs at least one [[thrusters]] entry")
    model = make_vessel_model(raw.name, raw.mass, raw.damping, raw.thrusters, raw.limits, raw.length_m, raw.beam_m)
    return VesselSpec(
        key=key,
        model=model,
        weights=raw.allocation,
        pid=raw.pid,
        barrier=raw.barrier,
        substitutes=raw.substitutes,
        source=str(path),
    )
