"""A vessel as the controller sees it: the hull model plus the paper's Table II tuning for it.

``load_vessel("milliampere")`` (or ``"csad"``, or a vessel TOML path) reads the file through
:func:`vessel_models.load_model` and turns its controller tables ([allocation], [pid],
[barrier]) into the core's parameter objects.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from bridge.config import from_mapping
from vessel_models.loader import VESSEL_NAMES, load_model
from vessel_models.model import VesselModel

from .core.allocation import AllocationWeights
from .core.barrier import BarrierParams
from .core.control import PidParams

__all__ = ["VESSEL_NAMES", "VesselSpec", "load_vessel"]


@dataclass(frozen=True)
class _Tuning:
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
    file = load_model(name_or_path)
    tuning = from_mapping(_Tuning, file.controller_tables, where=file.source)
    return VesselSpec(
        key=file.key,
        model=file.model,
        weights=tuning.allocation,
        pid=tuning.pid,
        barrier=tuning.barrier,
        substitutes=file.substitutes,
        source=file.source,
    )
