"""Reading vessel files: shipped ones by name, any other by path (strict, typed; see bridge.config)."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from bridge.config import ConfigError, from_mapping, load_toml

from .model import ActuatorLimits, DampingCoefficients, MassMatrix, Thruster, VesselModel, make_vessel_model

VESSEL_NAMES = ("milliampere", "csad")
CONTROLLER_TABLES = ("allocation", "pid", "barrier")  # read by the controller, not by this package


@dataclass(frozen=True)
class _ModelFile:
    name: str
    length_m: float
    beam_m: float
    substitutes: tuple[str, ...]
    mass: MassMatrix
    damping: DampingCoefficients
    thrusters: tuple[Thruster, ...]
    limits: ActuatorLimits


@dataclass(frozen=True, eq=False)
class VesselFile:
    """One vessel file: its model, its controller tables (raw), where it came from."""

    key: str  # the shipped name, or the file's stem
    model: VesselModel
    controller_tables: dict[str, Any]
    substitutes: tuple[str, ...]
    source: str


def load_model(name_or_path: str | Path) -> VesselFile:
    """A shipped vessel by name (``milliampere``, ``csad``) or any vessel TOML file by path."""
    text_name = str(name_or_path)
    if text_name in VESSEL_NAMES:
        ref = resources.files(__package__).joinpath("data", f"{text_name}.toml")
        with resources.as_file(ref) as path:
            return _from_file(path, key=text_name)
    path = Path(name_or_path)
    if path.suffix != ".toml":
        raise ConfigError(f"unknown vessel '{text_name}': expected one of {', '.join(VESSEL_NAMES)} or a .toml path")
    return _from_file(path, key=path.stem)


def _from_file(path: Path, key: str) -> VesselFile:
    data = load_toml(path)
    tables = {name: data.pop(name) for name in CONTROLLER_TABLES if name in data}
    raw = from_mapping(_ModelFile, data, where=str(path))
    if not raw.thrusters:
        raise ConfigError(f"{path}: a vessel needs at least one [[thrusters]] entry")
    model = make_vessel_model(raw.name, raw.mass, raw.damping, raw.thrusters, raw.limits, raw.length_m, raw.beam_m)
    return VesselFile(key=key, model=model, controller_tables=tables, substitutes=raw.substitutes, source=str(path))
