"""The paper's control stack as pure functions and frozen dataclasses.

The vessel model it plans with is ``vessel_models.model``. Imports nothing that does I/O: no
zenoh, pymavlink, mcap or rerun (a test checks this).
"""

from .allocation import Algorithm, AllocationResult, AllocationStatus, AllocationWeights, Allocator, SolverSettings
from .barrier import BarrierParams, barrier_constraint_rows, barrier_values, own_acceleration
from .control import PidParams, natural_frequency, nonlinear_pid, pid_gains
from .controller import ControllerConfig, ControllerState, ControlOutput, VesselController
from .deadlock import DeadlockResolution, deadlock_terms

__all__ = [
    "Algorithm",
    "AllocationResult",
    "AllocationStatus",
    "AllocationWeights",
    "Allocator",
    "BarrierParams",
    "ControlOutput",
    "ControllerConfig",
    "ControllerState",
    "DeadlockResolution",
    "PidParams",
    "SolverSettings",
    "VesselController",
    "barrier_constraint_rows",
    "barrier_values",
    "deadlock_terms",
    "natural_frequency",
    "nonlinear_pid",
    "own_acceleration",
    "pid_gains",
]
