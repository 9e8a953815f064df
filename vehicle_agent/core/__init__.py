"""The paper's control stack as pure functions and frozen dataclasses.

Imports nothing that does I/O: no zenoh, pymavlink, mcap or rerun (a test checks this).
"""

from .allocation import Algorithm, AllocationResult, AllocationStatus, AllocationWeights, Allocator, SolverSettings
from .barrier import BarrierParams, barrier_constraint_rows, barrier_values, own_acceleration
from .control import PidParams, natural_frequency, nonlinear_pid, pid_gains
from .controller import ControllerConfig, ControllerState, ControlOutput, VesselController
from .deadlock import DeadlockResolution, starboard_bias
from .vessel import VesselModel, integrate, rk4_step, thrust_jacobian, thrust_map, thrust_map_and_jacobian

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
    "VesselModel",
    "barrier_constraint_rows",
    "barrier_values",
    "integrate",
    "natural_frequency",
    "nonlinear_pid",
    "own_acceleration",
    "pid_gains",
    "rk4_step",
    "starboard_bias",
    "thrust_jacobian",
    "thrust_map",
    "thrust_map_and_jacobian",
]
